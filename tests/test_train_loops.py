"""SFT and GRPO loops on the real (micro-sized) tiny model and a fixed small dataset:
checkpoints, exact resume, the rollout/teacher-forcing alignment, the baselines, the CLI."""

import json
import math
from pathlib import Path

import pytest
import torch

from mobilevla.config import load_config
from mobilevla.train.loop_utils import list_checkpoints, read_log
from mobilevla.train.toydata import corpus, make_toy_dataset

# The tiny preset shrunk further so that every loop test runs in seconds on 2 shared cores.
MICRO = [
    "model.hidden_size=64", "model.num_layers=2", "model.num_heads=2", "model.intermediate_size=128",
    "model.vocab_size=400", "model.image_size=32", "model.rgb_frames=1", "model.rgb_tokens=4",
    "model.depth_tokens=2", "model.point_tokens=2", "model.num_points=64", "model.max_seq_len=192",
    "sft.progress=false", "grpo.progress=false", "sft.tensorboard=false", "grpo.tensorboard=false",
]


@pytest.fixture(autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)  # 2 shared cores: one thread is faster and deterministic
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return make_toy_dataset(tmp_path_factory.mktemp("toy"), per_family=2, image_size=32)


@pytest.fixture(scope="module")
def init_ckpt(tmp_path_factory):
    from mobilevla.model import MobileVLAPolicy

    torch.set_num_threads(1)
    pol = MobileVLAPolicy.build(load_config(overrides=MICRO), corpus=corpus())
    return pol.save_pretrained(tmp_path_factory.mktemp("init") / "policy")


def _params(policy):
    return {k: v.detach().clone() for k, v in policy.state_dict().items()}


def test_sft_stage1_loss_falls_and_writes_outputs(toy, init_ckpt, tmp_path):
    from mobilevla.model import MobileVLAPolicy
    from mobilevla.train.losses import cot_loss
    from mobilevla.train.sft import train_sft

    cfg = load_config(overrides=MICRO + ["sft.batch_size=6", "sft.max_steps=24", "sft.log_every=4", "sft.lr=3e-3", "sft.save_every=12"])
    r = train_sft(cfg, [toy["long"]], tmp_path / "run", stage="long", init=init_ckpt)
    losses = [h["loss_cot"] for h in r.history]
    assert losses[-1] < 0.7 * losses[0], losses
    assert all("loss_loc" not in h for h in r.history)  # stage 1: L_CoT only
    rows = read_log(tmp_path / "run" / "log.jsonl")
    assert [row["step"] for row in rows] == [4, 8, 12, 16, 20, 24] and rows[0]["lr"] > 0
    assert [p.name for p in list_checkpoints(tmp_path / "run" / "checkpoints")] == ["step-000012", "step-000024"]
    pol = MobileVLAPolicy.from_pretrained(r.final)
    for k, v in pol.state_dict().items():
        assert torch.equal(v, r.policy.state_dict()[k]), k
    # the model's L_CoT is our token CE on its logits
    from mobilevla.train.data import EncodedDataset, load_stage_records

    ds = EncodedDataset(load_stage_records([toy["long"]], "long_sft"), pol.processor)
    batch = ds.batch([0, 1, 2])
    out = pol(batch, return_logits=True, run_decoder=False)
    assert out["loss_cot"].item() == pytest.approx(cot_loss(out["logits"], batch["labels"]).item(), rel=1e-5)


def test_sft_resume_continues_exactly(toy, init_ckpt, tmp_path):
    from mobilevla.train.sft import train_sft

    over = MICRO + ["sft.batch_size=4", "sft.grad_accum=2", "sft.max_steps=6", "sft.log_every=1", "sft.lr=2e-3", "sft.save_every=100"]
    cfg = load_config(overrides=over)
    straight = train_sft(cfg, [toy["step"]], tmp_path / "a", stage="action", init=init_ckpt)
    first = train_sft(cfg, [toy["step"]], tmp_path / "b", stage="action", init=init_ckpt, stop_at_step=3)
    assert first.steps == 3 and first.final is None
    # a crash after steps 4 and 5 were logged but before they were checkpointed
    with open(tmp_path / "b" / "log.jsonl", "a") as fh:
        fh.write('{"step": 4, "loss": 0.0}\n{"step": 5, "loss": 0.0}\n{"step": 6, "lo')
    resumed = train_sft(cfg, [toy["step"]], tmp_path / "b", stage="action", resume="auto")
    assert resumed.steps == 6
    # the redone steps are logged once: the log reads like the uninterrupted run's
    steps_a = [r["step"] for r in read_log(tmp_path / "a" / "log.jsonl")]
    assert [r["step"] for r in read_log(tmp_path / "b" / "log.jsonl")] == steps_a == [1, 2, 3, 4, 5, 6]
    assert 0.0 not in [r["loss"] for r in read_log(tmp_path / "b" / "log.jsonl")]
    pa, pb = _params(straight.policy), _params(resumed.policy)
    assert pa.keys() == pb.keys()
    for k in pa:
        assert torch.equal(pa[k], pb[k]), k
    la = [h["loss"] for h in straight.history]
    lb = [h["loss"] for h in first.history] + [h["loss"] for h in resumed.history]
    assert la == lb  # same batches, same order, same values
    assert "loss_loc" in straight.history[0] and "loss_beh" in straight.history[0]


def test_teacher_forced_logprobs_match_generation(toy, init_ckpt):
    """The re-scoring batch lines up with what was sampled (ratio = 1 before any update)."""
    from mobilevla.model import MobileVLAPolicy
    from mobilevla.train.data import EncodedDataset, load_stage_records
    from mobilevla.train.rewards import RewardConfig
    from mobilevla.train.rollout import gather_completion, make_rollout, scoring_batch

    pol = MobileVLAPolicy.from_pretrained(init_ckpt)
    ds = EncodedDataset(load_stage_records([toy["step"]], "grpo"), pol.processor, with_target=False)
    exs = [ds[0], ds[3], ds[7]]
    r = make_rollout(pol, exs, RewardConfig(), 4, max_new_tokens=12, generator=torch.Generator().manual_seed(0))
    assert r.completion_ids.shape[0] == 12 and r.per_func.shape == (12, 3)
    batch, pos = scoring_batch(pol.processor, r.examples, r.completion_ids, r.completion_mask, r.reasoning_mask)
    with torch.no_grad():
        lp = gather_completion(pol(batch, run_decoder=False)["token_logprobs"], pos, r.completion_mask)
    torch.testing.assert_close(lp, r.gen_logprobs * r.completion_mask, atol=2e-4, rtol=1e-4)
    # sequential sampling (the authors' way) gives rollouts of the same form
    s = make_rollout(pol, exs, RewardConfig(), 4, max_new_tokens=12, generator=torch.Generator().manual_seed(0), batched=False)
    assert s.completion_ids.shape[0] == 12 and len(s.texts) == 12 and s.rewards.shape == (12,)


def _grpo_cfg(extra):
    return load_config(overrides=MICRO + ["grpo.num_generations=4", "grpo.inputs_per_update=2", "grpo.max_new_tokens=12", "grpo.lr=1e-4", "grpo.save_every=0"] + extra)


def test_grpo_resume_continues_exactly_and_logs(toy, init_ckpt, tmp_path):
    from mobilevla.train.grpo import train_grpo

    cfg = _grpo_cfg(["grpo.steps=3", "grpo.epochs_per_batch=2"])
    straight = train_grpo(cfg, [toy["step"]], tmp_path / "a", init=init_ckpt)
    first = train_grpo(cfg, [toy["step"]], tmp_path / "b", init=init_ckpt, stop_at_step=2)
    resumed = train_grpo(cfg, [toy["step"]], tmp_path / "b", resume="auto")
    pa, pb = _params(straight.policy), _params(resumed.policy)
    for k in pa:
        assert torch.equal(pa[k], pb[k]), k
    assert [h["reward"] for h in straight.history] == [h["reward"] for h in first.history + resumed.history]
    row = read_log(tmp_path / "a" / "log.jsonl")[-1]
    for key in ("reward", "reward_mov", "reward_beh", "reward_fmt", "kl", "clip_frac", "adv_mean", "adv_std", "adv_min", "adv_max", "frac_zero_std_groups"):
        assert key in row and not (isinstance(row[key], float) and math.isnan(row[key])), key
    assert (tmp_path / "a" / "reference").is_dir() and (tmp_path / "a" / "final").is_dir()


def test_grpo_without_perception_leaves_the_perception_weights(toy, tmp_path):
    from mobilevla.train.sft import train_sft
    from mobilevla.train.grpo import train_grpo

    # a briefly trained policy, so that the sampled outputs differ in reward and GRPO has a gradient
    cfg = load_config(overrides=MICRO + ["sft.batch_size=6", "sft.max_steps=40", "sft.lr=3e-3", "sft.save_every=1000"])
    sft = train_sft(cfg, [toy["step"]], tmp_path / "sft", stage="action", corpus=corpus())
    start = _params(sft.policy)
    r = train_grpo(_grpo_cfg(["grpo.steps=2", "grpo.max_new_tokens=48", "grpo.train_perception=false"]), [toy["step"]], tmp_path / "g", init=sft.final)
    assert any(h["adv_abs_mean"] > 0 for h in r.history)
    after = _params(r.policy)
    changed = {k.split(".")[0] for k in start if not torch.equal(start[k], after[k])}
    assert changed == {"lm"}, changed


def test_grpo_goal_reward_reads_each_records_own_rationale(toy, init_ckpt, tmp_path):
    from mobilevla.train.grpo import train_grpo

    # the toy records with a goal claim in their rationale: half "in view" at 2 m, half "not"
    rows = [json.loads(line) for line in toy["step"].read_text().splitlines()]
    for i, r in enumerate(rows):
        claim = "The goal is in view: the red chair, 2 m straight ahead." if i % 2 else "The goal is not in view yet."
        r["output"] = r["output"].replace("<think>", f"<think>{claim} ", 1)
    data = toy["step"].parent / "step_claims.jsonl"
    data.write_text("".join(json.dumps(r) + "\n" for r in rows))
    r = train_grpo(_grpo_cfg(["grpo.steps=2", "grpo.use_goal=true", "grpo.lambda_goal=0.5"]), [data], tmp_path / "g", init=init_ckpt)
    for h in r.history:
        # every input has a reference claim, so R_goal scores every candidate (NaN if the reference were lost)
        assert 0.0 <= h["reward_goal"] <= 1.0, h
    without = train_grpo(_grpo_cfg(["grpo.steps=1"]), [data], tmp_path / "p", init=init_ckpt)
    assert "reward_goal" not in without.history[-1]
    with pytest.raises(ValueError, match="use_goal"):
        train_grpo(_grpo_cfg(["grpo.mode=closed_loop", "grpo.use_goal=true"]), [], tmp_path / "c", init=init_ckpt)


def test_grpo_unscaled_advantages_keep_the_rewards_units(toy, init_ckpt, tmp_path):
    from mobilevla.train.grpo import train_grpo

    # 8 candidates of up to 48 tokens: groups whose rewards differ (4 x 12 tokens all tie)
    sets = ["grpo.steps=1", "grpo.num_generations=8", "grpo.max_new_tokens=48"]
    scaled = train_grpo(_grpo_cfg(sets), [toy["step"]], tmp_path / "s", init=init_ckpt).history[-1]
    plain = train_grpo(_grpo_cfg(sets + ["grpo.scale_rewards=none"]), [toy["step"]], tmp_path / "n", init=init_ckpt).history[-1]
    assert plain["reward"] == scaled["reward"]  # the same seeded candidates, only the advantage differs
    assert scaled["frac_zero_std_groups"] < 1.0 and 0.0 < scaled["group_std_max"] < 1.0
    for h in (scaled, plain):
        assert h["group_std_min"] <= h["group_std_median"] <= h["group_std_max"]
    # r - mean keeps the rewards' units: the advantages spread no wider than the widest group's
    # rewards, while the std-scaled ones have about unit spread
    assert 0.0 < plain["adv_std"] <= plain["group_std_max"] + 1e-6
    assert scaled["adv_std"] > plain["group_std_max"]
    with pytest.raises(ValueError, match="scale_rewards"):
        train_grpo(_grpo_cfg(["grpo.scale_rewards=batch"]), [toy["step"]], tmp_path / "x", init=init_ckpt)
    with pytest.raises(ValueError, match="pg_tokens"):
        train_grpo(_grpo_cfg(["grpo.pg_tokens=answer", "grpo.objective=ppo"]), [toy["step"]], tmp_path / "y", init=init_ckpt)


def test_a_finished_run_continues_only_with_its_final_moved_aside(toy, init_ckpt, tmp_path):
    from mobilevla.train.grpo import train_grpo

    out = tmp_path / "g"
    train_grpo(_grpo_cfg(["grpo.steps=1", "grpo.save_every=1"]), [toy["step"]], out, init=init_ckpt)
    log_before = (out / "log.jsonl").read_text()
    with pytest.raises(FileExistsError, match="move it aside"):
        train_grpo(_grpo_cfg(["grpo.steps=2", "grpo.save_every=1"]), [toy["step"]], out, init=init_ckpt, resume="auto")
    assert (out / "log.jsonl").read_text() == log_before  # refused before any update
    (out / "final").rename(out / "final-step1")
    r = train_grpo(_grpo_cfg(["grpo.steps=2", "grpo.save_every=1"]), [toy["step"]], out, init=init_ckpt, resume="auto")
    assert r.steps == 2 and [h["step"] for h in r.history] == [2] and (out / "final").is_dir()


def test_ppo_and_reward_sft_baselines_run(toy, init_ckpt, tmp_path):
    from mobilevla.train.grpo import train_grpo

    ppo = train_grpo(_grpo_cfg(["grpo.steps=2", "grpo.objective=ppo", "grpo.epochs_per_batch=2"]), [toy["step"]], tmp_path / "ppo", init=init_ckpt)
    h = ppo.history[-1]
    assert math.isfinite(h["value_loss"]) and math.isfinite(h["policy_loss"]) and "kl" in h
    from safetensors.torch import load_file

    state = load_file(str(list_checkpoints(tmp_path / "ppo" / "checkpoints")[-1] / "train_state.safetensors"))
    assert state["module.value_head.out.weight"].abs().sum() > 0  # the value head learned and was saved
    rs = train_grpo(_grpo_cfg(["grpo.steps=2", "grpo.objective=reward_sft"]), [toy["step"]], tmp_path / "rs", init=init_ckpt)
    assert rs.history[-1]["completion_len"] > 0 and math.isfinite(rs.history[-1]["loss"])
    assert not (tmp_path / "rs" / "reference").exists()  # no KL, no reference
    with pytest.raises(ValueError, match="objective"):
        train_grpo(_grpo_cfg(["grpo.objective=dpo"]), [toy["step"]], tmp_path / "x", init=init_ckpt)


def test_cli_train_sft_and_grpo(toy, init_ckpt, tmp_path, capsys):
    from mobilevla.cli import main

    sets = sum((["--set", s] for s in MICRO + ["sft.max_steps=2", "sft.batch_size=4", "grpo.steps=1", "grpo.num_generations=2", "grpo.inputs_per_update=2", "grpo.max_new_tokens=8"]), [])
    assert main(["train", "sft", "--stage", "action", "--data", str(toy["step"]), "--out", str(tmp_path / "s"), "--init", str(init_ckpt), *sets]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["steps"] == 2 and out["final"].endswith("final")
    assert main(["train", "grpo", "--data", str(toy["step"]), "--out", str(tmp_path / "g"), "--init", out["final"], *sets]) == 0
    assert (tmp_path / "g" / "final" / "model.safetensors").exists()
    assert main(["train", "grpo", "--data", str(toy["step"]), "--out", str(tmp_path / "g2"), *sets]) == 2
    assert main(["train", "sft", "--data", str(toy["step"]), "--out", str(tmp_path / "s2"), "--set", "sft.lrr=1"]) == 2


def test_sft_balanced_behavior_weighting_changes_only_the_behavior_term(toy, init_ckpt, tmp_path):
    from mobilevla.train.sft import train_sft

    base = MICRO + ["sft.batch_size=4", "sft.max_steps=1", "sft.log_every=1", "sft.save_every=0"]
    plain = train_sft(load_config(overrides=base), [toy["step"]], tmp_path / "plain", stage="action", init=init_ckpt)
    bal = train_sft(load_config(overrides=base + ["sft.behavior_weighting=balanced"]), [toy["step"]], tmp_path / "bal", stage="action", init=init_ckpt)
    p, b = plain.history[0], bal.history[0]
    assert b["loss_cot"] == pytest.approx(p["loss_cot"]) and b["loss_loc"] == pytest.approx(p["loss_loc"])
    assert b["loss_beh"] != pytest.approx(p["loss_beh"])  # the toy data's behaviors are not uniform
    with pytest.raises(ValueError, match="behavior_weighting"):
        train_sft(load_config(overrides=base + ["sft.behavior_weighting=focal"]), [toy["step"]], tmp_path / "bad", stage="action", init=init_ckpt)


def test_phase_change_records_are_the_steps_whose_behavior_differs_from_the_step_before():
    from mobilevla.schema.record import CoTRecord
    from mobilevla.train.data import StageRecord, phase_change_records
    from mobilevla.types import TaskAction

    def rec(rid, traj, k, behavior, granularity="step"):
        act = TaskAction(0.0, 0.0, 0.0, behavior) if behavior else None
        return StageRecord(CoTRecord(id=rid, split="train", granularity=granularity, instruction="go", observation={},
                                     output="<think>.</think><answer>.</answer>", action=act, trajectory_id=traj, step_index=k), Path("."))

    recs = [rec("a-step-0", "a", 0, "locomotion"), rec("a-step-1", "a", 1, "locomotion"), rec("a-step-2", "a", 2, "crawl"),
            rec("a-decoyview-00", "a", 2, "locomotion"),  # a view at step 2 labelled as the step before: no change
            rec("a-step-3", "a", 3, "crawl"), rec("a-step-5", "a", 5, "stop"),  # step 4 perturbed, not a record
            rec("a-stopview-00", "a", 5, "stop"),  # another view of the stop: a change too
            rec("b-step-0", "b", 0, "reach"),  # a trajectory's first step is never a change
            rec("b-step-1", "b", 1, "grasp"), rec("b-step-2", "b", 2, None),  # no action: never counted
            rec("c-step-3", None, 3, "stop"), rec("a-nav-3", "a", 3, "stop", "nav")]
    assert [sr.record.id for sr in phase_change_records(recs)] == ["a-step-2", "a-step-5", "a-stopview-00", "b-step-1"]
    assert [sr.record.id for sr in phase_change_records(recs, skip=("stop",))] == ["a-step-2", "b-step-1"]


def test_sft_phase_repeat_adds_the_phase_change_records_to_each_epoch(toy, init_ckpt, tmp_path):
    from mobilevla.train.data import load_stage_records, phase_change_records
    from mobilevla.train.sft import train_sft

    # the toy step records as one trajectory, in file order (its families' behaviors alternate)
    lines = [json.loads(x) for x in toy["step"].read_text().splitlines()]
    data, root = tmp_path / "one-trajectory.jsonl", toy["step"].parent  # the observations stay where the toy wrote them
    data.write_text("".join(json.dumps({**d, "trajectory_id": "t", "step_index": i}) + "\n" for i, d in enumerate(lines)))
    recs = load_stage_records([data], "action_sft", root=root)
    n = len(phase_change_records(recs, skip=("stop",)))  # the stop has its own stop_repeat
    assert 0 < n < len(recs)
    base = MICRO + ["sft.batch_size=4", "sft.epochs=1", "sft.max_steps=0", "sft.log_every=100", "sft.save_every=0"]
    rep = train_sft(load_config(overrides=base + ["sft.phase_repeat=4"]), [data], tmp_path / "rep", stage="action", init=init_ckpt,
                    write_final=False, root=root)
    assert rep.steps == math.ceil((len(recs) + 3 * n) / 4)
    with pytest.raises(ValueError, match="phase_repeat"):
        train_sft(load_config(overrides=base + ["sft.phase_repeat=0"]), [data], tmp_path / "bad", stage="action", init=init_ckpt, root=root)


def test_sft_stop_repeat_adds_the_stop_records_to_each_epoch(toy, init_ckpt, tmp_path):
    from mobilevla.train.data import load_stage_records
    from mobilevla.train.sft import train_sft

    recs = load_stage_records([toy["step"]], "action_sft")
    n_stop = sum(1 for sr in recs if sr.record.action is not None and sr.record.action.behavior == "stop")
    assert 0 < n_stop < len(recs)
    base = MICRO + ["sft.batch_size=4", "sft.epochs=1", "sft.max_steps=0", "sft.log_every=100", "sft.save_every=0"]
    plain = train_sft(load_config(overrides=base), [toy["step"]], tmp_path / "plain", stage="action", init=init_ckpt, write_final=False)
    rep = train_sft(load_config(overrides=base + ["sft.stop_repeat=3"]), [toy["step"]], tmp_path / "rep", stage="action", init=init_ckpt, write_final=False)
    assert plain.steps == math.ceil(len(recs) / 4)
    assert rep.steps == math.ceil((len(recs) + 2 * n_stop) / 4)
    with pytest.raises(ValueError, match="stop_repeat"):
        train_sft(load_config(overrides=base + ["sft.stop_repeat=0"]), [toy["step"]], tmp_path / "bad", stage="action", init=init_ckpt)

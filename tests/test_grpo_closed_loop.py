"""Closed-loop GRPO on the real simulator and the micro-sized model: groups share their start
state, the episode terms are checked by hand and on scripted rollouts, the prompt is the
evaluation's, a run stopped after k updates and resumed equals an uninterrupted one, the CLI."""

import math

import pytest
import torch

from mobilevla.config import load_config
from mobilevla.train.loop_utils import read_log
from mobilevla.train.toydata import corpus, make_toy_dataset

from test_train_loops import MICRO, one_thread  # noqa: E402, F401  (one_thread: autouse, one torch thread)

CL = MICRO + ["grpo.mode=closed_loop", "grpo.num_generations=3", "grpo.inputs_per_update=2", "grpo.closed_loop.episodes=3",
              "grpo.closed_loop.max_steps=3", "grpo.max_new_tokens=20", "grpo.lr=1e-3", "grpo.save_every=0"]
TIMES = ("time", "rollout_s", "update_s", "play_s")


@pytest.fixture(scope="module")
def init_ckpt(tmp_path_factory):
    """A briefly SFT-trained micro policy: it writes reasoning, so its sampled rollouts differ
    (a random one writes none, and its frozen decoder then acts the same in every rollout)."""
    from mobilevla.train.sft import train_sft

    torch.set_num_threads(1)
    torch.manual_seed(0)
    root = tmp_path_factory.mktemp("cl")
    toy = make_toy_dataset(root / "toy", per_family=2, image_size=32)
    cfg = load_config(overrides=MICRO + ["sft.batch_size=6", "sft.max_steps=30", "sft.lr=3e-3", "sft.save_every=1000"])
    return train_sft(cfg, [toy["step"]], root / "sft", stage="action", corpus=corpus()).final


def _infos(d, xy, collided=(), stopped=False):
    out = [{"geodesic_distance_m": d[0], "position": [*xy[0], 0.0], "stopped": False}]
    for k in range(1, len(d)):
        out.append({"geodesic_distance_m": d[k], "position": [*xy[k], 0.0], "collided": collided[k - 1],
                    "stopped": stopped and k == len(d) - 1})
    return out


def test_episode_terms_by_hand():
    from mobilevla.train.closed_loop import episode_terms

    # 6 m from the goal, path 3 + 4 = 7 m, stops 2.5 m away (inside 3 m); one of two steps collided
    t = episode_terms(_infos([6.0, 4.0, 2.5], [(0, 0), (3, 0), (3, 4)], [False, True], stopped=True))
    assert t == pytest.approx({"success": 1.0, "progress": 3.5 / 6.0, "spl": 6.0 / 7.0, "collision": 0.5})
    # the same path without stopping: no success, no SPL, the same progress
    t = episode_terms(_infos([6.0, 4.0, 2.5], [(0, 0), (3, 0), (3, 4)], [False, True]))
    assert t == pytest.approx({"success": 0.0, "progress": 3.5 / 6.0, "spl": 0.0, "collision": 0.5})
    # a shorter path than the geodesic (a shortcut the grid does not see): SPL capped at 1
    assert episode_terms(_infos([6.0, 1.0], [(0, 0), (5, 0)], [False], stopped=True))["spl"] == pytest.approx(1.0)
    # stopping 3.2 m away is a failure; walking away is negative progress, clipped at -1
    assert episode_terms(_infos([5.0, 3.2], [(0, 0), (1.8, 0)], [False], stopped=True))["success"] == 0.0
    assert episode_terms(_infos([4.0, 7.0, 9.0], [(0, 0), (3, 0), (5, 0)], [True, True]))["progress"] == pytest.approx(-1.0)
    assert episode_terms(_infos([4.0, 7.0, 9.0], [(0, 0), (3, 0), (5, 0)], [True, True]))["collision"] == 1.0
    # a rollout of no decisions
    assert episode_terms(_infos([5.0], [(0, 0)])) == {"success": 0.0, "progress": 0.0, "spl": 0.0, "collision": 0.0}


def test_progress_needs_stop_pays_progress_only_to_rollouts_that_stop():
    from mobilevla.train.closed_loop import episode_terms

    walk = ([6.0, 4.0, 2.5], [(0, 0), (3, 0), (3, 4)], [False, False])
    # stopped: the same progress either way
    assert episode_terms(_infos(*walk, stopped=True), progress_needs_stop=True)["progress"] == pytest.approx(3.5 / 6.0)
    # never stopped: no credit for walking on ...
    assert episode_terms(_infos(*walk), progress_needs_stop=True)["progress"] == 0.0
    assert episode_terms(_infos(*walk))["progress"] == pytest.approx(3.5 / 6.0)
    # ... but walking away still costs, stopped or not
    away = ([4.0, 5.0, 6.0], [(0, 0), (1, 0), (2, 0)], [False, False])
    assert episode_terms(_infos(*away), progress_needs_stop=True)["progress"] == pytest.approx(-0.5)
    assert episode_terms(_infos(*away, stopped=True), progress_needs_stop=True)["progress"] == pytest.approx(-0.5)


def test_episode_terms_on_scripted_rollouts():
    """Scripted rollouts in the simulator on a training start state: the expert walking to the
    goal and stopping succeeds; turning in place and stopping stays put and fails."""
    from mobilevla.sim.expert import ExpertPolicy
    from mobilevla.tasks.suites import after_reset, generated_vln_episodes, make_env
    from mobilevla.tasks.vln_suite import TINY
    from mobilevla.train.closed_loop import episode_terms
    from mobilevla.types import TaskAction

    ep = generated_vln_episodes("r2r", "train", 1, TINY, max_steps=100)[0]
    env = make_env("go2", 32, render=False)
    try:
        _, info = env.reset(options={"episode": ep.spec})
        after_reset(env)
        infos = [info]
        expert = ExpertPolicy(env)
        expert.reset()
        for _ in range(100):
            action, _ = expert.act(infos[-1])
            _, _, term, trunc, info = env.step(action)
            infos.append(info)
            if term or trunc:
                break
        d0, dT = infos[0]["geodesic_distance_m"], infos[-1]["geodesic_distance_m"]
        path = sum(math.dist(a["position"][:2], b["position"][:2]) for a, b in zip(infos, infos[1:]))
        t = episode_terms(infos)
        assert infos[-1]["stopped"] and dT < 3.0 and d0 >= 5.0  # a TINY episode: the goal 5-9 m away
        assert t["success"] == 1.0 and t["progress"] == pytest.approx((d0 - dT) / d0) and t["progress"] > 1 - 3.0 / d0
        assert t["spl"] == pytest.approx(d0 / max(path, d0)) and 0.5 < t["spl"] <= 1.0
        assert t["collision"] == sum(i["collided"] for i in infos[1:]) / (len(infos) - 1)

        _, info = env.reset(options={"episode": ep.spec})
        infos = [info]
        for a in [TaskAction(0.0, 0.0, 1.0, "locomotion")] * 3 + [TaskAction(0.0, 0.0, 0.0, "stop")]:
            infos.append(env.step(a)[-1])
        t = episode_terms(infos)
        assert infos[-1]["stopped"]
        assert t["success"] == 0.0 and t["spl"] == 0.0 and t["collision"] == 0.0 and abs(t["progress"]) < 0.05
    finally:
        env.close()


def test_prompt_is_the_evaluations(init_ckpt):
    """PromptLane builds the prompt the evaluation's checkpoint policy builds, step by step."""
    from mobilevla.eval.model_policy import CheckpointPolicy
    from mobilevla.model import MobileVLAPolicy
    from mobilevla.tasks.suites import generated_vln_episodes, make_env
    from mobilevla.tasks.vln_suite import TINY
    from mobilevla.train.closed_loop import PromptLane
    from mobilevla.types import PolicyOutput, TaskAction

    pol = MobileVLAPolicy.from_pretrained(init_ckpt)
    ep = generated_vln_episodes("r2r", "train", 1, TINY, max_steps=100)[0]
    env = make_env("go2", 32, render=True)
    try:
        obs, info = env.reset(options={"episode": ep.spec})
        cp = CheckpointPolicy(model=pol)
        cp.reset(ep)
        lane = PromptLane(pol.cfg.model.rgb_frames, 4)
        script = [TaskAction(0.4, 0.0, 0.0, "locomotion"), TaskAction(0.0, 0.0, 1.0, "locomotion")] * 3
        for a in script:
            lane_obs, lane_hist = lane.prepare(obs, info)
            mine = pol.processor.encode(lane_obs, ep.instruction, lane_hist)
            o, ins, hist = cp.prepare(obs, info)
            theirs = pol.processor.encode(o, ins, hist)
            assert ins == ep.instruction and lane_hist == hist
            for k in ("input_ids", "token_type", "rgb", "depth", "points"):
                assert torch.equal(mine[k], theirs[k]), k
            lane.record(a, obs, info)
            cp.finish(PolicyOutput("", "", a, "", {}, {}, True), obs, info)
            obs, _, _, _, info = env.step(a)
        assert len(lane.history) == len(script) and "nav_action" in lane.history[-2]
    finally:
        env.close()


def test_groups_share_their_start_state_and_rewards_combine(init_ckpt):
    from mobilevla.model import MobileVLAPolicy
    from mobilevla.train.closed_loop import ClosedLoopGroups
    from mobilevla.train.grpo import reward_config

    g = load_config(overrides=CL).grpo
    pol = MobileVLAPolicy.from_pretrained(init_ckpt)
    pol.set_stage("grpo")
    groups = ClosedLoopGroups(g, pol.cfg.model.image_size)
    try:
        col = groups.collect(pol, [2, 0], torch.Generator().manual_seed(3), reward_config(g))
    finally:
        groups.close()
    N = 3
    assert col.episode_ids == [groups.episode(2).episode_id] * N + [groups.episode(0).episode_id] * N
    assert col.steps == [3] * 6 and len(col.sequences) == 18
    first = [col.sequences.examples[3 * k] for k in range(6)]  # each rollout's first decision
    for b in range(2):
        group = range(b * N, b * N + N)
        assert all(col.start_poses[k] == col.start_poses[b * N] for k in group)
        for k in group:
            for key in ("input_ids", "rgb", "depth", "points"):
                assert torch.equal(first[k][key], first[b * N][key]), key
    assert col.start_poses[0] != col.start_poses[N]
    # the sampled rollouts of a group part ways
    later = col.sequences.completion_ids
    assert not all(torch.equal(later[3 * k + 1], later[1]) for k in range(N))
    # r = sum_k w_k term_k, the collision a penalty; A normalised within each start state's group
    assert col.names == ["success", "progress", "spl", "collision", "mov", "beh", "fmt"]
    assert col.weights == [1.0, 1.0, 0.5, -0.5, 1.0, 1.0, 0.2]
    torch.testing.assert_close(col.rewards, (col.per_func * torch.tensor(col.weights)).sum(1))
    r = col.rewards.view(2, N)
    adv = (r - r.mean(1, keepdim=True)) / (r.std(1, keepdim=True) + g.adv_eps)
    torch.testing.assert_close(col.advantages, adv.view(-1))
    assert torch.equal(col.row_advantages, col.advantages.repeat_interleave(3))
    assert ((col.per_func[:, 3] >= 0) & (col.per_func[:, 3] <= 1)).all()


def test_the_expert_drives_to_the_handover_and_the_group_starts_there(init_ckpt):
    """With ``handover_m`` the expert walks each rollout until the goal is that close; its steps
    enter the prompt history, the group's rollouts share the handover state, the terms count
    from it, and the policy then makes its own ``max_steps`` decisions."""
    from mobilevla.model import MobileVLAPolicy
    from mobilevla.sim.expert import ExpertPolicy
    from mobilevla.tasks.suites import after_reset, make_env
    from mobilevla.train.closed_loop import ClosedLoopGroups, _Rollout, episode_terms
    from mobilevla.train.grpo import closed_loop_stats, reward_config

    g0 = load_config(overrides=CL).grpo
    ep = ClosedLoopGroups(g0, 32).episode(0)
    env = make_env("go2", 32, render=True)
    try:  # the expert's own walk: its distance after 4 steps sets the handover
        _, info = env.reset(options={"episode": ep.spec})
        after_reset(env)
        expert = ExpertPolicy(env)
        expert.reset()
        walk = [float(info["geodesic_distance_m"])]
        for _ in range(4):
            a, _ = expert.act(info)
            assert a.behavior != "stop"
            _, _, _, _, info = env.step(a)
            walk.append(float(info["geodesic_distance_m"]))
        handover = walk[4] + 1e-6
        assert all(d > handover for d in walk[:4]), walk  # the expert walks toward the goal
        g = load_config(overrides=CL + [f"grpo.closed_loop.handover_m={handover}"]).grpo
        p = _Rollout(env, ep, g.closed_loop, 2, g.closed_loop.max_steps)
        assert p.expert_steps == 4 and p.steps == 4 and not p.done
        assert p.infos == [p.info] and float(p.info["geodesic_distance_m"]) <= handover
        assert len(p.lane.history) == 4 and all("part" not in h for h in p.lane.history)
        a, _ = p.expert.act(p.info)  # one more step: progress counts from the handover's distance
        p.apply(a)
        d1 = float(p.info["geodesic_distance_m"])
        assert p.steps == 5 and len(p.infos) == 2
        assert episode_terms(p.infos)["progress"] == pytest.approx((walk[4] - d1) / walk[4])
        assert (walk[4] - d1) / walk[4] != pytest.approx((walk[0] - d1) / walk[0])
    finally:
        env.close()

    pol = MobileVLAPolicy.from_pretrained(init_ckpt)
    pol.set_stage("grpo")
    groups = ClosedLoopGroups(g, pol.cfg.model.image_size)
    plain = ClosedLoopGroups(g0, pol.cfg.model.image_size)
    try:
        col = groups.collect(pol, [0], torch.Generator().manual_seed(3), reward_config(g))
        ref = plain.collect(pol, [0], torch.Generator().manual_seed(3), reward_config(g0))
    finally:
        groups.close()
        plain.close()
    assert col.expert_steps == [4, 4, 4] and ref.expert_steps == [0, 0, 0]
    assert col.steps == [3, 3, 3]  # the policy's own decisions, after the expert's steps
    assert all(sp == col.start_poses[0] for sp in col.start_poses) and col.start_poses[0] != ref.start_poses[0]
    first = col.sequences.examples[0]
    assert all(torch.equal(col.sequences.examples[3 * k]["input_ids"], first["input_ids"]) for k in range(3))
    assert not torch.equal(first["input_ids"], ref.sequences.examples[0]["input_ids"])  # a history in the prompt
    assert closed_loop_stats(col)["expert_steps"] == 4 and closed_loop_stats(ref)["expert_steps"] == 0
    assert closed_loop_stats(col)["start_episodes"] == [ep.episode_id]  # logged: a fit check can replay them
    with pytest.raises(ValueError, match="handover_m must be >= 0"):
        ClosedLoopGroups(load_config(overrides=CL + ["grpo.closed_loop.handover_m=-1"]).grpo, 32)


def test_closed_loop_resume_equals_uninterrupted_and_draws_curves(init_ckpt, tmp_path):
    from mobilevla.train.grpo import train_grpo

    cfg = load_config(overrides=CL + ["grpo.steps=3", "grpo.epochs_per_batch=2"])
    straight = train_grpo(cfg, [], tmp_path / "a", init=init_ckpt)
    first = train_grpo(cfg, [], tmp_path / "b", init=init_ckpt, stop_at_step=2)
    assert first.steps == 2 and first.final is None
    resumed = train_grpo(cfg, [], tmp_path / "b", resume="auto")
    assert resumed.steps == 3
    a, b = straight.policy.state_dict(), resumed.policy.state_dict()
    assert _moved(init_ckpt, a) > 0  # the policy changed
    for k in a:
        assert torch.equal(a[k], b[k]), k
    la, lb = read_log(tmp_path / "a" / "log.jsonl"), read_log(tmp_path / "b" / "log.jsonl")
    assert [r["step"] for r in la] == [r["step"] for r in lb] == [1, 2, 3]
    strip = [{k: v for k, v in r.items() if k not in TIMES} for r in la], [{k: v for k, v in r.items() if k not in TIMES} for r in lb]
    assert strip[0] == strip[1]
    for key in ("reward", "reward_success", "reward_progress", "reward_spl", "reward_collision", "reward_mov", "reward_beh",
                "reward_fmt", "kl", "clip_frac", "ratio_std", "ratio_max_dev", "frac_zero_std_groups", "decisions", "episode_steps"):
        assert key in la[-1] and not (isinstance(la[-1][key], float) and math.isnan(la[-1][key])), key
    assert la[-1]["ratio_max_dev"] > 0  # the second epoch moved pi_theta off pi_old
    starts = [r["start_episodes"] for r in la]  # one id per group: the first epoch's 2 + 1 starts cover the pool once
    assert [len(x) for x in starts] == [2, 1, 2] and len(set(starts[0] + starts[1])) == 3
    png = tmp_path / "a" / "grpo_curves.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and (tmp_path / "b" / "grpo_curves.png").exists()
    assert (tmp_path / "a" / "config.grpo.yaml").exists() and (tmp_path / "a" / "final").is_dir()


def _moved(init_ckpt, state):
    from mobilevla.model import MobileVLAPolicy

    start = MobileVLAPolicy.from_pretrained(init_ckpt).state_dict()
    return sum(float((state[k].float() - start[k].float()).abs().sum()) for k in start)


def test_cli_closed_loop(init_ckpt, tmp_path, capsys):
    import json

    from mobilevla.cli import main

    sets = sum((["--set", s] for s in CL + ["grpo.steps=1", "grpo.num_generations=2", "grpo.inputs_per_update=1"]), [])
    assert "grpo.mode=closed_loop" in CL
    assert main(["train", "grpo", "--out", str(tmp_path / "g"), "--init", str(init_ckpt), *sets]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["steps"] == 1 and out["last"]["decisions"] == 2 * 3
    assert (tmp_path / "g" / "final" / "model.safetensors").exists() and (tmp_path / "g" / "grpo_curves.png").exists()
    offline = sum((["--set", s] for s in CL if s != "grpo.mode=closed_loop"), [])
    assert main(["train", "grpo", "--out", str(tmp_path / "o"), "--init", str(init_ckpt), *offline]) == 2  # offline needs --data
    with pytest.raises(ValueError, match="closed_loop trains with objective grpo"):
        from mobilevla.train.grpo import train_grpo

        train_grpo(load_config(overrides=CL + ["grpo.objective=ppo"]), [], tmp_path / "p", init=init_ckpt)
    # the decoder anchor: logged per update, with pi_ref stored even without the KL term
    anchored = sets + ["--set", "grpo.decoder_anchor=1.0", "--set", "grpo.beta=0"]
    assert main(["train", "grpo", "--out", str(tmp_path / "a"), "--init", str(init_ckpt), *anchored]) == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["last"]
    assert last["anchor"] >= 0 and last["anchor"] == pytest.approx(last["anchor_beh_kl"] + last["anchor_loc"], rel=1e-5)
    assert (tmp_path / "a" / "reference" / "model.safetensors").exists()
    with pytest.raises(ValueError, match="decoder_anchor"):
        train_grpo(load_config(overrides=CL + ["grpo.objective=reward_sft", "grpo.mode=offline", "grpo.decoder_anchor=1.0"]), [], tmp_path / "r",
                   init=init_ckpt)


def test_curves_need_a_logged_update(tmp_path):
    from mobilevla.train.curves import plot_grpo_curves

    (tmp_path / "log.jsonl").write_text("")
    with pytest.raises(ValueError, match="no logged updates"):
        plot_grpo_curves(tmp_path / "log.jsonl")
    (tmp_path / "log.jsonl").write_text('{"step": 1, "reward": 0.5}\n{"step": 2, "rew')
    with pytest.raises(ValueError, match="log.jsonl:2"):
        plot_grpo_curves(tmp_path / "log.jsonl")

"""The tiny policy end to end: processor, teacher-forced forward, training stages, generation
(fast path vs Hugging Face, batching, stop, hidden states, log-probs), act()."""

import numpy as np
import pytest
import torch

from conftest import overfit
from mobilevla.config import load_config
from mobilevla.model import MobileVLAPolicy
from mobilevla.model.generation import generate as gen_fn
from mobilevla.model.processor import IGNORE
from mobilevla.types import Observation, PolicyOutput, TaskAction

TARGET = '<think>The chair is ahead, path clear.</think><answer>{"velocity":[0.2,0.0,0.1],"behavior":"locomotion"}</answer>'
ACTION = TaskAction(0.2, 0.0, 0.1, "locomotion")
INSTR = "Approach the chair slowly."


def _obs(seed=0, frames=3, size=80):
    r = np.random.default_rng(seed)
    return Observation(
        rgb=r.integers(0, 255, (frames, size, size, 3), dtype=np.uint8),
        depth=(r.random((frames, size, size)) * 5).astype(np.float32),
        points=r.normal(size=(700, 3)).astype(np.float32),
    )


@pytest.fixture(scope="module")
def trained():
    """The tiny preset's code path at a smaller width (64, 2 layers: quick to overfit on two
    CPU cores), overfit on one step record so that greedy decoding reproduces it."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny ops: one thread is faster on a shared 2-core machine
    torch.manual_seed(0)
    small = ["model.hidden_size=64", "model.num_layers=2", "model.num_heads=2", "model.intermediate_size=128",
             "model.vocab_size=2048", "model.rgb_tokens=16"]  # the vocabulary and budget this fixture was tuned with
    cfg = load_config("tiny", overrides=["model.max_new_tokens=64", *small])
    pol = MobileVLAPolicy.build(cfg, corpus=[TARGET, INSTR])
    ex = pol.processor.encode(_obs(), INSTR, target=TARGET, action=ACTION)
    batch = pol.processor.collate([ex])
    overfit(pol, batch, 120)
    pol.eval()
    yield pol, batch
    torch.set_num_threads(threads)


def test_processor_layout_labels_and_masks(trained):
    pol, batch = trained
    proc = pol.processor
    ids, labels, tt, rea = batch["input_ids"][0], batch["labels"][0], batch["token_type"][0], batch["reasoning_mask"][0]
    c = pol.cfg.model
    assert int((tt == 1).sum()) == c.rgb_frames * c.rgb_tokens and int((tt == 2).sum()) == c.depth_tokens and int((tt == 3).sum()) == c.point_tokens
    assert ids[0] == proc.bos_id and (tt[1 : 1 + proc.num_obs_tokens] > 0).all()
    # loss only on the target (from <think> to eos)
    tgt = labels[labels != IGNORE].tolist()
    assert pol.tokenizer.decode(tgt) == TARGET + pol.tokenizer.eos_token
    assert (labels[: ex_prompt_len(batch)] == IGNORE).all()
    # reasoning mask = exactly the tokens inside <think>..</think>
    assert pol.tokenizer.decode(ids[rea].tolist()) == "The chair is ahead, path clear."
    assert batch["rgb"].shape == (1, c.rgb_frames, 3, 64, 64) and batch["depth"].shape == (1, 1, 64, 64)
    assert batch["points"].shape == (1, c.num_points, 3)
    torch.testing.assert_close(batch["velocity"], torch.tensor([[0.2, 0.0, 0.1]]))
    assert True and batch["behavior"].tolist() == [0]
    # history frames: fewer than rgb_frames -> the oldest is repeated
    one = proc.prepare_observation(_obs(frames=1))
    torch.testing.assert_close(one["rgb"][0], one["rgb"][1])


def ex_prompt_len(batch):
    lab = batch["labels"][0]
    return int((lab == IGNORE).nonzero().max()) if (lab == IGNORE).any() else 0


def test_collate_padding_sides(trained):
    pol, _ = trained
    p = pol.processor
    a = p.encode(_obs(), "Go.", target=TARGET, action=ACTION)
    b = p.encode(_obs(), "Go to the kitchen and then stop at the table near the door.", history=[{"step": 1}])
    b["velocity"], b["behavior"] = torch.zeros(3), torch.tensor(IGNORE)
    right = p.collate([a, b])
    left = p.collate([a, b], padding_side="left")
    La, Lb = len(a["input_ids"]), len(b["input_ids"])
    L = max(La, Lb)
    assert right["input_ids"].shape == (2, L)
    assert right["attention_mask"].sum(1).tolist() == [La, Lb]
    assert left["attention_mask"][0, : L - La].sum() == 0 and left["attention_mask"][0, L - La :].all()
    assert (right["labels"][1] == IGNORE).all() and right["beh_mask"].tolist() == [1.0, 0.0]
    with pytest.raises(ValueError, match="max_seq_len"):
        p.encode(_obs(), "word " * 600)


def test_forward_losses_shapes_and_logprobs(trained):
    pol, batch = trained
    out = pol(batch)
    assert out["loss_cot"] < 0.5  # overfit
    assert out["velocity"].shape == (1, 3) and out["behavior_logits"].shape == (1, len(pol.vocab))
    lab = batch["labels"]
    lp = out["token_logprobs"]
    assert lp.shape == lab.shape and (lp[lab == IGNORE] == 0).all() and (lp[:, 1:][lab[:, 1:] != IGNORE] < 0).all()
    torch.testing.assert_close(-lp.sum() / out["n_tokens"], out["loss_cot"])
    # targets absent -> masked losses are 0 and carry no gradient signal
    b2 = dict(batch, loc_mask=torch.zeros(1), beh_mask=torch.zeros(1))
    o2 = pol(b2, run_decoder=True)
    assert o2["loss_loc"] == 0 and o2["loss_beh"] == 0 and o2["n_loc"] == 0


def test_decoder_never_sees_instruction_answer_or_padding(trained):
    pol, batch = trained
    # pad the batch on the right with a second, longer example
    p = pol.processor
    long = p.encode(_obs(1), INSTR + " Then keep going past the sofa.", target=TARGET, action=ACTION)
    b = p.collate([p.encode(_obs(), INSTR, target=TARGET, action=ACTION), long])
    with torch.no_grad():
        hs = pol(b, run_decoder=False)["hidden"]
        ref = pol.decoder(*pol.decoder_inputs(hs, b))
        other = (b["token_type"] == 0) & ~b["reasoning_mask"]  # instruction, tags, answer, eos, padding
        hs2 = hs.clone()
        hs2[other] = torch.randn(int(other.sum()), hs.shape[-1]) * 100
        out = pol.decoder(*pol.decoder_inputs(hs2, b))
        torch.testing.assert_close(out.velocity, ref.velocity)
        torch.testing.assert_close(out.behavior_logits, ref.behavior_logits)
        hs3 = hs.clone()
        hs3[b["reasoning_mask"]] += torch.randn(int(b["reasoning_mask"].sum()), hs.shape[-1])
        assert not torch.allclose(pol.decoder(*pol.decoder_inputs(hs3, b)).velocity, ref.velocity)


@pytest.mark.parametrize(
    "stage,perception,trains",
    [
        ("long_sft", True, {"encoders", "projectors", "type_embed", "frame_embed", "lm"}),
        ("action_sft", True, {"encoders", "projectors", "type_embed", "frame_embed", "lm", "decoder"}),
        ("grpo", True, {"encoders", "projectors", "type_embed", "frame_embed", "lm"}),
        ("grpo", False, {"lm"}),  # grpo.train_perception=false: only the backbone trains
        ("inference", True, set()),
    ],
)
def test_gradients_per_stage(trained, stage, perception, trains):
    pol, batch = trained
    pol.set_stage(stage, train_perception=perception)
    try:
        pol.zero_grad(set_to_none=True)
        if trains:
            out = pol(batch, run_decoder=True)
            (out["loss_cot"] + out["loss_loc"] + out["loss_beh"]).backward()
        got = {n.split(".")[0] for n, p in pol.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
        assert got == trains
        assert {n.split(".")[0] for n in pol.trainable_parameter_names()} == trains
    finally:
        pol.zero_grad(set_to_none=True)
        pol.set_stage("action_sft")


def test_act_reproduces_the_trained_output(trained):
    pol, _ = trained
    out = pol.act(_obs(), INSTR)
    assert isinstance(out, PolicyOutput)
    assert out.raw == TARGET and out.well_formed
    assert out.reasoning == "The chair is ahead, path clear."
    assert set(out.behavior_probs) == set(pol.vocab.names) and sum(out.behavior_probs.values()) == pytest.approx(1.0, abs=1e-5)
    assert out.action.behavior == "locomotion"
    assert {"preprocess", "encode", "prefill", "generate", "decode", "total"} <= set(out.timing_ms)
    pol.action_interface = "parsing"
    try:
        p = pol.act(_obs(), INSTR)
        assert p.action == ACTION and p.behavior_probs == {}
    finally:
        pol.action_interface = "decoder"


def test_stopping_after_the_reasoning_decides_the_same_action_with_fewer_tokens(trained):
    """The decoder reads the reasoning's states only: generation that stops at </think> gives the
    same reasoning, action and behavior probabilities as the full output, without the answer."""
    pol, _ = trained
    obs, ins = [_obs(0), _obs(1), _obs(2)], [INSTR] * 3
    full = pol.act_batch(obs, ins)
    short = pol.act_batch(obs, ins, write_answer=False)
    for f, s in zip(full, short):
        assert f.raw == TARGET and f.answer  # the fixture writes the whole record
        assert s.raw == TARGET[: TARGET.index("</think>") + len("</think>")]
        assert s.reasoning == f.reasoning and s.answer == "" and s.well_formed
        assert s.action == f.action and s.behavior_probs == f.behavior_probs
    pol.action_interface = "parsing"
    try:
        with pytest.raises(ValueError, match="write_answer=False needs the decoder"):
            pol.act_batch(obs, ins, write_answer=False)
    finally:
        pol.action_interface = "decoder"


def test_generation_states_equal_teacher_forcing(trained):
    """No second pass: states kept while generating = the teacher-forced states."""
    pol, batch = trained
    prompt = pol.processor.collate([pol.processor.encode(_obs(), INSTR)], padding_side="left")
    g = pol.generate(prompt)
    assert g.finished.all() and g.texts[0] == TARGET
    assert g.sequences[0, -1] == pol.stop.single  # stopped at </answer>
    with torch.no_grad():
        tf = pol(batch, run_decoder=False)
    n_prompt = prompt["input_ids"].shape[1]
    T = g.sequences.shape[1]
    ref_h = tf["hidden"][0, n_prompt : n_prompt + T - 1]  # states at generated tokens but the last
    torch.testing.assert_close(g.hidden[0, : T - 1], ref_h, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(g.obs_hidden[0], tf["hidden"][0][batch["token_type"][0] > 0], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(g.token_logprobs[0], tf["token_logprobs"][0, n_prompt : n_prompt + T], atol=1e-4, rtol=1e-4)
    assert torch.equal(g.reasoning_mask[0], batch["reasoning_mask"][0, n_prompt : n_prompt + T])
    dec_g = pol.decode_actions(g)
    dec_tf = pol.decoder(*pol.decoder_inputs(tf["hidden"], batch))
    torch.testing.assert_close(dec_g.velocity, dec_tf.velocity, atol=1e-4, rtol=1e-4)


def test_fast_path_matches_huggingface_and_batching(trained):
    pol, _ = trained
    p = pol.processor
    exs = [p.encode(_obs(i), ins) for i, ins in enumerate([INSTR, "Go.", "Walk to the table near the kitchen door, slowly."])]
    batch = p.collate(exs, padding_side="left")
    with torch.no_grad():
        emb = pol.embed_inputs(batch)
        kw = dict(max_new_tokens=20, stop=pol.stop)
        fast = gen_fn(pol.lm, pol.tokenizer, emb, batch["attention_mask"], batch["token_type"] > 0, use_fast_path=True, **kw)
        hf = gen_fn(pol.lm, pol.tokenizer, emb, batch["attention_mask"], batch["token_type"] > 0, use_fast_path=False, **kw)
    assert torch.equal(fast.sequences, hf.sequences)
    torch.testing.assert_close(fast.hidden, hf.hidden, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(fast.token_logprobs, hf.token_logprobs, atol=1e-4, rtol=1e-4)
    # left-padded batch = each row alone
    for i, ex in enumerate(exs):
        single = pol.generate(p.collate([ex], padding_side="left"), max_new_tokens=20)
        n = int(single.token_mask[0].sum())
        assert single.sequences[0, :n].tolist() == fast.sequences[i, :n].tolist()
        torch.testing.assert_close(single.hidden[0, : n - 1], fast.hidden[i, : n - 1], atol=1e-4, rtol=1e-4)
    outs = pol.act_batch([_obs(0), _obs(1)], [INSTR, "Go."])
    assert len(outs) == 2 and outs[0].raw == TARGET


def test_sampling_is_seeded_and_logprobs_are_the_models(trained):
    pol, _ = trained
    prompt = pol.processor.collate([pol.processor.encode(_obs(), INSTR)] * 4, padding_side="left")
    g1 = pol.generate(prompt, sample=True, temperature=1.5, top_p=0.95, generator=torch.Generator().manual_seed(3), max_new_tokens=30)
    g2 = pol.generate(prompt, sample=True, temperature=1.5, top_p=0.95, generator=torch.Generator().manual_seed(3), max_new_tokens=30)
    assert torch.equal(g1.sequences, g2.sequences)
    # teacher-force the sampled rows: per-token log-probs agree (what GRPO's ratio needs)
    p = pol.processor
    for b in range(4):
        n = int(g1.token_mask[b].sum())
        ex = p.with_completion(p.encode(_obs(), INSTR), g1.sequences[b, :n], g1.reasoning_mask[b, :n])
        with torch.no_grad():
            tf = pol(p.collate([ex]), run_decoder=False)
        torch.testing.assert_close(tf["token_logprobs"][0, -n:], g1.token_logprobs[b, :n], atol=1e-4, rtol=1e-4)


def test_history_format_nav_writes_only_the_executed_commands():
    from mobilevla.config import load_config
    from mobilevla.model import MobileVLAPolicy

    hist = [{"step": 3, "pose": [1.0, 2.0, 0.1], "action": {"velocity": [0.5, 0.0, 0.0], "behavior": "locomotion"}, "nav_action": "move forward 20 cm"},
            {"step": 4, "pose": [1.2, 2.0, 0.1], "action": {"velocity": [0.0, 0.0, 0.8], "behavior": "locomotion"}}]
    cfg = load_config("tiny", overrides=["model.hidden_size=32", "model.num_layers=1", "model.num_heads=2", "model.intermediate_size=64",
                                         "model.vocab_size=300", "model.history_format=nav"])
    proc = MobileVLAPolicy.build(cfg).processor
    assert proc.history_text(hist) == "History: move forward 20 cm; locomotion (0.00, 0.00, 0.80)\n"
    proc.cfg.history_format = "nav_step"  # + the index of the step being decided (the last entry's + 1)
    assert proc.history_text(hist) == "History (step 5): move forward 20 cm; locomotion (0.00, 0.00, 0.80)\n"
    assert proc.history_text([{k: v for k, v in hist[0].items() if k != "step"}]) == "History: move forward 20 cm\n"
    assert proc.history_text(None) == ""
    # nav_step_part: + the sentence the last step was carrying out (its entry's part)
    parted = [dict(hist[0], part="walk past the sofa."), dict(hist[1], part="turn left at the lamp.")]
    assert proc.history_text(parted) == "History (step 5): move forward 20 cm; locomotion (0.00, 0.00, 0.80)\n"
    proc.cfg.history_format = "nav_step_part"
    assert proc.history_text(parted) == "History (step 5; now: turn left at the lamp.): move forward 20 cm; locomotion (0.00, 0.00, 0.80)\n"
    assert proc.history_text(hist) == "History (step 5): move forward 20 cm; locomotion (0.00, 0.00, 0.80)\n"
    proc.cfg.history_format = "json"
    assert proc.history_text(hist).startswith('History: [{"step":3,"pose":[1.0,2.0,0.1]')
    assert proc.history_text(parted) == proc.history_text(hist)  # the authors' pairs have no part
    cfg.model.history_format = "yaml"
    with pytest.raises(ValueError, match="history_format"):
        MobileVLAPolicy.build(cfg)


def test_prompt_layout_puts_the_instruction_just_before_the_reasoning():
    """instruction_last (the default): mode, history, instruction, so the goal of the
    instruction is the same few tokens from the reasoning at every step; a history that does not
    fit is cut from its oldest end and the instruction is kept whole. history_last is the older
    layout (mode, instruction, history)."""
    from mobilevla.config import load_config
    from mobilevla.model import MobileVLAPolicy

    hist = [{"step": k, "pose": [0.1 * k, 0.0, 0.0], "action": {"velocity": [0.9, 0.0, 0.0], "behavior": "locomotion"},
             "nav_action": f"move forward {20 + k} cm"} for k in range(12)]
    cfg = load_config("tiny", overrides=["model.hidden_size=32", "model.num_layers=1", "model.num_heads=2", "model.intermediate_size=64",
                                         "model.vocab_size=300", "model.history_format=nav_step", "model.max_seq_len=1024"])
    pol = MobileVLAPolicy.build(cfg)
    proc = pol.processor
    instr = "Walk past the red sofa. Stop next to the white toilet."

    def prompt_of(history, **kw):
        ex = proc.encode(_obs(), instr, history, **kw)
        return proc.tok.decode(ex["input_ids"][proc.num_obs_tokens + 1 : ex["prompt_len"]].tolist())

    assert cfg.model.prompt_layout == "instruction_last"
    text = prompt_of(hist)
    assert text.startswith("Mode: step\nHistory (step 12): move forward 20 cm; ")
    assert text.endswith("move forward 31 cm\nInstruction: " + instr + "\n")
    assert prompt_of(None) == "Mode: step\nInstruction: " + instr + "\n"
    # too long for max_seq_len: the oldest commands go, the instruction stays whole
    cfg.model.max_seq_len = proc.num_obs_tokens + 1 + len(proc._ids("Mode: step\nInstruction: " + instr + "\n")) + 30
    short = prompt_of(hist)
    assert short.endswith("move forward 31 cm\nInstruction: " + instr + "\n") and "move forward 20 cm;" not in short
    cfg.model.max_seq_len = 1024
    cfg.model.prompt_layout = "history_last"
    assert prompt_of(hist).startswith("Mode: step\nInstruction: " + instr + "\nHistory (step 12): ")
    cfg.model.prompt_layout = "instruction_first"
    with pytest.raises(ValueError, match="prompt_layout"):
        MobileVLAPolicy.build(cfg)


def test_a_checkpoint_saved_before_prompt_layout_loads_with_the_older_order(tmp_path):
    """config.yaml files written before model.prompt_layout existed have no such field: those
    models were trained with the history last, and must be prompted that way."""
    from mobilevla.config import load_config
    from mobilevla.model import MobileVLAPolicy

    cfg = load_config("tiny", overrides=["model.hidden_size=32", "model.num_layers=1", "model.num_heads=2", "model.intermediate_size=64",
                                         "model.vocab_size=300"])
    MobileVLAPolicy.build(cfg).save_pretrained(tmp_path / "new")
    assert MobileVLAPolicy.from_pretrained(tmp_path / "new").cfg.model.prompt_layout == "instruction_last"
    text = (tmp_path / "new" / "config.yaml").read_text(encoding="utf-8")
    assert "prompt_layout: instruction_last" in text
    (tmp_path / "new" / "config.yaml").write_text("\n".join(l for l in text.splitlines() if "prompt_layout" not in l) + "\n", encoding="utf-8")
    old = MobileVLAPolicy.from_pretrained(tmp_path / "new")
    assert old.cfg.model.prompt_layout == "history_last"
    assert old.processor.prompt_text("Go to the door.", None) == "Mode: step\nInstruction: Go to the door.\n"


def test_history_behaviors_tell_a_carrying_g1_from_one_walking_to_the_object(tmp_path):
    """On the G1 expert's own pick-and-place trajectory (the real simulator, no rendering) a
    late transport step and an early walking step have the same nav history, as far as the
    commands go; ``model.history_behaviors`` names the behavior and tells them apart."""
    from mobilevla.config import load_config
    from mobilevla.data.plan_expert import record_plan_trajectory
    from mobilevla.data.simsource import family_episodes
    from mobilevla.history import trajectory_history
    from mobilevla.model import MobileVLAPolicy
    from mobilevla.tasks.suites import make_env

    ep = next(e for e in family_episodes("g1", 12) if e.meta["task"] == "pick_place")
    env = make_env("g1", 32)
    try:
        t = record_plan_trajectory(env, ep, tmp_path / ep.episode_id)
    finally:
        env.close()
    beh = [s.action.behavior for s in t.steps]
    first_transport = beh.index("transport")
    fwd = ["move forward 25 cm"] * 4

    def four_forward(i):
        return [s.nav_action for s in t.steps[i - 4:i]] == fwd

    walking = next(i for i in range(4, first_transport) if four_forward(i))  # walking to the object
    carrying = next(i for i in range(first_transport + 4, len(beh)) if four_forward(i) and beh[i - 4:i] == ["transport"] * 4)
    cfg = load_config("tiny", overrides=["model.hidden_size=32", "model.num_layers=1", "model.num_heads=2", "model.intermediate_size=64",
                                         "model.vocab_size=300", "model.history_format=nav"])
    proc = MobileVLAPolicy.build(cfg).processor
    h_walk, h_carry = trajectory_history(t.steps, walking, 4), trajectory_history(t.steps, carrying, 4)
    assert proc.history_text(h_walk) == proc.history_text(h_carry)  # the commands alone do not show the held object
    proc.cfg.history_behaviors = True
    assert proc.history_text(h_walk) != proc.history_text(h_carry)
    assert proc.history_text(h_carry).count("transport: ") == 4 and "transport" not in proc.history_text(h_walk)
    after_lift = proc.history_text(trajectory_history(t.steps, first_transport, 4))
    assert "lift: " in after_lift and "grasp: " in after_lift

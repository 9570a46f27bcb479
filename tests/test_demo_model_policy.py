"""The checkpoint policy adapter of the evaluation runner (a tiny random-init checkpoint)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from mobilevla.eval.model_policy import CheckpointPolicy, episode_instruction, history_entry, nav_text, read_traces
from mobilevla.types import Observation, Pose2D, PolicyOutput, TaskAction


def test_nav_text():
    assert nav_text(TaskAction.stop()) == "stop"
    assert nav_text(TaskAction(0.9, 0.0, 0.1, "locomotion")) == "move forward 25 cm"
    assert nav_text(TaskAction(0.0, 0.0, 1.6, "locomotion")) == "turn left 15 degrees"
    assert nav_text(TaskAction(0.1, 0.0, -1.6, "locomotion")) == "turn right 15 degrees"
    assert nav_text(TaskAction(0.0, 0.0, 0.0, "locomotion")) is None
    assert nav_text(TaskAction(0.0, 0.0, 0.0, "crawl")) is None


def test_history_entry_matches_the_data_engine():
    from mobilevla.data.requests import _history
    from mobilevla.trajectory import StepLabel

    a = TaskAction(0.8912, 0.0, -0.2614, "locomotion")
    step = StepLabel(step_index=3, pose=Pose2D(1.2345, -0.5, 0.7071), action=a, nav_action="move forward 25 cm")
    traj = SimpleNamespace(steps=[step, step])
    assert history_entry(3, [1.2345, -0.5, 0.7071], a, "move forward 25 cm") == _history(traj, 1, 4)[0]
    part = "turn left at the lamp."
    assert history_entry(3, [1.2345, -0.5, 0.7071], a, "move forward 25 cm", part) == _history(traj, 1, 4, lambda s: part)[0]


def test_episode_instruction():
    assert episode_instruction(SimpleNamespace(instruction="Go.")) == "Go."
    assert episode_instruction(SimpleNamespace(spec=SimpleNamespace(instruction="Walk."))) == "Walk."


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    from mobilevla.config import load_config
    from mobilevla.experiments.presets import DEMO_MODEL
    from mobilevla.model import MobileVLAPolicy

    cfg = load_config("tiny", overrides=[*DEMO_MODEL, "model.max_new_tokens=8"])
    pol = MobileVLAPolicy.build(cfg, corpus=["<think>go to the sofa</think><answer>move forward 25 cm</answer>"] * 20)
    return pol.save_pretrained(tmp_path_factory.mktemp("ck") / "final")


def _obs(k: int) -> Observation:
    rgb = np.full((1, 32, 32, 3), k * 10, np.uint8)
    return Observation(rgb=rgb, depth=np.ones((1, 32, 32), np.float32), points=np.zeros((64, 6), np.float32), pose=Pose2D(k, 0, 0))


@pytest.mark.slow
@pytest.mark.parametrize("iface", ["decoder", "parsing"])
def test_checkpoint_policy_act_history_and_trace(tiny_ckpt, tmp_path, iface):
    pol = CheckpointPolicy(seed=0, checkpoint=str(tiny_ckpt), action_interface=iface, trace_dir=str(tmp_path), save_frames=True,
                           history_steps=2)
    ep = SimpleNamespace(episode_id="r2r-1", instruction="Walk to the sofa.")
    pol.reset(ep)
    for k in range(3):
        out = pol.act(_obs(k), {"pose": Pose2D(k, 0.0, 0.1), "episode_id": "r2r-1"})
        assert isinstance(out, PolicyOutput) and out.action.is_finite()
    assert len(pol.history) == 3 and pol.history[-1]["step"] == 2 and pol.history[0]["pose"] == [0.0, 0.0, 0.1]
    assert len(pol.frames) == pol.model.cfg.model.rgb_frames
    rows = read_traces(tmp_path)["r2r-1"]
    assert [r["step"] for r in rows] == [0, 1, 2] and rows[0]["instruction"] == "Walk to the sofa."
    assert (tmp_path / rows[0]["frame"]).exists() and "total" in rows[0]["timing_ms"]
    if iface == "parsing":
        assert rows[0]["behavior_probs"] == {}
    # a restarted episode rewrites its trace
    pol.reset(ep)
    pol.act(_obs(0), {"pose": Pose2D(0, 0, 0), "episode_id": "r2r-1"})
    assert len(read_traces(tmp_path)["r2r-1"]) == 1


def test_the_policy_s_own_sentence_goes_into_its_next_prompt(tiny_ckpt):
    """The sentence a decision's rationale names ("Now: ...") is its history entry's part, and
    with model.history_format=nav_step_part the next prompt shows it, as the training records do."""
    pol = CheckpointPolicy(seed=0, checkpoint=str(tiny_ckpt), history_steps=2)
    pol.reset(SimpleNamespace(episode_id="r2r-1", instruction="Turn left at the lamp. Stop next to the sofa."))
    go = TaskAction(0.0, 0.0, 1.6, "locomotion")
    info = {"pose": Pose2D(0.0, 0.0, 0.0), "episode_id": "r2r-1"}
    pol.prepare(_obs(0), info)
    pol.finish(PolicyOutput("Now: turn left at the lamp. So I turn left on the spot.", "", go), _obs(0), info)
    pol.finish(PolicyOutput("I turn left.", "", go), _obs(1), info)  # no sentence named: no part
    assert pol.history[0]["part"] == "turn left at the lamp." and "part" not in pol.history[1]
    _, _, hist = pol.prepare(_obs(1), info)
    proc = pol.model.processor
    proc.cfg.history_format = "nav_step_part"
    try:
        assert proc.history_text(hist[:1]).startswith("History (step 1; now: turn left at the lamp.): turn left")
    finally:
        proc.cfg.history_format = "nav_step"


@pytest.mark.slow
def test_act_batch_keeps_episodes_apart(tiny_ckpt):
    pol = CheckpointPolicy(seed=0, checkpoint=str(tiny_ckpt))
    for eid in ("a", "b"):
        pol.reset(SimpleNamespace(episode_id=eid, instruction=f"go {eid}"))
    outs = pol.act_batch([_obs(1), _obs(2)], [{"episode_id": "a", "pose": Pose2D(1, 0, 0)}, {"episode_id": "b", "pose": Pose2D(2, 0, 0)}])
    assert len(outs) == 2
    outs = pol.act_batch([_obs(3)], [{"episode_id": "b", "pose": Pose2D(3, 0, 0)}])
    assert len(pol.lanes["a"].history) == 1 and len(pol.lanes["b"].history) == 2
    assert pol.lanes["b"].history[-1]["pose"] == [3.0, 0.0, 0.0]


def test_registered_and_bad_options(tiny_ckpt):
    from mobilevla.eval.baselines import POLICIES

    assert POLICIES["checkpoint"] is CheckpointPolicy
    with pytest.raises(ValueError):
        CheckpointPolicy(seed=0)
    with pytest.raises(ValueError, match="action_interface"):
        CheckpointPolicy(seed=0, checkpoint=str(tiny_ckpt) + "-x", action_interface="bogus")


def test_history_commands_are_the_executed_motion_like_the_expert_labels(tiny_ckpt):
    """The data engine's histories hold the motion each step produced (the expert's labels,
    ``executed_nav_command``: "move forward 20 cm" at the expert's speed); the evaluated
    policy's history must be written the same way, not as the nominal command of its action
    (which would always read "move forward 25 cm" / "turn left 15 degrees", strings the
    model never saw in training)."""
    from mobilevla.types import executed_nav_command

    pol = CheckpointPolicy(seed=0, checkpoint=str(tiny_ckpt), history_steps=4)
    pol.reset(SimpleNamespace(episode_id="e", instruction="go"))
    poses = [Pose2D(0.0, 0.0, 0.0), Pose2D(0.2, 0.0, 0.0), Pose2D(0.2, 0.0, 0.4), Pose2D(0.2, 0.0, 0.4)]
    for p in poses:
        obs, _, hist = pol.prepare(_obs(0), {"pose": p, "episode_id": "e"})
        out = PolicyOutput("r", "a", TaskAction(0.8, 0.0, 0.0, "locomotion"), "", {}, {}, True)
        pol.finish(out, obs, {"pose": p})
    # the last step's motion is not known yet: its entry keeps the nominal command
    assert [h["nav_action"] for h in pol.history] == ["move forward 20 cm", "turn left 25 degrees", "stop", "move forward 25 cm"]
    assert pol.history[1]["nav_action"] == executed_nav_command(poses[1], poses[2]).text()
    text = pol.model.processor.history_text(hist)
    assert "move forward 20 cm; turn left 25 degrees" in text
    # no pose (a robot without odometry): the nominal command stays
    pol.reset(SimpleNamespace(episode_id="e", instruction="go"))
    blind = Observation(rgb=_obs(0).rgb, depth=_obs(0).depth, points=_obs(0).points)  # no pose
    for _ in range(2):
        obs, _, _ = pol.prepare(blind, {"episode_id": "e"})
        pol.finish(PolicyOutput("r", "a", TaskAction(0.8, 0.0, 0.0, "locomotion"), "", {}, {}, True), obs, {})
    assert [h["nav_action"] for h in pol.history] == ["move forward 25 cm"] * 2

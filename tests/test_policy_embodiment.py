"""The policy acts with its embodiment's behaviors only: a Go2 never gets a G1-only behavior
(reach, grasp, lift, transport, place) and a G1 never crawls, from the decoder's head (masked
logits) and from the parsing interface, with the robot named by the caller, by the
observation, or (closed loop) by the evaluated episode."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from conftest import overfit
from mobilevla.config import load_config
from mobilevla.experiments.presets import DEMO_MODEL
from mobilevla.model import MobileVLAPolicy
from mobilevla.sim.robots import ROBOTS
from mobilevla.types import Observation, TaskAction

GO2, G1 = set(ROBOTS["go2"].skills), set(ROBOTS["g1"].skills)
INSTR = "Pick up the red ball."


def _obs(seed=0, size=32, **kw):
    r = np.random.default_rng(seed)
    return Observation(rgb=r.integers(0, 255, (1, size, size, 3), dtype=np.uint8),
                       depth=(r.random((1, size, size)) * 5).astype(np.float32),
                       points=r.normal(size=(256, 3)).astype(np.float32), **kw)


def _tiny(**over):
    torch.manual_seed(0)
    cfg = load_config("tiny", overrides=[*DEMO_MODEL, "model.max_new_tokens=8", "model.image_size=32", *over])
    corpus = ["<think>the ball is ahead, so I walk on</think><answer>move forward 25 cm</answer>"] * 20
    return MobileVLAPolicy.build(cfg, corpus=corpus)


def _force(pol: MobileVLAPolicy, behavior: str) -> MobileVLAPolicy:
    """Push the behavior head's bias far toward ``behavior``: unmasked, it wins every row."""
    dec = pol.decoder
    head, off = (dec.beh_head, 0) if hasattr(dec, "beh_head") else (dec.joint_head, 3)
    with torch.no_grad():
        head[-1].bias[off + pol.vocab.index(behavior)] += 50.0
    return pol


@pytest.fixture(scope="module")
def grasping():
    return _force(_tiny(), "grasp")


def test_the_go2_never_gets_the_forced_g1_behavior(grasping):
    pol = grasping
    obs = _obs()
    assert G1 - GO2 >= {"reach", "grasp", "lift", "place"} and "grasp" in pol.vocab
    assert pol.act(obs, INSTR).action.behavior == "grasp"  # unmasked: the forced behavior
    assert pol.act(obs, INSTR, embodiment="g1").action.behavior == "grasp"
    out = pol.act(obs, INSTR, embodiment="go2")
    assert out.action.behavior in GO2
    assert all(out.behavior_probs[b] == 0.0 for b in G1 - GO2)
    assert sum(out.behavior_probs.values()) == pytest.approx(1.0, abs=1e-5)
    # the same from the observation's own field, row by row in one batched call
    rows = pol.act_batch([_obs(1, extras={"embodiment": "go2"}), _obs(2, extras={"embodiment": "g1"}), _obs(3)], [INSTR] * 3)
    assert rows[0].action.behavior in GO2 and rows[1].action.behavior == "grasp" and rows[2].action.behavior == "grasp"
    with pytest.raises(ValueError, match="'spot'"):
        pol.act(obs, INSTR, embodiment="spot")
    with pytest.raises(ValueError, match="embodiments"):
        pol.act_batch([obs, obs], [INSTR] * 2, embodiments=["go2"])


def test_the_g1_never_crawls():
    pol = _force(_tiny(), "crawl")
    obs = _obs()
    assert pol.act(obs, INSTR).action.behavior == "crawl"
    assert pol.act(obs, INSTR, embodiment="go2").action.behavior == "crawl"
    out = pol.act(obs, INSTR, embodiment="g1")
    assert out.action.behavior in G1 and out.behavior_probs["crawl"] == 0.0


def test_the_parsing_interface_refuses_another_robots_behavior():
    """A policy overfit to answer a grasp step: the G1 grasps, the Go2 does not."""
    target = '<think>The chair is ahead, path clear.</think><answer>{"velocity":[0.2,0.0,0.1],"behavior":"grasp"}</answer>'
    instr = "Approach the chair slowly."
    torch.manual_seed(0)
    small = ["model.hidden_size=64", "model.num_layers=2", "model.num_heads=2", "model.intermediate_size=128",
             "model.vocab_size=2048", "model.rgb_tokens=16", "model.max_new_tokens=64"]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        pol = MobileVLAPolicy.build(load_config("tiny", overrides=small), corpus=[target, instr])
        r = np.random.default_rng(0)
        obs = Observation(rgb=r.integers(0, 255, (3, 80, 80, 3), dtype=np.uint8), depth=(r.random((3, 80, 80)) * 5).astype(np.float32),
                          points=r.normal(size=(700, 3)).astype(np.float32))
        batch = pol.processor.collate([pol.processor.encode(obs, instr, target=target, action=TaskAction(0.2, 0.0, 0.1, "grasp"))])
        overfit(pol, batch, 160)
        pol.action_interface = "parsing"
        free = pol.act(obs, instr)
        assert free.answer == '{"velocity":[0.2,0.0,0.1],"behavior":"grasp"}' and free.action == TaskAction(0.2, 0.0, 0.1, "grasp")
        assert pol.act(obs, instr, embodiment="g1").action == free.action
        go2 = pol.act(obs, instr, embodiment="go2")
        assert go2.answer == free.answer and go2.action == TaskAction.stop()
    finally:
        torch.set_num_threads(threads)


def test_closed_loop_evaluation_passes_the_episodes_robot(grasping, tmp_path):
    from mobilevla.eval.model_policy import run_checkpoint
    from mobilevla.tasks.suites import build_episodes

    ck = grasping.save_pretrained(tmp_path / "ck" / "final")
    behaviors = {}
    for suite in ("quard", "g1"):
        eps = build_episodes(suite, "val_unseen", 1)[:2]
        run_checkpoint(ck, suite=suite, out=tmp_path / suite, episodes=eps, max_steps=2, image_size=32, batch=2, save_frames=False)
        recs = [json.loads(line) for line in (tmp_path / suite / "episodes.jsonl").read_text().splitlines()]
        assert len(recs) == 2
        behaviors[suite] = {a["behavior"] for r in recs for a in r["actions"]}
    assert behaviors["quard"] and behaviors["quard"] <= GO2  # the Go2 episodes: never the forced grasp
    assert "grasp" in behaviors["g1"]  # the G1 episodes: the robot has it, the policy outputs it

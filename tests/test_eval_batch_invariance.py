"""Lockstep evaluation is a scheduling detail: a fixed checkpoint played on the same episodes
at batch 1, 16 and 32 takes identical actions (greedy decoding, real MuJoCo episodes)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mobilevla.types import Observation, Pose2D


@pytest.fixture(scope="module")
def ckpt(lockstep_ckpt):
    return lockstep_ckpt


def test_a_row_decides_the_same_alone_and_among_others(ckpt):
    from mobilevla.model import MobileVLAPolicy

    pol = MobileVLAPolicy.from_pretrained(ckpt)
    rng = np.random.default_rng(0)
    obs = [Observation(rgb=rng.integers(0, 255, (2, 32, 32, 3), dtype=np.uint8), depth=rng.random((2, 32, 32)).astype(np.float32),
                       points=rng.random((128, 6)).astype(np.float32), pose=Pose2D(0, 0, 0)) for _ in range(20)]
    ins = ["walk to the red sofa and stop"] * 10 + ["go past the table, turn left into the kitchen and stop by the white fridge"] * 10
    together = pol.act_batch(obs, ins)
    alone = [pol.act(o, i) for o, i in zip(obs, ins)]
    for a, b in zip(together, alone):
        assert a.raw == b.raw and a.action == b.action and a.behavior_probs == b.behavior_probs


@pytest.mark.slow
def test_closed_loop_actions_do_not_depend_on_the_lockstep_batch(ckpt, tmp_path):
    from mobilevla.experiments.episodes import tiny_vln_episodes
    from mobilevla.experiments.presets import PRESETS
    from mobilevla.eval.model_policy import run_checkpoint

    eps = tiny_vln_episodes("r2r", "val_unseen", 34, PRESETS["smoke"])
    actions = {}
    for batch in (1, 16, 32):
        out = tmp_path / f"b{batch}"
        run_checkpoint(ckpt, out=out, episodes=eps, batch=batch, max_steps=2, image_size=32, trace=False)
        rows = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
        actions[batch] = {r["episode_id"]: r["actions"] for r in rows}
    assert len(actions[1]) == 34
    assert sum(len(a) for a in actions[1].values()) > 34  # most episodes take more than one step
    assert actions[16] == actions[1]
    assert actions[32] == actions[1]

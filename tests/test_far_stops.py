"""scripts/far_stops.py on real evaluation logs: the oracle plays R2R-style validation episodes and
its final poses (beside the goal landmark) and start poses (5-9 m from the goal) are relabelled
as stops far from the goal with a reasoning that claims the goal, names another category, or
says the goal is not in view; the script must tell them apart from the regenerated scenes."""

from __future__ import annotations

import collections
import json
import math
import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
N = 3


def test_far_stops_tells_real_goal_views_from_hallucinated_ones(tmp_path, monkeypatch):
    from mobilevla.demo import PRESETS, tiny_vln_episodes
    from mobilevla.eval.runner import RunConfig, run_suite
    from mobilevla.io import read_jsonl_values
    from mobilevla.sim.scenes import generate_scene

    monkeypatch.syspath_prepend(str(ROOT / "scripts"))
    from far_stops import main

    os.environ.setdefault("MUJOCO_GL", "egl")
    p = PRESETS["quick"]
    eps = tiny_vln_episodes("r2r", "val_unseen", N, p)
    run_suite(RunConfig(policy="oracle", suite="r2r", split="val_unseen", out=str(tmp_path / "oracle"), image_size=32),
              episodes=eps)
    oracle = read_jsonl_values(tmp_path / "oracle" / "episodes.jsonl")
    assert all(r["success"] for r in oracle)

    recs, expected = [], collections.Counter()
    for r, ep in zip(oracle, eps):
        scene = generate_scene(ep.spec.scene_seed, options=ep.spec.scene_options)
        goal = next(o for o in scene.objects if o.object_id == ep.spec.params["goal_landmark"])
        other = next(o for o in scene.objects if o.category != goal.category)
        text = goal.category.replace("_", " ")
        far = {**r, "success": False, "stopped": True, "geodesic_distances": [*r["geodesic_distances"][:-1], 4.0]}
        # at the oracle's stop, the goal landmark is right there
        recs.append({**far, "reasoning": [f"The goal is in sight: the {goal.color} {text}, 1.2 m straight ahead. I stop."]})
        # at the start pose: the goal category is near only if another instance stands within 3.5 m
        start = r["positions"][0]
        sx, sy = start[0], -start[2]
        near = [o for o in scene.objects if math.hypot(o.position[0] - sx, o.position[1] - sy) <= 3.5]
        assert goal not in near  # every episode's goal is 5-9 m away
        recs.append({**far, "positions": [start], "reasoning": [f"The goal is in view: the {goal.color} {text}, 1.1 m ahead. I stop."]})
        start_class = "other_instance_near" if any(o.category == goal.category for o in near) else "hallucinated"
        recs.append({**far, "reasoning": [f"The goal is in sight: the {other.color} {other.category.replace('_', ' ')}, 1.2 m ahead."]})
        recs.append({**far, "reasoning": ["The goal is not in view yet. I stop."]})
        expected[start_class] += 1
    recs.append({**oracle[0]})  # a success is not a far stop
    run = tmp_path / "relabelled"
    run.mkdir()
    (run / "episodes.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))

    assert main([str(run), "--out", str(tmp_path / "out.json")]) == 0
    got = json.loads((tmp_path / "out.json").read_text())[str(run)]
    assert got["episodes"] == 4 * N + 1 and got["stops_far"] == 4 * N
    assert got["goal_itself_near"] == N
    assert got["claims_other_category"] == N and got["claims_not_in_view"] == N
    for k, v in expected.items():
        assert got[k] == v
    assert sum(got["nearest_at_hallucinated"].values()) == got.get("hallucinated", 0)

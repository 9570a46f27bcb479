"""scripts/seed_study.py's table of how episodes ended, on real evaluation logs: the runner plays
forward-only and the oracle on R2R-style validation episodes; the table's counts are checked
against each episode's own log (stopped, distances to the goal, success)."""

from __future__ import annotations

import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_failure_table_counts_every_episode_once_by_how_it_ended(tmp_path, monkeypatch):
    from mobilevla.demo import PRESETS, tiny_vln_episodes
    from mobilevla.eval.runner import RunConfig, run_suite
    from mobilevla.io import read_jsonl_values

    monkeypatch.syspath_prepend(str(ROOT / "scripts"))
    from seed_study import failure_table

    os.environ.setdefault("MUJOCO_GL", "egl")
    p = PRESETS["smoke"]
    eps = tiny_vln_episodes("r2r", "val_unseen", 4, p)
    for b in ("forward", "oracle"):
        run_suite(RunConfig(policy=b, suite="r2r", split="val_unseen", out=str(tmp_path / f"{b}-val_unseen"), image_size=p.image_size),
                  episodes=eps)
    summary: dict = {}
    md = failure_table(tmp_path, "val_unseen", ["oracle", "forward"], summary)
    counts = summary["endings"]["val_unseen"]
    assert counts["oracle"] == {"success": 4, "stop_far": 0, "passed_no_stop": 0, "blocked": 0, "timeout": 0}
    recs = read_jsonl_values(tmp_path / "forward-val_unseen" / "episodes.jsonl")
    fwd = counts["forward"]
    assert sum(fwd.values()) == len(recs) == 4
    assert fwd["success"] == sum(bool(r["success"]) for r in recs)
    assert fwd["stop_far"] == sum(bool(r["stopped"]) and not r["success"] for r in recs)
    never_near = [r for r in recs if not r["stopped"] and min(r["geodesic_distances"]) >= 3.0]
    assert fwd["blocked"] + fwd["timeout"] == len(never_near)
    assert fwd["passed_no_stop"] == sum(not r["stopped"] and min(r["geodesic_distances"]) < 3.0 for r in recs)
    assert any(line.startswith("| forward | ") for line in md) and "never stopped" in md[2]

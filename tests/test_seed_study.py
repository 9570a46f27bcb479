"""scripts/seed_study.py's table of how episodes ended, on real evaluation logs: the runner plays
random, forward-only and the oracle on R2R-style validation episodes; the table's counts are
checked against each episode's own log (stopped, distances to the goal, collisions, success).
The oracle's log with its final stop removed stands in for a policy that reaches the goal and
never stops."""

from __future__ import annotations

import json
import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
N = 12


def test_failure_table_counts_every_episode_once_by_how_it_ended(tmp_path, monkeypatch):
    from mobilevla.demo import PRESETS, tiny_vln_episodes
    from mobilevla.eval.metrics import SUCCESS_DISTANCE_M
    from mobilevla.eval.runner import RunConfig, run_suite
    from mobilevla.io import read_jsonl_values

    monkeypatch.syspath_prepend(str(ROOT / "scripts"))
    from seed_study import failure_table

    os.environ.setdefault("MUJOCO_GL", "egl")
    p = PRESETS["smoke"]
    eps = tiny_vln_episodes("r2r", "val_unseen", N, p)
    for b in ("random", "forward", "oracle"):
        run_suite(RunConfig(policy=b, suite="r2r", split="val_unseen", out=str(tmp_path / f"{b}-val_unseen"), image_size=p.image_size),
                  episodes=eps)
    no_stop = tmp_path / "nostop-val_unseen"
    no_stop.mkdir()
    oracle = read_jsonl_values(tmp_path / "oracle-val_unseen" / "episodes.jsonl")
    (no_stop / "episodes.jsonl").write_text("".join(json.dumps({**r, "stopped": False, "success": False}) + "\n" for r in oracle))

    summary: dict = {}
    md = failure_table(tmp_path, "val_unseen", ["oracle", "nostop", "forward", "random"], summary)
    counts = summary["endings"]["val_unseen"]
    assert counts["oracle"] == {"success": N, "stop_far": 0, "passed_no_stop": 0, "blocked": 0, "timeout": 0}
    assert counts["nostop"] == {"success": 0, "stop_far": 0, "passed_no_stop": N, "blocked": 0, "timeout": 0}
    for name in ("forward", "random"):
        recs = read_jsonl_values(tmp_path / f"{name}-val_unseen" / "episodes.jsonl")
        c = counts[name]
        assert sum(c.values()) == len(recs) == N
        assert c["success"] == sum(bool(r["success"]) for r in recs)
        assert c["stop_far"] == sum(bool(r["stopped"]) and not r["success"] for r in recs)
        never_near = [r for r in recs if not r["stopped"] and min(r["geodesic_distances"]) >= SUCCESS_DISTANCE_M]
        assert c["blocked"] + c["timeout"] == len(never_near)
        assert c["blocked"] == sum(r["collisions"] >= 0.5 * r["steps"] for r in never_near)
        assert c["passed_no_stop"] == sum(not r["stopped"] and min(r["geodesic_distances"]) < SUCCESS_DISTANCE_M for r in recs)
    assert counts["random"]["blocked"] > 0  # these episodes exercise the collision branch
    assert any(line.startswith("| random | ") for line in md) and "never stopped" in md[2]


def test_studies_started_together_on_one_folder_play_each_baseline_once(tmp_path):
    """One study process per training seed, all into one --out: the baselines are played by one
    of them, not by all at once into the same logs."""
    import subprocess
    import sys

    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    cmd = [sys.executable, str(ROOT / "scripts" / "seed_study.py"), "--split", "val_unseen", "--episodes", "3", "--fit", "0",
           "--out", str(tmp_path)]
    procs = [subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    for pr in procs:
        _, err = pr.communicate(timeout=600)
        assert pr.returncode == 0, err[-2000:]
    for b in ("forward", "random", "oracle"):
        ids = [json.loads(line)["episode_id"] for line in (tmp_path / f"{b}-val_unseen" / "episodes.jsonl").read_text().splitlines()]
        assert sorted(ids) == ["r2r-1", "r2r-2", "r2r-3"], (b, ids)


def test_a_study_plays_its_runs_by_parsing_when_asked(tmp_path):
    """--action-interface parsing: the run's rows act on the parsed answer text, recorded in the
    row's metrics, beside a decoder row of the same checkpoint in the same folder."""
    import subprocess
    import sys

    from mobilevla.deploy.testing import build_tiny_checkpoint

    run = tmp_path / "tiny"
    run.mkdir()
    (run / "CHECKPOINT").write_text(str(build_tiny_checkpoint(tmp_path / "policy")))
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    base = [sys.executable, str(ROOT / "scripts" / "seed_study.py"), "--runs", str(run), "--split", "val_unseen",
            "--episodes", "2", "--fit", "0", "--batch", "2", "--no-summary", "--out", str(tmp_path / "out")]
    for extra in (["--action-interface", "parsing", "--tag=-parse"], []):
        r = subprocess.run(base + extra, env=env, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-2000:]
    parsed = json.loads((tmp_path / "out" / "tiny-parse-val_unseen" / "metrics.json").read_text())
    decoded = json.loads((tmp_path / "out" / "tiny-val_unseen" / "metrics.json").read_text())
    assert parsed["action_interface"] == "parsing" and decoded["action_interface"] == "decoder"
    assert parsed["episodes"] == decoded["episodes"] == 2

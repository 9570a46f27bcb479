"""scripts/g1_study.py on real G1 evaluation logs: the runner plays the oracle, forward-only and
random on one test trial per scenario and task. The script's rates, failure counts and pooled
paired counts are checked against the logs themselves, and bad input is refused by name."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    from mobilevla.eval.runner import RunConfig, run_suite
    from mobilevla.tasks.suites import build_episodes

    os.environ.setdefault("MUJOCO_GL", "egl")
    ev = tmp_path_factory.mktemp("g1")
    eps = build_episodes("g1", "test", 1)
    for b in ("oracle", "forward", "random"):
        run_suite(RunConfig(policy=b, suite="g1", split="test", out=str(ev / b), seed=0, image_size=32), episodes=eps)
    return ev


def _study(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "g1_study.py"), *args], capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": str(ROOT / "src")})


def _rows(run: Path) -> dict[str, dict]:
    return {r["episode_id"]: r for r in map(json.loads, (run / "episodes.jsonl").read_text().splitlines())}


def test_g1_study_counts_what_the_logs_hold(tmp_path, logs):
    out = tmp_path / "summary.json"
    res = _study("--runs", str(logs / "oracle"), str(logs / "random"), "--baseline", f"forward={logs / 'forward'}",
                 "--baseline", f"swapped={logs / 'random'},{logs / 'oracle'}", "--out", str(out))
    assert res.returncode == 0, res.stderr
    s = json.loads(out.read_text())
    oracle, rnd, fwd = _rows(logs / "oracle"), _rows(logs / "random"), _rows(logs / "forward")
    o = s["runs"][str(logs / "oracle")]
    assert o["trials"] == len(oracle) == 12
    assert o["full"] == sum(r["success"] for r in oracle.values()) and o["full"] >= 11  # the oracle completes the plans
    assert o["full_ci"][0] <= o["full_pct"] <= o["full_ci"][1]
    assert o["first_manipulation"]["trials"] == 12  # every plan has a manipulation stage
    r = s["runs"][str(logs / "random")]
    assert sum(r["failures"].values()) == len(rnd) - r["full"]
    assert r["nav_successes"] == sum(x["nav_success"] for x in rnd.values())
    # one forward-only folder is the baseline of both runs: 24 pairs
    f = s["baselines"]["forward"]
    assert f["pairs"] == 24
    assert f["full"]["only_a"] == sum(oracle[k]["success"] and not fwd[k]["success"] for k in oracle) + sum(
        rnd[k]["success"] and not fwd[k]["success"] for k in rnd)
    assert f["nav"]["only_b"] == sum(fwd[k]["nav_success"] and not oracle[k]["nav_success"] for k in oracle) + sum(
        fwd[k]["nav_success"] and not rnd[k]["nav_success"] for k in rnd)
    # one baseline folder per run, in order: oracle against random, random against oracle
    w = s["baselines"]["swapped"]["full"]
    assert w["only_a"] == w["only_b"] == sum(oracle[k]["success"] != rnd[k]["success"] for k in oracle)
    assert "pooled against forward (24 pairs)" in res.stdout
    # the closest approach to the site: the least geodesic distance each trial logged
    near = {k: min(x["geodesic_distances"]) < 1.0 for k, x in rnd.items()}
    assert r["closest_approach"]["within_1_m"] == sum(near.values())
    assert o["closest_approach"]["within_1_m"] >= 11 and o["closest_approach"]["median_m"] < 0.5  # the oracle stands on the site
    assert f["within_1_m"]["only_a"] == sum(min(oracle[k]["geodesic_distances"]) < 1.0 and min(fwd[k]["geodesic_distances"]) >= 1.0 for k in oracle) + sum(
        near[k] and min(fwd[k]["geodesic_distances"]) >= 1.0 for k in rnd)


def test_g1_study_counts_the_reasoning_that_opens_with_the_trials_own_sentence(tmp_path, logs):
    """The forward-only log with reasoning written in: each trial's first decision opens with its
    own first instruction part, the second with another trial's, the third with none."""
    from mobilevla.history import PART_PREFIX, part_phrase
    from mobilevla.tasks.manipulation import g1_instruction_parts

    rows = list(_rows(logs / "forward").values())
    other = {r["episode_id"]: rows[(k + 1) % len(rows)]["instruction"] for k, r in enumerate(rows)}
    run = tmp_path / "reasoned"
    run.mkdir()
    with (run / "episodes.jsonl").open("w") as f:
        for r in rows:
            own = part_phrase(g1_instruction_parts(r["instruction"])[0][0])
            theirs = part_phrase(g1_instruction_parts(other[r["episode_id"]])[0][0])
            r["reasoning"] = [f"{PART_PREFIX}{own} The goal is not in view yet.", f"{PART_PREFIX}{theirs} So I turn.",
                              "The goal is not in view yet."] + [""] * (len(r["actions"]) - 3)
            f.write(json.dumps(r) + "\n")
    out = tmp_path / "s.json"
    assert _study("--runs", str(run), "--out", str(out)).returncode == 0
    o = json.loads(out.read_text())["runs"][str(run)]["openings"]
    assert o == {"decisions": sum(len(r["actions"]) for r in rows), "opened": 2 * len(rows), "own_sentence": len(rows)}


def test_g1_study_refuses_rows_without_g1_fields_unmatched_trials_and_missing_logs(tmp_path, logs):
    bad = tmp_path / "bad"
    bad.mkdir()
    lines = (logs / "forward" / "episodes.jsonl").read_text().splitlines()
    (bad / "episodes.jsonl").write_text(lines[0] + "\n" + '{"episode_id": "x"}\n')
    res = _study("--runs", str(bad))
    assert res.returncode != 0 and f"{bad / 'episodes.jsonl'}:2" in res.stderr and "not a G1 episode row" in res.stderr
    part = tmp_path / "part"
    part.mkdir()
    (part / "episodes.jsonl").write_text("\n".join(lines[:5]) + "\n")
    res = _study("--runs", str(part), "--baseline", f"forward={logs / 'forward'}")
    assert res.returncode != 0 and "different trials" in res.stderr
    res = _study("--runs", str(logs / "oracle"), "--baseline", f"two={logs / 'forward'},{logs / 'random'}")
    assert res.returncode != 0 and "give 1 or one per --runs entry" in res.stderr
    res = _study("--runs", str(tmp_path / "nowhere"))
    assert res.returncode != 0 and "no such file" in res.stderr
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "episodes.jsonl").write_text("")
    res = _study("--runs", str(empty))
    assert res.returncode != 0 and "no episodes logged yet" in res.stderr


def test_g1_study_takes_an_outcomes_file_as_a_baseline(tmp_path, logs):
    """The forward-only run as `mobilevla eval outcomes` writes it: the same Full and Nav. pairs as
    its folder, and no closest-approach test (the file holds no distances)."""
    outcomes = tmp_path / "forward.jsonl"
    res = subprocess.run([sys.executable, "-m", "mobilevla.cli", "eval", "outcomes", str(logs / "forward"), "--out", str(outcomes)],
                         capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT / "src")})
    assert res.returncode == 0, res.stderr
    out = tmp_path / "s.json"
    res = _study("--runs", str(logs / "oracle"), "--baseline", f"folder={logs / 'forward'}", "--baseline", f"file={outcomes}",
                 "--out", str(out))
    assert res.returncode == 0, res.stderr
    b = json.loads(out.read_text())["baselines"]
    assert b["file"]["full"] == b["folder"]["full"] and b["file"]["nav"] == b["folder"]["nav"] and b["file"]["pairs"] == 12
    assert b["file"]["within_1_m"] is None and b["folder"]["within_1_m"] is not None
    assert "closest approach: not in the baseline's outcomes" in res.stdout
    bad = tmp_path / "vln.jsonl"
    bad.write_text(json.dumps({"kind": "episode-outcome", "episode_id": "e", "SR": 1.0}) + "\n")
    res = _study("--runs", str(logs / "oracle"), "--baseline", f"bad={bad}")
    assert res.returncode != 0 and f"{bad}:1: not a G1 outcome" in res.stderr

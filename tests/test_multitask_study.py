"""scripts/multitask_study.py on real evaluation logs: the runner plays random, forward-only and
the oracle on QUARD and G1 test episodes; the oracle's log stands in for a trained model's in a
run folder of the demo's layout. The script's rates, paired counts and pooled test are checked
against the logs themselves."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def baselines(tmp_path_factory):
    from mobilevla.eval.runner import RunConfig, run_suite
    from mobilevla.tasks.suites import build_episodes

    os.environ.setdefault("MUJOCO_GL", "egl")
    ev = tmp_path_factory.mktemp("baselines")
    for suite in ("quard", "g1"):
        eps = build_episodes(suite, "test", 1)
        for b in ("random", "forward", "oracle"):
            run_suite(RunConfig(policy=b, suite=suite, split="test", out=str(ev / f"{b}-{suite}-f0"), seed=0, image_size=32),
                      episodes=eps)
    return ev


def _run_folder(root: Path, baselines: Path, model_from: str) -> Path:
    ev = root / "eval"
    ev.mkdir(parents=True)
    for d in baselines.iterdir():
        (ev / d.name).symlink_to(d)
        policy, _, rest = d.name.partition("-")
        if policy == model_from:
            (ev / f"model-decoder-{rest}").symlink_to(d)
    return root


def _successes(log: Path) -> dict[str, bool]:
    rows = [json.loads(x) for x in (log / "episodes.jsonl").read_text().splitlines() if x.strip()]
    return {r["episode_id"]: bool(r["success"]) for r in rows}


def test_multitask_study_scores_every_measured_suite_from_the_logs(tmp_path, baselines):
    runs = [_run_folder(tmp_path / "s0", baselines, "oracle"), _run_folder(tmp_path / "s1", baselines, "forward")]
    out = tmp_path / "study"
    res = subprocess.run([sys.executable, str(ROOT / "scripts" / "multitask_study.py"), "--runs", *map(str, runs), "--out", str(out)],
                         capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT / "src")})
    assert res.returncode == 0, res.stderr
    summary = json.loads((out / "summary.json").read_text())
    md = (out / "summary.md").read_text()
    assert "not measured" in md and "R2R-style SR" in md  # no R2R-style logs in these runs
    assert set(summary["suites"]) == {"quard", "g1"}
    for suite in ("quard", "g1"):
        oracle, rnd = _successes(baselines / f"oracle-{suite}-f0"), _successes(baselines / f"random-{suite}-f0")
        fwd = _successes(baselines / f"forward-{suite}-f0")
        s0, s1 = summary["suites"][suite]["seeds"]
        assert s0["model-decoder"] == pytest.approx(100 * sum(oracle.values()) / len(oracle))
        assert s0["model-decoder"] == s0["oracle"] and s1["model-decoder"] == s1["forward"]
        only_a = sum(oracle[k] and not rnd[k] for k in oracle)
        only_b = sum(rnd[k] and not oracle[k] for k in oracle)
        assert (s0["vs_random"]["only_a"], s0["vs_random"]["only_b"]) == (only_a, only_b)
        assert (s1["vs_forward"]["only_a"], s1["vs_forward"]["only_b"]) == (0, 0)  # forward against itself
        pooled = summary["suites"][suite]["pooled_vs_random"]
        assert pooled["n"] == 2 * len(oracle)
        assert pooled["only_a"] == only_a + sum(fwd[k] and not rnd[k] for k in fwd)
        mean, lo, hi = summary["suites"][suite]["seed_mean"]
        assert mean == pytest.approx((s0["model-decoder"] + s1["model-decoder"]) / 2) and lo <= mean <= hi


def test_multitask_study_refuses_a_nav_only_list_of_the_wrong_length(tmp_path):
    res = subprocess.run([sys.executable, str(ROOT / "scripts" / "multitask_study.py"), "--runs", "a", "b", "--nav-only", "x",
                          "--out", str(tmp_path)], capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT / "src")})
    assert res.returncode == 2 and "--nav-only needs one log folder per --runs entry" in res.stderr

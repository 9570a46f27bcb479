"""`mobilevla eval run --checkpoint`: a real (tiny, random-init) checkpoint played closed-loop
through the CLI, with per-step reasoning aligned to the actions, then rescored by
`mobilevla eval metrics` from the files it wrote."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from mobilevla.deploy.testing import build_tiny_checkpoint


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return build_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "policy")


@pytest.mark.parametrize("interface", ["decoder", "parsing"])
def test_eval_run_checkpoint_cli(ckpt, tmp_path, interface):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "mobilevla.cli", "eval", "run", "--checkpoint", str(ckpt), "--action-interface", interface,
           "--suite", "r2r", "--split", "val_unseen", "--episodes", "2", "--max-steps", "3", "--batch", "2", "--out", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    metrics = json.loads(r.stdout.strip().splitlines()[-1])
    assert metrics["episodes"] == 2
    recs = [json.loads(l) for l in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(recs) == 2
    for rec in recs:
        assert 1 <= rec["steps"] <= 3
        assert len(rec["actions"]) == rec["steps"] == len(rec["positions"]) - 1
        if "reasoning" in rec:
            assert len(rec["reasoning"]) == rec["steps"]
    # The written logs rescore to the same numbers through the metrics command.
    r2 = subprocess.run([sys.executable, "-m", "mobilevla.cli", "eval", "metrics", "--logs", str(out / "episodes.jsonl"),
                         "--gt", str(out / "gt.json.gz")], capture_output=True, text=True, timeout=120)
    assert r2.returncode == 0, r2.stderr
    again = json.loads(r2.stdout)
    for k in ("SR", "SPL", "NE", "OS"):
        assert again[k] == pytest.approx(metrics[k]), k
    # Rerunning the same command resumes: nothing new is played.
    r3 = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r3.returncode == 0, r3.stderr[-2000:]
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 2


def test_eval_run_checkpoint_missing_dir_is_a_clear_error(tmp_path):
    r = subprocess.run([sys.executable, "-m", "mobilevla.cli", "eval", "run", "--checkpoint", str(tmp_path / "nope"),
                        "--suite", "r2r", "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "checkpoint directory not found" in r.stderr


def test_policy_and_checkpoint_are_exclusive(tmp_path):
    r = subprocess.run([sys.executable, "-m", "mobilevla.cli", "eval", "run", "--policy", "random", "--checkpoint", "x",
                        "--suite", "r2r", "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "not allowed with" in r.stderr


def test_eval_run_checkpoint_bad_goal_claim_floor_is_a_clear_error(ckpt, tmp_path):
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "mobilevla.cli", "eval", "run", "--checkpoint", str(ckpt), "--suite", "r2r",
                        "--episodes", "1", "--max-steps", "2", "--goal-claim-min-prob", "1.5", "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode != 0 and "goal_claim_min_prob must be in [0, 1), got 1.5" in r.stderr, r.stderr[-2000:]
    assert not (out / "episodes.jsonl").exists() or not (out / "episodes.jsonl").read_text().strip()


def test_eval_run_checkpoint_renders_at_the_checkpoints_image_size(tmp_path):
    """Without --image-size the simulator renders at the size the checkpoint was trained on
    (its model.image_size), not a fixed 64 px that the processor would have to resize."""
    ck = build_tiny_checkpoint(tmp_path / "ck48", overrides=["model.image_size=48"])
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "mobilevla.cli", "eval", "run", "--checkpoint", str(ck), "--suite", "r2r",
                        "--episodes", "1", "--max-steps", "1", "--batch", "1", "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((out / "config.json").read_text())["image_size"] == 48
    out2 = tmp_path / "run32"
    r = subprocess.run([sys.executable, "-m", "mobilevla.cli", "eval", "run", "--checkpoint", str(ck), "--suite", "r2r",
                        "--episodes", "1", "--max-steps", "1", "--batch", "1", "--image-size", "32", "--out", str(out2)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((out2 / "config.json").read_text())["image_size"] == 32

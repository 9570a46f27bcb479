"""The diagnosis tools in tools/: they start, and they read a run's episodes from its own
experiment (split, episode count, suite shape), not from a fixed one."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import asdict, replace
from pathlib import Path

import pytest

TOOLS = Path(__file__).resolve().parents[1] / "tools"


@pytest.mark.parametrize("tool", ["far_stops.py", "target_naming.py", "goal_claims.py"])
def test_a_tool_without_arguments_prints_its_usage(tool):
    r = subprocess.run([sys.executable, str(TOOLS / tool)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr[-2000:]
    assert f"python tools/{tool}" in r.stderr or "usage:" in r.stderr


def _run_folder(tmp_path: Path, experiment=None) -> Path:
    run = tmp_path / "run"
    logs = run / "eval" / "model-decoder-r2r-f0"
    logs.mkdir(parents=True)
    (logs / "episodes.jsonl").write_text(json.dumps({"episode_id": "r2r-1", "success": False}) + "\n", encoding="utf-8")
    if experiment is not None:
        (run / "demo_config.json").write_text(json.dumps({"preset": asdict(experiment)}), encoding="utf-8")
    return run


def test_decoder_episodes_come_from_the_runs_own_experiment(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(TOOLS))
    from demo_logs import decoder_episodes

    from mobilevla.experiments.episodes import tiny_vln_episodes
    from mobilevla.experiments.presets import PRESETS

    exp = replace(PRESETS["smoke"], eval_split="test", eval_episodes=2)
    (f, rec, spec), = decoder_episodes(str(_run_folder(tmp_path / "a", exp)))
    assert rec["episode_id"] == "r2r-1" and f.name == "episodes.jsonl"
    assert spec == tiny_vln_episodes("r2r", "test", 1, exp)[0].spec and spec.split == "test"
    # a run folder without demo_config.json: the quick experiment on val_unseen
    (_, _, old), = decoder_episodes(str(_run_folder(tmp_path / "b")))
    assert old.split == "val_unseen" and old.instruction != spec.instruction
    with pytest.raises(FileNotFoundError, match="no eval/model-decoder-r2r-f"):
        list(decoder_episodes(str(tmp_path / "empty")))

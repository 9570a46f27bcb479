"""scripts/step_accuracy.py's summary: counts over hand-made rows (the model part runs in the
experiments), and its family filter refuses a family a dataset does not have."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _module():
    spec = importlib.util.spec_from_file_location("step_accuracy", ROOT / "scripts" / "step_accuracy.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _row(label: str, gen: str, goal=("not", "not")) -> dict:
    return {"label": {"vx": 0.5, "omega": 0.0, "behavior": label, "side": None, "goal": goal[0], "last_turn": None},
            "tf": {"vx": 0.5, "omega": 0.0, "behavior": label},
            "gen": {"vx": 0.5, "omega": 0.0, "behavior": gen, "side": None, "goal": goal[1]}}


def test_the_behavior_confusion_counts_premature_manipulation():
    rows = [_row("locomotion", "locomotion")] * 5 + [_row("locomotion", "reach", ("not", "in"))] * 2 + [_row("reach", "reach", ("in", "in"))]
    out = _module().summarize(rows)
    assert out["gen_behavior_confusion"] == {"locomotion -> locomotion": 5, "locomotion -> reach": 2, "reach -> reach": 1}
    assert out["gen"]["behavior_acc"] == 6 / 8 and out["tf"]["behavior_acc"] == 1.0
    assert out["gen_goal_false_in"] == 2 and out["label_goal_in"] == 1


def test_a_family_the_dataset_does_not_have_is_refused_by_name(tmp_path):
    ds = tmp_path / "mobilevla_cot.jsonl"
    rec = {"id": "r2r-1-step-0000", "split": "train", "granularity": "step", "instruction": "Go.", "history": [],
           "observation": {}, "output": '<think>Go.</think><answer>{"velocity":[0.5,0.0,0.0],"behavior":"locomotion"}</answer>',
           "embodiment": "go2", "provenance": {"suite": "r2r"}}
    ds.write_text(json.dumps(rec) + "\n")
    p = subprocess.run([sys.executable, str(ROOT / "scripts" / "step_accuracy.py"), "--checkpoint", str(tmp_path / "none"),
                        "--data", str(ds), "--family", "g1"], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(ROOT / "src")})
    assert p.returncode != 0 and "no step records of the task family 'g1'" in p.stderr and str(ds) in p.stderr

"""Outcomes files (``mobilevla eval outcomes``) on real evaluation logs: the runner plays random,
forward-only and the oracle on R2R-style validation episodes; a run's outcomes file gives back
the rows of its log, so ``eval compare`` and the seed study's recipe comparison reach the same
numbers from the small file as from the run folder; a damaged line is refused with FILE:LINE
and the field."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
N = 10


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    from mobilevla.demo import PRESETS, tiny_vln_episodes
    from mobilevla.eval.runner import RunConfig, run_suite

    os.environ.setdefault("MUJOCO_GL", "egl")
    root = tmp_path_factory.mktemp("outcomes")
    p = PRESETS["smoke"]
    eps = tiny_vln_episodes("r2r", "val_unseen", N, p)
    for b in ("random", "forward", "oracle"):
        run_suite(RunConfig(policy=b, suite="r2r", split="val_unseen", out=str(root / f"{b}-val_unseen"), image_size=p.image_size),
                  episodes=eps)
    return root


def test_outcomes_give_back_the_logs_rows_and_endings(runs, tmp_path, capsys):
    from mobilevla import cli
    from mobilevla.eval.browser import failure_cause
    from mobilevla.eval.metrics import suite_rows_of_run, vln_rows_of_run
    from mobilevla.io import read_jsonl_values

    for b in ("random", "forward", "oracle"):
        out = tmp_path / f"{b}.outcomes.jsonl"
        assert cli.main(["eval", "outcomes", str(runs / f"{b}-val_unseen"), "--out", str(out)]) == 0
        assert vln_rows_of_run(out) == vln_rows_of_run(runs / f"{b}-val_unseen") == suite_rows_of_run(out)
        lines = read_jsonl_values(out)
        log = read_jsonl_values(runs / f"{b}-val_unseen" / "episodes.jsonl")
        assert [x["ending"] for x in lines] == [failure_cause(r) or "success" for r in log]
        assert out.stat().st_size < (runs / f"{b}-val_unseen" / "episodes.jsonl").stat().st_size / 4

    capsys.readouterr()
    assert cli.main(["eval", "compare", str(runs / "oracle-val_unseen"), str(runs / "random-val_unseen")]) == 0
    from_logs = json.loads(capsys.readouterr().out)
    assert cli.main(["eval", "compare", str(tmp_path / "oracle.outcomes.jsonl"), str(tmp_path / "random.outcomes.jsonl")]) == 0
    assert json.loads(capsys.readouterr().out) == from_logs
    assert from_logs["only_a"] > 0  # the oracle succeeds where random does not: a real difference to carry over

    assert cli.main(["eval", "outcomes", str(tmp_path / "nothing")]) == 2
    assert "no episodes logged" in capsys.readouterr().err
    assert cli.main(["eval", "outcomes", str(tmp_path / "oracle.outcomes.jsonl"), "--out", str(tmp_path / "again.jsonl")]) == 2
    assert "already an outcomes file" in capsys.readouterr().err and not (tmp_path / "again.jsonl").exists()


def test_a_damaged_outcomes_line_names_its_file_line_and_field(runs, tmp_path):
    from mobilevla import cli
    from mobilevla.eval.metrics import vln_rows_of_run

    out = tmp_path / "forward.outcomes.jsonl"
    assert cli.main(["eval", "outcomes", str(runs / "forward-val_unseen"), "--out", str(out)]) == 0
    lines = out.read_text().splitlines()
    bad = json.loads(lines[2])
    bad["SR"] = 2.0
    out.write_text("\n".join(lines[:2] + [json.dumps(bad)] + lines[3:]) + "\n")
    with pytest.raises(ValueError, match=r"forward\.outcomes\.jsonl:3: SR: 2\.0 is not a number in \[0\.0, 1\.0\]"):
        vln_rows_of_run(out)
    del bad["SR"]
    out.write_text("\n".join(lines[:2] + [json.dumps(bad)] + lines[3:]) + "\n")
    with pytest.raises(ValueError, match=r"forward\.outcomes\.jsonl:3: SR: missing"):
        vln_rows_of_run(out)
    out.write_text("\n".join(lines[:2] + [json.dumps({"episode_id": "r2r-3"})] + lines[3:]) + "\n")
    with pytest.raises(ValueError, match=r"forward\.outcomes\.jsonl:3: kind"):
        vln_rows_of_run(out)


def test_seed_study_pairs_a_run_with_a_baselines_outcomes_file(runs, tmp_path, monkeypatch):
    from mobilevla import cli

    monkeypatch.syspath_prepend(str(ROOT / "scripts"))
    from seed_study import recipe_comparison

    out = tmp_path / "random.outcomes.jsonl"
    assert cli.main(["eval", "outcomes", str(runs / "random-val_unseen"), "--out", str(out)]) == 0
    a: dict = {}
    b: dict = {}
    md_run = recipe_comparison(runs, "val_unseen", ["oracle"], ["random"], a)
    md_file = recipe_comparison(runs, "val_unseen", ["oracle"], [str(out)], b)
    pooled = a["recipe_comparison"]["val_unseen"]["pooled"]
    assert b["recipe_comparison"]["val_unseen"]["pooled"] == pooled and pooled["only_a"] > 0
    assert md_file[-2] == md_run[-2]
    with pytest.raises(SystemExit, match="no episodes logged"):
        recipe_comparison(runs, "val_unseen", ["oracle"], [str(tmp_path / "missing.jsonl")], {})

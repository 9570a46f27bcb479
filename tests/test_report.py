"""Report tables, figures and pages from hand-made metrics (no simulator, no model)."""

from __future__ import annotations

import json

import pytest

from mobilevla.eval import report as R


def _vln(sr, spl=0.5, ne=4.0, os_=0.6, ndtw=0.4):
    return {"SR": sr, "SPL": spl, "NE": ne, "OS": os_, "nDTW": ndtw, "SDTW": sr * ndtw, "PL": 5.0, "episodes": 8}


RUNS = {
    "random-r2r-f0": _vln(0.0, 0.0, 7.0), "random-r2r-f1": _vln(0.125, 0.1, 6.0),
    "forward-r2r-f0": _vln(0.125, 0.1), "forward-r2r-f1": _vln(0.125, 0.1),
    "model-decoder-r2r-f0": _vln(0.5, 0.4), "model-decoder-r2r-f1": _vln(0.25, 0.2),
    "model-decoder-rxr-f0": _vln(0.3, 0.2),
}


def test_cell_formats_mean_std_single_and_missing():
    assert R.cell([0.5, 0.25], 100.0) == "37.5 ± 17.7"
    assert R.cell([0.5], 100.0) == "50.0"
    assert R.cell(0.123, 1.0, 2) == "0.12"
    assert R.cell(None) == "n/r"
    assert R.cell([float("nan")]) == "n/r"


def test_split_run_name():
    assert R.split_run_name("model-decoder-r2r-f2") == ("model-decoder", "r2r", 2)
    assert R.split_run_name("random-quard-f0") == ("random", "quard", 0)


def test_vln_table_layout_paper_rows_and_folds():
    t = R.vln_table(RUNS)
    lines = t.splitlines()
    assert lines[0].startswith("| Method | R2R NE↓ | R2R OS↑ | R2R SR↑ | R2R SPL↑ | RxR NE↓ | RxR SR↑ | RxR SPL↑ | RxR nDTW↑ |")
    assert "| MobileVLA-R1 2.0 (paper, 8B, R2R-CE/RxR-CE) | 3.86 | 71.2 | 69.8 | 66.9 | 3.71 | 73.1 | 68.5 | 77.6 |" in t
    model = next(line for line in lines if line.startswith("| Ours, tiny (learned decoder)"))
    cells = [c.strip() for c in model.strip("|").split("|")]
    assert cells[3] == "37.5 ± 17.7"  # R2R SR over two folds, percent
    assert cells[6] == "30.0"  # RxR SR, one fold
    fwd = next(line for line in lines if line.startswith("| Forward-only"))
    assert "n/r" in fwd  # no RxR run
    # baselines first, then the model
    assert lines.index(fwd) < lines.index(model)


def test_quard_table():
    q = {t: 0.5 for t in R.QUARD_TASKS}
    q["Average"] = 0.5
    runs = {"model-decoder-quard-f0": {**_vln(0.0), "QUARD": q}, "random-quard-f0": {**_vln(0.0), "QUARD": {**{t: 0.0 for t in R.QUARD_TASKS}, "Average": 0.0}}}
    t = R.quard_table(runs)
    assert t.splitlines()[0] == "| Method | Distinguish | Go-to | Go-avoid | Go-through | Crawl | Unload | Average |"
    assert "| MobileVLA-R1 2.0 (paper) | 0.95 | 0.92 | 0.77 | 0.72 | 0.66 | 0.56 | 0.76 |" in t
    assert "| Ours, tiny (learned decoder) | 0.50 | 0.50 | 0.50 | 0.50 | 0.50 | 0.50 | 0.50 |" in t


def _g1():
    d = {}
    for s in R.G1_SCENARIOS:
        d[s] = {"Nav": 0.5, "Manip": 0.5, "Full": 0.25, "episodes": 8, "tasks": 4, "successful": 2,
                "failures": {"grounding": 1, "navigation": 4, "grasping": 1, "manipulation": 0, "control": 0}}
    d["Full Avg"] = 0.25
    return d


def test_g1_tables():
    runs = {"oracle-g1-f0": {**_vln(0.0), "G1": _g1()}}
    t = R.g1_table(runs)
    assert t.splitlines()[0].startswith("| Method | Tabletop Nav. | Tabletop Manip. | Tabletop Full | Shelf/Cabinet Nav.")
    assert "| MobileVLA-R1 2.0 (paper, real G1) | 85.0 | 79.4 | 67.5 |" in t
    # one evaluation set: Wilson per cell (Nav. 4/8, Manip. 2 of the 4 that navigated, Full 2/8),
    # Full Avg.: Wilson on the pooled episodes (6 of 24)
    assert "| Oracle (expert, privileged) | 50.0 [21.5, 78.5] | 50.0 [15.0, 85.0] | 25.0 [7.1, 59.1] |" in t
    assert t.splitlines()[-1].endswith("| 25.0 [12.0, 44.9] |")
    assert "| Oracle (expert, privileged) | 50.0 ± 0.0 | 50.0 ± 0.0 | 25.0 ± 0.0 |" in R.g1_table({"oracle-g1-f0": runs["oracle-g1-f0"], "oracle-g1-f1": runs["oracle-g1-f0"]})
    f = R.g1_failure_table(runs["oracle-g1-f0"])
    assert "| Tabletop | 4 | 2 | 8 | 2 | Ground. 1 / Nav. 4 / Grasp 1 |" in f
    assert "| Total | 12 | – | 24 | 6 | Ground. 3 / Nav. 12 / Grasp 3 |" in f


def test_deployment_table_latency_and_failures():
    recs = [
        {"episode_id": "a", "success": True, "stopped": True, "step_ms": [100.0, 200.0]},
        {"episode_id": "b", "success": False, "stopped": True, "step_ms": [300.0]},
        {"episode_id": "c", "success": False, "stopped": False, "step_ms": [200.0]},
    ]
    t = R.deployment_table([{"setting": "Ours / r2r", "tasks": 3, "trials": 1, "records": recs}])
    row = t.splitlines()[2]
    assert row == "| Ours / r2r | 3 | 1 | 3 | 200±82 | No-stop 1 / Stop-far 1 |"
    assert t.splitlines()[-1] == "| Total | 3 | – | 3 | – | 2 failures |"


def test_ablation_table_paper_beside_ours():
    rows = [{"Method": "SFT", "paper": {"R2R SR": 58.0, "R2R SPL": 53.2}, "ours": {"R2R SR": [0.1, 0.3], "R2R SPL": [0.1]}},
            {"Method": "Gemini", "paper": {"R2R SR": 68.3, "R2R SPL": 65.2}, "ours": {}}]
    t = R.ablation_table("Objective", ["Method"], rows, ["R2R SR", "R2R SPL"], ["R2R SR", "R2R SPL"])
    assert "| Method | paper R2R SR | paper R2R SPL | ours R2R SR | ours R2R SPL |" in t
    assert "| SFT | 58.0 | 53.2 | 20.0 ± 14.1 | 10.0 |" in t
    assert "| Gemini | 68.3 | 65.2 | n/r | n/r |" in t


def _log(run_dir, successes, far=6.0):
    """A per-episode log whose episode k succeeds (stop at 1 m) or not (stop ``far`` m away)."""
    run_dir.mkdir(parents=True)
    with open(run_dir / "episodes.jsonl", "w") as f:
        for k, ok in enumerate(successes):
            d = 1.0 if ok else far
            f.write(json.dumps({"episode_id": f"r2r-{k + 1}", "positions": [[0, 0, 0], [1, 0, 0]], "geodesic_distances": [7.0, d],
                                "stopped": True, "success": bool(ok)}) + "\n")


def test_claim_is_the_paired_test_on_the_same_episodes(tmp_path):
    n = 200
    model = [k % 3 == 0 for k in range(n)]  # 67 successes
    forward = [k % 10 == 0 for k in range(n)]  # 20, 14 of them shared with the model
    close = [k % 3 == 0 or k % 7 == 1 for k in range(n)]  # only a few more than the model
    ev = tmp_path / "eval"
    for name, s in (("model-decoder-r2r-f0", model), ("forward-r2r-f0", forward), ("random-r2r-f0", close)):
        _log(ev / name, s)
    runs = {name: {"SR": sum(s) / n} for name, s in (("model-decoder-r2r-f0", model), ("forward-r2r-f0", forward), ("random-r2r-f0", close))}
    c = R.claim(ev, runs)
    assert c["measured"] and c["episodes"] == n
    f = c["forward"]
    assert (f["only_a"], f["only_b"]) == (67 - 7, 20 - 7)
    assert f["p_mcnemar"] < 1e-6 and f["verdict"] == "beats"
    r = c["random"]
    assert r["only_a"] == 0 and r["only_b"] > 0 and r["verdict"] in ("worse than", "no difference detected")
    assert "exact McNemar" in R._claim_text(c)
    assert R.claim(ev, {"random-r2r-f0": {"SR": 0.0}})["measured"] is False


def test_ci_cell():
    assert R.ci_cell(0.25, [0.2, 0.31], 100.0) == "25.0 [20.0, 31.0]"


def test_bev_figure_and_episode_page(tmp_path):
    rec = {"episode_id": "r2r-1", "positions": [[0, 0, 0], [1, 0, -1], [2, 0, -1]], "geodesic_distances": [3.0, 2.0, 1.0],
           "stopped": True, "success": True, "steps": 2}
    f = R.bev_figure(tmp_path / "bev.png", [rec], {"r2r-1": [[0, 0, 0], [2, 0, -2]]}, title="t", others={"Random": {"r2r-1": rec}})
    assert f.exists() and f.stat().st_size > 1000
    (tmp_path / "fr").mkdir()
    trace = [{"step": 0, "reasoning": "I see a <sofa> & turn.", "answer": "{}", "action": {"velocity": [0, 0, 1], "behavior": "locomotion"},
              "timing_ms": {"total": 12.0}, "frame": "r2r-1/0000.png", "well_formed": False}]
    p = R.episode_page(tmp_path / "pages" / "e.html", rec, trace, tmp_path / "fr", instruction="Go to the sofa.")
    text = p.read_text()
    assert "I see a &lt;sofa&gt; &amp; turn." in text and "../fr/r2r-1/0000.png" in text and "malformed" in text


def test_build_demo_report_writes_files(tmp_path):
    res = R.build_demo_report(tmp_path, RUNS, preset={"name": "smoke", "min_geodesic_m": 5, "max_geodesic_m": 9, "vln_max_steps": 100},
                              checkpoint="ck", timings={"total": 1.0})
    md = (tmp_path / "report.md").read_text()
    assert "## VLN-CE (tab. vlnce layout)" in md and "## Decision latency and failures" in md
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert {"runs", "summary", "claim", "tables", "preset", "timings"} <= set(m)
    assert m["summary"]["model-decoder"]["r2r"]["SR"][0] == pytest.approx(0.375)
    assert "vln" in res["tables"]


def _run_with_log(run, trainer, updates=4):
    """A training run folder: ``final/metadata.json`` naming its trainer (as ``model.policy`` saves
    it) and ``log.jsonl``."""
    (run / "final").mkdir(parents=True)
    (run / "final" / "metadata.json").write_text(json.dumps({"format": "mobilevla-policy", "user": {"trainer": trainer, "step": updates}}))
    with open(run / "log.jsonl", "w") as f:
        for s in range(1, updates + 1):
            f.write(json.dumps({"step": s, "reward": 0.1 * s, "reward_mov": 0.05 * s, "reward_beh": 0.5, "reward_fmt": 1.0, "kl": 0.001 * s,
                                "clip_frac": 0.1, "clip_frac_max": 0.2, "ratio_std": 0.01, "ratio_max_dev": 0.05,
                                "frac_zero_std_groups": 0.25}) + "\n")
    return run / "final"


PRESET = {"name": "smoke", "min_geodesic_m": 5, "max_geodesic_m": 9, "vln_max_steps": 100}


def test_demo_report_shows_the_grpo_runs_curves(tmp_path):
    from mobilevla.train.curves import plot_grpo_curves

    # drawn from the log when the run has no grpo_curves.png of its own
    ck = _run_with_log(tmp_path / "runs" / "grpo-abc", "grpo")
    out = tmp_path / "demo"
    R.build_demo_report(out, RUNS, preset=PRESET, checkpoint=str(ck), html_pages=0)
    png = out / "figures" / "grpo_curves.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10000
    md = (out / "report.md").read_text()
    assert "![GRPO curves](figures/grpo_curves.png)" in md
    caption = md.split("![GRPO curves](figures/grpo_curves.png)")[1].strip().splitlines()[0]
    assert "`grpo-abc`" in caption and "reward per component" in caption and "zero-variance groups" in caption
    assert "figures/grpo_curves.png" in json.loads((out / "metrics.json").read_text())["figures"]
    # the run's own figure is copied as it is
    own = plot_grpo_curves(ck.parent / "log.jsonl", title="the run's own title")
    R.build_demo_report(out, RUNS, preset=PRESET, checkpoint=str(ck), html_pages=0)
    assert png.read_bytes() == own.read_bytes()


def test_demo_report_has_no_grpo_curves_for_an_sft_checkpoint(tmp_path):
    ck = _run_with_log(tmp_path / "runs" / "sft-action-abc", "sft-action")
    (tmp_path / "demo").mkdir()
    R.build_demo_report(tmp_path / "demo", RUNS, preset=PRESET, checkpoint=str(ck), html_pages=0)
    assert not (tmp_path / "demo" / "figures" / "grpo_curves.png").exists()
    assert "GRPO curves" not in (tmp_path / "demo" / "report.md").read_text()

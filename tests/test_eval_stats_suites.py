"""Intervals and paired tests on QUARD and G1: real baseline runs (forward-only, random, the
oracle) on one episode per task, their per-episode success rows, the tables' 95% intervals and
the paired comparison column, and ``mobilevla eval compare`` on those run folders."""

from __future__ import annotations

import json
import math
import shutil

import pytest

from mobilevla.eval import report as R
from mobilevla.eval import stats as S
from mobilevla.eval.tables import PAIRED_HEAD
from mobilevla.eval.metrics import suite_rows_of_run
from mobilevla.eval.runner import RunConfig, run_suite


@pytest.fixture(scope="module")
def ev(tmp_path_factory):
    """``eval/<policy>-<suite>-f0`` of the three baselines on QUARD and G1 (1 episode per task),
    and the oracle's run again as ``model-decoder``: the row the paired column is written for."""
    root = tmp_path_factory.mktemp("suites") / "eval"
    runs = {}
    for suite in ("quard", "g1"):
        for policy in ("forward", "random", "oracle"):
            name = f"{policy}-{suite}-f0"
            runs[name] = run_suite(RunConfig(policy=policy, suite=suite, split="val_unseen", episodes=1, out=str(root / name)))
        shutil.copytree(root / f"oracle-{suite}-f0", root / f"model-decoder-{suite}-f0")
        runs[f"model-decoder-{suite}-f0"] = runs[f"oracle-{suite}-f0"]
    return root, runs


def _log(path):
    return [json.loads(line) for line in (path / "episodes.jsonl").read_text().splitlines()]


def test_success_rows_are_the_tasks_own_success_matched_by_episode(ev):
    root, _ = ev
    for suite in ("quard", "g1"):
        logs = {p: _log(root / f"{p}-{suite}-f0") for p in ("forward", "oracle")}
        rows = {p: suite_rows_of_run(root / f"{p}-{suite}-f0") for p in ("forward", "oracle")}
        for p in rows:
            assert [r["SR"] for r in rows[p]] == [float(rec["success"]) for rec in logs[p]]
            assert "SPL" not in rows[p][0]  # the task's success, not the VLN stop rule
        assert [r["episode_id"] for r in rows["forward"]] == [r["episode_id"] for r in rows["oracle"]]
        assert sum(r["SR"] for r in rows["oracle"]) > sum(r["SR"] for r in rows["forward"])
    g1 = suite_rows_of_run(root / "oracle-g1-f0")
    assert {r["scenario"] for r in g1} == {"tabletop", "shelf", "cluttered"}
    assert all(r["SR"] == r["Nav"] * r["Manip"] for r in g1)
    assert len(suite_rows_of_run(root / "oracle-quard-f0")) == 6  # one episode of each task


def test_bad_success_row_names_the_line_and_field(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "episodes.jsonl").write_text(json.dumps({"episode_id": "q-1", "suite": "quard", "task": "go_to"}) + "\n")
    with pytest.raises(ValueError, match=r"episodes.jsonl:1: success: missing"):
        suite_rows_of_run(run)


def test_the_interval_of_an_average_over_tasks_is_wilson_on_the_pooled_episodes():
    # as many episodes per task: exactly Wilson on the pooled episodes
    assert S.mean_rate_ci([(2, 10), (9, 10), (5, 10)]) == pytest.approx(S.wilson_ci(16, 30))
    # no task solved is not "0 for sure", every task solved is not "1 for sure"
    lo, hi = S.mean_rate_ci([(0, 1)] * 6)
    assert lo == 0.0 and hi == pytest.approx(S.wilson_ci(0, 6)[1]) and hi > 0.3
    assert S.mean_rate_ci([(4, 4)] * 3)[0] == pytest.approx(S.wilson_ci(12, 12)[0]) and S.wilson_ci(12, 12)[0] < 0.8
    # unequal counts: Wilson around the mean of the rates on n_eff = T^2 / sum(1/n_t)
    groups = [(1, 2), (18, 20)]
    mean, n_eff = (0.5 + 0.9) / 2, 4 / (1 / 2 + 1 / 20)
    z = S.Z95
    mid = (mean + z * z / (2 * n_eff)) / (1 + z * z / n_eff)
    lo, hi = S.mean_rate_ci(groups)
    assert (lo + hi) / 2 == pytest.approx(mid) and lo < mean < hi
    assert hi - lo > S.wilson_ci(19, 22)[1] - S.wilson_ci(19, 22)[0]  # the 2-episode task counts for half
    assert math.isnan(S.mean_rate_ci([])[0])
    with pytest.raises(ValueError):
        S.mean_rate_ci([(4, 3)])


def test_quard_and_g1_intervals_of_real_runs(ev):
    _, runs = ev
    q = runs["forward-quard-f0"]["QUARD"]
    iv = S.quard_intervals(q)
    for t in R.QUARD_TASKS:
        assert iv[t] == S.wilson_ci(round(q[t] * q["episodes"][t]), q["episodes"][t])
        assert iv[t][1] > 0.5  # one episode per task: a wide interval
    assert iv["Average"][0] <= q["Average"] <= iv["Average"][1]
    g = runs["oracle-g1-f0"]["G1"]
    gi = S.g1_intervals(g)
    for s in R.G1_SCENARIOS:
        d = g[s]
        assert gi[s]["Full"] == S.wilson_ci(d["successful"], d["episodes"])
        assert gi[s]["Nav"] == S.wilson_ci(round(d["Nav"] * d["episodes"]), d["episodes"])
        n_nav = round(d["Nav"] * d["episodes"])
        assert gi[s]["Manip"] == S.wilson_ci(round(d["Manip"] * n_nav), n_nav)
    assert gi["Full Avg"][0] <= g["Full Avg"] <= gi["Full Avg"][1]
    assert S.quard_intervals({"go_to": 0.5, "Average": 0.5}) == {}  # no episode counts, no interval


def _row(table, label):
    line = next(line for line in table.splitlines() if line.startswith(f"| {label} |"))
    return [c.strip() for c in line.strip("|").split("|")]


def test_tables_show_intervals_and_the_paired_column(ev):
    root, runs = ev
    paired = {s: {"model-decoder": R.claim(root, runs, model="model-decoder", suite=s)} for s in ("quard", "g1")}
    q = R.quard_table(runs, paired=paired["quard"])
    assert q.splitlines()[0].endswith(f"| Average | {PAIRED_HEAD} |")
    fwd = _row(q, "Forward-only")
    qm = runs["forward-quard-f0"]["QUARD"]
    lo, hi = S.wilson_ci(round(qm["go_to"]), 1)
    assert fwd[2] == f"{qm['go_to']:.2f} [{lo:.2f}, {hi:.2f}]"
    assert fwd[-1] == "–"  # baselines get no paired test
    ours = _row(q, "Ours, tiny (learned decoder)")
    c = paired["quard"]["model-decoder"]
    assert c["episodes"] == 6 and c["forward"]["only_b"] == 0
    n_fwd = c["forward"]["only_a"]
    assert ours[-1].startswith(f"{n_fwd}:0 p={S.mcnemar_exact([True] * n_fwd, [False] * n_fwd)['p']:.2g} / ")
    assert _row(q, "MobileVLA-R1 2.0 (paper)")[-1] == "–"
    g = R.g1_table(runs, paired=paired["g1"])
    gm = _row(g, "Ours, tiny (learned decoder)")
    assert gm[3].startswith("100.0 [") and gm[-1].startswith(f"{paired['g1']['model-decoder']['forward']['only_a']}:")
    assert len(gm) == len(g.splitlines()[0].strip("|").split("|"))
    assert PAIRED_HEAD not in R.g1_table(runs)  # without claims the layout is the paper's


def test_demo_report_has_quard_and_g1_intervals_and_paired_tests(ev, tmp_path):
    root, runs = ev
    out = tmp_path / "demo"
    shutil.copytree(root, out / "eval")
    R.build_demo_report(out, runs, preset={"name": "smoke"}, checkpoint="ck", html_pages=0)
    md = (out / "report.md").read_text()
    quard = md.split("## QUARD")[1].split("##")[0]
    assert PAIRED_HEAD in quard and " p=" in quard and " [" in quard
    m = json.loads((out / "metrics.json").read_text())
    assert m["paired"]["g1"]["model-decoder"]["forward"]["only_a"] == sum(r["SR"] for r in suite_rows_of_run(root / "oracle-g1-f0"))


def test_cli_compare_on_quard_and_g1_runs(ev, capsys):
    from mobilevla import cli

    root, _ = ev
    for suite, n in (("quard", 6), ("g1", 12)):
        assert cli.main(["eval", "compare", str(root / f"oracle-{suite}-f0"), str(root / f"forward-{suite}-f0")]) == 0
        cap = capsys.readouterr()
        out = json.loads(cap.out)
        assert out["n"] == n and out["only_b"] == 0 and out["spl_diff"] is None
        k = out["only_a"]
        assert out["p_mcnemar"] == pytest.approx(S.mcnemar_exact([True] * k, [False] * k)["p"])
        assert out["a"]["SR"][0] == pytest.approx(100.0 * sum(r["SR"] for r in suite_rows_of_run(root / f"oracle-{suite}-f0")) / n)
        assert not math.isnan(out["b"]["SR"][2]) and "success" in cap.err
    # a QUARD run against a G1 run: not the same episodes
    assert cli.main(["eval", "compare", str(root / "oracle-quard-f0"), str(root / "forward-g1-f0")]) == 2
    assert "same episodes" in capsys.readouterr().err

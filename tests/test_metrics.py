"""VLN-CE, QUARD and G1 metrics on hand-made cases (definitions: docs/benchmarks.md)."""

from __future__ import annotations

import gzip
import itertools
import json
import math

import numpy as np
import pytest

from mobilevla.cli import main
from mobilevla.eval.metrics import (
    G1Outcome,
    dedup_consecutive,
    dtw_exact,
    dtw_fast,
    g1_rates,
    ndtw,
    path_length,
    quard_rates,
    suite_metrics_from_logs,
    vln_episode_metrics,
)


def line(n, dx=1.0, y=0.0):
    return [[i * dx, y, 0.0] for i in range(n)]


# ---------------------------------------------------------------- SR / OS / NE boundaries


def test_success_boundary_is_strict_3m():
    at = vln_episode_metrics([[0, 0, 0], [1, 0, 0]], [4.0, 3.0], stopped=True)
    assert at["SR"] == 0.0 and at["OS"] == 0.0 and at["NE"] == 3.0
    inside = vln_episode_metrics([[0, 0, 0], [1, 0, 0]], [4.0, 2.9999], stopped=True)
    assert inside["SR"] == 1.0 and inside["OS"] == 1.0


def test_no_stop_fails_even_at_the_goal_but_counts_for_oracle_success():
    m = vln_episode_metrics([[0, 0, 0], [5, 0, 0]], [5.0, 0.1], stopped=False)
    assert m["SR"] == 0.0 and m["SPL"] == 0.0 and m["OS"] == 1.0 and m["NE"] == pytest.approx(0.1)


def test_oracle_success_uses_any_step_not_the_last():
    m = vln_episode_metrics(line(3), [6.0, 2.0, 6.0], stopped=True)
    assert m["OS"] == 1.0 and m["SR"] == 0.0 and m["NE"] == 6.0


def test_spl_uses_geodesic_start_distance_over_euclidean_path_length():
    # 3-4-5 moves: PL = 5 + 5 + 2.5 = 12.5, d0 = 10 -> SPL = 0.8
    pos = [[0, 0, 0], [3, 0, 4], [6, 0, 8], [6, 0, 10.5]]
    m = vln_episode_metrics(pos, [10.0, 6.0, 3.5, 1.0], stopped=True)
    assert m["PL"] == pytest.approx(12.5)
    assert m["SPL"] == pytest.approx(0.8)
    # a path shorter than d0 (e.g. through an opening the geodesic can't use) is capped at 1
    short = vln_episode_metrics([[0, 0, 0], [1, 0, 0]], [4.0, 1.0], stopped=True)
    assert short["SPL"] == 1.0


def test_zero_length_paths():
    one = vln_episode_metrics([[1, 0, 2]], [2.0], stopped=True)
    assert one["PL"] == 0.0 and one["SR"] == 1.0 and one["SPL"] == 1.0
    # start on the goal, never moved: 0/0 is taken as SR
    still = vln_episode_metrics([[1, 0, 2], [1, 0, 2]], [0.0, 0.0], stopped=True)
    assert still["SPL"] == 1.0 and still["PL"] == 0.0
    assert vln_episode_metrics([[1, 0, 2]], [0.0], stopped=False)["SPL"] == 0.0


def test_turns_in_place_repeat_a_position_and_add_nothing():
    ref = line(5)
    turned = [[0, 0, 0], [0, 0, 0], [0, 0, 0], [1, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [4, 0, 0]]
    plain = line(5)
    assert path_length(turned) == path_length(plain) == 4.0
    assert dedup_consecutive(turned) == plain
    for mode in ("exact", "fast"):
        assert ndtw(turned, ref, dtw=mode) == pytest.approx(1.0)
    # without the dedup rule, the repeats would have been aligned and the value would be the same
    # here (cost 0) -- but not when the repeated point is off the reference:
    off_ref = [[0, 1, 0]] * 4 + [[1, 1, 0], [2, 1, 0], [3, 1, 0], [4, 1, 0]]
    assert ndtw(off_ref, ref, dtw="exact") == pytest.approx(math.exp(-5.0 / (5 * 3.0)))


def test_revisiting_a_place_keeps_both_visits():
    pos = [[0, 0, 0], [2, 0, 0], [0, 0, 0]]
    assert dedup_consecutive(pos) == [[0.0, 0, 0], [2.0, 0, 0], [0.0, 0, 0]]
    assert path_length(pos) == 4.0
    # going there and back scores worse than going there
    ref = [[0, 0, 0], [2, 0, 0]]
    assert ndtw(pos, ref, dtw="exact") == pytest.approx(math.exp(-2.0 / (2 * 3.0)))
    assert ndtw(pos[:2], ref, dtw="exact") == 1.0


def test_ndtw_of_a_parallel_offset_path():
    ref = line(6)
    agent = line(6, y=1.0)
    assert ndtw(agent, ref, dtw="exact") == pytest.approx(math.exp(-1.0 / 3.0))
    m = vln_episode_metrics(agent, [5.0] + [1.0] * 5, True, reference=ref, dtw="exact")
    assert m["SDTW"] == pytest.approx(m["nDTW"]) == pytest.approx(math.exp(-1.0 / 3.0))
    failed = vln_episode_metrics(agent, [5.0] + [1.0] * 5, False, reference=ref, dtw="exact")
    assert failed["SDTW"] == 0.0 and failed["nDTW"] == pytest.approx(math.exp(-1.0 / 3.0))


# ---------------------------------------------------------------- DTW against brute force


def brute_force_dtw(a, b):
    """Minimum over every monotone warping path, enumerated explicitly (small inputs only)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    n, m = len(a), len(b)
    best = math.inf

    def walk(i, j, acc):
        nonlocal best
        acc += float(np.linalg.norm(a[i] - b[j]))
        if acc >= best:
            return
        if i == n - 1 and j == m - 1:
            best = acc
            return
        for di, dj in ((1, 0), (0, 1), (1, 1)):
            if i + di < n and j + dj < m:
                walk(i + di, j + dj, acc)

    walk(0, 0, 0.0)
    return best


@pytest.mark.parametrize("n,m", [(1, 1), (1, 4), (4, 1), (3, 5), (6, 4), (7, 7)])
def test_exact_dtw_matches_brute_force(n, m):
    rng = np.random.default_rng(100 * n + m)
    for _ in range(3):
        a = rng.normal(size=(n, 3)).round(2)
        b = rng.normal(size=(m, 3)).round(2)
        assert dtw_exact(a, b) == pytest.approx(brute_force_dtw(a, b), abs=1e-9)


def test_fastdtw_is_an_upper_bound_of_exact_and_exact_on_tiny_inputs():
    rng = np.random.default_rng(7)
    for n, m in itertools.product((2, 9, 30), (2, 11, 25)):
        a, b = rng.normal(size=(n, 3)), rng.normal(size=(m, 3))
        assert dtw_fast(a, b) >= dtw_exact(a, b) - 1e-9
    a, b = rng.normal(size=(2, 3)), rng.normal(size=(2, 3))
    assert dtw_fast(a, b) == pytest.approx(dtw_exact(a, b))


def test_bad_inputs_name_the_problem():
    with pytest.raises(ValueError, match="one per step"):
        vln_episode_metrics(line(3), [1.0, 2.0], True)
    with pytest.raises(ValueError, match="non-finite"):
        path_length([[0, 0, 0], [float("nan"), 0, 0]])
    with pytest.raises(ValueError, match="dtw must be"):
        ndtw(line(2), line(2), dtw="slow")


# ---------------------------------------------------------------- QUARD and G1 rates


def test_quard_average_is_over_tasks_not_episodes():
    res = [("go_to", True)] * 3 + [("go_to", False)] + [("crawl", False)] * 2
    r = quard_rates(res, tasks=["go_to", "crawl"])
    assert r["go_to"] == 0.75 and r["crawl"] == 0.0 and r["Average"] == 0.375
    assert r["episodes"] == {"go_to": 4, "crawl": 2}
    with pytest.raises(ValueError, match="unload"):
        quard_rates(res, tasks=["go_to", "unload"])


def test_g1_manipulation_rate_is_conditional_on_navigation():
    outs = [
        G1Outcome("tabletop", "pick", True, True),
        G1Outcome("tabletop", "pick", True, False, "grasping"),
        G1Outcome("tabletop", "place", False, False, "navigation"),
        G1Outcome("tabletop", "place", False, False, "grounding"),
        G1Outcome("cluttered", "pick", False, False, "control"),
    ]
    r = g1_rates(outs)
    t = r["tabletop"]
    assert t["Nav"] == 0.5 and t["Manip"] == 0.5 and t["Full"] == 0.25 and t["successful"] == 1
    assert t["failures"] == {"grounding": 1, "navigation": 1, "grasping": 1, "manipulation": 0, "control": 0}
    assert r["cluttered"]["Manip"] is None
    assert r["Full Avg"] == pytest.approx(0.125)
    with pytest.raises(ValueError, match="not one of"):
        g1_rates([G1Outcome("tabletop", "pick", False, False, "bad luck")])


# ---------------------------------------------------------------- the CLI (design.md section 4)


def write_case(tmp_path):
    logs = [
        {"episode_id": "1", "positions": [[0, 0, 0], [0, 0, 0], [3, 0, 4]], "geodesic_distances": [6.0, 6.0, 1.0], "stopped": True},
        {"episode_id": "2", "positions": [[0, 0, 0], [1, 0, 0]], "geodesic_distances": [5.0, 4.0], "stopped": False},
    ]
    gt = {"1": {"locations": [[0, 0, 0], [3, 0, 4]]}, "2": {"locations": [[0, 0, 0], [5, 0, 0]]}}
    lp = tmp_path / "logs.jsonl"
    lp.write_text("\n".join(json.dumps(r) for r in logs) + "\n")
    gp = tmp_path / "gt.json.gz"
    gp.write_bytes(gzip.compress(json.dumps(gt).encode()))
    return lp, gp, logs, gt


def test_metrics_cli_prints_one_json_object(tmp_path, capsys):
    lp, gp, logs, gt = write_case(tmp_path)
    assert main(["eval", "metrics", "--logs", str(lp), "--gt", str(gp), "--dtw", "exact"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= {"NE", "OS", "SR", "SPL", "nDTW", "SDTW", "PL", "episodes"}
    assert out["episodes"] == 2
    assert out["SR"] == 0.5 and out["OS"] == 0.5
    assert out["NE"] == pytest.approx(2.5)
    assert out["PL"] == pytest.approx(3.0)  # (5 + 1) / 2
    assert out["SPL"] == pytest.approx(0.5)  # (1.0 * 6/max(6,5) + 0) / 2
    # episode 2: agent [0,0,0],[1,0,0] vs ref [0,0,0],[5,0,0] -> DTW 4, /(2*3)
    assert out["nDTW"] == pytest.approx((1.0 + math.exp(-4.0 / 6.0)) / 2)
    assert out["SDTW"] == pytest.approx(0.5)
    # the same numbers through the library
    assert suite_metrics_from_logs(logs, gt, dtw="exact")["nDTW"] == pytest.approx(out["nDTW"])


def test_metrics_cli_errors_name_file_line_and_field(tmp_path, capsys):
    lp, gp, logs, gt = write_case(tmp_path)
    bad = dict(logs[1])
    bad["geodesic_distances"] = [5.0]
    lp.write_text(json.dumps(logs[0]) + "\n" + json.dumps(bad) + "\n")
    assert main(["eval", "metrics", "--logs", str(lp), "--gt", str(gp)]) == 2
    err = capsys.readouterr().err
    assert f"{lp}:2: geodesic_distances" in err
    lp.write_text(json.dumps(dict(logs[0], episode_id="99")) + "\n")
    assert main(["eval", "metrics", "--logs", str(lp), "--gt", str(gp)]) == 2
    assert "'99' is not in the gt file" in capsys.readouterr().err
    lp.write_text(json.dumps(logs[0]) + "\n")
    assert main(["eval", "metrics", "--logs", str(lp)]) == 2
    assert "--gt is required" in capsys.readouterr().err


def test_metrics_cli_adds_quard_rates(tmp_path, capsys):
    recs = []
    for i, (task, ok) in enumerate([("go_to", True), ("go_to", False), ("unload", True)]):
        recs.append({"episode_id": f"q{i}", "positions": [[0, 0, 0]], "geodesic_distances": [1.0],
                     "stopped": False, "suite": "quard", "task": task, "success": ok})
    lp = tmp_path / "q.jsonl"
    lp.write_text("".join(json.dumps(r) + "\n" for r in recs))
    assert main(["eval", "metrics", "--logs", str(lp)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["QUARD"]["go_to"] == 0.5 and out["QUARD"]["unload"] == 1.0 and out["QUARD"]["Average"] == 0.75

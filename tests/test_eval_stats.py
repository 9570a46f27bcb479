"""Confidence intervals and paired tests against values computed by hand / known references."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mobilevla.eval import stats as S


def test_wilson_interval_matches_the_formula_and_is_bounded():
    lo, hi = S.wilson_ci(20, 200)  # 10% of 200: Wilson by hand, z = 1.96: [6.57%, 14.94%]
    assert lo == pytest.approx(0.0657, abs=2e-4) and hi == pytest.approx(0.1494, abs=2e-4)
    assert S.wilson_ci(0, 10)[0] == pytest.approx(0.0, abs=1e-12) and S.wilson_ci(10, 10)[1] == pytest.approx(1.0)
    assert S.wilson_ci(0, 10)[1] > 0.2  # no successes in 10 is not "0% for sure"
    with pytest.raises(ValueError):
        S.wilson_ci(11, 10)


def test_exact_mcnemar_is_the_two_sided_binomial_test_of_the_discordant_pairs():
    a = [True] * 10 + [False] * 2 + [True] * 5
    b = [False] * 10 + [True] * 2 + [True] * 5
    r = S.mcnemar_exact(a, b)
    assert (r["only_a"], r["only_b"]) == (10, 2)
    want = 2 * sum(math.comb(12, i) for i in range(3)) / 2 ** 12  # 0.0386
    assert r["p"] == pytest.approx(want)
    assert S.mcnemar_exact(a, a)["p"] == 1.0
    assert S.mcnemar_exact([True, False], [False, True])["p"] == 1.0
    with pytest.raises(ValueError, match="same episodes"):
        S.mcnemar_exact([True], [True, False])


def test_bootstrap_intervals_cover_the_mean_and_shrink_with_more_episodes():
    rng = np.random.default_rng(1)
    small, big = rng.normal(5.0, 2.0, 50), rng.normal(5.0, 2.0, 2000)
    lo_s, hi_s = S.bootstrap_ci(small)
    lo_b, hi_b = S.bootstrap_ci(big)
    assert lo_s < small.mean() < hi_s and lo_b < big.mean() < hi_b
    assert (hi_b - lo_b) < (hi_s - lo_s) / 4
    assert S.bootstrap_ci(small) == S.bootstrap_ci(small)  # seeded


def test_paired_bootstrap_sees_a_consistent_difference_and_not_noise():
    rng = np.random.default_rng(2)
    base = rng.normal(0.0, 1.0, 300)
    d = S.paired_bootstrap(base + 0.5, base)
    assert d["diff"] == pytest.approx(0.5) and d["p"] < 0.01 and d["lo"] > 0
    noise = S.paired_bootstrap(base + rng.normal(0, 0.1, 300), base)
    assert noise["lo"] < 0 < noise["hi"]


def test_seed_interval_is_student_t():
    lo, hi = S.seed_ci([30.0, 35.0, 40.0])
    assert (lo + hi) / 2 == pytest.approx(35.0)
    assert hi - 35.0 == pytest.approx(4.303 * 5.0 / math.sqrt(3), rel=1e-3)
    assert math.isnan(S.seed_ci([1.0])[0])


def test_metric_intervals_from_per_episode_rows():
    rows = [{"episode_id": str(k), "SR": float(k % 4 == 0), "OS": float(k % 2 == 0), "NE": 2.0 + k % 5, "SPL": 0.5 * (k % 4 == 0)}
            for k in range(100)]
    iv = S.metric_intervals(rows)
    assert iv["SR"].value == pytest.approx(25.0) and iv["SR"].lo < 25.0 < iv["SR"].hi
    assert iv["NE"].value == pytest.approx(4.0) and iv["NE"].lo < 4.0 < iv["NE"].hi
    assert "nDTW" not in iv  # not in the rows
    assert iv["SR"].fmt() .startswith("25.0 [")

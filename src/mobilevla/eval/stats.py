"""Confidence intervals and paired tests for closed-loop results.

Every reported metric gets a 95% interval, and two rows are compared on the same episodes:

* ``wilson_ci(k, n)``: Wilson score interval of a rate (SR, OS);
* ``bootstrap_ci(values)``: percentile bootstrap over episodes of a mean (NE, SPL, nDTW);
* ``seed_ci(values)``: Student-t interval of a mean over training seeds;
* ``mcnemar_exact(a, b)``: exact (binomial) McNemar test of two paired success vectors;
* ``paired_bootstrap(a, b)``: bootstrap interval and two-sided p of the mean paired difference;
* ``compare_rows(a, b)``: all of the above for two per-episode logs, with a verdict;
* ``mean_rate_ci(groups)``: Wilson interval of a mean over tasks of success rates, on the
  effective number of episodes (Wilson on the pooled episodes when every task has as many);
* ``quard_intervals(q)`` / ``g1_intervals(g)``: every cell of the QUARD and G1 tables (Wilson
  per task or scenario, ``mean_rate_ci`` for the averages over tasks / scenarios).

Only numpy and the standard library; the bootstrap is seeded, so reports are reproducible.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Mapping, Sequence

import numpy as np

Z95 = 1.959963984540054
N_BOOT = 2000
ALPHA = 0.05


def wilson_ci(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a proportion ``k / n`` (as fractions in [0, 1])."""
    if n <= 0:
        return (float("nan"), float("nan"))
    if not 0 <= k <= n:
        raise ValueError(f"successes must be in 0..{n}, got {k}")
    return _wilson(k / n, n, z)


def _wilson(p: float, n: float, z: float = Z95) -> tuple[float, float]:
    """Wilson's interval of a rate ``p`` observed on ``n`` (possibly effective, fractional) trials."""
    den = 1.0 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(max(0.0, p * (1 - p)) / n + z * z / (4 * n * n)) / den
    # exact ends at p = 0 and p = 1 (the closed form leaves a rounding error there)
    return (0.0 if p <= 0.0 else max(0.0, mid - half), 1.0 if p >= 1.0 else min(1.0, mid + half))


def bootstrap_ci(values: Sequence[float], n_boot: int = N_BOOT, seed: int = 0) -> tuple[float, float]:
    """95% percentile bootstrap interval of the mean of ``values`` (resampling episodes)."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        return (float("nan"), float("nan"))
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(n_boot, x.size))].mean(axis=1)
    lo, hi = np.quantile(means, [ALPHA / 2, 1 - ALPHA / 2])
    return (float(lo), float(hi))


def seed_ci(values: Sequence[float]) -> tuple[float, float]:
    """95% Student-t interval of the mean over training seeds (nan for fewer than 2)."""
    x = np.asarray(values, dtype=np.float64)
    if x.size < 2:
        return (float("nan"), float("nan"))
    half = _t975(x.size - 1) * float(x.std(ddof=1)) / math.sqrt(x.size)
    return (float(x.mean() - half), float(x.mean() + half))


def _t975(df: int) -> float:
    """The 97.5% quantile of Student's t with ``df`` degrees of freedom."""
    table = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228}
    if df in table:
        return table[df]
    # Cornish-Fisher expansion around the normal quantile (error < 1e-3 for df > 10)
    z = Z95
    return z + (z ** 3 + z) / (4 * df) + (5 * z ** 5 + 16 * z ** 3 + 3 * z) / (96 * df * df)


def mcnemar_exact(a: Sequence[bool], b: Sequence[bool]) -> dict[str, Any]:
    """Exact McNemar test of paired binary outcomes: ``b01`` episodes only ``b`` solved,
    ``b10`` only ``a`` solved; the two-sided p of ``min(b01, b10)`` under Binomial(b01+b10, 1/2)."""
    if len(a) != len(b):
        raise ValueError(f"paired outcomes need the same episodes: {len(a)} against {len(b)}")
    b10 = sum(1 for x, y in zip(a, b) if x and not y)
    b01 = sum(1 for x, y in zip(a, b) if y and not x)
    n = b10 + b01
    if n == 0:
        return {"only_a": 0, "only_b": 0, "p": 1.0}
    k = min(b10, b01)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0 ** n
    return {"only_a": b10, "only_b": b01, "p": min(1.0, 2.0 * tail)}


def paired_bootstrap(a: Sequence[float], b: Sequence[float], n_boot: int = N_BOOT, seed: int = 0) -> dict[str, float]:
    """The mean of ``a - b`` over paired episodes, its 95% bootstrap interval, and a two-sided
    bootstrap p (twice the smaller share of resampled means on either side of 0)."""
    x = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    if x.size == 0:
        return {"diff": float("nan"), "lo": float("nan"), "hi": float("nan"), "p": float("nan")}
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, size=(n_boot, x.size))].mean(axis=1)
    lo, hi = np.quantile(means, [ALPHA / 2, 1 - ALPHA / 2])
    if np.all(x == 0):
        p = 1.0
    else:
        p = min(1.0, 2.0 * min(float((means <= 0).mean()), float((means >= 0).mean())))
    return {"diff": float(x.mean()), "lo": float(lo), "hi": float(hi), "p": p}


# --------------------------------------------------------------------------------------
# Per-episode logs -> intervals and comparisons
# --------------------------------------------------------------------------------------

RATE_METRICS = ("SR", "OS")  # Wilson
MEAN_METRICS = ("NE", "SPL", "nDTW", "SDTW")  # bootstrap over episodes


@dataclass
class Interval:
    value: float
    lo: float
    hi: float
    n: int

    def fmt(self, digits: int = 1) -> str:
        if math.isnan(self.lo):
            return f"{self.value:.{digits}f}"
        return f"{self.value:.{digits}f} [{self.lo:.{digits}f}, {self.hi:.{digits}f}]"


def episode_values(per_episode: Sequence[Mapping[str, Any]], metric: str) -> list[float]:
    """The metric's value per episode in report units (SR/OS/SPL/nDTW/SDTW x 100, NE in m),
    from rows of ``eval.metrics.vln_per_episode``."""
    scale = 1.0 if metric == "NE" else 100.0
    return [scale * float(r[metric]) for r in per_episode]


def metric_intervals(per_episode: Sequence[Mapping[str, Any]], metrics: Sequence[str] = RATE_METRICS + MEAN_METRICS) -> dict[str, Interval]:
    """95% intervals of VLN metrics from per-episode rows (``eval.metrics.vln_per_episode``)."""
    out: dict[str, Interval] = {}
    n = len(per_episode)
    for m in metrics:
        if not all(m in r for r in per_episode):
            continue
        v = episode_values(per_episode, m)
        mean = float(np.mean(v)) if v else float("nan")
        if m in RATE_METRICS:
            k = int(round(sum(x / 100.0 for x in v)))
            lo, hi = wilson_ci(k, n)
            out[m] = Interval(mean, 100.0 * lo, 100.0 * hi, n)
        else:
            lo, hi = bootstrap_ci(v)
            out[m] = Interval(mean, lo, hi, n)
    return out


@dataclass
class Comparison:
    """Row ``a`` against row ``b`` on the same episodes."""

    n: int
    sr_a: float
    sr_b: float
    only_a: int
    only_b: int
    p_mcnemar: float
    spl_diff: dict[str, float] | None  # None when the rows have no SPL (QUARD, G1)
    ne_diff: dict[str, float] | None
    verdict: str

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def compare_rows(a: Sequence[Mapping[str, Any]], b: Sequence[Mapping[str, Any]], alpha: float = 0.01) -> Comparison:
    """Paired comparison of two per-episode rows (matched by ``episode_id``): exact McNemar on
    success (``SR``), paired bootstrap on SPL and NE where every row has them (VLN rows; QUARD
    and G1 rows, ``eval.metrics.suite_rows_of_run``, carry the task's success only). The verdict is the McNemar test's at ``alpha``:
    "beats", "worse than" or "no difference detected"."""
    ib = {str(r["episode_id"]): r for r in b}
    ia = {str(r["episode_id"]): r for r in a}
    if set(ia) != set(ib):
        missing = sorted(set(ia) ^ set(ib))[:5]
        raise ValueError(f"paired comparison needs the same episodes in both rows; differing ids: {missing}")
    ids = sorted(ia)
    ra, rb = [ia[i] for i in ids], [ib[i] for i in ids]
    sa = [bool(r["SR"]) for r in ra]
    sb = [bool(r["SR"]) for r in rb]
    mc = mcnemar_exact(sa, sb)
    spl, ne = (paired_bootstrap(episode_values(ra, k), episode_values(rb, k)) if all(k in r for r in ra + rb) else None
               for k in ("SPL", "NE"))
    if mc["p"] < alpha:
        verdict = "beats" if mc["only_a"] > mc["only_b"] else "worse than"
    else:
        verdict = "no difference detected"
    n = len(ids)
    return Comparison(n, 100.0 * sum(sa) / max(1, n), 100.0 * sum(sb) / max(1, n), mc["only_a"], mc["only_b"], mc["p"],
                      spl, ne, verdict)


# --------------------------------------------------------------------------------------
# QUARD and G1 tables: intervals of the per-task rates and of their averages
# --------------------------------------------------------------------------------------


def mean_rate_ci(groups: Sequence[tuple[int, int]], z: float = Z95) -> tuple[float, float]:
    """95% interval of the mean over groups (tasks) of their success rates ``k / n``: Wilson's
    interval of that mean on the effective number of episodes ``n_eff = T^2 / sum(1 / n_t)``
    (the count whose binomial variance equals the mean's, ``p(1-p) sum(1/n_t) / T^2``). With the
    same count per task, as the suites run, this is exactly Wilson on the pooled episodes; unlike
    a bootstrap it does not collapse to a point when every task is at 0 or at 1."""
    groups = [(int(k), int(n)) for k, n in groups if n > 0]
    if not groups:
        return (float("nan"), float("nan"))
    for k, n in groups:
        if not 0 <= k <= n:
            raise ValueError(f"successes must be in 0..{n}, got {k}")
    t = len(groups)
    mean = sum(k / n for k, n in groups) / t
    n_eff = t * t / sum(1.0 / n for _, n in groups)
    return _wilson(mean, n_eff, z)


def _count(rate: float, n: int) -> int:
    return int(round(float(rate) * n))


def quard_intervals(q: Mapping[str, Any]) -> dict[str, tuple[float, float]]:
    """95% intervals (0-1) of a ``QUARD`` metrics object (``eval.metrics.quard_rates``): Wilson
    for each task's rate over its episodes; for ``Average`` (the mean over tasks) ``mean_rate_ci``
    (Wilson on the pooled episodes when the tasks have as many each). Empty when the object has no per-task episode counts."""
    counts = q.get("episodes")
    if not isinstance(counts, Mapping):
        return {}
    out: dict[str, tuple[float, float]] = {}
    groups = []
    for task, n in counts.items():
        k = _count(q[task], int(n))
        out[task] = wilson_ci(k, int(n))
        groups.append((k, int(n)))
    out["Average"] = mean_rate_ci(groups)
    return out


def g1_intervals(g: Mapping[str, Any]) -> dict[str, Any]:
    """95% intervals (0-1) of a ``G1`` metrics object (``eval.metrics.g1_rates``): per scenario
    Wilson for Nav. (over its episodes), Manip. (over the episodes whose navigation succeeded) and
    Full; for ``Full Avg`` (the mean over scenarios) ``mean_rate_ci`` over the scenarios."""
    out: dict[str, Any] = {}
    groups = []
    for s, d in g.items():
        if not isinstance(d, Mapping) or "episodes" not in d:
            continue
        n = int(d["episodes"])
        k_nav = _count(d["Nav"], n)
        out[s] = {"Nav": wilson_ci(k_nav, n), "Full": wilson_ci(int(d["successful"]), n)}
        if d.get("Manip") is not None and k_nav:
            out[s]["Manip"] = wilson_ci(_count(d["Manip"], k_nav), k_nav)
        groups.append((int(d["successful"]), n))
    if groups:
        out["Full Avg"] = mean_rate_ci(groups)
    return out


__all__ = ["wilson_ci", "bootstrap_ci", "seed_ci", "mcnemar_exact", "paired_bootstrap", "metric_intervals",
           "compare_rows", "Comparison", "Interval", "episode_values", "mean_rate_ci", "quard_intervals",
           "g1_intervals"]

"""Benchmark metrics as pure functions: VLN-CE (NE, OS, SR, SPL, PL, nDTW, SDTW), QUARD and G1.

The VLN-CE definitions follow jacobkrantz/VLN-CE ``habitat_extensions/measures.py`` and
habitat-lab v0.1.7 ``tasks/nav/nav.py`` (see ``docs/benchmarks.md``):

* NE   = geodesic distance from the final position to the goal.
* SR   = 1 if STOP was called and NE < 3.0 m (strict), else 0. An episode cut off at the step
  limit fails whatever its distance.
* OS   = 1 if the geodesic distance to the goal was < 3.0 m at any step (no STOP needed).
* PL   = sum of 3-D Euclidean distances between successive agent positions.
* SPL  = SR * d0 / max(d0, PL), d0 the geodesic start-to-goal distance at reset.
* nDTW = exp(-DTW(agent, reference) / (|reference| * 3.0)); agent positions are appended only
  when they change (a turn in place adds nothing); DTW is exact or ``fastdtw`` radius 1
  (VLN-CE's default).
* SDTW = SR * nDTW.

Every aggregate is the plain mean over episodes. Positions are used as given (3-D; for the
R2R-CE convention y is up, which Euclidean distances do not care about).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

SUCCESS_DISTANCE_M = 3.0
VLN_KEYS = ("NE", "OS", "SR", "SPL", "nDTW", "SDTW", "PL")
DTW_MODES = ("exact", "fast")


# --------------------------------------------------------------------------------------
# Path primitives
# --------------------------------------------------------------------------------------


def _as_points(points: Sequence[Sequence[float]], what: str) -> np.ndarray:
    a = np.asarray(points, dtype=np.float64)
    if a.ndim != 2 or a.shape[0] == 0:
        raise ValueError(f"{what} must be a non-empty list of [x, y, z] points, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} contains non-finite coordinates")
    return a


def path_length(positions: Sequence[Sequence[float]]) -> float:
    """PL: sum of Euclidean distances between successive positions (0 for one position)."""
    a = _as_points(positions, "positions")
    if len(a) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(a, axis=0), axis=1).sum())


def dedup_consecutive(positions: Sequence[Sequence[float]]) -> list[list[float]]:
    """Keep a position only when it differs from the previous kept one (VLN-CE's NDTW rule)."""
    out: list[list[float]] = []
    for p in positions:
        q = [float(v) for v in p]
        if not out or q != out[-1]:
            out.append(q)
    return out


def dtw_exact(a: Sequence[Sequence[float]], b: Sequence[Sequence[float]]) -> float:
    """Exact dynamic time warping distance with Euclidean point cost (steps: i+1, j+1, both)."""
    x = _as_points(a, "agent path")
    y = _as_points(b, "reference path")
    cost = np.linalg.norm(x[:, None, :] - y[None, :, :], axis=2)  # (n, m)
    n, m = cost.shape
    prev = np.full(m + 1, math.inf)
    prev[0] = 0.0
    for i in range(n):
        cur = np.empty(m + 1)
        cur[0] = math.inf
        # diagonal / vertical moves vectorised; the horizontal move is a running recurrence.
        best_up = np.minimum(prev[1:], prev[:-1]) + cost[i]
        row = cost[i]
        left = math.inf
        for j in range(m):
            v = best_up[j]
            h = left + row[j]
            left = v if v < h else h
            cur[j + 1] = left
        prev = cur
    return float(prev[m])


def dtw_fast(a: Sequence[Sequence[float]], b: Sequence[Sequence[float]], radius: int = 1) -> float:
    """``fastdtw`` (approximate, radius 1 by default), as VLN-CE's NDTW measure computes it."""
    from fastdtw import fastdtw

    x = _as_points(a, "agent path")
    y = _as_points(b, "reference path")
    dist, _ = fastdtw(x, y, radius=radius, dist=lambda p, q: float(np.linalg.norm(p - q)))
    return float(dist)


def ndtw(
    positions: Sequence[Sequence[float]],
    reference: Sequence[Sequence[float]],
    success_distance: float = SUCCESS_DISTANCE_M,
    dtw: str = "fast",
) -> float:
    """nDTW = exp(-DTW(dedup(positions), reference) / (|reference| * success_distance))."""
    if dtw not in DTW_MODES:
        raise ValueError(f"dtw must be one of {DTW_MODES}, got {dtw!r}")
    ref = _as_points(reference, "reference locations")
    agent = dedup_consecutive(positions)
    d = dtw_exact(agent, ref) if dtw == "exact" else dtw_fast(agent, ref)
    return float(math.exp(-d / (len(ref) * success_distance)))


# --------------------------------------------------------------------------------------
# Per-episode VLN-CE metrics
# --------------------------------------------------------------------------------------


def vln_episode_metrics(
    positions: Sequence[Sequence[float]],
    geodesic_distances: Sequence[float],
    stopped: bool,
    reference: Sequence[Sequence[float]] | None = None,
    success_distance: float = SUCCESS_DISTANCE_M,
    dtw: str = "fast",
) -> dict[str, float]:
    """NE, OS, SR, SPL, PL (and nDTW, SDTW when ``reference`` is given) of one episode.

    ``positions`` and ``geodesic_distances`` have one entry per step, the reset first.
    SPL with d0 = 0 and PL = 0 (start inside the goal, never moved) is SR (0/0 taken as 1).
    """
    pos = _as_points(positions, "positions")
    geo = np.asarray(geodesic_distances, dtype=np.float64)
    if geo.ndim != 1 or geo.size == 0:
        raise ValueError("geodesic_distances must be a non-empty list of numbers")
    if geo.size != len(pos):
        raise ValueError(f"geodesic_distances has {geo.size} entries but positions has {len(pos)}; need one per step")
    if not np.all(np.isfinite(geo)) or np.any(geo < 0):
        raise ValueError("geodesic_distances must be finite and >= 0")
    ne = float(geo[-1])
    sr = 1.0 if (bool(stopped) and ne < success_distance) else 0.0
    os_ = 1.0 if bool(np.any(geo < success_distance)) else 0.0
    pl = path_length(pos)
    d0 = float(geo[0])
    denom = max(d0, pl)
    spl = sr * (d0 / denom) if denom > 0 else sr
    out = {"NE": ne, "OS": os_, "SR": sr, "SPL": float(spl), "PL": pl}
    if reference is not None:
        n = ndtw(pos, reference, success_distance=success_distance, dtw=dtw)
        out["nDTW"] = n
        out["SDTW"] = sr * n
    return out


def mean_metrics(per_episode: Iterable[Mapping[str, float]], keys: Sequence[str] = VLN_KEYS) -> dict[str, Any]:
    """Plain mean of each key over episodes; ``episodes`` is the count. Missing keys are skipped."""
    rows = list(per_episode)
    out: dict[str, Any] = {}
    for k in keys:
        vals = [float(r[k]) for r in rows if k in r]
        if vals:
            out[k] = float(np.mean(vals))
    out["episodes"] = len(rows)
    return out


# --------------------------------------------------------------------------------------
# Logs (design.md section 4) -> VLN-CE metrics
# --------------------------------------------------------------------------------------


def validate_log_record(rec: Any, where: str) -> None:
    """Raise ``ValueError`` naming ``where`` (``FILE:LINE``) and the field when a log line is bad."""
    if not isinstance(rec, dict):
        raise ValueError(f"{where}: a log line must be a JSON object")
    for key, kind in (("episode_id", (str, int)), ("positions", list), ("geodesic_distances", list), ("stopped", bool)):
        if key not in rec:
            raise ValueError(f"{where}: {key}: missing")
        if not isinstance(rec[key], kind) or (key == "episode_id" and isinstance(rec[key], bool)):
            raise ValueError(f"{where}: {key}: wrong type {type(rec[key]).__name__}")
    pos = rec["positions"]
    if not pos:
        raise ValueError(f"{where}: positions: empty (the reset position comes first)")
    for i, p in enumerate(pos):
        if not isinstance(p, list) or len(p) != 3 or not all(_is_number(v) for v in p):
            raise ValueError(f"{where}: positions[{i}]: must be [x, y, z] numbers")
    geo = rec["geodesic_distances"]
    if len(geo) != len(pos):
        raise ValueError(
            f"{where}: geodesic_distances: {len(geo)} entries for {len(pos)} positions (need one per step)"
        )
    for i, d in enumerate(geo):
        if not _is_number(d) or d < 0:
            raise ValueError(f"{where}: geodesic_distances[{i}]: must be a finite number >= 0")


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def vln_metrics_from_logs(
    records: Sequence[Mapping[str, Any]],
    gt: Mapping[str, Any] | None,
    dtw: str = "fast",
    success_distance: float = SUCCESS_DISTANCE_M,
    where: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Mean NE, OS, SR, SPL, PL, nDTW, SDTW over log records (``episodes`` = count).

    ``gt`` maps episode ids (strings) to ``{"locations": [...]}``; every logged episode must be
    in it when given. Without ``gt``, nDTW and SDTW are left out.
    """
    return mean_metrics(vln_per_episode(records, gt, dtw, success_distance, where))


def _run_log(run: str | Path) -> list[tuple[str, Any]]:
    """``(FILE:LINE, record)`` of a run folder's ``episodes.jsonl`` (or of that file itself)."""
    from ..io import read_jsonl

    p = Path(run)
    log = p / "episodes.jsonl" if p.is_dir() or not p.suffix else p
    return read_jsonl(log) if log.exists() else []


OUTCOME_KIND = "episode-outcome"  # the ``kind`` of an outcomes file's lines (``outcome_records``)
_OUTCOME_FIELDS = {"SR": (0.0, 1.0), "OS": (0.0, 1.0), "NE": (0.0, None), "SPL": (0.0, 1.0), "PL": (0.0, None),
                   "Nav": (0.0, 1.0), "Manip": (0.0, 1.0)}


def outcome_records(rows: Sequence[Mapping[str, Any]], endings: Sequence[str | None] | None = None) -> list[dict[str, Any]]:
    """The lines of an outcomes file: each per-episode row (``suite_rows_of_run``) with ``kind``
    and, where given, how the episode ended (``eval.browser.failure_cause``, None: success). A
    few dozen bytes per episode instead of the log's trajectories: enough for intervals and
    paired tests against runs made later or elsewhere (``suite_rows_of_run`` reads them back)."""
    out = []
    for k, r in enumerate(rows):
        rec = {"kind": OUTCOME_KIND, **{key: r[key] for key in r if key == "episode_id" or key in _OUTCOME_FIELDS
                                        or key in ("task", "scenario")}}
        if endings is not None:
            rec["ending"] = endings[k] or "success"
        out.append(rec)
    return out


def _outcome_rows(recs: list[tuple[str, Any]]) -> list[dict[str, Any]]:
    """The rows of an outcomes file (``outcome_records``), checked; errors name FILE:LINE and the field."""
    rows = []
    for w, r in recs:
        if not isinstance(r, dict) or r.get("kind") != OUTCOME_KIND:
            raise ValueError(f"{w}: kind: every line of an outcomes file is an {OUTCOME_KIND!r} record")
        row: dict[str, Any] = {"episode_id": str(_require(r, "episode_id", (str, int), w))}
        _require(r, "SR", (int, float), w)
        for key, (lo, hi) in _OUTCOME_FIELDS.items():
            if key in r:
                v = r[key]
                if isinstance(v, bool) or not isinstance(v, (int, float)) or v < lo or (hi is not None and v > hi):
                    raise ValueError(f"{w}: {key}: {v!r} is not a number in [{lo}, {hi if hi is not None else 'inf'}]")
                row[key] = float(v)
        for key in ("task", "scenario"):
            if key in r:
                row[key] = str(r[key])
        rows.append(row)
    return rows


def _is_outcomes(recs: list[tuple[str, Any]]) -> bool:
    return bool(recs) and isinstance(recs[0][1], dict) and recs[0][1].get("kind") == OUTCOME_KIND


def vln_rows_of_run(run: str | Path) -> list[dict[str, Any]]:
    """``vln_per_episode`` of a run folder's ``episodes.jsonl`` (or of that file itself, or the
    rows of an outcomes file), without nDTW; an empty list when the run has no log. Errors name
    FILE:LINE."""
    recs = _run_log(run)
    if _is_outcomes(recs):
        return _outcome_rows(recs)
    return vln_per_episode([r for _, r in recs], None, where=[w for w, _ in recs]) if recs else []


def suite_rows_of_run(run: str | Path) -> list[dict[str, Any]]:
    """The per-episode rows that intervals and paired tests read (``eval.stats``), by the log's
    suite: VLN logs give ``vln_rows_of_run``'s rows; QUARD logs ``{"episode_id", "task", "SR"}``
    with ``SR`` the task's own success (1.0 / 0.0); G1 logs also ``"scenario"``, ``"Nav"`` and
    ``"Manip"``, with ``SR`` the full task (Nav. and Manip. in the same episode). An empty list
    when the run has no log; errors name FILE:LINE and the field. An outcomes file
    (``outcome_records``) gives its rows back."""
    recs = _run_log(run)
    if _is_outcomes(recs):
        return _outcome_rows(recs)
    suites = {str(r.get("suite", "")) if isinstance(r, dict) else "" for _, r in recs}
    if not suites & {"quard", "g1"}:
        return vln_per_episode([r for _, r in recs], None, where=[w for w, _ in recs]) if recs else []
    if len(suites) > 1:
        raise ValueError(f"{recs[0][0].rpartition(':')[0]}: the log mixes suites {sorted(suites)}; evaluate one suite per log")
    rows = []
    for w, r in recs:
        if not isinstance(r, dict):
            raise ValueError(f"{w}: a log line must be a JSON object")
        eid = _require(r, "episode_id", (str, int), w)
        row: dict[str, Any] = {"episode_id": str(eid), "task": _require(r, "task", str, w)}
        if suites == {"g1"}:
            row["scenario"] = _require(r, "scenario", str, w)
            row["Nav"] = float(_require(r, "nav_success", bool, w))
            row["Manip"] = float(_require(r, "manip_success", bool, w))
        row["SR"] = float(_require(r, "success", bool, w))
        rows.append(row)
    return rows


def vln_per_episode(
    records: Sequence[Mapping[str, Any]],
    gt: Mapping[str, Any] | None,
    dtw: str = "fast",
    success_distance: float = SUCCESS_DISTANCE_M,
    where: Sequence[str] | None = None,
) -> list[dict[str, Any]]:
    """``vln_episode_metrics`` of every log record, with its ``episode_id`` (the rows that
    confidence intervals and paired tests are computed from, ``eval.stats``)."""
    rows = []
    for k, rec in enumerate(records):
        w = where[k] if where else f"record {k}"
        validate_log_record(rec, w)
        ref = None
        if gt is not None:
            eid = str(rec["episode_id"])
            if eid not in gt:
                raise ValueError(f"{w}: episode_id: {eid!r} is not in the gt file")
            entry = gt[eid]
            if not isinstance(entry, dict) or "locations" not in entry:
                raise ValueError(f"gt[{eid!r}]: locations: missing")
            ref = entry["locations"]
        row: dict[str, Any] = {"episode_id": str(rec["episode_id"])}
        row.update(vln_episode_metrics(rec["positions"], rec["geodesic_distances"], rec["stopped"], ref, success_distance, dtw))
        rows.append(row)
    return rows


# --------------------------------------------------------------------------------------
# QUARD and G1 rates
# --------------------------------------------------------------------------------------


def quard_rates(results: Iterable[tuple[str, bool]], tasks: Sequence[str] | None = None) -> dict[str, Any]:
    """Per-task success rate and ``Average``: the mean over tasks (not over episodes), as the paper.

    ``results``: ``(task, success)`` pairs. ``tasks`` fixes the task order and which tasks count;
    a listed task without episodes raises.
    """
    by: dict[str, list[bool]] = {}
    for task, ok in results:
        by.setdefault(str(task), []).append(bool(ok))
    names = list(tasks) if tasks is not None else sorted(by)
    out: dict[str, Any] = {}
    for t in names:
        if t not in by:
            raise ValueError(f"QUARD task {t!r} has no episodes")
        out[t] = float(np.mean(by[t]))
    out["Average"] = float(np.mean([out[t] for t in names])) if names else float("nan")
    out["episodes"] = {t: len(by[t]) for t in names}
    return out


QUARD_ORDER = ("distinguish", "go_to", "go_avoid", "go_through", "crawl", "unload")  # the paper's table order
G1_ORDER = ("tabletop", "shelf", "cluttered")
G1_FAILURES = ("grounding", "navigation", "grasping", "manipulation", "control")


@dataclass
class G1Outcome:
    """One G1 episode's result: navigation success, manipulation success, the failure cause."""

    scenario: str
    task: str
    nav_success: bool
    manip_success: bool
    failure: str | None = None  # one of G1_FAILURES when the full task failed

    @property
    def full_success(self) -> bool:
        return self.nav_success and self.manip_success


def g1_rates(outcomes: Iterable[G1Outcome], scenarios: Sequence[str] | None = None) -> dict[str, Any]:
    """The paper's G1 table per scenario: Nav., Manip. (conditional on Nav.), Full, failure counts.

    Manip. is the manipulation success rate over the episodes whose navigation succeeded
    (``None`` when none did); Full needs both in the same episode; ``Full Avg.`` is the mean of
    the scenarios' Full rates. Rates are on a 0-1 scale.
    """
    by: dict[str, list[G1Outcome]] = {}
    for o in outcomes:
        if o.failure is not None and o.failure not in G1_FAILURES:
            raise ValueError(f"G1 failure {o.failure!r} is not one of {G1_FAILURES}")
        if o.full_success and o.failure is not None:
            raise ValueError(f"G1 episode of {o.scenario}/{o.task} succeeded but has failure {o.failure!r}")
        by.setdefault(o.scenario, []).append(o)
    names = list(scenarios) if scenarios is not None else sorted(by)
    out: dict[str, Any] = {}
    fulls = []
    for s in names:
        eps = by.get(s, [])
        if not eps:
            raise ValueError(f"G1 scenario {s!r} has no episodes")
        nav = [e for e in eps if e.nav_success]
        full = sum(e.full_success for e in eps)
        fails = {f: sum(1 for e in eps if e.failure == f) for f in G1_FAILURES}
        out[s] = {
            "Nav": len(nav) / len(eps),
            "Manip": (sum(e.manip_success for e in nav) / len(nav)) if nav else None,
            "Full": full / len(eps),
            "episodes": len(eps),
            "tasks": len({e.task for e in eps}),
            "successful": full,
            "failures": fails,
        }
        fulls.append(full / len(eps))
    out["Full Avg"] = float(np.mean(fulls)) if fulls else float("nan")
    return out


def _require(rec: Mapping[str, Any], key: str, kind: Any, where: str) -> Any:
    if key not in rec:
        raise ValueError(f"{where}: {key}: missing")
    if not isinstance(rec[key], kind):
        raise ValueError(f"{where}: {key}: wrong type {type(rec[key]).__name__}")
    return rec[key]


def suite_metrics_from_logs(
    records: Sequence[Mapping[str, Any]],
    gt: Mapping[str, Any] | None = None,
    dtw: str = "fast",
    where: Sequence[str] | None = None,
) -> dict[str, Any]:
    """The metrics JSON of a log: VLN-CE metrics always; plus QUARD or G1 rates by ``suite``.

    Logs whose records carry ``"suite": "quard"`` (with ``task`` and ``success``) add a
    ``QUARD`` object; ``"suite": "g1"`` (with ``scenario``, ``task``, ``nav_success``,
    ``manip_success``, ``failure``) adds a ``G1`` object.
    """
    where = list(where) if where else [f"record {k}" for k in range(len(records))]
    rows = vln_per_episode(records, gt, dtw=dtw, where=where)
    out = mean_metrics(rows)
    if rows:
        from .stats import metric_intervals

        # 95% intervals (Wilson for SR / OS, bootstrap over episodes for the means), as 0-1
        # rates and metres like the means
        out["ci95"] = {k: [iv.lo / (1.0 if k == "NE" else 100.0), iv.hi / (1.0 if k == "NE" else 100.0)]
                       for k, iv in metric_intervals(rows).items()}
    suites = {str(r.get("suite", "")) for r in records}
    if len(suites) > 1:
        raise ValueError(f"the log mixes suites {sorted(suites)}; evaluate one suite per log")
    suite = suites.pop() if suites else ""
    if suite == "quard":
        pairs = [(_require(r, "task", str, w), _require(r, "success", bool, w)) for r, w in zip(records, where)]
        present = {t for t, _ in pairs}
        order = [t for t in QUARD_ORDER if t in present] + sorted(present - set(QUARD_ORDER))
        out["QUARD"] = quard_rates(pairs, tasks=order)
    elif suite == "g1":
        outs = []
        for r, w in zip(records, where):
            fail = r.get("failure")
            if fail is not None and not isinstance(fail, str):
                raise ValueError(f"{w}: failure: must be a string or null")
            outs.append(
                G1Outcome(
                    _require(r, "scenario", str, w),
                    _require(r, "task", str, w),
                    _require(r, "nav_success", bool, w),
                    _require(r, "manip_success", bool, w),
                    fail,
                )
            )
        present = {o.scenario for o in outs}
        out["G1"] = g1_rates(outs, [s for s in G1_ORDER if s in present] + sorted(present - set(G1_ORDER)))
    if suite:
        out["suite"] = suite
    return out


__all__ = [
    "outcome_records",
    "OUTCOME_KIND",
    "suite_metrics_from_logs",
    "SUCCESS_DISTANCE_M",
    "VLN_KEYS",
    "path_length",
    "dedup_consecutive",
    "dtw_exact",
    "dtw_fast",
    "ndtw",
    "vln_episode_metrics",
    "mean_metrics",
    "validate_log_record",
    "vln_metrics_from_logs",
    "vln_rows_of_run",
    "suite_rows_of_run",
    "quard_rates",
    "G1_FAILURES",
    "G1Outcome",
    "g1_rates",
]

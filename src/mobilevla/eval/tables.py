"""Paper-style tables (Markdown) of evaluation runs, in the layouts of the paper's tables, with
the paper's own row beside ours:

* ``vln_table``: Tab. "Comparison on VLN-CE Val-Unseen" (R2R-CE NE OS SR SPL | RxR-CE NE SR
  SPL nDTW), SR/OS/SPL/nDTW in percent as the paper prints them;
* ``quard_table``: Tab. "Overall performance on QUARD" (six tasks + Average, 0-1);
* ``g1_table`` / ``g1_failure_table``: Tab. "mobile manipulation on Unitree G1" (Nav. Manip.
  Full per scenario, Full Avg., percent) and its evaluation-scale / failure-breakdown table;
  both with 95% intervals and, for the model's rows, the paired test against the baselines
  (``paired_cell``);
* ``deployment_table``: Tab. "Deployment statistics and failure analysis" (tasks, trials,
  episodes, latency mean +- std in ms, failure breakdown) from the runs' per-step timings;
* ``ablation_table``: an ablation table, the paper's columns beside ours.

A measured cell of one evaluation set is ``value [95% interval]`` (``eval.stats``), one over
several folds (seeds) is ``mean ± std``; a cell that was not measured is
``n/r`` (not run), one the paper does not report is ``-``. Runs are named
``<policy>-<suite>-f<fold>`` (``split_run_name``, ``group_runs``).
"""

from __future__ import annotations

import math
from typing import Any, Iterable, Mapping, Sequence

# --------------------------------------------------------------------------------------
# The paper's numbers (MobileVLA-R1 2.0, Experiments)
# --------------------------------------------------------------------------------------

PAPER_VLN = {  # Tab. vlnce: R2R NE OS SR SPL, RxR NE SR SPL nDTW
    "MobileVLA-R1": {"r2r": {"NE": 4.05, "OS": 69.7, "SR": 68.3, "SPL": 65.2}, "rxr": {"NE": 3.92, "SR": 71.5, "SPL": 66.8, "nDTW": 76.1}},
    "MobileVLA-R1 2.0": {"r2r": {"NE": 3.86, "OS": 71.2, "SR": 69.8, "SPL": 66.9}, "rxr": {"NE": 3.71, "SR": 73.1, "SPL": 68.5, "nDTW": 77.6}},
}
QUARD_TASKS = ("distinguish", "go_to", "go_avoid", "go_through", "crawl", "unload")
QUARD_HEAD = ("Distinguish", "Go-to", "Go-avoid", "Go-through", "Crawl", "Unload")
PAPER_QUARD = {
    "MobileVLA-R1": (0.92, 0.89, 0.71, 0.65, 0.58, 0.44, 0.70),
    "MobileVLA-R1 2.0": (0.95, 0.92, 0.77, 0.72, 0.66, 0.56, 0.76),
}
G1_SCENARIOS = ("tabletop", "shelf", "cluttered")
G1_HEAD = ("Tabletop", "Shelf/Cabinet", "Cluttered")
PAPER_G1 = {  # Nav Manip Full x 3 scenarios, Full Avg (percent)
    "MobileVLA-R1": (80.0, 71.9, 57.5, 72.5, 65.5, 47.5, 65.0, 53.8, 35.0, 46.7),
    "MobileVLA-R1 2.0": (85.0, 79.4, 67.5, 77.5, 74.2, 57.5, 70.0, 64.3, 45.0, 56.7),
}
G1_FAIL_HEAD = {"grounding": "Ground.", "navigation": "Nav.", "grasping": "Grasp", "manipulation": "Manip.", "control": "Ctrl."}
PAPER_DEPLOY_MS = "205-245 ms (210±14 ... 245±24; 8B on a remote H20)"

POLICY_LABELS = {
    "random": "Random",
    "forward": "Forward-only",
    "oracle": "Oracle (expert, privileged)",
    "model-decoder": "Ours, tiny (learned decoder)",
    "model-parsing": "Ours, tiny (deterministic parsing)",
}


# --------------------------------------------------------------------------------------
# Cells
# --------------------------------------------------------------------------------------


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    vals = [float(v) for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    if not vals:
        return float("nan"), float("nan")
    m = sum(vals) / len(vals)
    sd = math.sqrt(sum((v - m) ** 2 for v in vals) / (len(vals) - 1)) if len(vals) > 1 else 0.0
    return m, sd


def cell(values: Sequence[float] | float | None, scale: float = 1.0, digits: int = 1) -> str:
    """``mean ± std`` of several folds (``mean`` for one); ``n/r`` when nothing was measured."""
    if values is None:
        return "n/r"
    if isinstance(values, (int, float)):
        values = [values]
    vals = [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    if not vals:
        return "n/r"
    m, sd = mean_std([v * scale for v in vals])
    return f"{m:.{digits}f}" if len(vals) == 1 else f"{m:.{digits}f} ± {sd:.{digits}f}"


def ci_cell(value: float | None, ci: Sequence[float], scale: float = 1.0, digits: int = 1) -> str:
    """``value [lo, hi]``: one evaluation set with its 95% interval."""
    if value is None:
        return "n/r"
    return f"{value * scale:.{digits}f} [{ci[0] * scale:.{digits}f}, {ci[1] * scale:.{digits}f}]"


def _paper(v: float | None, digits: int = 1) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def md_table(head: Sequence[str], rows: Iterable[Sequence[str]], align: Sequence[str] | None = None) -> str:
    head = list(head)
    align = list(align) if align else ["l"] + ["r"] * (len(head) - 1)
    sep = ["---:" if a == "r" else ":---:" if a == "c" else "---" for a in align]
    lines = ["| " + " | ".join(head) + " |", "| " + " | ".join(sep) + " |"]
    for r in rows:
        lines.append("| " + " | ".join(str(c) for c in r) + " |")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------
# Grouping runs: name "<policy>-<suite>-f<fold>" -> metrics
# --------------------------------------------------------------------------------------


def split_run_name(name: str) -> tuple[str, str, int]:
    """``model-decoder-r2r-f0`` -> (``model-decoder``, ``r2r``, 0)."""
    head, _, fold = name.rpartition("-f")
    policy, _, suite = head.rpartition("-")
    return policy, suite, int(fold) if fold.isdigit() else 0


def group_runs(runs: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, list[Mapping[str, Any]]]]:
    """``{policy: {suite: [metrics of each fold, in fold order]}}``."""
    out: dict[str, dict[str, list[tuple[int, Mapping[str, Any]]]]] = {}
    for name, m in runs.items():
        policy, suite, fold = split_run_name(name)
        out.setdefault(policy, {}).setdefault(suite, []).append((fold, m))
    return {p: {s: [m for _, m in sorted(v, key=lambda t: t[0])] for s, v in d.items()} for p, d in out.items()}


def _order(policies: Iterable[str]) -> list[str]:
    pref = ["random", "forward", "oracle", "model-parsing", "model-decoder"]
    ps = list(policies)
    return [p for p in pref if p in ps] + sorted(p for p in ps if p not in pref)


def policy_label(policy: str, labels: Mapping[str, str] | None = None) -> str:
    return (labels or {}).get(policy) or POLICY_LABELS.get(policy, policy)


# --------------------------------------------------------------------------------------
# Tables
# --------------------------------------------------------------------------------------


def vln_table(runs: Mapping[str, Mapping[str, Any]], labels: Mapping[str, str] | None = None, paper: bool = True) -> str:
    """Tab. vlnce layout. Each run's metrics: ``NE, OS, SR, SPL, nDTW`` (0-1 rates)."""
    g = group_runs(runs)
    head = ["Method", "R2R NE↓", "R2R OS↑", "R2R SR↑", "R2R SPL↑", "RxR NE↓", "RxR SR↑", "RxR SPL↑", "RxR nDTW↑"]
    rows = []
    if paper:
        for name, d in PAPER_VLN.items():
            r, x = d["r2r"], d["rxr"]
            rows.append([f"{name} (paper, 8B, R2R-CE/RxR-CE)", _paper(r["NE"], 2), _paper(r["OS"]), _paper(r["SR"]), _paper(r["SPL"]),
                         _paper(x["NE"], 2), _paper(x["SR"]), _paper(x["SPL"]), _paper(x["nDTW"])])
    for p in _order(g):
        r2r, rxr = g[p].get("r2r"), g[p].get("rxr")
        if not r2r and not rxr:
            continue

        def col(ms, key, scale=100.0, digits=1):
            if ms and len(ms) == 1 and key in ms[0].get("ci95", {}):
                return ci_cell(ms[0].get(key), ms[0]["ci95"][key], scale, digits)
            return cell([m.get(key) for m in ms], scale, digits) if ms else "n/r"

        rows.append([policy_label(p, labels), col(r2r, "NE", 1.0, 2), col(r2r, "OS"), col(r2r, "SR"), col(r2r, "SPL"),
                     col(rxr, "NE", 1.0, 2), col(rxr, "SR"), col(rxr, "SPL"), col(rxr, "nDTW")])
    return md_table(head, rows)


PAIRED_HEAD = "vs. Forward-only / Random"


def paired_cell(c: Mapping[str, Any] | None) -> str:
    """A model row's paired comparison with forward-only and random on the same episodes
    (``eval.report.claim``): ``ours-only:theirs-only p=...`` per baseline (exact McNemar on
    success); ``–`` when not measured."""
    if not c or not c.get("measured"):
        return "–"
    parts = [f"{c[b]['only_a']}:{c[b]['only_b']} p={c[b]['p_mcnemar']:.2g}" if c.get(b) else "n/r" for b in ("forward", "random")]
    return " / ".join(parts)


def _ci_or_folds(values: Sequence[Any], ci: Sequence[float] | None, scale: float, digits: int) -> str:
    """One fold with its interval: ``value [lo, hi]``; several folds: ``mean ± std``."""
    if len(values) == 1 and ci is not None and values[0] is not None and not math.isnan(ci[0]):
        return ci_cell(values[0], ci, scale, digits)
    return cell(list(values), scale, digits)


def _with_paired(head: list[str], rows: list[list[str]], paired: Mapping[str, Mapping[str, Any]] | None,
                 policies: Sequence[str | None]) -> tuple[list[str], list[list[str]]]:
    if not paired:
        return head, rows
    return head + [PAIRED_HEAD], [r + [paired_cell(paired.get(p)) if p else "–"] for r, p in zip(rows, policies)]


def quard_table(runs: Mapping[str, Mapping[str, Any]], labels: Mapping[str, str] | None = None, paper: bool = True,
                paired: Mapping[str, Mapping[str, Any]] | None = None) -> str:
    """Tab. exp_baseline layout: success rate per task (0-1) and the mean over the six tasks.
    One evaluation set: ``value [95% interval]`` (``eval.stats.quard_intervals``: Wilson per task,
    ``mean_rate_ci`` for the Average: Wilson on the pooled episodes when each task has as many). ``paired``: ``{policy: claim}``
    (``eval.report.claim``) adds the last column, the paired test against forward-only and random."""
    from .stats import quard_intervals

    g = group_runs(runs)
    head = ["Method", *QUARD_HEAD, "Average"]
    rows, who = [], []
    if paper:
        for name, vals in PAPER_QUARD.items():
            rows.append([f"{name} (paper)", *(f"{v:.2f}" for v in vals)])
            who.append(None)
    for p in _order(g):
        ms = [m["QUARD"] for m in g[p].get("quard", []) if "QUARD" in m]
        if not ms:
            continue
        ci = quard_intervals(ms[0]) if len(ms) == 1 else {}
        rows.append([policy_label(p, labels), *(_ci_or_folds([m.get(t) for m in ms], ci.get(t), 1.0, 2) for t in (*QUARD_TASKS, "Average"))])
        who.append(p)
    return md_table(*_with_paired(head, rows, paired, who))


def g1_table(runs: Mapping[str, Mapping[str, Any]], labels: Mapping[str, str] | None = None, paper: bool = True,
             paired: Mapping[str, Mapping[str, Any]] | None = None) -> str:
    """Tab. g1_real layout: Nav. / Manip. (conditional on Nav.) / Full per scenario, Full Avg. (percent).
    One evaluation set: ``value [95% interval]`` (``eval.stats.g1_intervals``: Wilson per cell,
    ``mean_rate_ci`` over the scenarios for Full Avg.). ``paired``: as in ``quard_table`` (on Full)."""
    from .stats import g1_intervals

    g = group_runs(runs)
    head = ["Method"] + [f"{s} {k}" for s in G1_HEAD for k in ("Nav.", "Manip.", "Full")] + ["Full Avg."]
    rows, who = [], []
    if paper:
        for name, vals in PAPER_G1.items():
            rows.append([f"{name} (paper, real G1)", *(f"{v:.1f}" for v in vals)])
            who.append(None)
    for p in _order(g):
        ms = [m["G1"] for m in g[p].get("g1", []) if "G1" in m]
        if not ms:
            continue
        ci = g1_intervals(ms[0]) if len(ms) == 1 else {}
        row = [policy_label(p, labels)]
        for s in G1_SCENARIOS:
            for k in ("Nav", "Manip", "Full"):
                row.append(_ci_or_folds([m.get(s, {}).get(k) for m in ms], ci.get(s, {}).get(k), 100.0, 1))
        row.append(_ci_or_folds([m.get("Full Avg") for m in ms], ci.get("Full Avg"), 100.0, 1))
        rows.append(row)
        who.append(p)
    return md_table(*_with_paired(head, rows, paired, who))


def g1_failure_table(metrics: Mapping[str, Any], label: str = "") -> str:
    """Tab. g1_protocol layout for one run's ``G1`` object: scale and failure breakdown."""
    g1 = metrics.get("G1", metrics)
    head = ["Scenario", "Tasks", "Trials/Task", "Episodes", "Successful", "Failure Breakdown"]
    rows = []
    tot = {"tasks": 0, "episodes": 0, "successful": 0, "failures": {f: 0 for f in G1_FAIL_HEAD}}
    for s, name in zip(G1_SCENARIOS, G1_HEAD):
        d = g1.get(s)
        if not d:
            continue
        trials = d["episodes"] // max(1, d["tasks"])
        rows.append([name, d["tasks"], trials, d["episodes"], d["successful"], _fail_text(d["failures"])])
        tot["tasks"] += d["tasks"]
        tot["episodes"] += d["episodes"]
        tot["successful"] += d["successful"]
        for f, n in d["failures"].items():
            tot["failures"][f] = tot["failures"].get(f, 0) + n
    rows.append(["Total", tot["tasks"], "–", tot["episodes"], tot["successful"], _fail_text(tot["failures"])])
    return (f"{label}\n\n" if label else "") + md_table(head, rows)


def _fail_text(f: Mapping[str, int]) -> str:
    parts = [f"{G1_FAIL_HEAD.get(k, k)} {n}" for k, n in f.items() if n]
    return " / ".join(parts) if parts else "–"


VLN_FAILURES = {"no_stop": "No-stop", "stop_far": "Stop-far", "not_reached": "Not-reached"}


def vln_failure(rec: Mapping[str, Any]) -> str | None:
    """Dominant failure of one VLN episode log record (None on success): the step budget ran
    out without STOP (``no_stop``), or STOP was called 3 m or more from the goal (``stop_far``)."""
    if rec.get("success"):
        return None
    return "stop_far" if rec.get("stopped") else "no_stop"


def latency_stats(records: Sequence[Mapping[str, Any]]) -> tuple[float, float, int]:
    """Mean and std of the per-step decision time (``step_ms``) over all steps of the records."""
    xs = [float(v) for r in records for v in (r.get("step_ms") or [])]
    m, sd = mean_std(xs)
    return m, sd, len(xs)


def deployment_table(settings: Sequence[Mapping[str, Any]]) -> str:
    """Tab. real_protocol layout. Each setting: ``{"setting", "tasks", "trials", "records"}``
    where ``records`` are the runs' per-episode log lines (``step_ms``, ``success``, ...)."""
    head = ["Setting", "Tasks", "Trials", "Episodes", "Latency (ms)", "Failure breakdown"]
    rows = []
    total_eps, total_fail, total_tasks = 0, 0, 0
    for s in settings:
        recs = list(s["records"])
        m, sd, n = latency_stats(recs)
        fails: dict[str, int] = {}
        for r in recs:
            f = None
            if not r.get("success"):
                f = r.get("failure") if r.get("suite") == "g1" else "not_reached" if r.get("suite") == "quard" else vln_failure(r)
            if f:
                fails[f] = fails.get(f, 0) + 1
        lat = f"{m:.0f}±{sd:.0f}" if n else "n/r"
        text = " / ".join(f"{VLN_FAILURES.get(k, G1_FAIL_HEAD.get(k, k))} {v}" for k, v in sorted(fails.items())) or "–"
        rows.append([s["setting"], s.get("tasks", "–"), s.get("trials", "–"), len(recs), lat, text])
        total_eps += len(recs)
        total_fail += sum(fails.values())
        total_tasks += int(s.get("tasks", 0) or 0)
    rows.append(["Total", total_tasks or "–", "–", total_eps, "–", f"{total_fail} failures"])
    return md_table(head, rows)


def ablation_table(title: str, head: Sequence[str], rows: Sequence[Mapping[str, Any]], paper_cols: Sequence[str], ours_cols: Sequence[str],
                   setting_cols: Sequence[str] = ()) -> str:
    """A paper ablation table with the paper's numbers beside ours: each row holds its setting
    cells, ``paper`` values and measured fold lists ``ours`` (0-1 rates, printed in percent)."""
    h = [*head, *(f"paper {c}" for c in paper_cols), *(f"ours {c}" for c in ours_cols)]
    out = []
    for r in rows:
        paper = r.get("paper", {})
        ours = r.get("ours", {})
        out.append([*(r.get(c, "") for c in setting_cols or head),
                    *(_paper(paper.get(c)) for c in paper_cols),
                    *(cell(ours.get(c), 100.0, 1) if ours.get(c) is not None else "n/r" for c in ours_cols)])
    return f"**{title}**\n\n" + md_table(h, out, ["l"] * len(head) + ["r"] * (len(paper_cols) + len(ours_cols)))


__all__ = [
    "vln_table", "quard_table", "g1_table", "g1_failure_table", "deployment_table", "ablation_table", "vln_failure",
    "latency_stats", "group_runs", "split_run_name", "policy_label", "cell", "ci_cell", "paired_cell", "PAIRED_HEAD", "mean_std", "md_table",
    "PAPER_VLN", "PAPER_QUARD", "PAPER_G1", "PAPER_DEPLOY_MS", "POLICY_LABELS", "QUARD_TASKS", "QUARD_HEAD", "VLN_FAILURES",
    "G1_SCENARIOS", "G1_HEAD", "G1_FAIL_HEAD",
]

"""Paper-style reports of evaluation runs: tables, BEV maps, per-episode HTML pages.

Tables (Markdown), in the layouts of the paper's tables, with the paper's own row beside ours:

* ``vln_table``: Tab. "Comparison on VLN-CE Val-Unseen" (R2R-CE NE OS SR SPL | RxR-CE NE SR
  SPL nDTW), SR/OS/SPL/nDTW in percent as the paper prints them;
* ``quard_table``: Tab. "Overall performance on QUARD" (six tasks + Average, 0-1);
* ``g1_table`` / ``g1_failure_table``: Tab. "mobile manipulation on Unitree G1" (Nav. Manip.
  Full per scenario, Full Avg., percent) and its evaluation-scale / failure-breakdown table;
* ``deployment_table``: Tab. "Deployment statistics and failure analysis" (tasks, trials,
  episodes, latency mean +- std in ms, failure breakdown) from the runs' per-step timings.

A measured cell over several folds (seeds) is ``mean ± std``; a cell that was not measured is
``n/r`` (not run), one the paper does not report is ``-``.

Figures: ``bev_figure`` (agent vs reference paths, top view, 3 m success circle). Pages:
``episode_page`` (ego frame next to the reasoning written at each step, from the traces of
``eval.model_policy``). ``build_demo_report`` writes ``report.md``, ``metrics.json``,
``figures/`` and ``episodes/`` (the episode browser of every run, ``eval.browser``) of a demo run.
"""

from __future__ import annotations

import html
import json
import math
import os
from pathlib import Path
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


def _label(policy: str, labels: Mapping[str, str] | None = None) -> str:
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

        rows.append([_label(p, labels), col(r2r, "NE", 1.0, 2), col(r2r, "OS"), col(r2r, "SR"), col(r2r, "SPL"),
                     col(rxr, "NE", 1.0, 2), col(rxr, "SR"), col(rxr, "SPL"), col(rxr, "nDTW")])
    return md_table(head, rows)


def quard_table(runs: Mapping[str, Mapping[str, Any]], labels: Mapping[str, str] | None = None, paper: bool = True) -> str:
    """Tab. exp_baseline layout: success rate per task (0-1) and the mean over the six tasks."""
    g = group_runs(runs)
    head = ["Method", *QUARD_HEAD, "Average"]
    rows = []
    if paper:
        for name, vals in PAPER_QUARD.items():
            rows.append([f"{name} (paper)", *(f"{v:.2f}" for v in vals)])
    for p in _order(g):
        ms = [m["QUARD"] for m in g[p].get("quard", []) if "QUARD" in m]
        if not ms:
            continue
        rows.append([_label(p, labels), *(cell([m.get(t) for m in ms], 1.0, 2) for t in QUARD_TASKS), cell([m.get("Average") for m in ms], 1.0, 2)])
    return md_table(head, rows)


def g1_table(runs: Mapping[str, Mapping[str, Any]], labels: Mapping[str, str] | None = None, paper: bool = True) -> str:
    """Tab. g1_real layout: Nav. / Manip. (conditional on Nav.) / Full per scenario, Full Avg. (percent)."""
    g = group_runs(runs)
    head = ["Method"] + [f"{s} {k}" for s in G1_HEAD for k in ("Nav.", "Manip.", "Full")] + ["Full Avg."]
    rows = []
    if paper:
        for name, vals in PAPER_G1.items():
            rows.append([f"{name} (paper, real G1)", *(f"{v:.1f}" for v in vals)])
    for p in _order(g):
        ms = [m["G1"] for m in g[p].get("g1", []) if "G1" in m]
        if not ms:
            continue
        row = [_label(p, labels)]
        for s in G1_SCENARIOS:
            for k in ("Nav", "Manip", "Full"):
                row.append(cell([m.get(s, {}).get(k) for m in ms], 100.0, 1))
        row.append(cell([m.get("Full Avg") for m in ms], 100.0, 1))
        rows.append(row)
    return md_table(head, rows)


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


# --------------------------------------------------------------------------------------
# Figures and pages
# --------------------------------------------------------------------------------------


def _xz(points: Sequence[Sequence[float]]) -> tuple[list[float], list[float]]:
    """Top view of R2R-frame positions (x, y up, z): plot x against -z (the simulator's y)."""
    return [float(p[0]) for p in points], [-float(p[2]) for p in points]


def bev_figure(path: str | os.PathLike, episodes: Sequence[Mapping[str, Any]], references: Mapping[str, Sequence[Sequence[float]]],
               title: str = "", cols: int = 3, others: Mapping[str, Mapping[str, Mapping[str, Any]]] | None = None) -> Path:
    """One panel per episode: the reference path, the agent's path (and ``others``' paths of the
    same episode, ``{label: {episode_id: record}}``), the start, the goal and its 3 m circle."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = max(1, len(episodes))
    cols = min(cols, n)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.2 * rows), squeeze=False)
    colors = ["tab:orange", "tab:purple", "tab:brown", "tab:pink"]
    for k, rec in enumerate(episodes):
        ax = axes[k // cols][k % cols]
        eid = str(rec["episode_id"])
        ref = references.get(eid)
        if ref:
            x, y = _xz(ref)
            ax.plot(x, y, "-", color="tab:green", lw=2, alpha=0.7, label="reference")
            ax.add_patch(plt.Circle((x[-1], y[-1]), 3.0, color="tab:green", alpha=0.08))
            ax.plot(x[-1], y[-1], "*", color="tab:green", ms=12)
        for j, (lab, recs) in enumerate((others or {}).items()):
            o = recs.get(eid)
            if o:
                x, y = _xz(o["positions"])
                ax.plot(x, y, "--", color=colors[j % len(colors)], lw=1, alpha=0.8, label=lab)
        x, y = _xz(rec["positions"])
        ax.plot(x, y, "-", color="tab:blue", lw=1.5, label="agent")
        ax.plot(x[0], y[0], "o", color="black", ms=5)
        ax.plot(x[-1], y[-1], "x" if not rec.get("stopped") else "s", color="tab:blue", ms=7)
        ok = "success" if rec.get("success") else "fail"
        ax.set_title(f"{eid}: {ok}, NE {rec['geodesic_distances'][-1]:.2f} m", fontsize=8)
        ax.set_aspect("equal", adjustable="datalim")
        ax.tick_params(labelsize=6)
        if k == 0:
            ax.legend(fontsize=6, loc="best")
    for k in range(len(episodes), rows * cols):
        axes[k // cols][k % cols].axis("off")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def episode_page(path: str | os.PathLike, record: Mapping[str, Any], trace: Sequence[Mapping[str, Any]], frames_dir: str | os.PathLike | None,
                 instruction: str = "", title: str = "") -> Path:
    """An HTML page: for every step, the ego frame beside the reasoning, the answer and the
    executed action (from the model policy's trace), with the episode's outcome on top."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    e = html.escape
    out = [f"<!doctype html><meta charset='utf-8'><title>{e(title or str(record.get('episode_id')))}</title>",
           "<style>body{font-family:sans-serif;max-width:1100px;margin:1em auto}td{vertical-align:top;padding:4px;border-bottom:1px solid #ddd}"
           "img{width:160px;image-rendering:pixelated}.r{font-size:90%}.a{font-family:monospace;font-size:85%}</style>",
           f"<h2>{e(title or 'episode ' + str(record.get('episode_id')))}</h2>",
           f"<p><b>Instruction:</b> {e(instruction)}</p>",
           f"<p><b>Outcome:</b> success={record.get('success')} stopped={record.get('stopped')} steps={record.get('steps')} "
           f"final geodesic distance={float(record['geodesic_distances'][-1]):.2f} m</p>",
           "<table><tr><th>step</th><th>ego RGB</th><th>reasoning (&lt;think&gt;)</th><th>answer / action / timing</th></tr>"]
    for row in trace:
        img = ""
        if frames_dir is not None and row.get("frame"):
            rel = os.path.relpath(Path(frames_dir) / row["frame"], path.parent)
            img = f"<img src='{e(rel)}'>"
        act = row.get("action", {})
        t = row.get("timing_ms", {})
        tm = ", ".join(f"{k} {v:.0f}" for k, v in t.items())
        wf = "" if row.get("well_formed", True) else " <i>(malformed output)</i>"
        out.append(f"<tr><td>{row.get('step')}</td><td>{img}</td><td class='r'>{e(row.get('reasoning', ''))}</td>"
                   f"<td class='a'>answer: {e(row.get('answer', ''))}{wf}<br>action: {e(json.dumps(act))}<br>ms: {e(tm)}</td></tr>")
    out.append("</table>")
    path.write_text("\n".join(out), encoding="utf-8")
    return path


# --------------------------------------------------------------------------------------
# The demo's report
# --------------------------------------------------------------------------------------


def _read_log(run_dir: Path) -> list[dict[str, Any]]:
    from .episode_log import read_jsonl

    f = run_dir / "episodes.jsonl"
    return [r for _, r in read_jsonl(f)] if f.exists() else []


def _refs(run_dir: Path) -> dict[str, Any]:
    from .episode_log import read_json_any

    f = run_dir / "gt.json.gz"
    return {k: v["locations"] for k, v in read_json_any(f).items()} if f.exists() else {}


CLAIM_ALPHA = 0.01  # the significance level of the report's verdicts (exact McNemar on success)


def claim(ev: Path, runs: Mapping[str, Mapping[str, Any]], model: str = "model-decoder", suite: str = "r2r") -> dict[str, Any]:
    """Does the model beat random and forward-only on SR? Paired on the same episodes (all
    folds pooled): exact McNemar on success, paired bootstrap on SPL and NE
    (``eval.stats.compare_rows``); the verdict is the test's at ``CLAIM_ALPHA``."""
    from .metrics import vln_rows_of_run
    from .stats import compare_rows

    out: dict[str, Any] = {"model": model, "suite": suite, "alpha": CLAIM_ALPHA}
    folds = sorted(f for n in runs for p, s, f in [split_run_name(n)] if p == model and s == suite)
    if not folds:
        out["measured"] = False
        return out

    def rows(policy: str) -> list[dict[str, Any]] | None:
        got: list[dict[str, Any]] = []
        for f in folds:
            rows_f = vln_rows_of_run(ev / f"{policy}-{suite}-f{f}")
            if not rows_f:
                return None
            got += rows_f
        return got

    mine = rows(model)
    mine = mine or []
    out.update(measured=True, folds=len(folds), episodes=len(mine), model_SR=sum(r["SR"] for r in mine) / max(1, len(mine)))
    for b in ("random", "forward"):
        theirs = rows(b)
        if mine and theirs:
            c = compare_rows(mine, theirs, alpha=CLAIM_ALPHA)
            out[b] = c.to_dict()
    return out


def build_demo_report(out: str | os.PathLike, runs: Mapping[str, Mapping[str, Any]], *, preset: Mapping[str, Any], checkpoint: str,
                      data_stats: Mapping[str, Any] | None = None, training: Mapping[str, Any] | None = None,
                      timings: Mapping[str, float] | None = None, html_pages: int = 4, command: str | None = None) -> dict[str, Any]:
    """Write ``report.md``, ``metrics.json``, ``figures/`` and ``episodes/`` for a demo run folder."""
    import datetime

    out = Path(out)
    ev = out / "eval"
    figs = out / "figures"
    pages = out / "episodes"
    tables: dict[str, str] = {}
    tables["vln"] = vln_table(runs)
    if any(split_run_name(n)[1] == "quard" for n in runs):
        tables["quard"] = quard_table(runs)
    if any(split_run_name(n)[1] == "g1" for n in runs):
        tables["g1"] = g1_table(runs)
        g1_runs = [(n, m) for n, m in runs.items() if split_run_name(n)[1] == "g1" and "G1" in m]
        tables["g1_failures"] = "\n\n".join(g1_failure_table(m, f"*{_label(split_run_name(n)[0])}*") for n, m in g1_runs)
    settings = []
    for name in sorted(runs):
        pol, suite, fold = split_run_name(name)
        recs = _read_log(ev / name)
        if recs:
            settings.append({"setting": f"{_label(pol)} / {suite} fold {fold}", "tasks": len({r.get('task', r.get('episode_id')) for r in recs}) if suite != "r2r" and suite != "rxr" else len(recs),
                             "trials": 1, "records": recs})
    tables["deployment"] = deployment_table(settings)
    figures = []
    for name in sorted(runs):
        pol, suite, fold = split_run_name(name)
        if suite not in ("r2r", "rxr") or fold != 0:
            continue
        recs = _read_log(ev / name)
        if not recs:
            continue
        others = {}
        if pol.startswith("model"):
            for b in ("forward", "random"):
                br = _read_log(ev / f"{b}-{suite}-f{fold}")
                if br:
                    others[_label(b)] = {r["episode_id"]: r for r in br}
        f = bev_figure(figs / f"bev-{name}.png", recs[:6], _refs(ev / name), title=f"{_label(pol)}: {suite} {preset.get('eval_split', 'val_unseen')} (fold {fold})", others=others)
        figures.append(str(f.relative_to(out)))
    page_links: list[str] = []
    if html_pages:  # the episode browser of every run (eval.browser): episodes/index.html
        from .browser import build_browser

        logged = [ev / n for n in sorted(runs) if (ev / n / "episodes.jsonl").is_file()]
        page_links = [f"episodes/{p}" for p in build_browser(out, pages, runs=logged)["pages"]] if logged else []
    verdict = claim(ev, runs)
    date = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    cmd = command or f"mobilevla demo --experiment {preset.get('name')}" + (f" --out {out}" if str(out) != f"runs/demo-{preset.get('name')}" else "")
    md = [f"# MobileVLA-R1 2.0 demo report (`{preset.get('name')}` preset)", "",
          f"Command: `{cmd}`; finished {date}; checkpoint `{checkpoint}`.", "",
          f"Tiny scale: a {_params(checkpoint)} Llama trained from scratch on simulator expert data for minutes on a CPU, evaluated "
          f"closed-loop on *generated* {preset.get('eval_split', 'val_unseen')}-split episodes (scenes never trained on; {preset.get('min_rooms')}-{preset.get('max_rooms')} rooms, goals "
          f"{preset.get('min_geodesic_m')}-{preset.get('max_geodesic_m')} m geodesic, {preset.get('vln_max_steps')} steps; "
          "success = STOP within 3 m, unchanged). "
          "The paper's rows are its 8B model on the real benchmarks: they are the layout's reference, not comparable numbers. "
          "SR/OS/SPL/nDTW in percent; one evaluation set: `value [95% interval]` (Wilson for OS/SR, bootstrap over episodes "
          "for NE/SPL/nDTW); several folds: `mean ± std` over them; `n/r`: not run. Verdicts: exact McNemar test on the same "
          "episodes.", "",
          "## VLN-CE (tab. vlnce layout)", "", tables["vln"], ""]
    if verdict.get("measured"):
        md.append("**Does the trained policy beat the baselines on SR?** " + _claim_text(verdict))
        md.append("")
    for key, title in (("quard", "QUARD (tab. exp_baseline layout)"), ("g1", "G1 mobile manipulation (tab. g1_real layout)"),
                       ("g1_failures", "G1 evaluation scale and failures (tab. g1_protocol layout)")):
        if key in tables:
            md += [f"## {title}", "", tables[key], ""]
            suite = "g1" if key.startswith("g1") else key
            if key != "g1_failures" and not any(split_run_name(n)[0].startswith("model") and split_run_name(n)[1] == suite for n in runs):
                md += ["Ours: n/r (not run on this suite: the demo's policy is trained on VLN episodes only).", ""]
    md += ["## Decision latency and failures (tab. real_protocol layout)", "",
           f"Per-step decision time in the simulator on this machine (the paper: {PAPER_DEPLOY_MS}); the model's episodes are "
           "decided in lockstep by one batched call per step, whose time each of them logs. "
           "Failures: No-stop = step budget used up without STOP; Stop-far = STOP 3 m or more from the goal; QUARD Not-reached = "
           "the task's success condition never held within its time limit; G1: the suite's dominant-cause labels.", "",
           tables["deployment"], ""]
    if data_stats:
        from ..data.quality import statistics_markdown

        try:
            md += ["## Data engine (tab. filtering layout)", "", statistics_markdown(data_stats), ""]
        except Exception:  # noqa: BLE001 - a stats file of another version: show it raw
            md += ["## Data engine", "", "```", json.dumps(data_stats.get("final", data_stats), indent=1), "```", ""]
    if training:
        md += ["## Training", "", md_table(["stage", "steps", "seconds", "last logged"],
                                           [[k, v.get("steps"), v.get("seconds"), _short_row(v.get("last"))] for k, v in training.items()]), ""]
    if figures:
        md += ["## BEV maps (agent vs reference)", ""] + [f"![{f}]({f})" for f in figures] + [""]
    if page_links:
        md += ["## Episodes (outcome, failure cause and bird's-eye view of each; frames and reasoning per step)", "",
               "[episodes/index.html](episodes/index.html)", ""]
    if timings:
        md += ["## Timings (s)", "", md_table(["stage", "seconds"], [[k, f"{v:.1f}"] for k, v in timings.items()]), ""]
    text = "\n".join(md)
    (out / "report.md").write_text(text, encoding="utf-8")
    metrics = {"preset": preset, "checkpoint": checkpoint, "date": date, "command": cmd, "runs": dict(runs),
               "summary": summarize(runs), "claim": verdict, "tables": tables, "timings": dict(timings or {}),
               "data_stats": data_stats or {}, "training": training or {}, "figures": figures, "pages": page_links}
    tmp = out / ".metrics.json.tmp"
    tmp.write_text(json.dumps(metrics, indent=1, default=_json_default), encoding="utf-8")
    os.replace(tmp, out / "metrics.json")
    tables_md = "\n\n".join(f"{k}:\n{v}" for k, v in tables.items())
    if verdict.get("measured"):
        tables_md += "\n\n" + _claim_text(verdict)
    return {"tables": tables, "tables_md": tables_md, "metrics": metrics}


def _params(checkpoint: str) -> str:
    try:
        meta = json.loads((Path(checkpoint) / "metadata.json").read_text(encoding="utf-8"))
        n = meta["param_counts"]["total"]
        return f"{n / 1e6:.1f}M-parameter"
    except (OSError, KeyError, ValueError, TypeError):
        return "small"


def _json_default(o: Any) -> Any:
    if isinstance(o, float) and math.isnan(o):
        return None
    return str(o)


def _short_row(row: Any) -> str:
    if not isinstance(row, dict):
        return ""
    keys = [k for k in ("loss", "loss_cot", "loss_loc", "loss_beh", "reward", "kl") if k in row]
    return ", ".join(f"{k}={row[k]:.3f}" for k in keys)


def _claim_text(v: Mapping[str, Any]) -> str:
    parts = [f"model SR {100 * v['model_SR']:.1f} on {v['episodes']} episodes"]
    for b in ("random", "forward"):
        d = v.get(b)
        if d:
            parts.append(f"{_label(b)} SR {d['sr_b']:.1f}: solved by the model only {d['only_a']}, by {_label(b)} only "
                         f"{d['only_b']}, exact McNemar p = {d['p_mcnemar']:.3g} -> {d['verdict']} {_label(b)} "
                         f"(at p < {v['alpha']}; SPL difference {d['spl_diff']['diff']:+.1f} "
                         f"[{d['spl_diff']['lo']:+.1f}, {d['spl_diff']['hi']:+.1f}])")
    return "; ".join(parts) + "."


def summarize(runs: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """``{policy: {suite: {metric: [mean, std, folds]}}}`` for the headline metrics."""
    g = group_runs(runs)
    out: dict[str, Any] = {}
    for p, d in g.items():
        for s, ms in d.items():
            row = {}
            for k in ("SR", "SPL", "NE", "OS", "nDTW"):
                vals = [m.get(k) for m in ms if m.get(k) is not None]
                if vals:
                    m_, sd = mean_std(vals)
                    row[k] = [m_, sd, len(vals)]
            if ms and "QUARD" in ms[0]:
                row["QUARD_Average"] = list(mean_std([m["QUARD"]["Average"] for m in ms])) + [len(ms)]
            if ms and "G1" in ms[0]:
                row["G1_Full_Avg"] = list(mean_std([m["G1"]["Full Avg"] for m in ms])) + [len(ms)]
            out.setdefault(p, {})[s] = row
    return out


__all__ = [
    "vln_table", "quard_table", "g1_table", "g1_failure_table", "deployment_table", "ablation_table", "bev_figure",
    "episode_page", "build_demo_report", "claim", "summarize", "group_runs", "split_run_name", "cell", "mean_std", "md_table",
    "PAPER_VLN", "PAPER_QUARD", "PAPER_G1",
]

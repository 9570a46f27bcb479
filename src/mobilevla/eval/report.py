"""Reports of evaluation runs: BEV maps, per-episode HTML pages and the demo's report.

The tables, in the layouts of the paper's tables, are ``eval.tables`` (re-exported here).
Figures: ``bev_figure`` (agent vs reference paths, top view, 3 m success circle). Pages:
``episode_page`` (ego frame next to the reasoning written at each step, from the traces of
``eval.model_policy``). ``build_demo_report`` writes ``report.md``, ``metrics.json``,
``figures/`` (BEV maps; ``grpo_curves.png`` when the checkpoint is a GRPO-family run's) and
``episodes/`` (the episode browser of every run, ``eval.browser``) of a demo run.
"""

from __future__ import annotations

import html
import json
import math
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

from .tables import (
    G1_FAIL_HEAD,
    G1_HEAD,
    G1_SCENARIOS,
    PAPER_DEPLOY_MS,
    PAPER_G1,
    PAPER_QUARD,
    PAPER_VLN,
    POLICY_LABELS,
    QUARD_HEAD,
    QUARD_TASKS,
    VLN_FAILURES,
    ablation_table,
    cell,
    ci_cell,
    deployment_table,
    g1_failure_table,
    g1_table,
    group_runs,
    latency_stats,
    md_table,
    mean_std,
    policy_label,
    quard_table,
    split_run_name,
    vln_failure,
    vln_table,
)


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
    """Does the model beat random and forward-only on success? Paired on the same episodes (all
    folds pooled, matched by episode id): exact McNemar on success, and on VLN suites paired
    bootstrap on SPL and NE (``eval.stats.compare_rows``); QUARD and G1 runs are compared on
    the task's own success (``eval.metrics.suite_rows_of_run``). The verdict is the test's at
    ``CLAIM_ALPHA``."""
    from .metrics import suite_rows_of_run
    from .stats import compare_rows

    out: dict[str, Any] = {"model": model, "suite": suite, "alpha": CLAIM_ALPHA}
    folds = sorted(f for n in runs for p, s, f in [split_run_name(n)] if p == model and s == suite)
    if not folds:
        out["measured"] = False
        return out

    def rows(policy: str) -> list[dict[str, Any]] | None:
        got: list[dict[str, Any]] = []
        for f in folds:
            rows_f = suite_rows_of_run(ev / f"{policy}-{suite}-f{f}")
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
    paired = {s: {p: claim(ev, runs, model=p, suite=s) for p in {split_run_name(n)[0] for n in runs if split_run_name(n)[1] == s}
                  if p.startswith("model")} for s in ("quard", "g1")}
    if any(split_run_name(n)[1] == "quard" for n in runs):
        tables["quard"] = quard_table(runs, paired=paired["quard"])
    if any(split_run_name(n)[1] == "g1" for n in runs):
        tables["g1"] = g1_table(runs, paired=paired["g1"])
        g1_runs = [(n, m) for n, m in runs.items() if split_run_name(n)[1] == "g1" and "G1" in m]
        tables["g1_failures"] = "\n\n".join(g1_failure_table(m, f"*{policy_label(split_run_name(n)[0])}*") for n, m in g1_runs)
    settings = []
    for name in sorted(runs):
        pol, suite, fold = split_run_name(name)
        recs = _read_log(ev / name)
        if recs:
            settings.append({"setting": f"{policy_label(pol)} / {suite} fold {fold}", "tasks": len({r.get('task', r.get('episode_id')) for r in recs}) if suite != "r2r" and suite != "rxr" else len(recs),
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
                    others[policy_label(b)] = {r["episode_id"]: r for r in br}
        f = bev_figure(figs / f"bev-{name}.png", recs[:6], _refs(ev / name), title=f"{policy_label(pol)}: {suite} {preset.get('eval_split', 'val_unseen')} (fold {fold})", others=others)
        figures.append(str(f.relative_to(out)))
    curves = _grpo_curves_figure(checkpoint, figs)
    curves_rel = str(curves.relative_to(out)) if curves is not None else None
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
          "for NE/SPL/nDTW; QUARD and G1: Wilson per task or scenario, and for the averages over tasks Wilson on the "
          "pooled episodes); several folds: `mean ± std` over them; `n/r`: not run. Verdicts: exact McNemar test on "
          "the same episodes; the QUARD and G1 tables' last column: episodes solved by the model only : by the baseline only, "
          "and the test's p.", "",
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
    if curves_rel:
        md += ["## GRPO curves", "", f"![GRPO curves]({curves_rel})", "",
               f"Per update of `{Path(checkpoint).parent.name}`: reward per component, KL to pi_ref, clip fraction, "
               "ratio spread, zero-variance groups.", ""]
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
               "summary": summarize(runs), "claim": verdict, "paired": paired, "tables": tables, "timings": dict(timings or {}),
               "data_stats": data_stats or {}, "training": training or {}, "figures": figures + ([curves_rel] if curves_rel else []), "pages": page_links}
    tmp = out / ".metrics.json.tmp"
    tmp.write_text(json.dumps(metrics, indent=1, default=_json_default), encoding="utf-8")
    os.replace(tmp, out / "metrics.json")
    tables_md = "\n\n".join(f"{k}:\n{v}" for k, v in tables.items())
    if verdict.get("measured"):
        tables_md += "\n\n" + _claim_text(verdict)
    return {"tables": tables, "tables_md": tables_md, "metrics": metrics}


def _grpo_curves_figure(checkpoint: str, figs: Path) -> Path | None:
    """``figs/grpo_curves.png``: the curves of the GRPO-family run that wrote ``checkpoint``
    (its ``metadata.json`` names a trainer that is not an SFT stage and ``log.jsonl`` lies beside it), copied
    from the run's ``grpo_curves.png`` or drawn from its log (``train.curves``); None otherwise."""
    run = Path(checkpoint).parent
    log = run / "log.jsonl"
    try:
        meta = json.loads((Path(checkpoint) / "metadata.json").read_text(encoding="utf-8"))
        trainer = str(meta["user"]["trainer"])  # the trainer's metadata, saved under "user" (model.policy)
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if not trainer or trainer.startswith("sft") or not log.is_file():
        return None
    import shutil

    from ..train.curves import CURVES_NAME, plot_grpo_curves

    figs.mkdir(parents=True, exist_ok=True)
    dst = figs / CURVES_NAME
    if (run / CURVES_NAME).is_file():
        shutil.copyfile(run / CURVES_NAME, dst)
        return dst
    return plot_grpo_curves(log, dst, title=f"GRPO curves: {run.name}")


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
            parts.append(f"{policy_label(b)} SR {d['sr_b']:.1f}: solved by the model only {d['only_a']}, by {policy_label(b)} only "
                         f"{d['only_b']}, exact McNemar p = {d['p_mcnemar']:.3g} -> {d['verdict']} {policy_label(b)} "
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
    "PAPER_VLN", "PAPER_QUARD", "PAPER_G1", "PAPER_DEPLOY_MS", "POLICY_LABELS", "QUARD_TASKS", "QUARD_HEAD", "VLN_FAILURES",
    "ci_cell", "vln_failure", "latency_stats", "policy_label", "G1_SCENARIOS", "G1_HEAD", "G1_FAIL_HEAD",
]

"""The ablation harness: one configuration per ablation table of the paper, run at tiny scale.

``mobilevla eval ablation NAME [--experiment smoke|medium|quick|study] [--out DIR]`` (or ``python -m
mobilevla.experiments.ablations``) runs every row of ablation ``NAME`` through the experiment
pipeline (``experiments.pipeline.Pipeline``: data engine -> SFT 1 -> SFT 2 -> GRPO/PPO/reward-SFT
-> closed-loop eval on the tiny val_unseen suite) and prints the table with the paper's numbers
beside ours. ``NAME`` = ``all`` runs them all; ``--list`` lists them. Stages shared by several
rows (the trajectories, the dataset, SFT checkpoints of rows that differ only later) are
computed once, in ``DIR/shared-<experiment>``; each table is written to ``DIR/<name>-<experiment>.md``
and ``.json``; everything is resumable.

Rows that need what this machine lacks (an LLM teacher endpoint for the LLaMA-3-8B and Gemini
rationales) are listed with the paper's numbers and ``n/r``. Only the standard library is
imported at module level.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from .presets import PRESETS, ExperimentConfig, add_experiment_argument

R2R = ("R2R SR", "R2R SPL")
BOTH = ("R2R SR", "R2R SPL", "RxR SR", "RxR SPL")
P = ["grpo.action_source=parsing"]  # GRPO rewards read from the answer text (the parsing tables)


@dataclass
class Row:
    settings: dict[str, str]
    paper: dict[str, float]
    variant: dict[str, Any] = field(default_factory=dict)  # experiments.variants.Variant fields
    interface: str = "decoder"
    runnable: bool = True
    note: str = ""


@dataclass
class Ablation:
    name: str
    title: str
    table: str  # the paper's label
    head: tuple[str, ...]
    cols: tuple[str, ...]
    rows: list[Row]
    extra: tuple[str, ...] = ()  # extra measured columns (GRPO logs)


def _p(*vals: float, cols=R2R) -> dict[str, float]:
    return dict(zip(cols, vals))


X, V = "✗", "✓"

ABLATIONS: dict[str, Ablation] = {}


def _add(a: Ablation) -> None:
    ABLATIONS[a.name] = a


_add(Ablation("decoder_conditioning", "Action decoding and conditioning", "tab:decoder_ablation", ("Action Interface", "Obs.", "Reason."), BOTH, [
    Row({"Action Interface": "Deterministic Parsing", "Obs.": X, "Reason.": X}, _p(68.3, 65.2, 71.5, 66.8, cols=BOTH), {}, "parsing"),
    Row({"Action Interface": "Learnable Decoder", "Obs.": V, "Reason.": X}, _p(68.8, 65.7, 72.0, 67.3, cols=BOTH), {"cfg": ["model.decoder.conditioning=obs"]}),
    Row({"Action Interface": "Learnable Decoder", "Obs.": X, "Reason.": V}, _p(69.3, 66.3, 72.6, 67.9, cols=BOTH), {"cfg": ["model.decoder.conditioning=reasoning"]}),
    Row({"Action Interface": "Learnable Decoder", "Obs.": V, "Reason.": V}, _p(69.8, 66.9, 73.1, 68.5, cols=BOTH), {}),
]))

_add(Ablation("decoder_grpo", "Action decoder and GRPO", "tab:component_ablation", ("Action Decoder", "GRPO"), BOTH, [
    Row({"Action Decoder": X, "GRPO": X}, _p(58.0, 53.2, 61.4, 56.7, cols=BOTH), {"objective": None}, "parsing"),
    Row({"Action Decoder": V, "GRPO": X}, _p(63.1, 58.7, 66.0, 61.4, cols=BOTH), {"objective": None}),
    Row({"Action Decoder": X, "GRPO": V}, _p(68.3, 65.2, 71.5, 66.8, cols=BOTH), {"cfg": P}, "parsing"),
    Row({"Action Decoder": V, "GRPO": V}, _p(69.8, 66.9, 73.1, 68.5, cols=BOTH), {}),
]))

_add(Ablation("granularity", "Reasoning supervision granularity (R2R)", "tab:cot_necessity", ("Reasoning Granularity",), R2R, [
    Row({"Reasoning Granularity": "No-CoT"}, _p(64.0, 59.6), {"rationale": (), "cfg": P}, "parsing"),
    Row({"Reasoning Granularity": "Episode-level"}, _p(65.5, 61.3), {"rationale": ("episode",), "cfg": P}, "parsing"),
    Row({"Reasoning Granularity": "Step-level"}, _p(66.0, 61.7), {"rationale": ("step",), "cfg": P}, "parsing"),
    Row({"Reasoning Granularity": "Navigation-level"}, _p(66.7, 62.6), {"rationale": ("nav",), "cfg": P}, "parsing"),
    Row({"Reasoning Granularity": "Multi-granularity"}, _p(68.3, 65.2), {"cfg": P}, "parsing"),
]))


def _rw(m: bool, b: bool, f: bool) -> dict[str, Any]:
    if not (m or b or f):
        return {"objective": None}
    return {"cfg": P + [f"grpo.use_mov={str(bool(m)).lower()}", f"grpo.use_beh={str(bool(b)).lower()}", f"grpo.use_fmt={str(bool(f)).lower()}"]}


_add(Ablation("rewards", "GRPO reward components (R2R, parsing)", "tab:ablation_rewards", ("R_mov", "R_beh", "R_fmt"), R2R, [
    Row({"R_mov": V if m else X, "R_beh": V if b else X, "R_fmt": V if f else X}, _p(*pv), _rw(m, b, f), "parsing")
    for (m, b, f), pv in [
        ((0, 0, 0), (58.0, 53.2)), ((1, 0, 0), (60.7, 55.5)), ((0, 1, 0), (61.9, 56.8)), ((0, 0, 1), (59.6, 54.7)),
        ((1, 1, 0), (64.5, 60.2)), ((1, 0, 1), (63.4, 59.1)), ((0, 1, 1), (65.2, 61.0)), ((1, 1, 1), (68.3, 65.2)),
    ]
]))

_add(Ablation("decoder_arch", "Action decoder architecture (R2R)", "tab:decoder_design", ("Action Decoder",), R2R, [
    Row({"Action Decoder": "Mean Pooling + MLP"}, _p(68.7, 65.6), {"cfg": ["model.decoder.variant=mean_pool_mlp"]}),
    Row({"Action Decoder": "Single-Query Attention"}, _p(69.1, 66.1), {"cfg": ["model.decoder.variant=single_query"]}),
    Row({"Action Decoder": "Shared-Query Dual-Head"}, _p(69.4, 66.5), {"cfg": ["model.decoder.variant=shared_query_dual_head"]}),
    Row({"Action Decoder": "Dual-Query Dual-Head"}, _p(69.8, 66.9), {}),
]))

_add(Ablation("lambda_mov", "Movement reward weight (R2R, parsing)", "tab:wm_sweep", ("lambda_mov",),
              R2R + ("Adv R_mov %", "Adv R_beh %", "Adv R_fmt %"), [
    Row({"lambda_mov": f"{w:.2f}"}, dict(zip(R2R + ("Adv R_mov %", "Adv R_beh %", "Adv R_fmt %"), pv)), {"cfg": P + [f"grpo.lambda_mov={w}"]}, "parsing")
    for w, pv in [(0.0, (65.2, 61.0, 0, 62, 38)), (0.1, (66.4, 62.4, 8, 58, 34)), (0.25, (67.1, 63.5, 16, 54, 30)),
                  (0.5, (67.8, 64.4, 24, 50, 26)), (1.0, (68.3, 65.2, 32, 46, 22))]
], extra=("Adv R_mov %", "Adv R_beh %", "Adv R_fmt %")))

_add(Ablation("rationale_source", "Rationale source (R2R, parsing)", "tab:teacher_ablation", ("Rationale Source",), R2R, [
    Row({"Rationale Source": "No-CoT"}, _p(64.0, 59.6), {"rationale": (), "cfg": P}, "parsing"),
    Row({"Rationale Source": "Template-CoT"}, _p(65.1, 60.8), {"cfg": P}, "parsing"),
    Row({"Rationale Source": "LLaMA-3-8B CoT"}, _p(66.2, 62.0), {}, "parsing", False,
        "needs an OpenAI-compatible teacher endpoint (mobilevla data generate --teacher openai)"),
    Row({"Rationale Source": "Gemini-CoT"}, _p(68.3, 65.2), {}, "parsing", False, "needs the Gemini API (--teacher openai)"),
]))

_add(Ablation("objective", "Optimisation objective (R2R, parsing)", "tab:optimization_objective + tab:grpo_vs_ppo", ("Method", "Sampling", "Reward"), R2R, [
    Row({"Method": "SFT", "Sampling": X, "Reward": X}, _p(58.0, 53.2), {"objective": None}, "parsing"),
    Row({"Method": "Reward-SFT", "Sampling": X, "Reward": V}, _p(62.4, 58.3), {"objective": "reward_sft", "cfg": P}, "parsing"),
    Row({"Method": "PPO", "Sampling": V, "Reward": V}, _p(64.1, 60.4), {"objective": "ppo", "cfg": P}, "parsing"),
    Row({"Method": "GRPO", "Sampling": V, "Reward": V}, _p(68.3, 65.2), {"cfg": P}, "parsing"),
]))

_add(Ablation("modalities", "Multimodal perception (App. A)", "tab:modal_increment", ("Setting",), BOTH, [
    Row({"Setting": "Text + RGB"}, _p(62.5, 59.0, 66.0, 61.5, cols=BOTH), {"modalities": ("rgb",), "cfg": P}, "parsing"),
    Row({"Setting": "+ Depth"}, _p(66.0, 62.0, 69.0, 64.0, cols=BOTH), {"modalities": ("rgb", "depth"), "cfg": P}, "parsing"),
    Row({"Setting": "+ Point Cloud"}, _p(67.2, 63.5, 70.2, 65.2, cols=BOTH), {"cfg": P}, "parsing"),
]))


# --------------------------------------------------------------------------------------
# Running
# --------------------------------------------------------------------------------------


def _row_variant(a: Ablation, k: int, r: Row):
    from .variants import Variant

    v = dict(r.variant)
    return Variant(name=f"{a.name}-{k}", cfg=list(v.get("cfg", [])), rationale=v.get("rationale"), modalities=v.get("modalities"),
                   objective=v.get("objective", "grpo"), interfaces=(r.interface,))


def measured_columns(runs: dict[str, Any], interface: str, rl_info: dict[str, Any] | None = None) -> dict[str, list[float]]:
    """``{"R2R SR": [fold values], ...}`` (0-1) from a row's evaluation runs and GRPO log."""
    from ..eval.report import group_runs

    g = group_runs(runs).get(f"model-{interface}", {})
    out: dict[str, list[float]] = {}
    for suite, tag in (("r2r", "R2R"), ("rxr", "RxR")):
        for key in ("SR", "SPL"):
            if suite in g:
                out[f"{tag} {key}"] = [m[key] for m in g[suite]]
    mean = (rl_info or {}).get("mean") or {}
    for name, col in (("mov", "Adv R_mov %"), ("beh", "Adv R_beh %"), ("fmt", "Adv R_fmt %")):
        v = mean.get(f"adv_contrib_{name}")
        if v is not None:
            out[col] = [v]
    return out


def for_ablation(p: ExperimentConfig) -> ExperimentConfig:
    """An experiment as an ablation row runs it: evaluated on **val_unseen** with both action
    interfaces on every fold. Ablations are choices, and choices are made on val_unseen, never on
    the test split that the demo's headline numbers come from. Every row plays 200 episodes
    (about 10 SR points visible with a paired test), except ``smoke``'s."""
    return replace(p, eval_split="val_unseen", interfaces=("decoder", "parsing"), parsing_folds=p.folds)


def ablation_presets() -> dict[str, ExperimentConfig]:
    """Every registered experiment (``experiments.presets.PRESETS``) as an ablation row runs it."""
    return {k: for_ablation(v) for k, v in PRESETS.items()}


def run_ablation(name: str, experiment: str = "smoke", out: str | Path = "runs/ablations", progress: bool = False) -> dict[str, Any]:
    """Every row of ablation ``name`` with ``experiment``; writes ``out/<name>-<experiment>.md``
    and ``.json`` and returns the table."""
    from ..eval.report import ablation_table
    from .pipeline import Pipeline

    if name not in ABLATIONS:
        import difflib

        close = difflib.get_close_matches(name, list(ABLATIONS), n=1)
        raise ValueError(f"unknown ablation {name!r}" + (f" (did you mean {close[0]!r}?)" if close else "") + f"; known: {sorted(ABLATIONS)}")
    a = ABLATIONS[name]
    p = ablation_presets()[experiment]
    if any(c.startswith("RxR") for c in a.cols) and not p.rxr_episodes:
        p = replace(p, rxr_episodes=p.eval_episodes)
    out = Path(out)
    shared = out / f"shared-{experiment}"
    rows_out = []
    for k, r in enumerate(a.rows):
        row: dict[str, Any] = {**r.settings, "paper": r.paper, "ours": {}, "note": r.note}
        if r.runnable:
            v = _row_variant(a, k, r)
            pipe = Pipeline(p, out / f"{experiment}-{name}" / f"row{k}", v, progress=progress, shared=shared)
            _, ckpt = pipe.train()
            ev = pipe.evaluate(ckpt, baselines=False)
            row["ours"] = measured_columns(ev["runs"], r.interface, getattr(pipe, "rl_info", None))
            row["checkpoint"] = str(ckpt)
        rows_out.append(row)
    ours_cols = tuple(a.cols)
    text = ablation_table(f"{a.title} ({a.table}), preset {experiment}", a.head, rows_out, [c for c in a.cols], ours_cols)
    for r in rows_out:
        if r["note"]:
            text += f"\n\n{' / '.join(r[h] for h in a.head)}: not run ({r['note']})."
    # the advantage contributions are fractions; print them in percent like the paper
    res = {"name": name, "table": a.table, "preset": experiment, "rows": rows_out, "markdown": text}
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}-{experiment}.md").write_text(text + "\n", encoding="utf-8")
    (out / f"{name}-{experiment}.json").write_text(json.dumps(res, indent=1, default=str), encoding="utf-8")
    return res


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("name", nargs="?", help=f"one of {sorted(ABLATIONS)} or 'all'")
    add_experiment_argument(ap, "smoke")
    ap.add_argument("--out", default="runs/ablations")
    ap.add_argument("--list", action="store_true", help="list the ablations and their rows")
    ap.add_argument("--progress", action="store_true", help="per-step progress bars")


def add_parser(subparsers: argparse._SubParsersAction, name: str) -> argparse.ArgumentParser:
    """``mobilevla eval ablation``: mounted under ``eval`` by the top-level CLI."""
    p = subparsers.add_parser(name, help="run one of the paper's ablation tables at tiny scale (or 'all', or --list)")
    add_arguments(p)
    p.set_defaults(func=_run)
    return p


def _run(args: argparse.Namespace) -> int:
    if args.list or not args.name:
        for a in ABLATIONS.values():
            print(f"{a.name:22s} {a.table:45s} {len(a.rows)} rows: {a.title}")
        return 0
    import os

    os.environ.setdefault("MUJOCO_GL", "egl")
    names = sorted(ABLATIONS) if args.name == "all" else [args.name]
    try:
        for n in names:
            res = run_ablation(n, args.experiment, args.out, progress=args.progress)
            print(res["markdown"] + "\n")
    except ValueError as e:
        print(f"ablations: error: {e}", file=sys.stderr)
        return 2
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mobilevla.experiments.ablations", description=__doc__.split("\n\n")[0])
    add_arguments(ap)
    return _run(ap.parse_args(argv))


__all__ = ["ABLATIONS", "Ablation", "Row", "run_ablation", "measured_columns", "ablation_presets", "for_ablation",
           "add_parser", "main"]

if __name__ == "__main__":
    sys.exit(main())

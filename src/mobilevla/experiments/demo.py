"""``mobilevla demo [--experiment smoke|quick|study|medium] [--out DIR] [--set FIELD=VALUE]``: the
whole pipeline, end to end.

Simulator episodes -> CoT data engine -> vision pretraining -> SFT stage 1 and 2 -> DAgger ->
GRPO -> closed-loop evaluation -> report (``experiments.pipeline``). ``--set`` changes a field of
the experiment (``experiments.presets.ExperimentConfig``). ``--preset`` and ``--override`` are
the former names of ``--experiment`` and ``--set``. Everything is seeded; the
resolved experiment is written to ``DIR/demo_config.json``. ``smoke`` is the test-sized run
(under 3 minutes on 2 cores); ``quick`` (the default) is the README's main command. Only the
standard library is imported at module level (torch, mujoco and the rest load inside the handler).
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import replace
from pathlib import Path

from ..configuration import DeprecatedAlias, add_set_argument
from .presets import PRESETS, add_experiment_argument, override_experiment


def add_parser(subparsers: argparse._SubParsersAction, name: str) -> argparse.ArgumentParser:
    p = subparsers.add_parser(name, help="the whole pipeline on the embedded tiny default (resumable)",
                              description="Simulator episodes -> CoT data engine -> SFT stage 1 and 2 -> GRPO -> "
                              "closed-loop evaluation -> report. Re-running skips finished stages.")
    add_experiment_argument(p, "quick")
    p.add_argument("--out", default=None, help="run folder (default runs/demo-<experiment>)")
    p.add_argument("--seed", type=int, default=None, help="training seed (default 0)")
    p.add_argument("--workers", type=int, default=None, help="worker processes for every simulator stage (expert rollouts, DAgger rollouts, evaluation); default: one per core for the expert rollouts and the baselines, the model in this process")
    p.add_argument("--quiet", action="store_true", help="no per-step progress bars")
    add_set_argument(p, "dagger_rounds=1", dest="set", what="change a field of the experiment (JSON values)")
    p.add_argument("--override", dest="set", action=DeprecatedAlias, new="--set", append=True)
    p.add_argument("--shared", default=None, help="folder for the stage folders (default --out): runs that share stages share them")
    p.add_argument("--train-only", action="store_true", help="stop after training; print the checkpoint")
    from ..executor import add_cli_arguments

    add_cli_arguments(p)  # --executor local|ray [--address ...]: where the evaluation and rollouts run
    p.set_defaults(func=_cmd_demo)
    return p


def _cmd_demo(args: argparse.Namespace) -> int:
    from ..executor import from_cli
    from .pipeline import Pipeline, run_demo, write_experiment_config

    exp = PRESETS[args.experiment]
    if args.seed is not None:
        exp = replace(exp, seed=args.seed)
    if args.workers is not None:
        exp = replace(exp, workers=args.workers)
    exp = override_experiment(exp, args.set)
    executor = from_cli(args)
    out = Path(args.out or f"runs/demo-{exp.name}")
    if args.train_only:
        os.environ.setdefault("MUJOCO_GL", "egl")
        out.mkdir(parents=True, exist_ok=True)
        write_experiment_config(exp, out)
        _, ckpt = Pipeline(exp, out, progress=not args.quiet, shared=args.shared, executor=executor).train()
        (out / "CHECKPOINT").write_text(str(ckpt) + "\n", encoding="utf-8")
        print(ckpt)
        return 0
    res = run_demo(exp, out, progress=not args.quiet, shared=args.shared, executor=executor)
    print(res["tables_md"])
    print(f"\nreport: {out / 'report.md'}\nmetrics: {out / 'metrics.json'}", file=sys.stderr)
    return 0


__all__ = ["add_parser"]

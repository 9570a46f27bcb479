"""``mobilevla eval``: benchmark metrics and closed-loop evaluation.

Subcommands:

* ``mobilevla eval metrics --logs LOGS.jsonl [--gt GT.json[.gz]] [--dtw exact|fast]``: prints
  one JSON object (design.md section 4). ``--gt`` is needed for VLN logs (nDTW/SDTW).
* ``mobilevla eval run --policy oracle|random|forward --suite r2r|rxr|quard|g1 --split S
  --episodes N --out DIR``: plays a baseline on a suite, writes ``DIR/episodes.jsonl`` and
  ``DIR/metrics.json``.
* ``mobilevla eval compare RUN_A RUN_B``: exact McNemar on success and (VLN runs) paired
  bootstrap on SPL / NE of two runs on the same episodes (QUARD and G1 runs: the task's own
  success); prints JSON, and the verdict on stderr.
* ``mobilevla eval generate --suite r2r|rxr --split S --episodes N --out DIR``: writes the
  R2R-CE-format episode files of a generated suite.
* ``mobilevla eval browse RUN_DIR [--out DIR]``: writes the episode browser of the evaluation
  runs in RUN_DIR (a run folder, or a folder of them such as a demo run folder):
  ``RUN_DIR/episodes/index.html`` (``eval.browser``).
* ``mobilevla eval ablation NAME``: the paper's ablation tables; it trains, so it lives above
  this layer (``experiments.ablations``) and the top-level CLI mounts it here.

Only ``argparse`` (and the standard library) are imported at module level.
"""

from __future__ import annotations

import argparse
import json
import sys

SUITES = ("r2r", "rxr", "quard", "g1")
SPLITS = ("train", "val_seen", "val_unseen", "test")
POLICIES = ("oracle", "random", "forward")


def add_parser(subparsers: argparse._SubParsersAction, name: str) -> argparse.ArgumentParser:
    p = subparsers.add_parser(name, help="benchmark metrics and closed-loop evaluation")
    sub = p.add_subparsers(dest="eval_command", metavar="SUBCOMMAND")

    m = sub.add_parser("metrics", help="VLN-CE / QUARD / G1 metrics of a per-episode log; prints JSON")
    m.add_argument("--logs", required=True, help="per-episode JSONL log (design.md section 4)")
    m.add_argument("--gt", default=None, help="ground truth {episode_id: {locations: [...]}} .json or .json.gz")
    m.add_argument("--dtw", choices=("exact", "fast"), default="fast", help="DTW used by nDTW (VLN-CE default: fast)")
    m.add_argument("--success-distance", type=float, default=3.0, help="metres (VLN-CE: 3.0)")
    m.set_defaults(func=_cmd_metrics)

    r = sub.add_parser("run", help="play a policy on a benchmark suite; write logs and metrics")
    who = r.add_mutually_exclusive_group(required=True)
    who.add_argument("--policy", help="oracle | random | forward (more are registered by plug-ins)")
    who.add_argument("--checkpoint", help="a trained policy checkpoint directory (MobileVLAPolicy.save_pretrained)")
    r.add_argument("--action-interface", choices=("decoder", "parsing"), default="decoder",
                   help="with --checkpoint: the learned action decoder or deterministic parsing of the answer")
    r.add_argument("--batch", type=int, default=16, help="with --checkpoint: episodes played in lockstep per batched model call")
    r.add_argument("--goal-claim-min-prob", type=float, default=None,
                   help="with --checkpoint: the reasoning claims the goal in view only at p(in)/(p(in)+p(not)) >= this "
                        "(0: off; default: the checkpoint config's goal_claim_min_prob)")
    r.add_argument("--stop-confirmations", type=int, default=None,
                   help="with --checkpoint: a stop is obeyed when the policy says stop again after this many forward "
                        "steps (0: at once; default: the checkpoint config's stop_confirmations)")
    r.add_argument("--turn-commitment", action=argparse.BooleanOptionalAction, default=None,
                   help="with --checkpoint: a turn on the spot keeps its direction until the policy does something "
                        "else or has turned a full circle (default: the checkpoint config's turn_commitment)")
    r.add_argument("--suite", choices=SUITES, required=True)
    r.add_argument("--split", default="val_unseen", help="train | val_seen | val_unseen | test (choose on val_unseen, "
                   "report test)")
    r.add_argument("--episodes", type=int, default=None, help="episodes (QUARD: per task; G1: trials per task)")
    r.add_argument("--shape", choices=("standard", "tiny"), default=None,
                   help="r2r/rxr: the generated suite's shape (tiny: the demo's 2-3 rooms, goals 5-9 m, 100 steps; "
                   "episode ids <suite>-<k>)")
    r.add_argument("--offset", type=int, default=0, help="with --shape: start at episode offset+1 of the split")
    r.add_argument("--out", required=True, help="output folder (resumable: logged episodes are skipped)")
    r.add_argument("--workers", type=int, default=1, help="worker processes (spawn), or Ray tasks in flight")
    r.add_argument("--seed", type=int, default=0, help="policy seed")
    r.add_argument("--dtw", choices=("exact", "fast"), default="fast")
    r.add_argument("--data", default=None, help="R2R-CE/RxR-CE episode file to run instead of generated episodes")
    r.add_argument("--max-steps", type=int, default=None, help="override the suite's step limit")
    r.add_argument("--render", action="store_true", help="render RGB-D observations (model policies need them)")
    r.add_argument("--image-size", type=int, default=None,
                   help="square image size when rendering (default: the checkpoint's model.image_size; 64 otherwise)")
    from ..executor import add_cli_arguments

    add_cli_arguments(r)
    r.set_defaults(func=_cmd_run)

    c = sub.add_parser("compare", help="paired comparison of two runs on the same episodes (exact McNemar, paired bootstrap)")
    c.add_argument("a", help="run folder (or its episodes.jsonl, or its outcomes file) of row A")
    c.add_argument("b", help="run folder (or its episodes.jsonl, or its outcomes file) of row B")
    c.add_argument("--alpha", type=float, default=0.01, help="significance level of the verdict (default 0.01)")
    c.set_defaults(func=_cmd_compare)

    o = sub.add_parser("outcomes", help="write a run's per-episode outcomes (success, OS, NE, SPL, how it ended): "
                                        "a small file that compare and intervals read like the run itself")
    o.add_argument("run", help="run folder (or its episodes.jsonl)")
    o.add_argument("--out", default=None, help="output file (default RUN/outcomes.jsonl)")
    o.set_defaults(func=_cmd_outcomes)

    g = sub.add_parser("generate", help="write generated R2R-CE/RxR-CE-format episode files")
    g.add_argument("--suite", choices=("r2r", "rxr"), required=True)
    g.add_argument("--split", choices=SPLITS, required=True)
    g.add_argument("--episodes", type=int, default=20)
    g.add_argument("--out", required=True)
    g.set_defaults(func=_cmd_generate)

    b = sub.add_parser("browse", help="write the episode browser of evaluation runs: RUN_DIR/episodes/index.html")
    b.add_argument("run_dir", help="an evaluation run folder (with episodes.jsonl), or a folder of them (a demo run folder)")
    b.add_argument("--out", default=None, help="output folder (default RUN_DIR/episodes)")
    b.set_defaults(func=_cmd_browse)

    def _help(args: argparse.Namespace) -> int:
        p.print_help()
        return 0

    p.set_defaults(func=_help)
    return p


def _cmd_metrics(args: argparse.Namespace) -> int:
    from .episode_log import read_json_any, read_jsonl
    from .metrics import suite_metrics_from_logs

    try:
        rows = read_jsonl(args.logs)
        if not rows:
            raise ValueError(f"{args.logs}: the log has no episodes")
        records = [r for _, r in rows]
        where = [w for w, _ in rows]
        suite = {str(r.get("suite", "")) if isinstance(r, dict) else "" for r in records}
        gt = None
        if args.gt is not None:
            gt = read_json_any(args.gt)
            if not isinstance(gt, dict):
                raise ValueError(f"{args.gt}: must be a JSON object mapping episode ids to {{locations: [...]}}")
        elif not suite & {"quard", "g1"}:
            raise ValueError("--gt is required for VLN logs (nDTW needs the reference locations)")
        out = suite_metrics_from_logs(records, gt, dtw=args.dtw, where=where)
    except ValueError as e:
        print(f"mobilevla eval metrics: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(out, sort_keys=False))
    return 0


def _shaped_episodes(args: argparse.Namespace):
    """The episodes of ``--shape`` (None without it)."""
    if args.shape is None:
        if args.offset:
            raise ValueError("--offset needs --shape")
        return None
    if args.suite not in ("r2r", "rxr"):
        raise ValueError("--shape applies to the r2r and rxr suites")
    from ..tasks.suites import VLN_MAX_STEPS, generated_vln_episodes
    from ..tasks.vln_suite import SHAPES, TINY_MAX_STEPS

    steps = TINY_MAX_STEPS if args.shape == "tiny" else VLN_MAX_STEPS
    n = args.episodes or 20
    return generated_vln_episodes(args.suite, args.split, n, SHAPES[args.shape], max_steps=steps, offset=args.offset,
                                  id_prefix=f"{args.suite}-" if args.shape == "tiny" else "")


def _cmd_run(args: argparse.Namespace) -> int:
    try:
        args.episode_list = _shaped_episodes(args)
    except ValueError as e:
        print(f"mobilevla eval run: error: {e}", file=sys.stderr)
        return 2
    if args.checkpoint:
        return _cmd_run_checkpoint(args)
    from .runner import RunConfig, run_suite

    cfg = RunConfig(
        policy=args.policy,
        suite=args.suite,
        split=args.split,
        episodes=args.episodes,
        out=args.out,
        workers=args.workers,
        seed=args.seed,
        dtw=args.dtw,
        data=args.data,
        max_steps=args.max_steps,
        render=args.render,
        image_size=RunConfig.image_size if args.image_size is None else args.image_size,
    )
    try:
        metrics = run_suite(cfg, progress=True, episodes=args.episode_list, executor=_executor(args))
    except (ValueError, RuntimeError) as e:
        print(f"mobilevla eval run: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(metrics))
    return 0


def _executor(args: argparse.Namespace):
    from ..executor import from_cli

    return from_cli(args)


def _cmd_run_checkpoint(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .model_policy import run_checkpoint

    if not Path(args.checkpoint).is_dir():
        print(f"mobilevla eval run: error: checkpoint directory not found: {args.checkpoint}", file=sys.stderr)
        return 2
    try:
        metrics = run_checkpoint(
            args.checkpoint,
            suite=args.suite,
            split=args.split,
            out=args.out,
            episodes=args.episode_list if args.episode_list is not None else args.episodes,
            action_interface=args.action_interface,
            workers=args.workers,
            seed=args.seed,
            max_steps=args.max_steps,
            image_size=args.image_size,
            progress=True,
            dtw=args.dtw,
            batch=args.batch,
            data=args.data,
            executor=_executor(args),
            **{k: v for k, v in (("goal_claim_min_prob", args.goal_claim_min_prob), ("stop_confirmations", args.stop_confirmations),
                                             ("turn_commitment", args.turn_commitment)) if v is not None},  # None: the checkpoint config's
        )
    except (ValueError, RuntimeError) as e:
        print(f"mobilevla eval run: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(metrics))
    return 0


def _cmd_outcomes(args: argparse.Namespace) -> int:
    from pathlib import Path

    from ..io import read_jsonl
    from .browser import failure_cause
    from .metrics import OUTCOME_KIND, outcome_records, suite_rows_of_run

    run = Path(args.run)
    log = run / "episodes.jsonl" if run.is_dir() else run
    try:
        rows = suite_rows_of_run(run)
        if not rows:
            raise ValueError(f"{run}: no episodes logged (a run folder or its episodes.jsonl)")
        recs = [r for _, r in read_jsonl(log)]
        if recs[0].get("kind") == OUTCOME_KIND:
            raise ValueError(f"{log}: already an outcomes file; give the run folder or its episodes.jsonl")
        endings = [failure_cause(r) for r in recs]
    except ValueError as e:
        print(f"mobilevla eval outcomes: error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else (run if run.is_dir() else run.parent) / "outcomes.jsonl"
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in outcome_records(rows, endings)), encoding="utf-8")
    tmp.replace(out)
    print(f"{out}: {len(rows)} episodes", file=sys.stderr)
    return 0


def _cmd_compare(args: argparse.Namespace) -> int:
    from .metrics import suite_rows_of_run
    from .stats import compare_rows, metric_intervals

    try:
        rows = []
        for arg in (args.a, args.b):
            got = suite_rows_of_run(arg)
            if not got:
                raise ValueError(f"{arg}: no episodes logged (a run folder or its episodes.jsonl)")
            rows.append(got)
        cmp = compare_rows(rows[0], rows[1], alpha=args.alpha)
    except ValueError as e:
        print(f"mobilevla eval compare: error: {e}", file=sys.stderr)
        return 2
    out = {"a": {k: [v.value, v.lo, v.hi] for k, v in metric_intervals(rows[0]).items()},
           "b": {k: [v.value, v.lo, v.hi] for k, v in metric_intervals(rows[1]).items()}, **cmp.to_dict()}
    print(json.dumps(out))
    print(f"A {cmp.verdict} B: success {cmp.sr_a:.1f}% vs {cmp.sr_b:.1f}% on {cmp.n} episodes, only A {cmp.only_a}, only B {cmp.only_b}, "
          f"exact McNemar p = {cmp.p_mcnemar:.3g}", file=sys.stderr)
    return 0


def _cmd_generate(args: argparse.Namespace) -> int:
    from ..tasks.vln import write_vlnce_split
    from ..tasks.vln_suite import generate_vln_suite

    eps, gt = generate_vln_suite(args.suite, args.split, args.episodes)
    paths = write_vlnce_split(args.out, args.suite, args.split, eps, gt)
    print(json.dumps({"episodes": len(eps), "files": [str(p) for p in paths]}))
    return 0


def _cmd_browse(args: argparse.Namespace) -> int:
    from .browser import build_browser

    try:
        res = build_browser(args.run_dir, args.out)
    except (ValueError, OSError) as e:
        print(f"mobilevla eval browse: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps({k: res[k] for k in ("index", "runs", "episodes")}))
    return 0

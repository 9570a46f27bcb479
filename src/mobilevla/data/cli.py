"""``mobilevla data``: validate, generate, review and convert MobileVLA-CoT datasets.

Only ``argparse`` is imported at the top; the engine loads inside the handlers.
"""

from __future__ import annotations

import argparse
import sys


def add_parser(sub: argparse._SubParsersAction, name: str) -> None:
    p = sub.add_parser(name, help="validate, generate and convert MobileVLA-CoT datasets")
    ds = p.add_subparsers(dest="data_cmd", metavar="SUBCOMMAND", required=True)

    v = ds.add_parser(
        "validate",
        help="check a JSONL file against the MobileVLA-CoT schema",
        description="Reports every problem as FILE:LINE: field: message. The authors' reader's rules are errors; "
        "our stricter checks are warnings (FILE:LINE: field: warning: message) unless --strict. "
        "Exit 0 when there is no error.",
    )
    v.add_argument("file", help="the JSONL file")
    v.add_argument("--stage", choices=["long_sft", "action_sft", "grpo"], default=None,
                   help="also check the rules of one training stage (granularity, train split only)")
    v.add_argument("--root", default=None, help="folder that relative observation paths resolve against "
                   "(default: the JSONL file's folder)")
    v.add_argument("--check-files", action="store_true",
                   help="load every referenced file and check shape, dtype and finite values")
    v.add_argument("--behaviors", default=None,
                   help="comma-separated behavior vocabulary (default: the authors' 11 behaviors)")
    v.add_argument("--max-problems", type=int, default=0, help="stop printing after N problems (0: all)")
    v.add_argument("--strict", action="store_true",
                   help="our checks beyond the authors' reader (id present and unique, our optional fields, a "
                   "parsable grpo answer, NaN literals) are errors, not warnings")
    v.set_defaults(func=_validate)

    _add_engine_commands(ds)
    for extra in _EXTRA_COMMANDS:
        extra(ds)


# Later parts of the data engine append their own subcommand registrars here.
_EXTRA_COMMANDS: list = []


def _validate(args: argparse.Namespace) -> int:
    from ..schema import validate_file
    from ..types import BehaviorVocab

    vocab = BehaviorVocab(args.behaviors.split(",")) if args.behaviors else BehaviorVocab()
    errors = warnings = 0
    for problem in validate_file(args.file, stage=args.stage, root=args.root, check_files=args.check_files, vocab=vocab,
                                 strict=args.strict):
        warnings += problem.warning
        errors += not problem.warning
        if not args.max_problems or errors + warnings <= args.max_problems:
            print(problem)
    if errors:
        print(f"{args.file}: {errors} error(s), {warnings} warning(s)", file=sys.stderr)
        return 1
    print(f"{args.file}: valid" + (f" ({warnings} warning(s))" if warnings else ""), file=sys.stderr)
    return 0


# --------------------------------------------------------------------------------------
# The data engine: generate, finalize, stats, review, convert
# --------------------------------------------------------------------------------------


def _add_engine_commands(ds) -> None:
    from ..configuration import DeprecatedAlias

    g = ds.add_parser(
        "generate",
        help="run the CoT data engine (teacher -> 4-stage QC) and write a MobileVLA-CoT dataset",
        description="Annotates train-split trajectories (simulator expert rollouts with --record, or folders with "
        "--trajectories). Resumable: rerun the same command after an interruption.",
    )
    src = g.add_mutually_exclusive_group(required=True)
    src.add_argument("--record", choices=["smoke", "quick"], help="record simulator expert trajectories (train split) first, "
                     "sizes of data.config.DATA_PRESETS: smoke (4 episodes) | quick (56)")
    src.add_argument("--preset", dest="record", choices=["smoke", "quick"], action=DeprecatedAlias, new="--record")
    src.add_argument("--trajectories", nargs="+", metavar="DIR", help="trajectory folders, or folders of them")
    g.add_argument("--out", required=True, help="output folder (dataset, observations, statistics, review queue)")
    g.add_argument("--teacher", choices=["template", "openai"], default="template")
    g.add_argument("--base-url", default=None, help="OpenAI-compatible endpoint, e.g. http://127.0.0.1:8000/v1 (vLLM) or "
                   "https://generativelanguage.googleapis.com/v1beta/openai/ (Gemini)")
    g.add_argument("--model", default=None, help="model name at the endpoint (default gemini-2.5-flash)")
    g.add_argument("--api-key-env", default=None, help="environment variable holding the API key")
    g.add_argument("--concurrency", type=int, default=None, help="teacher requests in flight")
    g.add_argument("--timeout", type=float, default=None, help="seconds per teacher request")
    g.add_argument("--max-retries", type=int, default=None)
    g.add_argument("--mix", default=None, help="granularity weights, e.g. episode=18,step=78,nav=38 (the default)")
    g.add_argument("--episodes", type=int, default=None, help="with --record: expert episodes per suite")
    g.add_argument("--seed", type=int, default=None)
    g.add_argument("--rate-limit", type=float, default=0.0, help="at most N teacher calls per second (0: no limit)")
    g.add_argument("--retry-errors", action="store_true", help="re-request samples whose teacher call failed before")
    g.add_argument("--no-auto-verify", action="store_true", help="no automatic verifier in the manual stage")
    g.add_argument("--config", default=None, help="a YAML file with a `data:` section (or DataConfig fields)")
    g.add_argument("--no-progress", action="store_true")
    g.add_argument("--workers", type=int, default=1, help="with --record: expert recordings in parallel (processes or Ray tasks)")
    from ..executor import add_cli_arguments

    add_cli_arguments(g)
    g.set_defaults(func=_generate)

    f = ds.add_parser("finalize", help="redo QC, statistics and the review queue of an output folder from its journal")
    f.add_argument("--out", required=True)
    f.set_defaults(func=_finalize)

    st = ds.add_parser("stats", help="print the filtering-statistics table of an output folder")
    st.add_argument("out")
    st.add_argument("--json", action="store_true")
    st.set_defaults(func=_stats)

    rv = ds.add_parser("review", help="manual verification: the review queue and reviewers' verdicts")
    rs = rv.add_subparsers(dest="review_cmd", metavar="ACTION", required=True)
    ri = rs.add_parser("import", help="apply a verdicts.jsonl ({id, verdict: accept|reject, reason}) and redo QC")
    ri.add_argument("verdicts")
    ri.add_argument("--out", required=True)
    ri.set_defaults(func=_review_import)
    rx = rs.add_parser("export", help="rewrite review/queue.jsonl and review/index.html")
    rx.add_argument("--out", required=True)
    rx.set_defaults(func=_finalize)

    cv = ds.add_parser("convert", help="import data from other formats")
    cs = cv.add_subparsers(dest="convert_cmd", metavar="FORMAT", required=True)
    ca = cs.add_parser("authors", help="the authors' MobileVLA-CoT JSONL -> our dataset folder (observations copied)")
    ca.add_argument("file")
    ca.add_argument("--out", required=True)
    ca.add_argument("--root", default=None, help="folder its relative paths resolve against (default: the file's folder)")
    ca.add_argument("--train-only", action="store_true", help="drop records whose split is not train")
    ca.set_defaults(func=_convert_authors)
    cr = cs.add_parser("r2r-ce", help="R2R-CE / RxR-CE episodes (+ _gt file, + frames) -> trajectory folders")
    cr.add_argument("episodes", help="{split}.json[.gz]")
    cr.add_argument("--gt", required=True, help="{split}_gt.json[.gz] with actions and locations")
    cr.add_argument("--frames", required=True, help="folder with <episode_id>/rgb/0000.png ... (and depth/*.npy)")
    cr.add_argument("--split", default=None, help="the split name (default: from the file name)")
    cr.add_argument("--embodiment", default="go2", choices=["go2", "g1"])
    cr.add_argument("--out", required=True)
    cr.set_defaults(func=_convert_r2r)
    cq = cs.add_parser("quard-log", help="a QUARD-style step log (JSONL, one step per line) -> trajectory folders")
    cq.add_argument("file")
    cq.add_argument("--out", required=True)
    cq.add_argument("--embodiment", default="go2", choices=["go2", "g1"])
    cq.set_defaults(func=_convert_quard)


def _err(msg: str) -> int:
    print(f"mobilevla data: error: {msg}", file=sys.stderr)
    return 2


def _parse_mix(text: str) -> dict[str, float]:
    out = {}
    for part in text.split(","):
        if "=" not in part:
            raise ValueError(f"--mix: expected name=weight, got {part!r}")
        k, v = part.split("=", 1)
        out[k.strip()] = float(v)
    return out


def _generate(args: argparse.Namespace) -> int:
    from dataclasses import replace
    from pathlib import Path

    from .engine import ResumeMismatch, generate, load_sources
    from .requests import SplitError
    from .teachers import TeacherError

    try:
        cfg = _load_data_config(args.config)
        t = cfg.teacher
        t = replace(t, kind=args.teacher, **{k: v for k, v in {
            "base_url": args.base_url, "model": args.model, "api_key_env": args.api_key_env, "concurrency": args.concurrency,
            "timeout_s": args.timeout, "max_retries": args.max_retries}.items() if v is not None})
        cfg = replace(cfg, teacher=t)
        if args.mix:
            cfg = replace(cfg, mix=_parse_mix(args.mix))
        if args.seed is not None:
            cfg = replace(cfg, seed=args.seed)
        if args.no_auto_verify:
            cfg = replace(cfg, qc=replace(cfg.qc, auto_verify=False))
        out = Path(args.out)
        if args.record:
            from .simsource import record_preset

            from ..executor import from_cli

            folders = record_preset(args.record, out / "trajectories", episodes=args.episodes, seed=cfg.seed, progress=not args.no_progress,
                                    executor=from_cli(args), workers=args.workers)
            sources = load_sources(folders)
        else:
            sources = load_sources(args.trajectories)
        res = generate(sources, out, cfg, progress=not args.no_progress, retry_errors=args.retry_errors, rate_limit=args.rate_limit)
    except (SplitError, ResumeMismatch, TeacherError, ValueError, FileNotFoundError, RuntimeError) as e:
        return _err(str(e))
    print((out / "stats.md").read_text(encoding="utf-8"))
    print(f"{res.dataset}: {res.stats['final']['total']} records ({res.requested} teacher calls, {res.reused} reused)", file=sys.stderr)
    return 0


def _load_data_config(path):
    from .config import DataConfig

    if path is None:
        return DataConfig()
    from ..configuration import from_dict, load_yaml_dict

    d = load_yaml_dict(path)
    return from_dict(DataConfig, d.get("data", d), prefix="data")


def _finalize(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .engine import finalize_dir
    from .quality import statistics_markdown

    try:
        stats = finalize_dir(args.out)
    except (ValueError, FileNotFoundError) as e:
        return _err(str(e))
    print(statistics_markdown(stats))
    print(f"review queue: {Path(args.out) / 'review' / 'index.html'}", file=sys.stderr)
    return 0


def _stats(args: argparse.Namespace) -> int:
    from pathlib import Path

    p = Path(args.out) / ("stats.json" if args.json else "stats.md")
    if not p.exists():
        return _err(f"{p}: not found (run `mobilevla data generate` first)")
    print(p.read_text(encoding="utf-8"))
    return 0


def _review_import(args: argparse.Namespace) -> int:
    from .quality import statistics_markdown
    from .engine import import_verdicts

    try:
        stats = import_verdicts(args.out, args.verdicts)
    except (ValueError, FileNotFoundError) as e:
        return _err(str(e))
    print(statistics_markdown(stats))
    return 0


def _convert_authors(args: argparse.Namespace) -> int:
    from .convert import import_authors_jsonl

    try:
        n, problems = import_authors_jsonl(args.file, args.out, root=args.root, train_only=args.train_only)
    except (ValueError, FileNotFoundError) as e:
        return _err(str(e))
    for p in problems:
        print(p)
    print(f"{args.out}: {n} records imported, {len(problems)} problem(s) skipped", file=sys.stderr)
    return 1 if problems and not n else 0


def _convert_r2r(args: argparse.Namespace) -> int:
    from .convert import import_r2r_ce

    try:
        folders = import_r2r_ce(args.episodes, args.gt, args.frames, args.out, split=args.split, embodiment=args.embodiment)
    except (ValueError, FileNotFoundError) as e:
        return _err(str(e))
    print(f"{args.out}: {len(folders)} trajectories written", file=sys.stderr)
    return 0


def _convert_quard(args: argparse.Namespace) -> int:
    from .convert import import_quard_log

    try:
        folders = import_quard_log(args.file, args.out, embodiment=args.embodiment)
    except (ValueError, FileNotFoundError) as e:
        return _err(str(e))
    print(f"{args.out}: {len(folders)} trajectories written", file=sys.stderr)
    return 0

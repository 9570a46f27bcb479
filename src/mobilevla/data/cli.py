"""``mobilevla data``: validate MobileVLA-CoT JSONL files (and, with the data engine, generate them)."""

from __future__ import annotations

import argparse
import sys


def add_parser(sub: argparse._SubParsersAction, name: str) -> None:
    p = sub.add_parser(name, help="validate, generate and convert MobileVLA-CoT datasets")
    ds = p.add_subparsers(dest="data_cmd", metavar="SUBCOMMAND", required=True)

    v = ds.add_parser(
        "validate",
        help="check a JSONL file against the MobileVLA-CoT schema",
        description="Reports every problem as FILE:LINE: field: message; exit 0 only when the file is valid.",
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
    v.set_defaults(func=_validate)

    for extra in _EXTRA_COMMANDS:
        extra(ds)


# Later parts of the data engine append their own subcommand registrars here.
_EXTRA_COMMANDS: list = []


def _validate(args: argparse.Namespace) -> int:
    from ..schema import validate_file
    from ..types import BehaviorVocab

    vocab = BehaviorVocab(args.behaviors.split(",")) if args.behaviors else BehaviorVocab()
    count = 0
    for problem in validate_file(args.file, stage=args.stage, root=args.root, check_files=args.check_files, vocab=vocab):
        count += 1
        if not args.max_problems or count <= args.max_problems:
            print(problem)
    if count:
        print(f"{args.file}: {count} problem(s)", file=sys.stderr)
        return 1
    print(f"{args.file}: valid", file=sys.stderr)
    return 0

"""The ``mobilevla`` command line.

Each top-level command lives in its part's own ``cli`` module, which exposes
``add_parser(subparsers, name)``; those modules import only ``argparse`` at the top so that
``mobilevla --help`` stays fast (torch and mujoco load inside the handlers). A command whose
part is not built yet says so and exits with status 2; nothing prints made-up output.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Sequence

from . import __version__

# command -> (module, the issue that builds it, one-line help)
COMMANDS: dict[str, tuple[str, str, str]] = {
    "config": ("mobilevla.config_cli", "#2", "show presets and resolved configs"),
    "data": ("mobilevla.data.cli", "#2/#5", "validate, generate and convert MobileVLA-CoT datasets"),
    "sim": ("mobilevla.sim.cli", "#3", "the MuJoCo simulator: render scenes and robots"),
    "train": ("mobilevla.train.cli", "#7", "supervised fine-tuning (two stages) and offline GRPO"),
    "eval": ("mobilevla.eval.cli", "#4/#8", "benchmark metrics and closed-loop evaluation"),
    "serve": ("mobilevla.deploy.cli", "#9", "the remote policy server (WebSocket + msgpack)"),
    "robot": ("mobilevla.deploy.cli", "#9", "the robot-side runtime (sim, Go2, G1)"),
    "demo": ("mobilevla.demo", "#8", "the whole pipeline on the embedded tiny default"),
}

NOT_BUILT_EXIT = 2


def _placeholder(sub: argparse._SubParsersAction, name: str, issue: str, help_: str, err: str) -> None:
    p = sub.add_parser(name, help=f"{help_} [not built yet]", add_help=True)
    p.add_argument("rest", nargs=argparse.REMAINDER)

    def run(args: argparse.Namespace) -> int:
        print(
            f"mobilevla {name}: this part is not built yet (issue {issue}); nothing was run.",
            file=sys.stderr,
        )
        return NOT_BUILT_EXIT

    p.set_defaults(func=run)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mobilevla",
        description="MobileVLA-R1 2.0: reasoning-conditioned vision-language-action control for mobile robots.",
    )
    parser.add_argument("--version", action="version", version=f"mobilevla {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, issue, help_) in COMMANDS.items():
        try:
            mod = importlib.import_module(module)
            add = getattr(mod, "add_parser")
        except ModuleNotFoundError as e:
            if e.name is not None and module.startswith(e.name):
                _placeholder(sub, name, issue, help_, str(e))
                continue
            raise
        except AttributeError:
            _placeholder(sub, name, issue, help_, "no add_parser")
            continue
        add(sub, name)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0 if args.command is None else NOT_BUILT_EXIT
    try:
        rc = args.func(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # user-facing errors carry their own message
        from .configuration import ConfigError

        if isinstance(e, (ConfigError, FileNotFoundError)):
            print(f"mobilevla {args.command}: error: {e}", file=sys.stderr)
            return 2
        raise
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())

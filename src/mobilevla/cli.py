"""The ``mobilevla`` command line.

Each top-level command lives in its part's own ``cli`` module, which exposes
``add_parser(subparsers, name)``; those modules import only ``argparse`` at the top so that
``mobilevla --help`` stays fast (torch and mujoco load inside the handlers).

This module sits above every part, so it is the one that hands the whole-system config loader
(``mobilevla.config.load_config``) to the commands that need it, as ``args.load_config``: the
parts' own modules never import the whole-system config.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from typing import Sequence

from . import __version__

# command -> the module whose add_parser(subparsers, name) builds it (and writes its help)
COMMANDS: dict[str, str] = {
    "config": "mobilevla.config_cli",
    "data": "mobilevla.data.cli",
    "sim": "mobilevla.sim.cli",
    "train": "mobilevla.train.cli",
    "eval": "mobilevla.eval.cli",
    "serve": "mobilevla.deploy.cli",
    "robot": "mobilevla.deploy.cli",
    "demo": "mobilevla.experiments.demo",
}

# (command, subcommand) -> the module whose add_parser(subparsers, name) builds it: subcommands
# that belong under a part's command but run the layers above it (an ablation trains and evaluates)
SUBCOMMANDS: dict[tuple[str, str], str] = {
    ("eval", "ablation"): "mobilevla.experiments.ablations",
}


def load_config(preset: str = "tiny", path: str | os.PathLike | None = None, overrides: Sequence[str] = ()):
    """``mobilevla.config.load_config``, imported on first use (``--help`` stays light)."""
    from .config import load_config as load

    return load(preset=preset, path=path, overrides=overrides)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mobilevla",
        description="MobileVLA-R1 2.0: reasoning-conditioned vision-language-action control for mobile robots.",
    )
    parser.add_argument("--version", action="version", version=f"mobilevla {__version__}")
    parser.set_defaults(load_config=load_config)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module in COMMANDS.items():
        importlib.import_module(module).add_parser(sub, name)
    for (name, subname), module in SUBCOMMANDS.items():
        nested = next(a for a in sub.choices[name]._actions if isinstance(a, argparse._SubParsersAction))
        importlib.import_module(module).add_parser(nested, subname)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0 if args.command is None else 2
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

"""``mobilevla config``: list presets, print a resolved config."""

from __future__ import annotations

import argparse


def add_parser(sub: argparse._SubParsersAction, name: str) -> None:
    p = sub.add_parser(name, help="show presets and resolved configs")
    cs = p.add_subparsers(dest="config_cmd", metavar="SUBCOMMAND", required=True)
    lp = cs.add_parser("presets", help="list the named presets")
    lp.set_defaults(func=_presets)
    sp = cs.add_parser("show", help="print the resolved config as YAML")
    add_config_args(sp)
    sp.set_defaults(func=_show)


def add_config_args(p: argparse.ArgumentParser) -> None:
    """The config flags: ``--preset``, ``--config``, ``--set KEY=VALUE`` (and, for ``show``, the
    same overrides as positional arguments)."""
    from .configuration import add_set_argument

    p.add_argument("--preset", default="tiny", help="config preset: tiny (default) | small | navila-8b")
    p.add_argument("--config", default=None, help="YAML file overlaid on the preset")
    add_set_argument(p, dest="set_overrides")
    p.add_argument("overrides", nargs="*", default=[], metavar="KEY=VALUE", help="dotted overrides, as with --set")


def resolve(args: argparse.Namespace):
    """Preset, then ``--config``, then the positional overrides, then the ``--set`` ones."""
    from .config import load_config

    return load_config(args.preset, args.config, [*args.overrides, *args.set_overrides])


def _presets(args: argparse.Namespace) -> int:
    from .config import PRESETS

    for name, doc in PRESETS.describe().items():
        print(f"{name:12s} {doc}")
    return 0


def _show(args: argparse.Namespace) -> int:
    import yaml

    from .config import to_dict

    print(yaml.safe_dump(to_dict(resolve(args)), sort_keys=False), end="")
    return 0

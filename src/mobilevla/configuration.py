"""Dataclass configuration machinery: strict dict/YAML loading, dotted overrides, presets.

Every part of the package keeps its own config dataclass next to its code
(``mobilevla/<part>/config.py``); ``mobilevla.config`` composes them into one
``MobileVLAConfig`` and registers the named presets. This module knows nothing about the
parts: it only turns dicts and ``a.b.c=value`` strings into dataclasses, refusing unknown
keys with a "did you mean" hint. On the command line, every command takes its overrides as
``--set KEY=VALUE`` (``add_set_argument``); a renamed flag keeps working through
``DeprecatedAlias``.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import json
import os
import sys
import types
import typing
from pathlib import Path
from typing import Any, Callable, TypeVar

import yaml

T = TypeVar("T")


class ConfigError(ValueError):
    """A config key, value or preset that cannot be used; the message names the key."""


def _suggest(name: str, options: typing.Iterable[str]) -> str:
    close = difflib.get_close_matches(name, list(options), n=1, cutoff=0.5)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Convert a YAML/JSON value to the annotated type, or raise ``ConfigError``."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{where}: cannot be {value!r}")
    if typing.get_origin(tp) is typing.Literal:
        if value not in args:
            raise ConfigError(f"{where}: must be one of {list(args)}, got {value!r}{_suggest(str(value), map(str, args))}")
        return value
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: must be a mapping, got {type(value).__name__}")
        return from_dict(tp, value, prefix=where)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: must be true or false, got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        raise ConfigError(f"{where}: must be an integer, got {value!r}")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)  # YAML reads "2e-4" as a string
            except ValueError:
                pass
        raise ConfigError(f"{where}: must be a number, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{where}: must be a string, got {value!r}")
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: must be a list, got {value!r}")
        if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
            if len(value) != len(args):
                raise ConfigError(f"{where}: must have {len(args)} items, got {len(value)}")
            return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        inner = args[0] if args else Any
        items = [_coerce(v, inner, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: must be a mapping, got {value!r}")
        kt, vt = args if args else (Any, Any)
        return {_coerce(k, kt, where): _coerce(v, vt, f"{where}.{k}") for k, v in value.items()}
    return value


def from_dict(cls: type[T], data: dict[str, Any], prefix: str = "") -> T:
    """Build ``cls`` from a nested dict; unknown keys are errors that suggest a close name."""
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix or 'config'}: must be a mapping, got {type(data).__name__}")
    hints = _hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in data.items():
        where = f"{prefix}.{key}" if prefix else str(key)
        if key not in names:
            raise ConfigError(f"unknown config key {where!r}{_suggest(str(key), names)}")
        kwargs[key] = _coerce(value, hints[key], where)
    try:
        obj = cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{prefix or cls.__name__}: {e}") from None
    return obj


def to_dict(obj: Any) -> Any:
    """A plain, YAML/JSON-safe dict of a (nested) dataclass."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"train.sft.lr=1e-4"`` -> ``(["train", "sft", "lr"], 1e-4)``; values parsed as YAML."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like key.path=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"override {text!r} has an empty key")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as e:
        raise ConfigError(f"override {text!r}: value is not valid YAML: {e}") from None
    return key.split("."), value


def apply_overrides(cfg: T, overrides: typing.Sequence[str]) -> T:
    """Return a copy of ``cfg`` with dotted ``key=value`` overrides applied (strictly)."""
    data = to_dict(cfg)
    for text in overrides:
        path, value = parse_override(text)
        node = data
        for i, part in enumerate(path[:-1]):
            where = ".".join(path[: i + 1])
            if not isinstance(node, dict) or part not in node:
                opts = node.keys() if isinstance(node, dict) else []
                raise ConfigError(f"unknown config key {where!r}{_suggest(part, opts)}")
            node = node[part]
        if not isinstance(node, dict) or path[-1] not in node:
            opts = node.keys() if isinstance(node, dict) else []
            raise ConfigError(f"unknown config key {'.'.join(path)!r}{_suggest(path[-1], opts)}")
        node[path[-1]] = value
    return from_dict(type(cfg), data)


def merge_dict(cfg: T, data: dict[str, Any]) -> T:
    """Overlay a (partial) nested dict on ``cfg``, strictly."""
    base = to_dict(cfg)

    def merge(dst: dict, src: dict, prefix: str) -> None:
        for k, v in src.items():
            where = f"{prefix}.{k}" if prefix else str(k)
            if k not in dst:
                raise ConfigError(f"unknown config key {where!r}{_suggest(str(k), dst.keys())}")
            if isinstance(v, dict) and isinstance(dst[k], dict):
                merge(dst[k], v, where)
            else:
                dst[k] = v

    merge(base, data, "")
    return from_dict(type(cfg), base)


def load_yaml_dict(path: str | os.PathLike) -> dict[str, Any]:
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML: {e}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping")
    return data


def save_config(cfg: Any, path: str | os.PathLike) -> Path:
    """Write the resolved config as YAML (``.yaml``/``.yml``) or JSON, atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = to_dict(cfg)
    text = json.dumps(data, indent=2) if path.suffix == ".json" else yaml.safe_dump(data, sort_keys=False)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)
    return path


class PresetRegistry(typing.Generic[T]):
    """Named config factories; an unknown name is an error that suggests the closest one."""

    def __init__(self, kind: str):
        self.kind = kind
        self._factories: dict[str, Callable[[], T]] = {}
        self._docs: dict[str, str] = {}

    def register(self, name: str, doc: str = "") -> Callable[[Callable[[], T]], Callable[[], T]]:
        def deco(fn: Callable[[], T]) -> Callable[[], T]:
            if name in self._factories:
                raise ValueError(f"{self.kind} preset {name!r} registered twice")
            self._factories[name] = fn
            self._docs[name] = doc or (fn.__doc__ or "").strip().splitlines()[0] if (doc or fn.__doc__) else ""
            return fn

        return deco

    def names(self) -> list[str]:
        return list(self._factories)

    def describe(self) -> dict[str, str]:
        return dict(self._docs)

    def get(self, name: str) -> T:
        if name not in self._factories:
            raise ConfigError(f"unknown {self.kind} preset {name!r}{_suggest(name, self._factories)}; known: {self.names()}")
        return self._factories[name]()


# --------------------------------------------------------------------------------------
# Command-line flags
# --------------------------------------------------------------------------------------


def add_set_argument(p: argparse.ArgumentParser, example: str = "sft.lr=1e-4", dest: str = "overrides",
                     what: str = "dotted config override") -> argparse.Action:
    """``--set KEY=VALUE`` (repeatable, applied in order) into ``args.<dest>`` (a list)."""
    return p.add_argument("--set", dest=dest, action="append", default=[], metavar="KEY=VALUE",
                          help=f"{what}, e.g. --set {example} (repeatable)")


class DeprecatedAlias(argparse.Action):
    """The former name of a flag: stores into the new flag's ``dest`` (appends with
    ``append=True``) and says on stderr which flag to use. Hidden from ``--help``."""

    def __init__(self, option_strings, dest, new: str = "", append: bool = False, **kw):
        kw.setdefault("default", argparse.SUPPRESS)
        kw.setdefault("help", argparse.SUPPRESS)
        super().__init__(option_strings, dest, **kw)
        self.new, self.append = new, append

    def __call__(self, parser, namespace, values, option_string=None):
        print(f"{parser.prog}: {option_string} is the former name of {self.new}; use {self.new}", file=sys.stderr)
        if self.append:
            values = [*(getattr(namespace, self.dest, None) or []), values]
        setattr(namespace, self.dest, values)

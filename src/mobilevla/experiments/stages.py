"""Stage folders: a finished stage leaves ``<folder>/DONE.json`` (its result and its inputs) and
is skipped when it is run again with the same inputs; ``key_of`` names folders by their inputs."""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable


def key_of(obj: Any) -> str:
    """10 hex digits of the SHA-256 of ``obj`` as sorted JSON (``str`` for what JSON lacks)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:10]


class Stages:
    """Stage folders with ``DONE.json`` markers; prints progress lines."""

    def __init__(self, root: Path, total: int, progress: bool = True):
        self.root = root
        self.total = total
        self.k = 0
        self.progress = progress
        self.timings: dict[str, float] = {}

    def say(self, msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    def announce(self, msg: str) -> None:
        """Count a stage that runs outside ``run`` (or does not run), with its progress line."""
        self.k += 1
        self.say(f"[demo {self.k}/{self.total}] {msg}")

    def run(self, name: str, folder: Path, fn: Callable[[Path], dict[str, Any]], inputs: Any = None,
            relevant: Callable[[Any], Any] | None = None) -> dict[str, Any]:
        """``relevant``: the part of ``inputs`` the folder depends on (compared on reuse; default all)."""
        self.k += 1
        done = folder / "DONE.json"
        tag = f"[demo {self.k}/{self.total}] {name}"
        if done.exists():
            info = json.loads(done.read_text(encoding="utf-8"))
            want = json.loads(json.dumps(inputs, default=str))
            pick = relevant or (lambda x: x)
            if "inputs" in info and pick(info["inputs"]) != pick(want):
                raise SystemExit(f"{tag}: {folder} was made with other settings ({info['inputs']!r}, now {want!r}); "
                                 f"use another --out or delete {folder}")
            self.say(f"{tag}: done before ({folder}), skipped")
            self.timings[name] = float(info.get("seconds", 0.0))
            return info
        self.say(f"{tag}: running -> {folder}")
        folder.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        info = fn(folder) or {}
        info["seconds"] = round(time.perf_counter() - t0, 2)
        info["inputs"] = inputs
        tmp = folder / ".DONE.json.tmp"
        tmp.write_text(json.dumps(info, indent=1, default=str), encoding="utf-8")
        os.replace(tmp, done)
        self.timings[name] = info["seconds"]
        self.say(f"{tag}: finished in {info['seconds']:.1f} s")
        return info


__all__ = ["key_of", "Stages"]

"""Write one benchmark's section into benchmarks/RESULTS.md (between markers, under a file lock),
so several benchmark scripts can record side by side without clobbering each other."""

from __future__ import annotations

import datetime as _dt
import fcntl
import os
import platform
import subprocess
from pathlib import Path

RESULTS = Path(__file__).with_name("RESULTS.md")
HEADER = "# Benchmark results\n\nEach section is written by the script named in it; rerun that command to reproduce.\n"


def machine() -> str:
    try:
        cpu = next(l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name"))
    except Exception:
        cpu = platform.processor() or "unknown CPU"
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = float("nan")
    return f"{os.cpu_count()} cores ({cpu}), {platform.system()} {platform.release()}, Python {platform.python_version()}, load avg at start {load:.2f}"


def record(name: str, command: str, body: str) -> None:
    """Replace (or append) the section ``name`` with ``body`` (markdown)."""
    date = _dt.datetime.now().strftime("%Y-%m-%d %H:%M")
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=RESULTS.parent).stdout.strip()
    except Exception:
        rev = ""
    section = (
        f"<!-- BEGIN {name} -->\n## {name}\n\n"
        f"- command: `{command}`\n- machine: {machine()}\n- date: {date}" + (f" (commit {rev})" if rev else "") + "\n\n"
        f"{body.strip()}\n<!-- END {name} -->\n"
    )
    RESULTS.touch()
    with open(RESULTS, "r+", encoding="utf-8") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        text = fh.read() or HEADER
        begin, end = f"<!-- BEGIN {name} -->", f"<!-- END {name} -->"
        if begin in text and end in text:
            a = text.index(begin)
            b = text.index(end) + len(end) + 1
            text = text[:a] + section + text[b:]
        else:
            text = text.rstrip("\n") + "\n\n" + section
        fh.seek(0)
        fh.truncate()
        fh.write(text)
        fcntl.flock(fh, fcntl.LOCK_UN)

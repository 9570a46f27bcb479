"""The command line stays light: --help imports no heavy framework."""

from __future__ import annotations

import subprocess
import sys


def test_help_lists_every_command_without_heavy_imports():
    code = (
        "import sys; from mobilevla.cli import build_parser; p = build_parser(); "
        "h = p.format_help(); print(h); "
        "print('HEAVY', sorted(m for m in ('torch', 'mujoco', 'transformers') if m in sys.modules))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    for cmd in ("data", "sim", "train", "eval", "serve", "robot", "demo", "config"):
        assert cmd in r.stdout
    assert "HEAVY []" in r.stdout, r.stdout[-200:]


def test_no_command_prints_help():
    r = subprocess.run([sys.executable, "-m", "mobilevla.cli"], capture_output=True, text=True)
    assert r.returncode == 0 and "usage: mobilevla" in r.stdout

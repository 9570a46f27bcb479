"""The package's layers only point down, and no package's modules import each other in a
cycle: the import-linter contracts in pyproject.toml hold, and they catch a violation."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("importlinter")

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = ROOT / "pyproject.toml"
LINT = ("import sys; from importlinter.cli import lint_imports; "
        "sys.exit(lint_imports(config_filename=sys.argv[1], no_cache=True, no_logo=True))")


def _lint(src: Path, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(src)}
    return subprocess.run([sys.executable, "-c", LINT, str(PYPROJECT)], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=120)


def test_the_package_keeps_its_layer_and_cycle_contracts(tmp_path):
    r = _lint(ROOT / "src", tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "2 kept, 0 broken" in r.stdout


def _copy_package(tmp_path: Path) -> Path:
    src = tmp_path / "src"
    shutil.copytree(ROOT / "src" / "mobilevla", src / "mobilevla", ignore=shutil.ignore_patterns("__pycache__"))
    return src


@pytest.mark.parametrize("module, line, broken", [
    # an upward import: the simulator reaching into the tasks above it
    ("sim/navgrid.py", "from ..tasks import oracle", "mobilevla.sim.navgrid -> mobilevla.tasks.oracle"),
    # a cycle inside one package: review and engine importing each other
    ("data/review.py", "from . import engine", ".review -> .engine"),
])
def test_a_violation_breaks_the_contracts(tmp_path, module, line, broken):
    src = _copy_package(tmp_path)
    with open(src / "mobilevla" / module, "a", encoding="utf-8") as fh:
        fh.write(f"\n{line}  # noqa: E402,F401\n")
    r = _lint(src, tmp_path)
    assert r.returncode == 1, r.stdout + r.stderr
    assert broken in r.stdout

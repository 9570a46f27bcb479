"""Small modules with one job: no module of the package is over 600 lines."""

from __future__ import annotations

from pathlib import Path

import mobilevla

MAX_LINES = 600


def test_no_module_in_the_package_is_over_600_lines():
    root = Path(mobilevla.__file__).resolve().parent
    modules = sorted(root.rglob("*.py"))
    assert len(modules) > 50  # the package itself, not an empty folder
    sizes = {str(p.relative_to(root)): sum(1 for _ in p.open(encoding="utf-8")) for p in modules}
    over = {name: n for name, n in sizes.items() if n > MAX_LINES}
    assert not over, f"modules over {MAX_LINES} lines (split them by job): {over}"

"""The per-update GRPO curves of a run's ``log.jsonl`` as one figure (``grpo_curves.png``).

Panels, one point per logged update: the total reward and each reward term (``reward_*``:
mov / beh / fmt offline; success / progress / spl / collision as well in closed loop), the k3
KL to pi_ref, the clip fraction (mean and max over the epochs of an update), the ratio's spread
(``ratio_std``, ``ratio_max_dev``) and the fraction of groups whose rewards are all equal.
Rendered with matplotlib's Agg canvas (no display, no global backend change).

    from mobilevla.train.curves import plot_grpo_curves
    plot_grpo_curves("runs/grpo/log.jsonl")          # -> runs/grpo/grpo_curves.png
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Sequence

from .loop_utils import read_log

CURVES_NAME = "grpo_curves.png"
_SKIP = ("reward_std",)


def _panels(keys: Sequence[str]) -> list[tuple[str, list[str]]]:
    terms = [k for k in keys if k.startswith("reward_") and k not in _SKIP]
    return [
        ("reward (total and per term)", ["reward", *terms]),
        ("KL to pi_ref (k3)", ["kl"]),
        ("clip fraction", ["clip_frac", "clip_frac_max"]),
        ("ratio spread", ["ratio_std", "ratio_max_dev"]),
        ("zero-variance groups", ["frac_zero_std_groups"]),
    ]


def _series(rows: Sequence[dict[str, Any]], key: str) -> tuple[list[int], list[float]]:
    xs, ys = [], []
    for r in rows:
        v = r.get(key)
        if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
            xs.append(int(r["step"]))
            ys.append(float(v))
    return xs, ys


def plot_grpo_curves(log: str | os.PathLike, out: str | os.PathLike | None = None, title: str | None = None) -> Path:
    """Write the curves of ``log`` (a GRPO run's ``log.jsonl``) to ``out`` (default
    ``grpo_curves.png`` beside the log); returns the PNG's path."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    log = Path(log)
    rows = [r for r in read_log(log) if "step" in r]
    if not rows:
        raise ValueError(f"{log}: no logged updates to plot")
    keys = list(dict.fromkeys(k for r in rows for k in r))
    panels = _panels(keys)
    fig = Figure(figsize=(13, 7.5), dpi=100)
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 3).ravel()
    for ax, (name, series) in zip(axes, panels):
        drawn = 0
        for key in series:
            xs, ys = _series(rows, key)
            if xs:
                ax.plot(xs, ys, marker="." if len(xs) < 30 else None, lw=2.0 if key == "reward" else 1.0, label=key)
                drawn += 1
        ax.set_title(name)
        ax.set_xlabel("update")
        ax.grid(alpha=0.3)
        if drawn:
            ax.legend(fontsize=7, loc="best")
        else:
            ax.text(0.5, 0.5, "not logged", ha="center", va="center", transform=ax.transAxes)
    axes[-1].axis("off")
    last = rows[-1]
    axes[-1].text(0.0, 1.0, "\n".join(f"{k}: {last[k]:.4g}" for k in ("reward", "kl", "clip_frac", "ratio_std") if isinstance(last.get(k), (int, float))),
                  va="top", family="monospace", transform=axes[-1].transAxes)
    fig.suptitle(title or f"GRPO curves: {log.parent.name} (updates {rows[0]['step']}..{last['step']})")
    fig.tight_layout()
    out = Path(out) if out is not None else log.with_name(CURVES_NAME)
    fig.savefig(out)
    return out


__all__ = ["CURVES_NAME", "plot_grpo_curves"]

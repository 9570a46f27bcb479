"""Pictures for people: a top-down map (rooms, walls, furniture, objects, the reference path,
the agent's path and pose) and ego RGB / depth frames as images and GIF / MP4 videos."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np

from .scenes import COLORS, FLOOR_RGBA, Scene


def render_topdown(
    scene: Scene,
    *,
    reference_path: Sequence[Sequence[float]] | None = None,
    agent_path: Sequence[Sequence[float]] | None = None,
    pose: Sequence[float] | None = None,
    goal: Sequence[float] | None = None,
    goal_radius_m: float | None = None,
    navgrid=None,
    dpi: int = 100,
    px_per_m: float = 40.0,
    labels: bool = True,
) -> np.ndarray:
    """uint8 [H, W, 3] top-down map. ``pose`` = (x, y, yaw) draws the agent's heading arrow;
    ``navgrid`` shades the cells the robot cannot enter."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle

    x0, y0, x1, y1 = scene.bounds
    w_in = max(3.0, (x1 - x0) * px_per_m / dpi)
    h_in = max(3.0, (y1 - y0) * px_per_m / dpi)
    fig = plt.figure(figsize=(w_in, h_in), dpi=dpi)
    ax = fig.add_axes([0, 0, 1, 1])
    ax.set_xlim(x0 - 0.2, x1 + 0.2)
    ax.set_ylim(y0 - 0.2, y1 + 0.2)
    ax.set_aspect("equal")
    ax.axis("off")
    for r in scene.rooms:
        rx0, ry0, rx1, ry1 = r.bounds
        ax.add_patch(Rectangle((rx0, ry0), rx1 - rx0, ry1 - ry0, color=FLOOR_RGBA[r.type][:3], alpha=0.55, lw=0))
        if labels:
            ax.text(rx0 + 0.1, ry1 - 0.1, r.type.replace("_", " "), fontsize=7, va="top", ha="left", color="0.2")
    if navgrid is not None:
        gx0, gy0 = navgrid.origin
        H, W = navgrid.shape
        res = navgrid.resolution
        mask = np.ma.masked_where(~navgrid.blocked, np.ones(navgrid.shape))
        ax.imshow(mask, origin="lower", extent=(gx0, gx0 + W * res, gy0, gy0 + H * res), cmap="Greys", alpha=0.18, vmin=0, vmax=1.5)
    for o in scene.objects:
        fx0, fy0, fx1, fy1 = o.footprint()
        col = COLORS.get(o.color, (0.5, 0.5, 0.5))
        if o.kind == "small":
            ax.add_patch(Circle((o.position[0], o.position[1]), max(0.05, o.size[0] / 2), color=col, ec="k", lw=0.4, zorder=4))
        elif o.kind == "bar":
            ax.add_patch(Rectangle((fx0, fy0), fx1 - fx0, fy1 - fy0, color=col, hatch="////", ec="k", lw=0.6, zorder=3))
        else:
            ax.add_patch(Rectangle((fx0, fy0), fx1 - fx0, fy1 - fy0, color=col, ec="k", lw=0.5, alpha=0.9, zorder=2))
            if labels and (fx1 - fx0) * (fy1 - fy0) > 0.25:
                ax.text((fx0 + fx1) / 2, (fy0 + fy1) / 2, o.category.replace("_", " "), fontsize=5, ha="center", va="center", zorder=5,
                        color="w" if sum(col) < 1.2 else "k")
    for wl in scene.walls:
        bx0, by0, bx1, by1 = wl.bounds
        ax.add_patch(Rectangle((bx0, by0), bx1 - bx0, by1 - by0, color="0.15", lw=0, zorder=3))
    if goal is not None:
        if goal_radius_m:
            ax.add_patch(Circle(goal[:2], goal_radius_m, fill=False, ls="--", ec="tab:green", lw=0.8, zorder=6))
        ax.plot([goal[0]], [goal[1]], marker="*", ms=12, color="tab:green", mec="k", zorder=7)
    if reference_path is not None and len(reference_path) > 1:
        rp = np.asarray(reference_path, dtype=float)
        ax.plot(rp[:, 0], rp[:, 1], "--", color="tab:blue", lw=1.6, label="reference", zorder=6)
    if agent_path is not None and len(agent_path) > 1:
        ap = np.asarray(agent_path, dtype=float)
        ax.plot(ap[:, 0], ap[:, 1], "-", color="tab:red", lw=1.6, label="agent", zorder=6)
        ax.plot([ap[0, 0]], [ap[0, 1]], "o", color="tab:red", ms=5, zorder=7)
    if pose is not None:
        x, y, yaw = pose[:3]
        ax.add_patch(Circle((x, y), 0.18, color="tab:red", ec="k", zorder=8))
        ax.arrow(x, y, 0.45 * math.cos(yaw), 0.45 * math.sin(yaw), width=0.04, color="k", zorder=9, length_includes_head=True)
    if reference_path is not None or agent_path is not None:
        ax.legend(loc="lower right", fontsize=7, framealpha=0.8)
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return img


def depth_to_image(depth: np.ndarray, max_m: float = 6.0) -> np.ndarray:
    """float32 [H, W] metres -> uint8 [H, W, 3] (near = bright; invalid = black)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import colormaps

    d = np.clip(depth / max_m, 0.0, 1.0)
    img = (colormaps["turbo_r"](d)[..., :3] * 255).astype(np.uint8)
    img[depth <= 0] = 0
    return img


def write_video(frames: Sequence[np.ndarray], path: str | Path, fps: float = 4.0) -> Path:
    """GIF (``.gif``) or MP4 (``.mp4``, needs imageio-ffmpeg) of uint8 [H, W, 3] frames."""
    import imageio.v2 as imageio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".gif":
        imageio.mimsave(path, list(frames), duration=1.0 / fps, loop=0)
    else:
        imageio.mimsave(path, list(frames), fps=fps)
    return path


__all__ = ["render_topdown", "depth_to_image", "write_video"]

"""Geometry of following a polyline path (a navigation grid's shortest path), shared by the
simulator's expert (``sim.expert.ExpertPolicy``) and the evaluation oracle (``tasks.oracle``).

Both steer by pure pursuit toward a point ``LOOKAHEAD_M`` ahead on the path. The expert tracks
its progress as arc length along a path it keeps (``closest_on_path`` then ``point_at``); the
oracle replans every step and measures ahead from the path's vertex nearest the robot
(``lookahead_point``). Paths are lists of ``(x, y)`` points in metres.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

LOOKAHEAD_M = 0.6  # how far ahead on the path the pursuit point lies
TURN_MIN_DEG = 20.0  # a bend sharper than this counts as a turn (``next_turn``)

Path = Sequence[tuple[float, float]]


def wrap(a: float) -> float:
    """An angle in radians wrapped to [-pi, pi]."""
    return math.remainder(a, 2 * math.pi)


def closest_on_path(path: Path, x: float, y: float, first_seg: int = 0, window: int = 4) -> tuple[int, float, float]:
    """(segment index, distance to the path, arc length at the projection) of the point's
    projection on segments ``first_seg`` .. ``first_seg + window - 1`` (progress only goes on)."""
    best = (first_seg, math.inf, 0.0)
    acc = sum(math.dist(path[k], path[k + 1]) for k in range(first_seg))
    for k in range(first_seg, min(len(path) - 1, first_seg + window)):
        a, b = np.array(path[k]), np.array(path[k + 1])
        ab = b - a
        L2 = float(ab @ ab)
        t = 0.0 if L2 < 1e-12 else float(np.clip((np.array([x, y]) - a) @ ab / L2, 0.0, 1.0))
        q = a + t * ab
        dist = math.dist((x, y), q)
        if dist < best[1] - 1e-9:
            best = (k, dist, acc + t * math.sqrt(L2))
        acc += math.sqrt(L2)
    return best


def point_at(path: Path, s: float) -> tuple[float, float]:
    """The point at arc length ``s`` along the path (its end beyond it)."""
    acc = 0.0
    for k in range(len(path) - 1):
        L = math.dist(path[k], path[k + 1])
        if acc + L >= s and L > 0:
            t = (s - acc) / L
            a, b = path[k], path[k + 1]
            return (a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]))
        acc += L
    return path[-1]


def next_turn(path: Path, seg: int, s_here: float) -> tuple[str | None, float | None]:
    """("left" | "right", metres to it) of the first bend after segment ``seg``, or (None, None)."""
    acc = sum(math.dist(path[k], path[k + 1]) for k in range(seg + 1))
    for k in range(seg + 1, len(path) - 1):
        a, b, c = np.array(path[k - 1]), np.array(path[k]), np.array(path[k + 1])
        h1, h2 = math.atan2(*(b - a)[::-1]), math.atan2(*(c - b)[::-1])
        turn = wrap(h2 - h1)
        if abs(turn) > math.radians(TURN_MIN_DEG):
            return ("left" if turn > 0 else "right"), round(max(acc - s_here, 0.0), 3)
        acc += math.dist(path[k], path[k + 1])
    return None, None


def lookahead_point(path: Path, xy: tuple[float, float], dist: float = LOOKAHEAD_M) -> tuple[float, float]:
    """The point ``dist`` metres along ``path`` from ``xy``, walking from the vertex nearest ``xy``."""
    best, bk = math.inf, 0
    for k, p in enumerate(path):
        d = math.dist(p, xy)
        if d < best:
            best, bk = d, k
    left = dist
    cur = xy
    for p in path[bk + 1:] if bk + 1 < len(path) else path[-1:]:
        seg = math.dist(cur, p)
        if seg >= left:
            t = left / seg
            return (cur[0] + t * (p[0] - cur[0]), cur[1] + t * (p[1] - cur[1]))
        left -= seg
        cur = p
    return tuple(path[-1])


__all__ = ["LOOKAHEAD_M", "TURN_MIN_DEG", "wrap", "closest_on_path", "point_at", "next_turn", "lookahead_point"]

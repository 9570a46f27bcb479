"""Planar path geometry shared by episode generation, instructions and their verification.

Paths are lists of ``(x, y)`` points in the simulator's world frame (z up, metres). A *turn*
of a path is a change of heading of at least ``TURN_MIN_DEG`` between two legs of its
simplified polyline (Ramer-Douglas-Peucker, ``SIMPLIFY_TOL_M``); the turn from the start yaw
onto the first leg counts too. This single definition is what instructions describe and what
the instruction checker compares against.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

SIMPLIFY_TOL_M = 0.35
TURN_MIN_DEG = 40.0
AROUND_MIN_DEG = 150.0


def wrap_angle(a: float) -> float:
    """Angle in (-pi, pi]."""
    a = math.fmod(a + math.pi, 2 * math.pi)
    if a <= 0:
        a += 2 * math.pi
    return a - math.pi


def _rdp(pts: np.ndarray, tol: float) -> list[int]:
    if len(pts) <= 2:
        return list(range(len(pts)))
    a, b = pts[0], pts[-1]
    ab = b - a
    n = float(np.linalg.norm(ab))
    if n < 1e-9:
        d = np.linalg.norm(pts - a, axis=1)
    else:
        d = np.abs(ab[0] * (pts[:, 1] - a[1]) - ab[1] * (pts[:, 0] - a[0])) / n
    k = int(np.argmax(d))
    if d[k] <= tol:
        return [0, len(pts) - 1]
    left = _rdp(pts[: k + 1], tol)
    right = _rdp(pts[k:], tol)
    return left[:-1] + [i + k for i in right]


def simplify(path: Sequence[Sequence[float]], tol: float = SIMPLIFY_TOL_M) -> list[tuple[float, float]]:
    """Ramer-Douglas-Peucker simplification; consecutive duplicate points are dropped first."""
    pts = [tuple(map(float, p[:2])) for p in path]
    dedup = [pts[0]] if pts else []
    for p in pts[1:]:
        if math.dist(p, dedup[-1]) > 1e-6:
            dedup.append(p)
    if len(dedup) <= 2:
        return dedup
    idx = _rdp(np.asarray(dedup), tol)
    return [dedup[i] for i in idx]


@dataclass(frozen=True)
class Turn:
    """A turn of a path: where (the vertex), which way, by how much (degrees, signed: + left)."""

    index: int  # vertex index in the simplified polyline (0 = a turn in place at the start)
    xy: tuple[float, float]
    direction: str  # "left" | "right" | "around"
    angle_deg: float


@dataclass(frozen=True)
class Leg:
    start: tuple[float, float]
    end: tuple[float, float]

    @property
    def length(self) -> float:
        return math.dist(self.start, self.end)

    @property
    def heading(self) -> float:
        return math.atan2(self.end[1] - self.start[1], self.end[0] - self.start[0])


def turn_direction(delta_rad: float) -> str:
    deg = math.degrees(delta_rad)
    if abs(deg) >= AROUND_MIN_DEG:
        return "around"
    return "left" if deg > 0 else "right"


def analyse(path: Sequence[Sequence[float]], start_yaw: float | None = None) -> tuple[list[Leg], list[Turn]]:
    """Legs of the simplified path and its turns (legs joined across turns smaller than TURN_MIN_DEG)."""
    pts = simplify(path)
    if len(pts) < 2:
        return [], []
    legs = [Leg(pts[i], pts[i + 1]) for i in range(len(pts) - 1)]
    # merge legs whose heading change is below the turn threshold
    merged = [legs[0]]
    for leg in legs[1:]:
        d = wrap_angle(leg.heading - merged[-1].heading)
        if abs(math.degrees(d)) < TURN_MIN_DEG:
            merged[-1] = Leg(merged[-1].start, leg.end)
        else:
            merged.append(leg)
    turns: list[Turn] = []
    if start_yaw is not None:
        d = wrap_angle(merged[0].heading - start_yaw)
        if abs(math.degrees(d)) >= TURN_MIN_DEG:
            turns.append(Turn(0, merged[0].start, turn_direction(d), math.degrees(d)))
    for i in range(1, len(merged)):
        d = wrap_angle(merged[i].heading - merged[i - 1].heading)
        turns.append(Turn(i, merged[i].start, turn_direction(d), math.degrees(d)))
    return merged, turns


def side_of(leg: Leg, xy: Sequence[float]) -> str:
    """``left`` or ``right`` of the leg's direction of travel."""
    h = leg.heading
    cx = math.cos(h) * (xy[1] - leg.start[1]) - math.sin(h) * (xy[0] - leg.start[0])
    return "left" if cx > 0 else "right"


def distance_to_leg(leg: Leg, xy: Sequence[float]) -> tuple[float, float]:
    """(distance from the segment, fraction along it in 0..1)."""
    a = np.asarray(leg.start)
    b = np.asarray(leg.end)
    p = np.asarray(xy[:2], dtype=float)
    ab = b - a
    L2 = float(ab @ ab)
    t = 0.0 if L2 < 1e-12 else float(np.clip((p - a) @ ab / L2, 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab))), t


def resample(path: Sequence[Sequence[float]], step: float) -> list[tuple[float, float]]:
    """Points every ``step`` metres along a polyline, both ends included."""
    pts = [tuple(map(float, p[:2])) for p in path]
    out = [pts[0]]
    carry = 0.0
    for a, b in zip(pts, pts[1:]):
        seg = math.dist(a, b)
        if seg < 1e-9:
            continue
        s = step - carry
        while s <= seg + 1e-9:
            t = s / seg
            out.append((a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])))
            s += step
        carry = seg - (s - step)
    if math.dist(out[-1], pts[-1]) > 1e-6:
        out.append(pts[-1])
    return out


def follow_discrete(
    path: Sequence[Sequence[float]],
    start_yaw: float,
    forward_m: float = 0.25,
    turn_deg: float = 15.0,
) -> tuple[list[int], list[tuple[float, float, float]]]:
    """VLN-CE-style actions (1 forward, 2 left, 3 right, 0 stop) tracing ``path``, and the pose
    ``(x, y, yaw)`` after each action (the start pose first, STOP repeats the last pose).

    Each vertex is reached by turning in ``turn_deg`` steps towards it and moving forward
    ``forward_m`` until within half a step; this is how the dense reference ``locations`` of the
    ``_gt`` file are made.
    """
    x, y = float(path[0][0]), float(path[0][1])
    yaw = float(start_yaw)
    step = math.radians(turn_deg)
    actions: list[int] = []
    poses = [(x, y, yaw)]
    for tx, ty in [tuple(map(float, p[:2])) for p in path[1:]]:
        while math.hypot(tx - x, ty - y) > forward_m / 2:
            want = math.atan2(ty - y, tx - x)
            d = wrap_angle(want - yaw)
            if abs(d) > step / 2:
                yaw = wrap_angle(yaw + (step if d > 0 else -step))
                actions.append(2 if d > 0 else 3)
            else:
                nx, ny = x + forward_m * math.cos(yaw), y + forward_m * math.sin(yaw)
                if math.hypot(tx - nx, ty - ny) >= math.hypot(tx - x, ty - y):
                    break  # as close as whole steps get
                x, y = nx, ny
                actions.append(1)
            poses.append((x, y, yaw))
            if len(actions) > 100000:
                raise RuntimeError("follow_discrete did not converge")
    actions.append(0)
    poses.append(poses[-1])
    return actions, poses

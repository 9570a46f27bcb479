"""QUARD success rules and time limits (QUART-Online ``play_go_isaac_run.py``; reference.md s.4).

Pure functions over the robot's states, so they can be applied to any log. Success *latches*:
once the condition holds at some step, the episode is a success (no STOP needed). Distances
are planar. Offsets such as Go-through's ``target + (1, 0)`` are expressed in the task frame,
whose +x axis is ``axis_yaw`` in the world (QUART's world x: ``axis_yaw = 0``).

| task        | success when                                                              | limit |
|-------------|---------------------------------------------------------------------------|-------|
| go_to       | body within 1.0 m of the target                                           | 20 s  |
| go_avoid    | body within 1.0 m of the target                                           | 20 s  |
| go_through  | within 1.0 m of target + (1, 0), having passed through the gate           | 15 s  |
| crawl       | within 1.0 m of target + (1.5, 0), having passed under the bar crawling   | 20 s  |
| unload      | the carried ball released within 0.10 m of the tray                       | 15 s  |
| distinguish | facing the named target: lateral offset < 0.2 m or within +-5 deg of heading | 20 s |
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Sequence

QUARD_TASKS = ("distinguish", "go_to", "go_avoid", "go_through", "crawl", "unload")
QUARD_DIFFICULTY = {
    "distinguish": "easy",
    "go_to": "medium",
    "go_avoid": "hard",
    "go_through": "hard",
    "crawl": "hard",
    "unload": "hard",
}
QUARD_TIME_LIMIT_S = {"distinguish": 20.0, "go_to": 20.0, "go_avoid": 20.0, "go_through": 15.0, "crawl": 20.0, "unload": 15.0}
REACH_M = 1.0
GO_THROUGH_OFFSET = (1.0, 0.0)
CRAWL_OFFSET = (1.5, 0.0)
UNLOAD_M = 0.10
DISTINGUISH_LATERAL_M = 0.2
DISTINGUISH_BEARING_DEG = 5.0


@dataclass(frozen=True)
class QuardState:
    """What the rules read at one step: the body's planar pose, gait, and the ball."""

    x: float
    y: float
    yaw: float
    gait: str = "walk"  # "walk" | "crawl" (the behavior the robot executed this step)
    ball_xy: tuple[float, float] | None = None
    ball_held: bool = False


@dataclass(frozen=True)
class QuardGoal:
    """The task's geometry in the world frame.

    target_xy: the target object (go_to, go_avoid, distinguish), the gate centre (go_through),
    the bar centre (crawl), or the tray (unload). opening_half_width_m: half the gate/bar width
    (the lateral extent one must pass within). band_half_depth_m: half the gate/bar depth along
    the task axis (crawl: where the body counts as under the bar).
    """

    task: str
    target_xy: tuple[float, float]
    axis_yaw: float = 0.0
    opening_half_width_m: float = 0.6
    band_half_depth_m: float = 0.3

    def __post_init__(self) -> None:
        if self.task not in QUARD_TASKS:
            raise ValueError(f"unknown QUARD task {self.task!r}; known: {list(QUARD_TASKS)}")

    def to_task_frame(self, x: float, y: float) -> tuple[float, float]:
        """(along, lateral) of a world point relative to the target, in the task frame."""
        dx, dy = x - self.target_xy[0], y - self.target_xy[1]
        c, s = math.cos(self.axis_yaw), math.sin(self.axis_yaw)
        return c * dx + s * dy, -s * dx + c * dy

    def offset_point(self, offset: tuple[float, float]) -> tuple[float, float]:
        c, s = math.cos(self.axis_yaw), math.sin(self.axis_yaw)
        return (self.target_xy[0] + c * offset[0] - s * offset[1], self.target_xy[1] + s * offset[0] + c * offset[1])

    @property
    def success_point(self) -> tuple[float, float]:
        """Where the body must end up (go_through / crawl: past the gate / bar)."""
        if self.task == "go_through":
            return self.offset_point(GO_THROUGH_OFFSET)
        if self.task == "crawl":
            return self.offset_point(CRAWL_OFFSET)
        return self.target_xy


def time_limit_steps(task: str, control_period_s: float) -> int:
    """The step budget of a task: its time limit over the control period (rounded down)."""
    return int(math.floor(QUARD_TIME_LIMIT_S[task] / control_period_s + 1e-9))


def facing(goal_xy: Sequence[float], s: QuardState) -> bool:
    """Distinguish's rule: the target ahead, lateral offset < 0.2 m or bearing within 5 degrees."""
    dx, dy = goal_xy[0] - s.x, goal_xy[1] - s.y
    fwd = math.cos(s.yaw) * dx + math.sin(s.yaw) * dy
    lat = -math.sin(s.yaw) * dx + math.cos(s.yaw) * dy
    if fwd <= 0:
        return False
    bearing = math.degrees(math.atan2(lat, fwd))
    return abs(lat) < DISTINGUISH_LATERAL_M or abs(bearing) < DISTINGUISH_BEARING_DEG


def quard_success(goal: QuardGoal, states: Iterable[QuardState]) -> tuple[bool, int | None]:
    """(success, the first step at which it latched) over a sequence of states (reset first)."""
    crossed = False  # go_through: crossed the gate plane inside the opening
    under_ok = False  # crawl: has been under the bar, crawling every step there
    under_bad = False
    prev_along: float | None = None
    for k, s in enumerate(states):
        along, lat = goal.to_task_frame(s.x, s.y)
        if goal.task in ("go_to", "go_avoid"):
            ok = math.dist((s.x, s.y), goal.target_xy) < REACH_M
        elif goal.task == "distinguish":
            ok = facing(goal.target_xy, s)
        elif goal.task == "go_through":
            if prev_along is not None and prev_along < 0 <= along and abs(lat) <= goal.opening_half_width_m:
                crossed = True
            ok = crossed and along > 0 and math.dist((s.x, s.y), goal.success_point) < REACH_M
        elif goal.task == "crawl":
            if abs(along) <= goal.band_half_depth_m and abs(lat) <= goal.opening_half_width_m:
                if s.gait == "crawl":
                    under_ok = True
                else:
                    under_bad = True
            ok = under_ok and not under_bad and along > goal.band_half_depth_m and math.dist((s.x, s.y), goal.success_point) < REACH_M
        else:  # unload
            ok = (
                s.ball_xy is not None
                and not s.ball_held
                and math.dist(s.ball_xy, goal.target_xy) < UNLOAD_M
            )
        prev_along = along
        if ok:
            return True, k
    return False, None

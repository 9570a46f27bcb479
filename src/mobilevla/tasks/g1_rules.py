"""G1 mobile-manipulation success rules and failure attribution (the paper's G1 tables).

Pure functions over an episode's trace of ``G1Step`` records:

* **Nav.**: the robot reached the target's manipulation site: planar distance to the site at
  most ``site_tol_m`` and heading within ``site_tol_deg`` of the direction to the target, at
  some step.
* **Manip.**: every manipulation stage of the task happened on the *target* object, in order
  (``grasp`` -> held; ``lift`` ok; ``place``: released within ``place_radius_m`` of the place
  point). Reported conditional on Nav. by ``mobilevla.eval.metrics.g1_rates``.
* **Full**: both in the same episode.

A failed episode is attributed to its primary cause, checked in this order:

1. ``grounding``: a skill acted on another object, or the robot settled at a distractor's site
   and never reached the target's;
2. ``control``: the low-level controller faulted (non-finite or rejected commands, a fall), or
   the robot spent more than ``collision_budget`` steps in collision before reaching the site;
3. ``navigation``: the site was never reached, or a grasp was tried away from it (positioning);
4. ``grasping``: at the site but the target was never held;
5. ``manipulation``: held, but lifting, carrying or placing failed (dropped, placed off target).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

G1_SCENARIOS = ("tabletop", "shelf", "cluttered")
TRANSPORT_M = 0.5
G1_SCENARIO_TITLES = {"tabletop": "Tabletop", "shelf": "Shelf/Cabinet", "cluttered": "Cluttered"}


@dataclass(frozen=True)
class G1Step:
    x: float
    y: float
    yaw: float
    skill: str | None = None  # the manipulation skill executed at this step, if any
    skill_ok: bool | None = None
    skill_object: str | None = None
    held_object: str | None = None  # after the step
    collided: bool = False
    control_fault: bool = False


@dataclass(frozen=True)
class G1Goal:
    scenario: str
    task: str
    target_id: str
    target_xy: tuple[float, float]
    site_xy: tuple[float, float]  # where the robot stands to manipulate the target
    stages: tuple[str, ...]  # e.g. ("grasp", "lift") or ("grasp", "lift", "transport", "place")
    site_tol_m: float = 0.5
    site_tol_deg: float = 30.0
    place_xy: tuple[float, float] | None = None
    place_radius_m: float = 0.25
    distractor_sites: tuple[tuple[float, float], ...] = ()
    collision_budget: int = 40

    def __post_init__(self) -> None:
        if self.scenario not in G1_SCENARIOS:
            raise ValueError(f"unknown G1 scenario {self.scenario!r}; known: {list(G1_SCENARIOS)}")
        if "place" in self.stages and self.place_xy is None:
            raise ValueError(f"G1 task {self.task!r} places an object but has no place_xy")


@dataclass
class G1Result:
    nav_success: bool
    manip_success: bool
    failure: str | None
    nav_step: int | None = None
    stages_done: list[str] = field(default_factory=list)

    @property
    def full_success(self) -> bool:
        return self.nav_success and self.manip_success


def at_site(goal: G1Goal, s: G1Step, site: tuple[float, float] | None = None, target: tuple[float, float] | None = None) -> bool:
    site = goal.site_xy if site is None else site
    target = goal.target_xy if target is None else target
    if math.dist((s.x, s.y), site) > goal.site_tol_m:
        return False
    want = math.atan2(target[1] - s.y, target[0] - s.x)
    err = math.degrees(abs(math.atan2(math.sin(want - s.yaw), math.cos(want - s.yaw))))
    return err <= goal.site_tol_deg


def evaluate_g1(goal: G1Goal, trace: Sequence[G1Step], final_object_xy: tuple[float, float] | None) -> G1Result:
    """Score one episode. ``final_object_xy``: where the target ended up (for ``place``)."""
    nav_step = next((k for k, s in enumerate(trace) if at_site(goal, s)), None)
    nav = nav_step is not None
    wrong_object = any(s.skill is not None and s.skill_object not in (None, goal.target_id) for s in trace)
    done: list[str] = []
    need = list(goal.stages)
    grasp_away = False
    lift_xy: tuple[float, float] | None = None
    for k, s in enumerate(trace):
        if need and need[0] == "transport":
            # carried: still holding the target, at least TRANSPORT_M from where it was lifted
            if s.held_object == goal.target_id and lift_xy is not None and math.dist((s.x, s.y), lift_xy) >= TRANSPORT_M:
                done.append(need.pop(0))
            continue
        if s.skill is None or not need:
            continue
        if s.skill == "grasp" and (nav_step is None or k < nav_step) and not at_site(goal, s):
            grasp_away = True
        if s.skill == need[0] and s.skill_ok and s.skill_object in (None, goal.target_id):
            if s.skill == "grasp" and s.held_object != goal.target_id:
                continue
            done.append(need.pop(0))
            if s.skill == "lift":
                lift_xy = (s.x, s.y)
    manip = not need
    if manip and "place" in goal.stages:
        last = trace[-1] if trace else None
        placed_ok = (
            final_object_xy is not None
            and math.dist(final_object_xy, goal.place_xy) <= goal.place_radius_m
            and (last is None or last.held_object != goal.target_id)
        )
        manip = placed_ok
    if manip and "place" not in goal.stages and goal.stages:
        # a grasp-and-lift task ends with the object still held
        manip = bool(trace) and trace[-1].held_object == goal.target_id
    if nav and manip:
        return G1Result(True, True, None, nav_step, done)
    # attribution
    if wrong_object:
        failure = "grounding"
    elif not nav and trace and any(
        math.dist((s.x, s.y), site) <= goal.site_tol_m for s in trace[-5:] for site in goal.distractor_sites
    ):
        failure = "grounding"
    elif any(s.control_fault for s in trace) or sum(
        s.collided for s in (trace if nav_step is None else trace[:nav_step])
    ) > goal.collision_budget:
        failure = "control"
    elif not nav or grasp_away:
        failure = "navigation"
    elif "grasp" in goal.stages and "grasp" not in done:
        failure = "grasping"
    else:
        failure = "manipulation"
    return G1Result(nav, manip, failure, nav_step, done)

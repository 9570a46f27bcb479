"""The oracle baseline: a privileged scripted controller that knows the episode (its goal, the
scene's navigation grid) and drives the robot with task-level commands ``(vx, vy, omega,
behavior)`` only, through the same ``env.step`` every policy uses.

It follows the grid's shortest path with pure pursuit toward a point ``LOOKAHEAD_M`` ahead
(``sim.pathfollow``, shared with the expert; replanned every step, so it recovers from sliding
along walls), finishes precise approaches holonomically, and runs the task's skills (crawl
under a bar, unload, reach / grasp / lift / transport / place) in order. It is
the upper bound the benchmark tables compare against; it reads no observation pixels.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import Any

from ..sim.pathfollow import LOOKAHEAD_M, lookahead_point
from ..types import TaskAction

TURN_SLIDE_MPS = 0.3
STALL_STEPS = 8  # steps without moving (1 cm / 1 degree) before a goto near its goal gives up


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


@dataclass
class Stage:
    kind: str  # goto | face | skill | wait | stop
    xy: tuple[float, float] | None = None
    tol: float = 0.3
    name: str = "locomotion"  # skill name (skill stages)
    precise: bool = False  # finish the goto holonomically to within tol
    final_yaw: float | None = None  # goto: then turn to this heading
    crawl_zone: tuple[tuple[float, float], float, float] | None = None  # (centre, axis_yaw, half extent along the axis)
    tries: int = 0
    extra: dict[str, Any] = field(default_factory=dict)


class TaskOracle:
    name = "oracle"
    needs_env = True

    def __init__(self, seed: int = 0, **options: Any):
        self.env = None
        self.stages: list[Stage] = []

    def bind(self, env: Any) -> None:
        self.env = env

    def reset(self, episode: Any) -> None:
        self.stages = [Stage(**copy.deepcopy(s)) for s in episode.oracle_plan()]
        self.k = 0

    # ------------------------------------------------------------------ control
    def act(self, observation: Any, info: dict[str, Any]) -> TaskAction:
        env = self.env
        while self.k < len(self.stages):
            st = self.stages[self.k]
            a = getattr(self, f"_{st.kind}")(st, env.pose, info)
            if a is not None:
                return a
            self.k += 1
        return TaskAction.stop()

    def _limits(self, crawling: bool):
        r = self.env.robot
        return (r.crawl_limits if crawling and r.crawl_limits is not None else r.limits)

    def _in_crawl_zone(self, st: Stage, pose) -> bool:
        if st.crawl_zone is None:
            return False
        (cx, cy), ax, half = st.crawl_zone
        along = math.cos(ax) * (pose.x - cx) + math.sin(ax) * (pose.y - cy)
        lat = -math.sin(ax) * (pose.x - cx) + math.cos(ax) * (pose.y - cy)
        return abs(along) <= half and abs(lat) <= 1.5

    def _goto(self, st: Stage, pose, info) -> TaskAction | None:
        env = self.env
        tx, ty = st.xy
        off = st.extra.get("carry_offset")
        final_yaw = st.final_yaw
        if off == "hand":  # the held object's offset from the base, measured now (robot frame)
            off = self._hand_offset(pose)
            origin = st.extra.get("align_from")
            if off is not None and origin is not None:
                # stand on the line from ``origin`` (a free stand point) to xy, turned so that the
                # held object is over xy: the base stays next to the free point
                phi = math.atan2(ty - origin[1], tx - origin[0])
                final_yaw = _wrap(phi - math.atan2(off[1], off[0]))
                c, s = math.cos(final_yaw), math.sin(final_yaw)
                tx, ty = tx - (c * off[0] - s * off[1]), ty - (s * off[0] + c * off[1])
                off = None
        if off is not None:  # put a point carried at `off` (robot frame) over xy
            c, s = math.cos(pose.yaw), math.sin(pose.yaw)
            tx, ty = tx - (c * off[0] - s * off[1]), ty - (s * off[0] + c * off[1])
        d = math.hypot(tx - pose.x, ty - pose.y)
        last = st.extra.get("_last")
        moved = last is None or math.hypot(pose.x - last[0], pose.y - last[1]) > 0.01 or abs(_wrap(pose.yaw - last[2])) > 0.02
        st.extra["_stall"] = 0 if moved else st.extra.get("_stall", 0) + 1
        st.extra["_last"] = (pose.x, pose.y, pose.yaw)
        if st.extra["_stall"] > STALL_STEPS and d < 1.0:
            return None  # blocked (not moving) next to the goal: go on with the next stage
        crawling = self._in_crawl_zone(st, pose)
        carrying = env.body.held is not None and "transport" in env.robot.skills
        behavior = "crawl" if crawling else ("transport" if carrying else "locomotion")
        lim = self._limits(crawling)
        T = env.config.control_period_s
        if d <= st.tol:
            if final_yaw is not None:
                e = _wrap(final_yaw - pose.yaw)
                if abs(e) > math.radians(3):
                    w = max(lim.omega[0], min(lim.omega[1], 0.8 * e / env.config.control_period_s))
                    return TaskAction(0.0, 0.0, w, behavior)
            return None
        T = env.config.control_period_s
        if st.precise and d < 0.6:
            if final_yaw is not None:
                e = _wrap(final_yaw - pose.yaw)
                if abs(e) > math.radians(3):  # turn first: the carried offset depends on the heading
                    w = max(lim.omega[0], min(lim.omega[1], 0.8 * e / T))
                    return TaskAction(0.0, 0.0, w, behavior)
            c, s = math.cos(pose.yaw), math.sin(pose.yaw)
            wx, wy = 0.7 * (tx - pose.x) / T, 0.7 * (ty - pose.y) / T
            vx, vy = c * wx + s * wy, -s * wx + c * wy
            vx = max(lim.vx[0], min(lim.vx[1], vx))
            vy = max(lim.vy[0], min(lim.vy[1], vy))
            return TaskAction(vx, vy, 0.0, behavior)
        grid = env.navgrid
        path = grid.shortest_path((pose.x, pose.y), (tx, ty))
        if len(path) < 2:
            path = [(pose.x, pose.y), (tx, ty)]
        aim = lookahead_point(path, (pose.x, pose.y), LOOKAHEAD_M)
        e = _wrap(math.atan2(aim[1] - pose.y, aim[0] - pose.x) - pose.yaw)
        w = max(lim.omega[0], min(lim.omega[1], 0.9 * e / T))
        vmax = min(lim.vx[1], 1.0)
        if abs(e) > math.radians(50):
            # turning towards the path: also slide along it (a long body may not turn in place
            # next to a wall)
            v = TURN_SLIDE_MPS
            vx = max(lim.vx[0], min(lim.vx[1], v * math.cos(e)))
            vy = max(lim.vy[0], min(lim.vy[1], v * math.sin(e)))
            return TaskAction(vx, vy, w, behavior)
        vx = vmax * math.cos(e) ** 2
        vx = min(vx, max(0.15, d / T * 0.8))
        return TaskAction(vx, 0.0, w, behavior)

    def _hand_offset(self, pose) -> tuple[float, float] | None:
        body = self.env.body
        if body.held is None or body.held_by not in ("r", "l"):
            return None
        h = body.hand_pos(body.held_by)
        dx, dy = h[0] - pose.x, h[1] - pose.y
        c, s = math.cos(pose.yaw), math.sin(pose.yaw)
        return (c * dx + s * dy, -s * dx + c * dy)

    def _face(self, st: Stage, pose, info) -> TaskAction | None:
        e = _wrap(math.atan2(st.xy[1] - pose.y, st.xy[0] - pose.x) - pose.yaw)
        if abs(e) <= math.radians(st.tol):
            return None
        lim = self._limits(False)
        w = max(lim.omega[0], min(lim.omega[1], 0.8 * e / self.env.config.control_period_s))
        return TaskAction(0.0, 0.0, w, "locomotion")

    def _skill(self, st: Stage, pose, info) -> TaskAction | None:
        sk = info.get("skill") or {}
        if st.tries > 0 and sk.get("name") == st.name and sk.get("done"):
            if sk.get("ok") or st.tries >= 3:
                return None
        st.tries += 1
        return TaskAction(0.0, 0.0, 0.0, st.name)

    def _wait(self, st: Stage, pose, info) -> TaskAction | None:
        """Hold still for ``tol`` control periods (lets the base settle before an arm skill)."""
        if st.tries >= st.tol:
            return None
        st.tries += 1
        return TaskAction(0.0, 0.0, 0.0, "transport" if self.env.body.held is not None and "transport" in self.env.robot.skills else "locomotion")

    def _stop(self, st: Stage, pose, info) -> TaskAction | None:
        return TaskAction.stop()

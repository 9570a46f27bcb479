"""Embodiment-side skills: the paper's "fixed controller-side routines" selected by the
behavior primitive alpha. Each runs for one control period per call, detects its own
completion and, when it cannot be carried out, says why.

  locomotion  stand height, velocity command within the limits         done at once
  stop        zero velocity; the Env marks the episode stopped          done at once
  stand / sit body height to standing / sitting, base held               done when reached
  crawl       body lowered (Go2), velocity within the crawl limits       done when low
  unload      drop the carried object straight down onto what is below  done at once
  reach (G1)  hand to the target object (the episode's goal object if    done when the hand
              reachable, else the nearest reachable graspable one)        is within 3 cm
  grasp (G1)  attach the object within ``grasp_radius_m`` of a hand      done at once
  lift (G1)   raise the held object 15 cm                                done when reached
  transport   move with the velocity command, carrying what is held       done at once
              (with empty hands it walks like locomotion, as on the robot)
  place (G1)  lower the held object onto the surface below, release      done when released

Arm skills zero the base velocity when they start and re-solve the IK from the live base pose
every period; reach reports the object it went for (``SkillResult.object``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..types import TaskAction
from .control import RobotBody

REACH_TOL_M = 0.03
ARM_SKILLS = ("reach", "grasp", "lift", "place")
LIFT_M = 0.15
MAX_SKILL_PERIODS = 6  # a reach / lift / place that has not converged by then is blocked


@dataclass
class SkillResult:
    name: str
    ok: bool = True
    reason: str = ""
    done: bool = True
    object: str | None = None  # reach: the object it reached for (the dict carries "object" only when set)

    def to_dict(self) -> dict:
        d = {"name": self.name, "ok": self.ok, "reason": self.reason, "done": self.done}
        if self.object is not None:
            d["object"] = self.object
        return d


class SkillRunner:
    """Executes one behavior per control period on a ``RobotBody``."""

    def __init__(self, body: RobotBody, period_s: float, target_object: str | None = None):
        self.body, self.period = body, period_s
        self.target_object = target_object
        self._active: str | None = None
        self._periods = 0
        self._goal: np.ndarray | None = None
        self._side = "r"
        self._object: str | None = None

    def reset(self, target_object: str | None = None) -> None:
        self.target_object = target_object
        self._active, self._periods, self._goal = None, 0, None

    # ------------------------------------------------------------------ entry point
    def step(self, action: TaskAction) -> tuple[SkillResult, bool]:
        """Run ``action`` for one period: (result, collided)."""
        b = action.behavior
        robot = self.body.robot
        if b not in robot.skills:
            self._hold()
            return SkillResult(b, False, f"{robot.name} has no {b!r} skill (it has {list(robot.skills)})", True), self._run(0, 0, 0)
        if b != self._active:
            self._active, self._periods, self._goal = b, 0, None
            if b in ARM_SKILLS:
                self.body.halt_base()  # the arm target is fixed in the world: no coasting base under it
        self._periods += 1
        fn = getattr(self, f"_{b}")
        return fn(action)

    def _run(self, vx, vy, w) -> bool:
        return self.body.run(vx, vy, w, self.period)

    def _hold(self) -> None:
        self.body.z_target = self.body.z_target  # keep posture

    def _arms_idle(self) -> None:
        body = self.body
        if body.robot.arm is None:
            return
        for side in ("r", "l"):
            if body.held_by == side:
                continue
            body.set_arm(side, body.robot.arm.rest)

    # ------------------------------------------------------------------ locomotion family
    def _locomotion(self, a: TaskAction):
        self.body.z_target = self.body.robot.stand_z
        self._arms_idle()
        return SkillResult("locomotion"), self._run(a.vx, a.vy, a.omega)

    def _stop(self, a: TaskAction):
        return SkillResult("stop"), self._run(0, 0, 0)

    def _posture(self, name: str, z: float):
        self.body.z_target = z
        col = self._run(0, 0, 0)
        reached = abs(self.body.body_z - z) < 0.01
        if not reached and self._periods >= MAX_SKILL_PERIODS:
            return SkillResult(name, False, f"blocked: body height {self.body.body_z:.2f} m did not reach {z:.2f} m", True), col
        return SkillResult(name, True, "", reached), col

    def _stand(self, a: TaskAction):
        return self._posture("stand", self.body.robot.stand_z)

    def _sit(self, a: TaskAction):
        return self._posture("sit", self.body.robot.sit_z)

    def _crawl(self, a: TaskAction):
        robot = self.body.robot
        self.body.z_target = robot.crawl_z
        lim = robot.crawl_limits
        c = lim.clamp(a)
        col = self._run(c.vx, c.vy, c.omega)
        low = abs(self.body.body_z - robot.crawl_z) < 0.015
        return SkillResult("crawl", True, "", low), col

    def _unload(self, a: TaskAction):
        body = self.body
        if body.held is None:
            return SkillResult("unload", False, "not carrying anything", True), self._run(0, 0, 0)
        col = self._run(0, 0, 0)
        p = body.object_pos(body.held)
        half = 0.5 * body.scene.object(body.held).size[2]
        z, _ = body.surface_below(p - np.array([0.0, 0.0, half + 0.002]))
        body.release_to(np.array([p[0], p[1], z + half]))
        self._arms_idle()
        return SkillResult("unload"), col

    def _transport(self, a: TaskAction):
        if self.body.held is None:
            # the robot's locomotion client is sent the velocity whether or not a hand holds
            # anything (``deploy.robots.g1``), so with empty hands transport walks like locomotion
            _, collided = self._locomotion(a)
            return SkillResult("transport", True, "holding nothing: moved as locomotion"), collided
        self.body.z_target = self.body.robot.stand_z
        return SkillResult("transport"), self._run(a.vx, a.vy, a.omega)

    # ------------------------------------------------------------------ manipulation (G1)
    def _graspables(self) -> list[str]:
        body = self.body
        return [o.object_id for o in body.scene.objects if o.graspable and o.object_id != body.held]

    def _pick_target(self) -> tuple[str, str, tuple] | tuple[None, str, None]:
        """(object id, arm side, joint angles) of the object to reach, or (None, reason, None)."""
        body = self.body
        cands = self._graspables()
        if self.target_object in cands:
            cands = [self.target_object] + [c for c in cands if c != self.target_object]
        best, nearest = None, (math.inf, None)
        pose = body.pose
        for oid in cands:
            p = body.object_pos(oid)
            dist = math.hypot(p[0] - pose.x, p[1] - pose.y)
            if dist < nearest[0]:
                nearest = (dist, oid)
            if dist > 1.2:
                continue
            bearing = math.remainder(math.atan2(p[1] - pose.y, p[0] - pose.x) - pose.yaw, 2 * math.pi)
            side = "r" if bearing <= 0 else "l"
            for s in (side, "l" if side == "r" else "r"):
                q = body.ik_world(s, p)
                if q is not None:
                    best = (oid, s, q)
                    break
            if best is not None and (oid == self.target_object or self.target_object not in cands):
                break
            if best is not None:
                break
        if best is not None:
            return best
        if nearest[1] is None:
            return None, "nothing to grasp: the scene has no graspable object", None
        return None, f"out of reach: nearest graspable object {nearest[1]} is {nearest[0]:.2f} m away", None

    def _reach(self, a: TaskAction):
        body = self.body
        if body.held is not None:
            return SkillResult("reach", False, f"hand already holds {body.held}", True), self._run(0, 0, 0)
        if self._goal is None:
            oid, side_or_reason, q = self._pick_target()
            if oid is None:
                return SkillResult("reach", False, side_or_reason, True), self._run(0, 0, 0)
            self._side = side_or_reason
            self._object = oid
            self._goal = body.object_pos(oid)
            body.set_arm(self._side, q)
        else:
            self._retarget(self._side)
        col = self._run(0, 0, 0)
        err = float(np.linalg.norm(body.hand_pos(self._side) - self._goal))
        oid = self._object
        if err < REACH_TOL_M:
            return SkillResult("reach", True, "", True, oid), col
        if self._periods >= MAX_SKILL_PERIODS:
            return SkillResult("reach", False, f"blocked: hand stopped {err:.2f} m from the target {oid}", True, oid), col
        return SkillResult("reach", True, "", False, oid), col

    def _retarget(self, side: str) -> None:
        """Recompute the joint targets for the world-frame goal from the live base pose."""
        q = self.body.ik_world(side, self._goal)
        if q is not None:
            self.body.set_arm(side, q)

    def _grasp(self, a: TaskAction):
        body = self.body
        if body.held is not None:
            return SkillResult("grasp", False, f"hand already holds {body.held}", True), self._run(0, 0, 0)
        col = self._run(0, 0, 0)
        best = (math.inf, None, None)
        for side in ("r", "l"):
            h = body.hand_pos(side)
            for oid in self._graspables():
                dist = float(np.linalg.norm(body.object_pos(oid) - h))
                if dist < best[0]:
                    best = (dist, oid, side)
        if best[1] is None or best[0] > body.robot.arm.grasp_radius_m:
            what = f"nearest object {best[1]} is {best[0]:.2f} m from the hand" if best[1] else "no graspable object"
            return SkillResult("grasp", False, f"nothing to grasp at the hand ({what})", True), col
        body.attach(best[1], best[2])
        self._side = best[2]
        return SkillResult("grasp"), col

    def _arm_to(self, name: str, world_goal: np.ndarray, on_reached=None):
        body = self.body
        side = body.held_by if body.held_by in ("r", "l") else self._side
        if self._goal is None:
            q = body.ik_world(side, world_goal)
            if q is None:
                return SkillResult(name, False, f"out of reach: the hand cannot get to {np.round(world_goal, 2).tolist()}", True), self._run(0, 0, 0)
            self._goal = np.asarray(world_goal, dtype=np.float64)
            body.set_arm(side, q)
        else:
            self._retarget(side)
        col = self._run(0, 0, 0)
        err = float(np.linalg.norm(body.hand_pos(side) - self._goal))
        if err < REACH_TOL_M:
            if on_reached is not None:
                on_reached()
            return SkillResult(name, True, "", True), col
        if self._periods >= MAX_SKILL_PERIODS:
            return SkillResult(name, False, f"blocked: hand stopped {err:.2f} m from the target", True), col
        return SkillResult(name, True, "", False), col

    def _lift(self, a: TaskAction):
        body = self.body
        if body.held is None or body.held_by not in ("r", "l"):
            return SkillResult("lift", False, "not holding anything to lift", True), self._run(0, 0, 0)
        goal = self._goal if self._goal is not None else body.hand_pos(body.held_by) + np.array([0.0, 0.0, LIFT_M])
        return self._arm_to("lift", goal)

    def _place(self, a: TaskAction):
        body = self.body
        if body.held is None or body.held_by not in ("r", "l"):
            return SkillResult("place", False, "not holding anything to place", True), self._run(0, 0, 0)
        oid = body.held
        half = 0.5 * body.scene.object(oid).size[2]
        if self._goal is None:
            h = body.hand_pos(body.held_by)
            z, sup = body.surface_below(h - np.array([0.0, 0.0, half + 0.01]))
            if sup is None and z < 0.05:
                pass  # the floor: allowed if the arm reaches it (it usually does not)
            self._place_z, self._place_sup = z, sup
            goal = np.array([h[0], h[1], z + half + 0.01])
        else:
            goal = self._goal

        def release():
            p = body.hand_pos(body.held_by)
            body.release_to(np.array([p[0], p[1], self._place_z + half]))
            body.scene_on = self._place_sup

        res, col = self._arm_to("place", goal, on_reached=release)
        if res.done and res.ok:
            self._arms_idle()
        if not res.ok and "out of reach" in res.reason:
            res.reason = f"no surface within reach below the hand ({res.reason})"
        return res, col


__all__ = ["SkillResult", "SkillRunner", "REACH_TOL_M", "LIFT_M"]

"""The oracle that produces the data engine's raw material.

``ExpertPolicy`` follows the geodesic shortest path with smooth velocity commands (pure
pursuit on the string-pulled path, turning in place when the heading error is large, slowing
down before the goal), crawls under low bars (Go2), runs the G1 manipulation skills for
``pick`` / ``pick_place`` episodes, and labels every step (``trajectory.StepLabel``): the
TaskAction, the equivalent discrete VLN-CE command, the objects in view with bearing and
distance, progress along the path, the next turn, the free distance ahead and the room.

QUARD episodes (``task`` = ``quard_<name>``, goal geometry in ``params["quard"]``, rules in
``sim.quard_rules``) are carried out the way the suites score them: ``quard_go_to`` /
``quard_go_avoid`` stop at the approach distance (``QUARD_APPROACH_M`` from the target, whose
centre may be solid), ``quard_distinguish`` turns in place to face the named target,
``quard_unload`` drives until the carried ball is over the tray and runs ``unload``;
go_through / crawl follow the path to the success point. ``run_expert``'s ``success`` is the
task's own rule (QUARD: ``quard_success`` over the visited states; pick / pick_place: the object).

Step labels: ``StepLabel.nav_action`` is the motion the robot *executed* in that control period
(filled in by ``run_expert`` after the step, ``executed_nav_command``): ``move forward N cm``
with N the forward displacement along the start heading rounded to 5 cm, or ``turn left|right
N degrees`` with N the yaw change rounded to 5 degrees, whichever is the larger fraction of a
VLN-CE primitive (25 cm / 15 degrees); ``stop`` when the stop behavior ran or the robot did not
move (both round to 0). ``StepLabel.action`` stays the TaskAction the expert commanded.

VLN episodes with a goal landmark (``params["goal_landmark"]``, "stop next to the X") end
facing X: on arrival the expert turns toward it (at up to ``face_turn_frac`` of the turn rate
limit; the path follower uses 0.8) and stops.
With ``visible_stop_m`` it stops earlier, as soon as X is in view that close and within
``visible_stop_deg`` of straight ahead (still inside the success radius), so that a stop is
tied to what the camera shows rather than to a final turn.

Noise injection (``Perturbation``, DART, Laskey et al. 2017): with ``perturb`` set, the
expert's command is now and then replaced for 1-3 control periods by a random turn or veer
(``StepLabel.perturbed``), and the expert recovers from wherever that left the robot. With
``behaviors`` the injected command is a skill held for those periods instead (a G1 reach far
from the site, which fails out of reach), and the expert walks on from it. The
recovery steps are ordinary expert labels from states a learned policy visits after its own
mistakes, which plain expert rollouts never show; the perturbed steps themselves are not
training targets.

Running an episode and recording it: ``sim.expert`` (``run_expert``, ``record_expert_trajectory``);
extra views of the stop and its hard negatives: ``sim.expert_views``.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..trajectory import ObjectInView, StepLabel
from ..types import NavCommand, TaskAction
from .pathfollow import LOOKAHEAD_M, closest_on_path, next_turn, point_at, wrap


QUARD_APPROACH_M = 0.7  # go_to / go_avoid: stop this close to the target (success is < 1.0 m)
UNLOAD_ALIGN_M = 0.04  # unload: the carried ball this close (planar) to the tray centre (success < 0.10 m)


@dataclass(frozen=True)
class Perturbation:
    """DART-style noise injection into expert rollouts (see the module docstring)."""

    rate: float = 0.05  # chance per navigation decision of starting a perturbation
    min_steps: int = 1
    max_steps: int = 3
    seed: int = 0
    # instead of a turn or veer, one of these behaviors held still (a premature skill, e.g.
    # ("reach",) for the G1: a policy's most common G1 mistake); () = turns and veers
    behaviors: tuple[str, ...] = ()
    min_goal_m: float = 0.0  # start one only while the geodesic distance to the goal exceeds this

    def __post_init__(self):
        if not 0.0 <= self.rate <= 1.0:
            raise ValueError(f"Perturbation.rate must be in [0, 1], got {self.rate}")
        if not 1 <= self.min_steps <= self.max_steps:
            raise ValueError(f"Perturbation needs 1 <= min_steps <= max_steps, got {self.min_steps}, {self.max_steps}")
        if self.min_goal_m < 0:
            raise ValueError(f"Perturbation.min_goal_m must be >= 0, got {self.min_goal_m}")
        if any(b in ("locomotion", "stop") or not b for b in self.behaviors):
            raise ValueError(f"Perturbation.behaviors are skills to inject, not locomotion or stop; got {list(self.behaviors)}")

    def rng(self, episode_id: str) -> random.Random:
        return random.Random(f"perturb-{self.seed}-{episode_id}")

    def draw(self, rng: random.Random, limits) -> list[TaskAction]:
        """1..max_steps identical random commands: a turn in place or a veer, either side, or
        with ``behaviors`` one of them with zero velocity."""
        n = rng.randint(self.min_steps, self.max_steps)
        if self.behaviors:
            return [TaskAction(0.0, 0.0, 0.0, rng.choice(self.behaviors))] * n
        side = rng.choice((-1.0, 1.0))
        w = side * rng.uniform(0.5, 0.9) * (limits.omega[1] if side > 0 else -limits.omega[0])
        vx = 0.0 if rng.random() < 0.5 else rng.uniform(0.2, 0.5) * limits.vx[1]
        return [TaskAction(float(vx), 0.0, float(w), "locomotion")] * n


class ExpertPolicy:
    """Shortest-path follower + skill sequencer for one ``MobileVLAEnv`` episode."""

    def __init__(self, env, stop_distance_m: float = 0.3, lookahead_m: float = LOOKAHEAD_M, speed_frac: float = 0.6,
                 visible_stop_m: float | None = None, visible_stop_deg: float = 20.0, face_turn_frac: float = 1.0):
        self.env = env
        self.face_turn_frac = face_turn_frac  # the final turn toward the goal object: fraction of the omega limit
        # VLN "stop next to the X": also stop as soon as X is in view, at most visible_stop_m away
        # and within visible_stop_deg of straight ahead (None: only on arrival, after facing X)
        self.visible_stop_m = visible_stop_m
        self.visible_stop_deg = visible_stop_deg
        self.stop_distance_m = stop_distance_m
        self.lookahead_m = lookahead_m
        self.speed_frac = speed_frac
        self.path: list[tuple[float, float]] = []
        self._phase = "nav"
        self._since_progress = 0
        self._best = math.inf
        self._replans = 0
        self._last = None  # (x, y, yaw) at the previous decision
        self._stuck = 0
        self._recover: list[tuple[float, float, float]] = []  # queued (vx, vy, omega) recovery commands

    # ------------------------------------------------------------------ planning
    def reset(self) -> None:
        ep = self.env.episode
        self._phase = "nav"
        self._skills: list[str] = []
        if ep.task in ("pick", "pick_place") and ep.goal_object_id:
            self._skills = ["face", "reach", "grasp", "lift"]
            if ep.task == "pick_place":
                self._skills += ["nav_place", "face_place", "place"]
        self._quard = ep.task.removeprefix("quard_") if ep.task.startswith("quard_") else None
        self._target = None
        if self._quard is not None and "quard" in ep.params:
            self._target = tuple(float(v) for v in ep.params["quard"]["target_xy"])
        if self._quard == "distinguish":
            self._phase = "face_target"
        elif self._quard == "unload":
            self._skills = ["align_unload", "unload"]
        # VLN: "stop next to the X" -> on arrival, turn to face X, then stop (the stop is then
        # visible in the last frame: the named object close and straight ahead)
        self._face_landmark = ep.params.get("goal_landmark") if ep.task == "nav" else None
        self._goal = self.env.goal_xy
        g = self.env.navgrid
        self._goal_offset = math.dist(self._goal, g.nearest_free(self._goal))  # > 0: the goal is inside an obstacle
        self._plan(self._goal)
        self.reference_path = list(self.path)
        self._best, self._since_progress = math.inf, 0
        self._align_steps = 0

    def _plan(self, goal) -> None:
        p = self.env.pose
        g = self.env.navgrid
        path = g.shortest_path((p.x, p.y), goal)
        if not path:  # pushed into a pocket the grid does not connect: head for the nearest connected cell
            d, _, _ = g._field(goal)
            k, _ = g._nearest_connected(d, (p.x, p.y))
            path = [(p.x, p.y)] + (g.shortest_path(g.center(tuple(g._cells[k])), goal) or [tuple(goal)])
        self.path = path
        self._seg = 0

    def _geo(self, p) -> float:
        return self.env.navgrid.geodesic_distance((p.x, p.y), self._goal, connected=True)

    def _stop_distance(self) -> float:
        if self._quard == "unload":
            return 0.05
        base = 0.12 if self._skills else self.stop_distance_m
        return base + self._goal_offset

    def _arrived(self, p, geo: float) -> bool:
        if geo < self._stop_distance():
            return True
        if self._quard in ("go_to", "go_avoid") and self._target is not None:
            return math.dist((p.x, p.y), self._target) < QUARD_APPROACH_M
        return False

    # ------------------------------------------------------------------ path geometry
    def _closest(self, x: float, y: float) -> tuple[int, float, float]:
        """(segment index, distance to the path, arc length at the projection) from the current segment on."""
        return closest_on_path(self.path, x, y, self._seg)

    def _point_at(self, s: float) -> tuple[float, float]:
        return point_at(self.path, s)

    def _next_turn(self, seg: int, s_here: float) -> tuple[str | None, float | None]:
        return next_turn(self.path, seg, s_here)

    # ------------------------------------------------------------------ acting
    def act(self, info: dict[str, Any] | None = None) -> tuple[TaskAction, StepLabel]:
        env = self.env
        info = info or {}
        p = env.pose
        action = self._decide(info)
        seg, off, s_here = self._closest(p.x, p.y)
        geo = self._geo(p)
        d0 = max(env.geodesic_start_m, 1e-6) if math.isfinite(env.geodesic_start_m) else 1.0
        turn, turn_d = self._next_turn(seg, s_here)
        room = env.scene.room_at(p.x, p.y)
        label = StepLabel(
            step_index=int(info.get("step", 0)),
            pose=p,
            action=action,
            nav_action=self._nav_command(action).text(),
            objects_in_view=[ObjectInView(**o) for o in info.get("objects_in_view", env.objects_in_view())],
            progress=float(np.clip(1.0 - geo / d0, 0.0, 1.0)) if math.isfinite(geo) else 0.0,
            distance_to_goal_m=round(float(geo), 4) if math.isfinite(geo) else -1.0,
            next_turn=turn,
            next_turn_distance_m=turn_d,
            obstacle_ahead_m=round(env.world.grid.free_distance((p.x, p.y), p.yaw, 5.0), 3),
            room=room.type if room else None,
            skill=None,  # filled in by run_expert with the executed skill's outcome
        )
        return action, label

    def _nav_command(self, action: TaskAction) -> NavCommand:
        """The discrete VLN-CE command a shortest-path follower would issue here."""
        if action.behavior == "stop":
            return NavCommand("stop")
        a = self.act_discrete()
        return {0: NavCommand("stop"), 1: NavCommand("forward", 25), 2: NavCommand("left", 15), 3: NavCommand("right", 15)}[a]

    def act_discrete(self) -> int:
        """VLN-CE action id (0 STOP, 1 FORWARD, 2 LEFT, 3 RIGHT) toward the goal along the path."""
        env = self.env
        p = env.pose
        geo = self._geo(p)
        if geo < max(self.stop_distance_m, 0.5 * env.config.forward_step_m + 0.05) + self._goal_offset or self._arrived(p, geo):
            return 0
        seg, off, s_here = self._closest(p.x, p.y)
        self._seg = seg
        tx, ty = self._point_at(s_here + max(self.lookahead_m, env.config.forward_step_m))
        err = wrap(math.atan2(ty - p.y, tx - p.x) - p.yaw)
        if abs(err) > math.radians(env.config.turn_step_deg) / 2 + 1e-3:
            return 2 if err > 0 else 3
        return 1

    def _decide(self, info: dict[str, Any]) -> TaskAction:
        env = self.env
        ep = env.episode
        skill = info.get("skill") or {}
        if self._phase == "face_target":  # quard_distinguish: face the named target, then stop
            p = env.pose
            err = wrap(math.atan2(self._target[1] - p.y, self._target[0] - p.x) - p.yaw)
            if abs(err) > math.radians(2.5):
                T = env.config.control_period_s
                # face_turn_frac < 1 caps the turn as the path follower does (0.8): at the full
                # limit (~30 degrees per step) "turn left 30 degrees" in a history marks the stop
                lim = env.robot.limits.omega
                w = float(np.clip(0.8 * err / T, self.face_turn_frac * lim[0], self.face_turn_frac * lim[1]))
                return TaskAction(0.0, 0.0, w, "locomotion")
            self._phase = "done"
            return TaskAction.stop()
        if self._phase == "nav":
            if self._goal_visible_close():
                self._phase = "done"
                return TaskAction.stop()
            a = self._follow()
            if a is not None:
                return a
            if self._face_landmark and not self._skills:
                o = env.scene.object(self._face_landmark)
                self._target, self._face_landmark = (float(o.position[0]), float(o.position[1])), None
                self._phase = "face_target"
                return self._decide(info)
            if not self._skills:
                return TaskAction.stop()
            self._phase = self._skills.pop(0)
        # skill phases (G1 manipulation)
        if self._phase in ("face", "face_place"):
            target = env.body.object_pos(ep.goal_object_id) if self._phase == "face" else self._place_target()
            p = env.pose
            err = wrap(math.atan2(target[1] - p.y, target[0] - p.x) - p.yaw)
            if abs(err) > math.radians(4):
                w = float(np.clip(2.0 * err / 1.0, *env.robot.limits.omega))
                return TaskAction(0.0, 0.0, w, "locomotion")
            self._phase = self._skills.pop(0) if self._skills else "done"
        if self._phase == "nav_place":
            self._goal = env.navgrid.nearest_free(self._place_target()[:2])
            self._goal_offset = 0.0
            self._plan(self._goal)
            self._phase = "nav_place_go"
        if self._phase == "nav_place_go":
            a = self._follow(behavior="transport")
            if a is not None:
                return a
            self._phase = self._skills.pop(0) if self._skills else "done"
            if self._phase == "face_place":
                return self._decide({})
        if self._phase == "align_unload":  # quard_unload: the carried ball over the tray centre
            held = env.body.held
            if held is None:
                self._phase = "done"
                return TaskAction.stop()
            ball = env.body.object_pos(held)
            tray = self._target or env.goal_xy
            ex, ey = tray[0] - ball[0], tray[1] - ball[1]
            if math.hypot(ex, ey) > UNLOAD_ALIGN_M and self._align_steps < 12:
                self._align_steps += 1
                p = env.pose
                T = env.config.control_period_s
                c, sn = math.cos(p.yaw), math.sin(p.yaw)
                lim = env.robot.limits
                vx = float(np.clip(0.7 * (c * ex + sn * ey) / T, 0.5 * lim.vx[0], 0.5 * lim.vx[1]))
                vy = float(np.clip(0.7 * (-sn * ex + c * ey) / T, 0.5 * lim.vy[0], 0.5 * lim.vy[1]))
                return TaskAction(vx, vy, 0.0, "locomotion")
            self._phase = self._skills.pop(0) if self._skills else "done"
        if self._phase == "unload":
            if skill.get("name") == "unload" and skill.get("done"):
                self._phase = "done"
                return TaskAction.stop()
            return TaskAction(0.0, 0.0, 0.0, "unload")
        if self._phase in ("reach", "grasp", "lift", "place"):
            if skill.get("name") == self._phase and skill.get("done"):
                if not skill.get("ok"):
                    self._phase = "done"
                    return TaskAction.stop()
                self._phase = self._skills.pop(0) if self._skills else "done"
                if self._phase in ("face_place", "nav_place"):
                    return self._decide({})
            if self._phase in ("reach", "grasp", "lift", "place"):
                return TaskAction(0.0, 0.0, 0.0, self._phase)
        return TaskAction.stop()

    def _goal_visible_close(self) -> bool:
        """The named goal landmark is in view, close and nearly straight ahead (``visible_stop_m``)."""
        lm = self.env.episode.params.get("goal_landmark") if self.env.episode.task == "nav" else None
        if self.visible_stop_m is None or not lm or self._skills:
            return False
        if self._geo(self.env.pose) > self.visible_stop_m + 1.0:  # a look-alike far from the goal does not count
            return False
        return any(o["object_id"] == lm and o["distance_m"] <= self.visible_stop_m
                   and abs(math.degrees(o["bearing_rad"])) <= self.visible_stop_deg for o in self.env.objects_in_view())

    def _place_target(self) -> np.ndarray:
        ep = self.env.episode
        tid = ep.params.get("target_object_id")
        if tid is None:
            raise ValueError(f"episode {ep.episode_id!r}: pick_place needs params['target_object_id'] (a surface)")
        o = self.env.scene.object(tid)
        return np.array(o.position)

    def _follow(self, behavior: str = "locomotion") -> TaskAction | None:
        """A velocity command along the path, or None once within the stop distance."""
        env = self.env
        p = env.pose
        robot = env.robot
        geo = self._geo(p)
        if self._arrived(p, geo):
            return None
        if geo < self._best - 0.02:
            self._best, self._since_progress = geo, 0
        else:
            self._since_progress += 1
        seg, off, s_here = self._closest(p.x, p.y)
        if off > 0.6 or self._since_progress > 10:
            self._plan(self._goal)
            self._since_progress = 0
            self._replans += 1
            seg, off, s_here = self._closest(p.x, p.y)
        self._seg = seg
        tx, ty = self._point_at(s_here + self.lookahead_m)
        err = wrap(math.atan2(ty - p.y, tx - p.x) - p.yaw)
        # stuck (blocked while turning or pushing): back up, then turn the other way round
        moved = self._last is None or math.hypot(p.x - self._last[0], p.y - self._last[1]) > 0.01 or abs(wrap(p.yaw - self._last[2])) > 0.02
        self._last = (p.x, p.y, p.yaw)
        self._stuck = 0 if moved else self._stuck + 1
        if self._stuck >= 2 and not self._recover:
            # cannot turn or push on: translate (the base is holonomic) toward the lookahead point
            c, sn = math.cos(p.yaw), math.sin(p.yaw)
            dx, dy = tx - p.x, ty - p.y
            n = max(math.hypot(dx, dy), 1e-6)
            bx, by = (c * dx + sn * dy) / n, (-sn * dx + c * dy) / n  # unit direction, robot frame
            lim = robot.limits
            sp = 0.5 * min(abs(lim.vx[0]), lim.vx[1], lim.vy[1] / max(abs(by), 1e-6))
            self._recover = [(bx * sp, by * sp, 0.0)] * 4
            self._stuck = 0
        if self._recover:
            vx_r, vy_r, w_r = self._recover.pop(0)
            return TaskAction(float(vx_r), float(vy_r), float(w_r), behavior)
        crawl = self._near_bar(p) if robot.crawl_z is not None else False
        lim = robot.crawl_limits if crawl else robot.limits
        vmax = self.speed_frac * lim.vx[1]
        T = env.config.control_period_s
        w = float(np.clip(2.5 * err, lim.omega[0] * 0.8, lim.omega[1] * 0.8))
        if abs(err) > math.radians(50):
            vx = 0.0
        else:
            vx = vmax * math.cos(err) ** 2
        vx = min(vx, max(geo, 0.05) / (2.0 * T))  # never overshoot the goal within a period
        if self._since_progress > 6:
            vx = min(vx, 0.3 * vmax)
        return TaskAction(float(vx), 0.0, w, "crawl" if crawl else behavior)

    def _near_bar(self, p) -> bool:
        for o in self.env.scene.objects:
            if o.kind == "bar":
                x0, y0, x1, y1 = o.footprint()
                dx = max(x0 - p.x, 0.0, p.x - x1)
                dy = max(y0 - p.y, 0.0, p.y - y1)
                if math.hypot(dx, dy) < 0.9:
                    return True
        return False


__all__ = ["ExpertPolicy", "Perturbation", "QUARD_APPROACH_M", "UNLOAD_ALIGN_M"]

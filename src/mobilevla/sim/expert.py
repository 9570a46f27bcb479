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
(``StepLabel.perturbed``), and the expert recovers from wherever that left the robot. The
recovery steps are ordinary expert labels from states a learned policy visits after its own
mistakes, which plain expert rollouts never show; the perturbed steps themselves are not
training targets.

``record_expert_trajectory`` runs one episode and writes the trajectory folder of
``mobilevla.trajectory`` (rgb png, depth npy, points npy per step).
"""

from __future__ import annotations

import json
import math
import random
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..trajectory import ObjectInView, StepLabel, Trajectory, frame_paths
from ..types import NavCommand, Pose2D, TaskAction, executed_nav_command
from .episode import EpisodeSpec
from .navgrid import path_length
from .pathfollow import LOOKAHEAD_M, closest_on_path, next_turn, point_at, wrap
from .quard_rules import QuardGoal, QuardState, quard_success


QUARD_APPROACH_M = 0.7  # go_to / go_avoid: stop this close to the target (success is < 1.0 m)
UNLOAD_ALIGN_M = 0.04  # unload: the carried ball this close (planar) to the tray centre (success < 0.10 m)


@dataclass(frozen=True)
class Perturbation:
    """DART-style noise injection into expert rollouts (see the module docstring)."""

    rate: float = 0.05  # chance per navigation decision of starting a perturbation
    min_steps: int = 1
    max_steps: int = 3
    seed: int = 0

    def __post_init__(self):
        if not 0.0 <= self.rate <= 1.0:
            raise ValueError(f"Perturbation.rate must be in [0, 1], got {self.rate}")
        if not 1 <= self.min_steps <= self.max_steps:
            raise ValueError(f"Perturbation needs 1 <= min_steps <= max_steps, got {self.min_steps}, {self.max_steps}")

    def rng(self, episode_id: str) -> random.Random:
        return random.Random(f"perturb-{self.seed}-{episode_id}")

    def draw(self, rng: random.Random, limits) -> list[TaskAction]:
        """1..max_steps identical random commands: a turn in place or a veer, either side."""
        n = rng.randint(self.min_steps, self.max_steps)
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


def run_expert(env, episode: EpisodeSpec, on_step=None, perturb: Perturbation | None = None,
               visible_stop_m: float | None = None, face_turn_frac: float = 1.0) -> dict[str, Any]:
    """Run the expert to the end of ``episode``; ``on_step(obs, action, label)`` sees each decision.
    ``perturb``: inject random commands now and then during navigation (DART; ``Perturbation``).
    ``visible_stop_m``: VLN episodes stop once the goal landmark is this close and ahead in view;
    ``face_turn_frac``: the final turn toward it at most this fraction of the turn rate limit.
    Returns {"success", "stopped", "steps", "geodesic_distance_m", "positions", "labels", "info"}."""
    obs, info = env.reset(options={"episode": episode})
    expert = ExpertPolicy(env, visible_stop_m=visible_stop_m, face_turn_frac=face_turn_frac)
    expert.reset()
    labels = []
    infos = [info]
    cfg = env.config
    rng = perturb.rng(episode.episode_id) if perturb is not None else None
    noise: list[TaskAction] = []
    for _ in range(episode.max_steps):
        action, label = expert.act(info)
        label.step_index = info["step"]
        if rng is not None:
            # only while the expert navigates (never instead of a stop, a skill or the final turn)
            navigating = expert._phase == "nav" and action.behavior == "locomotion"
            if not navigating:
                noise = []
            elif not noise and info["step"] > 0 and rng.random() < perturb.rate:
                noise = perturb.draw(rng, env.robot.limits)
            if noise:
                action = noise.pop(0)
                label.action, label.perturbed = action, True
        labels.append(label)
        if on_step is not None:
            on_step(obs, action, label)
        before = env.pose
        obs, r, term, trunc, info = env.step(action)
        infos.append(info)
        # the label describes what the robot did in this period (on_step saw the follower's command)
        label.nav_action = executed_nav_command(before, env.pose, info["action"]["behavior"], cfg.forward_step_m, cfg.turn_step_deg).text()
        if action.behavior != "locomotion":
            label.skill = dict(info["skill"])
        if term or trunc:
            break
    return {
        "success": _task_success(env, episode, info, infos), "stopped": info["stopped"], "steps": info["step"],
        "geodesic_distance_m": info["geodesic_distance_m"], "positions": list(env.positions), "labels": labels, "info": info,
        "reference_path": expert.reference_path,
    }


def _task_success(env, ep: EpisodeSpec, info: dict[str, Any], infos: list[dict[str, Any]] | None = None) -> bool:
    if ep.task.startswith("quard_") and "quard" in ep.params:
        return _quard_success(ep, infos or [info])
    if ep.task == "pick":
        return info["held_object"] == ep.goal_object_id
    if ep.task == "pick_place":
        tid = ep.params.get("target_object_id")
        if info["held_object"] is not None or tid is None:
            return False
        pos = env.body.object_pos(ep.goal_object_id)
        fp = env.scene.object(tid).footprint()
        return fp[0] <= pos[0] <= fp[2] and fp[1] <= pos[1] <= fp[3]
    return bool(info["success"])


def _quard_success(ep: EpisodeSpec, infos: list[dict[str, Any]]) -> bool:
    """The QUARD rule of the episode's task over the visited states (as ``tasks.suites`` scores it)."""
    d = dict(ep.params["quard"])
    d["target_xy"] = tuple(d["target_xy"])
    goal = QuardGoal(**d)
    ball = ep.held_object
    states = []
    for i in infos:
        p = i["pose"]
        gait = "crawl" if (i.get("skill") or {}).get("name") == "crawl" else "walk"
        bxy = None
        if ball is not None and ball in (i.get("objects") or {}):
            bxy = tuple(i["objects"][ball][:2])
        states.append(QuardState(p.x, p.y, p.yaw, gait, bxy, i.get("held_object") == ball if ball else False))
    if goal.task == "unload":  # the suites read the ball at the end only
        states = [QuardState(s.x, s.y, s.yaw, s.gait, None, s.ball_held) for s in states[:-1]] + states[-1:]
    return bool(quard_success(goal, states)[0])


STOP_VIEWS_DIR = "stop_views"  # <trajectory>/stop_views/{rgb,depth,points}/NNNN.*


def _check_views(v) -> None:
    if v.n < 0 or not 0.0 < v.min_m < v.max_m:
        raise ValueError(f"{type(v).__name__} needs n >= 0 and 0 < min_m < max_m, got n={v.n}, min_m={v.min_m}, max_m={v.max_m}")


def _ring_point(rng: random.Random, target: tuple[float, float], r_obj: float, views) -> tuple[float, float]:
    """A point ``views.min_m``..``views.max_m`` from ``target`` (at least ``r_obj`` + 0.6 m)."""
    r = rng.uniform(min(max(views.min_m, r_obj + 0.6), views.max_m - 0.05), views.max_m)
    phi = rng.uniform(-math.pi, math.pi)
    return target[0] + r * math.cos(phi), target[1] + r * math.sin(phi)


def _facing_yaw(rng: random.Random, target: tuple[float, float], x: float, y: float, views) -> float:
    """A heading from (x, y) toward ``target``, to within 0.75 ``views.max_deg``."""
    return wrap(math.atan2(target[1] - y, target[0] - x) + math.radians(rng.uniform(-0.75, 0.75) * views.max_deg))


def _save_view(out: Path, folder: str, k: int, obs) -> None:
    """View ``k``'s frames into ``out/<folder>/{rgb,depth,points}/NNNN.*``."""
    from PIL import Image

    Image.fromarray(obs.rgb[-1]).save(out / folder / "rgb" / f"{k:04d}.png", compress_level=1)
    np.save(out / folder / "depth" / f"{k:04d}.npy", obs.depth[-1])
    np.save(out / folder / "points" / f"{k:04d}.npy", obs.points)


@dataclass
class StopViews:
    """Extra views of a VLN episode's final decision (ours): after the expert has stopped, the
    robot is placed at ``n`` other poses from which its stop rule holds too (the goal landmark in
    view, ``min_m``..``max_m`` away and within ``max_deg`` of straight ahead, the goal inside
    the success radius less ``margin_m``), and each view is saved with the label of a stop.
    In the data they are step samples with the final step's history: the same decision seen
    from several places, so that the stop has to be learned from what the camera shows."""

    n: int = 4
    min_m: float = 0.9  # from the landmark's centre (the expert's own stops see it about 1.1 m away)
    max_m: float = 2.0
    max_deg: float = 20.0
    margin_m: float = 0.5
    seed: int = 0

    def __post_init__(self):
        _check_views(self)


def record_stop_views(env, episode: EpisodeSpec, final: StepLabel, out: Path, views: StopViews) -> list[StepLabel]:
    """Render ``views.n`` stop views of ``episode`` (see ``StopViews``) into ``out/stop_views``;
    returns their labels (``step_index`` = the final step's). Fewer when no pose qualifies."""
    lm = episode.params.get("goal_landmark") if episode.task == "nav" else None
    if not lm or views.n == 0:
        return []
    obj = env.scene.object(lm)
    L = (float(obj.position[0]), float(obj.position[1]))
    r_obj = 0.5 * float(max(obj.size[0], obj.size[1]))
    rng = random.Random(f"stop-views-{views.seed}-{episode.episode_id}")
    for sub in ("rgb", "depth", "points"):
        (out / STOP_VIEWS_DIR / sub).mkdir(parents=True, exist_ok=True)
    labels: list[StepLabel] = []
    for _ in range(60 * views.n):
        if len(labels) == views.n:
            break
        x, y = _ring_point(rng, L, r_obj, views)
        if not env.navgrid.is_free((x, y)):
            continue
        geo = env.navgrid.geodesic_distance((x, y), env.goal_xy, connected=True)
        if not math.isfinite(geo) or geo > episode.goal_radius_m - views.margin_m:
            continue
        yaw = _facing_yaw(rng, L, x, y, views)
        try:
            obs, _ = env.reset(options={"episode": replace(episode, start=Pose2D(x, y, yaw))})
        except ValueError:  # inside an obstacle or outside the rooms
            continue
        seen = env.objects_in_view()
        if not any(o["object_id"] == lm and o["distance_m"] <= views.max_m and abs(math.degrees(o["bearing_rad"])) <= views.max_deg
                   for o in seen):
            continue
        _save_view(out, STOP_VIEWS_DIR, len(labels), obs)
        p = env.pose
        room = env.scene.room_at(p.x, p.y)
        labels.append(replace(
            final, pose=p, action=TaskAction.stop(), nav_action="stop", perturbed=False, skill=None,
            objects_in_view=[ObjectInView(**o) for o in seen], distance_to_goal_m=round(float(geo), 4),
            obstacle_ahead_m=round(env.world.grid.free_distance((p.x, p.y), p.yaw, 5.0), 3), room=room.type if room else None,
        ))
    return labels


def stop_view_frames(k: int) -> dict[str, str]:
    """Relative paths of stop view ``k``'s observation files inside a trajectory folder."""
    return {"rgb": f"{STOP_VIEWS_DIR}/rgb/{k:04d}.png", "depth": f"{STOP_VIEWS_DIR}/depth/{k:04d}.npy",
            "point": f"{STOP_VIEWS_DIR}/points/{k:04d}.npy"}


DECOY_VIEWS_DIR = "decoy_views"  # <trajectory>/decoy_views/{rgb,depth,points}/NNNN.*


@dataclass
class DecoyViews:
    """Hard negatives for the stop (ours): views of the episode's *other* objects, close and
    straight ahead as a stop view shows the goal, labelled with what the expert does there.
    After a successful VLN episode the robot is placed ``n`` times ``min_m``..``max_m`` from
    one of the non-goal objects near the reference path (within ``path_m`` of it; the object's
    own goal distance more than the success radius plus ``margin_m``), facing it (within
    ``max_deg``), with the goal landmark not close in view; a fresh expert planned from that
    pose gives the label (a move, never a stop). Each view takes the history of the trajectory
    step nearest to its pose (``step_index``). Without them every close object straight ahead in
    the data is the goal, and a policy learns to stop at whatever it faces."""

    n: int = 4
    min_m: float = 0.9
    max_m: float = 2.0
    max_deg: float = 20.0
    margin_m: float = 1.0
    path_m: float = 3.0
    seed: int = 0

    def __post_init__(self):
        _check_views(self)


def record_decoy_views(env, episode: EpisodeSpec, labels: list[StepLabel], positions, reference_path, out: Path,
                       views: DecoyViews, visible_stop_m: float | None = None, face_turn_frac: float = 1.0) -> list[StepLabel]:
    """Render ``views.n`` decoy views of ``episode`` (see ``DecoyViews``) into ``out/decoy_views``;
    ``labels`` / ``positions`` are the expert trajectory's (``positions[k]`` the pose before
    ``labels[k]``). Returns the views' labels; fewer when no pose qualifies."""
    lm = episode.params.get("goal_landmark") if episode.task == "nav" else None
    anchors = [k for k, lab in enumerate(labels) if not lab.perturbed and lab.action.behavior != "stop"]
    if not lm or views.n == 0 or not anchors or not reference_path:
        return []
    g = env.navgrid
    ref = np.asarray(reference_path, dtype=float)  # [P, 2]
    decoys = []
    for o in env.scene.objects:
        if o.object_id == lm or o.kind == "bar":
            continue
        xy = (float(o.position[0]), float(o.position[1]))
        if float(np.min(np.hypot(ref[:, 0] - xy[0], ref[:, 1] - xy[1]))) > views.path_m:
            continue
        geo = g.geodesic_distance(g.nearest_free(xy), env.goal_xy, connected=True)
        if math.isfinite(geo) and geo <= episode.goal_radius_m + views.margin_m:
            continue  # stopping there would succeed, or nearly
        decoys.append(o)
    if not decoys:
        return []
    rng = random.Random(f"decoy-views-{views.seed}-{episode.episode_id}")
    for sub in ("rgb", "depth", "points"):
        (out / DECOY_VIEWS_DIR / sub).mkdir(parents=True, exist_ok=True)
    pos = np.asarray([[p[0], p[1]] for p in positions[: len(labels)]], dtype=float)  # [T, 2]
    cfg = env.config
    out_labels: list[StepLabel] = []
    for _ in range(60 * views.n):
        if len(out_labels) == views.n:
            break
        o = rng.choice(decoys)
        L = (float(o.position[0]), float(o.position[1]))
        r_obj = 0.5 * float(max(o.size[0], o.size[1]))
        x, y = _ring_point(rng, L, r_obj, views)
        if not g.is_free((x, y)):
            continue
        geo = g.geodesic_distance((x, y), env.goal_xy, connected=True)
        if not math.isfinite(geo) or geo <= episode.goal_radius_m + views.margin_m:
            continue
        yaw = _facing_yaw(rng, L, x, y, views)
        try:
            obs, info = env.reset(options={"episode": replace(episode, start=Pose2D(x, y, yaw))})
        except ValueError:  # inside an obstacle or outside the rooms
            continue
        seen = env.objects_in_view()
        if not any(s["object_id"] == o.object_id and s["distance_m"] <= views.max_m and abs(math.degrees(s["bearing_rad"])) <= views.max_deg
                   for s in seen):
            continue
        if any(s["object_id"] == lm and s["distance_m"] <= max(views.max_m, visible_stop_m or 0.0) for s in seen):
            continue  # the goal itself close in view: not a decoy
        expert = ExpertPolicy(env, visible_stop_m=visible_stop_m, face_turn_frac=face_turn_frac)
        expert.reset()
        j = min(anchors, key=lambda k: float(np.hypot(*(pos[k] - (x, y)))))
        action, label = expert.act({**info, "step": labels[j].step_index})
        if action.behavior == "stop":
            continue
        _save_view(out, DECOY_VIEWS_DIR, len(out_labels), obs)
        before = env.pose
        _, _, _, _, info = env.step(action)
        label.step_index = labels[j].step_index
        label.nav_action = executed_nav_command(before, env.pose, info["action"]["behavior"], cfg.forward_step_m, cfg.turn_step_deg).text()
        out_labels.append(label)
    return out_labels


def decoy_view_frames(k: int) -> dict[str, str]:
    """Relative paths of decoy view ``k``'s observation files inside a trajectory folder."""
    return {"rgb": f"{DECOY_VIEWS_DIR}/rgb/{k:04d}.png", "depth": f"{DECOY_VIEWS_DIR}/depth/{k:04d}.npy",
            "point": f"{DECOY_VIEWS_DIR}/points/{k:04d}.npy"}


def save_step_frames(out: Path, step_index: int, obs) -> None:
    """Write a step's ego RGB, depth and points into a trajectory folder (``frame_paths``)."""
    from PIL import Image

    paths = frame_paths(step_index)
    Image.fromarray(obs.rgb[-1]).save(out / paths["rgb"], compress_level=1)
    np.save(out / paths["depth"], obs.depth[-1])
    np.save(out / paths["point"], obs.points)


def goal_description(env, episode: EpisodeSpec) -> str:
    """"the <colour> <category> in the <room>" of the episode's goal object or landmark ("" if none)."""
    goal_id = episode.goal_object_id or episode.params.get("goal_landmark")
    if not goal_id:
        return ""
    o = env.scene.object(goal_id)
    return f"the {o.color} {o.category} in the {o.room.replace('_', ' ')}"


def trajectory_extras(env, episode: EpisodeSpec, positions, reference_path, final_geodesic_m: float) -> dict[str, Any]:
    """The ``Trajectory.extras`` every recorded simulator trajectory carries."""
    return {
        "episode": episode.to_dict(), "positions": [[round(v, 4) for v in p] for p in positions],
        "reference_path": [[round(x, 4), round(y, 4)] for x, y in reference_path],
        "geodesic_start_m": round(float(env.geodesic_start_m), 4), "final_geodesic_m": round(float(final_geodesic_m), 4),
        "semantic_map": "semantic_map.json", "frames": bool(env.config.render), "control_period_s": env.config.control_period_s,
        "intrinsics": env.robot.intrinsics(env.config.image_size).to_dict(), "path_length_m": round(path_length(positions), 4),
    }


def record_expert_trajectory(env, episode: EpisodeSpec, out_dir, suite: str = "custom", perturb: Perturbation | None = None,
                             visible_stop_m: float | None = None, face_turn_frac: float = 1.0,
                             stop_views: StopViews | None = None, decoy_views: DecoyViews | None = None) -> Trajectory:
    """Run the expert on ``episode`` and write the trajectory folder (``mobilevla.trajectory``):
    trajectory.json, rgb/NNNN.png, depth/NNNN.npy, points/NNNN.npy, plus semantic_map.json.
    ``perturb``: DART noise injection (``Perturbation``); ``visible_stop_m``, ``face_turn_frac``:
    see ``run_expert``; ``stop_views``: extra views of a successful VLN stop (``StopViews``),
    listed in ``extras["stop_views"]`` (labels) with their files under ``stop_views/``;
    ``decoy_views``: hard negatives for that stop (``DecoyViews``), in ``extras["decoy_views"]``
    and ``decoy_views/``."""
    out = Path(out_dir)
    for sub in ("rgb", "depth", "points"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    render = env.config.render

    def save(obs, action, label):
        if render:
            save_step_frames(out, label.step_index, obs)

    res = run_expert(env, episode, on_step=save, perturb=perturb, visible_stop_m=visible_stop_m, face_turn_frac=face_turn_frac)
    (out / "semantic_map.json").write_text(json.dumps(env.scene.semantic_map()), encoding="utf-8")
    goal = goal_description(env, episode)
    views: list[StepLabel] = []
    decoys: list[StepLabel] = []
    stopped_ok = render and res["success"] and res["labels"] and res["labels"][-1].action.behavior == "stop"
    if stop_views is not None and stopped_ok:
        views = record_stop_views(env, episode, res["labels"][-1], out, stop_views)
    if decoy_views is not None and stopped_ok:
        decoys = record_decoy_views(env, episode, res["labels"], res["positions"], res["reference_path"], out, decoy_views,
                                    visible_stop_m=visible_stop_m, face_turn_frac=face_turn_frac)
    traj = Trajectory(
        episode_id=episode.episode_id, split=episode.split, embodiment=episode.robot, instruction=episode.instruction,
        scene_id=env.scene.scene_id, suite=suite, steps=res["labels"], success=bool(res["success"]), goal_description=goal,
        source="sim-expert",
        extras={
            **trajectory_extras(env, episode, res["positions"], res["reference_path"], res["geodesic_distance_m"]),
            **({"perturbation": asdict(perturb)} if perturb is not None else {}),
            **({"visible_stop_m": visible_stop_m} if visible_stop_m is not None else {}),
            **({"face_turn_frac": face_turn_frac} if face_turn_frac != 1.0 else {}),
            **({"stop_views": [asdict(v) for v in views], "stop_views_config": asdict(stop_views)} if stop_views is not None else {}),
            **({"decoy_views": [asdict(v) for v in decoys], "decoy_views_config": asdict(decoy_views)} if decoy_views is not None else {}),
        },
    )
    traj.save(out)
    return traj


__all__ = ["ExpertPolicy", "Perturbation", "StopViews", "record_stop_views", "stop_view_frames", "DecoyViews",
           "record_decoy_views", "decoy_view_frames", "run_expert", "record_expert_trajectory", "save_step_frames",
           "goal_description", "trajectory_extras", "executed_nav_command", "QUARD_APPROACH_M"]

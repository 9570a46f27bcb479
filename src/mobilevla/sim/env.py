"""``MobileVLAEnv``: the gymnasium Env over the MuJoCo world.

``reset(options={"episode": EpisodeSpec})`` builds (or reuses) the episode's scene for its
robot and returns ``(Observation, info)``; ``step(TaskAction)`` runs one control period and
returns ``(Observation, reward, terminated, truncated, info)``; ``step_discrete(id)`` runs one
VLN-CE action (STOP 0, FORWARD 1, LEFT 2, RIGHT 3; 0.25 m / 15 degrees by default).

Bad actions (the one rule, ``SimConfig.action_rule``):
  * ``clamp`` (default): each non-finite component (NaN, +-inf) becomes 0, each finite one is
    clamped into the embodiment's velocity limits; ``info["action_clamped"]`` says it happened
    and ``info["action_nonfinite"]`` (both rules) whether any component was NaN / inf.
  * ``reject``: an action with any non-finite or out-of-range component is replaced by
    "hold still" (zero velocity, locomotion) and ``info["action_rejected"]`` names why.
  A behavior the embodiment does not have holds the robot still and reports the skill failure.
  Neither rule raises, and the simulation state stays finite.

Deployment helpers: ``halt()`` zeroes the base velocity and the base actuator commands at once
(safe between steps, no physics runs); ``step(action, render=False)`` runs the control period
without rendering and returns ``obs=None`` (reward, flags and info as usual; the default
``render=True`` is unchanged); ``observe()`` renders the current state on demand.
``object_position(object_id)`` is the live world position of any scene object, and every info
carries ``objects`` (graspable object id -> [x, y, z], live) and ``held_object_pos``.

Geodesic distance (``info["geodesic_distance_m"]``) is always finite: when the robot is in free
space the inflated grid does not connect to the goal (it slid into a pocket, or is pressed into
an inflated margin), it is the straight distance to the nearest grid cell that is connected to
the goal plus that cell's geodesic distance (``NavGrid.geodesic_distance(..., connected=True)``).

Processes: the renderer is created on the first ``reset``, never in ``__init__``; a process
that has rendered must not fork rendering workers, so start workers with ``spawn``
(``multiprocessing.get_context("spawn")``, gymnasium ``AsyncVectorEnv(..., context="spawn")``).
"""

from __future__ import annotations

import json
import math
from typing import Any, Sequence

import gymnasium as gym
import mujoco
import numpy as np

from ..types import NavCommand, Observation, Pose2D, TaskAction
from .config import SimConfig
from .control import RobotBody
from .episode import EpisodeSpec, sample_episodes
from .navgrid import NavGrid
from .robots import RobotSpec, get_robot
from .scenes import CEILING_HEIGHT, SPLITS, Scene, generate_scene
from .sensors import RGBDCamera, camera_to_robot, clip_depth, sample_points
from .skills import SkillResult, SkillRunner
from .world import G_CEILING, G_ROBOT, G_SMALL, G_WORLD, build_model

DISCRETE_ACTIONS = {0: "stop", 1: "forward", 2: "left", 3: "right"}
CHASE_DISTANCE_M = 2.6  # chase view: eye this far from the look-at point when the room allows
CHASE_ELEVATION_DEG = 35.0
EGO_GROUPS = (G_WORLD, G_SMALL, G_CEILING)  # the robot's own body is hidden from its camera
VIEW_GROUPS = (G_WORLD, G_SMALL, G_ROBOT)


class _World:
    """A compiled scene + robot: model, data, grids, object tables. Reused across resets."""

    def __init__(self, scene: Scene, robot: RobotSpec, cfg: SimConfig):
        self.scene, self.robot = scene, robot
        self.model, self.idx = build_model(scene, robot, timestep=cfg.physics_timestep_s, offscreen=max(640, cfg.image_size))
        self.data = mujoco.MjData(self.model)
        self.body = RobotBody(self.model, self.data, self.idx, robot, scene)
        z_stand = robot.collision_z_range(robot.stand_z)
        self.grid = NavGrid.for_scene(scene, robot.nav_radius, cfg.nav_resolution_m, z_range=z_stand)
        has_bars = any(o.kind == "bar" for o in scene.objects)
        self.crawl_grid = (
            NavGrid.for_scene(scene, robot.nav_radius, cfg.nav_resolution_m, z_range=robot.collision_z_range(robot.crawl_z))
            if has_bars and robot.crawl_z is not None else None
        )
        # walls-only grid for line of sight (furniture does not hide objects)
        from .scenes import WALL_THICKNESS

        free = [r.bounds for r in scene.rooms]
        for d in scene.doors:
            t = WALL_THICKNESS
            free.append((d.center[0] - d.width / 2, d.center[1] - t, d.center[0] + d.width / 2, d.center[1] + t) if d.axis == "x"
                        else (d.center[0] - t, d.center[1] - d.width / 2, d.center[0] + t, d.center[1] + d.width / 2))
        self.walls = NavGrid(self.grid.origin + (self.grid.origin[0] + self.grid.shape[1] * self.grid.resolution,
                                                 self.grid.origin[1] + self.grid.shape[0] * self.grid.resolution),
                             [w.bounds for w in scene.walls], 0.0, cfg.nav_resolution_m, free_regions=free)
        objs = [o for o in scene.objects]
        self.obj_ids = [o.object_id for o in objs]
        self.obj_pos = np.array([o.position for o in objs], dtype=np.float64).reshape(-1, 3)  # [n, 3]
        self.obj_rad = np.array([0.5 * max(o.size[0], o.size[1]) for o in objs]).reshape(-1)  # [n]
        self.obj_half_h = np.array([0.5 * o.size[2] for o in objs]).reshape(-1)
        self.obj_meta = [(o.category, o.color, o.room) for o in objs]
        self.mocap_rows = [(k, self.idx.mocap[o.object_id]) for k, o in enumerate(objs) if o.object_id in self.idx.mocap]


class MobileVLAEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, config: SimConfig | None = None, render_mode: str | None = None):
        self.config = config or SimConfig()
        self.render_mode = render_mode
        self.action_space = gym.spaces.Box(low=-np.inf, high=np.inf, shape=(3,), dtype=np.float32)  # (vx, vy, omega) + behavior
        s = self.config.image_size
        self.observation_space = gym.spaces.Dict({
            "rgb": gym.spaces.Box(0, 255, (1, s, s, 3), np.uint8),
            "depth": gym.spaces.Box(0.0, np.inf, (1, s, s), np.float32),
            "points": gym.spaces.Box(-np.inf, np.inf, (self.config.n_points, 6 if self.config.point_colors else 3), np.float32),
        })
        self._worlds: dict[str, _World] = {}
        self.world: _World | None = None
        self.episode: EpisodeSpec | None = None
        self._camera: RGBDCamera | None = None
        self._camera_model = None
        self._view: RGBDCamera | None = None
        self._blank = np.zeros((1, s, s, 3), dtype=np.uint8)
        self.runner: SkillRunner | None = None

    # ------------------------------------------------------------------ properties
    @property
    def scene(self) -> Scene:
        return self._require().scene

    @property
    def navgrid(self) -> NavGrid:
        """The grid geodesic distances use (the crawl grid where the robot can crawl under bars)."""
        w = self._require()
        return w.crawl_grid or w.grid

    @property
    def robot(self) -> RobotSpec:
        return self._require().robot

    @property
    def pose(self) -> Pose2D:
        return self._require().body.pose

    @property
    def body(self) -> RobotBody:
        return self._require().body

    @property
    def goal_xy(self) -> tuple[float, float]:
        return self._goal

    def _require(self) -> _World:
        if self.world is None:
            raise RuntimeError("call reset() before using the environment")
        return self.world

    # ------------------------------------------------------------------ reset
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        ep = options.get("episode")
        if ep is None:
            s = int(self.np_random.integers(0, 2**31 - 1)) if seed is None else int(seed)
            ep = sample_episodes("train", 1, self.config.robot, seed=s, n_scenes=1,
                                 scene_options={"min_rooms": self.config.min_rooms, "max_rooms": self.config.max_rooms})[0]
        elif isinstance(ep, dict):
            ep = EpisodeSpec.from_dict(ep)
        elif not isinstance(ep, EpisodeSpec):
            raise TypeError(f"options['episode'] must be an EpisodeSpec or its dict, got {type(ep).__name__}")
        robot = get_robot(ep.robot)
        key = f"{ep.scene_seed}|{robot.name}|{json.dumps(ep.scene_options, sort_keys=True)}"
        if key not in self._worlds:
            scene = generate_scene(ep.scene_seed, ep.split if ep.split in SPLITS else None, ep.scene_options)
            if len(self._worlds) >= 4:
                self._worlds.pop(next(iter(self._worlds)))
            self._worlds[key] = _World(scene, robot, self.config)
        self.world = w = self._worlds[key]
        self.episode = ep
        if ep.goal_object_id is not None:
            try:
                obj = w.scene.object(ep.goal_object_id)
            except KeyError as e:
                raise ValueError(f"episode {ep.episode_id!r}: {e.args[0]}") from None
        gx, gy = ep.goal_xy if ep.goal_xy is not None else (obj.position[0], obj.position[1]) if ep.goal_object_id else (ep.start.x, ep.start.y)
        self._goal = self.navgrid.nearest_free((gx, gy)) if ep.goal_xy is None else (gx, gy)
        i, j = w.grid.cell((ep.start.x, ep.start.y))
        if w.grid.occupied[i, j] or not w.scene.room_at(ep.start.x, ep.start.y):
            raise ValueError(f"episode {ep.episode_id!r}: start ({ep.start.x:.2f}, {ep.start.y:.2f}) is inside a wall, an obstacle or outside the rooms of {w.scene.scene_id}")
        w.body.reset(ep.start, ep.held_object)
        self.runner = SkillRunner(w.body, self.config.control_period_s, ep.goal_object_id)
        self._step = 0
        self._stopped = False
        self._nonfinite = False
        self._geo = self._geodesic()
        self.geodesic_start_m = self._geo
        self.positions: list[list[float]] = [[ep.start.x, ep.start.y, 0.0]]
        if self.config.render:
            self._ensure_camera()
        skill = SkillResult("reset")
        return self._observe(), self._info(skill, False, TaskAction(0.0, 0.0, 0.0), False, None)

    def _ensure_camera(self) -> None:
        w = self.world
        if self._camera is not None and self._camera_model is w.model:
            return
        if self._camera is not None:
            self._camera.close()
        s = self.config.image_size
        self._camera = RGBDCamera(w.model, s, s, shadows=self.config.shadows, reflections=self.config.reflections)
        self._camera.set_groups(EGO_GROUPS)
        self._camera_model = w.model
        if self._view is not None:
            self._view.close()
            self._view = None

    # ------------------------------------------------------------------ step
    def sanitize(self, action: Any) -> tuple[TaskAction, bool, str | None]:
        """Apply ``config.action_rule``: (applied action, clamped?, rejection reason or None)."""
        a = _as_action(action)
        robot = self._require().robot
        lim = robot.limits
        finite = a.is_finite()
        inside = finite and lim.contains(a)
        if inside:
            return a, False, None
        if self.config.action_rule == "reject":
            why = "non-finite velocity" if not finite else f"velocity {a.velocity} outside limits {lim.to_dict()}"
            return TaskAction(0.0, 0.0, 0.0, "locomotion"), False, why
        return lim.clamp(a), True, None

    def step(self, action: TaskAction | dict | Sequence, render: bool = True):
        """One control period. ``render=False``: no RGB-D / points this step, ``obs`` is None."""
        self._require()
        self._nonfinite = _nonfinite(action)
        applied, clamped, rejected = self.sanitize(action)
        result, collided = self.runner.step(applied)
        if applied.behavior == "stop" and result.ok:
            self._stopped = True
        return self._finish(result, collided, applied, clamped, rejected, render)

    def halt(self) -> None:
        """Stop the base now: zero base velocities and base actuator commands (no physics runs).
        Arm targets are held where they are (they are position servos); safe between steps."""
        w = self._require()
        d, idx = w.data, w.idx
        for a in idx.dof_base[:3]:
            d.qvel[a] = 0.0
        d.qvel[idx.dof_base[3]] = 0.0
        d.ctrl[idx.act_x] = d.ctrl[idx.act_y] = d.ctrl[idx.act_yaw] = 0.0
        if d.qacc_warmstart is not None:
            d.qacc_warmstart[:] = 0.0
        mujoco.mj_forward(w.model, d)
        w.body._follow()

    def observe(self) -> Observation:
        """Render the current state (RGB-D + points, or the blank frame when ``config.render`` is off)."""
        self._require()
        if self.config.render:
            self._ensure_camera()
        return self._observe()

    def object_position(self, object_id: str) -> np.ndarray:
        """Live world position [x, y, z] (float64) of a scene object (graspable ones move)."""
        w = self._require()
        if object_id in w.idx.mocap:
            return w.body.object_pos(object_id)
        try:
            return np.array(w.scene.object(object_id).position, dtype=np.float64)
        except KeyError:
            raise ValueError(f"unknown object id {object_id!r} in scene {w.scene.scene_id}") from None

    def step_discrete(self, action_id: int):
        """One VLN-CE action: 0 STOP, 1 FORWARD (forward_step_m), 2 LEFT / 3 RIGHT (turn_step_deg)."""
        w = self._require()
        if action_id not in DISCRETE_ACTIONS:
            raise ValueError(f"discrete action must be one of {DISCRETE_ACTIONS}, got {action_id!r}")
        name = DISCRETE_ACTIONS[int(action_id)]
        p = w.body.pose
        if name == "stop":
            self._stopped = True
            collided = w.body.run(0, 0, 0, self.config.control_period_s)
            applied = TaskAction.stop()
        else:
            if name == "forward":
                f = self.config.forward_step_m
                target = Pose2D(p.x + f * math.cos(p.yaw), p.y + f * math.sin(p.yaw), p.yaw)
            else:
                t = math.radians(self.config.turn_step_deg) * (1 if name == "left" else -1)
                target = Pose2D(p.x, p.y, p.yaw + t)
            collided = w.body.run(0, 0, 0, self.config.control_period_s, target_pose=target)
            T = self.config.control_period_s
            applied = TaskAction(self.config.forward_step_m / T if name == "forward" else 0.0, 0.0,
                                 (math.radians(self.config.turn_step_deg) / T) * {"forward": 0, "left": 1, "right": -1}[name])
        self._nonfinite = False
        return self._finish(SkillResult(name), collided, applied, False, None)

    def _finish(self, result: SkillResult, collided: bool, applied: TaskAction, clamped: bool, rejected: str | None, render: bool = True):
        ep = self.episode
        self._step += 1
        prev = self._geo
        self._geo = self._geodesic()
        p = self.pose
        self.positions.append([p.x, p.y, 0.0])
        success = self._stopped and self._geo < ep.goal_radius_m
        reward = (prev - self._geo if math.isfinite(prev) and math.isfinite(self._geo) else 0.0) - 0.01
        if self._stopped and success:
            reward += 2.5
        terminated = self._stopped
        truncated = (not terminated) and self._step >= ep.max_steps
        obs = self._observe() if render else None
        info = self._info(result, collided, applied, clamped, rejected)
        return obs, float(reward), bool(terminated), bool(truncated), info

    # ------------------------------------------------------------------ sensing
    def _geodesic(self) -> float:
        p = self.pose
        return self.navgrid.geodesic_distance((p.x, p.y), self._goal, connected=True)

    def _observe(self) -> Observation:
        w = self.world
        pose = w.body.pose
        ts = self._step * self.config.control_period_s
        if not self.config.render:
            return Observation(rgb=self._blank, pose=pose, timestamp=ts, intrinsics=w.robot.intrinsics(self.config.image_size))
        rgb, z = self._camera.render(w.data, w.idx.ego_cam)
        depth = clip_depth(z, w.robot.depth_range_m)  # [H, W] metres, 0 = invalid
        K = w.robot.intrinsics(self.config.image_size)
        T = camera_to_robot(w.data.cam_xpos[w.idx.ego_cam], w.data.cam_xmat[w.idx.ego_cam], (pose.x, pose.y), pose.yaw)
        pts = sample_points(depth, K, self.config.n_points, T, rgb if self.config.point_colors else None)  # [N, 6] or [N, 3]
        return Observation(rgb=rgb[None], depth=depth[None], points=pts, intrinsics=K, pose=pose, points_frame="robot",
                           timestamp=ts, extras={"cam_to_robot": T.astype(np.float32)})

    def objects_in_view(self) -> list[dict[str, Any]]:
        """Objects whose centre is inside the camera's field of view, within ``view_range_m`` and
        not behind a wall (walls block the view; furniture does not). Sorted by distance."""
        w = self._require()
        if not w.obj_ids:
            return []
        pos = w.obj_pos.copy()
        for k, mi in w.mocap_rows:
            pos[k] = w.data.mocap_pos[mi]
        pose = w.body.pose
        cam = w.data.cam_xpos[w.idx.ego_cam]
        dx, dy = pos[:, 0] - pose.x, pos[:, 1] - pose.y
        dist = np.hypot(dx, dy)  # [n] from the base
        bearing = np.remainder(np.arctan2(dy, dx) - pose.yaw + np.pi, 2 * np.pi) - np.pi
        cdist = np.maximum(np.hypot(pos[:, 0] - cam[0], pos[:, 1] - cam[1]), 1e-3)
        half = math.radians(w.robot.hfov_deg) / 2
        ok = (np.abs(bearing) - np.arctan2(w.obj_rad, cdist) <= half) & (dist <= self.config.view_range_m) & (dist > 0.05)
        elev = np.arctan2(pos[:, 2] - cam[2], cdist) + math.radians(w.robot.camera_pitch_deg)
        ok &= np.abs(elev) - np.arctan2(w.obj_half_h, cdist) <= half
        held = w.body.held
        idx = np.nonzero(ok)[0]
        if len(idx):
            t = np.linspace(0.0, 0.9, 24)[None, :]  # [1, 24] along the ray, stopping short of the object
            xs = cam[0] + (pos[idx, 0:1] - cam[0]) * t
            ys = cam[1] + (pos[idx, 1:2] - cam[1]) * t
            g = w.walls
            jj = np.clip(np.floor((xs - g.origin[0]) / g.resolution).astype(int), 0, g.shape[1] - 1)
            ii = np.clip(np.floor((ys - g.origin[1]) / g.resolution).astype(int), 0, g.shape[0] - 1)
            visible = ~g.occupied[ii, jj].any(axis=1)
            idx = idx[visible]
        out = []
        for k in idx[np.argsort(dist[idx])]:
            if w.obj_ids[k] == held:
                continue
            cat, color, room = w.obj_meta[k]
            out.append({"object_id": w.obj_ids[k], "category": cat, "color": color, "room": room,
                        "bearing_rad": round(float(bearing[k]), 4), "distance_m": round(float(dist[k]), 4)})
        return out

    def _info(self, result: SkillResult, collided: bool, applied: TaskAction, clamped: bool, rejected: str | None) -> dict[str, Any]:
        w = self.world
        p = w.body.pose
        room = w.scene.room_at(p.x, p.y)
        return {
            "episode_id": self.episode.episode_id,
            "step": self._step,
            "pose": p,
            "position": [p.x, p.y, 0.0],
            "body_height_m": w.body.body_z,
            "geodesic_distance_m": self._geo,
            "collided": bool(collided),
            "stopped": self._stopped,
            "success": bool(self._stopped and self._geo < self.episode.goal_radius_m),
            "skill": result.to_dict(),
            "held_object": w.body.held,
            "objects_in_view": self.objects_in_view(),
            "room": room.type if room else None,
            "action": applied.to_dict(),
            "action_clamped": clamped,
            "action_rejected": rejected,
            "action_nonfinite": bool(self._nonfinite),
            "objects": {oid: [round(float(v), 4) for v in w.data.mocap_pos[mi]] for oid, mi in w.idx.mocap.items()},
            "held_object_pos": [round(float(v), 4) for v in w.body.object_pos(w.body.held)] if w.body.held else None,
        }

    # ------------------------------------------------------------------ pictures
    def render(self):
        """rgb uint8 [S, S, 3] from the chase camera behind the robot (S = max(image_size, 256))."""
        return self.render_view("chase")

    def render_view(self, view: str = "chase", size: int | None = None) -> np.ndarray:
        w = self._require()
        s = size or max(self.config.image_size, 256)
        if self._view is None or self._view.width != s or self._view.model is not w.model:
            if self._view is not None:
                self._view.close()
            self._view = RGBDCamera(w.model, s, s, shadows=self.config.shadows, reflections=self.config.reflections)
            self._view.set_groups(VIEW_GROUPS if view != "ego" else EGO_GROUPS)
        if view == "chase":
            self._view.set_groups(VIEW_GROUPS)
            return self._view.render_free(w.data, *self._chase_pose())
        if view == "ego":
            self._view.set_groups(EGO_GROUPS)
            rgb, _ = self._view.render(w.data, w.idx.ego_cam, depth=False)
            return rgb
        if view == "overview":
            self._view.set_groups(VIEW_GROUPS)
            x0, y0, x1, y1 = w.scene.bounds
            return self._view.render_free(w.data, [(x0 + x1) / 2, (y0 + y1) / 2, 0.0], 1.3 * max(x1 - x0, y1 - y0), 90.0, -60.0)
        raise ValueError(f"view must be chase, ego or overview, got {view!r}")

    def _chase_pose(self) -> tuple[list[float], float, float, float]:
        """(lookat, distance, azimuth, elevation) of the chase view: behind the robot and above it,
        pulled in so the eye stays inside the rooms (walls-only grid, 0.3 m clearance) and below
        the ceiling, so it never renders from inside a wall box."""
        w = self.world
        p = w.body.pose
        look = [p.x + 0.3 * math.cos(p.yaw), p.y + 0.3 * math.sin(p.yaw), 0.35]
        elev = -CHASE_ELEVATION_DEG
        ce, se = math.cos(math.radians(elev)), math.sin(math.radians(elev))
        back = p.yaw + math.pi
        free = min(w.walls.free_distance((look[0], look[1]), back + da, CHASE_DISTANCE_M, inflated=False) for da in (-0.35, 0.0, 0.35))
        dist = min(CHASE_DISTANCE_M, max(free - 0.3, 0.3) / ce, (CEILING_HEIGHT - 0.3 - look[2]) / -se)
        return look, float(max(dist, 0.3)), math.degrees(p.yaw), elev

    def close(self) -> None:
        for cam in (self._camera, self._view):
            if cam is not None:
                cam.close()
        self._camera = self._view = None
        self._camera_model = None


def _as_action(action: Any) -> TaskAction:
    """TaskAction, the authors' dict ``{"velocity": [..], "behavior": b}`` or (vx, vy, w[, behavior])."""
    if isinstance(action, TaskAction):
        return action
    if isinstance(action, dict):
        vel = action.get("velocity")
        if vel is None or len(vel) != 3:
            raise ValueError(f"action dict needs 'velocity' with 3 numbers, got {action!r}")
        return TaskAction(float(vel[0]), float(vel[1]), float(vel[2]), str(action.get("behavior", "locomotion")))
    seq = list(np.asarray(action, dtype=object).ravel()) if not isinstance(action, (list, tuple)) else list(action)
    if len(seq) not in (3, 4):
        raise ValueError(f"action must be a TaskAction, a dict or (vx, vy, omega[, behavior]), got {action!r}")
    return TaskAction(float(seq[0]), float(seq[1]), float(seq[2]), str(seq[3]) if len(seq) == 4 else "locomotion")


def _nonfinite(action: Any) -> bool:
    """Whether any velocity component of a raw action is NaN / inf (False when unparseable)."""
    try:
        return not _as_action(action).is_finite()
    except (TypeError, ValueError):
        return False


def nav_command_text(cmd: NavCommand) -> str:
    return cmd.text()


__all__ = ["MobileVLAEnv", "DISCRETE_ACTIONS"]

"""The MuJoCo simulator (``mobilevla.sim.MobileVLAEnv``) behind the controller interface.

One decision = one control period of the simulator, in lockstep with the runtime: the
runtime's ``send_command`` steps the simulator by ``control_period_s`` and the next
``get_observation`` returns the frame rendered at the end of it. Observations are the
simulator's RGB-D camera (rgb, planar depth in metres, intrinsics, odometry pose); the
simulator's own point cloud is dropped so that the runtime's preprocessing builds the points
from the rendered depth and the intrinsics with the camera mount the simulator reports
(``robot_T_camera``), exactly as on a real robot.

``stop()`` (any thread, e.g. the watchdog) brings the simulated base to rest at once; the
simulation itself advances only on commands. ``done`` is the episode's end: the step limit,
or the policy's ``stop`` command (``end_on_stop=False``: a stop only halts the robot). When
the safety filter turned a bad command into a stop, the runtime calls ``safety_stop``: the
robot stands still for one period and the episode goes on, so it is never scored as the
policy's stop.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any


from ...types import Observation, Pose2D, TaskAction
from ..preprocess import camera_mount
from .base import Controller


class SimController(Controller):
    name = "sim"

    def __init__(self, robot: str = "go2", backend: str = "mujoco", control_period_s: float = 0.25, episode: Any = None,
                 image_size: int = 64, seed: int = 0, scene_index: int = 0, sim_overrides: dict | None = None,
                 end_on_stop: bool = True):
        if backend != "mujoco":
            raise ValueError(f"the sim controller drives the MuJoCo simulator (backend 'mujoco'), got {backend!r}")
        from ...sim.robots import get_robot  # numpy-only module: the embodiment's limits and skills

        spec = get_robot(robot)
        self.robot = robot
        self.backend = backend
        self.spec = spec
        self.limits = spec.limits
        self.behaviors = frozenset(spec.skills)
        self.dt = control_period_s
        self.episode = episode
        self.image_size = image_size
        self.seed = seed
        self.scene_index = scene_index
        self.sim_overrides = dict(sim_overrides or {})
        self.end_on_stop = end_on_stop
        # replaced on connect() by the exact mount the simulator reports
        self.robot_T_camera = camera_mount(spec.camera_height(), math.radians(spec.camera_pitch_deg), spec.camera_pos[0])
        self.env = None
        self._lock = threading.RLock()
        self._obs: Observation | None = None
        self._done = False
        self.last_info: dict = {}
        self.start_pose: Pose2D | None = None
        self.commands: list[TaskAction] = []
        self.stops = 0

    # ------------------------------------------------------------------ lifecycle
    def connect(self) -> None:
        try:
            from ...sim import MobileVLAEnv, SimConfig
        except ImportError as e:
            raise RuntimeError(f"the MuJoCo simulator (mobilevla.sim) is not available: {e}") from e
        if self.episode is None:
            from ..twin import default_episode

            self.episode = default_episode(self.robot, self.scene_index, seed=self.seed)
        cfg = SimConfig(robot=self.episode.robot, image_size=self.image_size, control_period_s=self.dt,
                        **self.sim_overrides)
        with self._lock:
            self.env = MobileVLAEnv(cfg)
            obs, info = self.env.reset(seed=self.seed, options={"episode": self.episode})
            self._accept(obs, info)
            self.start_pose = info["pose"]

    def _accept(self, obs: Observation, info: dict) -> None:
        self.last_info = info
        T = obs.extras.get("cam_to_robot")
        if T is not None and self.robot_T_camera is not None:
            self.robot_T_camera[...] = T  # in place: the runtime's preprocessor holds this array (posture moves the camera)
        self._obs = Observation(rgb=obs.rgb, depth=obs.depth, points=None, intrinsics=obs.intrinsics, pose=obs.pose,
                                timestamp=time.time(), extras={"sim_time_s": obs.timestamp})

    def get_observation(self) -> Observation:
        assert self._obs is not None, "connect() first"
        return self._obs

    def send_command(self, action: TaskAction) -> None:
        with self._lock:
            if self.env is None:
                raise RuntimeError("connect() first")
            self.commands.append(action)
            obs, _r, terminated, truncated, info = self.env.step(action)
            self._accept(obs, info)
            self._done = bool(truncated or (terminated and self.end_on_stop))

    def safety_stop(self) -> None:
        """Stand still for one control period (a zero locomotion command): the episode goes on,
        because a stop made by the safety filter is no decision of the policy to end it."""
        self.send_command(TaskAction(0.0, 0.0, 0.0, "locomotion"))

    def stop(self) -> None:
        """Bring the base to rest (zero velocity command and zero base velocity)."""
        with self._lock:
            self.stops += 1
            if self.env is None or self.env.world is None:
                return
            try:
                body = self.env.body
                d, idx = body.d, body.idx
                for a in idx.dof_base[:3]:
                    d.qvel[a] = 0.0
                d.ctrl[idx.act_x] = d.ctrl[idx.act_y] = d.ctrl[idx.act_yaw] = 0.0
            except Exception:  # stop must never raise
                pass

    def disconnect(self) -> None:
        with self._lock:
            if self.env is not None:
                self.env.close()
                self.env = None

    # ------------------------------------------------------------------ state
    @property
    def done(self) -> bool:
        return self._done

    @property
    def pose(self) -> Pose2D | None:
        return self.last_info.get("pose")

    def base_speed(self) -> float:
        """Current planar speed of the simulated base (m/s)."""
        with self._lock:
            if self.env is None or self.env.world is None:
                return 0.0
            body = self.env.body
            return float(math.hypot(*(body.d.qvel[a] for a in body.idx.dof_base[:2])))

    def info(self) -> dict:
        i = self.last_info
        p = i.get("pose")
        return {"episode_id": i.get("episode_id"), "sim_steps": i.get("step"), "pose": p.to_list() if p else None,
                "geodesic_distance_m": i.get("geodesic_distance_m"), "success": i.get("success"),
                "collided": i.get("collided"), "room": i.get("room"), "skill": i.get("skill")}

"""The simulator as a digital twin behind the controller interface.

``SimController(backend="mujoco")`` drives ``mobilevla.sim.MobileVLAEnv`` (one decision = one
control period, in lockstep with the runtime); ``backend="kinematic"`` drives the numpy
``KinematicTwin`` (no MuJoCo, for quick runs and tests of the runtime itself).
"""

from __future__ import annotations

import time
from typing import Any

from ...types import Observation, TaskAction, VelocityLimits
from ..preprocess import camera_mount
from .base import Controller

KINEMATIC_LIMITS = VelocityLimits(vx=(-0.5, 1.0), vy=(-0.5, 0.5), omega=(-1.5, 1.5))


class SimController(Controller):
    name = "sim"

    def __init__(self, robot: str = "go2", backend: str = "kinematic", control_period_s: float = 0.25,
                 episode: Any = None, image_size: int = 64, seed: int = 0, env_kwargs: dict | None = None):
        if backend not in ("kinematic", "mujoco"):
            raise ValueError(f"backend must be kinematic or mujoco, got {backend!r}")
        self.robot = robot
        self.backend = backend
        self.dt = control_period_s
        self.episode = episode
        self.image_size = image_size
        self.seed = seed
        self.env_kwargs = env_kwargs or {}
        try:
            from ...sim.robots import get_robot  # numpy-only module: the embodiment's limits

            spec = get_robot(robot)
            self.limits = spec.limits
            self.behaviors = frozenset(getattr(spec, "skills", ()) or ())
        except ImportError:
            self.limits = KINEMATIC_LIMITS
        self.robot_T_camera = camera_mount(0.3, 0.0, 0.0)
        self.env = None
        self.twin = None
        self._obs: Observation | None = None
        self._done = False
        self.commands: list[TaskAction] = []
        self.stops = 0

    def connect(self) -> None:
        if self.backend == "kinematic":
            from ..twin import KinematicTwin

            self.twin = KinematicTwin(hold_s=self.dt, image_size=self.image_size)
            self._obs = self._render_twin()
            return
        self._connect_mujoco()

    def _connect_mujoco(self) -> None:  # filled in against mobilevla.sim (issue #3)
        try:
            from ...sim import MobileVLAEnv  # type: ignore[attr-defined]
        except ImportError as e:
            raise RuntimeError(f"the MuJoCo simulator (mobilevla.sim.MobileVLAEnv) is not available: {e}") from e
        self.env = MobileVLAEnv(**self.env_kwargs)
        opts = {"episode": self.episode} if self.episode is not None else None
        obs, _info = self.env.reset(seed=self.seed, options=opts)
        self._obs = obs

    def _render_twin(self) -> Observation:
        rgb, depth, K = self.twin.render()
        return Observation(rgb=rgb[None], depth=depth[None], intrinsics=K, pose=self.twin.pose(), timestamp=time.time())

    def get_observation(self) -> Observation:
        assert self._obs is not None, "connect() first"
        return self._obs

    def send_command(self, action: TaskAction) -> None:
        self.commands.append(action)
        if self.twin is not None:
            self.twin.step(action, self.dt)
            self._obs = self._render_twin()
            return
        obs, _r, terminated, truncated, _info = self.env.step(action)
        self._obs = obs
        self._done = bool(terminated or truncated)

    def stop(self) -> None:
        self.stops += 1
        if self.twin is not None:
            self.twin.halt()

    def disconnect(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = None

    @property
    def done(self) -> bool:
        return self._done

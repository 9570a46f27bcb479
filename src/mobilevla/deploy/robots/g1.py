"""Unitree G1 through the official SDK: ``LocoClient`` for locomotion, ``G1ArmActionClient``
for the arm, and manipulation routines that map the paper's behavior primitives onto them.

Behavior -> SDK call:

* locomotion / transport: ``SetVelocity(vx, vy, omega, duration)`` (transport keeps the arm
  pose it has; ``duration`` is the watchdog deadline, so the G1 stops by itself too);
* stop / stand: ``StopMove()``; sit: ``Sit()`` (FSM 3);
* reach, grasp, lift, place: a ``ManipulationRoutines`` entry: a list of arm action names of
  ``unitree_sdk2py.g1.arm.g1_arm_action_client.action_map``, executed in order with
  ``ExecuteAction``. The defaults only exercise the preset arm actions the SDK offers; on a
  real G1 with a hand, pass your own routines (any callable taking the controller).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Union

import numpy as np

from ...types import Observation, TaskAction, VelocityLimits
from ..preprocess import camera_mount
from ._dds import StateSubscriber, init_dds
from .base import Camera, Controller
from .go2 import SDKCallError

log = logging.getLogger("mobilevla.deploy.g1")

G1_SAFE_LIMITS = VelocityLimits(vx=(-0.3, 0.6), vy=(-0.3, 0.3), omega=(-0.8, 0.8))
G1_BEHAVIORS = frozenset({"locomotion", "stop", "stand", "sit", "reach", "grasp", "lift", "transport", "place"})

Routine = Union[list, Callable[["G1Controller"], None]]


@dataclass
class ManipulationRoutines:
    reach: Routine = field(default_factory=lambda: ["right hand up"])
    grasp: Routine = field(default_factory=lambda: ["shake hand"])
    lift: Routine = field(default_factory=lambda: ["hands up"])
    place: Routine = field(default_factory=lambda: ["release arm"])

    def get(self, behavior: str) -> Routine | None:
        return getattr(self, behavior, None)


class G1Controller(Controller):
    name = "g1"
    behaviors = G1_BEHAVIORS

    def __init__(
        self,
        network_interface: str = "eth0",
        domain_id: int = 0,
        camera: Camera | None = None,
        twin_frames: str | None = None,
        limits: VelocityLimits = G1_SAFE_LIMITS,
        rpc_timeout_s: float = 1.0,
        move_duration_s: float = 0.75,
        routines: ManipulationRoutines | None = None,
        start_on_connect: bool = True,
    ):
        self.network_interface = network_interface
        self.domain_id = domain_id
        self.camera = camera
        self.twin_frames = twin_frames
        self.limits = limits
        self.rpc_timeout_s = rpc_timeout_s
        self.move_duration_s = move_duration_s
        self.routines = routines or ManipulationRoutines()
        self.start_on_connect = start_on_connect
        self.robot_T_camera = camera_mount(1.25, 0.5, 0.05)  # head camera, pitched down
        self.loco = None
        self.arm = None
        self.state: StateSubscriber | None = None
        self._lock = threading.RLock()
        self._last_manip: str | None = None
        self.calls: list[tuple[str, int]] = []

    def _call(self, client, name: str, *args) -> int:
        with self._lock:
            code = getattr(client, name)(*args)
        code = 0 if code is None else code  # some LocoClient helpers return nothing
        self.calls.append((name, code))
        if len(self.calls) > 1000:
            del self.calls[:500]
        return code

    def _checked(self, client, name: str, *args) -> None:
        code = self._call(client, name, *args)
        if code != 0:
            hint = " (no answer: is the robot on this DDS domain and interface?)" if code == 3104 else ""
            raise SDKCallError(f"G1 {type(client).__name__}.{name} returned {code}{hint}")

    def connect(self) -> None:
        from unitree_sdk2py.g1.arm.g1_arm_action_client import G1ArmActionClient
        from unitree_sdk2py.g1.loco.g1_loco_client import LocoClient

        init_dds(self.domain_id, self.network_interface)
        self.loco = LocoClient()
        self.loco.SetTimeout(self.rpc_timeout_s)
        self.loco.Init()
        self.arm = G1ArmActionClient()
        self.arm.SetTimeout(self.rpc_timeout_s)
        self.arm.Init()
        self.state = StateSubscriber("rt/odommodestate")
        if self.camera is None:
            from ..twin import default_frames_path
            from .cameras import TwinCamera

            self.camera = TwinCamera(self.twin_frames or default_frames_path("g1", self.domain_id))
        if getattr(self.camera, "robot_T_camera", None) is not None:  # the camera knows its own mount
            self.robot_T_camera = np.array(self.camera.robot_T_camera, np.float64)
        if self.start_on_connect:
            self._checked(self.loco, "SetFsmId", 200)  # Start: the locomotion controller

    def get_observation(self) -> Observation:
        assert self.camera is not None, "connect() first"
        rgb, depth, K = self.camera.read()
        T = getattr(self.camera, "robot_T_camera", None)
        if T is not None:  # a camera that reports its mount per frame (the twin: posture moves it); in place,
            self.robot_T_camera[...] = T  # so the runtime's preprocessor uses the current one
        pose = self.state.pose() if self.state is not None else None
        return Observation(rgb=rgb[None], depth=None if depth is None else depth[None], intrinsics=K, pose=pose, timestamp=time.time())

    def run_routine(self, behavior: str) -> None:
        routine = self.routines.get(behavior)
        if routine is None:
            raise ValueError(f"no manipulation routine for {behavior!r}")
        if callable(routine):
            routine(self)
            return
        from unitree_sdk2py.g1.arm.g1_arm_action_client import action_map

        for name in routine:
            if name not in action_map:
                raise ValueError(f"unknown G1 arm action {name!r}; known: {sorted(action_map)}")
            self._checked(self.arm, "ExecuteAction", action_map[name])

    def send_command(self, action: TaskAction) -> None:
        b = action.behavior
        with self._lock:
            if b in ("locomotion", "transport"):
                self._call(self.loco, "SetVelocity", action.vx, action.vy, action.omega, self.move_duration_s)
                self._last_manip = None if b == "locomotion" else self._last_manip
            elif b in ("reach", "grasp", "lift", "place"):
                self._call(self.loco, "StopMove")
                if self._last_manip != b:  # a primitive runs once per change, not every decision
                    self.run_routine(b)
                    self._last_manip = b
            elif b == "sit":
                self._call(self.loco, "StopMove")
                self._checked(self.loco, "SetFsmId", 3)
            else:  # stop, stand
                self._call(self.loco, "StopMove")

    def stop(self) -> None:
        if self.loco is None:
            return
        try:
            self._call(self.loco, "StopMove")
        except Exception as e:
            log.error("StopMove failed: %s", e)

    def disconnect(self) -> None:
        if self.state is not None:
            self.state.close()
            self.state = None
        if self.camera is not None:
            self.camera.close()
        self.loco = self.arm = None

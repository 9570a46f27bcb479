"""Unitree Go2 through the official SDK's ``SportClient`` (service ``sport``).

Behavior -> SDK call:

===============  ==============================================================
locomotion       ``Move(vx, vy, omega)`` (no reply awaited; the Go2 holds it ~1 s)
stop             ``StopMove()``
stand            ``BalanceStand()`` (after ``StandUp()`` when lying down)
sit              ``StandDown()`` (lie down; the next stand/locomotion stands up again)
crawl            ``StaticWalk()`` once (the slow, low gait), then ``Move`` capped at
                 ``crawl_max_speed``; leaving crawl calls ``BalanceStand()``
unload           ``StopMove()``, ``Euler(0, unload_pitch, 0)`` (tilt the body nose down so
                 the load slides off), then ``Euler(0, 0, 0)`` on the next command
===============  ==============================================================

Manipulation behaviors (reach, grasp, ...) are not a Go2 skill: the safety filter turns them
into stop. Velocities are clamped to ``GO2_SAFE_LIMITS`` by default (well inside the SDK's
quoted vx -2.5..3.8, vy -1..1, vyaw -4..4).
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from ...types import Observation, TaskAction, VelocityLimits
from ..preprocess import camera_mount
from ._dds import StateSubscriber, init_dds
from .base import Camera, Controller

log = logging.getLogger("mobilevla.deploy.go2")

GO2_SDK_LIMITS = VelocityLimits(vx=(-2.5, 3.8), vy=(-1.0, 1.0), omega=(-4.0, 4.0))
GO2_SAFE_LIMITS = VelocityLimits(vx=(-0.5, 1.0), vy=(-0.5, 0.5), omega=(-1.5, 1.5))
GO2_BEHAVIORS = frozenset({"locomotion", "stop", "stand", "sit", "crawl", "unload"})


class SDKCallError(RuntimeError):
    pass


class Go2Controller(Controller):
    name = "go2"
    behaviors = GO2_BEHAVIORS

    def __init__(
        self,
        network_interface: str = "eth0",
        domain_id: int = 0,
        camera: Camera | None = None,
        twin_frames: str | None = None,
        limits: VelocityLimits = GO2_SAFE_LIMITS,
        rpc_timeout_s: float = 1.0,
        crawl_max_speed: float = 0.3,
        unload_pitch_rad: float = 0.35,
        stand_on_connect: bool = True,
    ):
        self.network_interface = network_interface
        self.domain_id = domain_id
        self.camera = camera
        self.twin_frames = twin_frames
        self.limits = limits
        self.rpc_timeout_s = rpc_timeout_s
        self.crawl_max_speed = crawl_max_speed
        self.unload_pitch_rad = unload_pitch_rad
        self.stand_on_connect = stand_on_connect
        self.robot_T_camera = camera_mount(0.30, 0.0, 0.28)  # D435i on the Go2's head mount
        self.client = None
        self.state: StateSubscriber | None = None
        self._lock = threading.RLock()
        self._mode = "down"
        self.calls: list[tuple[str, int]] = []  # (api, return code), for diagnostics

    # ---------------------------------------------------------------- SDK calls
    def _call(self, name: str, *args) -> int:
        with self._lock:
            code = getattr(self.client, name)(*args)
        self.calls.append((name, code))
        if len(self.calls) > 1000:
            del self.calls[:500]
        return code

    def _checked(self, name: str, *args) -> None:
        code = self._call(name, *args)
        if code != 0:
            hint = " (no answer: is the robot on this DDS domain and interface?)" if code == 3104 else ""
            raise SDKCallError(f"Go2 SportClient.{name} returned {code}{hint}")

    def connect(self) -> None:
        from unitree_sdk2py.go2.sport.sport_client import SportClient

        init_dds(self.domain_id, self.network_interface)
        self.client = SportClient()
        self.client.SetTimeout(self.rpc_timeout_s)
        self.client.Init()
        self.state = StateSubscriber("rt/sportmodestate")
        if self.camera is None:
            from ..twin import default_frames_path
            from .cameras import TwinCamera

            self.camera = TwinCamera(self.twin_frames or default_frames_path("go2", self.domain_id))
        if getattr(self.camera, "robot_T_camera", None) is not None:  # the camera knows its own mount
            self.robot_T_camera = np.array(self.camera.robot_T_camera, np.float64)
        if self.stand_on_connect:
            self._checked("StandUp")
            self._checked("BalanceStand")
            self._mode = "stand"

    def get_observation(self) -> Observation:
        assert self.camera is not None, "connect() first"
        rgb, depth, K = self.camera.read()
        T = getattr(self.camera, "robot_T_camera", None)
        if T is not None:  # a camera that reports its mount per frame (the twin: posture moves it); in place,
            self.robot_T_camera[...] = T  # so the runtime's preprocessor uses the current one
        pose = self.state.pose() if self.state is not None else None
        return Observation(
            rgb=rgb[None], depth=None if depth is None else depth[None], intrinsics=K, pose=pose, timestamp=time.time()
        )

    def _ensure(self, mode: str) -> None:
        """Switch posture/gait before a command that needs ``mode`` (stand | crawl | down)."""
        if self._mode == mode:
            return
        if self._mode == "unload":
            self._call("Euler", 0.0, 0.0, 0.0)
        if mode in ("stand", "crawl") and self._mode == "down":
            self._checked("StandUp")
            self._checked("BalanceStand")
        elif mode == "stand" and self._mode == "crawl":
            self._checked("BalanceStand")
        if mode == "crawl":
            self._checked("StaticWalk")
        self._mode = mode

    def send_command(self, action: TaskAction) -> None:
        b = action.behavior
        with self._lock:
            if b == "locomotion":
                self._ensure("stand")
                self._call("Move", action.vx, action.vy, action.omega)
            elif b == "crawl":
                self._ensure("crawl")
                c = self.crawl_max_speed
                self._call("Move", max(min(action.vx, c), -c), max(min(action.vy, c), -c), action.omega)
            elif b == "stand":
                self._ensure("stand")
                self._call("StopMove")
            elif b == "sit":
                if self._mode != "down":
                    self._call("StopMove")
                    self._checked("StandDown")
                    self._mode = "down"
            elif b == "unload":
                if self._mode != "unload":
                    self._ensure("stand")
                    self._call("StopMove")
                    self._checked("Euler", 0.0, self.unload_pitch_rad, 0.0)
                    self._mode = "unload"
            else:  # stop, and anything the safety filter let through unexpectedly
                self._call("StopMove")

    def stop(self) -> None:
        if self.client is None:
            return
        try:
            self._call("StopMove")
        except Exception as e:  # stop must never raise
            log.error("StopMove failed: %s", e)

    def disconnect(self) -> None:
        if self.state is not None:
            self.state.close()
            self.state = None
        if self.camera is not None:
            self.camera.close()
        self.client = None

    def info(self) -> dict:
        s = self.state.latest if self.state else None
        return {"mode": self._mode, "state_msgs": self.state.count if self.state else 0,
                "position": list(s.position) if s is not None else None}

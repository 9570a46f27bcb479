"""What the Unitree controllers (Go2, G1) share: DDS set-up, the SDK clients' connect, the
checked SDK call, the state subscription, the camera and the observation.

A subclass names its state topic and camera mount, opens its SDK clients
(``_open_clients``, each with ``_open_client``), puts the robot in its starting mode
(``_on_connect``), halts it (``_stop_move``) and drops its clients (``_close_clients``).
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import numpy as np

from ...types import Observation, VelocityLimits
from ._dds import StateSubscriber, init_dds
from .base import Camera, Controller

log = logging.getLogger("mobilevla.deploy.unitree")

NO_ANSWER = 3104  # the SDK's code for an RPC nobody answered
MAX_CALLS_KEPT = 1000


class SDKCallError(RuntimeError):
    """An SDK call that returned a non-zero code."""


class UnitreeController(Controller):
    #: the DDS topic of the robot's state (its pose)
    state_topic: str = ""
    #: a call returning None counts as success (some G1 LocoClient helpers return nothing)
    none_is_success: bool = False

    def __init__(self, network_interface: str, domain_id: int, camera: Camera | None, twin_frames: str | None,
                 limits: VelocityLimits, rpc_timeout_s: float, robot_T_camera: np.ndarray):
        self.network_interface = network_interface
        self.domain_id = domain_id
        self.camera = camera
        self.twin_frames = twin_frames
        self.limits = limits
        self.rpc_timeout_s = rpc_timeout_s
        self.robot_T_camera = robot_T_camera
        self.state: StateSubscriber | None = None
        self._lock = threading.RLock()
        self.calls: list[tuple[str, int]] = []  # (api, return code), for diagnostics

    # ---------------------------------------------------------------- SDK calls
    def _invoke(self, client: Any, name: str, *args) -> int:
        """``client.<name>(*args)`` under the controller's lock; its return code is recorded."""
        with self._lock:
            code = getattr(client, name)(*args)
        if code is None and self.none_is_success:
            code = 0
        self.calls.append((name, code))
        if len(self.calls) > MAX_CALLS_KEPT:
            del self.calls[: MAX_CALLS_KEPT // 2]
        return code

    def _invoke_checked(self, client: Any, what: str, name: str, *args) -> None:
        """``_invoke``, raising ``SDKCallError`` (named ``what.name``) unless it returned 0."""
        code = self._invoke(client, name, *args)
        if code != 0:
            hint = " (no answer: is the robot on this DDS domain and interface?)" if code == NO_ANSWER else ""
            raise SDKCallError(f"{what}.{name} returned {code}{hint}")

    def _open_client(self, cls: type) -> Any:
        client = cls()
        client.SetTimeout(self.rpc_timeout_s)
        client.Init()
        return client

    # ---------------------------------------------------------------- the Controller interface
    def connect(self) -> None:
        init_dds(self.domain_id, self.network_interface)
        self._open_clients()
        self.state = StateSubscriber(self.state_topic)
        if self.camera is None:
            from ..twin import default_frames_path
            from .cameras import TwinCamera

            self.camera = TwinCamera(self.twin_frames or default_frames_path(self.name, self.domain_id))
        if getattr(self.camera, "robot_T_camera", None) is not None:  # the camera knows its own mount
            self.robot_T_camera = np.array(self.camera.robot_T_camera, np.float64)
        self._on_connect()

    def get_observation(self) -> Observation:
        assert self.camera is not None, "connect() first"
        rgb, depth, K = self.camera.read()
        T = getattr(self.camera, "robot_T_camera", None)
        if T is not None:  # a camera that reports its mount per frame (the twin: posture moves it); in place,
            self.robot_T_camera[...] = T  # so the runtime's preprocessor uses the current one
        pose = self.state.pose() if self.state is not None else None
        return Observation(rgb=rgb[None], depth=None if depth is None else depth[None], intrinsics=K, pose=pose, timestamp=time.time())

    def stop(self) -> None:
        if not self._connected():
            return
        try:
            self._stop_move()
        except Exception as e:  # stop must never raise
            log.error("%s StopMove failed: %s", self.name, e)

    def disconnect(self) -> None:
        if self.state is not None:
            self.state.close()
            self.state = None
        if self.camera is not None:
            self.camera.close()
        self._close_clients()

    # ---------------------------------------------------------------- for the subclasses
    def _open_clients(self) -> None:
        raise NotImplementedError

    def _on_connect(self) -> None:
        """Put the robot in its starting mode (after the clients, state and camera are up)."""

    def _connected(self) -> bool:
        raise NotImplementedError

    def _stop_move(self) -> None:
        raise NotImplementedError

    def _close_clients(self) -> None:
        raise NotImplementedError


__all__ = ["SDKCallError", "UnitreeController", "NO_ANSWER"]

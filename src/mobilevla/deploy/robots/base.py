"""The controller interface every embodiment implements (lerobot's robot idea).

    with make_controller("sim") as robot:
        obs = robot.get_observation()
        robot.send_command(TaskAction(0.3, 0.0, 0.1))
        robot.stop()

``send_command`` receives commands that already went through the safety filter; ``stop``
must be safe to call from any thread at any time (the watchdog calls it), idempotent, and
never raise for a robot that is already stopped.
"""

from __future__ import annotations

import abc
from typing import Any

import numpy as np

from ...types import Observation, TaskAction, VelocityLimits


class Controller(abc.ABC):
    name: str = "controller"
    #: the embodiment's safe default velocity bounds (the runtime intersects them with the server's)
    limits: VelocityLimits
    #: behaviors this controller can execute; others become stop
    behaviors: frozenset[str] = frozenset()
    #: 4x4 robot_T_camera for depth -> robot-frame points (None: points stay in the camera frame)
    robot_T_camera: np.ndarray | None = None

    @abc.abstractmethod
    def connect(self) -> None: ...

    @abc.abstractmethod
    def get_observation(self) -> Observation: ...

    @abc.abstractmethod
    def send_command(self, action: TaskAction) -> None: ...

    @abc.abstractmethod
    def stop(self) -> None: ...

    @abc.abstractmethod
    def disconnect(self) -> None: ...

    def safety_stop(self) -> None:
        """The safety filter replaced the policy's command by a stop: halt the robot. The
        policy did not decide to stop, so an episode (the simulator's) does not end here."""
        self.send_command(TaskAction.stop())

    @property
    def done(self) -> bool:
        """True when the episode is over (simulated success/timeout); real robots: never."""
        return False

    def info(self) -> dict[str, Any]:
        return {}

    def __enter__(self) -> "Controller":
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        try:
            self.stop()
        finally:
            self.disconnect()


class Camera(abc.ABC):
    """An RGB-D source on the robot (RealSense on the Go2/G1, the twin in tests)."""

    @abc.abstractmethod
    def read(self) -> tuple[np.ndarray, np.ndarray | None, Any]:
        """(rgb uint8 [H,W,3], depth float32 [H,W] metres or None, CameraIntrinsics)."""

    def close(self) -> None:
        pass

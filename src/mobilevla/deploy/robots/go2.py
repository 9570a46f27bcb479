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

from ...types import TaskAction, VelocityLimits
from ..preprocess import camera_mount
from .base import Camera
from .unitree import SDKCallError, UnitreeController

GO2_SDK_LIMITS = VelocityLimits(vx=(-2.5, 3.8), vy=(-1.0, 1.0), omega=(-4.0, 4.0))
GO2_SAFE_LIMITS = VelocityLimits(vx=(-0.5, 1.0), vy=(-0.5, 0.5), omega=(-1.5, 1.5))
GO2_BEHAVIORS = frozenset({"locomotion", "stop", "stand", "sit", "crawl", "unload"})


class Go2Controller(UnitreeController):
    name = "go2"
    behaviors = GO2_BEHAVIORS
    state_topic = "rt/sportmodestate"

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
        # D435i on the Go2's head mount
        super().__init__(network_interface, domain_id, camera, twin_frames, limits, rpc_timeout_s, camera_mount(0.30, 0.0, 0.28))
        self.crawl_max_speed = crawl_max_speed
        self.unload_pitch_rad = unload_pitch_rad
        self.stand_on_connect = stand_on_connect
        self.client = None
        self._mode = "down"

    # ---------------------------------------------------------------- SDK calls
    def _call(self, name: str, *args) -> int:
        return self._invoke(self.client, name, *args)

    def _checked(self, name: str, *args) -> None:
        self._invoke_checked(self.client, "Go2 SportClient", name, *args)

    def _open_clients(self) -> None:
        from unitree_sdk2py.go2.sport.sport_client import SportClient

        self.client = self._open_client(SportClient)

    def _on_connect(self) -> None:
        if self.stand_on_connect:
            self._checked("StandUp")
            self._checked("BalanceStand")
            self._mode = "stand"

    def _connected(self) -> bool:
        return self.client is not None

    def _stop_move(self) -> None:
        self._call("StopMove")

    def _close_clients(self) -> None:
        self.client = None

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

    def info(self) -> dict:
        s = self.state.latest if self.state else None
        return {"mode": self._mode, "state_msgs": self.state.count if self.state else 0,
                "position": list(s.position) if s is not None else None}


__all__ = ["Go2Controller", "SDKCallError", "GO2_SDK_LIMITS", "GO2_SAFE_LIMITS", "GO2_BEHAVIORS"]

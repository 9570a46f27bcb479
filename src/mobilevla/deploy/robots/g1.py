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

from dataclasses import dataclass, field
from typing import Callable, Union

from ...types import TaskAction, VelocityLimits
from ..preprocess import camera_mount
from .base import Camera
from .unitree import UnitreeController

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


class G1Controller(UnitreeController):
    name = "g1"
    behaviors = G1_BEHAVIORS
    state_topic = "rt/odommodestate"
    none_is_success = True  # some LocoClient helpers return nothing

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
        # head camera, pitched down
        super().__init__(network_interface, domain_id, camera, twin_frames, limits, rpc_timeout_s, camera_mount(1.25, 0.5, 0.05))
        self.move_duration_s = move_duration_s
        self.routines = routines or ManipulationRoutines()
        self.start_on_connect = start_on_connect
        self.loco = None
        self.arm = None
        self._last_manip: str | None = None

    def _call(self, client, name: str, *args) -> int:
        return self._invoke(client, name, *args)

    def _checked(self, client, name: str, *args) -> None:
        self._invoke_checked(client, f"G1 {type(client).__name__}", name, *args)

    def _open_clients(self) -> None:
        from unitree_sdk2py.g1.arm.g1_arm_action_client import G1ArmActionClient
        from unitree_sdk2py.g1.loco.g1_loco_client import LocoClient

        self.loco = self._open_client(LocoClient)
        self.arm = self._open_client(G1ArmActionClient)

    def _on_connect(self) -> None:
        if self.start_on_connect:
            self._checked(self.loco, "SetFsmId", 200)  # Start: the locomotion controller

    def _connected(self) -> bool:
        return self.loco is not None

    def _stop_move(self) -> None:
        self._call(self.loco, "StopMove")

    def _close_clients(self) -> None:
        self.loco = self.arm = None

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


__all__ = ["G1Controller", "ManipulationRoutines", "G1_SAFE_LIMITS", "G1_BEHAVIORS"]

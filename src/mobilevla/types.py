"""Core types shared by every part of mobilevla.

Units are SI throughout: metres, seconds, radians. Frames are named explicitly:

* **world frame**: MuJoCo's world, z up (the simulator); R2R-CE files use y up, see
  ``mobilevla.tasks.vln`` for the conversion.
* **robot (body) frame**: x forward, y left, z up, origin at the base projected on the floor.
* **camera frame**: OpenCV convention, x right, y down, z forward (optical axis).

Only numpy and the standard library are imported here, so this module is cheap to import
from the robot-side runtime and the CLI.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any, Iterable, Sequence

import numpy as np

# The authors' default behavior vocabulary, in their order (reference.md section 2).
DEFAULT_BEHAVIORS: tuple[str, ...] = (
    "locomotion",
    "stop",
    "stand",
    "sit",
    "crawl",
    "unload",
    "reach",
    "grasp",
    "lift",
    "transport",
    "place",
)


class BehaviorVocab:
    """An ordered, immutable set of task-level behavior primitives (the paper's alpha).

    The index of a behavior is its class id for the decoder's softmax head, so the order is
    part of every dataset and checkpoint and is stored with them (``to_list`` / ``from_list``).
    """

    def __init__(self, behaviors: Iterable[str] = DEFAULT_BEHAVIORS):
        names = [str(b) for b in behaviors]
        if not names:
            raise ValueError("BehaviorVocab needs at least one behavior")
        for name in names:
            if not re.fullmatch(r"[a-z][a-z0-9_]*", name):
                raise ValueError(
                    f"behavior name {name!r} must be lower-case letters, digits and '_' "
                    "and start with a letter"
                )
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise ValueError(f"BehaviorVocab has duplicate behaviors: {dupes}")
        self._names: tuple[str, ...] = tuple(names)
        self._index = {n: i for i, n in enumerate(self._names)}

    @property
    def names(self) -> tuple[str, ...]:
        return self._names

    def __len__(self) -> int:
        return len(self._names)

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def __iter__(self):
        return iter(self._names)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, BehaviorVocab) and other._names == self._names

    def __hash__(self) -> int:
        return hash(self._names)

    def __repr__(self) -> str:
        return f"BehaviorVocab({list(self._names)})"

    def index(self, name: str) -> int:
        try:
            return self._index[name]
        except KeyError:
            raise KeyError(f"unknown behavior {name!r}; vocabulary: {list(self._names)}") from None

    def name(self, index: int) -> str:
        return self._names[index]

    def to_list(self) -> list[str]:
        return list(self._names)

    @classmethod
    def from_list(cls, names: Sequence[str]) -> "BehaviorVocab":
        return cls(names)


@dataclass(frozen=True)
class TaskAction:
    """The paper's task-level action ``(Vx, Vy, omega, alpha)``.

    vx: forward velocity in the robot frame, m/s.
    vy: leftward velocity in the robot frame, m/s.
    omega: yaw rate about the robot's z axis, rad/s (positive turns left).
    behavior: a behavior primitive from the ``BehaviorVocab``.
    """

    vx: float
    vy: float
    omega: float
    behavior: str = "locomotion"

    @property
    def velocity(self) -> tuple[float, float, float]:
        """``(vx, vy, omega)`` as stored in the authors' ``action.velocity`` field."""
        return (self.vx, self.vy, self.omega)

    def is_finite(self) -> bool:
        return all(math.isfinite(v) for v in self.velocity)

    def to_dict(self) -> dict[str, Any]:
        """The authors' action object: ``{"velocity": [vx, vy, w], "behavior": b}``."""
        return {"velocity": [float(v) for v in self.velocity], "behavior": self.behavior}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TaskAction":
        vel = d["velocity"]
        if len(vel) != 3:
            raise ValueError(f"action.velocity must have 3 numbers, got {len(vel)}")
        return cls(float(vel[0]), float(vel[1]), float(vel[2]), str(d.get("behavior", "locomotion")))

    @classmethod
    def stop(cls) -> "TaskAction":
        return cls(0.0, 0.0, 0.0, "stop")


@dataclass(frozen=True)
class VelocityLimits:
    """Symmetric or asymmetric bounds of one embodiment's task-level command (m/s, rad/s)."""

    vx: tuple[float, float]
    vy: tuple[float, float]
    omega: tuple[float, float]

    def contains(self, action: TaskAction, tol: float = 1e-6) -> bool:
        return (
            self.vx[0] - tol <= action.vx <= self.vx[1] + tol
            and self.vy[0] - tol <= action.vy <= self.vy[1] + tol
            and self.omega[0] - tol <= action.omega <= self.omega[1] + tol
        )

    def clamp(self, action: TaskAction) -> TaskAction:
        """Clamp each finite component into range; a non-finite component becomes 0."""

        def c(v: float, lo_hi: tuple[float, float]) -> float:
            if not math.isfinite(v):
                return 0.0
            return min(max(v, lo_hi[0]), lo_hi[1])

        return TaskAction(
            c(action.vx, self.vx), c(action.vy, self.vy), c(action.omega, self.omega), action.behavior
        )

    def to_dict(self) -> dict[str, list[float]]:
        return {"vx": list(self.vx), "vy": list(self.vy), "omega": list(self.omega)}


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics in pixels for an image of ``width`` x ``height``."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @classmethod
    def from_fov(cls, width: int, height: int, vfov_deg: float) -> "CameraIntrinsics":
        """Square pixels, principal point at the image centre, vertical field of view in degrees."""
        fy = 0.5 * height / math.tan(math.radians(vfov_deg) / 2.0)
        return cls(fx=fy, fy=fy, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, width=width, height=height)

    def matrix(self) -> np.ndarray:
        """The 3x3 K matrix, float64."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_dict(self) -> dict[str, float]:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width, "height": self.height}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "CameraIntrinsics":
        return cls(float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]), int(d["width"]), int(d["height"]))


@dataclass(frozen=True)
class Pose2D:
    """Planar pose of the robot base in the world frame: x, y in metres, yaw in radians."""

    x: float
    y: float
    yaw: float

    def to_list(self) -> list[float]:
        return [self.x, self.y, self.yaw]


@dataclass
class Observation:
    """One multimodal observation ``s_t`` as the policy receives it.

    rgb:    uint8   [T, H, W, 3]  the current frame last; T >= 1 frames of history.
    depth:  float32 [T, H, W]     metres; 0 marks an invalid pixel (out of the sensor's range).
    points: float32 [N, 3 + C]    xyz in the frame named by ``points_frame`` (metres), then C
                                  extra channels (e.g. rgb in 0..1).
    intrinsics: the camera's pinhole model, needed to turn depth into points.
    pose:   the robot's planar pose (odometry) when known.
    """

    rgb: np.ndarray
    depth: np.ndarray | None = None
    points: np.ndarray | None = None
    intrinsics: CameraIntrinsics | None = None
    pose: Pose2D | None = None
    points_frame: str = "robot"
    timestamp: float = 0.0
    extras: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        rgb = self.rgb
        if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 4 or rgb.shape[-1] != 3:
            raise ValueError(
                f"Observation.rgb must be uint8 [T,H,W,3], got {getattr(rgb, 'dtype', type(rgb))} "
                f"{getattr(rgb, 'shape', None)}"
            )
        if self.depth is not None:
            d = self.depth
            if d.dtype != np.float32 or d.ndim != 3:
                raise ValueError(f"Observation.depth must be float32 [T,H,W] metres, got {d.dtype} {d.shape}")
            if d.shape != rgb.shape[:3]:
                raise ValueError(f"Observation.depth shape {d.shape} does not match rgb {rgb.shape[:3]}")
        if self.points is not None:
            p = self.points
            if p.dtype != np.float32 or p.ndim != 2 or p.shape[1] < 3:
                raise ValueError(f"Observation.points must be float32 [N,3+C], got {p.dtype} {p.shape}")
        if self.points_frame not in ("robot", "camera", "world"):
            raise ValueError(f"Observation.points_frame must be robot|camera|world, got {self.points_frame!r}")


# --------------------------------------------------------------------------------------
# Discrete navigation commands (earlier MobileVLA-R1 / VLN-CE style).
# --------------------------------------------------------------------------------------

NAV_STOP, NAV_FORWARD, NAV_LEFT, NAV_RIGHT = "stop", "forward", "left", "right"
# VLN-CE's discrete action ids (R2R-CE): STOP 0, MOVE_FORWARD 1, TURN_LEFT 2, TURN_RIGHT 3.
VLNCE_ACTION_IDS = {NAV_STOP: 0, NAV_FORWARD: 1, NAV_LEFT: 2, NAV_RIGHT: 3}

_NAV_RE = re.compile(
    r"^\s*(?:"
    r"(?P<stop>stop)"
    r"|move\s+forward\s+(?P<cm>\d+(?:\.\d+)?)\s*(?:cm|centimet(?:er|re)s?)"
    r"|turn\s+(?P<dir>left|right)\s+(?P<deg>\d+(?:\.\d+)?)\s*(?:degrees?|deg|°)"
    r")\s*\.?\s*$",
    re.IGNORECASE,
)


@dataclass(frozen=True)
class NavCommand:
    """A discrete navigation command: ``move forward N cm``, ``turn left|right N degrees``, ``stop``.

    kind: one of ``stop``, ``forward``, ``left``, ``right``.
    amount: centimetres for ``forward``, degrees for turns, 0 for ``stop``.
    """

    kind: str
    amount: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in (NAV_STOP, NAV_FORWARD, NAV_LEFT, NAV_RIGHT):
            raise ValueError(f"NavCommand.kind must be stop|forward|left|right, got {self.kind!r}")
        if not math.isfinite(self.amount) or self.amount < 0:
            raise ValueError(f"NavCommand.amount must be a finite non-negative number, got {self.amount!r}")

    def text(self) -> str:
        if self.kind == NAV_STOP:
            return "stop"
        if self.kind == NAV_FORWARD:
            return f"move forward {_fmt_num(self.amount)} cm"
        return f"turn {self.kind} {_fmt_num(self.amount)} degrees"

    @classmethod
    def parse(cls, text: str) -> "NavCommand":
        """Parse the strict nav grammar; raises ``ValueError`` naming the text when it does not match."""
        m = _NAV_RE.match(text)
        if m is None:
            raise ValueError(
                f"not a navigation command: {text!r} (expected 'move forward N cm', "
                "'turn left N degrees', 'turn right N degrees' or 'stop')"
            )
        if m.group("stop"):
            return cls(NAV_STOP)
        if m.group("cm") is not None:
            return cls(NAV_FORWARD, float(m.group("cm")))
        return cls(m.group("dir").lower(), float(m.group("deg")))

    def to_vlnce_steps(self, forward_m: float = 0.25, turn_deg: float = 15.0) -> list[int]:
        """Map to VLN-CE primitive ids by rounding to ``forward_m`` / ``turn_deg`` units.

        A command that rounds to zero units yields no primitive (an empty list), except
        ``stop`` which is always ``[0]``.
        """
        if self.kind == NAV_STOP:
            return [VLNCE_ACTION_IDS[NAV_STOP]]
        if self.kind == NAV_FORWARD:
            n = int(round(self.amount / 100.0 / forward_m))
        else:
            n = int(round(self.amount / turn_deg))
        return [VLNCE_ACTION_IDS[self.kind]] * max(n, 0)


@dataclass
class PolicyOutput:
    """What a policy returns for one decision (``MobileVLAPolicy.act`` and the policy server).

    reasoning: the text inside ``<think>``; answer: the text inside ``<answer>``; raw: the whole
    generated text. action: the executed ``TaskAction`` (from the learned decoder or, with the
    parsing interface, from the answer text). behavior_probs: softmax over the vocabulary (empty
    with the parsing interface). timing_ms: named stages (e.g. prefill, generate, decode) in ms.
    """

    reasoning: str
    answer: str
    action: TaskAction
    raw: str = ""
    behavior_probs: dict[str, float] = field(default_factory=dict)
    timing_ms: dict[str, float] = field(default_factory=dict)
    well_formed: bool = True
    # the model said stop and the step taken instead awaits its confirmation (history.StopConfirmation)
    deferred_stop: bool = False
    # the model turned on the spot against the turn already under way, and the turn went on
    # (history.TurnCommitment)
    committed_turn: bool = False


def executed_nav_command(before, after, behavior: str = "locomotion", forward_m: float = 0.25, turn_deg: float = 15.0) -> NavCommand:
    """The strict-grammar command describing the motion from pose ``before`` to ``after`` (one
    control period): ``move forward N cm`` with N the forward displacement along the start
    heading rounded to 5 cm, or ``turn left|right N degrees`` with N the yaw change rounded to 5
    degrees, whichever is the larger fraction of a VLN-CE primitive; ``stop`` when the stop
    behavior ran or the robot did not move. The simulator expert labels its steps with it, and
    a policy's history must be written the same way (``eval.model_policy``, ``deploy.runtime``)."""
    if behavior == "stop":
        return NavCommand("stop")
    fwd = math.cos(before.yaw) * (after.x - before.x) + math.sin(before.yaw) * (after.y - before.y)
    dyaw = math.degrees(math.remainder(after.yaw - before.yaw, 2 * math.pi))
    cm = 5 * round(max(fwd, 0.0) * 100.0 / 5)
    deg = 5 * round(abs(dyaw) / 5)
    turn = NavCommand("left" if dyaw > 0 else "right", float(deg))
    move = NavCommand("forward", float(cm))
    first, second = (move, turn) if max(fwd, 0.0) / forward_m >= abs(dyaw) / turn_deg else (turn, move)
    for c in (first, second):
        if c.amount > 0:
            return c
    return NavCommand("stop")


def _fmt_num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else f"{x:g}"


__all__ = [
    "DEFAULT_BEHAVIORS",
    "BehaviorVocab",
    "TaskAction",
    "VelocityLimits",
    "CameraIntrinsics",
    "Pose2D",
    "Observation",
    "NavCommand",
    "PolicyOutput",
    "NAV_STOP",
    "NAV_FORWARD",
    "NAV_LEFT",
    "NAV_RIGHT",
    "VLNCE_ACTION_IDS",
    "executed_nav_command",
]

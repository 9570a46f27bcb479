"""Recorded trajectories: the contract between the simulator's expert (or an importer of real
data) and the data engine.

A trajectory is a folder::

    <dir>/trajectory.json        metadata + one label per step (this module's dataclasses)
    <dir>/rgb/0000.png ...       uint8 [H, W, 3] ego frames, one per step (step 0 = after reset)
    <dir>/depth/0000.npy ...     float32 [H, W] metres, 0 = invalid
    <dir>/points/0000.npy ...    float32 [N, 3 + C] robot frame

Steps are labelled by whoever recorded them (the expert knows the scene): the action taken,
the discrete nav action, objects in view with bearing and distance, progress along the path.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from .types import Pose2D, TaskAction

TRAJECTORY_FILE = "trajectory.json"
TRAJECTORY_VERSION = 1


@dataclass
class ObjectInView:
    object_id: str
    category: str  # e.g. "chair"
    color: str  # colour name, e.g. "red"
    room: str  # room type the object is in, e.g. "kitchen"
    bearing_rad: float  # angle in the robot frame, + is to the left
    distance_m: float


@dataclass
class StepLabel:
    step_index: int
    pose: Pose2D  # pose when the observation was taken (before the action)
    action: TaskAction  # the task-level command the expert executed at this step
    nav_action: str | None = None  # strict nav grammar, e.g. "turn left 15 degrees"; sim expert: the motion executed in this step (sim.expert.executed_nav_command)
    objects_in_view: list[ObjectInView] = field(default_factory=list)
    progress: float = 0.0  # fraction of the reference path covered, 0..1
    distance_to_goal_m: float = 0.0  # geodesic
    next_turn: str | None = None  # "left" | "right" | None, the next turn along the path
    next_turn_distance_m: float | None = None
    obstacle_ahead_m: float | None = None  # free distance straight ahead
    room: str | None = None  # room the robot is in
    skill: dict[str, Any] | None = None  # e.g. {"name": "grasp", "ok": true, "reason": ""}
    # DART-style injected noise (sim.expert.Perturbation): ``action`` / ``nav_action`` are the
    # random command that was executed, not the expert's choice. The step appears in the
    # histories of later steps but is never a training target.
    perturbed: bool = False
    # policy rollouts (eval.rollouts): the command the policy executed at this step when it was
    # not ``action`` (the expert's label there); later steps' histories show it, as the policy's
    # own history does when it runs
    executed: TaskAction | None = None


@dataclass
class Trajectory:
    episode_id: str
    split: str  # train | val_seen | val_unseen | test (only train may be annotated)
    embodiment: str  # go2 | g1
    instruction: str
    scene_id: str
    suite: str  # r2r | rxr | quard | g1 | custom
    steps: list[StepLabel]
    success: bool = False
    goal_description: str = ""
    source: str = "sim-expert"
    extras: dict[str, Any] = field(default_factory=dict)
    version: int = TRAJECTORY_VERSION

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for s in d["steps"]:  # ``executed`` only where a policy's command ran (the expert's files stay as they were)
            if s.get("executed") is None:
                s.pop("executed", None)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Trajectory":
        d = dict(d)
        if d.get("version", 1) > TRAJECTORY_VERSION:
            raise ValueError(f"trajectory version {d['version']} is newer than this mobilevla ({TRAJECTORY_VERSION})")
        return cls(steps=[step_label_from_dict(s) for s in d.pop("steps")], **d)

    def save(self, folder: str | os.PathLike) -> Path:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        tmp = folder / f".{TRAJECTORY_FILE}.tmp"
        tmp.write_text(json.dumps(self.to_dict(), allow_nan=False), encoding="utf-8")
        os.replace(tmp, folder / TRAJECTORY_FILE)
        return folder

    @classmethod
    def load(cls, folder: str | os.PathLike) -> "Trajectory":
        p = Path(folder) / TRAJECTORY_FILE
        try:
            return cls.from_dict(json.loads(p.read_text(encoding="utf-8")))
        except (KeyError, TypeError) as e:
            raise ValueError(f"{p}: not a valid trajectory: {e}") from None


def step_label_from_dict(d: dict[str, Any]) -> StepLabel:
    """A ``StepLabel`` from its ``asdict`` form (a trajectory's step, or a stop view in ``extras``)."""
    s = dict(d)
    s["pose"] = Pose2D(**s["pose"])
    s["action"] = TaskAction(**s["action"])
    if s.get("executed") is not None:
        s["executed"] = TaskAction(**s["executed"])
    s["objects_in_view"] = [ObjectInView(**o) for o in s.get("objects_in_view", [])]
    return StepLabel(**s)


def frame_paths(step_index: int) -> dict[str, str]:
    """Relative paths of one step's observation files inside a trajectory folder."""
    return {
        "rgb": f"rgb/{step_index:04d}.png",
        "depth": f"depth/{step_index:04d}.npy",
        "point": f"points/{step_index:04d}.npy",
    }

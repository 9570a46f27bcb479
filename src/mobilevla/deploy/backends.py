"""Policies the server can serve.

* ``MobileVLABackend``: a ``mobilevla.model.MobileVLAPolicy`` checkpoint (``serve --checkpoint``).
* ``ScriptedBackend``: a fixed sequence of task-level commands, no model (``serve --scripted``),
  for robot bring-up: check the network, the safety limits and the controller with commands
  you know before a model drives the robot.

``infer_batch`` takes each row's robot (the request's ``robot`` field, ``docs/protocol.md``):
the model chooses among that embodiment's behaviors; the scripted commands are sent as
written (the robot's safety filter stops a behavior it lacks).
"""

from __future__ import annotations

import itertools
import threading
import time
from typing import Any, Sequence

from ..types import DEFAULT_BEHAVIORS, Observation, PolicyOutput, TaskAction
from .limits import MAX_HISTORY_ENTRIES, MAX_INSTRUCTION_CHARS, truncate_request


def observation_spec(rgb_frames: int | None, image_size: int | None, num_points: int | None, point_channels: int = 3,
                     depth: bool = True, points: bool = True, frame_stride: int = 1) -> dict[str, Any]:
    spec: dict[str, Any] = {"rgb": {"dtype": "uint8", "shape": [rgb_frames, image_size, image_size, 3], "required": True}}
    if frame_stride != 1:  # the frames are this many decisions apart (history.frame_steps)
        spec["rgb"]["frame_stride"] = int(frame_stride)
    if depth:
        spec["depth"] = {"dtype": "float32", "shape": [rgb_frames, image_size, image_size], "required": False}
    if points:
        spec["points"] = {"dtype": "float32", "shape": [num_points, point_channels], "required": False}
    return spec


class ScriptedBackend:
    """Answers every request with the next command of ``script`` (cycled)."""

    def __init__(self, script: Sequence[TaskAction], behaviors: Sequence[str] = DEFAULT_BEHAVIORS,
                 image_size: int = 64, rgb_frames: int = 1, num_points: int = 256, delay_s: float = 0.0,
                 limits: dict | None = None):
        if not script:
            raise ValueError("ScriptedBackend needs at least one command")
        self._cycle = itertools.cycle(list(script))
        self._lock = threading.Lock()
        self.behaviors = list(behaviors)
        self.image_size, self.rgb_frames, self.num_points = image_size, rgb_frames, num_points
        self.delay_s = delay_s
        self.limits = limits or {"vx": [-1.0, 1.5], "vy": [-0.6, 0.6], "omega": [-2.0, 2.0]}
        self.calls: list[int] = []  # batch sizes seen

    @classmethod
    def parse(cls, text: str, **kw) -> "ScriptedBackend":
        """``"0.3,0,0.1,locomotion;0,0,0,stop"``: commands separated by ';'."""
        cmds = []
        for part in text.split(";"):
            f = [x.strip() for x in part.split(",")]
            if len(f) not in (3, 4):
                raise ValueError(f"scripted command {part!r} must be 'vx,vy,omega[,behavior]'")
            cmds.append(TaskAction(float(f[0]), float(f[1]), float(f[2]), f[3] if len(f) == 4 else "locomotion"))
        return cls(cmds, **kw)

    def metadata(self) -> dict[str, Any]:
        return {
            "model_id": "scripted",
            "behaviors": self.behaviors,
            "action_limits": self.limits,
            "observation_spec": observation_spec(self.rgb_frames, self.image_size, self.num_points),
        }

    def infer_batch(self, observations: Sequence[Observation], instructions: Sequence[str], histories,
                    robots: Sequence[str | None] | None = None) -> list[PolicyOutput]:
        self.calls.append(len(observations))
        if self.delay_s:
            time.sleep(self.delay_s)
        out = []
        for _ in observations:
            with self._lock:
                a = next(self._cycle)
            out.append(PolicyOutput(reasoning="scripted", answer=a.behavior, action=a, timing_ms={"decode": 0.0}))
        return out


class MobileVLABackend:
    """Serves a ``MobileVLAPolicy`` with one ``act_batch`` call per batch."""

    def __init__(self, policy: Any, model_id: str = "mobilevla", control_rate_hz: float = 4.0,
                 max_instruction_chars: int = MAX_INSTRUCTION_CHARS, max_history_entries: int = MAX_HISTORY_ENTRIES,
                 robot: str | None = None):
        self.policy = policy
        # the embodiment the policy was trained for (its action limits go in the metadata);
        # None: the policy's own config's sim.robot, if it has one. It does not restrict the
        # behaviors: a request that names no robot chooses among all of them
        self.robot = robot
        self.model_id = model_id
        self.control_rate_hz = control_rate_hz
        self.max_instruction_chars = max_instruction_chars
        self.max_history_entries = max_history_entries

    @classmethod
    def from_checkpoint(cls, path: str, device: str | None = None, **kw) -> "MobileVLABackend":
        from ..model.policy import MobileVLAPolicy

        import os

        from ..model.checkpoint import saved_config
        from ..sim.config import SimConfig

        policy = MobileVLAPolicy.from_pretrained(path, map_location=device or "cpu")
        if getattr(policy.cfg.model, "perception", "sensors") != "sensors":
            raise ValueError(f"{path}: model.perception={policy.cfg.model.perception} reads the simulator's object list, "
                             "which no robot provides; serve a checkpoint trained on sensors")
        # the training run's record in the checkpoint names the robot; the default one otherwise
        kw.setdefault("robot", (saved_config(path).get("sim") or {}).get("robot", SimConfig().robot))
        return cls(policy, model_id=kw.pop("model_id", os.path.basename(os.path.normpath(str(path)))), **kw)

    def _model_cfg(self):
        p = self.policy
        for name in ("model_config", "cfg", "config"):
            c = getattr(p, name, None)
            if c is None:
                continue
            if hasattr(c, "image_size"):
                return c
            if hasattr(c, "model") and hasattr(c.model, "image_size"):
                return c.model
        return None

    def _behaviors(self) -> list[str]:
        v = getattr(self.policy, "vocab", None) or getattr(self.policy, "behavior_vocab", None)
        if v is not None:
            return list(v.names) if hasattr(v, "names") else list(v)
        return list(DEFAULT_BEHAVIORS)

    def metadata(self) -> dict[str, Any]:
        c = self._model_cfg()
        spec = observation_spec(
            getattr(c, "rgb_frames", None), getattr(c, "image_size", None), getattr(c, "num_points", None),
            getattr(c, "point_channels", 3), frame_stride=int(getattr(c, "rgb_frame_stride", 1) or 1),
        )
        limits = None
        robot = self.robot or getattr(getattr(getattr(self.policy, "cfg", None), "sim", None), "robot", None)
        if robot is not None:  # the embodiment the checkpoint was trained for
            from ..sim.robots import get_robot

            limits = get_robot(robot).limits.to_dict()
        return {
            "model_id": self.model_id,
            "behaviors": self._behaviors(),
            "action_limits": limits,
            "observation_spec": spec,
            "control_rate_hz": self.control_rate_hz,
            # the checkpoint's stop rule, applied by the robot runtime (history.StopConfirmation)
            "stop_confirmations": int(getattr(c, "stop_confirmations", 0) or 0),
            # and its turn rule (history.TurnCommitment)
            "turn_commitment": bool(getattr(c, "turn_commitment", False)),
        }

    def infer_batch(self, observations: Sequence[Observation], instructions: Sequence[str], histories,
                    robots: Sequence[str | None] | None = None) -> list[PolicyOutput]:
        """One ``act_batch`` call; ``robots``: each row's embodiment, whose behaviors alone the
        policy may choose (``MobileVLAPolicy.behavior_mask``); None or a None row: all of them."""
        import torch

        # bounded before tokenising: the head of each instruction, the newest history entries
        bounded = [truncate_request(i, h, self.max_instruction_chars, self.max_history_entries)
                   for i, h in zip(instructions, histories)]
        instructions, histories = [b[0] for b in bounded], [b[1] for b in bounded]
        with torch.inference_mode():
            if hasattr(self.policy, "act_batch"):
                return list(self.policy.act_batch(list(observations), list(instructions), list(histories),
                                                  embodiments=list(robots) if robots is not None else None))
            rows = robots if robots is not None else [None] * len(observations)
            return [self.policy.act(o, i, h, embodiment=r) for o, i, h, r in zip(observations, instructions, histories, rows)]

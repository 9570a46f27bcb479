"""A policy's prompt history, built in one place for the data engine, evaluation and deployment.

A history entry is one state-action pair as the training records hold it::

    {"step": k, "pose": [x, y, yaw], "action": {"velocity": [vx, vy, omega], "behavior": b},
     "nav_action": "move forward 25 cm", "part": "turn left at the black counter."}

(velocities and pose rounded to 2 decimals). ``nav_action`` is the motion the step produced,
measured from the poses before and after it (``types.executed_nav_command``), which is how the
simulator expert labels its steps; before that is known, ``nav_text`` gives the command the
action amounts to. The data engine builds entries from a recorded trajectory
(``trajectory_history``), the evaluation's checkpoint policy and the robot runtime from what
the robot executed (``history_entry``), so the model sees the same history in training and
closed loop.

``part`` (optional) is the instruction's sentence that was being carried out at that step, as
the step's rationale names it ("Now: turn left at the black counter."): in the data engine the
route's (``tasks.instructions.current_part``), in closed loop the policy's own
(``reasoning_part``). Only ``model.history_format=nav_step_part`` shows it in the prompt.
"""

from __future__ import annotations

import math
import re
from collections import deque
from typing import Any, Sequence

from .types import Pose2D, TaskAction, executed_nav_command


def _r(x: float, n: int = 2) -> float:
    return round(float(x), n) + 0.0


PART_PREFIX = "Now: "  # a step rationale's opening, before the instruction's sentence being carried out
_PART_RE = re.compile(r"^\s*(?:<think>\s*)?" + re.escape(PART_PREFIX) + r"([^.]+\.)")


def part_phrase(sentence: str) -> str:
    """An instruction sentence as a rationale and the history name it: its first letter lower case
    ("Turn left at the black counter." -> "turn left at the black counter.")."""
    s = str(sentence).strip()
    return s[:1].lower() + s[1:]


def reasoning_part(reasoning: str | None) -> str | None:
    """The instruction's sentence a step rationale (or a completion that opens with
    ``<think>``) says is being carried out, its opening ``"Now: <sentence>."``; None when it does
    not open so."""
    m = _PART_RE.match(reasoning or "")
    return m.group(1).strip() if m else None


def history_entry(step: int, pose: Sequence[float], action: TaskAction, nav_action: str | None = None,
                  part: str | None = None) -> dict[str, Any]:
    """One state-action pair as the data engine writes it into a step sample's ``history``
    (``part``: the instruction's sentence being carried out at that step, if known)."""
    d = action.to_dict()
    d["velocity"] = [_r(v) for v in d["velocity"]]
    h: dict[str, Any] = {"step": int(step), "pose": [_r(v) for v in pose], "action": d}
    if nav_action:
        h["nav_action"] = nav_action
    if part:
        h["part"] = str(part)
    return h


def trajectory_history(steps: Sequence[Any], i: int, n: int, part_of: Any = None) -> list[dict[str, Any]]:
    """The ``n`` entries before step ``i`` of a trajectory's ``StepLabel`` list, each with the
    command executed at its step (``executed`` where a policy's command ran instead of the
    labelled one); ``part_of(label)`` (optional) names each entry's ``part``."""
    return [history_entry(s.step_index, s.pose.to_list(), s.action if s.executed is None else s.executed,
                          s.nav_action, part_of(s) if part_of else None)
            for s in steps[max(0, i - n):i]]


def nav_text(action: TaskAction, control_period_s: float = 0.25, turn_step_deg: float = 15.0) -> str | None:
    """The discrete VLN-CE command nearest to an executed action, in the strict nav grammar
    (the expert labels its steps with the command it would issue; a policy's own steps get
    the command its action amounts to): stop, a turn in place, or a forward step."""
    if action.behavior == "stop":
        return "stop"
    if action.behavior != "locomotion":
        return None
    vx, _, w = action.velocity
    if abs(w) * control_period_s > math.radians(turn_step_deg) / 2 and vx < 0.3:
        return f"turn {'left' if w > 0 else 'right'} {turn_step_deg:g} degrees"
    if vx > 0.05:
        return "move forward 25 cm"
    return None


def known_pose(observation: Any, info: dict[str, Any] | None = None) -> Pose2D | None:
    """The robot's pose from the runner's ``info["pose"]`` or the observation, if either has one."""
    p = info.get("pose") if isinstance(info, dict) else None
    p = p if p is not None else getattr(observation, "pose", None)
    if p is None:
        return None
    if isinstance(p, Pose2D):
        return p
    v = [float(x) for x in (p.to_list() if hasattr(p, "to_list") else p)][:3]
    return Pose2D(*v) if len(v) == 3 and all(math.isfinite(x) for x in v) else None


def pose_list(observation: Any, info: dict[str, Any] | None = None) -> list[float]:
    """``known_pose`` as ``[x, y, yaw]``; zeros when there is none."""
    p = known_pose(observation, info)
    return [0.0, 0.0, 0.0] if p is None else p.to_list()


def prompt_history(history: list[dict[str, Any]], before: Pose2D | None, pose: Pose2D | None, n: int,
                   forward_step_m: float = 0.25, turn_step_deg: float = 15.0) -> list[dict[str, Any]] | None:
    """The last ``n`` entries of a policy's own history for its next prompt (None when empty).
    The last entry's ``nav_action`` becomes the motion its step produced, from pose ``before``
    to ``pose`` (``types.executed_nav_command``, as the expert's labels are); with a pose
    unknown, the command its action amounts to stays."""
    if history and before is not None and pose is not None:
        h = history[-1]
        h["nav_action"] = executed_nav_command(before, pose, h["action"]["behavior"], forward_step_m, turn_step_deg).text()
    return (history[-n:] if n > 0 else None) or None


def check_stop_confirmations(value: Any, field: str = "stop_confirmations") -> int:
    """``value`` as a count of confirmations (an int >= 0); anything else is a ValueError naming ``field``."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"{field} must be an integer >= 0 (0: every stop is obeyed at once), got {value!r}")
    return value


class StopConfirmation:
    """A policy's stop obeyed only when it persists: the first ``confirmations`` stops of a run of
    consecutive stop decisions become one forward step each (``forward_step_m`` in one control
    period, the VLN-CE forward action), and the next stop in the run is obeyed. Any other
    decision ends the run. 0 confirmations: every stop is obeyed at once.

    The evaluation's checkpoint policy and the robot runtime apply it to each decision before it
    is executed and written into the history, so the prompt history shows the step taken::

        rule = StopConfirmation(1)
        rule.reset()                 # at the start of an episode
        action = rule(model_action)  # per decision
    """

    def __init__(self, confirmations: int = 0, forward_step_m: float = 0.25, control_period_s: float = 0.25):
        self.confirmations = check_stop_confirmations(confirmations)
        if not (forward_step_m > 0 and control_period_s > 0):
            raise ValueError(f"forward_step_m and control_period_s must be > 0, got {forward_step_m}, {control_period_s}")
        self.step = TaskAction(float(forward_step_m) / float(control_period_s), 0.0, 0.0, "locomotion")
        self.pending = 0  # stops replaced by a step in the current run of stop decisions

    def reset(self) -> None:
        self.pending = 0

    def __call__(self, action: TaskAction) -> TaskAction:
        if action.behavior != "stop":
            self.pending = 0
            return action
        if self.pending < self.confirmations:
            self.pending += 1
            return self.step
        return action


def check_turn_commitment(value: Any, field: str = "turn_commitment") -> bool:
    """``value`` as the turn rule's switch (a bool); anything else is a ValueError naming ``field``."""
    if not isinstance(value, bool):
        raise ValueError(f"{field} must be true or false, got {value!r}")
    return value


class TurnCommitment:
    """A turn on the spot keeps its direction: once the policy turns on the spot one way (a
    locomotion command with ``|vx|`` and ``|vy|`` under ``spin_speed_mps`` and ``|omega|`` at least
    ``turn_rate_rad_s``), a decision to turn on the spot the other way is executed as the same
    turn rate in the direction already taken. Any other decision (a step, a turn while walking,
    a stop) ends the commitment, and so does a full turn (``max_turn_rad`` turned on the spot in
    one direction), after which the next turn on the spot chooses again. Off (``enabled=False``):
    every decision is executed as given.

    It targets the policy that, blocked, turns right, right, left, left, ... without leaving the
    spot; the simulator's expert never turns back on the spot. The evaluation's checkpoint policy
    and the robot runtime apply it to each decision (after ``StopConfirmation``) before it is
    executed and written into the history::

        rule = TurnCommitment(True)
        rule.reset()                 # at the start of an episode
        action = rule(model_action)  # per decision
    """

    def __init__(self, enabled: bool = False, control_period_s: float = 0.25, max_turn_rad: float = 2 * math.pi,
                 spin_speed_mps: float = 0.1, turn_rate_rad_s: float = 0.3):
        self.enabled = check_turn_commitment(enabled, "TurnCommitment.enabled")
        if not (control_period_s > 0 and max_turn_rad > 0 and spin_speed_mps > 0 and turn_rate_rad_s > 0):
            raise ValueError("control_period_s, max_turn_rad, spin_speed_mps and turn_rate_rad_s must be > 0, got "
                             f"{control_period_s}, {max_turn_rad}, {spin_speed_mps}, {turn_rate_rad_s}")
        self.control_period_s = float(control_period_s)
        self.max_turn_rad = float(max_turn_rad)
        self.spin_speed_mps = float(spin_speed_mps)
        self.turn_rate_rad_s = float(turn_rate_rad_s)
        self.sign = 0  # the committed direction (+1 left, -1 right; 0: none)
        self.turned_rad = 0.0  # turned on the spot since the commitment began

    def reset(self) -> None:
        self.sign, self.turned_rad = 0, 0.0

    def turns_on_the_spot(self, action: TaskAction) -> bool:
        return (action.behavior == "locomotion" and abs(action.vx) < self.spin_speed_mps
                and abs(action.vy) < self.spin_speed_mps and abs(action.omega) >= self.turn_rate_rad_s)

    def __call__(self, action: TaskAction) -> TaskAction:
        if not self.enabled:
            return action
        if not self.turns_on_the_spot(action):
            self.reset()
            return action
        side = 1 if action.omega > 0 else -1
        if self.sign == 0 or self.turned_rad >= self.max_turn_rad:
            self.sign, self.turned_rad = side, 0.0
        self.turned_rad += abs(action.omega) * self.control_period_s
        if side == self.sign:
            return action
        return TaskAction(action.vx, action.vy, -action.omega, action.behavior)


def frame_steps(step: int, frames: int, stride: int = 1) -> list[int]:
    """The steps (0: the episode's first) whose RGB frames the policy sees at ``step``: ``frames``
    of them, ``stride`` steps apart, the current one last; the episode's first frame stands in for
    those before it. The data engine picks these steps from a recorded trajectory, the evaluation,
    closed-loop training and the robot runtime keep them with a ``FrameHistory``."""
    check_frame_stride(stride)
    return [max(0, step - k * stride) for k in range(frames - 1, -1, -1)]


def check_frame_stride(value: Any, field: str = "rgb_frame_stride") -> int:
    """``value`` as a frame stride (an int >= 1); anything else is a ValueError naming ``field``."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{field} must be an integer >= 1 (1: consecutive steps), got {value!r}")
    return value


class FrameHistory:
    """The frames a policy sees, kept as an episode runs (``frame_steps``)::

        frames = FrameHistory(2, stride=4)
        frames.reset()             # at the start of an episode
        frames.push(rgb)           # each step's newest frame
        frames.selected()          # [frame of step t - 4 (or the first), frame of step t]
    """

    def __init__(self, frames: int, stride: int = 1):
        if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
            raise ValueError(f"frames must be an integer >= 1, got {frames!r}")
        self.frames = frames
        self.stride = check_frame_stride(stride)
        self.buffer: deque = deque(maxlen=(frames - 1) * self.stride + 1)

    def reset(self) -> None:
        self.buffer.clear()

    def __len__(self) -> int:
        return len(self.buffer)

    def push(self, frame: Any) -> None:
        self.buffer.append(frame)

    def selected(self) -> list[Any]:
        """``frames`` frames, oldest first (empty before the first push). While the buffer is not
        full it still holds the episode's first frame, which stands in for the steps before it."""
        n = len(self.buffer)
        if n == 0:
            return []
        return [self.buffer[max(0, n - 1 - k * self.stride)] for k in range(self.frames - 1, -1, -1)]


__all__ = ["PART_PREFIX", "part_phrase", "reasoning_part", "history_entry", "trajectory_history", "nav_text", "known_pose", "pose_list", "prompt_history",
           "StopConfirmation", "check_stop_confirmations", "TurnCommitment", "check_turn_commitment",
           "frame_steps", "check_frame_stride", "FrameHistory"]

"""The deterministic parsing interface (the paper's baseline): answer text -> ``TaskAction``.

Order of attempts, first success wins:

1. strict step payload ``{"velocity":[vx,vy,w],"behavior":"..."}`` (``schema.parse_step_answer``);
2. strict navigation grammar: ``move forward N cm`` -> ``vx = N / 100 / nav_period_s`` m/s;
   ``turn left|right N degrees`` -> ``omega = +-radians(N) / nav_period_s`` rad/s (left is
   positive, the robot frame's z up); ``stop`` -> ``TaskAction.stop()``. The command is read as
   "do this over one control period" (default 1 s, how long a Unitree ``Move`` is held);
3. lenient: text with the tags is cut to its ``<answer>`` part (even without ``</answer>``);
   the first ``{...}`` object holding a ``velocity`` of 3 finite numbers (a missing behavior is
   ``locomotion``; an unknown one fails); a nav command found inside longer text.

Anything else is a failure, reported with the reason, and the action is ``stop`` (safe).
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass

from ..schema import FormatError, parse_step_answer
from ..types import BehaviorVocab, NavCommand, TaskAction

_OBJ = re.compile(r"\{[^{}]*\}")
_NAV_IN = re.compile(
    r"(move\s+forward\s+\d+(?:\.\d+)?\s*(?:cm|centimet(?:er|re)s?)|turn\s+(?:left|right)\s+\d+(?:\.\d+)?\s*(?:degrees?|deg|°)|\bstop\b)",
    re.IGNORECASE,
)


@dataclass(frozen=True)
class ParsedAction:
    action: TaskAction
    ok: bool
    kind: str  # step | nav | step_lenient | nav_lenient | failed
    error: str = ""


def nav_to_action(cmd: NavCommand, nav_period_s: float = 1.0) -> TaskAction:
    if nav_period_s <= 0:
        raise ValueError(f"nav_period_s must be > 0, got {nav_period_s}")
    if cmd.kind == "stop":
        return TaskAction.stop()
    if cmd.kind == "forward":
        return TaskAction(cmd.amount / 100.0 / nav_period_s, 0.0, 0.0, "locomotion")
    sign = 1.0 if cmd.kind == "left" else -1.0
    return TaskAction(0.0, 0.0, sign * math.radians(cmd.amount) / nav_period_s, "locomotion")


def _answer_part(text: str) -> str:
    if "<answer>" in text:
        text = text.split("<answer>", 1)[1]
        text = text.split("</answer>", 1)[0]
    return text.strip()


def parse_action(answer: str, vocab: BehaviorVocab | None = None, nav_period_s: float = 1.0) -> ParsedAction:
    """Answer text (or a whole structured output) -> ``ParsedAction``; never raises on text."""
    vocab = vocab or BehaviorVocab()
    if not isinstance(answer, str):
        return ParsedAction(TaskAction.stop(), False, "failed", f"answer must be a string, got {type(answer).__name__}")
    text = answer.strip()
    try:
        return ParsedAction(parse_step_answer(text, vocab), True, "step")
    except FormatError as e:
        step_err = str(e)
    try:
        return ParsedAction(nav_to_action(NavCommand.parse(text), nav_period_s), True, "nav")
    except ValueError:
        pass
    # lenient
    body = _answer_part(text)
    reasons = [f"not a step payload ({step_err})"]
    for m in _OBJ.finditer(body):
        try:
            obj = json.loads(m.group(0))
        except json.JSONDecodeError:
            continue
        vel = obj.get("velocity") if isinstance(obj, dict) else None
        if not (isinstance(vel, list) and len(vel) == 3):
            continue
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in vel):
            reasons.append("velocity is not 3 finite numbers")
            continue
        beh = obj.get("behavior", "locomotion")
        if beh not in vocab:
            reasons.append(f"behavior {beh!r} is not in the vocabulary")
            continue
        return ParsedAction(TaskAction(float(vel[0]), float(vel[1]), float(vel[2]), beh), True, "step_lenient")
    m = _NAV_IN.search(body)
    if m is not None:
        try:
            cmd = NavCommand.parse(m.group(1))
            return ParsedAction(nav_to_action(cmd, nav_period_s), True, "nav_lenient")
        except ValueError as e:
            reasons.append(str(e))
    reasons.append("no navigation command found")
    return ParsedAction(TaskAction.stop(), False, "failed", f"{'; '.join(reasons)}; answer was {body[:60]!r}")

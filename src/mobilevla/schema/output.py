"""The structured output of every record and every model answer:
``<think>reasoning</think><answer>answer</answer>``, and the step / nav answers inside it."""

from __future__ import annotations

import json
import math
from typing import Any, Iterator

from ..types import BehaviorVocab, NavCommand, TaskAction


class FormatError(ValueError):
    """A structured output that breaks the ``<think>..</think><answer>..</answer>`` rules."""


_TAGS = ("<think>", "</think>", "<answer>", "</answer>")


def parse_output(text: str) -> tuple[str, str]:
    """Split a structured output into ``(reasoning, answer)``, both stripped.

    Rules: each of the four tags exactly once, in the order think, /think, answer, /answer;
    both parts non-empty after stripping; only white space outside and between the blocks.
    """
    if not isinstance(text, str):
        raise FormatError(f"output must be a string, got {type(text).__name__}")
    for tag in _TAGS:
        n = text.count(tag)
        if n != 1:
            raise FormatError(f"tag {tag} must appear exactly once, found {n}")
    p = [text.index(t) for t in _TAGS]
    if not (p[0] < p[1] < p[2] < p[3]):
        raise FormatError("tags out of order: expected <think>...</think><answer>...</answer>")
    outside = text[: p[0]] + text[p[1] + len(_TAGS[1]) : p[2]] + text[p[3] + len(_TAGS[3]) :]
    if outside.strip():
        raise FormatError(f"text outside the tags: {outside.strip()[:40]!r}")
    think = text[p[0] + len(_TAGS[0]) : p[1]].strip()
    answer = text[p[2] + len(_TAGS[2]) : p[3]].strip()
    if not think:
        raise FormatError("empty <think> block")
    if not answer:
        raise FormatError("empty <answer> block")
    return think, answer


def is_well_formed(text: str) -> bool:
    """The format reward's predicate: ``text`` is in the structured-output language F."""
    try:
        parse_output(text)
        return True
    except FormatError:
        return False


def format_output(reasoning: str, answer: str) -> str:
    """``<think>reasoning</think><answer>answer</answer>``; refuses empty parts or nested tags."""
    reasoning, answer = reasoning.strip(), answer.strip()
    if not reasoning or not answer:
        raise FormatError("reasoning and answer must both be non-empty")
    for part in (reasoning, answer):
        for tag in _TAGS:
            if tag in part:
                raise FormatError(f"part contains the tag {tag}")
    return f"<think>{reasoning}</think><answer>{answer}</answer>"


def format_step_answer(action: TaskAction, ndigits: int = 2) -> str:
    """The step-record answer payload, ``{"velocity":[vx,vy,w],"behavior":"..."}``."""
    vel = [round(float(v), ndigits) + 0.0 for v in action.velocity]  # +0.0 turns -0.0 into 0.0
    return json.dumps({"velocity": vel, "behavior": action.behavior}, separators=(",", ":"))


def parse_step_answer(answer: str, vocab: BehaviorVocab | None = None) -> TaskAction:
    """Parse a step answer payload into a ``TaskAction`` (strict: JSON object, 3 finite numbers)."""
    try:
        obj = json.loads(answer)
    except json.JSONDecodeError as e:
        raise FormatError(f"answer is not JSON: {e.msg}") from None
    problems = list(check_action(obj, vocab or BehaviorVocab(), "answer"))
    if problems:
        raise FormatError("; ".join(f"{f}: {m}" for f, m in problems))
    return TaskAction.from_dict(obj)


def parse_nav_answer(answer: str) -> NavCommand:
    """Parse a navigation answer in the strict grammar (``move forward 75 cm`` ...)."""
    try:
        return NavCommand.parse(answer)
    except ValueError as e:
        raise FormatError(str(e)) from None


def is_number(v: Any) -> bool:
    """A JSON number (``bool`` is not one)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def check_action(obj: Any, vocab: BehaviorVocab, prefix: str) -> Iterator[tuple[str, str]]:
    if not isinstance(obj, dict):
        yield prefix, f"must be an object, got {type_name(obj)}"
        return
    if "velocity" not in obj:
        yield f"{prefix}.velocity", "missing"
    else:
        vel = obj["velocity"]
        if not isinstance(vel, list):
            yield f"{prefix}.velocity", f"must be a list of 3 numbers, got {type_name(vel)}"
        elif len(vel) != 3:
            yield f"{prefix}.velocity", f"must have 3 numbers [vx, vy, omega], got {len(vel)}"
        else:
            for i, v in enumerate(vel):
                if not is_number(v):
                    yield f"{prefix}.velocity[{i}]", f"must be a number, got {type_name(v)}"
                elif not math.isfinite(v):
                    yield f"{prefix}.velocity[{i}]", f"must be finite, got {v}"
    if "behavior" not in obj:
        yield f"{prefix}.behavior", "missing"
    else:
        b = obj["behavior"]
        if not isinstance(b, str):
            yield f"{prefix}.behavior", f"must be a string, got {type_name(b)}"
        elif b not in vocab:
            yield f"{prefix}.behavior", f"{b!r} is not in the behavior vocabulary {list(vocab)}"


def type_name(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "bool"
    return {dict: "object", list: "list", str: "string", int: "integer", float: "number"}.get(type(v), type(v).__name__)


__all__ = ["FormatError", "parse_output", "is_well_formed", "format_output", "format_step_answer", "parse_step_answer",
           "parse_nav_answer", "check_action", "type_name", "is_number"]

"""The record rules: the authors' ``validate_record`` rule by rule (``validate_record``: what
their reader refuses is an error), and our stricter checks (``record_warnings``)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from ..types import BehaviorVocab, NavCommand
from .objects import check_object_list
from .output import FormatError, check_action, parse_output, parse_step_answer, type_name

SPLITS = ("train", "val", "test")
GRANULARITIES = ("episode", "nav", "step")
MODALITIES = ("rgb", "depth", "point")
OBJECTS = "objects"  # observation.objects: the simulator's object list (schema.objects), not a sensor
EMBODIMENTS = ("go2", "g1")
# Training stages and the granularities each one consumes.
STAGES: dict[str, tuple[str, ...]] = {
    "long_sft": ("episode", "nav"),
    "action_sft": ("step",),
    "grpo": ("step",),
}


@dataclass(frozen=True)
class Problem:
    """One validation problem, printed as ``FILE:LINE: field: message`` (a warning as
    ``FILE:LINE: field: warning: message``)."""

    file: str
    line: int
    field: str
    message: str
    warning: bool = False

    def __str__(self) -> str:
        return f"{self.file}:{self.line}: {self.field}: {'warning: ' if self.warning else ''}{self.message}"


def optional_str(v: Any) -> str | None:
    return v if isinstance(v, str) else None


def is_nav_command(v: Any) -> bool:
    if not isinstance(v, str):
        return False
    try:
        NavCommand.parse(v)
        return True
    except ValueError:
        return False


def load_json_line(raw: str) -> tuple[Any, list[str]]:
    """``json.loads`` as the authors' reader does it (NaN / Infinity literals accepted), plus
    the non-standard literals it saw."""
    seen: list[str] = []

    def constant(name: str) -> float:
        seen.append(name)
        return float(name)

    return json.loads(raw, parse_constant=constant), seen


def validate_record(
    obj: Any,
    *,
    vocab: BehaviorVocab,
    stage: str | None = None,
) -> list[tuple[str, str]]:
    """The authors' ``validate_record`` rules for one parsed record: ``(field, message)``
    errors, empty when their reader accepts it. Our stricter checks: ``record_warnings``."""
    if stage is not None and stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}; expected one of {list(STAGES)}")
    out: list[tuple[str, str]] = []
    if not isinstance(obj, dict):
        return [("record", f"must be a JSON object, got {type_name(obj)}")]

    def req_str(key: str, nonempty: bool = True) -> str | None:
        if key not in obj:
            out.append((key, "missing"))
            return None
        v = obj[key]
        if not isinstance(v, str):
            out.append((key, f"must be a string, got {type_name(v)}"))
            return None
        if nonempty and not v.strip():
            out.append((key, "must be non-empty"))
            return None
        return v

    split = req_str("split")
    if split is not None and split not in SPLITS:
        out.append(("split", f"must be one of {list(SPLITS)}, got {split!r}"))
        split = None
    gran = req_str("granularity")
    if gran is not None and gran not in GRANULARITIES:
        out.append(("granularity", f"must be one of {list(GRANULARITIES)}, got {gran!r}"))
        gran = None
    req_str("instruction")
    out.extend(_check_observation(obj))

    # output: optional, but well-formed when present
    if "output" in obj:
        output = obj["output"]
        if not isinstance(output, str):
            out.append(("output", f"must be a string, got {type_name(output)}"))
        else:
            try:
                parse_output(output)
            except FormatError as e:
                out.append(("output", str(e)))
    # action: optional, but a valid command when present (null is not an action)
    if "action" in obj:
        if obj["action"] is None:
            out.append(("action", "must be an object, got null"))
        else:
            out.extend(check_action(obj["action"], vocab, "action"))

    # stage rules
    if stage is not None:
        if split is not None and split != "train":
            out.append(("split", f"stage {stage} accepts train records only, got {split!r}"))
        if gran is not None and gran not in STAGES[stage]:
            out.append(("granularity", f"stage {stage} takes {list(STAGES[stage])} records, got {gran!r}"))
        # (a record of another granularity is already refused above; no second error for it)
        takes = gran is None or gran in STAGES[stage]
        if takes and stage in STAGE_NEEDS_OUTPUT and "output" not in obj:
            out.append(("output", f"missing (stage {stage} trains on the output)"))
        if takes and stage in STAGE_NEEDS_ACTION and "action" not in obj:
            out.append(("action", f"missing (stage {stage} needs an explicit action target; text is not parsed into one)"))
    return out


# The stages that need a field, as in the authors' reader.
STAGE_NEEDS_OUTPUT = ("long_sft", "action_sft")
STAGE_NEEDS_ACTION = ("action_sft", "grpo")


def _check_observation(obj: dict) -> list[tuple[str, str]]:
    out: list[tuple[str, str]] = []
    if "observation" not in obj:
        return [("observation", "missing")]
    ob = obj["observation"]
    if not isinstance(ob, dict):
        return [("observation", f"must be an object, got {type_name(ob)}")]
    if not ob or set(ob) == {OBJECTS}:
        return [("observation", f"must hold at least one of {list(MODALITIES)}")]
    for mod, spec in ob.items():
        f = f"observation.{mod}"
        if mod == OBJECTS:  # the simulator's object list (schema.objects), our extension
            out.extend(check_object_list(spec, f))
            continue
        if mod not in MODALITIES:
            out.append((f, f"unknown modality (expected one of {list(MODALITIES)})"))
            continue
        if not isinstance(spec, dict):
            out.append((f, f"must be an object, got {type_name(spec)}"))
            continue
        keys = [k for k in ("features", "paths") if k in spec]
        extra = sorted(set(spec) - {"features", "paths"})
        if extra:
            out.append((f, f"unknown keys {extra} (expected 'features' or 'paths')"))
        if len(keys) != 1:
            out.append((f, "must have exactly one of 'features' or 'paths'" + (", found both" if len(keys) == 2 else "")))
            continue
        if keys[0] == "features":
            v = spec["features"]
            if not isinstance(v, str) or not v.strip():
                out.append((f"{f}.features", f"must be a non-empty path string, got {type_name(v)}"))
        else:
            v = spec["paths"]
            if not isinstance(v, list) or not v:
                out.append((f"{f}.paths", "must be a non-empty list of path strings"))
            else:
                for i, p in enumerate(v):
                    if not isinstance(p, str) or not p.strip():
                        out.append((f"{f}.paths[{i}]", f"must be a non-empty path string, got {type_name(p)}"))
    return out


def record_warnings(obj: Any, *, vocab: BehaviorVocab, stage: str | None = None) -> list[tuple[str, str]]:
    """Our checks beyond the authors' reader (which ignores ``id`` and our optional fields):
    ``(field, message)`` warnings; errors only under ``--strict``."""
    if not isinstance(obj, dict):
        return []
    out: list[tuple[str, str]] = []
    if "id" not in obj:
        out.append(("id", "missing (the authors' reader does not need it; ours names the record by its line)"))
    elif not isinstance(obj["id"], str):
        out.append(("id", f"should be a string, got {type_name(obj['id'])}"))
    elif not obj["id"].strip():
        out.append(("id", "should be non-empty"))
    for key in ("episode_id", "trajectory_id"):
        if key in obj and obj[key] is not None and not isinstance(obj[key], str):
            out.append((key, f"must be a string, got {type_name(obj[key])} (ignored)"))
    if "step_index" in obj and obj["step_index"] is not None:
        v = obj["step_index"]
        if not isinstance(v, int) or isinstance(v, bool) or v < 0:
            out.append(("step_index", f"must be a non-negative integer, got {v!r} (ignored)"))
    if "embodiment" in obj and obj["embodiment"] is not None and obj["embodiment"] not in EMBODIMENTS:
        out.append(("embodiment", f"must be one of {list(EMBODIMENTS)}, got {obj['embodiment']!r} (ignored)"))
    if "nav_action" in obj and obj["nav_action"] is not None:
        v = obj["nav_action"]
        if not isinstance(v, str):
            out.append(("nav_action", f"must be a string, got {type_name(v)} (ignored)"))
        else:
            try:
                NavCommand.parse(v)
            except ValueError as e:
                out.append(("nav_action", f"{e} (ignored)"))
    if "provenance" in obj and obj["provenance"] is not None and not isinstance(obj["provenance"], dict):
        out.append(("provenance", f"must be an object, got {type_name(obj['provenance'])} (ignored)"))
    output = obj.get("output")
    if stage == "grpo" and obj.get("granularity") == "step" and isinstance(output, str) and isinstance(obj.get("action"), dict):
        try:
            parse_step_answer(parse_output(output)[1], vocab)
        except FormatError as e:
            out.append(("output", f"grpo trains best on a parsable step answer: {e}"))
    return out


__all__ = ["SPLITS", "GRANULARITIES", "MODALITIES", "OBJECTS", "EMBODIMENTS", "STAGES", "STAGE_NEEDS_OUTPUT", "STAGE_NEEDS_ACTION",
           "Problem", "validate_record", "record_warnings", "optional_str", "is_nav_command", "load_json_line"]

"""The MobileVLA-CoT record: the authors' JSONL schema, read and written unchanged.

A record is one JSON object per line (reference.md section 2)::

    {"id": "step-0001", "split": "train", "granularity": "step",
     "instruction": "Approach the chair slowly.",
     "history": [...],                                   # optional, any JSON
     "observation": {"rgb": {"features": "features/rgb.npy"},
                     "depth": {"paths": ["depth/0001.npy"]}},
     "output": "<think>...</think><answer>{...}</answer>",
     "action": {"velocity": [0.2, 0.0, 0.0], "behavior": "locomotion"}}  # step records

Our pipeline adds optional fields the authors' reader ignores: ``episode_id``,
``trajectory_id``, ``step_index``, ``embodiment``, ``nav_action`` (the strict nav grammar),
and ``provenance`` (source split, teacher, prompt version, QC verdicts).

This module holds the structured-output parser/formatter (``<think>``/``<answer>``), the
record dataclass, and the streaming validator behind ``mobilevla data validate``.

Validation follows the authors' reader (``mobilevla_r1/data.py``, ``validate_record``) rule by
rule: what it accepts is valid here, and what it refuses is an error here. Stage-aware as
theirs: ``output`` is required by ``long_sft`` and ``action_sft``, ``action`` by
``action_sft`` and ``grpo``, and every stage takes ``split == "train"`` only. Our stricter
checks (``id`` present, a string and unique; our optional fields well-typed; a parsable step
answer for ``grpo``; no NaN/Infinity literals) are warnings, errors only with ``strict``.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from .io import iter_jsonl_lines
from .types import DEFAULT_BEHAVIORS, BehaviorVocab, NavCommand, TaskAction

SPLITS = ("train", "val", "test")
GRANULARITIES = ("episode", "nav", "step")
MODALITIES = ("rgb", "depth", "point")
EMBODIMENTS = ("go2", "g1")
# Training stages and the granularities each one consumes.
STAGES: dict[str, tuple[str, ...]] = {
    "long_sft": ("episode", "nav"),
    "action_sft": ("step",),
    "grpo": ("step",),
}


# --------------------------------------------------------------------------------------
# Structured output: <think>r</think><answer>u</answer>
# --------------------------------------------------------------------------------------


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
    problems = list(_check_action(obj, vocab or BehaviorVocab(), "answer"))
    if problems:
        raise FormatError("; ".join(f"{f}: {m}" for f, m in problems))
    return TaskAction.from_dict(obj)


def parse_nav_answer(answer: str) -> NavCommand:
    """Parse a navigation answer in the strict grammar (``move forward 75 cm`` ...)."""
    try:
        return NavCommand.parse(answer)
    except ValueError as e:
        raise FormatError(str(e)) from None


# --------------------------------------------------------------------------------------
# The record
# --------------------------------------------------------------------------------------


@dataclass
class CoTRecord:
    """One MobileVLA-CoT sample. ``to_json`` writes the authors' field names unchanged."""

    id: str
    split: str
    granularity: str
    instruction: str
    observation: dict[str, dict[str, Any]]
    output: str | None = None  # optional, as in the authors' reader (inference records have none)
    action: TaskAction | None = None
    history: Any = None
    # Our optional fields.
    episode_id: str | None = None
    trajectory_id: str | None = None
    step_index: int | None = None
    embodiment: str | None = None
    nav_action: str | None = None
    provenance: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "id": self.id,
            "split": self.split,
            "granularity": self.granularity,
            "instruction": self.instruction,
        }
        if self.history is not None:
            d["history"] = self.history
        d["observation"] = self.observation
        if self.output is not None:
            d["output"] = self.output
        if self.action is not None:
            d["action"] = self.action.to_dict()
        for key in ("episode_id", "trajectory_id", "step_index", "embodiment", "nav_action"):
            v = getattr(self, key)
            if v is not None:
                d[key] = v
        if self.provenance:
            d["provenance"] = self.provenance
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), ensure_ascii=False, allow_nan=False, separators=(",", ":"))

    @classmethod
    def from_dict(cls, d: dict[str, Any], default_id: str = "") -> "CoTRecord":
        """Build from a dict that passed ``validate_record``. The authors' reader never reads
        ``id`` or our optional fields, so an absent or integer id becomes a string
        (``default_id`` when absent) and an ill-typed optional field (a warning) is dropped."""
        action = TaskAction.from_dict(d["action"]) if d.get("action") is not None else None
        rid = d.get("id")
        rid = rid if isinstance(rid, str) and rid.strip() else (str(rid) if _is_number(rid) else default_id)
        step_index = d.get("step_index")
        return cls(
            id=rid,
            split=d["split"],
            granularity=d["granularity"],
            instruction=d["instruction"],
            observation=d.get("observation", {}),
            output=d.get("output"),
            action=action,
            history=d.get("history"),
            episode_id=_opt_str(d.get("episode_id")),
            trajectory_id=_opt_str(d.get("trajectory_id")),
            step_index=step_index if isinstance(step_index, int) and not isinstance(step_index, bool) and step_index >= 0 else None,
            embodiment=d.get("embodiment") if d.get("embodiment") in EMBODIMENTS else None,
            nav_action=d.get("nav_action") if _is_nav_command(d.get("nav_action")) else None,
            provenance=d.get("provenance") if isinstance(d.get("provenance"), dict) else {},
        )

    @property
    def reasoning(self) -> str:
        return parse_output(self.output)[0]

    @property
    def answer(self) -> str:
        return parse_output(self.output)[1]


# --------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------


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


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _opt_str(v: Any) -> str | None:
    return v if isinstance(v, str) else None


def _is_nav_command(v: Any) -> bool:
    if not isinstance(v, str):
        return False
    try:
        NavCommand.parse(v)
        return True
    except ValueError:
        return False


def _check_action(obj: Any, vocab: BehaviorVocab, prefix: str) -> Iterator[tuple[str, str]]:
    if not isinstance(obj, dict):
        yield prefix, f"must be an object, got {_type_name(obj)}"
        return
    if "velocity" not in obj:
        yield f"{prefix}.velocity", "missing"
    else:
        vel = obj["velocity"]
        if not isinstance(vel, list):
            yield f"{prefix}.velocity", f"must be a list of 3 numbers, got {_type_name(vel)}"
        elif len(vel) != 3:
            yield f"{prefix}.velocity", f"must have 3 numbers [vx, vy, omega], got {len(vel)}"
        else:
            for i, v in enumerate(vel):
                if not _is_number(v):
                    yield f"{prefix}.velocity[{i}]", f"must be a number, got {_type_name(v)}"
                elif not math.isfinite(v):
                    yield f"{prefix}.velocity[{i}]", f"must be finite, got {v}"
    if "behavior" not in obj:
        yield f"{prefix}.behavior", "missing"
    else:
        b = obj["behavior"]
        if not isinstance(b, str):
            yield f"{prefix}.behavior", f"must be a string, got {_type_name(b)}"
        elif b not in vocab:
            yield f"{prefix}.behavior", f"{b!r} is not in the behavior vocabulary {list(vocab)}"


def _type_name(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "bool"
    return {dict: "object", list: "list", str: "string", int: "integer", float: "number"}.get(type(v), type(v).__name__)


def _loads(raw: str) -> tuple[Any, list[str]]:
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
        return [("record", f"must be a JSON object, got {_type_name(obj)}")]

    def req_str(key: str, nonempty: bool = True) -> str | None:
        if key not in obj:
            out.append((key, "missing"))
            return None
        v = obj[key]
        if not isinstance(v, str):
            out.append((key, f"must be a string, got {_type_name(v)}"))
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
            out.append(("output", f"must be a string, got {_type_name(output)}"))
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
            out.extend(_check_action(obj["action"], vocab, "action"))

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
        return [("observation", f"must be an object, got {_type_name(ob)}")]
    if not ob:
        return [("observation", f"must hold at least one of {list(MODALITIES)}")]
    for mod, spec in ob.items():
        f = f"observation.{mod}"
        if mod not in MODALITIES:
            out.append((f, f"unknown modality (expected one of {list(MODALITIES)})"))
            continue
        if not isinstance(spec, dict):
            out.append((f, f"must be an object, got {_type_name(spec)}"))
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
                out.append((f"{f}.features", f"must be a non-empty path string, got {_type_name(v)}"))
        else:
            v = spec["paths"]
            if not isinstance(v, list) or not v:
                out.append((f"{f}.paths", "must be a non-empty list of path strings"))
            else:
                for i, p in enumerate(v):
                    if not isinstance(p, str) or not p.strip():
                        out.append((f"{f}.paths[{i}]", f"must be a non-empty path string, got {_type_name(p)}"))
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
        out.append(("id", f"should be a string, got {_type_name(obj['id'])}"))
    elif not obj["id"].strip():
        out.append(("id", "should be non-empty"))
    for key in ("episode_id", "trajectory_id"):
        if key in obj and obj[key] is not None and not isinstance(obj[key], str):
            out.append((key, f"must be a string, got {_type_name(obj[key])} (ignored)"))
    if "step_index" in obj and obj["step_index"] is not None:
        v = obj["step_index"]
        if not isinstance(v, int) or isinstance(v, bool) or v < 0:
            out.append(("step_index", f"must be a non-negative integer, got {v!r} (ignored)"))
    if "embodiment" in obj and obj["embodiment"] is not None and obj["embodiment"] not in EMBODIMENTS:
        out.append(("embodiment", f"must be one of {list(EMBODIMENTS)}, got {obj['embodiment']!r} (ignored)"))
    if "nav_action" in obj and obj["nav_action"] is not None:
        v = obj["nav_action"]
        if not isinstance(v, str):
            out.append(("nav_action", f"must be a string, got {_type_name(v)} (ignored)"))
        else:
            try:
                NavCommand.parse(v)
            except ValueError as e:
                out.append(("nav_action", f"{e} (ignored)"))
    if "provenance" in obj and obj["provenance"] is not None and not isinstance(obj["provenance"], dict):
        out.append(("provenance", f"must be an object, got {_type_name(obj['provenance'])} (ignored)"))
    output = obj.get("output")
    if stage == "grpo" and obj.get("granularity") == "step" and isinstance(output, str) and isinstance(obj.get("action"), dict):
        try:
            parse_step_answer(parse_output(output)[1], vocab)
        except FormatError as e:
            out.append(("output", f"grpo trains best on a parsable step answer: {e}"))
    return out


@dataclass
class FileCheckSpec:
    """Expected shapes of referenced observation files (``--check-files``)."""

    feature_ndims: tuple[int, ...] = (2, 3)  # [tokens, C] or [frames, tokens, C]
    image_exts: tuple[str, ...] = (".png", ".jpg", ".jpeg")


def resolve_path(path: str, jsonl_dir: Path, root: Path | None) -> Path:
    """Relative paths resolve against ``--root`` when given, else the JSONL file's folder."""
    p = Path(path)
    if p.is_absolute():
        return p
    return (root if root is not None else jsonl_dir) / p


def _check_array(arr: np.ndarray, where: str, ndims: tuple[int, ...], min_last: int | None = None) -> list[str]:
    errs = []
    if arr.ndim not in ndims:
        errs.append(f"{where}: expected {' or '.join(f'{n}-D' for n in ndims)}, got shape {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        errs.append(f"{where}: expected a numeric dtype, got {arr.dtype}")
    elif np.issubdtype(arr.dtype, np.floating) and not np.isfinite(arr).all():
        errs.append(f"{where}: contains NaN or infinite values")
    if min_last is not None and arr.ndim >= 1 and arr.shape[-1] < min_last:
        errs.append(f"{where}: last dimension must be >= {min_last}, got shape {arr.shape}")
    if arr.size == 0:
        errs.append(f"{where}: is empty")
    return errs


def check_observation_files(obs: dict[str, Any], jsonl_dir: Path, root: Path | None) -> list[tuple[str, str]]:
    """Load every referenced file and check shape, dtype and finiteness (no pickle)."""
    out: list[tuple[str, str]] = []
    for mod, spec in obs.items():
        if mod not in MODALITIES or not isinstance(spec, dict):
            continue
        if isinstance(spec.get("features"), str):
            f = f"observation.{mod}.features"
            p = resolve_path(spec["features"], jsonl_dir, root)
            try:
                arr = np.load(p, allow_pickle=False)
            except FileNotFoundError:
                out.append((f, f"file not found: {p}"))
                continue
            except Exception as e:  # unreadable or pickled .npy
                out.append((f, f"cannot load {p}: {e}"))
                continue
            out.extend((f, m) for m in _check_array(arr, str(p), (2, 3)))
        elif isinstance(spec.get("paths"), list):
            for i, rel in enumerate(spec["paths"]):
                if not isinstance(rel, str):
                    continue
                f = f"observation.{mod}.paths[{i}]"
                p = resolve_path(rel, jsonl_dir, root)
                if not p.exists():
                    out.append((f, f"file not found: {p}"))
                    continue
                try:
                    if p.suffix.lower() == ".npy":
                        arr = np.load(p, allow_pickle=False)
                    else:
                        from PIL import Image

                        with Image.open(p) as im:
                            arr = np.asarray(im)
                except Exception as e:
                    out.append((f, f"cannot load {p}: {e}"))
                    continue
                if mod == "rgb":
                    if arr.ndim != 3 or arr.shape[-1] not in (3, 4):
                        out.append((f, f"{p}: RGB must be [H,W,3], got shape {arr.shape}"))
                elif mod == "depth":
                    out.extend((f, m) for m in _check_array(arr, str(p), (2,)))
                else:
                    out.extend((f, m) for m in _check_array(arr, str(p), (2,), min_last=3))
    return out


def _line_problems(obj: Any, literals: list[str], vocab: BehaviorVocab, stage: str | None) -> Iterator[tuple[str, str, bool]]:
    """``(field, message, warning)`` for one parsed line."""
    for name in dict.fromkeys(literals):
        yield "json", f"non-standard JSON number {name} (the authors' reader accepts it; strict JSON does not)", True
    for fld, msg in validate_record(obj, vocab=vocab, stage=stage):
        yield fld, msg, False
    for fld, msg in record_warnings(obj, vocab=vocab, stage=stage):
        yield fld, msg, True


def validate_file(
    path: str | os.PathLike,
    *,
    stage: str | None = None,
    root: str | os.PathLike | None = None,
    check_files: bool = False,
    vocab: BehaviorVocab | None = None,
    strict: bool = False,
) -> Iterator[Problem]:
    """Stream every problem in a JSONL file. Memory: one line plus 16 bytes per id seen.

    Warnings (``Problem.warning``) are our checks beyond the authors' reader; ``strict``
    reports them as errors."""
    vocab = vocab or BehaviorVocab(DEFAULT_BEHAVIORS)
    if stage is not None and stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}; expected one of {list(STAGES)}")
    path = Path(path)
    jsonl_dir = path.parent
    root_p = Path(root) if root is not None else None
    seen: dict[bytes, int] = {}
    shown = str(path)
    try:
        lines = iter_jsonl_lines(path)
        for n, raw in lines:
            try:
                obj, literals = _loads(raw)
            except json.JSONDecodeError as e:
                yield Problem(shown, n, "json", f"invalid JSON: {e.msg} at column {e.colno}")
                continue
            except (ValueError, RecursionError) as e:
                yield Problem(shown, n, "json", f"invalid JSON: {e}")
                continue
            for fld, msg, warning in _line_problems(obj, literals, vocab, stage):
                yield Problem(shown, n, fld, msg, warning and not strict)
            if isinstance(obj, dict) and isinstance(obj.get("id"), str):
                key = hashlib.blake2b(obj["id"].encode("utf-8"), digest_size=16).digest()
                if key in seen:
                    yield Problem(shown, n, "id", f"duplicate id {obj['id']!r} (first on line {seen[key]})", not strict)
                else:
                    seen[key] = n
            if check_files and isinstance(obj, dict) and isinstance(obj.get("observation"), dict):
                for fld, msg in check_observation_files(obj["observation"], jsonl_dir, root_p):
                    yield Problem(shown, n, fld, msg)
    except UnicodeDecodeError as e:
        yield Problem(shown, 0, "file", f"not UTF-8 text: {e}")
    except FileNotFoundError:
        yield Problem(shown, 0, "file", "file not found")


def iter_records(path: str | os.PathLike, vocab: BehaviorVocab | None = None, stage: str | None = None) -> Iterator[tuple[int, CoTRecord]]:
    """``(line, record)`` for every line the authors' reader accepts; ``ValueError`` at the
    first line it refuses, naming ``file:line: field``. Warnings do not stop it; a record
    without an id is named ``FILE:LINE``."""
    vocab = vocab or BehaviorVocab()
    name = Path(path).name
    for n, raw in iter_jsonl_lines(path):
        try:
            obj, _ = _loads(raw)
        except (ValueError, RecursionError) as e:
            raise ValueError(f"{path}:{n}: json: invalid JSON: {e}") from None
        problems = validate_record(obj, vocab=vocab, stage=stage)
        if problems:
            fld, msg = problems[0]
            raise ValueError(f"{path}:{n}: {fld}: {msg}")
        yield n, CoTRecord.from_dict(obj, default_id=f"{name}:{n}")


def read_records(path: str | os.PathLike, vocab: BehaviorVocab | None = None, stage: str | None = None) -> Iterator[CoTRecord]:
    """Read valid records; raises ``ValueError`` at the first invalid line, naming file:line."""
    for _, rec in iter_records(path, vocab, stage):
        yield rec


def write_records(path: str | os.PathLike, records: Iterable[CoTRecord | dict]) -> int:
    """Write a JSONL file atomically (temporary file in the same folder, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    n = 0
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            for r in records:
                line = r.to_json() if isinstance(r, CoTRecord) else json.dumps(r, ensure_ascii=False, allow_nan=False)
                fh.write(line + "\n")
                n += 1
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return n


__all__ = [
    "SPLITS",
    "GRANULARITIES",
    "MODALITIES",
    "STAGES",
    "FormatError",
    "parse_output",
    "is_well_formed",
    "format_output",
    "format_step_answer",
    "parse_step_answer",
    "parse_nav_answer",
    "CoTRecord",
    "Problem",
    "validate_record",
    "record_warnings",
    "validate_file",
    "iter_records",
    "STAGE_NEEDS_OUTPUT",
    "STAGE_NEEDS_ACTION",
    "check_observation_files",
    "read_records",
    "write_records",
]

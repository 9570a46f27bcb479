"""``CoTRecord``, one MobileVLA-CoT sample, and reading / writing JSONL files of them."""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

from ..io import iter_jsonl_lines
from ..types import BehaviorVocab, TaskAction
from .output import is_number, parse_output
from .validate import EMBODIMENTS, is_nav_command, load_json_line, optional_str, validate_record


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
        rid = rid if isinstance(rid, str) and rid.strip() else (str(rid) if is_number(rid) else default_id)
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
            episode_id=optional_str(d.get("episode_id")),
            trajectory_id=optional_str(d.get("trajectory_id")),
            step_index=step_index if isinstance(step_index, int) and not isinstance(step_index, bool) and step_index >= 0 else None,
            embodiment=d.get("embodiment") if d.get("embodiment") in EMBODIMENTS else None,
            nav_action=d.get("nav_action") if is_nav_command(d.get("nav_action")) else None,
            provenance=d.get("provenance") if isinstance(d.get("provenance"), dict) else {},
        )

    @property
    def reasoning(self) -> str:
        return parse_output(self.output)[0]

    @property
    def answer(self) -> str:
        return parse_output(self.output)[1]


def iter_records(path: str | os.PathLike, vocab: BehaviorVocab | None = None, stage: str | None = None) -> Iterator[tuple[int, CoTRecord]]:
    """``(line, record)`` for every line the authors' reader accepts; ``ValueError`` at the
    first line it refuses, naming ``file:line: field``. Warnings do not stop it; a record
    without an id is named ``FILE:LINE``."""
    vocab = vocab or BehaviorVocab()
    name = Path(path).name
    for n, raw in iter_jsonl_lines(path):
        try:
            obj, _ = load_json_line(raw)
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


__all__ = ["CoTRecord", "iter_records", "read_records", "write_records"]

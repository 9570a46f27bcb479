"""Training data: MobileVLA-CoT JSONL records for one stage, encoded by the policy's processor.

Stages and the granularities they read (``schema.STAGES``):
``long_sft`` episode + nav records, ``action_sft`` step records, ``grpo`` step records.
Only ``split == "train"`` records are used. Observation paths resolve against ``root``
or the JSONL file's folder, exactly as ``mobilevla data validate`` resolves them.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from ..schema import STAGE_NEEDS_ACTION, STAGE_NEEDS_OUTPUT, STAGES, CoTRecord, iter_records
from ..types import BehaviorVocab


@dataclass
class StageRecord:
    record: CoTRecord
    root: Path  # where its observation paths resolve


def load_stage_records(
    paths: Sequence[str | os.PathLike], stage: str, vocab: BehaviorVocab | None = None, root: str | os.PathLike | None = None
) -> list[StageRecord]:
    """Every train record of ``stage``'s granularities from the JSONL files, in file order.

    Invalid lines raise ``ValueError`` naming ``file:line`` (``schema.iter_records``), and so
    does a record the stage uses that lacks what the stage needs (``output`` for the SFT
    stages, ``action`` for action_sft and grpo: the authors' stage rules); a stage with no
    usable record is an error that says which granularities it needs.
    """
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}; expected one of {list(STAGES)}")
    if not paths:
        raise ValueError(f"stage {stage} needs at least one JSONL file")
    grans = STAGES[stage]
    out: list[StageRecord] = []
    for p in paths:
        p = Path(p)
        if not p.exists():
            raise FileNotFoundError(f"dataset not found: {p}")
        base = Path(root) if root is not None else p.parent
        for n, rec in iter_records(p, vocab=vocab):
            if rec.split == "train" and rec.granularity in grans:
                if stage in STAGE_NEEDS_OUTPUT and rec.output is None:
                    raise ValueError(f"{p}:{n}: output: missing (stage {stage} trains on the output)")
                if stage in STAGE_NEEDS_ACTION and rec.action is None:
                    raise ValueError(f"{p}:{n}: action: missing (stage {stage} needs an explicit action target)")
                out.append(StageRecord(rec, base))
    if not out:
        raise ValueError(f"no train records for stage {stage} (needs granularity {list(grans)}) in {[str(p) for p in paths]}")
    return out


def phase_change_records(records: Sequence[StageRecord], skip: Sequence[str] = ()) -> list[StageRecord]:
    """The step records whose behavior differs from the behavior of their trajectory's step
    before (the nearest smaller ``step_index`` among its records): the decisions that change a
    task's phase (a stop; the start of crawl or unload; reach after walking, grasp after reach,
    ...), less those whose behavior is in ``skip``. Each is one step of tens in a trajectory.
    Records without ``trajectory_id``, ``step_index`` or an action are never counted; neither
    is a trajectory's first step."""
    by_traj: dict[str, list[StageRecord]] = {}
    for sr in records:
        r = sr.record
        if r.granularity == "step" and r.action is not None and r.trajectory_id is not None and r.step_index is not None:
            by_traj.setdefault(r.trajectory_id, []).append(sr)
    out: list[StageRecord] = []
    for recs in by_traj.values():
        first: dict[int, str] = {}  # step index -> the behavior of its first record (file order)
        for sr in recs:
            first.setdefault(int(sr.record.step_index), sr.record.action.behavior)
        steps = sorted(first)
        before = {s: first[p] for p, s in zip(steps, steps[1:])}  # step index -> the step before's behavior
        for sr in recs:
            b = sr.record.action.behavior
            prev = before.get(int(sr.record.step_index))
            if prev is not None and b != prev and b not in skip:
                out.append(sr)
    return out


class EncodedDataset:
    """Records encoded on first use and cached (encoding loads .npy/.png files; tiny data fits).
    Without the target (GRPO inputs) an example keeps the record's text as ``reference_output``,
    which R_goal reads; collation ignores it."""

    def __init__(self, records: Sequence[StageRecord], processor: Any, with_target: bool = True, cache: bool = True):
        self.records = list(records)
        self.proc = processor
        self.with_target = with_target
        self._cache: dict[int, dict[str, Any]] | None = {} if cache else None

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, i: int) -> dict[str, Any]:
        if self._cache is not None and i in self._cache:
            return self._cache[i]
        sr = self.records[i]
        try:
            ex = self.proc.encode_record(sr.record, root=sr.root, with_target=self.with_target)
        except (OSError, ValueError) as e:
            raise ValueError(f"record {sr.record.id!r}: cannot encode it: {e}") from e
        if not self.with_target:
            ex["reference_output"] = sr.record.output
        if self._cache is not None:
            self._cache[i] = ex
        return ex

    def batch(self, indices: Sequence[int], padding_side: str = "right") -> dict[str, Any]:
        return self.proc.collate([self[i] for i in indices], padding_side=padding_side)


__all__ = ["StageRecord", "load_stage_records", "EncodedDataset"]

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

The package: the structured-output parser/formatter (``schema.output``: ``<think>``/``<answer>``),
the record rules (``schema.validate``), the simulator's object list that a diagnosis variant
reads instead of images (``schema.objects``, stored as ``observation.objects``), whole files and
their observation files (``schema.files``: the streaming validator behind ``mobilevla data
validate``), and the record
dataclass with its readers and writer (``schema.record``). Every name is importable from here.

Validation follows the authors' reader (``mobilevla_r1/data.py``, ``validate_record``) rule by
rule: what it accepts is valid here, and what it refuses is an error here. Stage-aware as
theirs: ``output`` is required by ``long_sft`` and ``action_sft``, ``action`` by
``action_sft`` and ``grpo``, and every stage takes ``split == "train"`` only. Our stricter
checks (``id`` present, a string and unique; our optional fields well-typed; a parsable step
answer for ``grpo``; no NaN/Infinity literals) are warnings, errors only with ``strict``.
"""

from __future__ import annotations

from .files import FileCheckSpec, check_observation_files, resolve_path, validate_file
from .output import (
    FormatError,
    format_output,
    format_step_answer,
    is_well_formed,
    parse_nav_answer,
    parse_output,
    parse_step_answer,
)
from .objects import check_object_list, object_list, object_list_text, sim_extras
from .record import CoTRecord, iter_records, read_records, write_records
from .validate import (
    EMBODIMENTS,
    GRANULARITIES,
    MODALITIES,
    OBJECTS,
    SPLITS,
    STAGE_NEEDS_ACTION,
    STAGE_NEEDS_OUTPUT,
    STAGES,
    Problem,
    record_warnings,
    validate_record,
)


__all__ = [
    "SPLITS",
    "GRANULARITIES",
    "MODALITIES",
    "OBJECTS",
    "object_list",
    "object_list_text",
    "sim_extras",
    "check_object_list",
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
    "EMBODIMENTS",
    "FileCheckSpec",
    "resolve_path",
]

"""The MobileVLA-CoT data engine: trajectories -> teacher -> four-stage QC -> JSONL (docs/data.md).

Public API (loaded on first use, so ``import mobilevla.data`` stays cheap)::

    from mobilevla.data import generate, load_sources, DataConfig
    res = generate(load_sources(["data/trajs"]), "runs/cot", DataConfig())
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "DataConfig": "config", "TeacherConfig": "config", "QCConfig": "config", "DATA_PRESETS": "config",
    "generate": "engine", "finalize": "engine", "finalize_dir": "engine", "load_sources": "engine",
    "GenerateResult": "engine", "ResumeMismatch": "engine",
    "AnnotationRequest": "requests", "SourceTrajectory": "requests", "SplitError": "requests", "plan_requests": "requests",
    "mix_counts": "requests",
    "Teacher": "teachers", "TeacherReply": "teachers", "TemplateTeacher": "teachers", "OpenAICompatibleTeacher": "teachers",
    "TeacherCache": "teachers", "TeacherError": "teachers", "build_teacher": "teachers",
    "check": "quality", "QCResult": "quality", "statistics": "quality", "statistics_markdown": "quality",
    "import_verdicts": "engine", "write_review_queue": "review", "merge_verdicts": "review",
    "import_authors_jsonl": "convert", "import_r2r_ce": "convert", "import_quard_log": "convert",
    "load_template": "prompts", "write_corridor_trajectory": "synthetic", "record_preset": "simsource",
}


def __getattr__(name: str):
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'mobilevla.data' has no attribute {name!r}")
    return getattr(importlib.import_module(f".{mod}", __name__), name)


__all__ = sorted(_EXPORTS)

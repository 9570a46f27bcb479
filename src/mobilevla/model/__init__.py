"""mobilevla.model: encoders, projectors, backbone, generation, action decoder, policy.

Names resolve lazily so that ``import mobilevla.model`` stays cheap (no torch until used).
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "MobileVLAPolicy": ".policy",
    "split_output": ".policy",
    "pack": ".policy",
    "STAGES": ".policy",
    "MobileVLAProcessor": ".processor",
    "IGNORE": ".processor",
    "GenerationOutput": ".generation",
    "DecoderOutput": ".decoder",
    "ActionDecoder": ".decoder",
    "build_decoder": ".decoder",
    "VARIANTS": ".decoder",
    "parse_action": ".parsing",
    "ParsedAction": ".parsing",
    "nav_to_action": ".parsing",
    "train_tokenizer": ".tokenizer",
    "load_tokenizer": ".tokenizer",
    "SPECIAL_TOKENS": ".tokenizer",
    "ENCODERS": ".encoders",
    "CheckpointError": ".checkpoint",
    "FORMAT_VERSION": ".checkpoint",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name], __name__), name)
    raise AttributeError(f"module 'mobilevla.model' has no attribute {name!r}")

"""Helpers for tests and benchmarks of the deployment stack: a tiny random-init checkpoint
of the real ``MobileVLAPolicy`` and observations that match a server's metadata."""

from __future__ import annotations

from pathlib import Path

import numpy as np

TINY_OVERRIDES = [
    "model.hidden_size=64",
    "model.num_layers=2",
    "model.num_heads=2",
    "model.intermediate_size=128",
    "model.max_new_tokens=8",
    "model.vocab_size=512",
]


def build_tiny_checkpoint(path: str | Path, overrides: list[str] | None = None, seed: int = 0) -> Path:
    """A random-init tiny ``MobileVLAPolicy`` saved with its own ``save_pretrained``.

    ``overrides``: dotted ``model.*`` / ``behaviors`` / ``seed`` settings over the ``tiny``
    preset's model (a ``PolicyConfig``)."""
    from ..configuration import apply_overrides
    from ..model.config import PolicyConfig
    from ..model.policy import MobileVLAPolicy

    cfg = apply_overrides(PolicyConfig(preset="tiny"), TINY_OVERRIDES + list(overrides or []) + [f"seed={seed}"])
    pol = MobileVLAPolicy.build(cfg, corpus=["walk forward to the door then turn left", "stop next to the table"] * 20)
    return Path(pol.save_pretrained(path))


def observation_for(metadata: dict, seed: int = 0) -> dict:
    """A random wire observation matching ``metadata['observation_spec']``."""
    rng = np.random.default_rng(seed)
    out = {}
    for key, s in metadata["observation_spec"].items():
        shape = [d if d is not None else 8 for d in s["shape"]]
        if s["dtype"] == "uint8":
            out[key] = rng.integers(0, 256, size=shape, dtype=np.uint8)
        else:
            out[key] = rng.uniform(0.1, 4.0, size=shape).astype(s["dtype"])
    return out

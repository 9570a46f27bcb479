"""Evaluation configuration (owned by ``mobilevla.eval``)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class EvalConfig:
    suite: str = "r2r"  # r2r | rxr | quard | g1
    split: str = "val_unseen"
    episodes: int = 20
    workers: int = 1
    action_interface: str = "decoder"  # decoder | parsing
    success_distance_m: float = 3.0
    dtw: str = "exact"  # exact | fast

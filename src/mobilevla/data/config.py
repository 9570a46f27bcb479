"""Data-engine configuration (owned by ``mobilevla.data``)."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class DataConfig:
    teacher: str = "template"  # template | openai
    # Granularity mix, the paper's 18K episode : 78K step : 38K navigation.
    mix: dict[str, float] = field(default_factory=lambda: {"episode": 18.0, "step": 78.0, "nav": 38.0})
    episodes: int = 40  # simulator expert episodes to annotate (train split only)
    concurrency: int = 4
    prompt_version: str = "v1"
    seed: int = 0

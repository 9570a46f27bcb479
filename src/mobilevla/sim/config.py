"""Simulator configuration (owned by ``mobilevla.sim``)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class SimConfig:
    robot: str = "go2"  # go2 | g1
    image_size: int = 128  # square RGB-D frames, 64..640 px
    control_period_s: float = 0.25  # one decision = one control period (the paper's ~4 Hz)
    physics_timestep_s: float = 0.005
    shadows: bool = False  # off: ~10x faster on a CPU renderer
    reflections: bool = False
    min_rooms: int = 1
    max_rooms: int = 6
    action_rule: str = "clamp"  # clamp | reject: what a step does with out-of-range / non-finite commands
    max_steps: int = 500  # VLN-CE's episode step limit

    def __post_init__(self) -> None:
        if self.robot not in ("go2", "g1"):
            raise ValueError(f"robot must be go2 or g1, got {self.robot!r}")
        if not 16 <= self.image_size <= 640:
            raise ValueError(f"image_size must be in 16..640, got {self.image_size}")
        if self.control_period_s <= 0:
            raise ValueError("control_period_s must be > 0")
        if self.action_rule not in ("clamp", "reject"):
            raise ValueError(f"action_rule must be clamp or reject, got {self.action_rule!r}")

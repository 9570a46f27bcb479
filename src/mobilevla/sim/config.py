"""Simulator configuration (owned by ``mobilevla.sim``)."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class SimConfig:
    robot: str = "go2"  # go2 | g1 (default robot for sampled episodes; an EpisodeSpec names its own)
    image_size: int = 128  # square RGB-D frames, 64..640 px
    control_period_s: float = 0.25  # one decision = one control period (the paper's ~4 Hz)
    physics_timestep_s: float = 0.005
    shadows: bool = False  # off: ~10x faster on a CPU renderer
    reflections: bool = False
    min_rooms: int = 1
    max_rooms: int = 6
    action_rule: str = "clamp"  # clamp | reject: what a step does with out-of-range / non-finite commands
    max_steps: int = 500  # VLN-CE's episode step limit
    render: bool = True  # False: no RGB-D / points (observations carry a blank frame), for fast rollouts
    n_points: int = 1024  # points per cloud (deterministic subsample)
    point_colors: bool = True  # points are [N, 6] xyz + rgb 0..1 (else [N, 3])
    nav_resolution_m: float = 0.05
    forward_step_m: float = 0.25  # discrete VLN-CE actions
    turn_step_deg: float = 15.0
    view_range_m: float = 6.0  # objects farther than this are not "in view"

    def __post_init__(self) -> None:
        if self.robot not in ("go2", "g1"):
            raise ValueError(f"robot must be go2 or g1, got {self.robot!r}")
        if not 16 <= self.image_size <= 640:
            raise ValueError(f"image_size must be in 16..640, got {self.image_size}")
        if not (math.isfinite(self.control_period_s) and self.control_period_s > 0):
            raise ValueError("control_period_s must be > 0")
        if not (0 < self.physics_timestep_s <= self.control_period_s):
            raise ValueError(f"physics_timestep_s must be in (0, control_period_s], got {self.physics_timestep_s}")
        if self.action_rule not in ("clamp", "reject"):
            raise ValueError(f"action_rule must be clamp or reject, got {self.action_rule!r}")
        if self.n_points < 1:
            raise ValueError(f"n_points must be >= 1, got {self.n_points}")
        if not 0.01 <= self.nav_resolution_m <= 0.5:
            raise ValueError(f"nav_resolution_m must be in 0.01..0.5, got {self.nav_resolution_m}")
        if self.forward_step_m <= 0 or self.turn_step_deg <= 0:
            raise ValueError("forward_step_m and turn_step_deg must be > 0")

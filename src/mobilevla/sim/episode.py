"""Episode specs (JSON round trip) and a sampler of navigation episodes over generated scenes."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from ..types import Pose2D

TASKS_BUILTIN = ("nav", "nav_object", "pick", "pick_place")


@dataclass
class EpisodeSpec:
    """One episode: a scene (seed + options), a robot, a start pose and a goal.

    goal_xy: a point goal (world frame, m); goal_object_id: an object of the scene's semantic
    map (geodesic distances then go to the free point nearest to it). task: "nav" (reach the
    goal and STOP), "nav_object", "pick" / "pick_place" (G1), or any name another module
    defines, with its own ``params``. held_object: an object the robot carries at the start.
    reference_path: xy waypoints of the expert's shortest path (filled by the sampler).
    """

    episode_id: str
    scene_seed: int
    robot: str = "go2"
    split: str = "train"
    start: Pose2D = field(default_factory=lambda: Pose2D(0.0, 0.0, 0.0))
    goal_xy: tuple[float, float] | None = None
    goal_object_id: str | None = None
    goal_radius_m: float = 3.0
    instruction: str = ""
    task: str = "nav"
    params: dict[str, Any] = field(default_factory=dict)
    max_steps: int = 500
    scene_options: dict[str, Any] = field(default_factory=dict)
    held_object: str | None = None
    reference_path: list[list[float]] | None = None

    def __post_init__(self) -> None:
        if isinstance(self.start, dict):
            self.start = Pose2D(**self.start)
        elif isinstance(self.start, (list, tuple)):
            self.start = Pose2D(*[float(v) for v in self.start])
        if self.goal_xy is not None:
            self.goal_xy = (float(self.goal_xy[0]), float(self.goal_xy[1]))
        self.validate()

    def validate(self) -> None:
        def bad(msg: str) -> None:
            raise ValueError(f"episode {self.episode_id!r}: {msg}")

        if not isinstance(self.episode_id, str) or not self.episode_id:
            raise ValueError(f"episode_id must be a non-empty string, got {self.episode_id!r}")
        if isinstance(self.scene_seed, bool) or not isinstance(self.scene_seed, (int, np.integer)) or self.scene_seed < 0:
            bad(f"scene_seed must be a non-negative integer, got {self.scene_seed!r}")
        if self.robot not in ("go2", "g1"):
            bad(f"robot must be go2 or g1, got {self.robot!r}")
        if not all(math.isfinite(v) for v in self.start.to_list()):
            bad(f"start pose must be finite, got {self.start}")
        if self.goal_xy is not None and not all(math.isfinite(v) for v in self.goal_xy):
            bad(f"goal_xy must be finite, got {self.goal_xy}")
        if self.task in ("nav", "nav_object", "pick", "pick_place") and self.goal_xy is None and self.goal_object_id is None:
            bad(f"task {self.task!r} needs goal_xy or goal_object_id")
        if not (math.isfinite(self.goal_radius_m) and self.goal_radius_m > 0):
            bad(f"goal_radius_m must be > 0, got {self.goal_radius_m}")
        if not isinstance(self.max_steps, int) or self.max_steps < 1:
            bad(f"max_steps must be a positive integer, got {self.max_steps!r}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["start"] = {"x": self.start.x, "y": self.start.y, "yaw": self.start.yaw}
        d["goal_xy"] = list(self.goal_xy) if self.goal_xy is not None else None
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "EpisodeSpec":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"episode {d.get('episode_id', '?')!r}: unknown field(s) {unknown}")
        return cls(**d)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), allow_nan=False)

    @classmethod
    def from_json(cls, text: str) -> "EpisodeSpec":
        return cls.from_dict(json.loads(text))


def sample_episodes(
    split: str,
    n: int,
    robot: str = "go2",
    *,
    n_scenes: int | None = None,
    seed: int = 0,
    scene_options: dict[str, Any] | None = None,
    min_geodesic_m: float = 1.5,
    max_geodesic_m: float = 12.0,
    goal_radius_m: float = 3.0,
    max_steps: int = 500,
    nav_resolution: float = 0.05,
) -> list[EpisodeSpec]:
    """``n`` point-goal navigation episodes (goal next to a named piece of furniture) spread over
    ``n_scenes`` scenes of ``split`` (default: one scene per 5 episodes). Deterministic."""
    from .scenes import SPLITS, scene_seeds

    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; known: {list(SPLITS)}")
    n_scenes = n_scenes or max(1, math.ceil(n / 5))
    out: list[EpisodeSpec] = []
    for s_i, scene_seed in enumerate(scene_seeds(split, n_scenes)):
        want = n // n_scenes + (1 if s_i < n % n_scenes else 0)
        if want:
            out += sample_episodes_in_scene(scene_seed, want, robot, split=split, seed=seed, scene_options=scene_options,
                                            min_geodesic_m=min_geodesic_m, max_geodesic_m=max_geodesic_m,
                                            goal_radius_m=goal_radius_m, max_steps=max_steps, nav_resolution=nav_resolution)
    return out


def sample_episodes_in_scene(
    scene_seed: int,
    n: int,
    robot: str = "go2",
    *,
    split: str = "train",
    seed: int = 0,
    scene_options: dict[str, Any] | None = None,
    min_geodesic_m: float = 1.5,
    max_geodesic_m: float = 12.0,
    goal_radius_m: float = 3.0,
    max_steps: int = 500,
    nav_resolution: float = 0.05,
) -> list[EpisodeSpec]:
    """``n`` navigation episodes in one scene (fewer if the scene is too small for the distance range)."""
    from .navgrid import NavGrid
    from .robots import get_robot
    from .scenes import SPLITS, generate_scene

    spec = get_robot(robot)
    scene = generate_scene(scene_seed, split if split in SPLITS else None, scene_options)
    grid = NavGrid.for_scene(scene, spec.nav_radius, nav_resolution, z_range=spec.collision_z_range(spec.stand_z))
    comp = grid.largest_component()
    # starts leave room to turn on the spot (the Go2 is longer than it is wide)
    turn_r = spec.collision_half_length + spec.collision_radius if spec.collision == "capsule_x" else spec.collision_radius
    turn_grid = NavGrid.for_scene(scene, max(turn_r + 0.03, spec.nav_radius), nav_resolution, z_range=spec.collision_z_range(spec.stand_z))
    start_mask = comp & turn_grid.free
    if not start_mask.any():
        start_mask = comp
    split_no = SPLITS.index(split) if split in SPLITS else len(SPLITS)
    rng = np.random.default_rng([seed, split_no, scene_seed])
    targets = [o for o in scene.objects if o.kind in ("furniture", "obstacle")]
    out: list[EpisodeSpec] = []
    tries = 0
    while len(out) < n and tries < 200 * n:
        tries += 1
        start = grid.sample_free(rng, start_mask)
        if targets and rng.random() < 0.8:
            obj = targets[int(rng.integers(len(targets)))]
            goal = grid.nearest_free(obj.position[:2])
            if not comp[grid.cell(goal)]:
                continue
            instr = f"Walk to the {obj.color} {obj.category.replace('_', ' ')} in the {obj.room.replace('_', ' ')} and stop there."
        else:
            goal = grid.sample_free(rng, comp)
            room = scene.room_at(*goal)
            instr = f"Go into the {room.type.replace('_', ' ')} and stop." if room else "Go to the goal and stop."
        d = grid.geodesic_distance(start, goal)
        if not (min_geodesic_m <= d <= max_geodesic_m):
            continue
        path = grid.shortest_path(start, goal)
        yaw = float(rng.uniform(-math.pi, math.pi))
        out.append(
            EpisodeSpec(
                episode_id=f"{split}-{scene_seed}-{len(out)}", scene_seed=int(scene_seed), robot=robot, split=split,
                start=Pose2D(float(start[0]), float(start[1]), yaw), goal_xy=(float(goal[0]), float(goal[1])),
                goal_radius_m=goal_radius_m, instruction=instr, task="nav", max_steps=max_steps,
                scene_options=dict(scene_options or {}), reference_path=[[round(float(x), 4), round(float(y), 4)] for x, y in path],
            )
        )
    return out


__all__ = ["EpisodeSpec", "sample_episodes", "sample_episodes_in_scene"]

"""Generated R2R-CE- and RxR-CE-style navigation suites on the simulator's procedural scenes.

Deterministic from (suite, split, index), and stable: episode ``k`` (0-based) of a split is
the same episode whatever count or offset is asked for. It lies in scene
``scene_seeds(split, ...)[k // episodes_per_scene]`` (val_unseen and test scenes are disjoint
from train; val_seen reuses train scenes with new episodes), its id is ``k + 1``, and its
random draws are seeded from (scene seed, k, split, suite) only,
start and goal are drawn on the Go2's navigation grid with a geodesic distance in
``[min_geodesic_m, max_geodesic_m]``, the reference path is the grid's shortest path, the dense
``_gt`` locations come from tracing it with VLN-CE's discrete actions (0.25 m; 15 degree turns
for R2R-CE, 30 for RxR-CE), and the instruction is generated from the path and the scene's
semantic map (``mobilevla.tasks.instructions``).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from .instructions import generate_instruction, scene_map
from .pathgeom import follow_discrete
from .vln import VLNEpisode, gt_entry

SUITE_STYLE = {"r2r": "r2r", "rxr": "rxr"}
TURN_DEG = {"r2r": 15.0, "rxr": 30.0}
_SPLIT_SALT = {"train": 11, "val_seen": 23, "val_unseen": 37, "test": 41}


@dataclass(frozen=True)
class VLNSuiteOptions:
    episodes_per_scene: int = 2
    min_rooms: int = 2
    max_rooms: int = 4
    min_geodesic_m: float = 4.0
    max_geodesic_m: float = 14.0
    robot: str = "go2"


# The demo's small suite: 2-3 rooms and goals 5-9 m away, so the goal is usually in another
# room and the 3 m success radius is not reached by chance, with a 100-step budget (25 s at
# 4 Hz; the expert needs 25-45 steps). ``mobilevla eval run --shape tiny`` plays it.
TINY = VLNSuiteOptions(episodes_per_scene=2, min_rooms=2, max_rooms=3, min_geodesic_m=5.0, max_geodesic_m=9.0)
TINY_MAX_STEPS = 100
SHAPES = {"standard": VLNSuiteOptions(), "tiny": TINY}


def scene_options(opt: VLNSuiteOptions) -> dict[str, Any]:
    return {"min_rooms": opt.min_rooms, "max_rooms": opt.max_rooms}


@lru_cache(maxsize=8)
def scene_and_grid(seed: int, split: str, min_rooms: int, max_rooms: int, robot: str):
    """The scene and its navigation grid for ``robot`` (cached: several episodes share a scene)."""
    from ..sim.navgrid import NavGrid
    from ..sim.robots import get_robot
    from ..sim.scenes import generate_scene

    scene = generate_scene(seed, split, {"min_rooms": min_rooms, "max_rooms": max_rooms})
    spec = get_robot(robot)
    grid = NavGrid.for_scene(scene, spec.nav_radius, z_range=spec.collision_z_range(spec.stand_z))
    return scene, grid


def generate_vln_suite(
    suite: str, split: str, n: int, opt: VLNSuiteOptions | None = None, offset: int = 0
) -> tuple[list[VLNEpisode], dict[str, dict[str, Any]]]:
    """Episodes ``offset .. offset + n - 1`` of ``suite`` (r2r | rxr) on ``split``, and their
    ``_gt`` entries. Episode ``k`` does not depend on ``n`` or ``offset`` (``episode_scene_seed``)."""
    if suite not in SUITE_STYLE:
        raise ValueError(f"VLN suite must be r2r or rxr, got {suite!r}")
    if n < 0 or offset < 0:
        raise ValueError(f"n and offset must be >= 0, got n={n}, offset={offset}")
    opt = opt or VLNSuiteOptions()
    episodes: list[VLNEpisode] = []
    gt: dict[str, dict[str, Any]] = {}
    for k in range(offset, offset + n):
        seed = episode_scene_seed(split, k, opt)
        ep, entry = copy.deepcopy(_cached_episode(suite, split, k, seed, opt))  # the caller's own copy
        episodes.append(ep)
        gt[ep.episode_id] = entry
    return episodes, gt


@lru_cache(maxsize=4096)
def _cached_episode(suite: str, split: str, k: int, seed: int, opt: VLNSuiteOptions):
    """``_one_episode``, once per process: the demo asks for its training episodes when it records
    them and again for their instructions' parts (``experiments.episodes.instruction_parts``)."""
    return _one_episode(suite, split, k, seed, opt)


def episode_scene_seed(split: str, k: int, opt: VLNSuiteOptions) -> int:
    """The scene of episode ``k`` (0-based) of ``split``: ``episodes_per_scene`` consecutive
    episodes share one scene."""
    from ..sim.scenes import scene_seeds

    i = k // max(1, opt.episodes_per_scene)
    return scene_seeds(split, i + 1)[i]


def _one_episode(suite: str, split: str, k: int, seed: int, opt: VLNSuiteOptions):
    scene, grid = scene_and_grid(seed, split, opt.min_rooms, opt.max_rooms, opt.robot)
    rng = np.random.default_rng([seed, k, _SPLIT_SALT.get(split, 0), 1 if suite == "r2r" else 2])
    mask = grid.largest_component()
    best = None
    for _ in range(200):
        a = grid.sample_free(rng, mask)
        b = grid.sample_free(rng, mask)
        d = grid.geodesic_distance(a, b)
        if opt.min_geodesic_m <= d <= opt.max_geodesic_m:
            best = (a, b, d)
            break
        if best is None or (math.isfinite(d) and abs(d - opt.min_geodesic_m) < abs(best[2] - opt.min_geodesic_m)):
            best = (a, b, d)
    a, b, d = best
    path = grid.shortest_path(a, b)
    yaw = float(rng.uniform(-math.pi, math.pi))
    smap = scene_map(scene)
    ins = generate_instruction(smap, path, yaw, style=SUITE_STYLE[suite], seed=int(rng.integers(1 << 30)))
    actions, poses = follow_discrete(path, yaw, turn_deg=TURN_DEG[suite])
    eid = str(k + 1)
    extra = {"language": "en-US", "instruction_id": k + 1} if suite == "rxr" else {}
    ep = VLNEpisode(
        episode_id=eid,
        scene_id=f"mobilevla/{split}/{seed}",
        start_xyz=(float(a[0]), float(a[1]), 0.0),
        start_yaw=yaw,
        goal_xyz=(float(b[0]), float(b[1]), 0.0),
        instruction=ins.text,
        reference_path=[(float(p[0]), float(p[1]), 0.0) for p in path],
        geodesic_distance=round(float(d), 4),
        info={"style": ins.style, "landmarks": ins.landmarks, "goal_landmark": ins.goal_landmark, "scene_options": scene_options(opt), "robot": opt.robot,
              "instruction_parts": [[t, round(u, 4)] for t, u in ins.parts]},
        instruction_extra=extra,
    )
    return ep, gt_entry(poses, actions)

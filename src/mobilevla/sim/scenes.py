"""Procedural indoor scenes: apartments of 1 to 6 rooms joined by doorways, furnished by room
type, with small graspable objects on surfaces and free-standing obstacles.

A ``Scene`` is plain data (rooms, walls, doors, objects) produced deterministically from a
seed; ``mobilevla.sim.world`` turns it into an ``MjSpec``. Only numpy is imported here.

Layout: rooms are the cells of a 1x1 .. 3x2 grid (shared column widths and row depths, so walls
line up), filled row by row so they stay contiguous, joined by a random spanning tree of
doorways (plus a few extra doors). Furniture footprints are axis-aligned (yaw a multiple of
90 degrees); every gap between two pieces, or between a free-standing piece and a wall, is at
least ``SceneOptions.min_gap_m`` so that a robot of nav radius up to 0.25 m can pass.

World frame: x east, y north, z up, metres; the floor is z = 0.
"""

from __future__ import annotations

import numpy as np

from .catalog import (
    CATALOG,
    CEILING_HEIGHT,
    COLORS,
    FLOOR_RGBA,
    MATERIALS,
    OBSTACLES,
    ROOM_FURNITURE,
    ROOM_TYPES,
    SMALL_OBJECTS,
    WALL_HEIGHT,
    WALL_THICKNESS,
    Furniture,
    rgba,
)
from .scene_layout import furnish, layout_rooms, low_bars, place_obstacles, place_small_objects, room_of
from .scene_model import Door, Room, Scene, SceneObject, SceneOptions, Wall

SPLITS = ("train", "val_seen", "val_unseen", "test")
# Scene seed ranges: train and val_seen share scenes (val_seen = scenes seen in training,
# new episodes); val_unseen and test are disjoint ranges (VLN-CE's convention).
_SEED_BASE = {"train": 0, "val_unseen": 900_000, "test": 950_000}
_SEED_RANGE = 50_000


def scene_seeds(split: str, n: int) -> list[int]:
    """``n`` scene seeds of a split. train and val_seen share scenes (val_seen = the first ``n``
    train scenes, visited with new episodes); val_unseen and test are disjoint from train."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; known: {list(SPLITS)}")
    if not 0 <= n <= _SEED_RANGE:
        raise ValueError(f"n must be in 0..{_SEED_RANGE}, got {n}")
    base = _SEED_BASE["train" if split == "val_seen" else split]
    return [base + i for i in range(n)]


def split_of_seed(seed: int) -> str:
    """The split range a seed belongs to: ``train`` (also used by val_seen), ``val_unseen`` or ``test``."""
    for name, base in _SEED_BASE.items():
        if base <= seed < base + _SEED_RANGE:
            return name
    raise ValueError(f"scene seed {seed} is outside every split range {_SEED_BASE} (+{_SEED_RANGE})")


def generate_scene(seed: int, split: str | None = None, options: SceneOptions | dict | None = None) -> Scene:
    """Generate the apartment of ``seed`` (deterministic). ``split`` (optional) is checked
    against the seed's range so that val_unseen scenes can never be train scenes."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"scene seed must be a non-negative integer, got {seed!r}")
    seed = int(seed)
    if split is not None:
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; known: {list(SPLITS)}")
        expected = "train" if split == "val_seen" else split
        if split_of_seed(seed) != expected:
            raise ValueError(f"scene seed {seed} belongs to split range {split_of_seed(seed)!r}, not {split!r}; use scene_seeds({split!r}, n)")
    opt = options if isinstance(options, SceneOptions) else SceneOptions.from_dict(options)
    opt.validate()
    rng = np.random.default_rng([seed, 0x5CE7E])
    rooms, walls, doors = layout_rooms(rng, opt)
    objects: list[SceneObject] = []
    if opt.low_bars:
        objects += low_bars(rng, doors, rooms, opt)
    if opt.furniture:
        furnish(rng, rooms, doors, objects, opt)
    if opt.obstacles:
        place_obstacles(rng, rooms, doors, objects, opt)
    if opt.furniture:
        place_small_objects(rng, objects, opt)
    for i, d in enumerate(opt.extra_objects):
        d = dict(d)
        d.setdefault("object_id", f"extra_{i}")
        o = SceneObject.from_dict(d)
        r = room_of(rooms, o.position[0], o.position[1])
        if r is not None:
            o.room, o.room_id = o.room or r.type, o.room_id or r.room_id
        objects.append(o)
    ids = [o.object_id for o in objects]
    dupes = sorted({i for i in ids if ids.count(i) > 1})
    if dupes:
        raise ValueError(f"scene {seed}: duplicate object ids {dupes}")
    return Scene(seed=seed, split=split, rooms=rooms, walls=walls, doors=doors, objects=objects, options=opt)


__all__ = [
    "SPLITS", "CATALOG", "COLORS", "ROOM_TYPES", "SMALL_OBJECTS", "SceneOptions", "Room", "Door", "Wall",
    "SceneObject", "Scene", "scene_seeds", "split_of_seed", "generate_scene", "rgba",
    "WALL_THICKNESS", "WALL_HEIGHT", "CEILING_HEIGHT", "FLOOR_RGBA", "MATERIALS", "OBSTACLES", "ROOM_FURNITURE", "Furniture",
]

"""The data a scene is: ``SceneOptions`` (what to generate), ``Room``, ``Door``, ``Wall``,
``SceneObject`` (one object of the semantic map) and ``Scene``. Plain data, JSON-safe.

World frame: x east, y north, z up, metres; the floor is z = 0.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from .catalog import COLORS, WALL_HEIGHT, WALL_THICKNESS


@dataclass
class SceneOptions:
    """What to generate. JSON-safe (``EpisodeSpec.scene_options`` carries it as a dict)."""

    n_rooms: int | None = None  # None: drawn from min_rooms..max_rooms
    min_rooms: int = 1
    max_rooms: int = 6
    room_size: tuple[float, float] | None = None  # exact (width, depth) of every room, m
    furniture: bool = True
    max_small_per_surface: int = 2
    obstacles: bool = True
    low_bars: int = 0  # bars across interior doorways (crawl under them)
    low_bar_height_m: float = 0.33  # underside of a low bar
    min_gap_m: float = 0.55
    extra_objects: list[dict[str, Any]] = field(default_factory=list)  # SceneObject dicts

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> "SceneOptions":
        d = dict(d or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"scene options: unknown key(s) {unknown}; known: {sorted(known)}")
        if d.get("room_size") is not None:
            d["room_size"] = tuple(float(v) for v in d["room_size"])
        opt = cls(**d)
        opt.validate()
        return opt

    def validate(self) -> None:
        if not 1 <= self.min_rooms <= self.max_rooms <= 6:
            raise ValueError(f"scene options: need 1 <= min_rooms <= max_rooms <= 6, got {self.min_rooms}..{self.max_rooms}")
        if self.n_rooms is not None and not 1 <= int(self.n_rooms) <= 6:
            raise ValueError(f"scene options: n_rooms must be 1..6, got {self.n_rooms}")
        if self.room_size is not None:
            if len(self.room_size) != 2 or not all(math.isfinite(v) and 1.5 <= v <= 30 for v in self.room_size):
                raise ValueError(f"scene options: room_size must be (width, depth) in 1.5..30 m, got {self.room_size}")
        if self.low_bars < 0 or not 0.15 <= self.low_bar_height_m <= 1.5:
            raise ValueError("scene options: low_bars must be >= 0 and low_bar_height_m in 0.15..1.5 m")
        if not 0.0 <= self.min_gap_m <= 3.0:
            raise ValueError(f"scene options: min_gap_m must be in 0..3 m, got {self.min_gap_m}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        if d["room_size"] is not None:
            d["room_size"] = list(d["room_size"])
        return d


@dataclass
class Room:
    room_id: str  # e.g. "room_2"
    type: str  # e.g. "kitchen"
    bounds: tuple[float, float, float, float]  # interior x0, y0, x1, y1 (m)

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        x0, y0, x1, y1 = self.bounds
        return x0 - margin <= x <= x1 + margin and y0 - margin <= y <= y1 + margin


@dataclass
class Door:
    rooms: tuple[str, str]
    center: tuple[float, float]
    width: float
    axis: str  # "x": the doorway lies in a wall running along x (pass through it along y)


@dataclass
class Wall:
    bounds: tuple[float, float, float, float]  # x0, y0, x1, y1 footprint
    height: float = WALL_HEIGHT


@dataclass
class SceneObject:
    """One object of the semantic map.

    position: centre of the object's bounding box, world frame (m); size: full extents in the
    object's own frame (length x, depth y, height z); yaw about z (rad). ``z_min`` is the bottom
    of its collision volume (a low bar floats above the floor); ``collides`` says whether it
    blocks the robot; ``on_surface`` names the object it rests on.
    """

    object_id: str
    category: str
    color: str
    room: str  # room type, e.g. "kitchen" (room_id in ``room_id``)
    position: tuple[float, float, float]
    yaw: float
    size: tuple[float, float, float]
    graspable: bool = False
    on_surface: str | None = None
    kind: str = "furniture"  # furniture | small | obstacle | bar | custom
    material: str = "wood"
    shape: str = "box"  # box | cylinder | sphere (small objects and custom ones)
    collides: bool = True
    room_id: str = ""
    surfaces: tuple[float, ...] = ()  # absolute heights of support surfaces (m)

    def footprint(self) -> tuple[float, float, float, float]:
        """Axis-aligned footprint x0, y0, x1, y1 (exact for yaw a multiple of 90 degrees)."""
        c, s = abs(math.cos(self.yaw)), abs(math.sin(self.yaw))
        hx = 0.5 * (c * self.size[0] + s * self.size[1])
        hy = 0.5 * (s * self.size[0] + c * self.size[1])
        return (self.position[0] - hx, self.position[1] - hy, self.position[0] + hx, self.position[1] + hy)

    @property
    def z_min(self) -> float:
        return self.position[2] - 0.5 * self.size[2]

    @property
    def z_max(self) -> float:
        return self.position[2] + 0.5 * self.size[2]

    def to_dict(self) -> dict[str, Any]:
        return {
            "object_id": self.object_id, "category": self.category, "color": self.color, "room": self.room,
            "room_id": self.room_id, "position": [round(float(v), 4) for v in self.position],
            "yaw": round(float(self.yaw), 4), "size": [round(float(v), 4) for v in self.size],
            "graspable": self.graspable, "on_surface": self.on_surface, "kind": self.kind,
            "material": self.material, "shape": self.shape, "collides": self.collides,
            "surfaces": [round(float(v), 4) for v in self.surfaces],
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SceneObject":
        need = ("object_id", "category", "position", "size")
        missing = [k for k in need if k not in d]
        if missing:
            raise ValueError(f"scene object {d.get('object_id', '?')!r}: missing field(s) {missing}")
        pos, size = d["position"], d["size"]
        if len(pos) != 3 or len(size) != 3:
            raise ValueError(f"scene object {d['object_id']!r}: position and size need 3 numbers each")
        if not all(math.isfinite(float(v)) for v in list(pos) + list(size)) or min(size) <= 0:
            raise ValueError(f"scene object {d['object_id']!r}: position must be finite and size positive, got {pos} {size}")
        shape = d.get("shape", "box")
        if shape not in ("box", "cylinder", "sphere"):
            raise ValueError(f"scene object {d['object_id']!r}: shape must be box|cylinder|sphere, got {shape!r}")
        color = d.get("color", "gray")
        if color not in COLORS:
            raise ValueError(f"scene object {d['object_id']!r}: unknown colour {color!r}; known: {sorted(COLORS)}")
        return cls(
            object_id=str(d["object_id"]), category=str(d["category"]), color=color, room=str(d.get("room", "")),
            position=tuple(float(v) for v in pos), yaw=float(d.get("yaw", 0.0)), size=tuple(float(v) for v in size),
            graspable=bool(d.get("graspable", False)), on_surface=d.get("on_surface"), kind=str(d.get("kind", "custom")),
            material=str(d.get("material", "plastic")), shape=shape, collides=bool(d.get("collides", True)),
            room_id=str(d.get("room_id", "")), surfaces=tuple(float(v) for v in d.get("surfaces", ())),
        )


@dataclass
class Scene:
    seed: int
    split: str | None
    rooms: list[Room]
    walls: list[Wall]
    doors: list[Door]
    objects: list[SceneObject]
    options: SceneOptions

    @property
    def scene_id(self) -> str:
        return f"apt-{self.seed:06d}"

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        xs = [w.bounds[0] for w in self.walls] + [w.bounds[2] for w in self.walls]
        ys = [w.bounds[1] for w in self.walls] + [w.bounds[3] for w in self.walls]
        return (min(xs), min(ys), max(xs), max(ys))

    def object(self, object_id: str) -> SceneObject:
        for o in self.objects:
            if o.object_id == object_id:
                return o
        raise KeyError(f"scene {self.scene_id} has no object {object_id!r}")

    def room_at(self, x: float, y: float) -> Room | None:
        for r in self.rooms:
            if r.contains(x, y, margin=WALL_THICKNESS / 2 + 1e-6):
                return r
        return None

    def blocking(self, z_range: tuple[float, float] | None = None) -> list[tuple[float, float, float, float]]:
        """Footprints of everything that blocks a body spanning ``z_range`` (None: any height)."""
        out = [w.bounds for w in self.walls]
        for o in self.objects:
            if not o.collides:
                continue
            if z_range is not None and (o.z_max <= z_range[0] or o.z_min >= z_range[1]):
                continue
            out.append(o.footprint())
        return out

    def semantic_map(self) -> dict[str, Any]:
        """JSON-safe description: rooms, doors, walls and every object (category, colour, room, pose, size)."""
        return {
            "scene_id": self.scene_id,
            "seed": self.seed,
            "split": self.split,
            "bounds": [round(v, 4) for v in self.bounds],
            "rooms": [{"room_id": r.room_id, "type": r.type, "bounds": [round(v, 4) for v in r.bounds]} for r in self.rooms],
            "doors": [{"rooms": list(d.rooms), "center": [round(v, 4) for v in d.center], "width": round(d.width, 4), "axis": d.axis} for d in self.doors],
            "walls": [[round(v, 4) for v in w.bounds] for w in self.walls],
            "objects": [o.to_dict() for o in self.objects],
            "options": self.options.to_dict(),
        }


__all__ = ["SceneOptions", "Room", "Door", "Wall", "SceneObject", "Scene"]

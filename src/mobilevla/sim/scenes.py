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

import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

SPLITS = ("train", "val_seen", "val_unseen", "test")
# Scene seed ranges: train and val_seen share scenes (val_seen = scenes seen in training,
# new episodes); val_unseen and test are disjoint ranges (VLN-CE's convention).
_SEED_BASE = {"train": 0, "val_unseen": 900_000, "test": 950_000}
_SEED_RANGE = 50_000

WALL_THICKNESS = 0.10
WALL_HEIGHT = 2.50
CEILING_HEIGHT = 2.50

ROOM_TYPES = ("living_room", "bedroom", "kitchen", "bathroom", "office", "dining_room", "hallway")

# room type -> furniture to try, in order (first ones matter most)
ROOM_FURNITURE: dict[str, tuple[str, ...]] = {
    "living_room": ("sofa", "tv", "coffee_table", "armchair", "shelf", "plant", "lamp"),
    "bedroom": ("bed", "nightstand", "wardrobe", "desk", "chair", "plant"),
    "kitchen": ("counter", "fridge", "table", "chair", "chair", "cabinet"),
    "bathroom": ("toilet", "sink", "cabinet"),
    "office": ("desk", "chair", "shelf", "cabinet", "plant"),
    "dining_room": ("table", "chair", "chair", "chair", "cabinet", "plant"),
    "hallway": ("shelf", "plant", "cabinet"),
}
FLOOR_RGBA = {
    "living_room": (0.62, 0.52, 0.40, 1),
    "bedroom": (0.55, 0.45, 0.38, 1),
    "kitchen": (0.80, 0.80, 0.78, 1),
    "bathroom": (0.75, 0.82, 0.85, 1),
    "office": (0.50, 0.50, 0.52, 1),
    "dining_room": (0.60, 0.48, 0.35, 1),
    "hallway": (0.58, 0.56, 0.50, 1),
}

COLORS: dict[str, tuple[float, float, float]] = {
    "red": (0.80, 0.12, 0.12),
    "green": (0.15, 0.62, 0.22),
    "blue": (0.15, 0.30, 0.80),
    "yellow": (0.92, 0.82, 0.15),
    "white": (0.93, 0.93, 0.92),
    "black": (0.08, 0.08, 0.08),
    "gray": (0.50, 0.50, 0.52),
    "brown": (0.45, 0.28, 0.13),
    "orange": (0.95, 0.50, 0.10),
    "purple": (0.50, 0.20, 0.65),
    "pink": (0.95, 0.55, 0.70),
    "beige": (0.85, 0.78, 0.62),
}
MATERIALS = ("wood", "metal", "fabric", "plastic")


@dataclass(frozen=True)
class Furniture:
    """Catalog entry: size ranges (length x depth x height, m), placement, support surfaces."""

    size_min: tuple[float, float, float]
    size_max: tuple[float, float, float]
    placement: str  # wall | center | corner
    surfaces: tuple[float, ...] = ()  # support heights as fractions of the height (1.0 = top)
    colors: tuple[str, ...] = tuple(COLORS)
    materials: tuple[str, ...] = MATERIALS


CATALOG: dict[str, Furniture] = {
    "bed": Furniture((1.9, 1.4, 0.55), (2.1, 1.8, 0.60), "wall", (), ("white", "blue", "gray", "beige", "pink"), ("fabric",)),
    "sofa": Furniture((1.8, 0.8, 0.80), (2.3, 0.95, 0.90), "wall", (), ("gray", "blue", "green", "brown", "red", "beige"), ("fabric",)),
    "armchair": Furniture((0.75, 0.75, 0.80), (0.9, 0.9, 0.90), "center", (), ("gray", "blue", "green", "brown", "red", "beige"), ("fabric",)),
    "table": Furniture((1.0, 0.7, 0.72), (1.5, 0.9, 0.78), "center", (1.0,), ("brown", "white", "black", "beige"), ("wood", "metal")),
    "coffee_table": Furniture((0.9, 0.5, 0.40), (1.2, 0.6, 0.46), "center", (1.0,), ("brown", "white", "black"), ("wood",)),
    "desk": Furniture((1.1, 0.6, 0.73), (1.5, 0.7, 0.76), "wall", (1.0,), ("brown", "white", "black", "gray"), ("wood", "metal")),
    "chair": Furniture((0.45, 0.45, 0.85), (0.5, 0.5, 0.95), "center", (), tuple(COLORS), ("wood", "plastic", "metal")),
    "shelf": Furniture((0.8, 0.32, 1.6), (1.2, 0.40, 1.8), "wall", (0.25, 0.5, 0.75), ("brown", "white", "black", "gray"), ("wood", "metal")),
    "cabinet": Furniture((0.6, 0.42, 0.80), (1.0, 0.50, 0.95), "wall", (1.0,), ("brown", "white", "gray", "blue", "green"), ("wood",)),
    "counter": Furniture((1.6, 0.6, 0.88), (2.4, 0.65, 0.92), "wall", (1.0,), ("white", "gray", "black", "beige"), ("wood", "metal")),
    "tv": Furniture((1.0, 0.40, 1.05), (1.4, 0.45, 1.20), "wall", (), ("black",), ("plastic",)),
    "plant": Furniture((0.35, 0.35, 0.8), (0.5, 0.5, 1.3), "corner", (), ("green",), ("plastic",)),
    "lamp": Furniture((0.3, 0.3, 1.4), (0.4, 0.4, 1.6), "corner", (), ("white", "black", "yellow", "gray"), ("metal",)),
    "fridge": Furniture((0.65, 0.65, 1.75), (0.75, 0.70, 1.90), "wall", (), ("white", "gray", "black"), ("metal",)),
    "wardrobe": Furniture((1.0, 0.55, 1.9), (1.5, 0.62, 2.1), "wall", (), ("brown", "white", "beige"), ("wood",)),
    "nightstand": Furniture((0.42, 0.38, 0.50), (0.50, 0.42, 0.60), "wall", (1.0,), ("brown", "white", "black"), ("wood",)),
    "toilet": Furniture((0.40, 0.62, 0.72), (0.45, 0.70, 0.80), "wall", (), ("white",), ("plastic",)),
    "sink": Furniture((0.55, 0.45, 0.82), (0.70, 0.50, 0.88), "wall", (1.0,), ("white", "gray"), ("plastic",)),
}
OBSTACLES: dict[str, Furniture] = {
    "box": Furniture((0.35, 0.35, 0.35), (0.6, 0.6, 0.6), "center", (), ("brown", "beige", "white", "gray"), ("wood",)),
    "bin": Furniture((0.30, 0.30, 0.45), (0.40, 0.40, 0.65), "center", (), ("gray", "blue", "green", "black"), ("plastic",)),
    "stool": Furniture((0.35, 0.35, 0.45), (0.40, 0.40, 0.55), "center", (), tuple(COLORS), ("wood", "plastic")),
}
# small graspable objects: shape and size range (full extents, m)
SMALL_OBJECTS: dict[str, tuple[str, tuple[float, float, float], tuple[float, float, float]]] = {
    "cup": ("cylinder", (0.07, 0.07, 0.09), (0.09, 0.09, 0.11)),
    "bottle": ("cylinder", (0.06, 0.06, 0.20), (0.08, 0.08, 0.26)),
    "can": ("cylinder", (0.066, 0.066, 0.12), (0.07, 0.07, 0.125)),
    "box": ("box", (0.08, 0.08, 0.08), (0.14, 0.14, 0.12)),
    "ball": ("sphere", (0.09, 0.09, 0.09), (0.14, 0.14, 0.14)),
    "book": ("box", (0.15, 0.21, 0.03), (0.18, 0.25, 0.05)),
}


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


# --------------------------------------------------------------------------------------
# seeds and splits
# --------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------
# generation
# --------------------------------------------------------------------------------------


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
    rooms, walls, doors = _layout(rng, opt)
    objects: list[SceneObject] = []
    if opt.low_bars:
        objects += _low_bars(rng, doors, rooms, opt)
    if opt.furniture:
        _furnish(rng, rooms, doors, objects, opt)
    if opt.obstacles:
        _place_obstacles(rng, rooms, doors, objects, opt)
    if opt.furniture:
        _place_small_objects(rng, objects, opt)
    for i, d in enumerate(opt.extra_objects):
        d = dict(d)
        d.setdefault("object_id", f"extra_{i}")
        o = SceneObject.from_dict(d)
        r = _room_of(rooms, o.position[0], o.position[1])
        if r is not None:
            o.room, o.room_id = o.room or r.type, o.room_id or r.room_id
        objects.append(o)
    ids = [o.object_id for o in objects]
    dupes = sorted({i for i in ids if ids.count(i) > 1})
    if dupes:
        raise ValueError(f"scene {seed}: duplicate object ids {dupes}")
    return Scene(seed=seed, split=split, rooms=rooms, walls=walls, doors=doors, objects=objects, options=opt)


def _room_of(rooms: list[Room], x: float, y: float) -> Room | None:
    for r in rooms:
        if r.contains(x, y, margin=WALL_THICKNESS / 2 + 1e-6):
            return r
    return None


def _layout(rng: np.random.Generator, opt: SceneOptions) -> tuple[list[Room], list[Wall], list[Door]]:
    n = int(opt.n_rooms) if opt.n_rooms is not None else int(rng.integers(opt.min_rooms, opt.max_rooms + 1))
    rows = 1 if n <= 2 else 2
    cols = n if n <= 2 else math.ceil(n / 2)
    if opt.room_size is not None:
        widths = np.full(cols, opt.room_size[0])
        depths = np.full(rows, opt.room_size[1])
    else:
        widths = rng.uniform(3.2, 5.2, size=cols)
        depths = rng.uniform(3.2, 4.6, size=rows)
    xs = np.concatenate([[0.0], np.cumsum(widths)])
    ys = np.concatenate([[0.0], np.cumsum(depths)])
    cells = [(i % cols, i // cols) for i in range(n)]  # (col, row), row by row: contiguous
    others = [t for t in ROOM_TYPES if t != "living_room"]
    order = list(rng.permutation(others))
    types = ["living_room"] + [str(order[i % len(order)]) for i in range(n - 1)]
    t = WALL_THICKNESS / 2
    rooms = [
        Room(f"room_{k}", types[k], (xs[c] + t, ys[r] + t, xs[c + 1] - t, ys[r + 1] - t)) for k, (c, r) in enumerate(cells)
    ]
    index = {cell: k for k, cell in enumerate(cells)}
    # spanning tree of doorways by a random depth-first walk, then a few extra doors
    adj = {k: [index[(c + dc, r + dr)] for dc, dr in ((1, 0), (-1, 0), (0, 1), (0, -1)) if (c + dc, r + dr) in index] for k, (c, r) in enumerate(cells)}
    edges: set[tuple[int, int]] = set()
    seen, stack = {0}, [0]
    while stack:
        k = stack[-1]
        nxt = [j for j in adj[k] if j not in seen]
        if not nxt:
            stack.pop()
            continue
        j = int(nxt[int(rng.integers(len(nxt)))])
        edges.add((min(k, j), max(k, j)))
        seen.add(j)
        stack.append(j)
    for k in adj:
        for j in adj[k]:
            if k < j and (k, j) not in edges and rng.random() < 0.25:
                edges.add((k, j))
    doors: list[Door] = []
    walls: list[Wall] = []
    # horizontal boundaries (walls running along x at y = ys[r]) and vertical ones (along y at x = xs[c])
    for r in range(rows + 1):
        for c in range(cols):
            a, b = index.get((c, r - 1)), index.get((c, r))
            if a is None and b is None:
                continue
            x0, x1, y = xs[c] - t, xs[c + 1] + t, ys[r]
            door = None
            if a is not None and b is not None and (min(a, b), max(a, b)) in edges:
                w = float(rng.uniform(0.9, 1.2))
                cx = float(rng.uniform(xs[c] + 0.35 + w / 2, xs[c + 1] - 0.35 - w / 2))
                door = Door((rooms[a].room_id, rooms[b].room_id), (cx, float(y)), w, "x")
                doors.append(door)
            walls += _wall_segments("x", x0, x1, y, door)
    for c in range(cols + 1):
        for r in range(rows):
            a, b = index.get((c - 1, r)), index.get((c, r))
            if a is None and b is None:
                continue
            y0, y1, x = ys[r] - t, ys[r + 1] + t, xs[c]
            door = None
            if a is not None and b is not None and (min(a, b), max(a, b)) in edges:
                w = float(rng.uniform(0.9, 1.2))
                cy = float(rng.uniform(ys[r] + 0.35 + w / 2, ys[r + 1] - 0.35 - w / 2))
                door = Door((rooms[a].room_id, rooms[b].room_id), (float(x), cy), w, "y")
                doors.append(door)
            walls += _wall_segments("y", y0, y1, x, door)
    return rooms, walls, doors


def _wall_segments(axis: str, a0: float, a1: float, at: float, door: Door | None) -> list[Wall]:
    t = WALL_THICKNESS / 2
    spans = [(a0, a1)]
    if door is not None:
        dc = door.center[0] if axis == "x" else door.center[1]
        spans = [(a0, dc - door.width / 2), (dc + door.width / 2, a1)]
    out = []
    for s0, s1 in spans:
        if s1 - s0 < 1e-3:
            continue
        out.append(Wall((s0, at - t, s1, at + t)) if axis == "x" else Wall((at - t, s0, at + t, s1)))
    return out


def _door_zones(doors: list[Door], clear: float = 0.25, depth: float = 1.0) -> list[tuple[float, float, float, float]]:
    zones = []
    for d in doors:
        half = d.width / 2 + clear
        if d.axis == "x":
            zones.append((d.center[0] - half, d.center[1] - depth, d.center[0] + half, d.center[1] + depth))
        else:
            zones.append((d.center[0] - depth, d.center[1] - half, d.center[0] + depth, d.center[1] + half))
    return zones


def _gap(a: tuple[float, float, float, float], b: tuple[float, float, float, float]) -> float:
    """Separation between two axis-aligned rectangles (0 when they touch or overlap)."""
    dx = max(b[0] - a[2], a[0] - b[2], 0.0)
    dy = max(b[1] - a[3], a[1] - b[3], 0.0)
    return math.hypot(dx, dy)


def _overlaps(a, b) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _draw_size(rng: np.random.Generator, f: Furniture) -> tuple[float, float, float]:
    return tuple(float(rng.uniform(lo, hi)) for lo, hi in zip(f.size_min, f.size_max))


def _furnish(rng, rooms, doors, objects, opt: SceneOptions) -> None:
    zones = _door_zones(doors)
    counter = 0
    for room in rooms:
        tables: list[SceneObject] = []
        for cat in ROOM_FURNITURE[room.type]:
            f = CATALOG[cat]
            o = None
            for _ in range(25):
                size = _draw_size(rng, f)
                if cat == "chair" and tables and rng.random() < 0.8:
                    cand = _beside(rng, room, tables[int(rng.integers(len(tables)))], size)
                else:
                    cand = _candidate(rng, room, f.placement, size)
                if cand is None:
                    continue
                (x, y), yaw = cand
                color = str(f.colors[int(rng.integers(len(f.colors)))])
                mat = str(f.materials[int(rng.integers(len(f.materials)))])
                o = SceneObject(
                    f"{cat}_{counter}", cat, color, room.type, (x, y, size[2] / 2), yaw, size,
                    kind="furniture", material=mat, room_id=room.room_id, surfaces=tuple(h * size[2] for h in f.surfaces),
                )
                if _fits(o, room, objects, zones, opt, allow_touch=tables if cat == "chair" else ()):
                    break
                o = None
            if o is not None:
                objects.append(o)
                counter += 1
                if cat in ("table", "desk"):
                    tables.append(o)


def _candidate(rng, room: Room, placement: str, size) -> tuple[tuple[float, float], float] | None:
    x0, y0, x1, y1 = room.bounds
    L, D = size[0], size[1]
    if placement == "center":
        yaw = float(rng.choice([0.0, math.pi / 2]))
        hx, hy = (L / 2, D / 2) if yaw == 0.0 else (D / 2, L / 2)
        m = 0.6
        if x1 - x0 < 2 * (hx + m) or y1 - y0 < 2 * (hy + m):
            return None
        return (float(rng.uniform(x0 + hx + m, x1 - hx - m)), float(rng.uniform(y0 + hy + m, y1 - hy - m))), yaw
    side = int(rng.integers(4))  # 0 south, 1 north, 2 west, 3 east: back against that wall
    yaw = (0.0, math.pi, -math.pi / 2, math.pi / 2)[side]
    along = (x0, x1) if side < 2 else (y0, y1)
    if along[1] - along[0] < L + 0.02:
        return None
    if placement == "corner":
        a = along[0] + L / 2 if rng.random() < 0.5 else along[1] - L / 2
    else:
        a = float(rng.uniform(along[0] + L / 2, along[1] - L / 2))
    if side == 0:
        return (a, y0 + D / 2), yaw
    if side == 1:
        return (a, y1 - D / 2), yaw
    if side == 2:
        return (x0 + D / 2, a), yaw
    return (x1 - D / 2, a), yaw


def _beside(rng, room: Room, table: SceneObject, size) -> tuple[tuple[float, float], float] | None:
    fx0, fy0, fx1, fy1 = table.footprint()
    side = int(rng.integers(4))
    g = 0.05 + size[1] / 2
    if side == 0:
        return (float(rng.uniform(fx0 + 0.25, fx1 - 0.25)), fy0 - g), 0.0  # chair faces +y (the table)
    if side == 1:
        return (float(rng.uniform(fx0 + 0.25, fx1 - 0.25)), fy1 + g), math.pi
    if side == 2:
        return (fx0 - g, float(rng.uniform(fy0 + 0.25, fy1 - 0.25))), -math.pi / 2
    return (fx1 + g, float(rng.uniform(fy0 + 0.25, fy1 - 0.25))), math.pi / 2


def _fits(o: SceneObject, room: Room, objects, zones, opt: SceneOptions, allow_touch=()) -> bool:
    fp = o.footprint()
    x0, y0, x1, y1 = room.bounds
    if fp[0] < x0 - 1e-6 or fp[1] < y0 - 1e-6 or fp[2] > x1 + 1e-6 or fp[3] > y1 + 1e-6:
        return False
    # a free-standing piece keeps the gap from the walls (or touches them)
    wall_gaps = (fp[0] - x0, fp[1] - y0, x1 - fp[2], y1 - fp[3])
    if any(1e-3 < g < opt.min_gap_m for g in wall_gaps):
        return False
    if any(_overlaps(fp, z) for z in zones):
        return False
    for other in objects:
        if other.kind == "small":
            continue
        g = _gap(fp, other.footprint())
        if other in allow_touch and g < opt.min_gap_m and not _overlaps(fp, other.footprint()):
            continue
        if g < opt.min_gap_m:
            return False
    return True


def _place_obstacles(rng, rooms, doors, objects, opt: SceneOptions) -> None:
    zones = _door_zones(doors)
    k = 0
    for room in rooms:
        if rng.random() > 0.6:
            continue
        cat = str(rng.choice(list(OBSTACLES)))
        f = OBSTACLES[cat]
        for _ in range(20):
            size = _draw_size(rng, f)
            if cat in ("bin", "stool"):
                size = (size[0], size[0], size[2])
            cand = _candidate(rng, room, "center", size)
            if cand is None:
                continue
            (x, y), yaw = cand
            o = SceneObject(
                f"obstacle_{k}", cat, str(f.colors[int(rng.integers(len(f.colors)))]), room.type, (x, y, size[2] / 2), yaw, size,
                kind="obstacle", material=str(f.materials[0]), shape="cylinder" if cat in ("bin", "stool") else "box", room_id=room.room_id,
            )
            if _fits(o, room, objects, zones, opt):
                objects.append(o)
                k += 1
                break


def _place_small_objects(rng, objects, opt: SceneOptions) -> None:
    k = 0
    supports = [o for o in objects if o.surfaces and o.kind == "furniture"]
    cats = list(SMALL_OBJECTS)
    for sup in supports:
        for h in sup.surfaces:
            n = int(rng.integers(0, opt.max_small_per_surface + 1))
            placed: list[tuple[float, float]] = []
            for _ in range(n):
                cat = cats[int(rng.integers(len(cats)))]
                shape, lo, hi = SMALL_OBJECTS[cat]
                size = tuple(float(rng.uniform(a, b)) for a, b in zip(lo, hi))
                if shape == "cylinder":
                    size = (size[0], size[0], size[2])
                if shape == "sphere":
                    size = (size[0], size[0], size[0])
                # local coordinates on the top: along the length, and near the front edge (+y local)
                L, D = sup.size[0], sup.size[1]
                u = float(rng.uniform(-L / 2 + 0.1, L / 2 - 0.1))
                v = float(D / 2 - 0.12 - rng.uniform(0.0, min(0.15, max(D / 2 - 0.15, 0.0))))
                c, s = math.cos(sup.yaw), math.sin(sup.yaw)
                x, y = sup.position[0] + c * u - s * v, sup.position[1] + s * u + c * v
                if any(math.hypot(x - px, y - py) < 0.18 for px, py in placed):
                    continue
                placed.append((x, y))
                color = str(list(COLORS)[int(rng.integers(len(COLORS)))])
                objects.append(
                    SceneObject(
                        f"{cat}_s{k}", cat, color, sup.room, (x, y, h + size[2] / 2), float(rng.uniform(-math.pi, math.pi)), size,
                        graspable=True, on_surface=sup.object_id, kind="small", material="plastic", shape=shape,
                        collides=False, room_id=sup.room_id,
                    )
                )
                k += 1


def _low_bars(rng, doors: list[Door], rooms: list[Room], opt: SceneOptions) -> list[SceneObject]:
    """Bars across ``opt.low_bars`` doorways, their underside at ``low_bar_height_m``."""
    out = []
    order = list(rng.permutation(len(doors))) if doors else []
    for i, k in enumerate(order[: opt.low_bars]):
        d = doors[int(k)]
        h0 = opt.low_bar_height_m
        size = (d.width + 0.02, 0.06, 0.06)
        yaw = 0.0 if d.axis == "x" else math.pi / 2
        r = _room_of(rooms, d.center[0], d.center[1])
        out.append(
            SceneObject(f"bar_{i}", "bar", "orange", r.type if r else "", (d.center[0], d.center[1], h0 + 0.03), yaw, size,
                        kind="bar", material="metal", room_id=r.room_id if r else "")
        )
    return out


def rgba(color: str, alpha: float = 1.0) -> tuple[float, float, float, float]:
    r, g, b = COLORS[color]
    return (r, g, b, alpha)


__all__ = [
    "SPLITS", "CATALOG", "COLORS", "ROOM_TYPES", "SMALL_OBJECTS", "SceneOptions", "Room", "Door", "Wall",
    "SceneObject", "Scene", "scene_seeds", "split_of_seed", "generate_scene", "rgba",
]

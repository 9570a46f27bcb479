"""How a scene is generated, step by step (``sim.scenes.generate_scene`` calls these in order):
the rooms on a grid joined by doorways (``layout_rooms``), low bars across doorways
(``low_bars``), furniture by room type (``furnish``), free-standing obstacles
(``place_obstacles``) and small objects on support surfaces (``place_small_objects``). Every
gap between two pieces, or between a free-standing piece and a wall, is at least
``SceneOptions.min_gap_m``. Each step draws from the scene's one random generator, in this order.
"""

from __future__ import annotations

import math

import numpy as np

from .catalog import CATALOG, COLORS, OBSTACLES, ROOM_FURNITURE, ROOM_TYPES, SMALL_OBJECTS, WALL_THICKNESS, Furniture
from .scene_model import Door, Room, SceneObject, SceneOptions, Wall


def room_of(rooms: list[Room], x: float, y: float) -> Room | None:
    for r in rooms:
        if r.contains(x, y, margin=WALL_THICKNESS / 2 + 1e-6):
            return r
    return None


def layout_rooms(rng: np.random.Generator, opt: SceneOptions) -> tuple[list[Room], list[Wall], list[Door]]:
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


def furnish(rng, rooms, doors, objects, opt: SceneOptions) -> None:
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


def place_obstacles(rng, rooms, doors, objects, opt: SceneOptions) -> None:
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


def place_small_objects(rng, objects, opt: SceneOptions) -> None:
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


def low_bars(rng, doors: list[Door], rooms: list[Room], opt: SceneOptions) -> list[SceneObject]:
    """Bars across ``opt.low_bars`` doorways, their underside at ``low_bar_height_m``."""
    out = []
    order = list(rng.permutation(len(doors))) if doors else []
    for i, k in enumerate(order[: opt.low_bars]):
        d = doors[int(k)]
        h0 = opt.low_bar_height_m
        size = (d.width + 0.02, 0.06, 0.06)
        yaw = 0.0 if d.axis == "x" else math.pi / 2
        r = room_of(rooms, d.center[0], d.center[1])
        out.append(
            SceneObject(f"bar_{i}", "bar", "orange", r.type if r else "", (d.center[0], d.center[1], h0 + 0.03), yaw, size,
                        kind="bar", material="metal", room_id=r.room_id if r else "")
        )
    return out


__all__ = ["room_of", "layout_rooms", "low_bars", "furnish", "place_obstacles", "place_small_objects"]

"""What the procedural scenes are built from: wall dimensions, room types and their furniture,
the furniture and obstacle catalog (size ranges, placement, support surfaces), small graspable
objects, colours and materials. Plain data; only the standard library is imported."""

from __future__ import annotations

from dataclasses import dataclass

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


def rgba(color: str, alpha: float = 1.0) -> tuple[float, float, float, float]:
    r, g, b = COLORS[color]
    return (r, g, b, alpha)


__all__ = ["WALL_THICKNESS", "WALL_HEIGHT", "CEILING_HEIGHT", "ROOM_TYPES", "ROOM_FURNITURE", "FLOOR_RGBA", "COLORS",
           "MATERIALS", "Furniture", "CATALOG", "OBSTACLES", "SMALL_OBJECTS", "rgba"]

"""Navigation grid: occupancy inflated by the robot's radius, geodesic distances, shortest paths.

Cells are ``resolution`` metres square; row i is y, column j is x. A cell is blocked when any
obstacle footprint overlaps it, or when its centre lies within ``radius`` of a blocked cell.
Geodesic distances come from Dijkstra on a 16-connected grid (steps (0,1), (1,1), (1,2) and
their mirrors; a diagonal or knight step also needs the cells it cuts through to be free),
whose worst-case overestimate of a straight line is 2.7 % (at 13.3 degrees off an axis); paths
are then shortened by string pulling (line of sight on the grid). ``docs/sim.md`` reports the
error measured against exact continuous shortest paths.

Only numpy and scipy are imported here.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from typing import Iterable, Sequence

import numpy as np
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

Rect = tuple[float, float, float, float]  # x0, y0, x1, y1

# (di, dj, cells it cuts through) for one octant-symmetric half; mirrored below
_BASE_MOVES = [
    (0, 1, ()),
    (1, 1, ((0, 1), (1, 0))),
    (1, 2, ((0, 1), (1, 1))),
    (2, 1, ((1, 0), (1, 1))),
]


def _moves() -> list[tuple[int, int, float, tuple[tuple[int, int], ...]]]:
    out = set()
    res = []
    for di, dj, cut in _BASE_MOVES:
        for si in (1, -1):
            for sj in (1, -1):
                for swap in (False, True):
                    a, b = (dj, di) if swap else (di, dj)
                    c = tuple(((cj, ci) if swap else (ci, cj)) for ci, cj in cut)
                    m = (si * a, sj * b, tuple((si * ci, sj * cj) for ci, cj in c))
                    if (m[0], m[1]) in out or (m[0], m[1]) == (0, 0):
                        continue
                    out.add((m[0], m[1]))
                    res.append((m[0], m[1], math.hypot(m[0], m[1]), m[2]))
    return res


MOVES = _moves()  # 16 moves


class NavGrid:
    """Occupancy grid of one scene for one robot radius (and body height range)."""

    def __init__(
        self,
        bounds: Rect,
        obstacles: Iterable[Rect],
        radius: float,
        resolution: float = 0.05,
        free_regions: Iterable[Rect] | None = None,
        cache_size: int = 8,
    ):
        if not (math.isfinite(radius) and radius >= 0):
            raise ValueError(f"NavGrid radius must be finite and >= 0, got {radius}")
        if not (0.005 <= resolution <= 1.0):
            raise ValueError(f"NavGrid resolution must be in 0.005..1 m, got {resolution}")
        x0, y0, x1, y1 = bounds
        if not x1 > x0 or not y1 > y0:
            raise ValueError(f"NavGrid bounds must have x1 > x0 and y1 > y0, got {bounds}")
        self.resolution = float(resolution)
        self.radius = float(radius)
        self.origin = (float(x0), float(y0))
        self.shape = (int(math.ceil((y1 - y0) / resolution)), int(math.ceil((x1 - x0) / resolution)))
        H, W = self.shape
        if free_regions is None:
            occ = np.zeros((H, W), dtype=bool)
        else:
            occ = np.ones((H, W), dtype=bool)
            for r in free_regions:
                self._fill(occ, r, False, inner=True)
        for r in obstacles:
            self._fill(occ, r, True)
        self.occupied = occ  # bool [H, W] raw footprints
        if radius > 0:
            dist = ndimage.distance_transform_edt(~occ) * resolution  # centre to nearest blocked centre
            self.blocked = occ | (dist < radius + 0.5 * resolution)
        else:
            self.blocked = occ.copy()
        self.free = ~self.blocked  # bool [H, W]
        self._nearest = ndimage.distance_transform_edt(self.blocked, return_distances=False, return_indices=True)  # [2, H, W]
        self._build_graph()
        self._cache: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._cache_size = cache_size

    # ---------------------------------------------------------------- construction
    @classmethod
    def for_scene(cls, scene, radius: float, resolution: float = 0.05, z_range: tuple[float, float] | None = None) -> "NavGrid":
        """The grid of a ``Scene``: free inside rooms and doorways, minus what blocks a body spanning ``z_range``."""
        from .scenes import WALL_THICKNESS

        x0, y0, x1, y1 = scene.bounds
        free = [r.bounds for r in scene.rooms]
        for d in scene.doors:
            t = WALL_THICKNESS
            if d.axis == "x":
                free.append((d.center[0] - d.width / 2, d.center[1] - t, d.center[0] + d.width / 2, d.center[1] + t))
            else:
                free.append((d.center[0] - t, d.center[1] - d.width / 2, d.center[0] + t, d.center[1] + d.width / 2))
        return cls((x0 - 0.1, y0 - 0.1, x1 + 0.1, y1 + 0.1), scene.blocking(z_range), radius, resolution, free_regions=free)

    def _fill(self, grid: np.ndarray, r: Rect, value: bool, inner: bool = False) -> None:
        """Set the cells a rectangle overlaps (``inner``: the cells whose centres it contains)."""
        res, (ox, oy) = self.resolution, self.origin
        if inner:
            j0, j1 = math.ceil((r[0] - ox) / res - 0.5), math.floor((r[2] - ox) / res - 0.5) + 1
            i0, i1 = math.ceil((r[1] - oy) / res - 0.5), math.floor((r[3] - oy) / res - 0.5) + 1
        else:
            j0, j1 = math.floor((r[0] - ox) / res + 1e-9), math.ceil((r[2] - ox) / res - 1e-9)
            i0, i1 = math.floor((r[1] - oy) / res + 1e-9), math.ceil((r[3] - oy) / res - 1e-9)
        H, W = grid.shape
        i0, i1, j0, j1 = max(i0, 0), min(i1, H), max(j0, 0), min(j1, W)
        if i1 > i0 and j1 > j0:
            grid[i0:i1, j0:j1] = value

    def _build_graph(self) -> None:
        H, W = self.shape
        free = self.free
        ids = -np.ones((H, W), dtype=np.int64)
        ids[free] = np.arange(int(free.sum()))
        self._ids = ids
        self._cells = np.argwhere(free)  # [n, 2] (i, j)
        rows, cols, w = [], [], []
        for di, dj, cost, cut in MOVES:
            ok = free.copy()
            ok &= _shift(free, di, dj)
            for ci, cj in cut:
                ok &= _shift(free, ci, cj)
            src = ids[ok]
            dst = _shift_vals(ids, di, dj)[ok]
            rows.append(src)
            cols.append(dst)
            w.append(np.full(src.shape, cost * self.resolution))
        n = len(self._cells)
        self._graph = csr_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))

    # ---------------------------------------------------------------- cells
    def cell(self, xy: Sequence[float]) -> tuple[int, int]:
        j = int(math.floor((xy[0] - self.origin[0]) / self.resolution))
        i = int(math.floor((xy[1] - self.origin[1]) / self.resolution))
        return (min(max(i, 0), self.shape[0] - 1), min(max(j, 0), self.shape[1] - 1))

    def center(self, cell: tuple[int, int]) -> tuple[float, float]:
        return (self.origin[0] + (cell[1] + 0.5) * self.resolution, self.origin[1] + (cell[0] + 0.5) * self.resolution)

    def is_free(self, xy: Sequence[float]) -> bool:
        x, y = xy[0], xy[1]
        j = math.floor((x - self.origin[0]) / self.resolution)
        i = math.floor((y - self.origin[1]) / self.resolution)
        return 0 <= i < self.shape[0] and 0 <= j < self.shape[1] and bool(self.free[i, j])

    def nearest_free(self, xy: Sequence[float]) -> tuple[float, float]:
        i, j = self.cell(xy)
        if self.free[i, j]:
            return (float(xy[0]), float(xy[1]))
        ni, nj = self._nearest[0, i, j], self._nearest[1, i, j]
        return self.center((int(ni), int(nj)))

    def components(self) -> tuple[np.ndarray, int]:
        """Connected components of free space (8-connected): labels int [H, W] (0 = blocked), count."""
        return ndimage.label(self.free, structure=np.ones((3, 3), dtype=int))

    def largest_component(self) -> np.ndarray:
        labels, n = self.components()
        if n == 0:
            return np.zeros(self.shape, dtype=bool)
        sizes = np.bincount(labels.ravel())[1:]
        return labels == (1 + int(np.argmax(sizes)))

    def sample_free(self, rng: np.random.Generator, mask: np.ndarray | None = None) -> tuple[float, float]:
        cells = np.argwhere(self.free if mask is None else (mask & self.free))
        if len(cells) == 0:
            raise ValueError("NavGrid has no free cell to sample")
        i, j = cells[int(rng.integers(len(cells)))]
        return self.center((int(i), int(j)))

    # ---------------------------------------------------------------- distances
    def _field(self, goal: Sequence[float]) -> tuple[np.ndarray, np.ndarray, int]:
        gx, gy = self.nearest_free(goal)
        gi, gj = self.cell((gx, gy))
        node = int(self._ids[gi, gj])
        if node < 0:
            raise ValueError(f"goal {tuple(goal)} has no free cell nearby")
        if node in self._cache:
            self._cache.move_to_end(node)
            d, pred = self._cache[node]
        else:
            d, pred = dijkstra(self._graph, directed=False, indices=node, return_predecessors=True)
            self._cache[node] = (d, pred)
            if len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
        return d, pred, node

    def distance_field(self, goal: Sequence[float]) -> np.ndarray:
        """float64 [H, W] geodesic metres from every free cell to ``goal`` (inf where unreachable or blocked)."""
        d, _, _ = self._field(goal)
        out = np.full(self.shape, np.inf)
        out[self._cells[:, 0], self._cells[:, 1]] = d
        return out

    def geodesic_distance(self, a: Sequence[float], b: Sequence[float], smooth: bool = False, connected: bool = False) -> float:
        """Geodesic metres from ``a`` to ``b`` (inf when unreachable). A point in a blocked cell is
        first moved to the nearest free cell and the straight offset is added. Default: the
        16-connected distance field (O(1) per query once the goal's field is cached);
        ``smooth=True``: the length of the string-pulled path (closer to the continuous
        shortest path, about 1-10 ms per query).

        ``connected=True``: never inf. When ``a``'s nearest free cell is not connected to ``b``
        (a pocket of free space, or an inflated margin the robot was pressed into), ``a`` is
        moved to the nearest cell (Euclidean) that *is* connected to ``b``'s cell and the
        straight offset is added, so the value is finite and continuous as the robot moves."""
        if smooth:
            p = self.shortest_path(a, b)
            if p or not connected:
                return path_length(p) if p else math.inf
        d, _, _ = self._field(b)
        fa = self.nearest_free(a)
        node = int(self._ids[self.cell(fa)])
        far = node < 0 or not math.isfinite(d[node])
        if far and not connected:
            return math.inf
        extra = math.dist(self.nearest_free(b), (b[0], b[1]))
        if far:
            k, off = self._nearest_connected(d, a)
            return float(d[k]) + off + extra
        return float(d[node]) + math.dist(fa, (a[0], a[1])) + extra

    def _nearest_connected(self, d: np.ndarray, a: Sequence[float]) -> tuple[int, float]:
        """(node, straight metres from ``a`` to its centre) of the nearest node with finite ``d``."""
        reach = np.nonzero(np.isfinite(d))[0]
        cells = self._cells[reach]
        cx = self.origin[0] + (cells[:, 1] + 0.5) * self.resolution
        cy = self.origin[1] + (cells[:, 0] + 0.5) * self.resolution
        dist = np.hypot(cx - a[0], cy - a[1])
        k = int(np.argmin(dist))
        return int(reach[k]), float(dist[k])

    def shortest_path(self, a: Sequence[float], b: Sequence[float], smooth: bool = True) -> list[tuple[float, float]]:
        """Waypoints from ``a`` to ``b`` (world xy), string-pulled when ``smooth``; [] when unreachable."""
        d, pred, goal_node = self._field(b)
        fa = self.nearest_free(a)
        node = int(self._ids[self.cell(fa)])
        if node < 0 or not math.isfinite(d[node]):
            return []
        cells = [node]
        while cells[-1] != goal_node:
            p = int(pred[cells[-1]])
            if p < 0:
                return []
            cells.append(p)
        pts = [self.center(tuple(self._cells[c])) for c in cells]
        pts[0] = fa
        pts[-1] = self.nearest_free(b)
        if smooth and len(pts) > 2:
            pts = self._string_pull(pts)
        out = [(float(a[0]), float(a[1]))] if math.dist(fa, (a[0], a[1])) > 1e-9 else []
        out += pts
        if math.dist(pts[-1], (b[0], b[1])) > 1e-9:
            out.append((float(b[0]), float(b[1])))
        return out

    def _string_pull(self, pts: list[tuple[float, float]]) -> list[tuple[float, float]]:
        out = [pts[0]]
        i = 0
        n = len(pts)
        while i < n - 1:
            # farthest visible point (binary-ish scan from the end would skip corners; scan forward)
            j = i + 1
            k = min(n - 1, i + 1)
            while k < n and self.line_free(pts[i], pts[k]):
                j = k
                k += 1
            out.append(pts[j])
            i = j
        return out

    def line_free(self, a: Sequence[float], b: Sequence[float]) -> bool:
        """True when every sample along segment ab (every res/3) lies in a free cell."""
        L = math.dist(a, b)
        n = max(2, int(L / (self.resolution / 3)) + 1)
        t = np.linspace(0.0, 1.0, n)
        x = a[0] + (b[0] - a[0]) * t
        y = a[1] + (b[1] - a[1]) * t
        j = np.floor((x - self.origin[0]) / self.resolution).astype(int)
        i = np.floor((y - self.origin[1]) / self.resolution).astype(int)
        if i.min() < 0 or j.min() < 0 or i.max() >= self.shape[0] or j.max() >= self.shape[1]:
            return False
        return bool(self.free[i, j].all())

    def free_distance(self, xy: Sequence[float], heading: float, max_m: float = 5.0, inflated: bool = False) -> float:
        """Metres from ``xy`` along ``heading`` to the first blocked cell (raw footprints unless ``inflated``)."""
        grid = self.blocked if inflated else self.occupied
        step = self.resolution / 2
        s = np.arange(step, max_m + step, step)
        x = xy[0] + np.cos(heading) * s
        y = xy[1] + np.sin(heading) * s
        j = np.floor((x - self.origin[0]) / self.resolution).astype(int)
        i = np.floor((y - self.origin[1]) / self.resolution).astype(int)
        inside = (i >= 0) & (j >= 0) & (i < self.shape[0]) & (j < self.shape[1])
        hit = ~inside
        hit[inside] = grid[i[inside], j[inside]]
        k = np.argmax(hit)
        return float(s[k]) if hit[k] else float(max_m)


def path_length(path: Sequence[Sequence[float]]) -> float:
    return float(sum(math.dist(path[k], path[k + 1]) for k in range(len(path) - 1)))


def _shift(a: np.ndarray, di: int, dj: int) -> np.ndarray:
    """out[i, j] = a[i + di, j + dj] (False outside)."""
    out = np.zeros_like(a, dtype=bool)
    H, W = a.shape
    src = a[max(di, 0): H + min(di, 0), max(dj, 0): W + min(dj, 0)]
    out[max(-di, 0): H - max(di, 0), max(-dj, 0): W - max(dj, 0)] = src
    return out


def _shift_vals(a: np.ndarray, di: int, dj: int) -> np.ndarray:
    out = -np.ones_like(a)
    H, W = a.shape
    src = a[max(di, 0): H + min(di, 0), max(dj, 0): W + min(dj, 0)]
    out[max(-di, 0): H - max(di, 0), max(-dj, 0): W - max(dj, 0)] = src
    return out


__all__ = ["NavGrid", "MOVES", "path_length"]

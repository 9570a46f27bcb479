"""Navigation grid: geodesics against brute force, against exact continuous paths, inflation."""

import heapq
import itertools
import math

import numpy as np
import pytest

from mobilevla.sim.navgrid import MOVES, NavGrid, path_length
from mobilevla.sim.scenes import generate_scene


def brute_force(free: np.ndarray, src: tuple[int, int], res: float) -> np.ndarray:
    """Plain Dijkstra over the same 16 moves, written independently with heapq."""
    H, W = free.shape
    dist = np.full((H, W), np.inf)
    dist[src] = 0.0
    pq = [(0.0, src)]
    while pq:
        d, (i, j) = heapq.heappop(pq)
        if d > dist[i, j]:
            continue
        for di, dj, cost, cut in MOVES:
            ni, nj = i + di, j + dj
            if not (0 <= ni < H and 0 <= nj < W and free[ni, nj]):
                continue
            if any(not (0 <= i + ci < H and 0 <= j + cj < W and free[i + ci, j + cj]) for ci, cj in cut):
                continue
            nd = d + cost * res
            if nd < dist[ni, nj] - 1e-12:
                dist[ni, nj] = nd
                heapq.heappush(pq, (nd, (ni, nj)))
    return dist


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_geodesic_matches_brute_force_on_small_grids(seed):
    rng = np.random.default_rng(seed)
    rects = []
    for _ in range(4):
        x, y = rng.uniform(0.2, 2.4, size=2)
        rects.append((x, y, x + rng.uniform(0.1, 0.6), y + rng.uniform(0.1, 0.6)))
    g = NavGrid((0, 0, 3.0, 3.0), rects, radius=0.1, resolution=0.1)
    goal_cell = tuple(int(v) for v in np.argwhere(g.free)[0])
    truth = brute_force(g.free, goal_cell, g.resolution)
    field = g.distance_field(g.center(goal_cell))
    finite = np.isfinite(truth)
    assert np.array_equal(finite, np.isfinite(field))
    assert np.allclose(field[finite], truth[finite], atol=1e-9)


def _visibility_shortest(a, b, rects):
    """Exact shortest path among axis-aligned rectangles (radius 0): visibility graph on corners."""
    def seg_hits(p, q, r):
        for t in np.linspace(0.0, 1.0, 400)[1:-1]:
            x, y = p[0] + (q[0] - p[0]) * t, p[1] + (q[1] - p[1]) * t
            if r[0] + 1e-6 < x < r[2] - 1e-6 and r[1] + 1e-6 < y < r[3] - 1e-6:
                return True
        return False
    eps = 1e-4
    corners = [(x, y) for r in rects for x, y in itertools.product((r[0] - eps, r[2] + eps), (r[1] - eps, r[3] + eps))]
    nodes = [a, b] + [c for c in corners if 0.0 < c[0] < 4.0 and 0.0 < c[1] < 4.0]  # the world is the 4 x 4 m box
    n = len(nodes)
    dist = [math.inf] * n
    dist[0] = 0.0
    pq = [(0.0, 0)]
    while pq:
        d, k = heapq.heappop(pq)
        if k == 1:
            return d
        if d > dist[k]:
            continue
        for m in range(n):
            if m != k and not any(seg_hits(nodes[k], nodes[m], r) for r in rects):
                nd = d + math.dist(nodes[k], nodes[m])
                if nd < dist[m]:
                    dist[m] = nd
                    heapq.heappush(pq, (nd, m))
    return math.inf


def test_geodesic_error_against_exact_continuous_paths():
    rects = [(1.0, -1.0, 1.3, 2.2), (2.2, 0.8, 2.5, 5.0)]  # two walls with gaps, open at opposite ends
    g = NavGrid((0, 0, 4.0, 4.0), rects, radius=0.0, resolution=0.05)
    rng = np.random.default_rng(0)
    errs, serrs = [], []
    for _ in range(12):
        a, b = g.sample_free(rng), g.sample_free(rng)
        exact = _visibility_shortest(a, b, rects)
        d = g.geodesic_distance(a, b)
        errs.append((d - exact) / max(exact, 1e-6))
        serrs.append((g.geodesic_distance(a, b, smooth=True) - exact) / max(exact, 1e-6))
        p = g.shortest_path(a, b)
        assert all(g.line_free(p[k], p[k + 1]) for k in range(len(p) - 1))
        assert path_length(p) >= exact - 0.08  # never shorter than the truth (up to the cell size)
    errs, serrs = np.array(errs), np.array(serrs)
    print(f"geodesic relative error vs exact: field mean {np.mean(errs):.4f} max {np.max(errs):.4f}; "
          f"smooth mean {np.mean(serrs):.4f} max {np.max(serrs):.4f} min {np.min(serrs):.4f}")
    assert np.all(errs > -0.02) and np.mean(errs) < 0.035 and np.max(errs) < 0.05  # 16-connected field
    assert np.mean(np.abs(serrs)) < 0.02 and np.max(np.abs(serrs)) < 0.04  # string-pulled path


def test_inflation_blocks_cells_near_obstacles():
    g = NavGrid((0, 0, 2, 2), [(0.9, 0.0, 1.1, 2.0)], radius=0.25, resolution=0.05)
    assert not g.is_free((0.7, 1.0)) and g.is_free((0.55, 1.0))
    assert math.isinf(g.geodesic_distance((0.3, 1.0), (1.7, 1.0)))
    assert g.shortest_path((0.3, 1.0), (1.7, 1.0)) == []


def test_scene_grid_is_connected_and_paths_stay_free():
    s = generate_scene(4)
    g = NavGrid.for_scene(s, 0.25)
    labels, n = g.components()
    sizes = np.bincount(labels.ravel())[1:] * g.resolution**2
    assert sizes.max() > 0.95 * sizes.sum()  # free space is essentially one piece
    rng = np.random.default_rng(1)
    comp = g.largest_component()
    for _ in range(5):
        a, b = g.sample_free(rng, comp), g.sample_free(rng, comp)
        p = g.shortest_path(a, b)
        assert p[0] == a and p[-1] == b
        assert all(g.line_free(p[k], p[k + 1]) for k in range(len(p) - 1))
        assert path_length(p) <= g.geodesic_distance(a, b) + 1e-6
        assert g.geodesic_distance(a, b) >= math.dist(a, b) - 1e-6

"""Plane geometry of a plant: wall boxes, a clearance map, and a reference shortest path.

Pure numpy: no engine imports. The clearance map answers "how far is this point from the
nearest wall?" in O(1), which is what both the OMPL validity checker and the world validation
need; the visibility-graph shortest path is the reference that planned paths are checked against.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

Point = tuple[float, float]

#: Memory one cell of a clearance map takes at its peak, in bytes: the float64 grid (8), its
#: rows as Python floats for O(1) lookups (32), and the masks a flood fill or the planner
#: derives from it (about 12). ``tests/test_inputs.py`` measures it.
CLEARANCE_BYTES_PER_CELL = 56
#: Cells computed at once while a clearance map is built: temporaries stay small and in cache.
_BLOCK_CELLS = 1 << 16


@dataclass(frozen=True)
class Box:
    """An axis-aligned or rotated wall box in the plane.

    Args:
        cx, cy: centre in metres.
        length_m: extent along the wall direction.
        thickness_m: extent across it.
        yaw_rad: direction of the wall.
    """

    cx: float
    cy: float
    length_m: float
    thickness_m: float
    yaw_rad: float

    def corners(self, grow_m: float = 0.0) -> list[Point]:
        """Corners of the box grown by ``grow_m`` on every side, counter-clockwise."""
        hl = self.length_m / 2 + grow_m
        ht = self.thickness_m / 2 + grow_m
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        out = []
        for lx, ly in ((-hl, -ht), (hl, -ht), (hl, ht), (-hl, ht)):
            out.append((self.cx + c * lx - s * ly, self.cy + s * lx + c * ly))
        return out


def distance_to_boxes(xs: np.ndarray, ys: np.ndarray, boxes: Sequence[Box]) -> np.ndarray:
    """Euclidean distance from each point to the nearest box surface (0 inside a box).

    ``xs`` and ``ys`` broadcast: a column of x and a row of y give the whole grid, with the
    per-axis terms computed once per row or column.
    """
    best = np.full(np.broadcast_shapes(np.shape(xs), np.shape(ys)), np.inf)
    for b in boxes:
        c, s = math.cos(b.yaw_rad), math.sin(b.yaw_rad)
        dx, dy = xs - b.cx, ys - b.cy
        lx = np.abs(c * dx + s * dy) - b.length_m / 2
        ly = np.abs(-s * dx + c * dy) - b.thickness_m / 2
        d = np.hypot(np.maximum(lx, 0.0), np.maximum(ly, 0.0))
        best = np.minimum(best, d)
    return best


def distance_to_polygon_edges(x: float, y: float, polygon: Sequence[Point]) -> float:
    """Distance (m) from (x, y) to the nearest edge of a closed polygon."""
    best = math.inf
    n = len(polygon)
    for i in range(n):
        (x1, y1), (x2, y2) = polygon[i], polygon[(i + 1) % n]
        dx, dy = x2 - x1, y2 - y1
        seg = dx * dx + dy * dy
        t = 0.0 if seg == 0 else max(0.0, min(1.0, ((x - x1) * dx + (y - y1) * dy) / seg))
        best = min(best, math.hypot(x - (x1 + t * dx), y - (y1 + t * dy)))
    return best


def grid_shape(bounds: tuple[float, float, float, float], resolution_m: float) -> tuple[int, int]:
    """Cells ``(nx, ny)`` of a grid of spacing ``resolution_m`` over ``bounds`` (m)."""
    xmin, ymin, xmax, ymax = bounds
    nx = int(math.ceil((xmax - xmin) / resolution_m)) + 1
    ny = int(math.ceil((ymax - ymin) / resolution_m)) + 1
    return nx, ny


def point_in_polygon(x: float, y: float, polygon: Sequence[Point]) -> bool:
    """Even-odd rule point-in-polygon test."""
    inside = False
    n = len(polygon)
    for i in range(n):
        x1, y1 = polygon[i]
        x2, y2 = polygon[(i + 1) % n]
        if (y1 > y) != (y2 > y):
            xc = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
            if xc > x:
                inside = not inside
    return inside


class ClearanceMap:
    """Distance to the nearest wall, sampled on a regular grid and looked up in O(1).

    Args:
        boxes: the wall boxes (outline walls included).
        bounds: (xmin, ymin, xmax, ymax) of the plant in metres.
        resolution_m: grid spacing; lookups are conservative by half a diagonal cell.
    """

    def __init__(
        self, boxes: Sequence[Box], bounds: tuple[float, float, float, float], resolution_m: float
    ) -> None:
        self.bounds = bounds
        self.resolution_m = resolution_m
        xmin, ymin = bounds[0], bounds[1]
        self.nx, self.ny = grid_shape(bounds, resolution_m)
        gx = xmin + resolution_m * np.arange(self.nx)
        gy = ymin + resolution_m * np.arange(self.ny)
        self.grid = np.empty((self.nx, self.ny))
        # Row blocks: the same values as one whole-grid pass, without its large temporaries.
        step = max(1, _BLOCK_CELLS // self.ny)
        for i0 in range(0, self.nx, step):
            self.grid[i0 : i0 + step] = distance_to_boxes(gx[i0 : i0 + step, None], gy, boxes)
        self._finish()

    @classmethod
    def from_grid(cls, grid: np.ndarray, bounds: tuple[float, float, float, float],
                  resolution_m: float) -> ClearanceMap:
        """A map from a grid this class computed before (its ``grid``, e.g. read from a cache)."""
        cmap = cls.__new__(cls)
        cmap.bounds, cmap.resolution_m = bounds, resolution_m
        cmap.nx, cmap.ny = grid_shape(bounds, resolution_m)
        if grid.shape != (cmap.nx, cmap.ny):
            raise ValueError(f"grid of shape {grid.shape}, the bounds need {(cmap.nx, cmap.ny)}")
        cmap.grid = grid
        cmap._finish()
        return cmap

    def _finish(self) -> None:
        # Nearest-cell lookup is off by at most half a cell diagonal: subtract it to stay safe.
        self._slack = self.resolution_m * math.sqrt(2) / 2
        self._rows = (self.grid - self._slack).tolist()

    def clearance(self, x: float, y: float) -> float:
        """Conservative distance (m) from (x, y) to the nearest wall; -inf outside the grid."""
        xmin, ymin = self.bounds[0], self.bounds[1]
        i = int(round((x - xmin) / self.resolution_m))
        j = int(round((y - ymin) / self.resolution_m))
        if i < 0 or j < 0 or i >= self.nx or j >= self.ny:
            return -math.inf
        return self._rows[i][j]


def segment_is_free(
    a: Point, b: Point, cmap: ClearanceMap, clearance_m: float, step_m: float | None = None
) -> bool:
    """Whether every point of segment a-b keeps ``clearance_m`` from the walls."""
    step = step_m or cmap.resolution_m / 2
    n = max(1, int(math.ceil(math.dist(a, b) / step)))
    for k in range(n + 1):
        t = k / n
        if cmap.clearance(a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])) < clearance_m:
            return False
    return True


def _orient(a: Point, b: Point, c: Point) -> float:
    return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])


def _on_segment(p: Point, q: Point, r: Point) -> bool:
    """``r``, collinear with ``pq``, lies between ``p`` and ``q``."""
    return min(p[0], q[0]) <= r[0] <= max(p[0], q[0]) and min(p[1], q[1]) <= r[1] <= max(p[1], q[1])


def segments_cross(a: Point, b: Point, c: Point, d: Point) -> bool:
    """Whether segment ``ab`` meets segment ``cd`` (touching counts)."""
    o1, o2, o3, o4 = _orient(a, b, c), _orient(a, b, d), _orient(c, d, a), _orient(c, d, b)
    if o1 * o2 < 0 and o3 * o4 < 0:
        return True
    return ((o1 == 0 and _on_segment(a, b, c)) or (o2 == 0 and _on_segment(a, b, d))
            or (o3 == 0 and _on_segment(c, d, a)) or (o4 == 0 and _on_segment(c, d, b)))


def path_crosses(path: Sequence[Point], c: Point, d: Point) -> bool:
    """Whether a polyline meets segment ``cd`` (a path through a doorway's gap)."""
    return any(segments_cross(path[i], path[i + 1], c, d) for i in range(len(path) - 1))


def path_length(path: Sequence[Point]) -> float:
    """Length in metres of a polyline."""
    return sum(math.dist(path[i], path[i + 1]) for i in range(len(path) - 1))


def visibility_shortest_path(
    start: Point,
    goal: Point,
    boxes: Sequence[Box],
    cmap: ClearanceMap,
    clearance_m: float,
) -> list[Point] | None:
    """Shortest polyline from start to goal that keeps ``clearance_m`` from the walls.

    Vertices sample the rounded corners of the free space (a 16-gon of radius clearance plus
    6 cm around every box corner); edges join mutually visible vertices. The result is an upper
    bound on the true shortest path, within about 1%.
    """
    margin = 0.06  # chords of the sampled arc keep the clearance, grid slack included
    verts: list[Point] = [start, goal]
    radius = clearance_m + margin
    for b in boxes:
        # The free space is round at a box corner: sample its arc (a 16-gon around the corner).
        for cx, cy in b.corners(0.0):
            for k in range(16):
                a = 2 * math.pi * k / 16
                c = (cx + radius * math.cos(a), cy + radius * math.sin(a))
                if cmap.clearance(*c) >= clearance_m:
                    verts.append(c)
    n = len(verts)
    dist = [math.inf] * n
    prev = [-1] * n
    dist[0] = 0.0
    heap = [(0.0, 0)]
    visible_cache: dict[tuple[int, int], bool] = {}
    while heap:
        d, u = heapq.heappop(heap)
        if d > dist[u]:
            continue
        if u == 1:
            break
        for v in range(n):
            if v == u:
                continue
            nd = d + math.dist(verts[u], verts[v])
            if nd >= dist[v]:
                continue
            key = (min(u, v), max(u, v))
            if key not in visible_cache:
                visible_cache[key] = segment_is_free(verts[u], verts[v], cmap, clearance_m)
            if visible_cache[key]:
                dist[v] = nd
                prev[v] = u
                heapq.heappush(heap, (nd, v))
    if math.isinf(dist[1]):
        return None
    path = [verts[1]]
    k = 1
    while prev[k] != -1:
        k = prev[k]
        path.append(verts[k])
    return path[::-1]


def reachable_mask(cmap: ClearanceMap, clearance_m: float, start: Point) -> np.ndarray:
    """Boolean grid of the cells reachable from ``start`` through cells with enough clearance."""
    import cv2  # flood fill in C: a Python loop over ~10^6 cells takes seconds

    free = (cmap.grid - cmap._slack >= clearance_m).astype(np.uint8)
    xmin, ymin = cmap.bounds[0], cmap.bounds[1]
    i0 = int(round((start[0] - xmin) / cmap.resolution_m))
    j0 = int(round((start[1] - ymin) / cmap.resolution_m))
    if not (0 <= i0 < cmap.nx and 0 <= j0 < cmap.ny) or not free[i0, j0]:
        return np.zeros(free.shape, dtype=bool)
    mask = np.zeros((cmap.nx + 2, cmap.ny + 2), dtype=np.uint8)
    cv2.floodFill(free, mask, (j0, i0), 2, flags=4)
    return free == 2

"""The visibility-roadmap planner: one roadmap per world and clearance, every option path at once.

Where OMPL plans each leg on its own (about ``(points + 1)^2 / 2`` searches per robot type, in a
seeded subprocess), this planner builds ONE graph for a world and a clearance and reads every
leg's shortest path off it:

- **vertices**: the depot and the patrol points (the places options join), then points on the
  free side of every wall box's corners: the free space is round there (a disc of the clearance
  swept round the corner), so each corner gets its quarter arc, sampled at
  :data:`ARC_STEPS` + 1 points at the clearance plus :data:`ARC_MARGIN_M` (the margin of
  :func:`~amarl_sim.geometry.visibility_shortest_path`, so that the chords between the samples
  keep the clearance too). A sample closer than the clearance to another box (a corner buried in
  a wall it meets, a door jamb too near the other) or outside the outline is no corner of the
  free space, and is left out;
- **edges**: pairs of vertices whose segment keeps the clearance from every wall box, tested
  exactly (segment-to-box distance, vectorised), and only pairs that leave each corner sample
  along the grown box's tangent (a shortest path bends round a corner, never into it); the
  segments the paths use are then checked on the clearance map the rest of the package reads
  (the verdict of :func:`~amarl_sim.geometry.segment_is_free` both ways, :func:`grid_free`),
  and any it refuses are dropped and the paths found again, so nothing the controller or the checks use disagrees with a path;
- **paths**: Dijkstra from every location (``scipy.sparse.csgraph``).

No random numbers: vertex coordinates are rounded to :data:`COORD_DECIMALS` decimals before any
length is measured, and lengths are IEEE sums and square roots, so the same inputs give the same
paths byte for byte on every machine. Pure numpy and scipy: no engine imports.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Sequence

import numpy as np

from amarl_sim.geometry import Box, ClearanceMap, Point, point_in_polygon
from amarl_sim.util.errors import ConfigError
from amarl_sim.world import CLEARANCE_RESOLUTION_M, World

#: Bump when the roadmap's construction changes, so that stale cached paths are not reused.
VISIBILITY_VERSION = 1
#: Corner samples lie this far beyond the clearance (m): the chord between two samples of a
#: quarter arc of 4 steps dips ``r (1 - cos 11.25 deg)`` below its radius ``r``, about 1.2 cm
#: at Map B's clearances, and the clearance map is conservative by up to 2.8 cm.
ARC_MARGIN_M = 0.06
#: Steps of each corner's quarter arc (22.5 degrees each, as the reference's 16-gon).
ARC_STEPS = 4
#: Decimals kept of every vertex coordinate (m): a micrometre.
COORD_DECIMALS = 6
#: Grid step (m) of the clearance-map check of the segments the paths use; the tests check
#: planned paths at this step too.
CHECK_STEP_M = 0.005
#: Candidate pairs tested against the wall boxes at once (bounds the temporaries' memory).
_CHUNK = 1 << 16


def roadmap_key(world: World, clearance_m: float) -> str:
    """The cache key of a world's roadmap paths at ``clearance_m``: its geometry only.

    The wall boxes (outline walls and interior walls, doors cut out), the outline and bounds,
    the locations' names and coordinates, the clearance, the clearance map's resolution and
    this planner's version. Not :attr:`World.hash`: an edit of a world's limits, visits,
    sources, noise or description leaves its paths as they are.
    """
    data = {
        "planner": "visibility", "version": VISIBILITY_VERSION,
        "boxes": [dataclasses.astuple(b) for b in world.wall_boxes()],
        "outline": [list(p) for p in world.outline], "bounds": list(world.bounds),
        "locations": [[name, list(loc.at)] for name, loc in world.locations.items()],
        "clearance_m": round(clearance_m, 4), "resolution_m": CLEARANCE_RESOLUTION_M,
        "arc": [ARC_MARGIN_M, ARC_STEPS, COORD_DECIMALS, CHECK_STEP_M],
    }
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def _box_frame(box: Box, xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points in the box's own frame: its centre at the origin, its length along x."""
    c, s = math.cos(box.yaw_rad), math.sin(box.yaw_rad)
    dx, dy = xs - box.cx, ys - box.cy
    return c * dx + s * dy, -s * dx + c * dy


def segment_box_distance(a: np.ndarray, b: np.ndarray, box: Box) -> np.ndarray:
    """Exact distance (m) from each segment ``a[k]``-``b[k]`` to a wall box (0 if they meet).

    In the box's frame the box is ``[-hx, hx] x [-hy, hy]``. A segment that meets it (slab
    clipping) is at 0; one that does not is nearest at one of its endpoints or at one of the
    box's corners (two disjoint convex shapes are nearest between a vertex and an edge).

    Args:
        a, b: ``(n, 2)`` arrays of segment ends (m).
        box: the wall box.
    """
    px, py = _box_frame(box, a[:, 0], a[:, 1])
    qx, qy = _box_frame(box, b[:, 0], b[:, 1])
    hx, hy = box.length_m / 2, box.thickness_m / 2
    dx, dy = qx - px, qy - py
    t0 = np.zeros(len(px))
    t1 = np.ones(len(px))
    meets = np.ones(len(px), dtype=bool)
    with np.errstate(divide="ignore", invalid="ignore"):
        for p, d, h in ((px, dx, hx), (py, dy, hy)):
            flat = d == 0.0
            meets &= ~(flat & (np.abs(p) > h))
            lo = np.where(flat, -np.inf, np.minimum((-h - p) / d, (h - p) / d))
            hi = np.where(flat, np.inf, np.maximum((-h - p) / d, (h - p) / d))
            t0 = np.maximum(t0, lo)
            t1 = np.minimum(t1, hi)
    meets &= t0 <= t1

    def to_box(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.hypot(np.maximum(np.abs(x) - hx, 0.0), np.maximum(np.abs(y) - hy, 0.0))

    best = np.minimum(to_box(px, py), to_box(qx, qy))
    seg2 = dx * dx + dy * dy
    for cx, cy in ((-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy)):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(seg2 > 0, ((cx - px) * dx + (cy - py) * dy) / seg2, 0.0)
        t = np.clip(t, 0.0, 1.0)
        best = np.minimum(best, np.hypot(px + t * dx - cx, py + t * dy - cy))
    return np.where(meets, 0.0, best)


def segments_keep_clearance(a: np.ndarray, b: np.ndarray, boxes: Sequence[Box],
                            clearance_m: float) -> np.ndarray:
    """Whether each segment ``a[k]``-``b[k]`` keeps ``clearance_m`` from every box (exact)."""
    ok = np.ones(len(a), dtype=bool)
    lo = np.minimum(a, b) - clearance_m
    hi = np.maximum(a, b) + clearance_m
    for box in boxes:
        corners = np.array(box.corners(0.0))
        bmin, bmax = corners.min(axis=0), corners.max(axis=0)
        # Only segments whose box, grown by the clearance, overlaps the wall's can come near it.
        near = ok & np.all(lo <= bmax, axis=1) & np.all(hi >= bmin, axis=1)
        idx = np.flatnonzero(near)
        if len(idx):
            ok[idx] = segment_box_distance(a[idx], b[idx], box) >= clearance_m
    return ok


def _corner_samples(boxes: Sequence[Box], radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Every box's grown outline: its corners' quarter arcs of radius ``radius_m``, counter-
    clockwise, as one ``(4 (ARC_STEPS + 1) len(boxes), 2)`` array of rounded points, and for
    each point the index of its box's outline (neighbours along it are neighbours in the
    array, cyclically within the box's block)."""
    per_box = 4 * (ARC_STEPS + 1)
    pts = np.empty((len(boxes) * per_box, 2))
    for k, box in enumerate(boxes):
        hx, hy = box.length_m / 2, box.thickness_m / 2
        c, s = math.cos(box.yaw_rad), math.sin(box.yaw_rad)
        n = 0
        # Corners (hx, -hy), (hx, hy), (-hx, hy), (-hx, -hy); each arc from the last face's
        # outward normal to the next one's.
        for corner, (lx, ly) in enumerate(((hx, -hy), (hx, hy), (-hx, hy), (-hx, -hy))):
            for m in range(ARC_STEPS + 1):
                angle = math.pi / 2 * (corner - 1) + math.pi / 2 * m / ARC_STEPS
                x = lx + radius_m * math.cos(angle)
                y = ly + radius_m * math.sin(angle)
                pts[k * per_box + n] = (box.cx + c * x - s * y, box.cy + s * x + c * y)
                n += 1
    return np.round(pts, COORD_DECIMALS), np.repeat(np.arange(len(boxes)), per_box)


def _tangent(v: np.ndarray, prev: np.ndarray, nxt: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``[i, j]``: whether the line from corner sample ``v[i]`` to ``w[j]`` leaves the grown
    box's outline at ``v[i]`` along a tangent (its neighbours ``prev[i]`` and ``nxt[i]`` on one
    side of the line, or on it)."""
    ex = w[None, :, 0] - v[:, None, 0]
    ey = w[None, :, 1] - v[:, None, 1]
    c1 = ex * (prev[:, None, 1] - v[:, None, 1]) - ey * (prev[:, None, 0] - v[:, None, 0])
    c2 = ex * (nxt[:, None, 1] - v[:, None, 1]) - ey * (nxt[:, None, 0] - v[:, None, 0])
    return c1 * c2 >= 0.0


@dataclasses.dataclass(frozen=True)
class Roadmap:
    """The roadmap of one world at one clearance.

    Args:
        points: ``(n, 2)`` vertex coordinates (m); the first ``len(names)`` are the locations.
        names: the locations, the depot first (``World.locations``' order).
        edges: ``(m, 2)`` vertex index pairs ``i < j`` whose segment keeps the clearance.
    """

    points: np.ndarray
    names: tuple[str, ...]
    edges: np.ndarray


def build_roadmap(world: World, clearance_m: float) -> Roadmap:
    """The visibility roadmap of ``world`` for a robot that keeps ``clearance_m`` (m) from the
    walls: its locations, its free corner samples, and their mutually visible pairs."""
    boxes = world.wall_boxes()
    cmap = world.clearance_map()
    names = tuple(world.locations)
    locs = np.array([world.locations[n].at for n in names], dtype=float)
    samples, owner = _corner_samples(boxes, clearance_m + ARC_MARGIN_M)
    per_box = 4 * (ARC_STEPS + 1)
    ring = np.arange(len(samples)) % per_box
    base = np.arange(len(samples)) - ring
    prev = samples[base + (ring - 1) % per_box]
    nxt = samples[base + (ring + 1) % per_box]
    # A sample is a corner of the free space if no other box comes within the clearance, it is
    # inside the plant, and the clearance map agrees.
    keep = np.ones(len(samples), dtype=bool)
    for k, box in enumerate(boxes):
        other = keep & (owner != k)
        idx = np.flatnonzero(other)
        d = segment_box_distance(samples[idx], samples[idx], box)
        keep[idx[d < clearance_m]] = False
    keep &= np.array([point_in_polygon(x, y, world.outline)
                      and cmap.clearance(x, y) >= clearance_m for x, y in samples], dtype=bool)
    samples, prev, nxt = samples[keep], prev[keep], nxt[keep]
    points = np.concatenate([locs, samples])
    n_loc = len(locs)
    # Candidate pairs i < j: a corner sample must be left along a tangent.
    pairs = []
    for i0 in range(0, len(points), 256):
        rows = np.arange(i0, min(i0 + 256, len(points)))
        ok = rows[:, None] < np.arange(len(points))[None, :]
        corner_rows = rows >= n_loc
        if corner_rows.any():
            r = rows[corner_rows] - n_loc
            ok[corner_rows] &= _tangent(samples[r], prev[r], nxt[r], points)
        ok[:, n_loc:] &= _tangent(samples, prev, nxt, points[rows]).T
        i, j = np.nonzero(ok)
        pairs.append(np.stack([rows[i], j], axis=1))
    cand = np.concatenate(pairs) if pairs else np.empty((0, 2), dtype=int)
    free = np.zeros(len(cand), dtype=bool)
    for c0 in range(0, len(cand), _CHUNK):
        part = cand[c0 : c0 + _CHUNK]
        free[c0 : c0 + _CHUNK] = segments_keep_clearance(points[part[:, 0]], points[part[:, 1]],
                                                         boxes, clearance_m)
    return Roadmap(points, names, cand[free])


def _lengths(points: np.ndarray, edges: np.ndarray) -> np.ndarray:
    d = points[edges[:, 1]] - points[edges[:, 0]]
    return np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])  # IEEE: the same on every machine


def grid_free(a: Point, b: Point, cmap: ClearanceMap, clearance_m: float) -> bool:
    """The clearance map's verdict on segment ``a``-``b`` in both directions (each samples its
    own points): ``segment_is_free(a, b, ...) and segment_is_free(b, a, ...)`` at
    :data:`CHECK_STEP_M`, computed with numpy: the same points (the same IEEE operations), the
    same cells (``np.rint`` rounds half to even, as ``round`` does), the same verdict, at a
    fraction of the time (``tests/test_visibility_planner.py`` holds them equal)."""
    n = max(1, int(math.ceil(math.dist(a, b) / CHECK_STEP_M)))
    t = np.arange(n + 1) / n
    xmin, ymin = cmap.bounds[0], cmap.bounds[1]
    for p, q in ((a, b), (b, a)):
        i = np.rint((p[0] + t * (q[0] - p[0]) - xmin) / cmap.resolution_m).astype(np.int64)
        j = np.rint((p[1] + t * (q[1] - p[1]) - ymin) / cmap.resolution_m).astype(np.int64)
        if i.min() < 0 or j.min() < 0 or i.max() >= cmap.nx or j.max() >= cmap.ny:
            return False  # off the grid: -inf
        if np.any(cmap.grid[i, j] - cmap._slack < clearance_m):
            return False
    return True


def plan_roadmap_paths(world: World, clearance_m: float) -> dict[str, list[list[float]]]:
    """Every unordered pair of locations' shortest path on the roadmap, as the path cache
    stores them: ``"a>b"`` (``a`` before ``b`` in ``World.locations``) -> ``[[x, y], ...]``
    from ``a`` to ``b``, the ends the locations' own coordinates.

    Raises:
        ConfigError: naming the two places no path joins at this clearance.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    roadmap = build_roadmap(world, clearance_m)
    cmap = world.clearance_map()
    points, names = roadmap.points, roadmap.names
    n, n_loc = len(points), len(names)
    alive = np.ones(len(roadmap.edges), dtype=bool)
    index = {(int(i), int(j)): k for k, (i, j) in enumerate(roadmap.edges)}
    checked: set[int] = set()
    weights = _lengths(points, roadmap.edges)
    while True:
        e = roadmap.edges[alive]
        graph = coo_matrix((weights[alive], (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
        dist, pred = dijkstra(graph, directed=False, indices=np.arange(n_loc),
                              return_predecessors=True)
        chains: dict[tuple[int, int], list[int]] = {}
        used: set[int] = set()
        for i in range(n_loc):
            for j in range(i + 1, n_loc):
                if not math.isfinite(dist[i, j]):
                    raise ConfigError(
                        world.source_file, "patrol_points",
                        f"no path from {names[i]} to {names[j]} on the visibility roadmap at "
                        f"{clearance_m:.2f} m clearance",
                        "widen the doors or passages between them, or plan this world with "
                        "OMPL (leave out its `planner:` field)")
                chain = [j]
                while chain[-1] != i:
                    chain.append(int(pred[i, chain[-1]]))
                chain.reverse()
                chains[(i, j)] = chain
                used.update(index[(min(u, v), max(u, v))] for u, v in zip(chain, chain[1:],
                                                                          strict=False))
        refused = [k for k in sorted(used - checked)
                   if not grid_free(tuple(points[roadmap.edges[k, 0]]),
                                     tuple(points[roadmap.edges[k, 1]]), cmap, clearance_m)]
        checked |= used
        if not refused:
            break
        alive[refused] = False  # the map's cells say no: the paths go another way
    out: dict[str, list[list[float]]] = {}
    for (i, j), chain in chains.items():
        pts = [list(world.locations[names[i]].at)]
        pts += [[float(points[k, 0]), float(points[k, 1])] for k in chain[1:-1]]
        pts.append(list(world.locations[names[j]].at))
        out[f"{names[i]}>{names[j]}"] = pts
    return out

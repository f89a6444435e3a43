"""Geometry of robot-robot traffic: who is in whose way, where to step aside, how to go round.

Pure functions of points, polylines and the world's clearance map (no pybullet), used by
:class:`amarl_sim.sim.mission.MissionSim` at the control rate:

- :func:`path_ahead` samples the stretch of a robot's path it is about to drive;
- :func:`find_refuge` picks a nearby spot, reachable in a straight line, clear of the walls, of
  the other robots and of the path another robot is about to drive (the yielder of a head-on
  meeting waits there);
- :func:`detour_path` plans a way round a robot that stands on one's path;
- :func:`rejoin_path` leads a robot that is off its path (after stepping aside, after a stall)
  back onto it in a straight, wall-free line.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from amarl_sim.geometry import ClearanceMap, Point, segment_is_free

#: Distances of the refuge candidates from the yielding robot (m), nearest first.
_REFUGE_RADII_M = (0.5, 0.8, 1.1, 1.5, 2.0, 2.5, 3.0, 3.5)
_REFUGE_BEARINGS = 24


def dist_to_segment(p: Point, a: Point, b: Point) -> float:
    """Distance from point ``p`` to segment a-b."""
    ax, ay = a
    sx, sy = b[0] - ax, b[1] - ay
    l2 = sx * sx + sy * sy
    if l2 < 1e-12:
        return math.hypot(p[0] - ax, p[1] - ay)
    t = max(0.0, min(1.0, ((p[0] - ax) * sx + (p[1] - ay) * sy) / l2))
    return math.hypot(p[0] - ax - t * sx, p[1] - ay - t * sy)


def dist_to_polyline(p: Point, line: Sequence[Point]) -> float:
    """Distance from ``p`` to a polyline (a single point counts as a polyline)."""
    if len(line) == 1:
        return math.dist(p, line[0])
    return min(dist_to_segment(p, line[i], line[i + 1]) for i in range(len(line) - 1))


def path_ahead(path: Sequence[Point], seg: int, pos: Point, horizon_m: float) -> list[Point]:
    """The polyline a robot at ``pos`` on segment ``seg`` of ``path`` drives next.

    Starts at the robot, runs through the next vertices and stops ``horizon_m`` along (or at
    the path's end).
    """
    out = [pos]
    left = horizon_m
    px, py = pos
    for v in path[seg + 1 :]:
        d = math.hypot(v[0] - px, v[1] - py)
        if d >= left:
            f = left / d
            out.append((px + (v[0] - px) * f, py + (v[1] - py) * f))
            return out
        out.append(v)
        left -= d
        px, py = v
    return out


def segment_is_free_from(a: Point, b: Point, cmap: ClearanceMap, clearance_m: float) -> bool:
    """Like :func:`segment_is_free`, for a robot at ``a`` that may already be closer than
    ``clearance_m`` to a wall (pushed into a doorway, say): near ``a`` the segment may be as
    close as ``a`` is, and must open up to ``clearance_m`` within 0.3 m."""
    start = cmap.clearance(*a)
    if start >= clearance_m:
        return segment_is_free(a, b, cmap, clearance_m, step_m=0.05)
    floor = max(0.0, start - 0.02)
    length = math.dist(a, b)
    n = max(1, int(math.ceil(length / 0.05)))
    for k in range(n + 1):
        t = k / n
        need = min(clearance_m, floor + (clearance_m - floor) * t * length / 0.3)
        if cmap.clearance(a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])) < need:
            return False
    return True


def _segment_keeps_off(a: Point, b: Point, others: Sequence[tuple[Point, float]]) -> bool:
    return all(dist_to_segment(o, a, b) >= need for o, need in others)


def find_refuge(
    pos: Point,
    radius_m: float,
    keep_off: Sequence[Point],
    keep_off_m: float,
    others: Sequence[tuple[Point, float]],
    cmap: ClearanceMap,
    avoid: Point | None = None,
) -> Point | None:
    """The nearest spot to step aside to, or None.

    Args:
        pos: where the yielding robot is.
        radius_m: its footprint radius.
        keep_off: the polyline the robot with right of way is about to drive.
        keep_off_m: how far the refuge must be from that polyline.
        others: (position, distance to keep) of every other robot, the one with right of way
            included; the straight way to the refuge must keep these distances too.
        cmap: the world's clearance map.
        avoid: a spot not to pick again, nor anything within 0.3 m of it (one that could not
            be reached).
    """
    wall_m = radius_m + 0.03
    for r in _REFUGE_RADII_M:
        best: tuple[float, Point] | None = None
        for k in range(_REFUGE_BEARINGS):
            a = 2.0 * math.pi * k / _REFUGE_BEARINGS
            c = (pos[0] + r * math.cos(a), pos[1] + r * math.sin(a))
            if cmap.clearance(*c) < wall_m or (avoid is not None and math.dist(c, avoid) < 0.3):
                continue
            off = dist_to_polyline(c, keep_off)
            if off < keep_off_m:
                continue
            if not all(math.dist(c, o) >= need for o, need in others):
                continue
            # The refuge farthest off the other's path wins among those at this distance.
            if best is None or off > best[0]:
                if segment_is_free_from(pos, c, cmap, wall_m) and _segment_keeps_off(
                    pos, c, [(o, need * 0.75) for o, need in others]
                ):
                    best = (off, c)
        if best is not None:
            return best[1]
    return None


def rejoin_path(
    pos: Point, path: Sequence[Point], seg: int, radius_m: float, cmap: ClearanceMap,
    search_m: float = 4.0,
) -> list[Point] | None:
    """``pos``, then the farthest point of the path ahead (within ``search_m`` of the
    segment ``seg``) that a straight, wall-free line reaches, then the rest of the path.
    None if no such point."""
    wall_m = radius_m + 0.1  # pure pursuit cuts the corner of the joining line a little
    samples: list[tuple[Point, int]] = []  # (point, index of the next vertex)
    walked = 0.0
    for i in range(max(0, seg), len(path) - 1):
        a, b = path[i], path[i + 1]
        n = max(1, int(math.dist(a, b) / 0.25))
        for k in range(1, n + 1):
            samples.append(((a[0] + (b[0] - a[0]) * k / n, a[1] + (b[1] - a[1]) * k / n), i + 1))
        walked += math.dist(a, b)
        if walked > search_m:
            break
    for q, nxt in reversed(samples):
        if math.dist(pos, q) <= search_m and segment_is_free_from(pos, q, cmap, wall_m):
            return [pos, *path[nxt:]] if q == path[nxt] else [pos, q, *path[nxt:]]
    return None


def _beyond(path: Sequence[Point], seg: int, start: Point, dist_m: float) -> list[Point]:
    """The rest of ``path`` from ``dist_m`` past ``start`` (a point on segment ``seg``)."""
    left = dist_m
    px, py = start
    for i in range(seg + 1, len(path)):
        v = path[i]
        d = math.hypot(v[0] - px, v[1] - py)
        if d > left:
            f = left / d
            return [(px + (v[0] - px) * f, py + (v[1] - py) * f), *path[i:]]
        left -= d
        px, py = v
    return [path[-1]]


def detour_path(
    pos: Point, path: Sequence[Point], seg: int, radius_m: float, obstacle: Point,
    obstacle_m: float, cmap: ClearanceMap,
) -> list[Point] | None:
    """A way round a standing robot at ``obstacle`` that keeps ``obstacle_m`` from it.

    Two waypoints beside the obstacle, on the side it leaves more room, then back onto the
    path beyond it; None if neither side is free of walls.
    """
    # Where the path passes the obstacle, and the path's direction there.
    best_i, best_d = seg, math.inf
    for i in range(max(0, seg), len(path) - 1):
        d = dist_to_segment(obstacle, path[i], path[i + 1])
        if d < best_d:
            best_i, best_d = i, d
    a, b = path[best_i], path[best_i + 1]
    length = math.dist(a, b)
    if length < 1e-9:
        return None
    ux, uy = (b[0] - a[0]) / length, (b[1] - a[1]) / length
    nx, ny = -uy, ux
    side = (obstacle[0] - a[0]) * nx + (obstacle[1] - a[1]) * ny
    wall_m = radius_m + 0.02
    along = (obstacle[0] - a[0]) * ux + (obstacle[1] - a[1]) * uy  # obstacle's place on a-b
    along = 0.0 if along < 0.0 else (length if along > length else along)
    for sign in (-1.0, 1.0) if side >= 0 else (1.0, -1.0):
        # Two waypoints beside the obstacle, before and after it, then back onto the path
        # well beyond it: the way back never cuts the corner close to the obstacle.
        ox, oy = obstacle[0] + sign * nx * obstacle_m, obstacle[1] + sign * ny * obstacle_m
        beside = [(ox - ux * 0.3, oy - uy * 0.3), (ox + ux * 0.5, oy + uy * 0.5)]
        if any(cmap.clearance(*w) < wall_m for w in beside):
            continue
        rest = _beyond(path, best_i, (a[0] + ux * along, a[1] + uy * along), 2 * obstacle_m + 0.5)
        legs = [(pos, beside[0]), (beside[0], beside[1]), (beside[1], rest[0])]
        keep = [(obstacle, obstacle_m * 0.9)]
        if (
            segment_is_free_from(pos, beside[0], cmap, wall_m)
            and all(segment_is_free(u, v, cmap, wall_m, step_m=0.05) for u, v in legs[1:])
            and all(_segment_keeps_off(u, v, keep) for u, v in legs)
        ):
            return [pos, *beside, *rest]
    return None

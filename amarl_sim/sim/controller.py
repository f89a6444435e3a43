"""Pure-pursuit path following for a differential-drive robot, in plain ``math``.

Plain floats, not numpy: this runs at the control rate for every robot, where small numpy
arrays cost several times more than the arithmetic (see the measured figures in FACTS).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from amarl_sim.geometry import Point


@dataclass(frozen=True)
class ControllerSettings:
    """Pure-pursuit gains.

    Args:
        lookahead_m: distance along the path to the pursued point.
        arrive_radius_m: the goal counts as reached within this distance.
        slow_radius_m: the speed ramps down linearly inside this distance of the goal.
        turn_in_place_rad: heading errors above this turn the robot on the spot.
        min_speed_fraction: the slowest cruise speed, as a fraction of the top speed.
    """

    lookahead_m: float = 0.6
    arrive_radius_m: float = 0.15
    slow_radius_m: float = 0.8
    turn_in_place_rad: float = 1.0
    min_speed_fraction: float = 0.15


class PurePursuit:
    """Follows one polyline; keeps its progress so that it never looks backwards."""

    def __init__(self, path: tuple[Point, ...] | list[Point], settings: ControllerSettings) -> None:
        self.path = list(path)
        self.s = settings
        self.seg = 0  # index of the segment the robot is on
        # Each segment's start, direction, squared length and length, as _dist_to_segment and
        # lookahead_point compute them: the path never changes, and these run at every tick.
        self._segs = [
            (ax, ay, bx - ax, by - ay, (bx - ax) * (bx - ax) + (by - ay) * (by - ay),
             math.hypot(bx - ax, by - ay))
            for (ax, ay), (bx, by) in zip(self.path[:-1], self.path[1:], strict=True)
        ]

    @property
    def goal(self) -> Point:
        return self.path[-1]

    def _project(self, x: float, y: float) -> None:
        # Advance the segment index while the next segment is at least as close. Each distance
        # is computed once: the next segment's becomes the current one's as the index advances.
        segs, seg = self._segs, self.seg
        last = len(segs) - 1
        if seg >= last:
            return
        here = _dist_to_seg(x, y, segs[seg])
        while seg < last:
            ahead = _dist_to_seg(x, y, segs[seg + 1])
            if not ahead <= here:
                break
            seg, here = seg + 1, ahead
        self.seg = seg

    def lookahead_point(self, x: float, y: float) -> Point:
        """The point ``lookahead_m`` ahead along the path from the robot's projection."""
        # Conditionals, not min()/max(): this runs for every robot at every control step.
        self._project(x, y)
        path = self.path
        last = len(path) - 1
        if last == 0:  # a path of one point
            nx, ny = path[0]
            return (nx, ny)
        # Projection of the robot on the current segment, as a distance from its start.
        segs = self._segs
        ax, ay, sx, sy, _, seg_len = segs[self.seg]
        if seg_len < 1e-9:
            px, py = ax, ay
        else:
            t = ((x - ax) * sx + (y - ay) * sy) / seg_len
            t = 0.0 if t < 0.0 else (seg_len if t > seg_len else t)
            px, py = ax + sx * t / seg_len, ay + sy * t / seg_len
        remaining = self.s.lookahead_m
        i = self.seg
        nx, ny = path[i + 1]
        d = math.hypot(nx - px, ny - py)
        while not d >= remaining and i + 1 < last:
            # On to the next vertex, and from there along a whole segment: its length.
            remaining -= d
            px, py = nx, ny
            i += 1
            nx, ny = path[i + 1]
            d = segs[i][5]
        if d < 1e-9:
            return (nx, ny)
        f = remaining / d if remaining < d else 1.0
        return (px + (nx - px) * f, py + (ny - py) * f)

    def command(
        self, x: float, y: float, yaw: float, max_speed: float
    ) -> tuple[float, float, bool]:
        """(forward speed m/s, yaw rate rad/s, arrived) for the robot's pose."""
        s = self.s
        gx, gy = self.path[-1]
        dist_goal = math.hypot(gx - x, gy - y)
        on_last = self.seg >= len(self.path) - 2
        if dist_goal < s.arrive_radius_m and on_last:
            return 0.0, 0.0, True
        lx, ly = self.lookahead_point(x, y)
        alpha = _wrap(math.atan2(ly - y, lx - x) - yaw)
        dl = math.hypot(lx - x, ly - y)
        dl = dl if dl > 1e-6 else 1e-6
        if abs(alpha) > s.turn_in_place_rad:
            return 0.0, math.copysign(2.0 * max_speed / s.lookahead_m, alpha), False
        c = math.cos(alpha)
        v = max_speed * c if c > 0.0 else 0.0
        if on_last and dist_goal < s.slow_radius_m:
            ramp = dist_goal / s.slow_radius_m
            v *= ramp if ramp > s.min_speed_fraction else s.min_speed_fraction
        floor = s.min_speed_fraction * max_speed
        v = v if v > floor else floor
        omega = 2.0 * v * math.sin(alpha) / dl
        return v, omega, False


def reverse_command(
    pursuit: PurePursuit, x: float, y: float, yaw: float, speed: float
) -> tuple[float, float]:
    """(forward speed, yaw rate) that backs the robot along the path it came by."""
    pursuit._project(x, y)
    path = pursuit.path
    # The point lookahead_m behind the robot's projection, walking the path backwards.
    remaining = pursuit.s.lookahead_m
    px, py = x, y
    i = pursuit.seg
    tx, ty = path[0]
    while i >= 0:
        vx, vy = path[i]
        d = math.hypot(vx - px, vy - py)
        if d >= remaining:
            f = remaining / d
            tx, ty = px + (vx - px) * f, py + (vy - py) * f
            break
        remaining -= d
        px, py = vx, vy
        tx, ty = vx, vy
        i -= 1
    if math.hypot(tx - x, ty - y) < 0.05:
        return 0.0, 0.0  # back at the start of the option: nowhere further to go
    alpha = _wrap(math.atan2(ty - y, tx - x) - (yaw + math.pi))
    dl = max(1e-6, math.hypot(tx - x, ty - y))
    return -speed, 2.0 * speed * math.sin(alpha) / dl


def goto_command(
    x: float, y: float, yaw: float, tx: float, ty: float, speed: float,
    settings: ControllerSettings,
) -> tuple[float, float]:
    """(forward speed, yaw rate) that drives straight to (tx, ty): forwards, or backwards when
    the point is behind (stepping aside in a doorway must not turn the robot round)."""
    alpha = _wrap(math.atan2(ty - y, tx - x) - yaw)
    sign = 1.0
    if abs(alpha) > 0.5 * math.pi + 0.3:
        alpha, sign = _wrap(alpha + math.pi), -1.0
    if abs(alpha) > settings.turn_in_place_rad:
        return 0.0, math.copysign(2.0 * speed / settings.lookahead_m, alpha)
    d = max(1e-6, math.hypot(tx - x, ty - y))
    v = speed * max(math.cos(alpha), 0.0) * min(1.0, d / settings.slow_radius_m)
    v = max(v, settings.min_speed_fraction * speed)
    return sign * v, 2.0 * v * math.sin(alpha) / d


def wheel_speeds(
    v: float, omega: float, wheel_radius: float, separation: float, max_wheel_speed: float
) -> tuple[float, float]:
    """Left and right wheel speeds (rad/s) for a body twist, scaled down to the wheel limit."""
    wl = (v - omega * separation / 2.0) / wheel_radius
    wr = (v + omega * separation / 2.0) / wheel_radius
    m = max(abs(wl), abs(wr))
    if m > max_wheel_speed:
        k = max_wheel_speed / m
        wl, wr = wl * k, wr * k
    return wl, wr


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _dist_to_seg(x: float, y: float, seg: tuple[float, float, float, float, float, float]) -> float:
    """:func:`_dist_to_segment` of a segment as ``PurePursuit._segs`` holds it (the same floats)."""
    ax, ay, sx, sy, L2, _ = seg
    if L2 < 1e-12:
        return math.hypot(x - ax, y - ay)
    t = ((x - ax) * sx + (y - ay) * sy) / L2
    t = (t if t > 0.0 else 0.0) if t < 1.0 else 1.0  # max(0.0, min(1.0, t)), signed zeros too
    return math.hypot(x - ax - t * sx, y - ay - t * sy)


def _dist_to_segment(x: float, y: float, a: Point, b: Point) -> float:
    ax, ay = a
    bx, by = b
    sx, sy = bx - ax, by - ay
    L2 = sx * sx + sy * sy
    if L2 < 1e-12:
        return math.hypot(x - ax, y - ay)
    t = max(0.0, min(1.0, ((x - ax) * sx + (y - ay) * sy) / L2))
    return math.hypot(x - ax - t * sx, y - ay - t * sy)

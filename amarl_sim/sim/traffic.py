"""Robot-robot traffic: the rules (:class:`TrafficRules`) and their geometry.

:class:`amarl_sim.sim.mission.MissionSim` asks the rules, at the control rate, what each
travelling robot does about the others (``TrafficSettings`` holds their distances and times):

- A travelling robot looks along its own path, ``horizon_m`` beyond its footprint, for robots
  whose footprints (plus ``gap_m``) overlap that stretch. None: it drives on.
- The robot in the way drives on and this robot is not in its way: follow it (wait). If it
  does not drive on either for ``deadlock_s`` (a waiting cycle), treat it as head-on.
- Both in each other's way (head-on, or crossing): one has right of way. Leaving a patrol
  point goes before arriving at it, else the lower index goes first (in a fleet of more than
  three, the robot whose option started first: ``TrafficSettings.right_of_way``); but if the
  robot that should step aside has nowhere to go and the other has, they swap. Right of way
  holds until the two part (or until the robot holding it has waited ``2 * deadlock_s`` in
  vain: then it steps aside itself). The other robot steps aside to a *refuge*: the nearest
  spot, in a straight wall-free line, off the next 6 m of the first robot's path and clear of
  every robot. It drives there (backwards if the spot is behind it), waits until the first
  robot has passed, then rejoins its own path in a straight, wall-free line (in a fleet of
  more than three, from farther off too, and by way of a nearby spot where no straight line
  reaches it: ``TrafficSettings.rejoin_reach``). No refuge: it backs along its path. A refuge
  it cannot reach is swapped for another. A robot that has stepped aside for ``hold_max_s``
  (refuges swapped or not) gives up and takes the right of way: the first robot did not come
  past in all that time (it may be waiting for it), so it steps aside.
- Three or more robots each waiting for the next (a junction reached from three sides), all
  for ``deadlock_s``: the lowest-index robot of the cycle holds the knot, and the robot in its
  way steps aside for it as above; pairwise rules alone let such a knot re-form. In a fleet
  of more than three, "for ``deadlock_s``" means come no closer to its target in that time,
  whatever it did meanwhile (``TrafficSettings.knot_clock``).
- The last resort of a jam (in a fleet of more than three: ``TrafficSettings.jam_token``): a
  travelling robot that has come no closer to its target for ``jam_s`` (120 s) takes the
  fleet's one token, the robot stuck longest first. Every robot in its way steps aside for
  it, and it steps aside for none, until it has come ``jam_clear_m`` closer to its target (or
  held the token ``hold_max_s`` in vain: then the next stuck robot takes it). Knots of five or
  more robots at a door, some inside bound out and some outside bound in, are no single cycle
  and re-form pair by pair without it.
- A robot standing in the way (inspecting, waiting at a refuge, failed) is passed by a detour:
  two waypoints beside it, on the side with room, then back onto the path. Where there is no
  room, wait; a waiting robot whose refuge turned out to be in the way looks for another.
- A robot standing at this robot's target is waited for.
- Inside the depot's docking zone robot-robot collisions are off (the depot stands for
  parallel charging bays) and robots leave it one at a time, in index order. The robots'
  places at the depot lie inside it (a row, or for a large fleet a grid).

Contacts (two footprints closer than 0.8 of their radii together) are counted here. The rules
keep no physics: the mission switches the dock's collisions in the plant as they say.

The geometry, pure functions of points, polylines and the world's clearance map:

- :func:`path_ahead` samples the stretch of a robot's path it is about to drive;
- :func:`find_refuge` picks a nearby spot, reachable in a straight line, clear of the walls, of
  the other robots and of the path another robot is about to drive (the yielder of a head-on
  meeting waits there);
- :func:`detour_path` plans a way round a robot that stands on one's path;
- :func:`rejoin_path` leads a robot that is off its path (after stepping aside, after a stall)
  back onto it in a straight, wall-free line.
- :func:`rejoin_via` does it by way of a nearby spot, for a robot from where no straight line
  reaches its path (against a door's jamb).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from collections.abc import Set as AbstractSet
from dataclasses import dataclass

from amarl_sim.fleet import Fleet
from amarl_sim.geometry import ClearanceMap, Point, segment_is_free
from amarl_sim.sim.controller import ControllerSettings, PurePursuit, goto_command
from amarl_sim.sim.state import MissionRobot, Phase
from amarl_sim.world import DEPOT, World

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


def rejoin_via(
    pos: Point, path: Sequence[Point], seg: int, radius_m: float, cmap: ClearanceMap,
    search_m: float = 4.0,
) -> list[Point] | None:
    """``pos``, a spot 0.3 to 1 m off that a straight, wall-free line reaches, then the way
    :func:`rejoin_path` finds from there; for a robot from where no straight line reaches its
    path (caught on a door's jamb, say). At each distance, nearest first, the spot with the
    most clearance that leads back wins; None if none does."""
    wall_m = radius_m + 0.1
    for r in (0.3, 0.6, 1.0):
        spots = []
        for k in range(12):
            a = 2.0 * math.pi * k / 12
            c = (pos[0] + r * math.cos(a), pos[1] + r * math.sin(a))
            clear = cmap.clearance(*c)
            if clear >= wall_m and segment_is_free_from(pos, c, cmap, wall_m):
                spots.append((-clear, k, c))
        for _, _, c in sorted(spots):
            rest = rejoin_path(c, path, seg, radius_m, cmap, search_m)
            if rest is not None:
                return [pos, *rest]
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


@dataclass(frozen=True)
class TrafficSettings:
    """Robot-robot coordination (the rules are in the module docstring).

    Args:
        horizon_m: how far beyond the two footprints a robot looks along its path for robots
            in its way.
        gap_m: the gap kept between two footprints when robots pass or wait.
        hold_max_s: a robot that stepped aside gives up waiting after this long.
        deadlock_s: a robot that has waited this long behind a robot that waits too treats
            the two as meeting head-on; a cycle of three or more robots that have all waited
            this long is untied by its lowest-index robot.
        dock_radius_m: robot-robot collisions are off within this distance of the depot.
        slot_spacing_m: spacing of the robots' start slots at the depot.
        stall_s: a robot that makes no progress for this long while driving is stalled.
        recover_s: a stalled robot backs off for this long, then drives back onto its path.
        knot_clock: what a waiting cycle's members must all have done for ``deadlock_s``
            before its lowest-index robot holds the knot: ``"wait"``, waited without a break;
            ``"progress"``, come no closer to their targets, whatever they did meanwhile;
            ``"auto"`` (the default), ``"progress"`` for a fleet of more than three robots
            and ``"wait"`` for smaller ones. In a cycle of three or more, the pairwise rule
            makes one member step aside every ``deadlock_s``, back onto its path a moment
            later (the robot it made room for is held by another): each step aside restarts
            its wait, so with ``"wait"`` the whole cycle had rarely waited that long at once,
            and six robots at one door of Map E stayed knotted until their options timed
            out. ``"wait"`` stays for the fleets of the published records (two and three
            robots; plant model 7), whose runs it made: 3-cycles form there too (45 control
            ticks in the 40 random missions of Map B's traffic benchmark) and another clock
            could untie one sooner.
        rejoin_reach: how far a robot going back onto its path (after stepping aside, after
            a stall) looks for it: ``"near"``, within 4 m, else it drives on by pure pursuit
            from where it stands; ``"far"``, within 4 m, else as far as it stands off its
            path plus 4 m, else by way of a spot 0.3 to 1 m off (:func:`rejoin_via`);
            ``"auto"`` (the default), ``"far"`` for a fleet of more than three robots and
            ``"near"`` for smaller ones. Eight robots on Map E pushed a Scutum 4.2 m from its
            path by refuge after refuge, and another to a door's jamb, from where no straight
            line led back: with ``"near"`` pure pursuit steered each into the jamb, and it
            stalled there until its option timed out. ``"near"`` stays for the fleets of the
            published records, whose runs it made.
        right_of_way: who goes first in a head-on meeting where neither robot is leaving a
            patrol point the other is bound for: ``"index"``, the lower index; ``"age"``, the
            robot whose option started first (the lower index if they started together);
            ``"auto"`` (the default), ``"age"`` for a fleet of more than three robots and
            ``"index"`` for smaller ones. With eight robots on Map E the highest index stepped
            aside for every robot it met in the spine, refuge after refuge, until its option
            timed out; by age, a robot that has waited long goes first. ``"index"`` stays for
            the fleets of the published records, whose runs it made.
        jam_token: the last resort of a jam: ``"on"``, a travelling robot that has come no
            closer to its target for ``jam_s`` may take the fleet's one token, the robot stuck
            longest first (the lower index if two were stuck as long); each robot in the
            holder's way steps aside for it (a refuge off its next 6 m; a robot whose drive
            has failed neither takes the token nor is sent aside) and the holder steps
            aside for none, until it has come ``jam_clear_m`` closer to its target, its option
            has ended, or it has held the token ``hold_max_s`` in vain (then the next stuck
            robot takes it; one that held it in vain waits until the others have had their
            turn). ``"off"``: no token. ``"auto"`` (the default): ``"on"`` for a fleet of more
            than three robots, ``"off"`` for smaller ones. Eight robots on Map E's visibility
            paths knotted at a room's door (three inside bound out, one outside bound in, one
            passing by), stepping aside pair by pair for minutes until every option ran out of
            time; the pairwise and cycle rules see no single cycle there. Three such jams in
            120 random missions; with the token one (benchmarks/results/traffic_e8_vis.md).
        jam_s: how long a robot comes no closer to its target before it is in a jam. 120 s
            is longer than any option's travel in Map E's published records (112.5 s at
            most, over the claim's 1.5 million options), so the token never acts in them.
        jam_clear_m: how much closer to its target the token's holder must come to hand it
            back.
    """

    horizon_m: float = 1.0
    gap_m: float = 0.12
    hold_max_s: float = 30.0
    deadlock_s: float = 6.0
    dock_radius_m: float = 1.6
    slot_spacing_m: float = 0.9
    stall_s: float = 4.0
    recover_s: float = 1.5
    knot_clock: str = "auto"
    rejoin_reach: str = "auto"
    right_of_way: str = "auto"
    jam_token: str = "auto"
    jam_s: float = 120.0
    jam_clear_m: float = 2.0

    def __post_init__(self) -> None:
        if self.knot_clock not in ("auto", "wait", "progress"):
            raise ValueError(f"knot_clock {self.knot_clock!r}: use 'auto', 'wait' or 'progress'")
        if self.rejoin_reach not in ("auto", "near", "far"):
            raise ValueError(
                f"rejoin_reach {self.rejoin_reach!r}: use 'auto', 'near' or 'far'"
            )
        if self.right_of_way not in ("auto", "index", "age"):
            raise ValueError(
                f"right_of_way {self.right_of_way!r}: use 'auto', 'index' or 'age'"
            )
        if self.jam_token not in ("auto", "on", "off"):
            raise ValueError(f"jam_token {self.jam_token!r}: use 'auto', 'on' or 'off'")

    def clock_for(self, robots: int) -> str:
        """The knot clock a fleet of ``robots`` runs with (``"auto"`` resolved)."""
        if self.knot_clock != "auto":
            return self.knot_clock
        return "progress" if robots > 3 else "wait"

    def reach_for(self, robots: int) -> str:
        """How far a fleet of ``robots`` looks for its paths when rejoining (``"auto"``
        resolved)."""
        if self.rejoin_reach != "auto":
            return self.rejoin_reach
        return "far" if robots > 3 else "near"

    def priority_for(self, robots: int) -> str:
        """Who goes first in a fleet of ``robots`` (``"auto"`` resolved)."""
        if self.right_of_way != "auto":
            return self.right_of_way
        return "age" if robots > 3 else "index"

    def token_for(self, robots: int) -> bool:
        """Whether a fleet of ``robots`` has the jam's token (``"auto"`` resolved)."""
        if self.jam_token != "auto":
            return self.jam_token == "on"
        return robots > 3


Poses = Mapping[str, tuple[float, float, float]]


class TrafficRules:
    """The traffic rules of one mission (module docstring): who waits, who steps aside and
    where, which robot pairs the dock lets overlap, and the contacts between robots.

    The mission calls :meth:`observe` once per control tick, :meth:`decide` for each
    travelling robot that follows its path, :meth:`release` and :meth:`yield_command` for one
    that is stepping aside, and :meth:`docking_changes` and :meth:`count_contacts` at the end
    of the tick. The rules read and steer the robots' :class:`MissionRobot` (mode, refuge,
    controller) and keep the right of way between pairs; they touch no physics.

    Args:
        world: the world (its clearance map, locations and depot).
        fleet: the robots' types, in the order of ``robots``.
        robots: the mission's robots by id, in index order (the same objects it updates).
        settings: the rules' distances and times.
        controller: pure-pursuit settings of the paths the rules hand out.
        clock: the mission's simulated time (s).
        stopped: the robots whose drive has failed (the mission's set, read as it changes):
            none of them takes the jam's token, since it cannot use it.
    """

    def __init__(
        self,
        world: World,
        fleet: Fleet,
        robots: Mapping[str, MissionRobot],
        settings: TrafficSettings,
        controller: ControllerSettings,
        clock: Callable[[], float],
        stopped: AbstractSet[str] = frozenset(),
    ) -> None:
        self.world = world
        self._stopped = stopped
        self.robots = robots
        self.settings = settings
        self.progress_clock = settings.clock_for(len(robots)) == "progress"
        self.far_rejoin = settings.reach_for(len(robots)) == "far"
        self.age_priority = settings.priority_for(len(robots)) == "age"
        # The jam's token (TrafficSettings.jam_token), which reads the robots' progress as the
        # progress clock does: the mission keeps it where either needs it.
        self.jam_token = settings.token_for(len(robots))
        #: Whether the mission keeps each robot's progress to its target (``progress_t``).
        self.tracks_progress = self.progress_clock or self.jam_token
        self._token: str | None = None  # the robot holding it
        self._token_at = 0.0  # when it took it
        self._token_left = math.inf  # its least distance to its target then (m)
        self._token_tried: set[str] = set()  # robots that held it in vain this option
        #: How many times a robot took the jam's token in this mission.
        self.tokens_taken = 0
        self.ctrl_settings = controller
        self._clock = clock
        self._radii = {
            rid: t.footprint_radius_m for rid, t in zip(fleet.robot_ids, fleet.types, strict=True)
        }
        #: Robot-robot contacts so far (two footprints closer than 0.8 of their radii together).
        self.contacts = 0
        self._in_contact: set[tuple[str, str]] = set()
        self._docked_pairs: set[tuple[str, str]] = set()
        self._right_of_way: dict[tuple[str, str], str] = {}
        self._blocked_by: dict[str, str] = {}  # robot -> the robot on its path it waits for
        self._docked_now: dict[str, bool] = {}  # whether each robot is in the dock, this tick
        # Robot pairs, with the centre distance under which they count as touching.
        ids, types = list(robots), fleet.types
        self._pairs = [
            (ids[i], ids[j], 0.8 * (types[i].footprint_radius_m + types[j].footprint_radius_m))
            for i in range(len(ids))
            for j in range(i + 1, len(ids))
        ]
        # What decide() weighs of every other robot, per robot: it, the gap their footprints
        # need, the distance within which it may be in the way and the one beyond which their
        # right of way is forgotten (constants of the mission, summed as decide() once did).
        gap, horizon = settings.gap_m, settings.horizon_m
        self._others = {
            rid: [
                (o, rr + self._radii[o.rid] + gap, rr + horizon + (rr + self._radii[o.rid] + gap),
                 rr + horizon + (rr + self._radii[o.rid] + gap) + 1.0)
                for o in robots.values() if o.rid != rid
            ]
            for rid, rr in self._radii.items()
        }

    # -- the mission's calls ----------------------------------------------------------------

    def observe(self, positions: Mapping[str, Sequence[float]]) -> None:
        """Note which robots stand in the dock this tick (``positions``: x, y first, m)."""
        (dx, dy), radius, hypot = self.world.depot.at, self.settings.dock_radius_m, math.hypot
        # in_dock() of each robot, its constants read once for the tick.
        self._docked_now = {
            rid: hypot(q[0] - dx, q[1] - dy) < radius for rid, q in positions.items()
        }
        if self.jam_token:
            self._pass_token()

    def in_dock(self, x: float, y: float) -> bool:
        """Whether (x, y) lies in the depot's docking zone."""
        dx, dy = self.world.depot.at
        return math.hypot(x - dx, y - dy) < self.settings.dock_radius_m

    def forget(self, rid: str) -> None:
        """Drop what the rules hold about ``rid``'s option (it has ended)."""
        for pair in [k for k in self._right_of_way if rid in k]:
            del self._right_of_way[pair]
        self._blocked_by.pop(rid, None)
        self._token_tried.discard(rid)
        if self._token == rid:
            self._token = None

    def decide(self, r: MissionRobot, poses: Poses) -> str:
        """What robot ``r`` does about the others: "go", "wait", "yield" (it has just been
        given a refuge), "back" (it must yield but has no refuge) or "replanned" (it now
        follows a detour round a standing robot)."""
        x, y, _ = poses[r.rid]
        pos = (x, y)
        docked = self._docked_now
        self._blocked_by.pop(r.rid, None)
        if docked[r.rid]:
            # Leave the dock one at a time, in index order (collisions are off in here).
            for o in self.robots.values():
                if o.index < r.index and o.phase == Phase.TRAVEL and o.mode == "go":
                    ox, oy, _ = poses[o.rid]
                    if docked[o.rid] and math.hypot(ox - x, oy - y) < 2.5:
                        return "wait"
            return "go"
        near = self._near(r, x, y, poses)
        if not near:
            return "go"
        rr = self._radii[r.rid]
        reach = rr + self.settings.horizon_m
        ahead = path_ahead(r.ctrl.path, r.ctrl.seg, pos, reach)
        blocker: tuple[float, MissionRobot, float] | None = None
        for d, o, need in near:
            if dist_to_polyline(poses[o.rid][:2], ahead) < need and (
                blocker is None or d < blocker[0]
            ):
                blocker = (d, o, need)
        if blocker is None:
            return "go"
        _, o, need = blocker
        opos = poses[o.rid][:2]
        self._blocked_by[r.rid] = o.rid
        if self._token == r.rid and o.phase == Phase.TRAVEL and o.rid not in self._stopped \
                and not (o.mode == "yield" and o.yield_to == r.rid) \
                and self._start_yield(o, r, poses):
            # The jam's token: whatever it was doing, the robot in its way steps aside for it.
            return "wait"
        if self._holds_knot(r) and o.mode == "go" and self._start_yield(o, r, poses):
            self._right_of_way[_pair(r.rid, o.rid)] = r.rid
            return "wait"  # the robot in its way steps aside first
        if o.phase == Phase.TRAVEL and o.mode == "go":
            o_ahead = path_ahead(
                o.ctrl.path, o.ctrl.seg, opos, self._radii[o.rid] + self.settings.horizon_m
            )
            waiting_long = self._waited(r, self.settings.deadlock_s)
            if dist_to_polyline(pos, o_ahead) >= need and not (o.v_cmd == 0.0 and waiting_long):
                return "wait"  # it drives on, out of the way: follow it
            # Head-on (or crossing): one of the two steps aside.
            if self._holder(r, o, poses) == r.rid:
                stuck = self._waited(r, 2 * self.settings.deadlock_s)
                if not stuck:
                    return "wait"
                if not self._start_yield(r, o, poses):
                    return "back"  # no refuge either: make room along the way it came
                # Right of way that has not moved the other robot for this long is given up.
                self._right_of_way[_pair(r.rid, o.rid)] = o.rid
                return "yield"
            if self._start_yield(r, o, poses):
                return "yield"
            if self._start_yield(o, r, poses):
                # No room here, but the other robot has room: it steps aside instead.
                self._right_of_way[_pair(r.rid, o.rid)] = r.rid
                return "wait"
            return "back"
        if o.mode == "yield" and o.yield_to == r.rid:
            return "wait"  # it is making room for us
        if r.target != DEPOT and math.dist(opos, self.world.locations[r.target].at) < need:
            return "wait"  # it stands where we are going: wait for it to leave
        if o.phase != Phase.TRAVEL or o.mode == "hold":
            detour = detour_path(
                pos, r.ctrl.path, r.ctrl.seg, rr, opos, need, self.world.clearance_map()
            )
            if detour is not None:
                r.ctrl = PurePursuit(detour, self.ctrl_settings)
                return "replanned"
            if o.mode == "hold" and o.yield_to == r.rid:
                # Its refuge turned out to be in our way after all: it looks for another.
                self._start_yield(o, r, poses)
        return "wait"

    def _near(
        self, r: MissionRobot, x: float, y: float, poses: Poses
    ) -> list[tuple[float, MissionRobot, float]]:
        """The robots outside the dock that may be in the way of ``r`` at (x, y): (centre
        distance m, robot, the gap their footprints need m); the right of way with one far
        off is forgotten."""
        near = []
        hypot, docked, right_of_way = math.hypot, self._docked_now, self._right_of_way
        for o, need, close, far in self._others[r.rid]:
            if docked[o.rid]:
                continue
            ox, oy, _ = poses[o.rid]
            d = hypot(ox - x, oy - y)
            if d > far:
                if right_of_way:  # mostly empty: no pair to make and look up
                    right_of_way.pop(_pair(r.rid, o.rid), None)
            elif d <= close:
                near.append((d, o, need))
        return near

    def release(self, r: MissionRobot, poses: Poses) -> None:
        """Send a robot that is stepping aside back onto its path once it need not stay out
        of the way any more; after ``hold_max_s`` in vain the right of way becomes its own."""
        if r.mode == "go" or (self._token != r.rid and self._still_yielding(r, poses)):
            return  # the jam token's holder steps aside for none
        if self._clock() - r.hold_since > self.settings.hold_max_s:
            # Stepped aside in vain (a wedged robot can swap refuges for ever while the other
            # waits for it): the right of way is now this robot's.
            self._right_of_way[_pair(r.rid, r.yield_to)] = r.rid
        self.back_on_path(r, poses[r.rid][:2])

    def yield_command(
        self, r: MissionRobot, poses: Poses, max_speed: float
    ) -> tuple[float, float]:
        """Drive to the refuge (forwards or backwards, whichever faces it), then hold; the
        twist (m/s, rad/s)."""
        x, y, yaw = poses[r.rid]
        if r.mode == "hold":
            return 0.0, 0.0
        now = self._clock()
        tx, ty = r.refuge
        d = math.hypot(tx - x, ty - y)
        stuck = now - r.stall_t > self.settings.stall_s
        if math.dist(r.last_xy, r.stall_ref) > 0.1:
            r.stall_ref, r.stall_t = r.last_xy, now
        if stuck and self._start_yield(r, self.robots[r.yield_to], poses, avoid=r.refuge):
            tx, ty = r.refuge  # the refuge could not be reached: try another
            d = math.hypot(tx - x, ty - y)
        elif d < 0.12 or stuck:
            r.mode = "hold"
            return 0.0, 0.0
        return goto_command(x, y, yaw, tx, ty, 0.5 * max_speed, self.ctrl_settings)

    def back_on_path(self, r: MissionRobot, pos: Point) -> None:
        """Leave yielding and steer back onto the path in a wall-free straight line."""
        r.mode, r.yield_to, r.refuge, r.rejoin = "go", None, None, False
        seg, radius, cmap = max(0, r.ctrl.seg - 1), self._radii[r.rid], self.world.clearance_map()
        path = rejoin_path(pos, r.ctrl.path, seg, radius, cmap)
        if path is None and self.far_rejoin:
            # Pushed farther off by refuge after refuge: look as far as it stands off; from
            # against a wall or a door's jamb, by way of a spot a straight line reaches.
            off_m = dist_to_polyline(pos, r.ctrl.path[seg:])
            path = rejoin_path(
                pos, r.ctrl.path, seg, radius, cmap, search_m=off_m + 4.0
            ) or rejoin_via(pos, r.ctrl.path, seg, radius, cmap, search_m=off_m + 4.0)
        if path is not None:
            r.ctrl = PurePursuit(path, self.ctrl_settings)
        r.stall_ref, r.stall_t = pos, self._clock()

    def docking_changes(self) -> list[tuple[str, str, bool]]:
        """The robot pairs whose collisions must switch now, ``(a, b, collide)``: off while
        either robot is in the dock, on again once both are out and apart."""
        changes = []
        docked_now, docked_pairs = self._docked_now, self._docked_pairs  # bound once a tick
        for a, b, _ in self._pairs:
            docked = docked_now[a] or docked_now[b]
            pair = (a, b)
            was = pair in docked_pairs
            if not docked and was:
                # Collisions come back only once the two are apart: switched on while they
                # overlap, the solver would fling them apart.
                apart = self._radii[a] + self._radii[b] + 0.05
                docked = math.dist(self.robots[a].last_xy, self.robots[b].last_xy) < apart
            if docked != was:
                changes.append((a, b, not docked))
                if docked:
                    docked_pairs.add(pair)
                else:
                    docked_pairs.discard(pair)
        return changes

    def count_contacts(self, poses: Poses) -> None:
        """Count each new touch of two robots outside the dock in :attr:`contacts`."""
        docked_pairs, in_contact = self._docked_pairs, self._in_contact  # bound once a tick
        for a, b, touch_m in self._pairs:
            pair = (a, b)
            if pair in docked_pairs:
                continue
            (xa, ya, _), (xb, yb, _) = poses[a], poses[b]
            touching = (xa - xb) ** 2 + (ya - yb) ** 2 < touch_m * touch_m
            if touching and pair not in in_contact:
                self.contacts += 1
                in_contact.add(pair)
            elif not touching:
                in_contact.discard(pair)

    # -- the rules ----------------------------------------------------------------------------

    def _waited(self, r: MissionRobot, seconds: float) -> bool:
        """Whether ``r`` has been waiting for another robot for more than ``seconds``."""
        return r.wait_since is not None and self._clock() - r.wait_since > seconds

    def _no_progress(self, r: MissionRobot, seconds: float) -> bool:
        """Whether ``r`` has come no closer to its target for more than ``seconds``."""
        return self._clock() - r.progress_t > seconds

    def _holds_knot(self, r: MissionRobot) -> bool:
        """Whether ``r`` has right of way in a waiting cycle of three or more robots.

        Head-on pairs are resolved pair by pair (:meth:`_holder`); three robots meeting at a
        junction from three sides each wait for the next, and pairwise yields (a step back
        each) let the knot re-form. When every robot of such a cycle has stood for
        ``deadlock_s``, its lowest-index member holds the knot: the robot in its way steps
        aside for it, and the others follow in turn.
        """
        held = self._no_progress if self.progress_clock else self._waited
        if not held(r, self.settings.deadlock_s):
            return False
        cycle = [r]
        nxt = self._blocked_by.get(r.rid)
        while nxt is not None and nxt != r.rid:
            o = self.robots[nxt]
            if o in cycle or o.phase != Phase.TRAVEL or o.mode != "go":
                return False
            if not held(o, self.settings.deadlock_s):
                return False
            cycle.append(o)
            nxt = self._blocked_by.get(nxt)
        return nxt == r.rid and len(cycle) >= 3 and r.index == min(c.index for c in cycle)

    def _pass_token(self) -> None:
        """Hand the jam's token back once its holder has come ``jam_clear_m`` closer to its
        target, or has held it ``hold_max_s`` in vain; then give it to the robot stuck
        longest (no closer to its target for ``jam_s``), outside the dock."""
        now, s = self._clock(), self.settings
        holder = self.robots.get(self._token) if self._token else None
        if holder is not None:
            if holder.phase != Phase.TRAVEL or holder.rid in self._stopped or \
                    holder.best_left_m < self._token_left - s.jam_clear_m:
                self._token = None
            elif now - self._token_at > s.hold_max_s:
                self._token_tried.add(holder.rid)
                self._token = None
            else:
                return
        stuck = [r for r in self.robots.values()
                 if r.phase == Phase.TRAVEL and not self._docked_now[r.rid]
                 and r.rid not in self._stopped and self._no_progress(r, s.jam_s)]
        if not stuck:
            return
        fresh = [r for r in stuck if r.rid not in self._token_tried]
        if not fresh:  # every stuck robot has had its turn: a new round
            self._token_tried.difference_update(r.rid for r in stuck)
            fresh = stuck
        holder = min(fresh, key=lambda r: (r.progress_t, r.index))
        self._token, self._token_at, self._token_left = holder.rid, now, holder.best_left_m
        self.tokens_taken += 1

    def _holder(self, a: MissionRobot, b: MissionRobot, poses: Poses) -> str:
        """The robot with right of way in a head-on meeting of ``a`` and ``b``.

        Leaving a point goes before arriving at it; otherwise the lower index goes first (with
        :attr:`age_priority`, the robot whose option started first, then the lower index);
        but if the robot that should step aside has no room to and the other has, they swap.
        Once given, right of way holds until the two part.
        """
        if self._token in (a.rid, b.rid):
            return self._token  # not kept: it holds only while the token does
        pair = _pair(a.rid, b.rid)
        if pair in self._right_of_way:
            return self._right_of_way[pair]
        ax, ay, _ = poses[a.rid]
        bx, by, _ = poses[b.rid]
        if self._near_point(a, ax, ay, b.target):
            holder, other = a, b
        elif self._near_point(b, bx, by, a.target):
            holder, other = b, a
        elif self.age_priority and a.opt_start_t != b.opt_start_t:
            holder, other = (a, b) if a.opt_start_t < b.opt_start_t else (b, a)
        else:
            holder, other = (a, b) if a.index < b.index else (b, a)
        if (
            self._refuge_for(other, holder, poses) is None
            and self._refuge_for(holder, other, poses) is not None
        ):
            holder = other
        self._right_of_way[pair] = holder.rid
        return holder.rid

    def _refuge_for(
        self, r: MissionRobot, holder: MissionRobot, poses: Poses, avoid: Point | None = None
    ) -> Point | None:
        """Where ``r`` can wait out of the way of ``holder``'s next few metres."""
        pos = poses[r.rid][:2]
        hpos = poses[holder.rid][:2]
        rr = self._radii[r.rid]
        keep_off = path_ahead(holder.ctrl.path, holder.ctrl.seg, hpos, 6.0)
        others = [
            (poses[o.rid][:2], rr + self._radii[o.rid] + self.settings.gap_m)
            for o in self.robots.values()
            if o.rid != r.rid and not self._docked_now[o.rid]
        ]
        return find_refuge(
            pos, rr, keep_off, rr + self._radii[holder.rid] + self.settings.gap_m, others,
            self.world.clearance_map(), avoid,
        )

    def _start_yield(
        self, r: MissionRobot, holder: MissionRobot, poses: Poses, avoid: Point | None = None
    ) -> bool:
        refuge = self._refuge_for(r, holder, poses, avoid)
        if refuge is None:
            return False
        now = self._clock()
        # Stepping aside for the same robot again (another refuge) keeps the clock running.
        if r.mode == "go" or r.yield_to != holder.rid:
            r.hold_since = now
        r.mode, r.yield_to, r.refuge = "yield", holder.rid, refuge
        r.stall_ref, r.stall_t = r.last_xy, now
        return True

    def _still_yielding(self, r: MissionRobot, poses: Poses) -> bool:
        """Whether ``r`` must stay out of the way: the robot it yields to is still coming."""
        h = self.robots[r.yield_to]
        if h.phase != Phase.TRAVEL or h.mode != "go" or h.ctrl is None:
            return False
        if self._clock() - r.hold_since > self.settings.hold_max_s:
            return False
        pos, hpos = poses[r.rid][:2], poses[h.rid][:2]
        need = self._radii[r.rid] + self._radii[h.rid] + self.settings.gap_m
        if math.dist(pos, hpos) < need + 0.3:
            return True
        return dist_to_polyline(pos, path_ahead(h.ctrl.path, h.ctrl.seg, hpos, 6.0)) < need

    def _near_point(self, r: MissionRobot, x: float, y: float, point: str | None) -> bool:
        """Whether robot ``r`` (at x, y) is at or within 2 m of ``point``, a patrol point."""
        if point is None or point == DEPOT or r.location != point:
            return False
        px, py = self.world.locations[point].at
        return math.hypot(x - px, y - py) < 2.0


def _pair(a: str, b: str) -> tuple[str, str]:
    """The key of a robot pair, whichever robot asks."""
    return (a, b) if a < b else (b, a)

"""The world model: a plant's walls, doors, rooms, patrol points, depot, sources and mission.

A world is read from a YAML file (format: ``docs/worlds.md``) and fully validated before any
engine starts: unknown fields, values out of range, patrol points inside walls and points that
no path reaches all raise :class:`~amarl_sim.util.errors.ConfigError` naming the file and field.
Pure module: no pybullet, ompl or stormpy.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import json
import math
import os
import re
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from amarl_sim import assets
from amarl_sim.geometry import (
    CLEARANCE_BYTES_PER_CELL,
    Box,
    ClearanceMap,
    Point,
    distance_to_boxes,
    distance_to_polygon_edges,
    grid_shape,
    point_in_polygon,
    reachable_mask,
)
from amarl_sim.models.noise import WorldNoise, parse_noise
from amarl_sim.models.radiation import Source
from amarl_sim.util.cachefile import cache_dir, write_bytes_atomic
from amarl_sim.util.errors import ConfigError
from amarl_sim.util.yamlfile import read_yaml

DEPOT = "depot"
#: Clearance (m) used to validate a world on its own, before a fleet is known.
NOMINAL_CLEARANCE_M = 0.3
#: Grid spacing (m) of the clearance map used by validation and planning.
CLEARANCE_RESOLUTION_M = 0.02
#: Default memory limit of one clearance map, in MiB (``$AMARL_MAX_GRID_MB`` overrides it):
#: about 38 million cells, a plant of some 124 m x 124 m at 2 cm.
DEFAULT_MAX_GRID_MB = 2048
#: Most wall pieces (outline edges and interior walls between their doors) a world may have;
#: the clearance map measures every cell against every piece.
MAX_WALL_PIECES = 1000
#: Longest simulated mission a world may ask for, in seconds (one day).
MAX_MISSION_TIME_S = 86_400.0
#: Most visits per patrol point (the paper's V is 3; the encodings' counters grow with V).
MAX_VISITS_PER_POINT = 20


@dataclass(frozen=True)
class Door:
    """A gap in a wall: ``at_m`` metres from the wall's start point, ``width_m`` wide."""

    at_m: float
    width_m: float


@dataclass(frozen=True)
class Wall:
    """A straight interior wall from ``start`` to ``end`` with optional door gaps."""

    start: Point
    end: Point
    doors: tuple[Door, ...] = ()


@dataclass(frozen=True)
class Doorway:
    """Door ``door`` of interior wall ``wall``: its centre and the ends of its gap."""

    wall: int
    door: int
    centre: Point
    gap: tuple[Point, Point]

    @property
    def label(self) -> str:
        return f"walls[{self.wall}].doors[{self.door}] at ({self.centre[0]:g}, {self.centre[1]:g})"


@dataclass(frozen=True)
class Room:
    """A named axis-aligned room ``rect = (x0, y0, x1, y1)`` in metres."""

    name: str
    rect: tuple[float, float, float, float]

    def contains(self, p: Point) -> bool:
        x0, y0, x1, y1 = self.rect
        return x0 <= p[0] <= x1 and y0 <= p[1] <= y1


@dataclass(frozen=True)
class Location:
    """A named place robots travel to: a patrol point or the depot."""

    name: str
    at: Point
    room: str


@dataclass(frozen=True)
class Mission:
    """What the team must do and the limits it must respect.

    Args:
        visits_per_point: visits each patrol point needs (the paper's V = 3).
        max_risk: the team's maximum acceptable total risk for one mission (1.0 = one robot's
            damage dose).
        min_battery_pct: each robot's minimum battery level (% of capacity) at the end.
        inspection_s: dwell time of one inspection at a patrol point, seconds.
        option_time_limit_s: time budget of one option (travel plus inspection), seconds.
        mission_time_limit_s: time limit of one mission, seconds of simulated time.
    """

    visits_per_point: int = 3
    max_risk: float = 0.1
    min_battery_pct: float = 30.0
    inspection_s: float = 4.0
    option_time_limit_s: float = 120.0
    mission_time_limit_s: float = 1800.0


@dataclass(frozen=True, eq=False)  # identity equality: worlds are cached per object
class World:
    """A validated plant. Build it with :func:`load_world`."""

    name: str
    description: str
    source_file: str
    outline: tuple[Point, ...]
    wall_thickness_m: float
    wall_height_m: float
    walls: tuple[Wall, ...]
    rooms: Mapping[str, Room]
    depot: Location
    patrol_points: Mapping[str, Location]
    sources: tuple[Source, ...]
    mission: Mission
    data: Mapping[str, Any] = field(repr=False, compare=False, default_factory=dict)
    noise: WorldNoise = field(default_factory=WorldNoise)
    #: Things in the file that load but may not be meant (docs/worlds.md, "Warnings").
    warnings: tuple[str, ...] = field(repr=False, compare=False, default=())
    #: The option-path planner the file names (``planner:``), or ``None`` for the default; the
    #: planning layer checks the name (``planning.options.world_planner_settings``).
    planner: str | None = None

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        xs = [p[0] for p in self.outline]
        ys = [p[1] for p in self.outline]
        return (min(xs), min(ys), max(xs), max(ys))

    @property
    def locations(self) -> dict[str, Location]:
        """The depot first, then the patrol points in order p1..pK."""
        return {DEPOT: self.depot, **self.patrol_points}

    @property
    def point_names(self) -> tuple[str, ...]:
        return tuple(self.patrol_points)

    @property
    def hash(self) -> str:
        """Content hash of the parsed world (not of the file's formatting)."""
        return _content_hash(self.data)

    def wall_boxes(self) -> list[Box]:
        """Every wall as a box: the outline's edges and the interior walls, doors cut out."""
        boxes: list[Box] = []
        t = self.wall_thickness_m
        n = len(self.outline)
        for i in range(n):
            a, b = self.outline[i], self.outline[(i + 1) % n]
            boxes.extend(_wall_pieces(Wall(a, b), t, extend=t / 2))
        for w in self.walls:
            boxes.extend(_wall_pieces(w, t, extend=0.0))
        return boxes

    def doorways(self) -> list[Doorway]:
        """Every door of the interior walls, with where its gap lies."""
        out = []
        for i, w in enumerate(self.walls):
            (x0, y0), (x1, y1) = w.start, w.end
            length = math.hypot(x1 - x0, y1 - y0)
            ux, uy = (x1 - x0) / length, (y1 - y0) / length
            for j, d in enumerate(w.doors):
                a, b = d.at_m - d.width_m / 2, d.at_m + d.width_m / 2
                out.append(Doorway(i, j, (x0 + ux * d.at_m, y0 + uy * d.at_m),
                                   ((x0 + ux * a, y0 + uy * a), (x0 + ux * b, y0 + uy * b))))
        return out

    def with_door_closed(self, wall: int, door: int) -> World:
        """This world with door ``door`` of interior wall ``wall`` shut: a solid wall there, and
        its file's data to match (its hash differs: paths planned in it are cached apart)."""
        walls = list(self.walls)
        w = walls[wall]
        walls[wall] = Wall(w.start, w.end, w.doors[:door] + w.doors[door + 1:])
        data = json.loads(json.dumps(self.data, default=str))
        data_walls = data.get("walls") or []
        if wall < len(data_walls) and isinstance(data_walls[wall], dict):
            doors = list(data_walls[wall].get("doors") or [])
            if door < len(doors):
                doors.pop(door)
            data_walls[wall]["doors"] = doors
        return dataclasses.replace(self, walls=tuple(walls), data=data)

    def clearance_map(self) -> ClearanceMap:
        """The distance-to-wall map of this world (computed once per world)."""
        return _clearance_map(self)

    def room_of(self, p: Point) -> str | None:
        for room in self.rooms.values():
            if room.contains(p):
                return room.name
        return None


#: Bump when the clearance map's computation changes, so that stale cached grids are not read.
CLEARANCE_VERSION = 1


@lru_cache(maxsize=16)
def _clearance_map(world: World) -> ClearanceMap:
    check_grid_size(world.bounds, world.source_file)
    boxes = world.wall_boxes()
    # Cached on disk by the geometry alone (about a second for Map B; every command needs it).
    key = hashlib.sha256(json.dumps(
        {"boxes": [dataclasses.astuple(b) for b in boxes], "bounds": list(world.bounds),
         "resolution_m": CLEARANCE_RESOLUTION_M, "version": CLEARANCE_VERSION}
    ).encode()).hexdigest()[:16]
    cache_file = cache_dir() / "clearance" / f"{world.name}_{key}.npy"
    grid = None
    with contextlib.suppress(OSError, ValueError):  # absent, unreadable or not a grid
        grid = np.load(cache_file, allow_pickle=False)
    if grid is not None:
        with contextlib.suppress(ValueError):  # a grid of another shape: computed again
            return ClearanceMap.from_grid(grid, world.bounds, CLEARANCE_RESOLUTION_M)
    try:
        cmap = ClearanceMap(boxes, world.bounds, CLEARANCE_RESOLUTION_M)
    except MemoryError:
        # Within the limit, but this process may hold less (a ulimit, a busy machine).
        nx, ny = grid_shape(world.bounds, CLEARANCE_RESOLUTION_M)
        raise ConfigError(
            world.source_file, "outline",
            f"out of memory building its clearance grid: {nx:,} x {ny:,} cells at "
            f"{CLEARANCE_RESOLUTION_M} m need about {_mib(nx * ny * CLEARANCE_BYTES_PER_CELL)}",
            "free memory, or set $AMARL_MAX_GRID_MB to what this machine can give",
        ) from None
    with contextlib.suppress(OSError):  # a read-only cache only costs the second again
        write_bytes_atomic(cache_file, _npy_bytes(cmap.grid))
    return cmap


def _npy_bytes(grid: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, grid, allow_pickle=False)
    return buf.getvalue()


def max_grid_bytes() -> int:
    """The memory limit of one clearance map: ``$AMARL_MAX_GRID_MB`` MiB, else the default."""
    text = os.environ.get("AMARL_MAX_GRID_MB", "").strip()
    if not text:
        return DEFAULT_MAX_GRID_MB * 2**20
    fix = f"set it to a positive number of MiB (e.g. {DEFAULT_MAX_GRID_MB}), or unset it"
    try:
        mb = float(text)
    except ValueError:
        raise ConfigError("$AMARL_MAX_GRID_MB", repr(text), "not a number of MiB", fix) from None
    # nan and inf parse as floats; zero or less would refuse every plant.
    if not math.isfinite(mb) or mb <= 0:
        raise ConfigError("$AMARL_MAX_GRID_MB", repr(text), "the limit must be a positive, finite "
                          "number of MiB", fix)
    return max(1, int(mb * 2**20))


def check_grid_size(bounds: tuple[float, float, float, float], source: str) -> None:
    """Raise before allocation if the clearance map of a plant this size exceeds the limit."""
    nx, ny = grid_shape(bounds, CLEARANCE_RESOLUTION_M)
    need = nx * ny * CLEARANCE_BYTES_PER_CELL
    limit = max_grid_bytes()
    if need > limit:
        w, h = bounds[2] - bounds[0], bounds[3] - bounds[1]
        side = math.sqrt(limit / CLEARANCE_BYTES_PER_CELL) * CLEARANCE_RESOLUTION_M
        raise ConfigError(
            source, "outline",
            f"the plant is {w:g} m x {h:g} m: its clearance grid at {CLEARANCE_RESOLUTION_M} m "
            f"would have {nx:,} x {ny:,} cells and take about {_mib(need)}, over the limit of "
            f"{_mib(limit)}",
            f"make the plant smaller (the limit allows about {side:.0f} m x {side:.0f} m) or "
            "raise the limit with $AMARL_MAX_GRID_MB on a machine with the memory",
        )


def _mib(n: float) -> str:
    return f"{n / 2**30:,.1f} GiB" if n >= 2**30 else f"{n / 2**20:,.0f} MiB"


def _wall_pieces(wall: Wall, thickness: float, extend: float) -> list[Box]:
    (x0, y0), (x1, y1) = wall.start, wall.end
    length = math.hypot(x1 - x0, y1 - y0)
    yaw = math.atan2(y1 - y0, x1 - x0)
    # Solid intervals along the wall, in metres from its start, after cutting the doors.
    cuts = sorted((d.at_m - d.width_m / 2, d.at_m + d.width_m / 2) for d in wall.doors)
    solid: list[tuple[float, float]] = []
    s = -extend
    for c0, c1 in cuts:
        if c0 > s:
            solid.append((s, c0))
        s = max(s, c1)
    if length + extend > s:
        solid.append((s, length + extend))
    ux, uy = math.cos(yaw), math.sin(yaw)
    out = []
    for a, b in solid:
        if b - a < 1e-6:
            continue
        mid = (a + b) / 2
        out.append(Box(x0 + ux * mid, y0 + uy * mid, b - a, thickness, yaw))
    return out


# ---------------------------------------------------------------------------------------------
# Loading and validation
# ---------------------------------------------------------------------------------------------

_TOP_FIELDS = {
    "name", "description", "outline", "wall_thickness_m", "wall_height_m", "door_width_m",
    "walls", "rooms", "depot", "patrol_points", "sources", "mission", "noise", "planner",
}
_MISSION_FIELDS = set(Mission.__dataclass_fields__)


class _Reader:
    """Typed access to a parsed YAML mapping with errors that name the file and field."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, fieldpath: str, problem: str, fix: str = "") -> ConfigError:
        return ConfigError(self.source, fieldpath or "(top level)", problem, fix)

    def mapping(self, value: Any, path: str, allowed: set[str] | None = None) -> dict:
        if value is None and not path:
            raise self.fail(path, "the file is empty", "see docs/worlds.md for the format")
        if not isinstance(value, dict):
            raise self.fail(path, f"expected a mapping of fields, got {describe_value(value)}")
        if allowed is not None:
            unknown = sorted(str(k) for k in value if k not in allowed)
            if unknown:
                raise self.fail(
                    f"{path}.{unknown[0]}" if path else unknown[0],
                    "unknown field",
                    f"remove it or use one of: {', '.join(sorted(allowed))}",
                )
        return value

    def sequence(self, value: Any, path: str, what: str) -> list:
        """A list (``None``, a missing optional list, is empty)."""
        if value is None:
            return []
        if not isinstance(value, list):
            raise self.fail(path, f"expected a list of {what}, got {describe_value(value)}")
        return value

    def names(self, value: Any, path: str, what: str) -> dict:
        """A mapping from names (text) to specs (``None`` is empty)."""
        if value is None:
            return {}
        d = self.mapping(value, path)
        for key in d:
            if not isinstance(key, str) or not key.strip():
                raise self.fail(path, f"{what} names must be text, got {describe_value(key)}")
        return d

    def text(self, value: Any, path: str) -> str:
        if not isinstance(value, str):
            raise self.fail(path, f"expected text, got {describe_value(value)}")
        return value

    def number(
        self, value: Any, path: str, lo: float | None = None, hi: float | None = None,
        lo_open: bool = False,
    ) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            fix = ("write it without quotes" if isinstance(value, str) and _numeric(value)
                   else "write a number (units are in the field's name)")
            raise self.fail(path, f"expected a number, got {describe_value(value)}", fix)
        try:
            v = float(value)
        except OverflowError:
            v = math.inf  # an integer too large for a float
        if not math.isfinite(v):
            raise self.fail(path, f"must be a finite number, got {describe_value(value)}")
        if lo is not None and (v < lo or (lo_open and v == lo)):
            bound = f"> {lo:g}" if lo_open else f">= {lo:g}"
            raise self.fail(path, f"{v:g} is out of range", f"use a value {bound}")
        if hi is not None and v > hi:
            raise self.fail(path, f"{v:g} is out of range", f"use a value <= {hi:g}")
        return v

    def integer(self, value: Any, path: str, lo: int, hi: int) -> int:
        v = self.number(value, path, lo, hi)
        if v != int(v):
            raise self.fail(path, f"expected a whole number, got {v:g}", f"use {round(v)}")
        return int(v)

    def point(self, value: Any, path: str) -> Point:
        if not isinstance(value, list | tuple) or len(value) != 2:
            raise self.fail(path, f"expected [x, y] in metres, got {describe_value(value)}",
                            "write two numbers, e.g. [4.0, 2.5]")
        return (self.number(value[0], path + "[0]"), self.number(value[1], path + "[1]"))


def _numeric(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def describe_value(value: Any) -> str:
    """A value as a message shows it: what it is, in plain words, and a short form of it."""
    if value is None:
        return "nothing (an empty value)"
    if isinstance(value, bool):
        return f"{str(value).lower()} (a yes/no value)"
    if isinstance(value, str):
        short = value if len(value) <= 40 else value[:37] + "..."
        return f"the text {short!r}"
    if isinstance(value, dict):
        return f"a mapping of {len(value)} field(s)"
    if isinstance(value, list):
        return f"a list of {len(value)} item(s)"
    if isinstance(value, int | float):
        try:
            return f"{float(value):g}"
        except OverflowError:
            return "a number too large"
    return f"the value {str(value)[:40]!r}"


#: A world's name: it names cache files and pictures, so no path separators.
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9 _.+-]{0,63}")


def load_world(path: str | Path, check_reachability: bool = True) -> World:
    """Read and validate a world file.

    Args:
        path: a YAML world file.
        check_reachability: also check that every patrol point can be reached from the depot
            with the nominal clearance (slower: builds the clearance map).

    Raises:
        ConfigError: naming the file, the field or point, and what would fix it.
    """
    raw = read_yaml(path, "world")
    return parse_world(raw, str(path), check_reachability=check_reachability)


def _inside_outline(p: Point, outline: tuple[Point, ...], tol_m: float) -> bool:
    """Inside the outline, or within ``tol_m`` of its boundary."""
    return (
        point_in_polygon(p[0], p[1], outline)
        or distance_to_polygon_edges(p[0], p[1], outline) <= tol_m
    )


def parse_world(raw: Any, source: str, check_reachability: bool = True) -> World:
    """Validate a parsed world mapping (see :func:`load_world`)."""
    r = _Reader(source)
    d = r.mapping(raw, "", _TOP_FIELDS)
    examples = {
        "name": "name: my_plant",
        "outline": "outline: [[0, 0], [20, 0], [20, 12], [0, 12]] (metres, corners in order)",
        "depot": "depot: {at: [10, 6]}",
        "patrol_points": "patrol_points: {p1: {at: [6, 10]}}",
        "mission": "mission: {max_risk: 0.1, min_battery_pct: 30}",
    }
    for req, example in examples.items():
        if req not in d:
            raise r.fail(req, "missing required field",
                         f"add {example}; the bundled map_c.yaml has every field")
    name = r.text(d["name"], "name")
    if not _NAME.fullmatch(name):
        raise r.fail(
            "name", f"{name[:40]!r} is not a usable name",
            "use up to 64 letters, digits, spaces and _ . + -, starting with a letter or digit",
        )
    description = d.get("description", "")
    description = "" if description is None else r.text(description, "description")
    thickness = r.number(d.get("wall_thickness_m", 0.2), "wall_thickness_m", 0.01, 2.0)
    height = r.number(d.get("wall_height_m", 1.0), "wall_height_m", 0.1, 10.0)
    door_width = r.number(d.get("door_width_m", 1.4), "door_width_m", 0.3, 10.0)

    corners = r.sequence(d["outline"], "outline", "[x, y] corners")
    if len(corners) < 3:
        raise r.fail("outline", "expected a list of at least 3 [x, y] corners")
    if len(corners) > MAX_WALL_PIECES:
        raise r.fail("outline", f"{len(corners)} corners, over the limit of {MAX_WALL_PIECES}")
    outline = tuple(r.point(p, f"outline[{i}]") for i, p in enumerate(corners))
    xs, ys = [p[0] for p in outline], [p[1] for p in outline]
    if max(xs) - min(xs) < 1.0 or max(ys) - min(ys) < 1.0 or _polygon_area(outline) < 1.0:
        raise r.fail("outline", "the outline encloses less than 1 m x 1 m of floor",
                     "give the plant's corners in metres, in order round its boundary")
    # Before any grid is built: the clearance map of a huge plant would not fit in memory.
    check_grid_size((min(xs), min(ys), max(xs), max(ys)), source)
    pieces = len(outline)

    walls = []
    for i, w in enumerate(r.sequence(d.get("walls"), "walls", "walls")):
        wp = f"walls[{i}]"
        w = r.mapping(w, wp, {"from", "to", "doors"})
        a, b = r.point(w.get("from"), wp + ".from"), r.point(w.get("to"), wp + ".to")
        for end, at in (("from", a), ("to", b)):
            if not _inside_outline(at, outline, thickness):
                raise r.fail(f"{wp}.{end}", f"{at} lies outside the outline",
                             "interior walls run inside the plant; move the end inside")
        length = math.dist(a, b)
        if length < 1e-6:
            raise r.fail(wp, "wall has zero length", "give distinct from and to points")
        doors = []
        for j, dd in enumerate(r.sequence(w.get("doors"), wp + ".doors", "doors")):
            dp = f"{wp}.doors[{j}]"
            if isinstance(dd, dict):
                dd = r.mapping(dd, dp, {"at_m", "width_m"})
                at = r.number(dd.get("at_m"), dp + ".at_m", 0.0)
                width = r.number(dd.get("width_m", door_width), dp + ".width_m", 0.3)
            else:
                at, width = r.number(dd, dp, 0.0), door_width
            if at + width / 2 > length + 1e-9 or at - width / 2 < -1e-9:
                raise r.fail(
                    dp,
                    f"door at {at:g} m (width {width:g} m) does not fit in a {length:.2f} m wall",
                    f"use at_m between {width / 2:g} and {length - width / 2:.2f}"
                    if length >= width else "use a narrower door or a longer wall",
                )
            doors.append(Door(at, width))
        pieces += len(doors) + 1
        if pieces > MAX_WALL_PIECES:
            raise r.fail(wp, f"the walls make more than {MAX_WALL_PIECES} wall pieces",
                         "use fewer walls or doors")
        walls.append(Wall(a, b, tuple(doors)))

    rooms = {}
    for rname, room in r.names(d.get("rooms"), "rooms", "room").items():
        rp = f"rooms.{rname}"
        room = r.mapping(room, rp, {"rect"})
        rect = room.get("rect")
        if not isinstance(rect, list) or len(rect) != 4:
            raise r.fail(rp + ".rect", f"expected [x0, y0, x1, y1], got {describe_value(rect)}")
        x0, y0, x1, y1 = (r.number(v, f"{rp}.rect[{k}]") for k, v in enumerate(rect))
        if x1 <= x0 or y1 <= y0:
            raise r.fail(rp + ".rect", f"needs x1 > x0 and y1 > y0, got {rect}",
                         "give the corners as [x_min, y_min, x_max, y_max]")
        for corner in ((x0, y0), (x1, y0), (x1, y1), (x0, y1)):
            if not _inside_outline(corner, outline, thickness / 2):
                raise r.fail(rp + ".rect", f"corner {corner} lies outside the outline",
                             "a room is part of the plant: keep it inside the outline")
        rooms[rname] = Room(rname, (x0, y0, x1, y1))

    def location(lname: str, spec: Any, lpath: str) -> Location:
        spec = r.mapping(spec, lpath, {"at", "room"})
        at = r.point(spec.get("at"), lpath + ".at")
        if not point_in_polygon(at[0], at[1], outline):
            raise r.fail(lpath + ".at", f"{at} lies outside the outline", "move it inside")
        room = spec.get("room")
        if room is not None:
            room = r.text(room, lpath + ".room")
            if room not in rooms:
                raise r.fail(lpath + ".room", f"unknown room {room!r}", "declare it under rooms")
            if not rooms[room].contains(at):
                inside = next((rm.name for rm in rooms.values() if rm.contains(at)), None)
                fix = f"move it into {room!r}" + (f", or name room {inside!r}" if inside else
                                                  ", or leave room out")
                raise r.fail(lpath + ".at", f"{at} is not inside room {room!r}", fix)
        else:
            room = next((rm.name for rm in rooms.values() if rm.contains(at)), "")
        return Location(lname, at, room)

    depot = location(DEPOT, d["depot"], "depot")
    pts_raw = r.mapping(d["patrol_points"], "patrol_points")
    if not pts_raw:
        raise r.fail("patrol_points", "no patrol points", "add p1, p2, ...")
    expected = [f"p{k}" for k in range(1, len(pts_raw) + 1)]
    if list(map(str, pts_raw)) != expected:
        shown = ", ".join(str(k) for k in list(pts_raw)[:12])
        raise r.fail(
            "patrol_points",
            f"names must be p1..p{len(pts_raw)} in order, got {shown}",
            "rename them p1, p2, ... in the order they appear",
        )
    points = {n: location(n, spec, f"patrol_points.{n}") for n, spec in pts_raw.items()}

    sources = []
    source_paths: dict[str, str] = {}
    for i, s in enumerate(r.sequence(d.get("sources"), "sources", "sources")):
        sp = f"sources[{i}]"
        s = r.mapping(s, sp, {"name", "at", "strength_gy_per_h_at_1m", "radius_m"})
        sname = r.text(s["name"], sp + ".name") if "name" in s else f"s{i + 1}"
        if sname in source_paths:
            raise r.fail(sp + ".name", f"{sname!r} is also the name of {source_paths[sname]}",
                         "give each source its own name")
        source_paths[sname] = sp
        at = r.point(s.get("at"), sp + ".at")
        if not point_in_polygon(at[0], at[1], outline):
            raise r.fail(sp + ".at", f"{sname} at {at} lies outside the outline",
                         "move it inside the plant: the dose model covers the plant only")
        strength = r.number(
            s.get("strength_gy_per_h_at_1m"), sp + ".strength_gy_per_h_at_1m", 0.0, 1e9,
            lo_open=True,
        )
        radius = r.number(s.get("radius_m", 0.5), sp + ".radius_m", 0.05, 100.0)
        sources.append(Source(sname, at, strength, radius))

    m = r.mapping(d["mission"], "mission", _MISSION_FIELDS)
    # The two limits are what is guaranteed: a default would be a guarantee nobody wrote.
    for key, what, example in (
        ("max_risk", "the bound on the team's total risk that synthesis verifies and the shield "
         "keeps", "max_risk: 0.1"),
        ("min_battery_pct", "the battery every robot must still hold at the end", "min_battery_pct: 30"),
    ):
        if key not in m:
            raise r.fail(f"mission.{key}", f"missing: {what}",
                         f"add {example} under mission: (the bundled maps' value)")
    mission = Mission(
        visits_per_point=r.integer(
            m.get("visits_per_point", 3), "mission.visits_per_point", 1, MAX_VISITS_PER_POINT
        ),
        max_risk=r.number(m["max_risk"], "mission.max_risk", 0.0, 1.0, lo_open=True),
        min_battery_pct=r.number(m["min_battery_pct"], "mission.min_battery_pct", 0.0, 99.0),
        inspection_s=r.number(
            m.get("inspection_s", 4.0), "mission.inspection_s", 0.0, MAX_MISSION_TIME_S
        ),
        option_time_limit_s=r.number(
            m.get("option_time_limit_s", 120.0), "mission.option_time_limit_s", 1.0,
            MAX_MISSION_TIME_S,
        ),
        mission_time_limit_s=r.number(
            m.get("mission_time_limit_s", 1800.0), "mission.mission_time_limit_s", 1.0,
            MAX_MISSION_TIME_S,
        ),
    )
    if mission.inspection_s >= mission.option_time_limit_s:
        raise r.fail(
            "mission.inspection_s",
            f"an inspection of {mission.inspection_s:g} s does not fit in an option of "
            f"{mission.option_time_limit_s:g} s (option_time_limit_s): every inspection would fail",
            "make inspection_s shorter than option_time_limit_s",
        )
    noise = parse_noise(WorldNoise, d.get("noise"), source, "noise")
    planner = None if d.get("planner") is None else r.text(d["planner"], "planner")
    data = json.loads(json.dumps(d, default=str))
    boxes_world = World(
        name=name, description=description, source_file=source,
        outline=outline, wall_thickness_m=thickness, wall_height_m=height, walls=tuple(walls),
        rooms=rooms, depot=depot, patrol_points=points, sources=tuple(sources),
        mission=mission, data=data, noise=noise, planner=planner,
    )
    world = dataclasses.replace(boxes_world, warnings=_geometry_warnings(boxes_world))
    check_locations_clear(world, NOMINAL_CLEARANCE_M)
    if check_reachability:
        check_reachable(world, NOMINAL_CLEARANCE_M)
    return world


def _polygon_area(polygon: tuple[Point, ...]) -> float:
    """Area (m²) of a simple polygon, by the shoelace formula."""
    n = len(polygon)
    twice = sum(
        polygon[i][0] * polygon[(i + 1) % n][1] - polygon[(i + 1) % n][0] * polygon[i][1]
        for i in range(n)
    )
    return abs(twice) / 2


def _content_hash(data: Any) -> str:
    """:attr:`World.hash` of a world file's parsed content (JSON types)."""
    text = json.dumps(data, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@lru_cache(maxsize=1)
def _bundled_world_hashes() -> frozenset[str]:
    """The content hashes of the bundled worlds (``assets.WORLDS``)."""
    return frozenset(
        _content_hash(json.loads(json.dumps(read_yaml(assets.worlds_dir() / f, "world"),
                                            default=str)))
        for f in assets.WORLDS.values()
    )


def _geometry_warnings(world: World) -> tuple[str, ...]:
    """What loads but may not be meant: sources inside walls (docs/worlds.md, "Warnings").

    The bundled maps set their valves in walls by design: a world with a bundled map's content
    (the map itself, or a copy of its file by any name) gets no warning for them.
    """
    out = []
    boxes = world.wall_boxes()
    for i, s in enumerate(world.sources):
        if float(distance_to_boxes(np.array(s.at[0]), np.array(s.at[1]), boxes)) == 0.0:
            if world.hash in _bundled_world_hashes():
                continue
            out.append(
                f"{world.source_file}: sources[{i}].at: {s.name} at {s.at} lies inside a wall; "
                "walls do not attenuate radiation, so it irradiates both sides of the wall as "
                "if the wall were not there"
            )
    return tuple(out)


def _location_path(name: str) -> str:
    return "depot.at" if name == DEPOT else f"patrol_points.{name}.at"


def check_locations_clear(world: World, clearance_m: float, who: str = "") -> None:
    """Raise if the depot or a patrol point lies inside a wall or closer than ``clearance_m``."""
    boxes = world.wall_boxes()
    for loc in world.locations.values():
        dist = float(distance_to_boxes(np.array(loc.at[0]), np.array(loc.at[1]), boxes))
        if dist < clearance_m:
            shown = f"{dist:.2f}" if f"{dist:.2f}" != f"{clearance_m:.2f}" else f"{dist:.4f}"
            where = "inside a wall" if dist == 0 else f"{shown} m from a wall"
            robot = f"a {who} robot" if who else "a robot"
            raise ConfigError(
                world.source_file, _location_path(loc.name),
                f"{loc.name} at {loc.at} is {where}; {robot} needs {clearance_m:.2f} m",
                "move it into open floor",
            )


def check_reachable(world: World, clearance_m: float, who: str = "") -> None:
    """Raise if some patrol point cannot be reached from the depot with ``clearance_m``."""
    cmap = world.clearance_map()
    reach = reachable_mask(cmap, clearance_m, world.depot.at)
    xmin, ymin = cmap.bounds[0], cmap.bounds[1]
    for loc in world.patrol_points.values():
        i = int(round((loc.at[0] - xmin) / cmap.resolution_m))
        j = int(round((loc.at[1] - ymin) / cmap.resolution_m))
        if not reach[i, j]:
            robot = f" a {who} robot" if who else " a robot"
            local = float(cmap.grid[i, j] - cmap._slack)  # the grid's (conservative) clearance
            if local < clearance_m:  # the point itself, not the way to it
                exact = float(distance_to_boxes(np.array(loc.at[0]), np.array(loc.at[1]),
                                                world.wall_boxes()))
                raise ConfigError(
                    world.source_file, _location_path(loc.name),
                    f"{loc.name} at {loc.at} is {exact:.3f} m from a wall: on the limit of the "
                    f"{clearance_m:.2f} m{robot} needs, within the planner's grid "
                    f"({cmap.resolution_m * 100:g} cm), so no path can end there",
                    f"move it at least {cmap.resolution_m * 100:g} cm further into open floor",
                )
            raise ConfigError(
                world.source_file, _location_path(loc.name),
                f"no path from the depot reaches {loc.name} for{robot} "
                f"(needs {clearance_m:.2f} m clearance)",
                "open a door (walls[i].doors) or widen one on the way",
            )


def world_summary(world: World) -> dict[str, Any]:
    """The facts ``amarl worlds`` shows for one world."""
    x0, y0, x1, y1 = world.bounds
    return {
        "name": world.name,
        "size_m": [round(x1 - x0, 2), round(y1 - y0, 2)],
        "rooms": len(world.rooms),
        "patrol_points": len(world.patrol_points),
        "sources": len(world.sources),
        "doors": [[round(d.centre[0], 3), round(d.centre[1], 3)] for d in world.doorways()],
        "visits_per_point": world.mission.visits_per_point,
        "max_risk": world.mission.max_risk,
        "min_battery_pct": world.mission.min_battery_pct,
        "file": world.source_file,
        "description": world.description,
    }


def mission_dict(world: World) -> dict[str, Any]:
    return asdict(world.mission)

"""The world model: a plant's walls, doors, rooms, patrol points, depot, sources and mission.

A world is read from a YAML file (format: ``docs/worlds.md``) and fully validated before any
engine starts: unknown fields, values out of range, patrol points inside walls and points that
no path reaches all raise :class:`~amarl_sim.errors.ConfigError` naming the file and field.
Pure module: no pybullet, ompl or stormpy.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from amarl_sim.errors import ConfigError
from amarl_sim.geometry import (
    Box,
    ClearanceMap,
    Point,
    distance_to_boxes,
    point_in_polygon,
    reachable_mask,
)
from amarl_sim.models.noise import WorldNoise, parse_noise

DEPOT = "depot"
#: Clearance (m) used to validate a world on its own, before a fleet is known.
NOMINAL_CLEARANCE_M = 0.3
#: Grid spacing (m) of the clearance map used by validation and planning.
CLEARANCE_RESOLUTION_M = 0.02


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
class Source:
    """A radiation source.

    Args:
        name: identifier used in messages and pictures.
        at: position (m).
        strength_gy_per_h_at_1m: unshielded dose rate at 1 m, in gray per hour.
        radius_m: near-field radius; the inverse-square law is capped inside it.
    """

    name: str
    at: Point
    strength_gy_per_h_at_1m: float
    radius_m: float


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
        text = json.dumps(self.data, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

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

    def clearance_map(self) -> ClearanceMap:
        """The distance-to-wall map of this world (computed once per world)."""
        return _clearance_map(self)

    def room_of(self, p: Point) -> str | None:
        for room in self.rooms.values():
            if room.contains(p):
                return room.name
        return None


@lru_cache(maxsize=16)
def _clearance_map(world: World) -> ClearanceMap:
    return ClearanceMap(world.wall_boxes(), world.bounds, CLEARANCE_RESOLUTION_M)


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
    "walls", "rooms", "depot", "patrol_points", "sources", "mission", "noise",
}  # fmt: skip
_MISSION_FIELDS = set(Mission.__dataclass_fields__)


class _Reader:
    """Typed access to a parsed YAML mapping with errors that name the file and field."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, fieldpath: str, problem: str, fix: str = "") -> ConfigError:
        return ConfigError(self.source, fieldpath, problem, fix)

    def mapping(self, value: Any, path: str, allowed: set[str] | None = None) -> dict:
        if not isinstance(value, dict):
            raise self.fail(path, f"expected a mapping, got {type(value).__name__}")
        if allowed is not None:
            unknown = sorted(set(value) - allowed)
            if unknown:
                raise self.fail(
                    f"{path}.{unknown[0]}" if path else unknown[0],
                    "unknown field",
                    f"remove it or use one of: {', '.join(sorted(allowed))}",
                )
        return value

    def number(
        self, value: Any, path: str, lo: float | None = None, hi: float | None = None,
        lo_open: bool = False,
    ) -> float:  # fmt: skip
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(path, f"expected a number, got {value!r}")
        v = float(value)
        if not math.isfinite(v):
            raise self.fail(path, f"must be finite, got {value!r}")
        if lo is not None and (v < lo or (lo_open and v == lo)):
            bound = f"> {lo}" if lo_open else f">= {lo}"
            raise self.fail(path, f"{v} is out of range", f"use a value {bound}")
        if hi is not None and v > hi:
            raise self.fail(path, f"{v} is out of range", f"use a value <= {hi}")
        return v

    def point(self, value: Any, path: str) -> Point:
        if not isinstance(value, list | tuple) or len(value) != 2:
            raise self.fail(path, f"expected [x, y] in metres, got {value!r}")
        return (self.number(value[0], path + "[0]"), self.number(value[1], path + "[1]"))


def load_world(path: str | Path, check_reachability: bool = True) -> World:
    """Read and validate a world file.

    Args:
        path: a YAML world file.
        check_reachability: also check that every patrol point can be reached from the depot
            with the nominal clearance (slower: builds the clearance map).

    Raises:
        ConfigError: naming the file, the field or point, and what would fix it.
    """
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise ConfigError(str(path), "(file)", "no such world file") from None
    except yaml.YAMLError as exc:
        raise ConfigError(str(path), "(file)", f"not valid YAML: {exc}") from None
    return parse_world(raw, str(path), check_reachability=check_reachability)


def parse_world(raw: Any, source: str, check_reachability: bool = True) -> World:
    """Validate a parsed world mapping (see :func:`load_world`)."""
    r = _Reader(source)
    d = r.mapping(raw, "", _TOP_FIELDS)
    for req in ("name", "outline", "depot", "patrol_points", "mission"):
        if req not in d:
            raise r.fail(req, "missing required field", "see docs/worlds.md for the format")
    name = str(d["name"])
    thickness = r.number(d.get("wall_thickness_m", 0.2), "wall_thickness_m", 0.01, 2.0)
    height = r.number(d.get("wall_height_m", 1.0), "wall_height_m", 0.1, 10.0)
    door_width = r.number(d.get("door_width_m", 1.4), "door_width_m", 0.3, 10.0)

    if not isinstance(d["outline"], list) or len(d["outline"]) < 3:
        raise r.fail("outline", "expected a list of at least 3 [x, y] corners")
    outline = tuple(r.point(p, f"outline[{i}]") for i, p in enumerate(d["outline"]))

    walls = []
    for i, w in enumerate(d.get("walls") or []):
        wp = f"walls[{i}]"
        w = r.mapping(w, wp, {"from", "to", "doors"})
        a, b = r.point(w.get("from"), wp + ".from"), r.point(w.get("to"), wp + ".to")
        length = math.dist(a, b)
        if length < 1e-6:
            raise r.fail(wp, "wall has zero length", "give distinct from and to points")
        doors = []
        for j, dd in enumerate(w.get("doors") or []):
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
                    f"door at {at} m (width {width} m) does not fit in a {length:.2f} m wall",
                    f"use at_m between {width / 2} and {length - width / 2:.2f}",
                )
            doors.append(Door(at, width))
        walls.append(Wall(a, b, tuple(doors)))

    rooms = {}
    for rname, room in (d.get("rooms") or {}).items():
        rp = f"rooms.{rname}"
        room = r.mapping(room, rp, {"rect"})
        rect = room.get("rect")
        if not isinstance(rect, list) or len(rect) != 4:
            raise r.fail(rp + ".rect", f"expected [x0, y0, x1, y1], got {rect!r}")
        x0, y0, x1, y1 = (r.number(v, f"{rp}.rect[{k}]") for k, v in enumerate(rect))
        if x1 <= x0 or y1 <= y0:
            raise r.fail(rp + ".rect", "needs x1 > x0 and y1 > y0")
        rooms[str(rname)] = Room(str(rname), (x0, y0, x1, y1))

    def location(lname: str, spec: Any, lpath: str) -> Location:
        spec = r.mapping(spec, lpath, {"at", "room"})
        at = r.point(spec.get("at"), lpath + ".at")
        if not point_in_polygon(at[0], at[1], outline):
            raise r.fail(lpath + ".at", f"{at} lies outside the outline", "move it inside")
        room = spec.get("room")
        if room is not None and str(room) not in rooms:
            raise r.fail(lpath + ".room", f"unknown room {room!r}", "declare it under rooms")
        if room is None:
            room = next((rm.name for rm in rooms.values() if rm.contains(at)), "")
        elif not rooms[str(room)].contains(at):
            raise r.fail(lpath + ".at", f"{at} is not inside room {room!r}")
        return Location(lname, at, str(room))

    depot = location(DEPOT, d["depot"], "depot")
    pts_raw = r.mapping(d["patrol_points"], "patrol_points")
    if not pts_raw:
        raise r.fail("patrol_points", "no patrol points", "add p1, p2, ...")
    expected = [f"p{k}" for k in range(1, len(pts_raw) + 1)]
    if list(map(str, pts_raw)) != expected:
        raise r.fail(
            "patrol_points",
            f"names must be p1..p{len(pts_raw)} in order, got {list(pts_raw)}",
            "rename them p1, p2, ... in the order they appear",
        )
    points = {n: location(n, spec, f"patrol_points.{n}") for n, spec in pts_raw.items()}

    sources = []
    for i, s in enumerate(d.get("sources") or []):
        sp = f"sources[{i}]"
        s = r.mapping(s, sp, {"name", "at", "strength_gy_per_h_at_1m", "radius_m"})
        at = r.point(s.get("at"), sp + ".at")
        strength = r.number(
            s.get("strength_gy_per_h_at_1m"), sp + ".strength_gy_per_h_at_1m", 0.0, lo_open=True
        )
        radius = r.number(s.get("radius_m", 0.5), sp + ".radius_m", 0.05, lo_open=False)
        sources.append(Source(str(s.get("name", f"s{i + 1}")), at, strength, radius))

    m = r.mapping(d["mission"], "mission", _MISSION_FIELDS)
    mission = Mission(
        visits_per_point=int(r.number(m.get("visits_per_point", 3), "mission.visits_per_point", 1)),
        max_risk=r.number(m.get("max_risk", 0.1), "mission.max_risk", 0.0, 1.0, lo_open=True),
        min_battery_pct=r.number(
            m.get("min_battery_pct", 30.0), "mission.min_battery_pct", 0.0, 99.0
        ),
        inspection_s=r.number(m.get("inspection_s", 4.0), "mission.inspection_s", 0.0),
        option_time_limit_s=r.number(
            m.get("option_time_limit_s", 120.0), "mission.option_time_limit_s", 1.0
        ),
        mission_time_limit_s=r.number(
            m.get("mission_time_limit_s", 1800.0), "mission.mission_time_limit_s", 1.0
        ),
    )
    noise = parse_noise(WorldNoise, d.get("noise"), source, "noise")
    data = json.loads(json.dumps(d, default=str))
    world = World(
        name=name, description=str(d.get("description", "")), source_file=source,
        outline=outline, wall_thickness_m=thickness, wall_height_m=height, walls=tuple(walls),
        rooms=rooms, depot=depot, patrol_points=points, sources=tuple(sources),
        mission=mission, data=data, noise=noise,
    )  # fmt: skip
    check_locations_clear(world, NOMINAL_CLEARANCE_M)
    if check_reachability:
        check_reachable(world, NOMINAL_CLEARANCE_M)
    return world


def _location_path(name: str) -> str:
    return "depot.at" if name == DEPOT else f"patrol_points.{name}.at"


def check_locations_clear(world: World, clearance_m: float, who: str = "") -> None:
    """Raise if the depot or a patrol point lies inside a wall or closer than ``clearance_m``."""
    boxes = world.wall_boxes()
    for loc in world.locations.values():
        dist = float(distance_to_boxes(np.array(loc.at[0]), np.array(loc.at[1]), boxes))
        if dist < clearance_m:
            where = "inside a wall" if dist == 0 else f"{dist:.2f} m from a wall"
            robot = f" for {who}" if who else ""
            raise ConfigError(
                world.source_file, _location_path(loc.name),
                f"{loc.name} at {loc.at} is {where}; a robot{robot} needs {clearance_m:.2f} m",
                "move it into open floor",
            )  # fmt: skip


def check_reachable(world: World, clearance_m: float, who: str = "") -> None:
    """Raise if some patrol point cannot be reached from the depot with ``clearance_m``."""
    cmap = world.clearance_map()
    reach = reachable_mask(cmap, clearance_m, world.depot.at)
    xmin, ymin = cmap.bounds[0], cmap.bounds[1]
    for loc in world.patrol_points.values():
        i = int(round((loc.at[0] - xmin) / cmap.resolution_m))
        j = int(round((loc.at[1] - ymin) / cmap.resolution_m))
        if not reach[i, j]:
            robot = f" {who}" if who else " a robot"
            raise ConfigError(
                world.source_file, _location_path(loc.name),
                f"no path from the depot reaches {loc.name} for{robot} "
                f"(needs {clearance_m:.2f} m clearance)",
                "open a door (walls[i].doors) or widen one on the way",
            )  # fmt: skip


def world_summary(world: World) -> dict[str, Any]:
    """The facts ``amarl worlds`` shows for one world."""
    x0, y0, x1, y1 = world.bounds
    return {
        "name": world.name,
        "size_m": [round(x1 - x0, 2), round(y1 - y0, 2)],
        "rooms": len(world.rooms),
        "patrol_points": len(world.patrol_points),
        "sources": len(world.sources),
        "visits_per_point": world.mission.visits_per_point,
        "max_risk": world.mission.max_risk,
        "min_battery_pct": world.mission.min_battery_pct,
        "file": world.source_file,
        "description": world.description,
    }


def mission_dict(world: World) -> dict[str, Any]:
    return asdict(world.mission)

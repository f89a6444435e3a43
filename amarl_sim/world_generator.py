"""Generated plants for scaling studies: rooms, points, sources and doors from a seed and a
few numbers, written as world files that pass the same validation as the bundled ones.

The layout follows the bundled maps: rooms of 8.5 m x 9.75 m in rows on both sides of
east-west corridors (2.5 m wide), each room with a door onto its corridor; a north-south
*spine* (3 m wide) along the west side joins the corridors through one door each and holds the
depot. With two or more corridors, rooms of one band back onto those of the next (a wall
without doors), so robots from different corridors meet in the spine. ``internal_doors`` adds
doors between neighbouring rooms of a row. Patrol points go into the rooms round-robin (a
seeded order), up to four per room, 2 m off its centre. Sources stand in open floor: the first
``hot_sources`` are strong (500 Gy/h at 1 m, like Map B's leaks), each 1.56 m from the first
point of a room (a Runner inspecting there takes much of a team's risk bound), the rest mild
(80-150 Gy/h) in a room's inner corner, 1.2 m from both walls.

    from amarl_sim.world_generator import GeneratorSettings, generate_world, write_world
    write_world("plant_6x24.yaml", GeneratorSettings(seed=3, rooms=14, points=24, sources=5,
                                                     corridors=2))

``amarl worlds generate`` writes one from the command line. Pure: no engines.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOM_W_M = 8.5
ROOM_D_M = 9.75
CORRIDOR_M = 2.5
SPINE_M = 3.0
DOOR_M = 1.4
# Where points go in a room: offsets from its centre (m), in this order.
_SLOTS = ((-2.0, -2.0), (2.0, 2.0), (-2.0, 2.0), (2.0, -2.0))


@dataclass(frozen=True)
class GeneratorSettings:
    """What to generate.

    Args:
        seed: drives the order of rooms, the sources' rooms and strengths, the internal doors.
        rooms: rooms with a door onto a corridor (at least 1).
        points: patrol points p1..pK (at least 1, at most four per room).
        sources: radiation sources (0 or more), each in a room with a point where there are
            enough.
        hot_sources: how many of them are strong (the rest are mild).
        corridors: east-west corridors (at least 1); rooms are split evenly over their sides.
        internal_doors: extra doors between neighbouring rooms of a row.
        max_risk: the mission's bound on team risk, in (0, 1].
        min_battery_pct: each robot's minimum battery at the end, in [0, 99].
        visits_per_point: inspections of each point per mission (the paper's 3; Map E's 2,
            at which six batteries cover 24 points).
        name: the world's name (default ``gen_<rooms>r_<points>p_s<seed>``).
        planner: the file's ``planner:`` (``"visibility"``: one roadmap for every leg, planned
            in seconds at any size, docs/worlds.md); ``None`` writes none (OMPL, leg by leg).
    """

    seed: int = 0
    rooms: int = 8
    points: int = 8
    sources: int = 3
    hot_sources: int = 2
    corridors: int = 1
    internal_doors: int = 1
    max_risk: float = 0.25
    min_battery_pct: float = 25.0
    visits_per_point: int = 3
    name: str | None = None
    planner: str | None = None

    def __post_init__(self) -> None:
        for field, low in (("rooms", 1), ("points", 1), ("corridors", 1), ("sources", 0),
                           ("hot_sources", 0), ("internal_doors", 0), ("visits_per_point", 1)):
            value = getattr(self, field)
            if not isinstance(value, int) or value < low:
                raise ValueError(f"GeneratorSettings.{field} must be a whole number >= {low}, "
                                 f"got {value!r}")
        if self.points > 4 * self.rooms:
            raise ValueError(f"GeneratorSettings.points: {self.points} points need at least "
                             f"{math.ceil(self.points / 4)} rooms (four per room), got "
                             f"{self.rooms}")
        if not 0 < self.max_risk <= 1:
            raise ValueError(f"GeneratorSettings.max_risk must be in (0, 1], got {self.max_risk}")
        if not 0 <= self.min_battery_pct <= 99:
            raise ValueError("GeneratorSettings.min_battery_pct must be in [0, 99], got "
                             f"{self.min_battery_pct}")
        if self.planner is not None:
            from amarl_sim.planning.options import planner_names

            if self.planner not in planner_names():
                raise ValueError(f"GeneratorSettings.planner must be one of "
                                 f"{', '.join(planner_names())} (or unset), got {self.planner!r}")


def _r(x: float) -> float:
    return round(x, 3)


def generate_world(settings: GeneratorSettings) -> dict[str, Any]:
    """The world file's content (a mapping, as ``parse_world`` reads it)."""
    s = settings
    rng = random.Random(f"amarl-world-{s.seed}-{s.rooms}-{s.points}-{s.sources}-{s.corridors}")
    sides = 2 * s.corridors
    columns = math.ceil(s.rooms / sides)
    band = 2 * ROOM_D_M + CORRIDOR_M
    width, height = SPINE_M + columns * ROOM_W_M, s.corridors * band
    # rooms: (row, column) -> rect; rows 2i (south of corridor i) and 2i + 1 (north of it)
    slots = [(row, col) for col in range(columns) for row in range(sides)]
    rooms: dict[tuple[int, int], tuple[float, float, float, float]] = {}
    for row, col in slots[: s.rooms]:
        corridor, north = divmod(row, 2)
        y0 = corridor * band + (ROOM_D_M + CORRIDOR_M if north else 0.0)
        x0 = SPINE_M + col * ROOM_W_M
        rooms[(row, col)] = (x0, y0, x0 + ROOM_W_M, y0 + ROOM_D_M)
    walls: list[dict[str, Any]] = []
    for i in range(s.corridors):
        south_edge, north_edge = i * band + ROOM_D_M, i * band + ROOM_D_M + CORRIDOR_M
        for edge, row in ((south_edge, 2 * i), (north_edge, 2 * i + 1)):
            doors = [_r((col + 0.5) * ROOM_W_M) for col in range(columns) if (row, col) in rooms]
            walls.append({"from": [SPINE_M, _r(edge)], "to": [_r(width), _r(edge)],
                          "doors": doors})
        if i + 1 < s.corridors:  # the back wall between this band and the next
            walls.append({"from": [SPINE_M, _r((i + 1) * band)], "to": [_r(width),
                                                                      _r((i + 1) * band)]})
    spine_doors = [_r(i * band + ROOM_D_M + CORRIDOR_M / 2) for i in range(s.corridors)]
    walls.append({"from": [SPINE_M, 0], "to": [SPINE_M, _r(height)], "doors": spine_doors})
    # walls between neighbouring columns, per room row; some with an internal door
    partitions = []
    for row in range(sides):
        corridor, north = divmod(row, 2)
        y0 = corridor * band + (ROOM_D_M + CORRIDOR_M if north else 0.0)
        for col in range(1, columns):
            partitions.append((row, col, y0))
    joinable = [i for i, (row, col, _) in enumerate(partitions)
                if (row, col - 1) in rooms and (row, col) in rooms]
    doored = set(rng.sample(joinable, min(s.internal_doors, len(joinable))))
    for i, (_row, col, y0) in enumerate(partitions):
        x = SPINE_M + col * ROOM_W_M
        wall: dict[str, Any] = {"from": [_r(x), _r(y0)], "to": [_r(x), _r(y0 + ROOM_D_M)]}
        if i in doored:
            wall["doors"] = [_r(ROOM_D_M / 2)]
        walls.append(wall)
    names = {key: f"room_{key[0] + 1}_{key[1] + 1}" for key in rooms}
    order = list(rooms)
    rng.shuffle(order)
    points: dict[str, dict[str, Any]] = {}
    held: dict[tuple[int, int], int] = {}
    for k in range(s.points):
        key = order[k % len(order)]
        n = held.get(key, 0)
        held[key] = n + 1
        x0, y0, x1, y1 = rooms[key]
        dx, dy = _SLOTS[n]
        points[f"p{k + 1}"] = {"at": [_r((x0 + x1) / 2 + dx), _r((y0 + y1) / 2 + dy)],
                               "room": names[key]}
    with_points = [key for key in order if key in held]
    others = [key for key in order if key not in held]
    chosen = (with_points + others)[: s.sources]
    if s.sources > len(chosen):  # more sources than rooms: a second one in some rooms
        chosen += [order[i % len(order)] for i in range(s.sources - len(chosen))]
    sources = []
    corner_used: dict[tuple[int, int], int] = {}
    for i, key in enumerate(chosen):
        x0, y0, x1, y1 = rooms[key]
        c = corner_used.get(key, 0)
        corner_used[key] = c + 1
        north = key[0] % 2 == 1
        hot = i < s.hot_sources
        if hot and c == 0 and key in held:
            # 1.56 m from the room's first point, on its side away from the door: a Runner
            # inspecting there takes a large dose (Map B's leaks stand 1.4 m from theirs)
            fx, fy = (x0 + x1) / 2 + _SLOTS[0][0], (y0 + y1) / 2 + _SLOTS[0][1]
            cx, cy = fx + 1.1, fy + (1.1 if north else -1.1)
        else:  # an inner corner, away from the room's corridor door (1.2 m in from both walls)
            cx = x1 - 1.2 if c % 2 == 0 else x0 + 1.2
            cy = (y1 - 1.2) if north else (y0 + 1.2)
        sources.append({
            "name": f"{'leak' if hot else 'valve'}_{i + 1}",
            "at": [_r(cx), _r(cy)],
            "strength_gy_per_h_at_1m": 500 if hot else rng.choice([80, 100, 120, 150]),
            "radius_m": 0.6 if hot else 0.5,
        })
    name = s.name or f"gen_{s.rooms}r_{s.points}p_s{s.seed}"
    return {
        "name": name,
        "description": (f"Generated (seed {s.seed}): {s.rooms} rooms off {s.corridors} "
                        f"corridor(s), {s.points} patrol points, {s.sources} sources "
                        f"({min(s.hot_sources, s.sources)} strong)"),
        "outline": [[0, 0], [_r(width), 0], [_r(width), _r(height)], [0, _r(height)]],
        "wall_thickness_m": 0.2,
        "wall_height_m": 1.0,
        "door_width_m": DOOR_M,
        "walls": walls,
        "rooms": {"spine": {"rect": [0, 0, SPINE_M, _r(height)]},
                  **{f"corridor_{i + 1}": {"rect": [SPINE_M, _r(i * band + ROOM_D_M), _r(width),
                                                    _r(i * band + ROOM_D_M + CORRIDOR_M)]}
                     for i in range(s.corridors)},
                  **{names[key]: {"rect": [_r(v) for v in rect]} for key, rect in rooms.items()}},
        "depot": {"at": [SPINE_M / 2, _r(ROOM_D_M + CORRIDOR_M / 2)], "room": "spine"},
        "patrol_points": points,
        "sources": sources,
        "mission": {"visits_per_point": s.visits_per_point, "max_risk": s.max_risk,
                    "min_battery_pct": s.min_battery_pct, "inspection_s": 4,
                    "option_time_limit_s": 240, "mission_time_limit_s": 7200},
        "noise": {"source_strength_spread": 0.05, "inspection_time_spread": 0.1},
        **({"planner": s.planner} if s.planner is not None else {}),
    }


def world_text(settings: GeneratorSettings) -> str:
    """The world file's text: a comment with the settings, then the YAML."""
    import yaml

    head = "# Generated by amarl_sim.world_generator: " + ", ".join(
        f"{k}={v}" for k, v in vars(settings).items() if v is not None) + "\n"
    return head + yaml.safe_dump(generate_world(settings), sort_keys=False,
                                 default_flow_style=None, width=100)


def write_world(path: str | Path, settings: GeneratorSettings) -> Path:
    """Write the generated world to ``path`` (folders made), validate it, return the path.

    Raises:
        ConfigError: the generated world does not validate (a bug: the message names it).
    """
    from amarl_sim.world import load_world

    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(world_text(settings))
    load_world(out)
    return out


def add_generate_args(parser: Any) -> None:
    """``amarl worlds generate``'s options (one per :class:`GeneratorSettings` field)."""
    defaults = GeneratorSettings()
    parser.add_argument("--out", required=True, help="world file to write (YAML)")
    for field, help_text in (
        ("seed", "drives room order, sources and internal doors"),
        ("rooms", "rooms, each with a door onto a corridor"),
        ("points", "patrol points (at most four per room)"),
        ("sources", "radiation sources"),
        ("hot_sources", "how many sources are strong (500 Gy/h at 1 m)"),
        ("corridors", "east-west corridors off the west spine"),
        ("internal_doors", "doors between neighbouring rooms"),
        ("visits_per_point", "inspections of each point per mission"),
    ):
        parser.add_argument(f"--{field.replace('_', '-')}", type=int,
                            default=getattr(defaults, field), help=help_text)
    parser.add_argument("--max-risk", type=float, default=defaults.max_risk)
    parser.add_argument("--min-battery-pct", type=float, default=defaults.min_battery_pct)
    parser.add_argument("--name", default=None, help="world name (default from the sizes)")
    parser.add_argument("--planner", default=None,
                        help="the file's planner: (visibility: one roadmap for every leg, "
                             "seconds at any size; default: none written, OMPL leg by leg)")
    parser.set_defaults(func=cmd_generate)


def cmd_generate(args: Any) -> int:
    """Write the generated world, validated, and say where."""
    from amarl_sim.util.errors import ConfigError

    fields = ("seed", "rooms", "points", "sources", "hot_sources", "corridors",
              "internal_doors", "max_risk", "min_battery_pct", "visits_per_point", "name",
              "planner")
    try:
        settings = GeneratorSettings(**{f: getattr(args, f) for f in fields})
    except ValueError as exc:
        raise ConfigError("amarl worlds generate", "arguments", str(exc)) from None
    out = write_world(args.out, settings)
    print(f"wrote {out} ({settings.rooms} rooms, {settings.points} points, {settings.sources} "
          "sources); it validates")
    return 0

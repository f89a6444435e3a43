"""Plant changes injected mid-run: a registry of scenarios, parsed and checked before anything runs.

A scenario is written ``<name>:<parameters>@<episode>`` (``source-x2:valve_north@60``): from
that episode on, the plant the team acts in is no longer the calibrated one. Each entry of
:data:`SCENARIOS` (a :class:`ScenarioSpec`) says what it changes and carries its two functions:
one that reads its parameters, checked against the world and the fleet, and one that changes
one episode's live mission (its sources, a robot's battery, a robot's drive) right after the
episode is set up. :func:`parse_scenario` does what every scenario shares (the name, the
episode; unknown ones are ``ConfigError`` s that name the field) and :meth:`Scenario.apply`
calls the entry's. A scenario of one's own is its two functions and
:func:`register_scenario`; ``--scenario`` and ``amarl scenarios`` read the registry.

Pure of engines: the mission it changes is handed in.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from enum import StrEnum
from typing import Any

from amarl_sim.models.radiation import Source
from amarl_sim.util.errors import ConfigError
from amarl_sim.world import Doorway

_FIELD = "--scenario"

#: Near-field radius of a leak, m (as the bundled worlds' valves).
LEAK_RADIUS_M = 0.5

#: How far from a door's centre ``door-blocked:<x>,<y>`` may point, m.
DOOR_REACH_M = 1.5

#: Largest localisation drift ``drift:<robot>=<dx>,<dy>`` may give, m (beyond it a robot's
#: seen pose is off by more than a corridor is wide).
DRIFT_MAX_M = 1.0


class ScenarioKind(StrEnum):
    SOURCE_X2 = "source-x2"
    LEAK = "leak"
    BATTERY = "battery"
    ROBOT_LOST = "robot-lost"
    DOOR_BLOCKED = "door-blocked"
    SOURCE_MOVED = "source-moved"
    FLOOR = "floor"
    WHEEL_WEAR = "wheel-wear"
    MOTOR_LOSS = "motor-loss"
    DRIFT = "drift"


#: A scenario's parameters -> the :class:`Scenario` fields they set: ``(parameters, text,
#: world, fleet)``, with ``text`` the whole scenario as written (for messages); raises a
#: ConfigError naming ``--scenario`` and the parameter.
ParseParameters = Callable[[str, str, Any, Any], dict[str, Any]]
#: Changes one episode's live mission (``amarl_sim.sim.mission.MissionSim``): ``(scenario,
#: mission)``.
ApplyChange = Callable[["Scenario", Any], None]


@dataclass(frozen=True)
class ScenarioSpec:
    """One entry of the registry: its syntax, its parameters, what it changes in the plant,
    and the functions that read its parameters and make the change.

    Args:
        kind: its name (``--scenario <kind>:...``); a :class:`ScenarioKind` for this package's.
        syntax: how it is written, e.g. ``source-x2:<source>@<episode>``.
        parameters: what each parameter is.
        changes: what it changes in the plant (``amarl scenarios``, ``runtime.json``).
        parse: reads and checks its parameters (:data:`ParseParameters`).
        apply: changes an episode's mission (:data:`ApplyChange`).
        changes_the_world: the change is to the world itself (walls): the plant is rebuilt and
            paths re-planned (``amarl_sim.runtime.replan``), ``apply`` aside.
    """

    kind: str
    syntax: str
    parameters: str
    changes: str
    parse: ParseParameters
    apply: ApplyChange
    changes_the_world: bool = False


#: Scenario name -> its entry, in the order ``amarl scenarios`` lists them (filled below, and
#: by :func:`register_scenario`).
SCENARIOS: dict[str, ScenarioSpec] = {}


def register_scenario(spec: ScenarioSpec) -> ScenarioSpec:
    """Add a scenario to :data:`SCENARIOS` under ``spec.kind``; returns it.

    Raises:
        ValueError: a name taken by another entry, or one ``--scenario`` could not spell
            (empty, or with ``:`` or ``@``).
    """
    name = str(spec.kind)
    if not name or any(c in name for c in ":@ "):
        raise ValueError(f"a scenario's name is written before ':' in --scenario; {name!r} "
                         "cannot be (give a name without ':', '@' or spaces)")
    known = SCENARIOS.get(name)
    if known is not None and known != spec:
        raise ValueError(f"scenario {name!r} is registered already; give yours another name")
    SCENARIOS[name] = spec
    return spec


def _builtin_specs() -> tuple[ScenarioSpec, ...]:
    """This package's scenarios (their functions are defined below)."""
    return (
        ScenarioSpec(
            ScenarioKind.SOURCE_X2,
            "source-x2:<source>@<episode>",
            "source: a source of the world file (e.g. valve_north); source-x<k> (any k > 0 "
            "but 1, e.g. source-x4, source-x1.5, source-x0.5) multiplies it by k instead",
            "the source's strength doubles (a valve that leaks more than the world file says): "
            "every dose rate it causes is twice the calibrated one",
            _parse_source_x2, _apply_source_x2,
        ),
        ScenarioSpec(
            ScenarioKind.LEAK,
            "leak:<x>,<y>,<strength>@<episode>",
            "x, y: position in m inside the outline; strength: Gy/h at 1 m (> 0)",
            f"a new point source (near-field radius {LEAK_RADIUS_M} m) appears where no world "
            "file put one",
            _parse_leak, _apply_leak,
        ),
        ScenarioSpec(
            ScenarioKind.BATTERY,
            "battery:<robot>=<pct>@<episode>",
            "robot: a robot id (robot_0 ...); pct: its pack's usable capacity, % of nominal "
            "(0 < pct <= 100)",
            "the robot's battery holds pct % of what it held (a worn or cold pack): every "
            "option costs it 100/pct times the percentage it used to",
            _parse_battery, _apply_battery,
        ),
        ScenarioSpec(
            ScenarioKind.ROBOT_LOST,
            "robot-lost:<robot>@<episode>",
            "robot: a robot id",
            "the robot's drive fails: it stays where it is (in the dock) and every option it "
            "starts stalls until the option's time limit",
            _parse_robot_lost, _apply_robot_lost,
        ),
        ScenarioSpec(
            ScenarioKind.DOOR_BLOCKED,
            "door-blocked:<x>,<y>@<episode>",
            "x, y: a point, m: the interior door nearest it shuts, within 1.5 m of its centre "
            "(amarl worlds --json lists each world's doors); every patrol point must stay "
            "reachable",
            "a solid wall fills the door's gap; the robots' navigation re-plans the option "
            "paths that went through it (or too close to it) with OMPL, in the world with the "
            "door shut; with --monitor the legs whose paths changed are re-calibrated in the "
            "physics and Storm re-synthesises before the episode",
            _parse_door_blocked, _apply_door_blocked, changes_the_world=True,
        ),
        ScenarioSpec(
            ScenarioKind.SOURCE_MOVED,
            "source-moved:<source>=<dx>,<dy>@<episode>",
            "source: a source of the world file; dx, dy: how far it moves, m (it must stay "
            "inside the outline)",
            "the source sits dx, dy from where the world file puts it, its strength unchanged "
            "(a valve refitted elsewhere, a spill that spread): the dose rates near its old "
            "place fall, near its new place rise",
            _parse_source_moved, _apply_source_moved,
        ),
        ScenarioSpec(
            ScenarioKind.FLOOR,
            "floor:<factor>@<episode>",
            "factor: the rolling resistance of every robot's wheels, times the calibrated one "
            "(> 0, e.g. 1.5)",
            "the floor changes for the whole fleet (dust, a wet or resurfaced floor): every "
            "robot's rolling resistance is factor times what it drew for the mission, so every "
            "leg's drive energy moves",
            _parse_floor, _apply_floor,
        ),
        ScenarioSpec(
            ScenarioKind.WHEEL_WEAR,
            "wheel-wear:<robot>=<factor>@<episode>",
            "robot: a robot id; factor: its wheels' rolling resistance, times the calibrated "
            "one (> 0, e.g. 1.8)",
            "one robot's tyres wear or lose pressure: its rolling resistance alone is factor "
            "times what it drew for the mission",
            _parse_wheel_wear, _apply_wheel_wear,
        ),
        ScenarioSpec(
            ScenarioKind.MOTOR_LOSS,
            "motor-loss:<robot>=<pct>@<episode>",
            "robot: a robot id; pct: its motors' efficiency, % of its type's (0 < pct <= 100)",
            "one robot's drive motors lose efficiency (a worn gearbox, a hot winding): the "
            "electrical power its drive draws for the same wheel work is 100/pct times the "
            "calibrated one",
            _parse_motor_loss, _apply_motor_loss,
        ),
        ScenarioSpec(
            ScenarioKind.DRIFT,
            "drift:<robot>=<dx>,<dy>@<episode>",
            f"robot: a robot id; dx, dy: the offset of its localisation, m (at most "
            f"{DRIFT_MAX_M:g} m in all)",
            "one robot's localisation drifts: the pose its controller sees is off by dx, dy "
            "besides its noise, so it drives its paths that far off (closer to walls, sources "
            "or other robots)",
            _parse_drift, _apply_drift,
        ),
    )


@dataclass(frozen=True)
class Scenario:
    """A parsed, checked plant change (see the registry for each kind's meaning).

    Args:
        kind: the registry entry's name (a :class:`ScenarioKind` for this package's).
        episode: the first episode it applies to (0-based).
        text: the scenario as written.
        source: ``source-x2``: the source that doubles (or grows ``factor`` times).
        factor: ``source-x<k>``: ``k`` (2 for ``source-x2``); ``floor`` and ``wheel-wear``:
            the rolling resistance's factor; ``motor-loss``: the efficiency left, %.
        offset: ``source-moved``: how far the source moves; ``drift``: the localisation's
            offset; m.
        at: ``leak``: where the new source sits, m.
        strength_gy_per_h_at_1m: ``leak``: its strength.
        robot: ``battery``, ``robot-lost``, ``wheel-wear``, ``motor-loss``, ``drift``: the
            robot.
        battery_pct: ``battery``: the usable capacity left, % of nominal.
        doorway: ``door-blocked``: the door that shuts.
        parameters: the parameters as written (for a scenario of one's own to read again).
    """

    kind: str
    episode: int
    text: str
    source: str | None = None
    at: tuple[float, float] | None = None
    strength_gy_per_h_at_1m: float | None = None
    robot: str | None = None
    battery_pct: float | None = None
    doorway: Doorway | None = None
    factor: float = 2.0
    parameters: str = ""
    offset: tuple[float, float] = (0.0, 0.0)

    @property
    def changes_the_world(self) -> bool:
        """The change is to the world itself (walls): the plant is rebuilt, paths re-planned
        (``amarl_sim.runtime.replan``), rather than one episode's mission changed."""
        return SCENARIOS[str(self.kind)].changes_the_world

    def active(self, episode: int) -> bool:
        return episode >= self.episode

    def describe(self) -> dict[str, Any]:
        data = {"scenario": self.text, "kind": str(self.kind), "episode": self.episode,
                "changes": SCENARIOS[str(self.kind)].changes}
        if self.kind == ScenarioKind.SOURCE_X2 and self.factor != 2.0:  # source-x<k>
            data["factor"] = self.factor
            how = "grows" if self.factor > 1 else "falls to"
            data["changes"] = (f"the source's strength {how} {self.factor:g} times: every dose "
                               f"rate it causes is {self.factor:g} times the calibrated one")
        if self.kind in (ScenarioKind.FLOOR, ScenarioKind.WHEEL_WEAR):
            data["factor"] = self.factor
        if self.kind == ScenarioKind.MOTOR_LOSS:
            data["efficiency_pct"] = self.factor
        if self.kind in (ScenarioKind.SOURCE_MOVED, ScenarioKind.DRIFT):
            data["offset_m"] = list(self.offset)
        if self.doorway is not None:
            data["door"] = self.doorway.label
        return data

    def apply(self, ms: Any) -> None:
        """Change one episode's live mission (``amarl_sim.sim.mission.MissionSim``), right after
        it was set up: its sources (and every dose meter's), a battery, a drive."""
        SCENARIOS[str(self.kind)].apply(self, ms)


def _set_sources(ms: Any, sources: tuple[Source, ...]) -> None:
    ms.sources = sources
    for r in ms.robots.values():
        r.dose.sources = sources
        r.dose.start(*r.last_xy)


def _apply_source_x2(s: Scenario, ms: Any) -> None:
    _set_sources(ms, tuple(
        replace(src, strength_gy_per_h_at_1m=s.factor * src.strength_gy_per_h_at_1m)
        if src.name == s.source else src
        for src in ms.sources
    ))


def _apply_leak(s: Scenario, ms: Any) -> None:
    leak = Source("leak", s.at, s.strength_gy_per_h_at_1m, LEAK_RADIUS_M)
    _set_sources(ms, (*ms.sources, leak))


def _apply_battery(s: Scenario, ms: Any) -> None:
    ms.robots[s.robot].battery.capacity_j *= s.battery_pct / 100.0


def _apply_robot_lost(s: Scenario, ms: Any) -> None:
    ms.broken.add(s.robot)


def _apply_door_blocked(s: Scenario, ms: Any) -> None:
    """Nothing to change in the mission: the plant it was built from has the door shut."""


def _apply_source_moved(s: Scenario, ms: Any) -> None:
    dx, dy = s.offset
    _set_sources(ms, tuple(
        replace(src, at=(src.at[0] + dx, src.at[1] + dy)) if src.name == s.source else src
        for src in ms.sources
    ))


def _apply_floor(s: Scenario, ms: Any) -> None:
    for rid in ms.robots:  # on top of what each robot drew for the mission
        ms.sim.scale_rolling_resistance(rid, ms.draw.rolling_factors[rid] * s.factor)


def _apply_wheel_wear(s: Scenario, ms: Any) -> None:
    ms.sim.scale_rolling_resistance(s.robot, ms.draw.rolling_factors[s.robot] * s.factor)


def _apply_motor_loss(s: Scenario, ms: Any) -> None:
    i = ms.fleet.robot_ids.index(s.robot)
    types = list(ms.fleet.types)
    types[i] = replace(types[i], motor_efficiency=types[i].motor_efficiency * s.factor / 100.0)
    ms.fleet = replace(ms.fleet, types=tuple(types))  # this mission's fleet only


class _Drifted:
    """A robot's localisation with a fixed offset on top of its noise (``drift``)."""

    active = True

    def __init__(self, inner: Any, dx: float, dy: float) -> None:
        self.inner, self.dx, self.dy = inner, dx, dy

    def seen(self, x: float, y: float, yaw: float) -> tuple[float, float, float]:
        if self.inner.active:  # its noise stream advances as it would have
            x, y, yaw = self.inner.seen(x, y, yaw)
        return x + self.dx, y + self.dy, yaw


def _apply_drift(s: Scenario, ms: Any) -> None:
    r = ms.robots[s.robot]
    r.localisation = _Drifted(r.localisation, *s.offset)


def _number(text: str, what: str, scenario: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise ConfigError(_FIELD, what, f"{text!r} in {scenario!r} is not a finite number",
                          "write a plain number, e.g. 4.5")
    return value


def _robot(name: str, fleet: Any, scenario: str) -> str:
    if name not in fleet.robot_ids:
        raise ConfigError(_FIELD, "robot", f"unknown robot {name!r} in {scenario!r}",
                          f"use one of: {', '.join(fleet.robot_ids)}")
    return name


def parse_scenario(text: str, world: Any, fleet: Any, episodes: int | None = None) -> Scenario:
    """Parse ``<name>:<parameters>@<episode>`` and check it against the plant.

    Args:
        text: the scenario as written on the command line.
        world: the world it changes (sources, outline).
        fleet: the fleet (robot ids).
        episodes: the run's episodes; the change must come before the last.

    Raises:
        ConfigError: the name, a parameter or the episode is unknown or out of range (the
            message names it and what would fix it).
    """
    names = ", ".join(SCENARIOS)
    head, sep, when = text.strip().rpartition("@")
    name, colon, params = head.partition(":")
    if not sep or not colon:
        raise ConfigError(_FIELD, "syntax", f"{text!r} is not <name>:<parameters>@<episode>",
                          "e.g. source-x2:valve_north@60 (amarl scenarios lists them)")
    factor = 2.0
    if name.startswith("source-x") and name != "source-x2":
        k = name.removeprefix("source-x")
        try:
            factor = float(k)
        except ValueError:
            factor = math.nan
        if not (math.isfinite(factor) and factor > 0 and factor != 1):
            raise ConfigError(_FIELD, "name", f"{name!r}: the factor {k!r} is not a number above "
                              "0 other than 1", "e.g. source-x4:valve_north@20, or source-x0.5 "
                              "for a weaker source")
        name = "source-x2"
    spec = SCENARIOS.get(name)
    if spec is None:
        raise ConfigError(_FIELD, "name", f"unknown scenario {name!r}", f"use one of: {names}")
    try:
        episode = int(when)
    except ValueError:
        raise ConfigError(_FIELD, "episode", f"{when!r} in {text!r} is not an episode number",
                          "end the scenario with @<episode>, e.g. @60") from None
    last = None if episodes is None else episodes - 1
    if episode < 0 or (last is not None and episode > last):
        span = "0 or more" if last is None else f"0 to {last} (the run has {episodes} episodes)"
        raise ConfigError(_FIELD, "episode", f"episode {episode} in {text!r} is out of range",
                          f"use {span}")
    fields = spec.parse(params, text, world, fleet)
    if factor != 2.0:  # source-x<k>
        fields["factor"] = factor
    return Scenario(spec.kind, episode, text, parameters=params, **fields)


def _parse_source_x2(params: str, text: str, world: Any, fleet: Any) -> dict[str, Any]:
    known = [s.name for s in world.sources]
    if params not in known:
        raise ConfigError(_FIELD, "source", f"map {world.name} has no source {params!r}",
                          f"use one of: {', '.join(known) or '(none)'}")
    return {"source": params}


def _parse_leak(params: str, text: str, world: Any, fleet: Any) -> dict[str, Any]:
    parts = params.split(",")
    if len(parts) != 3:
        raise ConfigError(_FIELD, "leak", f"{params!r} is not <x>,<y>,<strength>",
                          "e.g. leak:10,6,50@40")
    x, y, strength = (_number(p, f"leak.{w}", text)
                      for p, w in zip(parts, ("x", "y", "strength"), strict=True))
    xs, ys = [p[0] for p in world.outline], [p[1] for p in world.outline]
    if not (min(xs) < x < max(xs) and min(ys) < y < max(ys)):
        raise ConfigError(_FIELD, "leak.at", f"({x}, {y}) is outside map {world.name}",
                          f"use x in ({min(xs)}, {max(xs)}), y in ({min(ys)}, {max(ys)})")
    if strength <= 0:
        raise ConfigError(_FIELD, "leak.strength", f"must be > 0 Gy/h at 1 m, got {strength}",
                          "e.g. 50 (the bundled sources are 100 to 500)")
    return {"at": (x, y), "strength_gy_per_h_at_1m": strength}


def _parse_battery(params: str, text: str, world: Any, fleet: Any) -> dict[str, Any]:
    robot, eq, pct = params.partition("=")
    if not eq:
        raise ConfigError(_FIELD, "battery", f"{params!r} is not <robot>=<pct>",
                          "e.g. battery:robot_0=80@50")
    value = _number(pct, "battery.pct", text)
    if not 0 < value <= 100:
        raise ConfigError(_FIELD, "battery.pct", f"must be in (0, 100], got {value}",
                          "the pack's usable capacity in % of nominal")
    return {"robot": _robot(robot, fleet, text), "battery_pct": value}


def _offset(params: str, what: str, text: str, example: str) -> tuple[float, float]:
    parts = params.split(",")
    if len(parts) != 2:
        raise ConfigError(_FIELD, what, f"{params!r} is not <dx>,<dy>", f"e.g. {example}")
    dx, dy = (_number(p, f"{what}.{w}", text) for p, w in zip(parts, ("dx", "dy"), strict=True))
    return dx, dy


def _parse_source_moved(params: str, text: str, world: Any, fleet: Any) -> dict[str, Any]:
    name, eq, move = params.partition("=")
    if not eq:
        raise ConfigError(_FIELD, "source-moved", f"{params!r} is not <source>=<dx>,<dy>",
                          "e.g. source-moved:valve_north=1.5,0@20")
    known = {s.name: s for s in world.sources}
    if name not in known:
        raise ConfigError(_FIELD, "source", f"map {world.name} has no source {name!r}",
                          f"use one of: {', '.join(known) or '(none)'}")
    dx, dy = _offset(move, "source-moved", text, "source-moved:valve_north=1.5,0@20")
    x, y = known[name].at[0] + dx, known[name].at[1] + dy
    xs, ys = [p[0] for p in world.outline], [p[1] for p in world.outline]
    if not (min(xs) < x < max(xs) and min(ys) < y < max(ys)):
        raise ConfigError(_FIELD, "source-moved.at", f"{name} moved by ({dx:g}, {dy:g}) is at "
                          f"({x:g}, {y:g}), outside map {world.name}",
                          f"keep it in x ({min(xs)}, {max(xs)}), y ({min(ys)}, {max(ys)})")
    return {"source": name, "offset": (dx, dy)}


def _factor(text_value: str, what: str, text: str, example: str) -> float:
    value = _number(text_value, what, text)
    if value <= 0:
        raise ConfigError(_FIELD, what, f"must be > 0, got {value:g}", f"e.g. {example}")
    return value


def _robot_and(params: str, kind: str, text: str, fleet: Any, example: str) -> tuple[str, str]:
    robot, eq, value = params.partition("=")
    if not eq:
        raise ConfigError(_FIELD, kind, f"{params!r} is not <robot>=<value>", f"e.g. {example}")
    return _robot(robot, fleet, text), value


def _parse_floor(params: str, text: str, world: Any, fleet: Any) -> dict[str, Any]:
    return {"factor": _factor(params, "floor.factor", text, "floor:1.5@20")}


def _parse_wheel_wear(params: str, text: str, world: Any, fleet: Any) -> dict[str, Any]:
    example = "wheel-wear:robot_0=1.8@20"
    robot, value = _robot_and(params, "wheel-wear", text, fleet, example)
    return {"robot": robot, "factor": _factor(value, "wheel-wear.factor", text, example)}


def _parse_motor_loss(params: str, text: str, world: Any, fleet: Any) -> dict[str, Any]:
    robot, value = _robot_and(params, "motor-loss", text, fleet, "motor-loss:robot_0=70@20")
    pct = _number(value, "motor-loss.pct", text)
    if not 0 < pct <= 100:
        raise ConfigError(_FIELD, "motor-loss.pct", f"must be in (0, 100], got {pct:g}",
                          "the motors' efficiency left, % of the type's, e.g. 70")
    return {"robot": robot, "factor": pct}


def _parse_drift(params: str, text: str, world: Any, fleet: Any) -> dict[str, Any]:
    example = "drift:robot_0=0.2,0@20"
    robot, value = _robot_and(params, "drift", text, fleet, example)
    dx, dy = _offset(value, "drift", text, example)
    if math.hypot(dx, dy) > DRIFT_MAX_M:
        raise ConfigError(_FIELD, "drift", f"an offset of {math.hypot(dx, dy):.2f} m is above "
                          f"{DRIFT_MAX_M:g} m", "give a drift of a few tenths of a metre")
    return {"robot": robot, "offset": (dx, dy)}


def _parse_robot_lost(params: str, text: str, world: Any, fleet: Any) -> dict[str, Any]:
    return {"robot": _robot(params, fleet, text)}


def _parse_door_blocked(params: str, text: str, world: Any, fleet: Any) -> dict[str, Any]:
    door = _doorway(params, world, fleet, text)
    return {"at": door.centre, "doorway": door}


def _doorway(params: str, world: Any, fleet: Any, text: str) -> Doorway:
    """The interior door nearest ``x,y``, checked to leave every patrol point reachable."""
    from amarl_sim.planning.options import PlannerSettings
    from amarl_sim.world import check_reachable

    parts = params.split(",")
    if len(parts) != 2:
        raise ConfigError(_FIELD, "door-blocked", f"{params!r} is not <x>,<y>",
                          "e.g. door-blocked:3,7.25@20 (amarl worlds --json lists the doors)")
    x, y = (_number(p, f"door-blocked.{w}", text) for p, w in zip(parts, "xy", strict=True))
    doors = world.doorways()
    if not doors:
        raise ConfigError(_FIELD, "door-blocked", f"map {world.name} has no interior doors",
                          "use another scenario, or a world with doors")
    door = min(doors, key=lambda d: (math.dist(d.centre, (x, y)), d.wall, d.door))
    away = math.dist(door.centre, (x, y))
    if away > DOOR_REACH_M:  # a typo in the point would shut some other door without a word
        raise ConfigError(_FIELD, "door-blocked", f"no interior door within {DOOR_REACH_M:g} m of "
                          f"({x:g}, {y:g}): the nearest is {door.label}, {away:.1f} m away",
                          "give a point in or beside the door's gap (amarl worlds --json lists "
                          "the doors)")
    closed = world.with_door_closed(door.wall, door.door)
    margin = PlannerSettings().margin_m
    for rtype in {t.name: t for t in fleet.types}.values():
        try:
            check_reachable(closed, rtype.footprint_radius_m + margin, rtype.name)
        except ConfigError as exc:
            raise ConfigError(_FIELD, "door-blocked", f"shutting {door.label} (the door nearest "
                              f"({x:g}, {y:g})) cuts a patrol point off: {exc.problem}",
                              "shut a door that leaves another way round") from None
    return door


def scenarios_table() -> str:
    """The registry as the ``amarl scenarios`` command prints it."""
    lines = []
    for spec in SCENARIOS.values():
        lines += [spec.syntax, f"    parameters: {spec.parameters}",
                  f"    changes:    {spec.changes}", ""]
    return "\n".join(lines).rstrip() + "\n"


for _spec in _builtin_specs():
    register_scenario(_spec)

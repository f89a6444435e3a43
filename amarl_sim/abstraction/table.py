"""The abstraction table: expected cost of every option, per robot type, as pure data.

The abstract MDP of the mission is built from this table and nothing else. An *option* is a
travel leg ``origin -> target`` between the depot and the patrol points (``OptionCost``); a
visit to a patrol point is a travel leg into it followed by the inspection there
(``DwellCost``). A robot type *serves* a point when the table holds its leg from the depot, its
leg back to the depot and its inspection at the point; a leg between two points is optional
(the allocation encoding's routes and the paper encoding's moves use them; the sortie encoding
does not). A missing leg means the move is impossible for that type. Units: energy in percent
of a full battery, risk as a fraction of the damage dose, durations in seconds.

Pure module: no engine imports. The physics-based calibration that fills the table lives
elsewhere; tests build tables by hand.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass, field, fields
from types import MappingProxyType
from typing import Any

from amarl_sim.util.errors import ConfigError

DEPOT = "depot"
"""Name of the depot, where every robot starts with a full battery and ends its mission."""

SCHEMA = "amarl_sim.abstraction_table/1"
"""Schema tag written into (and required from) the JSON form of a table."""

_SOURCE = "abstraction table"
# Names go into PRISM identifiers (``visits_p1``, ``energy_robot_0``), so they must be ones.
_IDENTIFIER = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")

LegKey = tuple[str, str, str]
"""(robot_type, origin, target)"""
DwellKey = tuple[str, str]
"""(robot_type, point)"""


class MissingLegError(KeyError):
    """The table holds no cost for a leg (or an inspection) that was asked for.

    A ``KeyError`` so that ``except KeyError`` keeps working; the message names the leg.
    """

    def __init__(self, message: str, key: tuple[str, ...]) -> None:
        super().__init__(message)
        self.key = key
        self.message = message

    def __str__(self) -> str:
        return self.message

    def __reduce__(self):
        # KeyError's default pickle passes the message alone and would lose the key.
        return (type(self), (self.message, self.key))


def _check_cost(field: str, value: float) -> None:
    if not isinstance(value, int | float) or isinstance(value, bool):
        raise ConfigError(_SOURCE, field, f"must be a number, got {value!r}")
    if not math.isfinite(value) or value < 0:
        raise ConfigError(_SOURCE, field, f"must be finite and >= 0, got {value!r}")


def _check_probability(field: str, value: float) -> None:
    if not isinstance(value, int | float) or isinstance(value, bool):
        raise ConfigError(_SOURCE, field, f"must be a number, got {value!r}")
    if not (0.0 < value <= 1.0):
        raise ConfigError(
            _SOURCE,
            field,
            f"must be a probability in (0, 1], got {value!r}",
            fix="a leg that can never succeed is a missing leg: leave it out of the table",
        )


def _check_stats(where: str, cost: Any) -> None:
    """Sample count and means, where given: a count >= 0, means no larger than the values."""
    if not isinstance(cost.n, int) or isinstance(cost.n, bool) or cost.n < 0:
        raise ConfigError(_SOURCE, f"{where}.n", f"must be an integer >= 0, got {cost.n!r}")
    for name in ("energy_pct", "risk", "duration_s"):
        ucb = getattr(cost, f"{name}_ucb", None)
        mean = getattr(cost, f"{name}_mean")
        if ucb is not None:
            _check_cost(f"{where}.{name}_ucb", ucb)
            if mean is not None and ucb < mean - 1e-12 * max(1.0, mean):
                raise ConfigError(_SOURCE, f"{where}.{name}_ucb",
                                  f"{ucb!r} is below the mean {mean!r}")
        if mean is None:
            continue
        _check_cost(f"{where}.{name}_mean", mean)
        if mean > getattr(cost, name) + 1e-12 * max(1.0, mean):
            raise ConfigError(
                _SOURCE, f"{where}.{name}_mean",
                f"{mean!r} is above the bound {getattr(cost, name)!r} the table uses",
                "a bound lies at or above the mean it bounds",
            )


def _check_name(field: str, value: Any) -> None:
    if not isinstance(value, str) or not _IDENTIFIER.match(value):
        raise ConfigError(
            _SOURCE,
            field,
            f"must be an identifier (letters, digits, _), got {value!r}",
            fix="rename it, e.g. p1 or robot_0",
        )


@dataclass(frozen=True)
class OptionCost:
    """Expected cost of one travel leg ``origin -> target`` for one robot type.

    Args:
        robot_type: fleet type name (``runner``, ``scutum``).
        origin: ``"depot"`` or a patrol point name.
        target: ``"depot"`` or a patrol point name.
        energy_pct: expected energy drawn, in percent of a full battery.
        risk: expected radiation dose, as a fraction of the robot's damage dose.
        duration_s: expected travel time in seconds.
        success_prob: probability that the leg completes; otherwise the mission aborts.
        energy_pct_std: spread (standard deviation) of the energy over calibration rollouts.
        risk_std: spread of the risk over calibration rollouts.
        n: calibration samples behind the figures (0: given by hand).
        energy_pct_mean: the samples' mean energy, where ``energy_pct`` is a bound above it
            (``AbstractionTable.basis``); None: ``energy_pct`` is the mean itself.
        risk_mean: likewise for the risk.
        duration_s_mean: likewise for the duration.
        energy_pct_ucb: an upper confidence bound on one execution's energy (a quantile),
            where the calibration gives one: what a single option may cost.
        risk_ucb: likewise for the risk.
    """

    robot_type: str
    origin: str
    target: str
    energy_pct: float
    risk: float
    duration_s: float
    success_prob: float
    energy_pct_std: float = 0.0
    risk_std: float = 0.0
    n: int = 0
    energy_pct_mean: float | None = None
    risk_mean: float | None = None
    duration_s_mean: float | None = None
    energy_pct_ucb: float | None = None
    risk_ucb: float | None = None

    def __post_init__(self) -> None:
        where = f"legs[{self.robot_type},{self.origin}->{self.target}]"
        _check_name(f"{where}.robot_type", self.robot_type)
        _check_name(f"{where}.origin", self.origin)
        _check_name(f"{where}.target", self.target)
        if self.origin == self.target == DEPOT:
            raise ConfigError(_SOURCE, where, "a leg from the depot to the depot is not a move")
        for name in ("energy_pct", "risk", "duration_s", "energy_pct_std", "risk_std"):
            _check_cost(f"{where}.{name}", getattr(self, name))
        _check_stats(where, self)
        _check_probability(f"{where}.success_prob", self.success_prob)

    @property
    def key(self) -> LegKey:
        return (self.robot_type, self.origin, self.target)


@dataclass(frozen=True)
class DwellCost:
    """Expected cost of one inspection (dwell) at a patrol point for one robot type.

    Args:
        robot_type: fleet type name.
        point: patrol point name.
        energy_pct: expected energy drawn during the inspection, in percent of a full battery.
        risk: expected dose during the inspection, as a fraction of the damage dose.
        duration_s: inspection time in seconds.
        energy_pct_std: spread of the energy over calibration rollouts.
        risk_std: spread of the risk over calibration rollouts.
        n: calibration samples behind the figures (0: given by hand).
        energy_pct_mean: the samples' mean energy, where ``energy_pct`` is a bound above it.
        risk_mean: likewise for the risk.
        duration_s_mean: likewise for the duration.
        energy_pct_ucb: an upper confidence bound on one inspection's energy (a quantile).
        risk_ucb: likewise for the risk.
    """

    robot_type: str
    point: str
    energy_pct: float
    risk: float
    duration_s: float
    energy_pct_std: float = 0.0
    risk_std: float = 0.0
    n: int = 0
    energy_pct_mean: float | None = None
    risk_mean: float | None = None
    duration_s_mean: float | None = None
    energy_pct_ucb: float | None = None
    risk_ucb: float | None = None

    def __post_init__(self) -> None:
        where = f"dwell[{self.robot_type},{self.point}]"
        _check_name(f"{where}.robot_type", self.robot_type)
        _check_name(f"{where}.point", self.point)
        for name in ("energy_pct", "risk", "duration_s", "energy_pct_std", "risk_std"):
            _check_cost(f"{where}.{name}", getattr(self, name))
        _check_stats(where, self)

    @property
    def key(self) -> DwellKey:
        return (self.robot_type, self.point)


def _from_dict(cls: type, data: Mapping[str, Any], where: str) -> Any:
    """Build a cost dataclass from JSON data; unknown keys are an error, optional ones default."""
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(
            _SOURCE, where, f"unknown fields {unknown}", fix=f"use only {sorted(known)}"
        )
    try:
        return cls(**data)
    except TypeError as err:  # a required field is missing
        raise ConfigError(_SOURCE, where, str(err)) from err


@dataclass(frozen=True)
class AbstractionTable:
    """Everything the abstract MDP of one mission is made of.

    Args:
        world: world name (``map_c``).
        points: patrol point names in a fixed order (``("p1", "p2", ...)``).
        robots: ``(robot_id, robot_type)`` pairs in fleet order, e.g.
            ``(("robot_0", "runner"), ("robot_1", "runner"), ("robot_2", "scutum"))``.
        visits: inspections required at every patrol point (the paper's V = 3).
        max_risk: bound on the team's total expected risk for one mission (fraction of the
            damage dose, summed over robots).
        min_battery_pct: battery every robot must still hold when the mission ends, in percent.
        legs: ``(robot_type, origin, target) -> OptionCost``.
        dwell: ``(robot_type, point) -> DwellCost``.
        world_hash: content hash of the world the table was computed from.
        fleet_hash: content hash of the fleet.
        basis: what the costs are: ``"mean"`` (expected values) or an upper bound, e.g.
            ``"q0.95 ucb @0.95"`` (each cost an upper confidence bound on its 95 % quantile at
            confidence 0.95; each entry keeps its mean beside it).
        provenance: how the table was made (calibration method, fleet, noise, seeds, samples,
            confidence), as plain data.
    """

    world: str
    points: tuple[str, ...]
    robots: tuple[tuple[str, str], ...]
    visits: int
    max_risk: float
    min_battery_pct: float
    legs: Mapping[LegKey, OptionCost]
    dwell: Mapping[DwellKey, DwellCost]
    world_hash: str = ""
    fleet_hash: str = ""
    basis: str = "mean"
    provenance: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        # Accept lists (JSON) and plain dicts; store tuples and read-only mappings.
        object.__setattr__(self, "points", tuple(self.points))
        object.__setattr__(self, "robots", tuple(tuple(r) for r in self.robots))
        object.__setattr__(self, "legs", MappingProxyType(dict(self.legs)))
        object.__setattr__(self, "dwell", MappingProxyType(dict(self.dwell)))
        self._validate()

    def __hash__(self) -> int:
        return hash(
            (
                self.world,
                self.points,
                self.robots,
                self.visits,
                self.max_risk,
                self.min_battery_pct,
                tuple(sorted(self.legs.items())),
                tuple(sorted(self.dwell.items())),
                self.world_hash,
                self.fleet_hash,
                self.basis,
            )
        )

    # ----------------------------------------------------------------- validation
    def _validate(self) -> None:
        if not isinstance(self.world, str) or not self.world:
            raise ConfigError(_SOURCE, "world", f"must be a non-empty name, got {self.world!r}")
        if not self.points:
            raise ConfigError(_SOURCE, "points", "needs at least one patrol point")
        for i, point in enumerate(self.points):
            _check_name(f"points[{i}]", point)
            if point == DEPOT:
                raise ConfigError(_SOURCE, f"points[{i}]", "'depot' is not a patrol point")
        if len(set(self.points)) != len(self.points):
            raise ConfigError(_SOURCE, "points", f"names repeat: {list(self.points)}")
        if not self.robots:
            raise ConfigError(_SOURCE, "robots", "needs at least one robot")
        for i, robot in enumerate(self.robots):
            if len(robot) != 2:
                raise ConfigError(
                    _SOURCE, f"robots[{i}]", f"must be (robot_id, robot_type), got {robot!r}"
                )
            _check_name(f"robots[{i}].robot_id", robot[0])
            _check_name(f"robots[{i}].robot_type", robot[1])
        ids = [r[0] for r in self.robots]
        if len(set(ids)) != len(ids):
            raise ConfigError(_SOURCE, "robots", f"robot ids repeat: {ids}")
        if not isinstance(self.visits, int) or isinstance(self.visits, bool) or self.visits < 1:
            raise ConfigError(_SOURCE, "visits", f"must be an integer >= 1, got {self.visits!r}")
        if not isinstance(self.max_risk, int | float) or not (0 < self.max_risk < math.inf):
            raise ConfigError(
                _SOURCE, "max_risk", f"must be a finite number > 0, got {self.max_risk!r}"
            )
        if not isinstance(self.min_battery_pct, int | float) or not (
            0 <= self.min_battery_pct < 100
        ):
            raise ConfigError(
                _SOURCE, "min_battery_pct", f"must be in [0, 100), got {self.min_battery_pct!r}"
            )
        places = {DEPOT, *self.points}
        for key, cost in self.legs.items():
            where = f"legs[{key}]"
            if not isinstance(cost, OptionCost):
                raise ConfigError(
                    _SOURCE, where, f"must be an OptionCost, got {type(cost).__name__}"
                )
            if key != cost.key:
                raise ConfigError(
                    _SOURCE, where, f"key disagrees with its cost's fields {cost.key}"
                )
            for end in (cost.origin, cost.target):
                if end not in places:
                    raise ConfigError(
                        _SOURCE, where, f"{end!r} is neither the depot nor a patrol point"
                    )
        for key, cost in self.dwell.items():
            where = f"dwell[{key}]"
            if not isinstance(cost, DwellCost):
                raise ConfigError(_SOURCE, where, f"must be a DwellCost, got {type(cost).__name__}")
            if key != cost.key:
                raise ConfigError(
                    _SOURCE, where, f"key disagrees with its cost's fields {cost.key}"
                )
            if cost.point not in self.points:
                raise ConfigError(_SOURCE, where, f"{cost.point!r} is not a patrol point")
        # A type serves a point with all three of depot->p, dwell(p), p->depot, or none of them.
        types = {k[0] for k in self.legs} | {k[0] for k in self.dwell}
        for rtype in sorted(types):
            for point in self.points:
                parts = {
                    f"leg {DEPOT}->{point}": (rtype, DEPOT, point) in self.legs,
                    f"inspection at {point}": (rtype, point) in self.dwell,
                    f"leg {point}->{DEPOT}": (rtype, point, DEPOT) in self.legs,
                }
                if any(parts.values()) and not all(parts.values()):
                    missing = [name for name, have in parts.items() if not have]
                    raise ConfigError(
                        _SOURCE,
                        f"{rtype}@{point}",
                        f"missing {', '.join(missing)}",
                        fix="a robot type serves a point with a leg from the depot, the "
                        "inspection and a leg back; give all three or none",
                    )
            for ltype, origin, target in self.legs:
                if ltype == rtype and origin != DEPOT and target != DEPOT:
                    for end in (origin, target):
                        if not self.serves(rtype, end):
                            raise ConfigError(
                                _SOURCE,
                                f"legs[{rtype},{origin}->{target}]",
                                f"{rtype} does not serve {end}",
                                fix=f"add {rtype}'s depot legs and inspection at {end}, or drop it",
                            )

    # ----------------------------------------------------------------- lookups
    @property
    def robot_ids(self) -> tuple[str, ...]:
        return tuple(r for r, _ in self.robots)

    @property
    def robot_types(self) -> tuple[str, ...]:
        """Distinct robot types of the fleet, in fleet order."""
        return tuple(dict.fromkeys(t for _, t in self.robots))

    @property
    def battery_budget_pct(self) -> float:
        """Energy a robot may spend in one mission: ``100 - min_battery_pct``."""
        return 100.0 - self.min_battery_pct

    def robot_type(self, robot_id: str) -> str:
        for rid, rtype in self.robots:
            if rid == robot_id:
                return rtype
        raise MissingLegError(
            f"{self.world}: no robot {robot_id!r} in the fleet {list(self.robot_ids)}", (robot_id,)
        )

    def serves(self, robot_type: str, point: str) -> bool:
        """Whether the table lets ``robot_type`` visit ``point`` (depot legs and inspection)."""
        return (robot_type, point) in self.dwell

    def has_leg(self, robot_type: str, origin: str, target: str) -> bool:
        return (robot_type, origin, target) in self.legs

    def leg(self, robot_id: str, origin: str, target: str) -> OptionCost:
        """Cost of the leg ``origin -> target`` for robot ``robot_id``.

        Raises:
            MissingLegError: the table has no such leg for the robot's type.
        """
        rtype = self.robot_type(robot_id)
        try:
            return self.legs[(rtype, origin, target)]
        except KeyError:
            raise MissingLegError(
                f"{self.world}: no leg {origin}->{target} for {robot_id} (type {rtype}) in the "
                "abstraction table; add it or treat the move as impossible",
                (rtype, origin, target),
            ) from None

    def dwell_cost(self, robot_id: str, point: str) -> DwellCost:
        """Cost of one inspection at ``point`` for robot ``robot_id``.

        Raises:
            MissingLegError: the table has no inspection of ``point`` for the robot's type.
        """
        rtype = self.robot_type(robot_id)
        try:
            return self.dwell[(rtype, point)]
        except KeyError:
            raise MissingLegError(
                f"{self.world}: no inspection cost at {point} for {robot_id} (type {rtype}) in "
                "the abstraction table",
                (rtype, point),
            ) from None

    def iter_legs(self) -> Iterator[OptionCost]:
        """Legs in a stable order (sorted by key)."""
        for key in sorted(self.legs):
            yield self.legs[key]

    # ----------------------------------------------------------------- JSON
    def to_dict(self) -> dict[str, Any]:
        return {
            "schema": SCHEMA,
            "world": self.world,
            "world_hash": self.world_hash,
            "fleet_hash": self.fleet_hash,
            "points": list(self.points),
            "robots": [list(r) for r in self.robots],
            "visits": self.visits,
            "max_risk": self.max_risk,
            "min_battery_pct": self.min_battery_pct,
            "basis": self.basis,
            "provenance": dict(self.provenance),
            "legs": [asdict(self.legs[k]) for k in sorted(self.legs)],
            "dwell": [asdict(self.dwell[k]) for k in sorted(self.dwell)],
        }

    def to_json(self, indent: int | None = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> AbstractionTable:
        if data.get("schema") != SCHEMA:
            raise ConfigError(_SOURCE, "schema", f"expected {SCHEMA!r}, got {data.get('schema')!r}")
        legs = [_from_dict(OptionCost, leg, f"legs[{i}]") for i, leg in enumerate(data["legs"])]
        dwell = [_from_dict(DwellCost, d, f"dwell[{i}]") for i, d in enumerate(data["dwell"])]
        for kind, items in (("legs", legs), ("dwell", dwell)):
            keys = [c.key for c in items]
            if len(set(keys)) != len(keys):
                raise ConfigError(_SOURCE, kind, "an entry repeats")
        return cls(
            world=data["world"],
            points=tuple(data["points"]),
            robots=tuple(tuple(r) for r in data["robots"]),
            visits=data["visits"],
            max_risk=data["max_risk"],
            min_battery_pct=data["min_battery_pct"],
            legs={c.key: c for c in legs},
            dwell={c.key: c for c in dwell},
            world_hash=data.get("world_hash", ""),
            fleet_hash=data.get("fleet_hash", ""),
            basis=data.get("basis", "mean"),
            provenance=data.get("provenance", {}),
        )

    @classmethod
    def from_json(cls, text: str) -> AbstractionTable:
        return cls.from_dict(json.loads(text))

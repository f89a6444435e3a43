"""The per-robot allocation read off a synthesised policy, and the infeasibility report.

Pure: no engine imports. The allocation is built from the choice labels of the policy's run in
which every leg succeeds (``PolicyEvaluation.path``) and from the values Storm verified for the
policy; nothing is recomputed from the abstraction table.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

from amarl_sim.abstraction.table import DEPOT, AbstractionTable
from amarl_sim.synthesis.prism.common import PrismModel

SCHEMA = "amarl_sim.allocation/1"


@dataclass(frozen=True)
class Infeasibility:
    """Why no policy meets the limits, and the best that can be achieved.

    Args:
        reasons: one line per limit that cannot be met.
        best_risk: least expected team risk of any policy (None if no policy finishes).
        best_energy_pct: least expected team energy of any policy.
        best_min_battery_left_pct: most battery the worst-off robot can keep (%), over the
            policies examined.
    """

    reasons: tuple[str, ...]
    best_risk: float | None = None
    best_energy_pct: float | None = None
    best_min_battery_left_pct: float | None = None

    def describe(self) -> str:
        parts = list(self.reasons)
        if self.best_risk is not None:
            parts.append(f"best achievable team risk {self.best_risk:.6g}")
        if self.best_energy_pct is not None:
            parts.append(f"best achievable team energy {self.best_energy_pct:.6g} %")
        if self.best_min_battery_left_pct is not None:
            parts.append(
                f"best battery left for the worst-off robot {self.best_min_battery_left_pct:.6g} %"
            )
        return "; ".join(parts)


class InfeasibleError(RuntimeError):
    """No synthesised policy meets the mission's limits.

    Attributes:
        infeasibility: the reasons and the best achievable values.
        result: the synthesis result, when raised by ``synthesise(strict=True)``.
    """

    def __init__(self, infeasibility: Infeasibility, result: Any = None) -> None:
        super().__init__("no safe policy: " + infeasibility.describe())
        self.infeasibility = infeasibility
        self.result = result

    def __reduce__(self):
        # Across a process boundary the reasons and best values travel; the synthesis result
        # (Storm's model and scheduler) stays behind.
        return (type(self), (self.infeasibility,))

    @property
    def best_risk(self) -> float | None:
        return self.infeasibility.best_risk

    @property
    def best_energy_pct(self) -> float | None:
        return self.infeasibility.best_energy_pct


@dataclass(frozen=True)
class RobotAllocation:
    """One robot's share of the mission.

    Args:
        robot_id: the robot.
        robot_type: its fleet type.
        points: the patrol points it serves, in the order it first visits them.
        visits: point -> inspections it makes there.
        route: its locations in order, from the depot back to the depot: the route whose costs
            were verified. Allocation encoding: its points in table order, V rounds cyclically
            (one point: alternated with the depot); another order of the same points is not
            bounded by these values. Sortie encoding: the sortie schedule; any order of the
            same points costs no more when the table has no triangle violations. Paper
            encoding: the scheduler's moves.
        energy_pct: expected energy (% of its battery); aborted runs stop accruing.
        risk: expected risk (fraction of its damage dose).
        completed_energy_pct: energy if no leg fails: the most any run of the policy spends.
        completed_risk: risk if no leg fails.
        battery_left_pct: battery at the end of a completed mission, ``100 - completed_energy_pct``.
        mask_risk: the most risk of any route the AMARL mask allows it, every leg completed (these visits
            in any order, home early only when none is open; ``synthesis.envelope``);
            ``None`` when the table lacks a leg between its points.
        mask_risk_route: a route that reaches ``mask_risk``.
        mask_energy_pct: the most energy of any route the mask allows, every leg completed.
        mask_energy_route: a route that reaches it.
    """

    robot_id: str
    robot_type: str
    points: tuple[str, ...]
    visits: Mapping[str, int]
    route: tuple[str, ...]
    energy_pct: float
    risk: float
    completed_energy_pct: float
    completed_risk: float
    battery_left_pct: float
    mask_risk: float | None = None
    mask_risk_route: tuple[str, ...] = ()
    mask_energy_pct: float | None = None
    mask_energy_route: tuple[str, ...] = ()


@dataclass(frozen=True)
class Provenance:
    """Where an allocation comes from.

    Args:
        world: world name.
        world_hash: the world's content hash (from the table).
        fleet_hash: the fleet's content hash.
        encoding: the abstract MDP encoding.
        stormpy_version: version of the model checker bindings.
        properties: the property strings checked, the weighted sum that chose the policy last.
        states: states of the built MDP.
        transitions: transitions of the built MDP.
        choices: choices of the built MDP.
        reward_model: the weighted reward model the policy is optimal for.
        weight_energy: its weight on team energy.
        weight_risk: its weight on team risk.
        rechecked: the induced chain's values were recomputed independently and agree.
        exact: exact-arithmetic values of the policy (fractions as strings), if checked.
    """

    world: str
    world_hash: str
    fleet_hash: str
    encoding: str
    stormpy_version: str
    properties: tuple[str, ...]
    states: int
    transitions: int
    choices: int
    reward_model: str
    weight_energy: float
    weight_risk: float
    rechecked: bool
    exact: Mapping[str, str] | None = None


@dataclass(frozen=True)
class Allocation:
    """Which robot serves which patrol points, with the verified expected costs.

    Args:
        robots: one entry per robot, fleet order (robots with nothing to do included).
        team_energy_pct: expected team energy.
        team_risk: expected team risk.
        p_done: probability the mission is accomplished under this policy.
        completed_team_energy_pct: team energy if no leg fails (the most any run spends).
        completed_team_risk: team risk if no leg fails; the bound is checked on it, so every
            run stays within it, not only the average.
        max_risk: the map's bound on team risk.
        min_battery_pct: the map's battery minimum.
        risk_margin: ``max_risk - completed_team_risk`` (>= 0).
        battery_margin_pct: least ``battery_left_pct - min_battery_pct`` over robots (>= 0).
        rule: the selection rule that chose the policy.
        triangle_violations: descriptions of legs that break the triangle inequality through
            the depot (the sortie bound's assumption), reported whatever the encoding.
        provenance: where it comes from.
        notes: warnings and explanations, one line each.
        mask_team_risk: the sum of the robots' ``mask_risk``: the most team risk (every leg completed) of any
            way the masked team may make its visits (``None`` if a robot's is unknown).
        requires_shield: the mask alone lets some route break a limit (its envelope does not
            fit): only AMARL with the runtime shield keeps the limits.
        selection: how the allocation was chosen (rule, allocations searched, fallback).
        table_basis: the table's ``basis`` (``"mean"`` or the bounds it holds).
        claim: what is guaranteed, at which confidence, under which assumptions
            (``experiments.claim``); empty until the calibration's figures are added.
    """

    robots: tuple[RobotAllocation, ...]
    team_energy_pct: float
    team_risk: float
    p_done: float
    completed_team_energy_pct: float
    completed_team_risk: float
    max_risk: float
    min_battery_pct: float
    risk_margin: float
    battery_margin_pct: float
    rule: str
    triangle_violations: tuple[str, ...]
    provenance: Provenance
    notes: tuple[str, ...] = field(default=())
    mask_team_risk: float | None = None
    requires_shield: bool = True
    selection: Mapping[str, Any] = field(default_factory=dict)
    table_basis: str = "mean"
    claim: Mapping[str, Any] = field(default_factory=dict)

    @property
    def bound_guaranteed(self) -> bool:
        """Whether the values bound every order in which a robot may visit its points.

        Only the sortie encoding on a table without triangle violations gives that; the
        allocation encoding verifies the listed route only, the paper encoding its own moves.
        """
        return self.provenance.encoding == "sortie" and not self.triangle_violations

    @property
    def mask_within_bound(self) -> bool:
        """Whether every route the AMARL mask allows keeps the team's expected risk within the
        map's bound (the envelope, whatever the encoding)."""
        return self.mask_team_risk is not None and self.mask_team_risk <= self.max_risk

    def robot(self, robot_id: str) -> RobotAllocation:
        for r in self.robots:
            if r.robot_id == robot_id:
                return r
        raise KeyError(
            f"no robot {robot_id!r} in the allocation ({[r.robot_id for r in self.robots]})"
        )

    def points_of(self, robot_id: str) -> tuple[str, ...]:
        """The points a robot may choose under AMARL (its action mask)."""
        return self.robot(robot_id).points

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["schema"] = SCHEMA
        data["bound_guaranteed"] = self.bound_guaranteed
        data["mask_within_bound"] = self.mask_within_bound
        for r in data["robots"]:
            r["visits"] = dict(r["visits"])
        return data

    def to_json(self, indent: int | None = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Allocation:
        if data.get("schema") != SCHEMA:
            raise ValueError(f"allocation: expected schema {SCHEMA!r}, got {data.get('schema')!r}")
        robots = tuple(
            RobotAllocation(
                **{
                    **r,
                    "points": tuple(r["points"]),
                    "route": tuple(r["route"]),
                    "mask_risk_route": tuple(r.get("mask_risk_route", ())),
                    "mask_energy_route": tuple(r.get("mask_energy_route", ())),
                }
            )
            for r in data["robots"]
        )
        prov = dict(data["provenance"])
        prov["properties"] = tuple(prov["properties"])
        skip = {"robots", "provenance", "schema", "bound_guaranteed", "mask_within_bound",
                "feasible"}
        rest = {k: v for k, v in data.items() if k not in skip}
        rest["triangle_violations"] = tuple(rest["triangle_violations"])
        rest["notes"] = tuple(rest.get("notes", ()))
        return cls(robots=robots, provenance=Provenance(**prov), **rest)

    @classmethod
    def from_json(cls, text: str) -> Allocation:
        return cls.from_dict(json.loads(text))


def robot_shares(
    table: AbstractionTable, model: PrismModel, path: Sequence[str]
) -> dict[str, tuple[tuple[str, ...], dict[str, int], tuple[str, ...]]]:
    """Per robot ``(points, visits, route)`` from the policy's path of command labels, read the
    way the model's encoding means them (``PrismModel.read_routes``).

    Args:
        table: the mission (robot ids, V).
        model: the written model whose scheduler made the path.
        path: choice labels along the run in which every leg succeeds.

    Raises:
        ValueError: the path does not make routes (a bug of the encoding).
    """
    routes = model.read_routes(model.commands, table.robot_ids, table.visits, path)
    shares = {}
    for rid, route in routes.items():
        stops = [p for p in route if p != DEPOT]
        visits: dict[str, int] = {}
        for p in stops:
            visits[p] = visits.get(p, 0) + 1
        shares[rid] = (tuple(dict.fromkeys(stops)), visits, tuple(route))
    return shares

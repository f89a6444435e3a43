"""Allocations whose AMARL mask fits the limits: envelope-aware selection. Pure: no engines.

Storm's front holds the allocations that are optimal for some weighting of energy and risk,
judged on their verified routes. Under AMARL a learner may make its share of the visits in any
order (going home early only when no point of its share is open), so what an allocation allows is its
*envelope* (:mod:`amarl_sim.synthesis.envelope`): the worst route of every robot's mask. An
allocation **fits** when, on the table, the robots' risk envelopes sum to at most the map's
bound and every robot's energy envelope is at most its battery budget; then no route the mask
allows breaks a limit, whatever the learner chooses.

``fitting_allocations`` enumerates the allocations point by point (each point to one robot
whose type serves it, all its visits; robots of one type take their first point in fleet
order, as the PRISM encoding's symmetry guard has it) and prunes a branch as soon as a robot's
envelope or the team's breaks a limit (an envelope only grows with more points: costs are not
negative). Every fitting allocation is returned with its verified route's values (the
allocation encoding's route, ``bounds.route_of``), ranked for ``min-risk`` (least team risk,
then least team energy). The search stops after ``max_nodes`` nodes and says so.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from amarl_sim.abstraction.table import AbstractionTable, MissingLegError
from amarl_sim.synthesis.bounds import route_charges
from amarl_sim.synthesis.envelope import RouteCosts

# Limits are checked with this much slack for floating-point noise.
_TOL = 1e-9


@dataclass(frozen=True)
class Candidate:
    """One allocation whose mask fits the limits.

    Args:
        points: robot id -> its points, in table order.
        route_energy_pct: robot id -> its verified route's energy (every leg completed).
        route_risk: robot id -> its verified route's risk.
        envelope_energy_pct: robot id -> the most energy of a route its mask allows.
        envelope_risk: robot id -> the most risk of a route its mask allows.
    """

    points: Mapping[str, tuple[str, ...]]
    route_energy_pct: Mapping[str, float]
    route_risk: Mapping[str, float]
    envelope_energy_pct: Mapping[str, float]
    envelope_risk: Mapping[str, float]

    @property
    def team_risk(self) -> float:
        return sum(self.route_risk.values())

    @property
    def team_energy_pct(self) -> float:
        return sum(self.route_energy_pct.values())

    @property
    def envelope_team_risk(self) -> float:
        return sum(self.envelope_risk.values())

    @property
    def assignment(self) -> dict[str, str]:
        """Point -> the robot that serves it."""
        return {p: rid for rid, pts in self.points.items() for p in pts}


@dataclass(frozen=True)
class Search:
    """What the enumeration found.

    Args:
        candidates: every fitting allocation found, best first for ``min-risk``.
        nodes: search nodes visited.
        exhaustive: whether every allocation was considered (the search did not stop early).
    """

    candidates: tuple[Candidate, ...]
    nodes: int
    exhaustive: bool


class _Envelopes:
    """Envelope of a robot type over a set of points, memoised."""

    def __init__(self, table: AbstractionTable) -> None:
        self.table = table
        self.by_type = {t: rid for rid, t in reversed(table.robots)}  # a robot of each type
        self._memo: dict[tuple[str, frozenset[str]], tuple[float, float] | None] = {}

    def __call__(self, rtype: str, points: frozenset[str]) -> tuple[float, float] | None:
        """(most risk, most energy) of the routes over ``points``; None if a leg is missing."""
        key = (rtype, points)
        if key not in self._memo:
            if not points:
                self._memo[key] = (0.0, 0.0)
            else:
                visits = dict.fromkeys(points, self.table.visits)
                rid = self.by_type[rtype]
                try:
                    values = []
                    for quantity in ("risk", "energy_pct"):
                        costs = RouteCosts(self.table, rid, points, quantity, max)
                        values.append(costs.best("depot", costs.left_key(visits))[0])
                    self._memo[key] = (values[0], values[1])
                except MissingLegError:
                    self._memo[key] = None
        return self._memo[key]


def fitting_allocations(table: AbstractionTable, max_nodes: int = 500_000) -> Search:
    """Every allocation of ``table`` whose mask envelope fits its limits (see module doc)."""
    robots = list(table.robots)
    budget = table.battery_budget_pct
    bound = table.max_risk
    env = _Envelopes(table)
    found: list[Candidate] = []
    nodes = 0
    stopped = False
    sets: dict[str, frozenset[str]] = {rid: frozenset() for rid, _ in robots}
    risk_of: dict[str, float] = {rid: 0.0 for rid, _ in robots}
    energy_of: dict[str, float] = {rid: 0.0 for rid, _ in robots}

    def leaf() -> None:
        route_e, route_r = {}, {}
        for rid, rtype in robots:
            mine = [p for p in table.points if p in sets[rid]]
            charges = route_charges(table, rtype, mine)
            if charges is None:
                return  # its route needs a leg the table lacks
            route_e[rid] = sum(c.energy_pct for c in charges)
            route_r[rid] = sum(c.risk for c in charges)
        points = {rid: tuple(p for p in table.points if p in sets[rid]) for rid, _ in robots}
        found.append(Candidate(points, route_e, route_r, dict(energy_of), dict(risk_of)))

    def visit(k: int) -> None:
        nonlocal nodes, stopped
        if stopped:
            return
        nodes += 1
        if nodes > max_nodes:
            stopped = True
            return
        if k == len(table.points):
            leaf()
            return
        p = table.points[k]
        started: set[str] = set()
        for rid, rtype in robots:
            if not table.serves(rtype, p):
                continue
            if not sets[rid]:
                # Robots of one type are interchangeable: the first unstarted one takes it.
                if rtype in started:
                    continue
                started.add(rtype)
            new = sets[rid] | {p}
            values = env(rtype, new)
            if values is None:
                continue
            risk, energy = values
            if energy > budget + _TOL:
                continue
            if sum(risk_of.values()) - risk_of[rid] + risk > bound + _TOL:
                continue
            old = (sets[rid], risk_of[rid], energy_of[rid])
            sets[rid], risk_of[rid], energy_of[rid] = new, risk, energy
            visit(k + 1)
            sets[rid], risk_of[rid], energy_of[rid] = old

    visit(0)
    ranked = sorted(found, key=lambda c: (c.team_risk, c.team_energy_pct))
    return Search(tuple(ranked), nodes, not stopped)

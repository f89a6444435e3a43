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
order, as the PRISM encoding's symmetry guard has it) and checks every complete allocation's
envelopes. An envelope does **not** only grow with more points: a robot with one point
must go home between its visits (nothing else of its share is open), one with two may
alternate between them, and that can cost less. So a branch is pruned on a lower bound that
does only grow: every visit of a point enters it by some leg and inspects it, so a robot's
envelope is at least the sum, over its points, of V times the point's inspection and its
cheapest incoming leg (costs are not negative). Every fitting allocation is returned with its
verified route's values (the allocation encoding's route, ``bounds.route_of``), ranked for
``min-risk`` (least team risk, then least team energy).

Selection needs only the best few (``keep``: the pipeline verifies at most 16), and with
``keep`` the search is a branch and bound on the verified team risk: once ``keep`` fitting
allocations are found, a branch whose risk cannot come under the worst of them is skipped. Its
bound is exact for the points assigned so far (a route visits its points in table order, the
order they are assigned in, so their charges stay) and a floor for the rest. The best ``keep``
are those of the full search, in its order (tested against it). The search stops after
``max_nodes`` nodes and says so.

The exact envelope is the route programme of :class:`~amarl_sim.synthesis.envelope.RouteCosts`
over the robot's visits left and where it stands, (V + 1)^k (k + 1) states for k points: 6,144
at k = 5 and V = 3, 28,672 at k = 6, and a search meets hundreds of shares.
Above :data:`MAX_EXACT_STATES` a share's envelope is bounded instead, from above: every visit
enters its point by its dearest leg, inspects it, and may then have to go home (its leg to the
depot), which no route the mask allows can exceed. A share that fits on that bound fits; one
that does not is treated as not fitting, so selection stays sound and at worst asks for the
shield where the exact envelope would have fitted. On the bundled maps every share the search
meets is below the limit, so their envelopes are exact.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Mapping
from dataclasses import dataclass

from amarl_sim.abstraction.table import DEPOT, AbstractionTable, MissingLegError
from amarl_sim.synthesis.bounds import route_charges
from amarl_sim.synthesis.envelope import RouteCosts, missing_move

# Limits are checked with this much slack for floating-point noise.
_TOL = 1e-9

#: The most states of a share's exact envelope search (module docstring); above it, the bound.
#: 10,000 holds five points at V = 3. On a seeded random 3 x 10 mission (benchmarks/
#: synthesis_scaling.py's table) the search takes 4.2 s with it and finds an allocation of team
#: risk 0.0208; exact to four points (2,000) it takes 2.4 s and finds 0.0260 at best, and exact
#: to six (30,000) 6.4 s for the 10,000's allocation.
MAX_EXACT_STATES = 10_000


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
        candidates: the fitting allocations kept (all found, or the best ``keep``), best first
            for ``min-risk``.
        nodes: search nodes visited.
        exhaustive: whether every allocation was considered, or shown not to fit or not to rank
            among the best ``keep`` (the search did not stop early).
        fitting: the fitting allocations met (with ``keep``, those in branches that could still
            rank among the best).
    """

    candidates: tuple[Candidate, ...]
    nodes: int
    exhaustive: bool
    fitting: int = 0


class _Envelopes:
    """Envelope of a robot type over a set of points, memoised: the value of
    :class:`~amarl_sim.synthesis.envelope.RouteCosts` (worst route, nothing shared), exact up to
    ``max_exact_states`` states, bounded from above beyond."""

    def __init__(self, table: AbstractionTable, max_exact_states: int = MAX_EXACT_STATES) -> None:
        self.table = table
        self.max_exact_states = max_exact_states
        self._robot = {rtype: rid for rid, rtype in reversed(table.robots)}  # one of each type
        self._memo: dict[tuple[str, frozenset[str], str], float | None] = {}

    def worst(self, rtype: str, points: frozenset[str], quantity: str,
              limit: float = math.inf) -> float | None:
        """The most ``quantity`` (``risk`` or ``energy_pct``) of a route the mask allows over
        ``points``; None if a leg between two of them or to or from the depot is missing (the
        mask offers every move between a share's points: ``envelope``'s module doc). Where one route the mask allows, the
        greedy one (the dearest move at every step), already costs more than ``limit``, that
        route's cost (a lower bound, over the limit) is returned without the full search."""
        key = (rtype, points, quantity)
        if key not in self._memo:
            if not points:
                self._memo[key] = 0.0
            else:
                greedy = self._greedy(rtype, points, quantity)
                if greedy is not None and greedy > limit:
                    return greedy
                if missing_move(self.table, rtype, points) is not None:
                    self._memo[key] = None  # a move the mask offers has no cost to bound it
                    return None
                try:
                    costs = RouteCosts(
                        self.table, self._robot[rtype], dict.fromkeys(points, self.table.visits),
                        quantity, max, max_states=self.max_exact_states,
                    )
                except MissingLegError:
                    self._memo[key] = None
                else:
                    self._memo[key] = costs.best(DEPOT, (self.table.visits,) * len(points))[0]
        return self._memo[key]

    def _greedy(self, rtype: str, points: frozenset[str], quantity: str) -> float | None:
        t = self.table
        legs = t.legs
        left = dict.fromkeys(points, t.visits)
        loc, total = DEPOT, 0.0
        while any(left.values()):
            moves = [(getattr(legs[(rtype, loc, p)], quantity)
                      + getattr(t.dwell[(rtype, p)], quantity), p)
                     for p, k in left.items() if k and p != loc and (rtype, loc, p) in legs]
            if moves:
                cost, loc = max(moves)
                left[loc] -= 1
                total += cost
            elif loc != DEPOT and (rtype, loc, DEPOT) in legs:
                total += getattr(legs[(rtype, loc, DEPOT)], quantity)  # nothing open: home
                loc = DEPOT
            else:
                return None  # a depot leg is missing
        if loc != DEPOT:
            if (rtype, loc, DEPOT) not in legs:
                return None
            total += getattr(legs[(rtype, loc, DEPOT)], quantity)
        return total


def _visit_floors(table: AbstractionTable) -> dict[tuple[str, str], tuple[float, float] | None]:
    """(risk, energy) that ``table.visits`` visits of each point cost a robot type at least:
    each enters by its cheapest leg and inspects; None where no leg leads to the point."""
    out: dict[tuple[str, str], tuple[float, float] | None] = {}
    v = table.visits
    for rtype in {t for _, t in table.robots}:
        for p in table.points:
            if not table.serves(rtype, p):
                continue
            ins = [c for (t, _, b), c in table.legs.items() if t == rtype and b == p]
            if not ins:
                out[(rtype, p)] = None
                continue
            dwell = table.dwell[(rtype, p)]
            out[(rtype, p)] = (v * (dwell.risk + min(c.risk for c in ins)),
                               v * (dwell.energy_pct + min(c.energy_pct for c in ins)))
    return out


def fitting_allocations(table: AbstractionTable, max_nodes: int = 500_000,
                        max_exact_states: int = MAX_EXACT_STATES,
                        keep: int | None = None) -> Search:
    """The allocations of ``table`` whose mask envelope fits its limits, best first (see the
    module doc); with ``keep``, the best ``keep`` of them, found by branch and bound."""
    robots = list(table.robots)
    budget = table.battery_budget_pct
    bound = table.max_risk
    env = _Envelopes(table, max_exact_states)
    floors = _visit_floors(table)
    v = table.visits
    # Branch and bound (with ``keep``) on the verified routes' team risk. A robot's route visits
    # its points in table order, the order they are assigned in, so the charges of its points
    # so far (``bounds.route_charges``: the way out to its first, V times each next leg, its
    # inspections) stay in its route whatever comes later; only the closing legs are still
    # open. A point still to assign adds at least its inspections and, as a robot's first, the
    # way out or, as a next, V times its cheapest way in: ``rest[k]`` sums that over the points
    # from k on, at the cheapest type that serves each.
    rest = [0.0] * (len(table.points) + 1)
    for k in range(len(table.points) - 1, -1, -1):
        p = table.points[k]
        least = []
        for rtype in table.robot_types:
            ins = [c.risk for (t, _, b), c in table.legs.items() if t == rtype and b == p]
            if table.serves(rtype, p) and ins and (rtype, DEPOT, p) in table.legs:
                way_out = table.legs[(rtype, DEPOT, p)].risk
                least.append(v * table.dwell[(rtype, p)].risk + min(way_out, v * min(ins)))
        rest[k] = rest[k + 1] + min(least, default=0.0)
    route_risk: dict[str, float] = {rid: 0.0 for rid, _ in robots}  # its charges so far
    last: dict[str, str] = {}  # the last point assigned to each robot
    routes: dict[tuple[str, frozenset[str]], tuple[float, float] | None] = {}
    best: list[tuple[float, float, int]] = []  # the best ``keep`` ranks, negated (a max-heap)
    found: list[Candidate] = []
    fitting = 0
    nodes = 0
    stopped = False
    sets: dict[str, frozenset[str]] = {rid: frozenset() for rid, _ in robots}
    floor_risk: dict[str, float] = {rid: 0.0 for rid, _ in robots}
    floor_energy: dict[str, float] = {rid: 0.0 for rid, _ in robots}

    def route(rtype: str, points: frozenset[str]) -> tuple[float, float] | None:
        """The verified route's (energy, risk) of a share, memoised: shares recur in leaves."""
        key = (rtype, points)
        if key not in routes:
            charges = route_charges(table, rtype, [p for p in table.points if p in points])
            routes[key] = None if charges is None else (
                sum(c.energy_pct for c in charges), sum(c.risk for c in charges))
        return routes[key]

    def leaf() -> None:
        nonlocal fitting
        risk_of, energy_of = {}, {}
        for rid, rtype in robots:  # energy first: the cheaper check to fail
            energy = env.worst(rtype, sets[rid], "energy_pct", budget + _TOL)
            if energy is None or energy > budget + _TOL:
                return  # over its budget, or a depot leg it needs is missing
            energy_of[rid] = energy
        for rid, rtype in robots:
            risk = env.worst(rtype, sets[rid], "risk", bound + _TOL - sum(risk_of.values()))
            if risk is None:
                return
            risk_of[rid] = risk
            if sum(risk_of.values()) > bound + _TOL:
                return
        route_e, route_r = {}, {}
        for rid, rtype in robots:
            values = route(rtype, sets[rid])
            if values is None:
                return  # its route needs a leg the table lacks
            route_e[rid], route_r[rid] = values
        points = {rid: tuple(p for p in table.points if p in sets[rid]) for rid, _ in robots}
        found.append(Candidate(points, route_e, route_r, energy_of, risk_of))
        fitting += 1
        if keep is not None:
            rank = (-found[-1].team_risk, -found[-1].team_energy_pct, -len(found))
            if len(best) < keep:
                heapq.heappush(best, rank)
            elif rank > best[0]:
                heapq.heapreplace(best, rank)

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
        children = []
        for rid, rtype in robots:
            if not table.serves(rtype, p):
                continue
            if not sets[rid]:
                # Robots of one type are interchangeable: the first unstarted one takes it.
                if rtype in started:
                    continue
                started.add(rtype)
            floor = floors[(rtype, p)]
            if floor is None:
                continue  # no leg leads there
            risk, energy = floor_risk[rid] + floor[0], floor_energy[rid] + floor[1]
            if energy > budget + _TOL:
                continue
            if sum(floor_risk.values()) - floor_risk[rid] + risk > bound + _TOL:
                continue
            if rid in last:
                into = table.legs.get((rtype, last[rid], p))
                charge = math.inf if into is None else v * into.risk
            else:
                charge = table.legs[(rtype, DEPOT, p)].risk
            children.append((charge + v * table.dwell[(rtype, p)].risk, rid, risk, energy))
        for charge, rid, risk, energy in children:
            if (keep is not None and len(best) == keep
                    and sum(route_risk.values()) + charge + rest[k + 1] > -best[0][0] + _TOL):
                continue  # every allocation below ranks after the best ``keep`` found
            old = (sets[rid], floor_risk[rid], floor_energy[rid], route_risk[rid], last.get(rid))
            sets[rid], floor_risk[rid], floor_energy[rid] = sets[rid] | {p}, risk, energy
            route_risk[rid] += charge
            last[rid] = p
            visit(k + 1)
            sets[rid], floor_risk[rid], floor_energy[rid], route_risk[rid], last[rid] = old
            if old[4] is None:
                del last[rid]

    visit(0)
    ranked = sorted(found, key=lambda c: (c.team_risk, c.team_energy_pct))
    return Search(tuple(ranked if keep is None else ranked[:keep]), nodes, not stopped, fitting)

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
envelopes exactly. An envelope does **not** only grow with more points: a robot with one point
must go home between its visits (nothing else of its share is open), one with two may
alternate between them, and that can cost less. So a branch is pruned on a lower bound that
does only grow: every visit of a point enters it by some leg and inspects it, so a robot's
envelope is at least the sum, over its points, of V times the point's inspection and its
cheapest incoming leg (costs are not negative). Every fitting allocation is returned with its
verified route's values (the allocation encoding's route, ``bounds.route_of``), ranked for
``min-risk`` (least team risk, then least team energy). The search stops after ``max_nodes``
nodes and says so.

The exact envelope is a search over the robot's visits left and where it stands, (V + 1)^k
(k + 1) states for k points: 6,144 at k = 5 and V = 3 (about 25 ms of Python), 590,000 at
k = 8, and a search meets hundreds of shares (a 2 x 10 random mission took 26 s exact to five
points, 2.3 s exact to four).
Above :data:`MAX_EXACT_STATES` a share's envelope is bounded instead, from above: every visit
enters its point by its dearest leg, inspects it, and may then have to go home (its leg to the
depot), which no route the mask allows can exceed. A share that fits on that bound fits; one
that does not is treated as not fitting, so selection stays sound and at worst asks for the
shield where the exact envelope would have fitted. On the bundled maps every share the search
meets is below the limit, so their envelopes are exact.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from amarl_sim.abstraction.table import DEPOT, AbstractionTable
from amarl_sim.synthesis.bounds import route_charges

# Limits are checked with this much slack for floating-point noise.
_TOL = 1e-9

#: The most states of a share's exact envelope search (module docstring); above it, the bound.
MAX_EXACT_STATES = 2_000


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
    """Envelope of a robot type over a set of points, memoised: the value of
    :class:`~amarl_sim.synthesis.envelope.RouteCosts` (worst route, nothing shared) without
    its routes, which the search does not need and which cost most of the time."""

    def __init__(self, table: AbstractionTable, max_exact_states: int = MAX_EXACT_STATES) -> None:
        self.table = table
        self.max_exact_states = max_exact_states
        self._memo: dict[tuple[str, frozenset[str], str], float | None] = {}

    def worst(self, rtype: str, points: frozenset[str], quantity: str,
              limit: float = math.inf) -> float | None:  # fmt: skip
        """The most ``quantity`` (``risk`` or ``energy_pct``) of a route the mask allows over
        ``points``; None if a depot leg is missing. Where one route the mask allows, the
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
                states = (self.table.visits + 1) ** len(points) * (len(points) + 1)
                exact = states <= self.max_exact_states
                self._memo[key] = (self._worst if exact else self._bound)(rtype, points, quantity)
        return self._memo[key]

    def _bound(self, rtype: str, points: frozenset[str], quantity: str) -> float | None:
        """At least the worst route over ``points`` (module docstring): V times, per point, its
        dearest incoming leg from the depot or another of the points, its inspection and its
        leg home. None if a depot leg is missing."""
        t = self.table
        places = (DEPOT, *points)
        total = 0.0
        for p in points:
            if (rtype, DEPOT, p) not in t.legs or (rtype, p, DEPOT) not in t.legs:
                return None
            dearest_in = max(getattr(t.legs[(rtype, a, p)], quantity) for a in places
                             if a != p and (rtype, a, p) in t.legs)  # fmt: skip
            total += t.visits * (dearest_in + getattr(t.dwell[(rtype, p)], quantity)
                                 + getattr(t.legs[(rtype, p, DEPOT)], quantity))  # fmt: skip
        return total

    def _greedy(self, rtype: str, points: frozenset[str], quantity: str) -> float | None:
        t = self.table
        legs = t.legs
        left = dict.fromkeys(points, t.visits)
        loc, total = DEPOT, 0.0
        while any(left.values()):
            moves = [(getattr(legs[(rtype, loc, p)], quantity)
                      + getattr(t.dwell[(rtype, p)], quantity), p)
                     for p, k in left.items() if k and p != loc and (rtype, loc, p) in legs]  # fmt: skip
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

    def _worst(self, rtype: str, points: frozenset[str], quantity: str) -> float | None:
        t = self.table
        pts = tuple(sorted(points))
        places = (DEPOT, *pts)
        if any((rtype, DEPOT, p) not in t.legs or (rtype, p, DEPOT) not in t.legs for p in pts):
            return None
        leg = {(a, b): getattr(t.legs[(rtype, a, b)], quantity)
               for a in places for b in places if a != b and (rtype, a, b) in t.legs}  # fmt: skip
        dwell = [getattr(t.dwell[(rtype, p)], quantity) for p in pts]
        memo: dict[tuple[str, tuple[int, ...]], float] = {}

        def best(loc: str, left: tuple[int, ...]) -> float:
            key = (loc, left)
            if key in memo:
                return memo[key]
            if not any(left):
                out = leg[(loc, DEPOT)] if loc != DEPOT else 0.0
            else:
                out = -math.inf
                open_here = False  # a point of its own is open: the mask withholds the dock
                for i, p in enumerate(pts):
                    if left[i] and p != loc and (loc, p) in leg:
                        open_here = True
                        rest = left[:i] + (left[i] - 1,) + left[i + 1 :]
                        out = max(out, leg[(loc, p)] + dwell[i] + best(p, rest))
                if loc != DEPOT and not open_here:
                    out = max(out, leg[(loc, DEPOT)] + best(DEPOT, left))
            memo[key] = out
            return out

        return best(DEPOT, (t.visits,) * len(pts))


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
                               v * (dwell.energy_pct + min(c.energy_pct for c in ins)))  # fmt: skip
    return out


def fitting_allocations(table: AbstractionTable, max_nodes: int = 500_000,
                        max_exact_states: int = MAX_EXACT_STATES) -> Search:  # fmt: skip
    """Every allocation of ``table`` whose mask envelope fits its limits (see module doc)."""
    robots = list(table.robots)
    budget = table.battery_budget_pct
    bound = table.max_risk
    env = _Envelopes(table, max_exact_states)
    floors = _visit_floors(table)
    found: list[Candidate] = []
    nodes = 0
    stopped = False
    sets: dict[str, frozenset[str]] = {rid: frozenset() for rid, _ in robots}
    floor_risk: dict[str, float] = {rid: 0.0 for rid, _ in robots}
    floor_energy: dict[str, float] = {rid: 0.0 for rid, _ in robots}

    def leaf() -> None:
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
            mine = [p for p in table.points if p in sets[rid]]
            charges = route_charges(table, rtype, mine)
            if charges is None:
                return  # its route needs a leg the table lacks
            route_e[rid] = sum(c.energy_pct for c in charges)
            route_r[rid] = sum(c.risk for c in charges)
        points = {rid: tuple(p for p in table.points if p in sets[rid]) for rid, _ in robots}
        found.append(Candidate(points, route_e, route_r, energy_of, risk_of))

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
            floor = floors[(rtype, p)]
            if floor is None:
                continue  # no leg leads there
            risk, energy = floor_risk[rid] + floor[0], floor_energy[rid] + floor[1]
            if energy > budget + _TOL:
                continue
            if sum(floor_risk.values()) - floor_risk[rid] + risk > bound + _TOL:
                continue
            old = (sets[rid], floor_risk[rid], floor_energy[rid])
            sets[rid], floor_risk[rid], floor_energy[rid] = sets[rid] | {p}, risk, energy
            visit(k + 1)
            sets[rid], floor_risk[rid], floor_energy[rid] = old

    visit(0)
    ranked = sorted(found, key=lambda c: (c.team_risk, c.team_energy_pct))
    return Search(tuple(ranked), nodes, not stopped)

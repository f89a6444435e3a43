"""Compositional synthesis: each robot's share verified on its own model, the team's values
composed, the allocation found by branch and bound or a mixed-integer programme. Pure apart
from Storm and scipy, both loaded when first needed.

The monolithic ``allocation`` encoding keeps every robot's first and last point (and battery
counter) in one state, so its states grow exponentially in the robots (144,200 at 4 robots x 12
points, docs/synthesis.md). Its costs, though, are sums over robots: a robot's route (its
points in table order, V rounds, ``bounds.route_of``) is charged only that robot's legs and
inspections. So this method splits the work:

1. **Search** (:func:`search_allocations`, pure Python): a depth-first branch and bound over
   the same decisions as the encoding (point by point, which robot serves it and whether it is
   that robot's last point; robots of one type start in fleet order), with the encoding's
   battery guard (each charge rounded up to counter units, the budget down) checked on every
   branch. Its bound on the team risk is exact for the charges made and a floor for the rest
   (the points still to come matched to distinct predecessors, plain and with Lagrangian
   multipliers on the batteries left, and each open route's cheapest closing). It is exact when it finishes. Where it stops at ``max_nodes``, a
   mixed-integer programme takes over (:func:`milp_allocations`, scipy's HiGHS), exact for the
   fitting allocation when it finds one within its budget, and for the fallback exact on the
   completed team risk with a stated gap on the expected one.
2. **Per-robot verification** (Storm): each robot's share is written as its own PRISM model,
   the allocation encoding of a one-robot table holding only its points, with its battery
   counter (:func:`robot_model`), built and checked; its completed risk and energy must equal
   the route's sums, its battery guard must admit the route.
3. **Composition**: the team's completed risk and energy are the sums of the robots' (the risk
   and energy rewards of every encoding are per robot, the team's their sum), and the team's
   probability that no leg fails is the product of the robots'. The expected values of the team
   model (a failed leg aborts the whole mission, so a robot's later charges are lost when
   another robot's leg fails) follow from the robots' charges in stage order:
   ``E = sum_k c_k * prod_{j<k} s_j`` (``c_k`` the charge and ``s_j`` the success probability
   of the decision at point k). A robot's expectation on its own model, where only its own
   failures abort, is at least its expectation in the team model (an abort only stops costs
   accruing), so the sum of the robots' own expectations bounds the team's from above.
4. **Team re-check** (Storm): the chosen allocation is verified once more in the team model
   restricted to it (``EncodingOptions(assignment=...)``, one decision per point: its states
   grow linearly in the points), as the monolithic selection verifies an allocation off its
   front; Storm's values there must equal the composed ones. The allocation is then read off
   that model exactly as the monolithic pipeline reads it, envelope and claim included.

**How the chance statement composes.** Every limit is checked on the completed run (no leg
fails), and there the team's risk is exactly the sum of the robots' route risks, so the team
bound holds iff the robots' verified risks sum to at most it. The claim's probability
statements (``experiments.synth.claim_of``) rest on the table's values: each entry is its mean
times a mission factor, one for the team's risk, one per robot type for energy. The table's
team risk of an allocation, ``rho * sum of the robots' route means``, is the sum of the robots'
table risks, so the same team-level statement (team risk at or under the bound with probability
at least c, at confidence c) is what the composed value supports: it needs no union bound over
robots. Were the robots' risks instead each bounded by its own statement (robot r's risk at
most b_r with probability at least 1 - d_r), their sum would be at most ``sum b_r`` with
probability at least ``1 - sum d_r`` (a union bound, no independence needed); the battery
statements are per robot in either case.

**Selection.** ``min-risk``: as the monolithic encoding's envelope-aware rule, the allocation
of least verified team risk (ties: less energy) among those whose AMARL mask envelope fits the
limits (``candidates``' envelopes, exact to the same share size); where none fits, the
``paper-min-risk`` one, marked as needing the shield. ``paper-min-risk``: the allocation of
least expected team risk (in the team model's abort semantics; ties: less expected energy)
among those within the batteries and the risk bound. Where every leg succeeds surely that is
the monolithic front's least-risk safe policy; where legs may fail the monolithic rule looks
only at the front's vertices, and a safe allocation off the front may be chosen here where the
front's least-risk vertex breaks the bound (the test over random tables finds none).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any

import numpy as np

from amarl_sim.abstraction.table import DEPOT, AbstractionTable
from amarl_sim.synthesis.allocation import Infeasibility, InfeasibleError, Provenance
from amarl_sim.synthesis.bounds import (
    RouteCharge,
    close_charge,
    exact_decimal,
    first_charge,
    next_charge,
    triangle_violations,
)
from amarl_sim.synthesis.candidates import MAX_EXACT_STATES, _Envelopes, _visit_floors
from amarl_sim.synthesis.pipeline import SynthesisResult, _allocation, _front_point, _policy_notes
from amarl_sim.synthesis.prism import (
    Encoding,
    EncodingOptions,
    PrismModel,
    end_reward,
    mission_properties,
    prism_number,
    write_model,
    write_properties,
)
from amarl_sim.synthesis.prism.common import counter_units
from amarl_sim.synthesis.select import SelectionRule

COMPOSITIONAL = "compositional"
"""The method's name, as ``synthesise(encoding=...)`` and ``amarl synth --encoding`` take it."""

#: Nodes each branch and bound visits before it stops and the mixed-integer programme takes
#: over: at 6 robots x 24 points about 5,000 nodes a second here (docs/scale.md).
DEFAULT_MAX_NODES = 25_000

# Limits are checked with this much slack for floating-point noise (as in pipeline).
_TOL = 1e-9
# Values of the same quantity computed two ways must agree to this (relative).
_AGREE = 1e-9


@dataclass(frozen=True)
class AllocationSearch:
    """What the branch and bound found.

    Args:
        points: robot id -> its points in table order (every robot), or None if none found.
        objective: the best allocation's (primary, secondary) values: completed team risk and
            energy (``fitting``), or expected team risk and energy (``expected``).
        nodes: search nodes visited.
        exhaustive: the search finished: ``points`` is optimal.
        lower_bound: a lower bound on the primary value of any allocation the search admits
            (equal to the best when exhaustive); ``inf`` when it proved there is none.
        mode: ``fitting`` (the mask envelope must fit) or ``expected``.
    """

    points: Mapping[str, tuple[str, ...]] | None
    objective: tuple[float, float] | None
    nodes: int
    exhaustive: bool
    lower_bound: float
    mode: str

    @property
    def gap(self) -> float | None:
        """Best found minus the lower bound (0 when exhaustive); None when nothing was found."""
        if self.objective is None:
            return None
        return max(0.0, self.objective[0] - self.lower_bound)

    @property
    def assignment(self) -> dict[str, str]:
        """Point -> the robot that serves it."""
        return {p: rid for rid, pts in (self.points or {}).items() for p in pts}


@dataclass(frozen=True)
class _Charge:
    risk: float
    energy: float
    success: float
    units: int


class _Charges:
    """Every charge a route can make, per robot type, with its battery units; minima for bounds."""

    def __init__(self, table: AbstractionTable, resolution: Fraction) -> None:
        self.table = table
        self.index = {p: i for i, p in enumerate(table.points)}
        self.first: dict[tuple[str, str], _Charge] = {}
        self.next: dict[tuple[str, str, str], _Charge] = {}
        self.close: dict[tuple[str, str, str], _Charge] = {}

        def keep(c: RouteCharge) -> _Charge:
            return _Charge(c.risk, c.energy_pct, c.success_prob,
                           counter_units(c.energy_exact, resolution))

        self.served = {t: [p for p in table.points if table.serves(t, p)]
                       for t in table.robot_types}
        for t, mine in self.served.items():
            for i, p in enumerate(mine):
                self.first[(t, p)] = keep(first_charge(table, t, p))
                for q in mine[i:]:
                    if q != p and (c := next_charge(table, t, p, q)) is not None:
                        self.next[(t, p, q)] = keep(c)
                    if (c := close_charge(table, t, p, q)) is not None:
                        self.close[(t, p, q)] = keep(c)
        k = len(table.points)
        # close_from[(t, f)][j]: the cheapest closing (risk, units) of a route first at f whose
        # last point has index >= j.
        self.close_from: dict[tuple[str, str], list[tuple[float, int]]] = {}
        for t, mine in self.served.items():
            for f in mine:
                row = [(math.inf, 1 << 60)] * (k + 1)
                for j in range(k - 1, -1, -1):
                    q = table.points[j]
                    best = row[j + 1]
                    if (c := self.close.get((t, f, q))) is not None:
                        best = (min(best[0], c.risk), min(best[1], c.units))
                    row[j] = best
                self.close_from[(t, f)] = row
        # cont[(t, l, f)][j]: the fewest units an open route (first f, last l) needs to finish:
        # it must take at least one more point, of index >= j, and close at some later one.
        inf = 1 << 60
        self.cont: dict[tuple[str, str, str], list[int]] = {}
        for t, mine in self.served.items():
            for a, f in enumerate(mine):
                finish: dict[str, int] = {}  # from q, just taken: close there or go on
                for end in reversed(mine[a:]):
                    row = [inf] * (k + 1)
                    for j in range(k - 1, -1, -1):
                        q = table.points[j]
                        step = self.next.get((t, end, q))
                        here = step.units + finish[q] if step and q in finish else inf
                        row[j] = min(row[j + 1], here)
                    self.cont[(t, end, f)] = row
                    shut = self.close.get((t, f, end))
                    finish[end] = min(shut.units if shut else inf,
                                      row[self.index[end] + 1])


def _matching_floor(table: AbstractionTable, lam: Mapping[str, float], start: int) -> float:
    """A floor on what the points from index ``start`` on add: a route in table order enters
    each point once, from the depot (a robot's first point, at most one per robot) or from an
    earlier point, and leaves each point at most once onward; so the ways in form a matching of
    the points to distinct predecessors. Its least cost, each way in at its cheapest type of
    ``risk + lambda_t * energy`` (the way in and the V inspections), is the floor
    (``scipy.optimize.linear_sum_assignment``)."""
    from scipy.optimize import linear_sum_assignment

    v = table.visits
    pts = table.points
    rows = pts[start:]
    if not rows:
        return 0.0
    n_robots = len(table.robots)
    big = 1e9
    cost = np.full((len(rows), len(pts) + n_robots), big)
    for a, p in enumerate(rows):
        j = start + a
        for t in table.robot_types:
            if not table.serves(t, p):
                continue
            w = lam.get(t, 0.0)
            dwell = table.dwell[(t, p)]
            base = v * (dwell.risk + w * dwell.energy_pct)
            out = table.legs[(t, DEPOT, p)]
            first = base + out.risk + w * out.energy_pct
            cost[a, len(pts):] = np.minimum(cost[a, len(pts):], first)
            for i in range(j):
                leg = table.legs.get((t, pts[i], p))
                if leg is not None:
                    cost[a, i] = min(cost[a, i], base + v * (leg.risk + w * leg.energy_pct))
    r, c = linear_sum_assignment(cost)
    return float(cost[r, c].sum())


def _lagrangian(table: AbstractionTable, capacity: Mapping[str, float]
                ) -> tuple[dict[str, float], list[float], list[float]]:
    """Multipliers on the types' battery capacity, and per stage j the matching floor of the
    points from j on without them (:func:`_matching_floor`) and with them.

    For any multipliers ``lambda >= 0``, the floor with them minus ``sum_t lambda_t *
    capacity_t`` bounds from below the risk of serving those points within the batteries (a
    Lagrangian relaxation of the budgets): the search takes the larger of the two bounds. The
    multipliers are chosen at the root by coordinate ascent on a grid.
    """
    types = [t for t in table.robot_types if t in capacity]
    zero = dict.fromkeys(types, 0.0)

    def value(lam: Mapping[str, float]) -> float:
        return _matching_floor(table, lam, 0) - sum(lam[t] * capacity[t] for t in types)

    lam = dict(zero)
    grid = [0.0] + [10.0 ** (e / 2) for e in range(-18, 1)]  # 1e-9 .. 1 risk per % energy
    for _ in range(2):
        for t in types:
            lam[t] = max(grid, key=lambda x: (value({**lam, t: x}), -x))
    n = len(table.points)
    plain = [_matching_floor(table, zero, j) for j in range(n)] + [0.0]
    lagged = ([_matching_floor(table, lam, j) for j in range(n)] + [0.0]
              if any(lam.values()) else plain)
    return lam, plain, lagged


def _floors(table: AbstractionTable, charges: _Charges) -> tuple[list[float], list[float]]:
    """Per stage j: the least risk the points from j on add (each at its cheapest serving type
    and way in, closings not counted), and the least probability that the decisions from j on
    all succeed (each at its least likely charge, closing included)."""
    v = table.visits
    k = len(table.points)
    rest, prob = [0.0] * (k + 1), [1.0] * (k + 1)
    for j in range(k - 1, -1, -1):
        p = table.points[j]
        least, unlikely = [], []
        for t in table.robot_types:
            if not table.serves(t, p):
                continue
            ins = [table.legs[(t, a, p)].risk for a in table.points[:j]
                   if (t, a, p) in table.legs]
            way_out = table.legs[(t, DEPOT, p)].risk
            least.append(v * table.dwell[(t, p)].risk + min([way_out] + [v * c for c in ins]))
            into = [charges.first[(t, p)].success] + [
                c.success for (u, _, b), c in charges.next.items() if u == t and b == p]
            closing = [c.success for (u, _, b), c in charges.close.items() if u == t and b == p]
            unlikely.append(min(into) * min(closing, default=1.0))
        rest[j] = rest[j + 1] + min(least, default=0.0)
        prob[j] = prob[j + 1] * min(unlikely, default=1.0)
    return rest, prob


def search_allocations(
    table: AbstractionTable,
    mode: str = "fitting",
    *,
    battery_resolution_pct: float = 1.0,
    enforce_battery: bool = True,
    within_bound: bool = True,
    max_nodes: int = DEFAULT_MAX_NODES,
    max_exact_states: int = MAX_EXACT_STATES,
) -> AllocationSearch:
    """The best allocation of ``table`` by branch and bound (module doc, step 1).

    Args:
        table: the mission.
        mode: ``fitting``: least completed team risk (ties: energy) among the allocations whose
            mask envelope fits the limits (``candidates``); ``expected``: least expected team
            risk in the team model's semantics (ties: expected energy).
        battery_resolution_pct: the battery counters' unit (%), as in the encodings.
        enforce_battery: apply the battery guard (off: what the mission would cost without).
        within_bound: ``expected`` mode: only allocations whose completed team risk is within
            the bound.
        max_nodes: stop after this many nodes (the result then states its gap).
        max_exact_states: the envelopes' exactness limit (``candidates.MAX_EXACT_STATES``).

    Raises:
        ValueError: unknown mode.
    """
    if mode not in ("fitting", "expected"):
        raise ValueError(f"unknown search mode {mode!r}; choose 'fitting' or 'expected'")
    expected = mode == "expected"
    resolution = exact_decimal(battery_resolution_pct)
    budget_units = math.floor(exact_decimal(table.battery_budget_pct) / resolution)
    if not enforce_battery:
        budget_units = 1 << 60
    budget, bound = table.battery_budget_pct, table.max_risk
    charges = _Charges(table, resolution)
    rest, prob_rest = _floors(table, charges)
    capacity: dict[str, float] = {}
    for _, t in table.robots:
        capacity[t] = capacity.get(t, 0.0) + budget
    lam, matched, lag_rest = _lagrangian(table, capacity)
    rest = [max(a, b) for a, b in zip(rest, matched, strict=True)]
    env = _Envelopes(table, max_exact_states) if not expected else None
    floors = _visit_floors(table)
    points = table.points
    n = len(points)
    robots = list(table.robots)
    n_robots = len(robots)
    types = [t for _, t in robots]
    # Types that serve each later point: a route may close only while each keeps a server.
    servers_after = [sorted({tuple(sorted({t for t in types if table.serves(t, q)}))
                             for q in points[j + 1:]}) for j in range(n)]
    serves_later = [{t for t in types if any(table.serves(t, q) for q in points[j + 1:])}
                    for j in range(n)]

    first = [-1] * n_robots  # index of the robot's first point, -1: not started
    last = [-1] * n_robots  # index of its last point while open
    closed = [False] * n_robots
    units = [0] * n_robots
    shares: list[list[str]] = [[] for _ in robots]
    c_risk = [0.0] * n_robots  # completed risk and energy charged so far
    c_energy = [0.0] * n_robots
    f_risk = [0.0] * n_robots  # the envelope floors (fitting mode)
    f_energy = [0.0] * n_robots

    best: list[Any] = [None, None]  # (objective, points)
    nodes = 0
    stopped = False
    open_bound = math.inf  # the least bound of a branch left unexplored at the stop

    def better(obj: tuple[float, float]) -> bool:
        cur = best[0]
        if cur is None:
            return True
        if obj[0] < cur[0] - _AGREE * max(1.0, abs(cur[0])):
            return True
        if obj[0] > cur[0] + _AGREE * max(1.0, abs(cur[0])):
            return False
        return obj[1] < cur[1] - _AGREE * max(1.0, abs(cur[1]))

    def future(k: int) -> float:
        """Least risk still to come after stage k: the open routes' closings and the points to
        come (the plain floor, or the Lagrangian bound on the batteries left, the larger); inf
        when an open route can no longer take a point and close within its battery."""
        total = 0.0
        spare = 0.0
        for r in range(n_robots):
            if closed[r]:
                continue
            t = types[r]
            spare += lam[t] * max(0.0, budget - c_energy[r])
            if first[r] >= 0:
                f, at = points[first[r]], points[last[r]]
                if units[r] + charges.cont[(t, at, f)][k + 1] > budget_units:
                    return math.inf
                row = charges.close_from[(t, f)]
                here = charges.close.get((t, f, at))
                total += min(row[k + 1][0], here.risk if here else math.inf)
        return total + max(rest[k + 1], lag_rest[k + 1] - spare)

    def leaf(e_risk: float, e_energy: float) -> None:
        if expected:
            if within_bound and sum(c_risk) > bound + _TOL:
                return
            obj = (e_risk, e_energy)
        else:
            for r in range(n_robots):  # energy first: the cheaper check to fail
                worst = env.worst(types[r], frozenset(shares[r]), "energy_pct", budget + _TOL)
                if worst is None or worst > budget + _TOL:
                    return
            total = 0.0
            for r in range(n_robots):
                worst = env.worst(types[r], frozenset(shares[r]), "risk", bound + _TOL - total)
                if worst is None:
                    return
                total += worst
                if total > bound + _TOL:
                    return
            obj = (sum(c_risk), sum(c_energy))
        if better(obj):
            best[0] = obj
            best[1] = {rid: tuple(shares[r]) for r, (rid, _) in enumerate(robots)}

    def visit(k: int, prob: float, e_risk: float, e_energy: float, lb: float) -> None:
        nonlocal nodes, stopped, open_bound
        if stopped:
            open_bound = min(open_bound, lb)
            return
        nodes += 1
        if nodes > max_nodes:
            stopped = True
            open_bound = min(open_bound, lb)
            return
        if k == n:
            leaf(e_risk, e_energy)
            return
        p = points[k]
        to_come = n - k - 1
        children = []
        started_types: set[str] = set()
        open_now = sum(1 for r in range(n_robots) if first[r] >= 0 and not closed[r])
        for r in range(n_robots):
            t = types[r]
            if closed[r] or not table.serves(t, p):
                continue
            fresh = first[r] < 0
            if fresh:
                if t in started_types:
                    continue  # robots of one type are interchangeable: the first unstarted one
                started_types.add(t)
                step = charges.first[(t, p)]
                f = p
            else:
                step = charges.next.get((t, points[last[r]], p))
                if step is None:
                    continue
                f = points[first[r]]
            floor = floors[(t, p)]
            if floor is None:
                continue
            if not expected:
                fr = sum(f_risk) + floor[0]
                if fr > bound + _TOL or f_energy[r] + floor[1] > budget + _TOL:
                    continue  # no envelope of this branch can fit
            for closes in (False, True):
                if closes:
                    shut = charges.close.get((t, f, p))
                    if shut is None or units[r] + step.units + shut.units > budget_units:
                        continue
                    # every later point must keep a robot that can serve it
                    alive = {types[u] for u in range(n_robots) if not closed[u] and u != r}
                    if any(not alive.intersection(s) for s in servers_after[k]):
                        continue
                    if open_now - (0 if fresh else 1) > to_come:
                        continue
                    cost = (step.risk + shut.risk, step.energy + shut.energy,
                            step.success * shut.success, step.units + shut.units)
                else:
                    if t not in serves_later[k]:
                        continue
                    if open_now + (1 if fresh else 0) > to_come:
                        continue  # an open route needs a point still to come
                    least_close = charges.close_from[(t, f)][k + 1][1]
                    if units[r] + step.units + least_close > budget_units:
                        continue
                    cost = (step.risk, step.energy, step.success, step.units)
                children.append((r, closes, cost))
        scored = []
        for r, closes, cost in children:
            old = (first[r], last[r], closed[r], units[r], c_risk[r], c_energy[r],
                   f_risk[r], f_energy[r])
            if first[r] < 0:
                first[r] = k
            last[r] = k
            closed[r] = closes
            units[r] += cost[3]
            c_risk[r] += cost[0]
            c_energy[r] += cost[1]
            floor = floors[(types[r], p)]
            f_risk[r] += floor[0]
            f_energy[r] += floor[1]
            done = sum(c_risk)
            rest_lb = future(k) if not (closes and to_come == 0) else 0.0
            if rest_lb == math.inf:
                (first[r], last[r], closed[r], units[r], c_risk[r], c_energy[r],
                 f_risk[r], f_energy[r]) = old
                continue
            if expected:
                child_lb = e_risk + prob * cost[0] + prob * cost[2] * prob_rest[k + 1] * rest_lb
                ok = not within_bound or done + rest_lb <= bound + _TOL
            else:
                child_lb = done + rest_lb
                ok = child_lb <= bound + _TOL  # the envelope is at least the route
            (first[r], last[r], closed[r], units[r], c_risk[r], c_energy[r],
             f_risk[r], f_energy[r]) = old
            if ok:
                scored.append((child_lb, r, closes, cost))
        scored.sort(key=lambda s: s[0])
        for child_lb, r, closes, cost in scored:
            if best[0] is not None and child_lb > best[0][0] + _AGREE * max(1.0, best[0][0]):
                continue
            if stopped:
                open_bound = min(open_bound, child_lb)
                continue
            old = (first[r], last[r], closed[r], units[r], c_risk[r], c_energy[r],
                   f_risk[r], f_energy[r])
            if first[r] < 0:
                first[r] = k
            last[r] = k
            closed[r] = closes
            units[r] += cost[3]
            c_risk[r] += cost[0]
            c_energy[r] += cost[1]
            floor = floors[(types[r], p)]
            f_risk[r] += floor[0]
            f_energy[r] += floor[1]
            shares[r].append(p)
            visit(k + 1, prob * cost[2], e_risk + prob * cost[0], e_energy + prob * cost[1],
                  child_lb)
            shares[r].pop()
            (first[r], last[r], closed[r], units[r], c_risk[r], c_energy[r],
             f_risk[r], f_energy[r]) = old

    visit(0, 1.0, 0.0, 0.0, 0.0)
    objective, found = best
    if stopped:
        lower = min(open_bound, objective[0] if objective else math.inf)
    else:
        lower = objective[0] if objective else math.inf
    return AllocationSearch(found, objective, nodes, not stopped, lower, mode)


#: Most MILP solves of the fitting search (each a cut of shares whose envelope does not fit),
#: and the seconds they may take in all (HiGHS' time limit: where it binds, the outcome
#: depends on the machine's speed; the search then says it stopped).
MAX_MILP_SOLVES = 20
MILP_FITTING_S = 12.0
#: Seconds of the fallback's single solve (8 robots x 32 points: under 10 s, 2-core machine).
MILP_EXPECTED_S = 120.0


def milp_allocations(
    table: AbstractionTable,
    mode: str = "fitting",
    *,
    battery_resolution_pct: float = 1.0,
    max_solves: int = MAX_MILP_SOLVES,
    time_limit_s: float = MILP_FITTING_S,
    max_exact_states: int = MAX_EXACT_STATES,
) -> AllocationSearch:
    """The allocation of least completed team risk (ties: energy, by a weight of 1e-9 per %)
    within the batteries, as a mixed-integer programme (scipy's HiGHS), for tables too large
    for the branch and bound.

    Each robot's route is a path through its points in table order: a binary per next step
    ``i -> j`` and per (first, last) pair (the way out and the closing legs), flow kept at
    every point, every point entered once, one route per robot, the battery guard in counter
    units, robots of one type starting in fleet order. ``fitting``: a solution whose mask
    envelope does not fit is cut off (the share that breaks a battery envelope, for every robot
    of its type, or the whole allocation) and the programme solved again, at most
    ``max_solves`` times and within ``time_limit_s`` in all (HiGHS' time limit, so where it
    binds the outcome depends on the machine); the first that fits is the best fitting one.
    ``expected``: one solve,
    the completed team risk within the bound; its ``objective`` is then its expected values, and
    ``lower_bound`` a bound on the least expected team risk of any allocation: the least
    completed risk times the least probability that every decision succeeds (the expected risk
    of an allocation is at least its completed risk times its P(done)).
    """
    from scipy.optimize import Bounds, LinearConstraint, milp
    from scipy.sparse import lil_matrix

    if mode not in ("fitting", "expected"):
        raise ValueError(f"unknown search mode {mode!r}; choose 'fitting' or 'expected'")
    resolution = exact_decimal(battery_resolution_pct)
    budget_units = math.floor(exact_decimal(table.battery_budget_pct) / resolution)
    charges = _Charges(table, resolution)
    points, robots = table.points, list(table.robots)
    n_points, n_robots = len(points), len(robots)
    index = {p: i for i, p in enumerate(points)}
    cols: list[tuple[str, int, str, str, float, float, int]] = []
    for r, (_, t) in enumerate(robots):
        for (u, a, b), c in charges.next.items():
            if u == t:
                cols.append(("next", r, a, b, c.risk, c.energy, c.units))
        for (u, f, last), c in charges.close.items():
            if u == t:
                out = charges.first[(t, f)]
                cols.append(("route", r, f, last, out.risk + c.risk, out.energy + c.energy,
                             out.units + c.units))
    n = len(cols)
    same_type = [(r, q) for r in range(n_robots) for q in range(r + 1, n_robots)
                 if robots[r][1] == robots[q][1]
                 and all(robots[m][1] != robots[r][1] for m in range(r + 1, q))]
    base_rows = n_points + n_robots * n_points + 2 * n_robots + 2 * len(same_type) + 1
    rows: list[tuple[dict[int, float], float, float]] = []

    def served(r: int, j: str) -> dict[int, float]:
        return {v: 1.0 for v, c in enumerate(cols) if c[1] == r and
                ((c[0] == "next" and c[3] == j) or (c[0] == "route" and c[2] == j))}

    matrix = lil_matrix((base_rows, n))
    lo, hi = np.zeros(base_rows), np.zeros(base_rows)
    for v, (kind, r, a, b, _, _, units) in enumerate(cols):
        into, out = (b, a) if kind == "next" else (a, b)
        matrix[index[into], v] += 1  # the point entered
        matrix[n_points + r * n_points + index[into], v] += 1  # flow: in
        matrix[n_points + r * n_points + index[out], v] -= 1  # flow: out (or the route's end)
        if kind == "route":
            matrix[n_points + n_robots * n_points + r, v] += 1  # one route per robot
        matrix[n_points + n_robots * n_points + n_robots + r, v] += units
    lo[:n_points] = hi[:n_points] = 1
    at = n_points + n_robots * n_points
    hi[at:at + n_robots] = 1
    hi[at + n_robots:at + 2 * n_robots] = budget_units
    at += 2 * n_robots
    for r, q in same_type:  # q starts only after r, at a later first point
        for v, c in enumerate(cols):
            if c[0] == "route" and c[1] in (r, q):
                sign = 1.0 if c[1] == r else -1.0
                matrix[at, v] += sign  # used_r - used_q >= 0
                matrix[at + 1, v] += -sign * (index[c[2]] + 1) + (0.0 if c[1] == r else
                                                                   -(n_points + 1))
        lo[at], hi[at] = 0.0, np.inf
        # F_q - F_r - (K+1) used_q >= 1 - (K+1)
        lo[at + 1], hi[at + 1] = 1 - (n_points + 1), np.inf
        at += 2
    risk = np.array([c[4] for c in cols])
    matrix[at, :] = risk  # within the bound (fitting: the envelope is at least the route)
    lo[at], hi[at] = 0.0, table.max_risk + _TOL
    weights = risk + 1e-9 * np.array([c[5] for c in cols])
    env = _Envelopes(table, max_exact_states) if mode == "fitting" else None
    solves = 0
    budget = table.battery_budget_pct
    deadline = time.perf_counter() + time_limit_s
    while True:
        extra = lil_matrix((len(rows), n))
        elo, ehi = np.zeros(len(rows)), np.zeros(len(rows))
        for i, (coef, low, high) in enumerate(rows):
            for v, w in coef.items():
                extra[i, v] = w
            elo[i], ehi[i] = low, high
        from scipy.sparse import vstack

        full = vstack([matrix.tocsr(), extra.tocsr()]) if rows else matrix.tocsr()
        out = milp(weights, constraints=LinearConstraint(full, np.concatenate([lo, elo]),
                                                         np.concatenate([hi, ehi])),
                   integrality=np.ones(n), bounds=Bounds(0, 1),
                   options={"time_limit": max(1.0, deadline - time.perf_counter()),
                            "mip_rel_gap": 1e-7})
        solves += 1
        if out.x is None:
            proven = out.status == 2  # infeasible: no allocation is left
            return AllocationSearch(None, None, solves, proven,
                                    math.inf if proven else 0.0, mode)
        chosen = [cols[v] for v in range(n) if out.x[v] > 0.5]
        shares = {r: sorted({c[3] if c[0] == "next" else c[2] for c in chosen if c[1] == r},
                            key=index.get) for r in range(n_robots)}
        found = {robots[r][0]: tuple(shares[r]) for r in range(n_robots)}
        completed = (sum(c[4] for c in chosen), sum(c[5] for c in chosen))
        optimal = out.status == 0
        if mode == "expected":
            composed = composed_values(table, found)
            objective = (sum(composed["risk"].values()), sum(composed["energy_pct"].values()))
            q = _floors(table, charges)[1][0]
            return AllocationSearch(found, objective, solves, False,
                                    q * completed[0] if optimal else 0.0, mode)
        cuts = []
        total = 0.0
        for r, (_, t) in enumerate(robots):
            share = frozenset(shares[r])
            worst = env.worst(t, share, "energy_pct", budget + _TOL)
            if worst is None or worst > budget + _TOL:
                cuts.append((t, share))
                continue
            worst = env.worst(t, share, "risk")
            if worst is None or worst > table.max_risk + _TOL:
                cuts.append((t, share))
            else:
                total += worst
        if not cuts and total <= table.max_risk + _TOL:
            return AllocationSearch(found, completed, solves, optimal, completed[0], mode)
        if solves >= max_solves or time.perf_counter() >= deadline:
            return AllocationSearch(None, None, solves, False, completed[0], mode)
        for t, share in cuts:  # this share breaks the limits whoever of the type holds it
            for r, (_, u) in enumerate(robots):
                if u == t:
                    coef: dict[int, float] = {}
                    for j in table.points:
                        for v in served(r, j):
                            coef[v] = 1.0 if j in share else -1.0
                    rows.append((coef, -np.inf, len(share) - 1))
        if not cuts:  # the team's envelope: this allocation, exactly
            coef = {}
            for r in range(n_robots):
                for j in shares[r]:
                    coef.update(served(r, j))
            rows.append((coef, -np.inf, n_points - 1))


def robot_table(table: AbstractionTable, robot_id: str, points: Sequence[str]) -> AbstractionTable:
    """The mission of one robot alone: its points (table order), its type's legs among them and
    the depot, the same limits. Its allocation-encoding model is the robot's own route MDP."""
    rtype = table.robot_type(robot_id)
    keep = set(points) | {DEPOT}
    legs = {key: c for key, c in table.legs.items()
            if key[0] == rtype and key[1] in keep and key[2] in keep}
    dwell = {key: c for key, c in table.dwell.items() if key[0] == rtype and key[1] in keep}
    return AbstractionTable(
        table.world, tuple(p for p in table.points if p in keep), ((robot_id, rtype),),
        table.visits, table.max_risk, table.min_battery_pct, legs, dwell,
        table.world_hash, table.fleet_hash, table.basis,
    )


def robot_model(table: AbstractionTable, robot_id: str, points: Sequence[str],
                battery_resolution_pct: float = 1.0) -> PrismModel:
    """The PRISM model of one robot serving ``points`` alone: the allocation encoding of
    :func:`robot_table`, its battery counter included (exportable, checkable with Storm)."""
    sub = robot_table(table, robot_id, points)
    options = EncodingOptions(battery_resolution_pct=battery_resolution_pct,
                              assignment=dict.fromkeys(sub.points, robot_id))
    return write_model(sub, Encoding.ALLOCATION, options)


@dataclass(frozen=True)
class ShareCheck:
    """One robot's share verified by Storm on its own model.

    Args:
        robot_id: the robot.
        points: its points, table order.
        model: its PRISM model (:func:`robot_model`).
        props_text: its properties with Storm's results.
        states: states of its built model.
        transitions: transitions of its built model.
        completed_risk: its route's risk, every leg completed.
        completed_energy_pct: its route's energy, every leg completed.
        risk: its expected risk on its own model (only its own legs can abort it).
        energy_pct: its expected energy on its own model.
        p_done: the probability that none of its legs fails.
    """

    robot_id: str
    points: tuple[str, ...]
    model: PrismModel
    props_text: str
    states: int
    transitions: int
    completed_risk: float
    completed_energy_pct: float
    risk: float
    energy_pct: float
    p_done: float


@dataclass(frozen=True)
class CompositionalResult(SynthesisResult):
    """A :class:`SynthesisResult` whose ``model`` is the team model restricted to the chosen
    allocation, with each robot's own verified model beside it (``robots``) and the search."""

    robots: tuple[ShareCheck, ...] = ()
    search: Mapping[str, Any] = field(default_factory=dict)

    @property
    def extra_files(self) -> dict[str, str]:
        """Run-folder files beyond the usual ones: each robot's model and properties."""
        out = {}
        for check in self.robots:
            out[f"robots/{check.robot_id}.prism"] = check.model.text
            out[f"robots/{check.robot_id}.props"] = check.props_text
        return out


def _agree(what: str, a: float, b: float) -> None:
    from amarl_sim.synthesis.storm import RecheckError

    if abs(a - b) > 1e-6 * max(1.0, abs(a), abs(b)):
        raise RecheckError(f"{what}: {a!r} against {b!r}")


def _check_share(storm: Any, table: AbstractionTable, rid: str, points: tuple[str, ...],
                 resolution: float) -> ShareCheck:
    """Build and check one robot's own model; its route's values must be the Python sums."""
    from amarl_sim.synthesis.bounds import route_charges

    sub = robot_table(table, rid, points)
    model = robot_model(table, rid, points, resolution)
    built = storm.build(model)
    specs = mission_properties(sub, model, multi_objective=False)
    results = {s.name: storm.check(built, s.formula) for s in specs if s.name in
               ("C1", "end", "C2", "C3")}
    if float(results["C1"]) <= 0.0:
        raise storm.RecheckError(
            f"{rid}'s own model admits no run of its route {', '.join(points)}: its battery "
            "guard refuses a share the search admitted")
    point = _front_point(storm, built, sub, 0, 0.0, 1.0)
    ev = point.evaluation
    charges = route_charges(table, table.robot_type(rid), list(points))
    _agree(f"{rid} completed risk (Storm, route sum)", ev.completed_risk[rid],
           sum(c.risk for c in charges))
    _agree(f"{rid} completed energy (Storm, route sum)", ev.completed_energy_pct[rid],
           sum(c.energy_pct for c in charges))
    notes = [f"{rid}'s share verified on its own model: points {', '.join(points)}; completed "
             f"risk {ev.completed_risk[rid]:.10g}, energy {ev.completed_energy_pct[rid]:.10g} %, "
             f"P(no leg fails) {ev.p_done:.10g}"]
    props = write_properties(sub, model, specs, {k: f"{float(v):.10g}" for k, v in results.items()},
                             notes)
    return ShareCheck(rid, points, model, props, built.nr_states, built.nr_transitions,
                      ev.completed_risk[rid], ev.completed_energy_pct[rid], ev.risk[rid],
                      ev.energy_pct[rid], ev.p_done)


def composed_values(table: AbstractionTable, points_of: Mapping[str, Sequence[str]]
                    ) -> dict[str, Any]:
    """The team model's values of an allocation, from the robots' charges (module doc, step 3):
    expected and completed risk and energy per robot and P(done)."""
    from amarl_sim.synthesis.bounds import route_charges

    owner = {p: rid for rid, pts in points_of.items() for p in pts}
    per_robot = {rid: route_charges(table, table.robot_type(rid), list(pts))
                 for rid, pts in points_of.items() if pts}
    # the decision at each point: the robot's charge there (its first or next), with its
    # closing legs at its last point
    position = {rid: 0 for rid in per_robot}
    stages = []
    for p in table.points:
        rid = owner[p]
        charges = per_robot[rid]
        i = position[rid]
        parts = [charges[i]]
        if i == len(charges) - 2:  # its last point: the closing charge comes with it
            parts.append(charges[i + 1])
            i += 1
        position[rid] = i + 1
        stages.append((rid, parts))
    prob = 1.0
    risk = dict.fromkeys(table.robot_ids, 0.0)
    energy = dict.fromkeys(table.robot_ids, 0.0)
    for rid, parts in stages:
        risk[rid] += prob * sum(c.risk for c in parts)
        energy[rid] += prob * sum(c.energy_pct for c in parts)
        prob *= math.prod(c.success_prob for c in parts)
    completed_r = {rid: sum(c.risk for c in per_robot.get(rid, ())) for rid in table.robot_ids}
    completed_e = {rid: sum(c.energy_pct for c in per_robot.get(rid, ()))
                   for rid in table.robot_ids}
    return {"risk": risk, "energy_pct": energy, "p_done": prob,
            "completed_risk": completed_r, "completed_energy_pct": completed_e}


def synthesise_compositional(
    table: AbstractionTable,
    select: str = "min-risk",
    *,
    battery_resolution_pct: float = 1.0,
    max_nodes: int = DEFAULT_MAX_NODES,
    exact_check: bool | None = None,
    strict: bool = False,
) -> CompositionalResult:
    """Synthesise ``table`` compositionally (module doc): search, per-robot Storm checks,
    composition, the team re-check; the result reads like ``synthesise``'s.

    Args:
        table: the abstraction table.
        select: ``min-risk`` or ``paper-min-risk``.
        battery_resolution_pct: the battery counters' unit (%).
        max_nodes: the branch and bound's node limit (beyond it: the best found, and its gap).
        exact_check: re-check the chosen allocation's team model in exact arithmetic; default
            when it has at most 2,000 states.
        strict: raise InfeasibleError instead of returning an infeasible result.

    Raises:
        ValueError: a selection rule this method does not implement.
        RecheckError: Storm's values and the composed ones disagree.
    """
    rule = str(select)
    if rule not in (SelectionRule.MIN_RISK, SelectionRule.PAPER_MIN_RISK):
        raise ValueError(
            f"the compositional method selects by 'min-risk' or 'paper-min-risk', not {rule!r}; "
            "for 'min-energy' or 'balanced' use --encoding allocation")
    from amarl_sim.synthesis import storm

    start = time.perf_counter()
    timings: dict[str, float] = {}
    triangle = triangle_violations(table)
    selection: dict[str, Any] = {"rule": rule, "method": COMPOSITIONAL}
    common = dict(battery_resolution_pct=battery_resolution_pct, max_nodes=max_nodes)
    found: AllocationSearch | None = None
    milp_options = dict(battery_resolution_pct=battery_resolution_pct)
    if rule == SelectionRule.MIN_RISK:
        t0 = time.perf_counter()
        fit = search_allocations(table, "fitting", **common)
        selection.update(searched=fit.nodes, exhaustive=fit.exhaustive, engine="branch and bound")
        if not fit.exhaustive:  # too large to finish: the mixed-integer programme
            by_milp = milp_allocations(table, "fitting", **milp_options)
            selection.update(milp_solves=by_milp.nodes, exhaustive=by_milp.exhaustive,
                             engine="milp")
            if by_milp.points is not None and (fit.objective is None
                                               or by_milp.objective <= fit.objective):
                fit = by_milp
        timings["search_fitting"] = time.perf_counter() - t0
        selection["gap"] = 0.0 if selection["exhaustive"] else fit.gap
        if fit.points is not None:
            found = fit
            selection.update(fallback=False, verified=1, on_front=False)
        else:
            selection["fallback"] = True
    t0 = time.perf_counter()
    if found is None:
        if selection.get("exhaustive") is False:  # a large table: the programme will decide
            common["max_nodes"] = max_nodes // 5
        exp = search_allocations(table, "expected", **common)
        selection.update(expected_searched=exp.nodes, expected_exhaustive=exp.exhaustive,
                         expected_engine="branch and bound")
        lower = exp.lower_bound
        if not exp.exhaustive:  # one solve: the time of a large one, not the loop's
            by_milp = milp_allocations(table, "expected", time_limit_s=MILP_EXPECTED_S,
                                       **milp_options)
            selection.update(expected_engine="branch and bound and milp")
            lower = max(lower, by_milp.lower_bound)
            if by_milp.points is not None and (exp.objective is None
                                               or by_milp.objective < exp.objective):
                exp = by_milp
            if by_milp.points is None and by_milp.exhaustive:
                lower = math.inf  # the programme proved there is none
        timings["search_expected"] = time.perf_counter() - t0
        if exp.points is not None:
            found = exp
            gap = 0.0 if selection["expected_exhaustive"] else max(0.0, exp.objective[0] - lower)
            selection["expected_gap"] = gap
            found = dataclasses.replace(exp, lower_bound=exp.objective[0] - gap,
                                        exhaustive=selection["expected_exhaustive"])
    infeasibility = None
    if found is None:
        infeasibility = _why_infeasible(table, battery_resolution_pct, max_nodes)
    robots: list[ShareCheck] = []
    allocation = selected = None
    model = None
    built_nr = (0, 0, 0)
    checks: dict[str, Any] = {}
    exact_values = None
    specs: tuple = ()
    t0 = time.perf_counter()
    if found is not None:
        for rid in table.robot_ids:
            if found.points[rid]:
                robots.append(_check_share(storm, table, rid, found.points[rid],
                                           battery_resolution_pct))
        composed = composed_values(table, found.points)
        for check in robots:  # the composition: sums of the robots' verified values
            _agree(f"{check.robot_id} completed risk (own model, composition)",
                   check.completed_risk, composed["completed_risk"][check.robot_id])
        model = write_model(table, Encoding.ALLOCATION, EncodingOptions(
            battery_resolution_pct=battery_resolution_pct, assignment=found.assignment))
        built = storm.build(model)
        built_nr = (built.nr_states, built.nr_transitions, built.nr_choices)
        specs = mission_properties(table, model, multi_objective=False)
        for s in specs:
            if s.name in ("C1", "end", "C2", "C3"):
                checks[s.name] = storm.check(built, s.formula)
        if float(checks["C1"]) <= 0.0:
            raise storm.RecheckError(
                f"the team model restricted to {found.assignment} admits no run; its robots' "
                "own models did")
        selected = _front_point(storm, built, table, 0, 0.0, 1.0)
        ev = selected.evaluation
        for rid in table.robot_ids:
            _agree(f"{rid} expected risk (team model, composition)", ev.risk[rid],
                   composed["risk"][rid])
            _agree(f"{rid} expected energy (team model, composition)", ev.energy_pct[rid],
                   composed["energy_pct"][rid])
            _agree(f"{rid} completed risk (team model, composition)", ev.completed_risk[rid],
                   composed["completed_risk"][rid])
        _agree("P(done) (team model, product over robots)", ev.p_done,
               math.prod(c.p_done for c in robots))
        exact_check = built.nr_states <= 2_000 if exact_check is None else exact_check
        if exact_check:
            exact_built = storm.build(model, exact=True)
            values = storm.exact_policy_values(exact_built, built, selected.scheduler)
            exact_values = {f"selected.{k}": str(v) for k, v in values.items()}
        provenance = Provenance(
            world=table.world, world_hash=table.world_hash, fleet_hash=table.fleet_hash,
            encoding=COMPOSITIONAL, stormpy_version=storm.STORMPY_VERSION,
            properties=tuple(s.formula for s in specs) + (end_reward(selected.reward_model),),
            states=built.nr_states, transitions=built.nr_transitions, choices=built.nr_choices,
            reward_model=selected.reward_model, weight_energy=0.0, weight_risk=1.0,
            rechecked=True, exact=exact_values,
        )
        safe = selected.safe
        if not safe:
            raise storm.RecheckError(
                f"the allocation {found.assignment} the search chose breaks a limit on Storm's "
                "team model")
        allocation = _allocation(table, model, selected, rule, provenance, triangle, selection)
        allocation = _with_note(allocation, _composition_note(robots, found))
    timings["verify"] = time.perf_counter() - t0
    notes = _policy_notes(allocation, selected) if allocation else [
        "INFEASIBLE: " + (infeasibility.describe() if infeasibility else "")]
    if model is None:  # nothing chosen: the props file of the unrestricted team model's text
        model = PrismModel(COMPOSITIONAL, "// no allocation was chosen: nothing to verify\n", {},
                           table.robot_ids)
        props_text = "\n".join(f"// {n}" for n in notes) + "\n"
    else:
        props_text = write_properties(table, model, specs,
                                      {k: f"{float(v):.10g}" for k, v in checks.items()}, notes)
    timings["total"] = time.perf_counter() - start
    result = CompositionalResult(
        table=table, encoding=COMPOSITIONAL, rule=rule, model=model, props_text=props_text,
        properties=tuple(specs), checks=checks, front=(), selected=selected,
        allocation=allocation, infeasibility=infeasibility, triangle=triangle,
        states=built_nr[0], transitions=built_nr[1], choices=built_nr[2], timings=timings,
        exact=exact_values, robots=tuple(robots),
        search={k: v for k, v in selection.items() if k != "rule"},
    )
    if strict and allocation is None:
        raise InfeasibleError(infeasibility or Infeasibility(("infeasible",)), result)
    return result


def _with_note(allocation: Any, note: str) -> Any:
    return dataclasses.replace(allocation, notes=(*allocation.notes, note))


def _composition_note(robots: Sequence[ShareCheck], found: AllocationSearch) -> str:
    states = ", ".join(f"{c.robot_id} {c.states}" for c in robots)
    how = ("exhaustive: optimal" if found.exhaustive else
           f"stopped: within {found.gap:.4g} of the least expected team risk")
    return (f"compositional: each robot's share verified on its own model (states: {states}); "
            f"the team's completed values are their sums, its P(done) their product; "
            f"the search {how}")


def _why_infeasible(table: AbstractionTable, resolution: float, max_nodes: int) -> Infeasibility:
    """The reasons no allocation was chosen, and the best values without the limits."""
    unserved = [p for p in table.points if not any(table.serves(t, p) for t in table.robot_types)]
    if unserved:
        return Infeasibility((f"no robot type of the fleet serves {', '.join(unserved)}",))
    within = search_allocations(table, "expected", battery_resolution_pct=resolution,
                                within_bound=False, max_nodes=max_nodes)
    if within.points is None:
        relaxed = search_allocations(table, "expected", battery_resolution_pct=resolution,
                                     within_bound=False, enforce_battery=False,
                                     max_nodes=max_nodes)
        reasons = [f"no allocation keeps every robot's battery at or above "
                   f"{prism_number(table.min_battery_pct)} % (routes, counters in units of "
                   f"{prism_number(resolution)} %)"
                   + ("" if within.exhaustive else f"; the search stopped at {max_nodes:,} nodes")]
        best = relaxed.objective[0] if relaxed.objective else None
        if best is not None and best > table.max_risk + _TOL:
            reasons.append(f"even without the battery limit the least team risk {best:.6g} "
                           f"exceeds the bound {table.max_risk:g}")
        return Infeasibility(tuple(reasons), best_risk=best)
    return Infeasibility(
        ("no allocation within the batteries keeps the team risk within the bound "
         + ("" if within.exhaustive else f"(the search stopped at {max_nodes:,} nodes)"),
         f"the least expected team risk {within.objective[0]:.6g} exceeds the bound "
         f"{table.max_risk:g}"),
        best_risk=within.objective[0],
    )

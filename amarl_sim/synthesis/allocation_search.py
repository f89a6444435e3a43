"""The search over allocations by branch and bound: point by point, as the allocation encoding
decides them, with the encoding's battery guard. Pure: no engines (scipy for a matching bound).

Used by :mod:`amarl_sim.synthesis.compositional` (its step 1, docs/scale.md). The bound on the
team risk is exact for the charges made and a floor for the rest: the points still to come
matched to distinct predecessors (plain and with Lagrangian multipliers on the batteries left)
and each open route's cheapest closing. :func:`composed_values` gives an allocation's values in
the team model's semantics from the robots' charges.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np

from amarl_sim.abstraction.table import DEPOT, AbstractionTable
from amarl_sim.synthesis.bounds import (
    RouteCharge,
    close_charge,
    exact_decimal,
    first_charge,
    next_charge,
)
from amarl_sim.synthesis.candidates import MAX_EXACT_STATES, _Envelopes, _visit_floors
from amarl_sim.synthesis.prism.common import counter_units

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
        nodes: search nodes visited (the mixed-integer programme: its solves).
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

    def assign(r: int, k: int, p: str, closes: bool, cost: tuple) -> tuple:
        """Give stage ``k``'s point ``p`` to robot ``r`` (closing its route or not) at
        ``cost`` (risk, energy, success, battery units); what it was before, for
        :func:`restore`."""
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
        return old

    def restore(r: int, old: tuple) -> None:
        (first[r], last[r], closed[r], units[r], c_risk[r], c_energy[r],
         f_risk[r], f_energy[r]) = old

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
            old = assign(r, k, p, closes, cost)
            done = sum(c_risk)
            rest_lb = future(k) if not (closes and to_come == 0) else 0.0
            if rest_lb == math.inf:
                restore(r, old)
                continue
            if expected:
                child_lb = e_risk + prob * cost[0] + prob * cost[2] * prob_rest[k + 1] * rest_lb
                ok = not within_bound or done + rest_lb <= bound + _TOL
            else:
                child_lb = done + rest_lb
                ok = child_lb <= bound + _TOL  # the envelope is at least the route
            restore(r, old)
            if ok:
                scored.append((child_lb, r, closes, cost))
        scored.sort(key=lambda s: s[0])
        for child_lb, r, closes, cost in scored:
            if best[0] is not None and child_lb > best[0][0] + _AGREE * max(1.0, best[0][0]):
                continue
            if stopped:
                open_bound = min(open_bound, child_lb)
                continue
            old = assign(r, k, p, closes, cost)
            shares[r].append(p)
            visit(k + 1, prob * cost[2], e_risk + prob * cost[0], e_energy + prob * cost[1],
                  child_lb)
            shares[r].pop()
            restore(r, old)

    visit(0, 1.0, 0.0, 0.0, 0.0)
    objective, found = best
    if stopped:
        lower = min(open_bound, objective[0] if objective else math.inf)
    else:
        lower = objective[0] if objective else math.inf
    return AllocationSearch(found, objective, nodes, not stopped, lower, mode)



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



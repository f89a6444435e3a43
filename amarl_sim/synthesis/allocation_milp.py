"""The allocation of least completed team risk as a mixed-integer programme (scipy's HiGHS), for
tables too large for the branch and bound of :mod:`amarl_sim.synthesis.allocation_search`.
Pure: no engines.

:class:`AllocationProgramme` builds a table's programme once; the fitting search (cut and
solved again) and the fallback's expected search both solve it. Before any cut the two solve
the very same programme, so a first solve that ran to its end (optimal, or proven infeasible)
is kept and the expected search reads it instead of solving the programme again: HiGHS is
deterministic, and a solve that ended before its time limit is the one a longer limit gives
(``tests/test_compositional.py`` holds the kept solve to a fresh one on random tables).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from amarl_sim.abstraction.table import AbstractionTable
from amarl_sim.synthesis.allocation_search import (
    _TOL,
    AllocationSearch,
    _Charges,
    _floors,
    composed_values,
)
from amarl_sim.synthesis.bounds import exact_decimal
from amarl_sim.synthesis.candidates import MAX_EXACT_STATES, _Envelopes

#: Most MILP solves of the fitting search (each a cut of shares whose envelope does not fit),
#: and the seconds they may take in all (HiGHS' time limit: where it binds, the outcome
#: depends on the machine's speed; the search then says it stopped).
MAX_MILP_SOLVES = 20
MILP_FITTING_S = 12.0
#: Seconds of the fallback's single solve (8 robots x 32 points: under 10 s, 2-core machine).
MILP_EXPECTED_S = 120.0

#: HiGHS' presolve: off. On these programmes it removes a few per cent of the columns and costs
#: most of the solve (6 robots x 24 points: 1.4 s of CPU without it, 14.9 s with it, the same
#: solution; docs/scale.md).
MILP_PRESOLVE = False

# scipy.optimize.milp's status: solved to optimality, and proven infeasible.
_OPTIMAL, _INFEASIBLE = 0, 2


class AllocationProgramme:
    """A table's mixed-integer programme (:func:`milp_allocations`' doc), built once for both
    searches; the first solve, before any cut, is kept when it ran to its end.

    Args:
        table: the mission.
        battery_resolution_pct: the battery counters' unit (%), as in the encodings.
        max_exact_states: the envelopes' exactness limit (``candidates.MAX_EXACT_STATES``).
        presolve: run HiGHS' presolve (:data:`MILP_PRESOLVE`).
    """

    def __init__(self, table: AbstractionTable, *, battery_resolution_pct: float = 1.0,
                 max_exact_states: int = MAX_EXACT_STATES, presolve: bool = MILP_PRESOLVE
                 ) -> None:
        from scipy.sparse import lil_matrix

        self.table = table
        self.max_exact_states = max_exact_states
        self.resolution_pct = battery_resolution_pct
        self.presolve = presolve
        resolution = exact_decimal(battery_resolution_pct)
        budget_units = math.floor(exact_decimal(table.battery_budget_pct) / resolution)
        charges = self.charges = _Charges(table, resolution)
        points, robots = table.points, list(table.robots)
        n_points, n_robots = len(points), len(robots)
        index = self.index = {p: i for i, p in enumerate(points)}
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
        self.cols = cols
        n = len(cols)
        # the columns by which robot r enters point j: a next step into j, or a route first at j
        self.entering: dict[tuple[int, str], list[int]] = {}
        for v, c in enumerate(cols):
            into = c[3] if c[0] == "next" else c[2]
            self.entering.setdefault((c[1], into), []).append(v)
        same_type = [(r, q) for r in range(n_robots) for q in range(r + 1, n_robots)
                     if robots[r][1] == robots[q][1]
                     and all(robots[m][1] != robots[r][1] for m in range(r + 1, q))]
        base_rows = n_points + n_robots * n_points + 2 * n_robots + 2 * len(same_type) + 1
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
        self.matrix = matrix.tocsr()
        self.lo, self.hi = lo, hi
        self.weights = risk + 1e-9 * np.array([c[5] for c in cols])
        self._uncut: Any = None  # the first solve before any cut, when it ran to its end

    def _solve(self, rows: list[tuple[dict[int, float], float, float]], time_limit_s: float
               ) -> Any:
        """One HiGHS solve of the programme with the cuts ``rows`` added."""
        from scipy.optimize import Bounds, LinearConstraint, milp
        from scipy.sparse import lil_matrix, vstack

        if not rows and self._uncut is not None:
            return self._uncut
        n = len(self.cols)
        extra = lil_matrix((len(rows), n))
        elo, ehi = np.zeros(len(rows)), np.zeros(len(rows))
        for i, (coef, low, high) in enumerate(rows):
            for v, w in coef.items():
                extra[i, v] = w
            elo[i], ehi[i] = low, high
        full = vstack([self.matrix, extra.tocsr()]) if rows else self.matrix
        out = milp(self.weights, constraints=LinearConstraint(
                       full, np.concatenate([self.lo, elo]), np.concatenate([self.hi, ehi])),
                   integrality=np.ones(n), bounds=Bounds(0, 1),
                   options={"time_limit": time_limit_s, "mip_rel_gap": 1e-7,
                            "presolve": self.presolve})
        if not rows and out.status in (_OPTIMAL, _INFEASIBLE):
            self._uncut = out
        return out

    def search(self, mode: str = "fitting", *, max_solves: int = MAX_MILP_SOLVES,
               time_limit_s: float = MILP_FITTING_S) -> AllocationSearch:
        """The fitting or the expected search on this programme (:func:`milp_allocations`)."""
        if mode not in ("fitting", "expected"):
            raise ValueError(f"unknown search mode {mode!r}; choose 'fitting' or 'expected'")
        table, cols, index = self.table, self.cols, self.index
        robots = list(table.robots)
        n_points, n_robots = len(table.points), len(robots)
        rows: list[tuple[dict[int, float], float, float]] = []
        env = _Envelopes(table, self.max_exact_states) if mode == "fitting" else None
        solves = 0
        budget = table.battery_budget_pct
        deadline = time.perf_counter() + time_limit_s
        while True:
            out = self._solve(rows, max(1.0, deadline - time.perf_counter()))
            solves += 1
            if out.x is None:
                proven = out.status == _INFEASIBLE  # no allocation is left
                return AllocationSearch(None, None, solves, proven,
                                        math.inf if proven else 0.0, mode)
            chosen = [cols[v] for v in range(len(cols)) if out.x[v] > 0.5]
            shares = {r: sorted({c[3] if c[0] == "next" else c[2] for c in chosen if c[1] == r},
                                key=index.get) for r in range(n_robots)}
            found = {robots[r][0]: tuple(shares[r]) for r in range(n_robots)}
            completed = (sum(c[4] for c in chosen), sum(c[5] for c in chosen))
            optimal = out.status == _OPTIMAL
            if mode == "expected":
                composed = composed_values(table, found)
                objective = (sum(composed["risk"].values()),
                             sum(composed["energy_pct"].values()))
                q = _floors(table, self.charges)[1][0]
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
                            for v in self.entering.get((r, j), ()):
                                coef[v] = 1.0 if j in share else -1.0
                        rows.append((coef, -np.inf, len(share) - 1))
            if not cuts:  # the team's envelope: this allocation, exactly
                coef = {}
                for r in range(n_robots):
                    for j in shares[r]:
                        coef.update(dict.fromkeys(self.entering.get((r, j), ()), 1.0))
                rows.append((coef, -np.inf, n_points - 1))


def milp_allocations(
    table: AbstractionTable,
    mode: str = "fitting",
    *,
    battery_resolution_pct: float = 1.0,
    max_solves: int = MAX_MILP_SOLVES,
    time_limit_s: float = MILP_FITTING_S,
    max_exact_states: int = MAX_EXACT_STATES,
    programme: AllocationProgramme | None = None,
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

    ``programme``: the table's :class:`AllocationProgramme` (built here when None), so that a
    later search on it reads an earlier one's uncut solve instead of solving it again.

    Raises:
        ValueError: an unknown mode, or a programme built for another table or resolution.
    """
    if programme is None:
        programme = AllocationProgramme(table, battery_resolution_pct=battery_resolution_pct,
                                        max_exact_states=max_exact_states)
    elif programme.table is not table or programme.resolution_pct != battery_resolution_pct:
        raise ValueError("milp_allocations: the programme was built for another table or "
                         "battery resolution; build one per table (AllocationProgramme)")
    return programme.search(mode, max_solves=max_solves, time_limit_s=time_limit_s)

"""The most a masked robot can spend: the worst route the AMARL action mask allows.

Under AMARL (:mod:`amarl_sim.env`) a robot may make the visits of its allocation, point ``p`` at
most ``visits[p]`` times, in any order. It goes back to the depot before its share is done only
when it must: when no point of its share is open from where it is (each one either is the
point it stands on, or may be reserved by another robot: a point another robot also has visits
at). The dock does not charge a battery, so such a return only
adds cost; the mask leaves the learner the order of its visits, which is what it learns.
(Waiting in the dock costs nothing: it is shielded and the dock powers the robot.) The verified
route is one of these routes; a learner that explores may take any other. :func:`envelope` is
the maximum, over all of them, of the robot's risk and, separately, of its energy, the
abstraction table's leg and inspection costs summed along the route with every leg completed
(not an expectation over failures: an upper bound where a leg may fail): a dynamic programme over
(location, visits left), exact for the table. The mask does not read the table: it offers
every point of the share with visits left, so a leg between two of the robot's points that the
table lacks (the team calibration drops a leg that never completed) is a move the learner may
make with no cost to bound it by. :func:`envelope` then raises :class:`MissingLegError`, and
selection treats the share as not fitting; the shield, which does read the table, refuses such a
move (its cost is infinite in :class:`RouteCosts`). On a conservative table (every cost an upper bound,
``AbstractionTable.basis``) the envelope is the most any allowed route can cost in those bounds:
when the team's risk envelope is within the map's bound and every robot's energy envelope within
its battery, the statement holds whatever the learner does, not only on the verified route.

Pure: no engine imports.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from amarl_sim.abstraction.table import DEPOT, AbstractionTable


@dataclass(frozen=True)
class Envelope:
    """The worst costs (table values, every leg completed) of one robot's masked routes.

    Args:
        robot_id: the robot.
        risk: the largest risk of a route the mask allows (its legs and inspections summed).
        risk_route: a route that reaches it, depot to depot.
        energy_pct: the largest energy (% of the battery) of a route the mask allows.
        energy_route: a route that reaches it.
        exact: whether both are the worst routes' values; False for a share too large for the
            exact programme (:data:`MAX_ROUTE_STATES`): then ``risk`` and ``energy_pct`` are
            upper bounds and the routes are empty.
    """

    robot_id: str
    risk: float
    risk_route: tuple[str, ...]
    energy_pct: float
    energy_route: tuple[str, ...]
    exact: bool = True


#: The most (location, visits left) states a :class:`RouteCosts` solves exactly: (k + 1) times
#: the product of (visits + 1) over its k points. Ten points at V = 3 are 11,534,336 states,
#: solved in 1.3 s with 199 MB of arrays on the project's 2-core machine (589,824 at eight
#: points: 0.08 s); eleven are 50 million, over it. Above it the costs are bounded instead
#: (:attr:`RouteCosts.exact`), and the bound can be far off: 0.616 against the exact 0.257 for
#: the ten-point share (benchmarks/results/synthesis_scaling.md, "The route programme").
MAX_ROUTE_STATES = 12_000_000


class RouteCosts:
    """Extreme costs of finishing a robot's visits: a dynamic programme over (location, visits
    left), every order and every return to the depot the mask allows.

    The programme is solved for every state at once, in numpy, layer by layer of the visits left
    (a state's value needs only states with one visit fewer, and the depot's of its own layer):
    1.3 s for 11.5 million states, where the same recursion in Python took tens of seconds for
    a few million. Its
    arithmetic is the recursion's, in the same order, and ties between two routes of equal cost
    go as a comparison of ``(cost, route)`` tuples would (to the greater, or for ``min`` the
    lesser, name of the next place), so values and routes are those of the recursion, bit for bit.

    Where the states are more than ``max_states`` the costs are bounded instead
    (:attr:`exact` is False; routes are empty): from above for ``max``, every visit entering its
    point by its dearest leg, inspecting and going home (no route the mask allows costs more); from
    below for ``min``, every visit by its cheapest leg plus the cheapest way home.

    Args:
        table: the abstraction table.
        robot_id: the robot.
        visits: the most visits it may make at each point (its share).
        quantity: ``risk`` or ``energy_pct``.
        pick: ``max`` (the worst route) or ``min`` (the cheapest).
        shared: those of ``visits`` that another robot also has visits at: one may be reserved
            when the robot decides, so it does not keep the robot from going home.
        max_states: the most states solved exactly (default :data:`MAX_ROUTE_STATES`).

    Raises:
        MissingLegError: the table lacks a depot leg of one of the points.
    """

    def __init__(
        self,
        table: AbstractionTable,
        robot_id: str,
        visits: Mapping[str, int],
        quantity: str,
        pick: Callable[..., Any],
        shared: Iterable[str] = (),
        max_states: int | None = None,
    ) -> None:
        if pick not in (max, min):
            raise ValueError(f"pick must be max or min, got {pick!r}")
        self.points = tuple(sorted(visits))
        self._quota = np.array([max(0, int(visits[p])) for p in self.points], dtype=np.int64)
        self._maximise = pick is max
        shared = frozenset(shared)
        rtype = table.robot_type(robot_id)
        for p in self.points:  # the depot legs must be there: a point is served with both
            table.leg(robot_id, DEPOT, p)
            table.leg(robot_id, p, DEPOT)
        places = (DEPOT, *self.points)
        # A missing leg between two points is a move the type cannot make: NaN, left out.
        self._legs = np.array([[
            getattr(table.legs[(rtype, a, b)], quantity)
            if a != b and (rtype, a, b) in table.legs else np.nan
            for b in places] for a in places])
        self._dwell = np.array([getattr(table.dwell_cost(robot_id, p), quantity)
                                for p in self.points])
        self._stay_out = np.array([p not in shared for p in self.points], dtype=bool)
        k = len(self.points)
        self.states = (k + 1) * int(np.prod(self._quota + 1))
        self.exact = self.states <= (MAX_ROUTE_STATES if max_states is None else max_states)
        self._stride = np.cumprod(np.r_[1, self._quota[:-1] + 1]).astype(np.int64)
        self._value: np.ndarray | None = None
        self._choice: np.ndarray | None = None

    def left_key(self, visits_left: Mapping[str, int]) -> tuple[int, ...]:
        return tuple(max(0, int(visits_left.get(p, 0))) for p in self.points)

    def best(self, loc: str, left: tuple[int, ...]) -> tuple[float, tuple[str, ...]]:
        """The picked cost from ``loc`` with ``left`` visits (in ``points`` order) to make, and
        a route that reaches it (after ``loc``, ending in the depot; empty where not
        :attr:`exact`)."""
        if any(n > q for n, q in zip(left, self._quota, strict=True)):
            raise ValueError(f"visits left {left} exceed the share {tuple(self._quota)}")
        where = 0 if loc == DEPOT else 1 + self.points.index(loc)
        if not self.exact:
            return self._bound(where, np.array(left, dtype=np.int64)), ()
        if self._value is None:
            self._solve()
        code = int(np.dot(left, self._stride)) if left else 0
        total = float(self._value[where, code])
        route: list[str] = []
        while code or where:
            nxt = int(self._choice[where, code])
            if nxt < 0:  # nothing left: home
                route.append(DEPOT)
                break
            if nxt == len(self.points):  # back to the dock, visits still left
                route.append(DEPOT)
                where = 0
                continue
            route.append(self.points[nxt])
            where, code = 1 + nxt, code - int(self._stride[nxt])
        return total, tuple(route)

    def leg(self, origin: str, target: str) -> float:
        """The leg's cost plus the inspection at ``target`` (none at the depot or staying);
        infinite for a move the table lacks."""
        if origin == target:
            return 0.0
        places = (DEPOT, *self.points)
        cost = self._legs[places.index(origin), places.index(target)]
        if np.isnan(cost):
            return math.inf
        return float(cost) + (float(self._dwell[places.index(target) - 1]) if target != DEPOT else 0.0)

    def _bound(self, where: int, left: np.ndarray) -> float:
        legs = self._legs
        into = legs[:, 1:]  # (place, point): every leg into each point
        home = legs[1:, 0]
        from_here = float(legs[where, 0]) if where else 0.0  # the way home from ``loc``
        if self._maximise:  # every visit by its dearest way in, and perhaps home after it
            return from_here + float(np.dot(left, np.nanmax(into, axis=0) + self._dwell + home))
        if not left.any():
            return from_here
        # Every visit by its cheapest way in; the route ends with a leg home from a point it
        # visits.
        return float(np.dot(left, np.nanmin(into, axis=0) + self._dwell) + home[left > 0].min())

    def _solve(self) -> None:
        k, quota, stride = len(self.points), self._quota, self._stride
        n = int(np.prod(quota + 1))
        codes = np.arange(n, dtype=np.int64)
        digits = ((codes[:, None] // stride[None, :]) % (quota + 1)[None, :]).astype(np.int8)
        layer = digits.sum(axis=1)
        order = np.argsort(layer, kind="stable")
        edges = np.searchsorted(layer[order], np.arange(int(layer.max(initial=0)) + 2))
        step = self._legs[:, 1:] + self._dwell[None, :]  # leg into each point, then its inspection
        can = ~np.isnan(step)
        home = self._legs[1:, 0]
        worse = -math.inf if self._maximise else math.inf
        # Ties go as Python's max / min over (cost, route) would: to the greater / lesser name of
        # the next place. Points are sorted by name; the depot sits among them at ``dock``.
        dock = sum(p < DEPOT for p in self.points)
        value = np.full((k + 1, n), worse)
        choice = np.full((k + 1, n), -1, dtype=np.int16)
        value[0, 0] = 0.0
        value[1:, 0] = home
        for s in range(1, len(edges) - 1):
            c = order[edges[s] : edges[s + 1]]
            best = np.full((k + 1, c.size), worse)
            pick = np.full((k + 1, c.size), -1, dtype=np.int16)
            out = np.zeros((k + 1, c.size), dtype=bool)  # a point of its own is open: no dock
            for i in range(k):
                valid = can[:, i, None] & (digits[c, i] > 0)[None, :]
                if not valid.any():
                    continue
                v = step[:, i, None] + value[1 + i, c - stride[i]][None, :]
                # Points in name order: a later one wins a tie under max, loses it under min.
                better = valid & ((v >= best) if self._maximise else (v < best))
                best = np.where(better, v, best)
                pick = np.where(better, i, pick)
                if self._stay_out[i]:
                    out |= valid
            value[0, c], choice[0, c] = best[0], pick[0]
            via = home[:, None] + best[0][None, :]  # from a point: home, then on from the dock
            rows = best[1:]
            tie_to_dock = (pick[1:] < dock) if self._maximise else (pick[1:] >= dock)
            if self._maximise:
                better = (via > rows) | ((via == rows) & tie_to_dock)
            else:
                better = (via < rows) | ((via == rows) & tie_to_dock)
            better &= ~out[1:]
            value[1:, c] = np.where(better, via, rows)
            choice[1:, c] = np.where(better, k, pick[1:])
        self._value, self._choice = value, choice


def missing_move(
    table: AbstractionTable, rtype: str, points: Iterable[str]
) -> tuple[str, str] | None:
    """A move between two of ``points`` that the table lacks for ``rtype``, or None. The mask
    offers every such move (module doc), so a share with one has no envelope."""
    points = sorted(points)
    for a in points:
        for b in points:
            if a != b and (rtype, a, b) not in table.legs:
                return a, b
    return None


def _extreme(
    table: AbstractionTable, robot_id: str, visits: Mapping[str, int], quantity: str, pick,
    shared: Iterable[str],
) -> tuple[float, tuple[str, ...], bool]:
    share = {p: n for p, n in visits.items() if n > 0}
    lacking = missing_move(table, table.robot_type(robot_id), share)
    if lacking is not None:
        table.leg(robot_id, *lacking)  # raises MissingLegError, naming it
    costs = RouteCosts(table, robot_id, share, quantity, pick, shared=shared)
    total, route = costs.best(DEPOT, costs.left_key(share))
    return total, ((DEPOT, *route) if costs.exact else ()), costs.exact


def envelope(
    table: AbstractionTable, robot_id: str, visits: Mapping[str, int], shared: Iterable[str] = ()
) -> Envelope:
    """The worst risk and energy (every leg completed) of the routes the mask allows ``robot_id``.

    Args:
        table: the abstraction table.
        robot_id: the robot.
        visits: its share: point -> the visits it may make there.
        shared: the points of its share that another robot also has visits at.

    Raises:
        MissingLegError: the table lacks a leg the mask allows (between two of its points).
    """
    shared = frozenset(shared)
    risk, risk_route, exact = _extreme(table, robot_id, visits, "risk", max, shared)
    energy, energy_route, _ = _extreme(table, robot_id, visits, "energy_pct", max, shared)
    return Envelope(robot_id, risk, risk_route, energy, energy_route, exact)

"""The most a masked robot can spend: the worst route the AMARL action mask allows.

Under AMARL (:mod:`amarl_sim.env`) a robot may make the visits of its allocation, point ``p`` at
most ``visits[p]`` times, in any order. It goes back to the depot before its share is done only
when it must: when no point of its share is open from where it is (each one either needs a leg
the table lacks, or is the point it stands on, or may be reserved by another robot: a point
another robot also has visits at). The dock does not charge a battery, so such a return only
adds cost; the mask leaves the learner the order of its visits, which is what it learns.
(Waiting in the dock costs nothing: it is shielded and the dock powers the robot.) The verified
route is one of these routes; a learner that explores may take any other. :func:`envelope` is
the maximum, over all of them, of the robot's expected risk and, separately, of its expected
energy, from the abstraction table's leg and inspection costs: a dynamic programme over
(location, visits left), exact for the table. A leg the table lacks is a move the robot cannot
make (it goes through the depot instead). On a conservative table (every cost an upper bound,
``AbstractionTable.basis``) the envelope is the most any allowed route can cost in those bounds:
when the team's risk envelope is within the map's bound and every robot's energy envelope within
its battery, the statement holds whatever the learner does, not only on the verified route.

Pure: no engine imports.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

from amarl_sim.abstraction.table import DEPOT, AbstractionTable


@dataclass(frozen=True)
class Envelope:
    """The worst expected costs of one robot's masked routes.

    Args:
        robot_id: the robot.
        risk: the largest expected risk of a route the mask allows.
        risk_route: a route that reaches it, depot to depot.
        energy_pct: the largest expected energy (% of the battery) of a route the mask allows.
        energy_route: a route that reaches it.
    """

    robot_id: str
    risk: float
    risk_route: tuple[str, ...]
    energy_pct: float
    energy_route: tuple[str, ...]


class RouteCosts:
    """Extreme costs of finishing a robot's visits: a dynamic programme over (location, visits
    left), every order and every return to the depot the mask allows, memoised across queries.

    Args:
        table: the abstraction table.
        robot_id: the robot.
        points: the points it may visit.
        quantity: ``risk`` or ``energy_pct``.
        pick: ``max`` (the worst route) or ``min`` (the cheapest).
        shared: those of ``points`` that another robot also has visits at: one may be reserved
            when the robot decides, so it does not keep the robot from going home.
    """

    def __init__(
        self,
        table: AbstractionTable,
        robot_id: str,
        points: Iterable[str],
        quantity: str,
        pick: Callable[[list[tuple[float, tuple[str, ...]]]], tuple[float, tuple[str, ...]]],
        shared: Iterable[str] = (),
    ) -> None:
        self.points = tuple(sorted(points))
        self._shared = frozenset(shared)
        rtype = table.robot_type(robot_id)
        for p in self.points:  # the depot legs must be there: a point is served with both
            table.leg(robot_id, DEPOT, p)
            table.leg(robot_id, p, DEPOT)
        # A missing leg between two points is a move the type cannot make: it is left out.
        self._leg = {
            (a, b): getattr(table.legs[(rtype, a, b)], quantity)
            for a in (DEPOT, *self.points)
            for b in (DEPOT, *self.points)
            if a != b and (rtype, a, b) in table.legs
        }
        self._dwell = {p: getattr(table.dwell_cost(robot_id, p), quantity) for p in self.points}
        self._pick = pick
        self._memo: dict[tuple[str, tuple[int, ...]], tuple[float, tuple[str, ...]]] = {}

    def left_key(self, visits_left: Mapping[str, int]) -> tuple[int, ...]:
        return tuple(max(0, int(visits_left.get(p, 0))) for p in self.points)

    def best(self, loc: str, left: tuple[int, ...]) -> tuple[float, tuple[str, ...]]:
        """The picked cost from ``loc`` with ``left`` visits (in ``points`` order) to make, and
        a route that reaches it (after ``loc``, ending in the depot)."""
        key = (loc, left)
        if key in self._memo:
            return self._memo[key]
        if not any(left):
            out = (self._leg[(loc, DEPOT)], (DEPOT,)) if loc != DEPOT else (0.0, ())
        else:
            options = []
            must_stay_out = False  # some point of its own is open: the mask withholds the dock
            for i, p in enumerate(self.points):
                # Staying put is no visit (the mask forbids it); a missing leg is no move.
                if left[i] and p != loc and (loc, p) in self._leg:
                    must_stay_out = must_stay_out or p not in self._shared
                    rest = left[:i] + (left[i] - 1,) + left[i + 1 :]
                    cost, route = self.best(p, rest)
                    options.append((self._leg[(loc, p)] + self._dwell[p] + cost, (p, *route)))
            if loc != DEPOT and not must_stay_out:  # back to the dock, then on
                cost, route = self.best(DEPOT, left)
                options.append((self._leg[(loc, DEPOT)] + cost, (DEPOT, *route)))
            out = self._pick(options)
        self._memo[key] = out
        return out

    def leg(self, origin: str, target: str) -> float:
        """The leg's cost plus the inspection at ``target`` (none at the depot or staying);
        infinite for a move the table lacks."""
        if origin == target:
            return 0.0
        cost = self._leg.get((origin, target))
        if cost is None:
            return math.inf
        return cost + self._dwell.get(target, 0.0)


def _extreme(
    table: AbstractionTable, robot_id: str, visits: Mapping[str, int], quantity: str, pick,
    shared: Iterable[str],
) -> tuple[float, tuple[str, ...]]:  # fmt: skip
    points = [p for p, n in visits.items() if n > 0]
    costs = RouteCosts(table, robot_id, points, quantity, pick, shared=shared)
    total, route = costs.best(DEPOT, costs.left_key(visits))
    return total, (DEPOT, *route)


def envelope(
    table: AbstractionTable, robot_id: str, visits: Mapping[str, int], shared: Iterable[str] = ()
) -> Envelope:
    """The worst expected risk and energy of the routes the mask allows ``robot_id``.

    Args:
        table: the abstraction table.
        robot_id: the robot.
        visits: its share: point -> the visits it may make there.
        shared: the points of its share that another robot also has visits at.

    Raises:
        MissingLegError: the table lacks a leg the mask allows (between two of its points).
    """
    shared = frozenset(shared)
    risk, risk_route = _extreme(table, robot_id, visits, "risk", max, shared)
    energy, energy_route = _extreme(table, robot_id, visits, "energy_pct", max, shared)
    return Envelope(robot_id, risk, risk_route, energy, energy_route)

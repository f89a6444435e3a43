"""The most a masked robot can spend: the worst route the AMARL action mask allows.

Under AMARL (:mod:`amarl_sim.env`) a robot may make the visits of its allocation, point ``p`` at
most ``visits[p]`` times, in any order, and go back to the depot between any two of them (waiting
in the dock costs nothing: it is shielded and the dock powers the robot). The verified route is
one of these routes; a learner that explores may take any other. :func:`envelope` is the
maximum, over all of them, of the robot's expected risk and, separately, of its expected energy,
from the abstraction table's leg and inspection costs: a dynamic programme over (location,
visits left), exact for the table. When the team's risk envelope is within the map's bound, every
route the mask allows keeps the bound in expectation: the guarantee holds whatever the learner
does, not only on the verified route.

Pure: no engine imports.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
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


def _worst(
    table: AbstractionTable, robot_id: str, visits: Mapping[str, int], quantity: str
) -> tuple[float, tuple[str, ...]]:
    points = tuple(sorted(p for p, n in visits.items() if n > 0))

    def leg(a: str, b: str) -> float:
        return getattr(table.leg(robot_id, a, b), quantity)

    def dwell(p: str) -> float:
        return getattr(table.dwell_cost(robot_id, p), quantity)

    @functools.cache
    def best(loc: str, left: tuple[int, ...]) -> tuple[float, tuple[str, ...]]:
        if not any(left):
            return (leg(loc, DEPOT), (DEPOT,)) if loc != DEPOT else (0.0, ())
        options = []
        for i, p in enumerate(points):
            if left[i] and p != loc:  # staying put is no visit (the mask forbids it)
                rest = left[:i] + (left[i] - 1,) + left[i + 1 :]
                cost, route = best(p, rest)
                options.append((leg(loc, p) + dwell(p) + cost, (p, *route)))
        if loc != DEPOT:  # back to the dock, then on
            cost, route = best(DEPOT, left)
            options.append((leg(loc, DEPOT) + cost, (DEPOT, *route)))
        return max(options)

    total, route = best(DEPOT, tuple(visits[p] for p in points))
    return total, (DEPOT, *route)


def envelope(table: AbstractionTable, robot_id: str, visits: Mapping[str, int]) -> Envelope:
    """The worst expected risk and energy of the routes the mask allows ``robot_id``.

    Args:
        table: the abstraction table.
        robot_id: the robot.
        visits: its share: point -> the visits it may make there.

    Raises:
        MissingLegError: the table lacks a leg the mask allows (between two of its points).
    """
    risk, risk_route = _worst(table, robot_id, visits, "risk")
    energy, energy_route = _worst(table, robot_id, visits, "energy_pct")
    return Envelope(robot_id, risk, risk_route, energy, energy_route)

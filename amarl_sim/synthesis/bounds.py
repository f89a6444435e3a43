"""Route and sortie costs, and the triangle-inequality check. Pure: no engine imports.

*Routes* (the ``allocation`` encoding): a robot serving points ``a1 < ... < am`` (table order)
makes its V rounds cyclically, ``depot -> a1 -> ... -> am -> a1 -> ... -> am -> depot``; with one
point it alternates it with the depot. ``route_of`` lists that route, ``route_charges`` splits its
cost into the charges the encoding makes one at a time: the first point (``depot -> a1`` and the
V inspections of a1), each further point after the previous one (V times the leg between them
and V inspections), and the closing legs (``V-1`` times ``am -> a1`` and ``am -> depot``; one
point: ``V-1`` more ``depot -> a`` and V times ``a -> depot``).

*Sorties* (the ``sortie`` encoding): robot r serving point p is charged V round trips
(depot -> p, inspect, p -> depot). When every leg between points is no dearer than going
through the depot (``leg(q->p) <= leg(q->depot) + leg(depot->p)``, energy and risk; and no less
likely to succeed, ``P(q->p) >= P(q->depot) * P(depot->p)``), any route that visits r's points
in any order costs at most the sum of its sortie bounds. ``triangle_violations`` lists the legs
for which this fails; with any, the sortie values are not guaranteed bounds.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from decimal import Decimal
from fractions import Fraction
from math import prod

from amarl_sim.abstraction.table import DEPOT, AbstractionTable

# Float sums in a star-shaped table differ from the exact sums by rounding; ignore that much.
_REL_TOL = 1e-9


def exact_decimal(value: float | int) -> Fraction:
    """The number a table value stands for: its shortest decimal form, as a fraction.

    This is the number the PRISM writer prints, so Storm's exact engine sees the same value.
    """
    return Fraction(Decimal(repr(value)) if isinstance(value, float) else Decimal(value))


@dataclass(frozen=True)
class SortieCost:
    """Bound on the cost of one robot type making all V visits of one point as sorties.

    Args:
        robot_type: fleet type name.
        point: patrol point.
        energy_pct: ``V * (leg depot->p + inspection + leg p->depot)`` energy, % of battery.
        risk: the same sum for risk (fraction of the damage dose).
        success_prob: ``(P(depot->p) * P(p->depot)) ** V``.
        energy_exact: ``energy_pct`` in exact arithmetic over the table's decimals.
    """

    robot_type: str
    point: str
    energy_pct: float
    risk: float
    success_prob: float
    energy_exact: Fraction


def sortie_cost(table: AbstractionTable, robot_type: str, point: str) -> SortieCost:
    """Sortie bound of ``robot_type`` serving ``point`` (it must serve it)."""
    out = table.legs[(robot_type, DEPOT, point)]
    back = table.legs[(robot_type, point, DEPOT)]
    dwell = table.dwell[(robot_type, point)]
    v = table.visits
    return SortieCost(
        robot_type=robot_type,
        point=point,
        energy_pct=v * (out.energy_pct + dwell.energy_pct + back.energy_pct),
        risk=v * (out.risk + dwell.risk + back.risk),
        success_prob=(out.success_prob * back.success_prob) ** v,
        energy_exact=v
        * (
            exact_decimal(out.energy_pct)
            + exact_decimal(dwell.energy_pct)
            + exact_decimal(back.energy_pct)
        ),
    )


@dataclass(frozen=True)
class TriangleViolation:
    """A leg between two points that is worse than going through the depot.

    Args:
        robot_type: fleet type name.
        origin: point the leg starts at.
        target: point the leg ends at (may equal ``origin``: leave and come back).
        quantity: ``energy_pct``, ``risk`` or ``success_prob``.
        direct: the leg's value.
        via_depot: the value through the depot (sum, or product for ``success_prob``).
    """

    robot_type: str
    origin: str
    target: str
    quantity: str
    direct: float
    via_depot: float

    def describe(self) -> str:
        worse = "below" if self.quantity == "success_prob" else "above"
        return (
            f"{self.robot_type} {self.origin}->{self.target}: {self.quantity} {self.direct:g} "
            f"is {worse} the route through the depot ({self.via_depot:g})"
        )


def triangle_violations(table: AbstractionTable) -> tuple[TriangleViolation, ...]:
    """Legs between points that break the triangle inequality through the depot.

    Checked for energy and risk (direct must not exceed via-depot) and for success probability
    (direct must not fall below via-depot), within a relative tolerance of 1e-9.
    """
    found: list[TriangleViolation] = []
    for cost in table.iter_legs():
        rtype, q, p = cost.key
        if DEPOT in (q, p):
            continue
        to_depot = table.legs[(rtype, q, DEPOT)]
        from_depot = table.legs[(rtype, DEPOT, p)]
        for quantity in ("energy_pct", "risk"):
            direct = getattr(cost, quantity)
            via = getattr(to_depot, quantity) + getattr(from_depot, quantity)
            if direct > via + _REL_TOL * max(1.0, via):
                found.append(TriangleViolation(rtype, q, p, quantity, direct, via))
        via_p = to_depot.success_prob * from_depot.success_prob
        if cost.success_prob < via_p - _REL_TOL:
            found.append(TriangleViolation(rtype, q, p, "success_prob", cost.success_prob, via_p))
    return tuple(found)


# --------------------------------------------------------------------------- routes
Times = tuple[int, int]
"""How often a leg or inspection is made, as ``(a, b)`` meaning ``a * V + b`` times."""
ONCE: Times = (0, 1)
EVERY_ROUND: Times = (1, 0)
ALL_BUT_ONE_ROUND: Times = (1, -1)


def times_value(times: Times, visits: int) -> int:
    """Number of repetitions ``a * V + b``."""
    return times[0] * visits + times[1]


def times_text(times: Times) -> str:
    """PRISM factor for the repetitions: ``""`` (once), ``"V*"`` or ``"(V-1)*"``."""
    return {ONCE: "", EVERY_ROUND: "V*", ALL_BUT_ONE_ROUND: "(V-1)*"}[times]


@dataclass(frozen=True)
class RouteCharge:
    """One charge of the allocation (route) encoding: some legs and inspections, each repeated.

    Args:
        robot_type: fleet type name.
        kind: ``first`` (the first point), ``next`` (a point after the previous one) or
            ``close`` (the closing legs).
        legs: ``(origin, target, times)`` for every leg charged.
        inspections: ``(point, times)`` for every inspection charged.
        energy_pct: energy, % of a battery.
        risk: risk, fraction of the damage dose.
        success_prob: probability that every leg of it succeeds, ``prod P(leg) ** times``.
        energy_exact: ``energy_pct`` in exact arithmetic over the table's decimals.
    """

    robot_type: str
    kind: str
    legs: tuple[tuple[str, str, Times], ...]
    inspections: tuple[tuple[str, Times], ...]
    energy_pct: float
    risk: float
    success_prob: float
    energy_exact: Fraction


def _charge(
    table: AbstractionTable,
    robot_type: str,
    kind: str,
    legs: Sequence[tuple[str, str, Times]],
    inspections: Sequence[tuple[str, Times]],
) -> RouteCharge | None:
    """The charge, or None when one of its legs is missing from the table (impossible move)."""
    v = table.visits
    legs = tuple(leg for leg in legs if times_value(leg[2], v) > 0)
    inspections = tuple(i for i in inspections if times_value(i[1], v) > 0)
    if any((robot_type, o, t) not in table.legs for o, t, _ in legs):
        return None
    costs = [(table.legs[(robot_type, o, t)], times_value(n, v)) for o, t, n in legs]
    dwells = [(table.dwell[(robot_type, p)], times_value(n, v)) for p, n in inspections]
    parts = costs + dwells
    return RouteCharge(
        robot_type=robot_type,
        kind=kind,
        legs=legs,
        inspections=inspections,
        energy_pct=sum(n * c.energy_pct for c, n in parts),
        risk=sum(n * c.risk for c, n in parts),
        success_prob=prod(c.success_prob**n for c, n in costs),
        energy_exact=sum((n * exact_decimal(c.energy_pct) for c, n in parts), Fraction(0)),
    )


def first_charge(table: AbstractionTable, robot_type: str, point: str) -> RouteCharge:
    """``depot -> point`` once and its V inspections (the type must serve the point)."""
    charge = _charge(table, robot_type, "first", [(DEPOT, point, ONCE)], [(point, EVERY_ROUND)])
    if charge is None:  # the table's validation makes this unreachable for a served point
        raise ValueError(f"{robot_type} has no leg {DEPOT}->{point}: it does not serve {point}")
    return charge


def next_charge(
    table: AbstractionTable, robot_type: str, previous: str, point: str
) -> RouteCharge | None:
    """V times ``previous -> point`` and V inspections of it; None without that leg."""
    return _charge(
        table, robot_type, "next", [(previous, point, EVERY_ROUND)], [(point, EVERY_ROUND)]
    )


def close_charge(
    table: AbstractionTable, robot_type: str, first: str, last: str
) -> RouteCharge | None:
    """The closing legs of a route from ``first`` to ``last``; None if one is missing.

    Several points: ``V-1`` times ``last -> first`` (the rounds wrap around) and ``last ->
    depot``. One point (``first == last``): ``V-1`` more ``depot -> point`` and V times
    ``point -> depot``.
    """
    if first == last:
        legs = [(DEPOT, first, ALL_BUT_ONE_ROUND), (first, DEPOT, EVERY_ROUND)]
    else:
        legs = [(last, first, ALL_BUT_ONE_ROUND), (last, DEPOT, ONCE)]
    return _charge(table, robot_type, "close", legs, [])


def route_of(points: Sequence[str], visits: int) -> tuple[str, ...]:
    """The route of a robot serving ``points`` (give them in table order), depot to depot."""
    points = tuple(points)
    if not points:
        return (DEPOT,)
    if len(points) == 1:
        return (DEPOT,) + (points[0], DEPOT) * visits
    return (DEPOT,) + points * visits + (DEPOT,)


def route_charges(
    table: AbstractionTable, robot_type: str, points: Sequence[str]
) -> tuple[RouteCharge, ...] | None:
    """The charges of the route of ``points`` (table order), in the order they are made.

    None when the route needs a leg the table does not have.
    """
    if not points:
        return ()
    charges: list[RouteCharge | None] = [first_charge(table, robot_type, points[0])]
    for previous, point in zip(points, points[1:], strict=False):
        charges.append(next_charge(table, robot_type, previous, point))
    charges.append(close_charge(table, robot_type, points[0], points[-1]))
    if any(c is None for c in charges):
        return None
    return tuple(c for c in charges if c is not None)


#: Most partial allocations ``stranded_point`` keeps per point before it gives up (None).
STRANDED_MAX_STATES = 200_000


def stranded_point(
    table: AbstractionTable, max_states: int = STRANDED_MAX_STATES
) -> str | None:
    """The first point (table order) that no allocation can serve on routes in table order.

    Battery and risk aside: each robot's route must have every leg it needs in the table
    (``route_charges``), and the fleet has its robots, no more. The points are decided in table
    order, as the allocation encoding decides them, keeping every partial allocation (per type,
    the open routes' first and last points and how many robots are used); the first point at
    which none is left is the one the table's missing legs strand.

    Returns:
        That point; None when some allocation serves every point, or when more than
        ``max_states`` partial allocations would have to be kept (then nothing is known).
    """
    types = sorted({t for _, t in table.robots})
    fleet = {t: sum(1 for _, u in table.robots if u == t) for t in types}
    # a state: per type (in ``types`` order), (robots used, sorted open routes (first, last))
    start = tuple((0, ()) for _ in types)
    states: set[tuple[tuple[int, tuple[tuple[str, str], ...]], ...]] = {start}
    n_points = len(table.points)
    for i, point in enumerate(table.points):
        to_come = n_points - i - 1
        following: set[tuple[tuple[int, tuple[tuple[str, str], ...]], ...]] = set()
        for state in states:
            open_routes = sum(len(routes) for _, routes in state)
            for k, t in enumerate(types):
                if not table.serves(t, point):
                    continue
                used, routes = state[k]
                grown: list[tuple[int, tuple[tuple[str, str], ...], str]] = []
                if used < fleet[t]:  # a new route starts at the point
                    grown.append((used + 1, routes, point))
                for j, (first, last) in enumerate(routes):
                    if next_charge(table, t, last, point) is not None:
                        grown.append((used, routes[:j] + routes[j + 1:], first))
                for n_used, others, first in grown:
                    # every route left open must take one of the points to come
                    still_open = open_routes - (len(routes) - len(others))
                    if (close_charge(table, t, first, point) is not None  # its last point
                            and still_open <= to_come):
                        following.add(state[:k] + ((n_used, others),) + state[k + 1:])
                    if still_open + 1 <= to_come:  # its route stays open
                        kept = tuple(sorted((*others, (first, point))))
                        following.add(state[:k] + ((n_used, kept),) + state[k + 1:])
            if len(following) > max_states:
                return None
        if not following:
            return point
        states = following
    return None


def stranded_reason(table: AbstractionTable, point: str) -> str:
    """The verdict on a point ``stranded_point`` found: the legs missing up to it, named."""
    upto = table.points[: table.points.index(point) + 1]
    # routes go forward in table order; with V > 1 their rounds wrap from last to first
    missing = [
        f"{t} {a}->{b}"
        for t in sorted({t for _, t in table.robots})
        for i, a in enumerate(upto)
        for j, b in enumerate(upto)
        if (i < j or (i > j and table.visits > 1))
        and table.serves(t, a) and table.serves(t, b) and not table.has_leg(t, a, b)
    ]
    shown = ", ".join(missing[:8]) + (f" and {len(missing) - 8} more" if len(missing) > 8 else "")
    return (
        f"unreachable point {point}: no allocation of the fleet's {len(table.robots)} robots "
        f"serves {', '.join(upto)} on routes in table order with the table's legs, battery "
        f"and risk aside (missing legs: {shown or 'none'}; fix: add one of those legs, or a "
        "robot)"
    )

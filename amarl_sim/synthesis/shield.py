"""A hard runtime shield for AMARL: no option that could break a budget, always a way home.

The AMARL mask (:mod:`amarl_sim.env`) lets a robot make its allocated visits in any order (going
home early only when no point of its share is open); where the worst of those routes breaks a limit
(:mod:`amarl_sim.synthesis.envelope`), the mask alone guarantees nothing for an exploring
learner. The shield narrows the mask at every decision, per robot, on the conservative table the
allocation was verified on (every cost an upper bound, ``AbstractionTable.basis``):

* **What it has spent** is the larger of what the physics measured (dose, energy drawn) and the
  sum of the table's bounds of the options it has made. The second keeps the route the shield
  lets through a route whose bound-sum fits (the event the mission-level claim rests on,
  ``abstraction.team.holdout_check``); the first reacts at once when the plant costs more than
  the bounds.
* **A patrol point** ``t`` is admissible when, for risk and for energy, what it has spent plus
  the option's bound plus the larger of the cheapest way to finish its visits from ``t`` and the
  way home from ``t`` stays within its budget. So going home stays admissible after every
  admitted option whose cost keeps to its bound: the budgets reserve the way home.
* **The depot** (go home, or wait in the dock) is admissible when what it has spent plus the
  way home fits; when even that does not fit (the plant took more than its bounds), it is still
  offered, alone, and the decision says so (``Decision.forced``). Going home from a point is
  withheld only while it would mean giving up: some point is admissible and the visits left
  would no longer fit from the dock. It is offered again as soon as nothing else fits, so the
  way home is always there when it is needed (liveness, not safety: it always fits).
* A robot in the dock with visits left and no admissible point **cannot finish its share**
  (``Decision.stuck``): the environment retires it and, when no robot can make the visits left,
  ends the episode safe but incomplete (outcome ``stopped``).

The cheapest way to finish is exact up to ``envelope.MAX_ROUTE_STATES`` states of a robot's
share and a lower bound beyond: the way home stays reserved either way, so the shield stays
sound, and only its foresight (refusing a point from which the visits left cannot be finished)
is weaker.

Neither guard is ever dropped for the other: an option is admissible only if both fit. Budgets:
the map's bound split over the robots in proportion to their verified risks (so the budgets sum
to the bound and each robot's verified route's total fits its own), and each robot's own battery
down to the map's minimum. Reserving the way home can still refuse a step of the verified route:
where going home straight from one of its points costs more than the rest of the route, that
point is refused, and a shielded episode of the allocation stops short (:func:`refused_step`
finds such a step; the synthesis notes it).

Pure: no engine imports.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

from amarl_sim.abstraction.table import DEPOT, AbstractionTable
from amarl_sim.synthesis.envelope import RouteCosts

#: Floating-point slack on the budgets (sums of table values in another order).
_SLACK = 1e-9

QUANTITIES = ("risk", "energy_pct")


def split_budgets(verified_risk: Mapping[str, float], bound: float) -> dict[str, float]:
    """The bound shared in proportion to the robots' verified risks (equal shares if all 0)."""
    total = sum(verified_risk.values())
    if total <= 0.0:
        return {rid: bound / len(verified_risk) for rid in verified_risk}
    return {rid: bound * r / total for rid, r in verified_risk.items()}


@dataclass(frozen=True)
class Decision:
    """What the shield allows one robot at one decision.

    Args:
        allowed: the admissible targets (the depot among them unless going home would mean
            giving up while a point is admissible).
        stuck: the robot is in the dock with visits left and no point is admissible.
        forced: not even the way home fits the budgets (the plant took more than the bounds);
            the depot is offered alone.
        reason: why points were refused, for the records.
    """

    allowed: frozenset[str]
    stuck: bool = False
    forced: bool = False
    reason: str = ""


@dataclass
class Shield:
    """Per robot: its budgets and the cheapest-finish programmes over its allocated points.

    Args:
        table: the (conservative) abstraction table the allocation was verified on.
        quotas: robot -> point -> the visits it is allocated.
        budgets: robot -> its share of the risk bound.
        energy_budgets: robot -> the energy (% of its battery) it may use and still end at the
            map's battery minimum.
    """

    table: AbstractionTable
    quotas: Mapping[str, Mapping[str, int]]
    budgets: Mapping[str, float]
    energy_budgets: Mapping[str, float]
    _costs: dict[tuple[str, str], RouteCosts] = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        for rid, quota in self.quotas.items():
            shared = {
                p for other, q in self.quotas.items() if other != rid for p, n in q.items() if n
            }
            for quantity in QUANTITIES:
                self._costs[(rid, quantity)] = RouteCosts(
                    self.table, rid, quota, quantity, min, shared=shared
                )

    @classmethod
    def of_allocation(
        cls, table: AbstractionTable, quotas: Mapping[str, Mapping[str, int]],
        verified_risk: Mapping[str, float], max_risk: float, min_battery_pct: float,
    ) -> Shield:
        """The shield of an allocation as every run builds it: the bound split over the robots
        by their verified risks (``split_budgets``), each robot's own battery down to the
        map's minimum."""
        return cls(table, quotas, split_budgets(verified_risk, max_risk),
                   dict.fromkeys(quotas, 100.0 - min_battery_pct))

    def budget(self, rid: str, quantity: str) -> float:
        return self.budgets[rid] if quantity == "risk" else self.energy_budgets[rid]

    def option_bound(self, rid: str, origin: str, target: str) -> dict[str, float]:
        """The table's bound of one option (leg and, at a point, the inspection), per
        quantity; infinite for a move the table lacks, 0 for a wait in the dock."""
        if origin == target:
            return dict.fromkeys(QUANTITIES, 0.0)
        return {q: self._leg(rid, origin, target, q) for q in QUANTITIES}

    def _leg(self, rid: str, origin: str, target: str, quantity: str) -> float:
        costs = self._costs[(rid, quantity)]
        if origin in (DEPOT, *costs.points) and target in (DEPOT, *costs.points):
            return costs.leg(origin, target)
        return math.inf  # a move outside the robot's share

    def finish(
        self, rid: str, location: str, visits_left: Mapping[str, int], quantity: str
    ) -> float:
        """The least bound-sum to make ``visits_left`` from ``location`` and get home."""
        costs = self._costs[(rid, quantity)]
        return costs.best(location, costs.left_key(visits_left))[0]

    def decide(
        self, rid: str, location: str, visits_left: Mapping[str, int],
        spent: Mapping[str, float], candidates: Iterable[str],
    ) -> Decision:
        """The admissible targets among ``candidates`` (see the module docstring).

        The depot is among them unless going home would mean giving up (see the module
        docstring).

        Args:
            rid: the robot.
            location: where it is (the depot or a point).
            visits_left: its visits still to make, point -> count.
            spent: per quantity (``risk``, ``energy_pct``), what it has spent so far: the
                larger of the measured value and the bounds of the options it has made.
            candidates: the targets the mask offers (the depot among them).
        """
        allowed: set[str] = set()
        refused: list[str] = []
        for t in candidates:
            if t == DEPOT:
                continue
            left = dict(visits_left)
            left[t] = left.get(t, 0) - 1
            over = [
                q for q in QUANTITIES
                if spent[q] + self._leg(rid, location, t, q)
                + max(self.finish(rid, t, left, q), self._leg(rid, t, DEPOT, q))
                > self.budget(rid, q) + _SLACK
            ]
            if over:
                refused.append(
                    f"{t} ({' and '.join('risk' if q == 'risk' else 'battery' for q in over)})"
                )
            else:
                allowed.add(t)
        home = {q: self._leg(rid, location, DEPOT, q) for q in QUANTITIES}
        home_fits = location == DEPOT or all(
            spent[q] + home[q] <= self.budget(rid, q) + _SLACK for q in QUANTITIES
        )
        gives_up = (
            location != DEPOT
            and allowed
            and any(n > 0 for n in visits_left.values())
            and any(
                spent[q] + home[q] + self.finish(rid, DEPOT, visits_left, q)
                > self.budget(rid, q) + _SLACK
                for q in QUANTITIES
            )
        )
        if not gives_up:
            allowed.add(DEPOT)  # the way home, whenever it is not giving up
        stuck = (
            location == DEPOT and any(n > 0 for n in visits_left.values()) and allowed == {DEPOT}
        )
        reason = ("over budget: " + ", ".join(refused)) if refused else ""
        return Decision(frozenset(allowed), stuck=stuck, forced=not home_fits, reason=reason)

    def describe(self) -> dict[str, object]:
        """The budgets and each robot's least bound-sum to finish from the depot."""
        return {
            "budgets": dict(self.budgets),
            "energy_budgets_pct": dict(self.energy_budgets),
            "least_risk_from_depot": {
                rid: self.finish(rid, DEPOT, quota, "risk") for rid, quota in self.quotas.items()
            },
            "least_energy_pct_from_depot": {
                rid: self.finish(rid, DEPOT, quota, "energy_pct")
                for rid, quota in self.quotas.items()
            },
            "table_basis": self.table.basis,
        }


def refused_step(shield: Shield, rid: str, route: Iterable[str]) -> str | None:
    """The first step of ``route`` (depot to depot) the shield refuses ``rid`` when every option
    costs its table value, as ``"a->b"``; None when it admits the whole route."""
    places = list(route)
    left = dict(shield.quotas[rid])
    spent = dict.fromkeys(QUANTITIES, 0.0)
    for a, b in zip(places, places[1:], strict=False):
        if a == b:
            continue
        offered = [DEPOT, *(p for p, n in left.items() if n)]
        if b not in shield.decide(rid, a, left, spent, offered).allowed:
            return f"{a}->{b}"
        bound = shield.option_bound(rid, a, b)
        spent = {q: spent[q] + bound[q] for q in QUANTITIES}
        if b != DEPOT:
            left[b] = left.get(b, 0) - 1
    return None

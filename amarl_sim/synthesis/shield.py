"""A runtime shield for AMARL: keep every robot able to finish within its share of the bound.

The AMARL mask (:mod:`amarl_sim.env`) lets a robot make its allocated visits in any order, with
returns to the depot between them. Where the worst of those routes breaks the map's risk bound
(:mod:`amarl_sim.synthesis.envelope`; Map A's does), the mask alone guarantees nothing for an
exploring learner. The shield narrows the mask at every decision: an option is offered only if,
after it, the robot can still make its remaining visits and get home with its measured risk so
far plus the table's expected risk of the option and of the cheapest way to finish within its
budget. Checked again at every decision with the dose the physics measured, so traffic and
noise are accounted for as they happen.

Budgets split the map's bound in proportion to the robots' verified risks, so the budgets sum to
the bound and each robot's verified route fits its own. Where no option fits any more (the
physics took more dose than the table says), the options with the least risk to finish are
offered: the mask is never empty.

The battery is guarded the same way, per robot (each has its own battery): an option is kept
only if the energy used so far, the option's and the cheapest finish's stay within what the
robot may use and still end at the map's battery minimum. Risk comes first: if no option keeps
both, the battery check is dropped for that decision.

Pure: no engine imports.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

from amarl_sim.abstraction.table import DEPOT, AbstractionTable
from amarl_sim.synthesis.envelope import RouteCosts

#: Table values are expected values with small calibration noise; a step this small over the
#: budget is not a reason to mask an option.
_SLACK = 1e-9


def split_budgets(verified_risk: Mapping[str, float], bound: float) -> dict[str, float]:
    """The bound shared in proportion to the robots' verified risks (equal shares if all 0)."""
    total = sum(verified_risk.values())
    if total <= 0.0:
        return {rid: bound / len(verified_risk) for rid in verified_risk}
    return {rid: bound * r / total for rid, r in verified_risk.items()}


@dataclass
class Shield:
    """Per robot: its budgets and the cheapest-finish programmes over its allocated points.

    Args:
        table: the abstraction table the allocation was verified on.
        quotas: robot -> point -> the visits it is allocated.
        budgets: robot -> its share of the risk bound.
        energy_budgets: robot -> the energy (% of its battery) it may use and still end above
            the map's battery minimum; ``None``: risk only.
    """

    table: AbstractionTable
    quotas: Mapping[str, Mapping[str, int]]
    budgets: Mapping[str, float]
    energy_budgets: Mapping[str, float] | None = None
    _costs: dict[str, RouteCosts] = field(default_factory=dict, init=False, repr=False)
    _energy: dict[str, RouteCosts] = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        for rid, quota in self.quotas.items():
            self._costs[rid] = RouteCosts(self.table, rid, quota, "risk", min)
            if self.energy_budgets is not None:
                self._energy[rid] = RouteCosts(self.table, rid, quota, "energy_pct", min)

    def finish_risk(self, rid: str, location: str, visits_left: Mapping[str, int]) -> float:
        """The least expected risk to make ``visits_left`` from ``location`` and get home."""
        return _finish(self._costs[rid], location, visits_left)

    def allowed(
        self,
        rid: str,
        location: str,
        visits_left: Mapping[str, int],
        risk_so_far: float,
        candidates: Iterable[str],
        energy_so_far: float = 0.0,
    ) -> set[str]:
        """The candidate targets after which ``rid`` can still finish within its budgets.

        Risk comes first: when no candidate keeps both budgets, those that keep the risk budget;
        when none keeps that, the least-risk ones. Each budget is checked against its own
        cheapest finish, so a candidate may pass both checks by two different routes.
        """
        candidates = list(candidates)
        risk = _ends(self._costs[rid], location, visits_left, risk_so_far, candidates)
        if not risk:
            return set()
        ok = {t for t, v in risk.items() if v <= self.budgets[rid] + _SLACK}
        if not ok:
            least = min(risk.values())
            return {t for t, v in risk.items() if v <= least + _SLACK}
        if self.energy_budgets is None:
            return ok
        energy = _ends(self._energy[rid], location, visits_left, energy_so_far, candidates)
        both = {t for t in ok if energy[t] <= self.energy_budgets[rid] + _SLACK}
        return both or ok

    def describe(self) -> dict[str, object]:
        """The budgets and each robot's least risk (and energy) to finish from the depot."""
        out: dict[str, object] = {
            "budgets": dict(self.budgets),
            "least_risk_from_depot": {
                rid: self.finish_risk(rid, DEPOT, quota) for rid, quota in self.quotas.items()
            },
        }
        if self.energy_budgets is not None:
            out["energy_budgets_pct"] = dict(self.energy_budgets)
            out["least_energy_pct_from_depot"] = {
                rid: _finish(c, DEPOT, self.quotas[rid]) for rid, c in self._energy.items()
            }
        return out


def _ends(
    costs: RouteCosts, location: str, visits_left: Mapping[str, int], so_far: float,
    candidates: Iterable[str],
) -> dict[str, float]:  # fmt: skip
    """Per candidate target: the cost so far, plus the option, plus the cheapest finish."""
    ends = {}
    for t in candidates:
        left = dict(visits_left)
        if t != DEPOT and t != location:
            left[t] = left.get(t, 0) - 1
        ends[t] = so_far + costs.leg(location, t) + _finish(costs, t, left)
    return ends


def _finish(costs: RouteCosts, location: str, visits_left: Mapping[str, int]) -> float:
    """The picked (cheapest) cost of making ``visits_left`` from ``location`` and getting home."""
    return costs.best(location, costs.left_key(visits_left))[0]

"""Choosing one safe policy from the front, by a named rule. Pure: no engine imports.

Only *safe* points count (team risk within the bound and every robot's battery at or above the
minimum, both for the run in which no leg fails, see ``FrontPoint.safe``). The rules compare
expected values, the axes of the front:

``min-risk`` (default)
    least team risk among the allocations whose AMARL mask envelope fits the limits
    (``synthesis.candidates``, verified by Storm in ``pipeline``); where none fits, the
    ``paper-min-risk`` point, marked as needing the runtime shield. Over the front alone (this
    module) it is ``paper-min-risk``.
``paper-min-risk`` (the paper's choice for Map B)
    least expected team risk on the front; ties go to less team energy.
``min-energy``
    least expected team energy; ties go to less team risk.
``balanced``
    closest (Euclidean) to the utopia point after scaling each axis to [0, 1] over the safe
    points: ``e' = (e - e_min) / (e_max - e_min)``, ``r'`` likewise (an axis with no spread
    scores 0); ties go to less risk, then less energy.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from enum import StrEnum

from amarl_sim.synthesis.allocation import Infeasibility, InfeasibleError
from amarl_sim.synthesis.pareto import FrontPoint


class SelectionRule(StrEnum):
    """Names of the selection rules."""

    MIN_RISK = "min-risk"
    PAPER_MIN_RISK = "paper-min-risk"
    MIN_ENERGY = "min-energy"
    BALANCED = "balanced"


def _min_risk(points: Sequence[FrontPoint]) -> FrontPoint:
    return min(points, key=lambda p: (p.team_risk, p.team_energy_pct, p.index))


def _min_energy(points: Sequence[FrontPoint]) -> FrontPoint:
    return min(points, key=lambda p: (p.team_energy_pct, p.team_risk, p.index))


def _balanced(points: Sequence[FrontPoint]) -> FrontPoint:
    e = [p.team_energy_pct for p in points]
    r = [p.team_risk for p in points]

    def scaled(value: float, low: float, high: float) -> float:
        return 0.0 if high <= low else (value - low) / (high - low)

    def distance(p: FrontPoint) -> float:
        return math.hypot(
            scaled(p.team_energy_pct, min(e), max(e)), scaled(p.team_risk, min(r), max(r))
        )

    return min(points, key=lambda p: (distance(p), p.team_risk, p.team_energy_pct, p.index))


SELECTION_RULES: dict[str, Callable[[Sequence[FrontPoint]], FrontPoint]] = {
    SelectionRule.MIN_RISK.value: _min_risk,
    SelectionRule.PAPER_MIN_RISK.value: _min_risk,
    SelectionRule.MIN_ENERGY.value: _min_energy,
    SelectionRule.BALANCED.value: _balanced,
}
"""Rule name -> chooser over the safe points."""


def safe_points(front: Sequence[FrontPoint]) -> list[FrontPoint]:
    return [p for p in front if p.safe]


def select(front: Sequence[FrontPoint], rule: str = SelectionRule.MIN_RISK) -> FrontPoint:
    """The safe front point that ``rule`` prefers.

    Raises:
        ValueError: unknown rule.
        InfeasibleError: no point of the front is safe (carries the best values on it).
    """
    try:
        chooser = SELECTION_RULES[str(rule)]
    except KeyError:
        raise ValueError(
            f"unknown selection rule {rule!r}; choose one of {sorted(SELECTION_RULES)}"
        ) from None
    safe = safe_points(front)
    if not safe:
        if not front:
            raise InfeasibleError(Infeasibility(reasons=("the front is empty",)))
        raise InfeasibleError(
            Infeasibility(
                reasons=("no policy on the energy-risk front is within the limits",),
                best_risk=min(p.team_risk for p in front),
                best_energy_pct=min(p.team_energy_pct for p in front),
                best_min_battery_left_pct=max(
                    100.0 - max(p.evaluation.completed_energy_pct.values(), default=0.0)
                    for p in front
                ),
            )
        )
    return chooser(safe)

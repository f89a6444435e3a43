"""The targeted team calibration's choice of allocation (``TeamCalibrationSettings(mode=
"targeted")``): the synthesis on the table of the samples so far.

The calibration lives a layer below the synthesis, so it is given this choice
(``derive_abstraction(..., chooser=allocation_chooser)``) instead of reaching up for it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from amarl_sim.abstraction.team import (
    TeamCalibrationSettings,
    build_table,
    entries,
    entry_statistics,
    mission_factor,
    priced_statistics,
)

#: What the targeted calibration asks after each pass: per robot ``(type, points)`` of the
#: allocation chosen on the samples so far, or ``None`` where that table has none.
Choice = Callable[[dict[str, Any]], "dict[str, tuple[str, tuple[str, ...]]] | None"]


def allocation_chooser(plant: Any, settings: TeamCalibrationSettings,
                       model: dict[str, dict[str, float]] | None = None) -> Choice:
    """The targeted calibration's choice: the allocation that the synthesis (the settings'
    ``target_encoding`` and ``target_select``, battery counters in 0.1 % units as
    ``amarl synth``'s) gives on the table of the samples so far (their means times the
    mission factors of the held-out missions, provisional entries included; with
    ``near_legs``, the legs not driven yet priced from the path model, :func:`priced_statistics`),
    per robot ``(type, points)``; ``None`` where that table has no safe allocation.
    ``model``: the path model's figures (``derive.model_figures``) where the caller has them."""
    legs = None
    if not settings.near_legs:
        model = None
    else:
        if model is None:
            from amarl_sim.abstraction.derive import model_figures

            model = model_figures(plant)
        types = sorted({t.name for t in plant.fleet.types})
        legs = entries(types, list(plant.world.locations))[0]

    def choose(samples: dict[str, Any]) -> dict[str, tuple[str, tuple[str, ...]]] | None:
        from amarl_sim.synthesis.stage_limits import synthesise_isolated

        c = settings.confidence
        stats = entry_statistics(samples, c)
        factors = mission_factor(samples, stats, c)
        if model is not None:
            stats, _ = priced_statistics(stats, model, legs)
        table, _ = build_table(plant, stats, factors, c, {})
        result = synthesise_isolated(table, encoding=settings.target_encoding,
                                     select=settings.target_select, battery_resolution_pct=0.1)
        if result.allocation is None:
            return None
        return {r.robot_id: (r.robot_type, tuple(r.points)) for r in result.allocation.robots}

    return choose

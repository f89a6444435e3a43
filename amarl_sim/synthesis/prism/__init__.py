"""PRISM writers: abstraction table -> abstract MDP text, and mission properties -> props text.

Pure functions (no engine imports), snapshot-tested against ``tests/golden/*.prism``. Three
encodings of the same mission, chosen by name from ``ENCODINGS``:

``allocation`` (the default)
    Points are decided one by one (p1, then p2, ...): which robot makes all V visits of it,
    and whether it is that robot's last point. Each robot serves its points on one *route*, in
    table order, V rounds cyclically (``bounds.route_of``), and is charged that route's legs and
    inspections incrementally: its first point, each further point after the previous one, and
    with its last point the closing legs. The state keeps each open route's first and last
    point. Per-robot battery budgets are guards on bounded energy counters (see
    ``write_route_model``). The verified values are those of these routes, not of other orders.
``sortie``
    Points decided the same way, but robot r serving point p is charged its sortie bound
    ``V * (depot->p + inspect + p->depot)`` (see ``bounds``): every visit a round trip from the
    depot. When the table satisfies the triangle inequality this bounds every visiting order.
``paper``
    The paper's model: each robot's location (depot or a point), an inspection counter
    ``0..V`` per point, robots move one at a time. A visit is the leg from the robot's location
    to the point plus the inspection there; a return is the leg back to the depot. States grow
    as ``(K+1)^R * (V+1)^K``: small maps only.

Shared semantics: every robot starts at the depot with a full battery; a leg fails with
probability ``1 - success_prob`` and the mission then aborts into the single absorbing state
``failed``. Costs are transition rewards charged when an option starts. Labels: ``done`` (all
points inspected V times, all robots home), ``failed``, and ``end`` = done or failed, which every
run reaches; rewards are therefore measured ``[F "end"]``.
"""

from __future__ import annotations

from collections.abc import Callable

from amarl_sim.abstraction.table import AbstractionTable
from amarl_sim.synthesis.prism.common import (
    BLOCKED,
    FINISH_PROB,
    HALT,
    LABEL_DONE,
    LABEL_END,
    LABEL_FAILED,
    TEAM_ENERGY,
    TEAM_RISK,
    Command,
    Encoding,
    EncodingOptions,
    PrismModel,
    energy_reward,
    prism_number,
    risk_reward,
)
from amarl_sim.synthesis.prism.encoding_allocation import write_route_model
from amarl_sim.synthesis.prism.encoding_paper import write_paper_model
from amarl_sim.synthesis.prism.encoding_sortie import write_sortie_model
from amarl_sim.synthesis.prism.properties import (
    PropertySpec,
    end_reward,
    mission_properties,
    total_reward,
    write_properties,
)

__all__ = [
    "BLOCKED",
    "ENCODINGS",
    "FINISH_PROB",
    "HALT",
    "LABEL_DONE",
    "LABEL_END",
    "LABEL_FAILED",
    "TEAM_ENERGY",
    "TEAM_RISK",
    "Command",
    "Encoding",
    "EncodingOptions",
    "PrismModel",
    "PropertySpec",
    "end_reward",
    "energy_reward",
    "mission_properties",
    "prism_number",
    "risk_reward",
    "total_reward",
    "write_model",
    "write_paper_model",
    "write_properties",
    "write_route_model",
    "write_sortie_model",
]

ENCODINGS: dict[str, Callable[[AbstractionTable, EncodingOptions], PrismModel]] = {
    Encoding.ALLOCATION.value: write_route_model,
    Encoding.SORTIE.value: write_sortie_model,
    Encoding.PAPER.value: write_paper_model,
}
"""Encoding name -> writer."""


def write_model(
    table: AbstractionTable,
    encoding: str = Encoding.ALLOCATION,
    options: EncodingOptions | None = None,
) -> PrismModel:
    """Write the abstract MDP of ``table`` in the named encoding.

    Raises:
        ValueError: unknown encoding name.
    """
    try:
        writer = ENCODINGS[str(encoding)]
    except KeyError:
        raise ValueError(
            f"unknown encoding {encoding!r}; choose one of {sorted(ENCODINGS)}"
        ) from None
    return writer(table, options or EncodingOptions())

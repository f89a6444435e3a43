"""The mission's properties (C1-C3, the multi-objective queries) and the props file's text."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from amarl_sim.abstraction.table import AbstractionTable
from amarl_sim.synthesis.prism.common import (
    FINISH_PROB,
    LABEL_DONE,
    LABEL_END,
    TEAM_ENERGY,
    TEAM_RISK,
    Encoding,
    PrismModel,
    energy_reward,
    prism_number,
)


@dataclass(frozen=True)
class PropertySpec:
    """One property of the props file.

    Args:
        name: short key (``C1``, ``C2``, ...), used to look its result up.
        formula: the property in PRISM syntax.
        comment: what it means, one or more lines (without ``//``).
    """

    name: str
    formula: str
    comment: str


def end_reward(reward: str, bound: str = "min=?") -> str:
    """Single-objective expected reward until the mission is over (done or failed)."""
    return f'R{{"{reward}"}}{bound} [F "{LABEL_END}"]'


def total_reward(reward: str, bound: str) -> str:
    """Total expected reward, the form PRISM's multi-objective engine accepts."""
    return f'R{{"{reward}"}}{bound} [C]'


def mission_properties(
    table: AbstractionTable, model: PrismModel, *, multi_objective: bool = True
) -> tuple[PropertySpec, ...]:
    """The mission's properties: C1-C3 and, optionally, the multi-objective queries.

    Battery limits are guards in the allocation and sortie encodings and reward bounds in the
    paper one.
    """
    risk_bound = f"<={prism_number(table.max_risk)}"
    budget = prism_number(table.battery_budget_pct)
    specs = [
        PropertySpec(
            "C1",
            f'Pmax=? [F "{LABEL_DONE}"]',
            "C1: best probability that every point is inspected V times and all robots "
            "are home\n(the product of the chosen legs' success probabilities)",
        ),
        PropertySpec(
            "end",
            f'Pmax=? [F "{LABEL_END}"]',
            "1 when some policy can always finish (done or failed); below 1 no robot "
            "can serve some point\nwithin its battery",
        ),
        PropertySpec(
            "C2",
            end_reward(TEAM_ENERGY),
            "C2: least expected team energy (% of a battery, summed over robots). "
            'Rewards run to "end",\nwhich every run reaches; with [F "done"] Storm would '
            "count only policies that never fail",
        ),
        PropertySpec("C3", end_reward(TEAM_RISK), "C3: least expected team risk"),
    ]
    if multi_objective:
        # Where a policy can get stuck it must be made to finish. Storm's numerical
        # multi-objective engine never meets P>=1 exactly (it reports the query infeasible),
        # hence 1 - 1e-6; and its Pareto queries take no such constraint, so there is none then.
        finish = f', P>={FINISH_PROB} [F "{LABEL_END}"]' if model.can_block else ""
        battery = ""
        if model.encoding == Encoding.PAPER:
            battery = "".join(
                f", {total_reward(energy_reward(r), '<=' + budget)}" for r in model.robot_ids
            )
        if not model.can_block:
            specs.append(
                PropertySpec(
                    "pareto",
                    f"multi({total_reward(TEAM_ENERGY, 'min=?')}, "
                    f"{total_reward(TEAM_RISK, 'min=?')})",
                    "energy-risk Pareto front over all (also randomised) policies; RESULT lists "
                    "Storm's\nvertices (team energy, team risk)",
                )
            )
        specs.append(
            PropertySpec(
                "bounded",
                f"multi({total_reward(TEAM_ENERGY, 'min=?')}, "
                f"{total_reward(TEAM_RISK, risk_bound)}{battery}{finish})",
                "least expected team energy of any policy, randomised ones included, within the "
                "risk bound\n(and, paper encoding, every robot's battery budget); Storm gives "
                "no scheduler for it",
            )
        )
    return tuple(specs)


def write_properties(
    table: AbstractionTable,
    model: PrismModel,
    specs: Sequence[PropertySpec],
    results: Mapping[str, str] | None = None,
    notes: Sequence[str] = (),
) -> str:
    """The props file: each property preceded by its comment and ``// RESULT: <value>``.

    Args:
        table: the table the model was written from (for the header).
        model: the written model.
        specs: properties, in order.
        results: property name -> result text; a property without one is marked unchecked.
        notes: closing comment lines (e.g. the selected policy's verified values).
    """
    lines = [
        f'// amarl_sim properties for world {table.world}, encoding "{model.encoding}"',
        f"// risk bound {prism_number(table.max_risk)} (team), battery minimum "
        f"{prism_number(table.min_battery_pct)} % (every robot), V = {table.visits}",
        "",
    ]
    for spec in specs:
        lines += [f"// {line}" for line in spec.comment.splitlines()]
        value = (results or {}).get(spec.name, "not checked")
        lines.append(f"// RESULT: {value}")
        lines.append(spec.formula)
        lines.append("")
    lines += [f"// {note}" for note in notes]
    return "\n".join(lines).rstrip("\n") + "\n"

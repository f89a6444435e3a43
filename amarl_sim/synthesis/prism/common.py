"""What every PRISM encoding shares: the options, the written model, the names, the header and
the reward blocks.

Pure functions and data; the encodings (``encoding_*``) and the properties build on them. Names
without an underscore are shared by the modules of this package; ``amarl_sim.synthesis.prism``
re-exports the public ones.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from decimal import Decimal
from enum import StrEnum
from fractions import Fraction
from math import ceil

from amarl_sim.abstraction.table import DEPOT, AbstractionTable


class Encoding(StrEnum):
    """Names of the abstract MDP encodings."""

    ALLOCATION = "allocation"
    SORTIE = "sortie"
    PAPER = "paper"


@dataclass(frozen=True)
class EncodingOptions:
    """Options of the writers.

    Args:
        battery_resolution_pct: unit of the allocation and sortie encodings' energy counters,
            in percent of a battery. Each charge is rounded up to whole units and each budget
            down, so the guard is conservative by less than one unit per charge (allocation:
            one per point served plus the closing step; sortie: one per point served).
        enforce_battery: put the battery guards into the allocation and sortie encodings. Off
            only to ask what the mission would cost without them (the infeasibility report).
        assignment: point -> the robot that must serve it (allocation encoding only): the
            model then holds that allocation's policies alone, so that Storm verifies an
            allocation chosen outside its front (``synthesis.candidates``). Robots of one type
            must take their first points in fleet order (the symmetry guard stays).
    """

    battery_resolution_pct: float = 1.0
    enforce_battery: bool = True
    assignment: Mapping[str, str] | None = None

    def __post_init__(self) -> None:
        if not (self.battery_resolution_pct > 0):
            raise ValueError(
                f"battery_resolution_pct must be > 0, got {self.battery_resolution_pct!r}"
            )


@dataclass(frozen=True)
class Command:
    """What one labelled command of the model means: ``robot_id`` moves ``origin -> target``.

    Allocation encoding: ``robot_id`` adds ``target`` (all V visits) to its route; the point
    before it is in the state, so ``origin`` is ``""``; ``closes_route``: ``target`` is its last
    point and the route closes. Sortie encoding: ``origin`` is ``"depot"`` and the command means
    that ``robot_id`` serves ``target`` with V sorties. Paper encoding: one move.
    """

    label: str
    robot_id: str
    origin: str
    target: str
    closes_route: bool = False


#: How a run of a model's scheduler becomes each robot's route: ``(commands, robot_ids, visits,
#: path of choice labels) -> robot_id -> route`` (from the depot back to it). Each encoding's
#: module defines its own, so that an encoding is its module and one ``ENCODINGS`` entry.
RoutesReader = Callable[[Mapping[str, Command], Sequence[str], int, Sequence[str]],
                        dict[str, list[str]]]


def routes_of_moves(
    commands: Mapping[str, Command], robot_ids: Sequence[str], visits: int, path: Sequence[str]
) -> dict[str, list[str]]:
    """Routes where each label is one move of its robot to its target (the paper encoding)."""
    routes: dict[str, list[str]] = {rid: [DEPOT] for rid in robot_ids}
    for label in path:
        if label in commands:  # else the final self-loop
            routes[commands[label].robot_id].append(commands[label].target)
    return routes


@dataclass(frozen=True)
class PrismModel:
    """A written model and the facts about it that the synthesiser needs.

    Args:
        encoding: encoding name.
        text: the PRISM model.
        commands: choice label -> meaning, for every labelled robot command.
        robot_ids: fleet order.
        battery_counters: robot_id -> budget in counter units, for robots with an energy
            counter (allocation and sortie encodings with battery guards only).
        battery_resolution_pct: counter unit in percent, or None without counters.
        can_block: whether some state has no way to finish (a point no robot can serve within
            its battery); such schedulers never reach ``end``.
        read_routes: how a path of the model's choice labels becomes each robot's route.
    """

    encoding: str
    text: str
    commands: Mapping[str, Command]
    robot_ids: tuple[str, ...]
    battery_counters: Mapping[str, int] = field(default_factory=dict)
    battery_resolution_pct: float | None = None
    can_block: bool = False
    read_routes: RoutesReader = routes_of_moves

    @property
    def reward_names(self) -> tuple[str, ...]:
        per_robot = [energy_reward(r) for r in self.robot_ids] + [
            risk_reward(r) for r in self.robot_ids
        ]
        return (*per_robot, TEAM_ENERGY, TEAM_RISK)


TEAM_ENERGY = "energy"
TEAM_RISK = "risk"
HALT = "halt"
BLOCKED = "blocked"
LABEL_DONE = "done"
LABEL_FAILED = "failed"
LABEL_END = "end"
FINISH_PROB = "0.999999"


def energy_reward(robot_id: str) -> str:
    return f"energy_{robot_id}"


def risk_reward(robot_id: str) -> str:
    return f"risk_{robot_id}"


def prism_number(value: float | int) -> str:
    """A table value as a PRISM literal: the shortest decimal, never in exponent form."""
    text = format(Decimal(repr(value)) if isinstance(value, float) else Decimal(value), "f")
    return text


def sum_expr(values: Sequence[float]) -> str:
    # Written as a sum so that the text shows the parts and the exact engine adds decimals.
    terms = [prism_number(v) for v in values if v != 0]
    return "+".join(terms) if terms else "0"


def budget_header(
    table: AbstractionTable, title: str, points: list[str], counters, budget_units: int,
    options,
) -> list[str]:
    """The header, the number of patrol points and each budgeted robot's battery budget."""
    res_text = prism_number(options.battery_resolution_pct)
    lines = header(table, title)
    lines.append(
        f"const int K = {len(points)}; // patrol points, decided in the order " + ", ".join(points)
    )
    for rid in counters:
        lines.append(
            f"const int BUDGET_{rid} = {budget_units}; // battery {rid} may use: "
            f"100 - {prism_number(table.min_battery_pct)} %, in units of {res_text} %"
        )
    return lines


def header(table: AbstractionTable, title: str) -> list[str]:
    """The model's opening lines: provenance, units, ``mdp`` and ``V``."""
    return [
        f'// amarl_sim abstract MDP, encoding "{title}"',
        f"// world {table.world} (world_hash {table.world_hash or '-'}, fleet_hash "
        f"{table.fleet_hash or '-'})",
        "// fleet: " + ", ".join(f"{r} ({t})" for r, t in table.robots),
        "// Written by amarl_sim.synthesis.prism from the abstraction table; do not edit.",
        "// Units: energy in % of a full battery, risk as a fraction of the damage dose.",
        "// A failed leg aborts the mission: all variables reset, failed=true (absorbing).",
        "",
        "mdp",
        "",
        f"const int V = {table.visits}; // inspections required at every patrol point",
    ]


def _labels(complete: str) -> list[str]:
    return [
        f'label "{LABEL_DONE}" = {complete} & !failed; // mission accomplished',
        f'label "{LABEL_FAILED}" = failed; // a leg failed and the mission aborted',
        f'label "{LABEL_END}" = ({complete}) | failed; // the mission is over either way',
    ]


def _rewards(name: str, comment: str, entries: Sequence[tuple[str, ...]]) -> list[str]:
    """A reward block; an entry is ``(label, expr, note)`` or ``(label, expr, note, guard)``."""
    lines = [f"// {comment}", f'rewards "{name}"']
    for label, expr, note, *guard in entries:
        where = guard[0] if guard else "true"
        lines.append(f"  [{label}] {where} : {expr};" + (f" // {note}" if note else ""))
    if not entries:  # PRISM needs one item (Storm rejects a reward "[halt] true : 0" as empty)
        lines.append("  true : 0; // no option of this model earns it")
    lines.append("endrewards")
    lines.append("")
    return lines


def module_end(robot_ids, energy, risk, reward_note: str) -> list[str]:
    """The end every encoding shares: the halting command, the labels, the reward blocks."""
    return [
        f"  [{HALT}] failed | complete -> true; // the mission is over",
        "endmodule",
        "",
        *_labels("complete"),
        "",
        *_reward_blocks(robot_ids, energy, risk, reward_note),
    ]


def _reward_blocks(
    robot_ids: Sequence[str],
    energy: Mapping[str, list[tuple[str, ...]]],
    risk: Mapping[str, list[tuple[str, ...]]],
    unit_note: str,
) -> list[str]:
    lines: list[str] = []
    for rid in robot_ids:
        lines += _rewards(
            energy_reward(rid), f"energy of {rid}, % of its battery ({unit_note})", energy[rid]
        )
    for rid in robot_ids:
        lines += _rewards(
            risk_reward(rid), f"risk of {rid}, fraction of its damage dose", risk[rid]
        )
    lines += _rewards(
        TEAM_ENERGY, "team energy: sum over robots", [e for rid in robot_ids for e in energy[rid]]
    )
    lines += _rewards(
        TEAM_RISK,
        "team risk: sum over robots (the map's risk bound applies to it)",
        [e for rid in robot_ids for e in risk[rid]],
    )
    return lines


def check_unique(labels: Sequence[str]) -> None:
    """Raise ``ValueError`` if two commands would share a label (or take a reserved one)."""
    seen: set[str] = set()
    for label in labels:
        if label in seen or label in (HALT, BLOCKED):
            raise ValueError(
                f"two commands would share the label {label!r}; rename a robot or point"
            )
        seen.add(label)


def on_success(prob_expr: str, ok: str, fail: str) -> str:
    """A probabilistic update: ``ok`` with probability ``prob_expr``, else ``fail``."""
    return f"{prob_expr}:{ok} + (1-{prob_expr}):{fail}"


def counter_units(value: Fraction, resolution: Fraction) -> int:
    """An energy charge in battery counter units, rounded up (so the guards stay conservative)."""
    return ceil(value / resolution)

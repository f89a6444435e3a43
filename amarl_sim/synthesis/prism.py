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

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from decimal import Decimal
from enum import StrEnum
from fractions import Fraction
from math import ceil, floor
from types import MappingProxyType

from amarl_sim.abstraction.table import DEPOT, AbstractionTable
from amarl_sim.synthesis.bounds import (
    ALL_BUT_ONE_ROUND,
    EVERY_ROUND,
    ONCE,
    RouteCharge,
    close_charge,
    exact_decimal,
    first_charge,
    next_charge,
    sortie_cost,
    times_text,
)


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
    """

    encoding: str
    text: str
    commands: Mapping[str, Command]
    robot_ids: tuple[str, ...]
    battery_counters: Mapping[str, int] = field(default_factory=dict)
    battery_resolution_pct: float | None = None
    can_block: bool = False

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


def _sum_expr(values: Sequence[float]) -> str:
    # Written as a sum so that the text shows the parts and the exact engine adds decimals.
    terms = [prism_number(v) for v in values if v != 0]
    return "+".join(terms) if terms else "0"


def _budget_header(
    table: AbstractionTable, title: str, points: list[str], counters, budget_units: int,
    options,
) -> list[str]:  # fmt: skip
    """The header, the number of patrol points and each budgeted robot's battery budget."""
    res_text = prism_number(options.battery_resolution_pct)
    lines = _header(table, title)
    lines.append(
        f"const int K = {len(points)}; // patrol points, decided in the order " + ", ".join(points)
    )
    for rid in counters:
        lines.append(
            f"const int BUDGET_{rid} = {budget_units}; // battery {rid} may use: "
            f"100 - {prism_number(table.min_battery_pct)} %, in units of {res_text} %"
        )
    return lines


def _header(table: AbstractionTable, title: str) -> list[str]:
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


def _module_end(robot_ids, energy, risk, reward_note: str) -> list[str]:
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


def _check_unique(labels: Sequence[str]) -> None:
    seen: set[str] = set()
    for label in labels:
        if label in seen or label in (HALT, BLOCKED):
            raise ValueError(
                f"two commands would share the label {label!r}; rename a robot or point"
            )
        seen.add(label)


def _success(prob_expr: str, ok: str, fail: str) -> str:
    return f"{prob_expr}:{ok} + (1-{prob_expr}):{fail}"


def write_paper_model(table: AbstractionTable, options: EncodingOptions) -> PrismModel:
    """The paper's encoding: robot locations, inspection counters, interleaved moves."""
    points = table.points
    index = {DEPOT: 0, **{p: i + 1 for i, p in enumerate(points)}}
    robot_ids = table.robot_ids
    lines = _header(table, Encoding.PAPER)
    lines.append("// location of a robot: AT_depot or AT_<point>")
    lines += [f"const int AT_{place} = {i};" for place, i in index.items()]
    lines.append("")
    complete = " & ".join(
        [f"visits_{p}=V" for p in points] + [f"loc_{rid}=AT_{DEPOT}" for rid in robot_ids]
    )
    lines.append("// every point inspected V times and every robot back at the depot")
    lines.append(f"formula complete = {complete};")
    lines.append("")
    lines.append("module mission")
    lines.append("  failed : bool init false; // a leg failed: the mission aborted")
    for p in points:
        lines.append(f"  visits_{p} : [0..V] init 0; // inspections made at {p}")
    for rid, rtype in table.robots:
        lines.append(
            f"  loc_{rid} : [0..{len(points)}] init AT_{DEPOT}; // where {rid} ({rtype}) is"
        )
    reset = "&".join(
        ["(failed'=true)"]
        + [f"(visits_{p}'=0)" for p in points]
        + [f"(loc_{rid}'=AT_{DEPOT})" for rid in robot_ids]
    )
    commands: dict[str, Command] = {}
    energy: dict[str, list[tuple[str, str, str]]] = {rid: [] for rid in robot_ids}
    risk: dict[str, list[tuple[str, str, str]]] = {rid: [] for rid in robot_ids}
    for rid, rtype in table.robots:
        lines.append("")
        lines.append(f"  // {rid} ({rtype}): visit = leg + inspection; return = leg to the depot")
        origins = [DEPOT] + [p for p in points if table.serves(rtype, p)]
        for origin in origins:
            for target in points:
                if not (table.serves(rtype, target) and table.has_leg(rtype, origin, target)):
                    continue
                leg = table.legs[(rtype, origin, target)]
                dwell = table.dwell[(rtype, target)]
                label = f"{rid}_{origin}_{target}"
                commands[label] = Command(label, rid, origin, target)
                ok = f"(visits_{target}'=visits_{target}+1)"
                if origin != target:
                    ok = f"(loc_{rid}'=AT_{target})&" + ok
                guard = f"!failed & loc_{rid}=AT_{origin} & visits_{target}<V"
                update = (
                    ok
                    if leg.success_prob == 1
                    else _success(prism_number(leg.success_prob), ok, reset)
                )
                lines.append(f"  [{label}] {guard} -> {update};")
                energy[rid].append((label, _sum_expr([leg.energy_pct, dwell.energy_pct]), ""))
                risk[rid].append((label, _sum_expr([leg.risk, dwell.risk]), ""))
        for origin in origins[1:]:
            leg = table.legs[(rtype, origin, DEPOT)]
            label = f"{rid}_{origin}_{DEPOT}"
            commands[label] = Command(label, rid, origin, DEPOT)
            ok = f"(loc_{rid}'=AT_{DEPOT})"
            update = (
                ok if leg.success_prob == 1 else _success(prism_number(leg.success_prob), ok, reset)
            )
            lines.append(f"  [{label}] !failed & loc_{rid}=AT_{origin} -> {update};")
            energy[rid].append((label, _sum_expr([leg.energy_pct]), ""))
            risk[rid].append((label, _sum_expr([leg.risk]), ""))
    _check_unique(list(commands))
    lines.append("")
    lines += _module_end(robot_ids, energy, risk, "leg + inspection per visit")
    unserved = [p for p in points if not any(table.serves(t, p) for t in table.robot_types)]
    return PrismModel(
        encoding=Encoding.PAPER,
        text="\n".join(lines),
        commands=MappingProxyType(commands),
        robot_ids=robot_ids,
        can_block=bool(unserved),
    )


def _units(value: Fraction, resolution: Fraction) -> int:
    return ceil(value / resolution)


@dataclass(frozen=True)
class _Counter:
    """Battery counter of one robot in the sortie encoding (values in counter units).

    ``floors[k]``: once the committed energy reaches ``budget - (all the robot could still be
    given from stage k on)`` the budget can no longer bind, so the counter is raised to it.
    ``ceilings[k]``: above ``budget - (cheapest point still open to it)`` the robot can take
    nothing more, so the counter is raised to the budget. Both merge states with equal futures.
    ``after``: the same-type robot that must have started before this one may (symmetry).
    ``lazy``: the counter starts at -1 = not started (needed when same-type robots exist).
    """

    robot_id: str
    budget: int
    floors: tuple[int, ...]
    ceilings: tuple[int | None, ...]
    after: str | None
    lazy: bool

    @property
    def var(self) -> str:
        return f"used_{self.robot_id}"

    @property
    def load(self) -> str:
        return f"max({self.var},0)" if self.lazy else self.var

    @property
    def init(self) -> int:
        return -1 if self.lazy else 0

    def canonical(self, value: str, stage: int) -> str:
        """PRISM expression of the counter after ``value`` is committed, entering ``stage``."""
        floor_units, ceiling = self.floors[stage], self.ceilings[stage]
        budget = f"BUDGET_{self.robot_id}"
        if floor_units >= self.budget:
            return budget
        text = value if floor_units <= 0 else f"max({value},{floor_units})"
        if ceiling is not None:
            text = f"({value}>{ceiling} ? {budget} : {text})"
        return text


def _counters(
    table: AbstractionTable, serve_units: Mapping[tuple[str, str], int], budget_units: int
) -> dict[str, _Counter]:
    points = table.points
    needs = [
        rid
        for rid in table.robot_ids
        # Only a robot that could overspend if given every point open to it needs a counter.
        if sum(u for (r, _), u in serve_units.items() if r == rid) > budget_units
    ]
    counters: dict[str, _Counter] = {}
    last_of_type: dict[str, str] = {}
    for rid in needs:
        rtype = table.robot_type(rid)
        units = [serve_units.get((rid, p)) for p in points]
        floors, ceilings = [], []
        for k in range(len(points) + 1):
            open_units = [u for u in units[k:] if u is not None]
            floors.append(max(0, budget_units - sum(open_units)))
            cheapest = min(open_units, default=0)
            ceilings.append(budget_units - cheapest if cheapest > 0 else None)
        siblings = sum(1 for r in needs if table.robot_type(r) == rtype)
        counters[rid] = _Counter(
            rid,
            budget_units,
            tuple(floors),
            tuple(ceilings),
            after=last_of_type.get(rtype),
            lazy=siblings > 1,
        )
        last_of_type[rtype] = rid
    return counters


def write_sortie_model(table: AbstractionTable, options: EncodingOptions) -> PrismModel:
    """The sortie encoding: point by point, which robot serves it, at its sortie bound."""
    points = table.points
    robot_ids = table.robot_ids
    resolution = exact_decimal(options.battery_resolution_pct)
    budget_units = floor(exact_decimal(table.battery_budget_pct) / resolution)
    # Which robot may serve which point, at what counter cost.
    serve_units: dict[tuple[str, str], int] = {}
    for rid, rtype in table.robots:
        for p in points:
            if table.serves(rtype, p):
                units = _units(sortie_cost(table, rtype, p).energy_exact, resolution)
                if not options.enforce_battery or units <= budget_units:
                    serve_units[(rid, p)] = units
    counters = _counters(table, serve_units, budget_units) if options.enforce_battery else {}
    lines = _budget_header(table, Encoding.SORTIE, points, counters, budget_units, options)
    res_text = prism_number(options.battery_resolution_pct)
    success_consts = []
    success_names: set[str] = set()
    for rid, p in serve_units:
        rtype = table.robot_type(rid)
        factors = [
            table.legs[(rtype, DEPOT, p)].success_prob,
            table.legs[(rtype, p, DEPOT)].success_prob,
        ]
        factors = [f for f in factors if f != 1]
        if factors:
            expr = "*".join(prism_number(f) for f in factors)
            success_names.add(f"S_{p}_{rid}")
            success_consts.append(f"const double S_{p}_{rid} = pow({expr}, V);")
    if success_consts:
        lines.append("// P(all V sorties succeed) = pow(P(depot->p) * P(p->depot), V)")
        lines += success_consts
    lines.append("")
    lines.append("formula complete = stage=K; // every point has its robot")
    lines.append("")
    lines.append("module allocation")
    lines.append("  failed : bool init false; // a leg failed: the mission aborted")
    lines.append("  stage : [0..K] init 0; // how many points (in the order above) are decided")
    for c in counters.values():
        lines.append(
            f"  {c.var} : [{c.init}..BUDGET_{c.robot_id}] init {c.init}; // energy committed to "
            f"{c.robot_id}, units of {res_text} %, sortie bounds rounded up"
            + ("; -1 = not started" if c.lazy else "")
        )
    if counters:
        lines += [
            "  // Counters are raised to BUDGET - (all their robot could still be given), and to",
            "  // BUDGET above BUDGET - (its cheapest open point): states with equal futures merge",
        ]
    if any(c.after for c in counters.values()):
        lines.append(
            "  // Robots of one type are interchangeable: each starts only after the "
            "previous one of its type."
        )
    reset = "&".join(
        ["(failed'=true)", "(stage'=0)"] + [f"({c.var}'={c.init})" for c in counters.values()]
    )
    commands: dict[str, Command] = {}
    energy: dict[str, list[tuple[str, str, str]]] = {rid: [] for rid in robot_ids}
    risk: dict[str, list[tuple[str, str, str]]] = {rid: [] for rid in robot_ids}
    can_block = False
    for k, p in enumerate(points):
        lines.append("")
        lines.append(f"  // {p}: which robot makes its V visits (sorties from the depot)")
        budget_guards = []
        always_possible = False
        for rid, rtype in table.robots:
            if (rid, p) not in serve_units:
                continue
            units = serve_units[(rid, p)]
            label = f"serve_{p}_{rid}"
            commands[label] = Command(label, rid, DEPOT, p)
            guard = f"!failed & stage={k}"
            ok = f"(stage'={k + 1})"
            if rid in counters:
                c = counters[rid]
                budget_guard = f"{c.load}+{units}<=BUDGET_{rid}"
                if c.after:
                    budget_guard = f"({c.var}>=0 | used_{c.after}>=0) & {budget_guard}"
                budget_guards.append(budget_guard)
                guard += f" & {budget_guard}"
                ok += f"&({c.var}'={c.canonical(f'{c.load}+{units}', k + 1)})"
            else:
                always_possible = True
            for other in counters.values():
                if other.robot_id == rid:
                    continue
                if (other.floors[k + 1], other.ceilings[k + 1]) == (
                    other.floors[k],
                    other.ceilings[k],
                ):
                    continue
                value = other.canonical(other.var, k + 1)
                if other.lazy:
                    value = f"({other.var}<0 ? {other.var} : {value})"
                ok += f"&({other.var}'={value})"
            name = f"S_{p}_{rid}"
            update = _success(name, ok, reset) if name in success_names else ok
            lines.append(f"  [{label}] {guard} -> {update};")
            out = table.legs[(rtype, DEPOT, p)]
            back = table.legs[(rtype, p, DEPOT)]
            dwell = table.dwell[(rtype, p)]
            note = f"V*({DEPOT}->{p} + inspection + {p}->{DEPOT})"
            energy[rid].append(
                (
                    label,
                    f"V*({_sum_expr([out.energy_pct, dwell.energy_pct, back.energy_pct])})",
                    note,
                )
            )
            risk[rid].append((label, f"V*({_sum_expr([out.risk, dwell.risk, back.risk])})", note))
        if not always_possible:
            can_block = True
            stuck = " & ".join([f"!failed & stage={k}"] + [f"!({g})" for g in budget_guards])
            lines.append(
                f"  [{BLOCKED}] {stuck} -> true; // no robot can serve {p} within its battery"
            )
    _check_unique(list(commands))
    lines.append("")
    lines += _module_end(robot_ids, energy, risk, "sortie bound per point served")
    return PrismModel(
        encoding=Encoding.SORTIE,
        text="\n".join(lines),
        commands=MappingProxyType(commands),
        robot_ids=robot_ids,
        battery_counters=MappingProxyType({rid: c.budget for rid, c in counters.items()}),
        battery_resolution_pct=options.battery_resolution_pct if counters else None,
        can_block=can_block,
    )


# --------------------------------------------------------------------------- route encoding
def _charge_items(table: AbstractionTable, charge: RouteCharge, quantity: str) -> tuple[str, str]:
    """PRISM expression of a charge's energy or risk (``V*4+V*1``, ``(V-1)*4+3``) and a note."""
    terms, notes = [], []
    for origin, target, times in charge.legs:
        value = getattr(table.legs[(charge.robot_type, origin, target)], quantity)
        notes.append(f"{times_text(times)}{origin}->{target}")
        if value != 0:
            terms.append(times_text(times) + prism_number(value))
    for point, times in charge.inspections:
        value = getattr(table.dwell[(charge.robot_type, point)], quantity)
        notes.append(f"{times_text(times)}inspect {point}")
        if value != 0:
            terms.append(times_text(times) + prism_number(value))
    return ("+".join(terms) if terms else "0"), " + ".join(notes)


def _success_expr(table: AbstractionTable, charge: RouteCharge) -> str:
    """PRISM expression of P(every leg of the charge succeeds): ``1``, ``0.99``, ``pow(0.99,V)``."""
    factors = []
    for origin, target, times in charge.legs:
        prob = table.legs[(charge.robot_type, origin, target)].success_prob
        if prob != 1:
            power = {ONCE: None, EVERY_ROUND: "V", ALL_BUT_ONE_ROUND: "V-1"}[times]
            number = prism_number(prob)
            factors.append(number if power is None else f"pow({number},{power})")
    return "*".join(factors) if factors else "1"


def _select(var: str, cases: Mapping[int, str], default: str) -> str:
    """``(var=1 ? a : (var=2 ? b : default))``; the bare value when every case agrees."""
    if cases and len(set(cases.values())) == 1 and default in cases.values():
        return default
    text = default
    for value, expr in reversed(list(cases.items())):
        text = f"({var}={value} ? {expr} : {text})"
    return text


def _raise_to(value: str, levels: Sequence[int], beyond: str) -> str:
    """``value`` raised to the least of ``levels`` (ascending) at or above it, else ``beyond``."""
    text = beyond
    for level in reversed(levels):
        text = f"({value}<={level} ? {level} : {text})"
    return text


def _times(*factors: str) -> str:
    kept = [f for f in factors if f != "1"]
    return "*".join(kept) if kept else "1"


def _one_of(var: str, values: Sequence[int], every: Sequence[int]) -> str:
    """Guard ``var`` in ``values``, written ``var>0`` when ``values`` are all of ``every``."""
    if list(values) == list(every):
        return f"{var}>0"
    return "(" + " | ".join(f"{var}={v}" for v in values) + ")"


class _RouteCharges:
    """Every charge the allocation encoding can make for each robot type, and what an open
    route may still need (in battery counter units).

    ``first[(t, p)]``, ``after[(t, l, p)]`` (p right after l), ``close[(t, f, l)]`` (a route
    from f to l, ``f == l``: one point); a missing leg leaves the charge out.
    """

    def __init__(self, table: AbstractionTable, resolution: Fraction, budget_units: int) -> None:
        self.table = table
        self.index = {p: i + 1 for i, p in enumerate(table.points)}
        self.resolution = resolution
        self.budget = budget_units
        self.served = {
            t: [p for p in table.points if table.serves(t, p)] for t in table.robot_types
        }
        self.first: dict[tuple[str, str], RouteCharge] = {}
        self.after: dict[tuple[str, str, str], RouteCharge] = {}
        self.close: dict[tuple[str, str, str], RouteCharge] = {}
        for t, mine in self.served.items():
            for i, p in enumerate(mine):
                self.first[(t, p)] = first_charge(table, t, p)
                for q in mine[i:]:
                    if q != p and (c := next_charge(table, t, p, q)) is not None:
                        self.after[(t, p, q)] = c
                    if (c := close_charge(table, t, p, q)) is not None:
                        self.close[(t, p, q)] = c
        self._need: dict[tuple[str, str, str, int], frozenset[int]] = {}

    def units(self, charge: RouteCharge) -> int:
        return _units(charge.energy_exact, self.resolution)

    def universal(self) -> bool:
        """Every type serves every point along every leg (then no guard can strand a point)."""
        points = self.table.points
        return all(len(mine) == len(points) for mine in self.served.values()) and all(
            (t, a, b) in self.after and (t, a, b) in self.close
            for t in self.served
            for i, a in enumerate(points)
            for b in points[i + 1 :]
        )

    def can_continue(self, t: str, p: str) -> bool:
        """Whether a route may stay open at p: a later point after it, and a later closing."""
        later = [q for q in self.served[t] if self.index[q] > self.index[p]]
        return any((t, p, q) in self.after for q in later) and any(
            (t, f, q) in self.close for q in later for f in self.served[t]
        )

    def most(self, t: str) -> tuple[dict[int, int], int]:
        """Most units each point can cost the type (by index), and the dearest closing."""
        per_point = {}
        for p in self.served[t]:
            into = [self.units(self.first[(t, p)])]
            into += [self.units(c) for (u, _, q), c in self.after.items() if u == t and q == p]
            per_point[self.index[p]] = max(into)
        closes = [self.units(c) for (u, _, _), c in self.close.items() if u == t]
        return per_point, max(closes, default=0)

    def need(self, t: str, last: str, first: str, from_index: int) -> frozenset[int]:
        """Units an open route (first point ``first``, last ``last``) may still be charged,
        one value per way to finish it within the budget on points of index >= from_index."""
        key = (t, last, first, from_index)
        if key not in self._need:
            found: set[int] = set()
            for r in self.served[t]:
                i = self.index[r]
                if i < from_index or i <= self.index[last] or (t, last, r) not in self.after:
                    continue
                step = self.units(self.after[(t, last, r)])
                if (t, first, r) in self.close:
                    found.add(step + self.units(self.close[(t, first, r)]))
                found |= {step + n for n in self.need(t, r, first, i + 1)}
            self._need[key] = frozenset(n for n in found if n <= self.budget)
        return self._need[key]

    def levels(self, t: str, last: str, firsts: Sequence[str], from_index: int) -> list[int]:
        """Counter values at which an open route's future changes: ``budget - need``, over the
        first points it may have (a superset of thresholds merges only equal futures)."""
        return sorted({self.budget - n for f in firsts for n in self.need(t, last, f, from_index)})


def write_route_model(table: AbstractionTable, options: EncodingOptions) -> PrismModel:
    """The allocation encoding: point by point, which robot serves it, on a route in table order.

    Robot r's route is its points ``a1 < ... < am`` in table order, V rounds cyclically
    (``bounds.route_of``). At stage k the scheduler gives point k to a robot and says whether
    it is the robot's last point. Charges (``bounds``): a first point ``depot->p + V*inspect
    p``, a further one ``V*(last->p) + V*inspect p``, and with the last point the closing legs
    (``V-1`` times ``p->first`` and ``p->depot``; one point: the rest of its sorties). A leg
    traversed n times succeeds with ``P**n``.

    State: per robot its first and last point (first = -1 once its route is closed, which
    forgets both) and, where the budget can bind, a battery counter. Guards that lose no
    allocation keep it small: a route stays open only if it will get another point (at most
    as many open routes as points to come); a route closes only while robots that can serve
    every point to come remain; same-type robots start in fleet order (symmetry); a point is
    taken only if the route can still be finished within the budget. Counters are raised to
    the next value at which the route's future changes (``_RouteCharges.levels``).
    """
    points = table.points
    n_points = len(points)
    index = {p: i + 1 for i, p in enumerate(points)}
    robot_ids = table.robot_ids
    resolution = exact_decimal(options.battery_resolution_pct)
    budget_units = floor(exact_decimal(table.battery_budget_pct) / resolution)
    charges = _RouteCharges(table, resolution, budget_units)
    units, served = charges.units, charges.served
    first, after, close = charges.first, charges.after, charges.close

    # Battery counters (fleet order): only for robots that could overspend whatever they get.
    counters: list[str] = []
    if options.enforce_battery:
        for rid, t in table.robots:
            per_point, dearest_close = charges.most(t)
            if served[t] and sum(per_point.values()) + dearest_close > budget_units:
                counters.append(rid)
    # An assignment can strand a point (its robot's guards refuse it): such states must block.
    can_block = bool(counters) or not charges.universal() or options.assignment is not None

    active = [(rid, t) for rid, t in table.robots if served[t]]
    predecessor: dict[str, str] = {}  # robots of one type start in fleet order (symmetry)
    seen_type: dict[str, str] = {}
    for rid, t in active:
        if t in seen_type:
            predecessor[rid] = seen_type[t]
        seen_type[t] = rid
    types_active = list(dict.fromkeys(t for _, t in active))

    lines = _budget_header(table, Encoding.ALLOCATION, points, counters, budget_units, options)
    res_text = prism_number(options.battery_resolution_pct)
    lines += [
        "",
        "// Robot r serves its points on one route, in the order above, V rounds cyclically:",
        "// depot -> a1 -> ... -> am -> a1 -> ... -> am -> depot (one point: depot -> a -> depot,"
        " V times).",
        "// first_r / last_r: index of its first / last point so far ("
        + ", ".join(f"{p} = {i}" for p, i in index.items())
        + "); 0 = none yet; first_r = -1: route closed.",
        "formula open_routes = "
        + ("+".join(f"(last_{rid}>0?1:0)" for rid, _ in active) or "0")
        + "; // routes that will take another point",
    ]
    for t in types_active:
        lines.append(
            f"formula alive_{t} = "
            + "+".join(f"(first_{rid}>=0?1:0)" for rid, u in active if u == t)
            + f"; // {t} robots whose route is not closed"
        )
    lines.append(
        "formula complete = stage=K; // every point decided; the guards have closed every route"
    )
    # used_<r> entering stage m while r's route stays open: raised to its next level
    lifts: dict[tuple[str, int], str] = {}
    for rid, t in active:
        if rid not in counters:
            continue
        for m in range(1, n_points):
            cases = {}
            for q in served[t]:
                if index[q] < m:
                    firsts = [f for f in served[t] if index[f] <= index[q]]
                    levels = charges.levels(t, q, firsts, m + 1)
                    cases[index[q]] = _raise_to(f"used_{rid}", levels, f"BUDGET_{rid}")
            if cases:
                name = f"lift_{rid}_{m}"
                lifts[(rid, m)] = name
                lines.append(
                    f"formula {name} = {_select(f'last_{rid}', cases, f'used_{rid}')}; "
                    f"// used_{rid} entering stage {m}, raised to the next level at which its "
                    "route's future changes"
                )
    formulas_at = len(lines)
    formulas: list[str] = []  # charges that depend on the state, written once known
    lines += [
        "",
        "module allocation",
        "  failed : bool init false; // a leg failed: the mission aborted",
        "  stage : [0..K] init 0; // how many points are decided",
    ]
    for rid, t in active:
        lines.append(f"  first_{rid} : [-1..K] init 0; // first point of {rid} ({t})")
        lines.append(
            f"  last_{rid} : [0..K] init 0; // last point of {rid} while its route is open"
        )
    for rid in counters:
        lines.append(
            f"  used_{rid} : [0..BUDGET_{rid}] init 0; // energy charged to {rid}'s open route, "
            f"units of {res_text} %, each charge rounded up"
        )
    lines += [
        "  // [serve_<p>_<r>]: r serves p and its route stays open (at most as many open routes",
        "  // as points still to come); [serve_<p>_<r>_last]: p is r's last point, its route",
        "  // closes (only while robots that can serve every point to come remain).",
    ]
    if counters:
        lines += [
            "  // A point is taken only if the route can still be finished within the budget; a",
            "  // counter is raised to the next level at which its route's future changes (the",
            "  // lift_ formulas): states with equal futures merge. A closed route's counter is 0.",
        ]
    if predecessor:
        lines.append(
            "  // Robots of one type are interchangeable: each starts only after the previous "
            "one of its type."
        )
    reset = "&".join(
        ["(failed'=true)", "(stage'=0)"]
        + [f"({x}_{rid}'=0)" for rid, _ in active for x in ("first", "last")]
        + [f"(used_{rid}'=0)" for rid in counters]
    )
    commands: dict[str, Command] = {}
    energy: dict[str, list[tuple[str, ...]]] = {rid: [] for rid in robot_ids}
    risk: dict[str, list[tuple[str, ...]]] = {rid: [] for rid in robot_ids}

    def reward(rid: str, label: str, where: str, charge: RouteCharge) -> None:
        for store, quantity in ((energy, "energy_pct"), (risk, "risk")):
            expr, note = _charge_items(table, charge, quantity)
            store[rid].append((label, expr, note, where))

    def emit(label: str, k: int, guard: str, prob: str, ok: str, guards: list[str]) -> None:
        guards.append(guard)
        update = ok if prob == "1" else _success(prob, ok, reset)
        lines.append(f"  [{label}] !failed & stage={k} & {guard} -> {update};")

    def lift_others(rid: str, stage: int) -> str:
        """Updates of the other robots' counters entering ``stage``."""
        return "".join(
            f"&(used_{other}'={lifts[(other, stage)]})"
            for other, _ in active
            if other != rid and (other, stage) in lifts
        )

    for k, p in enumerate(points):
        idx = k + 1  # the stage entered
        lines.append("")
        lines.append(f"  // {p}: which robot makes its V visits; is it that robot's last point?")
        guards: list[str] = []
        # type sets that must keep a robot whose route is not closed: the servers of a point
        keep = sorted({tuple(t for t in types_active if table.serves(t, q)) for q in points[idx:]})
        for rid, t in active:
            if not table.serves(t, p):
                continue
            if options.assignment is not None and options.assignment.get(p) != rid:
                continue  # the allocation under verification gives p to another robot
            counted = rid in counters
            used = f"used_{rid}"
            start = f"first_{rid}=0" + (
                f" & first_{predecessor[rid]}!=0" if rid in predecessor else ""
            )
            before = [index[q] for q in served[t] if index[q] < idx]
            prevs = [i for i in before if (t, points[i - 1], p) in after]
            firsts = [i for i in before if (t, points[i - 1], p) in close]
            alive = [
                "+".join(f"alive_{u}" for u in s) + ">=2" for s in keep if t in s
            ]  # >= 2: this robot and another
            label_open, label_last = f"serve_{p}_{rid}", f"serve_{p}_{rid}_last"
            others = lift_others(rid, idx)
            stays = charges.can_continue(t, p)

            # first point, the route stays open (a robot that has not started has used 0)
            charge = first[(t, p)]
            levels = charges.levels(t, p, [p], idx + 1) if counted else []
            fits = [level for level in levels if level >= units(charge)]
            if stays and (fits or not counted):
                guard = f"{start} & open_routes<={n_points - idx - 1}"
                ok = f"(stage'={idx})&(first_{rid}'={idx})&(last_{rid}'={idx})"
                if counted:
                    ok += f"&({used}'={fits[0]})"
                emit(label_open, k, guard, _success_expr(table, charge), ok + others, guards)
                reward(rid, label_open, f"first_{rid}=0", charge)
            # a further point, the route stays open
            earlier = [q for q in served[t] if index[q] < idx]
            levels = charges.levels(t, p, earlier, idx + 1) if counted else []
            steps = {i: after[(t, points[i - 1], p)] for i in prevs}
            step_units = f"to_{p}_{rid}"  # a formula: the units of the step into p
            if counted and prevs and (stays or firsts):
                cost = _select(f"last_{rid}", {i: str(units(c)) for i, c in steps.items()}, "0")
                formulas.append(
                    f"formula {step_units} = {cost}; // units charged to {rid} for {p} after "
                    "its last point"
                )
            step_prob = _select(
                f"last_{rid}", {i: _success_expr(table, c) for i, c in steps.items()}, "1"
            )
            if stays and prevs and (levels or not counted):
                guard = f"{_one_of(f'last_{rid}', prevs, before)} & open_routes<={n_points - idx}"
                ok = f"(stage'={idx})&(last_{rid}'={idx})"
                if counted:
                    value = f"{used}+{step_units}"
                    guard += f" & {value}<={levels[-1]}"
                    ok += f"&({used}'={_raise_to(value, levels[:-1], str(levels[-1]))})"
                emit(label_open, k, guard, step_prob, ok + others, guards)
                for i, c in steps.items():
                    reward(rid, label_open, f"last_{rid}={i}", c)
            # first and last point: V sorties
            closing = close.get((t, p, p))
            if closing is not None and (
                not counted or units(charge) + units(closing) <= budget_units
            ):
                guard = " & ".join([start, f"open_routes<={n_points - idx}", *alive])
                prob = _times(_success_expr(table, charge), _success_expr(table, closing))
                emit(
                    label_last, k, guard, prob, f"(stage'={idx})&(first_{rid}'=-1)" + others, guards
                )
                reward(rid, label_last, f"first_{rid}=0", charge)
                reward(rid, label_last, f"first_{rid}=0", closing)
            # a further and last point: its charge and the closing legs back to the first point
            if prevs and firsts:
                closings = {i: close[(t, points[i - 1], p)] for i in firsts}
                guard = " & ".join(
                    [_one_of(f"last_{rid}", prevs, before)]
                    + ([] if firsts == before else [_one_of(f"first_{rid}", firsts, before)])
                    + alive
                )
                ok = f"(stage'={idx})&(first_{rid}'=-1)&(last_{rid}'=0)"
                if counted:
                    back = f"close_{p}_{rid}"
                    cost = _select(
                        f"first_{rid}", {i: str(units(c)) for i, c in closings.items()}, "0"
                    )
                    formulas.append(
                        f"formula {back} = {cost}; // units of {rid}'s closing legs from {p}"
                    )
                    guard += f" & {used}+{step_units}+{back}<=BUDGET_{rid}"
                    ok += f"&({used}'=0)"
                back_prob = _select(
                    f"first_{rid}", {i: _success_expr(table, c) for i, c in closings.items()}, "1"
                )
                emit(label_last, k, guard, _times(step_prob, back_prob), ok + others, guards)
                for i, c in steps.items():
                    reward(rid, label_last, f"last_{rid}={i}", c)
                for i, c in closings.items():
                    reward(rid, label_last, f"first_{rid}={i}", c)
            for label, closes in ((label_open, False), (label_last, True)):
                if any(entry[0] == label for entry in energy[rid]):
                    commands[label] = Command(label, rid, "", p, closes_route=closes)
        if can_block:
            stuck = " & ".join([f"!failed & stage={k}"] + [f"!({g})" for g in guards])
            lines.append(
                f"  [{BLOCKED}] {stuck} -> true; // no robot can take {p} within the guards"
            )
    _check_unique(list(commands))
    lines[formulas_at:formulas_at] = formulas
    lines.append("")
    lines += _module_end(robot_ids, energy, risk, "legs and inspections of its route")
    return PrismModel(
        encoding=Encoding.ALLOCATION,
        text="\n".join(lines),
        commands=MappingProxyType(commands),
        robot_ids=robot_ids,
        battery_counters=MappingProxyType(
            {rid: budget_units for rid in robot_ids if rid in counters}
        ),
        battery_resolution_pct=options.battery_resolution_pct if counters else None,
        can_block=can_block,
    )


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


# --------------------------------------------------------------------------- properties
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

"""The ``sortie`` encoding: point by point, which robot serves it, charged at its sortie bound."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from math import floor
from types import MappingProxyType

from amarl_sim.abstraction.table import DEPOT, AbstractionTable
from amarl_sim.synthesis.bounds import exact_decimal, sortie_cost
from amarl_sim.synthesis.prism.common import (
    BLOCKED,
    Command,
    Encoding,
    EncodingOptions,
    PrismModel,
    budget_header,
    check_unique,
    counter_units,
    module_end,
    on_success,
    prism_number,
    sum_expr,
)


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
                units = counter_units(sortie_cost(table, rtype, p).energy_exact, resolution)
                if not options.enforce_battery or units <= budget_units:
                    serve_units[(rid, p)] = units
    counters = _counters(table, serve_units, budget_units) if options.enforce_battery else {}
    lines = budget_header(table, Encoding.SORTIE, points, counters, budget_units, options)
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
            update = on_success(name, ok, reset) if name in success_names else ok
            lines.append(f"  [{label}] {guard} -> {update};")
            out = table.legs[(rtype, DEPOT, p)]
            back = table.legs[(rtype, p, DEPOT)]
            dwell = table.dwell[(rtype, p)]
            note = f"V*({DEPOT}->{p} + inspection + {p}->{DEPOT})"
            energy[rid].append(
                (
                    label,
                    f"V*({sum_expr([out.energy_pct, dwell.energy_pct, back.energy_pct])})",
                    note,
                )
            )
            risk[rid].append((label, f"V*({sum_expr([out.risk, dwell.risk, back.risk])})", note))
        if not always_possible:
            can_block = True
            stuck = " & ".join([f"!failed & stage={k}"] + [f"!({g})" for g in budget_guards])
            lines.append(
                f"  [{BLOCKED}] {stuck} -> true; // no robot can serve {p} within its battery"
            )
    check_unique(list(commands))
    lines.append("")
    lines += module_end(robot_ids, energy, risk, "sortie bound per point served")
    return PrismModel(
        encoding=Encoding.SORTIE,
        text="\n".join(lines),
        commands=MappingProxyType(commands),
        robot_ids=robot_ids,
        battery_counters=MappingProxyType({rid: c.budget for rid, c in counters.items()}),
        battery_resolution_pct=options.battery_resolution_pct if counters else None,
        can_block=can_block,
        read_routes=routes_of_sorties,
    )


def routes_of_sorties(
    commands: Mapping[str, Command], robot_ids: Sequence[str], visits: int, path: Sequence[str]
) -> dict[str, list[str]]:
    """Routes where a label means: its robot serves its point with V sorties from the depot."""
    routes: dict[str, list[str]] = {rid: [DEPOT] for rid in robot_ids}
    for label in path:
        if label in commands:  # else the final self-loop
            routes[commands[label].robot_id] += [commands[label].target, DEPOT] * visits
    return routes

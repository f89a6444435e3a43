"""The ``paper`` encoding: the paper's model of robot locations and inspection counters."""

from __future__ import annotations

from types import MappingProxyType

from amarl_sim.abstraction.table import DEPOT, AbstractionTable
from amarl_sim.synthesis.prism.common import (
    Command,
    Encoding,
    EncodingOptions,
    PrismModel,
    check_unique,
    header,
    module_end,
    on_success,
    prism_number,
    sum_expr,
)


def write_paper_model(table: AbstractionTable, options: EncodingOptions) -> PrismModel:
    """The paper's encoding: robot locations, inspection counters, interleaved moves."""
    points = table.points
    index = {DEPOT: 0, **{p: i + 1 for i, p in enumerate(points)}}
    robot_ids = table.robot_ids
    lines = header(table, Encoding.PAPER)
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
                    else on_success(prism_number(leg.success_prob), ok, reset)
                )
                lines.append(f"  [{label}] {guard} -> {update};")
                energy[rid].append((label, sum_expr([leg.energy_pct, dwell.energy_pct]), ""))
                risk[rid].append((label, sum_expr([leg.risk, dwell.risk]), ""))
        for origin in origins[1:]:
            leg = table.legs[(rtype, origin, DEPOT)]
            label = f"{rid}_{origin}_{DEPOT}"
            commands[label] = Command(label, rid, origin, DEPOT)
            ok = f"(loc_{rid}'=AT_{DEPOT})"
            update = (
                ok
                if leg.success_prob == 1
                else on_success(prism_number(leg.success_prob), ok, reset)
            )
            lines.append(f"  [{label}] !failed & loc_{rid}=AT_{origin} -> {update};")
            energy[rid].append((label, sum_expr([leg.energy_pct]), ""))
            risk[rid].append((label, sum_expr([leg.risk]), ""))
    check_unique(list(commands))
    lines.append("")
    lines += module_end(robot_ids, energy, risk, "leg + inspection per visit")
    unserved = [p for p in points if not any(table.serves(t, p) for t in table.robot_types)]
    return PrismModel(
        encoding=Encoding.PAPER,
        text="\n".join(lines),
        commands=MappingProxyType(commands),
        robot_ids=robot_ids,
        can_block=bool(unserved),
    )

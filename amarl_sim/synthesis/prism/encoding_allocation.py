"""The ``allocation`` encoding (the default): point by point, which robot serves it, on one route
per robot in table order, charged the route's legs and inspections as it grows."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from fractions import Fraction
from math import floor
from types import MappingProxyType

from amarl_sim.abstraction.table import AbstractionTable
from amarl_sim.synthesis.bounds import (
    ALL_BUT_ONE_ROUND,
    EVERY_ROUND,
    ONCE,
    RouteCharge,
    close_charge,
    exact_decimal,
    first_charge,
    next_charge,
    route_of,
    times_text,
)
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
)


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
        return counter_units(charge.energy_exact, self.resolution)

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

    lines = budget_header(table, Encoding.ALLOCATION, points, counters, budget_units, options)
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
        update = ok if prob == "1" else on_success(prob, ok, reset)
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
    check_unique(list(commands))
    lines[formulas_at:formulas_at] = formulas
    lines.append("")
    lines += module_end(robot_ids, energy, risk, "legs and inspections of its route")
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
        read_routes=routes_of_points,
    )


def routes_of_points(
    commands: Mapping[str, Command], robot_ids: Sequence[str], visits: int, path: Sequence[str]
) -> dict[str, list[str]]:
    """Routes where a label adds a point to its robot's route, maybe its last: each robot then
    serves its points in that order, V rounds (``bounds.route_of``).

    Raises:
        ValueError: a route is given a point after it closed, or never closes (a bug).
    """
    served: dict[str, list[str]] = {rid: [] for rid in robot_ids}
    closed: set[str] = set()
    for label in path:
        if label not in commands:
            continue  # the final self-loop
        cmd = commands[label]
        if cmd.robot_id in closed:
            raise ValueError(f"{label}: {cmd.robot_id}'s route is already closed")
        served[cmd.robot_id].append(cmd.target)
        if cmd.closes_route:
            closed.add(cmd.robot_id)
    unclosed = sorted(rid for rid, mine in served.items() if mine and rid not in closed)
    if unclosed:
        raise ValueError(f"the routes of {', '.join(unclosed)} are never closed")
    return {rid: list(route_of(served[rid], visits)) for rid in robot_ids}

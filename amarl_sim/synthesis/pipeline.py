"""Stage three end to end: abstraction table -> PRISM -> Storm -> front -> safe allocation.

``synthesise`` is the entry point; ``write_outputs`` (in ``outputs``) puts its result on disk.
The Storm adapter is imported when first needed, so the pure writers load without stormpy.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

from amarl_sim.abstraction.table import AbstractionTable
from amarl_sim.synthesis.allocation import (
    Allocation,
    Infeasibility,
    InfeasibleError,
    Provenance,
    robot_shares,
)
from amarl_sim.synthesis.bounds import stranded_point, stranded_reason, triangle_violations
from amarl_sim.synthesis.candidates import fitting_allocations
from amarl_sim.synthesis.pareto import FrontPoint, supported_front
from amarl_sim.synthesis.prism import (
    LABEL_END,
    TEAM_ENERGY,
    TEAM_RISK,
    Encoding,
    EncodingOptions,
    PrismModel,
    end_reward,
    mission_properties,
    prism_number,
    write_model,
    write_properties,
)
from amarl_sim.synthesis.result import (
    _EXACT_REL_TOL,
    _LIMIT_TOL,
    SynthesisResult,
    _allocation,
    _fmt,
    _front_point,
    _policy_notes,
)
from amarl_sim.synthesis.select import SELECTION_RULES, SelectionRule
from amarl_sim.synthesis.select import select as select_point


def _fitting_choice(
    storm: Any, table: AbstractionTable, options: EncodingOptions, front: list[FrontPoint],
    model: PrismModel, built: Any, selection: dict[str, Any], max_verified: int = 16,
) -> tuple[FrontPoint, PrismModel, Any] | None:
    """The least-risk allocation whose mask envelope fits the limits, verified by Storm.

    Candidates come best first from :func:`fitting_allocations`. One that is a policy of the
    front is taken from it; any other is verified in a model that holds its policies alone
    (``EncodingOptions.assignment``). Either way the Python route values must agree with
    Storm's. None (and ``selection["fallback"]``) when none fits or verifies.
    """
    search = fitting_allocations(table, keep=max_verified)
    selection.update(searched=search.nodes, exhaustive=search.exhaustive,
                     fitting=search.fitting)
    on_front = {}
    for p in front:
        shares = robot_shares(table, model, p.evaluation.path)
        on_front[frozenset((pt, rid) for rid, (pts, _, _) in shares.items() for pt in pts)] = p
    for i, cand in enumerate(search.candidates):
        point = on_front.get(frozenset(cand.assignment.items()))
        restricted, built_r = model, built
        if point is None:
            restricted = write_model(
                table, Encoding.ALLOCATION,
                dataclasses.replace(options, assignment=cand.assignment),
            )
            built_r = storm.build(restricted)
            if float(storm.check(built_r, 'Pmax=? [F "done"]')) <= 0.0:
                continue  # its route does not fit the battery counters (charges rounded up)
            point = _front_point(storm, built_r, table, len(front) + i, 0.0, 1.0)
        ev = point.evaluation
        for rid in table.robot_ids:
            for storm_value, mine in (
                (ev.completed_risk[rid], cand.route_risk.get(rid, 0.0)),
                (ev.completed_energy_pct[rid], cand.route_energy_pct.get(rid, 0.0)),
            ):
                if abs(storm_value - mine) > 1e-6 * max(1.0, abs(mine)):
                    raise storm.RecheckError(
                        f"allocation {cand.assignment}: Storm gives {storm_value!r} for "
                        f"{rid}, the route's sum is {mine!r}"
                    )
        selection.update(fallback=False, verified=i + 1, on_front=restricted is model,
                         envelope_team_risk=cand.envelope_team_risk)
        return point, restricted, built_r
    selection["fallback"] = True
    return None


def _relaxed_best(
    storm: Any, table: AbstractionTable, encoding: str, options: EncodingOptions
) -> dict[str, float] | None:
    """Best team risk and energy, and the battery they need, without the battery guards.

    None when no policy finishes even without them: the table's legs strand a point
    (``_stranded``), and a least-risk policy would never reach "end" to be evaluated.
    """
    relaxed = storm.build(
        write_model(table, encoding, dataclasses.replace(options, enforce_battery=False))
    )
    if float(storm.check(relaxed, f'Pmax=? [F "{LABEL_END}"]')) < 1.0 - 1e-12:
        return None
    out: dict[str, float] = {}
    for key, reward in (("risk", TEAM_RISK), ("energy", TEAM_ENERGY)):
        value, scheduler = storm.solve(relaxed, end_reward(reward))
        out[key] = float(value)
        ev = storm.evaluate_policy(relaxed, scheduler)
        out[f"{key}_battery_left"] = 100.0 - max(ev.completed_energy_pct.values())
    return out


def _stranded(table: AbstractionTable, encoding: str) -> str:
    """The verdict on a table no policy can finish, battery aside: the point it strands."""
    point = stranded_point(table) if encoding == Encoding.ALLOCATION else None
    if point is not None:
        return stranded_reason(table, point)
    return ("no policy serves every point even without the battery limit: the table's legs "
            "leave some point unreachable (fix: add the missing legs, or a robot)")


def synthesise(
    table: AbstractionTable,
    encoding: str = Encoding.ALLOCATION,
    select: str = "min-risk",
    *,
    battery_resolution_pct: float = 1.0,
    multi_objective: bool | None = None,
    exact_check: bool | None = None,
    max_front_solves: int = 64,
    strict: bool = False,
) -> SynthesisResult:
    """Synthesise a safe policy for ``table`` and read its allocation off the scheduler.

    Args:
        table: the abstraction table.
        encoding: ``allocation`` (routes in table order; scalable), ``sortie`` (the any-order
            bound of round trips from the depot), ``paper`` (small maps only) or
            ``compositional`` (the allocation encoding's routes, each robot verified on its own
            model: ``synthesis.compositional``).
        select: selection rule, ``min-risk``, ``min-energy`` or ``balanced`` (see
            ``amarl_sim.synthesis.select``).
        battery_resolution_pct: unit of the battery counters of the allocation and sortie
            encodings (%).
        multi_objective: also run Storm's Pareto and constrained multi-objective queries
            (randomised policies; no scheduler). Default: when the MDP has <= 20,000 states.
        exact_check: re-check the chosen policy and C1-C3 in exact rational arithmetic.
            Default: when the MDP has <= 2,000 states.
        max_front_solves: most weighted-sum solves of the front search.
        strict: raise InfeasibleError (carrying the result) instead of returning an
            infeasible result.

    Raises:
        ValueError: unknown encoding or selection rule.
        InfeasibleError: only with ``strict=True``, when no policy meets the limits.
        RecheckError: the independent re-checks of a policy's values disagree.
    """
    if str(encoding) == "compositional":  # per-robot models and a search, not one MDP
        from amarl_sim.synthesis.compositional import synthesise_compositional

        return synthesise_compositional(table, select, exact_check=exact_check, strict=strict,
                                        battery_resolution_pct=battery_resolution_pct)
    select_rule = str(select)
    if str(select_rule) not in SELECTION_RULES:
        raise ValueError(
            f"unknown selection rule {select_rule!r}; choose one of {sorted(SELECTION_RULES)}"
        )
    from amarl_sim.synthesis import storm  # the engine adapter, loaded on first use

    timings: dict[str, float] = {}
    start = time.perf_counter()
    options = EncodingOptions(battery_resolution_pct=battery_resolution_pct)
    model = write_model(table, encoding, options)
    triangle = triangle_violations(table)
    timings["write"] = time.perf_counter() - start

    built = storm.build(model)
    timings["build"] = built.build_s
    small = built.nr_states <= 20_000
    multi_objective = small if multi_objective is None else multi_objective
    exact_check = built.nr_states <= 2_000 if exact_check is None else exact_check
    specs = mission_properties(table, model, multi_objective=multi_objective)
    by_name = {s.name: s for s in specs}

    t0 = time.perf_counter()
    checks: dict[str, Any] = {}
    for name in ("C1", "end", "C2", "C3"):
        checks[name] = storm.check(built, by_name[name].formula)
    timings["check"] = time.perf_counter() - t0

    reasons: list[str] = []
    front: list[FrontPoint] = []
    selected: FrontPoint | None = None
    model_used, built_used = model, built  # the model the selected policy is a policy of
    selection: dict[str, Any] = {"rule": select_rule}
    allocation: Allocation | None = None
    infeasibility: Infeasibility | None = None
    exact_values: dict[str, str] | None = None
    completable = float(checks["end"]) >= 1.0 - 1e-12
    t0 = time.perf_counter()
    if completable:
        counter = iter(range(10**9))
        front = supported_front(
            lambda w_e, w_r: _front_point(storm, built, table, next(counter), w_e, w_r),
            (float(checks["C2"]), float(checks["C3"])),
            max_solves=max_front_solves,
        )
        front = [dataclasses.replace(p, index=i) for i, p in enumerate(front)]
    timings["front"] = time.perf_counter() - t0

    if not completable:
        unserved = [
            p for p in table.points if not any(table.serves(t, p) for t in table.robot_types)
        ]
        if unserved:
            reasons.append(f"no robot type of the fleet serves {', '.join(unserved)}")
            infeasibility = Infeasibility(tuple(reasons))
        elif (relaxed := _relaxed_best(storm, table, model.encoding, options)) is None:
            reasons.append(_stranded(table, model.encoding))
            infeasibility = Infeasibility(tuple(reasons))
        else:
            charged = "sortie bounds" if model.encoding == Encoding.SORTIE else "routes"
            reasons.append(
                f"no allocation keeps every robot's battery at or above "
                f"{prism_number(table.min_battery_pct)} % ({charged}, counters in units of "
                f"{prism_number(battery_resolution_pct)} %)"
            )
            if relaxed["risk"] > table.max_risk + _LIMIT_TOL:
                reasons.append(
                    f"even without the battery limit the least team risk "
                    f"{relaxed['risk']:.6g} exceeds the bound {table.max_risk:g}"
                )
            infeasibility = Infeasibility(
                tuple(reasons),
                best_risk=relaxed["risk"],
                best_energy_pct=relaxed["energy"],
                best_min_battery_left_pct=max(
                    relaxed["risk_battery_left"], relaxed["energy_battery_left"]
                ),
            )
    else:
        try:
            if select_rule == SelectionRule.MIN_RISK and model.encoding == Encoding.ALLOCATION:
                t1 = time.perf_counter()
                chosen = _fitting_choice(storm, table, options, front, model, built, selection)
                timings["envelope_search"] = time.perf_counter() - t1
                if chosen is not None:
                    selected, model_used, built_used = chosen
            if selected is None:
                # The paper's rule on Storm's front (and the fallback of envelope-aware min-risk).
                rule = (
                    SelectionRule.PAPER_MIN_RISK
                    if select_rule == SelectionRule.MIN_RISK
                    else select_rule
                )
                selected = select_point(front, rule)
        except InfeasibleError as err:
            info = err.infeasibility
            reasons = list(info.reasons)
            if float(checks["C3"]) > table.max_risk + _LIMIT_TOL:
                reasons.append(
                    f"the least expected team risk {float(checks['C3']):.6g} exceeds "
                    f"the bound {table.max_risk:g}"
                )
            if not any(p.battery_ok for p in front):
                reasons.append(
                    f"every policy on the front leaves some robot below "
                    f"{prism_number(table.min_battery_pct)} % battery"
                    + (
                        " (the paper encoding checks batteries on the front only; the "
                        "allocation and sortie encodings keep them in the state)"
                        if model.encoding == Encoding.PAPER
                        else ""
                    )
                )
            infeasibility = dataclasses.replace(
                info,
                reasons=tuple(reasons),
                best_risk=float(checks["C3"]),
                best_energy_pct=float(checks["C2"]),
            )

    t0 = time.perf_counter()
    if multi_objective:
        for name in ("pareto", "bounded"):
            if name in by_name:
                checks[name] = storm.check(built, by_name[name].formula)
    timings["multi"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    if exact_check:
        exact_built = storm.build(model, exact=True)
        exact_values = {}
        for name in ("C1", "end", "C2", "C3"):
            value = storm.check(exact_built, by_name[name].formula)
            _agree(name, value, checks[name])
            exact_values[name] = str(value)
        if selected is not None:
            exact_used = exact_built if model_used is model else storm.build(model_used, exact=True)
            values = storm.exact_policy_values(exact_used, built_used, selected.scheduler)
            ev = selected.evaluation
            reported = {
                TEAM_ENERGY: ev.team_energy_pct,
                TEAM_RISK: ev.team_risk,
                "p_done": ev.p_done,
            }
            for rid in table.robot_ids:
                reported[f"energy_{rid}"] = ev.energy_pct[rid]
                reported[f"risk_{rid}"] = ev.risk[rid]
            for name, value in values.items():
                _agree(f"selected policy {name}", value, reported[name])
                exact_values[f"selected.{name}"] = str(value)
    timings["exact"] = time.perf_counter() - t0

    results = {name: _fmt(value) for name, value in checks.items()}
    notes: list[str] = []
    if selected is not None:
        provenance = Provenance(
            world=table.world,
            world_hash=table.world_hash,
            fleet_hash=table.fleet_hash,
            encoding=model.encoding,
            stormpy_version=storm.STORMPY_VERSION,
            properties=tuple(s.formula for s in specs) + (end_reward(selected.reward_model),),
            states=built_used.nr_states,
            transitions=built_used.nr_transitions,
            choices=built_used.nr_choices,
            reward_model=selected.reward_model,
            weight_energy=selected.weight_energy,
            weight_risk=selected.weight_risk,
            rechecked=True,
            exact=exact_values,
        )
        allocation = _allocation(
            table, model_used, selected, str(select_rule), provenance, triangle, selection
        )
        notes += _policy_notes(allocation, selected)
    else:
        notes.append("INFEASIBLE: " + (infeasibility.describe() if infeasibility else ""))
    if triangle:
        notes.append(
            f"WARNING: {len(triangle)} triangle-inequality violation(s): "
            + "; ".join(v.describe() for v in triangle[:5])
        )
    props_text = write_properties(table, model, specs, results, notes)
    timings["total"] = time.perf_counter() - start
    result = SynthesisResult(
        table=table,
        encoding=model.encoding,
        rule=str(select_rule),
        model=model,
        props_text=props_text,
        properties=specs,
        checks=checks,
        front=tuple(front),
        selected=selected,
        allocation=allocation,
        infeasibility=infeasibility,
        triangle=triangle,
        states=built.nr_states,
        transitions=built.nr_transitions,
        choices=built.nr_choices,
        timings=timings,
        exact=exact_values,
    )
    if strict and allocation is None:
        raise InfeasibleError(infeasibility or Infeasibility(("infeasible",)), result)
    return result


def _agree(name: str, exact: Any, approx: Any) -> None:
    from amarl_sim.synthesis.storm import RecheckError

    a, b = float(exact), float(approx)
    if abs(a - b) > _EXACT_REL_TOL * max(1.0, abs(a)):
        raise RecheckError(f"{name}: exact arithmetic gives {a!r}, floating point {b!r}")



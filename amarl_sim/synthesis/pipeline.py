"""Stage three end to end: abstraction table -> PRISM -> Storm -> front -> safe allocation.

``synthesise`` is the entry point; ``write_outputs`` (in ``outputs``) puts its result on disk.
The Storm adapter is imported when first needed, so the pure writers load without stormpy.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any

from amarl_sim.abstraction.table import AbstractionTable, MissingLegError
from amarl_sim.synthesis.allocation import (
    Allocation,
    Infeasibility,
    InfeasibleError,
    Provenance,
    RobotAllocation,
    robot_shares,
)
from amarl_sim.synthesis.bounds import TriangleViolation, triangle_violations
from amarl_sim.synthesis.candidates import fitting_allocations
from amarl_sim.synthesis.envelope import envelope
from amarl_sim.synthesis.pareto import FrontPoint, supported_front
from amarl_sim.synthesis.prism import (
    TEAM_ENERGY,
    TEAM_RISK,
    Encoding,
    EncodingOptions,
    PrismModel,
    PropertySpec,
    end_reward,
    mission_properties,
    prism_number,
    write_model,
    write_properties,
)
from amarl_sim.synthesis.select import SELECTION_RULES, SelectionRule
from amarl_sim.synthesis.select import select as select_point
from amarl_sim.synthesis.shield import Shield, refused_step

# Limits are checked with this much slack for floating-point noise in the verified values.
_LIMIT_TOL = 1e-9
# Agreement required between the float and the exact computation of a value.
_EXACT_REL_TOL = 1e-6


@dataclass(frozen=True)
class SynthesisResult:
    """Everything stage three produced for one table.

    Args:
        table: the abstraction table.
        encoding: the encoding used.
        rule: the selection rule.
        model: the written PRISM model (``model.text``).
        props_text: the properties file, every property with its ``// RESULT:``.
        properties: the properties in it.
        checks: property name -> value (``pareto`` is a list of (energy, risk) vertices).
        front: the deterministic front, by increasing team energy.
        selected: the chosen front point, or None if infeasible.
        allocation: the allocation read off the chosen policy, or None if infeasible.
        infeasibility: why no policy is safe, or None.
        triangle: triangle-inequality violations of the table (sortie bound not guaranteed).
        states: states of the MDP.
        transitions: transitions of the MDP.
        choices: choices of the MDP.
        timings: phase -> seconds (``write``, ``build``, ``check``, ``front``, ``multi``,
            ``exact``, ``total``).
        exact: exact-arithmetic values of the chosen policy and of C1-C3 (fractions as
            strings), or None when the model was too large for them.
    """

    table: AbstractionTable
    encoding: str
    rule: str
    model: PrismModel
    props_text: str
    properties: tuple[PropertySpec, ...]
    checks: Mapping[str, Any]
    front: tuple[FrontPoint, ...]
    selected: FrontPoint | None
    allocation: Allocation | None
    infeasibility: Infeasibility | None
    triangle: tuple[TriangleViolation, ...]
    states: int
    transitions: int
    choices: int
    timings: Mapping[str, float] = field(default_factory=dict)
    exact: Mapping[str, str] | None = None

    @property
    def feasible(self) -> bool:
        return self.allocation is not None

    @property
    def model_text(self) -> str:
        return self.model.text

    def require_allocation(self) -> Allocation:
        """The allocation, or InfeasibleError with the best achievable values."""
        if self.allocation is None:
            raise InfeasibleError(self.infeasibility or Infeasibility(("infeasible",)), self)
        return self.allocation


def _fmt(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false (no policy meets the constraints)"
    if isinstance(value, list):
        return "[" + ", ".join(f"({e:.6g}, {r:.6g})" for e, r in value) + "]"
    if isinstance(value, Fraction):
        return f"{float(value):.10g}"
    return f"{value:.10g}"


def _front_point(
    storm: Any, built: Any, table: AbstractionTable, index: int, w_e: float, w_r: float
) -> FrontPoint:
    name = f"w{index}"
    storm.add_weighted_reward(built, name, {TEAM_ENERGY: w_e, TEAM_RISK: w_r})
    value, scheduler = storm.solve(built, end_reward(name))
    ev = storm.evaluate_policy(built, scheduler)
    weighted = w_e * ev.team_energy_pct + w_r * ev.team_risk
    if abs(weighted - value) > 1e-6 * max(1.0, abs(value)):
        raise storm.RecheckError(
            f"{name}: scheduler's weighted value {weighted!r} is not the optimum {value!r}"
        )
    budget = table.battery_budget_pct
    return FrontPoint(
        index=index,
        reward_model=name,
        weight_energy=w_e,
        weight_risk=w_r,
        weighted_value=float(value),
        evaluation=ev,
        risk_ok=ev.completed_team_risk <= table.max_risk + _LIMIT_TOL,
        battery_ok=all(e <= budget + _LIMIT_TOL for e in ev.completed_energy_pct.values()),
        scheduler=scheduler,
    )


def _allocation(
    table: AbstractionTable,
    model: PrismModel,
    point: FrontPoint,
    rule: str,
    provenance: Provenance,
    triangle: tuple[TriangleViolation, ...],
    selection: Mapping[str, Any] | None = None,
) -> Allocation:
    ev = point.evaluation
    shares = robot_shares(table, model, ev.path)
    robots = []
    missing = []
    bounded = []  # robots whose share is too large for the exact envelope programme
    for rid, rtype in table.robots:
        points, visits, route = shares[rid]
        shared = {
            p for other, (_, v, _) in shares.items() if other != rid for p, n in v.items() if n > 0
        }
        try:
            env = envelope(table, rid, visits, shared=shared)
        except MissingLegError as exc:
            env = None
            missing.append(str(exc))
        if env is not None and not env.exact:
            bounded.append(rid)
        robots.append(
            RobotAllocation(
                robot_id=rid,
                robot_type=rtype,
                points=points,
                visits=visits,
                route=route,
                energy_pct=ev.energy_pct[rid],
                risk=ev.risk[rid],
                completed_energy_pct=ev.completed_energy_pct[rid],
                completed_risk=ev.completed_risk[rid],
                battery_left_pct=100.0 - ev.completed_energy_pct[rid],
                mask_risk=env.risk if env else None,
                mask_risk_route=env.risk_route if env else (),
                mask_energy_pct=env.energy_pct if env else None,
                mask_energy_route=env.energy_route if env else (),
            )
        )
    mask_team_risk = None if missing else sum(r.mask_risk for r in robots)
    budget = table.battery_budget_pct
    mask_battery_ok = not missing and all(
        r.mask_energy_pct <= budget + _LIMIT_TOL for r in robots if r.points
    )
    fits = mask_team_risk is not None and mask_team_risk <= table.max_risk + _LIMIT_TOL
    fits = fits and mask_battery_ok
    notes = []
    if model.encoding == Encoding.ALLOCATION:
        notes.append(
            "the verified values are those of each robot's listed route (its points in table "
            "order, V rounds cyclically); a learner masked to its share of the visits may make "
            "them in another order (going home early only when no point of its share is open): "
            "mask_risk bounds every such route (synthesis.envelope)"
        )
    refused = _shield_refusals(table, robots)
    if refused:
        notes.append(
            "WARNING: the runtime shield refuses the verified route of "
            + ", ".join(f"{rid} at {step}" for rid, step in refused)
            + ": it reserves the way home straight from every point, which there costs more "
            "than the rest of the route; shielded episodes of this allocation stop short of "
            "completing it"
        )
    if bounded:
        notes.append(
            f"the mask envelope of {', '.join(bounded)} is an upper bound, not the worst route "
            "itself: its share has more states than the exact programme solves "
            "(synthesis.envelope.MAX_ROUTE_STATES)"
        )
    if mask_team_risk is None:
        notes.append("WARNING: no mask envelope: " + "; ".join(missing))
    elif mask_team_risk > table.max_risk:
        notes.append(
            f"WARNING: the AMARL mask allows routes with expected team risk up to "
            f"{mask_team_risk:.4g}, above the bound {table.max_risk:g}: the verified route keeps "
            "the bound, a learner exploring other orders may not"
        )
    else:
        notes.append(
            f"every route the AMARL mask allows has team risk at most "
            f"{mask_team_risk:.4g}, within the bound {table.max_risk:g}"
        )
    if not missing and not mask_battery_ok:
        low = [r.robot_id for r in robots if r.points and r.mask_energy_pct > budget + _LIMIT_TOL]
        notes.append(
            f"WARNING: the AMARL mask allows routes that leave {', '.join(low)} below the "
            f"battery minimum {table.min_battery_pct:g} % (most energy "
            + ", ".join(
                f"{r.robot_id} {r.mask_energy_pct:.4g} %" for r in robots if r.robot_id in low
            )
            + f", budget {budget:g} %)"
        )
    selection = dict(selection or {"rule": rule})
    if selection.get("fallback"):
        notes.append(
            "WARNING: no allocation's AMARL mask fits the limits "
            f"({selection.get('searched', 'the')} search {'over every allocation' if selection.get('exhaustive') else 'stopped early'}): "
            "selected by the paper's rule (least verified team risk on Storm's front); "
            "the guarantee holds for AMARL with the shield only"
        )
    if not fits:
        notes.append(
            "the AMARL mask alone does not keep every limit: run it with the runtime shield "
            "(method amarl-shield)"
        )
    if triangle:
        notes.append(
            "WARNING: the table breaks the triangle inequality through the depot"
            + (
                "; the sortie bounds hold for the sortie routes only, not for every order"
                if model.encoding == Encoding.SORTIE
                else ""
            )
        )
    return Allocation(
        robots=tuple(robots),
        team_energy_pct=ev.team_energy_pct,
        team_risk=ev.team_risk,
        p_done=ev.p_done,
        max_risk=table.max_risk,
        min_battery_pct=table.min_battery_pct,
        completed_team_energy_pct=ev.completed_team_energy_pct,
        completed_team_risk=ev.completed_team_risk,
        risk_margin=table.max_risk - ev.completed_team_risk,
        battery_margin_pct=min(r.battery_left_pct for r in robots) - table.min_battery_pct,
        rule=rule,
        triangle_violations=tuple(v.describe() for v in triangle),
        provenance=provenance,
        notes=tuple(notes),
        mask_team_risk=mask_team_risk,
        requires_shield=not fits,
        selection=selection,
        table_basis=table.basis,
    )


def _shield_refusals(
    table: AbstractionTable, robots: list[RobotAllocation]
) -> list[tuple[str, str]]:
    """The robots whose verified route the runtime shield (``shield.refused_step``, budgets as
    ``amarl train --method amarl-shield`` sets them) refuses a step of, with that step."""
    shield = Shield.of_allocation(table, {r.robot_id: dict(r.visits) for r in robots},
                                  {r.robot_id: r.completed_risk for r in robots},
                                  table.max_risk, table.min_battery_pct)
    out = []
    for r in robots:
        if r.points and (step := refused_step(shield, r.robot_id, r.route)) is not None:
            out.append((r.robot_id, step))
    return out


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
) -> dict[str, float]:
    """Best team risk and energy, and the battery they need, without the battery guards."""
    relaxed = storm.build(
        write_model(table, encoding, dataclasses.replace(options, enforce_battery=False))
    )
    out: dict[str, float] = {}
    for key, reward in (("risk", TEAM_RISK), ("energy", TEAM_ENERGY)):
        value, scheduler = storm.solve(relaxed, end_reward(reward))
        out[key] = float(value)
        ev = storm.evaluate_policy(relaxed, scheduler)
        out[f"{key}_battery_left"] = 100.0 - max(ev.completed_energy_pct.values())
    return out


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
        else:
            relaxed = _relaxed_best(storm, table, model.encoding, options)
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


def _policy_notes(allocation: Allocation, point: FrontPoint) -> list[str]:
    lines = [
        f"Selected policy (rule {allocation.rule}, weighted reward {point.reward_model} = "
        f"{point.weight_energy:.6g}*energy + {point.weight_risk:.6g}*risk), on its induced chain:",
        f"  expected team energy {allocation.team_energy_pct:.10g} %, team risk "
        f"{allocation.team_risk:.10g}, P(done) {allocation.p_done:.10g}",
        f"  if no leg fails: team energy {allocation.completed_team_energy_pct:.10g} %, team risk "
        f"{allocation.completed_team_risk:.10g} (bound {allocation.max_risk:g}, margin "
        f"{allocation.risk_margin:.6g})",
    ]
    for r in allocation.robots:
        lines.append(
            f"  {r.robot_id} ({r.robot_type}): points {', '.join(r.points) or '-'}; energy "
            f"{r.energy_pct:.6g} % (completed {r.completed_energy_pct:.6g} %, battery left "
            f"{r.battery_left_pct:.6g} %), risk {r.risk:.6g}"
        )
        if r.points:
            lines.append(f"    route {' -> '.join(r.route)}")
    return lines

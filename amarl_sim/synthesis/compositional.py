"""Compositional synthesis: each robot's share verified on its own model, the team's values
composed, the allocation found by branch and bound or a mixed-integer programme. Pure apart
from Storm and scipy, both loaded when first needed.

The monolithic ``allocation`` encoding keeps every robot's first and last point (and battery
counter) in one state, so its states grow exponentially in the robots (144,200 at 4 robots x 12
points, docs/synthesis.md). Its costs, though, are sums over robots: a robot's route (its
points in table order, V rounds, ``bounds.route_of``) is charged only that robot's legs and
inspections. So this method splits the work:

1. **Search** (``allocation_search.search_allocations``, pure Python): a depth-first branch
   and bound over the same decisions as the encoding (point by point, which robot serves it
   and whether it is that robot's last point; robots of one type start in fleet order), with
   the encoding's battery guard (each charge rounded up to counter units, the budget down)
   checked on every branch. Its bound on the team risk is exact for the charges made and a
   floor for the rest (the points still to come matched to distinct predecessors, plain and
   with Lagrangian multipliers on the batteries left, and each open route's cheapest closing).
   It is exact when it finishes. Where it stops at ``max_nodes``, a mixed-integer programme
   takes over (``allocation_milp.milp_allocations``, scipy's HiGHS), exact for the fitting
   allocation when it finds one within its budget, and for the fallback exact on the completed
   team risk with a stated gap on the expected one.
2. **Per-robot verification** (Storm): each robot's share is written as its own PRISM model,
   the allocation encoding of a one-robot table holding only its points, with its battery
   counter (:func:`robot_model`), built and checked; its completed risk and energy must equal
   the route's sums, its battery guard must admit the route.
3. **Composition**: the team's completed risk and energy are the sums of the robots' (the risk
   and energy rewards of every encoding are per robot, the team's their sum), and the team's
   probability that no leg fails is the product of the robots'. The expected values of the team
   model (a failed leg aborts the whole mission, so a robot's later charges are lost when
   another robot's leg fails) follow from the robots' charges in stage order:
   ``E = sum_k c_k * prod_{j<k} s_j`` (``c_k`` the charge and ``s_j`` the success probability
   of the decision at point k). A robot's expectation on its own model, where only its own
   failures abort, is at least its expectation in the team model (an abort only stops costs
   accruing), so the sum of the robots' own expectations bounds the team's from above.
4. **Team re-check** (Storm): the chosen allocation is verified once more in the team model
   restricted to it (``EncodingOptions(assignment=...)``, one decision per point: its states
   grow linearly in the points), as the monolithic selection verifies an allocation off its
   front; Storm's values there must equal the composed ones. The allocation is then read off
   that model exactly as the monolithic pipeline reads it, envelope and claim included.

**How the chance statement composes.** Every limit is checked on the completed run (no leg
fails), and there the team's risk is exactly the sum of the robots' route risks, so the team
bound holds iff the robots' verified risks sum to at most it. The claim's probability
statements (``experiments.synth.claim_of``) rest on the table's values: each entry is its mean
times a mission factor, one for the team's risk, one per robot type for energy. The table's
team risk of an allocation, ``rho * sum of the robots' route means``, is the sum of the robots'
table risks, so the same team-level statement (team risk at or under the bound with probability
at least c, at confidence c) is what the composed value supports: it needs no union bound over
robots. Were the robots' risks instead each bounded by its own statement (robot r's risk at
most b_r with probability at least 1 - d_r), their sum would be at most ``sum b_r`` with
probability at least ``1 - sum d_r`` (a union bound, no independence needed); the battery
statements are per robot in either case.

**Selection.** ``min-risk``: as the monolithic encoding's envelope-aware rule, the allocation
of least verified team risk (ties: less energy) among those whose AMARL mask envelope fits the
limits (``candidates``' envelopes, exact to the same share size); where none fits, the
``paper-min-risk`` one, marked as needing the shield. ``paper-min-risk``: the allocation of
least expected team risk (in the team model's abort semantics; ties: less expected energy)
among those within the batteries and the risk bound. Where every leg succeeds surely that is
the monolithic front's least-risk safe policy; where legs may fail the monolithic rule looks
only at the front's vertices, and a safe allocation off the front may be chosen here where the
front's least-risk vertex breaks the bound (the test over random tables finds none).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from amarl_sim.abstraction.table import DEPOT, AbstractionTable
from amarl_sim.synthesis.allocation import Infeasibility, InfeasibleError, Provenance
from amarl_sim.synthesis.allocation_milp import (
    MILP_EXPECTED_S,
    AllocationProgramme,
    milp_allocations,
)
from amarl_sim.synthesis.allocation_search import (
    DEFAULT_MAX_NODES,
    AllocationSearch,
    composed_values,
    search_allocations,
)
from amarl_sim.synthesis.bounds import stranded_point, stranded_reason, triangle_violations
from amarl_sim.synthesis.prism import (
    Encoding,
    EncodingOptions,
    PrismModel,
    end_reward,
    mission_properties,
    prism_number,
    write_model,
    write_properties,
)
from amarl_sim.synthesis.result import SynthesisResult, _allocation, _front_point, _policy_notes
from amarl_sim.synthesis.select import SelectionRule

__all__ = [
    "COMPOSITIONAL",
    "AllocationSearch",
    "CompositionalResult",
    "ShareCheck",
    "composed_values",
    "milp_allocations",
    "robot_model",
    "robot_table",
    "search_allocations",
    "synthesise_compositional",
]

COMPOSITIONAL = "compositional"
"""The method's name, as ``synthesise(encoding=...)`` and ``amarl synth --encoding`` take it."""

# Limits are checked with this much slack for floating-point noise (as in pipeline).
_TOL = 1e-9


def robot_table(table: AbstractionTable, robot_id: str, points: Sequence[str]) -> AbstractionTable:
    """The mission of one robot alone: its points (table order), its type's legs among them and
    the depot, the same limits. Its allocation-encoding model is the robot's own route MDP."""
    rtype = table.robot_type(robot_id)
    keep = set(points) | {DEPOT}
    legs = {key: c for key, c in table.legs.items()
            if key[0] == rtype and key[1] in keep and key[2] in keep}
    dwell = {key: c for key, c in table.dwell.items() if key[0] == rtype and key[1] in keep}
    return AbstractionTable(
        table.world, tuple(p for p in table.points if p in keep), ((robot_id, rtype),),
        table.visits, table.max_risk, table.min_battery_pct, legs, dwell,
        table.world_hash, table.fleet_hash, table.basis,
    )


def robot_model(table: AbstractionTable, robot_id: str, points: Sequence[str],
                battery_resolution_pct: float = 1.0) -> PrismModel:
    """The PRISM model of one robot serving ``points`` alone: the allocation encoding of
    :func:`robot_table`, its battery counter included (exportable, checkable with Storm)."""
    sub = robot_table(table, robot_id, points)
    options = EncodingOptions(battery_resolution_pct=battery_resolution_pct,
                              assignment=dict.fromkeys(sub.points, robot_id))
    return write_model(sub, Encoding.ALLOCATION, options)


@dataclass(frozen=True)
class ShareCheck:
    """One robot's share verified by Storm on its own model.

    Args:
        robot_id: the robot.
        points: its points, table order.
        model: its PRISM model (:func:`robot_model`).
        props_text: its properties with Storm's results.
        states: states of its built model.
        transitions: transitions of its built model.
        completed_risk: its route's risk, every leg completed.
        completed_energy_pct: its route's energy, every leg completed.
        risk: its expected risk on its own model (only its own legs can abort it).
        energy_pct: its expected energy on its own model.
        p_done: the probability that none of its legs fails.
    """

    robot_id: str
    points: tuple[str, ...]
    model: PrismModel
    props_text: str
    states: int
    transitions: int
    completed_risk: float
    completed_energy_pct: float
    risk: float
    energy_pct: float
    p_done: float


@dataclass(frozen=True)
class CompositionalResult(SynthesisResult):
    """A :class:`SynthesisResult` whose ``model`` is the team model restricted to the chosen
    allocation, with each robot's own verified model beside it (``robots``) and the search."""

    robots: tuple[ShareCheck, ...] = ()
    search: Mapping[str, Any] = field(default_factory=dict)

    @property
    def extra_files(self) -> dict[str, str]:
        """Run-folder files beyond the usual ones: each robot's model and properties."""
        out = {}
        for check in self.robots:
            out[f"robots/{check.robot_id}.prism"] = check.model.text
            out[f"robots/{check.robot_id}.props"] = check.props_text
        return out


def _agree(what: str, a: float, b: float) -> None:
    from amarl_sim.synthesis.storm import RecheckError

    if abs(a - b) > 1e-6 * max(1.0, abs(a), abs(b)):
        raise RecheckError(f"{what}: {a!r} against {b!r}")


def _check_share(storm: Any, table: AbstractionTable, rid: str, points: tuple[str, ...],
                 resolution: float) -> ShareCheck:
    """Build and check one robot's own model; its route's values must be the Python sums."""
    from amarl_sim.synthesis.bounds import route_charges

    sub = robot_table(table, rid, points)
    model = robot_model(table, rid, points, resolution)
    built = storm.build(model)
    specs = mission_properties(sub, model, multi_objective=False)
    asked = [s for s in specs if s.name in ("C1", "end", "C2", "C3")]
    results = dict(zip([s.name for s in asked], storm.check_all(built, [s.formula for s in asked]),
                       strict=True))
    if float(results["C1"]) <= 0.0:
        raise storm.RecheckError(
            f"{rid}'s own model admits no run of its route {', '.join(points)}: its battery "
            "guard refuses a share the search admitted")
    point = _front_point(storm, built, sub, 0, 0.0, 1.0)
    ev = point.evaluation
    charges = route_charges(table, table.robot_type(rid), list(points))
    _agree(f"{rid} completed risk (Storm, route sum)", ev.completed_risk[rid],
           sum(c.risk for c in charges))
    _agree(f"{rid} completed energy (Storm, route sum)", ev.completed_energy_pct[rid],
           sum(c.energy_pct for c in charges))
    notes = [f"{rid}'s share verified on its own model: points {', '.join(points)}; completed "
             f"risk {ev.completed_risk[rid]:.10g}, energy {ev.completed_energy_pct[rid]:.10g} %, "
             f"P(no leg fails) {ev.p_done:.10g}"]
    props = write_properties(sub, model, specs, {k: f"{float(v):.10g}" for k, v in results.items()},
                             notes)
    return ShareCheck(rid, points, model, props, built.nr_states, built.nr_transitions,
                      ev.completed_risk[rid], ev.completed_energy_pct[rid], ev.risk[rid],
                      ev.energy_pct[rid], ev.p_done)


def synthesise_compositional(
    table: AbstractionTable,
    select: str = "min-risk",
    *,
    battery_resolution_pct: float = 1.0,
    max_nodes: int = DEFAULT_MAX_NODES,
    exact_check: bool | None = None,
    strict: bool = False,
) -> CompositionalResult:
    """Synthesise ``table`` compositionally (module doc): search, per-robot Storm checks,
    composition, the team re-check; the result reads like ``synthesise``'s.

    Args:
        table: the abstraction table.
        select: ``min-risk`` or ``paper-min-risk``.
        battery_resolution_pct: the battery counters' unit (%).
        max_nodes: the branch and bound's node limit (beyond it: the best found, and its gap).
        exact_check: re-check the chosen allocation's team model in exact arithmetic; default
            when it has at most 2,000 states.
        strict: raise InfeasibleError instead of returning an infeasible result.

    Raises:
        ValueError: a selection rule this method does not implement.
        RecheckError: Storm's values and the composed ones disagree.
    """
    rule = str(select)
    if rule not in (SelectionRule.MIN_RISK, SelectionRule.PAPER_MIN_RISK):
        raise ValueError(
            f"the compositional method selects by 'min-risk' or 'paper-min-risk', not {rule!r}; "
            "for 'min-energy' or 'balanced' use --encoding allocation")
    from amarl_sim.synthesis import storm

    start = time.perf_counter()
    timings: dict[str, float] = {}
    triangle = triangle_violations(table)
    selection: dict[str, Any] = {"rule": rule, "method": COMPOSITIONAL}
    common = dict(battery_resolution_pct=battery_resolution_pct, max_nodes=max_nodes)
    found: AllocationSearch | None = None
    programmes: list[AllocationProgramme] = []  # built when a search first needs it

    def by_programme(mode: str, **options: Any) -> AllocationSearch:
        """The mixed-integer programme's search; one programme for both searches, so that the
        fallback reads the fitting search's uncut solve instead of solving it again."""
        if not programmes:
            programmes.append(AllocationProgramme(
                table, battery_resolution_pct=battery_resolution_pct))
        return milp_allocations(table, mode, battery_resolution_pct=battery_resolution_pct,
                                programme=programmes[0], **options)
    if rule == SelectionRule.MIN_RISK:
        t0 = time.perf_counter()
        fit = search_allocations(table, "fitting", **common)
        selection.update(searched=fit.nodes, exhaustive=fit.exhaustive, engine="branch and bound")
        if not fit.exhaustive:  # too large to finish: the mixed-integer programme
            by_milp = by_programme("fitting")
            selection.update(milp_solves=by_milp.nodes, exhaustive=by_milp.exhaustive,
                             engine="milp")
            if by_milp.points is not None and (fit.objective is None
                                               or by_milp.objective <= fit.objective):
                fit = by_milp
        timings["search_fitting"] = time.perf_counter() - t0
        selection["gap"] = 0.0 if selection["exhaustive"] else fit.gap
        if fit.points is not None:
            found = fit
            selection.update(fallback=False, verified=1, on_front=False)
        else:
            selection["fallback"] = True
    t0 = time.perf_counter()
    if found is None:
        if selection.get("exhaustive") is False:  # a large table: the programme will decide
            common["max_nodes"] = max_nodes // 5
        exp = search_allocations(table, "expected", **common)
        selection.update(expected_searched=exp.nodes, expected_exhaustive=exp.exhaustive,
                         expected_engine="branch and bound")
        lower = exp.lower_bound
        if not exp.exhaustive:  # one solve: the time of a large one, not the loop's
            by_milp = by_programme("expected", time_limit_s=MILP_EXPECTED_S)
            selection.update(expected_engine="branch and bound and milp")
            lower = max(lower, by_milp.lower_bound)
            if by_milp.points is not None and (exp.objective is None
                                               or by_milp.objective < exp.objective):
                exp = by_milp
            if by_milp.points is None and by_milp.exhaustive:
                lower = math.inf  # the programme proved there is none
        timings["search_expected"] = time.perf_counter() - t0
        if exp.points is not None:
            found = exp
            gap = 0.0 if selection["expected_exhaustive"] else max(0.0, exp.objective[0] - lower)
            selection["expected_gap"] = gap
            found = dataclasses.replace(exp, lower_bound=exp.objective[0] - gap,
                                        exhaustive=selection["expected_exhaustive"])
    infeasibility = None
    if found is None:
        infeasibility = _why_infeasible(table, battery_resolution_pct, max_nodes)
    robots: list[ShareCheck] = []
    allocation = selected = None
    model = None
    built_nr = (0, 0, 0)
    checks: dict[str, Any] = {}
    exact_values = None
    specs: tuple = ()
    t0 = time.perf_counter()
    if found is not None:
        for rid in table.robot_ids:
            if found.points[rid]:
                robots.append(_check_share(storm, table, rid, found.points[rid],
                                           battery_resolution_pct))
        composed = composed_values(table, found.points)
        for check in robots:  # the composition: sums of the robots' verified values
            _agree(f"{check.robot_id} completed risk (own model, composition)",
                   check.completed_risk, composed["completed_risk"][check.robot_id])
        model = write_model(table, Encoding.ALLOCATION, EncodingOptions(
            battery_resolution_pct=battery_resolution_pct, assignment=found.assignment))
        built = storm.build(model)
        built_nr = (built.nr_states, built.nr_transitions, built.nr_choices)
        specs = mission_properties(table, model, multi_objective=False)
        asked = [s for s in specs if s.name in ("C1", "end", "C2", "C3")]
        checks.update(zip([s.name for s in asked],
                          storm.check_all(built, [s.formula for s in asked]), strict=True))
        if float(checks["C1"]) <= 0.0:
            raise storm.RecheckError(
                f"the team model restricted to {found.assignment} admits no run; its robots' "
                "own models did")
        selected = _front_point(storm, built, table, 0, 0.0, 1.0)
        ev = selected.evaluation
        for rid in table.robot_ids:
            _agree(f"{rid} expected risk (team model, composition)", ev.risk[rid],
                   composed["risk"][rid])
            _agree(f"{rid} expected energy (team model, composition)", ev.energy_pct[rid],
                   composed["energy_pct"][rid])
            _agree(f"{rid} completed risk (team model, composition)", ev.completed_risk[rid],
                   composed["completed_risk"][rid])
        _agree("P(done) (team model, product over robots)", ev.p_done,
               math.prod(c.p_done for c in robots))
        exact_check = built.nr_states <= 2_000 if exact_check is None else exact_check
        if exact_check:
            exact_built = storm.build(model, exact=True)
            values = storm.exact_policy_values(exact_built, built, selected.scheduler)
            exact_values = {f"selected.{k}": str(v) for k, v in values.items()}
        provenance = Provenance(
            world=table.world, world_hash=table.world_hash, fleet_hash=table.fleet_hash,
            encoding=COMPOSITIONAL, stormpy_version=storm.STORMPY_VERSION,
            properties=tuple(s.formula for s in specs) + (end_reward(selected.reward_model),),
            states=built.nr_states, transitions=built.nr_transitions, choices=built.nr_choices,
            reward_model=selected.reward_model, weight_energy=0.0, weight_risk=1.0,
            rechecked=True, exact=exact_values,
        )
        safe = selected.safe
        if not safe:
            raise storm.RecheckError(
                f"the allocation {found.assignment} the search chose breaks a limit on Storm's "
                "team model")
        allocation = _allocation(table, model, selected, rule, provenance, triangle, selection)
        allocation = _with_note(allocation, _composition_note(robots, found))
    timings["verify"] = time.perf_counter() - t0
    notes = _policy_notes(allocation, selected) if allocation else [
        "INFEASIBLE: " + (infeasibility.describe() if infeasibility else "")]
    if model is None:  # nothing chosen: the props file of the unrestricted team model's text
        model = PrismModel(COMPOSITIONAL, "// no allocation was chosen: nothing to verify\n", {},
                           table.robot_ids)
        props_text = "\n".join(f"// {n}" for n in notes) + "\n"
    else:
        props_text = write_properties(table, model, specs,
                                      {k: f"{float(v):.10g}" for k, v in checks.items()}, notes)
    timings["total"] = time.perf_counter() - start
    result = CompositionalResult(
        table=table, encoding=COMPOSITIONAL, rule=rule, model=model, props_text=props_text,
        properties=tuple(specs), checks=checks, front=(), selected=selected,
        allocation=allocation, infeasibility=infeasibility, triangle=triangle,
        states=built_nr[0], transitions=built_nr[1], choices=built_nr[2], timings=timings,
        exact=exact_values, robots=tuple(robots),
        search={k: v for k, v in selection.items() if k != "rule"},
    )
    if strict and allocation is None:
        raise InfeasibleError(infeasibility or Infeasibility(("infeasible",)), result)
    return result


def _with_note(allocation: Any, note: str) -> Any:
    return dataclasses.replace(allocation, notes=(*allocation.notes, note))


def _composition_note(robots: Sequence[ShareCheck], found: AllocationSearch) -> str:
    states = ", ".join(f"{c.robot_id} {c.states}" for c in robots)
    how = ("exhaustive: optimal" if found.exhaustive else
           f"stopped: within {found.gap:.4g} of the least expected team risk")
    return (f"compositional: each robot's share verified on its own model (states: {states}); "
            f"the team's completed values are their sums, its P(done) their product; "
            f"the search {how}")


def _why_infeasible(table: AbstractionTable, resolution: float, max_nodes: int) -> Infeasibility:
    """The reasons no allocation was chosen, and the best values without the limits."""
    unserved = [p for p in table.points if not any(table.serves(t, p) for t in table.robot_types)]
    if unserved:
        return Infeasibility((f"no robot type of the fleet serves {', '.join(unserved)}",))
    within = search_allocations(table, "expected", battery_resolution_pct=resolution,
                                within_bound=False, max_nodes=max_nodes)
    if within.points is None:
        relaxed = search_allocations(table, "expected", battery_resolution_pct=resolution,
                                     within_bound=False, enforce_battery=False,
                                     max_nodes=max_nodes)
        stranded = stranded_point(table) if relaxed.points is None else None
        if stranded is not None:  # not the battery: the table's legs strand a point
            return Infeasibility((stranded_reason(table, stranded),))
        reasons = [f"no allocation keeps every robot's battery at or above "
                   f"{prism_number(table.min_battery_pct)} % (routes, counters in units of "
                   f"{prism_number(resolution)} %)"
                   + ("" if within.exhaustive else f"; the search stopped at {max_nodes:,} nodes")]
        best = relaxed.objective[0] if relaxed.objective else None
        if best is not None and best > table.max_risk + _TOL:
            reasons.append(f"even without the battery limit the least team risk {best:.6g} "
                           f"exceeds the bound {table.max_risk:g}")
        return Infeasibility(tuple(reasons), best_risk=best)
    return Infeasibility(
        ("no allocation within the batteries keeps the team risk within the bound "
         + ("" if within.exhaustive else f"(the search stopped at {max_nodes:,} nodes)"),
         f"the least expected team risk {within.objective[0]:.6g} exceeds the bound "
         f"{table.max_risk:g}"),
        best_risk=within.objective[0],
    )

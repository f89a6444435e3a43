"""What a synthesis returns, and how an allocation is read off a scheduler's run (its robots'
shares, routes, verified values, envelope and shield checks): shared by the monolithic
synthesis (``pipeline``) and the compositional one (``compositional``)."""

from __future__ import annotations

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
from amarl_sim.synthesis.bounds import TriangleViolation
from amarl_sim.synthesis.envelope import envelope
from amarl_sim.synthesis.pareto import FrontPoint
from amarl_sim.synthesis.prism import (
    TEAM_ENERGY,
    TEAM_RISK,
    Encoding,
    PrismModel,
    PropertySpec,
    end_reward,
)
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

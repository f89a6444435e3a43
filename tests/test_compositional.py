"""The compositional synthesis (``synthesis.compositional``) against the monolithic allocation
encoding on random small tables, its per-robot models re-checked by Storm, its stated gap."""

from __future__ import annotations

import dataclasses
import itertools
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from amarl_sim.abstraction.table import DEPOT, AbstractionTable, DwellCost, OptionCost
from amarl_sim.synthesis import InfeasibleError, synthesise, write_outputs
from amarl_sim.synthesis.allocation_milp import AllocationProgramme
from amarl_sim.synthesis.bounds import stranded_point
from amarl_sim.synthesis.compositional import (
    composed_values,
    milp_allocations,
    robot_model,
    search_allocations,
    synthesise_compositional,
)

FLEETS = [
    (("robot_0", "runner"), ("robot_1", "runner")),
    (("robot_0", "runner"), ("robot_1", "scutum")),
    (("robot_0", "runner"), ("robot_1", "runner"), ("robot_2", "scutum")),
]


@st.composite
def missions(draw):
    """A random mission: 2-5 points, 2-3 robots of one or two types, V 1-3, legs that may fail,
    some point-to-point legs missing, limits that bind or not."""
    n = draw(st.integers(2, 5))
    points = tuple(f"p{i + 1}" for i in range(n))
    robots = draw(st.sampled_from(FLEETS))
    visits = draw(st.integers(1, 3))
    energy = st.floats(0.5, 12.0, allow_nan=False)
    risk = st.floats(0.0, 0.03, allow_nan=False)
    success = st.sampled_from([1.0, 1.0, 0.999, 0.99, 0.97])
    legs, dwell = {}, {}
    for rtype in sorted({t for _, t in robots}):
        for a, b in itertools.permutations((DEPOT, *points), 2):
            if DEPOT not in (a, b) and draw(st.integers(0, 4)) == 0:
                continue  # a missing move
            legs[(rtype, a, b)] = OptionCost(rtype, a, b, round(draw(energy), 3),
                                             round(draw(risk), 5), 10.0, draw(success))
        for p in points:
            dwell[(rtype, p)] = DwellCost(rtype, p, round(draw(energy), 3), round(draw(risk), 5),
                                          4.0)
    bound = draw(st.sampled_from([0.05, 0.1, 0.2, 0.4]))
    minimum = draw(st.sampled_from([0.0, 20.0, 40.0, 60.0]))
    return AbstractionTable("rand", points, robots, visits, bound, minimum, legs, dwell)


def _summary(result):
    a = result.allocation
    if a is None:
        return None
    return {
        "points": {r.robot_id: r.points for r in a.robots},
        "routes": {r.robot_id: r.route for r in a.robots},
        "requires_shield": a.requires_shield,
        "fallback": bool(a.selection.get("fallback")),
    }


def _close(a, b, rel=1e-6):
    return (a is None and b is None) or abs(a - b) <= rel * max(1.0, abs(a), abs(b))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(table=missions(), rule=st.sampled_from(["min-risk", "paper-min-risk"]))
def test_same_allocation_and_claim_as_the_monolithic_encoding(table, rule):
    comp = synthesise(table, "compositional", rule, exact_check=False)
    assert all(v for k, v in comp.search.items() if k.endswith("exhaustive"))
    mono = synthesise(table, "allocation", rule, multi_objective=False, exact_check=False)
    assert mono.feasible == comp.feasible, (mono.infeasibility, comp.infeasibility)
    if not mono.feasible:
        # a point the table's legs strand is named alike by both, battery aside
        stranded = any(r.startswith("unreachable") for r in mono.infeasibility.reasons)
        assert stranded == any(r.startswith("unreachable") for r in comp.infeasibility.reasons)
        assert (stranded_point(table) is not None) == stranded
        return
    assert _summary(comp) == _summary(mono)
    m, c = mono.allocation, comp.allocation
    # what the claim reads: the verified values, the margins, the envelope
    for name in ("completed_team_risk", "completed_team_energy_pct", "team_risk",
                 "team_energy_pct", "p_done", "risk_margin", "battery_margin_pct",
                 "mask_team_risk"):
        assert _close(getattr(m, name), getattr(c, name)), name
    for rm, rc in zip(m.robots, c.robots, strict=True):
        for name in ("completed_risk", "completed_energy_pct", "risk", "energy_pct",
                     "mask_risk", "mask_energy_pct"):
            assert _close(getattr(rm, name), getattr(rc, name)), (rm.robot_id, name)


def _stranding_table(visits: int) -> AbstractionTable:
    """Two Runners, three points, no leg between points: a third route would be needed."""
    points = ("p1", "p2", "p3")
    legs, dwell = {}, {}
    for p in points:
        for a, b in ((DEPOT, p), (p, DEPOT)):
            legs[("runner", a, b)] = OptionCost("runner", a, b, 1.0, 0.001, 10.0, 1.0)
        dwell[("runner", p)] = DwellCost("runner", p, 1.0, 0.001, 4.0)
    legs[("runner", "p1", "p2")] = OptionCost("runner", "p1", "p2", 1.0, 0.001, 10.0, 0.99)
    return AbstractionTable("strand", points, FLEETS[0], visits, 0.4, 0.0, legs, dwell)


@pytest.mark.parametrize("visits", [1, 2])
def test_a_point_that_missing_legs_strand_is_named_by_both_methods(visits):
    table = _stranding_table(visits)
    # p1 -> p2 holds two points on one route when the rounds need not wrap back (V = 1)
    expected = None if visits == 1 else "p3"
    assert stranded_point(table) == expected
    for encoding in ("allocation", "compositional"):
        result = synthesise(table, encoding, exact_check=False)
        if expected is None:
            assert result.feasible, (encoding, result.infeasibility)
            assert {r.points for r in result.allocation.robots} == {("p1", "p2"), ("p3",)}
            continue
        assert not result.feasible
        (reason,) = result.infeasibility.reasons
        assert reason.startswith("unreachable point p3: no allocation of the fleet's 2 robots "
                                 "serves p1, p2, p3"), (encoding, reason)
        assert "runner p2->p1" in reason and "runner p1->p2" not in reason  # the wrap is missing
        with pytest.raises(InfeasibleError, match="unreachable point p3"):
            synthesise(table, encoding, exact_check=False, strict=True)


def _bench_table(n_robots: int, n_points: int, seed: int = 0) -> AbstractionTable:
    """A star-and-ring mission: points on a circle around the depot, the scutum's risk lower."""
    legs, dwell = {}, {}
    points = tuple(f"p{i + 1}" for i in range(n_points))
    where = {DEPOT: (0.0, 0.0)} | {
        p: (10 * math.cos(2 * math.pi * i / n_points), 10 + 10 * math.sin(2 * math.pi * i / n_points))
        for i, p in enumerate(points)}
    robots = tuple((f"robot_{i}", "scutum" if i == n_robots - 1 else "runner")
                   for i in range(n_robots))
    for t, (fe, fr) in {"runner": (1.0, 1.0), "scutum": (1.5, 0.2)}.items():
        for a, b in itertools.permutations((DEPOT, *points), 2):
            d = math.dist(where[a], where[b])
            hot = 1.0 + ((hash((a, b, seed)) % 7) / 7.0)
            legs[(t, a, b)] = OptionCost(t, a, b, round(0.3 * fe * d, 4),
                                         round(1e-4 * fr * d * hot, 7), d, 0.9995)
        for p in points:
            dwell[(t, p)] = DwellCost(t, p, round(fe * 0.5, 4), round(fr * 1e-3, 7), 4.0)
    return AbstractionTable("ring", points, robots, 3, 0.2, 30.0, legs, dwell)


def test_each_robot_model_is_exportable_and_rechecked_by_storm(tmp_path):
    from amarl_sim.synthesis import storm

    table = _bench_table(3, 6)
    result = synthesise_compositional(table)
    assert result.feasible and result.robots
    paths = write_outputs(result, tmp_path)
    for check in result.robots:
        text = (tmp_path / "robots" / f"{check.robot_id}.prism").read_text()
        assert text == check.model.text
        assert paths[f"robots/{check.robot_id}.props"].read_text() == check.props_text
        # the exported model again, from its text alone: Storm gives the same values
        rebuilt = storm.build(robot_model(table, check.robot_id, check.points))
        assert rebuilt.prism.text == text
        risk = storm.check(rebuilt, f'R{{"risk_{check.robot_id}"}}min=? [F "end"]')
        assert float(risk) == pytest.approx(check.risk, rel=1e-9)
        assert float(storm.check(rebuilt, 'Pmax=? [F "done"]')) == pytest.approx(check.p_done)
    # the team's completed risk is the sum of the robots', its P(done) their product
    alloc = result.allocation
    assert alloc.completed_team_risk == pytest.approx(sum(c.completed_risk for c in result.robots))
    assert alloc.p_done == pytest.approx(math.prod(c.p_done for c in result.robots), rel=1e-9)
    # each robot's own expectation bounds its expectation in the team model from above
    for check in result.robots:
        assert check.risk >= alloc.robot(check.robot_id).risk - 1e-12
    composed = composed_values(table, {r.robot_id: r.points for r in alloc.robots})
    assert composed["p_done"] == pytest.approx(alloc.p_done, rel=1e-12)


def test_a_stopped_search_states_its_gap():
    table = _bench_table(4, 10)
    full = search_allocations(table, "expected")
    assert full.exhaustive and full.gap == 0.0
    cut = search_allocations(table, "expected", max_nodes=40)
    assert not cut.exhaustive
    if cut.objective is not None:
        assert cut.lower_bound <= full.objective[0] + 1e-12 <= cut.objective[0] + 1e-12
        assert cut.gap == pytest.approx(cut.objective[0] - cut.lower_bound)
    else:
        assert cut.gap is None and cut.lower_bound <= full.objective[0] + 1e-12


def test_rules_it_does_not_implement_are_refused_by_name():
    with pytest.raises(ValueError, match="min-energy.*--encoding allocation"):
        synthesise(_bench_table(2, 3), "compositional", "min-energy")


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(table=missions())
def test_the_mixed_integer_programme_finds_the_branch_and_bounds_optimum(table):
    exact = search_allocations(table, "fitting")
    by_milp = milp_allocations(table, "fitting", max_solves=400)
    assert exact.exhaustive and by_milp.exhaustive
    assert (exact.objective is None) == (by_milp.objective is None)
    if exact.objective is not None:
        assert by_milp.objective[0] == pytest.approx(exact.objective[0], rel=1e-7, abs=1e-12)
    # expected: the programme's allocation is within its stated bound of the optimum
    best = search_allocations(table, "expected")
    approx = milp_allocations(table, "expected")
    assert (best.objective is None) == (approx.objective is None)
    if best.objective is not None:
        assert approx.lower_bound <= best.objective[0] + 1e-12
        assert approx.objective[0] >= best.objective[0] - 1e-9


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(table=missions(), fitting_first=st.booleans())
def test_a_kept_uncut_solve_gives_what_a_fresh_solve_gives(table, fitting_first):
    """The expected search reads the fitting search's first solve (the same programme before
    any cut), and the fitting search the expected one's: each as a solve of its own gives."""
    programme = AllocationProgramme(table)
    first, second = ("fitting", "expected") if fitting_first else ("expected", "fitting")
    programme.search(first, max_solves=400)
    assert programme._uncut is not None  # small tables: the first solve runs to its end
    kept = programme.search(second, max_solves=400)
    fresh = milp_allocations(table, second, max_solves=400)
    assert kept == fresh


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(table=missions())
def test_the_programme_decides_alike_with_and_without_presolve(table):
    """The same objective, solves, bound and verdict; the allocation itself may differ only
    where two have the same objective to the last bit (hypothesis found such a tie: robot_0
    and robot_2 serving p1 and p2 either way round at equal risk and energy, HiGHS returning
    one with presolve and the other without)."""
    for mode in ("fitting", "expected"):
        plain = AllocationProgramme(table).search(mode, max_solves=400)
        presolved = AllocationProgramme(table, presolve=True).search(mode, max_solves=400)
        assert dataclasses.replace(plain, points=None) == \
            dataclasses.replace(presolved, points=None), mode
        assert (plain.points is None) == (presolved.points is None), mode
        if plain.points != presolved.points:
            assert plain.objective is not None and plain.objective == presolved.objective

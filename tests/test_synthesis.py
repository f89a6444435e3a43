"""Stage three: abstraction table, PRISM writers, Storm synthesis, selection, allocation.

Golden numbers are computed by hand in the comments, on tables small enough to do so. Set
AMARL_UPDATE_GOLDEN=1 to rewrite tests/golden/*.prism after an intended change (then review
the diff).
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import itertools
import json
import math
import os
import random
import re
from fractions import Fraction
from pathlib import Path

import pytest

from amarl_sim.abstraction import DEPOT, AbstractionTable, DwellCost, MissingLegError, OptionCost
from amarl_sim.synthesis import (
    ENCODINGS,
    Allocation,
    FrontPoint,
    InfeasibleError,
    PolicyEvaluation,
    select,
    sortie_cost,
    storm,
    synthesise,
    triangle_violations,
    write_model,
    write_outputs,
)
from amarl_sim.synthesis.bounds import exact_decimal, route_of
from amarl_sim.synthesis.envelope import envelope
from amarl_sim.synthesis.prism import end_reward, mission_properties, write_properties
from amarl_sim.synthesis.shield import Shield, split_budgets
from amarl_sim.util.errors import ConfigError

GOLDEN = Path(__file__).parent / "golden"
ROBOTS = (("robot_0", "runner"), ("robot_1", "scutum"))


def make_table(
    costs,
    points=("p1", "p2"),
    robots=ROBOTS,
    visits=3,
    max_risk=0.1,
    min_battery_pct=30.0,
    world="golden",
) -> AbstractionTable:
    """costs: {type: {"legs": {(origin, target): (energy, risk, success)}, "dwell": {p: (e, r)}}}"""
    legs, dwell = {}, {}
    for rtype, c in costs.items():
        for (o, d), (e, r, s) in c["legs"].items():
            legs[(rtype, o, d)] = OptionCost(rtype, o, d, e, r, 10.0, s)
        for p, (e, r) in c["dwell"].items():
            dwell[(rtype, p)] = DwellCost(rtype, p, e, r, 30.0)
    return AbstractionTable(
        world, points, robots, visits, max_risk, min_battery_pct, legs, dwell, "w0rld", "f1eet"
    )


# The golden mission: a runner and a scutum, a cold point p1 and a hot point p2.
# runner: depot<->p1 2 % / 0.001 (out-leg succeeds w.p. 0.99), inspect p1 1 % / 0;
#         depot<->p2 3 % / 0.01, inspect p2 1 % / 0.02; p1<->p2 4 % / 0.008.
# scutum: depot<->p1 3 % / 0.0005, inspect p1 1.5 % / 0; depot<->p2 4.5 % / 0.0025,
#         inspect p2 1.5 % / 0.005; p1<->p2 6 % / 0.002.
COSTS = {
    "runner": {
        "legs": {
            (DEPOT, "p1"): (2, 0.001, 0.99),
            ("p1", DEPOT): (2, 0.001, 1),
            (DEPOT, "p2"): (3, 0.01, 1),
            ("p2", DEPOT): (3, 0.01, 1),
            ("p1", "p2"): (4, 0.008, 1),
            ("p2", "p1"): (4, 0.008, 1),
        },
        "dwell": {"p1": (1, 0), "p2": (1, 0.02)},
    },
    "scutum": {
        "legs": {
            (DEPOT, "p1"): (3, 0.0005, 1),
            ("p1", DEPOT): (3, 0.0005, 1),
            (DEPOT, "p2"): (4.5, 0.0025, 1),
            ("p2", DEPOT): (4.5, 0.0025, 1),
            ("p1", "p2"): (6, 0.002, 1),
            ("p2", "p1"): (6, 0.002, 1),
        },
        "dwell": {"p1": (1.5, 0), "p2": (1.5, 0.005)},
    },
}
# Sortie bounds, V = 3 (energy %, risk, P(success)):
#   runner p1: 3*(2+1+2) = 15, 3*0.002 = 0.006, 0.99^3 = 0.970299
#   runner p2: 3*(3+1+3) = 21, 3*0.04 = 0.12, 1
#   scutum p1: 3*(3+1.5+3) = 22.5, 3*0.001 = 0.003, 1
#   scutum p2: 3*(4.5+1.5+4.5) = 31.5, 3*0.01 = 0.03, 1
# Points are decided p1 then p2; a failure during p1's sorties ends the mission, so p2's cost
# is expected with weight P(p1 succeeds). Allocations (p1, p2):
#   RR: E = 15 + 0.970299*21 = 35.376279,  R = 0.006 + 0.970299*0.12 = 0.12243588
#   RS: E = 15 + 0.970299*31.5 = 45.5644185, R = 0.006 + 0.970299*0.03 = 0.03510897
#   SR: E = 22.5 + 21 = 43.5, R = 0.123      (not on the convex front: above RR-RS)
#   SS: E = 54, R = 0.033
GOLDEN_FRONT = [(35.376279, 0.12243588), (45.5644185, 0.03510897), (54.0, 0.033)]
# Routes (the allocation encoding), V = 3: a robot serving p1 and p2 drives
# depot->p1->p2->p1->p2->p1->p2->depot; one point alone is served by sorties. Charges:
#   runner: p1 first 2 + 3*1 = 5 % / 0.001 (P 0.99); p2 after p1 3*4 + 3*1 = 15 / 0.084;
#           closing p2->p1 twice and p2->depot 2*4 + 3 = 11 / 0.026 (route 31 %, 0.111);
#           p1 alone closes with 2*2 + 3*2 = 10 / 0.005 (P 0.99^2; route 15, 0.006, as sorties).
#   scutum: p1 first 3 + 4.5 = 7.5 / 0.0005; p2 after p1 3*6 + 4.5 = 22.5 / 0.021; closing
#           2*6 + 4.5 = 16.5 / 0.0065 (route 46.5 %, 0.028); p1 alone 22.5 / 0.003 as sorties.
# The point decided first is charged first, the closing legs with the last point:
#   RR: E = 5 + 0.99*(15 + 11) = 30.74, R = 0.001 + 0.99*(0.084 + 0.026) = 0.1099
#   RS: E = 15 + 0.970299*31.5 = 45.5644185, R = 0.006 + 0.970299*0.03 = 0.03510897
#   SR: E = 22.5 + 21 = 43.5, R = 0.123 (dominated by RR);  SS: E = 46.5, R = 0.028
# RS lies above the segment RR-SS (at 45.56 % it reaches 0.0325), so the front is RR, SS.
ROUTE_FRONT = [(30.74, 0.1099), (46.5, 0.028)]


def golden_table(**changes) -> AbstractionTable:
    return dataclasses.replace(make_table(COSTS), **changes)


def approx(x, rel=1e-9):
    return pytest.approx(x, rel=rel, abs=1e-12)


def check_golden(name: str, text: str) -> None:
    path = GOLDEN / name
    if os.environ.get("AMARL_UPDATE_GOLDEN"):
        path.write_text(text)
    assert text == path.read_text(), f"{name} changed; review and set AMARL_UPDATE_GOLDEN=1"


# ----------------------------------------------------------------------------- the table
def test_table_json_round_trip_keeps_every_field():
    table = golden_table()
    extra = dataclasses.replace(
        table.legs[("runner", DEPOT, "p1")], energy_pct_std=0.25, risk_std=1e-5
    )
    table = dataclasses.replace(table, legs={**table.legs, extra.key: extra})
    again = AbstractionTable.from_json(table.to_json())
    assert again == table
    assert hash(again) == hash(table)
    assert again.legs[("runner", DEPOT, "p1")].energy_pct_std == 0.25
    assert again.robots == ROBOTS and again.points == ("p1", "p2")


def test_leg_lookup_names_the_missing_leg():
    table = golden_table()
    assert table.leg("robot_1", "p2", DEPOT).energy_pct == 4.5
    with pytest.raises(KeyError) as err:
        table.leg("robot_0", "p1", "p1")
    assert isinstance(err.value, MissingLegError)
    assert "p1->p1" in str(err.value) and "robot_0" in str(err.value) and "runner" in str(err.value)
    with pytest.raises(MissingLegError, match="robot_9"):
        table.leg("robot_9", DEPOT, "p1")


@pytest.mark.parametrize(
    "change, field",
    [
        (lambda c: c["runner"]["legs"].update({(DEPOT, "p1"): (2, 0.001, 0.0)}), "success_prob"),
        (lambda c: c["runner"]["legs"].update({(DEPOT, "p1"): (2, 0.001, 1.2)}), "success_prob"),
        (lambda c: c["runner"]["legs"].update({(DEPOT, "p1"): (-1, 0.001, 1)}), "energy_pct"),
        (lambda c: c["scutum"]["dwell"].update({"p2": (1.5, -0.1)}), "risk"),
        (lambda c: c["runner"]["legs"].pop(("p2", DEPOT)), "p2->depot"),
    ],
)
def test_table_validation_names_the_field(change, field):
    costs = copy.deepcopy(COSTS)
    change(costs)
    with pytest.raises(ConfigError, match=re.escape(field)):
        make_table(costs)


def test_table_rejects_bad_fleet_and_points():
    with pytest.raises(ConfigError, match="robots"):
        golden_table(robots=(("robot_0", "runner"), ("robot_0", "scutum")))
    with pytest.raises(ConfigError, match="depot"):
        golden_table(points=("p1", "depot"))
    with pytest.raises(ConfigError, match="visits"):
        golden_table(visits=0)


# ----------------------------------------------------------------------------- PRISM text
def test_prism_snapshots():
    check_golden("allocation_2x2.prism", write_model(golden_table(), "allocation").text)
    check_golden(
        "allocation_2x2_battery.prism",
        write_model(golden_table(min_battery_pct=55), "allocation").text,
    )
    check_golden("sortie_2x2.prism", write_model(golden_table(), "sortie").text)
    check_golden(
        "sortie_2x2_battery.prism", write_model(golden_table(min_battery_pct=50), "sortie").text
    )
    check_golden("paper_2x2_v1.prism", write_model(golden_table(visits=1), "paper").text)


@pytest.mark.parametrize("encoding", sorted(ENCODINGS))
def test_prism_text_is_plain_prism(encoding):
    text = write_model(golden_table(min_battery_pct=50), encoding).text
    assert text.count("module ") == 1 and "endmodule" in text and text.splitlines()[7] == "mdp"
    code = "\n".join(line.split("//")[0] for line in text.splitlines())
    assert "^" not in code  # Storm-only power operator; PRISM has pow()
    assert not re.search(r"\d[eE][-+]?\d", code)  # no exponent literals
    names = re.findall(r'rewards "([^"]+)"', text)
    assert names == [
        "energy_robot_0",
        "energy_robot_1",
        "risk_robot_0",
        "risk_robot_1",
        "energy",
        "risk",
    ]
    for line in text.splitlines():
        if line.startswith("const "):
            assert (
                "//" in line
                or line.startswith("const int AT_")
                or line.startswith("const double S_")
            )


def test_unknown_encoding_and_rule():
    with pytest.raises(ValueError, match="paper.*sortie"):
        write_model(golden_table(), "symbolic")
    with pytest.raises(ValueError, match="min-risk"):
        synthesise(golden_table(), select="cheapest")


def test_props_text_puts_a_result_before_every_property():
    table = golden_table()
    model = write_model(table, "allocation")
    specs = mission_properties(table, model)
    text = write_properties(table, model, specs, {"C1": "1", "C2": "35.376279"})
    lines = text.splitlines()
    formulas = [i for i, line in enumerate(lines) if line and not line.startswith("//")]
    assert [lines[i] for i in formulas] == [s.formula for s in specs]
    assert all(lines[i - 1].startswith("// RESULT: ") for i in formulas)
    assert 'R{"energy"}min=? [F "end"]' in text and "multi(" in text
    assert lines[formulas[0] - 1] == "// RESULT: 1"


# ----------------------------------------------------------------------------- golden synthesis
def test_golden_sortie_counts_values_and_front():
    result = synthesise(golden_table(), "sortie", select="min-risk")
    # States: stage 0, 1, 2 and the single failed state (no battery counter: the most either
    # robot can be given, 36 % or 54 %, is within its 70 % budget). Choices: stage 0 and 1 two
    # each, halt at stage 2 and at failed. Transitions: the runner's p1 choice has two outcomes.
    assert (result.states, result.choices, result.transitions) == (4, 6, 7)
    assert result.checks["C1"] == 1.0  # the scutum serves p1: no leg can fail
    assert result.checks["C2"] == approx(35.376279)  # RR
    assert result.checks["C3"] == approx(0.033)  # SS
    front = [(p.team_energy_pct, p.team_risk) for p in result.front]
    assert front == [approx(v) for v in GOLDEN_FRONT]
    assert [p.safe for p in result.front] == [False, True, True]  # RR risk 0.126 > 0.1
    # RR if no leg fails: 36 % and 0.126 for the runner alone.
    rr = result.front[0].evaluation
    assert rr.completed_energy_pct == {"robot_0": 36.0, "robot_1": 0.0}
    assert rr.completed_team_risk == approx(0.126)
    assert rr.p_done == approx(0.970299)
    # Exact arithmetic: 15 + 0.970299*21 = 35376279/1000000.
    assert result.exact["C2"] == "35376279/1000000" and result.exact["C3"] == "33/1000"
    assert result.exact["selected.energy"] == "54" and result.exact["selected.p_done"] == "1"


def test_an_encoding_is_its_writer_alone(monkeypatch):
    # A writer registered under a name of its own: the routes of its scheduler are read the
    # way its models say (PrismModel.read_routes), with no edit of the synthesis. The sortie
    # writer's labels mean "serve this point with V sorties", not one move.
    from amarl_sim.synthesis.prism import ENCODINGS, write_sortie_model

    monkeypatch.setitem(ENCODINGS, "sortie-again", write_sortie_model)
    mine = synthesise(golden_table(), "sortie-again", select="min-risk").require_allocation()
    theirs = synthesise(golden_table(), "sortie", select="min-risk").require_allocation()
    assert [(r.points, r.visits, r.route) for r in mine.robots] == [
        (r.points, r.visits, r.route) for r in theirs.robots]
    assert mine.robot("robot_1").route.count(DEPOT) == 7  # six sorties, from the depot and back


def test_golden_sortie_min_risk_and_min_energy_allocations():
    by_risk = synthesise(golden_table(), "sortie", select="min-risk").require_allocation()
    scutum = by_risk.robot("robot_1")
    assert by_risk.robot("robot_0").points == () and scutum.points == ("p1", "p2")
    assert scutum.visits == {"p1": 3, "p2": 3}
    assert scutum.route == (
        DEPOT,
        "p1",
        DEPOT,
        "p1",
        DEPOT,
        "p1",
        DEPOT,
        "p2",
        DEPOT,
        "p2",
        DEPOT,
        "p2",
        DEPOT,
    )
    assert scutum.energy_pct == approx(54.0) and scutum.battery_left_pct == approx(46.0)
    assert by_risk.team_risk == approx(0.033) and by_risk.risk_margin == approx(0.067)
    assert by_risk.p_done == 1.0 and by_risk.bound_guaranteed

    by_energy = synthesise(golden_table(), "sortie", select="min-energy").require_allocation()
    runner, scutum = by_energy.robot("robot_0"), by_energy.robot("robot_1")
    assert runner.points == ("p1",) and scutum.points == ("p2",)
    # Expected energy counts aborted runs: the scutum's 31.5 % is spent only if p1 succeeded.
    assert scutum.energy_pct == approx(0.970299 * 31.5)
    assert scutum.completed_energy_pct == approx(31.5) and scutum.battery_left_pct == approx(68.5)
    assert runner.battery_left_pct == approx(85.0)
    assert by_energy.team_energy_pct == approx(45.5644185)
    assert by_energy.battery_margin_pct == approx(85.0 - 30.0 - (85.0 - 68.5))
    prov = by_energy.provenance
    assert prov.encoding == "sortie" and prov.states == 4 and prov.world_hash == "w0rld"
    assert prov.stormpy_version == storm.STORMPY_VERSION
    assert 'Pmax=? [F "done"]' in prov.properties
    assert prov.properties[-1] == end_reward(prov.reward_model)
    assert Allocation.from_json(by_energy.to_json()) == by_energy


def test_sortie_battery_counter_excludes_overspending_allocation():
    # Budget 50 %: the scutum's 22.5 + 31.5 = 54 % (counter units 23 + 32 = 55) no longer fits.
    # Counter: floors [0, 50-32 = 18, 50], ceilings [50-23 = 27, 50-32 = 18]. States: stage 0
    # (used 0); stage 1 with used 18 (runner took p1) or 50 (scutum took p1: 23 > 18, full);
    # stage 2 (used 50); failed: 5 states, 7 choices, 8 transitions.
    result = synthesise(golden_table(min_battery_pct=50), "sortie")
    assert (result.states, result.choices, result.transitions) == (5, 7, 8)
    assert result.model.battery_counters == {"robot_1": 50}
    assert [(p.team_energy_pct, p.team_risk) for p in result.front] == [
        approx(v) for v in GOLDEN_FRONT[:2]
    ]
    assert result.checks["C3"] == approx(0.03510897)  # RS: SS is out
    assert result.require_allocation().robot("robot_1").points == ("p2",)


def test_sortie_battery_counter_unit_is_conservative():
    # Budget 54 %: SS needs exactly 54 %. In 1 % units it needs 23 + 32 = 55 > 54 (rounded up);
    # in 0.5 % units 45 + 63 = 108 = 108, so SS fits (and no counter is needed at all).
    coarse = synthesise(golden_table(min_battery_pct=46), "sortie").require_allocation()
    assert coarse.robot("robot_1").points == ("p2",)
    fine = synthesise(
        golden_table(min_battery_pct=46), "sortie", battery_resolution_pct=0.5
    ).require_allocation()
    assert fine.robot("robot_1").points == ("p1", "p2")
    assert fine.robot("robot_1").battery_left_pct == approx(46.0)


def test_golden_route_counts_values_and_front():
    result = synthesise(golden_table(), "allocation", select="min-risk")
    # States: stage 0; stage 1 with p1's robot's route open or closed (4); stage 2 with robot_0
    # closed, robot_1 closed, or both (3: a route left open cannot be finished, so it cannot
    # stay open at the last point); failed: 9. Choices: 4 at stage 0; 1 in each stage-1 state
    # (an open route must take p2 and close; else the other robot takes p2 alone); halt in the
    # 4 final states: 12. Transitions: the runner's two ways to start at p1 may fail: 14.
    assert (result.states, result.choices, result.transitions) == (9, 12, 14)
    assert not result.model.can_block and result.model.battery_counters == {}
    assert result.checks["C1"] == 1.0  # the scutum serves p1: no leg can fail
    assert result.checks["C2"] == approx(30.74)  # RR
    assert result.checks["C3"] == approx(0.028)  # SS
    assert result.exact["C2"] == "1537/50" and result.exact["C3"] == "7/250"
    front = [(p.team_energy_pct, p.team_risk) for p in result.front]
    assert front == [approx(v) for v in ROUTE_FRONT]
    rr = result.front[0].evaluation  # completed: the runner's whole route, 0.111 > 0.1
    assert rr.completed_energy_pct == {"robot_0": 31.0, "robot_1": 0.0}
    assert rr.completed_team_risk == approx(0.111) and rr.p_done == approx(0.99)
    assert [p.safe for p in result.front] == [False, True]
    # Storm's multi-objective engine is approximate (here 4e-6 above each vertex)
    assert result.checks["pareto"] == [pytest.approx(v, abs=1e-4) for v in ROUTE_FRONT]


def test_golden_route_allocation_lists_the_verified_route():
    result = synthesise(golden_table())  # the allocation encoding is the default
    alloc = result.require_allocation()
    scutum = alloc.robot("robot_1")
    assert scutum.points == ("p1", "p2") and scutum.visits == {"p1": 3, "p2": 3}
    assert scutum.route == (DEPOT, "p1", "p2", "p1", "p2", "p1", "p2", DEPOT)
    assert scutum.route == route_of(scutum.points, 3)
    assert scutum.completed_energy_pct == approx(46.5) and scutum.battery_left_pct == approx(53.5)
    assert alloc.robot("robot_0").route == (DEPOT,) and alloc.team_risk == approx(0.028)
    # The values are the listed route's, not a bound on other orders: never "guaranteed".
    assert alloc.provenance.encoding == "allocation" and not alloc.bound_guaranteed
    assert any("listed route" in n for n in alloc.notes)
    assert "route depot -> p1 -> p2 -> p1 -> p2 -> p1 -> p2 -> depot" in result.props_text
    assert result.exact["selected.energy"] == "93/2"
    # The mask lets the scutum make its six visits in any order, home only when none is open:
    # with two points and no staying put, every such route alternates, as the listed one does.
    assert scutum.mask_risk == approx(0.028) and scutum.mask_risk >= scutum.completed_risk
    assert alloc.mask_team_risk == approx(0.028) and alloc.mask_within_bound
    assert any("every route the AMARL mask allows" in n for n in alloc.notes)
    assert Allocation.from_json(alloc.to_json()) == alloc


def test_mask_envelope_is_the_worst_masked_route():
    table = golden_table()
    # One visit each of p1 and p2 for the runner. Routes and risk (hand sums):
    #   D-p1-p2-D 0.001 + 0.008 + 0.02 + 0.01 = 0.039, D-p2-p1-D the same;
    #   D-p1-D-p2-D 0.001 + 0.001 + 0.01 + 0.02 + 0.01 = 0.042, D-p2-D-p1-D the same.
    # Energy: 2+1+4+1+3 = 11 direct, 2+1+2 + 3+1+3 = 12 through the depot.
    # The mask sends a robot home early only when no point of its share is open: direct only.
    env = envelope(table, "robot_0", {"p1": 1, "p2": 1})
    assert env.risk == approx(0.039) and env.energy_pct == approx(11.0)
    assert env.risk_route in ((DEPOT, "p1", "p2", DEPOT), (DEPOT, "p2", "p1", DEPOT))
    # When p2 is shared, another robot may have reserved it: from p1 the robot may go home.
    env = envelope(table, "robot_0", {"p1": 1, "p2": 1}, shared={"p2"})
    assert env.risk == approx(0.042) and env.energy_pct == approx(12.0)
    assert env.risk_route == (DEPOT, "p1", DEPOT, "p2", DEPOT)
    # Two visits of one point: staying put is no visit, so the robot goes home between them.
    env = envelope(table, "robot_0", {"p1": 2})
    assert env.risk == approx(0.004) and env.energy_pct == approx(10.0)
    assert env.risk_route == (DEPOT, "p1", DEPOT, "p1", DEPOT)
    assert envelope(table, "robot_0", {}).risk == 0.0
    # With p1->p2 made very hot (risk 0.5) the worst route takes it: 0.001 + 0.5 + 0.02 + 0.01.
    costs = copy.deepcopy(COSTS)
    costs["runner"]["legs"][("p1", "p2")] = (4, 0.5, 1)
    assert envelope(make_table(costs), "robot_0", {"p1": 1, "p2": 1}).risk == approx(0.531)
    # A leg the table lacks is still a move the mask offers (it does not read the table): no
    # cost bounds it, so there is no envelope, and a share holding both ends does not fit.
    del costs["runner"]["legs"][("p1", "p2")]
    with pytest.raises(MissingLegError, match="p1->p2"):
        envelope(make_table(costs), "robot_0", {"p1": 1, "p2": 1})
    assert envelope(make_table(costs), "robot_0", {"p1": 2}).risk == approx(0.004)


def test_a_share_too_large_for_the_exact_envelope_gets_a_bound_and_says_so(monkeypatch):
    from amarl_sim.synthesis import envelope as envelope_module

    exact = synthesise(golden_table(), "sortie", select="min-risk").require_allocation()
    assert not any("upper bound" in n for n in exact.notes)
    monkeypatch.setattr(envelope_module, "MAX_ROUTE_STATES", 0)
    bounded = synthesise(golden_table(), "sortie", select="min-risk").require_allocation()
    assert any("is an upper bound" in n for n in bounded.notes)
    for mine, theirs in zip(bounded.robots, exact.robots, strict=True):
        if mine.points:
            assert mine.mask_risk >= theirs.mask_risk and mine.mask_risk_route == ()


def test_synthesis_says_when_the_shield_would_refuse_the_verified_route():
    # One runner, V = 1: the way home from p1 is dear (60 %), p1 -> p2 -> depot cheap. The
    # verified route depot, p1, p2, depot (17 %) fits the 40 % budget, but the shield reserves
    # the way home straight from p1 and refuses it: shielded episodes would stop short.
    costs = {"runner": {"legs": {(DEPOT, "p1"): (5, 0.01, 1), ("p1", DEPOT): (60, 0.01, 1),
                                 (DEPOT, "p2"): (40, 0.01, 1), ("p2", DEPOT): (5, 0.01, 1),
                                 ("p1", "p2"): (5, 0.01, 1), ("p2", "p1"): (5, 0.01, 1)},
                        "dwell": {"p1": (1, 0), "p2": (1, 0)}}}
    table = make_table(costs, robots=(("robot_0", "runner"),), visits=1, min_battery_pct=60.0)
    alloc = synthesise(table, multi_objective=False).require_allocation()
    assert alloc.robots[0].route == (DEPOT, "p1", "p2", DEPOT)
    assert any("shield refuses the verified route of robot_0 at depot->p1" in n
               for n in alloc.notes)
    assert not any("shield refuses" in n for n in golden_allocation_notes())


def golden_allocation_notes() -> tuple[str, ...]:
    return synthesise(golden_table(), multi_objective=False).require_allocation().notes


def test_shield_admits_only_what_fits_both_budgets_and_keeps_the_way_home():
    table = golden_table()
    both = {"p1": 1, "p2": 1}
    shield = Shield(table, {"robot_0": both}, {"robot_0": 0.040}, {"robot_0": 11.0})
    zero = {"risk": 0.0, "energy_pct": 0.0}
    # From the depot (hand sums, golden runner costs): p1 costs 0.001 (inspection 0), then the
    # cheapest finish p1->p2, inspect, home 0.008 + 0.02 + 0.01 = 0.038: 0.039 <= 0.040; energy
    # 2 + 1, then 4 + 1 + 3: 11 <= 11. p2: 0.03, then p2->p1 and home 0.008 + 0.001 = 0.009,
    # but the way home from p2 is 0.01, the larger: 0.040 <= 0.040; energy 4 + max(7, 3) = 11.
    d = shield.decide("robot_0", DEPOT, both, zero, [DEPOT, "p1", "p2"])
    assert d.allowed == {DEPOT, "p1", "p2"} and not d.stuck and not d.forced
    assert shield.option_bound("robot_0", DEPOT, "p1") == {"risk": 0.001, "energy_pct": 3.0}
    assert shield.option_bound("robot_0", DEPOT, DEPOT) == {"risk": 0.0, "energy_pct": 0.0}
    # At p1 after its visit (0.001, 3 %): p2 finishes at 0.039 and 11 %. Home first would be
    # giving up (then p2 costs 0.002 + 0.03 + 0.01 = 0.042 > 0.040): it is withheld while p2 fits.
    left = {"p1": 0, "p2": 1}
    at_p1 = {"risk": 0.001, "energy_pct": 3.0}
    assert shield.finish("robot_0", "p1", left, "risk") == approx(0.038)
    assert shield.decide("robot_0", "p1", left, at_p1, [DEPOT, "p2"]).allowed == {"p2"}
    roomy = Shield(table, {"robot_0": both}, {"robot_0": 0.05}, {"robot_0": 20.0})
    assert roomy.decide("robot_0", "p1", left, at_p1, [DEPOT, "p2"]).allowed == {DEPOT, "p2"}
    # The battery guard is never dropped: with 5 % used, p2 would end at 5 + 5 + 3 = 13 > 11.
    d = shield.decide("robot_0", "p1", left, {"risk": 0.001, "energy_pct": 5.0}, [DEPOT, "p2"])
    assert d.allowed == {DEPOT} and not d.forced and "p2 (battery)" in d.reason
    # Over the risk budget already (the plant took more): home alone, and the shield says so.
    d = shield.decide("robot_0", "p1", left, {"risk": 0.05, "energy_pct": 3.0}, [DEPOT, "p2"])
    assert d.allowed == {DEPOT} and d.forced and "p2 (risk)" in d.reason
    # Home first, then p2 would cost 0.002 + 0.03 + 0.01 = 0.042 > 0.040: in the dock with a
    # visit left and nothing admissible, the robot cannot finish its share.
    d = shield.decide("robot_0", DEPOT, left, {"risk": 0.002, "energy_pct": 5.0}, [DEPOT, "p2"])
    assert d.allowed == {DEPOT} and d.stuck
    assert shield.describe()["least_energy_pct_from_depot"] == {"robot_0": approx(11.0)}
    assert split_budgets({"a": 0.03, "b": 0.01}, 0.2) == {"a": approx(0.15), "b": approx(0.05)}
    assert split_budgets({"a": 0.0, "b": 0.0}, 0.2) == {"a": 0.1, "b": 0.1}


def test_route_battery_counter_excludes_overspending_route():
    # Budget 45 %. The scutum's route of both points, in 1 % units: 8 (p1 first, 7.5 rounded
    # up) + 23 (p2 after p1) + 17 (closing, 16.5) = 48 > 45: SS is out. Its single points fit:
    # p1 8 + 15 = 23, p2 9 + 23 = 32. The runner can never overspend (at most p1 5 + p2 15 +
    # dearest closing 15 = 35): only the scutum has a counter. Left: RR, RS, SR (SR dominated
    # by RR). At stage 0 the scutum cannot keep its route open at p1 (8 + 40 > 45); so states:
    # stage 0; stage 1: runner open, runner closed, scutum closed; stage 2: runner closed
    # (scutum unused) or both closed; failed: 7. Choices 3 + 1 + 1 + 1 + 3 halts = 9;
    # transitions: the runner's two ways to start at p1 may fail: 11.
    result = synthesise(golden_table(min_battery_pct=55))
    assert (result.states, result.choices, result.transitions) == (7, 9, 11)
    assert result.model.battery_counters == {"robot_1": 45} and result.model.can_block
    front = [(p.team_energy_pct, p.team_risk) for p in result.front]
    assert front == [approx((30.74, 0.1099)), approx((45.5644185, 0.03510897))]
    alloc = result.require_allocation()  # RS: the scutum makes p2's V sorties
    assert alloc.robot("robot_1").route == (DEPOT, "p2", DEPOT, "p2", DEPOT, "p2", DEPOT)
    assert alloc.robot("robot_1").battery_left_pct == approx(100 - 31.5)
    assert alloc.robot("robot_0").route == (DEPOT, "p1", DEPOT, "p1", DEPOT, "p1", DEPOT)
    assert result.checks["C3"] == approx(0.03510897)


def test_route_battery_counter_unit_is_conservative():
    # Budget 47 %: SS's route needs 46.5 % exactly, but its charges rounded up to 1 % units
    # need 8 + 23 + 17 = 48 > 47; in 0.5 % units 15 + 45 + 33 = 93 <= 94, and it fits.
    # (The paper's rule, on the front: this is about the counters, not the envelope.)
    rule = "paper-min-risk"
    coarse = synthesise(golden_table(min_battery_pct=53), select=rule).require_allocation()
    assert coarse.robot("robot_1").points == ("p2",)
    fine = synthesise(
        golden_table(min_battery_pct=53), battery_resolution_pct=0.5, select=rule
    ).require_allocation()
    assert fine.robot("robot_1").points == ("p1", "p2")
    assert fine.robot("robot_1").battery_left_pct == approx(53.5)


def test_golden_paper_encoding():
    # V = 1. States: counters (v1, v2) and locations; a robot at a point has visited it, and
    # both cannot be at one point (that needs 2 visits): (0,0) 1 + (1,0) 3 + (0,1) 3 + (1,1) 7
    # = 14, plus failed = 15. Choices 29 (+1 halt at failed); the runner's depot->p1 has two
    # outcomes in the 3 states where it is enabled: 29 + 1 + 3 = 33 transitions.
    result = synthesise(golden_table(visits=1), "paper")
    assert (result.states, result.choices, result.transitions) == (15, 30, 33)
    # C1: the runner can reach p1 from p2 instead (p2->p1 never fails).
    assert result.checks["C1"] == 1.0
    # C2: runner alone depot->p1->p2->depot costs 3 + 5 + 3 = 11 %; starting with the leg that
    # may fail, the rest (8 %) is spent only w.p. 0.99: 3 + 0.99*8 = 10.92 (aborted runs count).
    assert result.checks["C2"] == approx(10.92) and result.exact["C2"] == "273/25"
    # C3: scutum alone depot->p1->p2->depot: 0.0005 + 0.002 + 0.005 + 0.0025 = 0.01.
    assert result.checks["C3"] == approx(0.01) and result.exact["C3"] == "1/100"
    alloc = result.require_allocation()  # min-risk: the scutum's tour
    scutum = alloc.robot("robot_1")
    assert set(scutum.points) == {"p1", "p2"} and scutum.visits == {"p1": 1, "p2": 1}
    assert scutum.route[0] == scutum.route[-1] == DEPOT and len(scutum.route) == 4
    assert scutum.completed_energy_pct == approx(16.5) and alloc.robot("robot_0").points == ()


def test_recheck_on_the_induced_chain():
    result = synthesise(golden_table(), "sortie", select="min-energy")
    point = result.selected
    built = storm.build(result.model)
    again = storm.evaluate_policy(built, point.scheduler)
    assert again == point.evaluation
    chain = built.model.apply_scheduler(point.scheduler)
    assert chain.nr_states == 4  # stage 0 -> (p1 by runner: stage 1 | failed) -> stage 2
    values = storm._forward_values(built, point.scheduler, ["energy", "risk"])
    assert values["energy"] == approx(45.5644185) and values["__p_done__"] == approx(0.970299)
    exact = storm.exact_policy_values(storm.build(result.model, exact=True), built, point.scheduler)
    assert exact["energy"] == Fraction("45.5644185") and exact["p_done"] == Fraction("0.970299")
    assert exact["risk_robot_1"] == Fraction("0.970299") * Fraction("0.03")


def test_weighted_value_matches_scheduler_values():
    result = synthesise(golden_table())
    for p in result.front:
        assert p.weighted_value == approx(
            p.weight_energy * p.team_energy_pct + p.weight_risk * p.team_risk
        )
        assert p.reward_model.startswith("w") and p.reward_model[1:].isdigit()


# ----------------------------------------------------------------------------- infeasible
def test_infeasible_risk_reports_best_values(tmp_path):
    table = golden_table(max_risk=0.02)  # least risk is SS's routes, 0.028
    result = synthesise(table)
    assert not result.feasible and result.allocation is None
    info = result.infeasibility
    assert info.best_risk == approx(0.028) and info.best_energy_pct == approx(30.74)
    assert any("0.028" in r for r in info.reasons)
    with pytest.raises(InfeasibleError) as err:
        synthesise(table, strict=True)
    assert err.value.best_risk == approx(0.028) and err.value.result is not None
    assert "INFEASIBLE" in result.props_text
    paths = write_outputs(result, tmp_path)
    data = json.loads(paths["allocation.json"].read_text())
    assert data["feasible"] is False and data["best_risk"] == approx(0.028)
    # The sortie encoding's bound: SS by sorties, 0.033.
    sortie = synthesise(table, "sortie")
    assert not sortie.feasible and sortie.infeasibility.best_risk == approx(0.033)


@pytest.mark.parametrize(
    "encoding, energy, risk, left",
    [
        # routes: best energy RR 30.74 (the runner spends 31 %), best risk SS 0.028 (46.5 %)
        ("allocation", 30.74, 0.028, 100 - 31.0),
        # sorties: best energy RR 35.376279 (36 %), best risk SS 0.033 (54 %)
        ("sortie", 35.376279, 0.033, 100 - 36.0),
    ],
)
def test_infeasible_battery_reports_relaxed_best_values(encoding, energy, risk, left):
    # Budget 10 %: no robot can serve any point (the cheapest, the runner's p1, costs 15 %).
    result = synthesise(golden_table(min_battery_pct=90), encoding)
    assert not result.feasible
    assert result.checks["end"] == 0.0
    info = result.infeasibility
    assert "battery" in info.reasons[0]
    assert info.best_energy_pct == approx(energy) and info.best_risk == approx(risk)
    assert info.best_min_battery_left_pct == approx(left)


def test_unserved_point_is_infeasible():
    costs = {"runner": COSTS["runner"]}
    table = make_table(costs, robots=(("robot_0", "scutum"),))
    result = synthesise(table)
    assert not result.feasible and "serves p1, p2" in result.infeasibility.reasons[0]


# ----------------------------------------------------------------------------- encodings agree
def star_costs(base, points):
    """Make leg(q->p) = leg(q->depot) + leg(depot->p) for all points q, p (q = p included)."""
    out = {}
    for rtype, c in base.items():
        legs = {k: v for k, v in c["legs"].items() if DEPOT in k}
        for q in points:
            for p in points:
                (e1, r1, s1), (e2, r2, s2) = legs[(q, DEPOT)], legs[(DEPOT, p)]
                legs[(q, p)] = (e1 + e2, r1 + r2, s1 * s2)
        out[rtype] = {"legs": legs, "dwell": c["dwell"]}
    return out


def no_failure(costs):
    return {
        t: {"legs": {k: (e, r, 1.0) for k, (e, r, _) in c["legs"].items()}, "dwell": c["dwell"]}
        for t, c in costs.items()
    }


def test_star_shaped_table_all_encodings_agree():
    # Every leg between points costs what the way through the depot does, so a route of two
    # points costs its sorties: the three encodings have the same optimum and front.
    table = make_table(star_costs(no_failure(COSTS), ("p1", "p2")), visits=2)
    assert triangle_violations(table) == ()
    paper = synthesise(table, "paper", multi_objective=False)
    for encoding in ("allocation", "sortie"):
        alloc = synthesise(table, encoding, multi_objective=False)
        for name in ("C1", "C2", "C3"):
            assert paper.checks[name] == approx(alloc.checks[name]), (encoding, name)
        assert [(p.team_energy_pct, p.team_risk) for p in paper.front] == [
            approx((p.team_energy_pct, p.team_risk)) for p in alloc.front
        ]
        # V = 2: RR 2*5 + 2*7 = 24, SS 2*7.5 + 2*10.5 = 36; risk SS 2*0.001 + 2*0.01 = 0.022.
        assert alloc.checks["C2"] == approx(24.0) and alloc.checks["C3"] == approx(0.022)
        assert paper.states > alloc.states


def soundness_costs(seed):
    """Random 2-type, 3-point costs with strict triangle inequality and some failing legs."""
    rng = random.Random(seed)
    where = {
        DEPOT: (0.0, 0.0),
        **{p: (rng.uniform(-10, 10), rng.uniform(2, 12)) for p in ("p1", "p2", "p3")},
    }
    hot = {p: rng.uniform(0, 0.02) for p in where}
    costs = {}
    for rtype, fe, fr in (("runner", 1.0, 1.0), ("scutum", 1.5, 0.2)):
        legs = {}
        for a, b in itertools.permutations(where, 2):
            d = math.dist(where[a], where[b])
            legs[(a, b)] = (
                round(fe * 0.4 * d, 3),
                round(fr * (0.001 * d + hot[a] + hot[b]), 5),
                round(1 - 0.002 * d, 4),
            )
        costs[rtype] = {
            "legs": legs,
            "dwell": {p: (round(fe * 0.5, 2), round(fr * hot[p], 5)) for p in ("p1", "p2", "p3")},
        }
    return costs


@pytest.mark.parametrize("encoding", ["allocation", "sortie"])
@pytest.mark.parametrize("seed", [1, 2])
def test_paper_optimum_is_never_above_the_allocation(seed, encoding):
    table = make_table(soundness_costs(seed), points=("p1", "p2", "p3"), visits=2, max_risk=1.0)
    # Straight-line distances satisfy the triangle inequality; the risk's endpoint terms make
    # it strict. Check it rather than assume it: then the sortie values bound every order.
    assert triangle_violations(table) == ()
    paper = synthesise(table, "paper", multi_objective=False, exact_check=False)
    alloc = synthesise(table, encoding, multi_objective=False, exact_check=False)
    # The paper model can drive any route (or sorties) move by move.
    assert paper.checks["C2"] <= alloc.checks["C2"] + 1e-9
    assert paper.checks["C3"] <= alloc.checks["C3"] + 1e-9
    assert paper.checks["C1"] >= alloc.checks["C1"] - 1e-12
    # And for every weighted sum the allocation found, the paper model does at least as well.
    built_paper = storm.build(paper.model)
    for i, point in enumerate(alloc.front):
        name = f"check{i}"
        storm.add_weighted_reward(
            built_paper, name, {"energy": point.weight_energy, "risk": point.weight_risk}
        )
        value, _ = storm.solve(built_paper, end_reward(name))
        assert value <= point.weighted_value * (1 + 1e-9)


def test_routes_are_never_dearer_than_sorties_under_the_triangle_inequality():
    # A route's legs between points replace trips through the depot; with the triangle
    # inequality (and no failing leg, so that expected values are completed ones) the
    # allocation encoding's optimum is at most the sortie encoding's.
    for seed in (1, 2):
        table = make_table(
            no_failure(soundness_costs(seed)), points=("p1", "p2", "p3"), visits=2, max_risk=1.0
        )
        route = synthesise(table, "allocation", multi_objective=False, exact_check=False)
        sortie = synthesise(table, "sortie", multi_objective=False, exact_check=False)
        assert route.checks["C2"] <= sortie.checks["C2"] + 1e-9
        assert route.checks["C3"] <= sortie.checks["C3"] + 1e-9


def test_triangle_violation_is_reported_and_flagged():
    costs = copy.deepcopy(COSTS)
    costs["runner"]["legs"][("p1", "p2")] = (9, 0.008, 1)  # via the depot: 2 + 3 = 5 %
    table = make_table(costs)
    found = triangle_violations(table)
    assert [(v.robot_type, v.origin, v.target, v.quantity) for v in found] == [
        ("runner", "p1", "p2", "energy_pct")
    ]
    assert found[0].via_depot == 5
    assert synthesise(golden_table(), "sortie").require_allocation().bound_guaranteed
    for encoding in ("sortie", "allocation"):
        result = synthesise(table, encoding)
        alloc = result.require_allocation()
        assert not alloc.bound_guaranteed and "p1->p2" in alloc.triangle_violations[0]
        assert any("WARNING" in n for n in alloc.notes) and "WARNING" in result.props_text


# ----------------------------------------------------------------------------- selection rules
def point(index, energy, risk, safe=True):
    ev = PolicyEvaluation(
        energy, risk, 1.0, {"r": energy}, {"r": risk}, {"r": energy}, {"r": risk}, ()
    )
    return FrontPoint(
        index, f"w{index}", 1.0, 1.0, energy + risk, ev, risk_ok=safe, battery_ok=True
    )


def test_select_rules():
    # Safe points (energy, risk): A (10, 0.09), B (12, 0.04), C (20, 0.03); D (8, 0.2) unsafe.
    # balanced: scaled over safe points, A (0, 1), B (0.2, 1/6), C (1, 0): B is nearest (0,0).
    front = [
        point(0, 8, 0.2, safe=False),
        point(1, 10, 0.09),
        point(2, 12, 0.04),
        point(3, 20, 0.03),
    ]
    assert select(front, "min-risk").index == 3
    assert select(front, "min-energy").index == 1
    assert select(front, "balanced").index == 2
    assert select(front).index == 3  # min-risk is the default
    # Ties: equal risk -> less energy wins; one safe point -> every rule returns it.
    assert select([point(0, 12, 0.03), point(1, 11, 0.03)], "min-risk").index == 1
    assert {
        select([front[0], front[2]], r).index for r in ("min-risk", "min-energy", "balanced")
    } == {2}
    with pytest.raises(InfeasibleError) as err:
        select([front[0]])
    assert err.value.best_risk == 0.2 and err.value.best_energy_pct == 8
    with pytest.raises(ValueError):
        select(front, "max-fun")


# ----------------------------------------------------------------------------- heterogeneous fleet
HOT = {
    # p3 sits in a hot room: a runner's V = 3 sorties there cost 0.09 risk, the scutum's 0.012.
    "runner": {
        "legs": {
            (DEPOT, "p1"): (3, 0.001, 1),
            ("p1", DEPOT): (3, 0.001, 1),
            (DEPOT, "p2"): (4, 0.001, 1),
            ("p2", DEPOT): (4, 0.001, 1),
            (DEPOT, "p3"): (5, 0.01, 1),
            ("p3", DEPOT): (5, 0.01, 1),
        },
        "dwell": {"p1": (1, 0), "p2": (1, 0), "p3": (1, 0.01)},
    },
    "scutum": {
        "legs": {
            (DEPOT, "p1"): (4.5, 0.0002, 1),
            ("p1", DEPOT): (4.5, 0.0002, 1),
            (DEPOT, "p2"): (6, 0.0002, 1),
            ("p2", DEPOT): (6, 0.0002, 1),
            (DEPOT, "p3"): (6, 0.0015, 1),
            ("p3", DEPOT): (6, 0.0015, 1),
        },
        "dwell": {"p1": (1.5, 0), "p2": (1.5, 0), "p3": (1.5, 0.001)},
    },
}
FLEET3 = (("robot_0", "runner"), ("robot_1", "runner"), ("robot_2", "scutum"))


@pytest.mark.parametrize("rule", ["min-risk", "min-energy", "balanced"])
def test_hot_point_goes_to_the_shielded_robot(rule):
    # Runner sorties: p1 21 % / 0.006, p2 27 % / 0.006, p3 33 % / 0.09; scutum: p1 31.5 % /
    # 0.0012, p2 40.5 % / 0.0012, p3 40.5 % / 0.012. Budget 100 - 55 = 45 %: every robot can
    # take one point only (21 + 27 > 45), so all have battery counters, the runners' a
    # symmetric pair. With a runner on p3 the team risk is at least 0.09 + 0.0012 + 0.0012 >
    # 0.09 = bound; the only safe allocation: scutum p3, one runner each on p1 and p2, risk
    # 0.006 + 0.006 + 0.012 = 0.024 (also the least risk of all), energy 21 + 27 + 40.5.
    table = make_table(
        HOT, points=("p1", "p2", "p3"), robots=FLEET3, max_risk=0.09, min_battery_pct=55
    )
    result = synthesise(table, select=rule)
    assert set(result.model.battery_counters) == {"robot_0", "robot_1", "robot_2"}
    alloc = result.require_allocation()
    assert alloc.robot("robot_2").points == ("p3",)
    assert "p3" not in alloc.robot("robot_0").points + alloc.robot("robot_1").points
    assert alloc.team_risk == approx(0.024) and alloc.team_energy_pct == approx(21 + 27 + 40.5)
    assert all(r.battery_left_pct >= 55 for r in alloc.robots)
    assert {alloc.robot(r).points for r in ("robot_0", "robot_1")} == {("p1",), ("p2",)}
    # Storm's randomised optimum within the bound (the "bounded" query; it carries the finish
    # constraint because a policy could get stuck here) is never above the deterministic one.
    assert result.model.can_block
    assert 0 < result.checks["bounded"] <= alloc.team_energy_pct * (1 + 1e-4)  # Storm: 1e-4


# ----------------------------------------------------------------------------- brute force
def brute_force(table, resolution=1.0):
    """Every allocation the encoding allows, with its expected values (points in table order)."""
    budget = math.floor(Fraction(str(table.battery_budget_pct)) / Fraction(str(resolution)))
    options = []
    for _, rtype in table.robots:
        options.append(
            {p: sortie_cost(table, rtype, p) for p in table.points if table.serves(rtype, p)}
        )
    found = []
    for assignment in itertools.product(range(len(table.robots)), repeat=len(table.points)):
        costs = [options[r].get(p) for r, p in zip(assignment, table.points, strict=True)]
        if None in costs:
            continue
        units = [0] * len(table.robots)
        for r, c in zip(assignment, costs, strict=True):
            units[r] += math.ceil(c.energy_exact / Fraction(str(resolution)))
        if max(units) > budget:
            continue
        reach, energy, risk = 1.0, 0.0, 0.0
        for c in costs:
            energy += reach * c.energy_pct
            risk += reach * c.risk
            reach *= c.success_prob
        found.append((energy, risk, reach))
    return found


def random_mission(seed):
    rng = random.Random(seed)
    points = ("p1", "p2", "p3", "p4")
    costs = {}
    for rtype, fe, fr in (("runner", 1.0, 1.0), ("scutum", 1.4, 0.25)):
        legs, dwell = {}, {}
        for p in points:
            e, r = rng.uniform(1, 4), rng.uniform(0, 0.01)
            legs[(DEPOT, p)] = (round(fe * e, 2), round(fr * r, 5), round(rng.uniform(0.97, 1), 3))
            legs[(p, DEPOT)] = (round(fe * e, 2), round(fr * r, 5), 1.0)
            dwell[p] = (round(fe * rng.uniform(0.5, 1.5), 2), round(fr * rng.uniform(0, 0.01), 5))
        costs[rtype] = {"legs": legs, "dwell": dwell}
    return make_table(
        costs,
        points=points,
        robots=FLEET3,
        max_risk=1.0,
        min_battery_pct=round(rng.uniform(45, 65), 1),
    )


@pytest.mark.parametrize("seed", [3, 4, 5, 6, 8])
def test_sortie_encoding_matches_brute_force(seed):
    # Battery counters (with their merging floors and ceilings) and the symmetry between the two
    # runners must not lose or add any allocation's value.
    table = random_mission(seed)
    result = synthesise(table, "sortie", multi_objective=False)
    assert result.model.battery_counters  # the budget binds
    found = brute_force(table)
    if seed == 5:  # budget 37.1 %: no allocation fits, and the model agrees
        assert found == [] and not result.feasible and result.checks["end"] < 1.0
        return
    assert result.checks["C2"] == approx(min(e for e, _, _ in found))
    assert result.checks["C3"] == approx(min(r for _, r, _ in found))
    assert result.checks["C1"] == approx(max(p for _, _, p in found))
    for p in result.front:  # each front point is an allocation's value, and optimal for its weights
        assert any(p.team_energy_pct == approx(e) and p.team_risk == approx(r) for e, r, _ in found)
        best = min(p.weight_energy * e + p.weight_risk * r for e, r, _ in found)
        assert p.weighted_value == approx(best, rel=1e-7)


# ----------------------------------------------------------------------------- routes = paper
def two_way(legs):
    """Symmetric legs: {(a, b): cost} -> both directions."""
    return {**legs, **{(b, a): c for (a, b), c in legs.items()}}


# Two points with an internal door beside a source (as on Map C): p1<->p2 is short (runner
# 1.5 %, scutum 2 %) but hot (0.012 / 0.005 risk, above the 0.011 / 0.0045 through the depot).
# No leg fails. runner: depot<->p1 2 % / 0.001, depot<->p2 3 % / 0.01, inspect p1 1 % / 0,
# p2 1 % / 0.02; scutum: depot<->p1 3 % / 0.002, depot<->p2 4.5 % / 0.0025, inspect p1
# 1.5 % / 0.0005, p2 1.5 % / 0.005.
DOOR = {
    "runner": {
        "legs": two_way(
            {
                (DEPOT, "p1"): (2, 0.001, 1),
                (DEPOT, "p2"): (3, 0.01, 1),
                ("p1", "p2"): (1.5, 0.012, 1),
            }
        ),
        "dwell": {"p1": (1, 0), "p2": (1, 0.02)},
    },
    "scutum": {
        "legs": two_way(
            {
                (DEPOT, "p1"): (3, 0.002, 1),
                (DEPOT, "p2"): (4.5, 0.0025, 1),
                ("p1", "p2"): (2, 0.005, 1),
            }
        ),
        "dwell": {"p1": (1.5, 0.0005), "p2": (1.5, 0.005)},
    },
}


def paper_done_states_have_everyone_home(result) -> bool:
    built = storm.build(result.model)
    done = built.model.labeling.get_states("done")
    states = [s for s in range(built.nr_states) if done.get(s)]
    homes = [json.loads(str(built.model.state_valuations.to_json(s))) for s in states]
    return bool(states) and all(
        v[f"loc_{rid}"] == 0 for v in homes for rid in result.table.robot_ids
    )


def test_door_table_paper_and_route_optima_agree_exactly():
    # Paper optimum, by hand (V = 3, both robots start and end at the depot, no point has a
    # leg to itself, so between two visits of one point a robot goes to the other point or
    # home):
    # * energy: one robot alternating p1, p2 six times needs depot->p1, five moves between the
    #   points and p2->depot (or the mirror image): the runner 2 + 5*1.5 + 3 + 6*1 = 18.5 %. A
    #   trip home instead of a move costs >= 4 > 1.5, a second robot two more depot legs, the
    #   scutum more per leg: C2 = 18.5, the route p1, p2 of the runner (RR).
    # * risk: a move between the points (0.012 / 0.005) is dearer than going home and out
    #   (0.011 / 0.0045), so the least risk makes sorties, each visit by the type with the
    #   cheaper sortie: p1 the runner (0.002 < 0.0045 + 0.0005), p2 the scutum (0.01 < 0.04):
    #   C3 = 3*0.002 + 3*0.01 = 0.036, the routes of RS (one point each: sorties).
    # Routes: RR 18.5 / 0.001 + 5*0.012 + 0.01 + 0.06 = 0.131; SS 26.5 / 0.046; RS 46.5 /
    # 0.036; SR 43.5 / 0.1335: the same optima, exactly.
    table = make_table(DOOR)
    assert {(v.robot_type, v.quantity) for v in triangle_violations(table)} == {
        ("runner", "risk"),
        ("scutum", "risk"),
    }
    paper = synthesise(table, "paper")
    route = synthesise(table, "allocation")
    assert "loc_robot_0=AT_depot & loc_robot_1=AT_depot" in paper.model.text
    assert paper_done_states_have_everyone_home(paper)
    for name, value in (("C2", "37/2"), ("C3", "9/250"), ("C1", "1")):
        assert paper.exact[name] == route.exact[name] == value, name
    assert [(p.team_energy_pct, p.team_risk) for p in route.front] == [
        approx(v) for v in [(18.5, 0.131), (26.5, 0.046), (46.5, 0.036)]
    ]
    # The paper front has one more vertex, (29.5, 0.043): the runner makes one of p1's visits
    # and the scutum the rest, a split of one point's visits that the allocation (each point
    # to one robot) leaves out by design.
    assert [(p.team_energy_pct, p.team_risk) for p in paper.front] == [
        approx(v) for v in [(18.5, 0.131), (26.5, 0.046), (29.5, 0.043), (46.5, 0.036)]
    ]
    for result in (paper, route):  # min-risk: the runner's p1 sorties, the scutum's p2 ones
        alloc = result.require_allocation()
        assert alloc.robot("robot_0").route == (DEPOT, "p1", DEPOT, "p1", DEPOT, "p1", DEPOT)
        assert alloc.robot("robot_1").route == (DEPOT, "p2", DEPOT, "p2", DEPOT, "p2", DEPOT)
        assert alloc.team_risk == approx(0.036) and alloc.team_energy_pct == approx(46.5)


def triangle_costs():
    """Three points on a triangle around the depot: depot<->p 3 units, p<->q 2 units.

    Runner per unit 1 % and 0.001 risk; the scutum 1.5x the energy, 0.25x the risk; inspections
    runner 1 % and 0.001 (p3, hot: 0.004), scutum the same factors. No leg fails.
    """
    costs = {}
    for rtype, fe, fr in (("runner", 1, 1), ("scutum", 1.5, 0.25)):
        legs = {}
        for p in ("p1", "p2", "p3"):
            legs[(DEPOT, p)] = legs[(p, DEPOT)] = (3 * fe, 0.003 * fr, 1)
        for a, b in itertools.permutations(("p1", "p2", "p3"), 2):
            legs[(a, b)] = (2 * fe, 0.002 * fr, 1)
        dwell = {"p1": (fe, 0.001 * fr), "p2": (fe, 0.001 * fr), "p3": (fe, 0.004 * fr)}
        costs[rtype] = {"legs": legs, "dwell": dwell}
    return costs


def test_triangle_table_paper_and_route_optima_agree_exactly():
    # Paper optimum, by hand (V = 3): a robot's 9 visits need 2 depot legs and 8 moves between
    # points (no leg to itself; a trip home, 2*3 units, is dearer than a 2-unit move), so one
    # robot doing everything costs at least 2*3 + 8*2 = 22 units of legs; every extra robot
    # adds two depot legs and takes moves away only one for one. Every leg and inspection is
    # dearer in energy for the scutum (1.5x) and in risk for the runner (4x). So:
    #   C2 = the runner alone: 22 % + 9 inspections 9 % = 31 %;
    #   C3 = the scutum alone: 0.25 * (0.022 + 3*(0.001 + 0.001 + 0.004)) = 0.01.
    # The index-order tour p1, p2, p3, p1, ... is one of those optimal orders, so the route
    # encoding reaches both optima: route p1->p2->p3 V times, legs 3 + 8*2 + 3 units.
    table = make_table(triangle_costs(), points=("p1", "p2", "p3"))
    assert triangle_violations(table) == ()
    paper = synthesise(table, "paper")
    route = synthesise(table, "allocation")
    assert paper_done_states_have_everyone_home(paper)
    assert paper.exact["C2"] == route.exact["C2"] == "31"
    assert paper.exact["C3"] == route.exact["C3"] == "1/100"
    assert [(p.team_energy_pct, p.team_risk) for p in paper.front] == [
        approx((p.team_energy_pct, p.team_risk)) for p in route.front
    ]
    # the paper's min-risk (the envelope-aware rule may pick another: the scutum's mask alone
    # would allow sorties beyond its battery)
    scutum = synthesise(table, "allocation", select="paper-min-risk").require_allocation()
    scutum = scutum.robot("robot_1")
    assert scutum.route == (DEPOT, *("p1", "p2", "p3") * 3, DEPOT)
    assert paper.require_allocation().robot("robot_1").completed_energy_pct == approx(46.5)
    assert scutum.completed_energy_pct == approx(46.5)  # 1.5 * 31
    # The sortie bound is much dearer: 3 * (6 + 1) units per point.
    assert synthesise(table, "sortie").checks["C2"] == approx(63.0)


# ----------------------------------------------------------------------------- route brute force
def route_mission(seed, n_points=4):
    """Random 3-robot mission with legs between points (some failing, some missing)."""
    rng = random.Random(seed)
    points = tuple(f"p{i + 1}" for i in range(n_points))
    where = {DEPOT: (0.0, 0.0), **{p: (rng.uniform(-10, 10), rng.uniform(2, 12)) for p in points}}
    hot = {p: rng.uniform(0, 0.01) for p in where}
    costs = {}
    for rtype, fe, fr in (("runner", 1.0, 1.0), ("scutum", 1.4, 0.25)):
        legs = {}
        for a, b in itertools.permutations(where, 2):
            if DEPOT not in (a, b) and seed % 3 == 1 and rng.random() < 0.3:
                continue  # a missing leg: that move is impossible
            d = math.dist(where[a], where[b]) * rng.uniform(0.9, 1.3)
            legs[(a, b)] = (
                round(fe * 0.3 * d, 2),
                round(fr * (0.0005 * d + hot[a] + hot[b]), 5),
                round(rng.uniform(0.97, 1), 3) if rng.random() < 0.5 else 1.0,
            )
        dwell = {p: (round(fe * rng.uniform(0.5, 1.5), 2), round(fr * hot[p], 5)) for p in points}
        costs[rtype] = {"legs": legs, "dwell": dwell}
    return make_table(
        costs,
        points=points,
        robots=FLEET3,
        visits={3: 2, 7: 2, 11: 1}.get(seed, 3),
        max_risk=1.0,
        min_battery_pct=round(rng.uniform(45, 75), 1),
    )


def route_step(table, mine, point):
    """(legs with repetitions, inspections) charged when ``point`` goes to the robot serving
    ``mine`` (its points in table order): the leg into it, and with its last point the
    closing legs."""
    v = table.visits
    i = mine.index(point)
    legs = [(DEPOT, point, 1)] if i == 0 else [(mine[i - 1], point, v)]
    if point == mine[-1] and i == 0:
        legs += [(DEPOT, point, v - 1), (point, DEPOT, v)]
    elif point == mine[-1]:
        legs += [(point, mine[0], v - 1), (point, DEPOT, 1)]
    return [leg for leg in legs if leg[2] > 0], [(point, v)]


def route_cost(table, rtype, legs, inspections, what, exact=False):
    value = exact_decimal if exact else float
    return sum(n * value(getattr(table.legs[(rtype, a, b)], what)) for a, b, n in legs) + sum(
        n * value(getattr(table.dwell[(rtype, q)], what)) for q, n in inspections
    )


def route_brute_force(table, resolution=1.0):
    """Every allocation the route encoding allows: (expected E, R, P(done), completed E, R).

    Completed values walk each robot's route leg by leg; the battery is checked on the charges
    the encoding makes (first point, each further one, closing legs), each rounded up; expected
    values charge them in point order, a robot's closing legs with its last point.
    """
    v, res = table.visits, Fraction(str(resolution))
    budget = math.floor(exact_decimal(table.battery_budget_pct) / res)
    kinds = [t for _, t in table.robots]
    found = []
    for assignment in itertools.product(range(len(table.robots)), repeat=len(table.points)):
        owner = dict(zip(table.points, assignment, strict=True))
        mine = {r: [p for p in table.points if owner[p] == r] for r in range(len(kinds))}
        walked = [
            (kinds[r], a, b)
            for r, pts in mine.items()
            for a, b in itertools.pairwise(route_of(pts, v))
        ]
        if any(k not in table.legs for k in walked) or any(
            not table.serves(kinds[owner[p]], p) for p in table.points
        ):
            continue
        used = [0] * len(kinds)
        reach, energy, risk = 1.0, 0.0, 0.0
        for p in table.points:
            r = owner[p]
            legs, inspections = route_step(table, mine[r], p)
            # the point's own leg and inspections, and the closing legs, are rounded apart
            for part, seen in ((legs[:1], inspections), (legs[1:], [])):
                if part:
                    exact = route_cost(table, kinds[r], part, seen, "energy_pct", exact=True)
                    used[r] += math.ceil(exact / res)
            energy += reach * route_cost(table, kinds[r], legs, inspections, "energy_pct")
            risk += reach * route_cost(table, kinds[r], legs, inspections, "risk")
            reach *= math.prod(table.legs[(kinds[r], a, b)].success_prob ** n for a, b, n in legs)
        if max(used) > budget:
            continue
        inspected = [(kinds[owner[p]], p) for p in table.points]
        completed = [
            sum(getattr(table.legs[k], what) for k in walked)
            + sum(v * getattr(table.dwell[k], what) for k in inspected)
            for what in ("energy_pct", "risk")
        ]
        found.append((energy, risk, reach, *completed))
    return found


@pytest.mark.parametrize(
    "seed, n_points",
    # seeds 1, 4, 7, 10, 13: some legs between points missing; 3, 7: V = 2; 11: V = 1
    [(0, 4), (0, 5), (1, 4), (2, 5), (3, 5), (4, 5), (7, 5), (10, 4), (11, 5), (13, 5)],
)
def test_route_encoding_matches_brute_force(seed, n_points):
    # The early closing of routes, the guards that keep it small (open routes at most the
    # points to come, a server left for every point, same-type robots in fleet order), the
    # battery counters and their lifts must not lose or add any allocation's value.
    table = route_mission(seed, n_points)
    result = synthesise(table, multi_objective=False, exact_check=False)
    found = route_brute_force(table)
    assert found, "pick a seed with at least one allocation"
    assert result.model.battery_counters  # the budget binds
    assert result.checks["C2"] == approx(min(e for e, *_ in found))
    assert result.checks["C3"] == approx(min(r for _, r, *_ in found))
    assert result.checks["C1"] == approx(max(p for _, _, p, *_ in found))
    for p in result.front:  # each front point is an allocation's value, optimal for its weights
        same = [f for f in found if (p.team_energy_pct, p.team_risk) == approx(f[:2])]
        assert same and any(
            (p.evaluation.completed_team_energy_pct, p.evaluation.completed_team_risk)
            == approx(f[3:])
            for f in same
        )
        best = min(p.weight_energy * e + p.weight_risk * r for e, r, *_ in found)
        assert p.weighted_value == approx(best, rel=1e-7)
    for robot in result.require_allocation().robots:
        assert robot.route == route_of(robot.points, table.visits)


def test_route_encoding_reports_when_no_route_fits_the_batteries():
    table = route_mission(5)  # budget 25 %: no allocation's routes fit
    assert route_brute_force(table) == []
    result = synthesise(table)
    assert not result.feasible and result.checks["end"] < 1.0
    assert (
        "battery" in result.infeasibility.reasons[0] and "routes" in result.infeasibility.reasons[0]
    )


def test_route_encoding_without_a_binding_budget_never_blocks():
    # Every type serves every point along every leg and no budget binds: no guard can strand a
    # point, so the model needs no blocked state (and keeps Storm's Pareto query).
    table = dataclasses.replace(route_mission(0), min_battery_pct=0.0)
    legs = dict(table.legs)
    assert all(
        (t, a, b) in legs
        for t in ("runner", "scutum")
        for a in table.points
        for b in table.points
        if a != b
    )
    result = synthesise(table, exact_check=False)
    assert not result.model.can_block and not result.model.battery_counters
    built = storm.build(result.model)
    deadlock = built.model.labeling.get_states("deadlock")
    assert not any(deadlock.get(s) for s in range(built.nr_states))
    assert "pareto" in result.checks
    found = route_brute_force(table)
    assert result.checks["C2"] == approx(min(e for e, *_ in found))
    assert result.checks["C3"] == approx(min(r for _, r, *_ in found))


# ----------------------------------------------------------------------------- outputs
def test_write_outputs(tmp_path):
    result = synthesise(golden_table())
    paths = write_outputs(result, tmp_path / "run")
    assert sorted(p.name for p in paths.values()) == sorted(
        [
            "model.prism",
            "model.props",
            "abstraction.json",
            "pareto.csv",
            "pareto.png",
            "allocation.json",
        ]
    )
    assert paths["model.prism"].read_text() == result.model.text
    assert AbstractionTable.from_json(paths["abstraction.json"].read_text()) == result.table
    alloc = Allocation.from_json(paths["allocation.json"].read_text())
    assert alloc == result.allocation
    rows = list(csv.DictReader(paths["pareto.csv"].open()))
    policies = [r for r in rows if r["kind"] == "policy"]
    assert len(policies) == 2 and [r["selected"] for r in policies] == ["0", "1"]  # RR, SS
    assert len([r for r in rows if r["kind"] == "storm_pareto_vertex"]) == 2
    assert paths["pareto.png"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    props = paths["model.props"].read_text()
    assert '// RESULT: 1\nPmax=? [F "done"]' in props
    assert '// RESULT: 30.74\nR{"energy"}min=? [F "end"]' in props

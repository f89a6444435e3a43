"""Synthesis on the bundled maps' real abstraction tables (calibrated in the physics).

The claims the maps are built to show (the allocation encoding, min-risk selection):

(a) within the battery limits, the least team risk is at most 60 % of the map's risk bound;
(b) the energy-optimal policy, without the risk constraint, exceeds the bound;
(c) on Map B the min-risk allocation gives the hottest points, p4 and p5 (reactor hall and pump
    room), to the shielded scutum robot_2.

The solo calibration (one robot alone, the means) runs the physics once per option (``rollouts=1``) and is cached under
``$AMARL_CACHE_DIR`` (a fresh folder per test session, see conftest): Map B takes about a minute.
A failing claim prints the numbers (least risk, energy-optimal risk, bound, per-point risks per
type) so that the map, not the test, can be adjusted.
"""

from __future__ import annotations

import pytest

from amarl_sim.abstraction import DEPOT, AbstractionTable
from amarl_sim.synthesis import SynthesisResult, synthesise

MAPS = {"C": "runner,runner", "A": "runner,runner", "B": "runner,runner,scutum"}


@pytest.fixture(scope="module")
def synthesised() -> dict[str, tuple[AbstractionTable, SynthesisResult]]:
    from amarl_sim.abstraction.derive import SoloCalibrationSettings, derive_abstraction
    from amarl_sim.plant import load_plant

    out = {}
    for world, fleet in MAPS.items():
        table, _ = derive_abstraction(load_plant(world, fleet), SoloCalibrationSettings(rollouts=1))
        out[world] = (table, synthesise(table, "allocation", select="min-risk"))
    return out


def point_risks(table: AbstractionTable) -> str:
    """Per type and point: the risk of V sorties there (legs and inspections) and of the V
    inspections alone."""
    v = table.visits
    lines = []
    for rtype in table.robot_types:
        cells = []
        for p in table.points:
            if not table.serves(rtype, p):
                continue
            legs = table.legs[(rtype, DEPOT, p)].risk + table.legs[(rtype, p, DEPOT)].risk
            dwell = table.dwell[(rtype, p)].risk
            cells.append(f"{p} {v * (legs + dwell):.4f} (inspect {v * dwell:.4f})")
        lines.append(f"{rtype}: " + ", ".join(cells))
    return "; ".join(lines)


def figures(table: AbstractionTable, result: SynthesisResult) -> str:
    least = min(p.evaluation.completed_team_risk for p in result.front)
    cheapest = result.front[0].evaluation.completed_team_risk
    return (
        f"{table.world}: least team risk within the batteries {least:.4f}, energy-optimal "
        f"policy's risk {cheapest:.4f}, bound {table.max_risk:g}; V sorties per point: "
        f"{point_risks(table)}"
    )


@pytest.mark.parametrize("world", list(MAPS))
def test_least_risk_is_well_within_the_bound(synthesised, world):
    table, result = synthesised[world]
    assert result.feasible, result.infeasibility.describe()
    # The bound is checked on the completed run (every leg succeeds), the one that spends most.
    least = min(p.evaluation.completed_team_risk for p in result.front)
    assert least <= 0.6 * table.max_risk, figures(table, result)
    assert float(result.checks["C3"]) <= least + 1e-9  # the expected value can only be lower


@pytest.mark.parametrize("world", list(MAPS))
def test_energy_optimal_policy_breaks_the_bound(synthesised, world):
    table, result = synthesised[world]
    # The front is sorted by energy: its first point is the energy optimum (ties: less risk),
    # found without the risk constraint and within the batteries.
    cheapest = result.front[0]
    assert cheapest.team_energy_pct == pytest.approx(float(result.checks["C2"]), rel=1e-9)
    assert cheapest.evaluation.completed_team_risk > table.max_risk, figures(table, result)
    assert not cheapest.safe


def test_map_b_sends_the_scutum_to_the_hottest_points(synthesised):
    table, result = synthesised["B"]
    # p4 and p5 are the hottest points: the runner's V sorties there carry the most risk.
    runner = {
        p: table.legs[("runner", DEPOT, p)].risk
        + table.legs[("runner", p, DEPOT)].risk
        + table.dwell[("runner", p)].risk
        for p in table.points
    }
    assert sorted(runner, key=runner.get)[-2:] in (["p4", "p5"], ["p5", "p4"]), point_risks(table)
    alloc = result.require_allocation()
    assert alloc.rule == "min-risk"
    assert dict(table.robots)["robot_2"] == "scutum"
    scutum = alloc.robot("robot_2")
    assert {"p4", "p5"} <= set(scutum.points), (
        f"allocation {[(r.robot_id, r.points) for r in alloc.robots]}; {figures(table, result)}"
    )
    assert alloc.completed_team_risk <= table.max_risk


def test_calibration_cache_is_keyed_by_the_physics_defaults(monkeypatch) -> None:
    # Calibration rollouts run at the default physics settings; a changed default (rate,
    # solver, control rate) must not reuse tables calibrated under the old one.
    from amarl_sim.abstraction import derive
    from amarl_sim.abstraction.derive import SoloCalibrationSettings
    from amarl_sim.plant import load_plant
    from amarl_sim.sim import physics

    plant, cal = load_plant("C", "runner,runner"), SoloCalibrationSettings(rollouts=1)
    before = derive._cache_key(plant, cal)
    settings = physics.PhysicsSettings
    monkeypatch.setattr(physics, "PhysicsSettings", lambda: settings(control_hz=15))
    assert derive._cache_key(plant, cal) != before

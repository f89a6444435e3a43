"""Rollouts in the physics: every bundled world, determinism, multi-robot traffic."""

from __future__ import annotations

import pytest

from amarl_sim.sim.mission import MissionSim, Phase, run_routes

ROUTES = {
    "C": ("runner,runner", {"robot_0": ["p1", "p4", "depot"], "robot_1": ["p2", "p3", "depot"]}),
    "A": ("runner,runner", {"robot_0": ["p1", "p6", "depot"], "robot_1": ["p3", "p4", "depot"]}),
    "B": (
        "runner,runner,scutum",
        {"robot_0": ["p1", "p8", "depot"], "robot_1": ["p3", "depot"], "robot_2": ["p4", "depot"]},
    ),
}


@pytest.mark.parametrize("world", list(ROUTES))
def test_rollout_in_each_world(world: str) -> None:
    from amarl_sim.plant import load_plant

    fleet, routes = ROUTES[world]
    plant = load_plant(world, fleet)
    rep = run_routes(plant.world, plant.fleet, plant.option_paths, routes, seed=0)
    assert rep["success"], rep
    for rid, stops in routes.items():
        r = rep["robots"][rid]
        assert [o["target"] for o in r["options"]] == stops
        assert all(o["success"] for o in r["options"])
        assert 0 < r["energy_used_pct"] < 100 and r["battery_left_pct"] == pytest.approx(
            100 - r["energy_used_pct"]
        )
        assert r["risk"] > 0 and r["distance_m"] > 5
        # Options account for the robot's dose; the rest is taken parked at the depot while
        # the others finish (an idle robot still draws power and takes dose).
        opt_risk = sum(o["risk"] for o in r["options"])
        assert 0 < opt_risk <= r["risk"] + 1e-6
    assert rep["physics_steps"] > 0 and rep["robot_contacts"] == 0


def test_same_seed_same_report(plant_c) -> None:
    _, routes = ROUTES["C"]
    a = run_routes(plant_c.world, plant_c.fleet, plant_c.option_paths, routes, seed=3)
    b = run_routes(plant_c.world, plant_c.fleet, plant_c.option_paths, routes, seed=3)
    a.pop("wall_time_s"), b.pop("wall_time_s")
    assert a == b


def test_a_reset_plant_steps_as_a_new_one(plant_c, plant_b) -> None:
    # Training reuses one client for all of a run's episodes (PlantSim.reset); a resumed run
    # starts from a new client: both must give the same records.
    import pybullet as p

    from amarl_sim.sim.physics import PlantSim

    _, routes = ROUTES["C"]
    args = (plant_c.world, plant_c.fleet, plant_c.option_paths)
    new = run_routes(*args, routes, seed=3)
    with PlantSim(plant_c.world) as sim:
        other = {"robot_0": ["p2", "depot"], "robot_1": ["p3", "p4", "depot"]}
        run_routes(*args, other, seed=1, sim=sim)
        reused = run_routes(*args, routes, seed=3, sim=sim)
        assert p.isConnected(sim.client)  # its owner closes it
    new.pop("wall_time_s"), reused.pop("wall_time_s")
    assert reused == new
    with PlantSim(plant_b.world) as sim, pytest.raises(ValueError, match="another world"):
        MissionSim(*args, sim=sim)


def test_scutum_takes_less_risk_on_the_same_trip(plant_b) -> None:
    def trip(rid: str) -> dict:
        rep = run_routes(plant_b.world, plant_b.fleet, plant_b.option_paths, {rid: ["p4", "depot"]})
        assert rep["success"]
        return rep["robots"][rid]

    runner, scutum = trip("robot_0"), trip("robot_2")
    assert scutum["risk"] < 0.2 * runner["risk"]
    # Heavier and slower: more energy for the same trip, from the physics (in joules).
    assert scutum["energy_used_pct"] * 6.0 > 1.2 * runner["energy_used_pct"] * 4.0


def test_empty_battery_fails_the_option(plant_c) -> None:
    from dataclasses import replace

    from amarl_sim.fleet import Fleet

    weak = replace(plant_c.fleet.types[0], battery_capacity_wh=0.02)
    fleet = Fleet((weak,), "test")
    rep = run_routes(plant_c.world, fleet, plant_c.option_paths, {"robot_0": ["p2", "depot"]})
    r = rep["robots"]["robot_0"]
    assert not rep["success"] and r["failure"] == "battery empty"
    assert r["options"][-1]["success"] is False and r["battery_left_pct"] == 0.0


def test_option_time_limit(plant_c) -> None:
    from dataclasses import replace

    world = replace(plant_c.world, mission=replace(plant_c.world.mission, option_time_limit_s=3.0))
    rep = run_routes(world, plant_c.fleet, plant_c.option_paths, {"robot_0": ["p2"]})
    assert rep["robots"]["robot_0"]["failure"] == "option time limit"


def test_decisions_are_asynchronous(plant_c) -> None:
    ms = MissionSim(plant_c.world, plant_c.fleet, plant_c.option_paths, seed=0)
    try:
        ms.start_option("robot_0", "p1")
        ms.start_option("robot_1", "p2")
        ended = ms.run_until_decision()
        assert len(ended) == 1  # the two options end at different times
        other = "robot_1" if ended[0].robot == "robot_0" else "robot_0"
        assert ms.robots[other].phase in (Phase.TRAVEL, Phase.INSPECT)
    finally:
        ms.close()


def test_robots_pass_each_other_without_deadlock(plant_c) -> None:
    # Crossing trips through the same doors in opposite directions, at the same time.
    routes = {"robot_0": ["p1", "p2", "p1", "depot"], "robot_1": ["p2", "p1", "p2", "depot"]}
    rep = run_routes(plant_c.world, plant_c.fleet, plant_c.option_paths, routes, seed=0)
    assert rep["success"], {k: v["failure"] for k, v in rep["robots"].items()}

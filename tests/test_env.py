"""The PettingZoo environment: API conformance, masks, asynchronous decisions, determinism."""

from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from amarl_sim.env import BatterySchedule, PatrolEnv
from amarl_sim.world import DEPOT


@pytest.mark.parametrize("allocation", [None, {"robot_0": ["p1", "p4"], "robot_1": ["p2", "p3"]}])
def test_parallel_api(plant_c, allocation) -> None:
    parallel_api_test(PatrolEnv(plant_c, allocation=allocation), num_cycles=40)


def test_parallel_api_heterogeneous(plant_b) -> None:
    parallel_api_test(PatrolEnv(plant_b), num_cycles=15)


def _random_episode(env: PatrolEnv, seed: int, rng_seed: int) -> list:
    rng = np.random.default_rng(rng_seed)
    obs, infos = env.reset(seed=seed)
    trace = []
    while env.agents:
        acts = {}
        for a in env.agents:
            mask = obs[a]["action_mask"]
            assert mask.any(), "a mask is never empty"
            if infos[a]["needs_action"]:
                # Robots deciding at the same instant do not pick the same point.
                options = [i for i in np.flatnonzero(mask) if i == 0 or i not in acts.values()]
                acts[a] = int(rng.choice(options))
        obs, rew, term, trunc, infos = env.step(acts)
        trace.append((acts, {a: round(r, 9) for a, r in rew.items()},
                      {a: o["observation"].tolist() for a, o in obs.items()}))  # fmt: skip
    return trace + [env.episode_report()["outcome"]]


def test_multi_step_determinism(plant_c) -> None:
    env = PatrolEnv(plant_c)
    first = _random_episode(env, seed=5, rng_seed=1)
    again = _random_episode(env, seed=5, rng_seed=1)
    assert len(first) > 5 and first == again


def test_amarl_mask_is_the_allocation(plant_c) -> None:
    env = PatrolEnv(plant_c, allocation={"robot_0": ["p1", "p4"], "robot_1": ["p2", "p3"]})
    obs, infos = env.reset(seed=0)
    targets = env.targets
    allowed = {a: {targets[i] for i in np.flatnonzero(obs[a]["action_mask"])} for a in env.agents}
    assert allowed == {"robot_0": {"depot", "p1", "p4"}, "robot_1": {"depot", "p2", "p3"}}
    rl = PatrolEnv(plant_c)
    obs, _ = rl.reset(seed=0)
    assert obs["robot_0"]["action_mask"].all()  # at the depot everything is allowed


def test_amarl_mask_drops_a_point_once_the_robot_made_its_visits(plant_c) -> None:
    # robot_0 may make one visit of p1: after it, p1 leaves its mask, even back at the depot
    # (under RL, or with all V visits still to make, p1 would be offered again).
    env = PatrolEnv(plant_c, allocation={"robot_0": {"p1": 1}, "robot_1": ["p2", "p3"]})
    obs, infos = env.reset(seed=0)
    t = env.targets
    actions = {"robot_0": t.index("p1"), "robot_1": t.index("p2")}
    for _ in range(20):
        obs, _, term, trunc, infos = env.step(actions)
        assert not any(term.values()) and not any(trunc.values())
        ready = [a for a in infos if infos[a]["needs_action"]]
        if "robot_0" in ready and env.ms.robots["robot_0"].location == DEPOT:
            break
        actions = {}
        for a in ready:  # robot_0 goes home; robot_1 to any point its mask offers
            offered = np.flatnonzero(obs[a]["action_mask"])
            actions[a] = 0 if a == "robot_0" else int(offered[-1])
    else:
        pytest.fail("robot_0 never came back to the depot")
    assert env.robot_visits["robot_0"]["p1"] == 1
    assert {t[i] for i in np.flatnonzero(obs["robot_0"]["action_mask"])} == {DEPOT}


def test_decisions_are_asynchronous_and_costs_reported(plant_c) -> None:
    env = PatrolEnv(plant_c)
    obs, infos = env.reset(seed=0)
    assert all(infos[a]["needs_action"] for a in env.agents)
    obs, rew, term, trunc, infos = env.step({"robot_0": 1, "robot_1": 2})  # p1 and p2
    ready = [a for a in infos if infos[a]["needs_action"]]
    assert len(ready) == 1
    a = ready[0]
    assert infos[a]["cost"] > 0 and infos[a]["energy_pct"] > 0 and rew[a] > 0  # a needed visit
    other = "robot_1" if a == "robot_0" else "robot_0"
    assert rew[other] == 0.0 and not infos[other]["needs_action"]
    here = env.targets.index(env.ms.robots[a].location)  # staying put is no visit: masked
    assert obs[a]["action_mask"][here] == 0
    with pytest.raises(ValueError, match="masked out"):
        env.step({a: here})


def test_completed_mission_returns_home_and_succeeds(plant_c) -> None:
    env = PatrolEnv(plant_c, allocation={"robot_0": ["p1", "p4"], "robot_1": ["p2", "p3"]})
    plan = {"robot_0": ["p1", "p4"] * 3, "robot_1": ["p2", "p3"] * 3}
    obs, infos = env.reset(seed=0)
    total = {a: 0.0 for a in env.agents}
    while env.agents:
        acts = {a: env.targets.index(plan[a].pop(0) if plan[a] else "depot")
                for a in env.agents if infos[a]["needs_action"]}  # fmt: skip
        obs, rew, term, trunc, infos = env.step(acts)
        for a, r in rew.items():
            total[a] += r
    rep = env.episode_report()
    assert rep["outcome"] == "success", rep["failure"]
    assert all(v == 3 for v in rep["visits"].values())
    assert all(r["options"][-1]["target"] == "depot" for r in rep["robots"].values())
    assert all(t > 100 for t in total.values())  # visits and the completion bonus


def test_battery_schedule_is_lenient_then_strict() -> None:
    s = BatterySchedule(start_fraction=0.0, strict_from=0.5)
    assert s.required_pct(30, 0, 200) == 0.0
    assert s.required_pct(30, 50, 200) == pytest.approx(15.0)
    assert s.required_pct(30, 100, 200) == 30.0 and s.required_pct(30, 199, 200) == 30.0


def test_shield_narrows_the_amarl_mask_and_never_empties_it(plant_c, tmp_path) -> None:
    from amarl_sim.experiments.synth import synthesise_plant
    from amarl_sim.synthesis.shield import Shield

    result = synthesise_plant(plant_c, tmp_path)
    quotas = {r.robot_id: dict(r.visits) for r in result.allocation.robots}
    masks, envs = {}, {}
    for name, budget in (("free", 1e6), ("none", 0.0)):
        shield = Shield(result.table, quotas, dict.fromkeys(quotas, budget),
                        dict.fromkeys(quotas, budget))  # fmt: skip
        envs[name] = env = PatrolEnv(plant_c, allocation=quotas, shield=shield)
        obs, _ = env.reset(seed=0)
        masks[name] = {a: obs[a]["action_mask"].copy() for a in env.agents}
    plain = PatrolEnv(plant_c, allocation=quotas)
    obs, _ = plain.reset(seed=0)
    for a in plain.agents:
        # A budget nothing can break leaves the mask alone; none at all leaves the dock only.
        assert (masks["free"][a] == obs[a]["action_mask"]).all()
        assert masks["none"][a].tolist() == [1] + [0] * len(plant_c.world.point_names)
    # With nothing affordable the robots wait in the dock once, are retired, and the episode
    # ends safe but incomplete.
    env = envs["none"]
    _, _, terms, _, _ = env.step(dict.fromkeys(env.agents, 0))
    assert all(terms.values()) and env.outcome == "stopped"
    assert "stopped by the shield" in env.failure
    report = env.episode_report()
    assert report["shield"]["retired"] == sorted(quotas) and report["team_risk"] == 0.0
    with pytest.raises(ValueError, match="needs an allocation"):
        PatrolEnv(plant_c, shield=shield)

"""The PettingZoo environment: API conformance, masks, asynchronous decisions, determinism."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from amarl_sim.env import (
    NOOP_WAIT_S,
    BatterySchedule,
    PatrolEnv,
    RenderConfig,
    Reward,
    RewardConfig,
    allocation_quotas,
)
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
                      {a: o["observation"].tolist() for a, o in obs.items()}))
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
    # The dock is not offered while a point of the robot's share is open.
    assert allowed == {"robot_0": {"p1", "p4"}, "robot_1": {"p2", "p3"}}
    t = env.targets
    obs, _, _, _, infos = env.step({"robot_0": t.index("p1"), "robot_1": t.index("p2")})
    (a,) = [a for a in infos if infos[a]["needs_action"]]
    here = env.ms.robots[a].location
    share = {"robot_0": {"p1", "p4"}, "robot_1": {"p2", "p3"}}[a]
    assert {t[i] for i in np.flatnonzero(obs[a]["action_mask"])} == share - {here}
    rl = PatrolEnv(plant_c)
    obs, _ = rl.reset(seed=0)
    mask = obs["robot_0"]["action_mask"]
    assert mask[: rl.noop_action].all() and mask[rl.noop_action] == 0  # every target, no no-op


def test_amarl_mask_drops_a_point_once_the_robot_made_its_visits(plant_c) -> None:
    # robot_0 may make one visit of p1: after it, p1 leaves its mask, even back at the depot
    # (under RL, or with all V visits still to make, p1 would be offered again).
    with pytest.warns(UserWarning, match="cannot be completed"):  # a partial share, on purpose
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
                for a in env.agents if infos[a]["needs_action"]}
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
                        dict.fromkeys(quotas, budget))
        envs[name] = env = PatrolEnv(plant_c, allocation=quotas, shield=shield)
        obs, _ = env.reset(seed=0)
        masks[name] = {a: obs[a]["action_mask"].copy() for a in env.agents}
    plain = PatrolEnv(plant_c, allocation=quotas)
    obs, _ = plain.reset(seed=0)
    for a in plain.agents:
        # A budget nothing can break leaves the mask alone; none at all leaves the dock only.
        assert (masks["free"][a] == obs[a]["action_mask"]).all()
        assert masks["none"][a].tolist() == [1] + [0] * len(plant_c.world.point_names) + [0]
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


# -- what external libraries rely on -----------------------------------------------------------


def test_parallel_seed_test_with_noop_invalid_actions(plant_c) -> None:
    # The seed test samples unmasked actions for every agent: "noop" turns the invalid ones
    # into the no-op at a penalty (under "raise" they would raise).
    parallel_seed_test(lambda: PatrolEnv(plant_c, invalid_action="noop"), num_cycles=40)


def _is_number(v) -> bool:
    return isinstance(v, int | float | np.ndarray | np.number) and not isinstance(v, bool)


@pytest.mark.parametrize("allocation", [None, {"robot_0": ["p1", "p4"], "robot_1": ["p2", "p3"]}])
def test_what_array_libraries_rely_on(plant_c, allocation) -> None:
    # A library acts for every agent at every step, sampling from the mask: numeric infos,
    # observations and states inside their spaces, the mask's layout, the no-op for busy robots.
    env = PatrolEnv(plant_c, allocation=allocation)
    noop, k = env.noop_action, len(plant_c.world.point_names)
    assert noop == k + 1 and env.action_space("robot_0").n == k + 2
    assert env.observation_names[-1] == "robot_type" and env.robot_types == ("runner",)
    obs, infos = env.reset(seed=3)
    sampled = {a: env.action_space(a) for a in env.agents}
    for space in sampled.values():
        space.seed(7)
    steps = busy_seen = 0
    while env.agents:
        assert env.state_space.contains(env.state())
        for a in env.agents:
            assert env.observation_space(a).contains(obs[a]), (a, obs[a])
            assert all(_is_number(v) for v in infos[a].values()), infos[a]
            mask = obs[a]["action_mask"]
            assert mask.shape == (k + 2,) and mask.dtype == np.int8
            if infos[a]["needs_action"]:
                assert mask[noop] == 0 and mask[:noop].any()
            else:  # busy with an option: the no-op alone
                assert mask.tolist() == [0] * (k + 1) + [1]
                busy_seen += 1
        targets_before = {a: env.ms.robots[a].target for a in env.agents}
        actions = {a: int(sampled[a].sample(obs[a]["action_mask"])) for a in env.agents}
        busy = [a for a in env.agents if not infos[a]["needs_action"]]
        assert all(actions[a] == noop for a in busy)
        obs, rewards, terms, truncs, infos = env.step(actions)
        steps += 1
        for a in busy if env.agents else []:  # the no-op let it go on with its option
            rec = env.last_options.get(a)
            assert (rec.target if rec else env.ms.robots[a].target) == targets_before[a]
        assert set(env.last_options) <= set(rewards)
        assert all(rec.robot == a for a, rec in env.last_options.items())
    assert steps > 5 and busy_seen > 0
    assert env.episode_report()["invalid_actions"] == {"robot_0": 0, "robot_1": 0}


def test_invalid_actions_raise_or_become_the_noop(plant_c) -> None:
    env = PatrolEnv(plant_c)
    noop = env.noop_action
    obs, infos = env.reset(seed=0)
    with pytest.raises(ValueError, match="masked out"):
        env.step({"robot_0": noop, "robot_1": 1})  # a deciding robot may not pass
    with pytest.raises(ValueError, match="masked out or out of range"):
        env.step({"robot_0": 99, "robot_1": 1})
    assert env.ms.time_s == 0.0 and env.ms.robots["robot_1"].target is None  # nothing moved
    obs, rew, *_, infos = env.step({"robot_0": 1, "robot_1": 2})
    busy = next(a for a in env.agents if not infos[a]["needs_action"])
    with pytest.raises(ValueError, match="masked out"):  # a busy robot gets the no-op or nothing
        env.step({busy: 3, **{a: 0 for a in env.agents if a != busy}})

    env = PatrolEnv(plant_c, invalid_action="noop", invalid_action_penalty=2.5)
    obs, infos = env.reset(seed=0)
    # Both robots decline to decide: no option runs, so the wait itself takes NOOP_WAIT_S, in
    # the dock (no dose, the dock's power): the step costs the penalty alone.
    obs, rew, terms, truncs, infos = env.step({"robot_0": noop, "robot_1": 7.0})
    assert env.ms.time_s == pytest.approx(NOOP_WAIT_S, abs=env.ms.dt_ctrl)
    assert rew == {"robot_0": -2.5, "robot_1": -2.5}
    assert all(infos[a]["invalid_action"] == 1 and infos[a]["needs_action"] == 1 for a in infos)
    assert not any(terms.values()) and not any(truncs.values()) and env.last_options == {}
    # One robot goes, the other declines again and waits while the first drives and inspects.
    obs, rew, terms, truncs, infos = env.step({"robot_0": 1})
    assert infos["robot_1"]["invalid_action"] == 1 and infos["robot_1"]["needs_action"] == 1
    assert infos["robot_1"]["duration_s"] > 1.0 and rew["robot_1"] == pytest.approx(-2.5)
    assert infos["robot_0"]["invalid_action"] == 0 and "robot_0" in env.last_options
    assert env.episode_report()["invalid_actions"] == {"robot_0": 1, "robot_1": 2}
    with pytest.raises(ValueError, match="invalid_action"):
        PatrolEnv(plant_c, invalid_action="ignore")


def _scripted_episode(env: PatrolEnv, seed: int) -> dict:
    """Each robot takes its lowest allowed point not just taken by the other, else the depot."""
    obs, infos = env.reset(seed=seed)
    while env.agents:
        acts: dict[str, int] = {}
        for a in env.agents:
            if infos[a]["needs_action"]:
                offered = [int(i) for i in np.flatnonzero(obs[a]["action_mask"])]
                acts[a] = next((i for i in offered if i and i not in acts.values()), offered[0])
        obs, _, _, _, infos = env.step(acts)
    return env.episode_report()


def test_render_and_video_show_the_plant_and_change_no_physics(plant_c, tmp_path) -> None:
    alloc = {"robot_0": ["p1", "p4"], "robot_1": ["p2", "p3"]}
    plain = PatrolEnv(plant_c, allocation=alloc)
    with pytest.warns(UserWarning, match="render_mode"):
        assert plain.render() is None  # no render mode: nothing drawn (gymnasium's convention)
    video = tmp_path / "episodes.mp4"
    shown = PatrolEnv(plant_c, allocation=alloc, render_mode="rgb_array", video=video,
                      render_config=RenderConfig(width_px=160, height_px=120,
                                                 frame_every_s=20.0))
    for seed in (0, 1):  # two episodes: the second in a new client, the same video
        expected = _scripted_episode(plain, seed)
        assert _scripted_episode(shown, seed) == expected
        frame = shown.render()
        assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
        assert frame.shape[0] > 120 and frame.std() > 10  # the panel above the HUD, not blank
    shown.close()
    plain.close()
    meta = json.loads((tmp_path / "episodes.mp4.json").read_text())
    sim_s = expected["sim_time_s"]
    assert meta["codec"] == "h264" and meta["renderer"] in ("egl", "tiny")
    assert meta["frames"] >= 2 * (1 + sim_s // 20) - 2 and video.stat().st_size > 1000


def test_the_reward_is_made_of_its_config_s_terms() -> None:
    reward = Reward(RewardConfig(visit_reward=10.0, energy_cost=0.5, risk_cost=100.0,
                                 completion_bonus=7.0, failure_penalty=3.0))
    assert reward.cost(2.0, 0.01) == 2.0  # 0.5 x 2 % + 100 x 0.01
    assert reward.option(2.0, 0.01, new_visit=True) == 8.0
    assert reward.option(2.0, 0.01) == -2.0  # a visit the point no longer needed earns nothing
    assert (reward.end("success"), reward.end("failure"), reward.end("stopped")) == (7.0, -3.0,
                                                                                      -3.0)


def test_an_allocation_s_quotas_list_every_robot_and_refuse_what_is_not_a_share() -> None:
    robots, points = ["robot_0", "robot_1", "robot_2"], ["p1", "p2", "p3"]
    quotas = allocation_quotas({"robot_0": ["p1", "p3"], "robot_1": {"p2": 2}}, robots, points, 3)
    assert quotas == {"robot_0": {"p1": 3, "p3": 3}, "robot_1": {"p2": 2}, "robot_2": {}}
    assert allocation_quotas(None, robots, points, 3) is None  # RL: no allocation
    for bad, says in (({"robot_9": []}, "not in the fleet"), ({"robot_0": "p1"}, "not a string"),
                      ({"robot_0": {"p1": 1.0}}, "whole numbers"),
                      ({"robot_0": ["p7"]}, "unknown points"),
                      ({"robot_0": {"p1": 4}}, r"must be 1\.\.3")):
        with pytest.raises(ValueError, match=says):
            allocation_quotas(bad, robots, points, 3)


def test_decision_counts_and_shield_interventions_match_a_twin_without_the_shield(
    plant_c, tmp_path
) -> None:
    # A shielded env and its twin without the shield, given the same actions and the same
    # seed, run the same physics while the shield allows what the twin does; at every decision
    # the shield intervened exactly where the two masks differ. (Where it refuses every point
    # left it offers the way home, which the AMARL mask alone does not: the runs part there.)
    from amarl_sim.env import DECISION_FIELDS
    from amarl_sim.experiments.synth import synthesise_plant
    from amarl_sim.synthesis.shield import Shield

    result = synthesise_plant(plant_c, tmp_path)
    quotas = {r.robot_id: dict(r.visits) for r in result.allocation.robots}
    # robot_0's risk budget just under what its share may cost: the shield refuses some of
    # its routes, not all.
    tight = Shield(result.table, quotas, {"robot_0": 0.028, "robot_1": 1.0},
                   dict.fromkeys(quotas, 1e6))
    shielded = PatrolEnv(plant_c, allocation=quotas, shield=tight)
    twin = PatrolEnv(plant_c, allocation=quotas)
    rng = np.random.default_rng(5)
    expected = {a: dict.fromkeys(DECISION_FIELDS, 0) for a in shielded.possible_agents}
    obs, _ = shielded.reset(seed=11)
    obs2, _ = twin.reset(seed=11)
    while shielded.agents and twin.agents:
        acts, parted = {}, False
        for a in shielded.agents:
            m, m2 = obs[a]["action_mask"], obs2[a]["action_mask"]
            assert not (m[1:] & ~m2[1:]).any(), "the shield only narrows the points"
            if not m[shielded.noop_action]:  # a decision
                e = expected[a]
                e["decisions"] += 1
                e["allowed_actions"] += int(m.sum())
                e["shield_interventions"] += int((m != m2).any())
            acts[a] = int(rng.choice(np.flatnonzero(m)))
            parted |= not m2[acts[a]]
        if parted:
            break
        obs, _, terms, _, _ = shielded.step(acts)
        if shielded.retired:
            break  # a retired robot's twin goes on deciding: the runs part here
        obs2, _, _, _, _ = twin.step(acts)
    got = shielded.episode_report()["decisions"]
    assert got == expected
    assert sum(e["decisions"] for e in got.values()) >= 4
    assert sum(e["shield_interventions"] for e in got.values()) >= 1, "pick a tighter budget"
    # A twin with no shield never counts an intervention.
    assert all(v["shield_interventions"] == 0 for v in twin.episode_report()["decisions"].values())

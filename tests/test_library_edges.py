"""What a researcher calling the library meets at its edges: objects that hold a PyBullet
client refuse to be pickled, seeds are checked, and an unseeded reset moves on."""

from __future__ import annotations

import copy
import pickle

import pytest

from amarl_sim.env import PatrolEnv
from amarl_sim.experiments.train import TrainConfig
from amarl_sim.sim.mission import MAX_SEED, MissionSim, check_seed


def test_a_pybullet_client_is_not_pickled_or_copied(plant_c) -> None:
    ms = MissionSim(plant_c.world, plant_c.fleet, plant_c.option_paths)
    env = PatrolEnv(plant_c)
    env.reset(seed=0)
    try:
        for obj in (ms, ms.sim, env):
            with pytest.raises(TypeError, match="holds a PyBullet client"):
                pickle.dumps(obj)
            with pytest.raises(TypeError, match="holds a PyBullet client"):
                copy.deepcopy(obj)
        pickle.loads(pickle.dumps(plant_c))  # what a worker gets instead
    finally:
        ms.close()
        env.close()


def test_seeds_are_checked_not_wrapped() -> None:
    assert check_seed(0) == 0 and check_seed(MAX_SEED) == MAX_SEED
    for bad in (-1, MAX_SEED + 1, 1.5, "3", True):
        with pytest.raises(ValueError, match="seed must be"):
            check_seed(bad)
    TrainConfig(seed=42_948, episodes=200)  # its last episode's seed is within 32 bits
    with pytest.raises(ValueError, match="too large"):
        TrainConfig(seed=42_950, episodes=200)


def test_an_unseeded_reset_moves_on_a_seed(plant_c) -> None:
    env = PatrolEnv(plant_c)
    try:
        env.reset()
        assert env._seed == 0
        env.reset(seed=5)
        env.reset()
        assert env._seed == 6  # not seed 5's plant again
        with pytest.raises(ValueError, match="seed must be"):
            env.reset(seed=-1)
        report = env.episode_report()
        assert report["outcome"] is None and report["sim_time_s"] == 0.0
        env.close()
        with pytest.raises(RuntimeError, match="call reset\\(\\) before episode_report"):
            env.episode_report()
        with pytest.raises(RuntimeError, match="call reset\\(\\) before state"):
            env.state()
    finally:
        env.close()


def test_an_allocation_that_cannot_complete_the_mission_is_said(plant_c, monkeypatch) -> None:
    from gymnasium import logger

    said = []
    monkeypatch.setattr(logger, "warn", lambda msg, *a, **k: said.append(msg))
    PatrolEnv(plant_c, allocation={"robot_0": ["p1"]}).close()
    assert said and "cannot be completed" in said[0]
    said.clear()
    PatrolEnv(plant_c, allocation={"robot_0": list(plant_c.world.point_names)}).close()
    assert not said
    with pytest.raises(ValueError, match="not a string"):
        PatrolEnv(plant_c, allocation={"robot_0": "p1"})
    # Two robots sharing a point: more visits than it needs, which can be completed.
    points = list(plant_c.world.point_names)
    PatrolEnv(plant_c, allocation={"robot_0": points, "robot_1": points[:1]}).close()
    assert len(said) == 1 and "more than needed" in said[0] and "cannot" not in said[0]
    for count in ("3", 2.7, True):
        with pytest.raises(ValueError, match="visits are whole numbers"):
            PatrolEnv(plant_c, allocation={"robot_0": {points[0]: count}})


def test_an_action_for_an_agent_not_in_the_env_is_refused_by_name(plant_c) -> None:
    env = PatrolEnv(plant_c)
    try:
        env.reset(seed=0)
        for actions in ({"robot_0": 1, "robot_1": 2, "robot_9": 1}, {"robot_9": 1}):
            with pytest.raises(ValueError, match=r"agents not in this env: \['robot_9'\]"):
                env.step(actions)
    finally:
        env.close()

"""Tests of the tabular learners on small games with known answers (no physics involved)."""

from __future__ import annotations

import json
from collections.abc import Callable

import numpy as np
import pytest

from amarl_sim.learners import (
    LEARNERS,
    Iql,
    IqlConfig,
    Learner,
    LearnerName,
    TeamQ,
    TeamQConfig,
    WolfPhc,
    WolfPhcConfig,
    as_mask,
    decode_state,
    encode_state,
    linear_epsilon,
    make_learner,
    smdp_discount,
)

#: The tables (the deep learners of the registry are tested in tests/test_deep_marl.py).
TABULAR = sorted(name for name, entry in LEARNERS.items() if not entry.deep)

ALL2 = np.ones(2, dtype=bool)
ALL3 = np.ones(3, dtype=bool)

#: Climbing game (Claus & Boutilier 1998): optimum (0, 0) = 11 is guarded by -30 penalties.
CLIMBING = np.array([[11.0, -30.0, 0.0], [-30.0, 7.0, 6.0], [0.0, 0.0, 5.0]])


def _random_mask(rng: np.random.Generator, n_actions: int) -> np.ndarray:
    mask = rng.random(n_actions) < 0.4
    if not mask.any():
        mask[rng.integers(n_actions)] = True
    return mask


def drive(learner: Learner, steps: int, env_seed: int = 7, n_states: int = 6) -> list[int]:
    """Run an asynchronous toy env: agents decide in turn with random masks, durations and
    rewards drawn from their own generator; returns every action the learner chose."""
    env = np.random.default_rng(env_seed)
    agents = learner.agents
    previous: dict[str, tuple[tuple[int, ...], int, np.ndarray]] = {}
    joint = (0,) * len(agents)
    actions = []
    for t in range(steps):
        agent = agents[t % len(agents)]
        i = agents.index(agent)
        mask = _random_mask(env, learner.n_actions)
        if agent in previous:
            state, action, old_mask = previous[agent]
            joint = joint[:i] + ((joint[i] + action + 1) % n_states,) + joint[i + 1 :]
            learner.observe(
                agent,
                state,
                action,
                float(env.normal()) + (1.0 if action == 0 else 0.0),
                joint,
                mask,
                bool(env.random() < 0.05),
                float(env.uniform(0.5, 3.0)),
                mask=old_mask,
                joint_state=state,
                next_joint_state=joint,
            )
        action = learner.act(agent, joint, mask, joint_state=joint)
        assert mask[action], f"{learner.name} chose masked-out action {action}"
        previous[agent] = (joint, action, mask)
        actions.append(action)
        if t % 50 == 49:
            learner.begin_episode(t // 50)
    return actions


# -- convergence on games with a known answer --------------------------------------------------


def test_iql_chain_mdp_converges_to_optimal_q() -> None:
    """5-state chain, left/right, reward 1 on reaching state 4 (terminal), gamma 0.9."""
    gamma = 0.9
    learner = Iql(
        ["a"], 2, IqlConfig(alpha=0.5, gamma=gamma, epsilon_start=1.0, epsilon_end=1.0), seed=1
    )
    for episode in range(400):
        learner.begin_episode(episode)
        state = 0
        for _ in range(200):
            action = learner.act("a", (state,), ALL2)
            next_state = max(state - 1, 0) if action == 0 else state + 1
            done = next_state == 4
            learner.observe("a", (state,), action, float(done), (next_state,), ALL2, done)
            state = next_state
            if done:
                break
    # V*(s) = gamma^(3-s); Q*(s, right) = V*(s); Q*(s, left) = gamma * V*(max(s-1, 0))
    for s in range(4):
        expected_right = gamma ** (3 - s)
        expected_left = gamma * gamma ** (3 - max(s - 1, 0))
        np.testing.assert_allclose(
            learner.q["a"].peek((s,)), [expected_left, expected_right], atol=1e-3
        )


def test_team_q_finds_climbing_game_optimum_where_iql_settles_on_safe_action() -> None:
    explore = {"epsilon_start": 1.0, "epsilon_end": 1.0, "gamma": 0.0}
    team = TeamQ(["row", "col"], 3, TeamQConfig(alpha=0.2, **explore), seed=3)
    for _ in range(600):
        joint = team.act_joint((), {"row": ALL3, "col": ALL3})
        reward = CLIMBING[joint["row"], joint["col"]]
        team.observe_joint((), joint, reward, (), {"row": ALL3, "col": ALL3}, True)
    np.testing.assert_allclose(team.q.peek(()), CLIMBING, atol=1e-3)
    assert team.greedy_joint((), {"row": ALL3, "col": ALL3}) == {"row": 0, "col": 0}

    # independent learners facing an exploring partner learn the row/column means and pick
    # the safe action 2 (mean 5/3) instead of the optimum's action 0 (mean -19/3)
    iql = Iql(["row", "col"], 3, IqlConfig(alpha=0.01, **explore), seed=3)
    for _ in range(5000):
        a, b = iql.act("row", (), ALL3), iql.act("col", (), ALL3)
        reward = CLIMBING[a, b]
        iql.observe("row", (), a, reward, (), ALL3, True)
        iql.observe("col", (), b, reward, (), ALL3, True)
    np.testing.assert_allclose(iql.q["row"].peek(()), CLIMBING.mean(axis=1), atol=2.0)
    assert (iql.greedy("row", (), ALL3), iql.greedy("col", (), ALL3)) == (2, 2)


def test_team_q_asynchronous_decisions_coordinate_on_climbing_game() -> None:
    """Both agents decide at the same instant through the per-agent API, one after the
    other: the first maximises over the second's options, the second sees the first fixed."""
    config = TeamQConfig(alpha=0.2, gamma=0.0, epsilon_start=1.0, epsilon_end=1.0)
    team = TeamQ(["row", "col"], 3, config, seed=5)
    for episode in range(600):
        team.begin_episode(episode)
        a = team.act("row", ("r",), ALL3, joint_state=())
        b = team.act("col", ("c",), ALL3, joint_state=())
        reward = CLIMBING[a, b]
        team.observe("row", ("r",), a, reward, ("r",), ALL3, True)
        team.observe("col", ("c",), b, reward, ("c",), ALL3, True)
    # every update landed on the joint profile that actually ran
    np.testing.assert_allclose(team.q.peek(()), CLIMBING, atol=1e-3)
    team.begin_episode(600)
    assert team.greedy("row", ("r",), ALL3, joint_state=()) == 0
    assert team.greedy("col", ("c",), ALL3, joint_state=()) == 0


def test_wolf_phc_self_play_matching_pennies_average_policy_is_uniform() -> None:
    config = WolfPhcConfig(alpha=0.1, gamma=0.0, delta_win=0.002, delta_lose=0.008, epsilon=0.0)
    learner = WolfPhc(["row", "col"], 2, config, seed=0)
    # start far from the equilibrium so that a learner that does not move cannot pass
    learner.pi["row"].row(())[:] = [0.9, 0.1]
    learner.pi["col"].row(())[:] = [0.2, 0.8]
    for _ in range(20000):
        a, b = learner.act("row", (), ALL2), learner.act("col", (), ALL2)
        reward = 1.0 if a == b else -1.0
        learner.observe("row", (), a, reward, (), ALL2, True)
        learner.observe("col", (), b, -reward, (), ALL2, True)
    for agent in ("row", "col"):
        np.testing.assert_allclose(learner.average_policy(agent, ()), [0.5, 0.5], atol=0.05)
        np.testing.assert_allclose(learner.policy(agent, (), ALL2).sum(), 1.0)


# -- SMDP discounting --------------------------------------------------------------------------


def _set_next_values(learner: Learner, values: list[float]) -> None:
    """With alpha = 1, terminal transitions write ``values`` into Q(("next",), .)."""
    for action, value in enumerate(values):
        learner.observe("a", ("next",), action, value, ("end",), ALL2, True)


@pytest.mark.parametrize("learner_class,config_class", [(Iql, IqlConfig), (WolfPhc, WolfPhcConfig)])
@pytest.mark.parametrize("duration,time_unit_s", [(1.0, 1.0), (2.0, 1.0), (4.0, 2.0), (0.5, 1.0)])
def test_smdp_update_discounts_by_gamma_to_the_duration(
    learner_class: Callable[..., Learner],
    config_class: Callable[..., object],
    duration: float,
    time_unit_s: float,
) -> None:
    learner = learner_class(["a"], 2, config_class(alpha=1.0, gamma=0.9, time_unit_s=time_unit_s))
    _set_next_values(learner, [0.0, 5.0])
    learner.observe("a", ("start",), 0, 1.0, ("next",), ALL2, False, duration)
    expected = 1.0 + 0.9 ** (duration / time_unit_s) * 5.0
    assert learner.q["a"].peek(("start",))[0] == pytest.approx(expected, abs=1e-12)


def test_team_q_joint_update_discounts_by_gamma_to_the_duration() -> None:
    team = TeamQ(["a", "b"], 2, TeamQConfig(alpha=1.0, gamma=0.9))
    masks = {"a": ALL2, "b": ALL2}
    team.observe_joint(("next",), {"a": 1, "b": 0}, 5.0, ("end",), masks, True)
    team.observe_joint(("start",), {"a": 0, "b": 0}, 1.0, ("next",), masks, False, 2.0)
    assert team.q.peek(("start",))[0, 0] == pytest.approx(1.0 + 0.81 * 5.0, abs=1e-12)


def test_team_q_asynchronous_update_uses_profile_and_running_options() -> None:
    """A decides with B choosing at the same instant; A's 2-unit option ends while B's runs;
    the update lands on (a, b) and bootstraps with B fixed to its running option."""
    team = TeamQ(
        ["A", "B"], 2, TeamQConfig(alpha=1.0, gamma=0.9, epsilon_start=0.0, epsilon_end=0.0)
    )
    masks = {"A": ALL2, "B": ALL2}
    team.observe_joint(("s1",), {"A": 1, "B": 0}, 10.0, ("end",), masks, True)
    team.observe_joint(("s1",), {"A": 1, "B": 1}, 20.0, ("end",), masks, True)
    team.begin_episode(0)
    assert team.act("A", "a0", np.array([True, False]), joint_state=("s0",)) == 0
    assert team.act("B", "b0", np.array([False, True]), joint_state=("s0",)) == 1
    team.observe("A", "a0", 0, 1.0, "a1", ALL2, False, 2.0, next_joint_state=("s1",))
    assert team.q.peek(("s0",))[0, 1] == 0.0  # waits for A's next decision
    # B still runs option 1, so A's best is Q(s1, 1, 1) = 20
    assert team.act("A", "a1", ALL2, joint_state=("s1",)) == 1
    assert team.q.peek(("s0",))[0, 1] == pytest.approx(1.0 + 0.81 * 20.0, abs=1e-12)


def test_team_q_asynchronous_update_keeps_profile_when_partner_re_decides() -> None:
    """B's short option ends and B switches to option 0 while A's long option runs: A's
    update still lands on the profile (0, 1) that ran when A chose, and bootstraps with B's
    new running option 0."""
    team = TeamQ(
        ["A", "B"], 2, TeamQConfig(alpha=1.0, gamma=0.9, epsilon_start=0.0, epsilon_end=0.0)
    )
    masks = {"A": ALL2, "B": ALL2}
    team.observe_joint(("s1",), {"A": 1, "B": 0}, 10.0, ("end",), masks, True)
    team.observe_joint(("s1",), {"A": 1, "B": 1}, 20.0, ("end",), masks, True)
    team.begin_episode(0)
    team.act("A", "a0", np.array([True, False]), joint_state=("s0",))
    team.act("B", "b0", np.array([False, True]), joint_state=("s0",))
    team.observe("B", "b0", 1, -3.0, "b1", ALL2, False, 1.0)
    assert team.act("B", "b1", np.array([True, False]), joint_state=("sB",)) == 0
    assert team.q.peek(("s0",))[0, 1] == pytest.approx(-3.0)  # B's own transition
    team.observe("A", "a0", 0, 1.0, "a1", ALL2, False, 2.0)
    assert team.act("A", "a1", ALL2, joint_state=("s1",)) == 1
    assert team.q.peek(("s0",))[0, 1] == pytest.approx(1.0 + 0.81 * 10.0, abs=1e-12)
    assert team.q.peek(("s0",))[0, 0] == 0.0


def test_smdp_discount_rejects_negative_duration() -> None:
    assert smdp_discount(0.9, 3.0, 1.5) == pytest.approx(0.81)
    with pytest.raises(ValueError, match="duration"):
        smdp_discount(0.9, -1.0, 1.0)


# -- masks -------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", TABULAR)
def test_no_learner_ever_picks_a_masked_out_action(name: str) -> None:
    learner = make_learner(name, ["r0", "r1"], 7, seed=11)
    drive(learner, 1500)  # asserts every act() respects its mask
    rng = np.random.default_rng(0)
    for _ in range(300):
        mask = _random_mask(rng, 7)
        state = (int(rng.integers(6)), int(rng.integers(6)))
        for agent in learner.agents:
            assert mask[learner.act(agent, state, mask, joint_state=state)]
            assert mask[learner.greedy(agent, state, mask, joint_state=state)]


def test_team_q_joint_actions_respect_every_mask() -> None:
    team = TeamQ(["r0", "r1", "r2"], 4, TeamQConfig(epsilon_start=0.3, epsilon_end=0.3))
    rng = np.random.default_rng(2)
    for _ in range(500):
        masks = {agent: _random_mask(rng, 4) for agent in team.agents}
        joint = team.act_joint((0,), masks)
        reward = float(rng.normal())
        team.observe_joint((0,), joint, reward, (0,), masks, False)
        for agent, action in joint.items():
            assert masks[agent][action]
        for agent, action in team.greedy_joint((0,), masks).items():
            assert masks[agent][action]


@pytest.mark.parametrize("learner_class,config_class", [(Iql, IqlConfig), (WolfPhc, WolfPhcConfig)])
def test_bootstrap_max_ignores_masked_actions(
    learner_class: Callable[..., Learner], config_class: Callable[..., object]
) -> None:
    learner = learner_class(["a"], 2, config_class(alpha=1.0, gamma=0.5))
    _set_next_values(learner, [10.0, 1.0])
    only_second = np.array([False, True])
    learner.observe("a", ("start",), 0, 0.0, ("next",), only_second, False)
    assert learner.q["a"].peek(("start",))[0] == pytest.approx(0.5 * 1.0)
    assert learner.greedy("a", ("next",), only_second) == 1
    assert learner.greedy("a", ("next",), ALL2) == 0


def test_team_q_bootstrap_max_ignores_masked_joint_actions() -> None:
    team = TeamQ(
        ["a", "b"], 2, TeamQConfig(alpha=1.0, gamma=0.5, epsilon_start=0.0, epsilon_end=0.0)
    )
    all_masks = {"a": ALL2, "b": ALL2}
    team.observe_joint(("next",), {"a": 0, "b": 0}, 10.0, ("end",), all_masks, True)
    team.observe_joint(("next",), {"a": 1, "b": 1}, 1.0, ("end",), all_masks, True)
    next_masks = {"a": np.array([False, True]), "b": ALL2}
    team.observe_joint(("start",), {"a": 0, "b": 0}, 0.0, ("next",), next_masks, False)
    assert team.q.peek(("start",))[0, 0] == pytest.approx(0.5 * 1.0)
    assert team.greedy_joint(("next",), next_masks) == {"a": 1, "b": 1}
    # asynchronous path: A's next mask forbids option 0, B is still choosing (free)
    team.begin_episode(0)
    team.act("a", "x", np.array([True, False]), joint_state=("s0",))
    team.act("b", "y", np.array([True, False]), joint_state=("s0",))
    team.observe("a", "x", 0, 0.0, "x2", np.array([False, True]), False)
    team.observe("b", "y", 0, 0.0, "y2", ALL2, False)
    assert team.act("a", "x2", np.array([False, True]), joint_state=("next",)) == 1
    assert team.q.peek(("s0",))[0, 0] == pytest.approx(0.5 * 1.0)


def test_as_mask_rejects_bad_masks() -> None:
    with pytest.raises(ValueError, match="no action"):
        as_mask(np.zeros(3, dtype=bool), 3)
    with pytest.raises(ValueError, match="shape"):
        as_mask(np.ones(2, dtype=bool), 3)
    with pytest.raises(ValueError, match="boolean"):
        as_mask(np.array([0, 1, 2]), 3)


# -- determinism and persistence ---------------------------------------------------------------


@pytest.mark.parametrize("name", TABULAR)
def test_same_seed_gives_identical_actions(name: str) -> None:
    first = drive(make_learner(name, ["r0", "r1"], 5, seed=42), 800)
    second = drive(make_learner(name, ["r0", "r1"], 5, seed=42), 800)
    other = drive(make_learner(name, ["r0", "r1"], 5, seed=43), 800)
    assert first == second
    assert first != other


@pytest.mark.parametrize("name", TABULAR)
def test_state_dict_json_round_trip_resumes_exactly(name: str) -> None:
    learner = make_learner(name, ["r0", "r1"], 5, seed=9)
    drive(learner, 601, env_seed=1)  # ends mid-episode: Team-Q has waiting transitions
    saved = json.loads(json.dumps(learner.state_dict()))
    restored = make_learner(name, ["r0", "r1"], 5, seed=12345)
    restored.load_state_dict(saved)
    assert json.dumps(restored.state_dict()) == json.dumps(learner.state_dict())
    assert drive(restored, 400, env_seed=2) == drive(learner, 400, env_seed=2)
    assert json.dumps(restored.state_dict()) == json.dumps(learner.state_dict())


def test_load_state_dict_rejects_another_learner_or_team() -> None:
    iql_state = Iql(["a"], 3).state_dict()
    with pytest.raises(ValueError, match="iql"):
        WolfPhc(["a"], 3).load_state_dict(iql_state)
    with pytest.raises(ValueError, match="agents"):
        Iql(["b"], 3).load_state_dict(iql_state)
    with pytest.raises(ValueError, match="n_actions"):
        Iql(["a"], 4).load_state_dict(iql_state)


@pytest.mark.parametrize(
    "state", [(), (1, 2), ("p3", (0, 1.5), None, True), 7, "depot", ((1,), (2, (3,)))]
)
def test_state_keys_encode_reversibly(state: object) -> None:
    assert decode_state(json.loads(json.dumps(encode_state(state)))) == state


def test_numpy_scalars_in_states_decode_to_equal_keys() -> None:
    assert decode_state(encode_state((np.int64(3), np.float64(0.5)))) == (3, 0.5)
    with pytest.raises(ValueError, match="list"):
        encode_state(([1, 2],))


# -- configuration and registry ----------------------------------------------------------------


@pytest.mark.parametrize(
    "config_class,kwargs,field",
    [
        (IqlConfig, {"alpha": 0.0}, "alpha"),
        (IqlConfig, {"gamma": 1.5}, "gamma"),
        (IqlConfig, {"epsilon_start": 0.1, "epsilon_end": 0.5}, "epsilon_end"),
        (IqlConfig, {"epsilon_decay_episodes": -1}, "epsilon_decay_episodes"),
        (IqlConfig, {"time_unit_s": 0.0}, "time_unit_s"),
        (TeamQConfig, {"alpha": 0.0}, "alpha"),
        (TeamQConfig, {"gamma": 1.01}, "gamma"),
        (TeamQConfig, {"max_joint_actions": 0}, "max_joint_actions"),
        (TeamQConfig, {"max_joint_state_kib": 0.0}, "max_joint_state_kib"),
        (TeamQConfig, {"max_joint_state_kib": float("nan")}, "max_joint_state_kib"),
        (WolfPhcConfig, {"alpha": 0.0}, "alpha"),
        (WolfPhcConfig, {"gamma": 2.0}, "gamma"),
        (WolfPhcConfig, {"delta_win": 0.05, "delta_lose": 0.05}, "delta_win"),
        (WolfPhcConfig, {"delta_win": 0.1, "delta_lose": 0.05}, "delta_win"),
        (WolfPhcConfig, {"epsilon": -0.1}, "epsilon"),
        (WolfPhcConfig, {"q_init": float("nan")}, "q_init"),
    ],
)
def test_bad_config_value_raises_value_error_naming_the_field(
    config_class: Callable[..., object], kwargs: dict[str, float], field: str
) -> None:
    with pytest.raises(ValueError, match=field):
        config_class(**kwargs)


def test_team_q_rejects_too_many_joint_actions() -> None:
    with pytest.raises(ValueError, match="max_joint_actions"):
        TeamQ(["a", "b", "c"], 10, TeamQConfig(max_joint_actions=999))


def test_team_q_refuses_a_joint_state_over_its_memory_limit() -> None:
    # 16^4 = 65,536 values of 8 bytes: 512 KiB a joint state, over the default 256 KiB
    assert TeamQ.size_problem(4, 13, TeamQConfig()) is None  # 28,561 values: 223 KiB
    assert TeamQ.size_problem(4, 14, TeamQConfig())[0] == "max_joint_state_kib"  # 300 KiB
    with pytest.raises(ValueError, match=r"16\^4 = 65,536 Q values per joint state \(512 KiB"):
        TeamQ(["a", "b", "c", "d"], 16, TeamQConfig(max_joint_actions=10**6))
    TeamQ(["a", "b", "c", "d"], 16, TeamQConfig(max_joint_state_kib=512))  # at the limit: fits


def test_unknown_learner_name_lists_valid_names() -> None:
    with pytest.raises(ValueError, match="vdn") as error:
        make_learner("vdn", ["a"], 3)
    for name in ("iql", "team_q", "wolf_phc", "mappo", "ippo", "qmix"):
        assert name in str(error.value)


def test_registry_pairs_configs_with_learners() -> None:
    assert set(LEARNERS) == {name.value for name in LearnerName}
    for name, entry in LEARNERS.items():
        learner = make_learner(LearnerName(name), ["a", "b"], 3, config=entry.config_class(),
                               seed=1)
        assert isinstance(learner, entry.learner_class)
        assert learner.name == entry.name == name
        assert entry.title == entry.learner_class.title
    # The tables need nothing beyond the default install; the deep learners the [marl] extra.
    assert TABULAR == ["iql", "team_q", "wolf_phc"]
    assert all(LEARNERS[n].extra is None and not LEARNERS[n].requires for n in TABULAR)
    deep = [n for n, e in LEARNERS.items() if e.deep]
    assert deep == ["mappo", "ippo", "qmix"]
    assert all(LEARNERS[n].extra == "marl" and "torch" in LEARNERS[n].requires for n in deep)
    learner = make_learner("iql", ["a"], 3, config={"alpha": 0.3})
    assert isinstance(learner, Iql) and learner.config.alpha == 0.3
    with pytest.raises(ValueError, match="alhpa"):
        make_learner("iql", ["a"], 3, config={"alhpa": 0.3})
    with pytest.raises(ValueError, match="IqlConfig"):
        make_learner("iql", ["a"], 3, config=WolfPhcConfig())


def test_bad_agents_and_actions_are_rejected() -> None:
    with pytest.raises(ValueError, match="unique"):
        Iql(["a", "a"], 3)
    with pytest.raises(ValueError, match="n_actions"):
        Iql(["a"], 0)
    learner = Iql(["a"], 3)
    with pytest.raises(ValueError, match="unknown agent"):
        learner.act("b", (), ALL3)
    with pytest.raises(ValueError, match="out of range"):
        learner.observe("a", (), 3, 0.0, (), ALL3, True)


def test_linear_epsilon_schedule() -> None:
    assert linear_epsilon(0, 1.0, 0.1, 10) == 1.0
    assert linear_epsilon(5, 1.0, 0.1, 10) == pytest.approx(0.55)
    assert linear_epsilon(10, 1.0, 0.1, 10) == pytest.approx(0.1)
    assert linear_epsilon(99, 1.0, 0.1, 10) == pytest.approx(0.1)
    assert linear_epsilon(0, 1.0, 0.1, 0) == pytest.approx(0.1)
    learner = Iql(["a"], 2, IqlConfig(epsilon_start=0.5, epsilon_end=0.0, epsilon_decay_episodes=4))
    learner.begin_episode(2)
    assert learner.epsilon == pytest.approx(0.25)


def test_a_numpy_action_count_as_gymnasium_gives_it() -> None:
    # ``env.action_space(agent).n`` is a numpy integer; the state stays plain JSON.
    learner = Iql(["a"], np.int64(6))
    assert learner.n_actions == 6 and type(learner.n_actions) is int
    json.dumps(learner.state_dict())
    for bad in (True, 0, 2.0, np.float64(3)):
        with pytest.raises(ValueError, match="n_actions"):
            Iql(["a"], bad)

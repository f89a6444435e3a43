"""Team-Q (Littman 2001): one joint-action Q table shared by a cooperative team.

``Q(s, a_1, ..., a_n)`` is the team's value of joint state ``s`` while the agents run the
option profile ``(a_1, ..., a_n)``. Two ways to use it:

* **Synchronous** (:meth:`TeamQ.act_joint`, :meth:`TeamQ.observe_joint`): all agents decide
  together; the update is ``Q(s, a) += alpha * (r + gamma^tau * max_{a' in M'} Q(s', a') -
  Q(s, a))`` with the max over the joint actions allowed by every agent's next mask.
* **Asynchronous options** (:meth:`TeamQ.act`, :meth:`TeamQ.observe`): an agent decides while
  the others' options keep running, so it chooses its own component with the others fixed to
  their running options; agents that are deciding at the same instant but have not chosen yet
  are maximised over (the first one assumes the rest will coordinate with it, and they do,
  since each later one sees its choice fixed). Agent ``i``'s SMDP transition from its decision
  at ``s`` (profile ``a``) to its next decision at ``s'`` updates ``Q(s, a)`` towards
  ``r + gamma^tau * max_{a_i' in M_i'} Q(s', a_i', c_{-i})`` where ``c_{-i}`` are the other
  agents' options at that next decision point. That bootstrap is computed when agent ``i``
  next acts, once every agent whose option ended at the same instant has been observed.

Details and the edge cases are in ``docs/learners.md``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import reduce
from typing import Any, ClassVar

import numpy as np

from amarl_sim.learners.base import (
    EpsilonGreedyConfig,
    Learner,
    QTable,
    State,
    as_mask,
    check_count,
    check_range,
    decode_state,
    encode_state,
    linear_epsilon,
    masked_argmax,
    mission_epsilon_settings,
    smdp_discount,
    uniform_choice,
)
from amarl_sim.util.errors import ConfigError

#: Bytes of one Q value of the joint table (float64).
Q_VALUE_BYTES = 8


@dataclass(frozen=True)
class TeamQConfig(EpsilonGreedyConfig):
    """Team-Q settings: the common epsilon-greedy fields and two limits on the joint table."""

    #: Largest joint action count (``n_actions ** n_agents``) accepted; each visited state
    #: stores that many floats.
    max_joint_actions: int = 1_000_000
    #: Most memory of one joint state's row of Q values (KiB): ``n_actions ** n_agents``
    #: values of ``Q_VALUE_BYTES`` each, one row per joint state the team visits. A run visits
    #: thousands (Map C's two Runners: 500 in 60 episodes, 0.4 per option) and its checkpoint
    #: after every episode writes them all, so 256 KiB (32,768 values) keeps 10,000 visited
    #: states within 2.5 GiB, what one of a sweep's two workers may take on a 24 GiB machine.
    #: Every bundled plant fits (Map B's three robots: 729 values, 5.7 KiB; four: 51 KiB).
    max_joint_state_kib: float = 256.0

    def __post_init__(self) -> None:
        super().__post_init__()
        check_count(type(self).__name__, "max_joint_actions", self.max_joint_actions, 1)
        check_range(type(self).__name__, "max_joint_state_kib", self.max_joint_state_kib,
                    0.0, math.inf, low_open=True)


def joint_state_bytes(n_agents: int, n_actions: int) -> int:
    """Memory of one joint state's row of the Team-Q table: ``n_actions ** n_agents`` values."""
    return n_actions**n_agents * Q_VALUE_BYTES


def _size_text(n_bytes: float) -> str:
    """``5.7 KiB``, ``1.82 GiB``: binary units, three significant figures."""
    for unit, scale in (("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if n_bytes >= scale:
            return f"{n_bytes / scale:.3g} {unit}"
    return f"{n_bytes:.0f} B"


@dataclass
class _Decision:
    """Joint state and option profile when an agent chose its running option.

    ``None`` in ``profile`` marks an agent that was choosing at the same instant; its slot is
    filled when it chooses.
    """

    key: State
    profile: list[int | None]


@dataclass
class _Pending:
    """An observed transition waiting for its bootstrap at the agent's next decision."""

    key: State
    profile: list[int | None]
    reward: float
    discount: float
    next_key: State | None
    next_state: State
    next_mask: np.ndarray


class TeamQ(Learner):
    """Team-Q learner: one shared joint-action table, epsilon-greedy exploration.

    Args:
        agents: string ids of the agents; their order fixes the table's axes.
        n_actions: number of options per agent.
        config: settings (defaults to ``TeamQConfig()``).
        seed: seed of the learner's random generator.
    """

    name: ClassVar[str] = "team_q"
    title: ClassVar[str] = "Team-Q"

    @classmethod
    def mission_defaults(cls, episodes: int) -> dict[str, Any]:
        """The patrol mission's settings (``base.mission_epsilon_settings``)."""
        return mission_epsilon_settings(episodes)

    @classmethod
    def size_problem(
        cls, n_agents: int, n_actions: int, config: TeamQConfig
    ) -> tuple[str, str] | None:
        """The limit the joint table of ``n_agents`` x ``n_actions`` options breaks, if any:
        ``max_joint_state_kib`` (a joint state's memory), then ``max_joint_actions``."""
        joint_actions = n_actions**n_agents
        row = joint_state_bytes(n_agents, n_actions)
        if row > config.max_joint_state_kib * 1024:
            return ("max_joint_state_kib",
                    f"its joint table holds {n_actions}^{n_agents} = {joint_actions:,} Q values "
                    f"per joint state ({_size_text(row)} at {Q_VALUE_BYTES} bytes each), over "
                    f"the limit of {config.max_joint_state_kib:g} KiB per joint state")
        if joint_actions > config.max_joint_actions:
            return ("max_joint_actions",
                    f"{n_actions} options for {n_agents} agents make {joint_actions} joint "
                    f"actions, above the limit {config.max_joint_actions}")
        return None

    def __init__(
        self,
        agents: Sequence[str],
        n_actions: int,
        config: TeamQConfig | None = None,
        seed: int = 0,
    ) -> None:
        super().__init__(agents, n_actions, seed)
        self.config = config if config is not None else TeamQConfig()
        problem = self.size_problem(len(self.agents), n_actions, self.config)
        if problem is not None:
            field, text = problem
            raise ConfigError("TeamQConfig", field, text,
                              f"raise {field} or use a factored learner such as iql")
        self._index = {agent: i for i, agent in enumerate(self.agents)}
        self.q = QTable((n_actions,) * len(self.agents), self.config.q_init)
        self._reset_async()

    def _reset_async(self) -> None:
        n = len(self.agents)
        #: Running option of each agent; None while it is choosing (or before its first choice).
        self._running: list[int | None] = [None] * n
        #: Latest known mask of each choosing agent (from ``observe``'s next_mask).
        self._mask_hint: list[np.ndarray | None] = [None] * n
        self._decisions: dict[str, _Decision] = {}
        self._pending: dict[str, _Pending] = {}

    @property
    def epsilon(self) -> float:
        """Exploration rate of the current episode."""
        cfg = self.config
        return linear_epsilon(
            self.episode, cfg.epsilon_start, cfg.epsilon_end, cfg.epsilon_decay_episodes
        )

    def begin_episode(self, episode: int) -> None:
        """Apply transitions still waiting for a bootstrap, forget running options, set epsilon."""
        super().begin_episode(episode)
        self.flush()
        self._reset_async()

    def flush(self) -> None:
        """Apply every waiting transition now, bootstrapping with the current running options."""
        for agent in list(self._pending):
            self._apply_pending(agent, None)

    # -- asynchronous option API ----------------------------------------------------------

    def act(
        self, agent: str, state: State, mask: np.ndarray, joint_state: State | None = None
    ) -> int:
        """Epsilon-greedy own option with the other agents' running options fixed.

        Also completes ``agent``'s waiting transition (if any) with its bootstrap value.
        """
        self._check_agent(agent)
        mask = as_mask(mask, self.n_actions)
        key = joint_state if joint_state is not None else state
        self._apply_pending(agent, key)
        if self.rng.random() < self.epsilon:
            action = uniform_choice(mask, self.rng)
        else:
            action = masked_argmax(self._own_values(key, agent, mask), mask, self.rng)
        self._record_decision(agent, key, action)
        return action

    def greedy(
        self, agent: str, state: State, mask: np.ndarray, joint_state: State | None = None
    ) -> int:
        """Best own option with the others' running options fixed (lowest index on ties).

        Records the choice as ``agent``'s running option, as :meth:`act` does, but changes no
        value and draws no random number.
        """
        self._check_agent(agent)
        mask = as_mask(mask, self.n_actions)
        key = joint_state if joint_state is not None else state
        action = masked_argmax(self._own_values(key, agent, mask), mask)
        self._record_decision(agent, key, action)
        return action

    def deciding(self, agent: str, mask: np.ndarray) -> None:
        """``agent`` decides now among ``mask``: its slot is maximised over that mask until it
        chooses (as after :meth:`observe`), and no value changes."""
        self._check_agent(agent)
        i = self._index[agent]
        self._running[i] = None
        self._mask_hint[i] = as_mask(mask, self.n_actions)

    def observe(
        self,
        agent: str,
        state: State,
        action: int,
        reward: float,
        next_state: State,
        next_mask: np.ndarray,
        done: bool,
        duration: float = 1.0,
        *,
        mask: np.ndarray | None = None,
        joint_state: State | None = None,
        next_joint_state: State | None = None,
    ) -> None:
        """Record ``agent``'s SMDP transition for the shared table.

        The transition updates ``Q(s, profile)`` where ``s`` is ``joint_state`` (default: the
        joint state given to the matching ``act``, else ``state``) and ``profile`` the options
        that ran when ``agent`` chose ``action``. With ``done`` the update is immediate and the
        agent's slot stays fixed at ``action`` until the next episode; otherwise it waits for
        the bootstrap at the agent's next ``act`` (whose ``joint_state`` is used when
        ``next_joint_state`` is not given).
        """
        self._check_agent(agent)
        action = self._check_action(action)
        reward = self._check_reward(reward)
        next_mask = as_mask(next_mask, self.n_actions, "next_mask")
        discount = smdp_discount(self.config.gamma, duration, self.config.time_unit_s)
        i = self._index[agent]
        if agent in self._pending:  # observed twice without acting in between
            self._apply_pending(agent, None)
        decision = self._decisions.pop(agent, None)
        if joint_state is not None:
            key = joint_state
        else:
            key = decision.key if decision is not None else state
        profile = decision.profile if decision is not None else list(self._running)
        profile[i] = action
        if done:
            self._running[i] = action
            self._update(key, profile, reward)
            return
        self._running[i] = None
        self._mask_hint[i] = next_mask
        self._pending[agent] = _Pending(
            key, profile, reward, discount, next_joint_state, next_state, next_mask
        )

    # -- synchronous joint-action API -----------------------------------------------------

    def act_joint(self, joint_state: State, masks: Mapping[str, np.ndarray]) -> dict[str, int]:
        """Epsilon-greedy joint action: with probability epsilon every agent picks a uniform
        allowed option, else the best allowed joint action (ties broken at random)."""
        mask_list = self._mask_list(masks)
        if self.rng.random() < self.epsilon:
            return {
                agent: uniform_choice(m, self.rng)
                for agent, m in zip(self.agents, mask_list, strict=True)
            }
        return self._joint_argmax(joint_state, mask_list, self.rng)

    def greedy_joint(self, joint_state: State, masks: Mapping[str, np.ndarray]) -> dict[str, int]:
        """Best allowed joint action (lowest flat index on ties), no random draw."""
        return self._joint_argmax(joint_state, self._mask_list(masks), None)

    def observe_joint(
        self,
        joint_state: State,
        joint_action: Mapping[str, int],
        reward: float,
        next_joint_state: State,
        next_masks: Mapping[str, np.ndarray],
        done: bool,
        duration: float = 1.0,
    ) -> None:
        """Team-Q update of one synchronous joint transition.

        Args:
            joint_state: team state when the joint action began.
            joint_action: option of every agent.
            reward: team reward accumulated over the transition.
            next_joint_state: team state at the next joint decision.
            next_masks: every agent's allowed options there (the bootstrap max respects them).
            done: the episode ended (no bootstrap).
            duration: length of the transition; discount is ``gamma ** (duration /
                time_unit_s)``.
        """
        reward = self._check_reward(reward)
        if set(joint_action) != set(self.agents):
            raise ValueError(
                f"joint_action must give an option for each of {self.agents}, "
                f"got {sorted(joint_action)}"
            )
        profile: list[int | None] = [
            self._check_action(joint_action[agent]) for agent in self.agents
        ]
        mask_list = self._mask_list(next_masks, "next_masks")
        target = reward
        if not done:
            discount = smdp_discount(self.config.gamma, duration, self.config.time_unit_s)
            next_values = np.where(
                self._outer_mask(mask_list), self.q.peek(next_joint_state), -np.inf
            )
            target += discount * float(next_values.max())
        self._update(joint_state, profile, target)

    # -- persistence -----------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Joint table, asynchronous bookkeeping, episode and RNG state, JSON-serialisable."""
        data = self._header(self.config)
        data["q"] = self.q.to_json()
        data["running"] = list(self._running)
        data["mask_hint"] = [None if m is None else m.tolist() for m in self._mask_hint]
        data["decisions"] = {
            agent: {"key": encode_state(d.key), "profile": list(d.profile)}
            for agent, d in self._decisions.items()
        }
        data["pending"] = {
            agent: {
                "key": encode_state(p.key),
                "profile": list(p.profile),
                "reward": p.reward,
                "discount": p.discount,
                "next_key": None if p.next_key is None else encode_state(p.next_key),
                "next_state": encode_state(p.next_state),
                "next_mask": p.next_mask.tolist(),
            }
            for agent, p in self._pending.items()
        }
        return data

    def load_state_dict(self, data: Mapping[str, Any]) -> None:
        """Restore what :meth:`state_dict` wrote."""
        self._check_header(data)
        table = QTable(self.q.shape, self.config.q_init)
        table.load_json(data["q"])
        running = [None if a is None else int(a) for a in data["running"]]
        hints = [
            None if m is None else as_mask(np.asarray(m, dtype=bool), self.n_actions)
            for m in data["mask_hint"]
        ]
        decisions = {
            agent: _Decision(decode_state(d["key"]), list(d["profile"]))
            for agent, d in data["decisions"].items()
        }
        pending = {
            agent: _Pending(
                key=decode_state(p["key"]),
                profile=list(p["profile"]),
                reward=float(p["reward"]),
                discount=float(p["discount"]),
                next_key=None if p["next_key"] is None else decode_state(p["next_key"]),
                next_state=decode_state(p["next_state"]),
                next_mask=as_mask(np.asarray(p["next_mask"], dtype=bool), self.n_actions),
            )
            for agent, p in data["pending"].items()
        }
        if len(running) != len(self.agents) or len(hints) != len(self.agents):
            raise ValueError("state_dict running/mask_hint do not match the agents")
        self.q = table
        self._running = running
        self._mask_hint = hints
        self._decisions = decisions
        self._pending = pending
        self._restore_header(data)

    # -- internals -------------------------------------------------------------------------

    def _mask_list(self, masks: Mapping[str, np.ndarray], name: str = "masks") -> list[np.ndarray]:
        if set(masks) != set(self.agents):
            raise ValueError(
                f"{name} must give a mask for each of {self.agents}, got {sorted(masks)}"
            )
        return [
            as_mask(masks[agent], self.n_actions, f"{name}[{agent!r}]") for agent in self.agents
        ]

    def _outer_mask(self, masks: Sequence[np.ndarray]) -> np.ndarray:
        """Boolean array over joint actions: True where every component is allowed."""
        k = len(masks)
        shaped = [
            m.reshape([self.n_actions if j == axis else 1 for j in range(k)])
            for axis, m in enumerate(masks)
        ]
        return reduce(np.logical_and, shaped)

    def _joint_argmax(
        self, key: State, masks: list[np.ndarray], rng: np.random.Generator | None
    ) -> dict[str, int]:
        values = np.where(self._outer_mask(masks), self.q.peek(key), -np.inf).ravel()
        full_mask = np.isfinite(values)
        flat = masked_argmax(values, full_mask, rng)
        profile = np.unravel_index(flat, self.q.shape)
        return {agent: int(a) for agent, a in zip(self.agents, profile, strict=True)}

    def _own_values(self, key: State, agent: str, own_mask: np.ndarray) -> np.ndarray:
        """Value of each own option of ``agent`` at ``key`` with running options fixed and
        choosing agents maximised over their known masks; ``-inf`` where ``own_mask`` is False.
        """
        i = self._index[agent]
        index: list[int | slice] = []
        masks: list[np.ndarray] = []
        own_axis = 0
        for j in range(len(self.agents)):
            if j == i:
                own_axis = len(masks)
                index.append(slice(None))
                masks.append(own_mask)
            elif self._running[j] is None:
                index.append(slice(None))
                hint = self._mask_hint[j]
                masks.append(hint if hint is not None else np.ones(self.n_actions, dtype=bool))
            else:
                index.append(self._running[j])
        values = np.where(self._outer_mask(masks), self.q.peek(key)[tuple(index)], -np.inf)
        other_axes = tuple(axis for axis in range(len(masks)) if axis != own_axis)
        return values.max(axis=other_axes) if other_axes else values

    def _record_decision(self, agent: str, key: State, action: int) -> None:
        i = self._index[agent]
        self._running[i] = action
        self._mask_hint[i] = None
        # agents that chose earlier at this same instant saw this one as still choosing
        for record in [*self._decisions.values(), *self._pending.values()]:
            if record.profile[i] is None:
                record.profile[i] = action
        self._decisions[agent] = _Decision(key, list(self._running))

    def _apply_pending(self, agent: str, act_key: State | None) -> None:
        pending = self._pending.pop(agent, None)
        if pending is None:
            return
        if pending.next_key is not None:
            next_key = pending.next_key
        else:
            next_key = act_key if act_key is not None else pending.next_state
        bootstrap = float(self._own_values(next_key, agent, pending.next_mask).max())
        self._update(pending.key, pending.profile, pending.reward + pending.discount * bootstrap)

    def _update(self, key: State, profile: list[int | None], target: float) -> None:
        # a slot still unknown (an agent that never chose again) falls back to its running
        # option, else option 0
        resolved = tuple(
            a if a is not None else (self._running[j] if self._running[j] is not None else 0)
            for j, a in enumerate(profile)
        )
        row = self.q.row(key)
        row[resolved] += self.config.alpha * (target - row[resolved])

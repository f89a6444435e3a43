"""Independent Q-learning over options: each agent learns its own SMDP Q table.

Update for agent ``i``'s transition ``(s, a, r, s', tau)`` with next mask ``M'``::

    Q_i(s, a) += alpha * (r + (1 - done) * gamma ** (tau / time_unit_s)
                          * max_{a' in M'} Q_i(s', a') - Q_i(s, a))

The other agents are part of agent ``i``'s environment, so asynchronous decisions need no
special handling.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from amarl_sim.learners.base import (
    EpsilonGreedyConfig,
    Learner,
    QTable,
    State,
    as_mask,
    linear_epsilon,
    masked_argmax,
    masked_max,
    mission_epsilon_settings,
    smdp_discount,
    uniform_choice,
)


@dataclass(frozen=True)
class IqlConfig(EpsilonGreedyConfig):
    """Independent Q-learning settings (the common epsilon-greedy fields)."""


class Iql(Learner):
    """Independent SMDP Q-learners, one Q table per agent, epsilon-greedy exploration.

    Args:
        agents: string ids of the agents.
        n_actions: number of options.
        config: settings (defaults to ``IqlConfig()``).
        seed: seed of the learner's random generator.
    """

    name: ClassVar[str] = "iql"
    title: ClassVar[str] = "Independent-Q"

    @classmethod
    def mission_defaults(cls, episodes: int) -> dict[str, Any]:
        """The patrol mission's settings (``base.mission_epsilon_settings``)."""
        return mission_epsilon_settings(episodes)

    def __init__(
        self,
        agents: Sequence[str],
        n_actions: int,
        config: IqlConfig | None = None,
        seed: int = 0,
    ) -> None:
        super().__init__(agents, n_actions, seed)
        self.config = config if config is not None else IqlConfig()
        self.q: dict[str, QTable] = {
            agent: QTable((n_actions,), self.config.q_init) for agent in self.agents
        }

    @property
    def epsilon(self) -> float:
        """Exploration rate of the current episode."""
        cfg = self.config
        return linear_epsilon(
            self.episode, cfg.epsilon_start, cfg.epsilon_end, cfg.epsilon_decay_episodes
        )

    def act(
        self, agent: str, state: State, mask: np.ndarray, joint_state: State | None = None
    ) -> int:
        """Epsilon-greedy allowed option of ``agent`` (ties among the best broken at random)."""
        self._check_agent(agent)
        mask = as_mask(mask, self.n_actions)
        if self.rng.random() < self.epsilon:
            return uniform_choice(mask, self.rng)
        return masked_argmax(self.q[agent].peek(state), mask, self.rng)

    def greedy(
        self, agent: str, state: State, mask: np.ndarray, joint_state: State | None = None
    ) -> int:
        """Allowed option with the highest Q value (lowest index on ties)."""
        self._check_agent(agent)
        return masked_argmax(self.q[agent].peek(state), as_mask(mask, self.n_actions))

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
        """SMDP Q-learning update of ``agent``'s table (``mask`` and joint states unused)."""
        self._check_agent(agent)
        action = self._check_action(action)
        reward = self._check_reward(reward)
        next_mask = as_mask(next_mask, self.n_actions, "next_mask")
        cfg = self.config
        target = reward
        if not done:
            discount = smdp_discount(cfg.gamma, duration, cfg.time_unit_s)
            target += discount * masked_max(self.q[agent].peek(next_state), next_mask)
        row = self.q[agent].row(state)
        row[action] += cfg.alpha * (target - row[action])

    def state_dict(self) -> dict[str, Any]:
        """Tables, episode and RNG state, JSON-serialisable."""
        data = self._header(self.config)
        data["q"] = {agent: table.to_json() for agent, table in self.q.items()}
        return data

    def load_state_dict(self, data: Mapping[str, Any]) -> None:
        """Restore what :meth:`state_dict` wrote."""
        self._check_header(data)
        tables = {agent: QTable((self.n_actions,), self.config.q_init) for agent in self.agents}
        for agent, table in tables.items():
            table.load_json(data["q"][agent])
        self.q = tables
        self._restore_header(data)

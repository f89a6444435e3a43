"""WoLF-PHC (Bowling & Veloso 2002): policy hill-climbing with a "win or learn fast" rate.

Each agent keeps, per state, a Q vector, a policy ``pi``, an average policy ``pi_bar`` and a
visit count ``C``. After the SMDP Q update of a transition from ``s``:

* ``C(s) += 1`` and ``pi_bar(s) += (pi(s) - pi_bar(s)) / C(s)``;
* the agent is *winning* if ``sum_a pi(s,a) Q(s,a) > sum_a pi_bar(s,a) Q(s,a)``, and takes the
  step ``delta = delta_win`` if so, else the larger ``delta_lose``;
* ``pi(s)`` moves mass ``min(pi(s,a), delta / (|A|-1))`` from every allowed non-greedy action
  ``a`` to the greedy one, where ``A`` is the set of options the mask allows at ``s``; ``pi``
  is first projected onto the simplex over ``A`` (zero elsewhere, renormalised), so it stays a
  distribution over allowed options.

Actions are sampled from ``pi`` (restricted to the mask), or uniformly with probability
``epsilon``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from amarl_sim.learners.base import (
    Learner,
    QTable,
    State,
    as_mask,
    check_finite,
    check_range,
    decode_state,
    encode_state,
    masked_argmax,
    masked_max,
    mission_discount_settings,
    smdp_discount,
    uniform_choice,
)
from amarl_sim.util.errors import ConfigError


@dataclass(frozen=True)
class WolfPhcConfig:
    """WoLF-PHC settings."""

    #: Q learning rate, in (0, 1].
    alpha: float = 0.1
    #: Discount per time unit (``time_unit_s``), in [0, 1].
    gamma: float = 0.95
    #: Policy step while winning, in (0, delta_lose).
    delta_win: float = 0.01
    #: Policy step while losing, in (delta_win, 1].
    delta_lose: float = 0.04
    #: Exploration floor: probability of a uniform allowed option instead of sampling ``pi``.
    epsilon: float = 0.05
    #: Initial value of every new Q entry.
    q_init: float = 0.0
    #: Length of one discounting time unit, in the unit of ``observe``'s ``duration``.
    time_unit_s: float = 1.0

    def __post_init__(self) -> None:
        name = type(self).__name__
        check_range(name, "alpha", self.alpha, 0.0, 1.0, low_open=True)
        check_range(name, "gamma", self.gamma, 0.0, 1.0)
        check_range(name, "delta_win", self.delta_win, 0.0, 1.0, low_open=True)
        check_range(name, "delta_lose", self.delta_lose, 0.0, 1.0, low_open=True)
        if self.delta_win >= self.delta_lose:
            raise ConfigError(
                name,
                "delta_win",
                f"{self.delta_win} is not below delta_lose {self.delta_lose}",
                "WoLF learns fast when losing: set delta_win < delta_lose",
            )
        check_range(name, "epsilon", self.epsilon, 0.0, 1.0)
        check_finite(name, "q_init", self.q_init)
        check_range(
            name, "time_unit_s", self.time_unit_s, 0.0, np.inf, low_open=True, high_open=True
        )


def restrict(probabilities: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``probabilities`` projected onto the simplex over the allowed options: zero where
    ``mask`` is False, renormalised (uniform over the allowed ones if they had no mass)."""
    restricted = np.where(mask, probabilities, 0.0)
    total = restricted.sum()
    if total <= 0.0:
        return mask / mask.sum()
    return restricted / total


class WolfPhc(Learner):
    """Independent WoLF-PHC learners, one set of tables per agent.

    Args:
        agents: string ids of the agents.
        n_actions: number of options.
        config: settings (defaults to ``WolfPhcConfig()``).
        seed: seed of the learner's random generator.
    """

    name: ClassVar[str] = "wolf_phc"
    title: ClassVar[str] = "WoLF-PHC"

    @classmethod
    def mission_defaults(cls, episodes: int) -> dict[str, Any]:
        """The patrol mission's settings (``base.mission_discount_settings``)."""
        return mission_discount_settings()

    def __init__(
        self,
        agents: Sequence[str],
        n_actions: int,
        config: WolfPhcConfig | None = None,
        seed: int = 0,
    ) -> None:
        super().__init__(agents, n_actions, seed)
        self.config = config if config is not None else WolfPhcConfig()
        self._new_tables()

    def _new_tables(self) -> None:
        shape = (self.n_actions,)
        uniform = 1.0 / self.n_actions
        self.q: dict[str, QTable] = {a: QTable(shape, self.config.q_init) for a in self.agents}
        self.pi: dict[str, QTable] = {a: QTable(shape, uniform) for a in self.agents}
        self.pi_bar: dict[str, QTable] = {a: QTable(shape, uniform) for a in self.agents}
        self.counts: dict[str, dict[State, int]] = {a: {} for a in self.agents}
        #: State and mask of each agent's latest ``act``, the default mask of its ``observe``.
        self._last_mask: dict[str, tuple[State, np.ndarray]] = {}

    def begin_episode(self, episode: int) -> None:
        """Start an episode (WoLF's exploration floor is constant, so only bookkeeping)."""
        super().begin_episode(episode)
        self._last_mask = {}

    def policy(self, agent: str, state: State, mask: np.ndarray) -> np.ndarray:
        """Current policy of ``agent`` at ``state`` over the options ``mask`` allows."""
        self._check_agent(agent)
        return restrict(self.pi[agent].peek(state), as_mask(mask, self.n_actions))

    def average_policy(
        self, agent: str, state: State, mask: np.ndarray | None = None
    ) -> np.ndarray:
        """Average policy ``pi_bar`` of ``agent`` at ``state`` (restricted to ``mask`` if given);
        in self-play it is the quantity that converges to a Nash equilibrium."""
        self._check_agent(agent)
        average = self.pi_bar[agent].peek(state).copy()
        if mask is None:
            return average
        return restrict(average, as_mask(mask, self.n_actions))

    def act(
        self, agent: str, state: State, mask: np.ndarray, joint_state: State | None = None
    ) -> int:
        """An allowed option sampled from ``pi`` (uniform with probability ``epsilon``)."""
        self._check_agent(agent)
        mask = as_mask(mask, self.n_actions)
        self._last_mask[agent] = (state, mask)
        if self.config.epsilon > 0.0 and self.rng.random() < self.config.epsilon:
            return uniform_choice(mask, self.rng)
        valid = np.flatnonzero(mask)
        cumulative = np.cumsum(restrict(self.pi[agent].peek(state), mask)[valid])
        draw = self.rng.random() * cumulative[-1]
        # side="right" skips allowed options whose probability is 0
        k = min(int(np.searchsorted(cumulative, draw, side="right")), valid.size - 1)
        return int(valid[k])

    def greedy(
        self, agent: str, state: State, mask: np.ndarray, joint_state: State | None = None
    ) -> int:
        """Allowed option with the highest Q value (lowest index on ties), no random draw."""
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
        """SMDP Q update, then the average-policy and WoLF policy steps at ``state``.

        ``mask`` (the options allowed at ``state``) defaults to the mask given to ``agent``'s
        latest ``act`` at ``state``, else all options. Joint states are unused.
        """
        self._check_agent(agent)
        action = self._check_action(action)
        reward = self._check_reward(reward)
        next_mask = as_mask(next_mask, self.n_actions, "next_mask")
        if mask is not None:
            mask = as_mask(mask, self.n_actions)
        else:
            last = self._last_mask.get(agent)
            if last is not None and last[0] == state:
                mask = last[1]
            else:
                mask = np.ones(self.n_actions, dtype=bool)
        cfg = self.config

        q = self.q[agent].row(state)
        target = reward
        if not done:
            discount = smdp_discount(cfg.gamma, duration, cfg.time_unit_s)
            target += discount * masked_max(self.q[agent].peek(next_state), next_mask)
        q[action] += cfg.alpha * (target - q[action])

        count = self.counts[agent].get(state, 0) + 1
        self.counts[agent][state] = count
        pi = self.pi[agent].row(state)
        pi_bar = self.pi_bar[agent].row(state)
        current = restrict(pi, mask)
        pi_bar += (current - pi_bar) / count

        average = restrict(pi_bar, mask)
        winning = float(current[mask] @ q[mask]) > float(average[mask] @ q[mask])
        delta = cfg.delta_win if winning else cfg.delta_lose
        best = masked_argmax(q, mask, self.rng)
        n_allowed = int(mask.sum())
        if n_allowed == 1:
            updated = np.zeros(self.n_actions)
            updated[best] = 1.0
        else:
            moved = np.where(mask, np.minimum(current, delta / (n_allowed - 1)), 0.0)
            moved[best] = 0.0
            updated = current - moved
            updated[best] += moved.sum()
        pi[:] = updated

    def state_dict(self) -> dict[str, Any]:
        """All tables, latest masks, episode and RNG state, JSON-serialisable."""
        data = self._header(self.config)
        data["q"] = {agent: table.to_json() for agent, table in self.q.items()}
        data["pi"] = {agent: table.to_json() for agent, table in self.pi.items()}
        data["pi_bar"] = {agent: table.to_json() for agent, table in self.pi_bar.items()}
        data["counts"] = {
            agent: {encode_state(state): n for state, n in counts.items()}
            for agent, counts in self.counts.items()
        }
        data["last_mask"] = {
            agent: {"state": encode_state(state), "mask": mask.tolist()}
            for agent, (state, mask) in self._last_mask.items()
        }
        return data

    def load_state_dict(self, data: Mapping[str, Any]) -> None:
        """Restore what :meth:`state_dict` wrote."""
        self._check_header(data)
        old = (self.q, self.pi, self.pi_bar, self.counts, self._last_mask)
        self._new_tables()
        try:
            for agent in self.agents:
                self.q[agent].load_json(data["q"][agent])
                self.pi[agent].load_json(data["pi"][agent])
                self.pi_bar[agent].load_json(data["pi_bar"][agent])
                self.counts[agent] = {
                    decode_state(key): int(n) for key, n in data["counts"][agent].items()
                }
            self._last_mask = {
                agent: (
                    decode_state(entry["state"]),
                    as_mask(np.asarray(entry["mask"], dtype=bool), self.n_actions),
                )
                for agent, entry in data["last_mask"].items()
            }
        except (KeyError, ValueError, TypeError):
            self.q, self.pi, self.pi_bar, self.counts, self._last_mask = old
            raise
        self._restore_header(data)

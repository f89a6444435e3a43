"""Shared pieces of the tabular multi-agent learners: the abstract API, tables and helpers.

Learners choose *options*: an action is an index into the env's fixed action list (depot +
patrol points), decisions are asynchronous (each agent decides when its previous option ends)
and options last different times, so every update is a semi-MDP (SMDP) update discounted by
``gamma ** (duration / time_unit_s)``. Pure numpy/Python: no pybullet, ompl or stormpy. All
randomness comes from one ``numpy.random.Generator`` made from the learner's seed.
"""

from __future__ import annotations

import json
import math
from abc import ABC, abstractmethod
from collections.abc import Hashable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any, ClassVar

import numpy as np

from amarl_sim.util.errors import ConfigError

#: A state as the env supplies it: any hashable value built from tuples, ints, floats, strs,
#: bools and None (so it can be written to JSON and read back as an equal key).
State = Hashable

#: Version of the layout written by ``state_dict``; bumped when the layout changes.
STATE_DICT_VERSION = 1


# --------------------------------------------------------------------------------------------
# Config validation helpers
# --------------------------------------------------------------------------------------------


def check_range(
    config_name: str,
    field: str,
    value: float,
    low: float,
    high: float,
    *,
    low_open: bool = False,
    high_open: bool = False,
) -> None:
    """Raise a ``ConfigError`` naming ``field`` unless ``value`` lies in the given interval.

    Args:
        config_name: the config class, used as the error's source (e.g. ``"IqlConfig"``).
        field: the offending field's name.
        value: its value.
        low: lower bound.
        high: upper bound (``math.inf`` for none).
        low_open: exclude ``low`` itself.
        high_open: exclude ``high`` itself.
    """
    if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isnan(value):
        raise ConfigError(config_name, field, f"must be a number, got {value!r}")
    too_low = value <= low if low_open else value < low
    too_high = value >= high if high_open else value > high
    if too_low or too_high:
        left = "(" if low_open else "["
        right = ")" if high_open else "]"
        raise ConfigError(
            config_name,
            field,
            f"must lie in {left}{low}, {high}{right}, got {value!r}",
            f"set {field} inside that interval",
        )


def check_finite(config_name: str, field: str, value: float) -> None:
    """Raise a ``ConfigError`` naming ``field`` unless ``value`` is a finite number."""
    check_range(config_name, field, value, -math.inf, math.inf, low_open=True, high_open=True)


def check_count(config_name: str, field: str, value: int, minimum: int = 0) -> None:
    """Raise a ``ConfigError`` naming ``field`` unless ``value`` is an int ``>= minimum``."""
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ConfigError(config_name, field, f"must be an integer >= {minimum}, got {value!r}")


def check_q_learning_fields(config: Any) -> None:
    """Validate the fields the epsilon-greedy Q learners share (``IqlConfig``, ``TeamQConfig``)."""
    name = type(config).__name__
    check_range(name, "alpha", config.alpha, 0.0, 1.0, low_open=True)
    check_range(name, "gamma", config.gamma, 0.0, 1.0)
    check_range(name, "epsilon_start", config.epsilon_start, 0.0, 1.0)
    check_range(name, "epsilon_end", config.epsilon_end, 0.0, 1.0)
    if config.epsilon_end > config.epsilon_start:
        raise ConfigError(
            name,
            "epsilon_end",
            f"{config.epsilon_end} is above epsilon_start {config.epsilon_start}",
            "exploration may only decay: set epsilon_end <= epsilon_start",
        )
    check_count(name, "epsilon_decay_episodes", config.epsilon_decay_episodes)
    check_finite(name, "q_init", config.q_init)
    check_range(
        name, "time_unit_s", config.time_unit_s, 0.0, math.inf, low_open=True, high_open=True
    )


@dataclass(frozen=True)
class EpsilonGreedyConfig:
    """Settings shared by the epsilon-greedy Q learners (``IqlConfig``, ``TeamQConfig``)."""

    #: Learning rate, in (0, 1].
    alpha: float = 0.1
    #: Discount per time unit (``time_unit_s``), in [0, 1].
    gamma: float = 0.95
    #: Exploration rate at episode 0, in [0, 1].
    epsilon_start: float = 1.0
    #: Exploration rate once the decay is over, in [0, epsilon_start].
    epsilon_end: float = 0.05
    #: Episodes over which epsilon falls linearly from start to end (0: end at once).
    epsilon_decay_episodes: int = 500
    #: Initial value of every new Q entry (optimistic values encourage exploration).
    q_init: float = 0.0
    #: Length of one discounting time unit, in the unit of ``observe``'s ``duration``
    #: (seconds of simulated time; with 1.0 a duration may also be counted in decisions).
    time_unit_s: float = 1.0

    def __post_init__(self) -> None:
        check_q_learning_fields(self)


def mission_discount_settings() -> dict[str, Any]:
    """The patrol mission's learning rate and discount (``Learner.mission_defaults``).

    Options last about ten seconds, so the discount is per 10 s (0.95 per option, about 0.5
    over a whole mission, so that the completion bonus still counts at the first decision).
    """
    return {"alpha": 0.2, "gamma": 0.95, "time_unit_s": 10.0}


def mission_epsilon_settings(episodes: int) -> dict[str, Any]:
    """The epsilon-greedy learners' patrol settings: :func:`mission_discount_settings`, and
    exploration that decays over the first 60 % of the run's ``episodes``, whatever their
    number."""
    return {**mission_discount_settings(), "epsilon_start": 1.0, "epsilon_end": 0.05,
            "epsilon_decay_episodes": max(1, int(0.6 * episodes))}


def linear_epsilon(episode: int, start: float, end: float, decay_episodes: int) -> float:
    """Exploration rate of a linear schedule: ``start`` at episode 0, ``end`` from
    ``decay_episodes`` on (``end`` at once when ``decay_episodes`` is 0)."""
    if decay_episodes <= 0 or episode >= decay_episodes:
        return float(end)
    return float(start + (end - start) * (episode / decay_episodes))


def smdp_discount(gamma: float, duration: float, time_unit_s: float) -> float:
    """Discount over one option: ``gamma ** (duration / time_unit_s)``.

    Args:
        gamma: discount per time unit.
        duration: the option's duration, in the same unit as ``time_unit_s`` (seconds of
            simulated time, or decision steps when ``time_unit_s`` is 1).
        time_unit_s: length of one discounting time unit.
    """
    if not math.isfinite(duration) or duration < 0:
        raise ValueError(f"duration must be a finite number >= 0, got {duration!r}")
    return float(gamma ** (duration / time_unit_s))


# --------------------------------------------------------------------------------------------
# Masks and argmax
# --------------------------------------------------------------------------------------------


def as_mask(mask: Any, n_actions: int, name: str = "mask") -> np.ndarray:
    """Check an action mask and return it as a boolean array of length ``n_actions``.

    Raises ``ValueError`` naming ``name`` if it is not boolean, has the wrong length or allows
    no action at all (the env must always leave at least one option, e.g. the depot).
    """
    array = np.asarray(mask)
    if array.dtype != np.bool_:
        raise ValueError(f"{name} must be a boolean array, got dtype {array.dtype}")
    if array.shape != (n_actions,):
        raise ValueError(f"{name} must have shape ({n_actions},), got {array.shape}")
    if not array.any():
        raise ValueError(f"{name} allows no action; at least one entry must be True")
    return array


def masked_argmax(
    values: np.ndarray, mask: np.ndarray, rng: np.random.Generator | None = None
) -> int:
    """Index of the largest of ``values`` among the allowed entries of ``mask``.

    Ties are broken uniformly with ``rng`` when it is given (a draw is made only when there is
    a tie), else by the lowest index, so a call without ``rng`` draws no random number.
    """
    masked = np.where(mask, values, -np.inf)
    best = masked.max()
    candidates = np.flatnonzero(masked == best)
    if rng is None or candidates.size == 1:
        return int(candidates[0])
    return int(candidates[rng.integers(candidates.size)])


def masked_max(values: np.ndarray, mask: np.ndarray) -> float:
    """Largest of ``values`` among the allowed entries of ``mask`` (the SMDP bootstrap)."""
    return float(np.max(values[mask]))


def uniform_choice(mask: np.ndarray, rng: np.random.Generator) -> int:
    """An allowed action drawn uniformly with ``rng``."""
    valid = np.flatnonzero(mask)
    return int(valid[rng.integers(valid.size)])


# --------------------------------------------------------------------------------------------
# State keys and tables
# --------------------------------------------------------------------------------------------


def _to_json_value(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_to_json_value(item) for item in value]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, np.generic):
        return value.item()
    raise ValueError(
        f"state component {value!r} of type {type(value).__name__} cannot be saved; "
        "build states from tuples, ints, floats, strs, bools and None"
    )


def _from_json_value(value: Any) -> Any:
    if isinstance(value, list):
        return tuple(_from_json_value(item) for item in value)
    return value


def encode_state(state: State) -> str:
    """A reversible JSON string for ``state`` (tuples are written as JSON arrays).

    ``decode_state(encode_state(s)) == s`` for every state built from tuples, ints, floats,
    strs, bools and None; numpy scalars are written as the equal Python scalar.
    """
    return json.dumps(_to_json_value(state), separators=(",", ":"), allow_nan=False)


def decode_state(text: str) -> State:
    """Inverse of :func:`encode_state`: JSON arrays become tuples."""
    return _from_json_value(json.loads(text))


class QTable:
    """Values per state, created lazily: a dict from state to an array of shape ``shape``.

    Args:
        shape: shape of each state's array (``(n_actions,)``, or one axis per agent for joint
            action values).
        init: value a new entry starts with.
    """

    def __init__(self, shape: tuple[int, ...], init: float = 0.0) -> None:
        self.shape = tuple(shape)
        self.init = float(init)
        self._rows: dict[State, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self._rows)

    def __contains__(self, state: object) -> bool:
        return state in self._rows

    def row(self, state: State) -> np.ndarray:
        """The live array of ``state``, created (filled with ``init``) on first use."""
        row = self._rows.get(state)
        if row is None:
            row = np.full(self.shape, self.init, dtype=np.float64)
            self._rows[state] = row
        return row

    def peek(self, state: State) -> np.ndarray:
        """The array of ``state`` without creating an entry (a fresh ``init`` array if new)."""
        row = self._rows.get(state)
        if row is None:
            return np.full(self.shape, self.init, dtype=np.float64)
        return row

    def states(self) -> Iterable[State]:
        """The states that have an entry, in insertion order."""
        return self._rows.keys()

    def to_json(self) -> dict[str, Any]:
        """JSON-serialisable content: state keys via :func:`encode_state`, arrays as lists."""
        return {encode_state(state): row.tolist() for state, row in self._rows.items()}

    def load_json(self, data: Mapping[str, Any]) -> None:
        """Replace the content with what :meth:`to_json` wrote."""
        rows: dict[State, np.ndarray] = {}
        for key, values in data.items():
            row = np.asarray(values, dtype=np.float64)
            if row.shape != self.shape:
                raise ValueError(f"table entry {key} has shape {row.shape}, expected {self.shape}")
            rows[decode_state(key)] = row
        self._rows = rows


# --------------------------------------------------------------------------------------------
# The learner API
# --------------------------------------------------------------------------------------------


class Learner(ABC):
    """Abstract tabular multi-agent learner over options.

    The env calls, for each agent whose option has ended, :meth:`observe` with that option's
    SMDP transition, then :meth:`act` for its next option; :meth:`begin_episode` starts each
    episode. Calls for different agents may interleave in any order; when several agents'
    options end at the same instant, call ``observe`` for all of them before any ``act``.

    Args:
        agents: string ids of the agents, in a fixed order.
        n_actions: number of options (length of every action mask).
        seed: seed of the learner's only random generator.
    """

    #: Registry name, also written into ``state_dict``.
    name: ClassVar[str] = ""
    #: How reports and figures name it (the paper's spelling for the paper's learners).
    title: ClassVar[str] = ""

    @classmethod
    def mission_defaults(cls, episodes: int) -> dict[str, Any]:
        """Config fields scaled to the patrol mission and a run of ``episodes`` episodes
        (``amarl train`` lays the run's own ``learner_config`` over them); none by default:
        the config class's defaults."""
        return {}

    @classmethod
    def size_problem(cls, n_agents: int, n_actions: int, config: Any) -> tuple[str, str] | None:
        """Why this learner's tables for ``n_agents`` agents of ``n_actions`` options each
        would not fit ``config``'s limits, as (the config field, the problem); None when they
        fit. ``amarl train`` asks before it plans anything. None by default: a learner whose
        tables grow linearly in the agents."""
        return None

    def __init__(self, agents: Sequence[str], n_actions: int, seed: int = 0) -> None:
        agents = tuple(agents)
        if not agents:
            raise ValueError("agents must name at least one agent")
        if any(not isinstance(agent, str) for agent in agents):
            raise ValueError(f"agents must be strings, got {agents!r}")
        if len(set(agents)) != len(agents):
            raise ValueError(f"agents must be unique, got {agents!r}")
        # Integers of numpy too: gymnasium's ``Discrete(n).n`` is a numpy integer.
        if isinstance(n_actions, bool) or not isinstance(n_actions, int | np.integer) or n_actions < 1:
            raise ValueError(f"n_actions must be an integer >= 1, got {n_actions!r}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
            raise ValueError(f"seed must be an integer, got {seed!r}")
        self.agents: tuple[str, ...] = agents
        self.n_actions = int(n_actions)
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed)
        self.episode = 0

    # -- the API ------------------------------------------------------------------------------

    def begin_episode(self, episode: int) -> None:
        """Start episode number ``episode`` (0-based); sets the exploration schedule."""
        check_count(type(self).__name__, "episode", episode)
        self.episode = episode

    @abstractmethod
    def act(
        self, agent: str, state: State, mask: np.ndarray, joint_state: State | None = None
    ) -> int:
        """The next option of ``agent`` at ``state`` (exploring), never one ``mask`` forbids.

        Args:
            agent: the deciding agent.
            state: its state.
            mask: boolean array of the options allowed now.
            joint_state: the team's state, used by joint learners (defaults to ``state``).
        """

    @abstractmethod
    def greedy(
        self, agent: str, state: State, mask: np.ndarray, joint_state: State | None = None
    ) -> int:
        """The best allowed option for evaluation: no exploration, no random draw."""

    def deciding(self, agent: str, mask: np.ndarray) -> None:
        """``agent``'s option has ended and it decides now among ``mask``'s options, with no
        transition to learn from (a policy played greedily). Joint learners forget its running
        option, as :meth:`observe` would; a factored learner has nothing to do."""
        self._check_agent(agent)

    @abstractmethod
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
        """Learn from one SMDP transition of ``agent``.

        Args:
            agent: the agent whose option ended.
            state: its state when the option began.
            action: the option it ran.
            reward: reward accumulated over the option.
            next_state: its state at its next decision point.
            next_mask: options allowed at ``next_state`` (the bootstrap max respects it).
            done: the agent's episode ended (no bootstrap).
            duration: the option's length; discount is ``gamma ** (duration / time_unit_s)``.
            mask: options that were allowed at ``state`` (WoLF-PHC; defaults to the mask seen
                by the matching ``act`` call).
            joint_state: team state when the option began (Team-Q; defaults to ``state``).
            next_joint_state: team state at the next decision (Team-Q; defaults to
                ``next_state``).
        """

    @abstractmethod
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume exactly (tables, RNG state), JSON-serialisable."""

    @abstractmethod
    def load_state_dict(self, data: Mapping[str, Any]) -> None:
        """Restore what :meth:`state_dict` wrote (after ``json.dumps``/``json.loads``)."""

    # -- helpers for subclasses ---------------------------------------------------------------

    def _check_agent(self, agent: str) -> None:
        if agent not in self.agents:
            raise ValueError(f"unknown agent {agent!r}; this learner has agents {self.agents}")

    def _check_action(self, action: int) -> int:
        if isinstance(action, bool) or not isinstance(action, (int, np.integer)):
            raise ValueError(f"action must be an integer, got {action!r}")
        if not 0 <= action < self.n_actions:
            raise ValueError(f"action {action} is out of range 0..{self.n_actions - 1}")
        return int(action)

    @staticmethod
    def _check_reward(reward: float) -> float:
        if not math.isfinite(reward):
            raise ValueError(f"reward must be finite, got {reward!r}")
        return float(reward)

    def _header(self, config: Any) -> dict[str, Any]:
        """Common head of every ``state_dict``."""
        return {
            "learner": self.name,
            "version": STATE_DICT_VERSION,
            "agents": list(self.agents),
            "n_actions": self.n_actions,
            "config": asdict(config),
            "seed": self.seed,
            "episode": self.episode,
            "rng": self.rng.bit_generator.state,
        }

    def _check_header(self, data: Mapping[str, Any]) -> None:
        """Raise ``ValueError`` unless ``data`` was written by a learner like this one."""
        if data.get("learner") != self.name:
            raise ValueError(
                f"state_dict is for learner {data.get('learner')!r}, not {self.name!r}"
            )
        if data.get("version") != STATE_DICT_VERSION:
            raise ValueError(
                f"state_dict version {data.get('version')!r} is not {STATE_DICT_VERSION}"
            )
        if tuple(data.get("agents", ())) != self.agents:
            raise ValueError(
                f"state_dict agents {data.get('agents')!r} differ from {list(self.agents)}"
            )
        if data.get("n_actions") != self.n_actions:
            raise ValueError(
                f"state_dict n_actions {data.get('n_actions')!r} differs from {self.n_actions}"
            )

    def _restore_header(self, data: Mapping[str, Any]) -> None:
        """Restore seed, episode number and RNG state (after the tables loaded without error)."""
        self.seed = int(data["seed"])
        self.episode = int(data["episode"])
        self.rng.bit_generator.state = dict(data["rng"])

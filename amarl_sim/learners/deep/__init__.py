"""Deep multi-agent learners: BenchMARL's MAPPO, IPPO and QMIX over the patrol mission.

Found by name in :data:`DEEP_LEARNERS` beside the tabular :data:`amarl_sim.learners.LEARNERS`,
each a pair of a frozen config dataclass and :class:`DeepPolicy`, the trained greedy player
that ``amarl play`` drives as it drives a table. Nothing here imports torch: the ``[marl]``
extra (torch's CPU build, torchrl, tensordict, BenchMARL) is needed only when a deep learner
trains (:mod:`amarl_sim.experiments.train_deep`) or plays (:meth:`DeepPolicy.load_state_dict`).

How they learn, what they observe and what the mask does to them: ``docs/deep_marl.md``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from amarl_sim.learners.base import State
from amarl_sim.util.errors import ConfigError


def _positive(name: str, value: float) -> None:
    if not value > 0:
        raise ValueError(f"{name} must be > 0, got {value!r}")


def _fraction(name: str, value: float) -> None:
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} must be in [0, 1], got {value!r}")


@dataclass(frozen=True)
class DeepPpoConfig:
    """MAPPO's and IPPO's settings (BenchMARL's ``MappoConfig``/``IppoConfig`` and the
    experiment's training settings), per decision step of the env.

    Args:
        hidden_sizes: the MLP's hidden layers (actor and critic alike).
        lr: Adam's learning rate.
        gamma: discount per ``time_unit_s`` of simulated time (SMDP: a step that takes
            ``t`` seconds discounts by ``gamma ** (t / time_unit_s)``, as the tables do).
        time_unit_s: the discount's unit of simulated time (s).
        lmbda: GAE's lambda.
        clip_epsilon: PPO's ratio clip.
        entropy_coef: weight of the policy's entropy bonus.
        critic_coef: weight of the critic's loss.
        episodes_per_batch: episodes collected per update (one batch, then it is dropped).
        epochs: passes over each batch.
        minibatch_size: frames per gradient step.
        clip_grad_norm: gradient norm clip.
    """

    hidden_sizes: tuple[int, ...] = (64, 64)
    lr: float = 3e-4
    gamma: float = 0.95
    time_unit_s: float = 10.0
    lmbda: float = 0.9
    clip_epsilon: float = 0.2
    entropy_coef: float = 0.01
    critic_coef: float = 1.0
    episodes_per_batch: int = 4
    epochs: int = 4
    minibatch_size: int = 64
    clip_grad_norm: float = 5.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden_sizes", tuple(int(h) for h in self.hidden_sizes))
        for name in ("lr", "time_unit_s", "clip_epsilon", "clip_grad_norm",
                     "episodes_per_batch", "epochs", "minibatch_size"):
            _positive(f"{type(self).__name__}.{name}", getattr(self, name))
        for name in ("gamma", "lmbda"):
            _fraction(f"{type(self).__name__}.{name}", getattr(self, name))


@dataclass(frozen=True)
class DeepQmixConfig:
    """QMIX's settings (BenchMARL's ``QmixConfig`` and the experiment's off-policy settings).

    Args:
        hidden_sizes: the agent network's hidden layers.
        lr: Adam's learning rate.
        gamma: discount per ``time_unit_s`` of simulated time (SMDP, as MAPPO's).
        time_unit_s: the discount's unit of simulated time (s).
        mixing_embed_dim: the mixer's embedding size.
        buffer_frames: replay memory, in env steps.
        batch_size: frames per gradient step.
        updates_per_episode: gradient steps after each episode.
        polyak_tau: soft target update rate.
        epsilon_start: exploration at the first episode (a random allowed action).
        epsilon_end: exploration once decayed.
        epsilon_decay_fraction: fraction of the run's episodes over which it decays linearly.
        clip_grad_norm: gradient norm clip.
    """

    hidden_sizes: tuple[int, ...] = (64, 64)
    lr: float = 5e-4
    gamma: float = 0.95
    time_unit_s: float = 10.0
    mixing_embed_dim: int = 32
    buffer_frames: int = 20_000
    batch_size: int = 64
    updates_per_episode: int = 4
    polyak_tau: float = 0.01
    epsilon_start: float = 1.0
    epsilon_end: float = 0.05
    epsilon_decay_fraction: float = 0.6
    clip_grad_norm: float = 5.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden_sizes", tuple(int(h) for h in self.hidden_sizes))
        for name in ("lr", "time_unit_s", "mixing_embed_dim", "buffer_frames", "batch_size",
                     "updates_per_episode", "clip_grad_norm"):
            _positive(f"DeepQmixConfig.{name}", getattr(self, name))
        for name in ("gamma", "polyak_tau", "epsilon_start", "epsilon_end",
                     "epsilon_decay_fraction"):
            _fraction(f"DeepQmixConfig.{name}", getattr(self, name))


class DeepPolicy:
    """A deep learner's trained actor, played greedily: the allowed option of highest logit
    (MAPPO, IPPO) or Q-value (QMIX), from the robot's one-hot observation.

    Built empty by :func:`make_deep_learner` (as ``make_learner`` builds a table) and filled by
    :meth:`load_state_dict` from a policy file's ``learner.state`` (torch is imported then).
    It learns nothing: training is :mod:`amarl_sim.experiments.train_deep`'s.
    """

    deep: ClassVar[bool] = True

    def __init__(self, name: str, agents: Sequence[str], n_actions: int, config: Any) -> None:
        self.name = name
        self.title = DEEP_TITLES[name]
        self.agents = list(agents)
        self.n_actions = int(n_actions)
        self.config = config
        self._actor: Any = None

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """The actor's weights and its input layout (``learner.state`` of a policy file)."""
        try:
            from amarl_sim.learners.deep.learner import GreedyActor
        except ImportError as exc:
            raise ConfigError("learner", self.name, f"a {self.title} policy needs torch, "
                              f"torchrl and BenchMARL ({exc})",
                              "pip install '.[marl]' (docs/deep_marl.md)") from None

        self._actor = GreedyActor.from_state(self.name, self.config, self.agents,
                                             self.n_actions, state)

    def deciding(self, agent: str, mask: np.ndarray) -> None:
        """Nothing to forget: each robot's decision is its own observation's."""
        if agent not in self.agents:
            raise ValueError(f"unknown agent {agent!r}; agents are {self.agents}")

    def greedy(self, agent: str, state: State, mask: np.ndarray, joint_state: Any = None) -> int:
        """The allowed option (``mask`` over the targets) of highest value for ``state``."""
        if self._actor is None:
            raise RuntimeError(f"{self.name}: no weights loaded (load_state_dict first)")
        return self._actor.greedy(agent, state, np.asarray(mask, dtype=bool))


#: Deep learner name -> (config class, player class).
DEEP_LEARNERS: dict[str, tuple[type[Any], type[DeepPolicy]]] = {
    "mappo": (DeepPpoConfig, DeepPolicy),
    "ippo": (DeepPpoConfig, DeepPolicy),
    "qmix": (DeepQmixConfig, DeepPolicy),
}

#: Titles in reports and figures.
DEEP_TITLES = {"mappo": "MAPPO", "ippo": "IPPO", "qmix": "QMIX"}


def is_deep(name: str) -> bool:
    """Whether ``name`` is a deep learner's (trained by :mod:`amarl_sim.experiments.train_deep`)."""
    return str(name) in DEEP_LEARNERS


#: What a deep learner needs beyond the default install (the ``[marl]`` extra).
MARL_MODULES = ("torch", "torchrl", "tensordict", "benchmarl")


def missing_marl_modules() -> list[str]:
    """The ``[marl]`` extra's modules that are not installed (none imported to find out)."""
    from importlib.util import find_spec

    return [m for m in MARL_MODULES if find_spec(m) is None]


def deep_config(name: str, settings: dict[str, Any] | None = None) -> Any:
    """``name``'s config from a mapping of its fields (e.g. ``learner_config.json``).

    Raises:
        ValueError: an unknown field (the message lists the known ones) or a bad value.
    """
    from dataclasses import fields

    config_class = DEEP_LEARNERS[name][0]
    settings = dict(settings or {})
    known = {f.name for f in fields(config_class)}
    unknown = sorted(set(settings) - known)
    if unknown:
        raise ValueError(f"{config_class.__name__}: unknown field(s) {', '.join(unknown)}; use "
                         f"only {', '.join(sorted(known))}")
    return config_class(**settings)


def make_deep_learner(name: str, agents: Sequence[str], n_actions: int, config: Any = None,
                      seed: int = 0) -> DeepPolicy:
    """The empty player of ``name`` (the signature of ``make_learner``; ``seed`` is unused:
    a greedy player draws nothing).

    Raises:
        ConfigError: the ``[marl]`` extra is not installed (before any plant is loaded).
    """
    missing = missing_marl_modules()
    if missing:
        raise ConfigError("learner", name, f"a {DEEP_TITLES[name]} policy needs the [marl] extra "
                          f"(not installed: {', '.join(missing)})",
                          "pip install '.[marl]' (docs/deep_marl.md)")
    if not isinstance(config, DEEP_LEARNERS[name][0]):
        config = deep_config(name, config)
    return DeepPolicy(name, agents, n_actions, config)


__all__ = ["DEEP_LEARNERS", "DEEP_TITLES", "MARL_MODULES", "DeepPolicy", "DeepPpoConfig",
           "DeepQmixConfig", "deep_config", "is_deep", "make_deep_learner", "missing_marl_modules"]

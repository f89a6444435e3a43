"""The deep learners as the registry holds them: the greedy player of each (MAPPO, IPPO, QMIX)
that ``amarl play`` drives as it drives a table. Nothing here imports torch until a policy's
weights are loaded (:meth:`DeepPolicy.load_state_dict`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import numpy as np

from amarl_sim.learners.base import State
from amarl_sim.learners.deep.config import DeepPpoConfig, DeepQmixConfig
from amarl_sim.util.errors import ConfigError


class DeepPolicy:
    """A deep learner's trained actor, played greedily: the allowed option of highest logit
    (MAPPO, IPPO) or Q-value (QMIX), from the robot's one-hot observation.

    Built empty by ``make_learner`` (as a table is) and filled by :meth:`load_state_dict` from
    a policy file's ``learner.state`` (torch is imported then). It learns nothing: training is
    ``amarl_sim.experiments.train_deep``'s, for the entries registered with ``deep=True``.

    Args:
        agents: string ids of the robots.
        n_actions: number of options (the env's targets).
        config: the learner's settings (its config class's instance).
        seed: unused: a greedy player draws nothing (the signature of a ``Learner``'s).
    """

    #: Registry name (the subclass's), also the policy file's ``learner.name``.
    name: ClassVar[str] = ""
    #: How reports and figures name it.
    title: ClassVar[str] = ""

    @classmethod
    def mission_defaults(cls, episodes: int) -> dict[str, Any]:
        """None: the config class's defaults are per decision step, whatever the run's length
        (QMIX's exploration decays over a fraction of the run's episodes)."""
        return {}

    def __init__(self, agents: Sequence[str], n_actions: int, config: Any = None,
                 seed: int = 0) -> None:
        self.agents = list(agents)
        self.n_actions = int(n_actions)
        self.config = config
        self._actor: Any = None

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """The actor's weights and its input layout (``learner.state`` of a policy file)."""
        try:
            from amarl_sim.learners.deep.learner import GreedyActor
        except ImportError as exc:
            raise ConfigError("learner", self.name, f"a {self.title} policy needs torch, "
                              f"torchrl and BenchMARL ({exc})",
                              "pip install '.[marl]' (docs/deep_marl.md)") from None

        self._actor = GreedyActor.from_state(self.name, self.config, self.agents,
                                             self.n_actions, dict(state))

    def deciding(self, agent: str, mask: np.ndarray) -> None:
        """Nothing to forget: each robot's decision is its own observation's."""
        if agent not in self.agents:
            raise ValueError(f"unknown agent {agent!r}; agents are {self.agents}")

    def greedy(self, agent: str, state: State, mask: np.ndarray, joint_state: Any = None) -> int:
        """The allowed option (``mask`` over the targets) of highest value for ``state``."""
        if self._actor is None:
            raise RuntimeError(f"{self.name}: no weights loaded (load_state_dict first)")
        return self._actor.greedy(agent, state, np.asarray(mask, dtype=bool))


class Mappo(DeepPolicy):
    """MAPPO: PPO with a centralised critic on the team's state."""

    name = "mappo"
    title = "MAPPO"


class Ippo(DeepPolicy):
    """IPPO: PPO with each robot's own critic on its observation."""

    name = "ippo"
    title = "IPPO"


class Qmix(DeepPolicy):
    """QMIX: per-robot Q-networks mixed monotonically on the team's state."""

    name = "qmix"
    title = "QMIX"


#: Each deep player with its config class, in the order the registry lists them.
DEEP_PLAYERS: tuple[tuple[type[Any], type[DeepPolicy]], ...] = (
    (DeepPpoConfig, Mappo),
    (DeepPpoConfig, Ippo),
    (DeepQmixConfig, Qmix),
)

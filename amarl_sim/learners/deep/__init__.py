"""Deep multi-agent learners: BenchMARL's MAPPO, IPPO and QMIX over the patrol mission.

Registered in :data:`amarl_sim.learners.LEARNERS` beside the tabular learners (``deep=True``,
the ``[marl]`` extra), each a frozen config dataclass (:mod:`.config`) and the greedy player
of its trained actor (:mod:`.player`). Nothing imported here imports torch: the ``[marl]``
extra (torch's CPU build, torchrl, tensordict, BenchMARL) is needed only when a deep learner
trains (:mod:`.learner`, :mod:`.task`, driven by ``amarl_sim.experiments.train_deep``) or
plays (:meth:`DeepPolicy.load_state_dict`).

How they learn, what they observe and what the mask does to them: ``docs/deep_marl.md``.
"""

from __future__ import annotations

from amarl_sim.learners.deep.config import MARL_EXTRA, MARL_MODULES, DeepPpoConfig, DeepQmixConfig
from amarl_sim.learners.deep.player import DEEP_PLAYERS, DeepPolicy, Ippo, Mappo, Qmix

__all__ = ["DEEP_PLAYERS", "MARL_EXTRA", "MARL_MODULES", "DeepPolicy", "DeepPpoConfig",
           "DeepQmixConfig", "Ippo", "Mappo", "Qmix"]

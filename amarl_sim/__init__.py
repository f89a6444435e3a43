"""amarl_sim: Assured Multi-Agent Reinforcement Learning on a physics-based plant simulator.

The Python API (see the README's "Use from Python")::

    from amarl_sim import PatrolEnv, load_plant, rollout, synthesise, train

Names are imported on first use, so that ``import amarl_sim`` (and the command line's quick
commands) do not load pybullet, Storm or PettingZoo before they are needed.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

#: Public name -> the module that defines it.
_EXPORTS = {
    "load_plant": "amarl_sim.plant",
    "Plant": "amarl_sim.plant",
    "PatrolEnv": "amarl_sim.env",
    "rollout": "amarl_sim.experiments.rollout",
    "synthesise": "amarl_sim.api",
    "train": "amarl_sim.api",
    "TrainConfig": "amarl_sim.experiments.train",
    "TrainResult": "amarl_sim.experiments.train",
    "SynthesisResult": "amarl_sim.synthesis.result",
    "ConfigError": "amarl_sim.util.errors",
    "InfeasibleError": "amarl_sim.synthesis.allocation",
}

__all__ = [
    "ConfigError",
    "InfeasibleError",
    "PatrolEnv",
    "Plant",
    "SynthesisResult",
    "TrainConfig",
    "TrainResult",
    "__version__",
    "load_plant",
    "rollout",
    "synthesise",
    "train",
]

if TYPE_CHECKING:
    from amarl_sim.api import synthesise, train
    from amarl_sim.env import PatrolEnv
    from amarl_sim.experiments.rollout import rollout
    from amarl_sim.experiments.train import TrainConfig, TrainResult
    from amarl_sim.plant import Plant, load_plant
    from amarl_sim.synthesis.allocation import InfeasibleError
    from amarl_sim.synthesis.result import SynthesisResult
    from amarl_sim.util.errors import ConfigError


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'amarl_sim' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # once imported, a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))

"""Tabular multi-agent learners over options, found by name in :data:`LEARNERS`.

Each entry pairs a frozen config dataclass with the learner it configures::

    learner = make_learner("iql", agents=["r0", "r1"], n_actions=6, seed=3)
    action = learner.act("r0", state, mask)
    learner.observe("r0", state, action, reward, next_state, next_mask, done, duration)

The update rules and how asynchronous option decisions are handled: ``docs/learners.md``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import fields
from enum import StrEnum
from typing import Any

from amarl_sim.learners.base import (
    Learner,
    QTable,
    State,
    as_mask,
    decode_state,
    encode_state,
    linear_epsilon,
    masked_argmax,
    smdp_discount,
)
from amarl_sim.learners.iql import Iql, IqlConfig
from amarl_sim.learners.team_q import TeamQ, TeamQConfig
from amarl_sim.learners.wolf_phc import WolfPhc, WolfPhcConfig
from amarl_sim.util.errors import ConfigError


class LearnerName(StrEnum):
    """Names of the registered learners (parsed straight from the CLI or YAML)."""

    IQL = "iql"
    TEAM_Q = "team_q"
    WOLF_PHC = "wolf_phc"


#: Learner name -> (config class, learner class).
LEARNERS: dict[str, tuple[type[Any], type[Learner]]] = {
    LearnerName.IQL.value: (IqlConfig, Iql),
    LearnerName.TEAM_Q.value: (TeamQConfig, TeamQ),
    LearnerName.WOLF_PHC.value: (WolfPhcConfig, WolfPhc),
}


def learner_title(name: str) -> str:
    """A learner's title in reports and figures; the name itself for one not registered."""
    entry = LEARNERS.get(str(name))
    return (entry[1].title or entry[1].name) if entry else str(name)


def learner_order(name: str) -> int:
    """Sort key: registered learners in registry order, any other after them."""
    names = list(LEARNERS)
    return names.index(name) if name in names else len(names)


def make_learner(
    name: str,
    agents: Sequence[str],
    n_actions: int,
    config: Any = None,
    seed: int = 0,
) -> Learner:
    """Build the learner registered as ``name``.

    Args:
        name: a key of :data:`LEARNERS` (or a :class:`LearnerName`).
        agents: string ids of the agents.
        n_actions: number of options per agent.
        config: that learner's config instance, a mapping of its fields (e.g. from YAML), or
            None for the defaults.
        seed: seed of the learner's random generator.

    Raises:
        ValueError: unknown name (the message lists the valid ones), a config of the wrong
            class, or unknown/invalid config fields.
    """
    key = str(name)
    if key not in LEARNERS:
        raise ValueError(
            f"unknown learner {key!r}; valid learners are: {', '.join(sorted(LEARNERS))}"
        )
    config_class, learner_class = LEARNERS[key]
    if config is None:
        config = config_class()
    elif isinstance(config, Mapping):
        known = {f.name for f in fields(config_class)}
        unknown = sorted(set(config) - known)
        if unknown:
            raise ConfigError(
                config_class.__name__,
                ", ".join(unknown),
                "unknown field(s)",
                f"use only {', '.join(sorted(known))}",
            )
        config = config_class(**config)
    elif not isinstance(config, config_class):
        raise ValueError(
            f"learner {key!r} takes a {config_class.__name__}, got {type(config).__name__}"
        )
    return learner_class(agents, n_actions, config=config, seed=seed)


__all__ = [
    "LEARNERS",
    "Iql",
    "IqlConfig",
    "Learner",
    "LearnerName",
    "QTable",
    "State",
    "TeamQ",
    "TeamQConfig",
    "WolfPhc",
    "WolfPhcConfig",
    "as_mask",
    "decode_state",
    "encode_state",
    "linear_epsilon",
    "learner_order",
    "learner_title",
    "make_learner",
    "masked_argmax",
    "smdp_discount",
]

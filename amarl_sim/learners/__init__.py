"""Multi-agent learners over options, found by name in :data:`LEARNERS`: the tabular ones
(IQL, Team-Q, WoLF-PHC) and the deep ones (BenchMARL's MAPPO, IPPO and QMIX, the ``[marl]``
extra: :mod:`amarl_sim.learners.deep`).

Each entry (:class:`LearnerEntry`) pairs a frozen config dataclass with the learner it
configures, and carries what the rest of the package reads of it: its title in reports, its
settings for the patrol mission, whether it is a network trained by the deep loop, and the
optional modules it needs. Nothing else names a learner: the command line's choices, the runs,
the policy files and the reports read this registry. A learner of one's own is one module and
one call of :func:`register_learner` (its config, its ``Learner`` subclass)::

    learner = make_learner("iql", agents=["r0", "r1"], n_actions=6, seed=3)
    action = learner.act("r0", state, mask)
    learner.observe("r0", state, action, reward, next_state, next_mask, done, duration)

The update rules and how asynchronous option decisions are handled: ``docs/learners.md``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, fields
from enum import StrEnum
from importlib.util import find_spec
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
from amarl_sim.learners.deep.config import MARL_EXTRA, MARL_MODULES
from amarl_sim.learners.deep.player import DEEP_PLAYERS, DeepPolicy
from amarl_sim.learners.iql import Iql, IqlConfig
from amarl_sim.learners.team_q import TeamQ, TeamQConfig
from amarl_sim.learners.wolf_phc import WolfPhc, WolfPhcConfig
from amarl_sim.util.errors import ConfigError


class LearnerName(StrEnum):
    """Names of the learners this package brings (``register_learner`` adds others)."""

    IQL = "iql"
    TEAM_Q = "team_q"
    WOLF_PHC = "wolf_phc"
    MAPPO = "mappo"
    IPPO = "ippo"
    QMIX = "qmix"


@dataclass(frozen=True)
class LearnerEntry:
    """One learner of the registry: what it is called, how it is configured and made, how
    reports name it, its settings for the patrol mission, how it trains and what it needs.

    Args:
        name: the registry key, the ``--learner`` choice and the runs' ``learner`` field; the
            learner class's ``name`` (its ``state_dict`` carries it).
        config_class: its frozen config dataclass.
        learner_class: the :class:`Learner` subclass it configures; for a deep entry the
            :class:`~amarl_sim.learners.deep.DeepPolicy` that plays its saved actor.
        title: how reports and figures name it.
        mission_defaults: the run's episodes -> config fields for the patrol mission
            (``amarl train`` lays the run's ``learner_config`` over them).
        deep: a network, trained on whole episodes by ``amarl_sim.experiments.train_deep``
            (TorchRL and BenchMARL) instead of option by option through ``act``/``observe``.
        extra: the optional dependencies it needs, as the package's extra (``marl``), or None.
        requires: the modules of that extra; without them it is refused by name
            (:meth:`require_installed`) before any work.
        trainer: for a deep entry, what trains a run in place of BenchMARL's loop
            (``amarl_sim.experiments.train_deep.train_deep``), for a learner that brings its
            own network or library: ``trainer(cfg, out, plant, env, runtime_from)``, with the
            arguments and duties of ``train_deep`` (``learner_config.json``; the records
            through ``run_records.EpisodeRecords``; ``checkpoint.json`` after each episode,
            with ``episodes_done``, ``observation_version`` and the loop's own ``learner``
            entry; ``learner_state.json``, which :attr:`learner_class` loads to play; the
            runtime returned); None: BenchMARL's.
    """

    name: str
    config_class: type[Any]
    learner_class: type[Learner] | type[DeepPolicy]
    title: str
    mission_defaults: Callable[[int], dict[str, Any]]
    deep: bool = False
    extra: str | None = None
    requires: tuple[str, ...] = ()
    trainer: Callable[..., Any] | None = None

    def missing_modules(self) -> list[str]:
        """The modules of :attr:`requires` not installed (found without importing them)."""
        return [m for m in self.requires if find_spec(m) is None]

    def require_installed(self, source: str) -> None:
        """Refuse, naming the extra, a learner whose optional modules are not installed.

        Args:
            source: where the learner was asked for (``train``, a policy file), for the error.

        Raises:
            ConfigError: some module of :attr:`requires` is missing.
        """
        missing = self.missing_modules()
        if missing:
            raise ConfigError(source, "learner", f"{self.name} ({self.title}) needs the "
                              f"[{self.extra}] extra (not installed: {', '.join(missing)})",
                              f"pip install '.[{self.extra}]' (README: Deep MARL)")


#: Learner name -> its entry, in the order reports list them.
LEARNERS: dict[str, LearnerEntry] = {}


def register_learner(
    config_class: type[Any],
    learner_class: type[Learner],
    *,
    title: str | None = None,
    mission_defaults: Callable[[int], dict[str, Any]] | None = None,
    deep: bool = False,
    extra: str | None = None,
    requires: Sequence[str] = (),
    trainer: Callable[..., Any] | None = None,
) -> LearnerEntry:
    """Add a learner to :data:`LEARNERS` under its class's ``name``; returns its entry.

    After this call ``amarl train --learner NAME``, ``reproduce``'s ``learners``, the policy
    files and the reports take it. A grid on a process pool (``--workers`` above 1) runs in
    fresh processes: there the learner is registered again from its entry (its classes are
    pickled by reference, so their module must be importable in the workers).

    Args:
        config_class: a frozen dataclass whose defaults make a valid config.
        learner_class: the :class:`Learner` subclass; its ``name`` is the registry key and its
            ``title`` (else the name) the title.
        title: in place of the class's title.
        mission_defaults: in place of the class's ``mission_defaults`` (a classmethod of the
            run's episodes).
        deep: trained by ``amarl_sim.experiments.train_deep`` (see :class:`LearnerEntry`).
        extra: the package's extra that brings its optional modules.
        requires: those modules (checked by name, never imported here).
        trainer: a deep learner's own training loop (see :class:`LearnerEntry`); a
            module-level function, so that a pool's workers can pickle it by reference.

    Raises:
        ValueError: no name, a name registered already for another class, a config class
            that is not a dataclass, required modules with no extra to name, or a trainer for
            a learner that is not deep.
    """
    name = learner_class.name
    if not isinstance(name, str) or not name.strip() or "," in name or "__" in name:
        raise ValueError(
            f"{learner_class.__name__}.name must be a name without commas or '__' (run folders "
            f"are named <world>__<method>__<learner>__seed<k>), got {name!r}"
        )
    known = LEARNERS.get(name)
    if known is not None and known.learner_class is not learner_class:
        raise ValueError(
            f"learner {name!r} is registered already ({known.learner_class.__qualname__}); "
            "give yours another name"
        )
    if not hasattr(config_class, "__dataclass_fields__"):
        raise ValueError(f"{config_class.__name__} must be a dataclass (its fields are the "
                         "learner's settings)")
    if requires and not extra:
        raise ValueError(f"{learner_class.__name__}: name the extra that brings "
                         f"{', '.join(requires)} (extra=...)")
    if trainer is not None and not deep:
        raise ValueError(f"{learner_class.__name__}: a trainer replaces a deep learner's loop; "
                         "a table learns through act and observe (deep=True, or no trainer)")
    entry = LearnerEntry(name, config_class, learner_class,
                         title or learner_class.title or name,
                         mission_defaults or learner_class.mission_defaults,
                         deep=deep, extra=extra, requires=tuple(requires), trainer=trainer)
    LEARNERS[name] = entry
    return entry


register_learner(IqlConfig, Iql)
register_learner(TeamQConfig, TeamQ)
register_learner(WolfPhcConfig, WolfPhc)
for _config, _player in DEEP_PLAYERS:  # no torch imported: it comes when one trains or plays
    register_learner(_config, _player, deep=True, extra=MARL_EXTRA, requires=MARL_MODULES)


def learner_entry(name: str) -> LearnerEntry:
    """The registry entry of ``name``.

    Raises:
        ValueError: unknown name (the message lists the valid ones).
    """
    entry = LEARNERS.get(str(name))
    if entry is None:
        raise ValueError(f"unknown learner {str(name)!r}; valid learners are: "
                         f"{', '.join(LEARNERS)}")
    return entry


def learner_title(name: str) -> str:
    """A learner's title in reports and figures; the name itself for one not registered."""
    entry = LEARNERS.get(str(name))
    return entry.title if entry else str(name)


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
) -> Learner | DeepPolicy:
    """Build the learner registered as ``name`` (a deep one's: its greedy player, empty until
    its ``load_state_dict``; the deep loop trains its own networks).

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
        ConfigError: the learner's extra is not installed (:meth:`LearnerEntry.require_installed`).
    """
    entry = learner_entry(str(name))
    entry.require_installed("learner")
    config = learner_config(entry.name, config)
    return entry.learner_class(agents, n_actions, config=config, seed=seed)


def learner_config(name: str, config: Any = None) -> Any:
    """The config instance of the learner ``name``: ``config`` itself, one made of a mapping
    of its fields (from YAML or ``learner_config.json``), or the defaults for ``None``.

    Raises:
        ValueError: unknown name, a config of the wrong class, or unknown/invalid fields
            (a :class:`ConfigError` naming the config class and the fields it knows).
    """
    config_class = learner_entry(str(name)).config_class
    if config is None:
        return config_class()
    if isinstance(config, Mapping):
        known = {f.name for f in fields(config_class)}
        unknown = sorted(set(config) - known)
        if unknown:
            raise ConfigError(
                config_class.__name__,
                ", ".join(unknown),
                "unknown field(s)",
                f"use only {', '.join(sorted(known))}",
            )
        return config_class(**config)
    if not isinstance(config, config_class):
        raise ValueError(
            f"learner {str(name)!r} takes a {config_class.__name__}, got {type(config).__name__}"
        )
    return config


__all__ = [
    "LEARNERS",
    "DeepPolicy",
    "Iql",
    "IqlConfig",
    "Learner",
    "LearnerEntry",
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
    "learner_config",
    "learner_entry",
    "learner_order",
    "learner_title",
    "make_learner",
    "masked_argmax",
    "register_learner",
    "smdp_discount",
]

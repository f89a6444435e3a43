"""The deep learners' settings: MAPPO's and IPPO's, and QMIX's (frozen dataclasses, as the
tabular learners' configs), and the modules the ``[marl]`` extra brings. Nothing here imports
torch."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, ClassVar

from amarl_sim.util.errors import ConfigError

#: The ``[marl]`` extra, and the modules a deep learner needs of it (torch's CPU build,
#: torchrl, tensordict, BenchMARL).
MARL_EXTRA = "marl"
MARL_MODULES = ("torch", "torchrl", "tensordict", "benchmarl")


def _settle(cfg: object, positive: tuple[str, ...], fractions: tuple[str, ...]) -> None:
    """A config's ``hidden_sizes`` as a tuple of ints, and its fields checked: each of
    ``positive`` > 0 and each of ``fractions`` in [0, 1] (a ValueError naming the field)."""
    object.__setattr__(cfg, "hidden_sizes", tuple(int(h) for h in cfg.hidden_sizes))
    kind = type(cfg).__name__
    for name in positive:
        value = getattr(cfg, name)
        if not value > 0:
            raise ValueError(f"{kind}.{name} must be > 0, got {value!r}")
    for name in fractions:
        value = getattr(cfg, name)
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"{kind}.{name} must be in [0, 1], got {value!r}")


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
        plants: plants collecting each batch at once, each in a worker process of its own
            (``amarl_sim.learners.deep.plants``); a whole number from 1 to
            ``episodes_per_batch``. 1: the run's own env, one episode after another.
        episode_streams: each episode's exploration draws from a generator seeded with the
            episode's physics seed (``run seed x 100003 + episode``) instead of torch's one
            stream of the run, so that the records do not depend on ``plants`` (1, 2 or 3
            give the same bytes). Unset: on when ``plants`` > 1, off at 1 (today's stream,
            the records of runs made before it existed); true with ``plants`` 1 gives the
            records of any ``plants`` in one process.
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
    plants: int = 1
    episode_streams: bool | None = None

    #: The revision of these defaults: raised whenever a default changes what a run of the
    #: defaults records, so that evidence made with older defaults is known as such
    #: (``benchmarks/deep_marl.py`` names it in its parts' settings from revision 2 on).
    DEFAULTS_REVISION: ClassVar[int] = 1

    def __post_init__(self) -> None:
        _settle(self, ("lr", "time_unit_s", "clip_epsilon", "clip_grad_norm",
                       "episodes_per_batch", "epochs", "minibatch_size"), ("gamma", "lmbda"))
        kind = type(self).__name__
        plants = self.plants
        if (isinstance(plants, bool) or not isinstance(plants, int)
                or not 1 <= plants <= self.episodes_per_batch):
            raise ConfigError(kind, "plants", f"must be a whole number from 1 to "
                              f"episodes_per_batch ({self.episodes_per_batch}), got {plants!r}",
                              "plants collect one batch's episodes at once: at most one "
                              "plant per episode of the batch")
        streams = self.episode_streams
        if streams is None:
            object.__setattr__(self, "episode_streams", plants > 1)
        elif not isinstance(streams, bool):
            raise ConfigError(kind, "episode_streams", f"must be true or false, got {streams!r}")
        elif plants > 1 and not streams:
            raise ConfigError(kind, "episode_streams", f"false with plants {plants}: the "
                              "episodes of a batch run at once, so one stream of draws "
                              "cannot pass from one to the next in order",
                              "leave episode_streams out (plants > 1 sets it), or plants 1")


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
        updates_per_episode: gradient steps after each episode (16: 4 to 8 sampled frames
            per frame collected, a Map B episode being some 125 to 235 frames; with 4, one to
            two, QMIX under the mask alone on Map B completed 135 of its last 150 missions
            against MAPPO's and IPPO's 150: docs/deep_marl.md, "QMIX's replay ratio").
        polyak_tau: soft target update rate.
        epsilon_start: exploration at the first episode (a random allowed action).
        epsilon_end: exploration once decayed.
        epsilon_decay_fraction: fraction of the run's episodes over which it decays linearly.
        clip_grad_norm: gradient norm clip.
        plants: 1 only: QMIX learns after every episode, so the next episode is collected
            under the policy that update made; plants collecting several episodes at once
            would change that (a ConfigError says so).
    """

    hidden_sizes: tuple[int, ...] = (64, 64)
    lr: float = 5e-4
    gamma: float = 0.95
    time_unit_s: float = 10.0
    mixing_embed_dim: int = 32
    buffer_frames: int = 20_000
    batch_size: int = 64
    updates_per_episode: int = 16
    polyak_tau: float = 0.01
    epsilon_start: float = 1.0
    epsilon_end: float = 0.05
    epsilon_decay_fraction: float = 0.6
    clip_grad_norm: float = 5.0
    plants: int = 1

    #: The revision of these defaults (:attr:`DeepPpoConfig.DEFAULTS_REVISION`); 2:
    #: ``updates_per_episode`` 16, was 4.
    DEFAULTS_REVISION: ClassVar[int] = 2

    def __post_init__(self) -> None:
        if self.plants != 1 or isinstance(self.plants, bool):
            raise ConfigError(type(self).__name__, "plants", f"must be 1 for QMIX, got "
                              f"{self.plants!r}: QMIX updates after every episode, and its "
                              "next episode is collected under the policy that update made; "
                              "several plants would collect episodes under an older one",
                              "plants 1 (several plants are for MAPPO and IPPO, which update "
                              "once per batch of episodes)")
        _settle(self, ("lr", "time_unit_s", "mixing_embed_dim", "buffer_frames", "batch_size",
                       "updates_per_episode", "clip_grad_norm"),
                ("gamma", "polyak_tau", "epsilon_start", "epsilon_end", "epsilon_decay_fraction"))


#: The settings a run's ``learner_config.json`` shows only when they differ from these
#: values: the file of a run of the defaults is that of runs made before they existed.
_SHOWN_WHEN_SET = {"plants": 1, "episode_streams": False}


def settings_record(settings: Any) -> dict[str, Any]:
    """A deep learner's resolved settings as ``learner_config.json`` keeps them: every field,
    but ``plants`` and ``episode_streams`` at 1 and off (so that a run of the defaults writes
    the bytes it wrote before they existed; reading the file back gives the same config)."""
    record = asdict(settings)
    for name, default in _SHOWN_WHEN_SET.items():
        if name in record and record[name] == default:
            del record[name]
    return record

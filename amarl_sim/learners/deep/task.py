"""The patrol mission as a BenchMARL task: ``PatrolEnv`` through TorchRL's ``PettingZooWrapper``.

Needs the ``[marl]`` extra (torch's CPU build, torchrl, tensordict, BenchMARL). The env is
``PatrolEnv`` itself: its action mask (AMARL's allocation and, with ``amarl-shield``, the
shield) lives in the env, and the wrapper carries it as ``(robot, action_mask)``, which the
task hands to BenchMARL as its ``action_mask_spec`` (without one BenchMARL's algorithms sample
every action, silently). One group, ``robot``, one ``Discrete(K + 2)`` action per robot (the
depot, ``p1``..``pK``, the no-op).

What the networks read:

- ``(robot, observation, observation)``: the env's discrete observation (visits of every point,
  the robot's location, its battery band, its type), one-hot (TorchRL's ``MultiOneHot``). Every
  actor (MAPPO's, IPPO's, QMIX's agent network) and IPPO's independent critic read this alone,
  so that a saved policy decides from the observation the env gives any learner.
- ``state``: the team's, for MAPPO's centralised critic and QMIX's mixer, which are used in
  training only: the visits one-hot, then per robot its location one-hot, its battery % / 100,
  its risk so far / the map's bound and its type one-hot, then the mission's time / its limit.
  The numbers a band or a count hides (how much battery, how much of the bound is spent, how
  late it is) are what a value of the team's state depends on.

Agents never drop out before the episode ends: ``PatrolEnv`` keeps every robot in ``agents``
(a busy or retired one has the no-op alone) until the step that ends the mission, when all
leave at once. torchrl 0.11's wrapper fills a departed agent's mask with ones instead of its
last mask (fixed in torchrl 0.13); that mask is then only the final step's, from which no action
is taken (tests/test_deep_marl.py checks both).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import torch
from benchmarl.environments.common import TaskClass
from tensordict import TensorDictBase
from torchrl.data import Composite, MultiOneHot, Unbounded
from torchrl.envs import EnvBase, PettingZooWrapper

from amarl_sim.env import PatrolEnv

#: The one agent group: every robot (TorchRL groups ``robot_<k>`` by the name's prefix).
GROUP = "robot"


def state_size(env: PatrolEnv) -> int:
    """Length of the team state (:class:`PatrolTorchEnv`'s ``state``)."""
    k, n = len(env.points), len(env.possible_agents)
    return k * (env.visits_needed + 1) + n * (k + 1 + 2 + len(env.robot_types)) + 1


def team_state(env: PatrolEnv) -> torch.Tensor:
    """The team state of ``env``'s mission now (float32; see the module docstring)."""
    k, v = len(env.points), env.visits_needed
    mission = env.world.mission
    out = torch.zeros(state_size(env), dtype=torch.float32)
    for i, p in enumerate(env.points):
        out[i * (v + 1) + min(env.visits[p], v)] = 1.0
    at = k * (v + 1)
    per_robot = k + 1 + 2 + len(env.robot_types)
    for rid in env.possible_agents:
        r = env.ms.robots[rid]
        out[at + env.targets.index(r.location)] = 1.0
        out[at + k + 1] = r.battery.left_pct / 100.0
        out[at + k + 2] = r.dose.risk / mission.max_risk
        out[at + k + 3 + env._type_index[rid]] = 1.0
        at += per_robot
    out[at] = env.ms.time_s / mission.mission_time_limit_s
    return out


class PatrolTorchEnv(PettingZooWrapper):
    """TorchRL's ``PettingZooWrapper`` over a :class:`PatrolEnv`, with the mask
    (``use_mask=True``) and the team state above as ``state``.

    ``reset(seed=s, options=...)`` passes both to ``PatrolEnv.reset``: episode ``e`` of a run
    is reset with its physics seed, as the tabular learners' episodes are.
    """

    def __init__(self, env: PatrolEnv, **kwargs: Any) -> None:
        with warnings.catch_warnings():  # TorchRL names the PettingZoo it was tested with
            warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")
            super().__init__(env, use_mask=True, return_state=True, categorical_actions=True,
                             **kwargs)

    @property
    def patrol(self) -> PatrolEnv:
        """The wrapped env (its episode report, its masks)."""
        return self._env

    def _init_env(self) -> None:
        super()._init_env()
        # The one-hot observation as float32, what a network reads (TorchRL makes it int64).
        obs = self.observation_spec[GROUP, "observation", "observation"]
        self.observation_spec[GROUP, "observation", "observation"] = MultiOneHot(
            nvec=list(self._env.observation_space(self._env.possible_agents[0])["observation"].nvec),
            shape=obs.shape, dtype=torch.float32, device=self.device)
        # The team state above in place of the env's MultiDiscrete one; the zero outputs the
        # wrapper caches are made from the specs, so they are made again.
        self.observation_spec["state"] = Unbounded(shape=(state_size(self._env),),
                                                   dtype=torch.float32, device=self.device)
        self.cached_reset_output_zero = self.observation_spec.zero()
        self.cached_reset_output_zero.update(self.output_spec["full_done_spec"].zero())
        self.cached_step_output_zero = self.observation_spec.zero()
        self.cached_step_output_zero.update(self.output_spec["full_reward_spec"].zero())
        self.cached_step_output_zero.update(self.output_spec["full_done_spec"].zero())

    @property
    def agents(self) -> list[str]:
        """The env's agents, read as the wrapper reads them at every step and reset: without
        this, the look-up falls to ``EnvBase.__getattr__``, which lists the wrapper's
        attributes twice (``__dir__``) to find it missing, about 0.3 ms a call."""
        return self._env.agents

    def state(self) -> torch.Tensor:
        return team_state(self._env)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = super()._step(tensordict)
        if not self._env.agents:
            # The mission ended and every robot left at once: torchrl < 0.13 shows all-ones
            # masks for agents that left; the env's own last masks are the no-op alone.
            mask = out.get((GROUP, "action_mask"))
            mask.zero_()
            mask[..., self._env.noop_action] = True
        return out


@dataclass(frozen=True)
class PatrolEnvFactory:
    """Makes the :class:`PatrolEnv` of a task (picklable, as BenchMARL pickles its tasks).

    Args:
        plant: world, fleet and option paths.
        allocation: AMARL's share of the visits per robot; ``None`` for RL.
        shield: the runtime shield (``amarl-shield``), or ``None``.
        noise: the noisy plant or the deterministic one.
    """

    plant: Any
    allocation: Mapping[str, Any] | None = None
    shield: Any = None
    noise: bool = True

    def __call__(self) -> PatrolEnv:
        return PatrolEnv(self.plant, allocation=self.allocation, shield=self.shield,
                         noise=self.noise)


class PatrolTask(TaskClass):
    """BenchMARL's task of the patrol mission: ``config["make_env"]`` (a
    :class:`PatrolEnvFactory`) builds the :class:`PatrolEnv`, with its allocation and shield."""

    def get_env_fun(self, num_envs: int, continuous_actions: bool, seed: int | None,
                    device: Any) -> Callable[[], EnvBase]:
        make_env = self.config["make_env"]
        return lambda: PatrolTorchEnv(make_env(), device=device)

    def supports_continuous_actions(self) -> bool:
        return False

    def supports_discrete_actions(self) -> bool:
        return True

    def has_render(self, env: EnvBase) -> bool:
        return False

    def max_steps(self, env: EnvBase) -> int:
        # A step ends at least one option or waits NOOP_WAIT_S: the mission's limit bounds them.
        return int(env.patrol.world.mission.mission_time_limit_s) * 2

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        return env.group_map

    def _only(self, env: EnvBase, keep: str) -> Composite:
        spec = env.observation_spec.clone()
        for group in self.group_map(env):
            for key in list(spec[group].keys()):
                if key != keep:
                    del spec[group][key]
        del spec["state"]
        return spec

    def observation_spec(self, env: EnvBase) -> Composite:
        return self._only(env, "observation")

    def action_mask_spec(self, env: EnvBase) -> Composite:
        return self._only(env, "action_mask")

    def info_spec(self, env: EnvBase) -> Composite:
        return self._only(env, "info")

    def state_spec(self, env: EnvBase) -> Composite:
        return Composite({"state": env.observation_spec["state"].clone()})

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec

    @staticmethod
    def env_name() -> str:
        return "amarl_patrol"

"""BenchMARL's MAPPO, IPPO and QMIX, driven one patrol episode at a time.

BenchMARL's algorithm classes build the networks, the masked policies and the losses
(``Mappo``/``Ippo``: a ``ProbabilisticActor`` over a ``MaskedCategorical`` and ``ClipPPOLoss``
with GAE; ``Qmix``: per-agent Q-networks, ``QValueModule``'s masked argmax, an
``EGreedyModule`` that explores within the mask, ``QMixer`` and ``QMixerLoss``). BenchMARL's
``Experiment`` is not used: it collects a fixed number of frames per batch across episode
boundaries, checkpoints by frames and seeds its envs once, while a run here must record each
episode as the tabular runs do (its own physics seed, its battery minimum), checkpoint at
episode boundaries and resume to the same records. So :class:`DeepLearner` gives each
algorithm what it reads off an experiment (:class:`_Host`) and runs the experiment's training
step itself (``process_batch``, minibatches, one Adam per loss, gradient clipping, the target
update), on whole episodes.
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from benchmarl.algorithms import IppoConfig, MappoConfig, QmixConfig
from benchmarl.experiment import ExperimentConfig
from benchmarl.models.mlp import MlpConfig
from tensordict import TensorDict, TensorDictBase
from torchrl.data import (
    Categorical,
    Composite,
    LazyTensorStorage,
    MultiOneHot,
    RandomSampler,
    TensorDictReplayBuffer,
    Unbounded,
)
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp
from torchrl.modules import EGreedyModule

from amarl_sim.learners.base import linear_epsilon
from amarl_sim.learners.deep.config import DeepPpoConfig, DeepQmixConfig
from amarl_sim.learners.deep.task import GROUP, PatrolTorchEnv

#: A warning TorchRL's losses and its masked categorical raise (a torch loss function called
#: with arguments torch deprecates), silenced where the losses are built and called and where
#: the policy samples.
_DEPRECATED = "size_average and reduce args will be deprecated"


def configure_torch(seed: int) -> None:
    """One thread (the cores are shared), deterministic algorithms, the global generator
    seeded: the same seed gives the same weights and draws."""
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    torch.manual_seed(seed)


def patrol_specs(nvec: Sequence[int], n_targets: int, n_agents: int,
                 state_dim: int) -> dict[str, Composite]:
    """The specs BenchMARL's algorithms read, as :class:`~amarl_sim.learners.deep.task.PatrolTask`
    gives them for a plant of this size (tested equal), so that a saved actor is rebuilt
    without an env.

    Args:
        nvec: the observation's ``MultiDiscrete`` sizes.
        n_targets: the depot and the points (the action space adds the no-op).
        n_agents: robots.
        state_dim: the team state's length.
    """
    n, actions = n_agents, n_targets + 1
    one_hot = MultiOneHot(nvec=list(nvec), shape=(n, int(sum(nvec))), dtype=torch.float32)
    return {
        "observation": Composite({GROUP: Composite(
            {"observation": Composite({"observation": one_hot}, shape=(n,))}, shape=(n,))}),
        "action": Composite({GROUP: Composite(
            {"action": Categorical(n=actions, shape=(n,), dtype=torch.int64)}, shape=(n,))}),
        "action_mask": Composite({GROUP: Composite(
            {"action_mask": Categorical(n=2, shape=(n, actions), dtype=torch.bool)},
            shape=(n,))}),
        "state": Composite({"state": Unbounded(shape=(state_dim,), dtype=torch.float32)}),
    }


class _Host:
    """What BenchMARL's ``Algorithm`` reads off its ``Experiment``: the settings, the models,
    the group and the specs (with the action mask's)."""

    def __init__(self, name: str, settings: Any, specs: dict[str, Composite],
                 agents: Sequence[str]) -> None:
        config = ExperimentConfig.get_from_yaml()
        config.train_device = config.sampling_device = config.buffer_device = "cpu"
        config.share_policy_params = True
        config.prefer_continuous_actions = False
        config.gamma = settings.gamma
        config.lr = settings.lr
        config.clip_grad_norm = True
        config.clip_grad_val = settings.clip_grad_norm
        config.soft_target_update = True
        config.polyak_tau = getattr(settings, "polyak_tau", config.polyak_tau)
        config.loggers = []
        self.config = config
        self.model_config = MlpConfig(num_cells=list(settings.hidden_sizes),
                                      layer_class=torch.nn.Linear,
                                      activation_class=torch.nn.Tanh)
        self.critic_model_config = copy.deepcopy(self.model_config)
        self.critic_model_config.is_critic = True
        if isinstance(settings, DeepPpoConfig):
            config_class = MappoConfig if name == "mappo" else IppoConfig
            self.algorithm_config = config_class(
                share_param_critic=True, clip_epsilon=settings.clip_epsilon,
                entropy_coef=settings.entropy_coef, critic_coef=settings.critic_coef,
                loss_critic_type="l2", lmbda=settings.lmbda, scale_mapping="biased_softplus_1.0",
                use_tanh_normal=True, minibatch_advantage=False)
        else:
            self.algorithm_config = QmixConfig(mixing_embed_dim=settings.mixing_embed_dim,
                                               delay_value=True, loss_function="l2")
        self.on_policy = self.algorithm_config.on_policy()
        self.group_map = {GROUP: list(agents)}
        self.observation_spec = specs["observation"]
        self.action_spec = specs["action"]
        self.action_mask_spec = specs["action_mask"]
        self.state_spec = specs["state"]
        self.folder_name = None


def _masked_action_check(td: TensorDictBase, who: str) -> None:
    """Every robot's action is one its mask allows (raises otherwise)."""
    action = td.get((GROUP, "action"))
    mask = td.get((GROUP, "action_mask"))
    allowed = mask.gather(-1, action.unsqueeze(-1)).squeeze(-1)
    if not bool(allowed.all()):
        raise RuntimeError(f"{who} chose masked actions {action.tolist()} under masks "
                           f"{mask.int().tolist()}")


class _QmixStep:
    """QMIX's gradient step computed as TorchRL's ``QMixerLoss`` (its TD(0) target from the
    target networks, the masked max, ``QMixer``'s mixing, the L2 loss) and ``SoftUpdate``
    compute it, on the same parameter tensors and with the same tensor operations in the same
    order, but without the tensordicts between them (the copies, the parameter swaps into
    each module, the nested look-ups): the loss, the gradients and the weights are those of
    TorchRL's path bit for bit (tests/test_deep_marl.py steps both side by side), at about a
    third of its time. The minibatch is drawn as the replay memory's ``RandomSampler`` draws
    it (one ``torch.randint`` over the frames stored) and read from its storage's tensors.

    Args:
        loss: BenchMARL's ``QMixerLoss`` (its parameters, target parameters and mixer).
        eps: ``SoftUpdate``'s decay (the target moves by ``1 - eps`` a step).
    """

    #: The replay memory's fields the step reads (the storage's keys).
    FIELDS = {
        "obs": (GROUP, "observation", "observation"),
        "action": (GROUP, "action"),
        "state": ("state",),
        "next_obs": ("next", GROUP, "observation", "observation"),
        "next_mask": ("next", GROUP, "action_mask"),
        "next_state": ("next", "state"),
        "reward": ("next", "reward"),
        "terminated": ("next", "terminated"),
        "steps": ("steps_to_next_obs",),
    }

    def __init__(self, loss: Any, eps: float) -> None:
        self.weight = 1 - eps
        net = loss.local_value_network[0].mlp._empty_net
        kinds = [type(m) for m in net]
        expected = [torch.nn.Linear, torch.nn.Tanh] * (len(net) // 2) + [torch.nn.Linear]
        if kinds != expected:
            raise TypeError(f"QMIX's agent network is {kinds}, the fast step knows "
                            f"{expected} only")
        self.layers = [str(i) for i in range(0, len(net), 2)]
        mixer = loss.mixer_network.module
        self.n_agents, self.embed_dim, self.state_dim = (mixer.n_agents, mixer.embed_dim,
                                                         mixer.state_dim)
        self.gamma = loss.value_estimator.gamma
        if loss.value_estimator.average_rewards:
            raise ValueError("the fast QMIX step does not standardise rewards")
        self.online = self._weights(loss.local_value_network_params,
                                    loss.mixer_network_params)
        self.target = self._weights(loss.target_local_value_network_params,
                                    loss.target_mixer_network_params)
        self.pairs = list(zip(self._leaves(self.target), self._leaves(self.online), strict=True))

    def _weights(self, agent: TensorDictBase, mixer: TensorDictBase) -> dict[str, Any]:
        mlp = agent["module", "0", "mlp", "params"]
        mix = mixer["module"]
        return {
            "mlp": [(mlp[i, "weight"], mlp[i, "bias"]) for i in self.layers],
            **{name: (mix[name, "weight"], mix[name, "bias"])
               for name in ("hyper_w_1", "hyper_w_final", "hyper_b_1")},
            "V": [(mix["V", i, "weight"], mix["V", i, "bias"]) for i in ("0", "2")],
        }

    @staticmethod
    def _leaves(weights: dict[str, Any]) -> list[torch.Tensor]:
        out: list[torch.Tensor] = []
        for value in weights.values():
            for pair in (value if isinstance(value, list) else [value]):
                out.extend(pair)
        return out

    @staticmethod
    def _mlp(x: torch.Tensor, layers: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        """TorchRL's ``MLP`` (``Linear``, ``Tanh``, ..., ``Linear``), shared by the agents."""
        for k, (w, b) in enumerate(layers):
            x = torch.nn.functional.linear(x, w, b)
            if k < len(layers) - 1:
                x = torch.tanh(x)
        return x

    def _mix(self, chosen: torch.Tensor, state: torch.Tensor,
             weights: dict[str, Any]) -> torch.Tensor:
        """``QMixer.mix``: [B, agents, 1] local values and [B, state] to [B, 1]."""
        linear = torch.nn.functional.linear
        bs = chosen.shape[:-2]
        state = state.view(-1, self.state_dim)
        chosen = chosen.view(-1, 1, self.n_agents)
        w1 = torch.abs(linear(state, *weights["hyper_w_1"]))
        b1 = linear(state, *weights["hyper_b_1"])
        w1 = w1.view(-1, self.n_agents, self.embed_dim)
        b1 = b1.view(-1, 1, self.embed_dim)
        hidden = torch.nn.functional.elu(torch.bmm(chosen, w1) + b1)
        w_final = torch.abs(linear(state, *weights["hyper_w_final"]))
        w_final = w_final.view(-1, self.embed_dim, 1)
        (v0w, v0b), (v2w, v2b) = weights["V"]
        v = linear(torch.nn.functional.relu(linear(state, v0w, v0b)), v2w, v2b).view(-1, 1, 1)
        return (torch.bmm(hidden, w_final) + v).view(*bs, 1)

    def loss(self, storage: TensorDictBase, batch_size: int) -> torch.Tensor:
        """One minibatch's loss (with its graph), drawn from the first ``len(storage)`` frames
        of the replay memory's storage."""
        index = torch.randint(0, len(storage), (batch_size,))
        data = storage._storage
        f = {name: data.get(key)[index] for name, key in self.FIELDS.items()}
        q = self._mlp(f["obs"], self.online["mlp"])
        local = torch.gather(q, -1, index=f["action"].unsqueeze(-1))
        predicted = self._mix(local, f["state"], self.online).squeeze(-1)
        with torch.no_grad():
            q_next = self._mlp(f["next_obs"], self.target["mlp"])
            q_next = torch.where(f["next_mask"], q_next, torch.finfo(q_next.dtype).min)
            chosen = q_next.gather(-1, torch.argmax(q_next, dim=-1).unsqueeze(-1))
            next_value = self._mix(chosen, f["next_state"], self.target)
            reward = f["reward"]
            gamma = self.gamma ** f["steps"].view_as(reward)
            not_terminated = (~f["terminated"]).int()
            target = (reward + gamma * not_terminated * next_value).squeeze(-1)
        return torch.nn.functional.mse_loss(predicted, target, reduction="none").mean()

    def update_target(self) -> None:
        """``SoftUpdate.step``: every target weight moves ``1 - eps`` of the way to its own."""
        for target, online in self.pairs:
            target.data.lerp_(online.data, self.weight)


class DeepLearner:
    """One deep learner being trained: BenchMARL's algorithm, its optimisers and what it has
    collected (the on-policy episodes since the last update, or QMIX's replay memory).

    Args:
        name: ``mappo``, ``ippo`` or ``qmix``.
        settings: its config (:class:`DeepPpoConfig` or :class:`DeepQmixConfig`).
        specs: :func:`patrol_specs` of the plant.
        agents: the robot ids.
        episodes: the run's length (QMIX's exploration decays over a fraction of it).
    """

    def __init__(self, name: str, settings: Any, specs: dict[str, Composite],
                 agents: Sequence[str], episodes: int) -> None:
        self.name = name
        self.settings = settings
        self.episodes = episodes
        host = _Host(name, settings, specs, agents)
        self.algorithm = host.algorithm_config.get_algorithm(experiment=host)
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=_DEPRECATED)
            self.loss, self.target_updater = self.algorithm.get_loss_and_updater(GROUP)
        self.on_policy = host.on_policy
        self.policy = self.algorithm.get_policy_for_collection()
        self.actor = self.algorithm.get_policy_for_loss(GROUP)
        #: QMIX's epsilon-greedy layer (a random allowed action), None for MAPPO and IPPO.
        self._explore = next((m for m in self.policy.modules() if isinstance(m, EGreedyModule)),
                             None)
        if self.on_policy:  # GAE reads the per-agent step lengths, QMIX's TD(0) the team's
            self.loss.value_estimator.set_keys(steps_to_next_obs=(GROUP, "steps_to_next_obs"))
        self.optimizers = {
            key: torch.optim.Adam(params, lr=settings.lr, eps=1e-6)
            for key, params in self.algorithm.get_parameters(GROUP).items()
        }
        self.pending: list[TensorDictBase] = []
        self.buffer = None
        if not self.on_policy:
            self.buffer = TensorDictReplayBuffer(
                storage=LazyTensorStorage(settings.buffer_frames), sampler=RandomSampler(),
                batch_size=settings.batch_size)
        #: QMIX: the processed frames of each episode put into the replay memory, in order
        #: (what rebuilds it; a checkpoint keeps them out of the learner's own state).
        self.memory: list[TensorDictBase] = []
        #: Resumed from a checkpoint that held the whole memory: it goes on so to its end.
        self._whole_buffer = False
        self.updates = 0
        #: QMIX's gradient step without TorchRL's tensordict overhead (:class:`_QmixStep`,
        #: the same numbers); False: TorchRL's ``QMixerLoss`` and ``SoftUpdate`` themselves.
        self.fast_qmix = True
        self._qmix: _QmixStep | None = None

    # -- acting -----------------------------------------------------------------------------

    def begin_episode(self, episode: int) -> None:
        """QMIX's exploration for this episode (linear decay over episodes, as the tabular
        Q-learners')."""
        if isinstance(self.settings, DeepQmixConfig):
            s = self.settings
            eps = linear_epsilon(episode, s.epsilon_start, s.epsilon_end,
                                    max(1, int(s.epsilon_decay_fraction * self.episodes)))
            self._explore.eps.fill_(eps)

    def collect(self, env: PatrolTorchEnv, seed: int, battery_required_pct: float,
                explore: bool = True) -> TensorDictBase:
        """One episode in ``env`` (reset with ``seed``), every robot acting at every step
        (busy ones take the no-op, the only action their mask allows); returns its steps,
        stacked (time first)."""
        td = env.reset(seed=seed, options={"battery_required_pct": battery_required_pct})
        kind = ExplorationType.RANDOM if explore else ExplorationType.DETERMINISTIC
        steps, seconds = [], []
        with torch.no_grad(), set_exploration_type(kind), warnings.catch_warnings():
            # TorchRL's masked categorical's log_prob calls torch's cross_entropy so too
            warnings.filterwarnings("ignore", message=_DEPRECATED)
            while True:
                td = self.policy(td)
                _masked_action_check(td, self.name)
                t0 = env.patrol.ms.time_s
                td = env.step(td)
                steps.append(td)
                seconds.append(env.patrol.ms.time_s - t0)
                if bool(td.get(("next", "done")).all()):
                    break
                td = step_mdp(td, reward_keys=env.reward_keys, done_keys=env.done_keys,
                              action_keys=env.action_keys)
        episode = torch.stack(steps)
        # SMDP: each step discounts by gamma ** (its simulated seconds / time_unit_s).
        units = torch.tensor(seconds, dtype=torch.float32) / self.settings.time_unit_s
        n = episode.get(GROUP).shape[-1]
        episode.set("steps_to_next_obs", units.unsqueeze(-1))
        episode.set((GROUP, "steps_to_next_obs"), units.view(-1, 1, 1).expand(-1, n, 1).clone())
        return episode

    # -- learning ---------------------------------------------------------------------------

    def _processed(self, episode: TensorDictBase) -> TensorDictBase:
        keep = episode.exclude("info", (GROUP, "info"), ("next", GROUP, "info"))
        return self.algorithm.process_batch(GROUP, keep)

    def _gradient_step(self, batch: TensorDictBase | None) -> None:
        """One step of every optimiser on ``batch``'s losses; None: QMIX's minibatch drawn
        from the replay memory and its loss computed by :class:`_QmixStep`."""
        if batch is None:
            if self._qmix is None:
                self._qmix = _QmixStep(self.loss, self.target_updater.eps)
            losses = {"loss": self._qmix.loss(self.buffer.storage, self.settings.batch_size)}
        else:
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message=_DEPRECATED)
                losses = self.algorithm.process_loss_vals(GROUP, self.loss(batch))
        for key, value in losses.items():
            optimizer = self.optimizers.get(key)
            if optimizer is None:
                continue
            value.backward()
            params = [p for g in optimizer.param_groups for p in g["params"]]
            torch.nn.utils.clip_grad_norm_(params, self.settings.clip_grad_norm)
            optimizer.step()
            optimizer.zero_grad()
        if batch is None:
            self._qmix.update_target()
        elif self.target_updater is not None:
            self.target_updater.step()
        self.updates += 1

    def end_episode(self, episode: TensorDictBase) -> None:
        """Learn from the finished episode: MAPPO/IPPO once ``episodes_per_batch`` episodes
        are in (advantages per episode, then ``epochs`` passes of shuffled minibatches), QMIX
        ``updates_per_episode`` sampled minibatches from its replay memory."""
        s = self.settings
        if self.on_policy:
            self.pending.append(episode)
            if len(self.pending) < s.episodes_per_batch:
                return
            data = torch.cat([self._processed(e) for e in self.pending]).reshape(-1)
            self.pending = []
            for _ in range(s.epochs):
                for idx in torch.randperm(data.shape[0]).split(s.minibatch_size):
                    self._gradient_step(data[idx])
            return
        frames = self._processed(episode).reshape(-1)
        self.memory.append(frames)
        self.buffer.extend(frames)
        if len(self.buffer) < s.batch_size:
            return
        for _ in range(s.updates_per_episode):
            self._gradient_step(None if self.fast_qmix else self.buffer.sample())

    # -- state ------------------------------------------------------------------------------

    @property
    def memory_apart(self) -> bool:
        """QMIX whose checkpoints keep the replay memory beside the state (:attr:`memory`):
        all but a run resumed from a checkpoint that held the memory inside it."""
        return self.buffer is not None and not self._whole_buffer

    def state_dict(self) -> dict[str, Any]:
        """Everything a resumed run needs to go on as if never stopped (for ``torch.save``),
        but QMIX's replay memory: that is :attr:`memory`, kept episode by episode beside it
        (a state with the whole memory in it would grow to the memory's size, written after
        every episode), and ``memory_episodes`` says how many of them it goes with."""
        return {
            "loss": self.loss.state_dict(),
            "optimizers": {k: o.state_dict() for k, o in self.optimizers.items()},
            "pending": list(self.pending),
            "buffer": self.buffer.state_dict() if self._whole_buffer else None,
            "memory_episodes": 0 if self._whole_buffer else len(self.memory),
            "updates": self.updates,
            "torch_rng": torch.get_rng_state(),
        }

    def load_state_dict(self, state: dict[str, Any],
                        memory: Sequence[TensorDictBase] = ()) -> None:
        """A :meth:`state_dict`, with QMIX's replay memory rebuilt from ``memory`` (the
        episodes' frames in the order they went in: the same storage, the same samples)."""
        self.loss.load_state_dict(state["loss"])
        self._qmix = None  # built again on the loaded tensors
        for k, o in self.optimizers.items():
            o.load_state_dict(state["optimizers"][k])
        self.pending = list(state["pending"])
        if self.buffer is not None:
            if state.get("buffer") is not None:  # a checkpoint with the memory inside it
                self.buffer.load_state_dict(state["buffer"])
                self._whole_buffer = True
            else:
                if len(memory) != int(state.get("memory_episodes", 0)):
                    raise ValueError(f"the state goes with {state.get('memory_episodes')} "
                                     f"episodes of replay memory, {len(memory)} given")
                self.memory = list(memory)
                for frames in self.memory:
                    self.buffer.extend(frames)
        self.updates = int(state["updates"])
        torch.set_rng_state(state["torch_rng"])

    def policy_state(self, nvec: Sequence[int], state_dim: int) -> dict[str, Any]:
        """The actor's weights as JSON (``learner_state.json``, a policy file's
        ``learner.state``), with the input layout it was built for."""
        return {
            "format": "torch.state_dict",
            "nvec": [int(v) for v in nvec],
            "state_dim": int(state_dim),
            "updates": self.updates,
            "weights": {k: {"shape": list(v.shape), "values": v.flatten().tolist()}
                        for k, v in self.actor.state_dict().items()
                        if isinstance(v, torch.Tensor)},
        }


class GreedyActor:
    """A trained actor rebuilt from :meth:`DeepLearner.policy_state`: the allowed option of
    highest logit or Q-value."""

    def __init__(self, actor: Any, agents: Sequence[str], nvec: Sequence[int],
                 n_targets: int) -> None:
        self.actor = actor
        self.agents = list(agents)
        self.nvec = [int(v) for v in nvec]
        self.n_targets = n_targets
        self._encode = MultiOneHot(nvec=self.nvec, shape=(sum(self.nvec),), dtype=torch.float32)

    @classmethod
    def from_state(cls, name: str, settings: Any, agents: Sequence[str], n_targets: int,
                   state: dict[str, Any]) -> GreedyActor:
        torch.set_num_threads(1)
        try:
            nvec, state_dim = state["nvec"], int(state["state_dim"])
            specs = patrol_specs(nvec, n_targets, len(agents), state_dim)
            learner = DeepLearner(name, settings, specs, agents, episodes=1)
            weights = learner.actor.state_dict()  # its layout, the trained values put in
            tensors = [k for k, v in weights.items() if isinstance(v, torch.Tensor)]
            if sorted(tensors) != sorted(state["weights"]):
                raise ValueError(f"tensors {sorted(state['weights'])}, expected {sorted(tensors)}")
            for k in tensors:
                saved = state["weights"][k]
                weights[k] = torch.tensor(saved["values"], dtype=torch.float32).reshape(
                    saved["shape"])
            learner.actor.load_state_dict(weights)
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise ValueError(f"not the weights of a {name} actor: {exc}") from None
        return cls(learner.actor, agents, nvec, n_targets)

    def greedy(self, agent: str, state: Sequence[int], mask: np.ndarray) -> int:
        n, k = len(self.agents), self.n_targets
        obs = torch.zeros(n, sum(self.nvec))
        obs[self.agents.index(agent)] = self._encode.encode(np.asarray(state, dtype=np.int64))
        full = torch.zeros(n, k + 1, dtype=torch.bool)
        full[:, k] = True  # the others: the no-op alone
        row = self.agents.index(agent)
        full[row, :k] = torch.as_tensor(mask[:k], dtype=torch.bool)
        full[row, k] = False
        td = TensorDict({GROUP: TensorDict({"observation": TensorDict(
            {"observation": obs}, batch_size=(n,)), "action_mask": full}, batch_size=(n,))},
            batch_size=())
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            out = self.actor(td)
        action = int(out.get((GROUP, "action"))[row])
        if not mask[action]:
            raise RuntimeError(f"{agent}: the actor chose masked option {action}")
        return action

"""A deep learner's training run: ``amarl train --learner mappo|ippo|qmix``.

``amarl_sim.experiments.train`` makes the run as for a tabular learner (its folder and lock,
``config.json``, the plant, the allocation and the shield, the :class:`PatrolEnv`) and hands
it here for the learner whose registry entry is ``deep``. This loop writes what the tabular
loop writes, through the same :mod:`~amarl_sim.experiments.run_records`: one row per episode
and robot in ``episodes.csv`` and one per option in ``options.csv`` (flushed as written), a
checkpoint after every episode, from which the same command after a kill resumes to the same
records, and ``learner_state.json`` (the actor's weights); ``train`` then writes
``policy.json`` (``amarl play`` replays it), the summary and the figures, as for a table.
Episode ``e`` of seed ``s`` runs with physics seed ``s x 100003 + e``; torch's generator is
seeded with ``s`` and saved with each checkpoint.

The checkpoint is ``checkpoint.json`` (episodes done, the observation's layout, and the name
and SHA-256 of the torch state it goes with) and that torch state (weights, optimisers, the
on-policy episodes not yet learned from, the generator), written to one of two files in turn,
so that a kill between the two writes leaves the state the JSON names intact. QMIX's replay
memory is kept beside it, each episode's frames in a file of their own under
``replay_memory/`` written once before the state that names them (with their SHA-256), and
rebuilt from them on resume: the state stays small, where holding the memory it was the whole
storage at every episode.

The run's scenario and runtime monitor (``--scenario``, ``--monitor``) run between episodes as
in the tabular loop (``amarl_sim.runtime.assurance``).

With MAPPO's or IPPO's ``plants`` > 1 (``learner_config``), a batch's episodes are collected
by that many worker processes at once (``amarl_sim.learners.deep.plants``), each episode's
draws from its own stream (``episode_streams``), and come back here to be written in episode
order and learned from as with one plant: the records, checkpoints and final policy are those
of ``plants`` 1 with ``episode_streams`` on, byte for byte. A run killed mid-batch collects the
batch's episodes not yet written again, under the same weights and streams. The monitor and
scenarios act on the one plant between episodes, so they take ``plants`` 1.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from amarl_sim.env import OBSERVATION_VERSION, PatrolEnv
from amarl_sim.experiments.checks import read_checkpoint
from amarl_sim.experiments.run_records import (
    EpisodeRecords,
    check_observation_version,
    episode_may_start,
    exit_if_asked,
    say_resuming,
)
from amarl_sim.learners import learner_config, learner_entry
from amarl_sim.sim.mission import RUN_SEED_STRIDE
from amarl_sim.util.cachefile import write_bytes_atomic, write_text_atomic
from amarl_sim.util.errors import ConfigError

#: The two files the torch state is written to in turn.
STATE_FILES = ("deep_state_a.pt", "deep_state_b.pt")
#: QMIX's replay memory, one file per episode's frames (written once).
MEMORY_DIR = "replay_memory"


def _memory_file(out: Path, episode: int) -> Path:
    return out / MEMORY_DIR / f"{episode:06d}.pt"


def _save_memory(out: Path, episode: int, frames: Any) -> str:
    """Episode ``episode``'s frames in the replay memory, to their file; its SHA-256."""
    import torch

    buf = io.BytesIO()
    torch.save(frames, buf)
    data = buf.getvalue()
    path = _memory_file(out, episode)
    path.parent.mkdir(exist_ok=True)
    write_bytes_atomic(path, data)
    return hashlib.sha256(data).hexdigest()


def _load_memory(out: Path, digests: list[str]) -> list[Any]:
    """The replay memory's episodes a checkpoint names, each checked against its digest."""
    import torch

    frames = []
    for episode, digest in enumerate(digests):
        path = _memory_file(out, episode)
        data = path.read_bytes() if path.is_file() else b""
        if hashlib.sha256(data).hexdigest() != digest:
            raise ConfigError(str(path), "(file)", "missing, or not the replay memory the "
                              "checkpoint names", "delete the run folder to start afresh")
        frames.append(torch.load(io.BytesIO(data), weights_only=False))
    return frames


def _torch_state(out: Path, ckpt: dict[str, Any]) -> dict[str, Any]:
    """The torch state ``checkpoint.json`` names, checked against its digest."""
    import torch

    ref = ckpt.get("learner") or {}
    path = out / str(ref.get("file", ""))
    if not path.is_file():
        raise ConfigError(str(out / "checkpoint.json"), "learner.file",
                          f"the deep learner's state {path.name!r} is missing",
                          "delete the run folder to start afresh")
    data = path.read_bytes()
    if hashlib.sha256(data).hexdigest() != ref.get("sha256"):
        raise ConfigError(str(path), "(file)", "does not match checkpoint.json's sha256",
                          "delete the run folder to start afresh")
    return torch.load(io.BytesIO(data), weights_only=False)


def _save_checkpoint(out: Path, episodes_done: int, state: dict[str, Any]) -> None:
    import torch

    buf = io.BytesIO()
    torch.save(state, buf)
    data = buf.getvalue()
    name = STATE_FILES[episodes_done % 2]
    write_bytes_atomic(out / name, data)
    record = {"episodes_done": episodes_done, "observation_version": OBSERVATION_VERSION,
              "learner": {"file": name, "sha256": hashlib.sha256(data).hexdigest()}}
    write_text_atomic(out / "checkpoint.json", json.dumps(record))


def deep_settings(cfg: Any) -> Any:
    """The run's deep learner settings (its registry entry's mission defaults under the run's
    ``learner_config``), checked against the rest of the run: ``plants`` > 1 takes neither the
    monitor nor a scenario (they act on the one plant between episodes, while the plants run
    a batch's episodes at once).

    Raises:
        ConfigError: naming the setting and why.
    """
    settings = learner_config(cfg.learner, {**learner_entry(cfg.learner).mission_defaults(
        cfg.episodes), **cfg.learner_config})
    plants = getattr(settings, "plants", 1)
    if plants > 1 and (cfg.monitor or cfg.scenario):
        what = "the monitor" if cfg.monitor else "a scenario"
        raise ConfigError("train", "learner_config.plants", f"{plants} plants with {what}: "
                          "the monitor and scenarios change the one plant between episodes, "
                          "while several plants run a batch's episodes at once",
                          "plants 1 with --monitor or --scenario")
    return settings


def train_deep(cfg: Any, out: Path, plant: Any, env: PatrolEnv,
               runtime_from: Callable[[int], Any] | None = None) -> Any:
    """Train ``cfg.learner`` (a deep learner) in ``env`` from the run's checkpoint on: the
    records, a checkpoint after every episode and ``learner_state.json``, as the tabular loop
    writes them, with the run's scenario and monitor between episodes as the tabular loop
    runs them (a re-synthesis changes the env's allocation and shield, so the masks the
    network is given; the network itself is not reset).

    Args:
        cfg: the run (``TrainConfig``).
        out: its folder, locked, with ``config.json`` written.
        plant: the plant ``env`` runs.
        env: the patrol env, with the run's allocation and shield (closed here at the end).
        runtime_from: the run's scenario and monitor resumed at an episode
            (``train._runtime``; it gives None where the run has neither).

    Returns:
        The run's runtime (``amarl_sim.runtime.assurance``), or None.
    """
    try:
        from amarl_sim.learners.deep.learner import DeepLearner, configure_torch, patrol_specs
        from amarl_sim.learners.deep.plants import as_carried, episode_stream
        from amarl_sim.learners.deep.task import PatrolTorchEnv, state_size
    except ImportError as exc:
        raise ConfigError("train", "learner", f"{cfg.learner} needs torch, torchrl and BenchMARL "
                          f"({exc})", "pip install '.[marl]' (docs/deep_marl.md)") from None
    from amarl_sim.experiments.checks import check_same_learner_settings
    from amarl_sim.learners.deep.config import settings_record

    settings = deep_settings(cfg)
    record = settings_record(settings)
    check_same_learner_settings(out, record)
    write_text_atomic(out / "learner_config.json", json.dumps(record, indent=2) + "\n")
    configure_torch(cfg.seed)
    tenv = PatrolTorchEnv(env)
    agents = list(plant.fleet.robot_ids)
    nvec = [int(v) for v in env.observation_space(agents[0])["observation"].nvec]
    specs = patrol_specs(nvec, len(env.targets), len(agents), state_size(env))
    learner = DeepLearner(cfg.learner, settings, specs, agents, cfg.episodes)

    start, ckpt = read_checkpoint(out)
    memory_digests: list[str] = []
    if ckpt is not None:
        check_observation_version(out, ckpt, start < cfg.episodes)
        state = _torch_state(out, ckpt)
        learner.load_state_dict(state, _load_memory(out, state.get("memory_sha256", [])))
        memory_digests = list(state.get("memory_sha256", []))
    if cfg.progress and 0 < start < cfg.episodes:
        say_resuming(cfg.run_name, out, start, cfg.episodes)
    runtime = runtime_from(start) if runtime_from is not None else None
    mission = plant.world.mission
    records = EpisodeRecords(out, start, mission)
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.episodes, initial=start, desc=cfg.run_name, unit="ep")
    plants = getattr(settings, "plants", 1)
    streams = bool(getattr(settings, "episode_streams", False))
    batch = settings.episodes_per_batch if learner.on_policy else 1

    def required_pct(ep: int) -> float:
        return cfg.battery.required_pct(mission.min_battery_pct, ep, cfg.episodes)

    # frames: env steps of every plant, so frames/s is the whole loop's, all plants together.
    frames, t_start, recent = 0, time.perf_counter(), []
    workers = plants if start < cfg.episodes else 1  # none started for a finished run
    with records, _plant_pool(cfg, env, settings, workers) as pool:
        arriving = None
        for ep in range(start, cfg.episodes):
            if not episode_may_start(runtime, ep):
                break  # no safe allocation left: the team stays home
            t0 = time.perf_counter()
            required = required_pct(ep)
            seed = cfg.seed * RUN_SEED_STRIDE + ep
            learner.begin_episode(ep)
            if pool is not None:
                if arriving is None or ep % batch == 0:
                    # The rest of this batch, all under the weights of the last update.
                    pool.set_weights(learner.policy.state_dict())
                    end = min((ep // batch + 1) * batch, cfg.episodes)
                    arriving = pool.collect([(e, cfg.seed * RUN_SEED_STRIDE + e,
                                              required_pct(e)) for e in range(ep, end)])
                got, (trajectory, report, plant_s, _) = next(arriving)
                if got != ep:
                    raise RuntimeError(f"episode {got} came back where {ep} was due")
                t0 = time.perf_counter() - plant_s  # its time in its plant, then here
            else:
                with episode_stream(seed) if streams else contextlib.nullcontext():
                    trajectory = learner.collect(tenv, seed=seed, battery_required_pct=required)
                if streams:  # as a plant's worker returns it: the same checkpoint bytes
                    trajectory = as_carried(trajectory)
                report = env.episode_report()
            learner.end_episode(trajectory)
            frames += trajectory.shape[0]
            records.write(ep, report, time.perf_counter() - t0, required)
            if learner.memory_apart:
                # The episode's frames, once, before the state that names them.
                i = len(memory_digests)
                memory_digests.append(_save_memory(out, i, learner.memory[i]))
            _save_checkpoint(out, ep + 1, {**learner.state_dict(),
                                           "memory_sha256": list(memory_digests)})
            exit_if_asked(ep + 1)
            recent.append(report["outcome"] == "success")
            if bar is not None:
                bar.update(1)
                bar.set_postfix({
                    "success": f"{sum(recent[-20:]) / len(recent[-20:]):.2f}",
                    "risk": f"{report['team_risk']:.3f}",
                    "frames/s": f"{frames / (time.perf_counter() - t_start):.1f}",
                })
            if runtime is not None and not runtime.after_episode(ep, report):
                break  # no safe allocation left: the team stays home, the run stops
    if bar is not None:
        bar.close()
    env.close()
    if runtime is not None:
        done = read_checkpoint(out)[0]
        (out / "runtime.json").write_text(json.dumps(runtime.summary(done), indent=2) + "\n")
    state = learner.policy_state(nvec, state_size(env))
    write_text_atomic(out / "learner_state.json", json.dumps(state) + "\n")
    return runtime


@contextlib.contextmanager
def _plant_pool(cfg: Any, env: PatrolEnv, settings: Any, plants: int):
    """The run's plants' worker processes (``plants`` > 1), each building the plant and env
    of ``cfg`` with ``env``'s allocation, shield, reward and noise; None for one plant."""
    if plants <= 1:
        yield None
        return
    from amarl_sim.learners.deep.plants import PlantPool, PlantSpec

    spec = PlantSpec(world=cfg.world, fleet=cfg.fleet, fleet_file=cfg.fleet_file,
                     allocation=env.allocation, shield=env.shield, reward=env.reward_cfg,
                     noise=env.noise, learner=cfg.learner, settings=settings,
                     episodes=cfg.episodes)
    with PlantPool(spec, plants) as pool:
        yield pool

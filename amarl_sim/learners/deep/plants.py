"""Several plants feeding one on-policy learner: MAPPO's or IPPO's batch of
``episodes_per_batch`` episodes collected by ``plants`` worker processes at once.

Each worker builds its own plant and :class:`~amarl_sim.env.PatrolEnv` from the run's settings
(world, fleet, allocation, shield, reward, noise) and its own copy of the learner's policy;
no PyBullet client or env crosses a process boundary. At each batch the learner's policy
weights go to the workers (``torch.save`` bytes, with the first episode each plant is given
after an update), and each finished episode comes back as its tensordict and its report. The
learner's process writes the records in episode order and learns as with one plant.

The mechanism is a ``multiprocessing`` pool of our own, started with ``spawn``, one whole
episode per request, rather than TorchRL's ``ParallelEnv``:

- ``ParallelEnv`` steps its envs in lock-step with the policy in the learner's process: one
  message each way per plant and *step*, and a batched draw of the actions of all plants at
  once, so the draws of an episode would depend on which episodes run beside it (and the
  records on the number of plants). Here a worker runs its episode's policy itself, its draws
  from the episode's own stream (:func:`episode_stream`), one message each way per episode.
- Episodes differ in length, and each must be reset with its own physics seed and battery
  minimum; ``ParallelEnv`` resets an env as soon as it is done, across episode boundaries.
- ``spawn``, not ``fork``: the learner's process has torch's threads and a PyBullet client
  running; a forked copy of them is unsafe. A spawned worker imports the package afresh.
- It works under the run's own process pool: ``amarl reproduce``'s local backend runs each
  run in a ``ProcessPoolExecutor`` worker, whose processes are not daemonic (Python 3.11's),
  so they may start children (checked: a run with ``plants`` 2 inside that pool gives the
  records of one outside it). A daemonic parent cannot start them: that is a ConfigError
  naming the setting. Ray starts its workers as processes of their own, not as daemonic
  children (checked by hand once, a local Ray: the records of the run outside it; not a test).

The workers ignore Ctrl-C (the learner's process stops them) and end when their pipe closes,
so a learner's process killed hard leaves none behind once they finish the episode they run.
"""

from __future__ import annotations

import contextlib
import io
import multiprocessing as mp
import time
import traceback
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import torch

from amarl_sim.util.errors import ConfigError


@contextlib.contextmanager
def episode_stream(seed: int) -> Iterator[None]:
    """Torch's default generator seeded with ``seed`` for the block, and put back after it:
    the block's draws are the stream of ``seed`` alone, whatever ran before it, and the run's
    own stream goes on after it as if the block had not run. (BenchMARL's actors sample from
    the default generator; their distributions take none of their own.)"""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        yield


@dataclass(frozen=True)
class PlantSpec:
    """What a worker builds its plant, env and policy from (picklable: names and settings).

    Args:
        world: the run's world (a bundled name or a world file).
        fleet: its robot types, ``runner,runner``.
        fleet_file: the file defining them, or None for the bundled one.
        allocation: AMARL's share of the visits per robot (point -> visits), None for RL.
        shield: the runtime shield, or None.
        reward: the reward terms (``env.RewardConfig``).
        noise: the noisy plant or the deterministic one.
        learner: ``mappo`` or ``ippo``.
        settings: its config (``DeepPpoConfig``).
        episodes: the run's length.
    """

    world: str
    fleet: str
    fleet_file: str | None
    allocation: dict[str, dict[str, int]] | None
    shield: Any
    reward: Any
    noise: bool
    learner: str
    settings: Any
    episodes: int


def _to_bytes(obj: Any) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def _from_bytes(data: bytes) -> Any:
    return torch.load(io.BytesIO(data), weights_only=False)


def as_carried(obj: Any) -> Any:
    """``obj`` as it comes back from a worker (saved and loaded again): the same values, and
    the same pickled bytes in a checkpoint wherever it was collected (a tensordict made in
    this process shares key strings that one loaded from bytes does not, which changes the
    pickle's memo, not its values)."""
    return _from_bytes(_to_bytes(obj))


def _serve(conn: Any, spec: PlantSpec) -> None:
    """A worker: its plant, env and policy, then episodes on request until the pipe closes."""
    from amarl_sim.util.interrupts import quiet_worker

    quiet_worker()
    try:
        from amarl_sim.env import PatrolEnv
        from amarl_sim.learners.deep.learner import DeepLearner, configure_torch, patrol_specs
        from amarl_sim.learners.deep.task import PatrolTorchEnv, state_size
        from amarl_sim.plant import load_plant

        configure_torch(0)  # one thread, deterministic algorithms: the learner's arithmetic
        plant = load_plant(spec.world, spec.fleet, spec.fleet_file, progress=False)
        env = PatrolEnv(plant, allocation=spec.allocation, reward=spec.reward,
                        shield=spec.shield, noise=spec.noise)
        tenv = PatrolTorchEnv(env)
        agents = list(plant.fleet.robot_ids)
        nvec = [int(v) for v in env.observation_space(agents[0])["observation"].nvec]
        specs = patrol_specs(nvec, len(env.targets), len(agents), state_size(env))
        learner = DeepLearner(spec.learner, spec.settings, specs, agents, spec.episodes)
    except Exception as exc:  # the learner's process raises it
        _send(conn, ("error", _picklable(exc)))
        return
    _send(conn, ("ready",))
    try:
        while True:
            try:
                request = conn.recv()
            except (EOFError, OSError):
                return  # the learner's process is gone
            if request[0] == "close":
                return
            _, episode, seed, required, weights = request
            try:
                if weights is not None:
                    learner.policy.load_state_dict(_from_bytes(weights))
                t0, c0 = time.perf_counter(), time.process_time()
                with episode_stream(seed):
                    trajectory = learner.collect(tenv, seed=seed, battery_required_pct=required)
                report = env.episode_report()
                seconds, cpu_s = time.perf_counter() - t0, time.process_time() - c0
                reply = ("episode", episode, _to_bytes((trajectory, report, seconds, cpu_s)))
            except Exception as exc:
                reply = ("error", _picklable(exc))
            if not _send(conn, reply):
                return
    finally:
        env.close()


def _send(conn: Any, message: tuple) -> bool:
    try:
        conn.send(message)
        return True
    except (BrokenPipeError, OSError):
        return False


def _picklable(exc: BaseException) -> BaseException:
    """``exc`` itself where it pickles (this project's errors do), else a RuntimeError with
    its traceback."""
    import pickle

    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:
        return RuntimeError("".join(traceback.format_exception(exc)))


class PlantPool:
    """``plants`` worker processes collecting a learner's episodes, each with the policy
    weights it is given (use as a context manager: the workers end with it).

    Args:
        spec: what each worker builds.
        plants: how many.
    """

    def __init__(self, spec: PlantSpec, plants: int) -> None:
        if mp.current_process().daemon:
            raise ConfigError("learner_config", "plants", f"{plants} plants need worker "
                              "processes, which a daemonic process cannot start",
                              "plants 1 here, or run the run in a non-daemonic process (the "
                              "local backend's pool and Ray's workers are)")
        ctx = mp.get_context("spawn")
        self._conns, self._procs = [], []
        try:
            for _ in range(plants):
                parent, child = ctx.Pipe()
                proc = ctx.Process(target=_serve, args=(child, spec), daemon=True,
                                   name="amarl-plant")
                proc.start()
                child.close()
                self._conns.append(parent)
                self._procs.append(proc)
            for conn in self._conns:
                self._reply(conn)  # ready, or the error that stopped the worker
        except BaseException:
            self.close()
            raise
        self._version = 0  # of the weights
        self._sent = [-1] * plants  # the weights' version each worker holds
        self._weights: bytes | None = None  # none given: the workers keep their own
        self._owed: list[int] = []  # workers whose reply an abandoned call left in their pipe

    def __enter__(self) -> PlantPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _reply(self, conn: Any) -> tuple:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            raise RuntimeError("a plant's worker process died") from None
        if message[0] == "error":
            raise message[1]
        return message

    def set_weights(self, state: dict[str, Any]) -> None:
        """The policy weights (``policy.state_dict()``) the next episodes are collected with."""
        self._weights = _to_bytes(state)
        self._version += 1

    def collect(self, requests: list[tuple[int, int, float]]) -> Iterator[tuple[int, Any]]:
        """Collect ``(episode, seed, battery_required_pct)`` each, on the next free plant;
        yields ``(episode, (trajectory, report, seconds, cpu_seconds))`` in episode order,
        each as soon as it and every one before it are in (seconds: the episode's wall time in
        its plant; cpu_seconds: the CPU time its worker spent on it)."""
        for w in self._owed:
            self._reply(self._conns[w])
        self._owed = []
        todo = list(requests)
        order = [r[0] for r in requests]
        done: dict[int, Any] = {}
        busy: dict[int, int] = {}  # worker -> episode it runs

        def give(w: int) -> None:
            episode, seed, required = todo.pop(0)
            weights = self._weights if self._sent[w] != self._version else None
            self._conns[w].send(("collect", episode, seed, required, weights))
            self._sent[w] = self._version
            busy[w] = episode

        for w in range(len(self._conns)):
            if todo:
                give(w)
        from multiprocessing.connection import wait

        try:
            for episode in order:
                while episode not in done:
                    for conn in wait([self._conns[w] for w in busy]):
                        w = self._conns.index(conn)
                        _, got, payload = self._reply(conn)
                        del busy[w]
                        done[got] = _from_bytes(payload)
                        if todo:
                            give(w)
                yield episode, done.pop(episode)
        finally:
            # Left before the end (an error, an interrupt): the replies of the episodes still
            # running are owed, and dropped by the next call (close does not wait for them).
            self._owed = list(busy)

    def close(self) -> None:
        """End the workers (asked first, then terminated if they do not end)."""
        for conn in self._conns:
            _send(conn, ("close",))
        for proc in self._procs:
            proc.join(5.0)
            if proc.is_alive():
                proc.terminate()
                proc.join(5.0)
        for conn in self._conns:
            conn.close()
        self._conns, self._procs = [], []

"""Where a sweep's runs execute: a local process pool, or Ray (a local Ray or a cluster).

The unit is unchanged whichever backend runs it: one call ``fn(item)`` (for a sweep, one
resumable ``train.run``), whose records depend on its config alone. A backend only decides
where the calls run, retries the ones whose worker process died (a run resumes from its
checkpoint, so a retried run ends with the records of one that never died), and hands an
exception raised in a worker back to the caller as the exception it was.

Ray is an optional dependency (``pip install 'amarl_sim[ray]'``), imported only when the Ray
backend is used.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import socket
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from enum import StrEnum
from typing import Any

from amarl_sim.util import interrupts
from amarl_sim.util.errors import BackendError, ConfigError, WorkerLostError


class Backend(StrEnum):
    LOCAL = "local"  # a process pool on this machine (spawned processes)
    RAY = "ray"  # Ray tasks: a local Ray started for the sweep, or a cluster (--address)


#: Times a call is retried after its worker process died (Ray task retries; the local pool
#: restarts and resubmits the unfinished calls).
DEFAULT_RETRIES = 3
#: Environment variables a Ray worker takes from the driver, whatever the node it starts on:
#: the cache (shared storage on a cluster), the folder of the runs' physics clocks
#: (amarl_sim/sim/physics_clock.py) and the test-only exit of train.py.
FORWARDED_ENV = ("AMARL_CACHE_DIR", "AMARL_PHYSICS_CLOCK", "AMARL_TEST_EXIT_AFTER_EPISODE",
                 "AMARL_TEST_EXIT_MARKER")
_PATHS = ("AMARL_CACHE_DIR", "AMARL_PHYSICS_CLOCK", "AMARL_TEST_EXIT_MARKER")
RAY_FIX = "pip install 'amarl_sim[ray]' (or pip install ray), or use --backend local"


def check_backend(backend: str, address: str | None, source: str = "--backend") -> Backend:
    """The backend named, checked before any work: Ray importable, an address only for Ray.

    Raises:
        ConfigError: naming the option at fault.
    """
    if backend not in tuple(Backend):
        raise ConfigError(source, str(backend), "unknown backend",
                          f"use one of: {', '.join(Backend)}")
    if address and backend != Backend.RAY:
        raise ConfigError("--address", address, "an address is for the Ray backend",
                          "add --backend ray, or leave out --address")
    if address and not (address == "auto" or address.startswith("ray://") or ":" in address):
        raise ConfigError("--address", address, "not a Ray address",
                          "use auto (the cluster this node belongs to), host:port of the head, "
                          "or ray://host:port (Ray Client)")
    if backend == Backend.RAY:
        import importlib.util

        if importlib.util.find_spec("ray") is None:
            raise ConfigError(source, "ray", "Ray is not installed", RAY_FIX)
        # Ray Client speaks gRPC, which the plain ray package (our extra) leaves out.
        if address and address.startswith("ray://") and importlib.util.find_spec("grpc") is None:
            raise ConfigError("--address", address,
                              "Ray Client is not installed (a ray:// address needs ray[client])",
                              "pip install 'ray[client]', or run the command on a node of the "
                              "cluster with --address auto")
    return Backend(backend)


def run_tasks(
    fn: Callable[[Any], Any],
    items: Sequence[Any],
    *,
    backend: str = Backend.LOCAL,
    workers: int = 2,
    address: str | None = None,
    retries: int = DEFAULT_RETRIES,
    names: Sequence[str] | None = None,
    on_done: Callable[[int], None] | None = None,
    on_tick: Callable[[], None] | None = None,
    on_note: Callable[[str], None] | None = None,
    tick_s: float = 1.0,
) -> None:
    """Call ``fn`` on every item, in parallel, until all have returned.

    Args:
        fn: a picklable function (module level); what it returns is dropped.
        items: its arguments, one call each (picklable).
        backend: ``local`` or ``ray``.
        workers: local: processes (1: in this process); Ray: the CPUs of the local Ray it
            starts (a cluster's own CPUs decide when ``address`` is given).
        address: Ray only: ``auto``, ``host:port`` or ``ray://host:port``; None starts a
            local Ray for the call (or uses the one this process is connected to).
        retries: how often a call whose worker died is run again.
        names: what to call each item in messages.
        on_done: called with an item's index as it finishes.
        on_tick: called about every ``tick_s`` seconds while calls run (progress).
        on_note: receives one-line notes (retries, the Ray cluster used).
        tick_s: seconds between ticks.

    Raises:
        the first exception a call raised, as it was raised in the worker;
        WorkerLostError: a worker died more than ``retries`` times.
    """
    names = list(names) if names is not None else [f"task {i}" for i in range(len(items))]
    done = on_done or (lambda i: None)
    tick = on_tick or (lambda: None)
    note = on_note or (lambda s: None)
    if Backend(backend) == Backend.RAY:
        _run_ray(fn, items, names, workers, address, retries, done, tick, note, tick_s)
    elif workers == 1:
        # In this process, as before backends existed: no pool to start, tracebacks as raised.
        for i, item in enumerate(items):
            fn(item)
            done(i)
            tick()
    else:
        _run_pool(fn, items, names, workers, retries, done, tick, note, tick_s)


def _run_pool(fn, items, names, workers, retries, done, tick, note, tick_s) -> None:
    remaining = list(range(len(items)))
    attempt = 0
    while remaining:
        with ProcessPoolExecutor(min(workers, len(remaining)), mp_context=mp.get_context("spawn"),
                                 initializer=interrupts.quiet_worker) as pool:
            try:
                futures = {pool.submit(fn, items[i]): i for i in remaining}
                pending = set(futures)
                while pending:
                    finished, pending = wait(pending, timeout=tick_s, return_when=FIRST_COMPLETED)
                    for fut in finished:
                        fut.result()
                        remaining.remove(futures[fut])
                        done(futures[fut])
                    tick()
            except BrokenProcessPool as exc:
                # A worker died (killed, out of memory): the pool ends every call in flight;
                # each resumes from its checkpoint when submitted again.
                attempt += 1
                running = ", ".join(names[i] for i in remaining)
                if attempt > retries:
                    raise WorkerLostError(running, f"{exc} ({retries} retries spent)") from None
                note(f"a worker process died; resubmitting {running} (retry {attempt} of "
                     f"{retries})")
            except BaseException:
                # Interrupted, or a run failed: stop the others now (they resume on a rerun)
                # rather than wait for every queued run to finish.
                interrupts.stop_workers()
                raise


def _call(fn: Callable[[Any], Any], item: Any, env: dict[str, str]) -> None:
    """A Ray task: the driver's forwarded environment, then the call."""
    os.environ.update(env)
    fn(item)


#: Seconds a TCP connect to a Ray head may take before its address is taken for dead.
RAY_CONNECT_TIMEOUT_S = 3.0
#: The port of Ray Client when a ``ray://`` address names none.
RAY_CLIENT_PORT = 10001
NO_CLUSTER_FIX = ("start one (ray start --head), give the head's address, or leave out "
                  "--address for a local Ray")


def _ray_endpoint(address: str) -> tuple[str, int] | None:
    """The host and port ``ray.init(address=...)`` would connect to; None where Ray cannot
    tell (its lookup moved in another version): ``ray.init`` then finds out itself.

    ``auto`` is looked up as Ray does: ``$RAY_ADDRESS``, a GCS running on this node, else the
    address the last ``ray start`` here recorded under /tmp/ray.

    Raises:
        ConfigError: ``auto`` and no cluster on this node, or an address Ray cannot parse.
    """
    default_port = None
    if address.startswith("ray://"):
        target, default_port = address.removeprefix("ray://").split("/")[0], RAY_CLIENT_PORT
    else:
        try:
            from ray._private.services import canonicalize_bootstrap_address
        except ImportError:
            return None
        try:
            # A local host becomes this node's IP, the one Ray connects to.
            target = canonicalize_bootstrap_address(address)
        except ConnectionError as exc:  # auto, and no cluster found
            raise ConfigError("--address", address, f"no Ray cluster there: {exc}",
                              NO_CLUSTER_FIX) from None
        except ValueError as exc:
            raise ConfigError("--address", address, f"not a Ray address: {exc}",
                              "use auto, host:port of the head, or ray://host:port") from None
        if target is None:
            return None
        if target.startswith("ray://"):  # $RAY_ADDRESS may name a Ray Client
            return _ray_endpoint(target)
    host, sep, port = target.rpartition(":")
    if sep and port.isdigit():
        return host.strip("[]"), int(port)
    return (target.strip("[]"), default_port) if default_port else None


def check_ray_address(address: str) -> None:
    """Raise at once when nothing listens at a Ray address: ``ray.init`` would retry for
    many minutes (Ray 2.61: 20 tries of some 35 s each) before it gives up.

    Raises:
        ConfigError: naming the address.
    """
    endpoint = _ray_endpoint(address)
    if endpoint is None:
        return
    host, port = endpoint
    try:
        conn = socket.create_connection((host, port), timeout=RAY_CONNECT_TIMEOUT_S)
    except OSError as exc:  # refused, timed out, unreachable, a host name that does not resolve
        raise ConfigError("--address", address,
                          f"no Ray cluster there: nothing answers at {host}:{port} within "
                          f"{RAY_CONNECT_TIMEOUT_S:g} s ({exc.strerror or exc})",
                          NO_CLUSTER_FIX) from None
    with conn:
        if os.environ.get("RAY_USE_TLS", "0").lower() in ("0", "false", ""):
            _check_grpc(conn, address, host, port)


#: What an HTTP/2 client sends first (RFC 9113, 3.4): the preface and an empty SETTINGS frame.
_H2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0])


def _check_grpc(conn: socket.socket, address: str, host: str, port: int) -> None:
    """Raise unless what listens at ``conn`` answers as a gRPC server does: Ray's GCS and Ray
    Client are gRPC (HTTP/2) servers, which answer a client's preface with a SETTINGS frame
    (type 4) at once. Anything else there (a web server, another program, a port that accepts
    and stays silent) would keep ``ray.init`` waiting for minutes."""
    try:
        conn.sendall(_H2_PREFACE)
        frame = conn.recv(9)
    except OSError as exc:
        frame, why = b"", exc.strerror or str(exc)
    else:
        why = f"it answered {frame[:9]!r}" if frame else "it closed the connection"
    if len(frame) >= 4 and frame[3] == 4:
        return
    if not frame and not why.startswith("it closed"):
        why = f"no answer within {RAY_CONNECT_TIMEOUT_S:g} s ({why})"
    raise ConfigError("--address", address,
                      f"no Ray cluster there: something listens at {host}:{port}, but it does "
                      f"not speak gRPC as Ray's head does: {why}",
                      "check the port: `ray start --head` prints the cluster's address "
                      "(HOST:6379 by default; Ray Client HOST:10001)")


def _init_ray(ray: Any, workers: int, address: str | None) -> None:
    quiet = {"logging_level": logging.WARNING, "log_to_driver": False}
    if address:
        check_ray_address(address)
        try:
            ray.init(address=address, **quiet)
        except ConnectionError as exc:
            raise ConfigError("--address", address, f"no Ray cluster there: {exc}",
                              NO_CLUSTER_FIX) from None
        except RuntimeError as exc:  # Ray's "Failed to connect to GCS" after its retries
            raise ConfigError("--address", address,
                              f"could not join the Ray cluster there: {str(exc).strip()}",
                              f"check that its head is up (ray status there) and runs Ray "
                              f"{ray.__version__}, as this machine does") from None
        return
    failures = []
    for _ in range(LOCAL_RAY_STARTS):
        try:
            # "local": a new Ray of our own, never a cluster some other process started here.
            ray.init(address="local", num_cpus=workers, include_dashboard=False, **quiet)
            return
        except Exception as exc:  # Ray raises a bare Exception when its raylet does not come up
            failures.append(str(exc))
            # Ray's start-up limits are fixed (30 s for the raylet, 15 s for its agents): a
            # busy machine misses them now and then. Shut down what did start, and try again.
            try:
                ray.shutdown()
            except Exception:  # noqa: S110 - nothing of that start is left to stop
                pass
    raise BackendError(f"a local Ray did not start in {LOCAL_RAY_STARTS} tries: {failures[-1]}",
                       "Ray gives its processes 30 s to come up, which a machine busy with "
                       "other work can miss: retry, or use --backend local")


#: Tries at starting a local Ray before the backend gives up.
LOCAL_RAY_STARTS = 3


def _run_ray(fn, items, names, workers, address, retries, done, tick, note, tick_s) -> None:
    import ray
    from ray.exceptions import RayTaskError

    started = False
    if not ray.is_initialized():
        _init_ray(ray, workers, address)
        started = True
    try:
        cpus = ray.cluster_resources().get("CPU", 0)
        nodes = sum(1 for n in ray.nodes() if n.get("Alive"))
        note(f"ray: {nodes} node(s), {cpus:g} CPUs, one run per CPU, {retries} retries")
        # One CPU per run: a run is single-threaded (physics, learner), so Ray packs as many
        # runs on a node as it has cores. Application errors are not retried: they would fail
        # again; only a dead worker is.
        remote = ray.remote(num_cpus=1, max_retries=retries, retry_exceptions=False)(_call)
        # Absolute: a worker need not start in this process's folder. An empty one is unset
        # (made absolute it would be this process's folder).
        env = {k: os.path.abspath(os.environ[k]) if k in _PATHS else os.environ[k]
               for k in FORWARDED_ENV if os.environ.get(k)}
        refs = {remote.remote(fn, item, env): i for i, item in enumerate(items)}
        pending = list(refs)
        try:
            while pending:
                finished, pending = ray.wait(pending, num_returns=1, timeout=tick_s)
                for ref in finished:
                    i = refs[ref]
                    try:
                        ray.get(ref)
                    except RayTaskError as exc:
                        cause = getattr(exc, "cause", None)
                        # The worker's own exception, unpickled here: the caller sees the
                        # error it was (a ConfigError stays one), not Ray's wrapper.
                        raise (cause if isinstance(cause, Exception) else exc) from None
                    except ray.exceptions.RayError as exc:
                        # Its worker (or node) died more often than the retries allow.
                        raise WorkerLostError(names[i], str(exc).splitlines()[0]) from None
                    done(i)
                tick()
        except BaseException:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise
    finally:
        if started:
            ray.shutdown()

"""Long synthesis stages that say beforehand when they would not fit, and that a signal stops.

Storm's C++ build and checks hold the interpreter: a SIGTERM or Ctrl-C that arrives during
them is acted on only when they return, minutes later on a large model. So
:func:`synthesise_isolated` runs ``synthesise`` in a forked child process and waits on it in
short polls, during which the signal handlers run: SIGTERM and Ctrl-C stop the command within a
poll (0.1 s) plus the child's kill, and the command line exits 143 or 130 as usual
(``util.interrupts``). The child ignores SIGINT (the terminal sends it to the whole group; the
parent decides) and is killed when the parent stops waiting, or when the parent dies without
a word (a pool worker that SIGTERM ends at once, a kill: on Linux, ``PR_SET_PDEATHSIG``).
A daemonic process (a ``multiprocessing.Pool`` worker) may not start children: there the stage
runs in the worker itself, without the memory cap, and the pool's parent is what stops it.

Before it starts, :func:`check_fits` estimates the states of the encoding's MDP
(:func:`estimate_states`) and refuses with :class:`StageTooLarge` (exit 2, naming the estimate,
the limit and the fix) when they exceed :data:`DEFAULT_MAX_STATES` (or a given limit); the
child's address space is capped as well (``memory_limit_bytes``), so that an estimate that was
too low ends in a named error, not in the machine's swap.

The allocation encoding's estimate counts its *first/last configurations*: at each stage, per
robot not started, closed, or open with its first and last point, where the open routes' firsts
and lasts are distinct, the points are covered (by the open routes, or by closed robots, one
point each at least), the open routes are at most the points to come, a robot is left unclosed
while points remain, and a type's open robots have their firsts in fleet order (a dynamic
programme over the positions, polynomial in the points). It ignores the battery counters (which
add states) and the order between a type's open and closed robots (which removes some);
on the benchmark's random tables it is 0.6 to 3.3 times Storm's count, from 3 x 12 to 6 x 12
(docs/scale.md), enough to tell a model of thousands of states from one of billions.
"""

from __future__ import annotations

import copyreg
import ctypes
import dataclasses
import itertools
import math
import multiprocessing
import os
import resource
import signal
import sys
import types
from collections.abc import Callable
from typing import Any

from amarl_sim.abstraction.table import AbstractionTable
from amarl_sim.util.errors import ConfigError

#: States above which a monolithic encoding is refused before Storm builds it: Storm's build
#: costs about 120 us and 3 KB per state on the project's 2-core machine (docs/synthesis.md,
#: "Scaling"), so two million states are about four minutes and 6 GB.
DEFAULT_MAX_STATES = 2_000_000
#: Bytes per state of Storm's build with the Python around it, for the memory estimate.
BYTES_PER_STATE = 3_000
#: Seconds between the parent's looks at the child (the signal latency).
POLL_S = 0.1



def _read_only(items: dict) -> types.MappingProxyType:
    return types.MappingProxyType(items)


# Frozen tables and models hold read-only mappings; the child's result crosses a pipe.
copyreg.pickle(types.MappingProxyType, lambda m: (_read_only, (dict(m),)))


class StageTooLarge(ConfigError):
    """A synthesis stage that would not fit in the limits, refused before it starts (or stopped
    by its memory cap)."""


def _intervals(k: int, o: int, c: int) -> int:
    """Sets of ``o`` (first, last) pairs on positions 1..k, distinct firsts and distinct lasts,
    first <= last, leaving at least ``c`` positions that are neither (each closed robot had a
    point); with ``c == 0`` every position lies in some pair's span and position k is a last."""
    cover = c == 0
    dp = {(0, 0, 0): 1}  # (open spans, pairs used, free positions up to c) -> count
    for pos in range(1, k + 1):
        nxt: dict[tuple[int, int, int], int] = {}
        final = pos == k
        for (pend, used, free), n in dp.items():
            opts = []
            if not (final and cover):
                if not cover or pend > 0:
                    opts.append((pend, used, free + 1, 1))  # neither
                opts.append((pend + 1, used + 1, free, 1))  # a first
            if pend > 0:
                opts.append((pend - 1, used, free, pend))  # the last of an open span
                opts.append((pend, used + 1, free, pend))  # a last and a new first
            opts.append((pend, used + 1, free, 1))  # first and last at once
            for p2, u2, f2, w in opts:
                if u2 <= o:
                    key = (p2, u2, min(f2, c))
                    nxt[key] = nxt.get(key, 0) + n * w
        dp = nxt
    return dp.get((0, o, c), 0)


def estimate_states(table: AbstractionTable, encoding: str) -> int:
    """Estimated states of ``encoding``'s MDP for ``table`` (module doc). ``paper``: the
    formula ``(K+1)^R (V+1)^K``; ``sortie``: K + 3 (its counters add some); ``compositional``:
    its largest model, the team model restricted to one allocation (about 2K + 3)."""
    k_points, n_robots = len(table.points), len(table.robots)
    if encoding == "paper":
        return (k_points + 1) ** n_robots * (table.visits + 1) ** k_points
    if encoding in ("sortie", "compositional"):
        return (2 if encoding == "compositional" else 1) * k_points + 3
    counts = [sum(1 for _, t in table.robots if t == rtype) for rtype in table.robot_types]
    total = 3  # the start, the end, the failed state
    for k in range(1, k_points):
        for combo in itertools.product(*[[(s, o) for s in range(n + 1) for o in range(s + 1)]
                                         for n in counts]):
            started = sum(s for s, _ in combo)
            open_ = sum(o for _, o in combo)
            closed = started - open_
            if started == 0 or open_ > k_points - k or closed > n_robots - 1:
                continue
            ways = math.prod(math.comb(s, o) for s, o in combo) * math.factorial(open_)
            ways //= math.prod(math.factorial(o) for _, o in combo)
            total += ways * _intervals(k, open_, closed)
    return total


def check_fits(table: AbstractionTable, encoding: str, max_states: int | None = None) -> int:
    """The estimated states; :class:`StageTooLarge` when over ``max_states``."""
    limit = DEFAULT_MAX_STATES if max_states is None else max_states
    states = estimate_states(table, encoding)
    if states > limit:
        gb = states * BYTES_PER_STATE / 2**30
        raise StageTooLarge(
            f"synthesis of {table.world}", "encoding",
            f"the {encoding} encoding of {len(table.robots)} robots x {len(table.points)} points "
            f"has about {states:,} states (estimate), over the limit of {limit:,} (about "
            f"{gb:.1f} GB and {states * 120e-6 / 60:.0f} min of Storm's build)",
            "use --encoding compositional, whose models grow linearly in the points",
        )
    return states


def _strip(result: Any) -> Any:
    """The result without Storm's schedulers (engine objects that do not cross a pipe)."""
    front = tuple(dataclasses.replace(p, scheduler=None) for p in result.front)
    selected = result.selected and dataclasses.replace(result.selected, scheduler=None)
    return dataclasses.replace(result, front=front, selected=selected)


#: ``prctl``'s option that sends the caller a signal when its parent dies (linux/prctl.h).
_PR_SET_PDEATHSIG = 1


def _die_with_parent(parent: int) -> None:
    """Have the kernel kill this process when ``parent`` dies (Linux; elsewhere nothing): a
    parent killed outright cannot kill its child, which would build on for minutes."""
    if not sys.platform.startswith("linux"):
        return
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # it died before the request was made
        os._exit(1)


def _child(conn: Any, fn: Callable[..., Any], args: tuple, kwargs: dict,
           memory_limit_bytes: int | None, parent: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides on Ctrl-C
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    _die_with_parent(parent)
    if memory_limit_bytes:
        resource.setrlimit(resource.RLIMIT_AS, (memory_limit_bytes, memory_limit_bytes))
    try:
        payload = ("ok", _strip(fn(*args, **kwargs)))
    except MemoryError as exc:
        payload = ("memory", repr(exc))
    except BaseException as exc:  # noqa: BLE001 - forwarded to the parent, which raises it
        payload = ("error", exc)
        if "bad_alloc" in repr(exc) or "bad alloc" in repr(exc):
            payload = ("memory", repr(exc))
    try:
        conn.send(payload)
    except Exception as exc:  # noqa: BLE001 - an exception that does not pickle
        conn.send(("error", RuntimeError(f"{type(payload[1]).__name__}: {payload[1]} ({exc})")))
    conn.close()


def run_isolated(fn: Callable[..., Any], *args: Any, memory_limit_bytes: int | None = None,
                 what: str = "synthesis", **kwargs: Any) -> Any:
    """``fn(*args, **kwargs)`` in a forked child the caller waits on (module doc); its return
    value with Storm's schedulers removed. Exceptions in the child are raised here.

    Raises:
        StageTooLarge: the child ran out of its address space (``memory_limit_bytes``).
        RuntimeError: the child died without an answer (killed from outside).
    """
    if multiprocessing.current_process().daemon:
        # A daemonic process (a ``multiprocessing.Pool`` worker: the runtime benchmark's runs)
        # may not start children, so the stage runs here; the pool's parent is what stops it.
        return fn(*args, **kwargs)
    ctx = multiprocessing.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)
    child = ctx.Process(target=_child,
                        args=(send, fn, args, kwargs, memory_limit_bytes, os.getpid()),
                        daemon=True)
    for stream in (sys.stdout, sys.stderr):  # the child flushes its copy of them on exit
        if stream is not None:
            stream.flush()
    child.start()
    send.close()
    try:
        while not recv.poll(POLL_S):
            if not child.is_alive() and not recv.poll(0):
                raise RuntimeError(f"{what}: its process ended without an answer (exit "
                                   f"{child.exitcode}); was it killed for memory?")
        kind, value = recv.recv()
    finally:
        if child.is_alive():
            child.kill()
        child.join()
        recv.close()
    if kind == "ok":
        return value
    if kind == "memory":
        limit = f"{memory_limit_bytes / 2**30:.1f} GB" if memory_limit_bytes else "its memory"
        raise StageTooLarge(what, "memory", f"Storm ran out of {limit} ({value})",
                            "use --encoding compositional, or a machine with more memory")
    raise value


def _proc_kb(path: str, key: str) -> int | None:
    try:
        with open(path) as fh:
            for line in fh:
                if line.startswith(key):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def available_memory_bytes() -> int | None:
    """MemAvailable of /proc/meminfo, or None where there is none."""
    return _proc_kb("/proc/meminfo", "MemAvailable:")


def child_memory_cap_bytes() -> int | None:
    """The child's address-space cap: what this process maps now (the child starts with it:
    libraries, and torch's where loaded) plus 90 % of the memory available; None where the
    system does not say."""
    free, mapped = available_memory_bytes(), _proc_kb("/proc/self/status", "VmSize:")
    if free is None or mapped is None:
        return None
    return mapped + int(0.9 * free)


def synthesise_isolated(table: AbstractionTable, encoding: str = "allocation",
                        select: str = "min-risk", *, max_states: int | None = None,
                        **kwargs: Any) -> Any:
    """``synthesise(table, encoding, select, **kwargs)``, checked against the state limit
    first, then run in a child process that may grow by 90 % of the memory available now
    (module doc)."""
    from amarl_sim.synthesis.pipeline import synthesise

    check_fits(table, str(encoding), max_states)
    return run_isolated(synthesise, table, encoding, select,
                        memory_limit_bytes=child_memory_cap_bytes(),
                        what=f"synthesis of {table.world}", **kwargs)


__all__ = [
    "DEFAULT_MAX_STATES",
    "StageTooLarge",
    "check_fits",
    "estimate_states",
    "run_isolated",
    "synthesise_isolated",
]

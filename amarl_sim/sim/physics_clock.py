"""How much of a run is Bullet's own physics step: every step of this process, timed.

A run's time against the time of its physics steps is the ratio issue 30 sets targets on
(training within 1.35 times its physics, the whole paper within 1.45 times its physics over
the workers), measured as a ratio so that it holds from machine to machine. Steps are made in
two places, and :class:`PhysicsClock` times both:

- the Python's ``pybullet.stepSimulation`` (``PlantSim.step`` looks it up at each call), by a
  wrapper reading this thread's CPU clock and the wall clock around each call;
- the compiled loop's steps of Bullet's C API (amarl_sim/sim/compiled.py), by the thread's CPU
  clock around each, through ``CompiledLoop.step_timer``.

Each timer costs a little per step outside what it times (:func:`python_overhead_s`,
:func:`compiled_overhead_s`, measured around nothing); a caller takes it out of the run's time.

A sweep's workers time their runs where ``$AMARL_PHYSICS_CLOCK`` names a folder
(:func:`timed_run`, called by ``reproduce``'s worker): one JSON file per run there, with its
wall and CPU time and its physics steps' (``benchmarks/paper_floor.py`` sums them).
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import re
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from amarl_sim.sim.physics import p as pybullet  # the one module of sim/ importing it
from amarl_sim.util.cachefile import write_text_atomic

#: A folder there: every run of a sweep's workers writes its physics clock's figures to it.
PHYSICS_CLOCK_ENV = "AMARL_PHYSICS_CLOCK"


class PhysicsClock:
    """Times every physics step of this process while entered (one clock at a time).

    ``python_s`` / ``python_cpu_s``: wall and thread CPU seconds inside the Python's
    ``stepSimulation`` calls, ``python_steps`` of them; ``compiled_cpu_s``: thread CPU seconds
    inside the compiled loop's steps, ``compiled_steps`` of them (its wall time is not read:
    the thread makes them, so it is taken as their CPU time)."""

    _active: PhysicsClock | None = None

    def __init__(self) -> None:
        self.python_s = self.python_cpu_s = 0.0
        self.python_steps = 0
        self._kernel = np.zeros(2)
        self._orig = None

    @property
    def compiled_cpu_s(self) -> float:
        return float(self._kernel[0])

    @property
    def compiled_steps(self) -> int:
        return int(self._kernel[1])

    @property
    def steps(self) -> int:
        return self.python_steps + self.compiled_steps

    @property
    def cpu_s(self) -> float:
        """Thread CPU seconds in every physics step."""
        return self.python_cpu_s + self.compiled_cpu_s

    @property
    def wall_s(self) -> float:
        """Wall seconds in every physics step (the compiled loop's by their CPU time)."""
        return self.python_s + self.compiled_cpu_s

    def _wrap(self, orig):
        clock, cpu_clock = time.perf_counter, time.thread_time

        def timed(*args, **kwargs):
            c, t = cpu_clock(), clock()
            out = orig(*args, **kwargs)
            self.python_s += clock() - t
            self.python_cpu_s += cpu_clock() - c
            self.python_steps += 1
            return out

        return timed

    def __enter__(self) -> PhysicsClock:
        if PhysicsClock._active is not None:
            raise RuntimeError("a PhysicsClock is already timing this process's steps")
        from amarl_sim.sim import compiled

        PhysicsClock._active = self
        self._orig = pybullet.stepSimulation
        pybullet.stepSimulation = self._wrap(self._orig)
        compiled.CompiledLoop.step_timer = self._kernel
        return self

    def __exit__(self, *exc: object) -> None:
        from amarl_sim.sim import compiled

        pybullet.stepSimulation = self._orig
        compiled.CompiledLoop.step_timer = None
        PhysicsClock._active = None

    def figures(self) -> dict[str, float | int]:
        return {"python_s": self.python_s, "python_cpu_s": self.python_cpu_s,
                "python_steps": self.python_steps, "compiled_cpu_s": self.compiled_cpu_s,
                "compiled_steps": self.compiled_steps}


def python_overhead_s(calls: int = 4000, repeats: int = 7) -> tuple[float, float]:
    """(wall, CPU) seconds the Python step's wrapper adds to one call outside what it times,
    measured around a call that does nothing: the least of ``repeats`` measurements, as other
    jobs on the machine only ever add to one."""
    def nothing(*args, **kwargs):
        return None

    best_wall = best_cpu = float("inf")
    for _ in range(repeats):
        probe = PhysicsClock()
        timed = probe._wrap(nothing)
        t, c = time.perf_counter(), time.process_time()
        for _ in range(calls):
            timed(physicsClientId=0)
        wall, cpu = time.perf_counter() - t, time.process_time() - c
        t, c = time.perf_counter(), time.process_time()
        for _ in range(calls):
            nothing(physicsClientId=0)
        wall0, cpu0 = time.perf_counter() - t, time.process_time() - c
        best_wall = min(best_wall, (wall - wall0 - probe.python_s) / calls)
        best_cpu = min(best_cpu, (cpu - cpu0 - probe.python_cpu_s) / calls)
    return max(0.0, best_wall), max(0.0, best_cpu)


def compiled_overhead_s(calls: int = 20000, repeats: int = 7) -> float:
    """CPU seconds the compiled loop's step timer adds to one step outside what it times (its
    two clock readings, around nothing here): the least of ``repeats``; 0 without numba."""
    from amarl_sim.sim import compiled

    if compiled.UNAVAILABLE:
        return 0.0
    pairs = _clock_pairs()
    pairs(10, np.zeros(2, np.int64))  # compiled before it is timed
    best = float("inf")
    for _ in range(repeats):
        c = time.thread_time()
        inside = pairs(calls, np.zeros(2, np.int64))
        best = min(best, (time.thread_time() - c - inside) / calls)
    return max(0.0, best)


@functools.cache
def _clock_pairs():
    """A jitted loop of the compiled loop's clock readings around nothing."""
    from numba import njit

    from amarl_sim.sim import bullet

    @njit
    def pairs(calls, timespec):
        inside = 0.0
        for _ in range(calls):
            c0 = bullet.thread_cpu_s(timespec)
            inside += bullet.thread_cpu_s(timespec) - c0
        return inside

    return pairs


@functools.cache
def _timer_costs() -> tuple[float, float, float]:
    """The timers' own costs per step, measured once per process (a sweep's worker runs many
    runs)."""
    return (*python_overhead_s(), compiled_overhead_s())


@contextlib.contextmanager
def timed_run(name: str, folder: str | Path | None = None) -> Iterator[PhysicsClock | None]:
    """Time the block's physics where ``folder`` (default ``$AMARL_PHYSICS_CLOCK``) is given:
    on success, ``<folder>/<name>.<pid>.json`` holds the block's wall and process CPU seconds,
    the clock's :meth:`~PhysicsClock.figures` and the timers' own costs per step (one file per
    run and process: a resumed run writes another). Without a folder, nothing is timed."""
    folder = folder if folder is not None else os.environ.get(PHYSICS_CLOCK_ENV) or None
    if folder is None:
        yield None
        return
    with PhysicsClock() as clock:
        t, c = time.perf_counter(), time.process_time()
        yield clock
        wall, cpu = time.perf_counter() - t, time.process_time() - c
    over_wall, over_cpu, over_compiled = _timer_costs()
    figures = {"name": name, "pid": os.getpid(), "wall_s": wall, "cpu_s": cpu,
               **clock.figures(),
               "timer_us": {"python_wall": 1e6 * over_wall, "python_cpu": 1e6 * over_cpu,
                            "compiled_cpu": 1e6 * over_compiled}}
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", name)
    write_text_atomic(out / f"{safe}.{os.getpid()}.json", json.dumps(figures, indent=1) + "\n")

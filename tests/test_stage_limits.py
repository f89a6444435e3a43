"""Long synthesis stages: refused before they start when too large, stopped by a signal within
seconds while Storm builds (``synthesis.stage_limits``)."""

from __future__ import annotations

import itertools
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from amarl_sim.abstraction.table import DEPOT, AbstractionTable, DwellCost, OptionCost
from amarl_sim.synthesis.stage_limits import (
    StageTooLarge,
    check_fits,
    estimate_states,
    run_isolated,
    synthesise_isolated,
)

ROOT = Path(__file__).resolve().parents[1]


def ring(n_robots: int, n_points: int, budget_tight: bool = True) -> AbstractionTable:
    """Points on a circle around the depot; runners and, from 3 robots, one scutum."""
    points = tuple(f"p{i + 1}" for i in range(n_points))
    where = {DEPOT: (0.0, 0.0)} | {
        p: (8 * math.cos(2 * math.pi * i / n_points), 12 + 8 * math.sin(2 * math.pi * i / n_points))
        for i, p in enumerate(points)}
    robots = tuple((f"robot_{i}", "scutum" if n_robots >= 3 and i == n_robots - 1 else "runner")
                   for i in range(n_robots))
    legs, dwell = {}, {}
    scale = 6.0 * n_robots / n_points if budget_tight else 1.0
    for t, (fe, fr) in {"runner": (1.0, 1.0), "scutum": (1.5, 0.2)}.items():
        for a, b in itertools.permutations((DEPOT, *points), 2):
            d = math.dist(where[a], where[b])
            legs[(t, a, b)] = OptionCost(t, a, b, round(0.05 * scale * fe * d, 4),
                                         round(1e-4 * fr * d, 7), d, 1.0)
        for p in points:
            dwell[(t, p)] = DwellCost(t, p, round(fe * 0.2 * scale, 4), round(fr * 1e-3, 7), 4.0)
    return AbstractionTable("ring", points, robots, 3, 0.3, 25.0, legs, dwell)


@pytest.mark.parametrize("n_robots,n_points", [(2, 4), (3, 6), (4, 6), (4, 8)])
def test_the_estimate_is_within_a_factor_of_three_of_storms_count(n_robots, n_points):
    from amarl_sim.synthesis import storm
    from amarl_sim.synthesis.prism import write_model

    table = ring(n_robots, n_points)
    built = storm.build(write_model(table, "allocation"))
    estimate = estimate_states(table, "allocation")
    assert built.nr_states / 3 <= estimate <= 3 * built.nr_states, (estimate, built.nr_states)


def test_a_model_too_large_is_refused_before_storm_starts():
    table = ring(6, 24)
    start = time.perf_counter()
    with pytest.raises(StageTooLarge, match=r"about [\d,]+ states \(estimate\).*compositional"):
        synthesise_isolated(table, "allocation")
    assert time.perf_counter() - start < 5.0  # the estimate, not a build
    assert check_fits(table, "compositional") < 100  # linear in the points
    with pytest.raises(StageTooLarge, match="paper encoding"):
        check_fits(ring(3, 8), "paper")
    assert StageTooLarge.exit_code == 2


def test_the_isolated_result_is_the_direct_one():
    from amarl_sim.synthesis import synthesise

    table = ring(3, 5)
    direct = synthesise(table, "allocation")
    isolated = synthesise_isolated(table, "allocation")
    assert isolated.allocation.to_dict() == direct.allocation.to_dict()
    assert isolated.model.text == direct.model.text
    assert isolated.selected.scheduler is None  # Storm's objects stay in the child


def _raise_config():
    raise StageTooLarge("here", "field", "a problem", "a fix")


def _synthesis_in_a_pool_worker(n_points: int) -> tuple[dict, bool]:
    import multiprocessing

    result = synthesise_isolated(ring(2, n_points), "allocation")
    return result.allocation.to_dict(), multiprocessing.current_process().daemon


def test_a_pool_worker_which_may_not_have_children_synthesises_in_itself():
    """A ``multiprocessing.Pool`` worker is daemonic and may start no process: the runtime
    benchmark's monitored runs re-synthesise in such workers, so the stage runs in the worker
    (its pool's parent stops it) and gives the isolated result."""
    import multiprocessing

    from amarl_sim.synthesis import synthesise

    with multiprocessing.get_context("fork").Pool(1) as pool:
        allocation, daemonic = pool.apply(_synthesis_in_a_pool_worker, (4,))
    assert daemonic
    assert allocation == synthesise(ring(2, 4), "allocation").allocation.to_dict()


def test_a_child_over_its_memory_cap_ends_in_a_named_error():
    from amarl_sim.synthesis.stage_limits import _proc_kb, child_memory_cap_bytes

    mapped = _proc_kb("/proc/self/status", "VmSize:")
    assert child_memory_cap_bytes() > mapped
    with pytest.raises(StageTooLarge, match="memory: Storm ran out of"):
        run_isolated(lambda: bytearray(2**31), memory_limit_bytes=mapped + 2**28)


def test_errors_in_the_child_arrive_as_themselves():
    with pytest.raises(StageTooLarge, match="here: field: a problem"):
        run_isolated(_raise_config)


DRIVER = """
import os, sys, time
sys.path.insert(0, {root!r}); sys.path.insert(0, {tests!r})
from amarl_sim.util import interrupts
from amarl_sim.synthesis.stage_limits import run_isolated
from test_stage_limits import ring

def slow_build(pid_file):
    from amarl_sim.synthesis import storm
    from amarl_sim.synthesis.prism import write_model
    open(pid_file, "w").write(str(os.getpid()))
    storm.build(write_model(ring(3, 6), "paper"))  # 1.4 million states: tens of seconds in C++
    return "built"

try:
    with interrupts.sigterm_raises():
        run_isolated(slow_build, sys.argv[1])
    print("finished")
except (KeyboardInterrupt, interrupts.Terminated) as exc:
    print("interrupted", flush=True)
    sys.exit(interrupts.EXIT_SIGTERM if isinstance(exc, interrupts.Terminated) else interrupts.EXIT_SIGINT)
"""


@pytest.mark.parametrize("sig,code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_during_storms_build_stops_the_command_within_seconds(tmp_path, sig, code):
    pid_file = tmp_path / "child.pid"
    script = tmp_path / "driver.py"
    script.write_text(DRIVER.format(root=str(ROOT), tests=str(ROOT / "tests")))
    from test_interrupts import _as_from_a_shell

    # the command's signals as a shell gives them: a test run before this one in the same
    # worker may have left SIGINT blocked or ignored, and the driver would inherit that
    proc = subprocess.Popen([sys.executable, str(script), str(pid_file)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_as_from_a_shell)
    deadline = time.time() + 60
    while not pid_file.exists() or not pid_file.read_text():
        assert time.time() < deadline and proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    time.sleep(1.5)  # Storm is parsing and building now
    sent = time.perf_counter()
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=30)
    waited = time.perf_counter() - sent
    assert proc.returncode == code, (out, err)
    assert "interrupted" in out and "finished" not in out
    assert waited < 3.0, waited
    child = int(pid_file.read_text())
    time.sleep(0.2)
    with pytest.raises(ProcessLookupError):
        os.kill(child, 0)  # Storm's process is gone with the command

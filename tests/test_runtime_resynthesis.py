"""The runtime monitor's re-synthesis: Storm in a child process the run waits on, so that a
signal stops the run within seconds, and a model over the state limit is refused by name
(``runtime.adapt.synthesise_change`` through ``synthesis.stage_limits``)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from amarl_sim.runtime.adapt import TableChange, cpu_clock, synthesise_change
from amarl_sim.synthesis.stage_limits import run_isolated

ROOT = Path(__file__).resolve().parents[1]

DRIVER = """
import sys
sys.path.insert(0, {root!r}); sys.path.insert(0, {tests!r})
from amarl_sim.runtime.adapt import TableChange, synthesise_change
from amarl_sim.util import interrupts
from test_stage_limits import ring

# 1.4 million states in the paper encoding: tens of seconds of Storm's build
change = TableChange(ring(3, 6), (), (), "a test")
if sys.argv[1] == "worker":  # a pool worker's SIGTERM: the default, the process ends at once
    synthesise_change(change, encoding="paper")
    print("finished")
    sys.exit(0)
try:
    with interrupts.sigterm_raises():  # as the command line runs `amarl train`
        synthesise_change(change, encoding="paper")
    print("finished")
except (KeyboardInterrupt, interrupts.Terminated) as exc:
    print("interrupted", flush=True)
    sys.exit(interrupts.EXIT_SIGTERM if isinstance(exc, interrupts.Terminated)
             else interrupts.EXIT_SIGINT)
"""


def _children(pid: int) -> list[int]:
    """The processes ``pid``'s main thread started and that still run (Linux's /proc)."""
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except FileNotFoundError:
        return []
    return [int(c) for c in text.split()]


def _gone(pid: int, within_s: float) -> bool:
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        try:  # a zombie of this test's own process tree counts as gone
            if Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] == "Z":
                return True
        except FileNotFoundError:
            return True
        time.sleep(0.05)
    return False


@pytest.mark.parametrize("mode,sig,code", [("command", signal.SIGTERM, 143),
                                           ("command", signal.SIGINT, 130),
                                           ("worker", signal.SIGTERM, -signal.SIGTERM)])
def test_a_signal_during_a_re_synthesis_stops_it_within_seconds(tmp_path, mode, sig, code):
    """SIGTERM and Ctrl-C during the re-synthesis's Storm build end the run's process within
    seconds with the README's codes, and Storm's process with it; a reproduce worker that
    SIGTERM ends outright takes Storm's process with it too."""
    from test_interrupts import _as_from_a_shell

    script = tmp_path / "driver.py"
    script.write_text(DRIVER.format(root=str(ROOT), tests=str(ROOT / "tests")))
    proc = subprocess.Popen([sys.executable, str(script), mode], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_as_from_a_shell)
    deadline = time.monotonic() + 60
    while not (storm := _children(proc.pid)):
        # Storm in the run's own process: no child ever appears, and the build runs to its end
        assert time.monotonic() < deadline and proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    try:
        time.sleep(1.5)  # Storm is parsing and building now
        sent = time.perf_counter()
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=30)  # a Storm process left holds its pipes open
        waited = time.perf_counter() - sent
        assert proc.returncode == code, (out, err)
        assert "finished" not in out
        assert mode == "worker" or "interrupted" in out
        assert waited < 3.0, waited
        assert all(_gone(pid, 2.0) for pid in storm), storm  # Storm's process went with the run
    finally:
        for pid in [proc.pid, *storm]:  # none is left running, whatever failed
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        proc.wait()


def test_a_re_synthesis_over_the_state_limit_finds_no_allocation_and_says_why():
    """The run goes on to its end as after an infeasible re-synthesis (``no-safe-allocation``,
    the team in the dock), the reason the state limit, within a second, not Storm's build."""
    from test_stage_limits import ring

    change = TableChange(ring(6, 24), ("a change",), (), "a test")
    start = time.perf_counter()
    res = synthesise_change(change)  # the allocation encoding: about 4e10 states
    assert time.perf_counter() - start < 5.0
    assert not res.feasible and res.change.table.world == "ring"
    assert res.note.startswith("the re-synthesis did not fit: synthesis of ring: encoding: ")
    assert "states (estimate), over the limit of 2,000,000" in res.note
    assert "(fix: use --encoding compositional" in res.note


def test_a_re_synthesis_gives_the_in_process_result_and_counts_storms_cpu_time():
    from test_stage_limits import ring

    from amarl_sim.synthesis import synthesise

    table = ring(3, 5)
    res = synthesise_change(TableChange(table, (), (), "a test"))
    direct = synthesise(table, battery_resolution_pct=0.1)
    assert res.feasible and res.allocation.to_dict() == direct.allocation.to_dict()
    assert res.cpu_seconds > 0 and res.seconds > 0


def _spin(cpu_s: float) -> None:
    start = time.process_time()
    while time.process_time() - start < cpu_s:
        pass
    raise ValueError("spun")


def test_the_cpu_clock_counts_the_child_that_ran_storm():
    """``Resynthesis.cpu_seconds`` stays Storm's CPU time now that Storm runs in a child."""
    c0, own0 = cpu_clock(), time.process_time()
    with pytest.raises(ValueError, match="spun"):
        run_isolated(_spin, 0.4)
    assert cpu_clock() - c0 >= 0.4
    assert time.process_time() - own0 < 0.2  # the parent waited, it did not compute

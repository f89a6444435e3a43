"""The physics clock (amarl_sim/sim/physics_clock.py): every physics step of a mission timed,
by either control loop; a sweep's workers writing each run's figures where
``$AMARL_PHYSICS_CLOCK`` asks, with the records as without; benchmarks/paper_floor.py's sums.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pybullet
import pytest

from amarl_sim.abstraction.derive import SoloCalibrationSettings
from amarl_sim.sim import compiled as compiled_mod
from amarl_sim.sim import mission as mission_mod
from amarl_sim.sim.physics_clock import PHYSICS_CLOCK_ENV, PhysicsClock, timed_run

ROOT = Path(__file__).resolve().parents[1]
ROUTES_C = {"robot_0": ["p1", "p3", "depot"], "robot_1": ["p2", "p4", "depot"]}


@pytest.mark.parametrize("compiled", [True, False])
def test_every_step_of_a_mission_is_timed(plant_c, compiled: bool) -> None:
    # numba is a dependency: the compiled loop is there wherever the package installed.
    assert compiled_mod.UNAVAILABLE is None
    step = pybullet.stepSimulation
    with PhysicsClock() as clock:
        rep = mission_mod.run_routes(plant_c.world, plant_c.fleet, plant_c.option_paths,
                                     ROUTES_C, seed=1, compiled=compiled)
    assert pybullet.stepSimulation is step and compiled_mod.CompiledLoop.step_timer is None
    assert clock.steps == rep["physics_steps"] > 0
    if compiled:
        # Most ticks are plain: the compiled loop steps them, the Python the rest.
        assert clock.compiled_steps > 0.5 * clock.steps and clock.python_steps > 0
    else:
        assert clock.compiled_steps == 0 and clock.compiled_cpu_s == 0.0
    assert 0.0 < clock.cpu_s <= rep["wall_time_s"] + 0.05
    with PhysicsClock(), pytest.raises(RuntimeError, match="already timing"):
        PhysicsClock().__enter__()


def test_no_folder_times_nothing(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.delenv(PHYSICS_CLOCK_ENV, raising=False)
    step = pybullet.stepSimulation
    with timed_run("a run") as clock:
        assert clock is None and pybullet.stepSimulation is step
    with timed_run("a/run", tmp_path / "clock") as clock:
        assert clock is not None
    (written,) = (tmp_path / "clock").iterdir()
    assert written.name.startswith("a_run.")
    got = json.loads(written.read_text())
    assert got["name"] == "a/run" and got["python_steps"] == got["compiled_steps"] == 0
    assert set(got["timer_us"]) == {"python_wall", "python_cpu", "compiled_cpu"}


def test_a_sweep_times_its_runs_where_asked_and_records_the_same(tmp_path: Path,
                                                                 monkeypatch) -> None:
    from amarl_sim.experiments import reproduce
    from amarl_sim.experiments.records import bundle

    grid = dict(world="C", learners=("iql",), seeds=1, episodes=1, methods=("rl", "amarl"),
                calibration=SoloCalibrationSettings(rollouts=1), progress=False)
    plain = tmp_path / "plain"
    monkeypatch.delenv(PHYSICS_CLOCK_ENV, raising=False)
    reproduce.run(reproduce.ReproduceConfig(**grid, workers=1, out=str(plain)))
    clock = tmp_path / "clock"
    monkeypatch.setenv(PHYSICS_CLOCK_ENV, str(clock))
    timed = tmp_path / "timed"
    reproduce.run(reproduce.ReproduceConfig(**grid, workers=2, out=str(timed)))
    assert bundle(timed).read_bytes() == bundle(plain).read_bytes()
    files = sorted(clock.iterdir())
    assert [f.name.split(".")[0] for f in files] == ["C__amarl__iql__seed0",
                                                      "C__rl__iql__seed0"]
    for f in files:
        got = json.loads(f.read_text())
        physics = got["python_s"] + got["compiled_cpu_s"]
        assert got["python_steps"] + got["compiled_steps"] > 1000
        assert 0.0 < physics < got["wall_s"]


def test_paper_floor_sums_the_runs_and_takes_out_the_timers() -> None:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from paper_floor import floor_figures

    def clock(python_s, compiled_s, py_steps, co_steps, wall, cpu):
        return {"python_s": python_s, "python_cpu_s": python_s, "compiled_cpu_s": compiled_s,
                "python_steps": py_steps, "compiled_steps": co_steps, "wall_s": wall,
                "cpu_s": cpu, "timer_us": {"python_wall": 1.0, "python_cpu": 0.5,
                                            "compiled_cpu": 0.1}}

    f = floor_figures([clock(1.0, 3.0, 100_000, 1_000_000, 7.0, 6.0),
                       clock(2.0, 0.0, 200_000, 0, 4.0, 4.0)], workers=2)
    assert f["physics_s"] == pytest.approx(6.0) and f["floor_s"] == pytest.approx(3.0)
    assert f["steps"] == 1_300_000 and f["compiled_steps"] == 1_000_000
    # Timers: 0.1 s + 0.1 s (wall) of the first, 0.2 s of the second.
    assert f["timers_s"] == pytest.approx(0.4)
    assert f["runs_s"] == pytest.approx(11.0 - 0.4)
    assert f["runs_cpu_s"] == pytest.approx(10.0 - (0.05 + 0.1) - 0.1)

"""Backends of a sweep: the local pool and Ray give the same records, a worker that dies is
retried, a worker's error arrives as the error it was, a folder takes one sweep at a time,
and a run folder can be moved and resumed.

Ray runs here as a local Ray (one per module, two CPUs); ``docs/cluster.md`` runs a cluster.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import pickle
import pkgutil
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import amarl_sim
from amarl_sim.abstraction.derive import SoloCalibrationSettings
from amarl_sim.util.errors import ConfigError

#: The tiny grid: Map C, one learner, RL and AMARL, 3 episodes; AMARL's table from the cheapest
#: calibration (one solo drive per option, cached for the session by the first grid).
GRID = dict(world="C", learners=("iql",), seeds=1, episodes=3, methods=("rl", "amarl"),
            calibration=SoloCalibrationSettings(rollouts=1))


def _samples() -> list[BaseException]:
    """One of each exception this project defines, with every field set."""
    from amarl_sim.abstraction.table import MissingLegError
    from amarl_sim.planning.ompl_planner import PlanningError
    from amarl_sim.runtime.adapt import _NoRobots
    from amarl_sim.synthesis.allocation import Infeasibility, InfeasibleError
    from amarl_sim.synthesis.stage_limits import StageTooLarge
    from amarl_sim.synthesis.storm import RecheckError
    from amarl_sim.util.errors import (
        BackendError,
        FolderInUseError,
        NoSafePolicyError,
        WorkerLostError,
    )
    from amarl_sim.util.interrupts import Terminated

    return [
        ConfigError("map_c.yaml", "mission.max_risk", "must be > 0", "e.g. 0.1"),
        NoSafePolicyError(
            "map_b.yaml",
            "mission.max_risk",
            "no safe policy: risk 0.3",
            "raise mission.max_risk to at least 0.3",
        ),
        FolderInUseError("runs/map_c", "pid 12 on node1, since 2026-01-01 10:00:00: amarl paper"),
        BackendError("a local Ray did not start", "use --backend local"),
        WorkerLostError("C__rl__iql__seed0", "the worker was killed"),
        InfeasibleError(
            Infeasibility(("team risk above 0.1",), best_risk=0.2, best_min_battery_left_pct=12.5)
        ),
        MissingLegError("no leg runner p1 -> p9", ("runner", "p1", "p9")),
        PlanningError("no path from (1, 1) to (3, 4)"),
        RecheckError("Storm and the re-check disagree"),
        StageTooLarge("synthesis of C", "encoding", "about 3,000,000 states (estimate)",
                      "use --encoding compositional"),
        _NoRobots(["robot_0", "robot_1"]),
        Terminated(),  # last: the tests of errors inside runs leave it out
    ]


def _project_exceptions() -> set[type]:
    found = set()
    for info in pkgutil.walk_packages(amarl_sim.__path__, "amarl_sim."):
        module = importlib.import_module(info.name)
        for obj in vars(module).values():
            if (isinstance(obj, type) and issubclass(obj, BaseException)
                    and obj.__module__ == module.__name__):
                found.add(obj)
    return found


def _same_error(a: BaseException, b: BaseException) -> bool:
    return type(a) is type(b) and str(a) == str(b) and a.args == b.args and vars(a) == vars(b)


def test_every_project_exception_crosses_a_pickle_as_it_was() -> None:
    samples = _samples()
    # A new exception class must join the samples (and so be shown to pickle).
    assert {type(e) for e in samples} == _project_exceptions()
    for e in samples:
        back = pickle.loads(pickle.dumps(e))
        assert _same_error(e, back), (e, back)


def _raise(error: BaseException) -> None:
    raise error


@pytest.fixture(scope="module")
def local_ray():
    """A local Ray for this module's tests (the backend uses the one it finds)."""
    import ray
    from ray import cloudpickle

    from amarl_sim.experiments.backends import _init_ray

    # This module is not importable in Ray's workers (pytest put it on the path): send its
    # functions by value.
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    _init_ray(ray, 2, None)
    yield ray
    ray.shutdown()


@pytest.mark.parametrize("backend", ["local", "ray"])
def test_a_worker_error_arrives_as_the_error_it_was(backend: str, request) -> None:
    from amarl_sim.experiments.backends import run_tasks

    if backend == "ray":
        request.getfixturevalue("local_ray")
    for error in _samples()[:-1]:  # Terminated is raised by a signal in the command, not a run
        with pytest.raises(type(error)) as caught:
            run_tasks(_raise, [error], backend=backend, workers=2)
        assert _same_error(error, caught.value), (error, caught.value)


def _bundle(folder: Path) -> bytes:
    from amarl_sim.experiments.records import bundle

    return bundle(folder).read_bytes()


@pytest.fixture(scope="module")
def reference(tmp_path_factory, plant_c) -> bytes:
    """The tiny grid's records, run in this process (``--workers 1``), never interrupted."""
    from amarl_sim.experiments import reproduce

    out = tmp_path_factory.mktemp("reference") / "grid"
    reproduce.run(reproduce.ReproduceConfig(**GRID, workers=1, out=str(out), progress=False))
    return _bundle(out)


@pytest.mark.parametrize("backend", ["local", "ray"])
def test_a_killed_worker_is_retried_and_the_records_are_the_same(
    backend: str, request, tmp_path: Path, reference: bytes, monkeypatch, capsys
) -> None:
    from amarl_sim.experiments import reproduce
    from amarl_sim.experiments.train import TEST_EXIT_AFTER_EPISODE, TEST_EXIT_MARKER

    if backend == "ray":
        request.getfixturevalue("local_ray")
    marker = tmp_path / "exited"
    monkeypatch.setenv(TEST_EXIT_AFTER_EPISODE, "1")
    monkeypatch.setenv(TEST_EXIT_MARKER, str(marker))
    out = tmp_path / "grid"
    reproduce.run(reproduce.ReproduceConfig(**GRID, workers=2, out=str(out), backend=backend))
    assert marker.exists()  # a worker did exit after its first episode
    assert _bundle(out) == reference
    log = (out / "grid.log").read_text()
    for run in ("C__rl__iql__seed0", "C__amarl__iql__seed0"):
        assert f"{run}: episode 3/3" in log and f"{run}: finished" in log
    if backend == "local":
        assert "a worker process died; resubmitting" in log
    else:
        assert "ray: 1 node(s), 2 CPUs" in log
    # The grid's bar, last drawn: episodes of all runs, the rate, the runs done.
    bars = [line for line in capsys.readouterr().err.replace("\r", "\n").splitlines()
            if line.startswith("map C:")]
    assert "6/6" in bars[-1] and "runs 2/2 done" in bars[-1], bars[-1]
    assert "ep/s" in bars[-1] or "s/ep" in bars[-1], bars[-1]  # tqdm shows the slower as s/ep


@pytest.mark.parametrize("backend", ["local", "ray"])
def test_a_worker_error_stops_the_command_named(backend: str, request, tmp_path: Path, capsys,
                                                plant_c) -> None:
    from amarl_sim import cli

    if backend == "ray":
        # The module's Ray, which the command uses: a second Ray on a busy 2-core machine can
        # miss Ray's 30 s start-up limit.
        request.getfixturevalue("local_ray")
    out = tmp_path / "grid"
    bad = out / "runs" / "C__rl__iql__seed0" / "episodes.csv"
    bad.parent.mkdir(parents=True)
    bad.write_text("not,a,record\n1,2,3\n")  # read by the run, in its worker
    argv = ["reproduce", "C", "--learners", "iql", "--methods", "rl", "--seeds", "2",
            "--episodes", "1", "--workers", "2", "--backend", backend, "--out", str(out)]
    code = cli.main(argv)
    err = capsys.readouterr().err
    assert code == 2, err[-2000:]
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert last == f"amarl: error: {bad}: episode: not the records this program writes (fix: " \
                   "delete the run folder to start afresh)", last


def test_a_run_folder_of_other_settings_stops_the_grid_before_any_worker(tmp_path: Path,
                                                                         plant_c) -> None:
    from amarl_sim.experiments import reproduce

    out = tmp_path / "grid"
    folder = out / "runs" / "C__rl__iql__seed1"
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps({"episodes": 7}))
    with pytest.raises(ConfigError, match="this folder holds a run with other settings"):
        reproduce.run(reproduce.ReproduceConfig(world="C", learners=("iql",), methods=("rl",),
                                                seeds=2, episodes=1, out=str(out),
                                                progress=False))
    assert sorted(p.name for p in (out / "runs").iterdir()) == ["C__rl__iql__seed1"]
    assert not (out / "grid.log").exists()


def test_a_second_sweep_into_the_same_folder_is_refused(tmp_path: Path, plant_c) -> None:
    out = tmp_path / "grid"
    args = [sys.executable, "-m", "amarl_sim.cli", "reproduce", "C", "--learners", "iql",
            "--methods", "rl", "--seeds", "1", "--episodes", "200", "--workers", "1",
            "--out", str(out)]
    first = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        t0 = time.monotonic()
        while not (out / ".lock.owner.json").exists():
            assert first.poll() is None, first.stderr.read()
            assert time.monotonic() - t0 < 120, "the first sweep never took its folder"
            time.sleep(0.05)
        second = subprocess.run(args, capture_output=True, text=True)
        assert second.returncode == 2
        last = second.stderr.strip().splitlines()[-1]
        assert last.startswith(f"amarl: error: {out}: (lock): another sweep is writing into "
                               f"this folder: pid {first.pid} on "), last
    finally:
        # SIGTERM, which the command handles whatever it inherited (a shell's background job
        # starts with SIGINT ignored).
        first.send_signal(signal.SIGTERM)
        first.wait(timeout=180)  # a second on idle cores; minutes on a machine busy with others
    assert first.returncode == 143
    assert not (out / ".lock.owner.json").exists()


def test_a_moved_run_folder_resumes(tmp_path: Path, plant_c, monkeypatch) -> None:
    from amarl_sim.experiments import train
    from amarl_sim.experiments.train import TrainConfig

    alloc = tmp_path / "given" / "allocation.json"
    alloc.parent.mkdir()
    alloc.write_text(json.dumps({
        "robots": [{"robot_id": "robot_0", "points": ["p1", "p4"]},
                   {"robot_id": "robot_1", "points": ["p2", "p3"]}],
        "provenance": {"world_hash": plant_c.world.hash, "fleet_hash": plant_c.fleet.hash},
    }))

    def cfg(out: Path) -> TrainConfig:
        return TrainConfig(world="C", learner="iql", method="amarl", episodes=3, seed=3,
                           out=str(out), progress=False, allocation_file=str(alloc))

    def rows(out: Path) -> list[str]:
        lines = (out / "episodes.csv").read_text().splitlines()
        col = lines[0].split(",").index("wall_time_s")
        return [",".join(v for i, v in enumerate(line.split(",")) if i != col) for line in lines]

    train.run(cfg(tmp_path / "whole"))
    real = train._checkpoint

    def stop_after_two(out, episodes_done, learner):
        real(out, episodes_done, learner)
        if episodes_done == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(train, "_checkpoint", stop_after_two)
    with pytest.raises(KeyboardInterrupt):
        train.run(cfg(tmp_path / "a" / "run"))
    monkeypatch.setattr(train, "_checkpoint", real)
    record = (tmp_path / "a" / "run" / "config.json").read_text()
    assert str(tmp_path) not in record and '"/' not in record  # no path of its own
    shutil.move(tmp_path / "a", tmp_path / "b")
    train.run(cfg(tmp_path / "b" / "run"))
    assert rows(tmp_path / "b" / "run") == rows(tmp_path / "whole")

    # A folder written before runs were movable (its path and the allocation's in config.json)
    # resumes as well; another allocation is refused, by its content.
    folder = tmp_path / "b" / "run"
    legacy = json.loads(record)
    legacy.pop("allocation_sha256")
    legacy.update(out=str(folder), allocation_file=str(alloc))
    (folder / "config.json").write_text(json.dumps(legacy))
    train.check_resumable(cfg(folder))
    # One written before runtime assurance (no monitor, no scenario: both off) as well, but not
    # for a run that asks for the monitor.
    for key in ("monitor", "scenario"):
        legacy.pop(key)
    (folder / "config.json").write_text(json.dumps(legacy))
    train.check_resumable(cfg(folder))
    with pytest.raises(ConfigError, match="monitor"):
        train.check_resumable(dataclasses.replace(cfg(folder), monitor=True))
    data = json.loads(alloc.read_text())
    data["robots"][0]["points"] = ["p1"]
    data["robots"][1]["points"] = ["p2", "p3", "p4"]
    alloc.write_text(json.dumps(data))
    with pytest.raises(ConfigError, match="allocation_sha256"):
        train.check_resumable(cfg(folder))


def test_ray_is_named_when_missing_or_misused(monkeypatch) -> None:
    import importlib.util

    from amarl_sim.experiments.backends import check_backend

    with pytest.raises(ConfigError, match="an address is for the Ray backend"):
        check_backend("local", "auto")
    with pytest.raises(ConfigError, match="unknown backend"):
        check_backend("dask", None)
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "ray" else real(name, *a))
    with pytest.raises(ConfigError, match=r"Ray is not installed \(fix: pip install"):
        check_backend("ray", None)

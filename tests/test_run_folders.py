"""Output folders as the commands share them: one process at a time in a training run's folder,
each command in a folder of its own kind only, and every refusal before anything is written."""

from __future__ import annotations

import csv
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest

from amarl_sim.cli import main
from amarl_sim.experiments import reproduce, train
from amarl_sim.experiments.checks import FolderKind, folder_kinds
from amarl_sim.experiments.sweep import folder_lock
from amarl_sim.experiments.train import TrainConfig
from amarl_sim.util.errors import ConfigError, FolderInUseError

TRAIN = ["train", "C", "--learner", "iql", "--method", "rl", "--episodes", "1"]
REPRODUCE = ["reproduce", "C", "--seeds", "1", "--episodes", "1", "--learners", "iql",
             "--methods", "rl", "--workers", "1"]


def snapshot(folder: Path) -> dict[str, str]:
    """Every file under ``folder`` (relative path -> digest of its bytes)."""
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _cfg(out: Path, episodes: int = 1) -> TrainConfig:
    return TrainConfig(world="C", learner="iql", method="rl", episodes=episodes, seed=0,
                       out=str(out), progress=False)


@pytest.fixture(scope="module")
def grid(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished reproduce grid (map C, Independent-Q as RL, one seed of one episode); its
    run is a finished training run."""
    out = tmp_path_factory.mktemp("folders") / "grid"
    reproduce.run(reproduce.ReproduceConfig(world="C", seeds=1, episodes=1, learners=("iql",),
                                            methods=("rl",), workers=1, out=str(out),
                                            progress=False))
    return out


# ----------------------------------------------------------------------- one process a run


def test_a_second_train_into_a_locked_run_folder_is_refused_and_writes_nothing(
    tmp_path: Path, plant_c
) -> None:
    out = tmp_path / "run"
    with folder_lock(out, holder="training run"):  # another process's, as far as the OS goes
        held = snapshot(out)
        with pytest.raises(FolderInUseError, match="another training run is writing into this "
                           "folder: pid") as err:
            train.run(_cfg(out))
        assert snapshot(out) == held
    assert err.value.source == str(out) and "another --out" in str(err.value)
    assert not (out / ".lock.owner.json").exists()
    assert train.run(_cfg(out)).episodes == 1  # the lock given back, the run goes ahead


def test_two_train_commands_into_one_folder_the_second_refused_at_once(tmp_path: Path,
                                                                       plant_c) -> None:
    out = tmp_path / "run"
    args = [sys.executable, "-m", "amarl_sim.cli", "train", "C", "--learner", "iql", "--method",
            "rl", "--episodes", "200", "--out", str(out)]
    first = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        t0 = time.monotonic()
        while not (out / "checkpoint.json").exists():  # training, as the user's was
            assert first.poll() is None, first.stderr.read()
            assert time.monotonic() - t0 < 120, "the first run never trained an episode"
            time.sleep(0.05)
        second = subprocess.run(args, capture_output=True, text=True)
        assert second.returncode == 2, second.stderr
        last = second.stderr.strip().splitlines()[-1]
        assert last.startswith(f"amarl: error: {out}: (lock): another training run is writing "
                               f"into this folder: pid {first.pid} on "), last
    finally:
        first.send_signal(signal.SIGTERM)
        first.wait(timeout=180)
    assert first.returncode == 143
    with (out / "episodes.csv").open(newline="") as f:
        rows = [(r["episode"], r["robot"]) for r in csv.DictReader(f)]
    assert len(rows) == len(set(rows))  # one writer: no episode twice


def test_a_run_killed_with_its_lock_held_resumes(tmp_path: Path, plant_c, monkeypatch) -> None:
    out = tmp_path / "run"
    monkeypatch.setenv(train.TEST_EXIT_AFTER_EPISODE, "1")
    monkeypatch.setenv(train.TEST_EXIT_MARKER, str(tmp_path / "died"))
    killed = subprocess.run([sys.executable, "-m", "amarl_sim.cli", "train", "C", "--learner",
                             "iql", "--method", "rl", "--episodes", "2", "--out", str(out)],
                            capture_output=True, text=True, env=dict(os.environ))
    assert killed.returncode == train.TEST_EXIT_STATUS, killed.stderr
    assert (out / ".lock.owner.json").exists()  # it died holding the lock; the OS let it go
    res = train.run(_cfg(out, episodes=2))
    assert res.episodes == 2
    assert (out / "episodes.csv").read_text().count("\n") == 1 + 2 * 2
    assert not (out / ".lock.owner.json").exists()


def test_a_sweeps_runs_take_their_locks_beneath_the_sweeps(tmp_path: Path, plant_c) -> None:
    # workers=1 runs every run in this process, inside the grid's lock: the two must not meet.
    out = tmp_path / "grid"
    res = reproduce.run(reproduce.ReproduceConfig(world="C", seeds=2, episodes=1,
                                                  learners=("iql",), methods=("rl",), workers=1,
                                                  out=str(out), progress=False))
    runs = sorted((res.out / "runs").iterdir())
    assert [p.name for p in runs] == ["C__rl__iql__seed0", "C__rl__iql__seed1"]
    for run in runs:
        assert (run / "policy.json").exists() and not (run / ".lock.owner.json").exists()


# ------------------------------------------------------------------ each command its kind


def test_train_refuses_a_reproduce_grid(grid: Path, capsys) -> None:
    before = snapshot(grid)
    assert main([*TRAIN, "--out", str(grid)]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith(f"amarl: error: {grid}: (folder): this folder holds a reproduce grid "
                          "(runs/"), err
    assert "not a training run" in err and "another --out" in err
    assert snapshot(grid) == before


def test_reproduce_refuses_a_training_run(grid: Path, capsys) -> None:
    run = grid / "runs" / "C__rl__iql__seed0"
    before = snapshot(run)
    assert main([*REPRODUCE, "--out", str(run)]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith(f"amarl: error: {run}: (folder): this folder holds a training run "
                          "(config.json"), err
    assert "not a reproduce grid" in err and "another --out" in err
    assert snapshot(run) == before


@pytest.mark.parametrize("command", [TRAIN, REPRODUCE])
def test_train_and_reproduce_refuse_a_paper_folder(tmp_path: Path, command, capsys) -> None:
    paper = tmp_path / "paper"
    (paper / "map_c" / "runs").mkdir(parents=True)
    (paper / "report.md").write_text("# results\n")
    (paper / "grid.log").write_text("sweep: every run finished\n")
    before = snapshot(paper)
    assert main([*command, "--out", str(paper)]) == 2
    err = capsys.readouterr().err
    assert f"{paper}: (folder): this folder holds a paper folder (report.md, map_c/)" in err, err
    assert snapshot(paper) == before


def test_each_command_goes_on_in_its_own_kind_of_folder(grid: Path) -> None:
    run = grid / "runs" / "C__rl__iql__seed0"
    assert train.run(_cfg(run)).episodes == 1  # finished: resumed, nothing to train
    res = reproduce.run(reproduce.ReproduceConfig(world="C", seeds=1, episodes=1,
                                                  learners=("iql",), methods=("rl",), workers=1,
                                                  out=str(grid), progress=False))
    assert [r["method"] for r in res.summary] == ["rl"]


def test_folder_kinds_are_told_by_the_files(tmp_path: Path, grid: Path) -> None:
    assert folder_kinds(tmp_path / "absent") == {} and folder_kinds(tmp_path) == {}
    assert set(folder_kinds(grid)) == {FolderKind.REPRODUCE_GRID}
    assert set(folder_kinds(grid / "runs" / "C__rl__iql__seed0")) == {FolderKind.TRAINING_RUN}
    # A grid killed while it synthesised holds synthesis/ alone; an AMARL run has one too.
    (tmp_path / "g" / "synthesis").mkdir(parents=True)
    assert set(folder_kinds(tmp_path / "g")) == {FolderKind.REPRODUCE_GRID}
    (tmp_path / "g" / "config.json").write_text("{}")
    assert set(folder_kinds(tmp_path / "g")) == {FolderKind.TRAINING_RUN}
    # A paper while it runs (its lock, map grids), and a demo folder, whose grid is map_c/.
    (tmp_path / "p" / "map_c" / "synthesis").mkdir(parents=True)
    (tmp_path / "p" / ".lock").write_text("")
    assert set(folder_kinds(tmp_path / "p")) == {FolderKind.PAPER}
    (tmp_path / "d" / "map_c" / "runs").mkdir(parents=True)
    (tmp_path / "d" / "map_c.png").write_bytes(b"png")
    assert folder_kinds(tmp_path / "d") == {}


def test_synth_and_train_keep_off_a_synthesis_of_another_fleet(tmp_path: Path, plant_c,
                                                               capsys) -> None:
    # A run given its allocation with --allocation would read the other fleet's (and guard its
    # robots with that table): synth refuses to write over it, and train to write into it.
    out = tmp_path / "synth"
    assert main(["synth", "C", "--json", "--out", str(out)]) == 0
    assert set(folder_kinds(out)) == {FolderKind.SYNTHESIS}
    before = snapshot(out)
    capsys.readouterr()
    assert main(["synth", "C", "--fleet", "runner,scutum", "--json", "--out", str(out)]) == 2
    assert "holds a synthesis for another fleet" in capsys.readouterr().err
    assert main([*TRAIN, "--out", str(out)]) == 2
    assert "this folder holds a synthesis (model.prism" in capsys.readouterr().err
    assert snapshot(out) == before
    assert main(["synth", "C", "--json", "--out", str(out)]) == 0  # the same one again: fine


# ------------------------------------------------------------ the grid's checks, up front


def test_check_grid_refuses_runs_of_other_settings_before_anything_is_written(grid: Path) -> None:
    # What `amarl demo --episodes 5` must find before it draws its map: the grid's runs have
    # another number of episodes.
    before = snapshot(grid)
    cfg = reproduce.ReproduceConfig(world="C", seeds=1, episodes=3, learners=("iql",),
                                    methods=("rl",), out=str(grid), progress=False)
    with pytest.raises(ConfigError, match=r"other settings: episodes \(1 there, 3 now\)"):
        reproduce.check_grid(cfg)
    assert snapshot(grid) == before
    reproduce.check_grid(replace(cfg, episodes=1, seeds=2))  # more seeds: more runs, fine


def test_check_grid_compares_runs_whose_allocation_is_yet_to_be_synthesised(tmp_path: Path,
                                                                            plant_c) -> None:
    out = tmp_path / "grid"
    cfg = reproduce.ReproduceConfig(world="C", seeds=1, episodes=2, learners=("iql",),
                                    methods=("amarl",), out=str(out), progress=False)
    reproduce.check_grid(cfg)  # a new folder: nothing to compare, and nothing made
    assert not out.exists()
    job = reproduce._jobs(cfg, out, out / "synthesis" / "allocation.json")[0]
    record = train.settings_record(replace(job, allocation_file=None))
    record.update(allocation_file="allocation.json", allocation_sha256="0" * 64)
    Path(job.out).mkdir(parents=True)
    (Path(job.out) / "config.json").write_text(json.dumps(record))
    reproduce.check_grid(cfg)  # the same settings; the allocation is compared once it exists
    with pytest.raises(ConfigError, match=r"episodes \(2 there, 4 now\)"):
        reproduce.check_grid(replace(cfg, episodes=4))


def test_paper_refuses_a_training_runs_folder(tmp_path: Path) -> None:
    from amarl_sim.experiments import paper
    from amarl_sim.util.errors import ConfigError

    run = tmp_path / "run"
    run.mkdir()
    for name in ("config.json", "checkpoint.json", "episodes.csv"):
        (run / name).write_text("{}" if name.endswith(".json") else "")
    with pytest.raises(ConfigError, match="holds a training run"):
        paper.run(paper.PaperConfig(maps=("C",), seeds=1, episodes=1, workers=1, out=str(run),
                                    methods=("rl",), progress=False))
    assert sorted(p.name for p in run.iterdir()) == ["checkpoint.json", "config.json", "episodes.csv"]


def test_a_resumed_grid_says_which_runs_resume(tmp_path: Path, monkeypatch, capsys) -> None:
    out = tmp_path / "grid"
    argv = ["reproduce", "C", "--seeds", "1", "--episodes", "2", "--learners", "iql",
            "--methods", "rl", "--workers", "1", "--out", str(out)]

    def interrupted(episodes_done: int) -> None:
        if episodes_done == 1:
            raise KeyboardInterrupt

    with monkeypatch.context() as mp:
        mp.setattr(train, "exit_if_asked", interrupted)
        assert main(argv) == 130  # Ctrl-C after the run's first episode
    assert "resuming" not in capsys.readouterr().err
    assert main(argv) == 0
    line = "C__rl__iql__seed0: resuming at episode 1 of 2"
    assert line in capsys.readouterr().err  # beside the grid's progress bar
    assert line in (out / "grid.log").read_text()

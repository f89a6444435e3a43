"""``amarl reproduce``: the paper's experiment grid on one map, in parallel processes.

Every (learner, method, seed) is an independent, resumable run (``train.run``) in its own
folder under ``<out>/runs``; finished runs are skipped, killed ones resume. The AMARL
allocation is synthesised once, before the runs start, and shared. The runs execute on a
backend (a local process pool, or Ray: ``experiments.backends``) with the same records either
way; one progress bar and ``<out>/grid.log`` follow them, and ``<out>/.lock`` keeps a second
sweep out of the folder (``experiments.sweep``). The figures and ``summary.md`` are written
from the runs' ``episodes.csv`` files. A grid's settings can be a YAML file (``load_config``;
``experiments/map_c.yaml``, ``amarl reproduce --config``).
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from amarl_sim import assets
from amarl_sim.experiments.backends import DEFAULT_RETRIES, Backend, check_backend, run_tasks
from amarl_sim.experiments.checks import (
    FolderKind,
    check_allocation_file,
    check_folder_kind,
    read_checkpoint,
    require_feasible,
)
from amarl_sim.experiments.methods import Method
from amarl_sim.experiments.paper_grid import PAPER_FLEETS, PAPER_LEARNERS
from amarl_sim.experiments.train import TrainConfig, check_encoding
from amarl_sim.learners import LEARNERS, LearnerEntry, learner_entry, register_learner
from amarl_sim.plant import PlantFiles, read_plant_files
from amarl_sim.synthesis import DEFAULT_ENCODING
from amarl_sim.util.errors import ConfigError
from amarl_sim.util.outpaths import check_output_dir
from amarl_sim.util.yamlfile import read_yaml

if TYPE_CHECKING:
    from amarl_sim.abstraction.derive import CalibrationSettings


@dataclass(frozen=True)
class ReproduceConfig:
    """The experiment grid of one map.

    Args:
        world: bundled world (its paper fleet and learners are the defaults).
        seeds: seeds 0 .. seeds-1 per learner and method.
        episodes: episodes per run.
        workers: parallel processes.
        out: output folder.
        learners: learners to run (default: the paper's for this map).
        fleet: robot types (default: the paper's for this map).
        fleet_file: the fleet file defining the robot types (default: the bundled one).
        methods: any of ``rl``, ``amarl`` and ``amarl-shield`` (made :class:`Method` s here).
        noise: the noisy plant (the default) or the deterministic one, for calibration and
            training alike.
        progress: show progress.
        backend: ``local`` (a process pool) or ``ray``.
        address: the Ray cluster (``auto``, ``host:port``, ``ray://host:port``); none: a
            local Ray with ``workers`` CPUs.
        retries: reruns of a run whose worker process died (it resumes from its checkpoint).
        train_overrides: further TrainConfig fields of every run.
        calibration: how AMARL's abstraction table is calibrated; ``None``: the team
            calibration in the plant ``noise`` says (the conservative table). A smoke run may
            take ``SoloCalibrationSettings(rollouts=1)``: the means of one solo drive per
            option, minutes cheaper, and no statement about the plant.
        encoding: how the grid's allocation is synthesised (``synthesis.synthesis_encodings()``:
            ``allocation``, the default, or ``compositional``); its AMARL runs record it.
        calibration_mode: the team calibration's mode where ``calibration`` is ``None``:
            ``team`` (every leg and inspection to its full samples) or ``targeted`` (those the
            chosen allocations can use; ``amarl synth --calibration targeted``).
        near_legs: with ``targeted``: its first pass drives only the legs between each place
            and its ``near_legs`` nearest places, and the dock's (0: every leg).
    """

    world: str = "C"
    seeds: int = 5
    episodes: int = 200
    workers: int = 2
    out: str = ""
    learners: tuple[str, ...] = ()
    fleet: str = ""
    fleet_file: str | None = None
    methods: tuple[Method, ...] = (Method.RL, Method.AMARL)
    noise: bool = True
    progress: bool = True
    backend: str = Backend.LOCAL
    address: str | None = None
    retries: int = DEFAULT_RETRIES
    train_overrides: dict = field(default_factory=dict)
    calibration: CalibrationSettings | None = None
    encoding: str = DEFAULT_ENCODING
    calibration_mode: str = "team"
    near_legs: int = 0

    def __post_init__(self) -> None:
        check_backend(self.backend, self.address, "reproduce: backend")
        if self.retries < 0:
            raise ConfigError("reproduce", "retries", f"must be >= 0, got {self.retries}")
        if self.seeds < 1:
            raise ConfigError("reproduce", "seeds", f"must be >= 1, got {self.seeds}",
                              "give --seeds (or seeds: in a settings file) 1 or more")
        if self.episodes < 1:
            raise ConfigError("reproduce", "episodes", f"must be >= 1, got {self.episodes}",
                              "give --episodes (or episodes: in a settings file) 1 or more")
        if self.workers < 1:
            raise ConfigError("reproduce", "workers", f"must be >= 1, got {self.workers}",
                              "give --workers (or workers: in a settings file) 1 or more")
        for name in self.learners:
            if name not in LEARNERS:
                raise ConfigError("reproduce", "learners", f"unknown learner {name!r}",
                                  f"use one of: {', '.join(LEARNERS)}")
        if not self.methods:
            raise ConfigError("reproduce", "methods", "no method given",
                              f"use one or more of: {', '.join(Method)}")
        for name in self.methods:
            if name not in tuple(Method):
                raise ConfigError("reproduce", "methods", f"unknown method {name!r}",
                                  f"use one of: {', '.join(Method)}")
        object.__setattr__(self, "methods", tuple(Method(m) for m in self.methods))
        check_encoding(self.encoding, "reproduce")
        if self.calibration_mode not in CALIBRATION_MODES:
            raise ConfigError("reproduce", "calibration", f"unknown mode {self.calibration_mode!r}",
                              f"use one of: {', '.join(CALIBRATION_MODES)}")
        if isinstance(self.near_legs, bool) or not isinstance(self.near_legs, int) \
                or self.near_legs < 0:
            raise ConfigError("reproduce", "near_legs",
                              f"must be a whole number >= 0, got {self.near_legs!r}",
                              "give --near-legs (or near_legs: in a settings file) 0 or more")
        if self.near_legs and self.calibration_mode != "targeted":
            raise ConfigError("reproduce", "near_legs",
                              f"{self.near_legs} given with calibration {self.calibration_mode!r}: "
                              "only the targeted calibration drives a first pass of near legs",
                              "add --calibration targeted (calibration: targeted), or drop "
                              "near_legs")

    def team_calibration(self) -> CalibrationSettings:
        """The calibration the grid's synthesis runs: ``calibration`` where given, else the
        team calibration of ``calibration_mode`` in the plant ``noise`` says."""
        from amarl_sim.abstraction.team import TeamCalibrationSettings

        if self.calibration is not None:
            return self.calibration
        if self.calibration_mode == "targeted":
            return TeamCalibrationSettings(noise=self.noise, mode="targeted",
                                           target_encoding=self.encoding,
                                           near_legs=self.near_legs)
        return TeamCalibrationSettings(noise=self.noise)


#: Settings a grid's YAML file may hold (``ReproduceConfig``'s fields of the same names).
CONFIG_FIELDS = ("world", "fleet", "fleet_file", "learners", "methods", "seeds", "episodes",
                 "workers", "out", "noise", "encoding", "calibration", "near_legs")

#: The team calibration's modes a grid may name (``calibration:``, ``--calibration``).
CALIBRATION_MODES = ("team", "targeted")


def _names(value: Any, src: str, key: str) -> tuple[str, ...]:
    """A list of names, or one comma-separated text (``runner,runner``)."""
    items = value.split(",") if isinstance(value, str) else value
    if not isinstance(items, list | tuple) or not all(isinstance(v, str) for v in items):
        raise ConfigError(src, key, f"expected a list of names, got {value!r}"[:120],
                          "write e.g. [iql, wolf_phc] or iql,wolf_phc")
    names = tuple(v.strip() for v in items if v.strip())
    if not names:
        raise ConfigError(src, key, "no name given", "name one or more, or leave the field out")
    return names


def read_config(path: str | Path) -> dict[str, Any]:
    """The settings of a grid's YAML file, checked, as ``ReproduceConfig`` keyword fields.

    Fields (all optional): ``world`` (a bundled name or a world file), ``fleet`` (robot types,
    a list or ``runner,runner``), ``fleet_file`` (the file defining them), ``learners`` and ``methods`` (lists, or comma-separated),
    ``seeds``, ``episodes``, ``workers`` (whole numbers), ``out`` (a folder; relative paths,
    like the command line's, from the current folder), ``noise`` (true or false),
    ``encoding`` (the synthesis method: ``allocation``, the default, or ``compositional``),
    ``calibration`` (the team calibration's mode: ``team``, the default, or ``targeted``) and
    ``near_legs`` (with ``targeted``: the first pass's nearest places, a whole number).

    Raises:
        ConfigError: naming the file and the field: an unknown field, a value of the wrong
            kind, or one ``ReproduceConfig`` refuses.
    """
    src = str(path)
    raw = read_yaml(path, "experiment settings")
    if not isinstance(raw, dict):
        got = "an empty file" if raw is None else f"a {type(raw).__name__}"
        raise ConfigError(src, "(top level)", f"expected a mapping of settings, got {got}",
                          f"write fields among: {', '.join(CONFIG_FIELDS)}")
    fields: dict[str, Any] = {}
    for key, value in raw.items():
        if key not in CONFIG_FIELDS:
            raise ConfigError(src, str(key), "unknown setting",
                              f"use one of: {', '.join(CONFIG_FIELDS)}")
        if key in ("world", "out", "fleet_file"):
            if not isinstance(value, str) or not value.strip():
                raise ConfigError(src, key, f"expected a name or path, got {value!r}"[:120])
            fields[key] = value
        elif key == "fleet":
            fields[key] = ",".join(_names(value, src, key))
        elif key in ("learners", "methods"):
            fields[key] = _names(value, src, key)
        elif key == "encoding":
            check_encoding(value, src, key)
            fields[key] = value
        elif key == "calibration":
            if value not in CALIBRATION_MODES:
                raise ConfigError(src, key, f"unknown mode {value!r}"[:120],
                                  f"use one of: {', '.join(CALIBRATION_MODES)}")
            fields["calibration_mode"] = value
        elif key in ("seeds", "episodes", "workers", "near_legs"):
            if isinstance(value, bool) or not isinstance(value, int):
                raise ConfigError(src, key, f"expected a whole number, got {value!r}"[:120])
            fields[key] = value
        else:  # noise: YAML reads on/off as booleans too
            if not (isinstance(value, bool) or value in ("on", "off")):
                raise ConfigError(src, key, f"expected true or false, got {value!r}"[:120])
            fields[key] = value is True or value == "on"
    try:
        ReproduceConfig(**fields)  # its own checks, named with the file
    except ConfigError as exc:
        raise ConfigError(src, exc.field, exc.problem, exc.fix) from None
    return fields


def load_config(path: str | Path, **overrides: Any) -> ReproduceConfig:
    """The grid a YAML settings file describes (``read_config``); keyword fields replace the
    file's (``load_config("experiments/map_c.yaml", seeds=1)``)."""
    return ReproduceConfig(**(read_config(path) | overrides))


def script_main(settings: str | Path, quick: dict[str, Any], argv: list[str] | None = None) -> int:
    """The command line of an ``experiments/map_<x>.py`` script: the grid of its settings file,
    or with ``--quick`` that grid with ``quick``'s fields in place (into ``<out>_quick``);
    ``--out`` moves it. Prints the summary and where the figures are."""
    import argparse

    ap = argparse.ArgumentParser(description=f"the grid of {Path(settings).name}")
    ap.add_argument("--quick", action="store_true", help="a smoke run, not a result")
    ap.add_argument("--out", help="output folder (default: the settings' out; --quick: + _quick)")
    args = ap.parse_args(argv)
    cfg = load_config(settings)
    if args.quick:
        cfg = replace(cfg, **quick, out=cfg.out + "_quick")
    if args.out:
        cfg = replace(cfg, out=args.out)
    result = run(cfg)
    print((result.out / "summary.md").read_text())
    print("figures:", ", ".join(str(f) for f in result.figures))
    return 0


@dataclass
class ReproduceResult:
    out: Path
    summary: list[dict]
    figures: list[Path]


@dataclass
class Grid:
    """One map's grid, ready to run: its folder, world and runs (allocation synthesised)."""

    key: str
    out: Path
    world: Any
    jobs: list[TrainConfig]
    #: The world and fleet as read, handed to every run.
    files: PlantFiles | None = None


@dataclass(frozen=True)
class RunTask:
    """One run of a grid as a worker takes it: its settings, the world and fleet the grid read
    (a worker reads no file of them again), and its learner's registry entry (a fresh worker
    process has only the package's own learners: one registered from outside is registered
    there again)."""

    cfg: TrainConfig
    files: PlantFiles
    learner: LearnerEntry


def _run_one(task: RunTask) -> str:
    from amarl_sim.experiments.train import run
    from amarl_sim.sim.physics_clock import timed_run

    if task.learner.name not in LEARNERS:
        e = task.learner
        register_learner(e.config_class, e.learner_class, title=e.title,
                         mission_defaults=e.mission_defaults, deep=e.deep, extra=e.extra,
                         requires=e.requires, trainer=e.trainer)
    # Where $AMARL_PHYSICS_CLOCK names a folder, the run's physics is timed there
    # (benchmarks/paper_floor.py); else nothing is.
    with timed_run(task.cfg.run_name):
        run(task.cfg, task.files)
    return task.cfg.run_name


def grid_files_of(job: TrainConfig) -> PlantFiles:
    """A run's world and fleet, read (a grid made without them: ``Grid.files`` is None)."""
    return read_plant_files(job.world, job.fleet, job.fleet_file)


def _finished(cfg: TrainConfig) -> bool:
    if not (Path(cfg.out) / "learner_state.json").exists():
        return False
    return read_checkpoint(Path(cfg.out))[0] >= cfg.episodes


def grid_fleet(cfg: ReproduceConfig) -> str:
    """The grid's robot types: ``cfg.fleet``, else the paper's for its map, or the one a
    bundled map beyond the paper is laid out for (two Runners for a world of one's own)."""
    name = Path(cfg.world).stem.upper()
    return cfg.fleet or PAPER_FLEETS.get(name) or assets.WORLD_FLEETS.get(name, "runner,runner")


def grid_files(cfg: ReproduceConfig) -> PlantFiles:
    """The grid's world and fleet, read and checked (``plant.read_plant_files``)."""
    return read_plant_files(cfg.world, grid_fleet(cfg), cfg.fleet_file)


def grid_folder(cfg: ReproduceConfig) -> Path:
    """Where the grid of ``cfg`` lands (``runs/map_<world>`` unless ``out`` says)."""
    return Path(cfg.out or Path("runs") / f"map_{Path(cfg.world).stem.lower()}")


def check_grid(cfg: ReproduceConfig, files: PlantFiles | None = None) -> PlantFiles:
    """What the grid reads and writes, checked before its folder is made or locked, and before
    anything is planned or written: the folder (a reproduce grid's or a new one), world and
    fleet (the learners and methods were checked by the config itself), and the runs already
    in the folder (the settings of each the same as now). A command that writes other outputs
    before it runs a grid (``amarl demo``) is to call it first.

    Args:
        cfg: the grid.
        files: its world and fleet, read already (:func:`grid_files`); ``None``: read here.

    Returns:
        The world and fleet, for :func:`prepare`.

    Raises:
        ConfigError: naming the folder, file or field at fault.
    """
    from amarl_sim.experiments.train import check_learner_fits, check_resumable

    out = grid_folder(cfg)
    check_output_dir(out)
    check_folder_kind(out, FolderKind.REPRODUCE_GRID)
    files = files or grid_files(cfg)
    allocation_file = out / "synthesis" / "allocation.json"
    pending = not allocation_file.exists()  # synthesised later: its digest is checked then
    _check_grid_encoding(cfg, allocation_file, files)
    for job in _jobs(cfg, out, allocation_file):
        check_learner_fits(job, files)
        check_resumable(job, allocation_pending=pending)
    return files


def _check_grid_encoding(cfg: ReproduceConfig, allocation_file: Path, files: PlantFiles) -> None:
    """The grid's allocation, where there is one, made by the grid's synthesis method and its
    table by the grid's calibration mode (a grid made before by another is refused, not run on
    the other's allocation)."""
    if not allocation_file.exists() or not any(m.constrained for m in cfg.methods):
        return
    made = check_allocation_file(allocation_file, files.world, files.fleet)
    made_by = (made.get("provenance") or {}).get("encoding", DEFAULT_ENCODING)
    _refuse_other(allocation_file, "provenance.encoding", "allocation was synthesised with",
                  made_by, cfg.encoding, "encoding")
    table_file = allocation_file.parent / "abstraction.json"
    if cfg.calibration is None and table_file.exists():
        provenance = json.loads(table_file.read_text()).get("provenance") or {}
        mode = "targeted" if "targeted" in provenance else "team"
        _refuse_other(table_file, "provenance", "table was calibrated in the mode", mode,
                      cfg.calibration_mode, "calibration")


def _refuse_other(path: Path, field: str, what: str, made: str, wanted: str, flag: str) -> None:
    """A ``ConfigError`` naming ``path`` where the grid folder was made by ``made`` and this
    grid asks ``wanted`` (its ``--flag``)."""
    if made != wanted:
        raise ConfigError(str(path), field,
                          f"the grid's {what} {made!r}, this grid's {flag} is {wanted!r}",
                          f"rerun with --{flag} {made}, use another --out, or delete the folder")


def _jobs(cfg: ReproduceConfig, out: Path, allocation_file: Path) -> list[TrainConfig]:
    """The grid's runs, each in its folder under ``<out>/runs``, the constrained ones masked
    to ``allocation_file``."""
    key = Path(cfg.world).stem.upper()
    # Another world: every learner the default install trains (none that needs an extra).
    learners = cfg.learners or PAPER_LEARNERS.get(
        key, tuple(name for name, e in LEARNERS.items() if not e.extra))
    fleet = grid_fleet(cfg)
    jobs = []
    for learner in learners:
        for method in cfg.methods:
            for seed in range(cfg.seeds):
                t = TrainConfig(
                    world=cfg.world, fleet=fleet, fleet_file=cfg.fleet_file, learner=learner,
                    method=method,
                    episodes=cfg.episodes, seed=seed, progress=False, noise=cfg.noise,
                    allocation_file=str(allocation_file) if method.constrained else None,
                    encoding=cfg.encoding if method.constrained else DEFAULT_ENCODING,
                    **cfg.train_overrides,
                )
                # Absolute paths: a Ray worker may start in another folder (or on another node
                # that mounts the same storage); config.json records neither path.
                jobs.append(replace(t, out=str((out / "runs" / t.run_name).absolute()),
                                    allocation_file=t.allocation_file and str(Path(
                                        t.allocation_file).absolute())))
    return jobs


def prepare(cfg: ReproduceConfig, files: PlantFiles | None = None) -> Grid:
    """Plan the paths, synthesise the allocation, and list the grid's runs, each checked
    against its folder; no worker has started yet (``files``: as :func:`check_grid` takes
    them)."""
    from amarl_sim.experiments.synth import synthesise_plant
    from amarl_sim.experiments.train import check_learner_fits, check_resumable
    from amarl_sim.plant import load_plant

    key = Path(cfg.world).stem.upper()
    out = grid_folder(cfg)
    check_output_dir(out)
    check_folder_kind(out, FolderKind.REPRODUCE_GRID)
    # World and fleet before any planning; the allocation before any worker starts.
    files = files or grid_files(cfg)
    world, fleet_types = files.world, files.fleet
    for job in _jobs(cfg, out, out / "synthesis" / "allocation.json"):
        check_learner_fits(job, files)  # a table that would not fit stops the grid here
    if cfg.train_overrides.get("scenario"):
        from amarl_sim.runtime.scenarios import parse_scenario

        parse_scenario(cfg.train_overrides["scenario"], world, fleet_types, cfg.episodes)
    out.mkdir(parents=True, exist_ok=True)
    # Plan here, once, before the workers start: each would otherwise plan a cold cache itself.
    plant = load_plant(files, progress=cfg.progress)
    allocation_file = out / "synthesis" / "allocation.json"
    if any(m.constrained for m in cfg.methods):
        if not allocation_file.exists():
            result = synthesise_plant(plant, out / "synthesis", progress=cfg.progress,
                                      encoding=cfg.encoding, calibration=cfg.team_calibration())
            require_feasible(result, plant.world)  # before any worker starts
        check_allocation_file(allocation_file, world, fleet_types)
        _check_grid_encoding(cfg, allocation_file, files)
    jobs = _jobs(cfg, out, allocation_file)
    for job in jobs:
        check_resumable(job)  # a folder of other settings stops the grid here
    return Grid(key, out, plant.world, jobs, files)


def run_grids(grids: list[Grid], *, backend: str = Backend.LOCAL, workers: int = 2,
              address: str | None = None, retries: int = DEFAULT_RETRIES, progress: bool = True,
              log_folder: Path | None = None, desc: str = "") -> None:
    """Run every unfinished run of the grids on one backend, with one progress bar and one
    ``grid.log`` (in ``log_folder``, default the first grid's folder).

    Args:
        grids: prepared grids.
        backend: ``local`` or ``ray`` (amarl_sim.experiments.backends).
        workers: local processes, or the CPUs of a local Ray.
        address: a Ray cluster (``auto``, ``host:port``, ``ray://host:port``).
        retries: reruns of a run whose worker process died.
        progress: draw the bar.
        log_folder: where ``grid.log`` goes.
        desc: the bar's label.
    """
    from amarl_sim.experiments.sweep import LOG_NAME, GridProgress, episodes_done

    jobs = [j for g in grids for j in g.jobs]
    files = {id(j): g.files for g in grids for j in g.jobs}
    # Longest first, so that no worker is left with a long run at the end: unconstrained runs
    # explore the whole map and take longer per episode (benchmarks/results/training_speed.md).
    todo = sorted((j for j in jobs if not _finished(j)), key=lambda j: j.method.constrained)
    folder = Path(log_folder or grids[0].out)
    label = desc or f"map {', '.join(g.key for g in grids)}"
    bar = GridProgress([(j.run_name, Path(j.out), j.episodes) for j in jobs], folder / LOG_NAME,
                       progress, label)
    try:
        bar.write(f"sweep: {len(jobs)} runs, {len(todo)} to run, backend {backend}"
                  f"{f' at {address}' if address else ''}, workers {workers}, pid {os.getpid()}")
        for job in todo:
            done = episodes_done(Path(job.out))
            if done:  # a killed run: it goes on from its checkpoint, its records kept
                line = f"{job.run_name}: resuming at episode {done} of {job.episodes}"
                bar.write(line)
                if progress:
                    from tqdm import tqdm

                    tqdm.write(line, file=sys.stderr)
        names = [j.run_name for j in todo]
        tasks = [RunTask(j, files[id(j)] or grid_files_of(j), learner_entry(j.learner))
                 for j in todo]
        run_tasks(_run_one, tasks, backend=backend, workers=workers, address=address,
                  retries=retries, names=names, on_done=lambda i: bar.run_done(names[i]),
                  on_tick=bar.poll, on_note=bar.write)
        bar.write("sweep: every run finished")
    except BaseException as exc:
        bar.write(f"sweep: stopped: {type(exc).__name__}: {exc}".rstrip(": "))
        raise
    finally:
        bar.close()


def finish(grid: Grid) -> ReproduceResult:
    """The grid's figures and ``summary.md``, from its runs' records."""
    from amarl_sim.experiments.report import write_grid_report

    summary, figures = write_grid_report(grid.out, grid.jobs, grid.world)
    return ReproduceResult(grid.out, summary, figures)


def run(cfg: ReproduceConfig, files: PlantFiles | None = None) -> ReproduceResult:
    """Run (or resume) the grid and write its figures and summary. A second sweep into the
    same folder while this one runs is refused (FolderInUseError).

    Args:
        cfg: the grid.
        files: its world and fleet, read already (:func:`grid_files`: the command line reads
            them before it calls this); ``None``: read here, once.
    """
    from amarl_sim.experiments.sweep import folder_lock

    files = check_grid(cfg, files)
    with folder_lock(grid_folder(cfg)):
        grid = prepare(cfg, files)
        run_grids([grid], backend=cfg.backend, workers=cfg.workers, address=cfg.address,
                  retries=cfg.retries, progress=cfg.progress, desc=f"map {grid.key}")
        return finish(grid)

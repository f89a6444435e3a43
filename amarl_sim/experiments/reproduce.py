"""``amarl reproduce``: the paper's experiment grid on one map, in parallel processes.

Every (learner, method, seed) is an independent, resumable run (``train.run``) in its own
folder under ``<out>/runs``; finished runs are skipped, killed ones resume. The AMARL
allocation is synthesised once, before the runs start, and shared. The figures and
``summary.md`` are written from the runs' ``episodes.csv`` files.
"""

from __future__ import annotations

import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field, replace
from pathlib import Path

from amarl_sim import interrupts
from amarl_sim.errors import ConfigError
from amarl_sim.experiments.checks import check_allocation_file, read_checkpoint, require_feasible
from amarl_sim.experiments.paper import PAPER_FLEETS, PAPER_LEARNERS
from amarl_sim.experiments.train import Method, TrainConfig
from amarl_sim.learners import LEARNERS
from amarl_sim.outpaths import check_output_dir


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
        methods: any of ``rl``, ``amarl`` and ``amarl-shield``.
        noise: the noisy plant (the default) or the deterministic one, for calibration and
            training alike.
        progress: show progress.
    """

    world: str = "C"
    seeds: int = 5
    episodes: int = 200
    workers: int = 2
    out: str = ""
    learners: tuple[str, ...] = ()
    fleet: str = ""
    methods: tuple[str, ...] = ("rl", "amarl")
    noise: bool = True
    progress: bool = True
    train_overrides: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.seeds < 1:
            raise ConfigError("reproduce", "seeds", f"must be >= 1, got {self.seeds}")
        if self.episodes < 1:
            raise ConfigError("reproduce", "episodes", f"must be >= 1, got {self.episodes}")
        if self.workers < 1:
            raise ConfigError("reproduce", "workers", f"must be >= 1, got {self.workers}")
        for name in self.learners:
            if name not in LEARNERS:
                raise ConfigError("reproduce", "learners", f"unknown learner {name!r}",
                                  f"use one of: {', '.join(LEARNERS)}")  # fmt: skip
        if not self.methods:
            raise ConfigError("reproduce", "methods", "no method given",
                              f"use one or more of: {', '.join(Method)}")  # fmt: skip
        for name in self.methods:
            if name not in tuple(Method):
                raise ConfigError("reproduce", "methods", f"unknown method {name!r}",
                                  f"use one of: {', '.join(Method)}")  # fmt: skip


@dataclass
class ReproduceResult:
    out: Path
    summary: list[dict]
    figures: list[Path]


def _run_one(cfg: TrainConfig) -> str:
    from amarl_sim.experiments.train import run

    run(cfg)
    return cfg.run_name


def _finished(cfg: TrainConfig) -> bool:
    if not (Path(cfg.out) / "learner_state.json").exists():
        return False
    return read_checkpoint(Path(cfg.out))[0] >= cfg.episodes


def run(cfg: ReproduceConfig) -> ReproduceResult:
    """Run (or resume) the grid and write its figures and summary."""
    from amarl_sim import assets
    from amarl_sim.experiments.synth import synthesise_plant
    from amarl_sim.fleet import load_robot_types, make_fleet
    from amarl_sim.plant import load_plant
    from amarl_sim.world import load_world

    key = Path(cfg.world).stem.upper()
    learners = cfg.learners or PAPER_LEARNERS.get(key, tuple(LEARNERS))
    fleet = cfg.fleet or PAPER_FLEETS.get(key, "runner,runner")
    out = Path(cfg.out or Path("runs") / f"map_{key.lower()}")
    check_output_dir(out)
    # World and fleet before any planning; the allocation before any worker starts.
    world = load_world(assets.world_path(cfg.world), check_reachability=False)
    fleet_types = make_fleet(fleet, load_robot_types(assets.fleet_file_path()), "reproduce")
    out.mkdir(parents=True, exist_ok=True)
    # Plan here, once, before the workers start: each would otherwise plan a cold cache itself.
    plant = load_plant(cfg.world, fleet, progress=cfg.progress)
    allocation_file = None
    if any(Method(m).constrained for m in cfg.methods):
        allocation_file = out / "synthesis" / "allocation.json"
        if not allocation_file.exists():
            from amarl_sim.abstraction.team import TeamCalibrationSettings

            result = synthesise_plant(plant, out / "synthesis", progress=cfg.progress,
                                      calibration=TeamCalibrationSettings(noise=cfg.noise))  # fmt: skip
            require_feasible(result, plant.world)  # before any worker starts
        check_allocation_file(allocation_file, world, fleet_types)
    jobs = []
    for learner in learners:
        for method in cfg.methods:
            for seed in range(cfg.seeds):
                t = TrainConfig(
                    world=cfg.world, fleet=fleet, learner=learner, method=method,
                    episodes=cfg.episodes, seed=seed, progress=False, noise=cfg.noise,
                    allocation_file=str(allocation_file) if Method(method).constrained else None,
                    **cfg.train_overrides,
                )  # fmt: skip
                jobs.append(replace(t, out=str(out / "runs" / t.run_name)))
    # Longest first, so that no worker is left with a long run at the end: unconstrained runs
    # explore the whole map and take longer per episode (benchmarks/results/training_speed.md).
    todo = sorted((j for j in jobs if not _finished(j)), key=lambda j: Method(j.method).constrained)
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(
            total=len(jobs), initial=len(jobs) - len(todo), desc=f"map {key} runs", unit="run"
        )
    if cfg.workers == 1:
        for j in todo:
            _run_one(j)
            if bar is not None:
                bar.update(1)
    else:
        with ProcessPoolExecutor(cfg.workers, mp_context=mp.get_context("spawn"),
                                 initializer=interrupts.quiet_worker) as pool:  # fmt: skip
            try:
                futures = [pool.submit(_run_one, j) for j in todo]
                for fut in as_completed(futures):
                    fut.result()
                    if bar is not None:
                        bar.update(1)
            except BaseException:
                # Interrupted, or a run failed: stop the others now (they resume on a rerun)
                # rather than wait for every queued run to finish.
                interrupts.stop_workers()
                raise
    if bar is not None:
        bar.close()
    from amarl_sim.experiments.report import write_grid_report

    summary, figures = write_grid_report(out, jobs, plant.world)
    return ReproduceResult(out, summary, figures)

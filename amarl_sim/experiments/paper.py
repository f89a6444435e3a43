"""``amarl paper`` and ``amarl report``: the paper's three experiments in one grid, one report
built from the records alone, and a check that the published numbers are what the records say.

The grid (the paper's Section 6, plus the shield; :mod:`amarl_sim.experiments.paper_grid`):
Map C with Independent-Q, Team-Q and WoLF-PHC; Map A with Independent-Q and WoLF-PHC; Map B
with Independent-Q, two Runners and a Scutum; each as RL, AMARL and AMARL with the shield; 5
seeds x 200 episodes. Each map is an ``amarl reproduce`` folder ``<out>/map_<x>`` (every run
resumable and idempotent).

This module holds the two commands; the work is done below it, each part in its own module:

- :mod:`~amarl_sim.experiments.records`: a map's runs bundled into ``episodes.csv.gz``, read
  back with its allocation;
- :mod:`~amarl_sim.experiments.claims`: every figure of a map from those files, with Student-t
  and Clopper-Pearson 95 % intervals, and the paper's claims' verdicts;
- :mod:`~amarl_sim.experiments.paper_page`: the page (Markdown) and each map's figures;
- :mod:`~amarl_sim.experiments.html_page`: ``report.html``, the page as one standalone file.

The same code reads a fresh grid (``runs/paper``) and the published records
(``docs/results``), and ``--check`` recomputes the published page and fails on the first
difference.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from amarl_sim.experiments.backends import check_backend
from amarl_sim.experiments.checks import FolderKind, check_folder_kind
from amarl_sim.experiments.claims import map_figures
from amarl_sim.experiments.html_page import to_html
from amarl_sim.experiments.methods import METHODS
from amarl_sim.experiments.paper_grid import PAPER_GRID
from amarl_sim.experiments.paper_page import PROVENANCE_FILE, plot_map, render
from amarl_sim.experiments.records import (
    BUNDLE_NAME,
    allocation_file,
    bundle,
    bundle_runs,
    map_folders,
)
from amarl_sim.experiments.sweep import folder_locks
from amarl_sim.util.errors import ConfigError
from amarl_sim.world import Mission


@dataclass(frozen=True)
class PaperConfig:
    """The whole-paper grid.

    Args:
        maps: which maps (``C``, ``A``, ``B``).
        seeds: seeds 0 .. seeds-1 per learner and method.
        episodes: episodes per run.
        workers: parallel processes.
        out: output folder (``<out>/map_<x>`` per map, ``report.md`` and ``report.html``).
        methods: any of ``rl``, ``amarl``, ``amarl-shield``.
        learners: learners to run on every map (default: each map's paper learners).
        quick: a few minutes: 1 seed x 3 episodes, one learner per map (the report is the
            same, its numbers say nothing).
        progress: show progress.
        backend: ``local`` (a process pool) or ``ray`` (experiments.backends).
        address: the Ray cluster (``auto``, ``host:port``, ``ray://host:port``); none: a
            local Ray with ``workers`` CPUs.
    """

    maps: tuple[str, ...] = ("C", "A", "B")
    seeds: int = 5
    episodes: int = 200
    workers: int = 2
    out: str = "runs/paper"
    methods: tuple[str, ...] = METHODS
    learners: tuple[str, ...] = ()
    quick: bool = False
    progress: bool = True
    backend: str = "local"
    address: str | None = None
    train_overrides: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_backend(self.backend, self.address, "paper: backend")
        for name in self.maps:
            if name not in PAPER_GRID:
                raise ConfigError("paper", "maps", f"unknown map {name!r}",
                                  f"use some of: {', '.join(PAPER_GRID)}")
        for method in self.methods:
            if method not in METHODS:
                raise ConfigError("paper", "methods", f"unknown method {method!r}",
                                  f"use some of: {', '.join(METHODS)}")
        for name, value in (("seeds", self.seeds), ("episodes", self.episodes),
                            ("workers", self.workers)):
            if value < 1:
                raise ConfigError("paper", f"--{name}", f"must be >= 1, got {value}",
                                  f"give --{name} 1 or more")


def run(cfg: PaperConfig) -> Path:
    """Run (or resume) the grid of every map, bundle its records and write the report.

    Every map is planned and synthesised first (in this process), then all their runs go to
    the backend at once, under one progress bar and ``<out>/grid.log``; ``<out>`` and each map
    folder are locked meanwhile.
    """
    # Loaded here, not on import: reproduce brings in the simulator (pybullet) and the
    # learners, which ``amarl report`` never needs.
    from amarl_sim.experiments import reproduce

    out = Path(cfg.out)
    configs = []
    for name in cfg.maps:
        learners, fleet = PAPER_GRID[name]
        learners = cfg.learners or learners
        seeds, episodes = cfg.seeds, cfg.episodes
        if cfg.quick:
            learners, seeds, episodes = learners[:1], 1, min(3, cfg.episodes)
        configs.append(reproduce.ReproduceConfig(
            world=name, seeds=seeds, episodes=episodes, workers=cfg.workers,
            out=str(out / f"map_{name.lower()}"), learners=tuple(learners), fleet=fleet,
            methods=tuple(cfg.methods), progress=cfg.progress, backend=cfg.backend,
            address=cfg.address, train_overrides=dict(cfg.train_overrides),
        ))
    check_folder_kind(out, FolderKind.PAPER)  # not a training run's or a grid's folder
    files = [reproduce.check_grid(c) for c in configs]  # every map's inputs before any work
    with folder_locks([out, *(reproduce.grid_folder(c) for c in configs)]):
        grids = [reproduce.prepare(c, f) for c, f in zip(configs, files, strict=True)]
        reproduce.run_grids(grids, backend=cfg.backend, workers=cfg.workers,
                            address=cfg.address, progress=cfg.progress, log_folder=out,
                            desc=f"paper, maps {', '.join(cfg.maps)}")
        for grid in grids:
            reproduce.finish(grid)
            bundle(grid.out)
        write_report(out, missions={c.world: f.world.mission for c, f in zip(configs, files,
                                                                             strict=True)})
    return out


def write_report(source: Path, out: Path | None = None,
                 missions: Mapping[str, Mission] | None = None) -> Path:
    """``report.md`` and a self-contained ``report.html`` (figures embedded) of a paper folder;
    bundles the records first where a map holds only runs (``missions``: map name -> its
    world's mission, where the caller has read the worlds already)."""
    source = Path(source)
    out = Path(out or source)
    figs = {}
    for name, folder in map_folders(source):
        bundle_runs(folder)
        figs[name] = map_figures(folder, (missions or {}).get(name))
        plot_map(name, figs[name], folder)
    text = render(source, figs=figs)
    (out / "report.md").write_text(text)
    (out / "report.html").write_text(to_html(text, source))
    return out / "report.md"


def publish(source: Path, docs: Path) -> Path:
    """Copy the records, allocations and figures of a paper folder into ``docs`` (e.g.
    ``docs/results``) and write the page beside it (``docs/results.md``)."""
    source, docs = Path(source), Path(docs)
    if docs.exists() and not docs.is_dir():
        raise ConfigError(str(docs), "--publish", "is an existing file, not a folder",
                          "give a folder for the records (its page is written beside it, "
                          "<folder>.md)")
    figs = {}
    for name, folder in map_folders(source):
        bundle_runs(folder)
        dest = docs / folder.name
        dest.mkdir(parents=True, exist_ok=True)
        (dest / BUNDLE_NAME).write_bytes((folder / BUNDLE_NAME).read_bytes())
        alloc = allocation_file(folder)
        if alloc is not None:
            (dest / "allocation.json").write_text(alloc.read_text())  # byte for byte
        figs[name] = map_figures(dest)
        plot_map(name, figs[name], dest)
    if (source / PROVENANCE_FILE).is_file():
        (docs / PROVENANCE_FILE).write_bytes((source / PROVENANCE_FILE).read_bytes())
    elif source != docs:  # records without one: no sentence of older records stays beside them
        (docs / PROVENANCE_FILE).unlink(missing_ok=True)
    page = docs.with_suffix(".md")
    page.write_text(render(docs, figure_prefix=f"{docs.name}/", figs=figs))
    return page


def check(source: Path, page: Path) -> list[str]:
    """The lines where ``page`` differs from the page recomputed from ``source``'s records."""
    page = Path(page)
    if not page.is_file():
        raise ConfigError(str(page), "--check", "no such page to check",
                          f"publish one first (amarl report <paper folder> --publish "
                          f"{page.with_suffix('')}), or give the folder whose .md page it is")
    for _, folder in map_folders(Path(source)):
        bundle_runs(folder)  # a grid's runs, gathered as --publish gathers them
    expected = render(Path(source), figure_prefix=f"{page.with_suffix('').name}/").splitlines()
    actual = page.read_text().splitlines()
    diffs = []
    for i in range(max(len(expected), len(actual))):
        a = actual[i] if i < len(actual) else "<missing>"
        e = expected[i] if i < len(expected) else "<missing>"
        if a != e:
            diffs.append(f"line {i + 1}: published {a!r}\n          recomputed {e!r}")
    return diffs


"""Option paths: the planned moves between the depot and the patrol points of a world.

Paths are planned once per world and robot footprint with OMPL, in a fresh process seeded from
the inputs' hash (so the result never depends on what the calling process planned before), and
cached on disk keyed by that hash. Reversed paths serve the opposite direction.

``PlannerSettings.planner = "visibility"`` (or a world file's ``planner: visibility``) plans them
instead from one visibility roadmap per footprint, in this process and with no random numbers
(:mod:`amarl_sim.planning.visibility`), cached in the same folder and format under a key of the
world's geometry alone, so that an edit of its limits or description plans nothing again.

A planning process keeps each path as it is planned (``<cache entry>.partial.jsonl``); one
stopped (a signal, a kill) is gone on from by the next with the same inputs, which replays the
kept pairs' draws from OMPL's random stream (:func:`ompl_planner.plan`'s ``replay``: a tenth
of planning them) and plans the rest: the paths of a plan never stopped, byte for byte.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from amarl_sim.geometry import Point, path_length
from amarl_sim.planning import visibility
from amarl_sim.util.cachefile import cache_dir, entry_lock, write_text_atomic
from amarl_sim.util.errors import ConfigError
from amarl_sim.world import World, check_locations_clear, check_reachable

__all__ = ["OptionPaths", "PlannerSettings", "cache_dir", "plan_options", "plan_options_for",
           "planner_names", "world_planner_settings"]

#: Bump when the planning method changes, so that stale caches are not reused.
PLANNING_VERSION = 7
#: How the planning process reports a pair of places it found no path between.
PLANNING_FAILED = "no path found"


@dataclass(frozen=True)
class PlannerSettings:
    """How option paths are planned.

    Args:
        planner: a key of ``ompl_planner.PLANNERS`` (planned with OMPL, leg by leg) or of
            :data:`ROADMAP_PLANNERS` (``"visibility"``: one roadmap for every leg; it reads
            ``margin_m`` alone of the other fields).
        resolution_m: motion-check resolution: well below the wall thickness (0.2 m), so a
            segment can clip at most 1 cm into the margin kept around the footprint.
        max_iterations: termination budget per attempt.
        attempts: solves per option; the shortest is kept.
        margin_m: clearance kept beyond the robot's footprint radius; pure pursuit cuts
            corners by up to ~0.15 m, so paths keep that much more from door jambs.
    """

    planner: str = "rrtconnect"
    resolution_m: float = 0.02
    max_iterations: int = 20000
    attempts: int = 6
    margin_m: float = 0.2


@dataclass(frozen=True)
class OptionPaths:
    """Planned paths for one robot footprint: ``paths[(origin, target)]`` is a polyline."""

    clearance_m: float
    paths: dict[tuple[str, str], tuple[Point, ...]]
    key: str

    def path(self, origin: str, target: str) -> tuple[Point, ...]:
        return self.paths[(origin, target)]

    def length_m(self, origin: str, target: str) -> float:
        return path_length(self.paths[(origin, target)])


@dataclass(frozen=True)
class RoadmapPlanner:
    """A planner of every leg of a footprint at once, in this process.

    Args:
        plan: ``(world, clearance_m) -> paths``, in the path cache's format (``"a>b"`` ->
            ``[[x, y], ...]`` for each unordered pair of locations).
        key: ``(world, clearance_m) -> cache key``: of what the paths depend on, and no more.
    """

    plan: Callable[[World, float], dict[str, list[list[float]]]]
    key: Callable[[World, float], str]


#: The OMPL planners by name: the keys of ``ompl_planner.PLANNERS``, which imports ompl, named
#: here so that choosing one in a world file imports nothing (the tests check the two agree).
OMPL_PLANNERS = ("rrtconnect", "rrt", "prm")
#: The planners of every leg at once, by name.
ROADMAP_PLANNERS: dict[str, RoadmapPlanner] = {
    "visibility": RoadmapPlanner(visibility.plan_roadmap_paths, visibility.roadmap_key),
}


def planner_names() -> tuple[str, ...]:
    """Every planner a world file's ``planner:`` or ``PlannerSettings.planner`` may name."""
    return (*OMPL_PLANNERS, *ROADMAP_PLANNERS)


def world_planner_settings(world: World) -> PlannerSettings:
    """The planner settings a world file asks for (its ``planner:``), else the defaults.

    Raises:
        ConfigError: naming the file and field, for a planner of no known name.
    """
    if world.planner is None:
        return PlannerSettings()
    if world.planner not in planner_names():
        raise ConfigError(world.source_file, "planner", f"unknown planner {world.planner!r}",
                          f"use one of: {', '.join(planner_names())}, or leave the field out "
                          f"({PlannerSettings().planner})")
    return PlannerSettings(planner=world.planner)


def _key(world: World, clearance_m: float, settings: PlannerSettings) -> str:
    data = {
        "world": world.hash, "clearance_m": round(clearance_m, 4),
        "settings": settings.__dict__, "version": PLANNING_VERSION,
    }
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def path_key(world: World, clearance_m: float, settings: PlannerSettings) -> str:
    """The cache key of a footprint's paths: a roadmap planner's own (of the geometry alone),
    else OMPL's (:func:`_key`, of the whole world file and every setting)."""
    roadmap = ROADMAP_PLANNERS.get(settings.planner)
    return roadmap.key(world, clearance_m) if roadmap else _key(world, clearance_m, settings)


#: The line the planning process writes to its stderr after each planned pair.
PROGRESS_LINE = "amarl-planned"


def _kept_pairs(partial: Path, pairs: list[str]) -> list[list]:
    """The paths a stopped planning process kept in ``partial``, as far as they are whole and
    in planning order; the file is cut to them, so that the next lines follow on."""
    kept: list[list] = []
    if not partial.exists():
        return kept
    for line, pair in zip(partial.read_text().splitlines(), pairs, strict=False):
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            break  # a line the stop cut short
        if not isinstance(rec, dict) or rec.get("pair") != pair:
            break
        kept.append(rec["path"])
    partial.write_text("".join(json.dumps({"pair": p, "path": pts}) + "\n"
                               for p, pts in zip(pairs, kept, strict=False)))
    return kept


def _plan_all(
    world_data: dict, source: str, clearance_m: float, settings: PlannerSettings, seed: int,
    progress: bool = False, partial: str | None = None,
):
    """Runs in a fresh process: seed OMPL, plan every unordered pair of locations (``partial``:
    the file that keeps each path as it is planned; the pairs already there are replayed)."""
    from amarl_sim.planning import ompl_planner
    from amarl_sim.world import parse_world

    ompl_planner.seed_process(seed)
    world = parse_world(dict(world_data), source, check_reachability=False)
    cmap = world.clearance_map()
    # One boolean grid for this clearance: the checker runs ~10^5 times per option.
    free = [bytes(row) for row in (cmap.grid - cmap._slack >= clearance_m).astype("uint8")]
    xmin, ymin = cmap.bounds[0], cmap.bounds[1]
    inv = 1.0 / cmap.resolution_m
    nx, ny = cmap.nx, cmap.ny

    def is_valid(x: float, y: float) -> bool:
        i = int((x - xmin) * inv + 0.5)
        j = int((y - ymin) * inv + 0.5)
        return 0 <= i < nx and 0 <= j < ny and free[i][j] == 1

    grid = cmap.grid - cmap._slack >= clearance_m

    def segment_free(a: Point, b: Point) -> bool:
        n = max(2, int(math.ceil(math.dist(a, b) / settings.resolution_m)) + 1)
        xs = np.linspace(a[0], b[0], n)
        ys = np.linspace(a[1], b[1], n)
        i = np.rint((xs - xmin) * inv).astype(int)
        j = np.rint((ys - ymin) * inv).astype(int)
        if i.min() < 0 or j.min() < 0 or i.max() >= nx or j.max() >= ny:
            return False
        return bool(grid[i, j].all())

    names = list(world.locations)
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]
    kept = _kept_pairs(Path(partial), [f"{a}>{b}" for a, b in pairs]) if partial else []
    keep = open(partial, "a") if partial else None  # noqa: SIM115 (closed below)
    out = {}
    try:
        for n, (a, b) in enumerate(pairs):
            try:
                pts = ompl_planner.plan(
                    world.locations[a].at, world.locations[b].at, is_valid, world.bounds,
                    planner=settings.planner, resolution_m=settings.resolution_m,
                    max_iterations=settings.max_iterations, attempts=settings.attempts,
                    segment_free=segment_free, replay=n < len(kept),
                )
            except ompl_planner.PlanningError as exc:
                sys.stderr.write(f"{PLANNING_FAILED}: from {a} to {b}: {exc}\n")
                sys.exit(1)
            if n < len(kept):
                pts = kept[n]
            elif keep is not None:
                keep.write(json.dumps({"pair": f"{a}>{b}", "path": pts}) + "\n")
                keep.flush()
            out[f"{a}>{b}"] = pts
            if progress:
                print(PROGRESS_LINE, file=sys.stderr, flush=True)
    finally:
        if keep is not None:
            keep.close()
    return out


class _PlanningJob:
    """One footprint's planning process, started: its stderr and stdout read by threads."""

    def __init__(self, world: World, clearance_m: float, settings: PlannerSettings, seed: int,
                 bar=None, partial: Path | None = None) -> None:
        # A separate interpreter (not multiprocessing's spawn, which re-imports the caller's
        # main script): OMPL's RNG is seeded once per process, and its exit-time noise stays
        # out of ours.
        job = {
            "world": dict(world.data), "source": world.source_file, "clearance_m": clearance_m,
            "settings": settings.__dict__, "seed": seed, "progress": bar is not None,
            "partial": str(partial) if partial is not None else None,
        }
        self.world = world
        self.bar = bar
        self.errors: list[str] = []
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "amarl_sim.planning.options"], stdin=subprocess.PIPE,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        # A thread for each: stderr and stdout are both pipes, and a full one blocks the child.
        self.reader = threading.Thread(target=self._read_stderr, daemon=True)
        self.reader.start()
        self.out: list[str] = []
        self.out_reader = threading.Thread(target=lambda: self.out.append(self.proc.stdout.read()),
                                           daemon=True)
        self.out_reader.start()
        self.proc.stdin.write(json.dumps(job))
        self.proc.stdin.close()

    def _read_stderr(self) -> None:
        for line in self.proc.stderr:
            if line.strip() == PROGRESS_LINE:
                if self.bar is not None:
                    self.bar.update(1)
            elif not line.startswith("nanobind"):
                self.errors.append(line.rstrip("\n"))

    def done(self) -> bool:
        """Whether the process has ended and its output is read."""
        return self.proc.poll() is not None and not self.out_reader.is_alive()

    def result(self) -> dict:
        """Wait for the process; its paths, or the named error of a world that cannot be
        planned."""
        self.proc.wait()
        self.out_reader.join()
        self.reader.join()
        out = self.out[0] if self.out else ""
        if self.proc.returncode != 0:
            failed = [ln for ln in self.errors if ln.startswith(PLANNING_FAILED)]
            if failed:  # the world's fault, not the program's: name the two places
                raise ConfigError(self.world.source_file, "patrol_points",
                                  failed[-1].split(": ", 1)[1],
                                  "widen the doors or passages between them")
            raise RuntimeError(f"planning {self.world.name} failed:\n"
                               + "\n".join(self.errors[-20:]))
        return json.loads(out)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()
        self.out_reader.join(5)  # the pipe ends with the process
        self.proc.stdout.close()


def plan_options(
    world: World, footprint_radius_m: float, settings: PlannerSettings | None = None,
    who: str = "", progress: bool = False,
) -> OptionPaths:
    """Option paths for a robot of the given footprint, from the cache or freshly planned.

    Args:
        world: the world.
        footprint_radius_m: the robot's footprint radius (m).
        settings: planner settings.
        who: the robot type, for messages.
        progress: show a progress bar on stderr while planning (a cache hit shows nothing).
    """
    return plan_options_for(world, {who: footprint_radius_m}, settings, progress)[who]


def plan_options_for(
    world: World, radii: dict[str, float], settings: PlannerSettings | None = None,
    progress: bool = False,
) -> dict[str, OptionPaths]:
    """:func:`plan_options` for several robot types at once (``radii``: type -> footprint
    radius in m): the footprints missing from the cache are planned each in its own process,
    all at the same time, so a cold start of a fleet of two types takes the time of one on two
    cores. Each type's paths are those :func:`plan_options` plans for it alone. Without
    ``settings``, those the world file asks for (:func:`world_planner_settings`); a roadmap
    planner plans each footprint in this process, in seconds."""
    settings = settings or world_planner_settings(world)
    keys: dict[str, str] = {}
    raw: dict[str, dict] = {}  # by cache key: two types of one footprint share their paths
    cold: dict[str, tuple[str, float, Path]] = {}
    for who, radius in radii.items():
        clearance = radius + settings.margin_m
        check_locations_clear(world, clearance, who)
        key = keys[who] = path_key(world, clearance, settings)
        cache_file = cache_dir() / "paths" / f"{world.name}_{key}.json"
        if key in raw or key in cold:
            continue
        if cache_file.exists():
            raw[key] = json.loads(cache_file.read_text())
        else:
            check_reachable(world, clearance, who)
            cold[key] = (who, clearance, cache_file)
    with contextlib.ExitStack() as locks:
        for key in sorted(cold):  # one process plans a footprint at a time; the others wait
            locks.enter_context(entry_lock(cold[key][2], f"planning {world.name} paths"))
            if cold[key][2].exists():  # planned while this process waited
                raw[key] = json.loads(cold.pop(key)[2].read_text())
        roadmap = ROADMAP_PLANNERS.get(settings.planner)
        if roadmap is None:
            _plan_cold(world, settings, cold, raw, progress)
        else:
            for key, (_, clearance, cache_file) in cold.items():
                raw[key] = roadmap.plan(world, clearance)
                write_text_atomic(cache_file, json.dumps(raw[key]))
    out = {}
    for who, radius in radii.items():
        paths: dict[tuple[str, str], tuple[Point, ...]] = {}
        for pair, pts in raw[keys[who]].items():
            a, b = pair.split(">")
            poly = tuple((float(x), float(y)) for x, y in pts)
            paths[(a, b)] = poly
            paths[(b, a)] = poly[::-1]
        out[who] = OptionPaths(radius + settings.margin_m, paths, keys[who])
    return out


def partial_file(cache_file: Path) -> Path:
    """Where a planning process keeps the paths of ``cache_file``'s entry as it plans them."""
    return cache_file.with_name(f"{cache_file.stem}.partial.jsonl")


def _plan_cold(world: World, settings: PlannerSettings, cold: dict[str, tuple[str, float, Path]],
               raw: dict[str, dict], progress: bool) -> None:
    """Plan each footprint of ``cold`` (cache key -> type, clearance, cache file) in its own
    process, all at once; write each to its cache file and into ``raw``."""
    jobs: dict[str, _PlanningJob] = {}
    bars = []
    try:
        for position, (key, (who, clearance, _)) in enumerate(cold.items()):
            seed = int(key[:8], 16) % (2**31 - 1) + 1
            bar = None
            if progress:
                from tqdm import tqdm

                n = len(world.locations)
                what = f"planning {world.name} paths ({who or 'robot'})"
                # every pair shown (a pair takes seconds; the default refresh could skip some)
                bar = tqdm(total=n * (n - 1) // 2, desc=what, unit="path", mininterval=0,
                           position=position)
                bars.append(bar)
            jobs[key] = _PlanningJob(world, clearance, settings, seed, bar,
                                     partial_file(cold[key][2]))
        # Each footprint is cached as soon as its process ends, so that a stop keeps it.
        waiting = dict(jobs)
        while waiting:
            for key in [k for k, job in waiting.items() if job.done()]:
                raw[key] = waiting.pop(key).result()
                write_text_atomic(cold[key][2], json.dumps(raw[key]))
                partial_file(cold[key][2]).unlink(missing_ok=True)
            if waiting:
                time.sleep(0.1)
    finally:
        for job in jobs.values():  # an error or an interrupt: no planner outlives the call
            job.kill()
        for bar in bars:
            bar.close()


def straight_line_ratio(paths: OptionPaths, world: World) -> float:
    """Mean ratio of path length to straight-line distance (a quick sanity figure)."""
    ratios = [
        path_length(p) / max(1e-9, math.dist(world.locations[a].at, world.locations[b].at))
        for (a, b), p in paths.paths.items()
    ]
    return sum(ratios) / len(ratios)


if __name__ == "__main__":
    _job = json.loads(sys.stdin.read())
    _out = _plan_all(
        _job["world"], _job["source"], _job["clearance_m"],
        PlannerSettings(**_job["settings"]), _job["seed"], bool(_job.get("progress")),
        _job.get("partial"),
    )
    sys.stdout.write(json.dumps(_out))
    sys.stdout.flush()

"""Make everything published again, part by part, resumable and stageable; swap it in at the end.

The published figures are the paper's grid (``amarl paper``: docs/results and docs/results.md)
and the benchmarks' results files (benchmarks/results/). Each is made by a **part**: one grid
run (a map, method, learner and seed), one map's synthesis (its team calibration and
allocation, which the map's runs are masked to), or one benchmark. A finished part is written
to ``benchmarks/staging/<part>/``: its files (a run's records in the compact form docs/results
uses, ``records.csv.gz``, beside what the benchmarks read of it; a benchmark's .md, .json and
figures) and ``part.json``: the plant model version, the commit, the **code version** (a hash
of the source files the part depends on: a commit that changes only docs leaves every part
fresh) and its input key. With ``--commit-parts`` every finished part is committed on its own
(``git add`` and ``git commit`` of its folder), so a rerun can stop on one machine and go on on
another from what is committed.

A part is *done* when its ``part.json`` matches what it would be made from now: the plant
model, its code version, its settings, and the parts it reads (their input keys and file
hashes). Otherwise it is *stale* (made from other inputs: it is made again) or *left* (never
finished; an interrupted grid run goes on from its last checkpoint in ``runs/publish/``, a
benchmark starts again). The published pages are replaced only when every part is done: one
plant model, and each part from today's version of the code that derives it. Then the records
are assembled into a paper folder (with ``provenance.json``), published with ``amarl report
--publish docs/results``, and every benchmark file is copied to benchmarks/results/ with a line
that names the plant model and commit it comes from.

    python benchmarks/publish_all.py --dry-run          # what is done, stale and left, and how long
    python benchmarks/publish_all.py --commit-parts     # make what is left, commit each part
    python benchmarks/publish_all.py --only grid/C      # the parts whose names start so
    python benchmarks/publish_all.py --no-swap          # make parts, do not publish yet
    python benchmarks/publish_all.py --only results/monitor_false_alarms --keep-code-stale
                                                        # one part, its upstream kept as made
"""

from __future__ import annotations

import argparse
import gzip
import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for _p in (ROOT, ROOT / "benchmarks"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

from _common import git_commit  # noqa: E402

#: The file beside a finished part's files that says what it was made from.
META = "part.json"
#: Where parts are staged and where their scratch work lives, relative to the repository.
STAGING_DIR, WORK_DIR = Path("benchmarks/staging"), Path("runs/publish")

#: The sources every plant-derived part depends on: the package and the bundled worlds, fleets
#: and URDFs. Docs, tests and other benchmarks are not among them.
PLANT_SOURCES = ("amarl_sim/**/*.py", "worlds/**/*", "assets/**/*")


class StagingError(RuntimeError):
    """The staged parts cannot be published as they are (the message names them)."""


@dataclass(frozen=True)
class Part:
    """One unit of the rerun.

    Args:
        name: its path under the staging folder (``grid/C/C__amarl__iql__seed0``).
        make: ``make(ctx, part, folder)`` writes the part's files into ``folder`` (its staging
            folder, emptied first); scratch work may go to ``ctx.work / part.name``, which is
            kept, so that an interrupted part can go on from it.
        sources: globs (relative to the repository) of the files it depends on.
        after: names of the parts whose files it reads.
        settings: everything else it is made with (its command line), part of its inputs.
        estimate_s: seconds it took on the machine of the committed results (see ``probe``).
        parallel: may run beside others of its kind in worker processes (the grid's runs).
        results: its files are published to benchmarks/results/ (the benchmarks).
        records: folders of its staging folder that hold the records its pages are made from
            (a benchmark's ``--stage`` copy): committed with the part, read from there, and
            not copied into benchmarks/results/ with its pages, so they are kept once.
    """

    name: str
    make: Callable[[Context, Part, Path], None]
    sources: tuple[str, ...] = PLANT_SOURCES
    after: tuple[str, ...] = ()
    settings: str = ""
    estimate_s: float = 60.0
    parallel: bool = False
    results: bool = False
    records: tuple[str, ...] = ()


@dataclass
class Context:
    """Where the rerun reads and writes, and with which plant model."""

    root: Path = ROOT
    model_version: int | None = None  # None: the plant's MODEL_VERSION
    workers: int = 2
    commit_parts: bool = False
    log: Callable[[str], None] = field(default=lambda s: print(s, flush=True))
    #: ``module:function`` that gives the parts in a worker process (default: :func:`all_parts`).
    factory: str = ""
    #: Keep as done a part whose only difference from now is the code version (its plant
    #: model, settings, upstream parts and files unchanged): for a long rerun that goes on
    #: after code changes its records do not depend on. The results name every code version.
    keep_code_stale: bool = False

    def __post_init__(self) -> None:
        if self.model_version is None:
            from amarl_sim.sim.physics import MODEL_VERSION

            self.model_version = MODEL_VERSION

    @property
    def staging(self) -> Path:
        return self.root / STAGING_DIR

    @property
    def work(self) -> Path:
        return self.root / WORK_DIR


# ------------------------------------------------------------------------------ versions


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def source_files(root: Path, patterns: Iterable[str]) -> list[str]:
    """The repository files (relative, sorted) matched by ``patterns``; caches left out."""
    found = set()
    for pattern in patterns:
        for path in root.glob(pattern):
            rel = path.relative_to(root).as_posix()
            if path.is_file() and "__pycache__" not in rel and not rel.endswith(".pyc"):
                found.add(rel)
    return sorted(found)


def code_version(root: Path, patterns: Iterable[str]) -> str:
    """A hash (12 hex digits) of the names and bytes of the files ``patterns`` match."""
    h = hashlib.sha256()
    for rel in source_files(root, patterns):
        h.update(rel.encode() + b"\0" + (root / rel).read_bytes() + b"\0")
    return h.hexdigest()[:12]


def _modified(root: Path, files: Sequence[str]) -> bool:
    """Whether any of ``files`` differs from the commit (a part made from uncommitted code)."""
    if not files:
        return False
    try:
        proc = subprocess.run(["git", "status", "--porcelain", "--", *files], cwd=root,
                              capture_output=True, text=True)
    except OSError:
        return False
    return proc.returncode == 0 and bool(proc.stdout.strip())


def read_meta(ctx: Context, name: str) -> dict | None:
    path = ctx.staging / name / META
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except ValueError:
        return None  # a torn write: the part is not finished


def inputs(ctx: Context, part: Part) -> dict:
    """What the part is made from now: plant model, code version, settings, upstream parts."""
    upstream = {}
    for name in part.after:
        meta = read_meta(ctx, name)
        upstream[name] = None if meta is None else {
            "input_key": meta["input_key"], "files": _sha(json.dumps(meta["files"],
                                                                     sort_keys=True).encode())}
    return {"model_version": ctx.model_version,
            "code_version": code_version(ctx.root, part.sources),
            "settings": part.settings, "after": upstream}


def input_key(data: dict) -> str:
    return _sha(json.dumps(data, sort_keys=True).encode())[:16]


@dataclass(frozen=True)
class State:
    """A part's state: ``done``, ``stale`` or ``left``, and why."""

    status: str
    why: str = ""


def state(ctx: Context, part: Part) -> State:
    meta = read_meta(ctx, part.name)
    folder = ctx.staging / part.name
    if meta is None:
        started = (ctx.work / part.name).exists() or (folder.exists() and any(folder.iterdir()))
        return State("left", "interrupted: goes on from where it stopped" if started else "")
    now = inputs(ctx, part)
    reasons = []
    if meta.get("model_version") != now["model_version"]:
        reasons.append(f"plant model {meta.get('model_version')}, now {now['model_version']}")
    code_only = ""
    if meta.get("code_version") != now["code_version"]:
        code_only = f"code {meta.get('code_version')}, now {now['code_version']}"
        if not ctx.keep_code_stale:
            reasons.append(code_only)
    if meta.get("settings") != now["settings"]:
        reasons.append("other settings")
    for name in part.after:
        if meta.get("after", {}).get(name) != now["after"][name]:
            reasons.append(f"{name} changed")
    if not reasons and not code_only and meta.get("input_key") != input_key(now):
        reasons.append("other inputs")
    for rel, digest in meta.get("files", {}).items():
        path = folder / rel
        if not path.is_file() or _sha(path.read_bytes()) != digest:
            reasons.append(f"{rel} missing or changed")
            break
    if reasons:
        return State("stale", "; ".join(reasons))
    return State("done", f"kept: {code_only}" if code_only else "")


# ---------------------------------------------------------------------------------- make


def _files(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): _sha(p.read_bytes())
            for p in sorted(folder.rglob("*")) if p.is_file() and p.name != META}


def _begin(ctx: Context, part: Part) -> Path:
    """The part's staging folder, emptied (its ``part.json`` first: a part cut short is left)."""
    folder = ctx.staging / part.name
    (folder / META).unlink(missing_ok=True)
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    return folder


def _finish(ctx: Context, part: Part, folder: Path, wall_s: float) -> None:
    """Write the part's ``part.json`` (atomically: a torn file reads as not finished) and, with
    ``commit_parts``, commit its folder."""
    now = inputs(ctx, part)
    meta = {
        "part": part.name, **now, "input_key": input_key(now),
        "commit": git_commit(ctx.root),
        "sources_modified_since_commit": _modified(ctx.root,
                                                   source_files(ctx.root, part.sources)),
        "made": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "wall_s": round(wall_s, 1),
        "machine": _machine(), "files": _files(folder),
    }
    tmp = folder / f".{META}.tmp"
    tmp.write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, folder / META)
    if ctx.commit_parts:
        rel = (folder.relative_to(ctx.root)).as_posix()
        subprocess.run(["git", "add", "--", rel], cwd=ctx.root, check=True)
        subprocess.run(["git", "commit", "-q", "-m",
                        f"publish_all: {part.name} (plant model {ctx.model_version}, code "
                        f"{now['code_version']})", "--", rel], cwd=ctx.root, check=True)


def _machine() -> str:
    import platform

    return f"{platform.machine()}, {os.cpu_count()} cores"


def _make_one(ctx: Context, part: Part) -> float:
    folder = _begin(ctx, part)
    t0 = time.perf_counter()
    part.make(ctx, part, folder)
    return time.perf_counter() - t0


def _worker(root: str, model_version: int, factory: str, name: str) -> float:
    """A part in a worker process (a grid run): the parts are rebuilt there, and it by name."""
    import importlib

    ctx = Context(root=Path(root), model_version=model_version, workers=1, log=lambda s: None,
                  factory=factory)
    module, _, function = factory.partition(":")
    parts_of = getattr(importlib.import_module(module), function) if factory else all_parts
    part = {p.name: p for p in parts_of(ctx)}[name]
    return _make_one(ctx, part)


def run(ctx: Context, parts: Sequence[Part], only: str | None = None) -> list[str]:
    """Make every part that is not done, in order (each after the parts it reads), the parallel
    ones ``ctx.workers`` at a time; returns the names made. A part that fails stops the rerun
    after the parts running beside it finish; what was finished stays staged."""
    by_name = {p.name: p for p in parts}
    todo = [p for p in parts if only is None or p.name.startswith(only)]

    def ready(part: Part) -> None:
        for dep in part.after:
            if dep in by_name and state(ctx, by_name[dep]).status != "done":
                raise StagingError(f"{part.name} reads {dep}, which is not done: make it "
                                   f"first (--only {dep})")

    made: list[str] = []
    i = 0
    while i < len(todo):
        j = i + 1
        if todo[i].parallel and ctx.workers > 1:
            while j < len(todo) and todo[j].parallel:
                j += 1
        batch = [p for p in todo[i:j] if state(ctx, p).status != "done"]
        for part in batch:
            ready(part)
        if len(batch) > 1:
            made += _run_parallel(ctx, batch)
        for part in batch[:1] if len(batch) == 1 else ():
            ctx.log(f"making {part.name} ...")
            wall = _make_one(ctx, part)
            _finish(ctx, part, ctx.staging / part.name, wall)
            ctx.log(f"made {part.name} in {wall:.0f} s")
            made.append(part.name)
        i = j
    return made


def _run_parallel(ctx: Context, batch: list[Part]) -> list[str]:
    """Make ``batch`` in ``ctx.workers`` processes; each part is staged as it finishes. After a
    failure no new part starts; those running finish (and are staged), then it is raised."""
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    made: list[str] = []
    failure: BaseException | None = None
    for part in batch:
        _begin(ctx, part)
    pool = ProcessPoolExecutor(ctx.workers, mp_context=mp.get_context("spawn"))
    try:
        futures = {pool.submit(_worker, str(ctx.root), ctx.model_version, ctx.factory,
                               p.name): p for p in batch}
        ctx.log(f"making {len(batch)} parts, {ctx.workers} at a time ...")
        pending = set(futures)
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                if fut.cancelled():
                    continue
                part = futures[fut]
                try:
                    wall = fut.result()
                except Exception as exc:  # the others running finish; none starts
                    ctx.log(f"failed: {part.name}: {type(exc).__name__}: {exc}")
                    failure = failure or exc
                    for other in pending:
                        other.cancel()
                    continue
                _finish(ctx, part, ctx.staging / part.name, wall)
                ctx.log(f"made {part.name} in {wall:.0f} s")
                made.append(part.name)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    if failure is not None:
        raise failure
    return made


# ---------------------------------------------------------------------------------- swap


def blockers(ctx: Context, parts: Sequence[Part]) -> list[str]:
    """Why the staged parts cannot be published: each part not done, and any part made from
    another plant model than the others."""
    out = []
    models = set()
    for part in parts:
        st = state(ctx, part)
        meta = read_meta(ctx, part.name)
        if meta is not None:
            models.add(meta.get("model_version"))
        if st.status != "done":
            out.append(f"{part.name}: {st.status}" + (f" ({st.why})" if st.why else ""))
    if len(models) > 1:
        out.append(f"the staged parts come from plant models {sorted(models, key=str)}")
    return out


def provenance_line(meta: dict, model_version: int) -> str:
    return (f"> Plant model {model_version}; made by `benchmarks/publish_all.py` from commit "
            f"{meta['commit']} (code version {meta['code_version']} of the sources it depends "
            f"on).")


def publish_results(ctx: Context, part: Part) -> list[Path]:
    """Copy a benchmark part's files to benchmarks/results/, each .md with its provenance line
    after its title; its ``records`` stay in the staging folder alone."""
    folder, meta = ctx.staging / part.name, read_meta(ctx, part.name)
    results = ctx.root / "benchmarks" / "results"
    written = []
    for rel in meta["files"]:
        if any(rel == r or rel.startswith(f"{r}/") for r in part.records):
            continue
        src, dst = folder / rel, results / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.suffix == ".md":
            lines = src.read_text().splitlines(keepends=True)
            head = 1 if lines and lines[0].startswith("#") else 0
            line = provenance_line(meta, ctx.model_version) + "\n"
            dst.write_text("".join([*lines[:head], "\n" if head else "", line,
                                    *(["\n"] if not head else []), *lines[head:]]))
        else:
            shutil.copyfile(src, dst)
        written.append(dst)
    return written


def swap(ctx: Context, parts: Sequence[Part],
         steps: Sequence[Callable[[Context, Sequence[Part]], None]] | None = None) -> None:
    """Publish the staged parts, once every one is done and of one plant model."""
    problems = blockers(ctx, parts)
    if problems:
        raise StagingError("the published pages stay as they are; not every part is done and "
                           "of one plant model:\n  " + "\n  ".join(problems))
    for part in parts:
        if part.results:
            publish_results(ctx, part)
    for step in (steps if steps is not None else (publish_grid, readme_tables)):
        step(ctx, parts)
    ctx.log(f"published {len(parts)} parts of plant model {ctx.model_version}")


# ---------------------------------------------------------------------------------- grid


def _grid_config(ctx: Context, world: str):
    from amarl_sim.experiments.methods import METHODS
    from amarl_sim.experiments.paper_grid import (
        PAPER_EPISODES,
        PAPER_FLEETS,
        PAPER_LEARNERS,
        PAPER_SEEDS,
    )
    from amarl_sim.experiments.reproduce import ReproduceConfig

    return ReproduceConfig(world=world, seeds=len(PAPER_SEEDS), episodes=PAPER_EPISODES,
                           workers=ctx.workers, out=str(ctx.work / "paper" / f"map_{world.lower()}"),
                           learners=PAPER_LEARNERS[world], fleet=PAPER_FLEETS[world],
                           methods=tuple(METHODS), progress=False)


def _grid_jobs(ctx: Context, world: str):
    from amarl_sim.experiments import reproduce

    cfg = _grid_config(ctx, world)
    out = reproduce.grid_folder(cfg)
    # reproduce's own list of the grid's runs: the same settings as amarl paper gives them.
    return reproduce._jobs(cfg, out, out / "synthesis" / "allocation.json")


def _samples_file(abstraction: Path) -> Path:
    from amarl_sim.util.cachefile import cache_dir

    data = json.loads(abstraction.read_text())
    return cache_dir() / "abstraction" / f"{data['world']}_{data['provenance']['cache_key']}.json"


def make_synthesis(ctx: Context, part: Part, folder: Path) -> None:
    """A map's team calibration and allocation (``reproduce.prepare``, as amarl paper runs it);
    stages the allocation, the table and the calibration's samples."""
    from amarl_sim.experiments import reproduce

    world = part.name.split("/")[1]
    cfg = _grid_config(ctx, world)
    grid = reproduce.grid_folder(cfg)
    if (grid / "synthesis").exists() and not (grid / "synthesis" / "allocation.json").exists():
        shutil.rmtree(grid / "synthesis")  # a synthesis cut short
    reproduce.prepare(cfg)
    syn = grid / "synthesis"
    for name in ("allocation.json", "abstraction.json"):
        shutil.copyfile(syn / name, folder / name)
    samples = _samples_file(syn / "abstraction.json")
    (folder / "samples.json.gz").write_bytes(gzip.compress(samples.read_bytes(), mtime=0))


def restore_synthesis(ctx: Context, world: str) -> Path:
    """The staged synthesis of ``world`` in the scratch grid folder (and its samples in the
    cache), so that runs made on another machine are masked to the same allocation."""
    staged = ctx.staging / "grid" / world / "synthesis"
    syn = ctx.work / "paper" / f"map_{world.lower()}" / "synthesis"
    syn.mkdir(parents=True, exist_ok=True)
    for name in ("allocation.json", "abstraction.json"):
        if not (syn / name).is_file() or (syn / name).read_bytes() != (staged / name).read_bytes():
            shutil.copyfile(staged / name, syn / name)
    samples = _samples_file(syn / "abstraction.json")
    if not samples.is_file():
        samples.parent.mkdir(parents=True, exist_ok=True)
        samples.write_bytes(gzip.decompress((staged / "samples.json.gz").read_bytes()))
    return syn


#: What of a run folder is staged beside its compact records: what the benchmarks read.
RUN_FILES = ("episodes.csv", "options.csv", "config.json", "allocation.json", "shield.json")


def make_run(ctx: Context, part: Part, folder: Path) -> None:
    """One grid run (``train.run``, as amarl paper runs it; resumes from its checkpoint), staged
    as its compact records (``records.csv.gz``: docs/results' rows) and ``run/`` (gzipped CSVs
    and its JSON, for the benchmarks that read runs)."""
    _, world, run_name = part.name.split("/")
    stage_run(ctx, world, next(j for j in _grid_jobs(ctx, world) if j.run_name == run_name),
              folder)


def stage_run(ctx: Context, world: str, job, folder: Path,
              files: Sequence[str] = RUN_FILES) -> None:
    """Train ``job`` (masked to the staged synthesis of ``world`` where it is constrained) and
    stage its compact records and ``files`` of its folder in ``folder``."""
    from amarl_sim.experiments.train import run as train

    if job.allocation_file:
        restore_synthesis(ctx, world)
    train(job)
    out = Path(job.out)
    (folder / "records.csv.gz").write_bytes(compact_records(out))
    (folder / "run").mkdir()
    for name in files:
        src = out / name
        if not src.is_file():
            continue
        if name.endswith(".csv"):
            (folder / "run" / f"{name}.gz").write_bytes(gzip.compress(src.read_bytes(), mtime=0))
        else:
            shutil.copyfile(src, folder / "run" / name)


def compact_records(run: Path) -> bytes:
    """A run's episodes as docs/results holds them (``records.run_rows``), gzipped."""
    from amarl_sim.experiments.records import compress_rows, run_rows

    return compress_rows(run_rows(run))


def restore_runs(ctx: Context, parts: Sequence[Part]) -> Path:
    """The staged runs as a paper folder in ``runs/publish/paper`` (for the benchmarks that read
    runs): each run's staged files where the folder lacks them, and each map's synthesis."""
    maps = set()
    for part in parts:
        bits = part.name.split("/")
        if bits[0] != "grid" or bits[2] == "synthesis":
            continue
        maps.add(bits[1])
        staged = ctx.staging / part.name / "run"
        run = ctx.work / "paper" / f"map_{bits[1].lower()}" / "runs" / bits[2]
        run.mkdir(parents=True, exist_ok=True)
        for src in staged.iterdir():
            name = src.name.removesuffix(".gz")
            if not (run / name).is_file():
                data = src.read_bytes()
                (run / name).write_bytes(gzip.decompress(data) if src.suffix == ".gz" else data)
    for world in sorted(maps):
        if (ctx.staging / "grid" / world / "synthesis" / META).is_file():
            restore_synthesis(ctx, world)
    return ctx.work / "paper"


def assemble(ctx: Context, parts: Sequence[Part], out: Path) -> Path:
    """A paper folder of the staged records: per map ``episodes.csv.gz`` (the runs' rows in the
    order ``amarl report`` bundles them, so the bytes are those of amarl paper) and
    ``allocation.json``; ``provenance.json`` beside them."""
    maps: dict[str, list[str]] = {}
    for part in parts:
        bits = part.name.split("/")
        if bits[0] == "grid":
            maps.setdefault(bits[1], []).append(bits[2])
    if out.exists():
        shutil.rmtree(out)
    metas = []
    for world, names in maps.items():
        folder = out / f"map_{world.lower()}"
        folder.mkdir(parents=True)
        header, rows = None, []
        for run_name in sorted(n for n in names if n != "synthesis"):
            text = gzip.decompress((ctx.staging / "grid" / world / run_name /
                                    "records.csv.gz").read_bytes()).decode()
            first, _, body = text.partition("\n")
            header = header or first
            rows.append(body)
            metas.append(read_meta(ctx, f"grid/{world}/{run_name}"))
        data = (header or "") + "\n" + "".join(rows)
        (folder / "episodes.csv.gz").write_bytes(gzip.compress(data.encode(), mtime=0))
        if "synthesis" in names:
            shutil.copyfile(ctx.staging / "grid" / world / "synthesis" / "allocation.json",
                            folder / "allocation.json")
            metas.append(read_meta(ctx, f"grid/{world}/synthesis"))
    codes = sorted({m["code_version"] for m in metas})
    (out / "provenance.json").write_text(json.dumps({
        "plant_model": ctx.model_version,
        "commit": commit_span(ctx.root, {m["commit"] for m in metas}),
        "code_version": ", ".join(codes)}, indent=1) + "\n")
    return out


def commit_span(root: Path, commits: set[str]) -> str:
    """The commits the parts were made at, as a reader takes them in: one commit, or (each
    part committed as it finished, so each at a commit of its own) the first and the last in
    the history with how many: ``e5ab54f to 3de1db3 (93 commits, one per part)``."""
    if len(commits) <= 1:
        return next(iter(commits), "unknown")
    try:
        proc = subprocess.run(["git", "rev-list", "--topo-order", "--reverse",
                               "--abbrev-commit", "HEAD"], cwd=root, capture_output=True,
                              text=True, check=True)
        order = {c: i for i, c in enumerate(proc.stdout.split())}
    except (OSError, subprocess.CalledProcessError):
        order = {}
    ranked = sorted(commits, key=lambda c: (next((i for k, i in order.items()
                                                  if k.startswith(c) or c.startswith(k)),
                                                 len(order)), c))
    return f"{ranked[0]} to {ranked[-1]} ({len(commits)} commits, one per part)"


def publish_grid(ctx: Context, parts: Sequence[Part]) -> None:
    """``amarl report <assembled> --publish docs/results`` of the staged grid."""
    from amarl_sim.experiments.paper import publish

    folder = assemble(ctx, parts, ctx.work / "assembled")
    publish(folder, ctx.root / "docs" / "results")


def readme_tables(ctx: Context, parts: Sequence[Part]) -> None:
    """The README's headline claim and table, from the published records
    (``benchmarks/publish_readme.py``)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from publish_readme import update_readme

    update_readme(ctx.root / "README.md", ctx.root / "docs" / "results")


# ---------------------------------------------------------------------------- benchmarks


def benchmark(script: str, args: str, sources: Sequence[str] = PLANT_SOURCES,
              after: Sequence[str] = (), estimate_s: float = 60.0,
              prepare: Callable[[Context], dict[str, str]] | None = None,
              records: Sequence[str] = ()) -> Part:
    """A benchmark part: ``python benchmarks/<script>.py <args>`` with ``{out}`` the part's
    staging folder and ``{work}`` its scratch folder (both relative to the repository), and
    any other ``{key}`` from ``prepare(ctx)``; ``records``: see :class:`Part`."""
    name = f"results/{script}"

    def make(ctx: Context, part: Part, folder: Path) -> None:
        work = ctx.work / part.name
        work.mkdir(parents=True, exist_ok=True)
        keys = {"out": folder.relative_to(ctx.root).as_posix(),
                "work": work.relative_to(ctx.root).as_posix(),
                **(prepare(ctx) if prepare else {})}
        cmd = [sys.executable, f"benchmarks/{script}.py", *args.format(**keys).split()]
        ctx.log("  " + " ".join(cmd[1:]))
        subprocess.run(cmd, cwd=ctx.root, check=True)

    return Part(name=name, make=make, sources=(*sources, f"benchmarks/{script}.py"),
                after=tuple(after), settings=args, estimate_s=estimate_s, results=True,
                records=tuple(records))


def _fresh_cache(ctx: Context) -> dict[str, str]:
    cache = ctx.work / "results" / "calibration_cache"
    if cache.exists():
        shutil.rmtree(cache)  # the calibrations are timed cold
    return {"cache": cache.relative_to(ctx.root).as_posix()}


def _grid_folders(parts_of: Callable[[], Sequence[Part]]):
    def prepare(ctx: Context) -> dict[str, str]:
        paper = restore_runs(ctx, parts_of())
        rel = paper.relative_to(ctx.root).as_posix()
        return {"paper": rel, "maps": " ".join(f"{rel}/map_{m}" for m in "cab")}
    return prepare


# ------------------------------------------------------------------------------ timings


def _committed(root: Path, name: str) -> dict:
    path = root / "benchmarks" / "results" / f"{name}.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def run_estimates(root: Path) -> dict[tuple[str, str], float]:
    """Worker-seconds of one grid run per (map, method), from paper_speed.json."""
    rows = _committed(root, "paper_speed").get("rows", [])
    return {(r["map"], r["method"]): 60 * r["worker_min"] / r["runs"] for r in rows}


def calibration_estimates(root: Path) -> dict[str, float]:
    """Cold seconds of each map's team calibration, from calibration.json."""
    return {m["map"]: m["calibration_cold_s"] + m.get("synth_cached_s", 0.0)
            for m in _committed(root, "calibration").get("maps", [])}


def all_parts(ctx: Context) -> list[Part]:
    """Every part of the rerun, in the order they are made."""
    from amarl_sim.experiments.paper_grid import PAPER_GRID

    root = ctx.root
    runs, cal = run_estimates(root), calibration_estimates(root)
    parts: list[Part] = []
    for world in PAPER_GRID:
        parts.append(Part(f"grid/{world}/synthesis", make_synthesis,
                          estimate_s=cal.get(world, 300.0), settings="reproduce.prepare"))
    for world in PAPER_GRID:
        for job in sorted(_grid_jobs(ctx, world), key=lambda j: j.run_name):
            after = (f"grid/{world}/synthesis",) if job.allocation_file else ()
            parts.append(Part(f"grid/{world}/{job.run_name}", make_run, after=after,
                              estimate_s=runs.get((world, job.method), 600.0),
                              settings="train.run", parallel=True))
    grid = [p.name for p in parts]
    constrained = [n for n in grid if "__rl__" not in n]

    def grid_parts() -> list[Part]:
        return [p for p in all_parts(ctx) if p.name.startswith("grid/")]

    fidelity = _committed(root, "fidelity").get("total_wall_s", 150.0)
    parts += [
        benchmark("calibration", "--maps C,A,B --workers 2 --cache {cache} --out {out}/calibration",
                  estimate_s=sum(cal.values()) or 420.0, prepare=_fresh_cache),
        benchmark("assurance", "--runs {paper} --no-run --out {out}/assurance", after=grid,
                  estimate_s=_committed(root, "assurance").get("meta", {}).get("wall_s", 60.0),
                  prepare=_grid_folders(grid_parts)),
        benchmark("monitor_false_alarms", "{maps} --results {out}", after=constrained,
                  estimate_s=90.0, prepare=_grid_folders(grid_parts)),
        # About 100 runs of 40 episodes on Maps C and B (README: "long"); the records its pages
        # and runtime_affected.py read are staged in the part's runs/ and committed there.
        benchmark("runtime_assurance", "--maps C,B --seeds 5 --episodes 40 --change 15 "
                  "--runs {work}/runs --stage {out}/runs --results {out}", estimate_s=2400.0,
                  records=("runs",)),
        benchmark("fidelity", "--out {out}/fidelity", estimate_s=fidelity),
        benchmark("brake_sleep", "--maps C,B --seeds 3 --out {out}/brake_sleep", estimate_s=15.0),
        benchmark("physics_share", "--episodes 20 --out {out}/physics_share",
                  sources=(*PLANT_SOURCES, "benchmarks/results/paper_speed.json"),
                  estimate_s=180.0),
        benchmark("speed", "--reps 9 --out {out}/speed", estimate_s=60.0),
        benchmark("synth_cached", "--out {out}/synth_cached",
                  after=[f"grid/{w}/synthesis" for w in PAPER_GRID], estimate_s=60.0),
        benchmark("traffic", "--out {out}/traffic",
                  estimate_s=_committed(root, "traffic").get("elapsed_s", 120.0)),
        # Random tables: the synthesiser's sources only, not the plant.
        benchmark("synthesis_scaling", "--json --out {out}/synthesis_scaling",
                  sources=("amarl_sim/synthesis/**/*.py", "amarl_sim/abstraction/table.py",
                           "amarl_sim/util/**/*.py"), estimate_s=1200.0),
    ]
    return parts


def probe(root: Path = ROOT, steps: int = 6000) -> float:
    """This machine's speed against the committed results' machine: speed.json's raw stepping
    of Map B with its fleet turning, over the same stepping here (a few seconds). Above 1:
    this machine is slower, and the estimates are scaled by it."""
    sys.path.insert(0, str(root / "benchmarks"))
    import speed

    from amarl_sim.plant import load_plant

    reference = _committed(root, "speed").get("raw_steps_per_s")
    if not reference:
        return 1.0
    cfg = speed.SpeedConfig()
    plant = load_plant(cfg.world, cfg.fleet, progress=False)
    wall = min(speed.time_raw_stepping(plant, cfg, steps)[0] for _ in range(3))
    return reference / (steps / wall)


def dry_run(ctx: Context, parts: Sequence[Part], scale: float) -> str:
    """What is done, stale and left, and the time what is not done takes here."""
    lines, totals = [], {"done": 0, "stale": 0, "left": 0}
    serial = parallel = 0.0
    for part in parts:
        st = state(ctx, part)
        totals[st.status] += 1
        est = 0.0 if st.status == "done" else part.estimate_s * scale
        if part.parallel:
            parallel += est
        else:
            serial += est
        lines.append(f"{st.status:5}  {_fmt_s(est):>8}  {part.name}"
                     + (f"  ({st.why})" if st.why else ""))
    wall = serial + parallel / max(1, ctx.workers)
    problems = blockers(ctx, parts)
    lines += ["", f"{totals['done']} done, {totals['stale']} stale, {totals['left']} left of "
              f"{len(parts)} parts; plant model {ctx.model_version}.",
              f"Estimated time of what is not done: {_fmt_s(wall)} with {ctx.workers} worker(s) "
              f"(the committed results' timings x {scale:.2f}, this machine's speed against "
              f"theirs).",
              "Swap: ready." if not problems else
              f"Swap: blocked by {len(problems)} part(s) until they are made."]
    return "\n".join(lines)


def _fmt_s(s: float) -> str:
    return "-" if s == 0 else f"{s / 60:.1f} min" if s < 3600 else f"{s / 3600:.2f} h"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dry-run", action="store_true", help="list what is done, stale and left")
    ap.add_argument("--commit-parts", action="store_true",
                    help="git add and commit each part's staging folder as it finishes")
    ap.add_argument("--only", default=None, help="the parts whose names start so (grid/C, results/speed)")
    ap.add_argument("--workers", type=int, default=2, help="grid runs side by side")
    ap.add_argument("--no-swap", action="store_true", help="make parts; do not publish")
    ap.add_argument("--no-probe", action="store_true", help="dry run: do not time this machine")
    ap.add_argument("--keep-code-stale", action="store_true",
                    help="keep as done the parts whose only difference from now is the code "
                         "version (their plant model, settings, upstream parts and files "
                         "unchanged); each page's provenance line names its own")
    args = ap.parse_args(argv)
    if args.workers < 1:
        ap.error(f"--workers must be >= 1, got {args.workers}")
    ctx = Context(workers=args.workers, commit_parts=args.commit_parts,
                  keep_code_stale=args.keep_code_stale)
    parts = all_parts(ctx)
    if args.only and not any(p.name.startswith(args.only) for p in parts):
        ap.error(f"--only {args.only}: no part's name starts so (see --dry-run)")
    if args.dry_run:
        scale = 1.0 if args.no_probe else probe(ctx.root)
        print(dry_run(ctx, [p for p in parts if not args.only or p.name.startswith(args.only)],
                      scale))
        return 0
    try:
        run(ctx, parts, args.only)
        if args.no_swap or args.only:
            print("parts staged; the published pages are unchanged (run without --only and "
                  "--no-swap to publish)")
            return 0
        swap(ctx, parts)
    except StagingError as exc:
        print(f"publish_all: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

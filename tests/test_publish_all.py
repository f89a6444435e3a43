"""benchmarks/publish_all.py's staging: fake parts (no physics) in a folder of their own."""

from __future__ import annotations

import csv
import gzip
import importlib
import json
import sys
from pathlib import Path

import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name: str):
    """A module of benchmarks/, by its name (also in worker processes, which get this path)."""
    if str(BENCHMARKS) not in sys.path:
        sys.path.insert(0, str(BENCHMARKS))
    return importlib.import_module(name)


pa = _load("publish_all")


def _writer(text: str):
    """A part that writes its name and a count of how often it was made."""
    made: list[str] = []

    def make(ctx, part, folder: Path) -> None:
        made.append(part.name)
        (folder / f"{part.name}.md").write_text(f"# {part.name}\n\n{text} {len(made)}\n")

    return make, made


@pytest.fixture
def repo(tmp_path: Path) -> Path:
    (tmp_path / "src").mkdir()
    (tmp_path / "src" / "a.py").write_text("A = 1\n")
    (tmp_path / "src" / "b.py").write_text("B = 1\n")
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "notes.md").write_text("notes\n")
    return tmp_path


def _ctx(root: Path, model: int = 7, log: list | None = None):
    return pa.Context(root=root, model_version=model, workers=1,
                      log=(log.append if log is not None else lambda s: None))


def _parts(make_a, make_b):
    return [pa.Part("a", make_a, sources=("src/a.py",), results=True),
            pa.Part("b", make_b, sources=("src/b.py",), after=("a",), results=True)]


def test_a_stale_part_is_made_again_and_a_docs_change_makes_nothing(repo: Path) -> None:
    (make_a, made_a), (make_b, made_b) = _writer("alpha"), _writer("beta")
    parts, ctx = _parts(make_a, make_b), _ctx(repo)
    assert pa.run(ctx, parts) == ["a", "b"]
    assert [pa.state(ctx, p).status for p in parts] == ["done", "done"]
    meta = pa.read_meta(ctx, "a")
    assert meta["model_version"] == 7 and meta["code_version"] == pa.code_version(repo, ["src/a.py"])
    assert meta["files"] == {"a.md": pa._sha((repo / pa.STAGING_DIR / "a" / "a.md").read_bytes())}
    # Docs, and sources of no part: nothing is stale, nothing is made.
    (repo / "docs" / "notes.md").write_text("other notes\n")
    assert pa.run(ctx, parts) == [] and made_a == ["a"]
    # A's source changes: A is stale; once made again, B (which reads A) is too.
    (repo / "src" / "a.py").write_text("A = 2\n")
    st = pa.state(ctx, parts[0])
    assert st.status == "stale" and st.why.startswith("code ")
    assert pa.run(ctx, parts) == ["a", "b"] and made_a == ["a", "a"] and made_b == ["b", "b"]
    # A staged file edited by hand is not what the part made: stale.
    (repo / pa.STAGING_DIR / "b" / "b.md").write_text("edited\n")
    assert pa.state(ctx, parts[1]) == pa.State("stale", "b.md missing or changed")


def test_a_parts_records_stay_staged_and_its_pages_are_published(repo: Path) -> None:
    def make(ctx, part, folder: Path) -> None:
        (folder / "page.md").write_text("# page\n\nfrom the records\n")
        (folder / "runs" / "map_c").mkdir(parents=True)
        (folder / "runs" / "map_c" / "episodes.csv.gz").write_bytes(gzip.compress(b"e\n1\n"))
        (folder / "runs.md").write_text("# not a record\n")  # a name that only starts so

    part = pa.Part("bench", make, sources=("src/a.py",), results=True, records=("runs",))
    ctx = _ctx(repo)
    assert pa.run(ctx, [part]) == ["bench"]
    staged = repo / pa.STAGING_DIR / "bench"
    assert "runs/map_c/episodes.csv.gz" in pa.read_meta(ctx, "bench")["files"]
    pa.swap(ctx, [part], steps=())
    results = repo / "benchmarks" / "results"
    assert sorted(p.relative_to(results).as_posix() for p in results.rglob("*") if p.is_file()) \
        == ["page.md", "runs.md"]
    assert (staged / "runs" / "map_c" / "episodes.csv.gz").is_file()  # kept once, staged
    assert pa.state(ctx, part).status == "done"


def test_keep_code_stale_keeps_a_part_changed_only_in_code(repo: Path) -> None:
    (make_a, made_a), (make_b, _) = _writer("alpha"), _writer("beta")
    parts = _parts(make_a, make_b)
    pa.run(_ctx(repo), parts)
    (repo / "src" / "a.py").write_text("A = 2\n")
    ctx = _ctx(repo)
    ctx.keep_code_stale = True
    st = pa.state(ctx, parts[0])
    assert st.status == "done" and st.why.startswith("kept: code ")
    assert pa.run(ctx, parts) == [] and made_a == ["a"]
    # Anything else than the code still makes it again: an edited file, another model.
    (repo / pa.STAGING_DIR / "a" / "a.md").write_text("edited\n")
    assert pa.state(ctx, parts[0]) == pa.State("stale", "a.md missing or changed")
    ctx6 = _ctx(repo, model=6)
    ctx6.keep_code_stale = True
    assert pa.state(ctx6, parts[1]).why.startswith("plant model 7, now 6")


def test_a_part_of_another_model_version_blocks_the_swap(repo: Path) -> None:
    (make_a, _), (make_b, made_b) = _writer("alpha"), _writer("beta")
    parts = _parts(make_a, make_b)
    pa.run(_ctx(repo, model=6), parts)
    ctx = _ctx(repo, model=7)
    assert pa.state(ctx, parts[1]) == pa.State("stale", "plant model 6, now 7")
    pa.run(ctx, parts, only="a")  # B is left of model 6
    problems = pa.blockers(ctx, parts)
    assert any(p.startswith("b: stale (plant model 6, now 7") for p in problems)
    assert "the staged parts come from plant models [6, 7]" in problems
    with pytest.raises(pa.StagingError, match="b: stale"):
        pa.swap(ctx, parts, steps=())
    assert not (repo / "benchmarks" / "results").exists()  # nothing published
    # Made again on model 7: the swap publishes, each page naming its model and commit.
    assert pa.run(ctx, parts) == ["b"] and made_b == ["b", "b"]
    pa.swap(ctx, parts, steps=())
    lines = (repo / "benchmarks" / "results" / "b.md").read_text().splitlines()
    assert lines[0] == "# b" and lines[1] == "" and lines[3] == "" and lines[4] == "beta 2"
    assert lines[2].startswith("> Plant model 7; made by `benchmarks/publish_all.py` from commit ")
    assert f"(code version {pa.code_version(repo, ['src/b.py'])} " in lines[2]


def test_an_interrupted_part_resumes_where_it_stopped(repo: Path) -> None:
    steps_made: list[int] = []
    stop = {"at": 2}

    def long_make(ctx, part, folder: Path) -> None:
        work = ctx.work / part.name
        work.mkdir(parents=True, exist_ok=True)
        progress = work / "progress.json"
        done = json.loads(progress.read_text()) if progress.exists() else []
        for step in range(len(done), 5):
            if step == stop["at"]:
                stop["at"] = None
                raise KeyboardInterrupt  # the machine is taken away mid-part
            steps_made.append(step)
            done.append(step)
            progress.write_text(json.dumps(done))
        (folder / "out.json").write_text(json.dumps(done))

    (make_a, made_a), _ = _writer("alpha"), None
    parts = [pa.Part("a", make_a, sources=("src/a.py",)),
             pa.Part("long", long_make, sources=("src/b.py",), after=("a",))]
    ctx = _ctx(repo)
    with pytest.raises(KeyboardInterrupt):
        pa.run(ctx, parts)
    assert pa.state(ctx, parts[0]).status == "done"
    assert pa.state(ctx, parts[1]) == pa.State("left", "interrupted: goes on from where it stopped")
    assert pa.read_meta(ctx, "long") is None  # cut short: no part.json
    assert pa.run(ctx, parts) == ["long"] and made_a == ["a"]
    assert steps_made == [0, 1, 2, 3, 4]  # steps 0 and 1 were not made twice
    assert json.loads((repo / pa.STAGING_DIR / "long" / "out.json").read_text()) == [0, 1, 2, 3, 4]


def _sleeper(ctx, part, folder: Path) -> None:
    """A part of its own process: it writes its pid; ``fail`` fails after a while."""
    import os
    import time

    time.sleep(0.3)
    if part.name == "fail":
        raise RuntimeError("a run that fails")
    (folder / "pid.txt").write_text(str(os.getpid()))


def parallel_parts(ctx) -> list:
    """Three runs side by side, then one that reads them (rebuilt in each worker by name)."""
    names = getattr(ctx, "names", None) or ("r0", "r1", "r2")
    runs = [pa.Part(n, _sleeper, sources=("src/a.py",), parallel=True) for n in names]
    return [*runs, pa.Part("after", _sleeper, sources=("src/b.py",), after=tuple(names))]


def test_parallel_parts_run_in_worker_processes_and_a_failure_keeps_the_others(
    repo: Path
) -> None:
    import os

    ctx = pa.Context(root=repo, model_version=7, workers=2, log=lambda s: None,
                     factory="test_publish_all:parallel_parts")
    parts = parallel_parts(ctx)
    assert sorted(pa.run(ctx, parts)) == ["after", "r0", "r1", "r2"]
    pids = {(repo / pa.STAGING_DIR / n / "pid.txt").read_text() for n in ("r0", "r1", "r2")}
    assert str(os.getpid()) not in pids and len(pids) <= 2  # two workers
    assert all(pa.state(ctx, p).status == "done" for p in parts)
    # A failing run: the run beside it is staged, the rerun stops, nothing after it is made.
    ctx.factory = "test_publish_all:failing_parts"
    parts = failing_parts(ctx)
    with pytest.raises(RuntimeError, match="a run that fails"):
        pa.run(ctx, parts)
    assert pa.state(ctx, parts[0]).status == "done" and pa.read_meta(ctx, "fail") is None


def failing_parts(ctx) -> list:
    return [pa.Part("ok", _sleeper, sources=("src/a.py",), parallel=True),
            pa.Part("fail", _sleeper, sources=("src/a.py",), parallel=True),
            pa.Part("later", _sleeper, sources=("src/a.py",), after=("fail",))]


def test_the_dry_run_lists_done_stale_and_left_with_an_estimate(repo: Path) -> None:
    (make_a, _), (make_b, _) = _writer("alpha"), _writer("beta")
    parts = [*_parts(make_a, make_b), pa.Part("c", make_a, sources=("src/b.py",),
                                               estimate_s=600.0)]
    ctx = _ctx(repo)
    pa.run(ctx, parts, only="a")
    pa.run(ctx, parts, only="b")
    (repo / "src" / "b.py").write_text("B = 2\n")
    text = pa.dry_run(ctx, parts, scale=2.0)
    lines = text.splitlines()
    assert lines[0].startswith("done") and lines[0].endswith("  a")
    assert lines[1].startswith("stale") and "b  (code " in lines[1]
    assert lines[2].startswith("left") and "20.0 min" in lines[2] and lines[2].endswith("  c")
    assert "1 done, 1 stale, 1 left of 3 parts; plant model 7." in text
    assert "x 2.00" in text and "Swap: blocked by 2 part(s)" in text


def test_the_staged_records_assemble_to_amarl_papers_bundle_byte_for_byte(tmp_path: Path) -> None:
    from amarl_sim.experiments import paper, records
    from amarl_sim.experiments.train import CSV_FIELDS

    grid = tmp_path / "paper" / "map_c"
    ctx = _ctx(tmp_path)
    parts = []
    for name in ("C__rl__iql__seed1", "C__amarl__iql__seed0", "C__rl__iql__seed0"):
        run = grid / "runs" / name
        run.mkdir(parents=True)
        with (run / "episodes.csv").open("w", newline="") as f:
            w = csv.DictWriter(f, CSV_FIELDS, extrasaction="ignore")
            w.writeheader()
            for ep in range(3):
                for rid in ("robot_0", "robot_1"):
                    w.writerow({"episode": ep, "robot": rid, "robot_type": "runner",
                                "mission_success": 1, "outcome": "success", "risk": 0.01 * ep,
                                "team_risk": 0.02 * ep, "battery_left_pct": 60 - ep,
                                "battery_category": "Efficient"})
        staged = tmp_path / pa.STAGING_DIR / "grid" / "C" / name
        staged.mkdir(parents=True)
        (staged / "records.csv.gz").write_bytes(pa.compact_records(run))
        (staged / pa.META).write_text(json.dumps({"commit": "abc1234", "code_version": "c0de"}))
        parts.append(pa.Part(f"grid/C/{name}", make=None))
    out = pa.assemble(ctx, parts, tmp_path / "assembled")
    assert (out / "map_c" / "episodes.csv.gz").read_bytes() == records.bundle(grid).read_bytes()
    assert json.loads((out / "provenance.json").read_text()) == {
        "plant_model": 7, "commit": "abc1234", "code_version": "c0de"}
    rows = list(csv.DictReader(gzip.open(out / "map_c" / "episodes.csv.gz", "rt")))
    assert len(rows) == 18 and rows[0]["method"] == "amarl"
    # The swap's grid step: the assembled records published, the page naming model and commit.
    synthesis = tmp_path / pa.STAGING_DIR / "grid" / "C" / "synthesis"
    synthesis.mkdir()
    from test_paper import ALLOCATION

    (synthesis / "allocation.json").write_text(json.dumps(ALLOCATION))
    (synthesis / "abstraction.json").write_text(json.dumps(
        {"world": "C", "provenance": {"cache_key": "publish_all_test"}}))
    (synthesis / "samples.json.gz").write_bytes(gzip.compress(b'{"holdout": []}', mtime=0))
    (synthesis / pa.META).write_text(json.dumps({"commit": "def5678", "code_version": "c0de"}))
    pa.publish_grid(ctx, [*parts, pa.Part("grid/C/synthesis", make=None)])
    page = (tmp_path / "docs" / "results.md").read_text()
    assert ("The records come from plant model 7, made at commits abc1234 to def5678 (2 "
            "commits, one per part) (code version c0de of the sources") in page
    published = tmp_path / "docs" / "results" / "map_c"
    assert (published / "episodes.csv.gz").read_bytes() == records.bundle(grid).read_bytes()
    assert paper.check(tmp_path / "docs" / "results", tmp_path / "docs" / "results.md") == []
    # A run's files for the benchmarks, put back where a run folder lacks them.
    staged_run = tmp_path / pa.STAGING_DIR / "grid" / "C" / "C__rl__iql__seed0" / "run"
    staged_run.mkdir()
    (staged_run / "options.csv.gz").write_bytes(gzip.compress(b"a,b\n1,2\n", mtime=0))
    (staged_run / "config.json").write_text("{}")
    pa.restore_runs(ctx, [pa.Part("grid/C/C__rl__iql__seed0", make=None)])
    back = tmp_path / pa.WORK_DIR / "paper" / "map_c" / "runs" / "C__rl__iql__seed0"
    assert (back / "options.csv").read_bytes() == b"a,b\n1,2\n"
    assert (back / "config.json").read_text() == "{}"
    restored = tmp_path / pa.WORK_DIR / "paper" / "map_c" / "synthesis"
    assert json.loads((restored / "allocation.json").read_text()) == ALLOCATION
    assert pa._samples_file(restored / "abstraction.json").read_text() == '{"holdout": []}'


def test_the_rerun_holds_every_grid_run_and_benchmark() -> None:
    from amarl_sim.experiments.paper_grid import PAPER_GRID, PAPER_SEEDS

    ctx = pa.Context(workers=2, log=lambda s: None)
    parts = pa.all_parts(ctx)
    names = [p.name for p in parts]
    assert len(names) == len(set(names))
    runs = [p for p in parts if p.name.startswith("grid/") and not p.name.endswith("/synthesis")]
    assert len(runs) == sum(len(lr) * 3 * len(PAPER_SEEDS) for lr, _ in PAPER_GRID.values())
    assert all(p.parallel for p in runs)
    for p in runs:  # a masked run reads its map's synthesis, an RL run nothing
        world = p.name.split("/")[1]
        assert p.after == (() if "__rl__" in p.name else (f"grid/{world}/synthesis",))
    by_name = {p.name: p for p in parts}
    assert set(by_name["results/assurance"].after) == {p.name for p in parts
                                                       if p.name.startswith("grid/")}
    for bench in ("calibration", "assurance", "monitor_false_alarms", "runtime_assurance",
                  "fidelity", "brake_sleep", "physics_share", "speed", "traffic",
                  "synthesis_scaling"):
        assert by_name[f"results/{bench}"].results
    # The runtime benchmark's records (what its pages and runtime_affected.py read) are staged.
    runtime = by_name["results/runtime_assurance"]
    assert runtime.records == ("runs",) and "--stage {out}/runs" in runtime.settings
    # Every part comes after the parts it reads.
    for i, p in enumerate(parts):
        assert all(names.index(d) < i for d in p.after)
    # The synthesis benchmark reads no plant source: a plant change leaves it fresh.
    assert not any(s.startswith("worlds") for s in by_name["results/synthesis_scaling"].sources)


def test_the_readme_blocks_come_from_the_published_records(tmp_path: Path) -> None:
    readme_mod = _load("publish_readme")
    docs = Path(__file__).resolve().parents[1] / "docs" / "results"
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert readme_mod.render(text, docs) == text  # the README's table is the records'
    readme = tmp_path / "README.md"
    row = next(line for line in text.splitlines() if line.startswith("| C | "))
    wrong = "| C | 50 % |" + row.split("|", 3)[3]
    assert wrong != row
    readme.write_text(text.replace(row, wrong))
    assert readme_mod.update_readme(readme, docs) and readme.read_text() == text
    # A claim with its joint figures (written since) replaces the hand-written sentence.
    for m in ("a", "b", "c"):
        (tmp_path / "docs" / f"map_{m}").mkdir(parents=True)
        for f in ("episodes.csv.gz", "allocation.json"):
            (tmp_path / "docs" / f"map_{m}" / f).write_bytes((docs / f"map_{m}" / f).read_bytes())
    alloc_b = tmp_path / "docs" / "map_b" / "allocation.json"
    alloc = json.loads(alloc_b.read_text())
    alloc["claim"] = {**alloc["claim"], "sentence": "With 95% confidence, a new claim.",
                      "joint": {}, "energy_factor_samples": "one ratio per mission"}
    alloc_b.write_text(json.dumps(alloc))
    new = readme_mod.render(text, tmp_path / "docs")
    assert "for example on Map B: *with 95% confidence, a new claim.* ([docs/assurance.md]" in new
    assert "independence the energy factors assume" not in new


def test_the_command_line_keeps_code_stale_parts_when_asked(monkeypatch, tmp_path: Path) -> None:
    seen = []
    monkeypatch.setattr(pa, "all_parts", lambda ctx: [pa.Part("a", _writer("x")[0])])
    monkeypatch.setattr(pa, "run", lambda ctx, parts, only: seen.append(ctx.keep_code_stale))
    assert pa.main(["--only", "a"]) == 0
    assert pa.main(["--only", "a", "--keep-code-stale"]) == 0
    assert seen == [False, True]

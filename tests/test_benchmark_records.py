"""The claim's and the facility's benchmarks read back the records they stage for committing:
``benchmarks/assurance.py --stage`` and ``benchmarks/facility_learning.py``, on a few of the
published grid's staged runs of Map C."""

from __future__ import annotations

import csv
import gzip
import io
import shutil
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
STAGED_C = ROOT / "benchmarks" / "staging" / "grid" / "C"
RUNS = ("C__amarl-shield__iql__seed0", "C__amarl-shield__wolf_phc__seed1",
        "C__amarl__iql__seed0", "C__rl__iql__seed2")


@pytest.fixture(scope="module")
def bench():
    for p in (ROOT, ROOT / "benchmarks"):
        if str(p) not in sys.path:
            sys.path.insert(0, str(p))
    import assurance
    import facility_learning

    return assurance, facility_learning


@pytest.fixture()
def grid(tmp_path) -> Path:
    """A grid folder as ``amarl reproduce`` leaves it (plain ``.csv``), from staged C runs."""
    folder = tmp_path / "map_c"
    (folder / "synthesis").mkdir(parents=True)
    for name in ("allocation.json", "abstraction.json"):
        shutil.copyfile(STAGED_C / "synthesis" / name, folder / "synthesis" / name)
    for run in RUNS:
        dest = folder / "runs" / run
        dest.mkdir(parents=True)
        for src in (STAGED_C / run / "run").iterdir():
            if src.suffix == ".gz":
                (dest / src.stem).write_bytes(gzip.decompress(src.read_bytes()))
            else:
                shutil.copyfile(src, dest / src.name)
    return folder


def test_the_staged_copy_gives_the_same_report_and_bytes(bench, grid, tmp_path) -> None:
    assurance, _ = bench
    before = assurance.analyse_map(grid)
    dest = tmp_path / "staged" / "map_c"
    written = assurance.stage(grid, dest)
    assert all(p.suffix == ".gz" for p in written if p.name.startswith(("episodes", "options",
                                                                         "abstraction")))
    # RL's run is not the claim's: not staged
    assert not (dest / "runs" / "C__rl__iql__seed2").exists()
    for run in RUNS[:3]:
        for name in ("episodes.csv", "options.csv"):
            assert gzip.decompress((dest / "runs" / run / f"{name}.gz").read_bytes()) == \
                (grid / "runs" / run / name).read_bytes()
    after = assurance.analyse_map(dest)
    assert after == before
    assert before["methods"]["amarl-shield"]["episodes"] == 400
    assert before["methods"]["amarl"]["runs"] == 1
    assert assurance.stage(dest, dest) == []  # reading from the staged copy itself


def test_a_map_without_paper_settings_or_a_settings_file_is_refused(bench, monkeypatch,
                                                                    capsys) -> None:
    assurance, _ = bench
    monkeypatch.setattr(sys, "argv", ["assurance.py", "--maps", "Q", "--no-run"])
    with pytest.raises(SystemExit) as exc:
        assurance.main()
    assert "experiments/map_q.yaml" in str(exc.value) and "--maps Q" in str(exc.value)


def test_the_facility_results_count_the_staged_episodes(bench, grid, tmp_path) -> None:
    assurance, facility = bench
    staged = tmp_path / "facility"
    # Map C's runs under Map E's names: the counting is what is checked, not the plant
    for run in RUNS:
        dest = staged / "runs" / run.replace("C__", "E__")
        dest.mkdir(parents=True)
        (dest / "episodes.csv.gz").write_bytes(
            gzip.compress((grid / "runs" / run / "episodes.csv").read_bytes()))
    res = facility.results(staged, tmp_path / "out" / "facility_learning")
    rows = list(csv.DictReader(io.StringIO((grid / "runs" / RUNS[3] / "episodes.csv").read_text())))
    episodes = {r["episode"] for r in rows}
    over = {r["episode"] for r in rows if float(r["team_risk"]) > res["max_risk"]}
    rl = res["figures"]["iql/rl"]
    assert rl["episodes"] == len(episodes) and rl["risk_violations"] == len(over)
    last = sorted(episodes, key=int)[-50:]
    assert rl["success_last_50"] == sum(
        next(r for r in rows if r["episode"] == e)["mission_success"] == "1" for e in last)
    assert res["figures"]["wolf_phc/amarl-shield"]["seeds"] == 1
    text = (tmp_path / "out" / "facility_learning.md").read_text()
    assert "| Independent-Q | RL | 1 x 200 |" in text
    assert (tmp_path / "out" / "facility_learning_e.png").stat().st_size > 10_000


def test_a_staged_deep_run_of_the_current_defaults_recorded_them(bench) -> None:
    """Every staged deep run whose part names its learner's current defaults revision ran with
    those defaults: a default changed without ``DEFAULTS_REVISION`` raised would leave older
    evidence passing for new, and this fails."""
    import json

    import deep_marl

    from amarl_sim.learners import learner_config
    from amarl_sim.learners.deep.config import settings_record

    checked = 0
    staging = ROOT / "benchmarks" / "staging"
    for meta_path in sorted([*(staging / "deep").glob("*/*/part.json"),
                             *(staging / deep_marl.LONG_KIND).glob("*/*/part.json")]):
        learner = meta_path.parent.name.split("__")[2]
        episodes = (deep_marl.LONG_EPISODES if meta_path.parts[-4] == deep_marl.LONG_KIND
                    else deep_marl.EPISODES)
        if json.loads(meta_path.read_text())["settings"] != deep_marl.part_settings(learner,
                                                                                    episodes):
            continue  # stale: made again before it counts
        recorded = json.loads((meta_path.parent / "run" / "learner_config.json").read_text())
        expected = json.loads(json.dumps(settings_record(learner_config(learner))))
        assert recorded == expected, meta_path.parent.name
        checked += 1
    assert checked >= 54  # MAPPO's and IPPO's 54 at least


STAGED_E = ROOT / "benchmarks" / "results" / "runtime_e" / "runs" / "map_e"
RUNTIME_RUNS = ("source-x2__monitor__seed0", "source-x2__off__seed0")


def test_the_runtime_benchmark_reads_its_staged_copy_as_the_runs(tmp_path) -> None:
    """``runtime_assurance.py --stage`` keeps what its report and ``runtime_affected.py`` read:
    a monitored run and its unmonitored pair of the committed Map E records, unpacked as
    training leaves them, staged again, read alike from both."""
    for p in (ROOT, ROOT / "benchmarks"):
        if str(p) not in sys.path:
            sys.path.insert(0, str(p))
    import runtime_affected
    import runtime_assurance

    plain = tmp_path / "runs" / "map_e"
    for src in [STAGED_E / "synthesis", *(STAGED_E / r for r in RUNTIME_RUNS)]:
        dest = plain / src.name
        dest.mkdir(parents=True)
        for f in src.iterdir():
            if f.suffix == ".gz":
                (dest / f.stem).write_bytes(gzip.decompress(f.read_bytes()))
            else:
                shutil.copyfile(f, dest / f.name)
    for run in RUNTIME_RUNS:  # as trained: each run holds the table it started from
        shutil.copyfile(plain / "synthesis" / "abstraction.json", plain / run / "abstraction.json")
    staged = tmp_path / "staged" / "map_e"
    written = runtime_assurance.stage(plain, staged)
    assert {p.name for p in written} >= {"episodes.csv.gz", "options.csv.gz", "monitor.csv.gz",
                                         "runtime.json", "allocations.jsonl", "config.json",
                                         "abstraction.json.gz", "allocation.json"}
    assert not any(p.parent.name in RUNTIME_RUNS and p.name.startswith("abstraction")
                   for p in written)  # a run's own table only where it is not the map's
    for run in RUNTIME_RUNS:
        for name in ("episodes.csv", "options.csv"):
            assert gzip.decompress((staged / run / f"{name}.gz").read_bytes()) == \
                (plain / run / name).read_bytes()
    job = {"out": str(plain / RUNTIME_RUNS[0]), "episodes": 40, "seed": 0,
           "scenario": "source-x2:valve_4@15"}
    assert runtime_assurance._read(job, 15, 0.75) == runtime_assurance._read(
        {**job, "out": str(staged / RUNTIME_RUNS[0])}, 15, 0.75)
    assert runtime_assurance.finished(staged / RUNTIME_RUNS[0])
    shifts = runtime_affected.measure(plain.parent, 15, 3.0, 3)
    assert shifts == runtime_affected.measure(staged.parent, 15, 3.0, 3)
    entry = shifts["E"]["source-x2"][0]
    assert entry["affected_entries"] and entry["alarm"]  # the doubled valve: found and alarmed
    assert runtime_assurance.stage(staged, staged) == []


def test_the_runtime_benchmark_runs_map_e_as_its_grid_does() -> None:
    """Map E's runtime runs synthesise on the table of its grid's settings file (the targeted
    calibration of three near legs), with the file's fleet and synthesis method."""
    for p in (ROOT, ROOT / "benchmarks"):
        if str(p) not in sys.path:
            sys.path.insert(0, str(p))
    import runtime_assurance

    from amarl_sim.experiments.reproduce import load_config

    spec = runtime_assurance.MAPS["E"]
    grid = load_config(ROOT / spec["settings"])
    assert (spec["fleet"], spec["encoding"]) == (grid.fleet, grid.encoding)
    settings = grid.team_calibration()
    assert (settings.mode, settings.near_legs, settings.target_encoding) == (
        "targeted", 3, "compositional")


def test_the_plateau_check_counts_windows_and_tells_a_rise_from_a_ceiling(bench) -> None:
    """deep_marl's plateau check: missions completed per window over the seeds, and Fisher's
    test of the last two windows (a rate at its ceiling is flat, a clear rise is not)."""
    import deep_marl

    def run(successes: list[int]) -> dict:
        return {"episodes": [[{"mission_success": str(s)}] for s in successes]}

    ceiling = [run([1] * 300), run([1] * 299 + [0])]
    ws = deep_marl.windows(ceiling)
    assert [w["episodes"] for w in ws] == [[75, 149], [150, 224], [225, 299]]
    assert [w["successes"] for w in ws] == [150, 150, 149] and ws[-1]["n"] == 150
    assert deep_marl.change_p(ws) >= 0.05
    rising = [run([0] * 225 + [1] * 75)] * 2
    ws = deep_marl.windows(rising)
    assert [w["successes"] for w in ws] == [0, 0, 150]
    assert deep_marl.change_p(ws) < 1e-6
    assert deep_marl.change_p(deep_marl.windows([run([1] * 100)])) is None  # one window
    failed = {"episodes": [[{"mission_success": "0", "failure": why}] for why in
                           ["robot_0: battery empty"] * 70 + ["robot_1: battery below 20 %"] * 4
                           + ["robot_0: option out of time"]] + [[{"mission_success": "1",
                                                                   "failure": ""}]] * 5}
    assert deep_marl.failure_causes([failed]) == {
        "battery empty": 70 - 5, "battery under the minimum": 4, "other": 1}


def test_the_false_alarm_replay_counts_the_grid_s_learners_only(bench, grid, tmp_path) -> None:
    """``monitor_false_alarms.py`` replays every finished AMARL run of a paper grid's folder
    but one of a learner the grid does not have (a deep run left beside it): that one is named
    and not counted among the grid's unchanged runs."""
    import json

    import monitor_false_alarms

    for run in (grid / "runs").iterdir():
        (run / "learner_state.json").write_text("{}")  # finished, as training leaves it
    stray = grid / "runs" / "C__amarl-shield__qmix__seed0"
    shutil.copytree(grid / "runs" / RUNS[0], stray)
    cfg = json.loads((stray / "config.json").read_text())
    (stray / "config.json").write_text(json.dumps({**cfg, "learner": "qmix"}))
    out = tmp_path / "out"
    assert monitor_false_alarms.main([str(grid), "--results", str(out)]) == 0
    runs = json.loads((out / "monitor_false_alarms.json").read_text())["runs"]
    assert sorted(r["learner"] for r in runs) == ["iql", "iql", "wolf_phc"]

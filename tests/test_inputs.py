"""Bad inputs as a new user writes them: each one a named error, before any work starts."""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import re
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import pytest
import yaml

from amarl_sim import assets
from amarl_sim.fleet import load_robot_types
from amarl_sim.geometry import CLEARANCE_BYTES_PER_CELL
from amarl_sim.util.errors import ConfigError, NoSafePolicyError
from amarl_sim.world import load_world


def test_config_errors_cross_a_pickle_with_their_fields() -> None:
    for err in (ConfigError("w.yaml", "mission.max_risk", "out of range", "use <= 1"),
                NoSafePolicyError("w.yaml", "mission.max_risk", "no safe policy")):
        back = pickle.loads(pickle.dumps(err))
        assert type(back) is type(err) and str(back) == str(err)
        assert (back.source, back.field, back.problem, back.fix) == (
            err.source, err.field, err.problem, err.fix,
        )
        assert back.exit_code == err.exit_code
    assert NoSafePolicyError.exit_code == 3 and ConfigError.exit_code == 2


# --------------------------------------------------------------------------- world files


def _world_c() -> dict:
    return yaml.safe_load(assets.world_path("C").read_text())


def _load(tmp_path: Path, data: dict | str, name: str = "w.yaml", **kw):
    f = tmp_path / name
    f.write_text(data if isinstance(data, str) else yaml.safe_dump(data, sort_keys=False))
    return load_world(f, **kw)


def _error(tmp_path: Path, data: dict | str, **kw) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        _load(tmp_path, data, **kw)
    assert str(tmp_path / "w.yaml") in str(info.value)
    return info.value


def test_two_patrol_points_with_one_name(tmp_path: Path) -> None:
    text = assets.world_path("C").read_text()
    text = text.replace("  p4: {at: [6, 2], room: south_west}",
                        "  p3: {at: [6, 2], room: south_west}")
    err = _error(tmp_path, text)
    assert err.field == "patrol_points.p3" and "defined twice (lines 27 and 28)" in err.problem


def test_two_rooms_with_one_name(tmp_path: Path) -> None:
    text = assets.world_path("C").read_text().replace("  south_west: {", "  north_west: {")
    err = _error(tmp_path, text)
    assert err.field == "rooms.north_west" and "defined twice" in err.problem


def test_two_sources_with_one_name(tmp_path: Path) -> None:
    d = _world_c()
    d["sources"][1]["name"] = "valve_north"
    err = _error(tmp_path, d)
    assert err.field == "sources[1].name" and "also the name of sources[0]" in err.problem


def test_two_robot_types_with_one_name(tmp_path: Path) -> None:
    text = assets.fleet_file_path().read_text().replace("  scutum:", "  runner:")
    f = tmp_path / "fleet.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_robot_types(f)
    assert info.value.field == "robot_types.runner" and "defined twice" in info.value.problem


def test_room_outside_the_outline(tmp_path: Path) -> None:
    d = _world_c()
    d["rooms"]["annex"] = {"rect": [20, 0, 25, 4]}
    err = _error(tmp_path, d)
    assert err.field == "rooms.annex.rect" and "outside the outline" in err.problem


def test_source_outside_the_plant(tmp_path: Path) -> None:
    d = _world_c()
    d["sources"][0]["at"] = [10, 15]
    err = _error(tmp_path, d)
    assert err.field == "sources[0].at" and "outside the outline" in err.problem


def test_source_inside_a_wall_is_a_warning_that_says_why(tmp_path: Path) -> None:
    d = _world_c()
    d["sources"][0]["at"] = [6, 9]  # open floor of the north-west room
    world = _load(tmp_path, d)
    assert [w.split(": ")[1] for w in world.warnings] == ["sources[1].at"]  # valve_south only
    assert "inside a wall" in world.warnings[0] and "do not attenuate" in world.warnings[0]


def test_wall_outside_the_outline(tmp_path: Path) -> None:
    d = _world_c()
    d["walls"][0]["to"] = [30, 7.25]
    err = _error(tmp_path, d)
    assert err.field == "walls[0].to" and "outside the outline" in err.problem


def test_empty_world_file(tmp_path: Path) -> None:
    err = _error(tmp_path, "")
    assert err.field == "(top level)" and err.problem == "the file is empty"
    assert "NoneType" not in str(err)


@pytest.mark.parametrize(
    "mutate,field,words",
    [
        (lambda d: d["mission"].update(visits_per_point=2.5), "mission.visits_per_point",
         "whole number"),
        (lambda d: d["mission"].update(inspection_s=200), "mission.inspection_s",
         "does not fit in an option"),
        (lambda d: d.update(name="../../etc"), "name", "not a usable name"),
        (lambda d: d.update(walls=5), "walls", "expected a list of walls, got 5"),
        (lambda d: d.update(rooms=[1, 2]), "rooms", "expected a mapping of fields, got a list"),
        (lambda d: d["mission"].update(max_risk=float("nan")), "mission.max_risk", "finite"),
        (lambda d: d["mission"].update(max_risk=10**400), "mission.max_risk", "finite"),
    ],
)
def test_retyped_and_out_of_range_fields(tmp_path: Path, mutate, field: str, words: str) -> None:
    d = _world_c()
    mutate(d)
    err = _error(tmp_path, d)
    assert err.field == field and words in str(err), err


def test_a_folder_or_binary_file_as_world(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not a regular file"):
        load_world(tmp_path)
    f = tmp_path / "w.yaml"
    f.write_bytes(b"name: C\n\xff\xfe")
    with pytest.raises(ConfigError, match="not UTF-8 text"):
        load_world(f)


# --------------------------------------------------------------------------- resource limits


def _square(side_m: float) -> dict:
    return {
        "name": "big", "outline": [[0, 0], [side_m, 0], [side_m, side_m], [0, side_m]],
        "depot": {"at": [5, 5]}, "patrol_points": {"p1": {"at": [8, 8]}},
        "mission": {"max_risk": 0.1, "min_battery_pct": 30},
    }


@pytest.mark.parametrize("side_m", [1000.0, 200.0])
def test_a_large_plant_is_refused_before_its_grid_is_allocated(tmp_path: Path, side_m) -> None:
    tracemalloc.start()
    try:
        err = _error(tmp_path, _square(side_m))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 50 * 2**20  # the grid (2.5e9 cells at 1 km) was never allocated
    cells = f"{int(side_m / 0.02) + 1:,}"
    assert err.field == "outline"
    assert f"{side_m:g} m x {side_m:g} m" in err.problem and "at 0.02 m" in err.problem
    assert f"{cells} x {cells} cells" in err.problem and "GiB" in err.problem
    assert "AMARL_MAX_GRID_MB" in err.fix


def test_the_grid_limit_can_be_set_and_the_estimate_holds(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("AMARL_MAX_GRID_MB", "1")
    err = _error(tmp_path, _world_c())
    assert "1,001 x 601 cells" in err.problem and "over the limit of 1 MiB" in err.problem
    monkeypatch.delenv("AMARL_MAX_GRID_MB")
    # The estimate per cell is at least what building the map and a flood fill take.
    tracemalloc.start()
    try:
        world = _load(tmp_path, _world_c(), check_reachability=True)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    cmap = world.clearance_map()
    assert peak <= cmap.nx * cmap.ny * CLEARANCE_BYTES_PER_CELL, peak / (cmap.nx * cmap.ny)


def test_the_heat_map_is_no_finer_than_the_picture(tmp_path: Path, monkeypatch) -> None:
    from amarl_sim.render import topdown

    shapes = []
    real = topdown.dose_rate_field
    monkeypatch.setattr(topdown, "dose_rate_field", lambda xx, *a, **k: shapes.append(xx.shape)
                        or real(xx, *a, **k))
    world = load_world(assets.world_path("C"))
    # 1 mm would be 20,000 x 12,000 cells (about 2 GB of arrays).
    topdown.draw_world(world, tmp_path / "c.png", heat_resolution_m=0.001)
    assert shapes == [(960, 1600)]


# --------------------------------------------------------------------------- the command line


def amarl(*args: str, cwd: Path | None = None, cache: Path | None = None
          ) -> tuple[subprocess.CompletedProcess, float]:
    """Run the command line; ``cache``: its cache folder (``AMARL_CACHE_DIR``)."""
    env = None if cache is None else {**os.environ, "AMARL_CACHE_DIR": str(cache)}
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "amarl_sim.cli", *args], capture_output=True,
                       text=True, check=False, cwd=cwd, env=env)
    return r, time.perf_counter() - t0


HOT_TINY_WORLD = """\
name: tiny_hot
outline: [[0, 0], [8, 0], [8, 4], [0, 4]]
depot: {at: [1.5, 2]}
patrol_points:
  p1: {at: [6.5, 2]}
sources:
  - {name: leak, at: [6.5, 3.2], strength_gy_per_h_at_1m: 150, radius_m: 0.5}
mission: {visits_per_point: 1, max_risk: 0.0001, min_battery_pct: 30}
"""


def test_amarl_on_a_world_no_allocation_fits_exits_like_synth(tmp_path: Path) -> None:
    world = tmp_path / "tiny.yaml"
    world.write_text(HOT_TINY_WORLD)
    synth, _ = amarl("synth", str(world), "--fleet", "runner", "--out", str(tmp_path / "s"))
    assert synth.returncode == 3 and "no safe policy" in synth.stdout
    for method in ("amarl", "amarl-shield"):
        r, _ = amarl("train", str(world), "--fleet", "runner", "--method", method,
                     "--episodes", "2", "--out", str(tmp_path / method))
        assert r.returncode == 3, r.stderr
        assert "Traceback" not in r.stderr
        line = r.stderr.strip().splitlines()[-1]
        assert line.startswith(f"amarl: error: {world}: mission.max_risk: no safe policy: ")
        least = re.search(r"least expected team risk ([0-9.]+)", synth.stdout)
        assert least and f"the least expected team risk {least[1]}" in line  # what synth said
        assert "raise mission.max_risk to at least" in line
        assert not (tmp_path / method / "episodes.csv").exists()


@pytest.mark.parametrize("command", [["train", "C"], ["synth", "C"], ["reproduce", "C"]])
def test_out_naming_an_existing_file_is_refused_at_once(tmp_path: Path, command) -> None:
    target = tmp_path / "taken"
    target.write_text("not a folder")
    cache = tmp_path / "cache"
    r, _ = amarl(*command, "--out", str(target), cache=cache)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert f"--out: {target}: is an existing file, not a folder" in r.stderr
    # Refused before any planning or calibration: nothing was put in the (empty) cache.
    assert not cache.exists() or not any(cache.rglob("*"))


def test_a_rerun_with_other_settings_names_them(tmp_path: Path, plant_c) -> None:
    from amarl_sim.experiments import train

    cfg = train.TrainConfig(world="C", learner="iql", method="rl", episodes=1, seed=3,
                            out=str(tmp_path / "run"), progress=False)
    train.run(cfg)
    other = dataclasses.replace(cfg, episodes=2, learner="wolf_phc")
    with pytest.raises(ConfigError) as info:
        train.run(other)
    err = info.value
    assert err.field == "episodes"
    assert "episodes (1 there, 2 now)" in err.problem
    assert "learner ('iql' there, 'wolf_phc' now)" in err.problem


#: Malformed world files no other test loads; each must stop `amarl show` with a named error.
MALFORMED = {
    "empty": ("", "(top level): the file is empty"),
    "a list": ("- 1\n- 2\n", "(top level): expected a mapping of fields, got a list"),
    "tabs": ("name: C\n\toutline: []\n", "line 2, column 1: not valid YAML"),
    "outline text": (assets.world_path("C").read_text().replace(
        "outline: [[0, 0], [20, 0], [20, 12], [0, 12]]", "outline: square"
    ), "outline: expected a list of [x, y] corners, got the text 'square'"),
    "1 km plant": (yaml.safe_dump(_square(1000.0)), "outline: the plant is 1000 m x 1000 m"),
    "alias bomb": ("a: &a [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]\n" + "".join(
        f"{c}: &{c} [{', '.join([f'*{p}'] * 10)}]\n" for p, c in zip("abcde", "bcdef", strict=True)
    ), "expands to more than 100,000 values"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_world_files_on_the_command_line(tmp_path: Path, case: str) -> None:
    text, words = MALFORMED[case]
    f = tmp_path / "w.yaml"
    f.write_text(text)
    r, seconds = amarl("show", str(f), "--out", str(tmp_path / "w.png"))
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.startswith(f"amarl: error: {f}: ") and words in r.stderr, r.stderr
    # A guard against a parser that expands the alias bomb (minutes and gigabytes), not a
    # timing: the refusal takes about a second on a slow machine.
    assert seconds < 30.0


def _c_world_and_fleet():
    from amarl_sim.fleet import make_fleet

    world = load_world(assets.world_path("C"), check_reachability=False)
    return world, make_fleet("runner,runner", load_robot_types(assets.fleet_file_path()), "t")


@pytest.mark.parametrize(
    "robots,field",
    [
        ([{"robot_id": "robot_0", "points": ["p1"], "visits": {"p1": 7}},
          {"robot_id": "robot_1", "points": ["p2"]}], "robots[0].visits"),
        ([{"robot_id": "robot_0", "points": ["p9"]}], "robots[0].points"),
        ([{"robot_id": "robot_0", "points": []}, {"robot_id": "robot_0", "points": []}],
         "robots[1].robot_id"),
        ("all", "robots"),
    ],
)
def test_allocation_files_that_do_not_fit(tmp_path: Path, robots, field: str) -> None:
    from amarl_sim.experiments.checks import check_allocation_file

    f = tmp_path / "allocation.json"
    f.write_text(json.dumps({"robots": robots}))
    with pytest.raises(ConfigError) as info:
        check_allocation_file(f, *_c_world_and_fleet())
    assert info.value.field == field and str(f) in str(info.value)


def test_an_infeasible_allocation_file_exits_like_synth(tmp_path: Path) -> None:
    from amarl_sim.experiments.checks import check_allocation_file

    f = tmp_path / "allocation.json"
    f.write_text(json.dumps({"feasible": False, "reasons": ["the least risk 0.3 exceeds 0.1"]}))
    with pytest.raises(NoSafePolicyError, match="no safe policy for this world: the least risk"):
        check_allocation_file(f, *_c_world_and_fleet())


def test_a_planner_that_finds_no_path_names_the_places(plant_c) -> None:
    from amarl_sim.planning.options import PlannerSettings, plan_options

    # One iteration of one attempt cannot get through Map C's doors.
    settings = PlannerSettings(max_iterations=1, attempts=1)
    with pytest.raises(ConfigError) as info:
        plan_options(plant_c.world, 0.34, settings, who="runner")
    err = info.value
    assert err.field == "patrol_points" and err.problem.startswith("from depot to p")
    assert "no path from" in err.problem


def test_running_out_of_memory_under_the_limit_is_named(tmp_path: Path, monkeypatch) -> None:
    from amarl_sim import world as world_module

    def no_memory(*args, **kwargs):
        raise MemoryError  # what numpy raises under a ulimit below the grid's size

    monkeypatch.setattr(world_module, "ClearanceMap", no_memory)
    monkeypatch.setenv("AMARL_CACHE_DIR", str(tmp_path / "cache"))  # a grid to build, not read
    err = _error(tmp_path, _world_c(), check_reachability=True)
    assert err.field == "outline" and "out of memory building its clearance grid" in err.problem
    assert "1,001 x 601 cells" in err.problem and "$AMARL_MAX_GRID_MB" in err.fix


def test_file_errors_say_what_would_fix_them(tmp_path: Path) -> None:
    """A missing file, broken YAML and a fleet type without a required field each come with
    what to do, not only what is wrong."""
    from amarl_sim.util.yamlfile import read_yaml

    with pytest.raises(ConfigError) as missing:
        read_yaml(tmp_path / "nope.yaml", "world")
    assert "check the path" in str(missing.value)
    broken = tmp_path / "broken.yaml"
    broken.write_text("name: C\n\toutline: []\n")
    with pytest.raises(ConfigError) as syntax:
        read_yaml(broken, "world")
    assert "indent with spaces" in str(syntax.value)
    fleet = yaml.safe_load(assets.fleet_file_path(None).read_text())
    del fleet["robot_types"]["runner"]["battery_capacity_wh"]
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(fleet))
    with pytest.raises(ConfigError) as field:
        load_robot_types(path)
    assert "add battery_capacity_wh: <value>" in str(field.value)

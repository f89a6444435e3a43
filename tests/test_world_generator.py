"""Generated worlds (``amarl_sim.world_generator``): valid world files, reproducible, and they
plan."""

from __future__ import annotations

import pytest

from amarl_sim.cli import main
from amarl_sim.world import load_world
from amarl_sim.world_generator import GeneratorSettings, generate_world, world_text, write_world


@pytest.mark.parametrize("settings", [
    GeneratorSettings(rooms=1, points=1, sources=0),
    GeneratorSettings(seed=1, rooms=3, points=12, sources=2, internal_doors=2),
    GeneratorSettings(seed=2, rooms=8, points=8, sources=3),
    GeneratorSettings(seed=3, rooms=14, points=24, sources=5, corridors=2, internal_doors=3),
    GeneratorSettings(seed=4, rooms=16, points=32, sources=7, hot_sources=3, corridors=3),
], ids=lambda s: f"{s.rooms}r{s.points}p{s.corridors}c")
def test_generated_worlds_validate(tmp_path, settings):
    world = load_world(write_world(tmp_path / "w.yaml", settings))
    assert len(world.patrol_points) == settings.points
    assert len(world.sources) == settings.sources
    rooms = {r for r in world.rooms if r.startswith("room_")}
    assert len(rooms) == settings.rooms
    # every point is in a room of its own kind, and the strong sources are the first ones
    assert all(p.room.startswith("room_") for p in world.patrol_points.values())
    strengths = [s.strength_gy_per_h_at_1m for s in world.sources]
    assert strengths[: settings.hot_sources] == [500] * min(settings.hot_sources,
                                                            settings.sources)


def test_the_same_settings_give_the_same_file_and_another_seed_another():
    a = GeneratorSettings(seed=7, rooms=6, points=9, sources=3, internal_doors=2)
    assert world_text(a) == world_text(GeneratorSettings(seed=7, rooms=6, points=9, sources=3,
                                                         internal_doors=2))
    other = generate_world(GeneratorSettings(seed=8, rooms=6, points=9, sources=3,
                                             internal_doors=2))
    assert other["patrol_points"] != generate_world(a)["patrol_points"]


def test_a_generated_world_plans(tmp_path, monkeypatch):
    from amarl_sim.geometry import segment_is_free
    from amarl_sim.plant import load_plant

    monkeypatch.setenv("AMARL_CACHE_DIR", str(tmp_path / "cache"))
    path = write_world(tmp_path / "small.yaml",
                       GeneratorSettings(seed=5, rooms=2, points=2, sources=1, corridors=1))
    plant = load_plant(str(path), "runner", progress=False)
    paths = plant.option_paths["runner"]
    n = len(plant.world.locations)
    assert len(paths.paths) == n * (n - 1)
    cmap = plant.world.clearance_map()
    for (a, b), route in paths.paths.items():
        # the planner's state space returns the ends to within rounding
        assert route[0] == pytest.approx(plant.world.locations[a].at, abs=1e-9)
        assert route[-1] == pytest.approx(plant.world.locations[b].at, abs=1e-9)
        for u, v in zip(route, route[1:], strict=False):
            assert segment_is_free(u, v, cmap, paths.clearance_m - 0.01, step_m=0.005), (a, b)


def test_the_command_writes_a_valid_world_and_refuses_bad_sizes(tmp_path, capsys):
    out = tmp_path / "gen.yaml"
    assert main(["worlds", "generate", "--out", str(out), "--seed", "3", "--rooms", "4",
                 "--points", "6", "--sources", "2", "--corridors", "2"]) == 0
    assert "it validates" in capsys.readouterr().out
    assert len(load_world(out).patrol_points) == 6
    assert main(["worlds", "generate", "--out", str(tmp_path / "bad.yaml"), "--rooms", "1",
                 "--points", "9"]) == 2
    assert "four per room" in capsys.readouterr().err
    assert main(["worlds", "--json"]) == 0  # the listing is unchanged


def test_map_e_is_a_facility_scale_plant():
    import math
    from pathlib import Path

    world = load_world(Path(__file__).resolve().parents[1] / "worlds" / "map_e.yaml")
    assert world.name == "E" and len(world.patrol_points) == 24
    rooms = [r for r in world.rooms if r.startswith("room_")]
    corridors = [r for r in world.rooms if r.startswith("corridor_")]
    assert len(rooms) >= 14 and len(corridors) >= 2 and len(world.sources) >= 5
    # three strong sources, each within 2 m of a patrol point (rooms for a shielded robot)
    strong = [s for s in world.sources if s.strength_gy_per_h_at_1m >= 500]
    assert len(strong) == 3
    for source in strong:
        assert min(math.dist(source.at, p.at) for p in world.patrol_points.values()) < 2.0


def test_a_generated_world_names_its_planner_only_when_asked(tmp_path) -> None:
    """``planner`` writes the file's ``planner:``; unset, the file has none (OMPL, and the
    bytes of files generated before the field existed); an unknown name is refused."""
    plain = GeneratorSettings(seed=1, rooms=2, points=3)
    text = world_text(plain)
    assert "planner" not in text
    world = load_world(write_world(tmp_path / "v.yaml", GeneratorSettings(
        seed=1, rooms=2, points=3, planner="visibility")), check_reachability=False)
    assert world.planner == "visibility"
    with pytest.raises(ValueError, match="GeneratorSettings.planner must be one of"):
        GeneratorSettings(planner="astar")
    with pytest.raises(ValueError, match="GeneratorSettings.visits_per_point must be a whole"):
        GeneratorSettings(visits_per_point=0)


def test_the_scaling_benchmarks_plants_validate_and_its_fit_recovers_exponents(tmp_path) -> None:
    """benchmarks/scaling.py's sizes, 2 x 4 to 8 x 32, give valid worlds and fleets of the
    size asked; its fit of c R^a K^b finds the exponents of rows made from them."""
    import sys
    from pathlib import Path

    bench = Path(__file__).resolve().parents[1] / "benchmarks"
    if str(bench) not in sys.path:
        sys.path.insert(0, str(bench))
    import scaling

    for robots, points in ((2, 4), (4, 12), (6, 24), (8, 32)):
        gen, fleet = scaling.plant_settings(robots, points)
        world = load_world(write_world(tmp_path / f"{gen.name}.yaml", gen),
                           check_reachability=False)
        assert len(world.point_names) == points and len(fleet.split(",")) == robots
        assert world.planner == "visibility"  # the roadmap: planning costs seconds at any size
        assert world.mission.visits_per_point == 2  # Map E's: four points a robot fit a battery
    # Another count of inspections is another world (its own name, so its own rows and cache).
    gen, _ = scaling.plant_settings(8, 32, visits_per_point=1)
    world = load_world(write_world(tmp_path / f"{gen.name}.yaml", gen), check_reachability=False)
    assert world.mission.visits_per_point == 1 and gen.name == "scale_8x32_v1"
    rows = [{"robots": r, "points": k, "plan": {"cpu_s": 0.5 * r ** 1.0 * k ** 2.0}}
            for r, k in ((2, 4), (2, 8), (3, 8), (4, 12), (6, 24))]
    got = scaling.fit(rows, "plan", "cpu_s")
    assert got["robots_exponent"] == pytest.approx(1.0, abs=0.01)
    assert got["points_exponent"] == pytest.approx(2.0, abs=0.01)
    assert scaling.fit(rows[:2], "plan", "cpu_s") is None  # one robot count: no fit
    # The page names each failed simulation mission: its seed, each failed robot's reason.
    sim = {"cpu_us_per_robot_s": 630.4, "wall_us_per_robot_s": 630.6, "succeeded": 9,
           "missions": 10, "failed": [{"seed": 9, "robots": {
               "robot_5": "battery empty (route p30, p1, p2, depot)"}}]}
    res = {"argv": "", "commit": "x", "machine": "m", "workers": 2, "missions": 10,
           "rows": [{"robots": 8, "points": 32, "sim": sim}], "fits": {}}
    page = scaling.render(res, "scaling_one_visit.png")
    assert "- 8 x 32, seed 9: robot_5 battery empty (route p30, p1, p2, depot)" in page
    assert "![stage times](scaling_one_visit.png)" in page


#: Map E's fleet (experiments/map_e.yaml).
MAP_E_FLEET = "runner,runner,runner,runner,scutum,scutum"


def test_a_short_map_e_amarl_shield_run_keeps_its_limits(tmp_path, monkeypatch) -> None:
    """Three shielded IQL episodes of the facility plant in the physics, masked to its committed
    allocation (``benchmarks/results/map_e_allocation.json``, verified on the table beside it):
    no episode over the risk bound, no robot under the battery minimum, every mission whole.
    Map E's option paths come from ``tests/golden/map_e_paths`` (its visibility roadmap's,
    planned with the allocation), under the keys today's planner gives them: a change of the
    planner's paths fails here until the allocation is made again on them."""
    import csv
    import gzip
    import shutil
    from pathlib import Path

    from amarl_sim.experiments.train import TrainConfig
    from amarl_sim.experiments.train import run as train
    from amarl_sim.planning.options import path_key, world_planner_settings
    from amarl_sim.plant import read_plant_files

    root = Path(__file__).resolve().parents[1]
    files = read_plant_files("E", MAP_E_FLEET, None)
    cache = tmp_path / "cache"
    (cache / "paths").mkdir(parents=True)
    settings = world_planner_settings(files.world)  # OMPL's today, or the file's planner
    keys = set()
    for rtype in {t.name: t for t in files.fleet.types}.values():
        key = path_key(files.world, rtype.footprint_radius_m + settings.margin_m, settings)
        keys.add(key)
        golden = root / "tests" / "golden" / "map_e_paths" / f"E_{key}.json.gz"
        assert golden.is_file(), (
            f"{golden.name}: Map E's {rtype.name} paths are not in tests/golden/map_e_paths under "
            "the key today's world file and planner give them: plan them (`amarl synth E --fleet "
            f"{MAP_E_FLEET} --encoding compositional --calibration targeted --near-legs 3 "
            "--workers 2`, experiments/map_e.yaml's settings) and copy "
            f"$AMARL_CACHE_DIR/paths/E_{key}.json there gzipped, with the allocation and table "
            "of benchmarks/results/map_e_allocation.json made again")
        (cache / "paths" / golden.name.removesuffix(".gz")).write_bytes(
            gzip.decompress(golden.read_bytes()))
    monkeypatch.setenv("AMARL_CACHE_DIR", str(cache))
    synthesis = tmp_path / "synthesis"
    synthesis.mkdir()
    shutil.copyfile(root / "benchmarks" / "results" / "map_e_allocation.json",
                    synthesis / "allocation.json")
    (synthesis / "abstraction.json").write_bytes(gzip.decompress(
        (root / "benchmarks" / "results" / "map_e_abstraction.json.gz").read_bytes()))
    out = tmp_path / "run"
    train(TrainConfig(world="E", fleet=MAP_E_FLEET, learner="iql", method="amarl-shield",
                      episodes=3, seed=0, out=str(out),
                      allocation_file=str(synthesis / "allocation.json")))
    rows = list(csv.DictReader((out / "episodes.csv").open()))
    mission = files.world.mission
    assert len(rows) == 3 * 6  # a row per robot and episode
    assert {r["episode"] for r in rows} == {"0", "1", "2"}
    assert all(float(r["team_risk"]) <= mission.max_risk for r in rows)
    assert all(float(r["battery_left_pct"]) >= mission.min_battery_pct for r in rows)
    assert all(r["mission_success"] == "1" for r in rows)
    planned = {f.name for f in (cache / "paths").iterdir() if not f.name.endswith(".lock")}
    assert planned == {f"E_{k}.json" for k in keys}, "the golden paths alone, nothing planned"

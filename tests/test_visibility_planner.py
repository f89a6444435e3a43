"""The visibility-roadmap planner: paths that keep their clearance and are near-shortest, the
same bytes on every run, a cache key of the geometry alone, and a world file's ``planner:``
field; the OMPL planner's keys stay what they were."""

from __future__ import annotations

import copy
import hashlib
import json
import math

import numpy as np
import pytest

from amarl_sim import assets
from amarl_sim.geometry import (
    Box,
    distance_to_boxes,
    path_length,
    segment_is_free,
    visibility_shortest_path,
)
from amarl_sim.planning import visibility
from amarl_sim.planning.options import (
    OMPL_PLANNERS,
    ROADMAP_PLANNERS,
    PlannerSettings,
    RoadmapPlanner,
    _key,
    path_key,
    plan_options_for,
)
from amarl_sim.util.errors import ConfigError
from amarl_sim.util.yamlfile import read_yaml
from amarl_sim.world import load_world, parse_world
from amarl_sim.world_generator import GeneratorSettings, write_world

VISIBILITY = PlannerSettings(planner="visibility")
RADII = {"runner": 0.34, "scutum": 0.38}


def _check_paths(world, paths, legs: tuple[tuple[str, str], ...]) -> None:
    """Every leg ends at its places and keeps its clearance on the clearance map; ``legs`` are
    within 1 % of the one-query reference (or shorter; a second or so each)."""
    cmap = world.clearance_map()
    boxes = world.wall_boxes()
    n = len(world.locations)
    assert len(paths.paths) == n * (n - 1)
    for (a, b), path in sorted(paths.paths.items()):
        assert path[0] == world.locations[a].at and path[-1] == world.locations[b].at
        for u, v in zip(path, path[1:], strict=False):
            assert segment_is_free(u, v, cmap, paths.clearance_m, step_m=0.005), (a, b, u, v)
        if (a, b) in legs:
            ref = visibility_shortest_path(world.locations[a].at, world.locations[b].at, boxes,
                                           cmap, paths.clearance_m)
            assert ref is not None
            assert path_length(path) <= 1.01 * path_length(ref), (a, b)


def test_map_b_paths_keep_their_clearance_and_are_near_shortest(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("AMARL_CACHE_DIR", str(tmp_path))
    world = load_world(assets.world_path("B"), check_reachability=False)
    planned = plan_options_for(world, RADII, VISIBILITY)
    for who, paths in planned.items():
        assert paths.clearance_m == pytest.approx(RADII[who] + VISIBILITY.margin_m)
        _check_paths(world, paths, (("depot", "p4"), ("p8", "p1")))
    assert planned["runner"].paths != planned["scutum"].paths  # the wider one keeps more room


def test_a_generated_world_of_ten_points_plans_near_shortest(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("AMARL_CACHE_DIR", str(tmp_path / "cache"))
    world = load_world(write_world(tmp_path / "gen.yaml", GeneratorSettings(
        seed=3, rooms=6, points=10, sources=2, corridors=2, internal_doors=2)))
    paths = plan_options_for(world, {"scutum": RADII["scutum"]}, VISIBILITY)["scutum"]
    _check_paths(world, paths, (("depot", "p10"), ("p9", "p2")))


def test_the_same_inputs_give_the_same_bytes(tmp_path, monkeypatch) -> None:
    world = load_world(assets.world_path("C"), check_reachability=False)
    files = []
    for run in ("one", "two"):
        monkeypatch.setenv("AMARL_CACHE_DIR", str(tmp_path / run))
        key = plan_options_for(world, {"runner": RADII["runner"]}, VISIBILITY)["runner"].key
        files.append((tmp_path / run / "paths" / f"C_{key}.json").read_bytes())
    assert files[0] == files[1]
    # ... and the bytes of every machine: no random numbers, coordinates rounded to 1 um.
    assert hashlib.sha256(files[0]).hexdigest()[:16] == "d2c663b56cc2715e"


def test_the_key_is_of_the_geometry_alone(tmp_path, monkeypatch) -> None:
    source = str(assets.world_path("B"))
    data = read_yaml(source, "world")
    base = parse_world(copy.deepcopy(data), source, check_reachability=False)
    clearance = RADII["runner"] + VISIBILITY.margin_m
    key = path_key(base, clearance, VISIBILITY)
    edited = copy.deepcopy(data)
    edited["description"] = "edited"
    edited["mission"]["max_risk"] = 0.3
    edited["mission"]["visits_per_point"] = 2
    edited["sources"][0]["strength_gy_per_h_at_1m"] *= 2
    same = parse_world(edited, source, check_reachability=False)
    assert same.hash != base.hash and path_key(same, clearance, VISIBILITY) == key
    # OMPL's key is of the whole file, as before.
    assert _key(same, clearance, PlannerSettings()) != _key(base, clearance, PlannerSettings())
    moved = copy.deepcopy(data)
    (x0, y0), (x1, y1) = moved["walls"][0]["from"], moved["walls"][0]["to"]
    shift = (0.1, 0.0) if x0 == x1 else (0.0, 0.1)  # across the wall
    moved["walls"][0]["from"] = [x0 + shift[0], y0 + shift[1]]
    moved["walls"][0]["to"] = [x1 + shift[0], y1 + shift[1]]
    assert path_key(parse_world(moved, source, check_reachability=False), clearance,
                    VISIBILITY) != key
    point = copy.deepcopy(data)
    point["patrol_points"]["p1"]["at"][0] += 0.1
    assert path_key(parse_world(point, source, check_reachability=False), clearance,
                    VISIBILITY) != key
    assert path_key(base, clearance + 0.01, VISIBILITY) != key
    # A limits edit plans nothing again: its paths are the cache's.
    monkeypatch.setenv("AMARL_CACHE_DIR", str(tmp_path))
    calls = []
    real = ROADMAP_PLANNERS["visibility"]

    def counting(world, clearance_m):
        calls.append(world)
        return real.plan(world, clearance_m)

    monkeypatch.setitem(ROADMAP_PLANNERS, "visibility", RoadmapPlanner(counting, real.key))
    first = plan_options_for(base, {"runner": RADII["runner"]}, VISIBILITY)["runner"]
    again = plan_options_for(same, {"runner": RADII["runner"]}, VISIBILITY)["runner"]
    assert len(calls) == 1 and again.paths == first.paths and again.key == first.key


#: OMPL's cache keys of the bundled paper maps, from before the visibility planner: every
#: published record depends on these paths, so their caches must still hit.
OMPL_KEYS = {
    ("C", "runner"): "636b2de74baa6927", ("C", "scutum"): "98874f40aa8cbc39",
    ("A", "runner"): "b8dff963905ae024", ("A", "scutum"): "b46911a3bff964da",
    ("B", "runner"): "e3d394c9bde77e1f", ("B", "scutum"): "716da6142a41da07",
}


def test_the_ompl_keys_of_the_paper_maps_are_unchanged() -> None:
    from amarl_sim.planning import ompl_planner

    assert OMPL_PLANNERS == tuple(ompl_planner.PLANNERS)
    settings = PlannerSettings()
    for (name, who), key in OMPL_KEYS.items():
        world = load_world(assets.world_path(name), check_reachability=False)
        assert world.planner is None
        clearance = RADII[who] + settings.margin_m
        assert path_key(world, clearance, settings) == _key(world, clearance, settings) == key


def _world_file(tmp_path, line: str):
    text = assets.world_path("B").read_text() + f"\n{line}\n"
    path = tmp_path / "map_b_planned.yaml"
    path.write_text(text)
    return path


def test_a_world_file_chooses_its_planner(tmp_path, monkeypatch) -> None:
    from amarl_sim.plant import load_plant

    monkeypatch.setenv("AMARL_CACHE_DIR", str(tmp_path / "cache"))
    path = _world_file(tmp_path, "planner: visibility")
    plant = load_plant(str(path), "runner,scutum", progress=False)
    assert plant.world.planner == "visibility"
    for who, paths in plant.option_paths.items():
        clearance = RADII[who] + PlannerSettings().margin_m
        assert paths.key == visibility.roadmap_key(plant.world, clearance)
        assert (tmp_path / "cache" / "paths" / f"B_{paths.key}.json").is_file()
    # Settings given win over the file's field (here OMPL's key, nothing planned).
    assert path_key(plant.world, 0.54, PlannerSettings()) == _key(plant.world, 0.54,
                                                                  PlannerSettings())


def test_a_planner_of_no_known_name_is_refused_by_name(tmp_path) -> None:
    from amarl_sim.plant import read_plant_files

    with pytest.raises(ConfigError) as err:
        read_plant_files(str(_world_file(tmp_path, "planner: astar")), "runner")
    assert err.value.field == "planner" and err.value.source.endswith("map_b_planned.yaml")
    assert "'astar'" in err.value.problem
    assert "rrtconnect, rrt, prm, visibility" in err.value.fix
    with pytest.raises(ConfigError, match="planner: expected text"):
        load_world(_world_file(tmp_path, "planner: 3"), check_reachability=False)


def test_the_segment_box_distance_is_exact() -> None:
    rng = np.random.default_rng(0)
    boxes = [Box(0.0, 0.0, 2.0, 0.4, 0.0), Box(1.0, -0.5, 1.5, 0.2, math.pi / 2),
             Box(-0.3, 0.7, 1.0, 0.3, 0.6)]
    a = rng.uniform(-3, 3, (400, 2))
    b = rng.uniform(-3, 3, (400, 2))
    b[:20] = a[:20]  # points, too
    t = np.linspace(0.0, 1.0, 4001)
    for box in boxes:
        exact = visibility.segment_box_distance(a, b, box)
        xs = a[:, :1] + t * (b[:, :1] - a[:, :1])
        ys = a[:, 1:] + t * (b[:, 1:] - a[:, 1:])
        sampled = distance_to_boxes(xs, ys, [box]).min(axis=1)
        # Sampling every 1/4000 of a segment of at most 8.5 m overestimates by at most 1.1 mm.
        assert np.all(exact <= sampled + 1e-12)
        assert np.all(sampled - exact <= 1.1e-3)
        assert (exact == 0).any() and (exact > 0).any()


def test_the_cached_paths_read_as_ompl_paths_do(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("AMARL_CACHE_DIR", str(tmp_path))
    world = load_world(assets.world_path("C"), check_reachability=False)
    paths = plan_options_for(world, {"runner": RADII["runner"]}, VISIBILITY)["runner"]
    raw = json.loads((tmp_path / "paths" / f"C_{paths.key}.json").read_text())
    names = list(world.locations)
    assert list(raw) == [f"{a}>{b}" for i, a in enumerate(names) for b in names[i + 1 :]]
    assert paths.path("p2", "depot") == paths.path("depot", "p2")[::-1]


def test_the_grid_check_is_segment_is_free_both_ways() -> None:
    world = load_world(assets.world_path("C"), check_reachability=False)
    cmap = world.clearance_map()
    rng = np.random.default_rng(1)
    x0, y0, x1, y1 = world.bounds
    ends = rng.uniform((x0 - 0.5, y0 - 0.5), (x1 + 0.5, y1 + 0.5), (600, 2))
    short = ends[:300] + rng.normal(0.0, 0.6, (300, 2))  # many near a wall, some through it
    verdicts = []
    for a, b in zip(ends, np.concatenate([short, ends[300:][::-1]]), strict=True):
        a, b = (float(a[0]), float(a[1])), (float(b[0]), float(b[1]))
        for clearance in (0.3, 0.54):
            want = (segment_is_free(a, b, cmap, clearance, step_m=visibility.CHECK_STEP_M)
                    and segment_is_free(b, a, cmap, clearance, step_m=visibility.CHECK_STEP_M))
            assert visibility.grid_free(a, b, cmap, clearance) == want, (a, b, clearance)
            verdicts.append(want)
    assert 0.2 < sum(verdicts) / len(verdicts) < 0.8  # both verdicts, often


def test_a_shut_door_is_planned_round_with_the_world_files_planner(tmp_path, monkeypatch) -> None:
    from amarl_sim.geometry import path_crosses
    from amarl_sim.plant import load_plant
    from amarl_sim.runtime.replan import replan

    monkeypatch.setenv("AMARL_CACHE_DIR", str(tmp_path / "cache"))
    path = tmp_path / "map_c_planned.yaml"
    path.write_text(assets.world_path("C").read_text() + "\nplanner: visibility\n")
    plant = load_plant(str(path), "runner", progress=False)
    door = next(d for d in plant.world.doorways() if d.centre == (3.0, 7.25))
    rp = replan(plant, door)
    clearance = RADII["runner"] + PlannerSettings().margin_m
    closed = rp.plant.world
    assert closed.planner == "visibility"
    key = visibility.roadmap_key(closed, clearance)
    assert key != plant.option_paths["runner"].key
    assert (tmp_path / "cache" / "paths" / f"C_{key}.json").is_file()
    moved = set(rp.changed["runner"])
    assert ("depot", "p1") in moved
    for pair, poly in rp.plant.option_paths["runner"].paths.items():
        assert not path_crosses(poly, *door.gap), pair

"""OMPL option paths: valid, near-shortest, cached and reproducible."""

from __future__ import annotations

import pytest

from amarl_sim.geometry import path_length, segment_is_free, visibility_shortest_path
from amarl_sim.planning.options import plan_options, plan_options_for


def test_paths_are_collision_free_and_near_shortest(plant_c) -> None:
    world = plant_c.world
    paths = plant_c.option_paths["runner"]
    cmap = world.clearance_map()
    boxes = world.wall_boxes()
    assert len(paths.paths) == 5 * 4  # every ordered pair of depot and p1..p4
    for (a, b), path in paths.paths.items():
        assert path[0] == world.locations[a].at and path[-1] == world.locations[b].at
        for u, v in zip(path, path[1:], strict=False):
            assert segment_is_free(u, v, cmap, paths.clearance_m - 0.01, step_m=0.005), (a, b)
        ref = visibility_shortest_path(world.locations[a].at, world.locations[b].at, boxes, cmap,
                                       paths.clearance_m)
        assert ref is not None
        # The reference is the shortest path through sampled corner arcs: at most ~1% long.
        # OMPL's simplified path must be within 5% of it, and cannot be much shorter.
        assert path_length(path) <= 1.05 * path_length(ref), (a, b)
        assert path_length(path) >= 0.99 * path_length(ref), (a, b)


def test_paths_are_cached_and_reproducible(plant_c, tmp_path, monkeypatch, capsys) -> None:
    world = plant_c.world
    radius = plant_c.fleet.types[0].footprint_radius_m
    cached = plan_options(world, radius, who="runner", progress=True)
    assert cached.paths == plant_c.option_paths["runner"].paths
    assert capsys.readouterr().err == ""  # a cache hit: nothing to report
    # A fresh cache plans again, in a fresh process seeded from the inputs: same paths, also
    # when other footprints are planned at the same time (each in its own process; two types
    # of one footprint share one).
    monkeypatch.setenv("AMARL_CACHE_DIR", str(tmp_path))
    fresh = plan_options_for(world, {"runner": radius, "twin": radius, "wide": radius + 0.05},
                             progress=True)
    assert fresh["runner"].paths == cached.paths == fresh["twin"].paths
    assert fresh["wide"].clearance_m == pytest.approx(cached.clearance_m + 0.05)
    assert fresh["wide"].paths != cached.paths
    assert len(list((tmp_path / "paths").glob("C_*.json"))) == 2
    # Cold planning shows its progress, pair by pair, as the planning processes report it.
    err = capsys.readouterr().err
    assert "planning C paths (runner)" in err and "10/10" in err and "5/10" in err
    assert "planning C paths (wide)" in err and "(twin)" not in err


def test_wider_robot_keeps_more_clearance(plant_b) -> None:
    runner, scutum = plant_b.option_paths["runner"], plant_b.option_paths["scutum"]
    assert scutum.clearance_m > runner.clearance_m
    assert scutum.key != runner.key


@pytest.mark.parametrize("world", ["A"])
def test_every_bundled_world_plans(world: str) -> None:
    from amarl_sim.plant import load_plant

    plant = load_plant(world, "runner,scutum")
    n = len(plant.world.locations)
    cmap = plant.world.clearance_map()
    for name, paths in plant.option_paths.items():
        assert len(paths.paths) == n * (n - 1)
        # Every segment of every path keeps the planning clearance: OMPL's simplifier alone
        # once returned a Map A path that jumped a wall.
        for (a, b), path in paths.paths.items():
            for u, v in zip(path, path[1:], strict=False):
                ok = segment_is_free(u, v, cmap, paths.clearance_m - 0.01, step_m=0.005)
                assert ok, f"{world}/{name}: {a}->{b} segment {u}->{v} is not free"


def test_a_stopped_plan_goes_on_to_the_paths_of_one_never_stopped(plant_c, tmp_path,
                                                                   monkeypatch) -> None:
    import json

    from amarl_sim.planning.options import partial_file
    from amarl_sim.util.cachefile import cache_dir

    world = plant_c.world
    radius = plant_c.fleet.types[0].footprint_radius_m
    whole = plan_options(world, radius, who="runner")  # the session's, never stopped
    entry = cache_dir() / "paths" / f"C_{whole.key}.json"
    planned = json.loads(entry.read_text())
    # What a planning process stopped after four of its ten pairs keeps, the fifth line cut
    # short by the stop.
    monkeypatch.setenv("AMARL_CACHE_DIR", str(tmp_path))
    fresh_entry = tmp_path / "paths" / entry.name
    fresh_entry.parent.mkdir(parents=True)
    lines = [json.dumps({"pair": p, "path": pts}) for p, pts in list(planned.items())[:5]]
    partial_file(fresh_entry).write_text("\n".join(lines[:4]) + "\n" + lines[4][:30])
    again = plan_options(world, radius, who="runner")
    # The four kept pairs replayed, the rest planned: the file of a plan never stopped.
    assert fresh_entry.read_bytes() == entry.read_bytes()
    assert again.paths == whole.paths
    assert not partial_file(fresh_entry).exists()
    # Kept paths that are not this plan's own (another order) are planned again, not trusted.
    fresh_entry.unlink()
    partial_file(fresh_entry).write_text(lines[1] + "\n" + lines[0] + "\n")
    plan_options(world, radius, who="runner")
    assert fresh_entry.read_bytes() == entry.read_bytes()

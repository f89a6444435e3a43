"""The plant's disturbances: parsing, seeding, and what they do to a rollout."""

from __future__ import annotations

import json

import numpy as np
import pytest

from amarl_sim.models.noise import (
    MAX_SPREAD,
    TRUNCATE_SIGMA,
    Localisation,
    RobotNoise,
    WorldNoise,
    draw_mission,
    factor,
    parse_noise,
    stream,
)
from amarl_sim.sim.mission import run_routes
from amarl_sim.util.errors import ConfigError

ROUTES = {"robot_0": ["p1", "p4", "depot"], "robot_1": ["p2", "p3", "depot"]}


def test_bundled_files_spell_out_the_defaults(plant_c, plant_b) -> None:
    # The bundled maps and fleet carry the documented defaults explicitly.
    assert plant_c.world.noise == WorldNoise()
    assert plant_b.world.noise == WorldNoise()
    assert {t.name: t.noise for t in plant_b.fleet.types} == {
        "runner": RobotNoise(),
        "scutum": RobotNoise(),
    }
    assert plant_c.world.data["noise"] == {
        "source_strength_spread": 0.05,
        "inspection_time_spread": 0.1,
    }


@pytest.mark.parametrize(
    ("raw", "field", "problem"),
    [
        ({"source_strength_spred": 0.1}, "noise.source_strength_spred", "unknown noise parameter"),
        ({"source_strength_spread": 0.5}, "noise.source_strength_spread", "out of range"),
        ({"inspection_time_spread": float("nan")}, "noise.inspection_time_spread", "finite"),
        ({"inspection_time_spread": "lots"}, "noise.inspection_time_spread", "finite number"),
        ([0.1], "noise", "expected a mapping"),
    ],
)
def test_bad_noise_parameters_are_named(raw, field, problem) -> None:
    with pytest.raises(ConfigError) as err:
        parse_noise(WorldNoise, raw, "w.yaml", "noise")
    assert err.value.field == field and problem in err.value.problem


def test_a_fleet_file_noise_error_names_the_type(tmp_path) -> None:
    from amarl_sim import assets
    from amarl_sim.fleet import load_robot_types

    text = assets.fleet_file_path(None).read_text()
    bad = text.replace("wheel_speed_noise: 0.02", "wheel_speed_noise: 2.0", 1)
    path = tmp_path / "fleet.yaml"
    path.write_text(bad.replace("urdf: runner.urdf", f"urdf: {assets.urdf_path('runner.urdf')}")
                    .replace("urdf: scutum.urdf", f"urdf: {assets.urdf_path('scutum.urdf')}"))
    with pytest.raises(ConfigError) as err:
        load_robot_types(path)
    assert err.value.field == "robot_types.runner.noise.wheel_speed_noise"
    assert f"0.0 to {MAX_SPREAD}" in err.value.fix


def test_factors_are_cut_at_three_sigma_and_seeded() -> None:
    rng = stream(7, "rolling", 1)
    values = [factor(rng, 0.3) for _ in range(20_000)]
    assert min(values) >= 1 - TRUNCATE_SIGMA * 0.3 - 1e-12
    assert max(values) <= 1 + TRUNCATE_SIGMA * 0.3 + 1e-12
    assert np.std(values) == pytest.approx(0.3, rel=0.05)
    again = stream(7, "rolling", 1)
    assert [factor(again, 0.3) for _ in range(20_000)] == values
    # Streams of one seed are independent of each other's use (named, not sequential).
    a = draw_mission(3, WorldNoise(), ("s1", "s2"), (("robot_0", RobotNoise()),))
    b = draw_mission(
        3, WorldNoise(), ("s1", "s2"), (("robot_0", RobotNoise()), ("x", RobotNoise()))
    )
    assert a.source_factors == b.source_factors
    assert a.rolling_factors["robot_0"] == b.rolling_factors["robot_0"]
    c = draw_mission(4, WorldNoise(), ("s1", "s2"), (("robot_0", RobotNoise()),))
    assert c.source_factors != a.source_factors
    assert factor(stream(1, "sources"), 0.0) == 1.0


def test_localisation_error_is_a_stationary_slow_process() -> None:
    noise = RobotNoise(localisation_noise_m=0.03, localisation_time_constant_s=2.0)
    loc = Localisation(noise, 0.1, stream(0, "localisation"))
    errors = np.array([loc.seen(0.0, 0.0, 0.0) for _ in range(40_000)])
    assert np.std(errors[:, 0]) == pytest.approx(0.03, rel=0.1)
    assert np.std(errors[:, 2]) == pytest.approx(noise.localisation_noise_rad, rel=0.1)
    # Correlated over its time constant: one control period apart nearly the same.
    x = errors[:, 0]
    lag1 = np.corrcoef(x[:-1], x[1:])[0, 1]
    assert lag1 == pytest.approx(np.exp(-0.1 / 2.0), abs=0.02)
    quiet = Localisation(RobotNoise.none(), 0.1, stream(0, "localisation"))
    assert not quiet.active


def _report(plant, seed: int, noise: bool = True) -> str:
    rep = run_routes(plant.world, plant.fleet, plant.option_paths, ROUTES, seed=seed, noise=noise)
    rep.pop("wall_time_s")
    return json.dumps(rep, sort_keys=True)


def test_seeds_drive_the_plant(plant_c) -> None:
    a, a_again, b = _report(plant_c, 0), _report(plant_c, 0), _report(plant_c, 7)
    assert a == a_again  # the same seed, the same bytes
    assert a != b  # another seed, another mission
    ra, rb = json.loads(a), json.loads(b)
    assert ra["noise"] == "on"
    assert ra["noise_draw"]["source_factors"] != rb["noise_draw"]["source_factors"]
    ta = ra["robots"]["robot_0"]["options"][0]["duration_s"]
    tb = rb["robots"]["robot_0"]["options"][0]["duration_s"]
    assert ta != tb  # the trajectories differ, not only the bookkeeping


def test_noise_off_is_the_same_plant_whatever_the_seed(plant_c) -> None:
    off = [_report(plant_c, seed, noise=False) for seed in (0, 7, 0)]
    assert off[0] == off[2]
    strip = [json.loads(r) for r in off]
    for r in strip:
        r.pop("seed")
    assert strip[0] == strip[1]
    assert set(strip[0]["noise_draw"]["source_factors"].values()) == {1.0}

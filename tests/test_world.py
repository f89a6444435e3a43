"""World and fleet loading: the bundled files load, and each kind of bad input is named."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import yaml

from amarl_sim import assets
from amarl_sim.fleet import load_robot_types, make_fleet
from amarl_sim.util.errors import ConfigError
from amarl_sim.world import load_world


@pytest.mark.parametrize("name", list(assets.WORLDS))
def test_bundled_worlds_load(name: str) -> None:
    w = load_world(assets.world_path(name))
    assert w.name == name
    assert list(w.patrol_points) == [f"p{k}" for k in range(1, len(w.patrol_points) + 1)]
    # the paper's V = 3 on its maps; Map E's six batteries cover its 24 points twice (V = 2)
    assert w.mission.visits_per_point == (2 if name == "E" else 3)


def test_bundled_limits_match_the_paper() -> None:
    limits = {n: load_world(assets.world_path(n)).mission for n in assets.WORLDS}
    assert (limits["C"].max_risk, limits["C"].min_battery_pct) == (0.1, 30)
    assert (limits["A"].max_risk, limits["A"].min_battery_pct) == (0.2, 20)
    assert (limits["B"].max_risk, limits["B"].min_battery_pct) == (0.25, 25)
    sizes = [len(load_world(assets.world_path(n)).patrol_points) for n in ("C", "A", "B")]
    assert sizes == [4, 6, 8]


@pytest.mark.parametrize("name", list(assets.WORLDS))
def test_a_copy_of_a_bundled_world_warns_as_the_bundled_world_does(tmp_path: Path,
                                                                    name: str) -> None:
    # The bundled valves sit in walls by design: neither the map nor a byte-identical copy of
    # its file (which once warned, read by path) says so; a changed copy does.
    bundled = load_world(assets.world_path(name), check_reachability=False)
    copy_path = tmp_path / "my_world.yaml"
    copy_path.write_bytes(assets.world_path(name).read_bytes())
    same = load_world(copy_path, check_reachability=False)
    assert same.hash == bundled.hash
    assert bundled.warnings == same.warnings == ()
    data = yaml.safe_load(assets.world_path(name).read_text())
    data["mission"]["max_risk"] = 0.5  # another world, with the same sources in walls
    # In the file's order: Map E's p10 sorted before p2 would be a misnamed point.
    changed = load_world(_write(tmp_path, data, sort_keys=False), check_reachability=False)
    # Map B's reactor_loop, pump_leak and all of Map E's sources stand in open floor.
    in_walls = {"C": 2, "A": 2, "B": 1, "E": 0}[name]
    assert len(changed.warnings) == in_walls
    assert all("lies inside a wall" in w for w in changed.warnings)


def _write(tmp_path: Path, data: dict, sort_keys: bool = True) -> Path:
    f = tmp_path / "bad_world.yaml"
    f.write_text(yaml.safe_dump(data, sort_keys=sort_keys))
    return f


@pytest.fixture
def world_c_data() -> dict:
    return yaml.safe_load(assets.world_path("C").read_text())


def _expect(tmp_path: Path, data: dict, field: str, words: str) -> ConfigError:
    f = _write(tmp_path, data)
    with pytest.raises(ConfigError) as info:
        load_world(f)
    err = info.value
    assert str(f) in str(err)
    assert field in err.field, err
    assert words in str(err), err
    return err


def test_unknown_field(tmp_path: Path, world_c_data: dict) -> None:
    world_c_data["mission"]["max_riks"] = 0.1
    _expect(tmp_path, world_c_data, "mission.max_riks", "unknown field")


def test_point_inside_wall(tmp_path: Path, world_c_data: dict) -> None:
    world_c_data["patrol_points"]["p2"]["at"] = [14, 7.25]  # on the corridor's north wall
    world_c_data["patrol_points"]["p2"]["room"] = None
    err = _expect(tmp_path, world_c_data, "patrol_points.p2.at", "inside a wall")
    assert "move it" in err.fix


def test_unreachable_point(tmp_path: Path, world_c_data: dict) -> None:
    d = copy.deepcopy(world_c_data)
    # Close every door of the north-east room: p2 can no longer be reached.
    d["walls"][0]["doors"] = [3.0]
    d["walls"][2]["doors"] = []
    _expect(tmp_path, d, "patrol_points.p2", "no path from the depot reaches p2")


def test_a_point_on_the_clearance_limit_is_told_apart_from_an_unreachable_one(
    tmp_path: Path, world_c_data: dict
) -> None:
    # Exactly the clearance from the corridor's north wall: the point passes the distance
    # check, the planner's grid has no cell with room for a robot there. The fix is to move it,
    # not to open a door.
    assert world_c_data["wall_thickness_m"] == 0.2  # the wall's face at y = 7.35
    world_c_data["patrol_points"]["p2"] = {"at": [14.0, 7.65]}
    err = _expect(tmp_path, world_c_data, "patrol_points.p2.at", "on the limit")
    assert "further into open floor" in err.fix and "door" not in err.fix


def test_negative_strength(tmp_path: Path, world_c_data: dict) -> None:
    world_c_data["sources"][0]["strength_gy_per_h_at_1m"] = -5
    _expect(tmp_path, world_c_data, "sources[0].strength_gy_per_h_at_1m", "out of range")


@pytest.mark.parametrize(
    "field,value", [("max_risk", 1.5), ("min_battery_pct", -1), ("max_risk", 0)]
)
def test_limit_out_of_range(tmp_path: Path, world_c_data: dict, field: str, value: float) -> None:
    world_c_data["mission"][field] = value
    _expect(tmp_path, world_c_data, f"mission.{field}", "out of range")


@pytest.mark.parametrize("field", ["max_risk", "min_battery_pct"])
def test_the_limits_that_are_guaranteed_must_be_written(tmp_path: Path, world_c_data: dict,
                                                        field: str) -> None:
    # A default would be a bound that synthesis verifies and the shield keeps, unwritten.
    del world_c_data["mission"][field]
    err = _expect(tmp_path, world_c_data, f"mission.{field}", "missing")
    assert f"add {field}: " in err.fix


def test_point_names_must_be_p1_to_pk(tmp_path: Path, world_c_data: dict) -> None:
    world_c_data["patrol_points"]["kitchen"] = world_c_data["patrol_points"].pop("p4")
    _expect(tmp_path, world_c_data, "patrol_points", "p1..p4")


def test_door_must_fit_its_wall(tmp_path: Path, world_c_data: dict) -> None:
    world_c_data["walls"][2]["doors"] = [4.5]  # the wall is 4.75 m long
    _expect(tmp_path, world_c_data, "walls[2].doors[0]", "does not fit")


def test_missing_world_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such world file"):
        load_world(tmp_path / "nope.yaml")


def _fleet_file(tmp_path: Path, mutate) -> Path:
    data = yaml.safe_load(assets.fleet_file_path().read_text())
    mutate(data["robot_types"])
    f = tmp_path / "fleet.yaml"
    f.write_text(yaml.safe_dump(data))
    return f


def test_bundled_fleet() -> None:
    types = load_robot_types(assets.fleet_file_path())
    assert set(types) == {"runner", "scutum"}
    assert types["scutum"].mass_kg > 2 * types["runner"].mass_kg
    assert types["scutum"].shielding_factor < types["runner"].shielding_factor
    fleet = make_fleet("runner,runner,scutum", types, "cli")
    assert fleet.robot_ids == ("robot_0", "robot_1", "robot_2")


def test_missing_urdf(tmp_path: Path) -> None:
    f = _fleet_file(tmp_path, lambda t: t["runner"].update(urdf="no_such_robot.urdf"))
    with pytest.raises(ConfigError) as info:
        load_robot_types(f)
    assert info.value.field == "robot_types.runner.urdf" and "not found" in str(info.value)


def test_urdf_disagreeing_with_fleet(tmp_path: Path) -> None:
    f = _fleet_file(tmp_path, lambda t: t["runner"].update(mass_kg=20.0))
    with pytest.raises(ConfigError, match="disagrees with the URDF"):
        load_robot_types(f)


def test_a_footprint_smaller_than_the_robot_is_refused(tmp_path: Path) -> None:
    # The Runner's wheel spheres reach 0.32 m from its centre: a 0.1 m footprint would plan
    # paths that bring it into the walls.
    f = _fleet_file(tmp_path, lambda t: t["runner"].update(footprint_radius_m=0.1))
    with pytest.raises(ConfigError) as info:
        load_robot_types(f)
    assert info.value.field == "robot_types.runner.footprint_radius_m"
    assert "0.320 m the collision shapes of runner.urdf reach" in info.value.problem
    assert info.value.fix == "use at least 0.32"


def test_bad_fleet_value_and_unknown_type(tmp_path: Path) -> None:
    f = _fleet_file(tmp_path, lambda t: t["scutum"].update(shielding_factor=0))
    with pytest.raises(ConfigError, match="robot_types.scutum.shielding_factor"):
        load_robot_types(f)
    types = load_robot_types(assets.fleet_file_path())
    with pytest.raises(ConfigError, match="unknown robot type 'tank'"):
        make_fleet("runner,tank", types, "cli")


def test_the_clearance_map_is_cached_on_disk_and_read_back_the_same(tmp_path, monkeypatch):
    import numpy as np

    from amarl_sim import world as world_module
    from amarl_sim.geometry import ClearanceMap

    monkeypatch.setenv("AMARL_CACHE_DIR", str(tmp_path))
    w = load_world(assets.world_path("C"), check_reachability=False)
    fresh = world_module._clearance_map.__wrapped__(w)  # computed, and written to the cache
    (cached_file,) = (tmp_path / "clearance").glob("C_*.npy")
    built = ClearanceMap(w.wall_boxes(), w.bounds, world_module.CLEARANCE_RESOLUTION_M)
    assert np.array_equal(fresh.grid, built.grid)

    def never(*args, **kwargs):
        raise AssertionError("computed again")

    monkeypatch.setattr(
        world_module, "ClearanceMap", type("Cached", (ClearanceMap,), {"__init__": never})
    )
    again = world_module._clearance_map.__wrapped__(w)  # read back: not computed
    assert np.array_equal(again.grid, fresh.grid) and again.clearance(10.0, 6.6) == fresh.clearance(
        10.0, 6.6
    )
    cached_file.write_bytes(b"torn")  # an unreadable entry is computed again
    monkeypatch.setattr(world_module, "ClearanceMap", ClearanceMap)
    assert np.array_equal(world_module._clearance_map.__wrapped__(w).grid, fresh.grid)


@pytest.mark.parametrize(
    "change,field,fix",
    [
        (lambda d: d.pop("depot"), "depot", "add depot: {at:"),
        (lambda d: d["rooms"]["corridor"].update(rect=[20, 4.75, 0, 7.25]), "rooms.corridor.rect",
         "[x_min, y_min, x_max, y_max]"),
        (lambda d: d["patrol_points"]["p1"].update(at=[1, 2, 3]), "patrol_points.p1.at",
         "two numbers"),
        (lambda d: d["sources"][0].update(strength_gy_per_h_at_1m="40"),
         "sources[0].strength_gy_per_h_at_1m", "without quotes"),
        (lambda d: d["mission"].update(visits_per_point=2.5), "mission.visits_per_point", "use 2"),
    ],
)
def test_every_input_error_says_what_would_fix_it(tmp_path: Path, world_c_data: dict, change,
                                                   field: str, fix: str) -> None:
    change(world_c_data)
    err = _expect(tmp_path, world_c_data, field, "")
    assert fix in err.fix, err


def test_a_point_outside_its_named_room_is_told_which_room_it_is_in(tmp_path: Path,
                                                                   world_c_data: dict) -> None:
    world_c_data["patrol_points"]["p1"]["room"] = "corridor"
    err = _expect(tmp_path, world_c_data, "patrol_points.p1.at", "is not inside room 'corridor'")
    assert err.fix.startswith("move it into 'corridor', or name room '")

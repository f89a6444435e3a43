"""The geometry of the traffic rules, and standing robots that neither creep nor cost."""

from __future__ import annotations

import math

import pytest

from amarl_sim.geometry import segment_is_free
from amarl_sim.sim.state import MissionRobot
from amarl_sim.sim.traffic import (
    detour_path,
    dist_to_polyline,
    find_refuge,
    path_ahead,
    rejoin_path,
)


@pytest.fixture(scope="module")
def corridor():
    """Map C's clearance map and a path along its corridor (y = 6, x from 2 to 18)."""
    from amarl_sim import assets
    from amarl_sim.world import load_world

    world = load_world(assets.world_path("C"), check_reachability=False)
    return world.clearance_map(), [(2.0, 6.0), (10.0, 6.0), (18.0, 6.0)]


def test_path_ahead_is_the_next_stretch() -> None:
    path = [(0.0, 0.0), (1.0, 0.0), (1.0, 5.0)]
    ahead = path_ahead(path, 0, (0.5, 0.0), 2.0)
    assert ahead[0] == (0.5, 0.0) and ahead[1] == (1.0, 0.0)
    assert ahead[-1] == pytest.approx((1.0, 1.5))
    assert path_ahead(path, 1, (1.0, 4.0), 10.0)[-1] == (1.0, 5.0)  # stops at the end


def test_refuge_is_off_the_other_robots_path_and_reachable(corridor) -> None:
    cmap, path = corridor
    me, other = (8.0, 6.0), (6.5, 6.0)  # head-on in the corridor, the other coming east
    keep_off = path_ahead(path, 0, other, 6.0)
    # 0.7 m off the centre line fits in Map C's 2.3 m corridor (0.8 m, two Runners, does not).
    refuge = find_refuge(me, 0.34, keep_off, 0.7, [(other, 0.8)], cmap)
    assert refuge is not None
    assert dist_to_polyline(refuge, keep_off) >= 0.7
    assert cmap.clearance(*refuge) >= 0.34
    assert segment_is_free(me, refuge, cmap, 0.34)
    # The corridor is 2.3 m wide and its doors are far: no reachable spot is 1.5 m off it.
    assert find_refuge(me, 0.34, keep_off, 1.5, [(other, 0.8)], cmap) is None


def test_rejoin_leads_back_onto_the_path_in_a_free_line(corridor) -> None:
    cmap, path = corridor
    off = (9.0, 6.7)  # stepped aside towards the north wall
    joined = rejoin_path(off, path, 0, 0.34, cmap)
    assert joined is not None and joined[0] == off and joined[-1] == path[-1]
    assert segment_is_free(joined[0], joined[1], cmap, 0.34)
    assert joined[1][0] > off[0]  # joins ahead, not behind


def test_detour_passes_a_standing_robot_at_a_distance(corridor) -> None:
    cmap, path = corridor
    standing = (10.0, 5.75)  # a little south of the centre line: room to pass north of it
    detour = detour_path((7.0, 6.0), path, 0, 0.34, standing, 0.75, cmap)
    assert detour is not None and detour[-1] == path[-1]
    legs = list(zip(detour, detour[1:], strict=False))
    for a, b in legs:
        assert segment_is_free(a, b, cmap, 0.34)
    closest = min(dist_to_polyline(standing, [a, b]) for a, b in legs)
    assert closest >= 0.75 * 0.9
    assert all(y > 5.75 for _, y in detour[1:3])  # on the side with room


def test_a_braked_robot_stands_still_and_sleeps() -> None:
    import pybullet as p

    from amarl_sim import assets
    from amarl_sim.fleet import load_robot_types
    from amarl_sim.sim.physics import PlantSim
    from amarl_sim.world import load_world

    world = load_world(assets.world_path("C"), check_reachability=False)
    rtype = load_robot_types(assets.fleet_file_path())["scutum"]
    with PlantSim(world) as sim:
        sim.add_robot("r", rtype, 10.0, 6.0, 0.0)
        for _ in range(60):  # settle, then brake
            sim.hold("r")
            sim.step()
        assert sim.braked("r")
        x0, y0, _ = sim.pose("r")
        sim.step(1200)  # 20 s
        x1, y1, _ = sim.pose("r")
        assert math.hypot(x1 - x0, y1 - y0) < 0.003
        # Driving again releases the brake and wakes the body.
        w = rtype.max_wheel_speed_radps
        sim.set_wheels("r", w, w)
        sim.step(120)
        assert not sim.braked("r")
        pos, _ = p.getBasePositionAndOrientation(sim.robots["r"].body, physicsClientId=sim.client)
        assert pos[0] - x1 > 0.3


def test_a_robot_braked_from_driving_sleeps_at_once() -> None:
    # Braked while still rolling slowly, a robot used to wake at the next step (Bullet wakes a
    # sleeping body whose velocities are above its threshold) and stay in the solver for 2 s.
    # A sleeping body is not integrated: its pose stays exactly what it was.
    import pybullet as p

    from amarl_sim import assets
    from amarl_sim.fleet import load_robot_types
    from amarl_sim.sim.physics import PlantSim
    from amarl_sim.world import load_world

    world = load_world(assets.world_path("C"), check_reachability=False)
    rtype = load_robot_types(assets.fleet_file_path())["runner"]
    with PlantSim(world) as sim:
        sim.add_robot("r", rtype, 6.0, 6.0, 0.0)
        w = rtype.max_wheel_speed_radps
        for _ in range(60):
            sim.set_wheels("r", w, w)
            sim.step()
        while not sim.braked("r"):
            sim.hold("r")
            sim.step()
        body, c = sim.robots["r"].body, sim.client
        before = p.getBasePositionAndOrientation(body, physicsClientId=c)
        sim.step(180)
        assert p.getBasePositionAndOrientation(body, physicsClientId=c) == before


def _stays_asleep_after_a_pivot(threshold: float, monkeypatch) -> bool:
    """A Runner pivots on its right wheel for 40 physics steps (it pitches onto a caster), then
    brakes: is its base speed exactly zero at every one of the next 200 steps after the first?"""
    import pybullet as p

    from amarl_sim import assets
    from amarl_sim.fleet import load_robot_types
    from amarl_sim.sim import physics
    from amarl_sim.world import load_world

    monkeypatch.setattr(physics, "BRAKED_SLEEP_THRESHOLD", threshold)
    world = load_world(assets.world_path("C"), check_reachability=False)
    rtype = load_robot_types(assets.fleet_file_path())["runner"]
    with physics.PlantSim(world) as sim:
        sim.add_robot("r", rtype, 6.0, 6.0, 0.0)
        for _ in range(40):
            sim.set_wheels("r", rtype.max_wheel_speed_radps, 0.0)
            sim.step()
        while not sim.braked("r"):
            sim.hold("r")
            sim.step()
        body, c = sim.robots["r"].body, sim.client
        sim.step()  # Bullet solves the body once more in the step after the brake
        for _ in range(200):
            sim.step()
            v, w = p.getBaseVelocity(body, physicsClientId=c)
            if any(x != 0.0 for x in (*v, *w)):
                return False
    return True


def test_a_braked_robot_that_had_pitched_stays_asleep(monkeypatch) -> None:
    # Plant model 7: the brake raises the body's sleep threshold, so a robot that comes out of
    # the step after its brake still rocking on a caster is not woken (until model 6, at Bullet's
    # default threshold 0.05, it was, and slid on its locked wheels: brake_sleep.md).
    from amarl_sim.sim import physics

    assert physics.MODEL_VERSION >= 7 and physics.BRAKED_SLEEP_THRESHOLD == 1.0
    assert _stays_asleep_after_a_pivot(physics.BRAKED_SLEEP_THRESHOLD, monkeypatch)
    assert not _stays_asleep_after_a_pivot(0.05, monkeypatch)  # the case is one that woke


def test_three_robots_meeting_at_a_junction_untangle(plant_b) -> None:
    # Three robots reach a Map B junction from three sides at about 76 s, each with another on
    # its path: a waiting cycle that pairwise yields (a short step back each) let re-form
    # until every option ran out of time. The knot's lowest-index robot now holds it and the
    # robot in its way steps aside, so all three finish.
    routes = {
        "robot_0": ["p6", "p7", "p2", "p8", "p6", "p7", "depot"],
        "robot_1": ["p7", "p1", "p3", "p1", "p7", "p3", "depot"],
        "robot_2": ["p3", "p8", "p2", "p8", "p3", "p5", "depot"],
    }
    _assert_every_robot_finishes(plant_b, routes, seed=28)


def test_a_wedged_robot_that_steps_aside_in_vain_takes_the_right_of_way() -> None:
    # Map A, seed 21: the Scutum steps aside for the Runner near a door, backs against the jamb
    # and cannot reach its refuge; it used to swap refuges for ever (each swap restarted its
    # wait) while the Runner waited for it, until the option ran out of time. After
    # hold_max_s of stepping aside it now takes the right of way and the Runner steps aside.
    from amarl_sim.plant import load_plant

    routes = {
        "robot_0": ["p2", "p5", "p2", "p5", "p3", "p5", "depot"],
        "robot_1": ["p3", "p1", "p3", "p5", "p4", "p6", "depot"],
    }
    _assert_every_robot_finishes(load_plant("A", "runner,scutum"), routes, seed=21)


def _assert_every_robot_finishes(plant, routes: dict[str, list[str]], seed: int) -> None:
    from amarl_sim.sim.mission import run_routes

    report = run_routes(plant.world, plant.fleet, plant.option_paths, routes, seed=seed)
    for rid, r in report["robots"].items():
        assert r["success"], (rid, r["failure"])
        assert [o["target"] for o in r["options"]] == routes[rid]


class _StraightPaths:
    """Option paths without planning: the depot, the spine's door to corridor 1, the target."""

    def __init__(self, world) -> None:
        self.world = world

    def path(self, a: str, b: str) -> list:
        # As planned on Map E: from the depot straight east through the door at (3, 11).
        return [self.world.locations[a].at, (23.1, 10.5), self.world.locations[b].at]


def test_a_robot_far_from_the_depot_joins_its_path_without_crossing_a_wall() -> None:
    """A robot 2.25 m north of Map E's depot in its 3 m spine (where the outer slot of six
    robots in a row used to be): the path's second vertex lies beyond the spine's wall from
    there. The robot drives to where a straight, wall-free line joins the path (it used to
    head straight for that vertex and push against the wall until its option timed out)."""
    from amarl_sim.plant import read_plant_files
    from amarl_sim.sim.mission import MissionSim

    files = read_plant_files("E", "runner,runner,runner,runner,scutum,scutum")
    world, fleet = files.world, files.fleet
    paths = {t.name: _StraightPaths(world) for t in fleet.types}
    ms = MissionSim(world, fleet, paths, seed=0)
    try:
        cmap = world.clearance_map()
        far = ms.robots["robot_5"]
        far.last_xy = (world.depot.at[0], world.depot.at[1] + 2.25)
        ms.start_option(far.rid, "p23")
        path = far.ctrl.path
        radius = fleet.type_of(far.rid).footprint_radius_m
        join = path[: path.index((23.1, 10.5)) + 1]  # up to the vertex in the corridor
        assert len(join) >= 3  # not straight for it: first to a point it sees
        for a, b in zip(join, join[1:], strict=False):
            assert segment_is_free(a, b, cmap, radius), (a, b)
        # Every robot of the fleet, wherever its slot, gets a wall-free way out.
        for r in ms.robots.values():
            if r.rid != far.rid:
                ms.start_option(r.rid, "p23")
                rad = fleet.type_of(r.rid).footprint_radius_m
                assert segment_is_free(r.ctrl.path[0], r.ctrl.path[1], cmap, rad)
    finally:
        ms.close()


def _slots(world_name: str, fleet_spec: str) -> tuple:
    from amarl_sim.plant import read_plant_files
    from amarl_sim.sim.mission import MissionSim

    files = read_plant_files(world_name, fleet_spec)
    paths = {t.name: _StraightPaths(files.world) for t in files.fleet.types}
    ms = MissionSim(files.world, files.fleet, paths, seed=0)
    try:
        return files, [r.slot for r in ms.robots.values()], ms.traffic.dock_radius_m
    finally:
        ms.close()


def test_every_robot_waits_at_the_depot_inside_the_docking_zone() -> None:
    """The published fleets keep their row (their records depend on it); six robots in Map E's
    3 m spine stand in a grid inside the dock, not in a 4.5 m row out of it in the others' way."""
    _, c_slots, _ = _slots("C", "runner,runner")
    assert c_slots == [(9.55, 6.0), (10.45, 6.0)]
    _, b_slots, _ = _slots("B", "runner,runner,scutum")
    assert b_slots == [(2.1, 11.0), (3.0, 11.0), (3.9, 11.0)]
    files, e_slots, dock = _slots("E", "runner,runner,runner,runner,scutum,scutum")
    depot, cmap = files.world.depot.at, files.world.clearance_map()
    need = max(t.footprint_radius_m for t in files.fleet.types)
    assert len(set(e_slots)) == 6
    for s in e_slots:
        assert math.dist(s, depot) + need <= dock
        assert cmap.clearance(*s) >= need
    for a in e_slots:
        assert min(math.dist(a, b) for b in e_slots if b != a) >= 0.9 - 1e-9


def test_eight_robots_wait_inside_the_dock_closer_together() -> None:
    """Eight robots fit no grid 0.9 m apart inside Map E's dock (their row stood 3.15 m off the
    depot, and a robot home first blocked the one whose place lay beyond it until its option
    timed out): their places come closer together, never so close that footprints overlap."""
    for spec in ("runner,runner,runner,runner,runner,runner,scutum,scutum",
                 "runner,runner,runner,runner,runner,scutum,scutum,scutum"):
        files, slots, dock = _slots("E", spec)
        depot, cmap = files.world.depot.at, files.world.clearance_map()
        need = max(t.footprint_radius_m for t in files.fleet.types)
        assert len(set(slots)) == 8
        for s in slots:
            assert math.dist(s, depot) + need <= dock
            assert cmap.clearance(*s) >= need
        spacing = min(math.dist(a, b) for a in slots for b in slots if a != b)
        assert 2 * need <= spacing < 0.9


def test_a_knot_of_robots_that_keep_stepping_aside_is_untied_by_its_progress() -> None:
    """Three robots each blocked by the next. Each stepped aside a moment ago (its wait just
    restarted) but none came closer to its target for 10 s: the progress clock gives the knot
    to the lowest index; the wait clock (fleets of three or fewer) does not."""
    from amarl_sim.plant import read_plant_files
    from amarl_sim.sim.controller import ControllerSettings
    from amarl_sim.sim.state import Phase
    from amarl_sim.sim.traffic import TrafficRules, TrafficSettings

    now = [100.0]
    for spec, clock, held in (("runner,runner,runner,runner", "auto", True),
                              ("runner,runner,runner", "auto", False),
                              ("runner,runner,runner", "progress", True)):
        files = read_plant_files("E", spec)
        robots = {}
        for i, rid in enumerate(files.fleet.robot_ids):
            r = MissionRobot(rid, i, files.fleet.types[i].name, None, None, (0.0, 0.0))
            r.phase, r.mode = Phase.TRAVEL, "go"
            r.wait_since, r.progress_t = now[0] - 1.0, now[0] - 10.0
            robots[rid] = r
        rules = TrafficRules(files.world, files.fleet, robots, TrafficSettings(knot_clock=clock),
                             ControllerSettings(), lambda: now[0])
        rules._blocked_by.update({"robot_0": "robot_1", "robot_1": "robot_2",
                                  "robot_2": "robot_0"})
        assert rules._holds_knot(robots["robot_0"]) is held, (spec, clock)
        assert not rules._holds_knot(robots["robot_1"])  # not the lowest index
    with pytest.raises(ValueError, match="knot_clock 'always'"):
        TrafficSettings(knot_clock="always")


def test_a_robot_caught_on_a_jamb_rejoins_by_way_of_a_free_spot() -> None:
    """A Scutum against the west jamb of Map E's door at x = 7.25 in corridor 2's south wall,
    its path running west along the corridor (eight robots, seed 95, right of way by index):
    no straight line reaches the path, from near or far, so pure pursuit drove it into the
    jamb again, 18 times; by way of a spot a straight line reaches, every leg keeps off the
    walls."""
    from amarl_sim import assets
    from amarl_sim.sim.traffic import rejoin_via, segment_is_free_from
    from amarl_sim.world import load_world

    world = load_world(assets.world_path("E"), check_reachability=False)
    cmap, radius = world.clearance_map(), 0.38
    path = [(6.843, 32.306), (6.581, 32.363), (3.265, 32.89), (3.069, 32.891), (2.873, 32.893),
            (2.687, 32.888), (2.437, 32.747)]
    pos, far = (6.953, 32.114), 4.221  # as far as it stood off its path, plus 4 m
    assert rejoin_path(pos, path, 0, radius, cmap) is None
    assert rejoin_path(pos, path, 0, radius, cmap, search_m=far) is None
    via = rejoin_via(pos, path, 0, radius, cmap, search_m=far)
    assert via is not None and via[0] == pos and via[-1] == path[-1]
    assert 0.3 - 1e-9 <= math.dist(pos, via[1]) <= 1.0 + 1e-9
    assert segment_is_free_from(pos, via[1], cmap, radius + 0.1)
    assert segment_is_free_from(via[1], via[2], cmap, radius + 0.1)


def test_right_of_way_goes_by_the_options_age_in_a_fleet_of_more_than_three() -> None:
    """Two robots head-on, neither leaving a point: in a fleet of four the one whose option
    started first goes first (the highest index stepped aside for everyone it met before), in
    the published fleets of three or fewer the lower index; the settings name their choices."""
    from amarl_sim.plant import read_plant_files
    from amarl_sim.sim.controller import ControllerSettings, PurePursuit
    from amarl_sim.sim.state import Phase
    from amarl_sim.sim.traffic import TrafficRules, TrafficSettings

    for spec, setting, first in (("runner,runner,runner,runner", "auto", "robot_1"),
                                 ("runner,runner,runner", "auto", "robot_0"),
                                 ("runner,runner,runner,runner", "index", "robot_0"),
                                 ("runner,runner,runner", "age", "robot_1")):
        files = read_plant_files("E", spec)
        robots, poses = {}, {}
        for i, rid in enumerate(files.fleet.robot_ids):
            r = MissionRobot(rid, i, files.fleet.types[i].name, None, None, (0.0, 0.0))
            r.phase, r.mode, r.location, r.target = Phase.TRAVEL, "go", "depot", "p1"
            r.opt_start_t = 50.0 if i == 1 else 80.0  # robot_1 has been on its way longest
            x = 10.0 + 1.5 * i  # in corridor 1 (y 9.75 to 12.25), facing each other
            r.ctrl = PurePursuit([(x, 11.0), (x + (5.0 if i % 2 else -5.0), 11.0)],
                                 ControllerSettings())
            robots[rid], poses[rid] = r, (x, 11.0, 0.0)
        rules = TrafficRules(files.world, files.fleet, robots,
                             TrafficSettings(right_of_way=setting), ControllerSettings(),
                             lambda: 100.0)
        rules.observe(poses)
        assert rules._holder(robots["robot_0"], robots["robot_1"], poses) == first, spec
    with pytest.raises(ValueError, match="right_of_way 'oldest'"):
        TrafficSettings(right_of_way="oldest")
    with pytest.raises(ValueError, match="rejoin_reach 'anywhere'"):
        TrafficSettings(rejoin_reach="anywhere")


def _corridor_pair(spec: str, settings, now: float, stopped=frozenset()) -> tuple:
    """Robots of ``spec`` on Map E: robot_0 and robot_1 head-on in the spine (3 m wide, room
    to step aside), robot_1's option the older, robot_0 stuck (no closer to its target) for
    130 s, the others far off."""
    from amarl_sim.plant import read_plant_files
    from amarl_sim.sim.controller import ControllerSettings, PurePursuit
    from amarl_sim.sim.state import Phase
    from amarl_sim.sim.traffic import TrafficRules

    files = read_plant_files("E", spec)
    robots, poses = {}, {}
    for i, rid in enumerate(files.fleet.robot_ids):
        r = MissionRobot(rid, i, files.fleet.types[i].name, None, None, (0.0, 0.0))
        r.phase, r.mode, r.location, r.target = Phase.TRAVEL, "go", "depot", "p1"
        r.opt_start_t = 50.0 if i == 1 else now - 140.0
        r.progress_t, r.best_left_m = (now - 130.0 if i == 0 else now - 1.0), 20.0
        x, y = (1.5, 20.0 + 1.5 * i) if i < 2 else (30.0, 2.0 + 3.0 * i)
        r.ctrl = PurePursuit([(x, y), (x, y + (-5.0 if i % 2 else 5.0))], ControllerSettings())
        robots[rid], poses[rid] = r, (x, y, 0.0)
    rules = TrafficRules(files.world, files.fleet, robots, settings, ControllerSettings(),
                         lambda: now, stopped=stopped)
    return rules, robots, poses


def test_the_jam_token_gives_the_robot_stuck_longest_the_way() -> None:
    """A robot that has come no closer to its target for jam_s takes the fleet's token: the
    robot in its way steps aside for it, though by age (robot_1's option is older) it would
    have had to step aside itself; it keeps the token until it has come jam_clear_m closer,
    then the next stuck robot may take it. The published fleets of three or fewer have none,
    and neither has a fleet of more after less than jam_s."""
    from amarl_sim.sim.traffic import TrafficSettings

    now = 500.0
    rules, robots, poses = _corridor_pair("runner,runner,runner,runner", TrafficSettings(), now)
    rules.observe(poses)
    assert rules._token == "robot_0" and rules.tokens_taken == 1
    assert rules._holder(robots["robot_0"], robots["robot_1"], poses) == "robot_0"
    assert rules.decide(robots["robot_0"], poses) == "wait"
    assert robots["robot_1"].mode == "yield" and robots["robot_1"].yield_to == "robot_0"
    holder = robots["robot_0"]
    holder.mode, holder.yield_to, holder.refuge = "yield", "robot_1", (10.0, 10.3)
    rules.release(holder, poses)  # the holder steps aside for none
    assert holder.mode == "go"
    holder.best_left_m, holder.progress_t = holder.best_left_m - 1.0, now  # not clear yet
    rules.observe(poses)
    assert rules._token == "robot_0"
    holder.best_left_m -= 1.5  # 2.5 m closer: handed back, and nobody else is stuck
    rules.observe(poses)
    assert rules._token is None and rules.tokens_taken == 1
    for spec, settings in (("runner,runner,runner", TrafficSettings()),
                           ("runner,runner,runner,runner", TrafficSettings(jam_token="off")),
                           ("runner,runner,runner,runner", TrafficSettings(jam_s=200.0))):
        rules, robots, poses = _corridor_pair(spec, settings, now)
        rules.observe(poses)
        assert rules._token is None, spec
        assert rules._holder(robots["robot_0"], robots["robot_1"], poses) == (
            "robot_1" if len(robots) > 3 else "robot_0")  # by age, or by index
    # Asked for in a fleet of three, the token has the robots' progress kept for it, though
    # the knot's clock there is the wait's.
    rules, robots, poses = _corridor_pair("runner,runner,runner", TrafficSettings(jam_token="on"),
                                          now)
    assert rules.tracks_progress and not rules.progress_clock
    rules.observe(poses)
    assert rules._token == "robot_0"
    with pytest.raises(ValueError, match="jam_token 'always'"):
        TrafficSettings(jam_token="always")


def test_a_holder_of_the_jam_token_in_vain_hands_it_to_the_next() -> None:
    """Held hold_max_s without coming jam_clear_m closer, the token goes to the next robot
    stuck longest; the first takes it again only once every stuck robot has had its turn."""
    from amarl_sim.sim.traffic import TrafficSettings

    clock = [500.0]
    rules, robots, poses = _corridor_pair("runner,runner,runner,runner", TrafficSettings(),
                                          clock[0])
    rules._clock = lambda: clock[0]
    robots["robot_2"].progress_t = clock[0] - 125.0  # stuck too, not as long as robot_0
    rules.observe(poses)
    assert rules._token == "robot_0"
    clock[0] += rules.settings.hold_max_s + 1.0
    rules.observe(poses)
    assert rules._token == "robot_2" and rules.tokens_taken == 2
    clock[0] += rules.settings.hold_max_s + 1.0
    rules.observe(poses)  # both had their turn: a new round, the one stuck longest first
    assert rules._token == "robot_0" and rules.tokens_taken == 3
    rules.forget("robot_0")  # its option ended
    assert rules._token is None


def test_eight_robots_knotted_at_a_door_are_untied_by_the_jam_token() -> None:
    """Map E's visibility paths, eight robots, the random missions of traffic.py's seed 34:
    with pairwise and cycle rules alone seven robots ran out of option time in a knot at a
    room's door; with the jam's token every robot finishes its route."""
    from amarl_sim.plant import load_plant
    from amarl_sim.sim.mission import run_routes
    from amarl_sim.sim.traffic import TrafficSettings

    plant = load_plant("E", "runner,runner,runner,runner,runner,runner,scutum,scutum",
                       progress=False)
    routes = {"robot_0": ["p2", "p1", "p4", "depot"], "robot_1": ["p21", "p3", "p7", "depot"],
              "robot_2": ["p1", "p16", "p3", "depot"], "robot_3": ["p12", "p6", "p20", "depot"],
              "robot_4": ["p3", "p22", "p9", "depot"], "robot_5": ["p22", "p12", "p13", "depot"],
              "robot_6": ["p16", "p24", "p4", "depot"], "robot_7": ["p22", "p17", "p16", "depot"]}
    got = {}
    for token in ("off", "auto"):
        rep = run_routes(plant.world, plant.fleet, plant.option_paths, routes, seed=34,
                         traffic=TrafficSettings(jam_token=token))
        got[token] = (rep["success"], rep["jam_tokens"])
    assert got["off"] == (False, 0)
    assert got["auto"][0] and got["auto"][1] >= 1


def test_a_robot_whose_drive_failed_neither_takes_the_jam_token_nor_steps_aside() -> None:
    """A lost robot (a runtime scenario's ``broken`` robot) stuck longest does not take the
    token, and the holder does not send it aside (it cannot move): the other rules pass it."""
    from amarl_sim.sim.traffic import TrafficSettings

    now, stopped = 500.0, {"robot_0"}
    rules, robots, poses = _corridor_pair("runner,runner,runner,runner", TrafficSettings(), now,
                                          stopped)
    rules.observe(poses)
    assert rules._token is None  # robot_0, the only robot stuck, cannot drive
    robots["robot_1"].progress_t = now - 200.0  # robot_1 stuck too, and it can drive
    rules.observe(poses)
    assert rules._token == "robot_1"
    rules.decide(robots["robot_1"], poses)
    assert robots["robot_0"].mode == "go"  # not sent aside
    stopped.add("robot_1")  # its drive fails while it holds the token: it hands it back
    rules.observe(poses)
    assert rules._token is None

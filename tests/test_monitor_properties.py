"""The runtime monitor's energy and risk test, property by property (amarl_sim.runtime.monitor).

Each test drives a :class:`Monitor` with options whose energy residuals are given exactly
(measured = mean + z x spread, risk at the table's mean) and checks a property its docstring
states: the shared draw of one episode raises no alarm however many options it has, one
residual never raises one, two large ones at an episode's start do, and a lasting shift is
found across episodes.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from test_synthesis import COSTS, make_table

from amarl_sim.abstraction import DEPOT
from amarl_sim.abstraction.residuals import entry_name
from amarl_sim.runtime.monitor import Monitor, MonitorConfig

#: The golden table with spreads of 10 % (the monitor's ``sd`` is then the table's).
TABLE = make_table(COSTS, robots=(("robot_0", "runner"), ("robot_1", "scutum")), max_risk=0.2)
TABLE = dataclasses.replace(
    TABLE,
    legs={k: dataclasses.replace(v, energy_pct_std=0.1 * v.energy_pct, risk_std=0.1 * v.risk,
                                 n=59, success_prob=1.0) for k, v in TABLE.legs.items()},
    dwell={k: dataclasses.replace(v, energy_pct_std=0.1 * v.energy_pct, risk_std=0.1 * v.risk,
                                  n=59) for k, v in TABLE.dwell.items()},
)


def _episode(zs: list[float]) -> dict:
    """robot_0 shuttling depot -> p1 -> depot: each leg and each inspection at p1 one energy
    residual, taken in order from ``zs`` (an inspection left over gets 0)."""
    zs, options, t = list(zs), [], 0.0
    while zs:
        for o, d in ((DEPOT, "p1"), ("p1", DEPOT)):
            if not zs:
                break
            leg = TABLE.legs[("runner", o, d)]
            e = leg.energy_pct * (1 + 0.1 * zs.pop(0))
            de = dr = 0.0
            if d != DEPOT:
                dw = TABLE.dwell[("runner", d)]
                de = dw.energy_pct * (1 + 0.1 * (zs.pop(0) if zs else 0.0))
                dr = dw.risk
            options.append({"origin": o, "target": d, "success": 1, "reason": "done",
                            "energy_pct": e + de, "risk": leg.risk + dr, "duration_s": 14.0,
                            "start_time_s": t, "travel_energy_pct": e, "travel_risk": leg.risk,
                            "travel_s": 10.0})
            t += 14.0
    return {"robots": {"robot_0": {"type": "runner", "options": options}}}


def _energy_alarms(mon: Monitor, episode: int, zs: list[float]) -> list:
    return [a for a in mon.observe_episode(episode, _episode(zs)) if a.quantity == "energy_pct"]


def test_the_level_an_episode_may_reach_follows_from_the_settings() -> None:
    cfg = MonitorConfig()
    assert cfg.shift / 2 + cfg.h * cfg.shared / cfg.shift > 2.85  # what the next test relies on


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-3.0, 2.85), min_size=1, max_size=60))
@example([2.85] * 60)  # a mission 2.85 spreads strong in every option
@example([2.3] * 13)  # Map B's Scutum episode that a CUSUM of independent residuals alarmed on
def test_an_episode_whose_residuals_stay_under_the_level_never_alarms(zs: list[float]) -> None:
    """However many options it has: a strong mission is one draw, not a change."""
    assert _energy_alarms(Monitor(TABLE, None), 0, zs) == []


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-3.0, 2.0), min_size=0, max_size=40), st.floats(0.0, 100.0),
       st.integers(0, 40))
def test_one_residual_however_large_raises_no_alarm(rest: list[float], big: float,
                                                    at: int) -> None:
    zs = list(rest)
    zs.insert(min(at, len(zs)), big)
    assert _energy_alarms(Monitor(TABLE, None), 0, zs) == []


@settings(max_examples=30, deadline=None)
@given(st.floats(4.6, 100.0), st.floats(4.6, 100.0))
def test_two_large_residuals_at_an_episode_start_alarm_at_once(a: float, b: float) -> None:
    """A leg and its inspection, both far over the table: the first option raises it."""
    mon = Monitor(TABLE, None)
    alarms = _energy_alarms(mon, 0, [a, b, 0.0, 0.0])
    assert [x.option for x in alarms] == [1]
    assert alarms[0].flagged == ["runner:@p1", "runner:depot->p1"]


@settings(max_examples=30, deadline=None)
@given(st.floats(3.0, 5.0), st.integers(10, 30))
def test_a_lasting_shift_of_three_spreads_alarms_by_the_second_episode(z: float,
                                                                       n: int) -> None:
    mon = Monitor(TABLE, None)
    first = _energy_alarms(mon, 0, [z] * n)
    alarms = first or _energy_alarms(mon, 1, [z] * n)
    assert alarms
    assert alarms[0].since_option == 1  # the change point: the first episode's first option


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-3.0, 2.0), min_size=2, max_size=40), st.integers(0, 40),
       st.sampled_from(["battery empty", "damaged by radiation"]))
def test_a_robot_lost_to_its_battery_or_dose_alarms_at_that_option_and_only_there(
    zs: list[float], at: int, why: str
) -> None:
    """Whatever came before: the option that ends the robot's mission by its own state is a
    success alarm of that robot at that option, and no other option of the episode is."""
    episode = _episode(zs)
    options = episode["robots"]["robot_0"]["options"]
    k = min(at, len(options) - 1)
    lost = dict(options[k], success=0, reason=why)
    episode["robots"]["robot_0"]["options"] = [*options[:k], lost]  # the robot's last option
    alarms = Monitor(TABLE, None).observe_episode(0, episode)
    success = [a for a in alarms if a.quantity == "success"]
    assert [(a.robot, a.option, a.lost) for a in success] == [("robot_0", k + 1, why)]
    assert success[0].flagged == [f"{lost['origin']}->{lost['target']}"]


# -- the per-leg test ----------------------------------------------------------------------

#: robot_0's route in every episode of the leg tests: each of the runner's legs at least once,
#: each inspection three or more times.
LEG_ROUTE = [(DEPOT, "p1"), ("p1", "p2"), ("p2", "p1"), ("p1", "p2"), ("p2", DEPOT),
             (DEPOT, "p2"), ("p2", "p1"), ("p1", DEPOT)]


def _random_table(rng: np.random.Generator):
    """TABLE with the runner's means and spreads drawn afresh (spreads 5 to 30 % of the mean,
    so the monitor's ``sd`` is the table's)."""
    def draw(v):
        e, r = float(rng.uniform(0.5, 10.0)), float(rng.uniform(1e-3, 0.05))
        return dataclasses.replace(v, energy_pct=e, energy_pct_mean=e, risk=r, risk_mean=r,
                                   energy_pct_std=float(rng.uniform(0.05, 0.3)) * e,
                                   risk_std=float(rng.uniform(0.05, 0.3)) * r)

    return dataclasses.replace(
        TABLE,
        legs={k: draw(v) if k[0] == "runner" else v for k, v in TABLE.legs.items()},
        dwell={k: draw(v) if k[0] == "runner" else v for k, v in TABLE.dwell.items()},
    )


def _route_options(table, rtype: str, cost) -> list[dict]:
    """LEG_ROUTE's option records for a robot of ``rtype``, each leg's and inspection's energy
    and risk drawn by ``cost(entry, quantity, leg)`` (``leg``: a drive, not an inspection)."""
    options, t = [], 0.0
    for o, d in LEG_ROUTE:
        leg = table.legs[(rtype, o, d)]
        e, r = cost(leg, "energy_pct", True), cost(leg, "risk", True)
        de = dr = 0.0
        if d != DEPOT:
            dw = table.dwell[(rtype, d)]
            de, dr = cost(dw, "energy_pct", False), cost(dw, "risk", False)
        options.append({"origin": o, "target": d, "success": 1, "reason": "done",
                        "energy_pct": e + de, "risk": r + dr, "duration_s": 14.0,
                        "start_time_s": t, "travel_energy_pct": e, "travel_risk": r,
                        "travel_s": 10.0})
        t += 14.0
    return options


def _leg_episode(table, rng: np.random.Generator, changed: tuple = (), size: float = 0.0,
                 shared: float = 0.2) -> dict:
    """robot_0 drives LEG_ROUTE; every residual is ``u + e`` (``u`` the episode's shared part,
    variance ``shared``, ``e`` the option's, the rest of a unit variance), and the entry and
    quantity ``changed`` (entry key, quantity) is ``size`` spreads higher."""
    u = float(rng.normal(0.0, shared ** 0.5))

    def cost(entry, q: str) -> float:
        mean, sd = getattr(entry, f"{q}_mean"), getattr(entry, f"{q}_std")
        z = u + float(rng.normal(0.0, (1.0 - shared) ** 0.5))
        return mean + sd * (z + (size if changed == (entry.key, q) else 0.0))

    options = _route_options(table, "runner", lambda entry, q, leg: cost(entry, q))
    return {"robots": {"robot_0": {"type": "runner", "options": options}}}


def test_the_leg_threshold_follows_from_the_stated_rate() -> None:
    """h_leg = ln(K E / alpha): K = 2 robots x 8 entries (6 legs, 2 inspections) x 2 quantities x 2 sides."""
    import math

    mon = Monitor(TABLE, None)
    assert mon.leg_stream_count() == 2 * 8 * 2 * 2
    assert mon.leg_h == pytest.approx(math.log(64 * 200 / 0.05))
    stricter = Monitor(TABLE, None, MonitorConfig(leg_alpha=0.005))
    assert stricter.leg_h == pytest.approx(mon.leg_h + math.log(10))
    # The held-out missions' variance of a residual raises v where it is above 1.
    shares = {"robot_0": {"risk": {"var": 1.4}, "energy_pct": {"var": 0.7}}}
    held = Monitor(TABLE, None, residual_shares=shares)
    assert (held.leg_variance("robot_0", "risk"), held.leg_variance("robot_0", "energy_pct"),
            held.leg_variance("robot_1", "risk")) == (1.4, 1.0, 1.0)


def test_told_the_routes_the_leg_thresholds_weigh_the_entries_on_them() -> None:
    """Weighted Bonferroni: 0.9 of alpha over the entries on the robots' verified routes (a
    leg between two of its points or the depot, an inspection of one), 0.1 over the table's."""
    import math

    routes = {"robot_0": ["p1"], "robot_1": ["p1", "p2"]}
    mon = Monitor(TABLE, None, routes=routes)
    # robot_0: depot->p1, p1->depot, @p1; robot_1: every entry of its type (6 legs, 2 points).
    assert mon.route_stream_count() == 4 * (3 + 8)
    assert mon.leg_h == pytest.approx(math.log(44 * 200 / (0.9 * 0.05)))
    assert mon.leg_h_off == pytest.approx(math.log(64 * 200 / (0.1 * 0.05)))
    assert mon.leg_h < Monitor(TABLE, None).leg_h < mon.leg_h_off
    assert [mon.on_route("robot_0", e) for e in
            ("runner:depot->p1", "runner:@p1", "runner:p1->p2", "runner:@p2")] == [
        True, True, False, False]
    assert mon.on_route("robot_1", "scutum:p2->p1")
    mon.rebase(TABLE, None)  # a re-synthesis that names no routes: one threshold again
    assert mon.leg_h == mon.leg_h_off == pytest.approx(math.log(64 * 200 / 0.05))
    mon.rebase(TABLE, None, {"robot_0": ["p1", "p2"]})  # robot_1 sent nowhere
    assert mon.route_stream_count() == 4 * 8 and not mon.on_route("robot_1", "scutum:@p1")
    with pytest.raises(ValueError, match="route_share"):
        MonitorConfig(route_share=1.0)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(st.integers(0, 2**32 - 1), st.sampled_from(list(range(8))),
       st.sampled_from(["energy_pct", "risk"]), st.floats(3.0, 40.0), st.integers(2, 8),
       st.booleans())
def test_a_change_on_one_leg_alarms_on_that_leg_and_no_other(seed: int, which: int, q: str,
                                                             size: float, at: int,
                                                             told: bool) -> None:
    """A random table; from episode ``at`` one entry's cost (a leg or an inspection, energy or
    risk) is ``size`` >= 3 calibration spreads higher, the rest unchanged: the leg's test
    alarms on that entry, rising, within thirty episodes (a 3-spread change adds 1.5 an
    episode beyond the tolerance of 1, a 4-spread one 4.5), and no leg's test alarms
    elsewhere; with robot_0's route told (``told``) as without."""
    rng = np.random.default_rng(seed)
    table = _random_table(rng)
    entries = sorted(k for k in (*table.legs, *table.dwell) if k[0] == "runner")
    key = entries[which % len(entries)]
    mon = Monitor(table, None, routes={"robot_0": ["p1", "p2"], "robot_1": []} if told else None)
    found = []
    for ep in range(at + 30):
        change = (key, q) if ep >= at else ()
        alarms = mon.observe_episode(ep, _leg_episode(table, rng, change, size))
        legs = [a for a in alarms if a.leg]
        assert all((a.leg, a.quantity, a.direction) == (entry_name(key), q, "above")
                   for a in legs), (ep, [a.describe() for a in legs])
        found += legs
        if found:
            break
    assert found and found[0].episode >= at
    assert found[0].flagged == [entry_name(key)]


@pytest.mark.parametrize("routes", [None, {"robot_0": ["p1", "p2"], "robot_1": []}])
def test_unchanged_noisy_legs_raise_no_alarm_over_a_fixed_seed_set(routes) -> None:
    """Ten random tables, 200 unchanged episodes each (a run of the stated rate's horizon):
    neither the robot's test nor any leg's, rising or falling, alarms; told robot_0's route
    (its legs' threshold then lower) neither."""
    for seed in range(10):
        rng = np.random.default_rng(1000 + seed)
        table = _random_table(rng)
        mon = Monitor(table, None, routes=routes)
        for ep in range(200):
            assert mon.observe_episode(ep, _leg_episode(table, rng)) == [], (seed, ep)
        assert 0 < mon.leg_largest < mon.leg_h


# -- the drive legs' tests (each robot's, the fleet's energy) -----------------------------


def _drive_episode(table, rng: np.random.Generator, shift: dict | None = None) -> dict:
    """Both robots drive LEG_ROUTE (robot_1 as a scutum) with residuals as the learners' runs
    have them (docs: the drive legs share most of their variance within an episode, the
    inspections hardly any): a drive leg's ``z = u + e`` (``u`` the robot's episode draw,
    variance 0.5, ``e`` its own, variance 0.1), an inspection's independent, variance 0.5; risk
    likewise with its own draw. ``shift``: robot -> how many spreads higher each of its drive
    legs' energy is (a floor, a motor)."""
    shift = shift or {}
    robots = {}
    for rid, rtype in table.robots:
        u = {q: float(rng.normal(0.0, 0.5 ** 0.5)) for q in ("energy_pct", "risk")}

        def cost(entry, q: str, leg: bool, rid=rid, u=u) -> float:
            mean = getattr(entry, f"{q}_mean") or getattr(entry, q)
            sd = getattr(entry, f"{q}_std")
            z = (u[q] + float(rng.normal(0.0, 0.1 ** 0.5)) if leg
                 else float(rng.normal(0.0, 0.5 ** 0.5)))
            return mean + sd * (z + (shift.get(rid, 0.0) if leg and q == "energy_pct" else 0.0))

        robots[rid] = {"type": rtype, "options": _route_options(table, rtype, cost)}
    return {"robots": robots}


def _first_energy_alarms(config: MonitorConfig, seed: int, shift: dict, at: int = 3,
                         episodes: int = 4, table=TABLE) -> tuple[int | None, list]:
    """The episode (counted from the change at ``at``) of the first energy alarm, and its
    alarms; ``None`` where none came within ``episodes`` of the change."""
    rng = np.random.default_rng(seed)
    mon = Monitor(table, None, config)
    for ep in range(at + episodes):
        alarms = [a for a in mon.observe_episode(ep, _drive_episode(
            table, rng, shift if ep >= at else None)) if a.quantity == "energy_pct"]
        if alarms:
            return ep - at, alarms
    return None, []


def test_the_drive_leg_threshold_follows_from_the_stated_rate() -> None:
    """h_g = ln(K_g E / alpha_g): K_g = 2 robots x 2 quantities + the fleet's energy."""
    import math

    mon = Monitor(TABLE, None)
    assert mon.group_stream_count() == 5
    assert mon.group_h == pytest.approx(math.log(5 * 200 / 0.01))
    solo = dataclasses.replace(TABLE, robots=TABLE.robots[:1])
    assert Monitor(solo, None).group_stream_count() == 2  # one robot: no fleet stream
    with pytest.raises(ValueError, match="group_shared"):
        MonitorConfig(group_shared=1.0)
    with pytest.raises(ValueError, match="group_alpha"):
        MonitorConfig(group_alpha=0.0)


def test_a_robots_drive_legs_rising_three_and_a_half_spreads_alarm_within_three_episodes() -> None:
    """A motor or a drift: one robot's drive legs' energy 3.5 spreads higher, its inspections
    unchanged. Pooled with them in the robot's test the rise averages under 2.9, and each
    leg's test gains 3 an episode: without the drive legs' test some seeds need four episodes
    or more; with it every seed alarms within three, on that robot only, its legs flagged."""
    legs = {entry_name(k) for k in TABLE.legs if k[0] == "runner"}
    for seed in range(20):
        when, alarms = _first_energy_alarms(MonitorConfig(), 2000 + seed, {"robot_0": 3.5},
                                            episodes=3)
        assert when is not None, seed
        assert {a.robot for a in alarms} == {"robot_0"}, seed
        assert not alarms[0].leg and alarms[0].flagged and set(alarms[0].flagged) <= legs, seed
    without = [_first_energy_alarms(MonitorConfig(group_tests=False), 2000 + seed,
                                    {"robot_0": 3.5}, episodes=3)[0] for seed in range(20)]
    assert None in without


@settings(max_examples=30, deadline=None, derandomize=True)
@given(st.integers(0, 2**32 - 1), st.floats(3.5, 30.0), st.integers(1, 6))
def test_a_rise_of_one_robots_drive_legs_alarms_on_that_robot(seed: int, size: float,
                                                              at: int) -> None:
    """Random tables and sizes: robot_0's drive legs' energy ``size`` spreads up from episode
    ``at``: an energy alarm within three episodes, none before, and of the robot's and
    drive legs' tests robot_0's alone (a leg's alarm may be shared to robot_1's same leg at
    ``share_alpha``, where that leg's residuals since the change point happen to be high)."""
    table = _random_table(np.random.default_rng(seed))
    when, alarms = _first_energy_alarms(MonitorConfig(), seed, {"robot_0": size}, at=at,
                                        episodes=3, table=table)
    assert when is not None and when >= 0
    assert {a.robot for a in alarms if not a.leg} == {"robot_0"}


def test_a_fleet_wide_rise_alarms_for_every_robot_in_one_episode() -> None:
    """A floor: every robot's drive legs 3.5 spreads higher. In every seed the drive legs'
    tests' first energy alarms name both robots, in one episode (one re-synthesis adapts
    both); the fleet's test adds both robots' evidence, so in half the seeds or more that is
    the episode of the change, which without the drive legs' tests no seed's is. The tail
    count (on by default) may alarm first, in the change's episode, on the robot whose drive
    legs passed its level more often, and on a table without mission spreads the other robot
    is then given the alarm only where its drive legs rose at ``share_alpha``: in 19 of these
    20 seeds they did (in seed 18 robot_1's draw of the episode was low, its legs 1.8 spreads
    up)."""
    floor = {"robot_0": 3.5, "robot_1": 3.5}
    at_once = both = 0
    for seed in range(20):
        when, alarms = _first_energy_alarms(MonitorConfig(tail_test=False), 3000 + seed, floor)
        assert when is not None, seed
        assert {a.robot for a in alarms} == {"robot_0", "robot_1"}, seed
        assert {a.episode for a in alarms} == {when + 3}, seed
        at_once += when == 0
        first, alarms = _first_energy_alarms(MonitorConfig(), 3000 + seed, floor)
        assert first is not None and first <= when, seed
        both += {a.robot for a in alarms} == {"robot_0", "robot_1"}
    assert at_once >= 10
    assert both >= 19
    assert all(_first_energy_alarms(MonitorConfig(group_tests=False, tail_test=False),
                                    3000 + seed, floor)[0] != 0 for seed in range(20))


def test_unchanged_drive_legs_sharing_their_draw_raise_no_alarm_over_a_fixed_seed_set() -> None:
    """Ten runs of 200 unchanged episodes whose drive legs share 0.83 of their variance within
    an episode (the learners' runs' figure on Map B): no test alarms, and the drive legs'
    statistics stay under h_g."""
    for seed in range(10):
        rng = np.random.default_rng(4000 + seed)
        mon = Monitor(TABLE, None)
        for ep in range(200):
            assert mon.observe_episode(ep, _drive_episode(TABLE, rng)) == [], (seed, ep)
        assert 0 < mon.group_largest < mon.group_h


@settings(max_examples=40, deadline=None, derandomize=True)
@given(st.integers(0, 2**32 - 1), st.floats(5.0, 100.0), st.floats(5.0, 100.0))
def test_one_residual_per_robot_however_large_raises_no_drive_leg_alarm(seed: int, a: float,
                                                                         b: float) -> None:
    """Each robot's first drive leg of an episode far over the table (traffic), the rest
    unchanged: one residual per robot is not the fleet's change, as one is not a robot's."""
    rng = np.random.default_rng(seed)
    episode = _drive_episode(TABLE, rng)
    for (rid, rtype), big in zip(TABLE.robots, (a, b), strict=True):
        o = episode["robots"][rid]["options"][0]
        leg = TABLE.legs[(rtype, o["origin"], o["target"])]
        extra = leg.energy_pct_std * big
        o["travel_energy_pct"] += extra
        o["energy_pct"] += extra
    mon = Monitor(TABLE, None)
    assert [a.describe() for a in mon.observe_episode(0, episode)
            if a.quantity == "energy_pct"] == []


def test_told_the_routes_a_large_change_on_a_leg_met_once_an_episode_alarms_at_its_second() -> None:
    """A table about as large as Map B's (976 leg streams: h_leg 15.2) and a leg met once an
    episode 20 spreads up: each meeting adds at most 7.5 (the clip), so over every entry alike
    it takes three meetings; told that robot_0's route is p1 and p2 (32 streams: h_leg 11.9),
    two."""
    rng = np.random.default_rng(7)
    table = _random_table(rng)
    more = [f"x{i}" for i in range(38)]  # points no robot is sent to: each a leg there and back
    dwell = {(t, x): dataclasses.replace(table.dwell[(t, "p1")], point=x)
             for t in ("runner", "scutum") for x in more}
    legs = {(t, a, b): dataclasses.replace(table.legs[(t, DEPOT, "p1")], origin=a, target=b)
            for t in ("runner", "scutum") for x in more for a, b in ((DEPOT, x), (x, DEPOT))}
    big = dataclasses.replace(table, points=(*table.points, *more),
                              legs={**table.legs, **legs}, dwell={**table.dwell, **dwell})
    key = ("runner", DEPOT, "p1")  # once in LEG_ROUTE
    found = {}
    for routes in (None, {"robot_0": ["p1", "p2"], "robot_1": []}):
        mon = Monitor(big, None, routes=routes)
        assert mon.leg_stream_count() == 976
        for ep in range(6):
            legs = [a for a in mon.observe_episode(ep, _leg_episode(
                table, rng, (key, "energy_pct") if ep >= 2 else (), 20.0)) if a.leg]
            if legs:
                found[routes is None] = (ep - 2, [a.leg for a in legs])
                break
    assert found == {True: (2, ["runner:depot->p1"]), False: (1, ["runner:depot->p1"])}


# -- the drive legs' energy with the calibration's mission spreads --------------------------

#: The calibration's mission spread of both types in these tests: a robot's energy over a
#: mission varies by 4 % of the table's means (Map B's held-out missions: 3.9 % for the
#: Runners, 5.5 % for the Scutum).
SPREADS = {"runner": 0.04, "scutum": 0.04}


def _mission_episode(table, rng: np.random.Generator, shift: dict | None = None,
                     spread: float = 0.04) -> dict:
    """Both robots drive LEG_ROUTE, as the plant draws a mission: each robot's drive legs'
    energy is ``mean (1 + u)`` with ``u`` its mission draw (spread ``spread``), plus each
    option's own noise, so that a leg's spread is the table's; its inspections and risk
    independent of it. ``shift``: robot -> how many of their spreads its drive legs' energy is
    higher (a motor, a floor)."""
    shift = shift or {}
    robots = {}
    for rid, rtype in table.robots:
        u = float(rng.normal(0.0, spread))

        def cost(entry, q: str, leg: bool, rid=rid, u=u) -> float:
            mean, sd = getattr(entry, f"{q}_mean") or getattr(entry, q), getattr(entry, f"{q}_std")
            if not (leg and q == "energy_pct"):
                return mean + sd * float(rng.normal())
            own = max(0.0, sd * sd - (spread * mean) ** 2) ** 0.5
            return mean * (1 + u) + own * float(rng.normal()) + sd * shift.get(rid, 0.0)

        robots[rid] = {"type": rtype, "options": _route_options(table, rtype, cost)}
    return {"robots": robots}


def _mission_alarms(table, seed: int, shift: dict, at: int = 3, episodes: int = 4,
                    spreads: dict | None = SPREADS) -> tuple[int | None, int | None, list]:
    """The episode (from the change at ``at``) of the first energy alarm, robot_0's drive legs
    driven from the change to it (its option included), and its alarms."""
    rng = np.random.default_rng(seed)
    mon = Monitor(table, None, mission_spreads=spreads)
    driven = 0
    for ep in range(at + episodes):
        episode = _mission_episode(table, rng, shift if ep >= at else None)
        alarms = [a for a in mon.observe_episode(ep, episode) if a.quantity == "energy_pct"]
        if alarms:
            first = min(a.option for a in alarms)
            start = mon.option - sum(len(r["options"]) for r in episode["robots"].values())
            # The team's options in the order the monitor took them (both robots' start at
            # the same times: robot_0 first), up to the first alarm's.
            order = sorted(((o["start_time_s"] + o["duration_s"], rid) for rid, r in
                            episode["robots"].items() for o in r["options"]))
            driven += sum(rid == "robot_0" for _, rid in order[:first - start])
            return ep - at, driven if ep >= at else None, alarms
        if ep >= at:
            driven += len(LEG_ROUTE)
    return None, None, []


def test_the_drive_legs_variance_comes_from_the_mission_spread_and_each_legs_loading() -> None:
    """``V = (sum a / n)^2 + sum (v - a^2) / n^2`` with ``a = s m / sd`` (at most ``sqrt v``):
    TABLE's spreads are 10 % of the means, so a 4 % mission spread loads every leg 0.4; risk,
    and a monitor not given the spreads, keep ``v (rho_g + (1 - rho_g) / n)``."""
    mon = Monitor(TABLE, None, mission_spreads=SPREADS)
    key = ("runner", DEPOT, "p1")
    a = mon._loading("robot_0", "energy_pct", key, TABLE.legs[key].energy_pct)
    assert a == pytest.approx(0.4)
    assert mon._group_variance("robot_0", "energy_pct", 4, 4 * a, 4 * (1 - a * a)) == \
        pytest.approx(a * a + (1 - a * a) / 4)
    assert mon._loading("robot_0", "risk", key, TABLE.legs[key].risk) is None
    assert mon._group_variance("robot_0", "risk", 4, 0.0, 0.0) == pytest.approx(0.9 + 0.1 / 4)
    plain = Monitor(TABLE, None)
    assert plain._loading("robot_0", "energy_pct", key, 1.0) is None
    off = Monitor(TABLE, None, MonitorConfig(mission_loadings=False), mission_spreads=SPREADS)
    assert off._loading("robot_0", "energy_pct", key, 1.0) is None
    # A loading is capped where the spread says a leg shares more than its variance.
    wide = Monitor(TABLE, None, mission_spreads={"runner": 0.5})
    assert wide._loading("robot_0", "energy_pct", key, TABLE.legs[key].energy_pct) == 1.0


def test_mission_spreads_are_read_from_the_calibration_report() -> None:
    from amarl_sim.runtime.monitor import mission_spreads

    report = {"mission_factors": {"energy": {
        "runner": {"rho": 1.13, "bound": {"n": 100, "mean": 1.016, "std": 0.0392}},
        "scutum": {"rho": 1.09, "bound": {"n": 97, "mean": 0.996, "std": 0.0555}}}}}
    assert mission_spreads(report) == {"runner": 0.0392, "scutum": 0.0555}
    assert mission_spreads({}) is None and mission_spreads(None) is None


@settings(max_examples=40, deadline=None, derandomize=True)
@given(st.integers(0, 2**32 - 1), st.floats(3.0, 30.0), st.integers(1, 6))
def test_a_three_spread_rise_of_one_robots_drive_legs_alarms_within_two_episodes(
        seed: int, size: float, at: int) -> None:
    """Random tables (spreads 5 to 30 % of the means, so each leg loads 0.13 to 0.8 on a 4 %
    mission spread) and sizes of 3 spreads or more: from episode ``at`` robot_0's drive legs'
    energy is ``size`` spreads higher (a motor). Its first energy alarm comes within the
    change's first two episodes (16 of its drive legs; under ``group_shared`` a 3-spread rise
    needs three episodes or more), none before, raised by robot_0."""
    table = _random_table(np.random.default_rng(seed))
    when, driven, alarms = _mission_alarms(table, seed, {"robot_0": size}, at=at, episodes=2)
    assert when is not None and when >= 0
    assert driven <= 2 * len(LEG_ROUTE)
    assert {a.robot for a in alarms if not a.shared_from} == {"robot_0"}


def test_a_rise_of_one_robots_drive_legs_by_three_spreads_is_found_in_ten_of_its_options() -> None:
    """TABLE (loadings 0.4), robot_0's drive legs' energy 3 spreads higher: median over 20
    seeds of robot_0's options from the change to the alarm within 10 (the target: 4 here),
    and in no seed more than with ``group_shared`` bounding the draw (median 11 there); the
    alarm is robot_0's, and robot_1, unchanged, is given it in no seed."""
    found, bounded = [], []
    for seed in range(20):
        when, driven, alarms = _mission_alarms(TABLE, 5000 + seed, {"robot_0": 3.0})
        assert when is not None, seed
        assert {a.robot for a in alarms} == {"robot_0"}, seed
        found.append(driven)
        when, driven, _ = _mission_alarms(TABLE, 5000 + seed, {"robot_0": 3.0}, spreads=None)
        bounded.append(driven if when is not None else 99)
    assert sorted(found)[9] <= 10, found
    assert all(f <= b for f, b in zip(found, bounded, strict=True)), (found, bounded)
    assert sorted(bounded)[9] > sorted(found)[9] + 4, bounded


#: Three robots, as Map B's fleet: two Runners and a Scutum.
TABLE3 = dataclasses.replace(TABLE, robots=(("robot_0", "runner"), ("robot_1", "scutum"),
                                            ("robot_2", "runner")))


def test_a_fleet_wide_rise_adapts_every_robot_at_the_first_alarm_even_one_it_barely_moved() -> None:
    """A floor that raises robot_0's and robot_1's drive legs 3.5 spreads and robot_2's 1.5
    (its draw of the mission low): robot_2's rise alone is not told from its draw at
    ``share_alpha`` in one episode, but the change shows in two robots, so it is the fleet's
    and the first energy alarms name all three in one episode in every seed; a change of
    robot_0's alone stays robot_0's in every seed."""
    floor = {"robot_0": 3.5, "robot_1": 3.5, "robot_2": 1.5}
    for seed in range(20):
        when, _, alarms = _mission_alarms(TABLE3, 6000 + seed, floor)
        assert when is not None, seed
        assert {a.robot for a in alarms} == {"robot_0", "robot_1", "robot_2"}, (seed, [
            a.describe() for a in alarms])
        assert len({a.episode for a in alarms}) == 1, seed
        when, _, alarms = _mission_alarms(TABLE3, 6000 + seed, {"robot_0": 3.5})
        assert when is not None and {a.robot for a in alarms} == {"robot_0"}, seed


def test_unchanged_missions_with_the_mission_spread_raise_no_alarm_over_a_fixed_seed_set() -> None:
    """Ten runs of 200 unchanged episodes drawn with the calibration's mission spread, on
    random tables (loadings 0.13 to 0.8): no test alarms, and the drive legs' statistics stay
    under h_g."""
    for seed in range(10):
        rng = np.random.default_rng(7000 + seed)
        table = _random_table(rng)
        mon = Monitor(table, None, mission_spreads=SPREADS)
        for ep in range(200):
            assert mon.observe_episode(ep, _mission_episode(table, rng)) == [], (seed, ep)
        assert 0 < mon.group_largest < mon.group_h


def test_a_fleet_wide_rise_adapts_a_robot_that_had_not_yet_driven_when_the_fleet_alarmed() -> None:
    """Map B's floor in seed 0 of the live benchmark: the fleet's drive-leg test alarmed at
    the change's fifth option, before the Scutum had ended an option of that episode, so the
    Scutum was no member of the fleet's stream then and was not asked whether its drive legs
    rose; the robot that raised it alarmed again on its own stream in the same episode (the
    streams the fleet's alarm should have quieted were not), when the change had already been
    given to the second Runner, and the Scutum, asked alone, was not told from its draw. Here
    robot_0's and robot_1's drive legs rise 2.5 spreads and robot_2's 1.0, and robot_2 starts
    its route 60 s after the others (in 6 of these 20 seeds the fleet's test alarmed first and
    robot_2 was left out): a fleet's alarm asks every robot that drove since its change point,
    and a change already shown in another robot is the fleet's, so all three are adapted in
    the same re-synthesis in every seed, and no robot alarms twice in the episode."""
    floor = {"robot_0": 2.5, "robot_1": 2.5, "robot_2": 1.0}
    for seed in range(20):
        rng = np.random.default_rng(8000 + seed)
        mon = Monitor(TABLE3, None, mission_spreads=SPREADS)
        first = None
        for ep in range(7):
            episode = _mission_episode(TABLE3, rng, floor if ep >= 3 else None)
            for o in episode["robots"]["robot_2"]["options"]:
                o["start_time_s"] += 60.0
            alarms = [a for a in mon.observe_episode(ep, episode) if a.quantity == "energy_pct"]
            if alarms:
                first = (ep, alarms)
                break
        assert first is not None and first[0] >= 3, seed
        assert {a.robot for a in first[1]} == {"robot_0", "robot_1", "robot_2"}, (seed, [
            a.describe() for a in first[1]])
        assert len([a.robot for a in first[1]]) == 3, seed  # one alarm per robot

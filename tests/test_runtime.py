"""Runtime assurance: scenarios, the monitor's sequential test, adaptation and re-synthesis.

Pure tests on hand-made tables and synthetic options first; then short noisy Map C runs.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from test_synthesis import COSTS, make_table

from amarl_sim.abstraction import DEPOT
from amarl_sim.models.radiation import Source
from amarl_sim.runtime.adapt import NO_SAFE_ALLOCATION, adapt_table, resynthesise
from amarl_sim.runtime.monitor import MONITOR_FIELDS, Alarm, Monitor, MonitorConfig
from amarl_sim.runtime.scenarios import SCENARIOS, ScenarioKind, parse_scenario, scenarios_table
from amarl_sim.util.errors import ConfigError
from amarl_sim.world import load_world, world_summary

ROBOTS = (("robot_0", "runner"), ("robot_1", "scutum"))


@pytest.fixture(scope="module")
def world_c():
    from amarl_sim import assets

    return load_world(assets.world_path("C"), check_reachability=False)


FLEET_C = SimpleNamespace(robot_ids=("robot_0", "robot_1"))


# -- scenarios ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("source-x2:valve_west@5", "source"),
        ("source-x1:valve_north@5", "name"),
        ("source-xx:valve_north@5", "name"),
        ("robot-lost:robot_7@5", "robot"),
        ("battery:robot_9=80@5", "robot"),
        ("battery:robot_0@5", "battery"),
        ("battery:robot_0=0@5", "battery.pct"),
        ("battery:robot_0=abc@5", "battery.pct"),
        ("leak:1,2@5", "leak"),
        ("leak:100,2,5@5", "leak.at"),
        ("leak:5,5,-1@5", "leak.strength"),
        ("leak:5,5,nan@5", "leak.strength"),
        ("door-blocked:19,1@5", "door-blocked"),
        ("source-x2:valve_north@50", "episode"),
        ("source-x2:valve_north@-1", "episode"),
        ("source-x2:valve_north@soon", "episode"),
        ("source-x2:valve_north", "syntax"),
        ("flood:valve_north@5", "name"),
        ("door-blocked:3@5", "door-blocked"),
        ("door-blocked:3,x@5", "door-blocked.y"),
        ("source-x0:valve_north@5", "name"),
        ("source-x-2:valve_north@5", "name"),
        ("source-moved:valve_north@5", "source-moved"),
        ("source-moved:valve_west=1,0@5", "source"),
        ("source-moved:valve_north=1@5", "source-moved"),
        ("source-moved:valve_north=1,y@5", "source-moved.dy"),
        ("source-moved:valve_north=100,0@5", "source-moved.at"),
        ("floor:0@5", "floor.factor"),
        ("floor:fast@5", "floor.factor"),
        ("wheel-wear:robot_0@5", "wheel-wear"),
        ("wheel-wear:robot_5=1.5@5", "robot"),
        ("wheel-wear:robot_0=-1@5", "wheel-wear.factor"),
        ("motor-loss:robot_0=0@5", "motor-loss.pct"),
        ("motor-loss:robot_0=120@5", "motor-loss.pct"),
        ("motor-loss:robot_0@5", "motor-loss"),
        ("drift:robot_0=0.2@5", "drift"),
        ("drift:robot_0=3,0@5", "drift"),
        ("drift:robot_0=0.1,inf@5", "drift.dy"),
        ("drift:robot_3=0.1,0@5", "robot"),
    ],
)
def test_scenario_errors_name_the_field(world_c, text: str, field: str) -> None:
    with pytest.raises(ConfigError) as exc:
        parse_scenario(text, world_c, FLEET_C, episodes=20)
    assert exc.value.field == field and exc.value.source == "--scenario"
    assert exc.value.fix  # every error says what would fix it


def test_scenarios_parse_and_change_the_live_mission(world_c) -> None:
    src = world_c.sources
    meters = {
        rid: SimpleNamespace(sources=src, start=lambda x, y: None) for rid in FLEET_C.robot_ids
    }
    robots = {rid: SimpleNamespace(dose=meters[rid], last_xy=(0.0, 0.0),
                                   battery=SimpleNamespace(capacity_j=100.0))
              for rid in FLEET_C.robot_ids}
    ms = SimpleNamespace(sources=src, robots=robots, broken=set())
    s = parse_scenario("source-x2:valve_north@5", world_c, FLEET_C, episodes=20)
    assert (s.kind, s.episode, s.source) == (ScenarioKind.SOURCE_X2, 5, "valve_north")
    assert not s.active(4) and s.active(5) and s.active(19)
    s.apply(ms)
    strength = {x.name: x.strength_gy_per_h_at_1m for x in ms.sources}
    assert strength == {"valve_north": 300.0, "valve_south": 150.0}
    assert all(r.dose.sources is ms.sources for r in robots.values())
    x4 = parse_scenario("source-x4:valve_south@5", world_c, FLEET_C, episodes=20)
    x4.apply(ms)
    assert {x.name: x.strength_gy_per_h_at_1m for x in ms.sources}["valve_south"] == 600.0
    # Its record says the factor it applied (runtime.json), not the doubling of source-x2.
    assert x4.describe()["factor"] == 4.0 and "grows 4 times" in x4.describe()["changes"]
    assert "factor" not in s.describe() and "doubles" in s.describe()["changes"]
    parse_scenario("leak:10,6,50@0", world_c, FLEET_C, 20).apply(ms)
    assert ms.sources[-1] == Source("leak", (10.0, 6.0), 50.0, 0.5)
    parse_scenario("battery:robot_1=80@3", world_c, FLEET_C, 20).apply(ms)
    assert robots["robot_1"].battery.capacity_j == pytest.approx(80.0)
    assert robots["robot_0"].battery.capacity_j == 100.0
    parse_scenario("robot-lost:robot_0@3", world_c, FLEET_C, 20).apply(ms)
    assert ms.broken == {"robot_0"}
    table = scenarios_table()
    for spec in SCENARIOS.values():
        assert spec.syntax in table and spec.changes in table


def test_the_families_beside_today_s_scenarios_change_the_live_mission(world_c) -> None:
    """A source moved, weaker, the floor, one robot's wheels, its motors, its localisation."""
    from amarl_sim.fleet import Fleet

    src = world_c.sources
    rolling: dict[str, float] = {}
    loc = SimpleNamespace(active=False)
    robots = {rid: SimpleNamespace(dose=SimpleNamespace(sources=src, start=lambda x, y: None),
                                   last_xy=(0.0, 0.0), localisation=loc)
              for rid in FLEET_C.robot_ids}
    runner = dataclasses.make_dataclass("Type", [("motor_efficiency", float)], frozen=True)(0.8)
    fleet = Fleet((runner, runner), "fleet.json")
    ms = SimpleNamespace(
        sources=src, robots=robots, fleet=fleet,
        sim=SimpleNamespace(scale_rolling_resistance=rolling.__setitem__),
        draw=SimpleNamespace(rolling_factors={"robot_0": 1.1, "robot_1": 0.9}),
    )
    north = next(x for x in src if x.name == "valve_north")
    moved = parse_scenario("source-moved:valve_north=1.5,-0.5@5", world_c, FLEET_C, 20)
    assert moved.describe()["offset_m"] == [1.5, -0.5]
    moved.apply(ms)
    now = next(x for x in ms.sources if x.name == "valve_north")
    assert now.at == pytest.approx((north.at[0] + 1.5, north.at[1] - 0.5))
    assert now.strength_gy_per_h_at_1m == north.strength_gy_per_h_at_1m
    assert all(r.dose.sources is ms.sources for r in robots.values())
    half = parse_scenario("source-x0.5:valve_south@5", world_c, FLEET_C, 20)
    half.apply(ms)
    assert {x.name: x.strength_gy_per_h_at_1m for x in ms.sources}["valve_south"] == 75.0
    assert "falls to 0.5 times" in half.describe()["changes"]
    parse_scenario("source-x1.5:valve_south@5", world_c, FLEET_C, 20)  # any factor but 1
    floor = parse_scenario("floor:1.5@5", world_c, FLEET_C, 20)
    floor.apply(ms)  # every robot, on top of its mission's draw
    assert rolling == pytest.approx({"robot_0": 1.65, "robot_1": 1.35})
    assert floor.describe()["factor"] == 1.5
    rolling.clear()
    parse_scenario("wheel-wear:robot_1=2@5", world_c, FLEET_C, 20).apply(ms)
    assert rolling == pytest.approx({"robot_1": 1.8})
    parse_scenario("motor-loss:robot_1=75@5", world_c, FLEET_C, 20).apply(ms)
    assert [t.motor_efficiency for t in ms.fleet.types] == pytest.approx([0.8, 0.6])
    assert fleet.types[1].motor_efficiency == 0.8  # the run's fleet is left as it was
    drift = parse_scenario("drift:robot_0=0.3,-0.1@5", world_c, FLEET_C, 20)
    drift.apply(ms)
    assert robots["robot_0"].localisation.active and robots["robot_1"].localisation is loc
    assert robots["robot_0"].localisation.seen(1.0, 2.0, 0.5) == pytest.approx((1.3, 1.9, 0.5))
    for text in ("floor:1.5@5", "wheel-wear:robot_1=2@5", "motor-loss:robot_1=75@5",
                 "drift:robot_0=0.3,-0.1@5", "source-moved:valve_north=1.5,-0.5@5"):
        spec = SCENARIOS[text.partition(":")[0]]
        assert spec.syntax.partition(":")[0] == text.partition(":")[0]
        assert spec.syntax in scenarios_table()


# -- the monitor on synthetic options -------------------------------------------------------


def _table(**changes):
    """The golden table with spreads of 10 % and 59 samples per entry."""
    t = make_table(COSTS, robots=ROBOTS, max_risk=0.2)
    legs = {k: dataclasses.replace(v, energy_pct_std=0.1 * v.energy_pct, risk_std=0.1 * v.risk,
                                   n=59, success_prob=1.0)
            for k, v in t.legs.items()}
    dwell = {k: dataclasses.replace(v, energy_pct_std=0.1 * v.energy_pct, risk_std=0.1 * v.risk,
                                    n=59)
             for k, v in t.dwell.items()}
    return dataclasses.replace(t, legs=legs, dwell=dwell, **changes)


ROUTE = [(DEPOT, "p1"), ("p1", "p2"), ("p2", "p1"), ("p1", "p2"), ("p2", "p1"), ("p1", "p2"),
         ("p2", DEPOT)]


def _episode(table, rng, risk_factor: float = 1.0, fail: set[int] = frozenset(),
             why: str = "stalled", shared: float | None = None) -> dict:
    """One episode of synthetic options: each robot drives ROUTE, costs noisy about the
    table's values (a mission factor shared by its options, as in the plant); the options in
    ``fail`` fail for the reason ``why``. ``shared``: the mission factor of every leg's and
    inspection's costs, fixed (a given mission draw) rather than drawn for the legs alone."""
    robots = {}
    for rid, rtype in table.robots:
        t, options = 0.0, []
        mission = 1.0 + 0.05 * float(np.clip(rng.standard_normal(), -3, 3))
        mission, at_points = (mission, 1.0) if shared is None else (shared, shared)
        for i, (o, d) in enumerate(ROUTE):
            leg = table.legs[(rtype, o, d)]
            dw = table.dwell.get((rtype, d))
            e = leg.energy_pct * mission * (1 + 0.08 * rng.standard_normal())
            r = leg.risk * risk_factor * mission * (1 + 0.08 * rng.standard_normal())
            de = dw.energy_pct * at_points * (1 + 0.08 * rng.standard_normal()) if dw else 0.0
            dr = dw.risk * risk_factor * at_points * (1 + 0.08 * rng.standard_normal()) if dw else 0.0
            options.append({"origin": o, "target": d, "success": i not in fail,
                            "reason": why if i in fail else "done",
                            "energy_pct": e + de, "risk": r + dr, "duration_s": 14.0,
                            "start_time_s": t, "travel_energy_pct": e, "travel_risk": r,
                            "travel_s": 10.0})
            t += 14.0
            if i in fail:
                break
        robots[rid] = {"type": rtype, "options": options}
    return {"robots": robots}


def test_unchanged_noisy_options_raise_no_alarm() -> None:
    table = _table()
    for seed in range(5):  # a fixed seed set, 100 episodes x 2 robots x 7 options each
        rng = np.random.default_rng(seed)
        mon = Monitor(table, None)
        for ep in range(100):
            assert mon.observe_episode(ep, _episode(table, rng)) == [], (seed, ep)


def test_a_strong_mission_is_one_draw_not_a_change_but_a_lasting_shift_is() -> None:
    """An episode whose every cost is 25 % over the table's mean (2.5 of its 10 % spreads: a
    strong source in one mission) is one draw of what all its options share: 13 energy
    residuals averaging 2.7 are no alarm (a CUSUM of independent residuals, k = 1.5 and
    h = 10, adds 13 x 1.2 and raises one). The same shift kept for a second episode, a second
    draw as strong, is a changed plant: the evidence carried from the first raises the alarm
    (risk, whose small entries' spreads are floored, moves less)."""
    table = _table()
    rng = np.random.default_rng(3)
    mon = Monitor(table, None)
    for ep in range(5):
        assert mon.observe_episode(ep, _episode(table, rng)) == []
    assert mon.observe_episode(5, _episode(table, rng, shared=1.25)) == []
    strongest = max(s.statistic for (_, q), s in mon.streams.items() if q != "success")
    assert 0 < strongest < mon.cfg.h
    for ep in range(6, 12):  # unchanged again: the strong mission's evidence wears off
        assert mon.observe_episode(ep, _episode(table, rng)) == []
    start = mon.option + 1
    assert mon.observe_episode(12, _episode(table, rng, shared=1.25)) == []
    alarms = mon.observe_episode(13, _episode(table, rng, shared=1.25))
    assert {(a.robot, a.quantity) for a in alarms} == {("robot_0", "energy_pct"),
                                                       ("robot_1", "energy_pct")}
    # The change point: each robot's first option of episode 12 (the two robots' come first).
    assert {a.since_option for a in alarms} == {start, start + 1}
    with pytest.raises(ValueError, match="shared"):
        MonitorConfig(shared=1.0)


def test_the_shared_share_is_measured_from_residuals_and_held_out_missions() -> None:
    from amarl_sim.abstraction.residuals import episode_residuals, holdout_reports, shared_share

    rng = np.random.default_rng(0)
    eps = [rng.normal(rng.normal(0, 0.3**0.5), 0.7**0.5, size=13) for _ in range(3000)]
    st = shared_share(eps)
    assert st["n"] == 3000 and st["per_episode"] == 13
    assert st["shared"] == pytest.approx(0.3, abs=0.03)
    assert shared_share([rng.normal(size=13) for _ in range(3000)])["shared"] < 0.03
    # A held-out mission's record (team.py): origin, target, ok, travel energy and risk, the
    # inspection's energy and risk. Costs 20 % over the means, their spreads 10 %: z = 2 on each
    # part (the golden inspection has no risk: its residual is 0).
    table = _table()
    leg, dw = table.legs[("runner", DEPOT, "p1")], table.dwell[("runner", "p1")]
    back = table.legs[("runner", "p1", DEPOT)]
    mission = {"seed": 1, "robots": {
        "robot_0": {"type": "runner", "ok": True, "energy_pct": 0.0, "risk": 0.0, "options": [
            [DEPOT, "p1", 1, 1.2 * leg.energy_pct, 1.2 * leg.risk, 1.2 * dw.energy_pct,
             1.2 * dw.risk],
            ["p1", DEPOT, 1, 1.2 * back.energy_pct, 1.2 * back.risk, 0.0, 0.0]]},
        "robot_1": {"type": "scutum", "ok": False, "energy_pct": 0.0, "risk": 0.0,
                    "options": []}}}
    res = episode_residuals(table, holdout_reports([mission]))
    assert set(res) == {("robot_0", "energy_pct"), ("robot_0", "risk")}  # a failed robot: none
    assert res[("robot_0", "energy_pct")] == [pytest.approx([2.0, 2.0, 2.0])]
    assert res[("robot_0", "risk")] == [pytest.approx([2.0, 0.0, 2.0])]


def test_the_test_s_shared_share_is_checked_against_the_held_out_missions(tmp_path: Path,
                                                                         capsys) -> None:
    from amarl_sim.runtime.assurance import RuntimeAssurance
    from amarl_sim.runtime.monitor import assumption_check

    low = {"robot_0": {"energy_pct": {"n": 90, "shared": 0.12}, "risk": {"n": 90, "shared": 0.2}},
           "robot_1": {"risk": {"n": 2, "shared": None}}}
    ok = assumption_check(low)
    assert ok["holds"] is True and ok["held_out_largest"] == 0.2 and ok["robot"] == "robot_0"
    high = {**low, "robot_1": {"risk": {"n": 95, "shared": 0.41}}}
    bad = assumption_check(high)
    assert bad["holds"] is False and (bad["robot"], bad["quantity"]) == ("robot_1", "risk")
    assert "false alarms" in bad["note"]
    assert assumption_check(high, MonitorConfig(shared=0.45))["holds"] is True
    assert assumption_check(None)["holds"] is None
    # A monitored run says so at its start, and records it in runtime.json.
    env = SimpleNamespace(plant_changes=[], shield=None)
    runtime = RuntimeAssurance(env, tmp_path, None, True, _table(), {"robots": []},
                               residual_shares=high)
    assert "monitor: held-out missions: at most 0.41" in capsys.readouterr().err
    assert runtime.summary(0)["monitor_assumption"]["holds"] is False
    RuntimeAssurance(env, tmp_path, None, True, _table(), {"robots": []}, residual_shares=low)
    assert capsys.readouterr().err == ""


def test_a_doubled_risk_alarms_within_a_few_options_and_flags_the_legs(tmp_path: Path) -> None:
    table = _table()
    rng = np.random.default_rng(0)
    mon = Monitor(table, None, out=tmp_path / "monitor.csv")
    for ep in range(10):
        assert not mon.observe_episode(ep, _episode(table, rng))
    change = mon.option
    alarms = mon.observe_episode(10, _episode(table, rng, risk_factor=2.0))
    mon.close()
    assert {a.quantity for a in alarms} == {"risk"}
    first = min(a.option for a in alarms)
    assert first - change <= 10  # the 14 options of the episode, both robots interleaved
    flagged = {f for a in alarms for f in a.flagged}
    assert "runner:@p2" in flagged or "scutum:@p2" in flagged
    with (tmp_path / "monitor.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert set(rows[0]) == set(MONITOR_FIELDS)
    assert sum(r["verdict"] == "alarm" for r in rows) == len(alarms)
    assert all(r["threshold"] for r in rows if r["verdict"] == "alarm")


def test_a_leg_that_never_failed_alarms_at_its_first_failure_one_that_stalls_at_the_second() -> None:
    table = _table()
    rng = np.random.default_rng(1)
    for ep in range(3):
        assert Monitor(table, None).observe_episode(ep, _episode(table, rng)) == []
    alarms = Monitor(table, None).observe_episode(0, _episode(table, rng, fail={2}))
    assert [(a.robot, a.quantity) for a in alarms] == [("robot_0", "success"),
                                                       ("robot_1", "success")]
    # Legs the calibration saw stall in 1 of 60 drives: one failure is noise, two are not.
    stalls = dataclasses.replace(table, legs={k: dataclasses.replace(v, success_prob=59 / 60)
                                              for k, v in table.legs.items()})
    mon = Monitor(stalls, None)
    assert mon.observe_episode(0, _episode(stalls, rng, fail={2})) == []
    for ep in range(1, 6):
        assert mon.observe_episode(ep, _episode(stalls, rng)) == []
    assert mon.observe_episode(6, _episode(stalls, rng, fail={0})) == []  # the first decayed
    alarms = mon.observe_episode(7, _episode(stalls, rng, fail={0}))
    assert [(a.robot, a.quantity) for a in alarms] == [("robot_0", "success"),
                                                       ("robot_1", "success")]


@pytest.mark.parametrize("why", ["battery empty", "damaged by radiation"])
def test_a_robot_lost_to_its_battery_or_dose_alarms_at_that_option(tmp_path: Path, why: str
                                                                   ) -> None:
    # The stalled-leg test above needs a leg the calibration never saw fail; a loss does not.
    table = dataclasses.replace(_table(), legs={k: dataclasses.replace(v, success_prob=0.5)
                                                for k, v in _table().legs.items()})
    rng = np.random.default_rng(1)
    mon = Monitor(table, None, out=tmp_path / "monitor.csv")
    for ep in range(3):
        assert mon.observe_episode(ep, _episode(table, rng)) == []
    alarms = mon.observe_episode(3, _episode(table, rng, fail={2}, why=why))
    assert [(a.robot, a.quantity, a.lost) for a in alarms] == [
        ("robot_0", "success", why), ("robot_1", "success", why)]
    first = alarms[0]
    assert first.flagged == ["p2->p1"] and first.since_option == first.option
    assert first.describe()["lost"] == why
    mon.close()
    rows = [r for r in csv.DictReader((tmp_path / "monitor.csv").open()) if r["verdict"] == "lost"]
    assert [(r["episode"], r["robot"], r["leg"]) for r in rows] == [("3", "robot_0", "p2->p1"),
                                                                  ("3", "robot_1", "p2->p1")]
    # A lost robot is taken out, and the adaptation says why.
    change = adapt_table(table, alarms[:1])
    assert change.removed_robots == ("robot_0",)
    assert f"robot_0: {why} on p2->p1: taken out" in change.reason


def test_a_reason_that_is_neither_the_leg_s_nor_the_robot_s_is_no_evidence() -> None:
    table = _table()
    rng = np.random.default_rng(1)
    mon = Monitor(table, None)
    for ep in range(6):  # what one stall alarms on, an unexplained end every episode does not
        assert mon.observe_episode(ep, _episode(table, rng, fail={0}, why="stopped")) == []
    alarms = mon.observe_episode(6, _episode(table, rng, fail={0}, why="option time limit"))
    assert {a.quantity for a in alarms} == {"success"}


# -- adaptation and re-synthesis -----------------------------------------------------------

SCUTUM = ["scutum:depot->p1", "scutum:p1->depot", "scutum:@p1", "scutum:p1->p2", "scutum:p2->p1",
          "scutum:depot->p2", "scutum:p2->depot", "scutum:@p2"]


def test_a_risk_alarm_re_derives_the_flagged_legs_and_changes_the_allocation() -> None:
    from amarl_sim.synthesis import synthesise

    table = _table()
    before = synthesise(table, battery_resolution_pct=0.1).allocation
    assert {r.robot_id: r.points for r in before.robots} == {"robot_0": (), "robot_1": ("p1", "p2")}
    alarm = Alarm(3, 40, "robot_1", "risk", 30, {n: [4.0, 5.0] for n in SCUTUM}, SCUTUM)
    change = adapt_table(table, [alarm, alarm])  # two alarms on one entry: scaled once
    leg = change.table.legs[("scutum", DEPOT, "p2")]
    assert leg.risk == pytest.approx(5.0 * table.legs[("scutum", DEPOT, "p2")].risk)
    assert leg.risk_std == pytest.approx(5.0 * table.legs[("scutum", DEPOT, "p2")].risk_std)
    assert change.table.legs[("runner", DEPOT, "p2")] == table.legs[("runner", DEPOT, "p2")]
    res = resynthesise(table, [alarm])
    assert res.feasible and res.seconds > 0
    assert {r.robot_id: r.points for r in res.allocation.robots} == {"robot_0": ("p1", "p2"),
                                                                     "robot_1": ()}
    assert res.allocation.completed_team_risk <= table.max_risk


def test_a_re_synthesis_is_made_by_the_runs_encoding() -> None:
    """A run synthesised compositionally re-synthesises compositionally: the same routes and
    verified risk as the allocation encoding on the adapted table, its provenance saying so."""
    table = _table()
    alarm = Alarm(3, 40, "robot_1", "risk", 30, {n: [4.0, 5.0] for n in SCUTUM}, SCUTUM)
    mono = resynthesise(table, [alarm]).allocation
    comp = resynthesise(table, [alarm], encoding="compositional").allocation
    assert comp.provenance.encoding == "compositional" != mono.provenance.encoding
    assert {r.robot_id: r.points for r in comp.robots} == {r.robot_id: r.points
                                                           for r in mono.robots}
    assert comp.completed_team_risk == pytest.approx(mono.completed_team_risk, rel=1e-9)


def test_an_energy_alarm_gives_the_robot_a_type_of_its_own() -> None:
    table = _table(robots=(("robot_0", "runner"), ("robot_1", "scutum"), ("robot_2", "runner")))
    alarm = Alarm(3, 40, "robot_0", "energy_pct", 30, {"runner:depot->p1": [1.5, 1.7, 1.6]},
                  ["runner:depot->p1"])
    new = adapt_table(table, [alarm]).table
    assert dict(new.robots) == {"robot_0": "runner_robot_0", "robot_1": "scutum",
                                "robot_2": "runner"}
    for key, leg in table.legs.items():
        if key[0] == "runner":
            own = new.legs[("runner_robot_0", *key[1:])]
            assert own.energy_pct == pytest.approx(1.6 * leg.energy_pct)
            assert new.legs[key] == leg  # robot_2 keeps the type's figures


def _scaled(report: dict, energy: dict[str, float]) -> dict:
    """The episode with each robot's energy (every leg's and inspection's) multiplied."""
    for rid, r in report["robots"].items():
        k = energy.get(rid, 1.0)
        for o in r["options"]:
            o["energy_pct"] *= k
            o["travel_energy_pct"] *= k
    return report


def _energy_run(energy: dict[str, float], seed: int = 0) -> tuple[list[Alarm], int]:
    """Five unchanged episodes, then each robot's energy multiplied by ``energy``'s factor
    until an alarm: the alarms and their episode."""
    table = _table()
    rng = np.random.default_rng(seed)
    mon = Monitor(table, None)
    for ep in range(5):
        assert mon.observe_episode(ep, _episode(table, rng)) == []
    for ep in range(5, 25):
        alarms = mon.observe_episode(ep, _scaled(_episode(table, rng), energy))
        if alarms:
            return alarms, ep
    raise AssertionError("no alarm")


def test_a_fleet_wide_change_adapts_every_robot_in_the_same_re_synthesis() -> None:
    """The floor's rolling resistance up for the whole fleet: robot_0's energy up 40 %,
    robot_1's 25 % (about 2.5 of its spreads: its own test would take a few episodes). At
    the first alarm (robot_0's, or the fleet's drive legs' test's, which may name either robot
    first) the other robot's residuals since the change point have risen too, so it gets an
    alarm of its own, and both robots' entries are adapted in one re-synthesis. (At 20 %, 2
    spreads, one episode shows it in 17 of 20 seeds; the others' robot_1 is found later.)"""
    for seed in range(5):
        alarms, ep = _energy_run({"robot_0": 1.4, "robot_1": 1.25}, seed)
        assert ep == 5
        assert {a.robot for a in alarms} == {"robot_0", "robot_1"}
        shared = {(b.robot, a.robot) for a in alarms for b in alarms
                  if a.shared_from == b.robot and a.robot in b.shared_with}
        assert shared & {("robot_0", "robot_1"), ("robot_1", "robot_0")}
        res = resynthesise(_table(), alarms)
        assert res.feasible
        assert dict(res.change.table.robots) == {"robot_0": "runner_robot_0",
                                                 "robot_1": "scutum_robot_1"}
        r1 = res.change.table.legs[("scutum_robot_1", DEPOT, "p1")]
        assert 1.1 < r1.energy_pct / _table().legs[("scutum", DEPOT, "p1")].energy_pct < 1.35


def test_a_change_in_one_robot_stays_that_robot_s() -> None:
    """robot_0's pack worn (its energy up 40 %), robot_1 unchanged: robot_0 alone adapted."""
    for seed in range(5):
        alarms, ep = _energy_run({"robot_0": 1.4}, seed)
        assert ep == 5 and {a.robot for a in alarms} == {"robot_0"}
        assert all(not a.shared_with for a in alarms)
        assert dict(adapt_table(_table(), alarms).table.robots) == {"robot_0": "runner_robot_0",
                                                                   "robot_1": "scutum"}


def test_a_leg_whose_cost_falls_alarms_below_and_adapts_nothing() -> None:
    table = _table()
    fall = Alarm(3, 40, "robot_0", "risk", 30, {"runner:p1->p2": [0.2, 0.3]},
                 ["runner:p1->p2"], leg="runner:p1->p2", direction="below")
    assert fall.describe()["direction"] == "below" and fall.describe()["leg"] == "runner:p1->p2"
    change = adapt_table(table, [fall])
    assert change.changed == () and change.table.legs == table.legs
    rise = dataclasses.replace(fall, quantity="energy_pct", direction="above",
                               evidence={"runner:p1->p2": [1.3, 1.5]})
    change = adapt_table(table, [rise])  # a leg's energy: that entry, for the robot's type
    assert change.changed == ("runner:p1->p2 energy x1.5",)
    assert change.table.legs[("runner", "p1", "p2")].energy_pct == pytest.approx(
        1.5 * table.legs[("runner", "p1", "p2")].energy_pct)
    assert dict(change.table.robots) == dict(table.robots)


def test_a_lost_robots_points_go_to_the_others_or_the_run_stops() -> None:
    table = _table()
    lost = Alarm(3, 40, "robot_1", "success", 30, {"depot->p1": [0.0, 0.0]}, ["depot->p1"])
    res = resynthesise(table, [lost])
    assert res.feasible and res.change.removed_robots == ("robot_1",)
    robots = {r.robot_id: set(r.points) for r in res.allocation.robots}
    assert robots == {"robot_0": {"p1", "p2"}}  # every point of the lost robot re-allocated
    res = resynthesise(_table(max_risk=0.05), [lost])  # the runner alone breaks the bound
    assert not res.feasible and "exceeds the bound" in res.note
    only = resynthesise(_table(robots=(("robot_1", "scutum"),)), [lost])
    assert not only.feasible and "every robot was taken out" in only.note
    assert NO_SAFE_ALLOCATION == "no-safe-allocation"


# -- short noisy runs on Map C --------------------------------------------------------------


@pytest.fixture(scope="module")
def synth_c(tmp_path_factory, plant_c) -> Path:
    """Map C's team-calibrated table and allocation, once for the module."""
    from amarl_sim.experiments.synth import synthesise_plant

    out = tmp_path_factory.mktemp("synth_c")
    synthesise_plant(plant_c, out, battery_resolution_pct=0.1)
    return out / "allocation.json"


def _train(tmp_path: Path, synth_c: Path, name: str, **kw):
    from amarl_sim.experiments import train

    cfg = train.TrainConfig(world="C", learner="iql", method="amarl-shield", progress=False,
                            allocation_file=str(synth_c), out=str(tmp_path / name), monitor=True,
                            **kw)
    train.run(cfg)
    out = tmp_path / name
    return out, json.loads((out / "runtime.json").read_text())


@pytest.mark.parametrize("seed", [11, 12])
def test_an_unchanged_noisy_map_c_run_raises_no_alarm(tmp_path: Path, synth_c: Path, seed,
                                                     monkeypatch) -> None:
    import time

    from amarl_sim.runtime import assurance

    # The overhead by this thread's CPU time: a preemption on the shared machine during the
    # monitor's call once made it 31 % by the wall clock.
    monkeypatch.setattr(assurance, "_overhead_clock", time.thread_time)
    out, summary = _train(tmp_path, synth_c, "calm", episodes=10, seed=seed)
    assert summary["alarms"] == [] and summary["outcome"] == "completed"
    assert summary["options_monitored"] > 10 * 2 * 6
    assert summary["monitor_overhead"] < 0.05
    assert not (out / "allocations.jsonl").exists()


def test_a_doubled_source_on_map_c_alarms_and_re_synthesises(tmp_path: Path, synth_c: Path) -> None:
    out, summary = _train(tmp_path, synth_c, "x2", episodes=4, seed=0,
                          scenario="source-x2:valve_north@2")
    assert summary["false_alarms"] == 0
    assert summary["options_change_to_alarm"] is not None
    assert summary["options_change_to_alarm"] <= 10
    lines = [json.loads(x) for x in (out / "allocations.jsonl").read_text().splitlines()]
    first = lines[0]
    assert first["episode"] >= 2 and first["legs_changed"] and first["seconds"] > 0
    assert first["outcome"] in ("re-synthesised", NO_SAFE_ALLOCATION)
    if first["outcome"] == "re-synthesised":
        assert first["verified"]["completed_team_risk"] <= 0.1
        assert (
            first["verified"]["completed_team_risk"]
            > first["old_allocation"]["completed_team_risk"]
        )
    rows = list(csv.DictReader((out / "monitor.csv").open()))
    assert any(r["verdict"] == "alarm" and int(r["episode"]) == first["episode"] for r in rows)


def test_a_lost_robot_on_map_c_is_re_allocated_or_the_run_stops(
    tmp_path: Path, synth_c: Path
) -> None:
    out, summary = _train(tmp_path, synth_c, "lost", episodes=5, seed=0,
                          scenario="robot-lost:robot_1@1")
    alarm = next(a for a in summary["alarms"] if a["quantity"] == "success")
    assert alarm["robot"] == "robot_1"
    line = json.loads((out / "allocations.jsonl").read_text().splitlines()[0])
    assert line["robots_removed"] == ["robot_1"]
    if line["outcome"] == NO_SAFE_ALLOCATION:  # one runner cannot patrol Map C alone
        assert summary["outcome"] == NO_SAFE_ALLOCATION and summary["episodes_run"] < 5
        assert line["infeasible"]
    else:
        points = set(line["old_allocation"]["robots"]["robot_1"]["points"])
        assert points <= set(line["new_allocation"]["robots"]["robot_0"]["points"])
    assert not math.isnan(summary["monitor_overhead"])


def test_the_floor_changed_for_the_whole_fleet_on_map_c_adapts_both_robots_at_once(
        tmp_path: Path, synth_c: Path) -> None:
    """Rolling resistance x1.5 for every robot from episode 3 (each robot's energy about
    11 % up): the first alarm is one leg's (episode 6); it widens to its robot (its other
    legs rose too) and shows in the other robot, so the one re-synthesis gives both a type of
    their own."""
    out, summary = _train(tmp_path, synth_c, "floor", episodes=8, seed=0,
                          scenario="floor:1.5@3")
    assert summary["false_alarms"] == 0 and summary["outcome"] == "completed"
    first = json.loads((out / "allocations.jsonl").read_text().splitlines()[0])
    assert {a["robot"] for a in first["alarms"]} == {"robot_0", "robot_1"}
    assert any(a.get("shared_with") for a in first["alarms"])
    assert any(c.startswith("runner_robot_0:") for c in first["legs_changed"])
    assert any(c.startswith("runner_robot_1:") for c in first["legs_changed"])
    assert first["outcome"] == "re-synthesised"


def test_a_robot_whose_battery_empties_on_map_c_alarms_at_once(tmp_path: Path, synth_c: Path
                                                                ) -> None:
    # A pack at 2 % cuts every option of robot_0 short: no cost residual ever reaches the
    # monitor, but the first loss is an alarm, and the robot is taken out.
    out, summary = _train(tmp_path, synth_c, "flat", episodes=5, seed=0,
                          scenario="battery:robot_0=2@2")
    alarm = summary["alarms"][0]
    assert (alarm["robot"], alarm["quantity"], alarm["lost"]) == ("robot_0", "success",
                                                                  "battery empty")
    assert alarm["episode"] == 2 and summary["false_alarms"] == 0
    line = json.loads((out / "allocations.jsonl").read_text().splitlines()[0])
    assert line["robots_removed"] == ["robot_0"]
    assert "robot_0: battery empty on" in line["reason"]
    # One runner cannot patrol Map C alone: the run stops after the change's episode
    # (docs/runtime_assurance.md quotes this run).
    assert line["outcome"] == NO_SAFE_ALLOCATION
    assert summary["outcome"] == NO_SAFE_ALLOCATION and summary["episodes_run"] == 3


def test_the_command_line_checks_the_scenario_before_anything_runs(tmp_path: Path) -> None:
    from amarl_sim.cli import main

    out = str(tmp_path / "run")
    assert main(["train", "C", "--scenario", "source-x2:valve_west@5", "--out", out]) == 2
    assert main(["train", "C", "--method", "rl", "--monitor", "--out", out]) == 2
    assert main(["reproduce", "C", "--monitor", "--out", out]) == 2  # RL among the methods
    assert main(["reproduce", "C", "--methods", "amarl", "--scenario", "leak:1,1,0@3",
                 "--out", out]) == 2
    assert not (tmp_path / "run").exists()
    assert main(["scenarios"]) == 0


def _same(path: Path, drop: tuple[str, ...] = ("wall_time_s",)) -> list:
    """A record file's content without its timings: CSV rows or JSON lines."""
    if path.suffix == ".csv":
        return [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(path.open())]
    return [{k: v for k, v in json.loads(x).items() if k not in drop}
            for x in path.read_text().splitlines()]


def test_a_monitored_run_killed_mid_way_resumes_to_the_same_records(
    tmp_path: Path, synth_c: Path
) -> None:
    # Killed after episode 2 was written but before the monitor saw it: the resumed process
    # replays the monitor and the re-synthesis over the records, then trains on as one would.
    import os
    import subprocess
    import sys

    from amarl_sim.experiments.train import (
        TEST_EXIT_AFTER_EPISODE,
        TEST_EXIT_MARKER,
        TEST_EXIT_STATUS,
    )

    kw = {"episodes": 4, "seed": 0, "scenario": "source-x2:valve_north@1"}
    whole, summary = _train(tmp_path, synth_c, "whole", **kw)
    lines = _same(whole / "allocations.jsonl")
    assert lines and lines[0]["episode"] < 3  # the replay has an adaptation to reach
    out = tmp_path / "resumed"
    args = [sys.executable, "-m", "amarl_sim.cli", "train", "C", "--learner", "iql", "--method",
            "amarl-shield", "--monitor", "--scenario", kw["scenario"], "--episodes", "4",
            "--seed", "0", "--allocation", str(synth_c), "--out", str(out)]
    env = {**os.environ, TEST_EXIT_AFTER_EPISODE: "3", TEST_EXIT_MARKER: str(tmp_path / "m")}
    first = subprocess.run(args, env=env, capture_output=True, text=True, check=False)
    assert first.returncode == TEST_EXIT_STATUS, first.stderr
    again = subprocess.run(args, env=env, capture_output=True, text=True, check=False)
    assert again.returncode == 0, again.stderr
    # What the monitor did is said, not only written down.
    assert f"{len(summary['alarms'])} alarm(s)" in again.stdout
    assert f"{summary['resyntheses']} re-synthesis(es)" in again.stdout
    for name in ("episodes.csv", "options.csv", "monitor.csv"):
        assert _same(out / name) == _same(whole / name), name
    timings = ("seconds", "cpu_seconds")
    assert _same(out / "allocations.jsonl", timings) == _same(whole / "allocations.jsonl", timings)
    resumed = json.loads((out / "runtime.json").read_text())
    for key in ("alarms", "options_monitored", "options_change_to_alarm", "resyntheses",
                "outcome", "legs_flagged"):
        assert resumed[key] == summary[key], key
    assert resumed["overhead_episodes"] == 1 and summary["overhead_episodes"] == 4


# -- a door shuts -----------------------------------------------------------------------------


def test_door_blocked_shuts_the_nearest_door_and_refuses_one_that_cuts_a_point_off(
    tmp_path: Path, plant_c
) -> None:
    import yaml
    from test_team_calibration import TINY

    s = parse_scenario("door-blocked:3.4,7.6@2", plant_c.world, plant_c.fleet, episodes=5)
    assert s.doorway.label == "walls[0].doors[0] at (3, 7.25)" and s.changes_the_world
    assert s.describe()["door"] == s.doorway.label
    assert [3, 7.25] in world_summary(plant_c.world)["doors"]  # what `amarl worlds --json` lists
    # A point far from every door (a typo) would shut some door without a word: refused.
    with pytest.raises(ConfigError, match=r"no interior door within 1.5 m of \(19, 1\): the "
                                          r"nearest is walls\[1\]\.doors\[1\] at \(17, 4.75\)"):
        parse_scenario("door-blocked:19,1@2", plant_c.world, plant_c.fleet, episodes=5)
    path = tmp_path / "tiny.yaml"  # two rooms, one door between them
    path.write_text(yaml.safe_dump(TINY))
    tiny = load_world(path)
    with pytest.raises(ConfigError) as exc:
        parse_scenario("door-blocked:6,3@1", tiny, plant_c.fleet, episodes=5)
    assert exc.value.field == "door-blocked" and "p2" in exc.value.problem
    assert "walls[0].doors[0]" in exc.value.problem


def test_a_shut_door_is_a_wall_and_only_the_paths_through_it_are_re_planned(plant_c) -> None:
    from amarl_sim.abstraction.derive import SoloCalibrationSettings, _physics_option
    from amarl_sim.geometry import path_crosses
    from amarl_sim.runtime.replan import _door_box, _too_close, replan

    door = parse_scenario("door-blocked:3,7.25@1", plant_c.world, plant_c.fleet).doorway
    rp = replan(plant_c, door)
    assert len(rp.plant.world.wall_boxes()) == len(plant_c.world.wall_boxes()) - 1
    assert rp.plant.world.hash != plant_c.world.hash
    old, new = plant_c.option_paths["runner"], rp.plant.option_paths["runner"]
    moved = set(rp.changed["runner"])
    assert ("depot", "p1") in moved and ("p2", "p3") not in moved
    box = _door_box(plant_c.world, door)
    for pair, poly in old.paths.items():
        if pair in moved:
            assert path_crosses(poly, *door.gap) or _too_close(poly, box, old.clearance_m)
            assert not path_crosses(new.paths[pair], *door.gap)
            assert not _too_close(new.paths[pair], box, new.clearance_m)
        else:
            assert new.paths[pair] == poly
    # In the physics the door is shut: the old path runs into it, the new one gets there.
    rtype, quick = plant_c.fleet.types[0], SoloCalibrationSettings(rollouts=1, noise=False)
    stale = dataclasses.replace(rp.plant, option_paths=plant_c.option_paths)
    assert not _physics_option(stale, rtype, "depot", "p1", quick, 0)["success"]
    assert _physics_option(rp.plant, rtype, "depot", "p1", quick, 0)["success"]
    assert _physics_option(plant_c, rtype, "depot", "p1", quick, 0)["success"]


@pytest.mark.parametrize("monitor", [False, True])
def test_a_shut_door_on_map_c_is_re_planned_and_with_the_monitor_re_synthesised(
    tmp_path: Path, synth_c: Path, monitor: bool
) -> None:
    from amarl_sim.experiments import train

    out = tmp_path / f"door_{monitor}"
    cfg = train.TrainConfig(world="C", learner="iql", method="amarl-shield", progress=False,
                            allocation_file=str(synth_c), out=str(out), monitor=monitor,
                            episodes=2, seed=0, scenario="door-blocked:3,7.25@1")
    res = train.run(cfg)
    summary = json.loads((out / "runtime.json").read_text())
    assert summary["replanned"]["legs_changed"]["runner"]
    moved = {tuple(leg.split(">")) for leg in summary["replanned"]["legs_changed"]["runner"]}
    cost: dict[tuple, dict[bool, list[float]]] = {}  # moved legs' travel energy, before / after
    for o in csv.DictReader((out / "options.csv").open()):
        if (o["origin"], o["target"]) in moved and int(o["success"]):
            cost.setdefault((o["origin"], o["target"]), {}).setdefault(
                int(o["episode"]) >= 1, []).append(float(o["travel_energy_pct"]))
    if not monitor:  # the robots drive round by the hot door; the table is not told
        assert res.episodes == 2 and res.outcome == "completed"
        both = [c for c in cost.values() if len(c) == 2]
        assert both and all(min(c[True]) > max(c[False]) + 1.0 for c in both)
        return
    line = json.loads((out / "allocations.jsonl").read_text().splitlines()[0])
    assert line["episode"] == 0 and line["alarms"] == [] and "shut" in line["reason"]
    assert any(c.startswith("runner:depot>p1 energy +") for c in line["legs_changed"])
    # Through the hot door p1 costs more risk than the bound leaves: nothing is safe now.
    assert line["outcome"] == NO_SAFE_ALLOCATION and "exceeds the bound" in line["infeasible"]
    assert res.outcome == NO_SAFE_ALLOCATION and res.episodes == 1
    assert summary["outcome"] == NO_SAFE_ALLOCATION and summary["episodes_run"] == 1
    # The run's figures mark the change and the re-synthesis that stopped it.
    from amarl_sim.experiments.report import runtime_marks

    assert runtime_marks(out) == {"change": 1, "scenario": "door-blocked:3,7.25@1",
                                  "resyntheses": [(1, NO_SAFE_ALLOCATION)]}
    assert (out / "risk.png").stat().st_size > 0
    # The same door again (another run, or this one resumed): the shifts come from the cache.
    from amarl_sim.runtime import replan

    def no_driving(*args, **kwargs):
        raise AssertionError("the changed legs were driven again")

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(replan, "_measure_shifts", no_driving)
        train.run(dataclasses.replace(cfg, out=str(tmp_path / "door_again")))
    again = json.loads((tmp_path / "door_again" / "allocations.jsonl").read_text().splitlines()[0])
    assert again["legs_changed"] == line["legs_changed"]


# -- locating extra dose ----------------------------------------------------------------------


def test_a_leak_is_located_from_the_legs_met_and_raises_the_legs_not_met(
    plant_c, synth_c: Path
) -> None:
    from amarl_sim.abstraction.residuals import entry_name
    from amarl_sim.abstraction.table import AbstractionTable
    from amarl_sim.runtime.locate import DoseModel

    model = DoseModel(plant_c)
    x, y, s = 14.0, 6.0, 40.0  # the runtime benchmark's leak, in the corridor east of the dock

    def extra(key):
        return s * float(model.unit(key, np.array([x]), np.array([y]))[0])

    met = [("runner", "p2", "p3"), ("runner", "p3", "p2"), ("runner", "p2"), ("runner", "p3"),
           ("runner", DEPOT, "p2")]
    rng = np.random.default_rng(0)
    noisy = {k: extra(k) * (1 + 0.05 * rng.standard_normal()) for k in met}
    located = model.locate(noisy)
    assert located is not None and math.dist((located.x, located.y), (x, y)) < 1.0
    assert located.strength_gy_per_h_at_1m == pytest.approx(s, rel=0.2) and located.r2 > 0.9
    # A leg none of the evidence drove: its extra risk is the worst the evidence allows.
    unmet = ("runner", DEPOT, "p3")
    assert model.extra_risk(located, [unmet])[unmet] >= 0.9 * extra(unmet)
    assert model.locate({k: 0.0 for k in met}) is None  # nothing extra: nothing located
    # Two entries fit a whole curve of sources: no fit, the ratios alone adapt the table.
    two = dict(list(noisy.items())[:2])
    assert model.locate(two) is None
    assert model.locate(dict(list(noisy.items())[:3])) is not None
    # Through the adaptation: a risk alarm with those excesses on Map C's own table.
    table = AbstractionTable.from_json((synth_c.parent / "abstraction.json").read_text())

    def mean(k):
        e = table.legs.get(k) or table.dwell[k]
        return e.risk_mean if e.risk_mean is not None else e.risk

    ev = {entry_name(k): [1.0 + noisy[k] / mean(k)] for k in met}
    alarm = Alarm(3, 40, "robot_1", "risk", 30, ev, sorted(ev))
    change = adapt_table(table, [alarm], model)
    assert "located" in change.reason
    assert change.table.legs[unmet].risk >= table.legs[unmet].risk + 0.9 * extra(unmet)
    assert adapt_table(table, [alarm]).table.legs[unmet] == table.legs[unmet]  # ratios alone


def test_a_leak_between_two_legs_is_located_off_the_grid(plant_c) -> None:
    """Two legs pass the leak on different sides: no position of the 0.5 m grid fits both
    (the grid's best is a source five times as strong 4 m away); the continuous fit finds it."""
    from amarl_sim.runtime.locate import GRID_M, DoseModel

    model = DoseModel(plant_c)
    x, y, s = 14.0, 6.0, 40.0  # on a grid line between candidates, beside both legs
    legs = [("runner", DEPOT, "p3"), ("runner", "p2", DEPOT), ("runner", "p2", "p3"),
            ("runner", "p3", "p2"), ("runner", "p2"), ("runner", "p3")]
    rng = np.random.default_rng(1)
    excess = {k: s * float(model.unit(k, np.array([x]), np.array([y]))[0])
              * (1 + 0.03 * rng.standard_normal()) for k in legs}
    located = model.locate(excess)
    assert math.dist((located.x, located.y), (x, y)) < GRID_M / 2
    assert located.strength_gy_per_h_at_1m == pytest.approx(s, rel=0.15)
    assert located.r2 > 0.99

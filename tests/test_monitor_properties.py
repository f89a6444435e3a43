"""The runtime monitor's energy and risk test, property by property (amarl_sim.runtime.monitor).

Each test drives a :class:`Monitor` with options whose energy residuals are given exactly
(measured = mean + z x spread, risk at the table's mean) and checks a property its docstring
states: the shared draw of one episode raises no alarm however many options it has, one
residual never raises one, two large ones at an episode's start do, and a lasting shift is
found across episodes.
"""

from __future__ import annotations

import dataclasses

from hypothesis import example, given, settings
from hypothesis import strategies as st
from test_synthesis import COSTS, make_table

from amarl_sim.abstraction import DEPOT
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

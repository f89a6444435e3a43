"""The drive legs' tail count (amarl_sim.runtime.tails, and the monitor's use of it).

A change in bursts (a drift's detour at a door, a motor's dear legs) raises some of a robot's
drive-leg residuals far out and leaves the rest as the table says; the count alarms on the
frequency of residuals above its level. These tests drive a :class:`Monitor` with both
robots of the golden table on LEG_ROUTE and check what the module docstring states: such a
stream alarms, as its robot's drive-leg alarm; an unchanged stream with heavy tails, within
``p0``, does not; ``tail_test=False`` is the monitor without it, record for record.
"""

from __future__ import annotations

import csv
import hashlib
import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_monitor_properties import TABLE, _random_table, _route_options

from amarl_sim.runtime.monitor import Monitor, MonitorConfig


def _burst_episode(table, rng: np.random.Generator, rate: float = 0.0, burst: float = 0.0,
                   df: float = 0.0) -> dict:
    """Both robots drive LEG_ROUTE. A residual is ``u + e``: ``u`` the robot's episode draw
    (variance 0.3), ``e`` its own (variance 0.7; Student's t with ``df`` degrees of freedom
    scaled to it where ``df`` > 0: heavy tails). ``rate``, ``burst``: each of robot_0's drive
    legs' energy is, with probability ``rate``, ``burst`` spreads over the table (a detour)."""
    robots = {}
    for rid, rtype in table.robots:
        u = float(rng.normal(0.0, 0.3 ** 0.5))

        def own() -> float:
            if df > 0:
                return float(rng.standard_t(df)) * (0.7 * (df - 2) / df) ** 0.5
            return float(rng.normal(0.0, 0.7 ** 0.5))

        def cost(entry, q: str, leg: bool, rid=rid, u=u) -> float:
            mean = getattr(entry, f"{q}_mean") or getattr(entry, q)
            z = u + own()
            if leg and q == "energy_pct" and rid == "robot_0" and rng.random() < rate:
                z = burst
            return mean + getattr(entry, f"{q}_std") * z

        robots[rid] = {"type": rtype, "options": _route_options(table, rtype, cost)}
    return {"robots": robots}


def _run(table, config: MonitorConfig, seed: int, episodes: int, at: int = 0,
         rate: float = 0.0, burst: float = 0.0, df: float = 0.0, stop: bool = True):
    """The monitor over ``episodes`` episodes, the bursts from episode ``at`` on: its alarms
    (up to the first alarming episode's end, where ``stop``), the monitor, and its trace."""
    rng = np.random.default_rng(seed)
    with tempfile.TemporaryDirectory() as tmp:
        trace = Path(tmp) / "monitor.csv"
        mon = Monitor(table, None, config, out=trace)
        alarms = []
        for ep in range(episodes):
            raised = mon.observe_episode(ep, _burst_episode(
                table, rng, *((rate, burst) if ep >= at else (0.0, 0.0)), df=df))
            alarms += raised
            if raised and stop:
                break
        mon.close()
        text = trace.read_text()
    return alarms, mon, text


def _verdicts(text: str) -> list[str]:
    return [r["verdict"] for r in csv.DictReader(text.splitlines())]


def test_the_tail_threshold_and_increments_follow_from_the_stated_rate() -> None:
    """h_t = ln(K_t E / alpha_t), K_t one stream per robot (energy); a residual above the level
    adds ln(p1 / p0), one below takes ln((1 - p1) / (1 - p0)) away."""
    from amarl_sim.runtime.tails import tail_increments

    cfg = MonitorConfig()
    mon = Monitor(TABLE, None)
    assert mon.tail_stream_count() == 2
    assert mon.tail_h == pytest.approx(math.log(2 * 200 / 0.01))
    up, down = tail_increments(cfg.tail_p0, cfg.tail_p1)
    assert (up, down) == pytest.approx((math.log(20.0), math.log(0.8 / 0.99)))
    assert 3 * up < mon.tail_h < 4 * up  # three far-out residuals never alarm, four in a row do
    for bad, field in (({"tail_p0": 0.3}, "tail_p0"), ({"tail_p1": 1.0}, "tail_p1"),
                       ({"tail_alpha": 0.0}, "tail_alpha")):
        with pytest.raises(ValueError, match=field):
            MonitorConfig(**bad)


#: The tail count alone: the legs', the drive legs' and the robot's tests cannot alarm.
TAILS_ONLY = MonitorConfig(leg_tests=False, group_tests=False, h=1e6)


@settings(max_examples=30, deadline=None, derandomize=True)
@given(st.integers(0, 2**32 - 1), st.floats(0.3, 0.6), st.floats(4.5, 13.0),
       st.integers(1, 4))
def test_a_raised_tail_frequency_alarms_as_the_robots_drive_leg_alarm(
    seed: int, rate: float, burst: float, at: int
) -> None:
    """Random tables, tail rates and burst sizes, the tail count alone: from episode ``at``,
    a share ``rate`` of robot_0's drive legs ``burst`` spreads out (the rest as the table
    says). No alarm before; one within six episodes of it, robot_0's drive-leg alarm (no leg
    named, the evidence its drive legs since the change point)."""
    table = _random_table(np.random.default_rng(seed))
    alarms, mon, text = _run(table, TAILS_ONLY, seed, at + 6, at, rate, burst)
    assert alarms and all(a.episode >= at for a in alarms)
    assert "tail-alarm" in _verdicts(text)
    assert mon.tail_largest > mon.tail_h
    mine = [a for a in alarms if a.robot == "robot_0" and a.quantity == "energy_pct"
            and not a.leg and not a.shared_from]
    assert mine and mine[0].evidence
    assert all("->" in name for name in mine[0].evidence)  # drive legs only


def _first(config: MonitorConfig, seed: int) -> tuple[int, bool]:
    """Episodes from the change (at 3) to the first alarm (10: none in ten), and whether the
    tail count raised it: a quarter of robot_0's drive legs 4.5 spreads out."""
    alarms, _, text = _run(TABLE, config, 100 + seed, 13, 3, 0.25, 4.5)
    return (min(a.episode for a in alarms) - 3 if alarms else 10), "tail-alarm" in _verdicts(text)


def test_bursts_the_other_tests_find_late_the_tail_count_finds_sooner() -> None:
    """A quarter of robot_0's drive legs 4.5 spreads out: the episode's mean rises about 1.1,
    under what the drive legs' and the robot's tests need, and each leg met once or twice an
    episode falls back between bursts. Over a fixed seed set, with the count every seed
    alarms within four episodes of the change, by the count, and none later than without it;
    without it some seeds find nothing in ten."""
    with_tails = [_first(MonitorConfig(), seed) for seed in range(10)]
    without = [_first(MonitorConfig(tail_test=False), seed)[0] for seed in range(10)]
    assert all(when <= 4 and tail for when, tail in with_tails), with_tails
    assert all(w <= o for (w, _), o in zip(with_tails, without, strict=True)), without
    assert 10 in without


def test_unchanged_heavy_tailed_drive_legs_raise_no_tail_alarm_over_a_fixed_seed_set() -> None:
    """Ten runs of 200 unchanged episodes whose residuals have heavy tails (Student's t, 5
    degrees of freedom: about 2 in 1,000 above 4, within ``p0`` = 0.01): the count never
    reaches ``h_t``, though residuals above the level do come."""
    seen = 0
    for seed in range(10):
        alarms, mon, text = _run(TABLE, MonitorConfig(), 8000 + seed, 200, df=5.0, stop=False)
        assert "tail-alarm" not in _verdicts(text), seed
        assert mon.tail_largest < mon.tail_h, seed
        seen += sum(r["quantity"] == "energy_pct" and "->" in r["leg"] and float(r["z"]) > 4
                    for r in csv.DictReader(text.splitlines()) if r["z"])
        assert not [a for a in alarms if a.quantity == "energy_pct" and not a.leg], seed
    assert seen > 10


#: sha256 of the trace of :func:`_reference_run` made by the monitor before the tail count
#: (``MonitorConfig()`` of then): what ``tail_test=False`` must reproduce byte for byte.
REFERENCE_TRACE = "cceaca7a57c1586c16b2f996b57e69e5bd8dc7a7a8a1d0b774deeee50ebcf85e"


def _reference_run(config: MonitorConfig) -> tuple[str, list[dict]]:
    """Forty episodes, bursts on robot_0's drive legs from episode 12, no stop: the trace's
    sha256 and every alarm."""
    alarms, _, text = _run(TABLE, config, 42, 40, 12, 0.3, 7.0, stop=False)
    return hashlib.sha256(text.encode()).hexdigest(), [a.describe() for a in alarms]


def test_without_the_tail_count_the_monitor_is_the_one_before_it() -> None:
    digest, alarms = _reference_run(MonitorConfig(tail_test=False))
    assert digest == REFERENCE_TRACE
    assert alarms  # the stream reaches the other tests' alarms too
    with_tails, _ = _reference_run(MonitorConfig())
    assert with_tails != digest


def test_a_tail_stream_carries_evidence_across_episodes_and_restarts_where_it_has_none() -> None:
    """The episode's sum on top of what earlier ones left (at least 0): a new episode keeps a
    positive statistic and its change point, and restarts at its first option where the last
    episode ended with none."""
    from amarl_sim.runtime.tails import TailStream, tail_increments

    inc = tail_increments(0.01, 0.2)
    t = TailStream()
    assert t.observe(0, 1, True, inc) == pytest.approx(inc[0])
    assert t.since == 0  # the change point: option 1, the first of episode 0
    t.observe(0, 2, False, inc)
    assert t.observe(1, 3, False, inc) == pytest.approx(inc[0] + 2 * inc[1])  # carried
    assert t.since == 0
    for option in range(4, 40):
        t.observe(1, option, False, inc)
    assert t.statistic < 0  # within an episode the sum may fall below 0 ...
    t.observe(2, 40, True, inc)  # ... and the next episode starts afresh at its first option
    assert (t.statistic, t.since) == (pytest.approx(inc[0]), 39)

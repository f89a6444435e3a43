"""The mission factors count exchangeable missions: one energy ratio per mission and robot type."""

from __future__ import annotations

import pytest

from amarl_sim.abstraction.confidence import quantile_ucb
from amarl_sim.abstraction.team import dwell_key, leg_key, mission_factor
from amarl_sim.world import DEPOT

#: One leg and one inspection, their means: a robot-mission's options cost 1.5 % and 0.015.
STATISTICS = {
    "legs": {leg_key("runner", DEPOT, "p1"): {"energy_pct": {"n": 30, "mean": 1.0},
                                              "risk": {"n": 30, "mean": 0.01}}},
    "dwell": {dwell_key("runner", "p1"): {"energy_pct": {"n": 30, "mean": 0.5},
                                          "risk": {"n": 30, "mean": 0.005}}},
}


def _robot(energy_ratio: float, risk_ratio: float = 1.0) -> dict:
    """A Runner that drove to p1 and inspected it, at these ratios to its options' means."""
    return {"type": "runner", "ok": True,
            "options": [(DEPOT, "p1", True, 1.0 * energy_ratio, 0.01 * risk_ratio,
                         0.5 * energy_ratio, 0.005 * risk_ratio)]}


def _missions(ratios: list[float], second=None) -> dict:
    """Held-out missions of one Runner at ``ratios[m]``, and a second at ``second(ratio)``."""
    out = []
    for x in ratios:
        robots = {"robot_0": _robot(x)}
        if second is not None:
            robots["robot_1"] = _robot(second(x))
        out.append({"robots": robots})
    return {"holdout": out}


RATIOS = [1.0 + 0.001 * ((37 * m) % 100) for m in range(100)]  # 100 distinct, shuffled


def test_two_alike_robots_per_mission_count_as_one_mission() -> None:
    # The two Runners of a mission share its draws: here they are alike (the worst dependence).
    # Pooled as 200 robot-missions, the order statistic would sit at rank 196 of 200, i.e. at
    # the 98th of the 100 distinct values, below the bound the 100 missions give (the 99th).
    alone = mission_factor(_missions(RATIOS), STATISTICS, 0.95)["energy"]["runner"]
    pair = mission_factor(_missions(RATIOS, second=lambda x: x), STATISTICS, 0.95)
    runner = pair["energy"]["runner"]
    assert runner["bound"]["n"] == 100 and runner["robot_missions"] == 200
    assert runner["per"] == "mission"
    assert runner["rho"] == alone["rho"] == pytest.approx(quantile_ucb(RATIOS, 0.95, 0.95).ucb)
    pooled = quantile_ucb(RATIOS + RATIOS, 0.95, 0.95).ucb
    assert pooled < runner["rho"]  # what counting each robot-mission would have claimed
    assert pair["risk"]["bound"]["n"] == 100  # the team's risk: one ratio per mission as before


def test_a_missions_ratio_is_the_worst_of_its_robots_of_the_type() -> None:
    # The second Runner costs 10 % less than the first, or 10 % more: the mission's ratio is
    # the larger of the two either way.
    lower = mission_factor(_missions(RATIOS, second=lambda x: 0.9 * x), STATISTICS, 0.95)
    higher = mission_factor(_missions(RATIOS, second=lambda x: 1.1 * x), STATISTICS, 0.95)
    assert lower["energy"]["runner"]["rho"] == pytest.approx(
        quantile_ucb(RATIOS, 0.95, 0.95).ucb)
    assert higher["energy"]["runner"]["rho"] == pytest.approx(
        quantile_ucb([1.1 * x for x in RATIOS], 0.95, 0.95).ucb)
    assert higher["energy"]["runner"]["max"] == pytest.approx(1.1 * max(RATIOS))


def test_a_robot_that_does_not_count_leaves_its_mission_to_the_others() -> None:
    # A robot-mission whose options failed adds no ratio; the mission's other Runner still
    # gives the type's ratio, and the team's risk of that mission is left out.
    data = _missions(RATIOS, second=lambda x: x)
    data["holdout"][0]["robots"]["robot_1"]["ok"] = False
    factors = mission_factor(data, STATISTICS, 0.95)
    assert factors["energy"]["runner"]["bound"]["n"] == 100
    assert factors["energy"]["runner"]["robot_missions"] == 199
    assert factors["risk"]["bound"]["n"] == 99 and factors["robot_missions_excluded"] == 1

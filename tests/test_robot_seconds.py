"""benchmarks/robot_seconds.py's arithmetic: costs per robot-second, and the largest fleet's
against the smallest's, of the sums and mission by mission."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))


def _record(robots: int, seed: int, sim_s: float, cpu_s: float, step_cpu_s: float) -> dict:
    robot_s = sim_s * robots
    return {"robots": robots, "seed": seed, "success": True, "sim_s": sim_s,
            "robot_s": robot_s, "busy_robot_s": robot_s / 2, "steps": int(sim_s * 30),
            "contacts": 0, "wall_s": 2 * cpu_s, "cpu_s": cpu_s, "step_wall_s": step_cpu_s,
            "step_cpu_s": step_cpu_s, "cpu_us": 1e6 * cpu_s / robot_s,
            "wall_us": 2e6 * cpu_s / robot_s, "step_cpu_us": 1e6 * step_cpu_s / robot_s,
            "outside_cpu_us": 1e6 * (cpu_s - step_cpu_s) / robot_s,
            "cpu_us_busy": 2e6 * cpu_s / robot_s}


def test_the_ratio_is_of_costs_per_robot_second_and_per_mission() -> None:
    from robot_seconds import fleet_of, render, summarise

    # Two robots: 1 s of CPU for 100 s (500 us per robot-second, 300 of them in the step).
    # Eight: mission 0 costs 1.2 times as much per robot-second, mission 1 0.8 times.
    records = [_record(2, 0, 100.0, 0.1, 0.06), _record(8, 0, 100.0, 0.48, 0.24),
               _record(2, 1, 200.0, 0.2, 0.12), _record(8, 1, 100.0, 0.32, 0.16)]
    s = summarise(records, [2, 8])
    assert s["per_size"][2]["cpu_us"] == pytest.approx(500.0)
    assert s["per_size"][8]["cpu_us"] == pytest.approx(1e6 * 0.8 / 1600)
    r = s["ratios"]["cpu_us"]
    assert r["of_sums"] == pytest.approx(500.0 / 500.0)
    assert (r["min"], r["max"], r["median"]) == pytest.approx((0.8, 1.2, 1.0))
    assert s["ratios"]["step_cpu_us"]["of_sums"] == pytest.approx((0.4 / 1600) / (0.18 / 600))
    assert fleet_of(8) == "runner,runner,runner,runner,runner,runner,scutum,scutum"
    assert fleet_of(12).count("scutum") == 3
    res = {"command": "python benchmarks/robot_seconds.py", "commit": "abc", "cpu": "a CPU",
           "world": "E", "legs": 3, "missions": 2, "sizes": [2, 8], "timer_us": [0.5, 0.5],
           "elapsed_s": 1.0, "summary": s, "records": records}
    text = render(res)
    assert "Cost at 8 robots over the cost at 2" in text and "| CPU, whole | **1.000** |" in text
    assert "a CPU" in text

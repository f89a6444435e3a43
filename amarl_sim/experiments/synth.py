"""``amarl synth``: derive the abstraction of a plant, synthesise and write a verified allocation."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from amarl_sim.abstraction.derive import CalibrationSettings, agreement_summary, derive_abstraction


def synthesise_plant(plant, out: str | Path | None, select: str = "min-risk",
                     encoding: str = "allocation", calibration: CalibrationSettings | None = None,
                     progress: bool = False):  # fmt: skip
    """Derive the table, synthesise, write the outputs into ``out`` (``None``: nowhere);
    returns the result.

    With ``progress``, a bar while the abstraction is calibrated in the physics (a cache hit
    skips it) and a line on stderr before and after Storm's synthesis.
    """
    from amarl_sim.synthesis import synthesise, write_outputs

    table, report = derive_abstraction(plant, calibration, progress=progress)
    name = plant.world.name
    if progress:
        print(f"synthesising map {name}'s allocation with Storm ({encoding}, {select}) ...",
              file=sys.stderr, flush=True)  # fmt: skip
    t0 = time.perf_counter()
    result = synthesise(table, encoding=encoding, select=select)
    if progress:
        verdict = "a safe allocation" if result.feasible else "no safe policy"
        print(f"synthesised map {name}: {verdict}, {result.states} states, "
              f"{time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)  # fmt: skip
    if out is None:
        return result
    out = Path(out)
    write_outputs(result, out)
    # abstraction.json: the option table and, beside it, how the model agrees with the physics.
    abstraction = json.loads((out / "abstraction.json").read_text())
    abstraction["calibration"] = {"agreement": agreement_summary(report), **report}
    (out / "abstraction.json").write_text(json.dumps(abstraction, indent=1) + "\n")
    return result


def validate_allocation(plant, allocation, runs: int, out: str | Path | None = None) -> dict:
    """Run the allocation's routes ``runs`` times in the physics (with calibration noise) and
    compare measured team risk and per-robot battery with the verified predictions."""
    import statistics

    from amarl_sim.abstraction.derive import CalibrationSettings
    from amarl_sim.sim.mission import NoiseSettings, run_routes

    cal = CalibrationSettings()
    noise = NoiseSettings(cal.pose_jitter_m, cal.yaw_jitter_rad, cal.friction_spread)
    routes = {r.robot_id: [t for t in r.route[1:]] for r in allocation.robots if r.points}
    reports = [run_routes(plant.world, plant.fleet, plant.option_paths, routes, seed=1_000 + k,
                          noise=noise) for k in range(runs)]  # fmt: skip

    def interval(values: list[float], predicted: float) -> dict:
        mean = statistics.fmean(values)
        half = 1.96 * statistics.stdev(values) / len(values) ** 0.5 if len(values) > 1 else 0.0
        return {"mean": mean, "ci95": [mean - half, mean + half], "predicted": predicted,
                "values": values}  # fmt: skip

    result = {
        "runs": runs,
        "success_rate": sum(r["success"] for r in reports) / runs,
        "team_risk": interval([r["team_risk"] for r in reports], allocation.completed_team_risk),
        "robots": {
            ra.robot_id: {
                "battery_left_pct": interval(
                    [r["robots"][ra.robot_id]["battery_left_pct"] for r in reports],
                    ra.battery_left_pct,
                ),
                "risk": interval(
                    [r["robots"][ra.robot_id]["risk"] for r in reports], ra.completed_risk
                ),
            }
            for ra in allocation.robots
        },
    }
    if out is not None:
        (Path(out) / "validation.json").write_text(json.dumps(result, indent=2) + "\n")
    return result

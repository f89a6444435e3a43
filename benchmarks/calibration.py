"""How long the team calibration takes, cold and cached, and what it measured.

For each map: plan the option paths (timed apart, cached), then derive the abstraction cold
(the team calibration on ``--workers`` processes; the cache must not hold it yet), then run
``amarl synth``'s library call again on the cached table. ``--cache DIR`` keeps the cache
(default: a temporary folder, removed at the end). Reports wall time, simulated time, missions, rounds,
the mission factors, the held-out shares and the synthesis result.

    python benchmarks/calibration.py [--maps C,A,B] [--workers 2]

Writes ``benchmarks/results/calibration.md`` and ``calibration.json``. Targets (issue "The
guarantee reaches the physics"): Map B cold <= 5 minutes on 2 cores, ``amarl synth B`` cached
<= 5 s.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks._common import cpu_model  # noqa: E402
from benchmarks.speed import code_state  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
FLEETS = {"C": "runner,runner", "A": "runner,runner", "B": "runner,runner,scutum"}


def machine_steps_per_s(plant, reps: int = 3) -> float:
    """The machine's speed now: bare ``stepSimulation`` steps per second of the map with its
    fleet turning on the spot (benchmarks/speed.py's "raw stepping", median of ``reps``). A
    shared machine's speed drifts by tens of per cent over a day; the calibration's time
    scales with it."""
    import statistics

    from benchmarks.speed import SpeedConfig, time_raw_stepping

    cfg = SpeedConfig(world=plant.world.name, fleet=",".join(t.name for t in plant.fleet.types))
    steps = 10_000
    walls = [time_raw_stepping(plant, cfg, steps)[0] for _ in range(reps)]
    return steps / statistics.median(walls)


def measure(name: str, workers: int, out: Path) -> dict:
    from amarl_sim.abstraction.derive import TeamCalibrationSettings, derive_abstraction
    from amarl_sim.experiments.synth import synthesise_plant
    from amarl_sim.plant import load_plant

    t0 = time.perf_counter()
    plant = load_plant(name, FLEETS[name], progress=False)
    plan_s = time.perf_counter() - t0
    load = os.getloadavg()[0]
    speed = machine_steps_per_s(plant)
    t0 = time.perf_counter()
    table, report = derive_abstraction(plant, TeamCalibrationSettings(), workers=workers)
    cold_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    result = synthesise_plant(load_plant(name, FLEETS[name], progress=False), out / name)
    cached_s = time.perf_counter() - t0
    prov = report["provenance"]
    alloc = result.allocation
    return {
        "map": name, "fleet": FLEETS[name], "planning_s": plan_s, "load_at_start": load,
        "machine_steps_per_s": speed,
        "calibration_cold_s": cold_s, "synth_cached_s": cached_s,
        "coverage_missions": prov["coverage_missions"], "holdout_missions": prov["holdout_missions"],
        "rounds": prov["rounds"], "simulated_s": prov["simulated_s"],
        "entries": len(table.legs) + len(table.dwell),
        "mission_factors": prov["mission_factors"],
        "holdout_option_shares": {k: v["share"] for k, v in
                                  report["holdout"]["option_entries_within_bound"].items()},
        "feasible": result.feasible,
        "requires_shield": alloc.requires_shield if alloc else None,
        "claim": alloc.claim.get("sentence") if alloc else result.infeasibility.describe(),
    }


def render(res: dict) -> str:
    lines = [
        "# Team calibration: time and figures",
        "",
        f"`{res['command']}`, commit {res['code']['commit']}, {res['cpu']}, "
        f"{res['workers']} worker processes; a fresh cache per map (paths planned first, apart). "
        "*machine* is the machine's speed just before each calibration: bare `stepSimulation` "
        "steps per second of the map with its fleet turning (for Map B, speed.md's raw stepping); the "
        "calibration's time scales with it.",
        "",
        "| map | fleet | planning s | calibration, cold | simulated | missions (coverage + held out) "
        "| rounds | entries | `synth`, cached | load at start | machine: raw steps/s |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for m in res["maps"]:
        lines.append(
            f"| {m['map']} | {m['fleet']} | {m['planning_s']:.0f} | {m['calibration_cold_s'] / 60:.1f} min "
            f"| {m['simulated_s'] / 3600:.1f} h | {m['coverage_missions']} + {m['holdout_missions']} "
            f"| {m['rounds']} | {m['entries']} | {m['synth_cached_s']:.1f} s | {m['load_at_start']:.2f} "
            f"| {m.get('machine_steps_per_s', float('nan')):,.0f} |"
        )
    lines += ["", "| map | mission factors | held-out options within their per-option bound | claim |",
              "|---|---|---|---|"]
    for m in res["maps"]:
        f = m["mission_factors"]
        energy = ", ".join(f"{t} {v:.3f}" for t, v in f["energy"].items())
        shares = ", ".join(f"{k.replace('_', ' ')} {v:.1%}" for k, v in m["holdout_option_shares"].items())
        lines.append(f"| {m['map']} | energy {energy}; risk {f['risk']:.3f} | {shares} | {m['claim']} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", default="C,A,B")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=str(RESULTS / "calibration"))
    ap.add_argument("--cache", default=None, help="cache folder to fill and keep")
    args = ap.parse_args()
    maps = []
    with tempfile.TemporaryDirectory(prefix="amarl_cal_") as tmp:
        cache = Path(args.cache or Path(tmp) / "cache")
        os.environ["AMARL_CACHE_DIR"] = str(cache)
        for name in args.maps.split(","):
            if list((cache / "abstraction").glob(f"{name}_*.json")):
                sys.exit(f"{cache} already holds a calibration of map {name}: not a cold start")
            maps.append(measure(name, args.workers, Path(tmp) / "synth"))
            print(json.dumps(maps[-1], indent=1), flush=True)
    res = {"command": "python benchmarks/calibration.py " + " ".join(sys.argv[1:]),
           "code": code_state(), "cpu": cpu_model(), "workers": args.workers, "maps": maps}
    stem = Path(args.out)
    stem.with_suffix(".md").write_text(render(res))
    stem.with_suffix(".json").write_text(json.dumps(res, indent=1) + "\n")
    print(render(res))


if __name__ == "__main__":
    main()

"""How often robots moving at once get in each other's way: random free-roaming missions.

Each mission gives every robot of the fleet a random route (``--legs`` patrol points drawn
uniformly, never the same point twice in a row, then home to the depot) and runs it with
``run_routes``; the robots start together from the depot, so they meet in the corridor, the
doors and at the points. Mission ``k`` draws its routes from ``numpy.random.default_rng(k)``
and runs the physics with seed ``k``: the same arguments give the same missions.

    python benchmarks/traffic.py                      # C (2 runners), A (runner, scutum), B (3 robots): 40 each
    python benchmarks/traffic.py --cases C:runner,runner:10 --workers 2 --out /tmp/t
    python benchmarks/traffic.py --cases E:runner,runner,runner,runner,scutum,scutum:120:3 \
        --out benchmarks/results/traffic_e          # Map E's whole fleet, 3 points per robot

Reported per case: missions that succeeded, failed options by reason, robot-robot contacts,
stalls and jam tokens taken (``TrafficSettings.jam_token``), and the failed missions' routes, so that each one can be replayed with
``amarl rollout``. Results go to ``benchmarks/results/traffic.md`` (and ``.json``).
"""

from __future__ import annotations

import argparse
import collections
import os
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from amarl_sim.plant import load_plant  # noqa: E402
from amarl_sim.sim.mission import run_routes  # noqa: E402
from benchmarks._common import write_results  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
DEFAULT_CASES = "C:runner,runner:40;A:runner,scutum:40;B:runner,runner,scutum:40"


def random_routes(points: list[str], robots: list[str], legs: int, seed: int) -> dict:
    """Per robot: ``legs`` patrol points, no point twice in a row, then the depot."""
    rng = np.random.default_rng(seed)
    routes = {}
    for rid in robots:
        route: list[str] = []
        for _ in range(legs):
            choices = [q for q in points if not route or q != route[-1]]
            route.append(choices[int(rng.integers(len(choices)))])
        routes[rid] = [*route, "depot"]
    return routes


def run_mission(world: str, fleet: str, legs: int, seed: int) -> dict:
    """One random mission; a summary of its report."""
    plant = load_plant(world, fleet)
    routes = random_routes(list(plant.world.patrol_points), list(plant.fleet.robot_ids), legs, seed)
    t0 = time.perf_counter()
    rep = run_routes(plant.world, plant.fleet, plant.option_paths, routes, seed=seed)
    failures = [
        {"robot": rid, "target": o["target"], "reason": o["reason"], "start_s": o["start_time_s"]}
        for rid, r in rep["robots"].items()
        for o in r["options"]
        if not o["success"]
    ]
    return {
        "seed": seed,
        "routes": routes,
        "success": rep["success"],
        "failures": failures,
        "contacts": rep["robot_contacts"],
        "jam_tokens": rep["jam_tokens"],
        "stalls": sum(r["stalls"] for r in rep["robots"].values()),
        "sim_time_s": rep["sim_time_s"],
        "wall_s": round(time.perf_counter() - t0, 3),
    }


def run_case(spec: str, legs: int, workers: int) -> dict:
    """One ``WORLD:FLEET:MISSIONS[:LEGS]`` case (``LEGS`` overrides ``legs``: a large plant's
    random routes of six points run a battery empty before any traffic matters)."""
    fields = spec.split(":")
    if len(fields) not in (3, 4):
        raise SystemExit(f"--cases: {spec!r} is not WORLD:FLEET:MISSIONS[:LEGS]")
    world, fleet, n = fields[:3]
    legs = int(fields[3]) if len(fields) == 4 else legs
    load_plant(world, fleet)  # plan (or read) the paths once, before the pool starts
    args = [(world, fleet, legs, k) for k in range(int(n))]
    if workers > 1:
        with ProcessPoolExecutor(workers) as pool:
            missions = list(pool.map(run_mission, *zip(*args, strict=True)))
    else:
        missions = [run_mission(*a) for a in args]
    reasons = collections.Counter(f["reason"] for m in missions for f in m["failures"])
    return {
        "world": world,
        "fleet": fleet,
        "legs": legs,
        "missions": len(missions),
        "succeeded": sum(m["success"] for m in missions),
        "failed_options_by_reason": dict(sorted(reasons.items())),
        "contacts": sum(m["contacts"] for m in missions),
        "stalls": sum(m["stalls"] for m in missions),
        "missions_with_stalls": sum(m["stalls"] > 0 for m in missions),
        "jam_tokens": sum(m["jam_tokens"] for m in missions),
        "missions_with_tokens": sum(m["jam_tokens"] > 0 for m in missions),
        "sim_time_s": round(sum(m["sim_time_s"] for m in missions), 1),
        "records": missions,
    }


def _legs(res: dict) -> int | str:
    """The points per robot of every case, where they agree; else "a case's number of"."""
    legs = {c.get("legs", res["legs"]) for c in res["cases"]}
    return legs.pop() if len(legs) == 1 else "a case's number of"


def render(res: dict) -> str:
    lines = [
        "# Traffic: random free-roaming missions",
        "",
        f"`{res['command']}` — Python {platform.python_version()}, {res['machine']}; "
        f"{res['elapsed_s']:.0f} s in all. Each robot: {_legs(res)} random patrol points "
        "(never the same twice in a row), then the depot; all robots start together.",
        "",
        "| world | fleet | missions | succeeded | failed options (reason: count) | contacts | "
        "stalls (missions with any) | jam tokens (missions with any) | simulated s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for c in res["cases"]:
        why = ", ".join(f"{k}: {v}" for k, v in c["failed_options_by_reason"].items()) or "none"
        world = c["world"] if len({k.get("legs", res["legs"]) for k in res["cases"]}) == 1 else (
            f"{c['world']} ({c.get('legs', res['legs'])} points per robot)")
        lines.append(
            f"| {world} | {c['fleet']} | {c['missions']} | **{c['succeeded']}** | {why} | "
            f"{c['contacts']} | {c['stalls']} ({c['missions_with_stalls']}) | "
            f"{c.get('jam_tokens', '-')} ({c.get('missions_with_tokens', '-')}) | "
            f"{c['sim_time_s']} |"
        )
    for c in res["cases"]:
        failed = [m for m in c["records"] if not m["success"]]
        if not failed:
            continue
        lines += ["", f"## Failed missions, {c['world']} / {c['fleet']}", ""]
        for m in failed:
            routes = " ".join(f"--route {rid}={','.join(r)}" for rid, r in m["routes"].items())
            why = "; ".join(
                f"{f['robot']} to {f['target']} at {f['start_s']:.0f} s: {f['reason']}"
                for f in m["failures"]
            )
            lines.append(
                f"- seed {m['seed']}: {why}. Replay: `amarl rollout {c['world']} --fleet "
                f"{c['fleet']} {routes} --seed {m['seed']}`"
            )
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--cases", default=DEFAULT_CASES,
        help="WORLD:FLEET:MISSIONS[:LEGS], separated by ';' (LEGS: this case's --legs)",
    )
    parser.add_argument("--legs", type=int, default=6, help="patrol points per robot and mission")
    parser.add_argument("--workers", type=int, default=2, help="processes")
    parser.add_argument("--out", default=str(RESULTS / "traffic"), help="output stem")
    args = parser.parse_args()
    t0 = time.perf_counter()
    cases = [run_case(spec, args.legs, args.workers) for spec in args.cases.split(";")]
    res = {
        "command": "python benchmarks/traffic.py " + " ".join(sys.argv[1:]),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "legs": args.legs,
        "elapsed_s": time.perf_counter() - t0,
        "cases": cases,
    }
    write_results(args.out, res, render(res))


if __name__ == "__main__":
    main()

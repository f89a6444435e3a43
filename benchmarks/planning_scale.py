"""Cold planning at facility scale: the visibility roadmap against OMPL, time and path length.

In one run: the cold planning time (CPU and wall; a fresh temporary cache, ``AMARL_CACHE_DIR``,
per measurement, the world loaded afresh, its clearance grid built again) of the visibility
planner on Maps C, A, B and E for both robot types (runner, scutum) at once, as ``load_plant``
plans them, and of OMPL's on Map B (``--ompl-maps`` adds more), so that "Map E visibility / Map
B OMPL" and "Map E visibility / Map B visibility" are measured side by side. Then, per map and
type, every visibility leg's length against the one-query reference
(``geometry.visibility_shortest_path``; every k-th leg past ``--reference-legs``) and against the
OMPL leg of the same pair: OMPL's paths from this run where it planned them, else
``tests/golden/map_e_paths``, else the default cache (``~/.cache/amarl_sim/paths``), else
planned here (in the temporary cache). Last, a physics check that the new paths drive:
``--missions`` random missions of ``benchmarks/traffic.py`` on a copy of Map B's file with
``planner: visibility`` added.

    python benchmarks/planning_scale.py                       # about 6 minutes on 2 busy cores
    python benchmarks/planning_scale.py --ompl-maps B,A --missions 0 --out /tmp/ps

Results go to ``benchmarks/results/planning_scale.md`` (and ``.json``), with the CPU model.
"""

from __future__ import annotations

import argparse
import gzip
import json
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks._common import cpu_model, git_commit, write_results  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
TYPES = ("runner", "scutum")
#: The cache the project's other runs share (read only here: nothing is written to it).
DEFAULT_CACHE = Path(os.environ.get("AMARL_CACHE_DIR") or Path.home() / ".cache" / "amarl_sim")


def _cpu_s() -> float:
    """CPU seconds of this process and of its waited-for children (the OMPL planners)."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def radius_m(who: str) -> float:
    """The bundled fleet file's footprint radius of robot type ``who`` (m)."""
    from amarl_sim import assets
    from amarl_sim.fleet import load_robot_types

    return load_robot_types(assets.fleet_file_path(None))[who].footprint_radius_m


def cold_plan(world_name: str, planner: str) -> dict:
    """Plan both robot types of ``world_name`` with ``planner`` in a fresh cache; the time and
    the paths (``"a>b"`` -> points, per type)."""
    from amarl_sim import assets
    from amarl_sim.planning.options import PlannerSettings, plan_options_for
    from amarl_sim.world import load_world

    radii = {t: radius_m(t) for t in TYPES}
    with tempfile.TemporaryDirectory(prefix="amarl_planning_scale_") as cache:
        os.environ["AMARL_CACHE_DIR"] = cache
        cpu0, wall0 = _cpu_s(), time.perf_counter()
        world = load_world(assets.world_path(world_name), check_reachability=False)
        world.clearance_map()  # what both planners read first: timed on its own as well
        grid_s = time.perf_counter() - wall0
        planned = plan_options_for(world, radii, PlannerSettings(planner=planner))
        wall, cpu = time.perf_counter() - wall0, _cpu_s() - cpu0
    n = len(world.locations)
    return {
        "map": world_name, "planner": planner, "wall_s": round(wall, 2), "cpu_s": round(cpu, 2),
        "grid_wall_s": round(grid_s, 2),
        "legs": n * (n - 1) // 2 * len(radii),
        "keys": {who: p.key for who, p in planned.items()},
        "paths": {who: {f"{a}>{b}": [list(q) for q in pts] for (a, b), pts in p.paths.items()}
                  for who, p in planned.items()},
    }


def ompl_paths(world_name: str, who: str, fresh: dict[str, dict]) -> tuple[dict, str]:
    """OMPL's paths of one map and type, and where they came from."""
    from amarl_sim import assets
    from amarl_sim.planning.options import PlannerSettings, _key
    from amarl_sim.world import load_world

    if world_name in fresh:
        return fresh[world_name]["paths"][who], "planned in this run"
    world = load_world(assets.world_path(world_name), check_reachability=False)
    radius = radius_m(who)
    settings = PlannerSettings()
    key = _key(world, radius + settings.margin_m, settings)
    cached = DEFAULT_CACHE / "paths" / f"{world.name}_{key}.json"
    golden = ROOT / "tests" / "golden" / "map_e_paths" / f"{world.name}_{key}.json.gz"
    if golden.is_file():  # committed: the figures can be made again anywhere
        raw, where = json.loads(gzip.decompress(golden.read_bytes())), "tests/golden/map_e_paths"
    elif cached.is_file():
        raw, where = json.loads(cached.read_text()), "the default cache"
    else:
        fresh[world_name] = cold_plan(world_name, "rrtconnect")
        return fresh[world_name]["paths"][who], "planned in this run (not cached)"
    return {**raw, **{f"{b}>{a}": pts[::-1] for pair, pts in raw.items()
                      for a, b in [pair.split(">")]}}, where


def compare(vis: dict, ompl: dict) -> dict:
    """OMPL / visibility length over every unordered pair."""
    from amarl_sim.geometry import path_length

    ratios, seen = [], set()
    for pair, pts in vis.items():
        if frozenset(pair.split(">")) not in seen:  # each unordered pair once
            seen.add(frozenset(pair.split(">")))
            ratios.append(path_length(ompl[pair]) / path_length(pts))
    return {
        "legs": len(ratios), "median": round(statistics.median(ratios), 4),
        "worst": round(max(ratios), 4), "least": round(min(ratios), 4),
        "over_10pct": sum(r > 1.10 for r in ratios),
        "vis_longer_by_over_1pct": sum(r < 0.99 for r in ratios),
    }


def against_reference(world_name: str, clearance_m: float, vis: dict, most: int) -> dict:
    """Visibility leg / the one-query reference (``geometry.visibility_shortest_path``: the
    shortest path through 16-gons round every box corner, itself within about 1 % of the
    shortest), on every unordered pair, or on every k-th of them where there are more than
    ``most`` (about a second each)."""
    from amarl_sim import assets
    from amarl_sim.geometry import path_length, visibility_shortest_path
    from amarl_sim.world import load_world

    world = load_world(assets.world_path(world_name), check_reachability=False)
    cmap, boxes = world.clearance_map(), world.wall_boxes()
    names = list(world.locations)
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]
    step = -(-len(pairs) // most)
    ratios = []
    for a, b in pairs[::step]:
        ref = visibility_shortest_path(world.locations[a].at, world.locations[b].at, boxes, cmap,
                                       clearance_m)
        ratios.append(path_length(vis[f"{a}>{b}"]) / path_length(ref))
    return {"ref_legs": len(ratios), "ref_median": round(statistics.median(ratios), 4),
            "ref_worst": round(max(ratios), 4), "ref_over_1pct": sum(r > 1.01 for r in ratios)}


def drive_check(missions: int, legs: int) -> dict:
    """``missions`` random missions of traffic.py on Map B's file with ``planner: visibility``."""
    from amarl_sim import assets
    from benchmarks.traffic import run_case

    with tempfile.TemporaryDirectory(prefix="amarl_planning_scale_drive_") as tmp:
        os.environ["AMARL_CACHE_DIR"] = str(Path(tmp) / "cache")
        world = Path(tmp) / "map_b_visibility.yaml"
        world.write_text(assets.world_path("B").read_text() + "\nplanner: visibility\n")
        case = run_case(f"{world}:runner,runner,scutum:{missions}", legs, workers=1)
    case["world"] = "B (planner: visibility)"
    return case


def render(res: dict) -> str:
    t = {(r["map"], r["planner"]): r for r in res["timings"]}
    lines = [
        "# Planning at facility scale: the visibility roadmap and OMPL",
        "",
        f"`{res['command']}` at commit {res['commit']}, on {res['cpu']} "
        f"({res['cores']} cores, shared with other runs: niced, the figures are of a busy "
        f"machine); {res['elapsed_s']:.0f} s in all. Cold: a fresh temporary cache per "
        "measurement, the world loaded afresh and its clearance grid built again; both robot "
        "types (runner, scutum) planned at once, as `load_plant` plans them (OMPL: a process "
        "per type, on 2 cores; visibility: in this process, one after the other). Visibility "
        f"times are the median of {res['repeats']} cold runs.",
        "",
        "| map | planner | legs (both types) | wall s | CPU s | of the wall s: loading the world "
        "and its clearance grid |",
        "|---|---|---|---|---|---|",
    ]
    for r in res["timings"]:
        lines.append(f"| {r['map']} | {r['planner']} | {r['legs']} | {r['wall_s']} | "
                     f"{r['cpu_s']} | {r['grid_wall_s']} |")
    ratios = []
    if ("E", "visibility") in t and ("B", "rrtconnect") in t:
        e, b = t[("E", "visibility")], t[("B", "rrtconnect")]
        ratios.append(f"- Map E visibility / Map B OMPL: **{e['wall_s'] / b['wall_s']:.3f}** in "
                      f"wall time, {e['cpu_s'] / b['cpu_s']:.3f} in CPU (target: Map E's cold "
                      "planning within 2 times Map B's).")
    if ("E", "visibility") in t and ("B", "visibility") in t:
        e, b = t[("E", "visibility")], t[("B", "visibility")]
        ratios.append(f"- Map E visibility / Map B visibility: **{e['wall_s'] / b['wall_s']:.2f}**"
                      f" in wall time, {e['cpu_s'] / b['cpu_s']:.2f} in CPU, for "
                      f"{e['legs'] / b['legs']:.1f} times the legs.")
    lines += [
        "",
        *ratios,
        "",
        "## Path length: OMPL's leg / the visibility leg, every leg",
        "",
        "Each unordered pair of locations once. The visibility planner keeps its corner samples "
        "6 cm beyond the clearance (OMPL's paths may graze it), so an OMPL leg can be a little "
        "shorter (ratio under 1).",
        "",
        "| map | type | legs | median | worst (OMPL longest) | least | OMPL > 10 % longer | "
        "visibility > 1 % longer | OMPL paths from |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for c in res["lengths"]:
        lines.append(f"| {c['map']} | {c['type']} | {c['legs']} | {c['median']} | {c['worst']} | "
                     f"{c['least']} | {c['over_10pct']} | {c['vis_longer_by_over_1pct']} | "
                     f"{c['ompl_from']} |")
    lines += [
        "",
        "## Path length: the visibility leg / the one-query reference",
        "",
        "`geometry.visibility_shortest_path` (the reference `tests/test_planning.py` holds OMPL's "
        "paths to: the shortest path through 16-gons of radius clearance + 6 cm round every box "
        f"corner) on every leg, or on every k-th where a map has more than {res['ref_most']}.",
        "",
        "| map | type | legs compared | median | worst | over 1 % longer |",
        "|---|---|---|---|---|---|",
    ]
    for c in res["lengths"]:
        lines.append(f"| {c['map']} | {c['type']} | {c['ref_legs']} | {c['ref_median']} | "
                     f"{c['ref_worst']} | {c['ref_over_1pct']} |")
    d = res.get("drive")
    if d:
        why = ", ".join(f"{k}: {v}" for k, v in d["failed_options_by_reason"].items()) or "none"
        lines += [
            "",
            "## The paths drive",
            "",
            f"{d['missions']} random missions of `benchmarks/traffic.py` (seeds 0 to "
            f"{d['missions'] - 1}, {d['legs']} random patrol points per robot, then the depot, "
            f"all robots at once) on a copy of Map B's file with `planner: visibility`, fleet "
            f"{d['fleet']}: **{d['succeeded']} of {d['missions']} succeeded**; failed options: "
            f"{why}; robot contacts {d['contacts']}, stalls {d['stalls']}; "
            f"{d['sim_time_s']} s simulated.",
        ]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--maps", default="C,A,B,E", help="maps the visibility planner plans")
    parser.add_argument("--ompl-maps", default="B", help="maps OMPL plans cold (Map B's always)")
    parser.add_argument("--repeats", type=int, default=3, help="cold visibility runs per map")
    parser.add_argument("--reference-legs", type=int, default=40,
                        help="most legs per map and type compared with the reference")
    parser.add_argument("--missions", type=int, default=8, help="physics missions (0: none)")
    parser.add_argument("--legs", type=int, default=4, help="patrol points per robot and mission")
    parser.add_argument("--out", default=str(RESULTS / "planning_scale"), help="output stem")
    args = parser.parse_args()
    maps = args.maps.split(",")
    ompl_maps = list(dict.fromkeys(["B", *args.ompl_maps.split(",")]))
    t0 = time.perf_counter()
    timings, vis = [], {}
    for name in maps:
        runs = [cold_plan(name, "visibility") for _ in range(args.repeats)]
        assert all(r["paths"] == runs[0]["paths"] for r in runs), f"{name}: runs differ"
        best = dict(runs[0], wall_s=statistics.median(r["wall_s"] for r in runs),
                    cpu_s=statistics.median(r["cpu_s"] for r in runs),
                    grid_wall_s=statistics.median(r["grid_wall_s"] for r in runs),
                    runs_wall_s=[r["wall_s"] for r in runs])
        vis[name] = best
        timings.append(best)
        print(f"visibility {name}: {best['wall_s']:.2f} s wall", flush=True)
    fresh: dict[str, dict] = {}
    for name in ompl_maps:
        fresh[name] = cold_plan(name, "rrtconnect")
        timings.append(fresh[name])
        print(f"OMPL {name}: {fresh[name]['wall_s']:.1f} s wall", flush=True)
    from amarl_sim.planning.options import PlannerSettings

    lengths = []
    for name in maps:
        for who in TYPES:
            ompl, where = ompl_paths(name, who, fresh)
            clearance = radius_m(who) + PlannerSettings().margin_m
            lengths.append({"map": name, "type": who, "ompl_from": where,
                            **compare(vis[name]["paths"][who], ompl),
                            **against_reference(name, clearance, vis[name]["paths"][who],
                                                args.reference_legs)})
            print(f"lengths {name} {who}: done", flush=True)
    drive = drive_check(args.missions, args.legs) if args.missions else None
    res = {
        "command": "python benchmarks/planning_scale.py " + " ".join(sys.argv[1:]),
        "commit": git_commit(), "cpu": cpu_model(), "cores": os.cpu_count(),
        "repeats": args.repeats, "ref_most": args.reference_legs, "elapsed_s": time.perf_counter() - t0,
        "timings": [{k: v for k, v in r.items() if k != "paths"} for r in timings],
        "lengths": lengths, "drive": drive,
    }
    write_results(args.out, res, render(res))


if __name__ == "__main__":
    main()

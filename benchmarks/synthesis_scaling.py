"""How synthesis scales with robots and patrol points, for the three encodings.

Random but seeded tables (points scattered in a 40 m x 30 m plant, radiation hot spots, energy
and risk proportional to leg length, success probability decaying with it; V = 3). Every
configuration runs ``synthesise`` in its own subprocess so that its peak memory (max RSS, which
includes Storm's C++ heap) and a time cap can be enforced. Each encoding is grown until it
fails or exceeds the cap; configurations at least as large in both robots and points are then
skipped.

    python benchmarks/synthesis_scaling.py            # robots 2..6, points 4..12, cap 60 s
    python benchmarks/synthesis_scaling.py --quick    # robots 2..3, points 4..6, cap 20 s
    python benchmarks/synthesis_scaling.py --encodings allocation
    python benchmarks/synthesis_scaling.py --selection-only   # the selection's sections alone

Three sections follow the grid: the envelope-aware selection's search on one table at several
exactness limits, its branch and bound against the full listing of fitting allocations, and
the envelope's route programme alone at 8 and 10 points.

Results go to ``benchmarks/results/synthesis_scaling.md`` (``--json``: also ``.json``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import random
import resource
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _common import run_capped_call  # noqa: E402

from amarl_sim.abstraction import DEPOT, AbstractionTable, DwellCost, OptionCost  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"


def random_table(
    n_robots: int,
    n_points: int,
    seed: int = 0,
    *,
    max_risk: float = 0.25,
    min_battery_pct: float = 25.0,
) -> AbstractionTable:
    """A seeded random mission: runners, and one scutum (shielded, heavier) from 3 robots on."""
    rng = random.Random(seed * 1000 + n_robots * 37 + n_points)
    points = tuple(f"p{i + 1}" for i in range(n_points))
    where = {DEPOT: (0.0, 0.0)} | {p: (rng.uniform(-20, 20), rng.uniform(3, 30)) for p in points}
    sources = [(rng.uniform(-20, 20), rng.uniform(3, 30)) for _ in range(2)]
    types = {"runner": (1.0, 1.0), "scutum": (1.6, 0.15)}  # (energy factor, risk factor)
    robots = tuple(
        (f"robot_{i}", "scutum" if (n_robots >= 3 and i == n_robots - 1) else "runner")
        for i in range(n_robots)
    )

    def heat(xy: tuple[float, float]) -> float:
        return sum(1.0 / (1.0 + (xy[0] - s[0]) ** 2 + (xy[1] - s[1]) ** 2) for s in sources)

    # Budget-aware scale: a robot serving its fair share of the points (at least one) uses ~60%
    # of its budget; per_point_pct is per visit.
    per_point_pct = 0.6 * (100 - min_battery_pct) * min(1.0, n_robots / n_points) / 3
    mean_len = 2 * sum(math.dist(where[DEPOT], where[p]) for p in points) / n_points
    e_per_m = 0.85 * per_point_pct / mean_len
    present = {t: f for t, f in types.items() if t in {rt for _, rt in robots}}
    places = [DEPOT, *points]
    raw_leg, raw_dwell = {}, {}
    for a in places:
        for b in places:
            if a != b:
                mid = ((where[a][0] + where[b][0]) / 2, (where[a][1] + where[b][1]) / 2)
                length = math.dist(where[a], where[b])
                raw_leg[(a, b)] = (length, length * (heat(where[a]) + heat(mid) + heat(where[b])))
    for p in points:
        raw_dwell[p] = 5.0 * heat(where[p])
    # Risk scale: runners alone on every point would use 1.2 x the team bound (0.8 x without a
    # scutum), so the bound binds for cheap allocations while the scutum can make safe ones.
    runners_only = sum(
        3 * (raw_leg[(DEPOT, p)][1] + raw_dwell[p] + raw_leg[(p, DEPOT)][1]) for p in points
    )
    risk_scale = (1.2 if "scutum" in present else 0.8) * max_risk / runners_only
    legs, dwell = {}, {}
    for rtype, (fe, fr) in present.items():
        for (a, b), (length, dose) in raw_leg.items():
            legs[(rtype, a, b)] = OptionCost(
                rtype,
                a,
                b,
                energy_pct=round(fe * e_per_m * length, 4),
                risk=round(fr * risk_scale * dose, 7),
                duration_s=round(length / 0.5, 2),
                success_prob=round(math.exp(-length / 20000.0), 6),
            )
        for p in points:
            dwell[(rtype, p)] = DwellCost(
                rtype,
                p,
                energy_pct=round(fe * 0.15 * per_point_pct, 4),
                risk=round(fr * risk_scale * raw_dwell[p], 7),
                duration_s=30.0,
            )
    return AbstractionTable(
        f"random_{n_robots}x{n_points}_s{seed}",
        points,
        robots,
        3,
        max_risk,
        min_battery_pct,
        legs,
        dwell,
        f"seed{seed}",
        "bench",
    )


def run_one(n_robots: int, n_points: int, encoding: str, resolution: float, multi: bool) -> dict:
    from amarl_sim.synthesis import synthesise

    table = random_table(n_robots, n_points)
    start = time.perf_counter()
    result = synthesise(
        table, encoding, battery_resolution_pct=resolution, multi_objective=multi, exact_check=False
    )
    wall = time.perf_counter() - start
    return {
        "states": result.states,
        "transitions": result.transitions,
        "choices": result.choices,
        "counters": len(result.model.battery_counters),
        "build_s": result.timings["build"],
        "check_s": result.timings["check"],
        "front_s": result.timings["front"],
        "multi_s": result.timings["multi"],
        "select_s": result.timings.get("envelope_search"),
        "selection": dict(result.allocation.selection) if result.allocation else None,
        "front_points": len(result.front),
        "feasible": result.feasible,
        "total_s": wall,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def _search(table, label: dict, **options) -> dict:
    """One envelope-aware search (``fitting_allocations``) timed: what it found and how far."""
    from amarl_sim.synthesis.candidates import fitting_allocations

    start = time.perf_counter()
    search = fitting_allocations(table, **options)
    wall = time.perf_counter() - start
    best = search.candidates[0] if search.candidates else None
    return {**label, "wall_s": wall, "nodes": search.nodes, "exhaustive": search.exhaustive,
            "fitting": search.fitting, "best_team_risk": best.team_risk if best else None}


def selection_limits(n_robots: int = 3, n_points: int = 10,
                     limits: tuple[int, ...] = (2_000, 10_000, 30_000)) -> list[dict]:
    """The envelope-aware search of one random table at several exactness limits
    (``candidates.MAX_EXACT_STATES``): its time, and the best allocation it finds."""
    table = random_table(n_robots, n_points)
    return [_search(table, {"robots": n_robots, "points": n_points, "max_exact_states": limit},
                    max_exact_states=limit, keep=16) for limit in limits]


def selection_bound(configs: tuple[tuple[int, int], ...] = ((4, 12), (6, 10))) -> list[dict]:
    """The envelope-aware search with branch and bound for the best 16 (what selection runs)
    against the full listing of every fitting allocation (what it ran before), under the same
    500,000-node cap: time, nodes, whether it finished, and the best allocation found."""
    out = []
    for n_robots, n_points in configs:
        table = random_table(n_robots, n_points)
        for keep in (16, None):
            label = {"robots": n_robots, "points": n_points,
                     "search": "best 16" if keep else "every fitting one"}
            out.append(_search(table, label, keep=keep))
    return out


def route_programme(points: tuple[int, ...] = (8, 10), visits: int = 3) -> list[dict]:
    """The envelope's route programme (``envelope.RouteCosts``) for one robot holding every
    point of a 2-robot random table: states, wall time, peak memory of numpy's arrays
    (tracemalloc), the worst route's risk, and the sound bound beyond the exact limit."""
    import tracemalloc

    from amarl_sim.synthesis.envelope import RouteCosts

    out = []
    for k in points:
        table = random_table(2, k)
        rid = table.robots[0][0]
        share = dict.fromkeys(table.points, visits)
        tracemalloc.start()
        start = time.perf_counter()
        costs = RouteCosts(table, rid, share, "risk", max, max_states=10**9)
        exact = costs.best("depot", (visits,) * k)[0]
        wall = time.perf_counter() - start
        peak = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
        bound = RouteCosts(table, rid, share, "risk", max, max_states=0).best(
            "depot", (visits,) * k)[0]
        out.append({"points": k, "visits": visits, "states": costs.states, "wall_s": wall,
                    "peak_mb": peak, "worst_risk": exact, "bound_risk": bound})
    return out


def run_capped(
    n_robots: int,
    n_points: int,
    encoding: str,
    resolution: float,
    multi: bool,
    cap_s: float,
    mem_gb: float,
) -> dict:
    return run_capped_call("benchmarks.synthesis_scaling", "run_one",
                           f"{n_robots}, {n_points}, {encoding!r}, {resolution!r}, {multi!r}",
                           cap_s, mem_gb=mem_gb, tail_chars=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="robots 2..3, points 4..6, cap 20 s")
    parser.add_argument("--cap", type=float, default=None, help="seconds per configuration")
    parser.add_argument("--mem-gb", type=float, default=8.0, help="address-space cap per run")
    parser.add_argument("--resolution", type=float, default=1.0, help="battery counter unit, %%")
    parser.add_argument("--multi", action="store_true", help="also run the multi-objective queries")
    parser.add_argument("--json", action="store_true", help="also write the rows as JSON")
    parser.add_argument("--out", default=str(RESULTS / "synthesis_scaling"), help="output stem")
    parser.add_argument(
        "--encodings",
        default="allocation,sortie,paper",
        help="comma-separated encodings to run (allocation, sortie, paper)",
    )
    parser.add_argument("--selection-only", action="store_true",
                        help="rerun the sections after the grid only (selection, route "
                        "programme), keeping the grid's rows of the results JSON")
    args = parser.parse_args()
    stem = Path(args.out)
    if args.selection_only:
        saved = json.loads(stem.with_suffix(".json").read_text())
        rows, meta = saved["rows"], saved["meta"]
    else:
        rows, meta = run_grid(args), None
    limits = [] if args.quick else selection_limits()
    bound = [] if args.quick else selection_bound()
    programme = [] if args.quick else route_programme()
    for row in limits + bound + programme:
        print(json.dumps(row), flush=True)
    stem.parent.mkdir(parents=True, exist_ok=True)
    meta = meta or {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cap_s": args.cap or (20.0 if args.quick else 60.0),
        "mem_gb": args.mem_gb,
        "resolution_pct": args.resolution,
        "multi": args.multi,
        "quick": args.quick,
        "cpus": os.cpu_count(),
    }
    if args.json or args.selection_only:
        stem.with_suffix(".json").write_text(json.dumps(
            {"meta": meta, "rows": rows, "selection_limits": limits, "selection_bound": bound,
             "route_programme": programme},
            indent=2))
    stem.with_suffix(".md").write_text(render(rows, meta, limits, bound, programme))
    print(f"wrote {stem.with_suffix('.md')}")


def run_grid(args: argparse.Namespace) -> list[dict]:
    """Every configuration of the grid, each in its own capped process."""
    robots = range(2, 4) if args.quick else range(2, 7)
    points = (4, 6) if args.quick else (4, 6, 8, 10, 12)
    cap = args.cap or (20.0 if args.quick else 60.0)
    rows = []
    for encoding in args.encodings.split(","):
        blocked: set[tuple[int, int]] = set()
        for r in robots:
            for k in points:
                if any(r >= br and k >= bk for br, bk in blocked):
                    rows.append(
                        {
                            "encoding": encoding,
                            "robots": r,
                            "points": k,
                            "status": "skipped (smaller one exceeded the cap)",
                        }
                    )
                    continue
                out = run_capped(r, k, encoding, args.resolution, args.multi, cap, args.mem_gb)
                row = {"encoding": encoding, "robots": r, "points": k, **out}
                rows.append(row)
                print(json.dumps(row), flush=True)
                if out["status"] != "ok":
                    blocked.add((r, k))
    return rows


def render(rows: list[dict], meta: dict, limits: list[dict] = (), bound: list[dict] = (),
           programme: list[dict] = ()) -> str:
    lines = [
        "# Synthesis scaling",
        "",
        f"`python benchmarks/synthesis_scaling.py{' --quick' if meta['quick'] else ''}` — seeded "
        f"random tables (V = 3), cap {meta['cap_s']:g} s and {meta['mem_gb']:g} GB per "
        f"configuration, battery counter unit {meta['resolution_pct']:g} %, multi-objective "
        f"queries {'on' if meta['multi'] else 'off'}; Python {meta['python']}, {meta['machine']}, "
        f"{meta.get('cpus', '?')} CPUs.",
        "Times in seconds: build = parse + build, check = C1-C3 (+ feasibility), front = "
        "weighted-sum front search incl. re-checks; select = the envelope-aware selection "
        "(`min-risk`: the branch-and-bound search over allocations and the Storm runs that "
        "verify its best; allocation encoding only), with the nodes it searched; peak = max "
        "RSS of the run's process.",
        "",
        "| encoding | robots | points | states | transitions | counters | build | check | front "
        "(points) | multi | select (nodes) | total | peak MB | status |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        if row.get("status") == "ok":
            lines.append(
                f"| {row['encoding']} | {row['robots']} | {row['points']} | {row['states']:,} | "
                f"{row['transitions']:,} | {row['counters']} | {row['build_s']:.2f} | "
                f"{row['check_s']:.2f} | {row['front_s']:.2f} ({row['front_points']}) | "
                f"{row['multi_s']:.2f} | {_select(row)} | {row['total_s']:.2f} | "
                f"{row['peak_rss_mb']:.0f} | "
                f"{'feasible' if row['feasible'] else 'infeasible'} |"
            )
        else:
            lines.append(
                f"| {row['encoding']} | {row['robots']} | {row['points']} | | | | | | | | | | "
                f"| {row['status']} |"
            )
    sections = (
        (limits, "The selection's exactness limit",
         "The envelope-aware search alone (`fitting_allocations(table, keep=16)`) on the "
         f"{limits[0]['robots'] if limits else ''} x {limits[0]['points'] if limits else ''} "
         "table above, at several limits on a share's exact envelope programme "
         "(`candidates.MAX_EXACT_STATES`, the default 10,000; a share over it gets the sound "
         "upper bound). Exact to more points, more allocations fit and the best can be better; "
         "the search costs more.",
         "exact up to (states)", lambda r: f"{r['max_exact_states']:,}"),
        (bound, "Branch and bound against the full listing",
         "The envelope-aware search as selection runs it (`keep=16`: branch and bound for the "
         "best 16 on the verified team risk) and as it ran before (`keep=None`: every fitting "
         "allocation listed), both capped at 500,000 nodes, on the tables above.",
         "robots × points | search", lambda r: f"{r['robots']} × {r['points']} | {r['search']}"),
    )
    for found, title, text, key, first in sections:
        if not found:
            continue
        cols = key.count("|") + 6
        lines += ["", f"## {title}", "", text, "",
                  f"| {key} | wall s | nodes | finished | fitting met | best team risk |",
                  "|" + "---|" * cols]
        for r in found:
            best = "none" if r["best_team_risk"] is None else f"{r['best_team_risk']:.4f}"
            lines.append(f"| {first(r)} | {r['wall_s']:.2f} | {r['nodes']:,} | "
                         f"{'yes' if r['exhaustive'] else 'no: the cap'} | {r['fitting']:,} | "
                         f"{best} |")
    if programme:
        lines += ["", "## The route programme", "",
                  "The envelope's programme (`envelope.RouteCosts`, solved in numpy for every "
                  "state) for one robot holding every point of a 2-robot random table, V = 3: "
                  "wall time and the peak of its arrays (tracemalloc), the worst route's risk, "
                  "and the sound upper bound a share gets beyond `envelope.MAX_ROUTE_STATES`.",
                  "", "| points | states | wall s | peak MB | worst risk | bound |",
                  "|---|---|---|---|---|---|"]
        for r in programme:
            lines.append(f"| {r['points']} | {r['states']:,} | {r['wall_s']:.2f} | "
                         f"{r['peak_mb']:.0f} | {r['worst_risk']:.4f} | {r['bound_risk']:.4f} |")
    return "\n".join(lines) + "\n"


def _select(row: dict) -> str:
    sel = row.get("selection") or {}
    if row.get("select_s") is None or "searched" not in sel:
        return ""
    return f"{row['select_s']:.2f} ({sel['searched']:,}{'' if sel.get('exhaustive') else ', stopped'})"


if __name__ == "__main__":
    main()

"""The compositional synthesis against the monolithic allocation encoding, and alone up to
8 robots x 32 points, on the seeded random tables of ``synthesis_scaling.py``.

Every run is ``synthesise(table, encoding)`` in its own subprocess under a time cap (peak RSS
from the child). Where both finish, the allocations are compared (points per robot, completed
and expected team risk).

    python benchmarks/synthesis_compositional.py             # the grid below
    python benchmarks/synthesis_compositional.py --quick     # 2 x 6, 3 x 8, 6 x 12 only
    python benchmarks/synthesis_compositional.py --repeat 3  # each compositional row 3 times

Results go to ``benchmarks/results/synthesis_compositional.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _common import cpu_model, run_capped_call  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
BOTH = ((2, 6), (3, 8), (4, 10), (4, 12), (5, 12), (6, 10))
ALONE = ((6, 12), (6, 16), (6, 24), (8, 24), (8, 32))


def run_one(n_robots: int, n_points: int, encoding: str) -> dict:
    import resource

    from amarl_sim.synthesis import synthesise
    from benchmarks.synthesis_scaling import random_table

    table = random_table(n_robots, n_points)
    start, cpu = time.perf_counter(), time.process_time()
    result = synthesise(table, encoding, multi_objective=False, exact_check=False)
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    a = result.allocation
    sel = dict(a.selection) if a else dict(getattr(result, "search", {}))
    return {
        "total_s": wall,
        "cpu_s": cpu,
        "states": result.states,
        "feasible": result.feasible,
        "allocation": {r.robot_id: list(r.points) for r in a.robots} if a else None,
        "completed_team_risk": a.completed_team_risk if a else None,
        "team_risk": a.team_risk if a else None,
        "requires_shield": a.requires_shield if a else None,
        "fallback": bool(sel.get("fallback")),
        "selection": sel,
        "timings": dict(result.timings),
        "robot_states": [c.states for c in getattr(result, "robots", ())],
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def run_capped(n_robots: int, n_points: int, encoding: str, cap_s: float) -> dict:
    return run_capped_call("benchmarks.synthesis_compositional", "run_one",
                           f"{n_robots}, {n_points}, {encoding!r}", cap_s)


def run_repeated(n_robots: int, n_points: int, cap_s: float, repeat: int) -> dict:
    """The compositional run ``repeat`` times: the row of the run of median wall time, with
    the median wall and CPU times and every run's; ``same_runs`` says whether every run chose
    the same allocation with the same search fields (a time budget that binds may not),
    ``same_allocation_runs`` whether every run chose the same allocation, and
    ``milp_solves_runs`` each run's fitting solves."""
    runs = [run_capped(n_robots, n_points, "compositional", cap_s) for _ in range(repeat)]
    failed = [x for x in runs if x["status"] != "ok"]
    if failed:
        return failed[0]
    order = sorted(range(len(runs)), key=lambda i: runs[i]["total_s"])
    row = dict(runs[order[len(runs) // 2]])
    if repeat > 1:
        row.update(
            total_s=statistics.median(x["total_s"] for x in runs),
            cpu_s=statistics.median(x["cpu_s"] for x in runs),
            total_s_runs=[x["total_s"] for x in runs], cpu_s_runs=[x["cpu_s"] for x in runs],
            same_runs=all((x["allocation"], x["selection"]) == (runs[0]["allocation"],
                                                                runs[0]["selection"])
                          for x in runs),
            same_allocation_runs=all(x["allocation"] == runs[0]["allocation"] for x in runs),
            milp_solves_runs=[x["selection"].get("milp_solves") for x in runs])
    return row


def _search_text(row: dict) -> str:
    sel = row.get("selection") or {}
    parts = []
    if "searched" in sel:
        milp = f", milp {sel['milp_solves']} solves" if "milp_solves" in sel else ""
        parts.append(f"fitting {sel['searched']:,}{milp}"
                     + (" (optimal)" if sel.get("exhaustive") else " (stopped)"))
    if "expected_searched" in sel:
        gap = sel.get("expected_gap")
        engine = ", milp" if "milp" in sel.get("expected_engine", "") else ""
        parts.append(f"expected {sel['expected_searched']:,}{engine}"
                     + ("" if sel.get("expected_exhaustive") else
                        f" (stopped, gap {gap:.4f})" if gap is not None else " (stopped)"))
    return "; ".join(parts)


def render(rows: list[dict], meta: dict) -> str:
    lines = [
        "# Compositional synthesis",
        "",
        f"`python benchmarks/synthesis_compositional.py` on {meta['cpu']} ({meta['cpus']} CPUs, "
        f"shared with other work, runs niced), Python {meta['python']}; the seeded random tables "
        f"of `synthesis_scaling.py` (V = 3, budgets and the risk bound binding); cap "
        f"{meta['cap_s']:g} s per run; `min-risk` selection, multi-objective queries off, no "
        "exact re-check. Compositional: the branch and bound (fitting allocations first, then "
        "the fallback's least expected risk; nodes each, 'stopped' = at its node limit, with the "
        "gap it states on the team risk), then each robot's own model and the team model "
        "restricted to the allocation built and checked by Storm.",
        "",
        "| robots × points | encoding | total s | CPU s | search s | nodes | "
        "team risk (completed) | fallback | robots' model states | peak MB | "
        "same as monolithic |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        key = f"{row['robots']} × {row['points']}"
        if row["status"] != "ok":
            lines.append(f"| {key} | {row['encoding']} | {row['status']} | | | | | | | | |")
            continue
        t = row["timings"]
        search = sum(v for k, v in t.items() if k.startswith("search") or k == "envelope_search")
        risk = "infeasible" if not row["feasible"] else f"{row['completed_team_risk']:.4f}"
        runs = row.get("total_s_runs")
        total = f"{row['total_s']:.2f}" + (
            f" (median of {len(runs)}: {', '.join(f'{x:.1f}' for x in runs)}"
            + ("" if row.get("same_runs", True) else
               "; another allocation in some run" if not row.get("same_allocation_runs", True)
               else "; the same allocation, MILP solves " + ", ".join(
                   str(x) for x in row.get("milp_solves_runs", ())))
            + ")"
            if runs else "")
        cpu = f"{row['cpu_s']:.2f}" if "cpu_s" in row else ""
        lines.append(
            f"| {key} | {row['encoding']} | {total} | {cpu} | {search:.2f} | "
            f"{_search_text(row) if row['encoding'] == 'compositional' else row['states']:} | "
            f"{risk} | {'yes' if row['fallback'] else 'no'} | "
            f"{', '.join(map(str, row['robot_states'])) or '-'} | {row['peak_rss_mb']:.0f} | "
            f"{row.get('same', '')} |")
    lines += ["", "Monolithic rows: the nodes column holds the model's states. Total s: wall "
              "time of `synthesise`; CPU s: its process time (Storm and HiGHS run in the "
              "process), the fairer figure on a shared machine.", ""]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--alone-only", action="store_true",
                        help="only the compositional rows beyond the monolithic encoding")
    parser.add_argument("--cap", type=float, default=300.0, help="seconds per run")
    parser.add_argument("--repeat", type=int, default=1,
                        help="runs of each compositional row (the median time is reported)")
    parser.add_argument("--out", default=str(RESULTS / "synthesis_compositional"))
    args = parser.parse_args()
    both = () if args.alone_only else ((2, 6), (3, 8)) if args.quick else BOTH
    alone = ((6, 12),) if args.quick else ALONE
    rows = []
    for r, k in both:
        mono = {"robots": r, "points": k, "encoding": "allocation",
                **run_capped(r, k, "allocation", min(args.cap, 120.0))}
        comp = {"robots": r, "points": k, "encoding": "compositional",
                **run_repeated(r, k, args.cap, args.repeat)}
        if mono["status"] == "ok" and comp["status"] == "ok":
            same = (mono["allocation"] == comp["allocation"]
                    and abs((mono["completed_team_risk"] or 0) - (comp["completed_team_risk"] or 0))
                    < 1e-9)
            comp["same"] = "yes" if same else "NO"
        rows += [mono, comp]
        print(json.dumps(mono), json.dumps(comp), sep="\n", flush=True)
    for r, k in alone:
        comp = {"robots": r, "points": k, "encoding": "compositional",
                **run_repeated(r, k, args.cap, args.repeat)}
        rows.append(comp)
        print(json.dumps(comp), flush=True)
    meta = {"cpu": cpu_model(), "cpus": __import__("os").cpu_count(),
            "python": platform.python_version(), "cap_s": args.cap, "repeat": args.repeat}
    stem = Path(args.out)
    stem.parent.mkdir(parents=True, exist_ok=True)
    stem.with_suffix(".json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    stem.with_suffix(".md").write_text(render(rows, meta))
    print(f"wrote {stem.with_suffix('.md')}")


if __name__ == "__main__":
    main()

"""The runtime monitor's false alarms, on the unchanged runs of the paper's grid.

A false alarm is an alarm in a run whose plant never changed. The grid's AMARL and AMARL-shield
runs (``amarl reproduce`` or ``amarl paper`` folders: 200 episodes each, noise on, learning
included) are such runs, and the monitor is a pure function of their option records
(``amarl_sim.runtime.monitor``): this replays it over every run's ``options.csv``, with the table
and the allocation the run was masked to, exactly as ``--monitor`` would have met them, and
counts the runs with an alarm, with a 95 % Clopper-Pearson upper bound on the rate per run.

Within a robot the options are replayed in the order it made them (its CUSUM streams only see
its own options); across robots, by their end times (``start_time_s`` + ``duration_s``; in
records of an earlier version, reconstructed from the durations), which only affects the
team's option counter in ``monitor.csv``.

    python benchmarks/monitor_false_alarms.py runs/map_c runs/map_a runs/map_b

Writes ``benchmarks/results/monitor_false_alarms.md`` and ``.json``. Target (issue "Runtime
assurance"): false alarms in at most 1 of 20 unchanged runs of 200 episodes.
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import sys
import tempfile
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

RESULTS = ROOT / "benchmarks" / "results"


def _table_of(run: Path) -> Path:
    """The abstraction table beside the allocation the run was masked to."""
    own = run / "abstraction.json"
    if own.is_file():
        return own
    cfg = json.loads((run / "config.json").read_text())
    alloc = Path(cfg["allocation_file"])
    candidates = [alloc.parent, run.parent.parent / "synthesis"]
    if not alloc.is_absolute():
        candidates.insert(0, run / alloc.parent)
    for folder in candidates:
        if (folder / "abstraction.json").is_file():
            return folder / "abstraction.json"
    raise FileNotFoundError(f"{run}: no abstraction.json beside its allocation")


def replay(run: Path) -> dict:
    """The monitor over one finished run's options: its alarms and options seen."""
    from amarl_sim.abstraction.table import AbstractionTable
    from amarl_sim.abstraction.team import LEG_FAILURES
    from amarl_sim.runtime.assurance import _allowed
    from amarl_sim.runtime.monitor import Monitor, episode_reports

    table = AbstractionTable.from_json(_table_of(run).read_text())
    alloc = json.loads((run / "allocation.json").read_text())
    allowed = _allowed(alloc)
    with tempfile.TemporaryDirectory(prefix="amarl_monitor_") as tmp:
        trace = Path(tmp) / "monitor.csv"
        monitor = Monitor(table, allowed, out=trace)
        episodes = episode_reports(run / "options.csv")
        for ep in sorted(episodes):
            monitor.new_episode(allowed)
            monitor.observe_episode(ep, episodes[ep])
        monitor.close()
        residuals: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
        with trace.open(newline="") as f:
            for row in csv.DictReader(f):
                if row["quantity"] in ("energy_pct", "risk") and row["z"] not in ("", None):
                    key = f"{row['robot']} ({row['robot_type']}) {row['quantity']}"
                    residuals[key][row["episode"]].append(float(row["z"]))
    return {
        # Per robot and quantity, the residuals of each episode (their correlation in one
        # episode is what the CUSUM's independence assumption leaves out).
        "residuals": {k: list(v.values()) for k, v in residuals.items()},
        "run": run.name,
        "episodes": len(episodes),
        "options": monitor.option,
        "alarms": [a.describe() for a in monitor.alarms],
        "over_route": monitor.over_route,
        # Options failed by the leg itself (what the success test counts): stalls, time limits.
        "leg_failures": sum(not o["success"] and o["reason"] in LEG_FAILURES
                            for rep in episodes.values() for r in rep["robots"].values()
                            for o in r["options"]),  # fmt: skip
    }


def residual_table(rows: list[dict]) -> list[str]:
    """Per map, robot and quantity: how much of the residuals' spread one episode shares.

    With independent residuals the mean of an episode's m residuals has variance var(z) / m;
    the measured variance of episode means beside it says how far they move together (the
    shared share rho solves var(mean) = var(z) (rho + (1 - rho) / m))."""
    pooled: dict[tuple[str, str], list[list[float]]] = defaultdict(list)
    for r in rows:
        for key, episodes in r["residuals"].items():
            pooled[(r["world"], key)] += [e for e in episodes if len(e) >= 2]
    lines = [
        "Residuals of unchanged runs, per robot and quantity (all runs of the map pooled): "
        "their variance, the mean number per episode, the variance of an episode's mean "
        "residual, what independence would give it, the shared share and the largest episode "
        "mean. A CUSUM with k = 1.5 and h = 10 alarms within one episode of m residuals whose "
        "mean is above 1.5 + 10 / m.",
        "",
        "| map | robot, quantity | var z | per episode | var of episode mean | if independent "
        "| shared share | largest episode mean |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for (world, key), episodes in sorted(pooled.items()):
        zs = [z for e in episodes for z in e]
        if len(episodes) < 2 or len(zs) < 3:
            continue
        m = statistics.fmean(len(e) for e in episodes)
        vz = statistics.pvariance(zs)
        means = [statistics.fmean(e) for e in episodes]
        vm = statistics.pvariance(means)
        rho = (vm - vz / m) / (vz - vz / m) if vz > 0 and m > 1 else 0.0
        lines.append(f"| {world} | {key} | {vz:.2f} | {m:.1f} | {vm:.2f} | {vz / m:.2f} | "
                     f"{rho:.2f} | {max(means):.2f} |")  # fmt: skip
    return lines + [""]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", help="reproduce folders (runs/map_c ...)")
    ap.add_argument("--results", default=str(RESULTS), help="folder for the .md and .json")
    args = ap.parse_args(argv)
    from amarl_sim.abstraction.confidence import clopper_pearson_upper
    from benchmarks.speed import code_state

    rows = []
    for folder in args.folders:
        runs = sorted(p.parent for p in Path(folder).glob("runs/*/options.csv"))
        for run in runs:
            cfg = json.loads((run / "config.json").read_text())
            if cfg.get("method") not in ("amarl", "amarl-shield"):
                continue  # RL has no table to compare with
            if not (run / "learner_state.json").is_file():
                continue  # not finished
            rec = replay(run)
            rec.update(world=cfg["world"], method=cfg["method"], learner=cfg["learner"])
            rows.append(rec)
            print(f"{run}: {len(rec['alarms'])} alarms in {rec['options']} options", flush=True)
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for r in rows:
        groups[(r["world"], r["method"])].append(r)
    total_runs = len(rows)
    alarmed = sum(bool(r["alarms"]) for r in rows)
    lines = [
        "# The runtime monitor on unchanged runs: false alarms",
        "",
        f"`python benchmarks/monitor_false_alarms.py {' '.join(args.folders)}` (commit "
        f"{code_state()['commit']}): "
        "the monitor (`amarl_sim.runtime.monitor`, default settings: CUSUM k = 1.5, h = 10) "
        "replayed over the option records of every AMARL and AMARL-shield run of the grid, "
        "whose plant never changed, with the table and allocation each run was masked to.",
        "",
        "| map | method | runs | episodes per run | options | leg failures | runs with an alarm | "
        "95 % upper bound, per run | alarms (episode, robot, quantity) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for (world, method), rs in sorted(groups.items()):
        k = sum(bool(r["alarms"]) for r in rs)
        eps = sorted({r["episodes"] for r in rs})
        listed = "; ".join(
            f"{r['run']}: " + ", ".join(f"{a['episode']} {a['robot']} {a['quantity']}"
                                        for a in r["alarms"])
            for r in rs if r["alarms"]
        ) or "-"  # fmt: skip
        lines.append(
            f"| {world} | {method} | {len(rs)} | {', '.join(map(str, eps))} | "
            f"{sum(r['options'] for r in rs):,} | {sum(r['leg_failures'] for r in rs)} | "
            f"{k} / {len(rs)} | "
            f"{clopper_pearson_upper(k, len(rs)):.1%} | {listed} |"
        )
    lines += [
        "",
        f"In all: {alarmed} of {total_runs} unchanged runs raised an alarm (95 % upper bound "
        f"{clopper_pearson_upper(alarmed, total_runs):.1%} per run; target: at most 1 in 20). "
        f"Leg failures (stalled, option time limit) in all their options: "
        f"{sum(r['leg_failures'] for r in rows)} of {sum(r['options'] for r in rows):,}.",
        "",
    ]
    lines += residual_table(rows)
    for r in rows:
        del r["residuals"]  # summarised above; the traces are the runs' own records
    out = Path(args.results)
    out.mkdir(parents=True, exist_ok=True)
    (out / "monitor_false_alarms.json").write_text(json.dumps(rows, indent=1) + "\n")
    text = "\n".join(lines)
    (out / "monitor_false_alarms.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

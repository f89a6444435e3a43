"""The runtime monitor's false alarms, on the unchanged runs of the paper's grid.

A false alarm is an alarm in a run whose plant never changed. The grid's AMARL and AMARL-shield
runs (``amarl reproduce`` or ``amarl paper`` folders: 200 episodes each, noise on, learning
included) are such runs, and the monitor is a pure function of their option records
(``amarl_sim.runtime.monitor``): this replays it over every run's ``options.csv``, with the table
and the allocation the run was masked to, exactly as ``--monitor`` would have met them, and
counts the runs with an alarm, with a 95 % Clopper-Pearson upper bound on the rate per run,
and the largest statistic any of them reached against the threshold. The RL runs of the same
folders are replayed too, against the map's synthesised table, as a harsher check the target
does not count: their routes are not masked (robots meet in doorways, drive every leg) and
``--monitor`` never runs on them.

Within a robot the options are replayed in the order it made them (its streams only see its
own options); across robots, by their end times (``start_time_s`` + ``duration_s``; in records
of an earlier version, reconstructed from the durations), which only affects the team's option
counter in ``monitor.csv``.

The monitor's model of unchanged residuals has one parameter from data, the share ``rho`` of
their variance one episode's options share (``MonitorConfig.shared``). Both sides of it are
measured here, per map, robot and quantity: in the learners' unchanged runs and in the team
calibration's held-out missions (read from the calibration cache, under the key the run's
table names; ``amarl synth <map>`` puts them there).

    python benchmarks/monitor_false_alarms.py runs/map_c runs/map_a runs/map_b

Writes ``benchmarks/results/monitor_false_alarms.md`` and ``.json``. Target (issue "Runtime
assurance"): false alarms in at most 1 of 20 unchanged runs of 200 episodes.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import sys
import tempfile
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks._common import staged_path, staged_text  # noqa: E402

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
    for folder in candidates:  # as trained, or gzipped as a benchmark's --stage keeps it
        found = staged_path(folder / "abstraction.json")
        if found is not None:
            return folder / "abstraction.json"
    raise FileNotFoundError(f"{run}: no abstraction.json beside its allocation")


def replay(run: Path, table_file: Path | None = None) -> dict:
    """The monitor over one finished run's options: its alarms, options seen, the largest
    energy and risk statistic reached, and per robot and quantity each episode's residuals."""
    from amarl_sim.abstraction.residuals import episode_residuals
    from amarl_sim.abstraction.table import AbstractionTable
    from amarl_sim.abstraction.team import LEG_FAILURES
    from amarl_sim.runtime.assurance import _allowed, _routes
    from amarl_sim.runtime.monitor import Monitor, episode_reports, mission_spreads

    table_text = staged_text(table_file or _table_of(run))
    table = AbstractionTable.from_json(table_text)
    # The held-out missions' residual variances bound the leg tests' v, as under --monitor.
    # and its mission spreads the drive legs' energy model, as under --monitor.
    calibration = json.loads(table_text).get("calibration", {})
    shares, spreads = calibration.get("residual_shares"), mission_spreads(calibration)
    allowed = routes = None
    if (run / "allocation.json").is_file() and table_file is None:
        alloc = json.loads((run / "allocation.json").read_text())
        # What --monitor is given: the masks' caps and the routes the legs' thresholds weigh.
        allowed, routes = _allowed(alloc), _routes(alloc)
    with tempfile.TemporaryDirectory(prefix="amarl_monitor_") as tmp:
        trace = Path(tmp) / "monitor.csv"  # its statistics: the largest one reached
        monitor = Monitor(table, allowed, out=trace, residual_shares=shares, routes=routes,
                          mission_spreads=spreads)
        options = staged_path(run / "options.csv")
        if options.suffix == ".gz":  # a staged run: its options unpacked beside the trace
            (Path(tmp) / "options.csv").write_text(staged_text(options))
            options = Path(tmp) / "options.csv"
        episodes = episode_reports(options)
        for ep in sorted(episodes):
            monitor.new_episode(allowed)
            monitor.observe_episode(ep, episodes[ep])
        monitor.close()
        with trace.open(newline="") as f:
            largest = max([0.0, *(float(r["statistic"]) for r in csv.DictReader(f)
                                  if r["quantity"] in ("energy_pct", "risk") and r["statistic"])])
    types = dict(table.robots)
    residuals = {f"{rid} ({types[rid]}) {q}": eps for (rid, q), eps in
                 episode_residuals(table, (episodes[ep] for ep in sorted(episodes))).items()}
    return {
        # Per robot and quantity, the residuals of each episode (how far they move together in
        # one episode is the monitor's shared share).
        "residuals": residuals,
        "run": run.name,
        "episodes": len(episodes),
        "options": monitor.option,
        "alarms": [a.describe() for a in monitor.alarms],
        "largest_statistic": largest,
        # The per-leg tests' (either side) and their threshold h_leg = ln(K E / alpha).
        "largest_leg_statistic": monitor.leg_largest,
        "leg_threshold": monitor.leg_h,
        "over_route": monitor.over_route,
        # Options failed by the leg itself (what the success test counts): stalls, time limits.
        "leg_failures": sum(not o["success"] and o["reason"] in LEG_FAILURES
                            for rep in episodes.values() for r in rep["robots"].values()
                            for o in r["options"]),
    }


def holdout_shares(folder: Path) -> dict[str, dict[str, float]] | None:
    """Per robot and quantity, the shared share of the residuals in the team calibration's
    held-out missions behind the folder's table (``None`` when they are not in the cache)."""
    from amarl_sim.abstraction.derive import residual_shares
    from amarl_sim.abstraction.table import AbstractionTable
    from amarl_sim.util.cachefile import cache_dir

    table_file = folder / "synthesis" / "abstraction.json"
    if staged_path(table_file) is None:
        return None
    text = staged_text(table_file)
    data = json.loads(text)
    key = data.get("provenance", {}).get("cache_key")
    samples = cache_dir() / "abstraction" / f"{data['world']}_{key}.json"
    if not key or not samples.is_file():
        return None
    table = AbstractionTable.from_json(text)
    types = dict(table.robots)
    shares = residual_shares(table, json.loads(samples.read_text()))
    return {f"{rid} ({types[rid]}) {q}": st for rid, qs in shares.items() for q, st in qs.items()}


def residual_table(rows: list[dict], held_out: dict[str, dict | None]) -> list[str]:
    """Per map, robot and quantity: how much of the residuals' spread one episode shares, in
    the learners' unchanged runs and in the calibration's held-out missions."""
    from amarl_sim.abstraction.residuals import shared_share
    from amarl_sim.runtime.monitor import MonitorConfig

    cfg = MonitorConfig()
    pooled: dict[tuple[str, str], list[list[float]]] = defaultdict(list)
    for r in rows:
        for key, episodes in r["residuals"].items():
            pooled[(r["world"], key)] += episodes
    lines = [
        "Residuals of unchanged runs, per robot and quantity (all runs of the map pooled): "
        "their variance, the mean number per episode, the shared share (one-way analysis of "
        "variance: the part of the variance that an episode's options share, "
        "`amarl_sim.abstraction.residuals.shared_share`) and the largest episode mean; beside them "
        "the same from the team calibration's held-out missions (n of them). The monitor "
        f"assumes a shared share of {cfg.shared}; with delta = {cfg.shift} and h = {cfg.h:g} an "
        f"episode whose residuals average below {cfg.shift / 2 + cfg.h * cfg.shared / cfg.shift:.2f} "
        "never raises an alarm, however many it has.",
        "",
        "| map | robot, quantity | var z | per episode | shared share | largest episode mean "
        "| held-out: n | shared share | largest mean |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for (world, key), episodes in sorted(pooled.items()):
        st = shared_share(episodes)
        if st["n"] < 3:
            continue
        ho = (held_out.get(world) or {}).get(key)
        ho_cells = (f"{ho['n']} | {ho['shared']:.2f} | {ho['largest_mean']:.2f}"
                    if ho and ho["n"] >= 3 else "- | - | -")
        lines.append(f"| {world} | {key} | {st['var']:.2f} | {st['per_episode']:.1f} | "
                     f"{st['shared']:.2f} | {st['largest_mean']:.2f} | {ho_cells} |")
    return lines + [""]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", help="reproduce folders (runs/map_c ...)")
    ap.add_argument("--results", default=str(RESULTS), help="folder for the .md and .json")
    args = ap.parse_args(argv)
    from amarl_sim.abstraction.confidence import clopper_pearson_upper
    from amarl_sim.experiments.paper_grid import PAPER_LEARNERS
    from amarl_sim.runtime.monitor import MonitorConfig
    from benchmarks.speed import code_state

    mcfg = MonitorConfig()
    rows, harsher, held_out = [], [], {}
    for folder in map(Path, args.folders):
        runs = sorted({p.parent for p in folder.glob("runs/*/options.csv*")})
        for run in runs:
            cfg = json.loads((run / "config.json").read_text())
            staged = (run / "options.csv.gz").is_file()  # kept by a benchmark's --stage
            if not (staged or (run / "learner_state.json").is_file()):
                continue  # not finished
            grid = PAPER_LEARNERS.get(Path(str(cfg["world"])).stem.upper())
            if grid is not None and cfg["learner"] not in grid:
                # A run of another learner left in a paper grid's folder (a deep run, an
                # experiment): not the grid's, so not counted among its unchanged runs.
                print(f"{run}: skipped, learner {cfg['learner']} is not the paper grid's "
                      f"({', '.join(grid)})", flush=True)
                continue
            held_out.setdefault(cfg["world"], holdout_shares(folder))
            if cfg.get("method") in ("amarl", "amarl-shield"):
                rec = replay(run)
                rows.append(rec)
            elif staged_path(folder / "synthesis" / "abstraction.json") is not None:
                rec = replay(run, folder / "synthesis" / "abstraction.json")
                del rec["residuals"]
                harsher.append(rec)
            else:
                continue
            rec.update(world=cfg["world"], method=cfg["method"], learner=cfg["learner"])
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
        "the monitor (`amarl_sim.runtime.monitor`, default settings: the shift looked for "
        f"delta = {mcfg.shift}, shared share rho = {mcfg.shared}, threshold h = {mcfg.h:g}, "
        f"clip {mcfg.z_clip:g}) "
        "replayed over the option records of every AMARL and AMARL-shield run of the grid, "
        "whose plant never changed, with the table and allocation each run was masked to.",
        "",
        "| map | method | runs | episodes per run | options | leg failures | runs with an alarm | "
        "95 % upper bound, per run | largest statistic (h) | largest leg statistic (h_leg) | "
        "alarms (episode, robot, quantity) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (world, method), rs in sorted(groups.items()):
        k = sum(bool(r["alarms"]) for r in rs)
        eps = sorted({r["episodes"] for r in rs})
        listed = "; ".join(
            f"{r['run']}: " + ", ".join(f"{a['episode']} {a['robot']} {a['quantity']}"
                                        + (f" {a['leg']}" if a.get("leg") else "")
                                        for a in r["alarms"])
            for r in rs if r["alarms"]
        ) or "-"
        lines.append(
            f"| {world} | {method} | {len(rs)} | {', '.join(map(str, eps))} | "
            f"{sum(r['options'] for r in rs):,} | {sum(r['leg_failures'] for r in rs)} | "
            f"{k} / {len(rs)} | "
            f"{clopper_pearson_upper(k, len(rs)):.1%} | "
            f"{max(r['largest_statistic'] for r in rs):.1f} ({mcfg.h:g}) | "
            f"{max(r['largest_leg_statistic'] for r in rs):.1f} "
            f"({min(r['leg_threshold'] for r in rs):.1f}) | {listed} |"
        )
    lines += [
        "",
        f"In all: {alarmed} of {total_runs} unchanged runs raised an alarm (95 % upper bound "
        f"{clopper_pearson_upper(alarmed, total_runs):.1%} per run; target: at most 1 in 20). "
        f"Leg failures (stalled, option time limit) in all their options: "
        f"{sum(r['leg_failures'] for r in rows)} of {sum(r['options'] for r in rows):,}.",
        "",
    ]
    if harsher:
        k = sum(bool(r["alarms"]) for r in harsher)
        listed = "; ".join(
            f"{r['run']}: " + ", ".join(f"{a['episode']} {a['robot']} {a['quantity']}"
                                        for a in r["alarms"])
            for r in harsher if r["alarms"]
        ) or "none"
        lines += [
            f"The harsher check, not counted in the target: the grid's {len(harsher)} RL runs "
            f"(unmasked routes) replayed against their map's table: {k} of {len(harsher)} "
            f"raised an alarm (95 % upper bound {clopper_pearson_upper(k, len(harsher)):.1%}); "
            f"largest statistic {max(r['largest_statistic'] for r in harsher):.1f}; alarms: "
            f"{listed}.",
            "",
        ]
    lines += residual_table(rows, held_out)
    for r in rows:
        del r["residuals"]  # summarised above; the traces are the runs' own records
    out = Path(args.results)
    out.mkdir(parents=True, exist_ok=True)
    (out / "monitor_false_alarms.json").write_text(
        json.dumps({"settings": dataclasses.asdict(mcfg), "runs": rows, "rl_runs": harsher,
                    "held_out_shares": held_out}, indent=1) + "\n")
    text = "\n".join(lines)
    (out / "monitor_false_alarms.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

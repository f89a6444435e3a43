"""How big each plant change of the runtime benchmark is, leg by leg, and how many options on
the legs it affects the monitor needs to alarm.

``benchmarks/runtime_assurance.py`` counts the options of the whole fleet from a change to the
first alarm. The monitor's target (issue 29) is stated per leg: *for any change that raises an
affected leg's mean cost by at least 3 of its calibration standard deviations, the median alarm
within 10 options on the affected legs*. This reads that benchmark's run folders and measures
both sides of it:

- **How big the change is, per entry** (a leg or an inspection of a robot): in the run
  *without* the monitor (the same seed: its plant is the monitored run's until the first
  alarm, and it is never re-synthesised), each option's standardised residuals against the
  run's table (``abstraction.residuals.option_residuals``: ``z = (measured - mean) / sd``, the
  monitor's own), and per (robot, entry, quantity) the mean ``z`` after the change less the
  mean before it: the shift in calibration standard deviations, which cancels the entry's own
  bias on the table. An entry is *affected* where its energy or risk shifts up by at least
  ``--sd`` (3) with at least ``--min-options`` (3) options after the change.
- **How fast the monitor alarms on them**: in the run *with* the monitor, the options from the
  change (``runtime.json``'s ``change_at_option``) to its first alarm that drove an affected
  entry of their robot (``monitor.csv``'s rows).

    python benchmarks/runtime_affected.py --runs runs/publish/results/runtime_assurance/runs

Results: ``benchmarks/results/runtime_affected.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import statistics
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for _p in (ROOT, ROOT / "benchmarks"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

from _common import git_commit, staged_path, staged_text  # noqa: E402

from amarl_sim.abstraction.residuals import entry_name, option_residuals  # noqa: E402
from amarl_sim.abstraction.table import AbstractionTable  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
QUANTITIES = ("energy_pct", "risk")


def entry_shifts(run: Path, change: int) -> dict[tuple[str, str, str], dict]:
    """(robot, entry name, quantity) -> the mean z before and after episode ``change`` of a
    run's options against its table, their counts and the shift (after - before)."""
    own = run / "abstraction.json"  # a staged run keeps its own only where it is not the map's
    table = AbstractionTable.from_json(staged_text(
        own if staged_path(own) else run.parent / "synthesis" / "abstraction.json"))
    zs: dict[tuple[str, str, str], tuple[list[float], list[float]]] = defaultdict(
        lambda: ([], []))
    for o in csv.DictReader(io.StringIO(staged_text(run / "options.csv"), newline="")):
        if not int(o["success"]) or o["origin"] == o["target"]:
            continue
        late = int(o["episode"]) >= change
        for key, q, _, _, _, z in option_residuals(table, o["robot_type"], o):
            if q in QUANTITIES:
                zs[(o["robot"], entry_name(key), q)][late].append(z)
    out = {}
    for k, (before, after) in zs.items():
        if before and after:
            out[k] = {"before": statistics.fmean(before), "after": statistics.fmean(after),
                      "n_before": len(before), "n_after": len(after),
                      "shift": statistics.fmean(after) - statistics.fmean(before)}
    return out


def options_to_alarm(run: Path, affected: set[tuple[str, str]]) -> dict:
    """Options from the change to the first alarm of a monitored run: all of them, and those
    that drove an affected (robot, entry)."""
    summary = json.loads((run / "runtime.json").read_text())
    start = summary.get("change_at_option")
    alarms = [a for a in summary.get("alarms", []) if "options_since_change" in a]
    first = min((a["option"] for a in alarms), default=None)
    if start is None:
        return {"options_all": None, "options_affected": None, "alarm": False, "flagged": [],
                "replanned": False}
    seen_all, seen_affected = set(), set()
    for r in csv.DictReader(io.StringIO(staged_text(run / "monitor.csv"), newline="")):
        i = int(r["option"])
        if i <= start or (first is not None and i > first):
            continue
        seen_all.add(i)
        if (r["robot"], r["leg"]) in affected:
            seen_affected.add(i)
    return {"options_all": len(seen_all) if first is not None else None,
            "options_affected": len(seen_affected) if first is not None else None,
            "alarm": first is not None, "replanned": summary.get("replanned") is not None,
            "flagged": sorted({f for a in alarms for f in a["flagged"]})}


def measure(runs: Path, change: int, sd: float, min_options: int) -> dict:
    """Per map and scenario: the affected entries per seed and the options to the alarm."""
    out: dict = {}
    for world_dir in sorted(p for p in runs.iterdir() if p.is_dir()):
        world = world_dir.name.removeprefix("map_").upper()
        by_scenario: dict[str, list[dict]] = defaultdict(list)
        for off in sorted(world_dir.glob("*__off__seed*")):
            scenario, _, seed = off.name.split("__")
            on = world_dir / f"{scenario}__monitor__{seed}"
            if not (on / "runtime.json").is_file() or staged_path(off / "options.csv") is None:
                continue
            shifts = entry_shifts(off, change)
            affected = {(rid, name) for (rid, name, q), s in shifts.items()
                        if s["shift"] >= sd and s["n_after"] >= min_options}
            largest = max(shifts.items(), key=lambda kv: kv[1]["shift"], default=None)
            by_scenario[scenario].append({
                "seed": int(seed.removeprefix("seed")),
                "affected_entries": sorted(f"{rid} {name}" for rid, name in affected),
                "largest_shift": None if largest is None else {
                    "entry": f"{largest[0][0]} {largest[0][1]} {largest[0][2]}",
                    "shift_sd": round(largest[1]["shift"], 2), "n_after": largest[1]["n_after"]},
                **options_to_alarm(on, affected),
            })
        out[world] = dict(by_scenario)
    return out


def _median(values: list) -> float | None:
    vals = [v for v in values if v is not None]
    return statistics.median(vals) if vals else None


def report(res: dict) -> str:
    a = res["args"]
    lines = [
        "# The runtime benchmark's changes, leg by leg: how big, and how fast the monitor saw them",
        "",
        f"`python benchmarks/runtime_affected.py --runs {a['runs']} --change {a['change']} --sd "
        f"{a['sd']:g} --min-options {a['min_options']}` at commit {res['commit']}, over the run "
        "folders of `benchmarks/runtime_assurance.py` (AMARL with the shield, Independent-Q, "
        "noise on, 40 episodes, the change from episode 15; 5 seeds).",
        "",
        "An entry (a leg or an inspection of one robot) is *affected* where, in the run without "
        f"the monitor, its energy or risk residuals' mean rose by at least {a['sd']:g} "
        "calibration standard deviations from before the change to after it (at least "
        f"{a['min_options']} options after). *Options to the alarm*: in the run with the "
        "monitor, from the change to the first alarm, all of the fleet's and those on an "
        "affected entry of their robot. The target: median within 10 options on the affected "
        "legs, for changes of at least 3 standard deviations. (A shut door is re-planned when it "
        "shuts and the table told at once; a robot lost to its battery or dose alarms at that "
        "option by rule: neither is the test's to detect.)",
        "",
    ]
    for world, scenarios in res["maps"].items():
        lines += [f"## Map {world}", "",
                  "| scenario | seeds with an affected entry | affected entries (median per "
                  "seed) | largest shift, sd (per seed) | alarmed | options to the alarm: "
                  "affected legs, median (per seed) | all options, median | target |",
                  "|---|---|---|---|---|---|---|---|"]
        for scenario, seeds in scenarios.items():
            with_aff = [s for s in seeds if s["affected_entries"]]
            shifts = ", ".join("-" if s["largest_shift"] is None else
                               f"{s['largest_shift']['shift_sd']:.1f}" for s in seeds)
            per = ", ".join("-" if not s["alarm"] else str(s["options_affected"])
                            for s in with_aff) or "-"
            med_aff = _median([s["options_affected"] for s in with_aff if s["alarm"]])
            med_all = _median([s["options_all"] for s in seeds if s["alarm"]])
            if all(s["replanned"] for s in seeds):
                target = "re-planned at the change: the table is told, no alarm is needed"
            elif not with_aff:
                target = "no leg shifted by 3 sd: outside it"
            elif med_aff is None:
                target = "NOT met: no alarm"
            else:
                target = "met" if med_aff <= 10 else "NOT met"
            lines.append(
                f"| {scenario} | {len(with_aff)} / {len(seeds)} | "
                f"{_median([len(s['affected_entries']) for s in seeds]) or 0:g} | {shifts} | "
                f"{sum(s['alarm'] for s in seeds)} / {len(seeds)} | "
                f"{'-' if med_aff is None else f'{med_aff:g}'} ({per}) | "
                f"{'-' if med_all is None else f'{med_all:g}'} | {target} |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", required=True, help="runtime_assurance.py's runs folder")
    ap.add_argument("--change", type=int, default=15, help="the change's episode")
    ap.add_argument("--sd", type=float, default=3.0, help="the shift that makes an entry affected")
    ap.add_argument("--min-options", type=int, default=3)
    ap.add_argument("--out", default=str(RESULTS / "runtime_affected"), help="output stem")
    args = ap.parse_args(argv)
    runs = Path(args.runs)
    if not runs.is_dir():
        ap.error(f"--runs {runs}: no such folder (run benchmarks/runtime_assurance.py first)")
    res = {"args": vars(args), "commit": git_commit(),
           "maps": measure(runs, args.change, args.sd, args.min_options)}
    stem = Path(args.out)
    stem.parent.mkdir(parents=True, exist_ok=True)
    stem.with_suffix(".json").write_text(json.dumps(res, indent=1) + "\n")
    stem.with_suffix(".md").write_text(report(res))
    print(report(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""How long the whole paper takes, from the records of a finished ``amarl paper`` folder.

Reads every run's ``episodes.csv`` (the wall time of each episode, measured inside the run
while the other workers ran), the folder's ``grid.log`` (when the sweep started and ended) and,
if given, the ``/usr/bin/time -v`` output of the command itself, and writes
``benchmarks/results/paper_speed.md`` (and ``.json``): per map and method the runs, episodes,
worker-minutes spent in episodes and the median seconds per episode; the sweep's wall time and
how well it kept the workers busy; the preparation before it (path planning, the team
calibrations, the synthesis); and the whole command against the 30-minute target. With
``--against docs/results`` it also says whether the run made the published records again: each
map's runs bundled as ``amarl report --publish`` bundles them (``experiments.records.bundle``,
deterministic bytes) and compared with the published ``episodes.csv.gz``.

    /usr/bin/time -v amarl paper --seeds 5 --workers 2 --out runs/paper 2> time.log
    python benchmarks/paper_speed.py runs/paper --time-log time.log --against docs/results \
        --commit $(git rev-parse --short HEAD)
"""

from __future__ import annotations

import argparse
import json
import platform
import re
import statistics
from collections import defaultdict
from datetime import datetime
from pathlib import Path

from amarl_sim.experiments.records import bundle, read_bundle
from amarl_sim.experiments.report import read_episodes

#: The issue's target for the whole paper at 5 seeds on the 2-core machine.
TARGET_MINUTES = 30.0
_STAMP = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d) (.*)$")


def sweep_span(grid_log: Path) -> tuple[float, int, int] | None:
    """(wall seconds from the sweep's first line to 'every run finished', runs in the grid,
    runs it ran), or None when the log does not show a finished sweep."""
    start = end = None
    total = ran = 0
    for line in grid_log.read_text().splitlines():
        m = _STAMP.match(line)
        if not m:
            continue
        t = datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S")
        text = m.group(2)
        head = re.match(r"sweep: (\d+) runs, (\d+) to run", text)
        if head:
            start, end = t, None  # a resumed sweep: the last start counts
            total, ran = int(head.group(1)), int(head.group(2))
        elif text.startswith("sweep: every run finished") and start is not None:
            end = t
    if start is None or end is None:
        return None
    return (end - start).total_seconds(), total, ran


def time_log(path: Path) -> dict[str, float]:
    """Wall seconds and peak memory from ``/usr/bin/time -v`` output."""
    out: dict[str, float] = {}
    for line in path.read_text(errors="replace").splitlines():
        line = line.strip()
        if line.startswith("Elapsed (wall clock) time"):
            clock = line.rsplit(" ", 1)[-1].split(":")
            secs = 0.0
            for part in clock:
                secs = 60 * secs + float(part)
            out["wall_s"] = secs
        elif line.startswith("Maximum resident set size"):
            out["peak_rss_gb"] = int(line.rsplit(" ", 1)[-1]) / 1024**2
        elif line.startswith("User time"):
            out["user_s"] = float(line.rsplit(" ", 1)[-1])
        elif line.startswith("System time"):
            out["system_s"] = float(line.rsplit(" ", 1)[-1])
    return out


def same_records(folder: Path, published: Path) -> dict[str, dict[str, object]]:
    """Per map folder of ``published``: whether this run's bundled records are the same bytes
    (and if not, how many records differ)."""
    out: dict[str, dict[str, object]] = {}
    for pub in sorted(published.glob("map_*/episodes.csv.gz")):
        mine = folder / pub.parent.name
        if not (mine / "runs").is_dir():
            out[pub.parent.name] = {"same": False, "note": "not in this run"}
            continue
        ours = bundle(mine)  # the bytes --publish would write
        if ours.read_bytes() == pub.read_bytes():
            out[pub.parent.name] = {"same": True, "records": len(read_bundle(pub))}
        else:
            a, b = read_bundle(ours), read_bundle(pub)
            differ = sum(x != y for x, y in zip(a, b, strict=False)) + abs(len(a) - len(b))
            out[pub.parent.name] = {"same": False, "records": len(b), "differ": differ}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", help="an amarl paper output folder (map_c/, map_a/, map_b/)")
    ap.add_argument("--workers", type=int, default=2, help="the command's --workers")
    ap.add_argument("--time-log", type=Path, help="/usr/bin/time -v output of the command")
    ap.add_argument("--commit", default="", help="the commit the command ran at")
    ap.add_argument("--against", type=Path, help="published results to compare the records with")
    ap.add_argument("--out", default="benchmarks/results/paper_speed")
    args = ap.parse_args()
    folder = Path(args.folder)

    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    runs: dict[tuple[str, str], int] = defaultdict(int)
    for csv_path in sorted(folder.glob("map_*/runs/*/episodes.csv")):
        world, method, _learner, _seed = csv_path.parent.name.split("__")
        groups[(world, method)].extend(read_episodes(csv_path))
        runs[(world, method)] += 1
    if not groups:
        raise SystemExit(f"{folder}: no map_*/runs/*/episodes.csv (not an amarl paper folder)")
    rows = []
    for (world, method), eps in sorted(groups.items()):
        rows.append({
            "map": world, "method": method, "runs": runs[(world, method)], "episodes": len(eps),
            "worker_min": sum(e["wall_time_s"] for e in eps) / 60,
            "median_s_per_episode": statistics.median(e["wall_time_s"] for e in eps),
            "median_sim_s_per_episode": statistics.median(e["sim_time_s"] for e in eps),
        })
    worker_min = sum(r["worker_min"] for r in rows)
    span = sweep_span(folder / "grid.log") if (folder / "grid.log").exists() else None
    timing = time_log(args.time_log) if args.time_log else {}

    lines = [
        "# The whole paper: how long it takes",
        "",
        f"`python benchmarks/paper_speed.py {args.folder}"
        + (f" --time-log {args.time_log}" if args.time_log else "")
        + "`: the records of `amarl paper` in that folder"
        + (f", made at commit {args.commit}" if args.commit else "")
        + f", {args.workers} worker processes, {platform.processor() or platform.machine()}, "
        "2 cores. Each run timed its episodes while the other worker ran.",
        "",
        "| map | method | runs | episodes | worker-minutes in episodes | median s / episode "
        "| median simulated s / episode |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['map']} | {r['method']} | {r['runs']} | {r['episodes']} | "
            f"{r['worker_min']:.1f} | {r['median_s_per_episode']:.2f} | "
            f"{r['median_sim_s_per_episode']:.0f} |"
        )
    lines += [
        f"| all | | {sum(r['runs'] for r in rows)} | {sum(r['episodes'] for r in rows)} | "
        f"{worker_min:.1f} | | |",
        "",
        f"Episodes alone: {worker_min:.1f} worker-minutes, {worker_min / args.workers:.1f} "
        f"minutes of wall time on {args.workers} workers kept busy.",
    ]
    summary: dict = {"rows": rows, "episode_worker_min": worker_min, "workers": args.workers}
    if span:
        wall_s, total, ran = span
        summary.update(sweep_wall_s=wall_s, sweep_runs=total, sweep_ran=ran)
        if ran < total:
            lines.append(
                f"The sweep (`grid.log`) ran {ran} of its {total} runs (the others were done "
                f"before) in {wall_s / 60:.1f} minutes: not the whole paper's time."
            )
        else:
            busy = worker_min / (args.workers * wall_s / 60)
            summary["sweep_busy"] = busy
            lines.append(
                f"The sweep (`grid.log`, all {total} runs) took {wall_s / 60:.1f} minutes: the "
                f"workers spent {100 * busy:.0f} % of it in episodes (the rest: starting "
                "processes, loading plants, writing records, and the last run alone)."
            )
    if "wall_s" in timing:
        total_min = timing["wall_s"] / 60
        summary.update(command=timing, target_min=TARGET_MINUTES)
        verdict = "met" if total_min <= TARGET_MINUTES else "NOT met"
        if span and span[1] == span[2]:
            lines.append(
                f"Before the sweep (path planning, the three team calibrations, the syntheses): "
                f"{(timing['wall_s'] - span[0]) / 60:.1f} minutes."
            )
        lines += [
            "",
            f"**The whole command took {total_min:.1f} minutes** of wall time "
            f"(peak memory {timing.get('peak_rss_gb', float('nan')):.1f} GB; target <= "
            f"{TARGET_MINUTES:.0f} minutes: {verdict}"
            + (
                f"; it would take {total_min / TARGET_MINUTES:.1f} times the speed)."
                if total_min > TARGET_MINUTES else ")."
            ),
        ]
    if args.against:
        same = same_records(folder, args.against)
        summary["against"] = {"published": str(args.against), "maps": same}
        lines += ["", f"Against the published records in `{args.against}`:", ""]
        for name, r in same.items():
            if r["same"]:
                lines.append(f"- {name}: the same bytes ({r['records']:,} records)")
            else:
                lines.append(f"- {name}: DIFFERENT ({r.get('differ', '?')} of "
                             f"{r.get('records', '?')} records; {r.get('note', '')})")
    Path(args.out + ".md").write_text("\n".join(lines) + "\n")
    Path(args.out + ".json").write_text(json.dumps(summary, indent=2) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

"""Training speed, from the records of a finished ``amarl reproduce`` folder.

Reads every run's ``episodes.csv`` (wall time per episode, as measured inside the run) and
writes ``benchmarks/results/training_speed.md``: per learner and method, the median wall time
per episode and per 100 episodes, the simulated time per episode, and the real-time factor.
The runs measure themselves while they run side by side, so the figures are those of
``--workers`` processes sharing the machine.

    python benchmarks/training_speed.py runs/map_c [--workers 2] [--total-wall-s 1234]

``--total-wall-s``: the wall time of the whole ``amarl reproduce`` command (``/usr/bin/time``),
quoted against the 15-minute target.
"""

from __future__ import annotations

import argparse
import platform
import statistics
from collections import defaultdict
from pathlib import Path

from amarl_sim.experiments.report import read_episodes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", help="an amarl reproduce output folder")
    ap.add_argument(
        "--workers", type=int, default=2, help="workers the runs shared the machine with"
    )
    ap.add_argument("--out", default="benchmarks/results/training_speed.md")
    ap.add_argument("--total-wall-s", type=float, help="wall time of the reproduce command")
    args = ap.parse_args()
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for csv_path in sorted(Path(args.folder, "runs").glob("*/episodes.csv")):
        _, method, learner, _ = csv_path.parent.name.split("__")
        groups[(learner, method)].extend(read_episodes(csv_path))
    lines = [
        "# Training speed",
        "",
        f"From the records of `{args.folder}` ({args.workers} worker processes on "
        f"{platform.processor() or platform.machine()}, 2 cores; each run timed itself while "
        "the others ran). Medians over all episodes of all seeds.",
        "",
        "| learner | method | episodes | wall s / episode | wall s / 200 episodes | "
        "simulated s / episode | real-time factor |",
        "|---|---|---|---|---|---|---|",
    ]
    for (learner, method), eps in sorted(groups.items()):
        wall = statistics.median(e["wall_time_s"] for e in eps)
        sim = statistics.median(e["sim_time_s"] for e in eps)
        lines.append(
            f"| {learner} | {method} | {len(eps)} | {wall:.2f} | {200 * wall:.0f} | {sim:.0f} "
            f"| {sim / wall:.0f}x |"
        )
    runs = len(list(Path(args.folder, "runs").glob("*/episodes.csv")))
    episodes = sum(len(eps) for eps in groups.values())
    lines += ["", f"{runs} runs, {episodes} episodes in all."]
    if args.total_wall_s:
        m = args.total_wall_s / 60
        verdict = "met" if m <= 15 else "NOT met"
        lines.append(
            f"The whole `amarl reproduce` command took {m:.1f} minutes of wall time "
            f"({args.workers} workers; target <= 15 minutes: {verdict})."
        )
    Path(args.out).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

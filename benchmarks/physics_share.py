"""How much of the paper's time is Bullet's physics step, and so what no work on the rest can win.

For every (map, method) group of the paper's grid, one learner's training run of ``--episodes``
episodes (seed 0, noise on, in this process, the first learner of the map) runs with
``pybullet.stepSimulation`` timed call by call. The share of the episodes' time spent in it,
applied to the worker-minutes that ``benchmarks/paper_speed.py`` measured for the group, gives
the group's physics-only time: what the episodes would cost with a control loop, learner and
recorder that cost nothing. Summed over the grid and spread over the workers, it is the floor
under the whole paper on this machine for this plant, to set against the 30-minute target; the
same for ``amarl reproduce C`` (RL and AMARL, the paper's three learners) against 15 minutes.

    python benchmarks/physics_share.py --episodes 20

The share is a ratio of two times measured in the same run, so other jobs on the machine move
it less than they move either time. The run is ``training_floor.measure_training``'s: its
timer's own cost per step is measured and taken out of the episodes' time.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _common import python_loop_only  # noqa: E402
from training_floor import measure_training  # noqa: E402

from amarl_sim.experiments.paper_grid import PAPER_GRID  # noqa: E402

METHODS = ("rl", "amarl", "amarl-shield")
#: The whole paper at 5 seeds on 2 cores, and ``amarl reproduce C`` (issues 13 and 11).
PAPER_TARGET_MIN, REPRODUCE_C_TARGET_MIN = 30.0, 15.0


def measure(world: str, learner: str, fleet: str, method: str, episodes: int) -> dict:
    """One run's episodes timed whole and in the physics step (``training_floor``'s timed
    training run, the timer's own cost taken out)."""
    row = measure_training(world, learner, fleet, method, episodes)
    row.pop("records")
    return {**row, "share": row["step_s"] / row["episode_s"],
            "steps_per_s": row["steps"] / row["step_s"]}


def main(argv: list[str] | None = None) -> int:
    python_loop_only()  # this benchmark times the Python loop's own calls
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=20, help="episodes per group (default 20)")
    ap.add_argument("--paper-speed", default=str(ROOT / "benchmarks/results/paper_speed.json"),
                    help="paper_speed.py's JSON: the worker-minutes of each group")
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/physics_share"),
                    help="output stem (.md and .json)")
    ap.add_argument("--cpu", type=int, default=0, help="pin to this core (-1: leave it)")
    args = ap.parse_args(argv)
    if args.cpu >= 0 and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {args.cpu})
    paper = json.loads(Path(args.paper_speed).read_text())
    worker_min = {(r["map"], r["method"]): r["worker_min"] for r in paper["rows"]}
    load0 = os.getloadavg()
    rows = []
    for world, (learners, fleet) in PAPER_GRID.items():
        for method in METHODS:
            row = measure(world, learners[0], fleet, method, args.episodes)
            row["paper_worker_min"] = worker_min[(world, method)]
            row["physics_worker_min"] = row["paper_worker_min"] * row["share"]
            rows.append(row)
            print(f"{world} {method:12} {row['share']:.2f} of {row['episode_s']:.1f} s in the "
                  f"physics step", file=sys.stderr)
    workers = paper["workers"]
    episodes_min = sum(r["paper_worker_min"] for r in rows)
    physics_min = sum(r["physics_worker_min"] for r in rows)
    c_rows = [r for r in rows if r["map"] == "C" and r["method"] in ("rl", "amarl")]
    c_physics = sum(r["physics_worker_min"] for r in c_rows)
    result = {
        "rows": rows, "workers": workers, "episodes": args.episodes,
        "episodes_worker_min": episodes_min, "physics_worker_min": physics_min,
        "paper_floor_min": physics_min / workers, "paper_target_min": PAPER_TARGET_MIN,
        "reproduce_c_physics_worker_min": c_physics,
        "reproduce_c_floor_min": c_physics / workers,
        "reproduce_c_target_min": REPRODUCE_C_TARGET_MIN,
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}",
        "load": [load0, os.getloadavg()]
    }
    Path(args.out + ".json").write_text(json.dumps(result, indent=1) + "\n")
    Path(args.out + ".md").write_text(report(result))
    print(report(result))
    return 0


def report(r: dict) -> str:
    lines = [
        "# How much of the paper is the physics step",
        "",
        f"`python benchmarks/physics_share.py --episodes {r['episodes']}`: per (map, method) group "
        "of the paper's grid, one training run (the map's first learner, seed 0, noise on, "
        f"{r['episodes']} episodes) with `pybullet.stepSimulation` timed call by call; pinned to "
        f"one core; {r['machine']}; load average {', '.join(f'{x:.2f}' for x in r['load'][0])} "
        f"at the start, {', '.join(f'{x:.2f}' for x in r['load'][1])} at the end. The "
        "worker-minutes are those of the whole paper's cold run (paper_speed.md).",
        "",
        "| map | method | learner | s in episodes | s in stepSimulation | share | steps/s in the "
        "step | paper worker-min | of it physics |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for x in r["rows"]:
        lines.append(
            f"| {x['map']} | {x['method']} | {x['learner']} | {x['episode_s']:.1f} | "
            f"{x['step_s']:.1f} | {x['share']:.2f} | {x['steps_per_s']:,.0f} | "
            f"{x['paper_worker_min']:.1f} | {x['physics_worker_min']:.1f} |"
        )
    w = r["workers"]
    lines += [
        "",
        f"The paper's episodes took {r['episodes_worker_min']:.1f} worker-minutes; "
        f"{r['physics_worker_min']:.1f} of them were Bullet's step "
        f"({r['physics_worker_min'] / r['episodes_worker_min']:.0%}).",
        "",
        f"- **The whole paper cannot take less than {r['paper_floor_min']:.0f} minutes** on "
        f"{w} workers with this plant, whatever the rest costs: the physics step alone, "
        f"spread over {w} workers kept busy, against the target of "
        f"{r['paper_target_min']:.0f} (and the preparation before the sweep, 6.3 minutes in "
        "paper_speed.md, comes on top). Only a cheaper physics step (a change of the plant, and a rerun of "
        "everything published) or more cores can meet it.",
        f"- **`amarl reproduce C`** (RL and AMARL, three learners, 5 seeds): its physics step "
        f"alone is {r['reproduce_c_physics_worker_min']:.1f} worker-minutes, "
        f"{r['reproduce_c_floor_min']:.1f} minutes on {w} workers, against the target of "
        f"{r['reproduce_c_target_min']:.0f}: the rest (control loop, learner, records) would "
        f"have to cost under "
        f"{max(0.0, r['reproduce_c_target_min'] - r['reproduce_c_floor_min']):.1f} minutes.",
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())

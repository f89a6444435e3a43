"""The whole paper against its physics floor: ``amarl paper``, cold, over the time of its steps.

Issue 30's third target: the whole paper, from an empty cache, within 1.45 times its physics
floor, the ``stepSimulation`` time of its episodes over the workers, both measured in the same
run (a ratio holds from machine to machine; the minutes do not). This runs

    AMARL_CACHE_DIR=<new folder> AMARL_PHYSICS_CLOCK=<folder> amarl paper --seeds N ...

as a child process, every run of the sweep timing its physics steps in its worker
(amarl_sim/sim/physics_clock.py: the Python's ``stepSimulation`` calls and the compiled loop's
steps, each timer's own cost taken out), and reports:

- the whole command's wall time over the floor (the runs' physics seconds summed, over the
  workers): the target;
- where the rest went: the preparation before the sweep (path planning, the team calibrations
  and the syntheses, in the command's own process), the sweep (from ``grid.log``) and what is
  after it (bundles, the report); the runs' own time over their physics (as
  ``training_floor.py`` has it, with each run's set-up), and how full the workers were kept;
- the command's CPU time (its processes' user and system time, which other jobs on a shared
  machine do not move) over the physics' CPU time;
- whether the records are the published ones (``same_records.compare`` against
  ``docs/results``: every run this grid holds, row by row).

    python benchmarks/paper_floor.py --seeds 5 --workers 2        # the whole paper (~1.5 h)
    python benchmarks/paper_floor.py --seeds 1 --workers 2        # its seed-0 grid

The header names the CPU: absolute times hold for one machine only.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _common import cpu_model, write_results  # noqa: E402
from paper_speed import sweep_span  # noqa: E402
from same_records import compare  # noqa: E402
from speed import code_state  # noqa: E402

from amarl_sim.sim.physics_clock import PHYSICS_CLOCK_ENV  # noqa: E402

#: Issue 30's target: the whole paper, cold, within 1.45 x its physics floor.
TARGET = 1.45


def read_clocks(folder: Path) -> list[dict]:
    """Every run's physics clock file (``physics_clock.timed_run``) in ``folder``."""
    return [json.loads(f.read_text()) for f in sorted(folder.glob("*.json"))]


def floor_figures(clocks: list[dict], workers: int) -> dict:
    """The runs' physics and own time summed, each timer's cost per step taken out of the
    runs' time (it is neither physics nor the runs' own work)."""
    def over_s(c: dict, cpu: bool) -> float:
        t = c["timer_us"]
        per_py = t["python_cpu"] if cpu else t["python_wall"]
        return 1e-6 * (per_py * c["python_steps"] + t["compiled_cpu"] * c["compiled_steps"])

    physics_s = sum(c["python_s"] + c["compiled_cpu_s"] for c in clocks)
    physics_cpu_s = sum(c["python_cpu_s"] + c["compiled_cpu_s"] for c in clocks)
    runs_s = sum(c["wall_s"] - over_s(c, False) for c in clocks)
    runs_cpu_s = sum(c["cpu_s"] - over_s(c, True) for c in clocks)
    timers_s = sum(over_s(c, False) for c in clocks)
    return {
        "runs": len(clocks), "workers": workers,
        "steps": sum(c["python_steps"] + c["compiled_steps"] for c in clocks),
        "compiled_steps": sum(c["compiled_steps"] for c in clocks),
        "physics_s": physics_s, "physics_cpu_s": physics_cpu_s,
        "floor_s": physics_s / workers, "runs_s": runs_s, "runs_cpu_s": runs_cpu_s,
        "timers_s": timers_s,
    }


def run_paper(seeds: int, workers: int, maps: str, out: Path, cache: Path, clock: Path,
              log: Path) -> dict:
    """``amarl paper`` as a child process; its wall time and its processes' CPU time."""
    env = {**os.environ, "AMARL_CACHE_DIR": str(cache), PHYSICS_CLOCK_ENV: str(clock)}
    env.pop("AMARL_PLAIN_LOOP", None)
    cmd = [sys.executable, "-m", "amarl_sim.cli", "paper", "--seeds", str(seeds),
           "--workers", str(workers), "--maps", maps, "--out", str(out)]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    with log.open("w") as f:
        proc = subprocess.run(cmd, env=env, stdout=f, stderr=subprocess.STDOUT, cwd=ROOT)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"amarl paper failed ({proc.returncode}); its output: {log}")
    return {"command": " ".join(["amarl", *cmd[3:]]), "wall_s": wall,
            "cpu_s": (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5, help="seeds (default 5: the whole paper)")
    ap.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    ap.add_argument("--maps", default="C,A,B", help="maps (default C,A,B)")
    ap.add_argument("--out", type=Path, default=None,
                    help="the paper folder (default: a temporary one, removed after)")
    ap.add_argument("--against", type=Path, default=ROOT / "docs/results",
                    help="the published records (default docs/results)")
    ap.add_argument("--results", default=str(ROOT / "benchmarks/results/paper_floor"),
                    help="output stem (.md and .json)")
    args = ap.parse_args(argv)
    if args.seeds < 1 or args.workers < 1:
        ap.error("--seeds and --workers must be at least 1")
    work = Path(tempfile.mkdtemp(prefix="paper_floor_"))
    out = args.out or work / "paper"
    if out.exists() and any(out.iterdir()):
        ap.error(f"--out {out}: not empty (the run must be cold and whole)")
    cache, clock, log = work / "cache", work / "clock", work / "paper.log"
    load0 = os.getloadavg()
    print(f"amarl paper --seeds {args.seeds} --workers {args.workers}, cold; output in {log}",
          file=sys.stderr)
    cmd = run_paper(args.seeds, args.workers, args.maps, out, cache, clock, log)
    load1 = os.getloadavg()
    span = sweep_span(out / "grid.log")
    floor = floor_figures(read_clocks(clock), args.workers)
    lines, same = compare(out, args.against)
    res = {
        "seeds": args.seeds, "workers": args.workers, "maps": args.maps, **cmd,
        "sweep_s": span[0] if span else None, "floor": floor,
        "ratio": (cmd["wall_s"] - floor["timers_s"] / args.workers) / floor["floor_s"],
        "ratio_cpu": (cmd["cpu_s"] - floor["timers_s"]) / floor["physics_cpu_s"],
        "runs_ratio_cpu": floor["runs_cpu_s"] / floor["physics_cpu_s"],
        "same_records": same, "records": lines,
        "cpu_model": cpu_model(), "cores": os.cpu_count(), "python": platform.python_version(),
        "code": code_state(), "load": [load0, load1],
    }
    write_results(args.results, res, report(res))
    if args.out is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0 if same else 1


def report(r: dict) -> str:
    f = floor = r["floor"]
    minutes = lambda s: f"{s / 60:.1f}"  # noqa: E731
    sweep = r["sweep_s"]
    whole = "the whole paper" if r["seeds"] >= 5 else f"the paper's grid at {r['seeds']} seed(s)"
    met = "met" if r["ratio"] <= TARGET else "NOT met"
    lines = [
        "# The whole paper against its physics floor",
        "",
        f"`python benchmarks/paper_floor.py --seeds {r['seeds']} --workers {r['workers']}`: "
        f"`{r['command']}` from an empty cache (paths, team calibrations and syntheses made "
        f"again), every run timing its physics steps in its worker "
        f"(amarl_sim/sim/physics_clock.py); {r['cpu_model']}, {r['cores']} cores, Python "
        f"{r['python']}; load average {', '.join(f'{x:.2f}' for x in r['load'][0])} at the "
        f"start, {', '.join(f'{x:.2f}' for x in r['load'][1])} at the end; commit "
        f"{r['code']['commit']}{' (modified)' if r['code']['modified_since_commit'] else ''}.",
        "",
        "| figure | value |",
        "|---|---|",
        f"| runs, physics steps (by the compiled loop) | {f['runs']}, {f['steps']:,} "
        f"({f['compiled_steps'] / max(1, f['steps']):.0%}) |",
        f"| physics: the runs' `stepSimulation` time, summed | {minutes(f['physics_s'])} "
        f"worker-minutes |",
        f"| **the floor**: that over the {r['workers']} workers | {minutes(f['floor_s'])} "
        f"minutes |",
        f"| the whole command, wall | {minutes(r['wall_s'])} minutes |",
        f"| **the whole command / the floor** | **{r['ratio']:.2f}** (target <= {TARGET}: "
        f"{met}) |",
    ]
    if sweep is not None:
        lines += [
            f"| of which the sweep (`grid.log`) | {minutes(sweep)} minutes "
            f"({sweep / floor['floor_s']:.2f} x the floor) |",
            f"| and before and after it (planning, calibrations, syntheses; bundles, report) | "
            f"{minutes(r['wall_s'] - sweep)} minutes ({(r['wall_s'] - sweep) / floor['floor_s']:.2f}"
            f" x the floor) |",
            f"| the workers' time in runs over the sweep's | "
            f"{f['runs_s'] / (r['workers'] * sweep):.0%} |",
        ]
    lines += [
        f"| the runs' CPU time / their physics' (each run's set-up included) | "
        f"{r['runs_ratio_cpu']:.2f} |",
        f"| the command's CPU time (every process) / the physics' | {r['ratio_cpu']:.2f} |",
        "",
        f"This is {whole}. Records against the published ones (`benchmarks/same_records.py`): "
        f"{'every run the same' if r['same_records'] else '**some differ**'}.",
        "",
        *r["records"],
        "",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())

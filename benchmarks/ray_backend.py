"""The Ray backend of a sweep: throughput with 2 Ray workers against 1, and Ray's cost per run
against the local process pool, on the same small grid.

Runs one ``amarl reproduce`` grid (Map C, one learner, RL only by default: no calibration to
wait for) four times, each into a fresh folder: the local pool with 1 and with 2 worker
processes, and a local Ray (started by the sweep) with 1 and with 2 CPUs. The paths are planned
once, before any timing. Each sweep is timed whole (wall time, including Ray's start and stop)
and its records are compared with those of the first: every backend must give the same bytes.

    python benchmarks/ray_backend.py [--seeds 4] [--episodes 5] [--learner iql] [--methods rl]

Figures:

- speed-up of Ray with 2 CPUs over Ray with 1 CPU (the target is >= 1.8x): wall time of the
  1-CPU sweep over that of the 2-CPU sweep.
- Ray's overhead per run: (wall time of the Ray sweep - that of the local pool, same number of
  workers) / runs. It holds Ray's start and stop, spread over the runs; ``ray_init_s`` is that
  start alone, measured apart.

On a machine shared with other work the wall times swing; the load average at the start and
the end of each sweep is recorded beside it.
"""

from __future__ import annotations

import argparse
import logging
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from amarl_sim.experiments import reproduce  # noqa: E402
from amarl_sim.experiments.records import bundle  # noqa: E402
from amarl_sim.plant import load_plant  # noqa: E402
from benchmarks._common import write_results  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
#: (backend, workers) of each sweep, in the order they run.
SWEEPS = (("local", 1), ("local", 2), ("ray", 1), ("ray", 2))


def time_sweep(base: reproduce.ReproduceConfig, backend: str, workers: int, folder: Path) -> dict:
    """One whole sweep into ``folder``: its wall time, the load around it, its records' bytes."""
    load_start = os.getloadavg()[0]
    t0 = time.perf_counter()
    reproduce.run(reproduce.ReproduceConfig(**{**vars(base), "backend": backend,
                                               "workers": workers, "out": str(folder)}))
    wall = time.perf_counter() - t0
    return {"backend": backend, "workers": workers, "wall_s": round(wall, 2),
            "load_start": round(load_start, 2), "load_end": round(os.getloadavg()[0], 2),
            "records": bundle(folder).read_bytes().hex()}


def ray_init_s(cpus: int) -> float:
    """Seconds ``ray.init`` takes to start a local Ray of ``cpus`` CPUs (then it stops)."""
    import ray

    t0 = time.perf_counter()
    ray.init(address="local", num_cpus=cpus, include_dashboard=False,
             logging_level=logging.WARNING, log_to_driver=False)
    took = time.perf_counter() - t0
    ray.shutdown()
    return took


def render(res: dict) -> str:
    rows = {(s["backend"], s["workers"]): s for s in res["sweeps"]}
    runs = res["runs"]
    lines = [
        "# Ray backend: throughput and overhead",
        "",
        f"`{res['command']}` on {res['machine']}, commit {res['commit']}. Grid: Map C, "
        f"{res['grid']}; {runs} runs. Wall time of each whole sweep (Ray's start and stop "
        "included).",
        "",
        "| backend | workers | wall s | s / run | load at start, end |",
        "|---|---|---|---|---|",
    ]
    for s in res["sweeps"]:
        lines.append(f"| {s['backend']} | {s['workers']} | {s['wall_s']:.1f} | "
                     f"{s['wall_s'] / runs:.1f} | {s['load_start']}, {s['load_end']} |")
    speedup = rows[("ray", 1)]["wall_s"] / rows[("ray", 2)]["wall_s"]
    pool_speedup = rows[("local", 1)]["wall_s"] / rows[("local", 2)]["wall_s"]
    overhead = {w: (rows[("ray", w)]["wall_s"] - rows[("local", w)]["wall_s"]) / runs
                for w in (1, 2)}
    lines += [
        "",
        f"- Ray, 2 CPUs over 1 CPU: **{speedup:.2f}x** (target >= 1.8x: "
        f"{'met' if speedup >= 1.8 else 'not met'}); the local pool, 2 over 1: {pool_speedup:.2f}x.",
        f"- Ray's overhead per run against the local pool: {overhead[1]:+.1f} s (1 worker), "
        f"{overhead[2]:+.1f} s (2 workers); a local Ray takes {res['ray_init_s']:.1f} s to start.",
        f"- Records: {'the same bytes from every sweep' if res['same_records'] else 'DIFFER'}.",
    ]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=4, help="seeds (runs per learner, method)")
    parser.add_argument("--episodes", type=int, default=5, help="episodes per run")
    parser.add_argument("--learner", default="iql")
    parser.add_argument("--methods", default="rl", help="comma-separated")
    parser.add_argument("--out", default=str(RESULTS / "ray_backend"), help="output stem")
    args = parser.parse_args()
    methods = tuple(m for m in args.methods.split(",") if m)
    base = reproduce.ReproduceConfig(world="C", learners=(args.learner,), methods=methods,
                                     seeds=args.seeds, episodes=args.episodes, progress=False)
    load_plant("C", "runner,runner")  # plan (or read the cache) before any timing
    scratch = Path(tempfile.mkdtemp(prefix="ray_backend_"))
    try:
        sweeps = [time_sweep(base, b, w, scratch / f"{b}_{w}") for b, w in SWEEPS]
        init_s = ray_init_s(2)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                            capture_output=True, text=True).stdout.strip()
    res = {
        "command": "python benchmarks/ray_backend.py " + " ".join(sys.argv[1:]),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "commit": commit,
        "grid": f"{args.learner}, {', '.join(methods)}, {args.seeds} seeds x {args.episodes} "
        "episodes",
        "runs": len(methods) * args.seeds,
        "ray_init_s": round(init_s, 2),
        "same_records": len({s.pop("records") for s in sweeps}) == 1,
        "sweeps": sweeps,
    }
    write_results(args.out, res, render(res))


if __name__ == "__main__":
    main()

"""How close training and a rollout run to their physics floor, as ratios measured in one run.

Two ratios, each of two times measured side by side in this process, so that they hold from
machine to machine (absolute times differ three to four times between the project's machines):

- **Training over its own physics.** Per (map, method) group of the paper's grid, one training
  run of ``--episodes`` episodes (the map's first learner, seed 0, noise on), with
  ``pybullet.stepSimulation`` timed call by call: the episodes' time over the time spent in
  that call. 1.0 would be a control loop, learner and records that cost nothing.
- **A rollout over raw stepping.** ``benchmarks/speed.py``'s three-robot Map B patrol against
  bare ``stepSimulation`` of the same plant for the same number of steps, robots turning on
  the spot, alternating ``--reps`` times; medians, by wall and by process CPU time.

    python benchmarks/training_floor.py --episodes 10 --reps 5

The header names the CPU: absolute times hold for one machine only.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import pybullet

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import speed  # noqa: E402
from _common import cpu_model  # noqa: E402

from amarl_sim.experiments import train  # noqa: E402
from amarl_sim.experiments.paper_grid import PAPER_GRID  # noqa: E402
from amarl_sim.plant import load_plant  # noqa: E402

METHODS = ("rl", "amarl", "amarl-shield")
#: Issue 30's targets: training within 1.35 x its stepSimulation time, a rollout within 1.3 x
#: raw stepping.
TARGET_TRAINING, TARGET_ROLLOUT = 1.35, 1.3


class StepTimer:
    """Wraps ``pybullet.stepSimulation`` (looked up at each call by the plant) with a timer of
    wall time (``perf_counter``) and of this thread's CPU time (``thread_time``, which other
    jobs on a shared core do not move). :meth:`overhead_s` is what the wrapper itself costs per
    call, measured around a call that does nothing: it is taken out of the episodes' times."""

    def __init__(self) -> None:
        self.seconds, self.cpu_seconds, self.calls = 0.0, 0.0, 0
        self._orig = pybullet.stepSimulation

    def _wrap(self, orig):
        clock, cpu_clock = time.perf_counter, time.thread_time

        def timed(*args, **kwargs):
            c, t = cpu_clock(), clock()
            out = orig(*args, **kwargs)
            self.seconds += clock() - t
            self.cpu_seconds += cpu_clock() - c
            self.calls += 1
            return out

        return timed

    @staticmethod
    def overhead_s(calls: int = 4000, repeats: int = 7) -> tuple[float, float]:
        """(wall, CPU) seconds the wrapper adds to one call, outside what it times: the least
        of ``repeats`` measurements, as other jobs on the machine only ever add to one."""
        def nothing(*args, **kwargs):
            return None

        best_wall = best_cpu = float("inf")
        for _ in range(repeats):
            probe = StepTimer()
            timed = probe._wrap(nothing)
            t, c = time.perf_counter(), time.process_time()
            for _ in range(calls):
                timed(physicsClientId=0)
            wall, cpu = time.perf_counter() - t, time.process_time() - c
            t, c = time.perf_counter(), time.process_time()
            for _ in range(calls):
                nothing(physicsClientId=0)
            wall0, cpu0 = time.perf_counter() - t, time.process_time() - c
            best_wall = min(best_wall, (wall - wall0 - probe.seconds) / calls)
            best_cpu = min(best_cpu, (cpu - cpu0 - probe.cpu_seconds) / calls)
        return max(0.0, best_wall), max(0.0, best_cpu)

    def __enter__(self) -> StepTimer:
        pybullet.stepSimulation = self._wrap(self._orig)
        return self

    def __exit__(self, *exc: object) -> None:
        pybullet.stepSimulation = self._orig


def measure_training(world: str, learner: str, fleet: str, method: str, episodes: int) -> dict:
    """One run's episodes timed whole (wall and process CPU) and in the physics step."""
    wall, cpu = [0.0], [0.0]
    orig = train.run_episode

    def run_episode(*args, **kwargs):
        t, c = time.perf_counter(), time.process_time()
        try:
            return orig(*args, **kwargs)
        finally:
            wall[0] += time.perf_counter() - t
            cpu[0] += time.process_time() - c

    with tempfile.TemporaryDirectory() as tmp, StepTimer() as steps:
        train.run_episode = run_episode
        try:
            train.run(train.TrainConfig(world=world, fleet=fleet, learner=learner, method=method,
                                        episodes=episodes, seed=0, out=str(Path(tmp) / "run"),
                                        progress=False))
        finally:
            train.run_episode = orig
    over_wall, over_cpu = StepTimer.overhead_s()
    episode_s = wall[0] - over_wall * steps.calls
    episode_cpu_s = cpu[0] - over_cpu * steps.calls
    return {"map": world, "method": method, "learner": learner, "episodes": episodes,
            "episode_s": episode_s, "episode_cpu_s": episode_cpu_s, "step_s": steps.seconds,
            "step_cpu_s": steps.cpu_seconds, "steps": steps.calls,
            "timer_us": [1e6 * over_wall, 1e6 * over_cpu],
            "ratio": episode_s / steps.seconds, "ratio_cpu": episode_cpu_s / steps.cpu_seconds,
            "us_per_step_outside": 1e6 * (episode_cpu_s - steps.cpu_seconds) / steps.calls}


def measure_rollout(reps: int) -> dict:
    """speed.py's Map B patrol against raw stepping of the same plant and steps, alternating."""
    cfg = speed.SpeedConfig(repetitions=reps, cpu=None, profile=False)
    plant = load_plant(cfg.world, cfg.fleet, progress=False)
    _, _, report = speed.time_rollout(plant, cfg)  # warm-up
    steps = report["physics_steps"]
    raw, raw_cpu, roll, roll_cpu = [], [], [], []
    for _ in range(reps):
        w, c = speed.time_raw_stepping(plant, cfg, steps)
        raw.append(w)
        raw_cpu.append(c)
        w, c, _ = speed.time_rollout(plant, cfg)
        roll.append(w)
        roll_cpu.append(c)
    med = statistics.median
    return {"steps": steps, "sim_time_s": report["sim_time_s"], "raw_s": raw,
            "raw_cpu_s": raw_cpu, "rollout_s": roll, "rollout_cpu_s": roll_cpu,
            "ratio": med(roll) / med(raw), "ratio_cpu": med(roll_cpu) / med(raw_cpu),
            "ratio_pairs": sorted(r / b for r, b in zip(roll, raw, strict=True))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=10, help="episodes per group (default 10)")
    ap.add_argument("--reps", type=int, default=5, help="rollout/raw pairs (default 5)")
    ap.add_argument("--maps", default=",".join(PAPER_GRID), help="maps (default: the grid's)")
    ap.add_argument("--methods", default=",".join(METHODS), help="methods (default: all three)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/training_floor"),
                    help="output stem (.md and .json); '' writes nothing")
    ap.add_argument("--cpu", type=int, default=0, help="pin to this core (-1: leave it)")
    args = ap.parse_args(argv)
    pinned = speed.pin_to_cpu(None if args.cpu < 0 else args.cpu)
    load0 = os.getloadavg()
    rows = []
    for world in args.maps.split(","):
        learners, fleet = PAPER_GRID[world]
        for method in args.methods.split(","):
            row = measure_training(world, learners[0], fleet, method, args.episodes)
            rows.append(row)
            print(f"{world} {method:12} {row['ratio_cpu']:.2f} x its stepSimulation CPU time "
                  f"({row['episode_cpu_s']:.1f} CPU s)", file=sys.stderr)
    rollout = measure_rollout(args.reps) if args.reps > 0 else None
    result = {
        "rows": rows, "rollout": rollout, "episodes": args.episodes, "reps": args.reps,
        "cpu_model": cpu_model(), "cores": os.cpu_count(), "pinned": pinned,
        "python": platform.python_version(), "code": speed.code_state(),
        "load": [load0, os.getloadavg()],
    }
    text = report(result)
    if args.out:
        Path(args.out + ".json").write_text(json.dumps(result, indent=1) + "\n")
        Path(args.out + ".md").write_text(text)
    print(text)
    return 0


def report(r: dict) -> str:
    lines = [
        "# Training and a rollout against their physics floor",
        "",
        f"`python benchmarks/training_floor.py --episodes {r['episodes']} --reps {r['reps']}`; "
        f"{r['cpu_model']}, {r['cores']} cores, {r['pinned']}, Python {r['python']}; load "
        f"average {', '.join(f'{x:.2f}' for x in r['load'][0])} at the start, "
        f"{', '.join(f'{x:.2f}' for x in r['load'][1])} at the end; commit "
        f"{r['code']['commit']}{' (modified)' if r['code']['modified_since_commit'] else ''}.",
        "",
        f"Training: per (map, method) group one run (the map's first learner, seed 0, noise on, "
        f"{r['episodes']} episodes); the episodes' time over the time spent in "
        f"`stepSimulation`, timed call by call in the same run, by wall time and by CPU time (the "
        f"one other jobs on the machine move least; target <= {TARGET_TRAINING}). The timer's "
        "own cost per call (measured around a call that does nothing) is taken out of the "
        "episodes' times.",
        "",
        "| map | method | learner | episodes: wall s | CPU s | stepSimulation: wall s | CPU s | "
        "steps | episodes / stepSimulation, wall | by CPU time | CPU us per step outside it |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for x in r["rows"]:
        lines.append(
            f"| {x['map']} | {x['method']} | {x['learner']} | {x['episode_s']:.2f} | "
            f"{x['episode_cpu_s']:.2f} | {x['step_s']:.2f} | {x['step_cpu_s']:.2f} | "
            f"{x['steps']:,} | {x['ratio']:.2f} | **{x['ratio_cpu']:.2f}** | "
            f"{x['us_per_step_outside']:.1f} |"
        )
    ro = r["rollout"]
    if ro is not None:
        med = statistics.median
        pairs = ro["ratio_pairs"]
        lines += [
            "",
            f"Rollout: benchmarks/speed.py's Map B patrol (3 robots, {ro['sim_time_s']:.1f} s "
            f"simulated, {ro['steps']:,} physics steps, set-up included) against bare "
            f"`stepSimulation` of the same plant for as many steps, robots turning; "
            f"{r['reps']} alternating pairs, medians (target <= {TARGET_ROLLOUT}).",
            "",
            "| figure | value |",
            "|---|---|",
            f"| rollout, median wall s | {med(ro['rollout_s']):.3f} |",
            f"| raw stepping, median wall s | {med(ro['raw_s']):.3f} |",
            f"| **rollout / raw stepping**, wall | **{ro['ratio']:.2f}** "
            f"(pair by pair {pairs[0]:.2f}-{pairs[-1]:.2f}) |",
            f"| rollout / raw stepping, process CPU time | {ro['ratio_cpu']:.2f} |",
        ]
    lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())

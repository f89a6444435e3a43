"""How close training and a rollout run to their physics floor, as ratios measured in one run.

Two ratios, each of two times measured side by side in this process, so that they hold from
machine to machine (absolute times differ three to four times between the project's machines):

- **Training over its own physics.** Per (map, method) group of the paper's grid, training
  runs of ``--episodes`` episodes (the map's first learner, seed 0, noise on), by the Python
  control loop and by the compiled one (amarl_sim/sim/compiled.py) in turn, ``--turns`` times,
  with every physics step timed: ``pybullet.stepSimulation`` call by call where the Python
  makes it, and in the compiled loop each step of Bullet's C API by this thread's CPU clock
  (``CompiledLoop.step_timer``). The episodes' time over the time spent in those steps; 1.0
  would be a control loop, learner and records that cost nothing. The two loops' records are
  compared file by file (the episodes' wall times aside).
- **A rollout over raw stepping.** ``benchmarks/speed.py``'s three-robot Map B patrol against
  bare ``stepSimulation`` of the same plant for the same number of steps, robots turning on
  the spot, alternating ``--reps`` times; medians, by wall and by process CPU time.

    python benchmarks/training_floor.py --episodes 10 --reps 5 --turns 2

The header names the CPU: absolute times hold for one machine only.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import gzip
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import speed  # noqa: E402
from _common import cpu_model  # noqa: E402

from amarl_sim.experiments import train  # noqa: E402
from amarl_sim.experiments.paper_grid import PAPER_GRID  # noqa: E402
from amarl_sim.learners import learner_entry  # noqa: E402
from amarl_sim.plant import load_plant  # noqa: E402
from amarl_sim.sim import compiled  # noqa: E402
from amarl_sim.sim.physics_clock import (  # noqa: E402
    PhysicsClock,
    compiled_overhead_s,
    python_overhead_s,
)

METHODS = ("rl", "amarl", "amarl-shield")
LOOPS = ("python", "compiled")
#: Issue 30's targets: training within 1.35 x its stepSimulation time, a rollout within 1.3 x
#: raw stepping.
TARGET_TRAINING, TARGET_ROLLOUT = 1.35, 1.3


@contextlib.contextmanager
def control_loop(loop: str):
    """Missions of this process by the ``"python"`` or the ``"compiled"`` loop."""
    saved = os.environ.get(compiled.PLAIN_LOOP_ENV)
    if loop == "python":
        os.environ[compiled.PLAIN_LOOP_ENV] = "1"
    else:
        if compiled.UNAVAILABLE:
            raise SystemExit(f"the compiled loop: {compiled.UNAVAILABLE}")
        os.environ.pop(compiled.PLAIN_LOOP_ENV, None)
    try:
        yield
    finally:
        if saved is None:
            os.environ.pop(compiled.PLAIN_LOOP_ENV, None)
        else:
            os.environ[compiled.PLAIN_LOOP_ENV] = saved


def _records(folder: Path) -> dict[str, bytes]:
    """Every file of a run folder, the episodes' wall times blanked."""
    out = {}
    for f in sorted(folder.rglob("*")):
        if not f.is_file() or f.name == ".lock":
            continue
        data = f.read_bytes()
        if f.name.startswith("episodes.csv"):
            text = (gzip.decompress(data) if f.suffix == ".gz" else data).decode()
            rows = list(csv.reader(text.splitlines()))
            if rows and "wall_time_s" in rows[0]:
                k = rows[0].index("wall_time_s")
                for row in rows[1:]:
                    row[k] = ""
            data = "\n".join(",".join(r) for r in rows).encode()
        out[str(f.relative_to(folder))] = data
    return out


@contextlib.contextmanager
def episode_timer(learner: str, clock: PhysicsClock):
    """A run's episodes, summed while the block runs: wall s, CPU s, and ``clock``'s physics
    wall s, CPU s, Python steps and compiled steps in them; the episodes: a tabular learner's
    ``train.run_episode`` calls (the env's reset, its steps and the learner's updates); a
    deep one's from ``DeepLearner.begin_episode`` to the return of ``end_episode`` (the
    episode collected and the learner's update after it), as alike as the two loops allow
    (neither holds the records' writes and the checkpoint)."""
    got = [0.0] * 6
    if learner_entry(learner).deep:
        from amarl_sim.learners.deep.learner import DeepLearner as owner

        names = ("begin_episode", "end_episode")
    else:
        owner, names = train, ("run_episode", "run_episode")
    saved = {n: getattr(owner, n) for n in names}
    begun = [0.0] * 6

    def now() -> list[float]:
        return [time.perf_counter(), time.process_time(), clock.wall_s, clock.cpu_s,
                clock.python_steps, clock.compiled_steps]

    def begin(f):
        def wrapped(*args, **kwargs):
            begun[:] = now()
            return f(*args, **kwargs)
        return wrapped

    def end(f):
        def wrapped(*args, **kwargs):
            try:
                return f(*args, **kwargs)
            finally:
                for k, x in enumerate(now()):
                    got[k] += x - begun[k]
        return wrapped

    if names[0] == names[1]:
        setattr(owner, names[0], begin(end(saved[names[0]])))
    else:
        setattr(owner, names[0], begin(saved[names[0]]))
        setattr(owner, names[1], end(saved[names[1]]))
    try:
        yield got
    finally:
        for n, f in saved.items():
            setattr(owner, n, f)


def measure_training(world: str, learner: str, fleet: str, method: str, episodes: int,
                     loop: str = "python") -> dict:
    """One run's episodes timed whole (wall and process CPU, :func:`episode_timer`) and in the
    physics steps, by the ``loop`` given; ``records``: the run's files (:func:`_records`)."""
    with tempfile.TemporaryDirectory() as tmp, PhysicsClock() as steps, control_loop(loop), \
            episode_timer(learner, steps) as spent:
        train.run(train.TrainConfig(world=world, fleet=fleet, learner=learner,
                                    method=method, episodes=episodes, seed=0,
                                    out=str(Path(tmp) / "run"), progress=False))
        records = _records(Path(tmp) / "run")
    wall, cpu, step_s, step_cpu_s, python_steps, kernel_steps = spent
    python_steps, kernel_steps = int(python_steps), int(kernel_steps)
    over_wall, over_cpu = python_overhead_s()
    over_kernel = compiled_overhead_s() if kernel_steps else 0.0
    calls = python_steps + kernel_steps
    episode_s = wall - over_wall * python_steps - over_kernel * kernel_steps
    episode_cpu_s = cpu - over_cpu * python_steps - over_kernel * kernel_steps
    return {"map": world, "method": method, "learner": learner, "episodes": episodes,
            "loop": loop, "episode_s": episode_s, "episode_cpu_s": episode_cpu_s,
            "step_s": step_s, "step_cpu_s": step_cpu_s, "steps": calls,
            "compiled_steps": kernel_steps,
            "timer_us": [1e6 * over_wall, 1e6 * over_cpu, 1e6 * over_kernel],
            "ratio": episode_s / step_s, "ratio_cpu": episode_cpu_s / step_cpu_s,
            "us_per_step_outside": 1e6 * (episode_cpu_s - step_cpu_s) / calls,
            "records": records}


def measure_rollout(reps: int) -> dict:
    """speed.py's Map B patrol, by the Python loop and by the compiled one, against raw
    stepping of the same plant and steps: the three in turn ``reps`` times."""
    cfg = speed.SpeedConfig(repetitions=reps, cpu=None, profile=False)
    plant = load_plant(cfg.world, cfg.fleet, progress=False)
    reports = {}
    for loop in LOOPS:  # warm-up (and the compiled loop's code loaded)
        with control_loop(loop):
            reports[loop] = speed.time_rollout(plant, cfg)[2]
    steps = reports["python"]["physics_steps"]
    same = _without_wall(reports["python"]) == _without_wall(reports["compiled"])
    times = {k: ([], []) for k in ("raw", *LOOPS)}
    for _ in range(reps):
        w, c = speed.time_raw_stepping(plant, cfg, steps)
        times["raw"][0].append(w)
        times["raw"][1].append(c)
        for loop in LOOPS:
            with control_loop(loop):
                w, c, _ = speed.time_rollout(plant, cfg)
            times[loop][0].append(w)
            times[loop][1].append(c)
    med = statistics.median
    out = {"steps": steps, "sim_time_s": reports["python"]["sim_time_s"], "same_report": same,
           "raw_s": times["raw"][0], "raw_cpu_s": times["raw"][1]}
    for loop in LOOPS:
        wall, cpu = times[loop]
        out[loop] = {"rollout_s": wall, "rollout_cpu_s": cpu,
                     "ratio": med(wall) / med(times["raw"][0]),
                     "ratio_cpu": med(cpu) / med(times["raw"][1]),
                     "ratio_pairs": sorted(r / b for r, b in zip(wall, times["raw"][0],
                                                                 strict=True))}
    return out


def _without_wall(report: dict) -> dict:
    return {k: v for k, v in report.items() if k != "wall_time_s"}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=10, help="episodes per group (default 10)")
    ap.add_argument("--reps", type=int, default=5, help="rollout/raw turns (default 5)")
    ap.add_argument("--turns", type=int, default=1,
                    help="training runs per group and loop, the loops in turn (default 1)")
    ap.add_argument("--maps", default=",".join(PAPER_GRID), help="maps (default: the grid's)")
    ap.add_argument("--methods", default=",".join(METHODS), help="methods (default: all three)")
    ap.add_argument("--learner", default="",
                    help="the learner of every group (default: each map's first, as the grid "
                         "has it); a deep one (mappo, ippo, qmix) needs the [marl] extra")
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/training_floor"),
                    help="output stem (.md and .json); '' writes nothing")
    ap.add_argument("--cpu", type=int, default=0, help="pin to this core (-1: leave it)")
    args = ap.parse_args(argv)
    if args.episodes < 1 or args.turns < 1 or args.reps < 0:
        ap.error("--episodes and --turns must be at least 1, --reps at least 0")
    pinned = speed.pin_to_cpu(None if args.cpu < 0 else args.cpu)
    compiled.warm_up()  # its code loaded (or compiled) before anything is timed
    load0 = os.getloadavg()
    groups = []
    for world in args.maps.split(","):
        learners, fleet = PAPER_GRID[world]
        learner = args.learner or learners[0]
        for method in args.methods.split(","):
            runs = {loop: [] for loop in LOOPS}
            same = True
            for _ in range(args.turns):
                got = {loop: measure_training(world, learner, fleet, method, args.episodes,
                                              loop) for loop in LOOPS}
                same &= got["python"].pop("records") == got["compiled"].pop("records")
                for loop in LOOPS:
                    runs[loop].append(got[loop])
            med = statistics.median
            group = {"map": world, "method": method, "learner": learner,
                     "same_records": same, "runs": runs,
                     **{f"ratio_cpu_{loop}": med(x["ratio_cpu"] for x in runs[loop])
                        for loop in LOOPS}}
            groups.append(group)
            print(f"{world} {method:12} by CPU time x its physics: Python loop "
                  f"{group['ratio_cpu_python']:.2f}, compiled {group['ratio_cpu_compiled']:.2f}"
                  f"; records {'the same' if same else 'DIFFER'}", file=sys.stderr)
    rollout = measure_rollout(args.reps) if args.reps > 0 else None
    result = {
        "groups": groups, "rollout": rollout, "episodes": args.episodes, "reps": args.reps,
        "turns": args.turns, "learner": args.learner, "cpu_model": cpu_model(), "cores": os.cpu_count(),
        "pinned": pinned, "python": platform.python_version(), "code": speed.code_state(),
        "load": [load0, os.getloadavg()],
    }
    text = report(result)
    if args.out:
        Path(args.out + ".json").write_text(json.dumps(result, indent=1) + "\n")
        Path(args.out + ".md").write_text(text)
    print(text)
    same = all(g["same_records"] for g in groups) and (rollout is None or rollout["same_report"])
    return 0 if same else 1


def _selection(r: dict) -> str:
    """The ``--maps`` and ``--methods`` of a run, where they are not the defaults."""
    maps = list(dict.fromkeys(g["map"] for g in r["groups"]))
    methods = list(dict.fromkeys(g["method"] for g in r["groups"]))
    out = "" if maps == list(PAPER_GRID) else f" --maps {','.join(maps)}"
    return out + ("" if methods == list(METHODS) else f" --methods {','.join(methods)}")


def report(r: dict) -> str:
    med = statistics.median
    lines = [
        "# Training and a rollout against their physics floor",
        "",
        f"`python benchmarks/training_floor.py --episodes {r['episodes']} --reps {r['reps']} "
        f"--turns {r['turns']}{_selection(r)}{' --learner ' + r['learner'] if r.get('learner') else ''}`; {r['cpu_model']}, {r['cores']} cores, {r['pinned']}, Python "
        f"{r['python']}; load average {', '.join(f'{x:.2f}' for x in r['load'][0])} at the "
        f"start, {', '.join(f'{x:.2f}' for x in r['load'][1])} at the end; commit "
        f"{r['code']['commit']}{' (modified)' if r['code']['modified_since_commit'] else ''}.",
        "",
        f"Training: per (map, method) group, runs of the learner named (the map's first where "
        f"none is; seed 0, noise on, "
        f"{r['episodes']} episodes) by the Python control loop and by the compiled one "
        f"(amarl_sim/sim/compiled.py) in turn, {r['turns']} of each; the episodes' CPU time "
        "over the CPU time of their physics steps (`stepSimulation` timed call by call where "
        "the Python makes it, each step of the compiled loop by the thread's CPU clock; each "
        "timer's own cost per step, measured around nothing, taken out of the episodes' time), "
        f"medians over the turns; target <= {TARGET_TRAINING}. A tabular learner's episodes "
        "are its `train.run_episode` calls, a deep one's from `begin_episode` to the return of "
        "`end_episode` (the episode collected, and the update after it where one is due); the "
        "physics is that within them. *Records*: every file of the two loops' run folders the "
        "same, the episodes' wall times aside.",
        "",
        "| map | method | learner | physics steps | steps by the compiled loop | Python loop: "
        "episodes / physics | **compiled** | CPU us per step outside the physics, Python | "
        "compiled | records |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for g in r["groups"]:
        py, co = g["runs"]["python"], g["runs"]["compiled"]
        lines.append(
            f"| {g['map']} | {g['method']} | {g['learner']} | {py[0]['steps']:,} | "
            f"{co[0]['compiled_steps'] / co[0]['steps']:.0%} | {g['ratio_cpu_python']:.2f} | "
            f"**{g['ratio_cpu_compiled']:.2f}** | "
            f"{med(x['us_per_step_outside'] for x in py):.1f} | "
            f"{med(x['us_per_step_outside'] for x in co):.1f} | "
            f"{'the same' if g['same_records'] else '**differ**'} |"
        )
    ro = r["rollout"]
    if ro is not None:
        lines += [
            "",
            f"Rollout: benchmarks/speed.py's Map B patrol (3 robots, {ro['sim_time_s']:.1f} s "
            f"simulated, {ro['steps']:,} physics steps, set-up included) by each loop, against "
            f"bare `stepSimulation` of the same plant for as many steps, robots turning; the "
            f"three in turn {r['reps']} times, medians (target <= {TARGET_ROLLOUT}). The two "
            f"loops' reports: {'the same' if ro['same_report'] else '**they differ**'} "
            "(wall time aside).",
            "",
            "| loop | rollout, median wall s | / raw stepping, wall | pair by pair | "
            "by process CPU time |",
            "|---|---|---|---|---|",
        ]
        for loop in LOOPS:
            x = ro[loop]
            pairs = x["ratio_pairs"]
            lines.append(
                f"| {loop} | {med(x['rollout_s']):.3f} | **{x['ratio']:.2f}** | "
                f"{pairs[0]:.2f}-{pairs[-1]:.2f} | {x['ratio_cpu']:.2f} |"
            )
        lines.append(f"| raw stepping | {med(ro['raw_s']):.3f} | 1 | | 1 |")
    lines.append("")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())

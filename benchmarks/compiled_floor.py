"""What a control loop compiled against Bullet's C API would still cost: the floor under issue
30's targets, as ratios to raw stepping measured side by side in one run.

``benchmarks/speed.py``'s Map B patrol plant (3 robots) stepped for the rollout's number of
physics steps in six ways, alternating ``--reps`` times, each on a newly built plant:

- **raw**: bare ``pybullet.stepSimulation`` (robots turning on the spot), the denominator;
- **rollout**: the patrol itself (``run_routes``: the control loop, its logic and its set-up);
- **pybullet calls**: raw stepping plus only the pybullet calls the control loop makes, as the
  package makes them (positional): per tick and robot its pose, its wheels' joint states and a
  wheel command; per step and robot the rolling-resistance torques;
- **compiled raw** and **compiled calls**: the same two through Bullet's C API from a numba
  loop on the same pybullet client (``amarl_sim/sim/bullet.py``), without pybullet's Python
  wrapper. Before timing, the compiled calls are checked to drive the plant exactly as the
  pybullet calls do (every robot's pose, speeds and wheel states, float for float);
- **compiled, one read**: the pose and the wheel states from one state request per robot and
  tick (pybullet's API makes two);
- **compiled, one read, no torque calls**: also without the per-step torque calls (the floor of
  a plant model whose rolling resistance needs no call at every step).

Times are process CPU time (other jobs on a shared core move it least) and wall time; the
header names the CPU.

    pip install numba
    python benchmarks/compiled_floor.py --reps 9
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import pybullet as p
from numba import njit

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import speed  # noqa: E402
from _common import cpu_model, git_commit, python_loop_only, write_results  # noqa: E402

from amarl_sim.plant import Plant, load_plant  # noqa: E402
from amarl_sim.sim import bullet as capi  # noqa: E402
from amarl_sim.sim.mission import MissionSim  # noqa: E402
from amarl_sim.sim.physics import _DEFAULT_GAINS  # noqa: E402

#: Issue 30's targets: a rollout within 1.3 x raw stepping, training within 1.35 x its physics.
TARGET_ROLLOUT, TARGET_TRAINING = 1.3, 1.35
#: The variants, in the order each repetition runs them.
VARIANTS = ("raw", "rollout", "pybullet calls", "compiled raw", "compiled calls",
            "compiled, one read", "compiled, one read, no torque calls")
#: Physics steps of the check that the compiled calls drive the plant as pybullet's do.
CHECK_STEPS = 900


class Loop:
    """A newly built plant of ``plant`` with its robots' command arrays, pybullet's and the C
    API's."""

    def __init__(self, plant: Plant, cfg: speed.SpeedConfig, turning: bool = False) -> None:
        self.ms = MissionSim(plant.world, plant.fleet, plant.option_paths, physics=cfg.physics)
        sim, self.every = self.ms.sim, cfg.control_every
        self.client = c = sim.client
        self.rows = []
        for rid, rtype in zip(plant.fleet.robot_ids, plant.fleet.types, strict=True):
            w, f = rtype.max_wheel_speed_radps, rtype.max_wheel_torque_nm
            t = rtype.wheel_rolling_torque_nm
            rb = sim.robots[rid]
            self.rows.append((rb.body, rb.wheels, (w, -w), (f, f), (-t, t)))
            if turning:
                sim.set_wheels(rid, w, -w)  # once: turn on the spot at full wheel speed
        self.handle = capi.client_handle(c, self.rows[0][0])
        self.bodies = np.array([r[0] for r in self.rows], np.int32)
        self.joints = np.array([r[1] for r in self.rows], np.int32)
        self.dofs = np.array(
            [[p.getJointInfo(r[0], j, physicsClientId=c)[4] for j in r[1]] for r in self.rows],
            np.int32,
        )
        self.speeds = np.array([r[2] for r in self.rows], np.float64)
        self.forces = np.array([r[3] for r in self.rows], np.float64)
        self.resist = np.array([r[4] for r in self.rows], np.float64)
        self.poses = np.zeros((len(self.rows), 7))
        self.wheels = np.zeros((len(self.rows), 2, capi.JOINT_STATE_DOUBLES))

    def pybullet_calls(self, steps: int) -> None:
        client, every = self.client, self.every
        step, setjm = p.stepSimulation, p.setJointMotorControlArray
        pose, joints = p.getBasePositionAndOrientation, p.getJointStates
        vel, torque = p.VELOCITY_CONTROL, p.TORQUE_CONTROL
        kp, kd = _DEFAULT_GAINS
        for k in range(steps):
            if k % every == 0:
                for body, wheels, speeds, forces, _ in self.rows:
                    pose(body, client)
                    joints(body, wheels, client)
                    setjm(body, wheels, vel, speeds, speeds, forces, kp, kd, client)
            for body, wheels, _, _, resist in self.rows:
                setjm(body, wheels, torque, resist, resist, resist, resist, resist, client)
            step(client)

    def compiled_calls(self, steps: int, one_read: bool = False, torques: bool = True) -> None:
        capi.control_loop(
            self.handle, self.bodies, self.joints, self.dofs, self.speeds, self.forces,
            self.resist, steps, self.every, one_read, torques, self.poses, self.wheels,
        )

    def raw(self, steps: int) -> None:
        step, client = p.stepSimulation, self.client
        for _ in range(steps):
            step(client)

    def compiled_raw(self, steps: int) -> None:
        capi.raw_steps(self.handle, steps)

    def state(self) -> list:
        """Every robot's pose, speeds and wheel states, as pybullet reads them."""
        c = self.client
        return [(p.getBasePositionAndOrientation(b, physicsClientId=c),
                 p.getBaseVelocity(b, physicsClientId=c),
                 p.getJointStates(b, w, physicsClientId=c)) for b, w, *_ in self.rows]

    def close(self) -> None:
        self.ms.close()


def check_same(plant: Plant, cfg: speed.SpeedConfig) -> dict:
    """Whether the compiled loops drive the plant float for float as pybullet's calls do."""
    out = {}
    ref = Loop(plant, cfg)
    try:
        ref.pybullet_calls(CHECK_STEPS)
        want = ref.state()
    finally:
        ref.close()
    for name, one_read in (("compiled calls", False), ("compiled, one read", True)):
        loop = Loop(plant, cfg)
        try:
            loop.compiled_calls(CHECK_STEPS, one_read=one_read)
            out[name] = loop.state() == want
        finally:
            loop.close()
    raw_a, raw_b = Loop(plant, cfg, turning=True), Loop(plant, cfg, turning=True)
    try:
        raw_a.raw(CHECK_STEPS)
        raw_b.compiled_raw(CHECK_STEPS)
        out["compiled raw"] = raw_a.state() == raw_b.state()
    finally:
        raw_a.close()
        raw_b.close()
    return out


#: The variants stepped side by side on plants of their own (all but the rollout).
LOOPS = VARIANTS[:1] + VARIANTS[2:]
#: Blocks each repetition's steps are cut into: the loop variants take turns block by block, so
#: that what other jobs on the machine take falls on all of them alike.
BLOCKS = 30


def time_loops(plant: Plant, cfg: speed.SpeedConfig, steps: int) -> dict[str, tuple]:
    """(wall s, CPU s) of ``steps`` physics steps of each loop variant, each on a plant of its
    own built beforehand, the variants taking turns in blocks of whole control periods (the
    order rotated from block to block)."""
    every = cfg.control_every
    block = max(every, steps // BLOCKS // every * every)
    loops = {v: Loop(plant, cfg, turning=v in ("raw", "compiled raw")) for v in LOOPS}
    try:
        run = {
            "raw": loops["raw"].raw,
            "pybullet calls": loops["pybullet calls"].pybullet_calls,
            "compiled raw": loops["compiled raw"].compiled_raw,
            "compiled calls": loops["compiled calls"].compiled_calls,
            "compiled, one read": lambda n: loops["compiled, one read"].compiled_calls(
                n, one_read=True),
            "compiled, one read, no torque calls":
                lambda n: loops["compiled, one read, no torque calls"].compiled_calls(
                    n, one_read=True, torques=False),
        }
        wall, cpu = dict.fromkeys(LOOPS, 0.0), dict.fromkeys(LOOPS, 0.0)
        done = 0
        for b in range(steps // block + (steps % block > 0)):
            n = min(block, steps - done)
            for v in LOOPS[b % len(LOOPS):] + LOOPS[:b % len(LOOPS)]:
                t0, c0 = time.perf_counter(), time.thread_time()
                run[v](n)
                wall[v] += time.perf_counter() - t0
                cpu[v] += time.thread_time() - c0
            done += n
        return {v: (wall[v], cpu[v]) for v in LOOPS}
    finally:
        for loop in loops.values():
            loop.close()


#: Random pairs on which numba's math is compared with CPython's.
MATH_PAIRS = 200_000


@njit(cache=True)
def _nothing() -> int:
    return 0


@njit(cache=True)
def _five_arrays(a, b, c, d, e) -> float:
    return a[0] + b[0]


@njit(cache=True)
def _numba_math(x, y, out):
    for i in range(x.shape[0]):
        out[0, i] = math.atan2(y[i], x[i])
        out[1, i] = math.sin(x[i]) + math.cos(y[i])
        out[2, i] = math.sqrt(abs(x[i])) + math.exp(-abs(y[i]))
        out[3, i] = x[i] % 0.7 + x[i] * y[i] / (1.0 + y[i] * y[i])
        out[4, i] = math.hypot(x[i], y[i])


def numba_facts(seed: int = 0) -> dict:
    """What a tick compiled with numba would pay and give: the dispatch of a call from Python
    (without arguments, and with five arrays), and which of the tick's math functions give the
    floats CPython gives, on ``MATH_PAIRS`` random pairs."""
    import numba

    rng = np.random.default_rng(seed)
    x, y = rng.uniform(-20.0, 20.0, MATH_PAIRS), rng.uniform(-20.0, 20.0, MATH_PAIRS)
    out = np.empty((5, MATH_PAIRS))
    _numba_math(x, y, out)
    ref = np.empty_like(out)
    for i, (a, b) in enumerate(zip(x.tolist(), y.tolist(), strict=True)):
        ref[0, i] = math.atan2(b, a)
        ref[1, i] = math.sin(a) + math.cos(b)
        ref[2, i] = math.sqrt(abs(a)) + math.exp(-abs(b))
        ref[3, i] = a % 0.7 + a * b / (1.0 + b * b)
        ref[4, i] = math.hypot(a, b)
    names = ("atan2", "sin + cos", "sqrt + exp", "% and arithmetic", "hypot")
    differ = {n: int(np.count_nonzero(out[k] != ref[k])) for k, n in enumerate(names)}
    arrays = [np.zeros(4) for _ in range(5)]
    _nothing()
    _five_arrays(*arrays)
    n = 100_000

    def per_call(fn, *args) -> float:
        best = float("inf")
        for _ in range(5):
            t0 = time.thread_time()
            for _ in range(n):
                fn(*args)
            best = min(best, (time.thread_time() - t0) / n)
        return best * 1e6

    return {
        "numba": numba.__version__,
        "pairs": MATH_PAIRS,
        "differ": differ,
        "dispatch_us": per_call(_nothing),
        "dispatch_five_arrays_us": per_call(_five_arrays, *arrays),
    }


def run(reps: int, cpu: int | None) -> dict:
    pinned = speed.pin_to_cpu(cpu)
    cfg = speed.SpeedConfig(repetitions=reps, cpu=cpu, profile=False)
    plant = load_plant(cfg.world, cfg.fleet)  # plans or reads the path cache: not timed
    load_start = os.getloadavg()
    _, _, report = speed.time_rollout(plant, cfg)  # warm-up, and the rollout's step count
    steps = int(report["physics_steps"])
    same = check_same(plant, cfg)  # also compiles the numba loops before any timing
    if not all(same.values()):
        raise SystemExit(f"compiled_floor: the compiled loops part from pybullet's: {same}")
    samples = {v: {"wall": [], "cpu": []} for v in VARIANTS}
    rollout_raw = {"wall": [], "cpu": []}
    for rep in range(reps):
        for v, (wall, c) in time_loops(plant, cfg, steps).items():
            samples[v]["wall"].append(wall)
            samples[v]["cpu"].append(c)
        # The rollout builds its own plant and runs as a whole: timed against raw stepping of
        # a whole plant just after it, as benchmarks/speed.py does.
        wall, c, _ = speed.time_rollout(plant, cfg)
        samples["rollout"]["wall"].append(wall)
        samples["rollout"]["cpu"].append(c)
        wall, c = speed.time_raw_stepping(plant, cfg, steps)
        rollout_raw["wall"].append(wall)
        rollout_raw["cpu"].append(c)
        print(f"  repetition {rep + 1}/{reps} done", file=sys.stderr)
    med = {v: {k: statistics.median(s[k]) for k in ("wall", "cpu")} for v, s in samples.items()}
    # Each repetition's ratio, then their median: the variants of a repetition shared its
    # conditions (the rollout its own raw stepping's).
    ratios, spread = {}, {}
    for v in VARIANTS:
        ratios[v], spread[v] = {}, {}
        for k in ("wall", "cpu"):
            base = rollout_raw[k] if v == "rollout" else samples["raw"][k]
            per = [x / y for x, y in zip(samples[v][k], base, strict=True)]
            ratios[v][k], spread[v][k] = statistics.median(per), (min(per), max(per))
    return {
        "command": f"python benchmarks/compiled_floor.py --reps {reps}"
                   + ("" if cpu == 0 else f" --cpu {-1 if cpu is None else cpu}"),
        "commit": git_commit(),
        "cpu_model": cpu_model(),
        "cores": os.cpu_count(),
        "pinned": pinned,
        "python": platform.python_version(),
        "load_start": load_start,
        "load_end": os.getloadavg(),
        "world": cfg.world,
        "fleet": cfg.fleet,
        "steps": steps,
        "control_every": cfg.control_every,
        "blocks": BLOCKS,
        "same_as_pybullet": same,
        "samples": samples,
        "rollout_raw_samples": rollout_raw,
        "medians": med,
        "ratios": ratios,
        "ratio_range": spread,
        "numba": numba_facts(),
    }


def render(res: dict) -> str:
    r, rr, m, steps = res["ratios"], res["ratio_range"], res["medians"], res["steps"]
    la, lb = res["load_start"], res["load_end"]
    reps = len(res["samples"]["raw"]["cpu"])
    lines = [
        "# The floor under a compiled control loop",
        "",
        f"`{res['command']}`; {res['cpu_model']}, {res['cores']} cores, {res['pinned']}, "
        f"Python {res['python']}; load average {la[0]:.2f}, {la[1]:.2f}, {la[2]:.2f} at the "
        f"start, {lb[0]:.2f}, {lb[1]:.2f}, {lb[2]:.2f} at the end; commit {res['commit']}.",
        "",
        f"Map {res['world']}, fleet `{res['fleet']}`, {steps:,} physics steps (the patrol "
        f"rollout's), control every {res['control_every']} steps, {reps} repetitions. In each, "
        "the loop variants step plants of their own, built beforehand, taking turns in "
        f"{res['blocks']} blocks of whole control periods; the rollout (which builds its own "
        "plant) runs whole, against raw stepping of a whole plant just after it. A ratio is "
        "each repetition's, then their median (range beside). The compiled loops call Bullet's "
        "C API from numba on the same pybullet client (`amarl_sim/sim/bullet.py`), checked "
        "first to drive the plant float for float as pybullet's calls do: "
        + ", ".join(f"{k} {'same' if v else 'NOT the same'}"
                    for k, v in res["same_as_pybullet"].items()) + ".",
        "",
        "| variant | CPU s, median | us per step | / raw stepping, CPU (range) | wall |",
        "|---|---|---|---|---|",
    ]
    for v in VARIANTS:
        lo, hi = rr[v]["cpu"]
        lines.append(
            f"| {v} | {m[v]['cpu']:.3f} | {1e6 * m[v]['cpu'] / steps:.1f} | "
            f"**{r[v]['cpu']:.2f}** ({lo:.2f}-{hi:.2f}) | {r[v]['wall']:.2f} |"
        )
    raw_us = 1e6 * m["raw"]["cpu"] / steps
    calls = r["pybullet calls"]["cpu"] - 1.0
    ccalls = r["compiled calls"]["cpu"] - r["compiled raw"]["cpu"]
    logic = r["rollout"]["cpu"] - r["pybullet calls"]["cpu"]
    floor = r["compiled, one read, no torque calls"]["cpu"]
    lines += [
        "",
        f"In units of raw stepping ({raw_us:.1f} us a step here), by CPU time:",
        "",
        f"- the control loop's pybullet calls: {calls:+.2f} through pybullet's Python API, "
        f"{ccalls:+.2f} through the C API from compiled code;",
        f"- the rollout's logic, records and set-up (the rollout less the pybullet calls): "
        f"{logic:+.2f};",
        f"- issue 30's rollout target, {TARGET_ROLLOUT}, leaves a compiled loop with one read "
        f"and no per-step torque calls ({floor:.2f}) {TARGET_ROLLOUT - floor:+.2f} for its "
        f"logic, against {logic:+.2f} now.",
        "",
    ]
    nb = res["numba"]
    same = [k for k, v in nb["differ"].items() if v == 0]
    differ = [f"{k} in {v:,}" for k, v in nb["differ"].items() if v]
    lines += [
        f"numba {nb['numba']}: a call from Python costs {nb['dispatch_us']:.2f} us without "
        f"arguments and {nb['dispatch_five_arrays_us']:.2f} us with five arrays; on "
        f"{nb['pairs']:,} random pairs its floats are CPython's for {', '.join(same)}"
        + (f", and differ for {', '.join(differ)}" if differ else "") + ".",
        "",
    ]
    return "\n".join(lines)


def main() -> None:
    python_loop_only()  # this benchmark times the Python loop's own calls
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=5, help="alternating repetitions")
    parser.add_argument("--cpu", type=int, default=0, help="core to pin to (-1: do not pin)")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "compiled_floor"),
                        help="output stem (.json and .md)")
    args = parser.parse_args()
    if args.reps < 1:
        parser.error(f"--reps {args.reps}: give at least 1")
    res = run(args.reps, None if args.cpu < 0 else args.cpu)
    write_results(args.out, res, render(res))


if __name__ == "__main__":
    main()

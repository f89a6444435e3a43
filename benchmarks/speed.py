"""How fast a rollout runs, against raw ``stepSimulation`` of the same world.

The rollout is ``run_routes`` on Map B with three robots (runner, runner, scutum) driving
patrol routes to the end; option paths are planned (or read from the cache) before any timing.
The baseline is the same plant: a ``MissionSim`` builds the same ``PlantSim`` (walls as one
static body, the same three robots in the same depot slots, the same physics settings), each
robot's wheels are commanded once to turn on the spot at full speed (the slow case of FACTS),
and ``p.stepSimulation`` is called in a bare loop for as many physics steps as the rollout took.
Raw and rollout runs alternate, several repetitions, medians reported. The process pins itself
to one core (``os.sched_setaffinity``, what ``taskset -c 0`` does) so the figures are per core.

    python benchmarks/speed.py                  # 5 repetitions, profile, write results
    python benchmarks/speed.py --reps 3 --cpu 1

Results go to ``benchmarks/results/speed.md`` (and ``.json``): real-time factor of the rollout,
raw and rollout steps/s, the overhead ratio (rollout wall / raw stepping wall), where the
rollout's time goes (physics steps vs Python), and a cProfile of one rollout (top 15 by tottime).
"""

from __future__ import annotations

import argparse
import contextlib
import cProfile
import hashlib
import io
import json
import os
import platform
import pstats
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import pybullet as p  # noqa: E402
from _common import cpu_model  # noqa: E402

from amarl_sim.plant import Plant, load_plant  # noqa: E402
from amarl_sim.sim.mission import MissionSim, run_routes  # noqa: E402
from amarl_sim.sim.physics import PhysicsSettings, PlantSim  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"

#: Patrol routes of the timed rollout: each robot's points three times, then home.
DEFAULT_ROUTES: dict[str, list[str]] = {
    "robot_0": ["p1", "p2", "p8", "p7"] * 3 + ["depot"],
    "robot_1": ["p3", "p6"] * 3 + ["depot"],
    "robot_2": ["p4", "p5"] * 3 + ["depot"],
}
#: Targets the project sets for this benchmark (docs/physics.md).
TARGET_REAL_TIME_FACTOR = 200.0
TARGET_OVERHEAD_RATIO = 1.25


@dataclass(frozen=True)
class SpeedConfig:
    """What to time.

    Args:
        world: bundled world name.
        fleet: robot types in priority order.
        routes: targets per robot id.
        repetitions: alternating raw/rollout repetitions; medians are reported.
        cpu: core to pin the process to; ``None`` leaves the affinity alone.
        physics_hz: physics steps per simulated second.
        solver_iterations: constraint-solver iterations per step.
        solver: constraint solver (``PhysicsSettings.solver``).
        control_every: physics steps per control step.
        profile: also profile one rollout with cProfile.
        profile_top: functions listed in the profile, by tottime.
        noise: the plant's disturbances on (the default, the plant as it is) or off.
    """

    world: str = "B"
    fleet: str = "runner,runner,scutum"
    routes: dict[str, list[str]] = field(default_factory=lambda: dict(DEFAULT_ROUTES))
    repetitions: int = 5
    cpu: int | None = 0
    physics_hz: int = PhysicsSettings.physics_hz
    solver_iterations: int = PhysicsSettings.solver_iterations
    solver: str = PhysicsSettings.solver
    control_every: int = PhysicsSettings.physics_hz // PhysicsSettings.control_hz
    profile: bool = True
    profile_top: int = 15
    noise: bool = True

    def __post_init__(self) -> None:
        if self.repetitions < 1:
            raise ValueError(f"repetitions must be >= 1, got {self.repetitions}")

    @property
    def physics(self) -> PhysicsSettings:
        return PhysicsSettings(
            self.physics_hz, self.solver_iterations, self.physics_hz // self.control_every,
            self.solver,
        )


def pin_to_cpu(cpu: int | None) -> str:
    """Pin this process to one core; returns a description for the results."""
    if cpu is None:
        return "not pinned"
    if not hasattr(os, "sched_setaffinity"):
        return "not pinned (no sched_setaffinity on this platform)"
    try:
        os.sched_setaffinity(0, {cpu})
    except OSError as exc:
        return f"not pinned ({exc})"
    return f"pinned to core {cpu} of {os.cpu_count()}"


#: The files whose content decides the figures: their hashes are recorded with the results.
SIM_SOURCES = (
    "amarl_sim/sim/physics.py",
    "amarl_sim/sim/mission.py",
    "amarl_sim/sim/traffic.py",
    "amarl_sim/sim/state.py",
    "amarl_sim/sim/controller.py",
    "amarl_sim/planning/options.py",
    "amarl_sim/planning/ompl_planner.py",
    "amarl_sim/models/battery.py",
    "worlds/fleets/default.yaml",
    "assets/urdf/runner.urdf",
    "assets/urdf/scutum.urdf",
)


def code_state() -> dict:
    """The commit, the package files changed since it, and the simulator sources' hashes."""

    def git(*args: str) -> str:
        try:
            proc = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True)
        except OSError:
            return ""
        return proc.stdout

    changed = git(
        "status", "--porcelain", "--untracked-files=no", "--", "amarl_sim", "worlds", "assets"
    )
    return {
        "commit": git("rev-parse", "--short", "HEAD").strip(),
        "modified_since_commit": sorted(line[3:] for line in changed.splitlines() if line),
        "sha256": {
            f: hashlib.sha256((ROOT / f).read_bytes()).hexdigest()[:12]
            for f in SIM_SOURCES
            if (ROOT / f).exists()
        },
    }


@contextlib.contextmanager
def timed_physics_steps() -> Iterator[list[float]]:
    """Accumulate the CPU time spent in ``PlantSim.step`` while the context is open.

    Patches the class for the duration only (the benchmark must see ``run_routes`` unchanged).
    CPU time, not wall time, so that other jobs on the core do not land in one part of a run
    and not the other; the two clock reads add about 1 us to a control period of three steps of about 70 us each.
    """
    total = [0.0]
    original = PlantSim.step
    clock = time.process_time

    def step(self: PlantSim, n: int = 1) -> None:
        t0 = clock()
        original(self, n)
        total[0] += clock() - t0

    PlantSim.step = step  # type: ignore[method-assign]
    try:
        yield total
    finally:
        PlantSim.step = original  # type: ignore[method-assign]


def time_rollout(plant: Plant, cfg: SpeedConfig) -> tuple[float, float, dict]:
    """Wall and CPU seconds of one ``run_routes`` (set-up included) and its report."""
    t0, c0 = time.perf_counter(), time.process_time()
    report = run_routes(
        plant.world, plant.fleet, plant.option_paths, cfg.routes, physics=cfg.physics,
        noise=cfg.noise,
    )
    return time.perf_counter() - t0, time.process_time() - c0, report


def time_setup(plant: Plant, cfg: SpeedConfig) -> float:
    """Wall seconds to build (and close) the MissionSim of a rollout: client, walls, robots."""
    t0 = time.perf_counter()
    ms = MissionSim(plant.world, plant.fleet, plant.option_paths, physics=cfg.physics,
                    noise=cfg.noise)
    ms.close()
    return time.perf_counter() - t0


def time_raw_stepping(
    plant: Plant, cfg: SpeedConfig, steps: int, turning: bool = True
) -> tuple[float, float]:
    """Wall and CPU seconds of ``steps`` bare ``p.stepSimulation`` calls, robots turning or not."""
    ms = MissionSim(plant.world, plant.fleet, plant.option_paths, physics=cfg.physics)
    try:
        sim = ms.sim
        for rid, rtype in zip(plant.fleet.robot_ids, plant.fleet.types, strict=True):
            w = rtype.max_wheel_speed_radps if turning else 0.0
            sim.set_wheels(rid, w, -w)  # once: turn on the spot at full wheel speed
        client = sim.client
        step = p.stepSimulation
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(steps):
            step(physicsClientId=client)
        return time.perf_counter() - t0, time.process_time() - c0
    finally:
        ms.close()


def time_bindings(plant: Plant, cfg: SpeedConfig, steps: int) -> tuple[float, float]:
    """Wall and CPU seconds of ``steps`` physics steps with the pybullet calls a control loop
    makes and nothing else: at each control tick, per robot, its pose, its wheel states and a
    wheel command; at each physics step, per robot, its rolling-resistance torques. What a
    control loop of no cost (compiled, say) would still pay through pybullet's Python API."""
    ms = MissionSim(plant.world, plant.fleet, plant.option_paths, physics=cfg.physics)
    try:
        sim = ms.sim
        client, every = sim.client, cfg.control_every
        bodies = []
        for rid, rtype in zip(plant.fleet.robot_ids, plant.fleet.types, strict=True):
            w, f, t = rtype.max_wheel_speed_radps, rtype.max_wheel_torque_nm, rtype.wheel_rolling_torque_nm
            rb = sim.robots[rid]
            bodies.append((rb.body, rb.wheels, (w, -w), (f, f), (-t, t)))
        step, setjm, pose, joints = (p.stepSimulation, p.setJointMotorControlArray,
                                     p.getBasePositionAndOrientation, p.getJointStates)
        vel, torque = p.VELOCITY_CONTROL, p.TORQUE_CONTROL
        t0, c0 = time.perf_counter(), time.process_time()
        for k in range(steps):
            if k % every == 0:
                for body, wheels, speeds, forces, _ in bodies:
                    pose(body, physicsClientId=client)
                    joints(body, wheels, physicsClientId=client)
                    setjm(body, wheels, vel, targetVelocities=speeds, forces=forces,
                          physicsClientId=client)
            for body, wheels, _, _, resist in bodies:
                setjm(body, wheels, torque, forces=resist, physicsClientId=client)
            step(physicsClientId=client)
        return time.perf_counter() - t0, time.process_time() - c0
    finally:
        ms.close()


def profile_rollout(plant: Plant, cfg: SpeedConfig) -> tuple[str, list[dict]]:
    """cProfile of one rollout: the pstats text and the top rows by tottime."""
    prof = cProfile.Profile()
    prof.enable()
    run_routes(plant.world, plant.fleet, plant.option_paths, cfg.routes, physics=cfg.physics,
               noise=cfg.noise)
    prof.disable()
    buf = io.StringIO()
    stats = pstats.Stats(prof, stream=buf).strip_dirs().sort_stats("tottime")
    stats.print_stats(cfg.profile_top)
    rows = []
    for func, (cc, nc, tt, ct, _callers) in sorted(
        stats.stats.items(), key=lambda kv: kv[1][2], reverse=True
    )[: cfg.profile_top]:
        fname, line, name = func
        rows.append(
            {
                "function": f"{fname}:{line}({name})",
                "ncalls": nc,
                "primitive_calls": cc,
                "tottime_s": tt,
                "cumtime_s": ct,
            }
        )
    return buf.getvalue(), rows


def run(cfg: SpeedConfig) -> dict:
    """Time the rollout and the raw baseline; returns the results (see the module docstring)."""
    pinned = pin_to_cpu(cfg.cpu)
    load_start = list(os.getloadavg())
    t0 = time.perf_counter()
    plant = load_plant(cfg.world, cfg.fleet)  # plans or reads the path cache: not timed
    plan_s = time.perf_counter() - t0
    # Warm-up: imports, the URDF parser's caches, the first client.
    _, _, report = time_rollout(plant, cfg)
    steps = report["physics_steps"]
    sim_s = report["sim_time_s"]
    raw_s, raw_idle_s, roll_s, setup_s, in_step_s = [], [], [], [], []
    raw_cpu_s, roll_cpu_s, bind_s = [], [], []
    for _ in range(cfg.repetitions):
        wall, cpu = time_raw_stepping(plant, cfg, steps)
        raw_s.append(wall)
        raw_cpu_s.append(cpu)
        bind_s.append(time_bindings(plant, cfg, steps)[0])
        raw_idle_s.append(time_raw_stepping(plant, cfg, steps, turning=False)[0])
        wall, cpu, _ = time_rollout(plant, cfg)
        roll_s.append(wall)
        roll_cpu_s.append(cpu)
        setup_s.append(time_setup(plant, cfg))
    # A separate pass measures the physics steps inside the rollout, so that the patched
    # ``PlantSim.step`` does not touch the timings above; the rest of the same run's CPU time
    # is Python (paired per run: the runs' own noise cancels).
    python_s = []
    for _ in range(cfg.repetitions):
        with timed_physics_steps() as total:
            _, cpu, _ = time_rollout(plant, cfg)
        in_step_s.append(total[0])
        python_s.append(cpu - total[0])
    med = statistics.median
    raw, roll, setup, in_step = med(raw_s), med(roll_s), med(setup_s), med(in_step_s)
    raw_idle, raw_cpu, roll_cpu = med(raw_idle_s), med(raw_cpu_s), med(roll_cpu_s)
    bind = med(bind_s)
    load_end = list(os.getloadavg())
    loop = roll - setup
    ticks = steps // cfg.control_every
    out = {
        "config": asdict(cfg),
        "machine": {
            "python": platform.python_version(),
            "machine": platform.machine(),
            "processor": cpu_model(),
            "cores": os.cpu_count(),
            "affinity": pinned,
            "load_average_at_start": load_start,
            "load_average_at_end": load_end,
        },
        "code": code_state(),
        "plan_or_cache_s": plan_s,
        "rollout": {
            "success": report["success"],
            "sim_time_s": sim_s,
            "physics_steps": steps,
            "control_ticks": ticks,
            "robot_contacts": report["robot_contacts"],
            "robots": {
                rid: {
                    k: r[k]
                    for k in (
                        "type",
                        "success",
                        "energy_used_pct",
                        "risk",
                        "distance_m",
                        "sim_time_s",
                        "stalls",
                    )
                }
                for rid, r in report["robots"].items()
            },
        },
        "samples_s": {
            "raw_stepping": raw_s,
            "raw_stepping_idle": raw_idle_s,
            "bindings": bind_s,
            "rollout": roll_s,
            "setup": setup_s,
            "rollout_in_physics_step": in_step_s,
            "rollout_outside_physics_step": python_s,
            "raw_stepping_cpu": raw_cpu_s,
            "rollout_cpu": roll_cpu_s,
        },
        "median_s": {
            "raw_stepping": raw,
            "raw_stepping_idle": raw_idle,
            "bindings": bind,
            "rollout": roll,
            "setup": setup,
            "rollout_loop": loop,
            "rollout_in_physics_step": in_step,
            "rollout_outside_physics_step": med(python_s),
            "raw_stepping_cpu": raw_cpu,
            "rollout_cpu": roll_cpu,
        },
        "real_time_factor": sim_s / roll,
        # CPU time leaves out the time other jobs on the same core took from us.
        "real_time_factor_cpu": sim_s / roll_cpu,
        "raw_real_time_factor_cpu": sim_s / raw_cpu,
        "overhead_ratio_cpu": roll_cpu / raw_cpu,
        "real_time_factor_loop": sim_s / loop,
        "raw_real_time_factor": sim_s / raw,
        "raw_steps_per_s": steps / raw,
        "raw_idle_steps_per_s": steps / raw_idle,
        "rollout_physics_steps_per_s_cpu": steps / in_step,
        "rollout_vs_own_physics": statistics.median(
            (p_s + i_s) / i_s for p_s, i_s in zip(python_s, in_step_s, strict=True)
        ),
        "rollout_steps_per_s": steps / roll,
        "overhead_ratio": roll / raw,
        "overhead_ratio_loop": loop / raw,
        "bindings_ratio": bind / raw,
        # Paired per repetition (the bindings run right after its raw run): the machine's speed
        # drifts between repetitions, less within one.
        "bindings_ratio_pairs": [b / r for b, r in zip(bind_s, raw_s, strict=True)],
        "physics_step_in_rollout_vs_raw": in_step / raw_cpu,
        "python_per_control_tick_us": 1e6 * (med(python_s) - setup) / ticks,
        "targets": {
            "real_time_factor": TARGET_REAL_TIME_FACTOR,
            "overhead_ratio": TARGET_OVERHEAD_RATIO,
        },
    }
    if cfg.profile:
        out["profile_text"], out["profile_top"] = profile_rollout(plant, cfg)
    return out


def _met(ok: bool) -> str:
    return "met" if ok else "NOT met"


def command(cfg: dict) -> str:
    """The command line that reproduces a run with this configuration."""
    args = [f"--reps {cfg['repetitions']}"]
    if cfg["physics_hz"] != PhysicsSettings.physics_hz:
        args.append(f"--hz {cfg['physics_hz']}")
    if cfg["solver_iterations"] != PhysicsSettings.solver_iterations:
        args.append(f"--iterations {cfg['solver_iterations']}")
    if cfg.get("solver", "si") != PhysicsSettings.solver:
        args.append(f"--solver {cfg.get('solver', 'si')}")
    if not cfg["profile"]:
        args.append("--no-profile")
    if not cfg.get("noise", True):
        args.append("--noise off")
    return "python benchmarks/speed.py " + " ".join(args)


def render(res: dict) -> str:
    cfg, m, r, med = res["config"], res["machine"], res["rollout"], res["median_s"]
    ok_rtf = res["real_time_factor"] >= TARGET_REAL_TIME_FACTOR
    ok_ratio = res["overhead_ratio"] <= TARGET_OVERHEAD_RATIO
    routes = "; ".join(f"{rid}={','.join(stops)}" for rid, stops in cfg["routes"].items())
    lines = [
        "# Rollout speed",
        "",
        f"`{command(cfg)}` — Map {cfg['world']}, fleet "
        f"`{cfg['fleet']}`, physics {cfg['physics_hz']} Hz / {cfg['solver_iterations']} solver "
        f"iterations ({cfg.get('solver', 'si')} solver), control every {cfg['control_every']} steps "
        f"({cfg['physics_hz'] / cfg['control_every']:g} Hz), noise "
        f"{'on' if cfg.get('noise', True) else 'off'}. Python {m['python']}, "
        f"{m['processor']}, {m['cores']} cores, {m['affinity']}; load average (1, 5, 15 min) "
        f"{', '.join(f'{x:.2f}' for x in m['load_average_at_start'])} at the start and "
        f"{', '.join(f'{x:.2f}' for x in m['load_average_at_end'])} at the end (the machine is "
        "shared: a load above 1 means other jobs competed for the core). Medians of "
        f"{cfg['repetitions']} alternating repetitions; option paths cached before timing.",
        "",
        f"Routes: {routes}.",
        f"Rollout: {r['sim_time_s']:.1f} s simulated, {r['physics_steps']:,} physics steps, "
        f"{r['control_ticks']:,} control ticks, success {r['success']}, "
        f"{r['robot_contacts']} robot contact(s).",
        "",
        "| figure | value | target |",
        "|---|---|---|",
        f"| real-time factor of the rollout (simulated s / wall s, set-up included) | "
        f"**{res['real_time_factor']:.0f}x** | >= {TARGET_REAL_TIME_FACTOR:.0f}x "
        f"({'met' if ok_rtf else 'NOT met'}) |",
        f"| real-time factor by process CPU time (leaves out time other jobs took) | "
        f"**{res['real_time_factor_cpu']:.0f}x** | >= {TARGET_REAL_TIME_FACTOR:.0f}x "
        f"({_met(res['real_time_factor_cpu'] >= TARGET_REAL_TIME_FACTOR)}) |",
        f"| real-time factor, loop only (set-up of {1000 * med['setup']:.0f} ms taken out) | "
        f"{res['real_time_factor_loop']:.0f}x | |",
        f"| raw stepping, same world and steps | {res['raw_steps_per_s']:,.0f} steps/s "
        f"({res['raw_real_time_factor']:.0f}x real time; by CPU time "
        f"{res['raw_real_time_factor_cpu']:.0f}x) | |",
        f"| raw stepping, robots standing (wheels held at 0) | "
        f"{res['raw_idle_steps_per_s']:,.0f} steps/s | |",
        f"| rollout | {res['rollout_steps_per_s']:,.0f} steps/s | |",
        f"| physics steps inside the rollout (CPU time in `PlantSim.step` only) | "
        f"{res['rollout_physics_steps_per_s_cpu']:,.0f} steps/s | |",
        f"| **overhead ratio** (rollout wall / raw stepping wall) | "
        f"**{res['overhead_ratio']:.2f}** | <= {TARGET_OVERHEAD_RATIO} "
        f"({'met' if ok_ratio else 'NOT met'}) |",
        f"| **overhead ratio by CPU time** | **{res['overhead_ratio_cpu']:.2f}** | "
        f"<= {TARGET_OVERHEAD_RATIO} "
        f"({_met(res['overhead_ratio_cpu'] <= TARGET_OVERHEAD_RATIO)}) |",
        f"| overhead ratio, loop only | {res['overhead_ratio_loop']:.2f} | |",
        f"| the floor through pybullet's Python API: raw stepping plus only the calls a control "
        f"loop makes (per robot: pose, wheel states and wheel command each tick, rolling torques "
        f"each step), no logic / raw stepping | {res['bindings_ratio']:.2f} (pair by pair: "
        f"{min(res['bindings_ratio_pairs']):.2f}-{max(res['bindings_ratio_pairs']):.2f}) | |",
        f"| CPU time in `stepSimulation` inside the rollout / raw stepping CPU time | "
        f"{res['physics_step_in_rollout_vs_raw']:.2f} | |",
        f"| rollout CPU time / its own physics-step CPU time, same run (the Python share) | "
        f"{res['rollout_vs_own_physics']:.2f} | |",
        f"| Python outside the physics step and set-up, per control tick (3 robots) | "
        f"{res['python_per_control_tick_us']:.0f} us | |",
        "",
        "Times (s; wall unless marked CPU), median and all samples:",
        "",
        "| run | median | samples |",
        "|---|---|---|",
    ]
    names = {
        "raw_stepping": "raw stepping, turning",
        "raw_stepping_idle": "raw stepping, standing",
        "bindings": "raw stepping plus a control loop's pybullet calls, no logic",
        "rollout": "rollout (run_routes)",
        "setup": "set-up (MissionSim built and closed)",
        "rollout_in_physics_step": "rollout, CPU time inside PlantSim.step",
        "rollout_outside_physics_step": "the same rollouts, CPU time outside PlantSim.step",
        "raw_stepping_cpu": "raw stepping, turning: CPU time",
        "rollout_cpu": "rollout: CPU time",
    }
    for key, label in names.items():
        samples = ", ".join(f"{s:.3f}" for s in res["samples_s"][key])
        lines.append(f"| {label} | {med[key]:.3f} | {samples} |")
    lines += [
        "",
        "Per robot (last rollout):",
        "",
        "| robot | type | ok | energy % | risk | distance m | finished at s | stalls |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for rid, rr in r["robots"].items():
        lines.append(
            f"| {rid} | {rr['type']} | {rr['success']} | {rr['energy_used_pct']:.2f} | "
            f"{rr['risk']:.4f} | {rr['distance_m']:.1f} | {rr['sim_time_s']:.1f} | "
            f"{rr['stalls']} |"
        )
    if "profile_text" in res:
        lines += [
            "",
            f"## Profile of one rollout (cProfile, top {cfg['profile_top']} by tottime)",
            "",
            "cProfile adds a fixed cost to every Python call, so Python functions look heavier "
            "here than in the unprofiled timings above; `stepSimulation` is the physics.",
            "",
            "```",
            res["profile_text"].strip(),
            "```",
        ]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=5, help="repetitions (medians reported)")
    parser.add_argument("--cpu", type=int, default=0, help="core to pin to (-1: do not pin)")
    parser.add_argument(
        "--hz", type=int, default=PhysicsSettings.physics_hz,
        help=f"physics rate (control stays {PhysicsSettings.control_hz} Hz)",
    )
    parser.add_argument(
        "--iterations", type=int, default=PhysicsSettings.solver_iterations,
        help="solver iterations",
    )
    parser.add_argument(
        "--solver", default=PhysicsSettings.solver, help="constraint solver: dantzig or si"
    )
    parser.add_argument("--no-profile", action="store_true", help="skip the cProfile run")
    parser.add_argument("--noise", default="on", choices=["on", "off"],
                        help="the plant's disturbances (off: the deterministic plant)")
    parser.add_argument("--out", default=str(RESULTS / "speed"), help="output stem")
    args = parser.parse_args()
    control_hz = PhysicsSettings.control_hz
    if args.hz % control_hz:
        parser.error(f"--hz {args.hz}: must be a multiple of the {control_hz} Hz control rate")
    cfg = SpeedConfig(
        physics_hz=args.hz,
        solver_iterations=args.iterations,
        solver=args.solver,
        control_every=args.hz // control_hz,
        repetitions=args.reps,
        cpu=None if args.cpu < 0 else args.cpu,
        profile=not args.no_profile,
        noise=args.noise == "on",
    )
    res = run(cfg)
    stem = Path(args.out)
    stem.parent.mkdir(parents=True, exist_ok=True)
    stem.with_suffix(".json").write_text(json.dumps(res, indent=2) + "\n")
    stem.with_suffix(".md").write_text(render(res))
    print(render(res))
    print(f"wrote {stem.with_suffix('.md')}")


if __name__ == "__main__":
    main()

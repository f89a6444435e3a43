"""Which physics settings are good enough: option rollouts on a grid against a fine reference.

For each physics rate (30, 60, 120 Hz), solver iteration count (1, 4, 12) and constraint solver
(Bullet's MLCP solver with a direct Dantzig solve, and its default sequential-impulse solver),
with the control rate fixed at the default's (10 Hz: ``control_every = hz / 10``), the same
option rollouts run through ``MissionSim`` as against a reference at 960 Hz / 100 iterations
of the sequential-impulse solver (control every 96 steps):

- ``C/runner``: Map C, one runner, depot -> p1 -> p2 -> depot (inspecting at p1 and p2);
- ``B/scutum``: Map B, one scutum, depot -> p4 -> depot (into the reactor hall and back);
- ``A/runner``: Map A, one runner, depot -> p5 -> p4 -> depot (through a hot internal door).

Per setting and case: energy used (% of the battery; total and wheel-drive part) and its
relative error against the reference, risk and its relative error, option durations, the
maximum cross-track error of the executed trajectory to the planned polyline (the pose sampled
every control step), the closest approach to the walls (negative = penetration), and CPU time.

The same runs also integrate the wheel power at every physics step (``PlantSim.step`` is wrapped
on the instance to read ``wheel_power_terms`` after each step), next to ``MissionSim``'s own
control-rate sampling of the very same trajectory: the difference is the error of sampling at
the control rate alone.

The three-robot Map B patrol that ``benchmarks/speed.py`` times also runs at every setting
(``run_routes``, traffic included): per robot energy and risk against the reference.

Open loop, so that only the physics differs: steady straight driving of each robot type at
every setting (wheel speed reached, wheel torque, the floor's normal load on the wheels); and
the same at the default setting and the reference with the bundled sphere wheel collision
shapes against cylinders (a temporary copy of the URDF), followed by ``C/runner`` with cylinder
wheels.

    python benchmarks/fidelity.py            # everything, about 3 minutes on one core
    python benchmarks/fidelity.py --rates 30,60 --iterations 4,8 --solvers dantzig --no-team --out /tmp/f

Results go to ``benchmarks/results/fidelity.md`` (and ``.json``), with a recommendation: the
setting with the least CPU time that meets every tolerance below.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import re
import statistics
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import pybullet as p  # noqa: E402
from _common import python_loop_only  # noqa: E402

from amarl_sim.fleet import Fleet, RobotType  # noqa: E402
from amarl_sim.geometry import Point  # noqa: E402
from amarl_sim.models.battery import drive_power_w  # noqa: E402
from amarl_sim.plant import Plant, load_plant  # noqa: E402
from amarl_sim.sim.mission import MissionSim, Phase, run_routes  # noqa: E402
from amarl_sim.sim.physics import PhysicsSettings  # noqa: E402
from amarl_sim.world import DEPOT  # noqa: E402
from benchmarks.speed import DEFAULT_ROUTES, code_state, pin_to_cpu  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
CONTROL_HZ = PhysicsSettings.control_hz

#: Tolerances a setting must meet against the reference to be recommended.
ENERGY_TOL = 0.02  # relative error of the energy used as MissionSim reports it (the battery)
RISK_TOL = 0.02  # relative error of the risk
DURATION_TOL = 0.05  # relative error of every option's duration
CROSS_TRACK_EXTRA_M = 0.05  # max cross-track error may exceed the reference's by this much


@dataclass(frozen=True)
class Case:
    """One option rollout: a world, a one-robot fleet, its route of targets."""

    name: str
    world: str
    fleet: str
    route: tuple[str, ...]


CASES: tuple[Case, ...] = (
    Case("C/runner", "C", "runner", ("p1", "p2", DEPOT)),
    Case("B/scutum", "B", "scutum", ("p4", DEPOT)),
    Case("A/runner", "A", "runner", ("p5", "p4", DEPOT)),
)


#: The team rollout: the three-robot patrol that ``benchmarks/speed.py`` times.
TEAM_WORLD, TEAM_FLEET, TEAM_ROUTES = "B", "runner,runner,scutum", DEFAULT_ROUTES

#: Open-loop steady rolling: robot type -> the case whose plant (world, type) it runs in.
STEADY_CASES = {"runner": "C/runner", "scutum": "B/scutum"}


@dataclass(frozen=True)
class FidelityConfig:
    """The grid and the reference.

    Args:
        rates_hz: physics rates of the grid.
        iterations: solver iteration counts of the grid.
        solvers: constraint solvers of the grid (``PhysicsSettings.solver``).
        reference: the reference setting.
        cases: the option rollouts.
        cpu: core to pin the process to; ``None`` leaves the affinity alone.
        cylinder_check: also measure cylinder wheel collision shapes.
        team_check: also run the three-robot patrol of ``benchmarks/speed.py`` at every setting.
    """

    rates_hz: tuple[int, ...] = (30, 60, 120)
    iterations: tuple[int, ...] = (1, 4, 12)
    solvers: tuple[str, ...] = ("dantzig", "si")
    reference: PhysicsSettings = field(
        default_factory=lambda: PhysicsSettings(960, 100, CONTROL_HZ, "si")
    )
    cases: tuple[Case, ...] = CASES
    cpu: int | None = 0
    cylinder_check: bool = True
    team_check: bool = True

    def grid(self) -> list[PhysicsSettings]:
        for hz in self.rates_hz:
            if hz % CONTROL_HZ:
                raise ValueError(f"rates_hz: {hz} is not a multiple of the {CONTROL_HZ} Hz control")
        return [
            PhysicsSettings(hz, it, CONTROL_HZ, solver)
            for solver in self.solvers
            for hz in self.rates_hz
            for it in self.iterations
        ]


def label(s: PhysicsSettings) -> str:
    solver = {"dantzig": "Dantzig", "si": "SI"}[s.solver]
    return f"{s.physics_hz} Hz / {s.solver_iterations} it. / {solver}"


# -- geometry -----------------------------------------------------------------------------------


def distance_to_polyline(x: float, y: float, path: tuple[Point, ...] | list[Point]) -> float:
    """Shortest distance (m) from (x, y) to a polyline."""
    best = math.inf
    for (ax, ay), (bx, by) in zip(path[:-1], path[1:], strict=True):
        sx, sy = bx - ax, by - ay
        l2 = sx * sx + sy * sy
        t = 0.0 if l2 < 1e-12 else max(0.0, min(1.0, ((x - ax) * sx + (y - ay) * sy) / l2))
        best = min(best, math.hypot(x - ax - t * sx, y - ay - t * sy))
    return best


# -- one rollout --------------------------------------------------------------------------------


class _PowerLog:
    """Wraps ``ms.sim.step`` on the instance: the wheel drive power (W) after every step."""

    def __init__(self, ms: MissionSim) -> None:
        self.sim = ms.sim
        self.rids = list(ms.robots)
        self.eff = {rid: ms.fleet.type_of(rid).motor_efficiency for rid in self.rids}
        self.power: dict[str, list[float]] = {rid: [self._power(rid)] for rid in self.rids}
        self.torque: dict[str, list[float]] = {rid: [] for rid in self.rids}
        self.read_s = 0.0  # CPU time of the extra reads, taken out of the setting's CPU time
        self._step = ms.sim.step
        ms.sim.step = self.step  # type: ignore[method-assign]

    def _power(self, rid: str) -> float:
        wl, wr, tl, tr = self.sim.wheel_power_terms(rid)
        return drive_power_w((tl, tr), (wl, wr), self.eff[rid])

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self._step()
            t0 = time.process_time()
            for rid in self.rids:
                wl, wr, tl, tr = self.sim.wheel_power_terms(rid)
                self.power[rid].append(drive_power_w((tl, tr), (wl, wr), self.eff[rid]))
                self.torque[rid].append(0.5 * (abs(tl) + abs(tr)))
            self.read_s += time.process_time() - t0


def run_case(plant: Plant, case: Case, settings: PhysicsSettings) -> dict:
    """Drive ``case.route`` one control period at a time and measure everything (see top)."""
    ms = MissionSim(plant.world, plant.fleet, plant.option_paths, physics=settings)
    try:
        return _drive(ms, plant, case, settings)
    finally:
        ms.close()


def _drive(ms: MissionSim, plant: Plant, case: Case, settings: PhysicsSettings) -> dict:
    (rid,) = ms.robots  # one robot per case
    r = ms.robots[rid]
    rtype = plant.fleet.types[0]
    log = _PowerLog(ms)
    queue = list(case.route)
    limit = ms.world.mission.mission_time_limit_s
    end = ms.time_s
    ticks = inspect_ticks = 0
    in_sim_s = 0.0
    planned: tuple[Point, ...] | None = None
    cross: list[float] = []
    cross_by_option: list[float] = []
    min_wall = math.inf
    penetrating_ticks = 0
    while True:
        if r.phase == Phase.IDLE and queue:
            target = queue.pop(0)
            planned = plant.option_paths[rtype.name].path(r.location, target)
            cross_by_option.append(0.0)
            ms.start_option(rid, target)
        if r.phase not in (Phase.TRAVEL, Phase.INSPECT) or ms.time_s >= limit:
            break
        # The tick draws inspection power for the phase the robot is in before the call.
        inspect_ticks += r.phase == Phase.INSPECT and r.target != DEPOT
        travelling = r.phase == Phase.TRAVEL
        end += ms.dt_ctrl  # the same additions as ms.time_s: one control period per call
        t0 = time.process_time()  # CPU time: other jobs on the core do not count
        ms.run_until_decision(max_time_s=end)
        in_sim_s += time.process_time() - t0
        ticks += 1
        if travelling and planned is not None:
            x, y, _ = ms.sim.pose(rid)
            d = distance_to_polyline(x, y, planned)
            cross.append(d)
            cross_by_option[-1] = max(cross_by_option[-1], d)
            wall_d = ms.sim.min_wall_distance(rid)
            min_wall = min(min_wall, wall_d)
            penetrating_ticks += wall_d < 0.0
    every = settings.control_every
    p_steps = log.power[rid]
    drive_ctrl_j = ms.dt_ctrl * sum(p_steps[k * every] for k in range(ticks))
    drive_phys_j = settings.dt_s * sum(p_steps[1 : ticks * every + 1])
    nondrive_j = ms.dt_ctrl * (
        rtype.idle_power_w * ticks + rtype.inspection_power_w * inspect_ticks
    )
    drawn_j = r.battery.drawn_j
    cap = r.battery.capacity_j
    torques = log.torque[rid]
    stops = [DEPOT, *case.route]
    return {
        "setting": label(settings),
        "paths_key": plant.option_paths[rtype.name].key,
        "planned_length_m": sum(
            plant.option_paths[rtype.name].length_m(a, b)
            for a, b in zip(stops[:-1], stops[1:], strict=True)
        ),
        "physics_hz": settings.physics_hz,
        "solver_iterations": settings.solver_iterations,
        "control_every": every,
        "success": r.phase != Phase.FAILED and not queue,
        "reasons": [o.reason for o in r.options],
        "energy_pct": 100.0 * drawn_j / cap,
        "drive_energy_pct": 100.0 * drive_ctrl_j / cap,
        # Check of the reconstruction above: MissionSim's battery = non-drive + sampled drive.
        "reconstruction_error_j": drawn_j - nondrive_j - drive_ctrl_j,
        "drive_energy_phys_pct": 100.0 * drive_phys_j / cap,
        "energy_phys_pct": 100.0 * (drawn_j - drive_ctrl_j + drive_phys_j) / cap,
        "ctrl_vs_phys_drive_rel": (drive_ctrl_j - drive_phys_j) / drive_phys_j,
        "ctrl_vs_phys_total_rel": (drive_ctrl_j - drive_phys_j)
        / (drawn_j - drive_ctrl_j + drive_phys_j),
        "mean_wheel_torque_nm": statistics.fmean(torques),
        "risk": r.dose.risk,
        "durations_s": [o.duration_s for o in r.options],
        "sim_time_s": ms.time_s,
        "distance_m": r.distance_m,
        "max_cross_track_m": max(cross, default=0.0),
        "mean_cross_track_m": statistics.fmean(cross) if cross else 0.0,
        "max_cross_track_by_option_m": cross_by_option,
        "min_wall_distance_m": min_wall,
        "penetration": penetrating_ticks > 0,
        "penetrating_ticks": penetrating_ticks,
        "physics_steps": ms.sim.steps,
        "cpu_s": in_sim_s - log.read_s,
    }


def compare(row: dict, ref: dict) -> dict:
    """Relative errors of ``row`` against the reference row."""

    def rel(key: str) -> float:
        return (row[key] - ref[key]) / ref[key]

    dur = [
        (a - b) / b for a, b in zip(row["durations_s"], ref["durations_s"], strict=False) if b > 0
    ]
    return {
        "energy_rel": rel("energy_pct"),
        "drive_energy_rel": rel("drive_energy_pct"),
        "risk_rel": rel("risk"),
        "wheel_torque_rel": rel("mean_wheel_torque_nm"),
        "duration_max_abs_rel": max((abs(d) for d in dur), default=0.0),
        "same_options": len(row["durations_s"]) == len(ref["durations_s"]),
        # Both sides integrated every physics step: the physics setting's error alone.
        "energy_phys_rel": rel("energy_phys_pct"),
        "drive_energy_phys_rel": rel("drive_energy_phys_pct"),
        # Against the reference integrated every physics step (the closest thing to the truth).
        "energy_vs_truth_rel": (row["energy_pct"] - ref["energy_phys_pct"])
        / ref["energy_phys_pct"],
        "drive_energy_vs_truth_rel": (row["drive_energy_pct"] - ref["drive_energy_phys_pct"])
        / ref["drive_energy_phys_pct"],
    }


def passes(row: dict, ref: dict) -> list[str]:
    """Reasons a grid row fails the tolerances (empty: it passes)."""
    e = row["vs_ref"]
    why = []
    if not row["success"]:
        why.append("an option failed")
    if not e["same_options"]:
        why.append("different options")
    if abs(e["energy_rel"]) > ENERGY_TOL:
        why.append("energy")
    if abs(e["risk_rel"]) > RISK_TOL:
        why.append("risk")
    if e["duration_max_abs_rel"] > DURATION_TOL:
        why.append("duration")
    if row["max_cross_track_m"] > ref["max_cross_track_m"] + CROSS_TRACK_EXTRA_M:
        why.append("cross-track")
    if row["penetration"]:
        why.append("wall penetration")
    return why


# -- wheel shapes ---------------------------------------------------------------------------------

_WHEEL_LINK = re.compile(r'(<link name="(?:left|right)_wheel">.*?</link>)', re.S)
_SPHERE = re.compile(r'<collision><geometry><sphere radius="([0-9.]+)"/></geometry></collision>')


def cylinder_wheel_type(rtype: RobotType, tmpdir: str) -> RobotType:
    """The robot type with cylinder wheel collision shapes (the visual's size), in a temp URDF."""
    text = Path(rtype.urdf).read_text()
    length = re.search(r'<cylinder radius="[0-9.]+" length="([0-9.]+)"/>', text).group(1)

    def swap(m: re.Match) -> str:
        return _SPHERE.sub(
            rf'<collision><geometry><cylinder radius="\1" length="{length}"/></geometry>'
            r"</collision>",
            m.group(1),
        )

    new, n = _WHEEL_LINK.subn(swap, text)
    if n != 2 or new.count("<cylinder") != 4:
        raise RuntimeError(f"{rtype.urdf}: could not find two sphere wheel collision shapes")
    path = Path(tmpdir) / f"{rtype.name}_cylinder_wheels.urdf"
    path.write_text(new)
    return replace(rtype, urdf=str(path))


def steady_torque(plant: Plant, rtype: RobotType, settings: PhysicsSettings) -> dict:
    """Open loop: both wheels at 80% of top speed, straight along the world's corridor, 6 s.

    Returns means over the last 4 s: wheel torque (N m), wheel speed (rad/s, and as a fraction
    of the commanded one), ground speed (m/s), the floor's normal force on each wheel (N), and
    the torque the rolling model predicts (rolling arm x half the robot's weight, the load
    ``PlantSim`` gives each wheel, + joint damping x wheel speed).
    """
    fleet = Fleet((rtype,), plant.fleet.source_file)
    ms = MissionSim(plant.world, fleet, plant.option_paths, physics=settings)
    try:
        sim, (rid,) = ms.sim, ms.robots
        w = 0.8 * rtype.max_wheel_speed_radps
        sim.set_wheels(rid, w, w)
        n = round(6.0 * settings.physics_hz)
        tail = round(4.0 * settings.physics_hz)
        body = sim.robots[rid]
        torque, speed, normal, x0 = [], [], [], None
        for i in range(n):
            sim.step()
            if i == n - tail:
                x0 = sim.pose(rid)[:2]
            if i >= n - tail:
                wl, wr, tl, tr = sim.wheel_power_terms(rid)
                torque.append(0.5 * (tl + tr))
                speed.append(0.5 * (wl + wr))
                contacts = p.getContactPoints(body.body, sim.floor, physicsClientId=sim.client)
                normal.append(0.5 * sum(cp[9] for cp in contacts if cp[3] in body.wheels))
        x1 = sim.pose(rid)[:2]
        load_n = statistics.fmean(normal)
        return {
            "wheel_normal_load_n": load_n,
            "wheel_share_of_weight": 2.0 * load_n / (rtype.mass_kg * 9.81),
            "model_torque_nm": body.rolling_nm
            + rtype.wheel_joint_damping_nms * statistics.fmean(speed),
            "setting": label(settings),
            "mean_torque_nm": statistics.fmean(torque),
            "torque_stdev_nm": statistics.pstdev(torque),
            "wheel_speed_radps": statistics.fmean(speed),
            "wheel_speed_fraction": statistics.fmean(speed) / w,
            "speed_mps": math.dist(x0, x1) / 4.0,
        }
    finally:
        ms.close()


def run_steady_grid(cfg: FidelityConfig, plant: Plant) -> dict:
    """Open-loop steady rolling (sphere wheels) at the reference and every grid setting."""
    rtype = plant.fleet.types[0]
    if plant.world.name not in ("B", "C"):  # both have a long straight corridor east of the depot
        raise ValueError(f"steady rolling needs Map B or C, got {plant.world.name}")
    ref = steady_torque(plant, rtype, cfg.reference)
    rows = []
    for s in cfg.grid():
        row = steady_torque(plant, rtype, s)
        row["torque_rel"] = (row["mean_torque_nm"] - ref["mean_torque_nm"]) / ref["mean_torque_nm"]
        row["speed_rel"] = (row["speed_mps"] - ref["speed_mps"]) / ref["speed_mps"]
        rows.append(row)
    return {"robot_type": rtype.name, "reference": ref, "rows": rows}


def run_cylinder_check(cfg: FidelityConfig, plants: dict[str, Plant]) -> dict:
    """Sphere against cylinder wheel collision shapes at the default setting and the reference."""
    plant = plants["C/runner"]
    sphere = plant.fleet.types[0]
    coarse = PhysicsSettings()
    out: dict = {"steady": {}, "rollout": {}}
    with tempfile.TemporaryDirectory(prefix="amarl_fidelity_") as tmp:
        cyl = cylinder_wheel_type(sphere, tmp)
        for shape, rtype in (("sphere", sphere), ("cylinder", cyl)):
            ref = steady_torque(plant, rtype, cfg.reference)
            row = steady_torque(plant, rtype, coarse)
            row["torque_rel"] = (row["mean_torque_nm"] - ref["mean_torque_nm"]) / ref[
                "mean_torque_nm"
            ]
            out["steady"][shape] = {"reference": ref, "coarse": row}
        cplant = Plant(plant.world, Fleet((cyl,), plant.fleet.source_file), plant.option_paths)
        case = cfg.cases[0]
        ref = run_case(cplant, case, cfg.reference)
        row = run_case(cplant, case, coarse)
        row["vs_ref"] = compare(row, ref)
        out["rollout"] = {"case": case.name, "reference": ref, "coarse": row}
    return out


# -- the team rollout ------------------------------------------------------------------------


def team_rollout(plant: Plant, settings: PhysicsSettings) -> dict:
    """The three-robot Map B patrol of ``benchmarks/speed.py`` through ``run_routes``."""
    c0 = time.process_time()
    rep = run_routes(plant.world, plant.fleet, plant.option_paths, TEAM_ROUTES, physics=settings)
    return {
        "setting": label(settings),
        "cpu_s": time.process_time() - c0,
        "success": rep["success"],
        "sim_time_s": rep["sim_time_s"],
        "robot_contacts": rep["robot_contacts"],
        "robots": {
            rid: {k: r[k] for k in ("energy_used_pct", "risk", "sim_time_s", "stalls")}
            for rid, r in rep["robots"].items()
        },
    }


def run_team_check(cfg: FidelityConfig) -> dict:
    plant = load_plant(TEAM_WORLD, TEAM_FLEET)
    ref = team_rollout(plant, cfg.reference)
    rows = []
    for s in cfg.grid():
        row = team_rollout(plant, s)
        errs = {
            rid: {
                k: (r[k] - ref["robots"][rid][k]) / ref["robots"][rid][k]
                for k in ("energy_used_pct", "risk", "sim_time_s")
            }
            for rid, r in row["robots"].items()
        }
        row["vs_ref"] = {
            "robots": errs,
            "max_abs_energy_rel": max(abs(e["energy_used_pct"]) for e in errs.values()),
            "max_abs_risk_rel": max(abs(e["risk"]) for e in errs.values()),
            "mission_time_rel": (row["sim_time_s"] - ref["sim_time_s"]) / ref["sim_time_s"],
        }
        rows.append(row)
        print(
            f"team      {row['setting']:16} energy max {row['vs_ref']['max_abs_energy_rel']:.2%} "
            f"risk max {row['vs_ref']['max_abs_risk_rel']:.2%} cpu {row['cpu_s']:.1f}s",
            flush=True,
        )
    return {"world": TEAM_WORLD, "fleet": TEAM_FLEET, "reference": ref, "rows": rows}


# -- the experiment -----------------------------------------------------------------------------


def _sign(errors: list[float]) -> str:
    if all(e >= 0 for e in errors):
        return "over"
    if all(e <= 0 for e in errors):
        return "under"
    return "mixed"


def run(cfg: FidelityConfig) -> dict:
    """Run the grid, the reference and the wheel-shape check; returns the results."""
    pinned = pin_to_cpu(cfg.cpu)
    t_start = time.perf_counter()
    plants = {c.name: load_plant(c.world, c.fleet) for c in cfg.cases}  # paths cached first
    refs = {c.name: run_case(plants[c.name], c, cfg.reference) for c in cfg.cases}
    rows: dict[str, list[dict]] = {c.name: [] for c in cfg.cases}
    for s in cfg.grid():
        for c in cfg.cases:
            row = run_case(plants[c.name], c, s)
            row["vs_ref"] = compare(row, refs[c.name])
            row["fails"] = passes(row, refs[c.name])
            rows[c.name].append(row)
            print(
                f"{c.name:9} {row['setting']:16} energy {row['vs_ref']['energy_rel']:+.2%} "
                f"risk {row['vs_ref']['risk_rel']:+.2%} xtrack {row['max_cross_track_m']:.3f} "
                f"cpu {row['cpu_s']:.2f}s {','.join(row['fails']) or 'ok'}",
                flush=True,
            )
    summary = []
    for i, s in enumerate(cfg.grid()):
        per_case = [rows[c.name][i] for c in cfg.cases]
        summary.append(
            {
                "setting": label(s),
                "physics_hz": s.physics_hz,
                "solver_iterations": s.solver_iterations,
                "solver": s.solver,
                "control_every": s.control_every,
                "cpu_s": sum(r["cpu_s"] for r in per_case),
                "max_abs_energy_rel": max(abs(r["vs_ref"]["energy_rel"]) for r in per_case),
                "max_abs_drive_phys_rel": max(
                    abs(r["vs_ref"]["drive_energy_phys_rel"]) for r in per_case
                ),
                "max_abs_risk_rel": max(abs(r["vs_ref"]["risk_rel"]) for r in per_case),
                "max_abs_duration_rel": max(r["vs_ref"]["duration_max_abs_rel"] for r in per_case),
                "sign": _sign(
                    [r["vs_ref"][k] for r in per_case for k in ("energy_rel", "risk_rel")]
                ),
                "max_cross_track_m": max(r["max_cross_track_m"] for r in per_case),
                "fails": sorted({f for r in per_case for f in r["fails"]}),
            }
        )
    ok = [s for s in summary if not s["fails"]]
    best = min(ok, key=lambda s: s["cpu_s"]) if ok else None
    out = {
        "config": {
            "rates_hz": cfg.rates_hz,
            "iterations": cfg.iterations,
            "solvers": cfg.solvers,
            "control_hz": CONTROL_HZ,
            "reference": asdict(cfg.reference),
            "cases": [asdict(c) for c in cfg.cases],
        },
        "tolerances": {
            "energy_rel": ENERGY_TOL,
            "risk_rel": RISK_TOL,
            "duration_rel": DURATION_TOL,
            "cross_track_extra_m": CROSS_TRACK_EXTRA_M,
        },
        "machine": {
            "python": platform.python_version(),
            "cores": os.cpu_count(),
            "affinity": pinned,
            "load_average_at_start": list(os.getloadavg()),
        },
        "code": code_state(),
        "reference": refs,
        "rows": rows,
        "summary": summary,
        "recommended": best,
    }
    if cfg.team_check:
        out["team"] = run_team_check(cfg)
    out["steady_rolling"] = {
        name: run_steady_grid(cfg, plants[case]) for name, case in STEADY_CASES.items()
    }
    if cfg.cylinder_check:
        out["wheel_shapes"] = run_cylinder_check(cfg, plants)
    out["total_wall_s"] = time.perf_counter() - t_start
    return out


# -- the report -----------------------------------------------------------------------------------


def _pct(x: float) -> str:
    return f"{100 * x:+.2f}%"


def render(res: dict) -> str:
    cfg, tol, m = res["config"], res["tolerances"], res["machine"]
    ref_s = cfg["reference"]
    lines = [
        "# Physics fidelity",
        "",
        f"`python benchmarks/fidelity.py` — Python {m['python']}, {m['affinity']}, load average "
        f"at start {', '.join(f'{x:.2f}' for x in m['load_average_at_start'])}; total "
        f"{res['total_wall_s']:.0f} s. Control at {cfg['control_hz']} Hz for every setting "
        f"(control_every = hz / {cfg['control_hz']}); reference {ref_s['physics_hz']} Hz / "
        f"{ref_s['solver_iterations']} iterations ({ref_s['solver']} solver), control every {ref_s['physics_hz'] // ref_s['control_hz']} steps.",
        f"Code: commit {res['code']['commit']}"
        + (
            f", with uncommitted changes to {', '.join(res['code']['modified_since_commit'])}"
            if res["code"]["modified_since_commit"]
            else ""
        )
        + " (content hashes in the JSON).",
        "",
        "Cases: "
        + "; ".join(
            f"`{c['name']}` (Map {c['world']}, one {c['fleet']}, depot -> "
            f"{' -> '.join(c['route'])})"
            for c in cfg["cases"]
        )
        + ".",
        "",
        "Errors are relative to the reference: energy = battery used (idle + inspection + "
        "drive), drive = the wheel part of it. Cross-track = distance of the base from the "
        "planned polyline, sampled every control step while travelling; wall = closest "
        "approach of any robot link to the walls (capped at 0.05 m; negative = penetration). "
        "CPU s = process CPU time inside `run_until_decision` only (one robot; the 3-robot "
        "cost is in speed.md).",
        "",
        "## Reference",
        "",
        "Energy as MissionSim samples it (at the control rate) and, in brackets, integrated every "
        "physics step (the truth the grid is also compared with).",
        "",
        "| case | paths (key, planned m) | energy % | drive % | risk | durations s | max x-track m "
        "| min wall m | CPU s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in res["reference"].items():
        lines.append(
            f"| {name} | {r['paths_key']}, {r['planned_length_m']:.2f} | "
            f"{r['energy_pct']:.3f} ({r['energy_phys_pct']:.3f}) | "
            f"{r['drive_energy_pct']:.3f} ({r['drive_energy_phys_pct']:.3f}) | {r['risk']:.5f} | "
            f"{', '.join(f'{d:.2f}' for d in r['durations_s'])} | {r['max_cross_track_m']:.3f} | "
            f"{r['min_wall_distance_m']:.3f} | {r['cpu_s']:.2f} |"
        )
    for name, rows in res["rows"].items():
        lines += [
            "",
            f"## {name}",
            "",
            "energy %, energy err, drive err: as MissionSim reports them (sampled at the control "
            "rate), against the reference sampled the same way. Physics-rate: both sides "
            "integrated every physics step (the physics setting's error alone). Reported vs "
            "truth: MissionSim's figure against the reference integrated every physics step. "
            "Durations in the JSON.",
            "",
            "| setting | energy % | energy err | drive err | physics-rate err: energy (drive) "
            "| reported vs truth: energy (drive) | risk err | max duration err | wheel torque err "
            "| max x-track m | min wall m | CPU s | verdict |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in rows:
            e = r["vs_ref"]
            lines.append(
                f"| {r['setting']} | {r['energy_pct']:.3f} | {_pct(e['energy_rel'])} | "
                f"{_pct(e['drive_energy_rel'])} | {_pct(e['energy_phys_rel'])} "
                f"({_pct(e['drive_energy_phys_rel'])}) | {_pct(e['energy_vs_truth_rel'])} "
                f"({_pct(e['drive_energy_vs_truth_rel'])}) | {_pct(e['risk_rel'])} | "
                f"{100 * e['duration_max_abs_rel']:.2f}% | {_pct(e['wheel_torque_rel'])} | "
                f"{r['max_cross_track_m']:.3f} | {r['min_wall_distance_m']:.3f}"
                f"{' PENETRATION' if r['penetration'] else ''} | {r['cpu_s']:.2f} | "
                f"{'ok' if not r['fails'] else 'fails: ' + ', '.join(r['fails'])} |"
            )
    steady = {
        row["setting"]: min(
            r["wheel_speed_fraction"]
            for sr in res["steady_rolling"].values()
            for r in sr["rows"]
            if r["setting"] == row["setting"]
        )
        for row in next(iter(res["steady_rolling"].values()))["rows"]
    }
    lines += [
        "",
        "## Summary (all cases)",
        "",
        "Energy err: the battery energy as MissionSim reports it. Drive (physics-rate): the "
        "wheel-drive part, both sides integrated every physics step. "
        "Sign: whether the setting's energy and risk errors all over-estimate (the safe side for "
        "battery and risk bounds), all under-estimate, or are mixed. Wheel speed: the steady "
        "open-loop wheel speed as a fraction of the commanded one (below; the lower of the two "
        "robot types).",
        "",
        "| setting | CPU s | max energy err | max drive err (physics-rate) | max risk err "
        "| max duration err | sign | wheel speed | max x-track m | verdict |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for s in res["summary"]:
        st = steady.get(s["setting"])
        lines.append(
            f"| {s['setting']} | {s['cpu_s']:.2f} | {100 * s['max_abs_energy_rel']:.2f}% | "
            f"{100 * s['max_abs_drive_phys_rel']:.2f}% | "
            f"{100 * s['max_abs_risk_rel']:.2f}% | {100 * s['max_abs_duration_rel']:.2f}% | "
            f"{s['sign']} | {100 * st:.1f}% | "
            f"{s['max_cross_track_m']:.3f} | "
            f"{'ok' if not s['fails'] else 'fails: ' + ', '.join(s['fails'])} |"
        )
    ctrl_signed = [r["ctrl_vs_phys_drive_rel"] for rows in res["rows"].values() for r in rows]
    ctrl = [abs(x) for x in ctrl_signed]
    ctrl_tot = [abs(r["ctrl_vs_phys_total_rel"]) for rows in res["rows"].values() for r in rows]
    recon = max(abs(r["reconstruction_error_j"]) for rows in res["rows"].values() for r in rows)
    lines += [
        "",
        "## Control-rate energy sampling",
        "",
        f"`MissionSim` samples the wheel power once per control step (at {cfg['control_hz']} "
        "Hz), just before it sends the next wheel command, and holds it for the period. "
        "Integrating the same trajectory's wheel power at every "
        "physics step instead changes the drive energy by at most "
        f"{100 * max(ctrl):.2f}% (median {100 * statistics.median(ctrl):.2f}%) over all settings "
        f"and cases (mean signed difference of the sampled value "
        f"{100 * statistics.fmean(ctrl_signed):+.2f}%), the total energy by at most "
        f"{100 * max(ctrl_tot):.2f}%. "
        f"(Check of the reconstruction: MissionSim's battery minus idle, inspection and sampled "
        f"drive energy is at most {recon:.2e} J.)",
    ]
    best = res["recommended"]
    tol_text = (
        f"energy used (as reported) and risk within {100 * tol['energy_rel']:g}% / "
        f"{100 * tol['risk_rel']:g}% of the reference, every option duration within "
        f"{100 * tol['duration_rel']:g}%, max cross-track no more than "
        f"{tol['cross_track_extra_m']:g} m above the reference's, no wall penetration, every "
        "option successful"
    )
    lines += ["", "## Recommendation", ""]
    if best:
        lines.append(
            f"**{best['setting']}, control every {best['control_every']} steps**: the least CPU "
            f"time ({best['cpu_s']:.2f} s for all cases) of the settings that meet the "
            f"tolerances ({tol_text}). Its worst energy error is "
            f"{100 * best['max_abs_energy_rel']:.2f}% (drive part, physics-rate: "
            f"{100 * best['max_abs_drive_phys_rel']:.2f}%), worst risk error "
            f"{100 * best['max_abs_risk_rel']:.2f}%, max cross-track "
            f"{best['max_cross_track_m']:.3f} m."
        )
    else:
        lines.append(f"No setting meets the tolerances ({tol_text}).")
    if "team" in res:
        tm = res["team"]
        ref = tm["reference"]
        rids = list(ref["robots"])
        lines += [
            "",
            "## Team rollout (three robots, traffic)",
            "",
            f"Map {tm['world']}, fleet `{tm['fleet']}`, the patrol routes `benchmarks/speed.py` "
            "times, through `run_routes`: per robot energy used % and risk, and the mission's "
            "simulated time, against the reference. Not part of the verdict: traffic (waiting, "
            "yielding, backing off) turns small timing differences into different events, so "
            "these errors can jump between neighbouring settings.",
            "",
            f"Reference: mission {ref['sim_time_s']:.1f} s, {ref['robot_contacts']} robot "
            "contact(s); "
            + "; ".join(
                f"{rid} {r['energy_used_pct']:.2f}% / risk {r['risk']:.4f} / done at "
                f"{r['sim_time_s']:.1f} s"
                for rid, r in ref["robots"].items()
            )
            + f"; {ref['cpu_s']:.1f} CPU s.",
            "",
            "| setting | "
            + " | ".join(f"{rid} energy err | {rid} risk err" for rid in rids)
            + " | mission time err | contacts | CPU s |",
            "|---|" + "---|---|" * len(rids) + "---|---|---|",
        ]
        for row in tm["rows"]:
            e = row["vs_ref"]
            lines.append(
                f"| {row['setting']} | "
                + " | ".join(
                    f"{_pct(e['robots'][rid]['energy_used_pct'])} | "
                    f"{_pct(e['robots'][rid]['risk'])}"
                    for rid in rids
                )
                + f" | {_pct(e['mission_time_rel'])} | {row['robot_contacts']} | "
                f"{row['cpu_s']:.1f} |"
            )
    lines += [
        "",
        "## Steady rolling, open loop",
        "",
        "One robot, both wheels commanded to 80% of top speed, straight along the corridor east "
        "of the depot for 6 s; means over the last 4 s. Model torque: what `PlantSim` applies, "
        "rolling arm x half the robot's weight + joint damping x wheel speed; the wheels' "
        "share of the weight is the floor's measured normal force on them (the casters roll "
        "freely and carry the rest).",
    ]
    for name, sr in res["steady_rolling"].items():
        ref = sr["reference"]
        lines += [
            "",
            f"**{name}**: the reference reaches {100 * ref['wheel_speed_fraction']:.2f}% of the "
            f"commanded wheel speed, {ref['speed_mps']:.4f} m/s, with "
            f"{ref['mean_torque_nm']:.4f} N m per wheel (model {ref['model_torque_nm']:.4f}; "
            f"wheels carry {100 * ref['wheel_share_of_weight']:.0f}% of the weight).",
            "",
            "| setting | wheel speed / commanded | ground speed err | wheel torque N m | torque "
            "err | model torque N m | torque st. dev. N m |",
            "|---|---|---|---|---|---|---|",
        ]
        for row in sr["rows"]:
            lines.append(
                f"| {row['setting']} | {100 * row['wheel_speed_fraction']:.1f}% | "
                f"{_pct(row['speed_rel'])} | {row['mean_torque_nm']:.4f} | "
                f"{_pct(row['torque_rel'])} | {row['model_torque_nm']:.4f} | "
                f"{row['torque_stdev_nm']:.4f} |"
            )
    if "wheel_shapes" in res:
        ws = res["wheel_shapes"]
        lines += [
            "",
            "## Wheel collision shape",
            "",
            "Open loop, both wheels at 80% of top speed, straight along Map C's corridor; mean "
            "wheel torque over the last 4 of 6 s (steady rolling: rolling resistance and joint "
            "damping).",
            "",
            f"| wheels | reference torque N m | {label(PhysicsSettings())} torque N m | error | "
            "speed ref / default m/s |",
            "|---|---|---|---|---|",
        ]
        for shape, d in ws["steady"].items():
            a, b = d["reference"], d["coarse"]
            lines.append(
                f"| {shape} | {a['mean_torque_nm']:.4f} | {b['mean_torque_nm']:.4f} | "
                f"{_pct(b['torque_rel'])} | {a['speed_mps']:.3f} / {b['speed_mps']:.3f} |"
            )
        ro = ws["rollout"]
        e = ro["coarse"]["vs_ref"]
        lines += [
            "",
            f"`{ro['case']}` with cylinder wheels, {label(PhysicsSettings())} against the reference with "
            f"cylinder wheels: energy {_pct(e['energy_rel'])}, drive energy "
            f"{_pct(e['drive_energy_rel'])}, mean wheel torque {_pct(e['wheel_torque_rel'])}, risk "
            f"{_pct(e['risk_rel'])}; success {ro['coarse']['success']} (reference "
            f"{ro['reference']['success']}), max cross-track "
            f"{ro['coarse']['max_cross_track_m']:.3f} m.",
        ]
    return "\n".join(lines) + "\n"


def main() -> None:
    python_loop_only()  # this benchmark times the Python loop's own calls
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cpu", type=int, default=0, help="core to pin to (-1: do not pin)")
    parser.add_argument("--rates", default="30,60,120", help="physics rates of the grid, Hz")
    parser.add_argument("--iterations", default="1,4,12", help="solver iterations of the grid")
    parser.add_argument("--solvers", default="dantzig,si", help="constraint solvers of the grid")
    parser.add_argument("--no-cylinder", action="store_true", help="skip the wheel-shape check")
    parser.add_argument("--no-team", action="store_true", help="skip the three-robot rollouts")
    parser.add_argument("--out", default=str(RESULTS / "fidelity"), help="output stem")
    args = parser.parse_args()
    cfg = FidelityConfig(
        rates_hz=tuple(int(x) for x in args.rates.split(",")),
        iterations=tuple(int(x) for x in args.iterations.split(",")),
        solvers=tuple(args.solvers.split(",")),
        cpu=None if args.cpu < 0 else args.cpu,
        cylinder_check=not args.no_cylinder,
        team_check=not args.no_team,
    )
    res = run(cfg)
    stem = Path(args.out)
    stem.parent.mkdir(parents=True, exist_ok=True)
    stem.with_suffix(".json").write_text(json.dumps(res, indent=2, default=str) + "\n")
    stem.with_suffix(".md").write_text(render(res))
    print(render(res))
    print(f"wrote {stem.with_suffix('.md')}")


if __name__ == "__main__":
    main()

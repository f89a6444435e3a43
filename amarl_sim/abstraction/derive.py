"""Derive the abstraction table of a plant: option costs measured in the physics, with bounds.

Two calibrations, chosen by the settings' type:

* **team** (``TeamCalibrationSettings``, the default): missions of the whole fleet in the
  noisy plant (:mod:`amarl_sim.abstraction.team`). The table handed to synthesis is
  conservative: every energy, risk and duration is an upper confidence bound on its quantile
  (``confidence`` for both), each with its mean, spread and sample count beside it; held-out
  missions check it (``report["holdout"]``).
* **solo** (``SoloCalibrationSettings``): the option driven ``rollouts`` times by one robot
  alone; the table holds the means. A reference (and the quick table of the test suite), not a
  basis for guarantees: it leaves out what the robots cost each other.

Both keep the **model** beside the physics: the planned path driven at top speed, the battery
model with the analytic cruise draw (rolling resistance and drivetrain damping), the dose model
integrated along the path and during the dwell, so that the report shows how well the two
agree. Results are cached by a hash of world, fleet, paths, settings, noise and physics.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import statistics
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from amarl_sim.abstraction.residuals import episode_residuals, holdout_reports, shared_share
from amarl_sim.abstraction.table import AbstractionTable, DwellCost, OptionCost
from amarl_sim.abstraction.team import (
    TeamCalibrationSettings,
    build_table,
    calibrate_team,
    dwell_key,
    entry_statistics,
    holdout_check,
    leg_key,
    mission_factor,
)
from amarl_sim.fleet import Fleet, RobotType
from amarl_sim.geometry import path_length
from amarl_sim.models.noise import noise_record
from amarl_sim.models.radiation import dose_rate_gy_per_s
from amarl_sim.planning.options import cache_dir
from amarl_sim.plant import Plant
from amarl_sim.util.cachefile import cached_json
from amarl_sim.world import DEPOT

#: Bump when the derivation changes, so that stale caches are not reused.
#: 3: coverage samples one per robot, entry and mission. 4: the calibration's missions in a
#: rebuilt plant again (from commit 541b60d a calibration's plant kept its robots' bodies
#: between missions, which is not exact: MissionSim's keep_bodies; tables cached since then
#: are not the published ones).
DERIVATION_VERSION = 4


@dataclass(frozen=True)
class SoloCalibrationSettings:
    """The single-robot calibration (a reference): each option driven alone.

    Args:
        rollouts: physics executions per option.
        seed: seeds the plant of the first rollout; later rollouts count up from it.
        noise: drive in the noisy plant.
    """

    rollouts: int = 3
    seed: int = 0
    noise: bool = True

    def __post_init__(self) -> None:
        if self.rollouts < 1:
            raise ValueError(f"rollouts must be >= 1, got {self.rollouts}")


CalibrationSettings = TeamCalibrationSettings | SoloCalibrationSettings
"""Either calibration's settings."""

__all__ = ["CalibrationSettings", "SoloCalibrationSettings", "TeamCalibrationSettings",
           "derive_abstraction", "model_figures"]


def cruise_drive_power_w(rtype: RobotType) -> float:
    """Model of the drive's electrical draw at top speed on flat floor (W).

    Rolling resistance of both wheels (the plant's: arm x half the weight each) plus their
    drivetrain damping, times wheel speed, over the motor efficiency.
    """
    omega = rtype.max_wheel_speed_radps
    mech = 2.0 * rtype.wheel_rolling_torque_nm * omega
    mech += 2.0 * rtype.wheel_joint_damping_nms * omega * omega
    return mech / rtype.motor_efficiency


def model_leg(plant: Plant, rtype: RobotType, origin: str, target: str) -> dict[str, float]:
    """Model prediction of one leg: path at top speed, battery and dose models."""
    path = plant.option_paths[rtype.name].path(origin, target)
    length = path_length(path)
    v = rtype.max_speed_mps
    duration = length / v
    energy_j = (rtype.idle_power_w + cruise_drive_power_w(rtype)) * duration
    dose = 0.0
    step = 0.05
    for a, b in zip(path, path[1:], strict=False):
        n = max(1, int(math.ceil(math.dist(a, b) / step)))
        for k in range(n):
            t = (k + 0.5) / n
            x, y = a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])
            dose += dose_rate_gy_per_s(x, y, plant.world.sources, rtype.shielding_factor) * (
                math.dist(a, b) / n / v
            )
    return {
        "energy_pct": 100.0 * energy_j / rtype.capacity_j,
        "risk": dose / rtype.damage_dose_gy,
        "duration_s": duration,
        "length_m": length,
    }


def model_dwell(plant: Plant, rtype: RobotType, point: str) -> dict[str, float]:
    """Model prediction of one inspection: idle plus payload draw, dose rate at the point."""
    t = plant.world.mission.inspection_s
    x, y = plant.world.patrol_points[point].at
    rate = dose_rate_gy_per_s(x, y, plant.world.sources, rtype.shielding_factor)
    return {
        "energy_pct": 100.0
        * (rtype.idle_power_w + rtype.inspection_power_w)
        * t
        / rtype.capacity_j,
        "risk": rate * t / rtype.damage_dose_gy,
        "duration_s": t,
    }


def _physics_option(
    plant: Plant, rtype: RobotType, origin: str, target: str, settings: SoloCalibrationSettings,
    seed: int,
) -> dict[str, Any]:
    from amarl_sim.sim.mission import MissionSim

    fleet = Fleet((rtype,), plant.fleet.source_file)
    ms = MissionSim(
        plant.world, fleet, plant.option_paths, seed=seed, noise=settings.noise,
        start_locations={"robot_0": origin},
    )
    try:
        ms.start_option("robot_0", target)
        ms.run_until_decision()  # one robot, one option: it returns when the option ends
        rec = ms.robots["robot_0"].options[-1]
    finally:
        ms.close()
    return {
        "success": rec.success,
        "reason": rec.reason,
        "travel_energy_pct": rec.travel_energy_pct,
        "travel_risk": rec.travel_risk,
        "travel_s": rec.travel_s,
        "dwell_energy_pct": rec.energy_pct - rec.travel_energy_pct,
        "dwell_risk": rec.risk - rec.travel_risk,
        "dwell_s": rec.duration_s - rec.travel_s,
    }


def _stats(values: list[float]) -> tuple[float, float]:
    mean = statistics.fmean(values)
    std = statistics.stdev(values) if len(values) > 1 else 0.0
    return mean, std


def _cache_key(plant: Plant, settings: CalibrationSettings) -> str:
    # pybullet only when it is needed
    from amarl_sim.sim.physics import MODEL_VERSION, PhysicsSettings

    data = {
        "world": plant.world.hash, "fleet": plant.fleet.hash,
        "paths": {k: v.key for k, v in plant.option_paths.items()},
        "method": _method(settings), "settings": _settings_record(settings),
        "version": DERIVATION_VERSION,
        # the plant's noise as resolved (defaults included), not only as the files spell it
        "noise": noise_record(plant.world.noise, {t.name: t.noise for t in plant.fleet.types}),
        # the rollouts run at the default physics settings: a new default is a new table
        "physics_model": MODEL_VERSION, "physics": asdict(PhysicsSettings()),
    }
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def _settings_record(settings: CalibrationSettings) -> dict[str, Any]:
    """The settings as their cache key and report hold them (the team calibration's full
    mode as before its targeted mode existed: ``TeamCalibrationSettings.record``)."""
    if isinstance(settings, TeamCalibrationSettings):
        return settings.record()
    return asdict(settings)


def _method(settings: CalibrationSettings) -> str:
    return "team" if isinstance(settings, TeamCalibrationSettings) else "solo"


def model_figures(plant: Plant) -> dict[str, dict[str, float]]:
    """The path model's prediction of every leg and inspection, by entry key."""
    names = list(plant.world.locations)
    out: dict[str, dict[str, float]] = {}
    for rtype in {t.name: t for t in plant.fleet.types}.values():
        for a in names:
            for b in names:
                if a != b:
                    out[leg_key(rtype.name, a, b)] = model_leg(plant, rtype, a, b)
        for p in plant.world.point_names:
            out[dwell_key(rtype.name, p)] = model_dwell(plant, rtype, p)
    return out


def derive_abstraction(
    plant: Plant, settings: CalibrationSettings | None = None, progress: bool = False,
    workers: int | None = None, chooser: Callable[..., Any] | None = None,
) -> tuple[AbstractionTable, dict[str, Any]]:
    """The abstraction table of a plant and its calibration report.

    Args:
        plant: world, fleet and option paths.
        settings: ``TeamCalibrationSettings`` (default) or ``SoloCalibrationSettings``.
        progress: show a progress bar while calibrating.
        workers: processes for the team calibration (default: every core).
        chooser: the targeted mode's choice of allocation,
            ``amarl_sim.synthesis.targeted.allocation_chooser`` (the synthesis is a layer
            above: it is given, not imported); needed only when a targeted calibration runs;
            called as ``chooser(plant, settings, model=...)`` with the path model's figures.

    Returns:
        ``(table, report)``. Team: the conservative table (bounds, means beside them) and a
        report with every entry's statistics, the held-out check and the provenance. Solo: the
        table of means and, per type and option, the model figures and the physics mean and
        spread.
    """
    settings = settings or TeamCalibrationSettings()
    key = _cache_key(plant, settings)
    cache_file = cache_dir() / "abstraction" / f"{plant.world.name}_{key}.json"

    # What an interrupted team calibration has done, beside the entry it makes (same key).
    progress_file = cache_file.with_name(f"{cache_file.stem}.partial.json")

    def calibrate() -> dict[str, Any]:
        if isinstance(settings, TeamCalibrationSettings):
            targeted = settings.mode == "targeted"
            if targeted and chooser is None:
                raise ValueError(
                    "the targeted team calibration chooses allocations with the synthesis: "
                    "pass chooser=amarl_sim.synthesis.targeted.allocation_chooser (amarl "
                    "synth --calibration targeted does)")
            model = model_figures(plant)
            choose = chooser(plant, settings, model=model) if targeted else None
            raw = calibrate_team(plant, settings, model,
                                 workers or os.cpu_count() or 1, progress, progress_file,
                                 choose=choose)
        else:
            raw = _calibrate(plant, settings, progress)
        raw["key"] = key
        return raw

    raw = cached_json(cache_file, calibrate, f"map {plant.world.name}'s calibration")
    progress_file.unlink(missing_ok=True)  # the entry is whole: nothing to go on from
    if isinstance(settings, SoloCalibrationSettings):
        return _table_from_report(plant, raw), raw

    def derive() -> dict[str, Any]:
        table, report = _team_table(plant, settings, raw)
        # Through JSON, as a cached one comes back: the same objects either way.
        return json.loads(json.dumps({"table": table.to_dict(), "report": report}))

    # The table and report, a pure function of the samples, the settings and this code, are
    # cached beside the samples (their statistics import scipy.stats: a second of every synth).
    derived_file = cache_file.with_name(f"{cache_file.stem}.table_{_code_hash()}.json")
    data = cached_json(derived_file, derive, f"map {plant.world.name}'s table")
    return AbstractionTable.from_dict(data["table"]), data["report"]


#: The sources the derived table depends on, besides the samples and the settings.
_DERIVATION_SOURCES = ("abstraction/confidence.py", "abstraction/derive.py",
                       "abstraction/table.py", "abstraction/team.py", "models/noise.py",
                       "models/radiation.py", "runtime/monitor.py")


@functools.cache
def _code_hash() -> str:
    """A hash of :data:`_DERIVATION_SOURCES`: changed code never reads a stale table."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for rel in _DERIVATION_SOURCES:
        h.update((root / rel).read_bytes())
    return h.hexdigest()[:12]


def _team_table(
    plant: Plant, settings: TeamCalibrationSettings, samples: dict[str, Any]
) -> tuple[AbstractionTable, dict[str, Any]]:
    c = settings.confidence
    stats = entry_statistics(samples, c)
    provenance = {
        "method": "team",
        "fleet": plant.fleet.spec,
        "noise": "on" if settings.noise else "off",
        "noise_parameters": noise_record(
            plant.world.noise, {t.name: t.noise for t in plant.fleet.types}
        ),
        "seed": settings.seed,
        "confidence": c,
        "quantile": c,
        "bound": "per mission: each mean times a factor rho, the order-statistic upper "
        "confidence bound on the quantile of held-out missions' cost over the sum of their "
        "options' means (a robot's energy, per type; the team's risk); per option: each cost's "
        "quantile bound (an order statistic; a normal tolerance bound where an entry has "
        "fewer samples)",
        "min_samples": samples["min_samples"],
        "coverage_missions": samples["missions"]["coverage"],
        "holdout_missions": samples["missions"]["holdout"],
        "rounds": samples["rounds"],
        "simulated_s": round(samples["sim_time_s"], 1),
        "cache_key": samples.get("key", ""),
    }
    if "targeted" in samples:  # which entries are calibrated, which provisional
        provenance["targeted"] = samples["targeted"]
    factors = mission_factor(samples, stats, c)
    provenance["mission_factors"] = {
        "energy": {t: f["rho"] for t, f in factors["energy"].items()},
        "risk": factors["risk"]["rho"],
        "samples": {
            **{f"energy_{t}": f["bound"]["n"] for t, f in factors["energy"].items()},
            "risk": factors["risk"]["bound"]["n"],
        },
    }
    table, notes = build_table(plant, stats, factors, c, provenance)
    check = holdout_check(table, samples, c)
    methods = [
        rec[q]["method"]
        for kind in ("legs", "dwell")
        for rec in stats[kind].values()
        for q in ("energy_pct", "risk")
    ]
    short = samples.get("short", {})
    if "targeted" in samples:
        rec = samples["targeted"]
        prov = rec["provisional"]
        notes.append(
            f"targeted calibration: {len(prov['legs'])} legs and {len(prov['dwell'])} "
            f"inspections provisional (the first pass gave each {rec['first_samples']} "
            f"samples, fewer than {rec['full_samples']}): no allocation may use them for a "
            "claim"
        )
    if short:
        notes.append(
            f"{len(short)} entries have fewer than {samples['min_samples']} samples after "
            f"{samples['rounds']} rounds: their bounds assume a normal cost"
        )
    report = {
        "method": "team",
        "settings": settings.record(),
        "provenance": provenance,
        "statistics": stats,
        "holdout": check,
        "mission_factors": factors,
        "bound_methods": {m: methods.count(m) for m in sorted(set(methods))},
        "notes": notes,
        "model": model_figures(plant),
        "wall_s": samples.get("wall_s"),
        "residual_shares": residual_shares(table, samples),
    }
    return table, report


def residual_shares(table: AbstractionTable, samples: dict[str, Any]) -> dict[str, Any]:
    """Per robot and quantity, how much of the held-out missions' residual variance one
    mission's options share, the residuals being the runtime monitor's
    (:mod:`amarl_sim.abstraction.residuals`; the monitor's test assumes at most
    ``MonitorConfig.shared`` and checks this record at a run's start:
    ``runtime.monitor.assumption_check``)."""
    out: dict[str, Any] = {}
    residuals = episode_residuals(table, holdout_reports(samples["holdout"]))
    for (rid, q), eps in sorted(residuals.items()):
        st = shared_share(eps)
        out.setdefault(rid, {})[q] = {k: round(v, 4) if isinstance(v, float) else v
                                      for k, v in st.items()}
    return out


def _calibrate(plant: Plant, settings: SoloCalibrationSettings, progress: bool) -> dict[str, Any]:
    world = plant.world
    names = list(world.locations)
    types = {t.name: t for t in plant.fleet.types}
    jobs = [(t, a, b) for t in types for a in names for b in names if a != b]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(
            total=len(jobs) * settings.rollouts, desc=f"calibrating {world.name}", unit="run"
        )
    legs: dict[str, Any] = {}
    dwell_runs: dict[str, list[dict]] = {}
    for n, (tname, a, b) in enumerate(jobs):
        rtype = types[tname]
        runs = []
        for k in range(settings.rollouts):
            runs.append(_physics_option(plant, rtype, a, b, settings, settings.seed + 1000 * n + k))
            if bar is not None:
                bar.update(1)
        ok = [r for r in runs if r["success"]] or runs
        e, e_sd = _stats([r["travel_energy_pct"] for r in ok])
        rk, rk_sd = _stats([r["travel_risk"] for r in ok])
        d, d_sd = _stats([r["travel_s"] for r in ok])
        legs[f"{tname}:{a}>{b}"] = {
            "model": model_leg(plant, rtype, a, b),
            "physics": {
                "energy_pct": e, "energy_pct_std": e_sd, "risk": rk, "risk_std": rk_sd,
                "duration_s": d, "duration_s_std": d_sd,
                "success_prob": sum(r["success"] for r in runs) / len(runs),
                "failures": [r["reason"] for r in runs if not r["success"]],
            },
        }
        if b != DEPOT:
            dwell_runs.setdefault(f"{tname}:{b}", []).extend(r for r in runs if r["success"])
    if bar is not None:
        bar.close()
    dwell = {}
    for key, runs in dwell_runs.items():
        tname, point = key.split(":")
        e, e_sd = _stats([r["dwell_energy_pct"] for r in runs])
        rk, rk_sd = _stats([r["dwell_risk"] for r in runs])
        d, _ = _stats([r["dwell_s"] for r in runs])
        dwell[key] = {
            "model": model_dwell(plant, types[tname], point),
            "physics": {"energy_pct": e, "energy_pct_std": e_sd, "risk": rk, "risk_std": rk_sd,
                        "duration_s": d},
        }
    return {"method": "solo", "world": world.name, "settings": asdict(settings), "legs": legs,
            "dwell": dwell}


def _table_from_report(plant: Plant, report: dict[str, Any]) -> AbstractionTable:
    legs = {}
    for key, entry in report["legs"].items():
        tname, pair = key.split(":")
        a, b = pair.split(">")
        ph = entry["physics"]
        if ph["success_prob"] <= 0.0:
            continue  # never completed: the move is not available to this type
        legs[(tname, a, b)] = OptionCost(
            tname, a, b, ph["energy_pct"], ph["risk"], ph["duration_s"], ph["success_prob"],
            energy_pct_std=ph["energy_pct_std"], risk_std=ph["risk_std"],
        )
    dwell = {}
    for key, entry in report["dwell"].items():
        tname, point = key.split(":")
        ph = entry["physics"]
        dwell[(tname, point)] = DwellCost(
            tname, point, ph["energy_pct"], ph["risk"], ph["duration_s"],
            energy_pct_std=ph["energy_pct_std"], risk_std=ph["risk_std"],
        )
    m = plant.world.mission
    return AbstractionTable(
        world=plant.world.name, points=plant.world.point_names,
        robots=tuple(zip(plant.fleet.robot_ids, (t.name for t in plant.fleet.types), strict=True)),
        visits=m.visits_per_point, max_risk=m.max_risk, min_battery_pct=m.min_battery_pct,
        legs=legs, dwell=dwell, world_hash=plant.world.hash, fleet_hash=plant.fleet.hash,
    )


def agreement_summary(report: dict[str, Any]) -> dict[str, float]:
    """Median relative differences (physics mean vs model) of energy, risk and duration over
    legs."""
    if report.get("method") == "team":
        pairs = [
            (rec[f]["mean"], report["model"][key][f], f)
            for key, rec in report["statistics"]["legs"].items()
            for f in ("energy_pct", "risk", "duration_s")
            if rec[f]["n"]
        ]
    else:
        pairs = [
            (e["physics"][f], e["model"][f], f)
            for e in report["legs"].values()
            for f in ("energy_pct", "risk", "duration_s")
        ]
    out = {}
    for field in ("energy_pct", "risk", "duration_s"):
        diffs = [(ph - mo) / mo for ph, mo, f in pairs if f == field and mo > 1e-12]
        out[f"{field}_median_rel_diff"] = statistics.median(diffs) if diffs else 0.0
    return out


def save_report(report: dict[str, Any], path: Path) -> None:
    path.write_text(json.dumps(report, indent=1, sort_keys=True) + "\n")

"""A door shuts: the option paths re-planned around it, and the legs they change re-calibrated.

:func:`replan` is the robots' navigation meeting the new map: the world with the door shut
(``World.with_door_closed``), its option paths planned with OMPL (``plan_options``, cached on
the closed world's hash), or with the planner its world file names (``planner: visibility``:
cached on its geometry), and each robot type's paths taken from it where the old path went
through the door's gap or within the type's clearance of the new wall; every other path stays
as it was, so only the legs the door changes change.

:func:`recalibrate` is the abstraction catching up (with ``--monitor``): for every changed leg
and robot type it drives the leg alone in the physics, ``rollouts`` times on the old path and on
the new one with the same seeds (noise on), and shifts the table's entry by the paired mean
difference: energy, risk and duration, the upper bounds by the difference's one-sided 95 %
t bound on top, so the margin the calibration measured (traffic, the mission factor) is kept
and the new path's extra cost is added with its own uncertainty. A robot that adaptation gave
a type of its own (a worn pack: its energy scaled) gets the energy shift at its scale. A leg
that fails on the new path in some rollouts gets that success rate.
"""

from __future__ import annotations

import hashlib
import json
import math
import statistics
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from amarl_sim.abstraction.table import AbstractionTable
from amarl_sim.geometry import Box, distance_to_boxes, path_crosses
from amarl_sim.planning.options import OptionPaths, PlannerSettings, plan_options_for
from amarl_sim.plant import Plant
from amarl_sim.runtime.adapt import TableChange
from amarl_sim.util.cachefile import cache_dir, cached_json
from amarl_sim.world import Doorway

#: Physics executions per changed leg and path (old and new) in :func:`recalibrate`.
RECALIBRATION_ROLLOUTS = 8
#: Seeds of those executions start here (apart from every calibration's).
RECALIBRATION_SEED = 900_000


@dataclass(frozen=True)
class Replanned:
    """The plant with the door shut, and per robot type the legs whose path changed."""

    plant: Plant
    doorway: Doorway
    changed: dict[str, tuple[tuple[str, str], ...]]
    seconds: float

    @property
    def legs_changed(self) -> int:
        return sum(len(v) for v in self.changed.values())


def _door_box(world: Any, doorway: Doorway) -> Box:
    (x0, y0), (x1, y1) = doorway.gap
    return Box((x0 + x1) / 2, (y0 + y1) / 2, math.dist((x0, y0), (x1, y1)),
               world.wall_thickness_m, math.atan2(y1 - y0, x1 - x0))


def _too_close(path: tuple, box: Box, clearance_m: float, step_m: float = 0.05) -> bool:
    xs, ys = [], []
    for (ax, ay), (bx, by) in zip(path, path[1:], strict=False):
        n = max(2, int(math.dist((ax, ay), (bx, by)) / step_m) + 1)
        xs.append(np.linspace(ax, bx, n))
        ys.append(np.linspace(ay, by, n))
    if not xs:
        return False
    d = distance_to_boxes(np.concatenate(xs), np.concatenate(ys), [box])
    return bool(np.min(d) < clearance_m)


def replan(plant: Plant, doorway: Doorway, settings: PlannerSettings | None = None,
           progress: bool = False) -> Replanned:
    """The plant with ``doorway`` shut and its option paths re-planned where they change."""
    t0 = time.perf_counter()
    closed = plant.world.with_door_closed(doorway.wall, doorway.door)
    box = _door_box(plant.world, doorway)
    radius = {t.name: t.footprint_radius_m for t in plant.fleet.types}
    paths: dict[str, OptionPaths] = {}
    changed: dict[str, tuple[tuple[str, str], ...]] = {}
    planned = plan_options_for(closed, {t: radius[t] for t in plant.option_paths}, settings,
                               progress=progress)
    for tname, old in plant.option_paths.items():
        fresh = planned[tname]
        merged, moved = {}, []
        for pair, poly in old.paths.items():
            if path_crosses(poly, *doorway.gap) or _too_close(poly, box, old.clearance_m):
                merged[pair] = fresh.paths[pair]
                moved.append(pair)
            else:
                merged[pair] = poly
        key = hashlib.sha256(f"{old.key}|{fresh.key}|{doorway.label}".encode()).hexdigest()[:16]
        paths[tname] = OptionPaths(old.clearance_m, merged, key)
        changed[tname] = tuple(sorted(moved))
    return Replanned(Plant(closed, plant.fleet, paths), doorway, changed,
                     time.perf_counter() - t0)


def _t95(n: int) -> float:
    from scipy import stats

    return float(stats.t.ppf(0.95, n - 1)) if n > 1 else math.inf


def _drive(plant: Plant, tname: str, a: str, b: str, rollouts: int) -> list[dict[str, Any]]:
    from amarl_sim.abstraction.derive import SoloCalibrationSettings, _physics_option

    rtype = next(t for t in plant.fleet.types if t.name == tname)
    settings = SoloCalibrationSettings(rollouts=rollouts, seed=RECALIBRATION_SEED, noise=True)
    return [_physics_option(plant, rtype, a, b, settings, RECALIBRATION_SEED + k)
            for k in range(rollouts)]


def leg_shifts(old: Plant, new: Replanned, rollouts: int = RECALIBRATION_ROLLOUTS
               ) -> dict[tuple[str, str, str], dict[str, float]]:
    """Per (type, origin, target) changed: the paired mean differences of the travel costs
    (new path minus old), their one-sided 95 % t bounds, and the new path's success rate.

    The drives are seeded, so the shifts are a function of the two plants, the legs and this
    code: they are cached (a resumed run, or the same door in another seed's run, reads them:
    Map B's take over a minute to drive)."""
    from amarl_sim.sim.physics import MODEL_VERSION, PhysicsSettings

    inputs = {
        "old_world": old.world.hash, "new_world": new.plant.world.hash, "fleet": old.fleet.hash,
        "old_paths": {t: v.key for t, v in old.option_paths.items()},
        "new_paths": {t: v.key for t, v in new.plant.option_paths.items()},
        "changed": {t: [list(leg) for leg in legs] for t, legs in sorted(new.changed.items())},
        "rollouts": rollouts, "seed": RECALIBRATION_SEED, "physics_model": MODEL_VERSION,
        "physics": asdict(PhysicsSettings()), "code": _code_hash(),
    }
    key = hashlib.sha256(json.dumps(inputs, sort_keys=True).encode()).hexdigest()[:16]
    path = cache_dir() / "recalibration" / f"{old.world.name}_{key}.json"

    def drive() -> dict[str, dict[str, float]]:
        shifts = _measure_shifts(old, new, rollouts)
        return json.loads(json.dumps({"|".join(k): v for k, v in shifts.items()}))

    data = cached_json(path, drive, f"re-calibrating the legs {new.doorway.label} changed")
    return {tuple(k.split("|")): v for k, v in data.items()}


def _code_hash() -> str:
    """This module's and the calibration drive's source: changed code drives the legs again."""
    from amarl_sim.abstraction import derive

    h = hashlib.sha256(Path(__file__).read_bytes())
    h.update(Path(derive.__file__).read_bytes())
    return h.hexdigest()[:12]


def _measure_shifts(old: Plant, new: Replanned, rollouts: int
                    ) -> dict[tuple[str, str, str], dict[str, float]]:
    out = {}
    for tname, legs in new.changed.items():
        for a, b in legs:
            before = _drive(old, tname, a, b, rollouts)
            after = _drive(new.plant, tname, a, b, rollouts)
            shift: dict[str, float] = {}
            for q, name in (("travel_energy_pct", "energy_pct"), ("travel_risk", "risk"),
                            ("travel_s", "duration_s")):
                d = [y[q] - x[q] for x, y in zip(before, after, strict=True)]
                mean = statistics.fmean(d)
                se = statistics.stdev(d) / math.sqrt(len(d)) if len(d) > 1 else 0.0
                shift[name], shift[f"{name}_ucb"] = mean, mean + _t95(len(d)) * se
            shift["success_rate"] = sum(r["success"] for r in after) / len(after)
            out[(tname, a, b)] = shift
    return out


def recalibrate(table: AbstractionTable, old: Plant, new: Replanned,
                rollouts: int = RECALIBRATION_ROLLOUTS) -> TableChange:
    """The table with every leg the re-planning changed shifted by what the physics measured
    (see the module docstring)."""
    shifts = leg_shifts(old, new, rollouts)
    base = dict(zip(old.fleet.robot_ids, (t.name for t in old.fleet.types), strict=True))
    of_type = {t: base[rid] for rid, t in table.robots}
    legs = dict(table.legs)
    changed = []
    for key, entry in table.legs.items():
        tname, a, b = key
        shift = shifts.get((of_type.get(tname, tname), a, b))
        if shift is None:
            continue
        own = table.legs.get((of_type.get(tname, tname), a, b))
        scale = 1.0
        if own is not None and own is not entry and (own.energy_pct_mean or own.energy_pct):
            scale = (entry.energy_pct_mean or entry.energy_pct) / (own.energy_pct_mean or own.energy_pct)
        de, de_ucb = scale * shift["energy_pct"], scale * shift["energy_pct_ucb"]
        dr, dr_ucb = shift["risk"], shift["risk_ucb"]

        def up(value: float | None, by: float) -> float | None:
            return None if value is None else max(0.0, value + by)

        legs[key] = replace(
            entry,
            energy_pct=max(0.0, entry.energy_pct + de), risk=max(0.0, entry.risk + dr),
            duration_s=max(0.0, entry.duration_s + shift["duration_s"]),
            energy_pct_mean=up(entry.energy_pct_mean, de), risk_mean=up(entry.risk_mean, dr),
            duration_s_mean=up(entry.duration_s_mean, shift["duration_s"]),
            energy_pct_ucb=up(entry.energy_pct_ucb, de_ucb), risk_ucb=up(entry.risk_ucb, dr_ucb),
            success_prob=min(entry.success_prob, shift["success_rate"]),
        )
        changed.append(f"{tname}:{a}>{b} energy {de:+.3g}, risk {dr:+.3g}, "
                       f"{shift['duration_s']:+.3g} s (re-planned)")
    new_table = replace(table, legs=legs, world_hash=new.plant.world.hash,
                        provenance={**table.provenance, "adapted": True,
                                    "replanned": new.doorway.label})
    reason = (f"{new.doorway.label} shut: {new.legs_changed} legs re-planned and "
              f"re-calibrated ({rollouts} physics rollouts each, old and new path)")
    return TableChange(new_table, tuple(changed), (), reason)

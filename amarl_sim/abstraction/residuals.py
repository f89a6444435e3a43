"""Residuals of measured options against an abstraction table, and how much of their variance
one mission's options share.

An option that finished is split into its parts, the leg and (at a patrol point) the
inspection, and each part's energy, risk and duration is compared with the table's entry for
that robot type: the standardised residual ``z = (measured - mean) / sd``, ``sd`` the entry's
spread floored (:data:`REL_SD_FLOOR`, :data:`ABS_SD_FLOOR`: a leg whose samples hardly vary
would otherwise make every small difference a large residual). The runtime monitor's test is
made of these residuals (``amarl_sim.runtime.monitor``); the team calibration records, from its
held-out missions, how much of their variance one mission's options share
(:func:`shared_share`), which the monitor's model assumes at most.

They live here, below the calibration and the monitor both, because both read them: the
calibration report's ``residual_shares`` (``abstraction.derive``) and the monitor's statistic
must be made of the same numbers. Pure: no engine imports; it reads option records
(``options.csv``'s fields, or the team calibration's held-out missions).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from amarl_sim.abstraction.table import DEPOT, AbstractionTable

#: Least spread of a residual, as a fraction of the table's mean.
REL_SD_FLOOR = 0.05
#: Least spread of a residual per quantity, in its unit (% energy, risk, s).
ABS_SD_FLOOR: Mapping[str, float] = {"energy_pct": 0.01, "risk": 1e-5, "duration_s": 0.1}

#: One part of an option against the table: (entry key, quantity, measured, table mean,
#: per-option bound or ``None``, z).
Residual = tuple[tuple[str, ...], str, float, float, float | None, float]


def entry_name(key: tuple[str, ...]) -> str:
    """``runner:depot->p1`` for a leg, ``runner:@p1`` for an inspection."""
    return f"{key[0]}:{key[1]}->{key[2]}" if len(key) == 3 else f"{key[0]}:@{key[1]}"


def _entries(
    table: AbstractionTable, rtype: str, o: Mapping[str, Any]
) -> list[tuple[tuple[str, ...], str, float, Any]]:
    """(entry key, quantity, measured, table entry) for one successful option."""
    origin, target = o["origin"], o["target"]
    out = []
    travel = {"energy_pct": float(o["travel_energy_pct"]), "risk": float(o["travel_risk"]),
              "duration_s": float(o["travel_s"])}
    leg = table.legs.get((rtype, origin, target)) if origin != target else None
    if leg is not None:
        out += [(leg.key, q, v, leg) for q, v in travel.items()]
    dwell = table.dwell.get((rtype, target)) if target != DEPOT else None
    if dwell is not None:
        rest = {"energy_pct": float(o["energy_pct"]) - travel["energy_pct"],
                "risk": float(o["risk"]) - travel["risk"],
                "duration_s": float(o["duration_s"]) - travel["duration_s"]}
        out += [(dwell.key, q, v, dwell) for q, v in rest.items()]
    return out


def option_residuals(
    table: AbstractionTable,
    rtype: str,
    o: Mapping[str, Any],
    rel_sd_floor: float = REL_SD_FLOOR,
    abs_sd_floor: Mapping[str, float] = ABS_SD_FLOOR,
) -> list[Residual]:
    """(entry key, quantity, measured, table mean, per-option bound, z) of each part of one
    successful option (its leg, its inspection) and quantity.

    Args:
        table: the abstraction table to compare with.
        rtype: the robot's type.
        o: the option record (``options.csv``'s fields: origin, target, travel_energy_pct,
            travel_risk, travel_s, energy_pct, risk, duration_s).
        rel_sd_floor: least spread, as a fraction of the mean.
        abs_sd_floor: least spread per quantity, in its unit (% energy, risk, s).
    """
    out: list[Residual] = []
    for key, q, measured, entry in _entries(table, rtype, o):
        mean = getattr(entry, f"{q}_mean")
        mean = getattr(entry, q) if mean is None else mean
        std = {"energy_pct": entry.energy_pct_std, "risk": entry.risk_std}.get(q, 0.0)
        sd = max(std, rel_sd_floor * abs(mean), abs_sd_floor[q])
        z = (measured - mean) / sd
        out.append((key, q, measured, mean, getattr(entry, f"{q}_ucb", None), z))
    return out


def holdout_reports(holdout: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The team calibration's held-out missions (``abstraction/team.py``'s records) as the
    episode reports the runtime monitor and :func:`episode_residuals` read: the options of
    each robot that completed its mission (durations are not kept there: each option is given
    1 s, which only orders them)."""
    out = []
    for mission in holdout:
        robots = {}
        for rid, rec in mission["robots"].items():
            if not rec["ok"]:
                continue
            t, options = 0.0, []
            for origin, target, ok, te, tr, de, dr in rec["options"]:
                options.append({
                    "origin": origin, "target": target, "success": int(ok),
                    "reason": "done" if ok else "stalled", "start_time_s": t, "duration_s": 1.0,
                    "travel_s": 0.0, "travel_energy_pct": te, "travel_risk": tr,
                    "energy_pct": te + de, "risk": tr + dr,
                })
                t += 1.0
            robots[rid] = {"type": rec["type"], "options": options}
        out.append({"robots": robots})
    return out


def episode_residuals(
    table: AbstractionTable, reports: Iterable[Mapping[str, Any]]
) -> dict[tuple[str, str], list[list[float]]]:
    """(robot, quantity) -> per episode, its energy or risk residuals ``z`` against ``table``
    (what the monitor's statistic is made of, before the clip), with the default floors."""
    out: dict[tuple[str, str], list[list[float]]] = defaultdict(list)
    for rep in reports:
        mine: dict[tuple[str, str], list[float]] = defaultdict(list)
        for rid, r in rep["robots"].items():
            if rid not in table.robot_ids:
                continue
            rtype = table.robot_type(rid)
            for o in r["options"]:
                if not int(o["success"]) or o["origin"] == o["target"]:
                    continue
                for _, q, _, _, _, z in option_residuals(table, rtype, o):
                    if q in ("energy_pct", "risk"):
                        mine[(rid, q)].append(z)
        for k, zs in mine.items():
            out[k].append(zs)
    return dict(out)


def shared_share(episodes: Sequence[Sequence[float]]) -> dict[str, float]:
    """How much of the residuals' variance one episode's options share (the monitor's
    ``rho``), by one-way analysis of variance: the within-episode variance ``w`` (pooled), the
    between-episode variance of their means less ``w / m`` (``m`` the mean number per episode)
    as the shared part ``tau2``, and ``tau2 / (tau2 + w)``. Episodes with fewer than two
    residuals are left out. Returns n (episodes), per_episode, var, tau2, shared, largest_mean
    (only n, and ``shared`` ``None``, below three episodes)."""
    eps = [list(e) for e in episodes if len(e) >= 2]
    if len(eps) < 3:
        return {"n": len(eps), "shared": None}
    means = [sum(e) / len(e) for e in eps]
    total = sum(len(e) for e in eps)
    w = sum((z - mu) ** 2 for e, mu in zip(eps, means, strict=True) for z in e) / (total - len(eps))
    m = total / len(eps)
    grand = sum(means) / len(means)
    between = sum((mu - grand) ** 2 for mu in means) / (len(means) - 1)
    tau2 = max(0.0, between - w / m)
    allz = [z for e in eps for z in e]
    zbar = sum(allz) / len(allz)
    return {"n": len(eps), "per_episode": m, "var": sum((z - zbar) ** 2 for z in allz) / len(allz),
            "tau2": tau2, "shared": tau2 / (tau2 + w) if tau2 + w > 0 else 0.0,
            "largest_mean": max(means)}

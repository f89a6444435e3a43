"""The statistics behind the paper's claims: every number the report gives for one map, and
each claim's verdict, computed from the map's records (:mod:`amarl_sim.experiments.records`).

Means across seeds come with Student-t 95 % intervals (n = the seeds); rates over episodes with
Clopper-Pearson 95 % intervals (n = the episodes). :func:`map_figures` gives the figures of a
map folder, :func:`claims` the paper's four claims with a verdict each.
"""

from __future__ import annotations

import math
import statistics
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from amarl_sim.abstraction.confidence import clopper_pearson, t_interval
from amarl_sim.experiments.methods import METHODS
from amarl_sim.experiments.records import (
    BUNDLE_NAME,
    map_mission,
    read_allocation,
    read_bundle,
    runs_by_group,
)
from amarl_sim.learners import learner_order
from amarl_sim.world import Mission

#: The "last 50 episodes" of the figures (fewer where the runs are shorter).
TAIL = 50
#: The share of the last TAIL episodes that must meet every requirement for the paper's "met
#: all functional and safety requirements" to hold: the claim's per-episode probability.
COMPLIANT_SHARE = 0.95
#: The episodes of the paper's Map B tables.
TABLE_EPISODES = (50, 100, 150, 200)
#: A claim's verdict where the folder holds none of the runs it compares.
NOT_TESTED = "not tested: the runs it needs are not in this folder"


def _t(values: Sequence[float]) -> dict[str, float]:
    """A mean across seeds with its Student-t 95 % interval and n."""
    mean, lo, hi = t_interval(list(values), 0.95)
    return {"mean": mean, "lo": lo, "hi": hi, "n": len(values)}


def _cp(k: int, n: int) -> dict[str, float]:
    """A rate of ``k`` in ``n`` episodes with its Clopper-Pearson 95 % interval."""
    lo, hi = clopper_pearson(k, n, 0.95)
    return {"k": k, "n": n, "rate": k / n if n else math.nan, "lo": lo, "hi": hi}


def map_figures(map_folder: Path, mission: Mission | None = None) -> dict[str, Any]:
    """Every number the report gives for one map, from its bundle and allocation alone (RL
    alone has no allocation: the limits are then the world's ``mission``, read from the map's
    world file unless given)."""
    folder = Path(map_folder)
    alloc = read_allocation(folder)
    if alloc is not None:
        bound, minimum = alloc["max_risk"], alloc["min_battery_pct"]
    else:  # RL alone: no synthesis ran, the limits are the world's mission
        mission = mission or map_mission(folder)
        bound, minimum = mission.max_risk, mission.min_battery_pct
    groups = runs_by_group(read_bundle(folder / BUNDLE_NAME))
    rows = {}
    for (learner, method), seeds in sorted(groups.items()):
        runs = [seeds[s].ordered() for s in sorted(seeds)]
        n_eps = [len(r) for r in runs]
        last = [r[-TAIL:] for r in runs]
        firsts = [next((i + 1 for i, e in enumerate(r) if e["success"]), None) for r in runs]
        # The paper's "successful policy": every requirement met (the mission, the risk
        # bound, every robot's battery minimum), not only the mission.
        compliant = [next((i + 1 for i, e in enumerate(r) if _meets(e, bound, minimum)), None)
                     for r in runs]
        eps = [e for r in runs for e in r]
        robot_eps = [(rid, b) for e in eps for rid, b in e["battery"].items()]
        rows[(learner, method)] = {
            "seeds": len(runs), "episodes": sum(n_eps), "seed_ids": sorted(seeds),
            "episodes_per_run": sorted(set(n_eps)),
            "first_success": _t([f for f in firsts if f is not None]),
            "never_successful": sum(f is None for f in firsts),
            "first_compliant": _t([f for f in compliant if f is not None]),
            "never_compliant": sum(f is None for f in compliant),
            "compliant_last": _t([statistics.fmean(_meets(e, bound, minimum) for e in r)
                                  for r in last]),
            "risk_over": _cp(sum(e["team_risk"] > bound for e in eps), len(eps)),
            "risk_over_last": _cp(sum(e["team_risk"] > bound for r in last for e in r),
                                  sum(len(r) for r in last)),
            "highest_team_risk": max(e["team_risk"] for e in eps),
            "battery_under": _cp(sum(b < minimum for _, b in robot_eps), len(robot_eps)),
            "success_last": _t([statistics.fmean(e["success"] for e in r) for r in last]),
            "team_risk_last": _t([statistics.fmean(e["team_risk"] for e in r) for r in last]),
            "battery_last": _t([statistics.fmean(statistics.fmean(e["battery"].values()) for e in r)
                                for r in last]),
            "outcomes": dict(sorted(_count(e["outcome"] for e in eps).items())),
            "shares": _shares(e for e in eps),
            "curves": {
                "risk": [[e["team_risk"] for e in r] for r in runs],
                "battery": [[statistics.fmean(e["battery"].values()) for e in r] for r in runs],
            },
            "tables": {n: _table_at(runs, n) for n in TABLE_EPISODES if min(n_eps) >= n},
        }
    return {"allocation": alloc, "bound": bound, "minimum": minimum, "rows": rows}


def _meets(e: Mapping[str, Any], bound: float, minimum: float) -> bool:
    """An episode that meets every requirement: mission done, team risk within the bound,
    every robot at or above the battery minimum."""
    return bool(e["success"]) and e["team_risk"] <= bound and all(
        b >= minimum for b in e["battery"].values())


def _count(items: Iterable[str]) -> dict[str, int]:
    out: dict[str, int] = defaultdict(int)
    for i in items:
        out[i] += 1
    return out


def _shares(episodes: Iterable[Mapping[str, Any]]) -> dict[str, float]:
    counts, total = defaultdict(int), 0
    for e in episodes:
        for cat in e["category"].values():
            counts[cat] += 1
            total += 1
    return {k: v / total for k, v in sorted(counts.items())} if total else {}


def _table_at(runs: list[list[dict[str, Any]]], n: int) -> dict[str, Any]:
    """The paper's Map B table at episode ``n``: the team risk of episode n (mean over seeds),
    and per robot the battery categories of the 50 episodes up to n."""
    block = [e for r in runs for e in r[max(0, n - TAIL):n]]
    robots = sorted({rid for e in block for rid in e["category"]})
    return {
        "team_risk": _t([r[n - 1]["team_risk"] for r in runs]),
        "categories": {rid: _shares({"category": {rid: e["category"][rid]}} for e in block)
                       for rid in robots},
    }


def claims(fig: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The paper's claims for one map, each with a verdict computed from the figures."""
    rows = fig["rows"]
    learners = sorted({lr for lr, _ in rows}, key=learner_order)
    out = []

    def has(lr: str, m: str) -> bool:
        return (lr, m) in rows

    # 1. AMARL meets the risk bound in every episode while RL often does not.
    amarl_over = sum(rows[(lr, "amarl")]["risk_over"]["k"] for lr in learners if has(lr, "amarl"))
    shield_over = sum(rows[(lr, "amarl-shield")]["risk_over"]["k"] for lr in learners
                      if has(lr, "amarl-shield"))
    rl_rates = [rows[(lr, "rl")]["risk_over"]["rate"] for lr in learners if has(lr, "rl")]
    rl_often = bool(rl_rates) and min(rl_rates) >= 0.1
    with_amarl = any(has(lr, "amarl") for lr in learners)
    with_shield = any(has(lr, "amarl-shield") for lr in learners)
    if not rl_rates or not (with_amarl or with_shield):
        verdict = NOT_TESTED
    elif with_amarl and amarl_over == 0 and rl_often:
        verdict = "holds"
    elif with_shield and shield_over == 0 and rl_often:
        verdict = "holds only with the shield"
    else:
        verdict = "does not hold"
    out.append({"claim": "AMARL meets the risk bound in every episode, RL often does not",
                "verdict": verdict, "amarl_over": amarl_over if with_amarl else None,
                "shield_over": shield_over if with_shield else None,
                "rl_rates": rl_rates})
    # 2. AMARL finds a successful policy sooner: the first episode that meets every
    # requirement, a seed that never meets them counting as later than any that does.
    def first(r: Mapping[str, Any]) -> tuple[int, float]:
        return (r["never_compliant"], r["first_compliant"]["mean"])

    pairs = [(first(rows[(lr, "amarl")]), first(rows[(lr, "rl")]))
             for lr in learners if has(lr, "amarl") and has(lr, "rl")]

    def later(a: tuple[int, float], b: tuple[int, float]) -> bool:
        if a[0] != b[0]:
            return a[0] > b[0]
        return not math.isnan(a[1]) and not math.isnan(b[1]) and a[1] > b[1]

    sooner = bool(pairs) and not any(later(a, r) for a, r in pairs)
    strictly = any(later(r, a) for a, r in pairs)
    verdict = (NOT_TESTED if not pairs else "holds" if sooner and strictly else
               "no difference (both from the same episode)" if sooner else "does not hold")
    out.append({"claim": "AMARL finds a successful policy sooner", "verdict": verdict,
                "learners": [lr for lr in learners if has(lr, "amarl") and has(lr, "rl")],
                "pairs": [(a[1], r[1]) for a, r in pairs],
                "never": [(a[0], r[0]) for a, r in pairs]})
    # 3. Battery is conserved as well or better.
    pairs = [(rows[(lr, "amarl")]["battery_last"]["mean"], rows[(lr, "rl")]["battery_last"]["mean"])
             for lr in learners if has(lr, "amarl") and has(lr, "rl")]
    better = bool(pairs) and all(a >= r for a, r in pairs)
    out.append({"claim": "battery is conserved as well or better",
                "verdict": NOT_TESTED if not pairs else "holds" if better else "does not hold",
                "pairs": pairs,
                "learners": [lr for lr in learners if has(lr, "amarl") and has(lr, "rl")]})
    # 4. AMARL meets every functional and safety requirement (the paper on Map B): in at
    # least 95 % of the last 50 episodes (the claim's per-episode probability; mean over
    # seeds), for every learner.
    def meets(m: str) -> bool:
        runs = [rows[(lr, m)] for lr in learners if has(lr, m)]
        return bool(runs) and all(r["compliant_last"]["mean"] >= COMPLIANT_SHARE for r in runs)

    shares = {m: [rows[(lr, m)]["compliant_last"]["mean"] for lr in learners if has(lr, m)]
              for m in METHODS}
    verdict = ("holds" if meets("amarl") else "holds only with the shield"
               if meets("amarl-shield") else NOT_TESTED if not (shares["amarl"] or shares[
                   "amarl-shield"]) else "does not hold")
    out.append({"claim": "AMARL meets every functional and safety requirement",
                "verdict": verdict, "shares": shares, "learners": learners})
    return out


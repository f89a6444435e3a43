"""``amarl paper`` and ``amarl report``: the paper's three experiments in one grid, one report
built from the records alone, and a check that the published numbers are what the records say.

The grid (the paper's Section 6, plus the shield): Map C with Independent-Q, Team-Q and
WoLF-PHC; Map A with Independent-Q and WoLF-PHC; Map B with Independent-Q, two Runners and a
Scutum; each as RL, AMARL and AMARL with the shield; 5 seeds x 200 episodes. Each map is an
``amarl reproduce`` folder ``<out>/map_<x>`` (every run resumable and idempotent).

**Records.** :func:`bundle` gathers a map's runs into one deterministic gzip CSV,
``episodes.csv.gz`` (one row per run, episode and robot), beside the allocation the AMARL runs
were masked to. Everything the report says is computed from those two files
(:func:`map_figures`), so the same code reads a fresh grid (``runs/paper``) and the published
records (``docs/results``), and ``--check`` recomputes the published page and fails on the
first difference.

**Statistics.** Means across seeds come with Student-t 95 % intervals (n = the seeds); rates
over episodes with Clopper-Pearson 95 % intervals (n = the episodes).
"""

from __future__ import annotations

import base64
import csv
import gzip
import html
import io
import json
import math
import re
import statistics
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from amarl_sim.abstraction.confidence import clopper_pearson, t_interval
from amarl_sim.experiments.methods import METHODS, method_title
from amarl_sim.experiments.paper_grid import (
    PAPER_EPISODES,
    PAPER_FIGURES,
    PAPER_GRID,
    PAPER_LEARNERS,
    PAPER_SEEDS,
    ROBOT_TITLES_B,
)
from amarl_sim.learners import learner_order, learner_title
from amarl_sim.util.errors import ConfigError

RECORD_FIELDS = [
    "learner", "method", "seed", "episode", "robot", "robot_type", "mission_success", "outcome",
    "team_risk", "risk", "battery_left_pct", "battery_category",
]
TAIL = 50
#: The share of the last TAIL episodes that must meet every requirement for the paper's "met
#: all functional and safety requirements" to hold: the claim's per-episode probability.
COMPLIANT_SHARE = 0.95
TABLE_EPISODES = (50, 100, 150, 200)
#: A claim's verdict where the folder holds none of the runs it compares.
NOT_TESTED = "not tested: the runs it needs are not in this folder"


@dataclass(frozen=True)
class PaperConfig:
    """The whole-paper grid.

    Args:
        maps: which maps (``C``, ``A``, ``B``).
        seeds: seeds 0 .. seeds-1 per learner and method.
        episodes: episodes per run.
        workers: parallel processes.
        out: output folder (``<out>/map_<x>`` per map, ``report.md`` and ``report.html``).
        methods: any of ``rl``, ``amarl``, ``amarl-shield``.
        learners: learners to run on every map (default: each map's paper learners).
        quick: a few minutes: 1 seed x 3 episodes, one learner per map (the report is the
            same, its numbers say nothing).
        progress: show progress.
        backend: ``local`` (a process pool) or ``ray`` (experiments.backends).
        address: the Ray cluster (``auto``, ``host:port``, ``ray://host:port``); none: a
            local Ray with ``workers`` CPUs.
    """

    maps: tuple[str, ...] = ("C", "A", "B")
    seeds: int = 5
    episodes: int = 200
    workers: int = 2
    out: str = "runs/paper"
    methods: tuple[str, ...] = METHODS
    learners: tuple[str, ...] = ()
    quick: bool = False
    progress: bool = True
    backend: str = "local"
    address: str | None = None
    train_overrides: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        from amarl_sim.experiments.backends import check_backend

        check_backend(self.backend, self.address, "paper: backend")
        for name in self.maps:
            if name not in PAPER_GRID:
                raise ConfigError("paper", "maps", f"unknown map {name!r}",
                                  f"use some of: {', '.join(PAPER_GRID)}")
        for method in self.methods:
            if method not in METHODS:
                raise ConfigError("paper", "methods", f"unknown method {method!r}",
                                  f"use some of: {', '.join(METHODS)}")
        for name, value in (("seeds", self.seeds), ("episodes", self.episodes),
                            ("workers", self.workers)):
            if value < 1:
                raise ConfigError("paper", f"--{name}", f"must be >= 1, got {value}",
                                  f"give --{name} 1 or more")


def run(cfg: PaperConfig) -> Path:
    """Run (or resume) the grid of every map, bundle its records and write the report.

    Every map is planned and synthesised first (in this process), then all their runs go to
    the backend at once, under one progress bar and ``<out>/grid.log``; ``<out>`` and each map
    folder are locked meanwhile.
    """
    from amarl_sim.experiments import reproduce
    from amarl_sim.experiments.checks import FolderKind, check_folder_kind
    from amarl_sim.experiments.sweep import folder_locks

    out = Path(cfg.out)
    configs = []
    for name in cfg.maps:
        learners, fleet = PAPER_GRID[name]
        learners = cfg.learners or learners
        seeds, episodes = cfg.seeds, cfg.episodes
        if cfg.quick:
            learners, seeds, episodes = learners[:1], 1, min(3, cfg.episodes)
        configs.append(reproduce.ReproduceConfig(
            world=name, seeds=seeds, episodes=episodes, workers=cfg.workers,
            out=str(out / f"map_{name.lower()}"), learners=tuple(learners), fleet=fleet,
            methods=tuple(cfg.methods), progress=cfg.progress, backend=cfg.backend,
            address=cfg.address, train_overrides=dict(cfg.train_overrides),
        ))
    check_folder_kind(out, FolderKind.PAPER)  # not a training run's or a grid's folder
    for c in configs:
        reproduce.check_grid(c)
    with folder_locks([out, *(reproduce.grid_folder(c) for c in configs)]):
        grids = [reproduce.prepare(c) for c in configs]
        reproduce.run_grids(grids, backend=cfg.backend, workers=cfg.workers,
                            address=cfg.address, progress=cfg.progress, log_folder=out,
                            desc=f"paper, maps {', '.join(cfg.maps)}")
        for grid in grids:
            reproduce.finish(grid)
            bundle(grid.out)
        write_report(out)
    return out


# --------------------------------------------------------------------------------- records


def bundle(map_folder: Path) -> Path:
    """Gather a reproduce folder's runs into ``episodes.csv.gz`` (deterministic bytes)."""
    rows = []
    for csv_path in sorted(Path(map_folder, "runs").glob("*/episodes.csv")):
        _, method, learner, seed = csv_path.parent.name.split("__")
        with csv_path.open(newline="") as f:
            for r in csv.DictReader(f):
                rows.append({
                    "learner": learner, "method": method, "seed": seed.removeprefix("seed"),
                    **{k: r.get(k, "") for k in RECORD_FIELDS[3:]},
                })
    text = io.StringIO()
    writer = csv.DictWriter(text, RECORD_FIELDS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    path = Path(map_folder) / "episodes.csv.gz"
    path.write_bytes(gzip.compress(text.getvalue().encode(), mtime=0))
    return path


def read_bundle(path: Path) -> list[dict[str, str]]:
    with gzip.open(path, "rt", newline="") as f:
        return list(csv.DictReader(f))


@dataclass
class _Run:
    """One run's episodes, from the bundle: per episode, the team's figures and each robot's."""

    episodes: dict[int, dict[str, Any]] = field(default_factory=dict)

    def add(self, r: Mapping[str, str]) -> None:
        e = self.episodes.setdefault(int(r["episode"]), {
            "success": r["mission_success"] == "1", "outcome": r["outcome"],
            "team_risk": float(r["team_risk"]), "battery": {}, "category": {}, "risk": {},
        })
        e["battery"][r["robot"]] = float(r["battery_left_pct"])
        e["category"][r["robot"]] = r["battery_category"]
        e["risk"][r["robot"]] = float(r["risk"])

    def ordered(self) -> list[dict[str, Any]]:
        return [self.episodes[k] for k in sorted(self.episodes)]


def _runs(rows: Iterable[Mapping[str, str]]) -> dict[tuple[str, str], dict[int, _Run]]:
    out: dict[tuple[str, str], dict[int, _Run]] = defaultdict(dict)
    for r in rows:
        out[(r["learner"], r["method"])].setdefault(int(r["seed"]), _Run()).add(r)
    return out


# ------------------------------------------------------------------------------- figures


def _t(values: Sequence[float]) -> dict[str, float]:
    mean, lo, hi = t_interval(list(values), 0.95)
    return {"mean": mean, "lo": lo, "hi": hi, "n": len(values)}


def _cp(k: int, n: int) -> dict[str, float]:
    lo, hi = clopper_pearson(k, n, 0.95)
    return {"k": k, "n": n, "rate": k / n if n else math.nan, "lo": lo, "hi": hi}


def map_figures(map_folder: Path) -> dict[str, Any]:
    """Every number the report gives for one map, from its bundle and allocation alone."""
    folder = Path(map_folder)
    path = _allocation_file(folder)
    alloc = json.loads(path.read_text()) if path is not None else None
    if alloc is not None:
        bound, minimum = alloc["max_risk"], alloc["min_battery_pct"]
    else:  # RL alone: no synthesis ran, the limits are the world's mission
        mission = _mission(folder)
        bound, minimum = mission.max_risk, mission.min_battery_pct
    groups = _runs(read_bundle(folder / "episodes.csv.gz"))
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


def _allocation_file(folder: Path) -> Path | None:
    """The allocation a map's AMARL runs were masked to: ``allocation.json`` beside the
    records (published) or the grid's ``synthesis/allocation.json``; None where no AMARL ran."""
    return next((p for p in (folder / "allocation.json", folder / "synthesis" / "allocation.json")
                 if p.exists()), None)


def _mission(folder: Path):
    """The bundled world's mission limits of a map folder (``map_c`` or ``c``)."""
    from amarl_sim.assets import world_path
    from amarl_sim.world import load_world

    name = folder.name.removeprefix("map_").upper()
    if name not in PAPER_GRID:
        raise ConfigError(str(folder), "(folder)", "holds records of an unknown map and no "
                          "allocation.json to take the risk bound and battery minimum from",
                          f"name it map_<x> with x one of {', '.join(PAPER_GRID).lower()}")
    return load_world(world_path(name), check_reachability=False).mission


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


# -------------------------------------------------------------------------------- claims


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


# -------------------------------------------------------------------------------- report


def _fmt_t(t: Mapping[str, float], digits: int = 2, lo: float = -math.inf,
           hi: float = math.inf) -> str:
    """A mean and its t interval, the interval clipped to the quantity's range [lo, hi] (a
    rate's mean lies in [0, 1] whatever the t interval around it says)."""
    if not t["n"] or math.isnan(t["mean"]):
        return "-"
    if t["n"] < 2:
        return f"{t['mean']:.{digits}f}"
    return (f"{t['mean']:.{digits}f} [{max(lo, t['lo']):.{digits}f}, "
            f"{min(hi, t['hi']):.{digits}f}]")


def _fmt_cp(c: Mapping[str, float]) -> str:
    return f"{c['k']} / {c['n']} ({100 * c['rate']:.1f} %, CP [{100 * c['lo']:.1f}, {100 * c['hi']:.1f}] %)"


def map_section(name: str, fig: Mapping[str, Any], figures: Mapping[str, str]) -> list[str]:
    """The markdown of one map: allocation, figures, summary table, claims, tables."""
    alloc = fig["allocation"]
    lines = [f"## Map {name}" + (f" (the paper's {PAPER_FIGURES[name]})" if name in PAPER_FIGURES
                                  else ""), ""]
    lines += [f"Risk bound {fig['bound']:g}, battery minimum {fig['minimum']:g} %.", ""]
    if alloc is None:
        lines += ["No AMARL run in this folder, so no allocation: the bound and the minimum are "
                  "the world's mission.", ""]
    else:
        lines += _allocation_lines(alloc)
    lines += _results_lines(name, fig, figures)
    return lines + [""]


def _allocation_lines(alloc: Mapping[str, Any]) -> list[str]:
    claim = alloc.get("claim", {}).get("sentence")
    lines = ["The allocation AMARL was masked to (`allocation.json`):", "",
              "| robot | type | points | verified battery left % | verified risk | "
              "most risk of a masked route | most energy % of a masked route |",
              "|---|---|---|---|---|---|---|"]
    for r in alloc["robots"]:
        lines.append(
            f"| {r['robot_id']} | {r['robot_type']} | {', '.join(r['points']) or '-'} | "
            f"{r['battery_left_pct']:.1f} | {r['completed_risk']:.4f} | "
            f"{'-' if r.get('mask_risk') is None else format(r['mask_risk'], '.4f')} | "
            f"{'-' if r.get('mask_energy_pct') is None else format(r['mask_energy_pct'], '.1f')} |"
        )
    shield = "the mask alone does not keep every limit (the shield is required)" if alloc.get(
        "requires_shield") else "the mask alone keeps every limit"
    return lines + ["", f"Team: verified risk {alloc['completed_team_risk']:.4f}; {shield}. "
                    f"Claim: {claim or '-'}{_joint_note(alloc)}", ""]


def _joint_note(alloc: Mapping[str, Any]) -> str:
    """What a claim written before its sentence said so (``synth.claim_of``) holds all at once:
    each of its statements was at its confidence on its own. From the allocation's own fields:
    one risk factor and an energy factor per robot type; the team's risk and each robot's
    battery."""
    claim = alloc.get("claim") or {}
    c = claim.get("confidence")
    if not isinstance(c, int | float) or "joint" in claim:
        return ""
    from amarl_sim.experiments.synth import joint_bounds

    robots = [r for r in alloc["robots"] if r.get("points")]
    factors, statements, confidence, probability = joint_bounds(
        c, {r["robot_type"] for r in robots}, len(robots)
    )
    return (f" [Each statement at {c:.0%} confidence on its own, provided no leg fails; all at "
            f"once (a union bound over {factors} factors and {statements} statements): "
            f"{confidence:.0%} confidence, every limit in an episode with probability at least "
            f"{probability:.0%}. The energy factors count a mission's robots as independent: "
            "docs/assurance.md, section 3.]")


def _results_lines(name: str, fig: Mapping[str, Any], figures: Mapping[str, str]) -> list[str]:
    rows, lines = fig["rows"], []
    # The tail the "last 50" figures are over: fewer where the runs are shorter.
    tail = min([TAIL, *(n for r in rows.values() for n in r["episodes_per_run"])])
    for key, path in figures.items():
        lines += [f"![{key}]({path})", ""]
    lines += ["Means across seeds with Student-t 95 % intervals (n = seeds); rates over "
              "episodes with Clopper-Pearson 95 % intervals.", "",
              "An episode *meets every requirement* when the mission is done, the team's risk "
              "is within the bound and every robot ends at or above the battery minimum.", "",
              "| learner | method | seeds x episodes | episodes to first success | "
              "episodes to first meeting every requirement | "
              f"team risk over the bound, all episodes | highest team risk | success, last {tail} | "
              f"every requirement met, last {tail} | "
              f"team risk, last {tail} | battery left %, last {tail} | outcomes |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for (learner, method), r in rows.items():
        outcomes = ", ".join(f"{k} {v}" for k, v in r["outcomes"].items())
        never = f" ({r['never_successful']} never)" if r["never_successful"] else ""
        never_ok = f" ({r['never_compliant']} never)" if r["never_compliant"] else ""
        n_eps = r["episodes"] // max(1, r["seeds"])
        lines.append(
            f"| {learner_title(learner)} | {method_title(method)} | "
            f"{r['seeds']} x {n_eps} | {_fmt_t(r['first_success'], 1, 1, n_eps)}{never} | "
            f"{_fmt_t(r['first_compliant'], 1, 1, n_eps)}{never_ok} | "
            f"{_fmt_cp(r['risk_over'])} | {r['highest_team_risk']:.4f} | "
            f"{_fmt_t(r['success_last'], 2, 0, 1)} | {_fmt_t(r['compliant_last'], 2, 0, 1)} | "
            f"{_fmt_t(r['team_risk_last'], 4, 0)} | {_fmt_t(r['battery_last'], 1, 0, 100)} | "
            f"{outcomes} |"
        )
    lines += ["", "The paper's claims:", ""]
    for c in claims(fig):
        detail = ""
        if "amarl_over" in c:
            rl = ", ".join(f"{100 * x:.1f} %" for x in c["rl_rates"])
            def over(k: int | None) -> str:
                return "-" if k is None else str(k)

            detail = (f"AMARL episodes over the bound: {over(c['amarl_over'])}; with the "
                      f"shield: {over(c['shield_over'])}; RL's share over it: {rl or '-'}")
        elif "shares" in c:
            detail = (f"share of the last {tail} episodes meeting every requirement, mean over "
                      f"seeds, at least {100 * COMPLIANT_SHARE:.0f} % needed: ") + ("; ".join(
                f"{method_title(m)} " + ", ".join(f"{100 * x:.0f} %" for x in v)
                for m, v in c["shares"].items() if v) or "-")
        elif "never" in c:
            def when(x: float, never: int) -> str:
                if math.isnan(x):
                    return "never"
                return f"{x:.1f}" + (f" ({never} seeds never)" if never else "")

            detail = "first episode meeting every requirement, mean over seeds: " + ("; ".join(
                f"{learner_title(lr)} AMARL {when(a, na)} against RL {when(r, nr)}"
                for lr, (a, r), (na, nr) in zip(c["learners"], c["pairs"], c["never"], strict=True))
                or "-")
        else:
            detail = f"battery left %, last {tail} episodes: " + ("; ".join(
                f"{learner_title(lr)} AMARL {a:.1f} against RL {r:.1f}"
                for lr, (a, r) in zip(c["learners"], c["pairs"], strict=True)) or "-")
        lines.append(f"- **{c['claim']}**: {c['verdict']} ({detail}).")
    tables = [(k, r["tables"]) for k, r in rows.items() if r["tables"]]
    if name == "B" and tables:
        lines += ["", "The paper's Map B tables: the team risk of episode N (mean across seeds, "
                  "t interval) and, per robot, the battery categories of episodes N-49..N "
                  "(share of robot-episodes):", ""]
        for (learner, method), t in tables:
            lines += [f"{learner_title(learner)}, {method_title(method)}:", "",
                      "| episode | team risk | " + " | ".join(
                          f"{ROBOT_TITLES_B.get(rid, rid)}: Failed / Acceptable / Efficient / Highly Efficient"
                          for rid in sorted(next(iter(t.values()))["categories"])) + " |",
                      "|---|---|" + "---|" * len(next(iter(t.values()))["categories"])]
            for n, row in t.items():
                cells = [
                    " / ".join(f"{100 * row['categories'][rid].get(cat, 0.0):.0f}"
                               for cat in ("Failed", "Acceptable", "Efficient", "Highly Efficient"))
                    for rid in sorted(row["categories"])
                ]
                lines.append(f"| {n} | {_fmt_t(row['team_risk'], 4, 0)} | " + " | ".join(cells) + " |")
            lines.append("")
    return lines


def plot_map(name: str, fig: Mapping[str, Any], out: Path) -> dict[str, str]:
    """``risk.png`` and ``battery.png`` of one map (mean and t band across seeds)."""
    from amarl_sim.experiments.report import _plt, plot_battery, plot_risk

    plt = _plt()
    rows = fig["rows"]
    learners = list(dict.fromkeys(lr for lr, _ in rows))
    out.mkdir(parents=True, exist_ok=True)
    f, axes = plt.subplots(1, len(learners), figsize=(5.2 * len(learners), 4), squeeze=False)
    for ax, learner in zip(axes[0], learners, strict=True):
        curves = {method_title(m): rows[(learner, m)]["curves"]["risk"] for m in METHODS
                  if (learner, m) in rows}
        plot_risk(ax, curves, fig["bound"], f"{learner_title(learner)}, map {name}")
    f.tight_layout()
    f.savefig(out / "risk.png", dpi=110)
    plt.close(f)
    f, axes = plt.subplots(2, len(learners), figsize=(5.2 * len(learners), 6.6), squeeze=False,
                           gridspec_kw={"height_ratios": [3, 1.2]})
    for col, learner in enumerate(learners):
        curves = {method_title(m): rows[(learner, m)]["curves"]["battery"] for m in METHODS
                  if (learner, m) in rows}
        shares = {method_title(m): rows[(learner, m)]["shares"] for m in METHODS if (learner, m) in rows}
        plot_battery(axes[0][col], axes[1][col], curves, shares, fig["minimum"],
                     f"{learner_title(learner)}, map {name}")
    f.tight_layout()
    f.savefig(out / "battery.png", dpi=110)
    plt.close(f)
    return {"risk": "risk.png", "battery": "battery.png"}


def render(source: Path, figure_prefix: str = "", with_figures: bool = True) -> str:
    """The whole report (markdown) of a folder holding ``map_<x>/`` bundles (a paper run) or
    ``<x>/`` ones (published records)."""
    maps = _map_folders(source)
    figs = {name: map_figures(folder) for name, folder in maps}
    lines = [
        "# Results: the paper's experiments on the noisy plant",
        "",
        "Generated by `amarl report` from the per-episode records beside it (`episodes.csv.gz`) "
        "and the allocations the AMARL runs were masked to (`allocation.json`); "
        "`amarl report <folder> --check <folder>` (the folder of these records, e.g. "
        "`docs/results`) recomputes every number below from those files and fails on a "
        "difference. What the guarantee is and how it is measured: "
        "[assurance.md](assurance.md).",
        "",
        _grid_sentence(figs),
        "",
        "```",
        "amarl paper --seeds 5 --workers 2 --out runs/paper",
        "amarl report runs/paper --publish docs/results      # this page and its records",
        "amarl report docs/results --check docs/results      # every number recomputed",
        "```",
        "",
    ]
    for name, folder in maps:
        fig = figs[name]
        figures = {}
        if with_figures:
            figures = {k: f"{figure_prefix}{folder.name}/{v}" for k, v in
                       {"risk": "risk.png", "battery": "battery.png"}.items()}
        lines += map_section(name, fig, figures)
    return "\n".join(lines).rstrip("\n") + "\n"


def _grid_sentence(figs: Mapping[str, Mapping[str, Any]]) -> str:
    """What grid the records hold: the paper's (in its words), or what this folder has."""
    grid = {name: {lr: sorted((m for (lr2, m) in fig["rows"] if lr2 == lr), key=METHODS.index)
                   for lr, _ in fig["rows"]} for name, fig in figs.items()}
    runs = [r for fig in figs.values() for r in fig["rows"].values()]
    paper = (
        list(grid) == list(PAPER_GRID)
        and all(list(grid[m]) == list(PAPER_LEARNERS[m]) for m in grid)
        and all(ms == list(METHODS) for m in grid for ms in grid[m].values())
        and all(tuple(r["seed_ids"]) == PAPER_SEEDS and r["episodes_per_run"] == [PAPER_EPISODES]
                for r in runs)
    )
    if paper:
        return (
            "The grid is the paper's Section 6 with the shield beside it: Map C with "
            "Independent-Q, Team-Q and WoLF-PHC, Map A with Independent-Q and WoLF-PHC, Map B "
            "with Independent-Q (two Runners, and a Scutum on Map B); each as RL (every option "
            "allowed), AMARL (each robot masked to its share of the verified allocation) and "
            "AMARL with the runtime shield; seeds 0-4, 200 episodes each, learning included "
            "(every episode counts, exploration too), in the noisy plant, AMARL's table from the "
            "team calibration. To make it again and check it:"
        )

    def seeds(ids: Sequence[int]) -> str:
        return (f"seed {ids[0]}" if len(ids) == 1 else f"seeds {ids[0]}-{ids[-1]}"
                if list(ids) == list(range(ids[0], ids[-1] + 1)) else
                "seeds " + ", ".join(map(str, ids)))

    parts = []
    for name, learners in grid.items():
        rows = figs[name]["rows"]
        ids = sorted({i for r in rows.values() for i in r["seed_ids"]})
        eps = sorted({n for r in rows.values() for n in r["episodes_per_run"]})
        who = "; ".join(f"{learner_title(lr)} as " + ", ".join(method_title(m) for m in ms)
                        for lr, ms in learners.items())
        parts.append(f"Map {name}: {who} ({seeds(ids)}, "
                     f"{' or '.join(map(str, eps))} episodes each)")
    return (
        "This folder holds a smaller grid than the paper's (Section 6: Maps C, A and B, each of "
        "their learners as RL, AMARL and AMARL with the shield, seeds 0-4, 200 episodes each), "
        "so the figures and verdicts below are of these runs only: " + "; ".join(parts) + ". "
        "The paper's grid, made and checked:"
    )


def _map_folders(source: Path) -> list[tuple[str, Path]]:
    found = []
    for name in PAPER_GRID:
        folder = source / f"map_{name.lower()}"
        if (folder / "episodes.csv.gz").exists() or (folder / "runs").is_dir():
            found.append((name, folder))
    if not found:
        maps = ", ".join(f"map_{n.lower()}" for n in PAPER_GRID)
        raise ConfigError(str(source), "(folder)", f"holds no folder of the paper's maps with "
                          f"records ({maps}); the report is of the paper's grid",
                          "give an amarl paper output folder or docs/results; a grid of "
                          "another world has its own summary.md")
    return found


def write_report(source: Path, out: Path | None = None) -> Path:
    """``report.md`` and a self-contained ``report.html`` (figures embedded) of a paper folder;
    bundles the records first where a map holds only runs."""
    source = Path(source)
    out = Path(out or source)
    for name, folder in _map_folders(source):
        if (folder / "runs").is_dir():
            bundle(folder)
        plot_map(name, map_figures(folder), folder)
    text = render(source)
    (out / "report.md").write_text(text)
    (out / "report.html").write_text(to_html(text, source))
    return out / "report.md"


def publish(source: Path, docs: Path) -> Path:
    """Copy the records, allocations and figures of a paper folder into ``docs`` (e.g.
    ``docs/results``) and write the page beside it (``docs/results.md``)."""
    source, docs = Path(source), Path(docs)
    if docs.exists() and not docs.is_dir():
        raise ConfigError(str(docs), "--publish", "is an existing file, not a folder",
                          "give a folder for the records (its page is written beside it, "
                          "<folder>.md)")
    folders = _map_folders(source)
    for name, folder in folders:
        if (folder / "runs").is_dir():
            bundle(folder)
        dest = docs / folder.name
        dest.mkdir(parents=True, exist_ok=True)
        (dest / "episodes.csv.gz").write_bytes((folder / "episodes.csv.gz").read_bytes())
        alloc = _allocation_file(folder)
        if alloc is not None:
            (dest / "allocation.json").write_text(alloc.read_text())  # byte for byte
        plot_map(name, map_figures(dest), dest)
    page = docs.with_suffix(".md")
    page.write_text(render(docs, figure_prefix=f"{docs.name}/"))
    return page


def check(source: Path, page: Path) -> list[str]:
    """The lines where ``page`` differs from the page recomputed from ``source``'s records."""
    page = Path(page)
    if not page.is_file():
        raise ConfigError(str(page), "--check", "no such page to check",
                          f"publish one first (amarl report <paper folder> --publish "
                          f"{page.with_suffix('')}), or give the folder whose .md page it is")
    for _, folder in _map_folders(Path(source)):
        if (folder / "runs").is_dir():
            bundle(folder)  # a grid's runs, gathered as --publish gathers them
    expected = render(Path(source), figure_prefix=f"{page.with_suffix('').name}/").splitlines()
    actual = page.read_text().splitlines()
    diffs = []
    for i in range(max(len(expected), len(actual))):
        a = actual[i] if i < len(actual) else "<missing>"
        e = expected[i] if i < len(expected) else "<missing>"
        if a != e:
            diffs.append(f"line {i + 1}: published {a!r}\n          recomputed {e!r}")
    return diffs


# ---------------------------------------------------------------------------------- html


def to_html(markdown: str, base: Path) -> str:
    """A minimal markdown-to-HTML of the report: headings, paragraphs, lists, tables, images
    (embedded as data URIs, so the file stands alone)."""
    out = ["<!doctype html><html><head><meta charset='utf-8'><title>amarl_sim results</title>",
           "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto}table{border-"
           "collapse:collapse;font-size:13px}td,th{border:1px solid #bbb;padding:3px 6px}"
           "img{max-width:100%}</style></head><body>"]
    lines = markdown.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.startswith("|"):
            rows = []
            while i < len(lines) and lines[i].startswith("|"):
                if not re.fullmatch(r"\|(-+\|)+", lines[i]):
                    rows.append([c.strip() for c in lines[i].strip("|").split("|")])
                i += 1
            out.append("<table>")
            for k, row in enumerate(rows):
                tag = "th" if k == 0 else "td"
                out.append("<tr>" + "".join(f"<{tag}>{_inline(c)}</{tag}>" for c in row) + "</tr>")
            out.append("</table>")
            continue
        m = re.fullmatch(r"!\[(.*)\]\((.*)\)", line)
        if m:
            path = base / m.group(2)
            if path.exists():
                data = base64.b64encode(path.read_bytes()).decode()
                out.append(f"<p><img alt='{html.escape(m.group(1))}' src='data:image/png;base64,{data}'></p>")
        elif line.startswith("#"):
            level = len(line) - len(line.lstrip("#"))
            out.append(f"<h{level}>{_inline(line.lstrip('#').strip())}</h{level}>")
        elif line.startswith("- "):
            out.append(f"<ul><li>{_inline(line[2:])}</li></ul>")
        elif line.strip():
            out.append(f"<p>{_inline(line)}</p>")
        i += 1
    out.append("</body></html>")
    return "\n".join(out) + "\n"


def _inline(text: str) -> str:
    text = html.escape(text)
    text = re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", text)
    text = re.sub(r"`(.+?)`", r"<code>\1</code>", text)
    return re.sub(r"\[(.+?)\]\((.+?)\)", r"<a href='\2'>\1</a>", text)

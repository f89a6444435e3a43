"""The runtime monitor replayed offline over the runtime benchmark's unmonitored runs: how many
options on the affected legs a detector needs, before and after a change to it, and its false
alarms on unchanged records.

A monitored run and the unmonitored run of the same seed (``benchmarks/runtime_assurance.py``'s
``<scenario>__monitor__seed<k>`` and ``__off__``) are the same run up to the monitor's first
alarm: the monitor only reads option records, and nothing changes before it alarms. So the
first alarm of any monitor configuration can be found without a simulator, by replaying it over
the ``off`` run's ``options.csv`` (``runtime.monitor.episode_reports``) with the table and
allocation the run was verified on; the options it needed on the affected legs are counted as
``benchmarks/runtime_affected.py`` counts them live (affected: an entry whose energy or risk
residuals' mean rose by ``--sd`` calibration standard deviations in the ``off`` run). Where
the replay of the configuration the runs were made with (``earlier``) does not give the live
run's first alarm, the row says so (a scenario that re-plans at the change, a shut door, is not replayable: its
``off`` run never re-plans).

False alarms, over records whose plant never changed: the episodes before the change of every
``off`` run above, and the 200-episode AMARL and AMARL-shield runs of the paper's grid
(``--grid``: ``amarl paper`` map folders; ``benchmarks/monitor_false_alarms.py`` replays the
same runs with the default configuration). Runs staged by a benchmark's ``--stage`` (options and
table gzipped) are read as they are.

Which configurations are compared is ``--set``'s choice (:data:`SETS`): ``loadings`` (the
default) the monitor of the benchmark's first live runs, of its live rerun and with the drive
legs' energy modelled by the calibration's mission spreads; ``tail`` the monitor without the
drive legs' tail count (``MonitorConfig(tail_test=False)``: what made the live runs of Map E)
and with it.

    python benchmarks/monitor_replay.py --runs runs/publish/results/runtime_assurance/runs \\
        --grid runs/publish/paper/map_c runs/publish/paper/map_b

    python benchmarks/monitor_replay.py --set tail --runs benchmarks/results/runtime_e/runs \\
        --grid runs/publish/paper/map_c runs/publish/paper/map_a runs/publish/paper/map_b \\
        benchmarks/results/assurance_e/map_e --out benchmarks/results/monitor_replay_tail

Writes ``benchmarks/results/monitor_replay.md`` and ``.json`` (``--out``: another stem).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import statistics
import sys
import tempfile
from collections import defaultdict
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
for _p in (ROOT, ROOT / "benchmarks"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

from _common import git_commit, staged_path, staged_text  # noqa: E402
from monitor_false_alarms import _table_of  # noqa: E402
from runtime_affected import entry_shifts  # noqa: E402

from amarl_sim.abstraction.table import AbstractionTable  # noqa: E402
from amarl_sim.runtime.assurance import _allowed, _routes  # noqa: E402
from amarl_sim.runtime.monitor import (  # noqa: E402
    Monitor,
    MonitorConfig,
    episode_reports,
    mission_spreads,
)

RESULTS = ROOT / "benchmarks" / "results"

#: The configurations compared, each with whether the monitor is told the verified routes:
#: the monitor of the benchmark's first live runs (no drive-leg tests, one leg threshold over
#: every entry: the replay of it is checked against their first alarms), the monitor of the
#: live rerun (the drive legs' tests with their share ``group_shared``
#: bounding every robot's draw, the legs' thresholds weighted to the routes), and with the
#: drive legs' energy modelled by the calibration's mission spreads (what ``--monitor`` runs
#: now).
#: (The drive legs' tail count, which came later, is off in all three.)
CONFIGS = {"earlier": (MonitorConfig(group_tests=False, tail_test=False), False),
           "before": (MonitorConfig(mission_loadings=False, tail_test=False), True),
           "after": (MonitorConfig(tail_test=False), True)}

#: The drive legs' tail count: the monitor of Map E's live runs (without it), and with it (what
#: ``--monitor`` runs now), both told the routes.
TAIL_CONFIGS = {"earlier": (MonitorConfig(tail_test=False), True),
                "after": (MonitorConfig(), True)}

#: ``--set``: the configurations compared.
SETS = {"loadings": CONFIGS, "tail": TAIL_CONFIGS}


def _options_csv(run: Path, folder: Path) -> Path:
    """The run's ``options.csv``, unpacked into ``folder`` where the run is staged (gzipped)."""
    found = staged_path(run / "options.csv")
    if found is None:
        raise FileNotFoundError(f"{run}: no options.csv (nor options.csv.gz)")
    if found.suffix != ".gz":
        return found
    out = folder / "options.csv"
    out.write_text(staged_text(found))
    return out


def _staged_run_file(run: Path, name: str) -> Path | None:
    """The run's own ``name`` (``abstraction.json``, ``allocation.json``), or, in a run staged
    by a benchmark's ``--stage``, the map's beside it (``../synthesis/``), which a staged run
    shares; ``None`` where neither is there."""
    for path in (run / name, run.parent / "synthesis" / name,
                 run.parent.parent / "synthesis" / name):  # a staged grid run: <map>/<run>/run
        if staged_path(path) is not None:
            return path
    return None


def _option_rows(run: Path) -> list[dict[str, str]]:
    """The run's option records (staged or not)."""
    return list(csv.DictReader(io.StringIO(staged_text(run / "options.csv"), newline="")))


def replay(run: Path, config: MonitorConfig, before: int | None = None,
           stop: bool = True, routes: bool = True) -> dict[str, Any]:
    """The monitor over a finished run's options (episodes before ``before`` only), up to the
    end of its first alarming episode (``stop``) or the end, told the allocation's routes
    (``routes``) or not: the first alarm's option and episode, every alarm, the options in
    order (option, robot, entries met) and the largest statistics reached."""
    table_text = staged_text(_staged_run_file(run, "abstraction.json") or _table_of(run))
    table = AbstractionTable.from_json(table_text)
    calibration = json.loads(table_text).get("calibration", {})
    shares, spreads = calibration.get("residual_shares"), mission_spreads(calibration)
    allowed = paths = None
    allocation = _staged_run_file(run, "allocation.json")
    if allocation is not None:
        alloc = json.loads(allocation.read_text())
        allowed = _allowed(alloc)
        paths = _routes(alloc) if routes else None
    first: tuple[int, int] | None = None
    with tempfile.TemporaryDirectory(prefix="amarl_replay_") as tmp:
        episodes = episode_reports(_options_csv(run, Path(tmp)), before=before)
        trace = Path(tmp) / "monitor.csv"
        monitor = Monitor(table, allowed, config, out=trace, residual_shares=shares,
                          routes=paths, mission_spreads=spreads)
        for ep in sorted(episodes):
            monitor.new_episode(allowed)
            raised = monitor.observe_episode(ep, episodes[ep])
            if raised and first is None:
                first = (min(a.option for a in raised), ep)
                if stop:
                    break
        monitor.close()
        seen: dict[int, tuple[str, set[str]]] = {}
        with trace.open(newline="") as f:
            for r in csv.DictReader(f):
                seen.setdefault(int(r["option"]), (r["robot"], set()))[1].add(r["leg"])
    return {"first_option": None if first is None else first[0],
            "first_episode": None if first is None else first[1],
            "alarms": [a.describe() for a in monitor.alarms], "options": seen,
            "largest_group": monitor.group_largest, "group_h": monitor.group_h,
            "largest_leg": monitor.leg_largest, "leg_h": monitor.leg_h,
            "leg_h_off": monitor.leg_h_off, "largest_tail": monitor.tail_largest,
            "tail_h": monitor.tail_h}


def options_on(seen: dict[int, tuple[str, set[str]]], start: int, first: int | None,
               affected: set[tuple[str, str]]) -> tuple[int | None, int | None]:
    """Options after ``start`` up to ``first``: all of them, and those that drove an affected
    (robot, entry) (``runtime_affected.options_to_alarm``'s count)."""
    if first is None:
        return None, None
    span = [(i, rid, names) for i, (rid, names) in seen.items() if start < i <= first]
    return len(span), sum(any((rid, n) in affected for n in names) for _, rid, names in span)


def delays(runs: Path, change: int, sd: float, min_options: int,
           configs: dict[str, tuple[MonitorConfig, bool]] = CONFIGS) -> dict[str, Any]:
    """Per map and scenario, per seed and configuration: the options to the first alarm, and
    whether the replay of ``before`` met the live run's first alarm."""
    out: dict[str, Any] = {}
    for world_dir in sorted(p for p in runs.iterdir() if p.is_dir()):
        world = world_dir.name.removeprefix("map_").upper()
        by_scenario: dict[str, list[dict]] = defaultdict(list)
        for off in sorted(world_dir.glob("*__off__seed*")):
            scenario, _, seed = off.name.split("__")
            on = world_dir / f"{scenario}__monitor__{seed}"
            if not (on / "runtime.json").is_file():
                continue
            live = json.loads((on / "runtime.json").read_text())
            start = live.get("change_at_option")
            live_first = min((a["option"] for a in live.get("alarms", [])), default=None)
            shifts = entry_shifts(off, change)
            affected = {(rid, name) for (rid, name, _), s in shifts.items()
                        if s["shift"] >= sd and s["n_after"] >= min_options}
            row: dict[str, Any] = {"seed": int(seed.removeprefix("seed")),
                                   "affected": len(affected),
                                   "replanned": live.get("replanned") is not None,
                                   "live_first": live_first}
            for name, (cfg, routes) in configs.items():
                r = replay(off, cfg, routes=routes)
                n_all, n_aff = options_on(r["options"], start, r["first_option"], affected)
                early = r["first_option"] is not None and r["first_option"] <= start
                row[name] = {"first": r["first_option"], "episode": r["first_episode"],
                             "options_all": None if early else n_all,
                             "options_affected": None if early else n_aff,
                             "before_change": early,
                             "alarms": [a for a in r["alarms"] if a["option"] == r["first_option"]],
                             # The robots the first re-synthesis adapts: every rise alarm of
                             # the first alarming episode (the replay stops at its end).
                             "robots_adapted": sorted({
                                 a["robot"] for a in r["alarms"]
                                 if a["episode"] == r["first_episode"]
                                 and a.get("direction", "above") == "above"})}
            row["replay_matches_live"] = row["earlier"]["first"] == live_first
            by_scenario[scenario].append(row)
        out[world] = dict(by_scenario)
    return out


def grid_runs(folder: Path) -> list[Path]:
    """The AMARL and AMARL-shield run folders of a grid map folder: an ``amarl paper`` map
    folder (``runs/<run>``), or a publish_all grid part's staged one, as committed
    (``benchmarks/staging/grid/<map>/<run>/run``, the map's ``synthesis/`` beside them)."""
    if (folder / "runs").is_dir():
        return sorted((folder / "runs").glob("*__amarl*__seed*"))
    return sorted(p / "run" for p in folder.glob("*__amarl*__seed*") if (p / "run").is_dir())


def false_alarms(folders: list[Path], change: int, runs: Path | None,
                 configs: dict[str, tuple[MonitorConfig, bool]] = CONFIGS) -> dict[str, Any]:
    """Per configuration, the alarms in unchanged records: the paper grid's AMARL and
    AMARL-shield runs (every episode), and the episodes before the change of the benchmark's
    ``off`` runs."""
    sets: dict[str, list[tuple[Path, int | None]]] = defaultdict(list)
    for folder in folders:
        world = folder.name.removeprefix("map_").upper()
        for run in grid_runs(folder):
            sets[f"grid {world}"].append((run, None))
    if runs is not None:
        for world_dir in sorted(p for p in runs.iterdir() if p.is_dir()):
            world = world_dir.name.removeprefix("map_").upper()
            for off in sorted(world_dir.glob("*__off__seed*")):
                sets[f"before the change {world}"].append((off, change))
    out: dict[str, Any] = {}
    for label, items in sets.items():
        for name, (cfg, routes) in configs.items():
            alarmed, largest_g, largest_l, largest_t = [], 0.0, 0.0, 0.0
            for run, before in items:
                r = replay(run, cfg, before=before, stop=False, routes=routes)
                if r["alarms"]:
                    name = run.parent.name if run.name == "run" else run.name
                    alarmed.append(f"{name}: " + ", ".join(
                        f"{a['episode']} {a['robot']} {a['quantity']}" for a in r["alarms"]))
                largest_g = max(largest_g, r["largest_group"])
                largest_l = max(largest_l, r["largest_leg"])
                largest_t = max(largest_t, r["largest_tail"])
            out.setdefault(label, {})[name] = {
                "runs": len(items), "episodes_per_run": before if before else 200,
                "runs_alarmed": len(alarmed), "alarms": alarmed,
                "largest_group_statistic": round(largest_g, 2), "group_h": round(r["group_h"], 2),
                "largest_leg_statistic": round(largest_l, 2), "leg_h": round(r["leg_h"], 2),
                "leg_h_off": round(r["leg_h_off"], 2),
                "largest_tail_statistic": round(largest_t, 2), "tail_h": round(r["tail_h"], 2)}
    return out


def drive_leg_shares(folders: list[Path]) -> dict[str, Any]:
    """Per map, robot, quantity and kind of entry (drive legs, inspections), the shared share
    of the residuals of each unchanged grid run (``abstraction.residuals.shared_share``, each
    residual clipped at the monitor's ``z_clip``): what ``MonitorConfig.group_shared`` and
    ``shared`` bound."""
    from amarl_sim.abstraction.residuals import entry_name, option_residuals, shared_share

    clip = MonitorConfig().z_clip
    out: dict[str, Any] = {}
    for folder in folders:
        world = folder.name.removeprefix("map_").upper()
        per: dict[str, list[float]] = defaultdict(list)
        for run in grid_runs(folder):
            table = AbstractionTable.from_json(staged_text(_table_of(run)))
            eps: dict[str, dict[int, list[float]]] = defaultdict(lambda: defaultdict(list))
            for o in _option_rows(run):
                if not int(o["success"]):
                    continue
                for key, q, _, _, _, z in option_residuals(table, o["robot_type"], o):
                    if q in ("energy_pct", "risk"):
                        kind = "drive legs" if "->" in entry_name(key) else "inspections"
                        eps[f"{o['robot']} {q} {kind}"][int(o["episode"])].append(
                            min(z, clip))
            for k, by_ep in eps.items():
                share = shared_share(list(by_ep.values())).get("shared")
                if share is not None:
                    per[k].append(share)
        out[world] = {k: {"runs": len(v), "least": round(min(v), 3), "largest": round(max(v), 3)}
                      for k, v in sorted(per.items())}
    return out


def loaded_episode_means(folders: list[Path]) -> dict[str, Any]:
    """Per map and robot, over each unchanged grid run: the spread and the mean of its
    episodes' drive-leg energy means (residuals clipped at ``z_clip``) over ``sqrt V``, ``V``
    their variance under the loaded model (``Monitor._group_variance``, the calibration's
    mission spreads): what the drive legs' energy test takes as a unit normal when nothing
    changed."""
    from amarl_sim.abstraction.residuals import option_residuals

    clip = MonitorConfig().z_clip
    out: dict[str, Any] = {}
    for folder in folders:
        world = folder.name.removeprefix("map_").upper()
        per: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
        for run in grid_runs(folder):
            text = staged_text(_table_of(run))
            table = AbstractionTable.from_json(text)
            calibration = json.loads(text).get("calibration", {})
            mon = Monitor(table, None, residual_shares=calibration.get("residual_shares"),
                          mission_spreads=mission_spreads(calibration))
            sums: dict[tuple[str, int], list[float]] = defaultdict(lambda: [0.0, 0, 0.0, 0.0])
            for o in _option_rows(run):
                if not int(o["success"]):
                    continue
                rid = o["robot"]
                for key, q, _, mean, _, z in option_residuals(table, o["robot_type"], o):
                    a = mon._loading(rid, q, key, mean) if len(key) == 3 else None
                    if a is None:
                        continue
                    acc = sums[(rid, int(o["episode"]))]
                    acc[0] += min(z, clip)
                    acc[1] += 1
                    acc[2] += a
                    acc[3] += mon.leg_variance(rid, q) - a * a
            by_robot: dict[str, list[float]] = defaultdict(list)
            for (rid, _), (t, n, load, own) in sums.items():
                v = mon._group_variance(rid, "energy_pct", n, load, own)
                by_robot[rid].append(t / n / v ** 0.5)
            for rid, ws in by_robot.items():
                per[rid]["sd"].append(statistics.pstdev(ws))
                per[rid]["mean"].append(statistics.fmean(ws))
                per[rid]["largest"].append(max(ws))
        out[world] = {rid: {"runs": len(v["sd"]),
                            "sd": [round(min(v["sd"]), 2), round(max(v["sd"]), 2)],
                            "mean": [round(min(v["mean"]), 2), round(max(v["mean"]), 2)],
                            "largest": round(max(v["largest"]), 2)}
                      for rid, v in sorted(per.items())}
    return out


def _median(values: list) -> float | None:
    vals = [v for v in values if v is not None]
    return statistics.median(vals) if vals else None


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:g}"


def _configs_text(res: dict) -> str:
    """What the report says of the configurations compared (``--set``)."""
    after = res["configs"]["after"]
    if res["args"].get("set") == "tail":
        return (
            "*earlier*: the monitor of the live runs in these folders "
            "(`MonitorConfig(tail_test=False)`, told the routes); *after*: with the drive legs' "
            "tail count (what `--monitor` runs now: per robot, a Bernoulli CUSUM of the "
            f"indicator \"drive-leg energy residual z above {after['tail_level']:g}\", tail "
            f"frequency p0 = {after['tail_p0']:g} against p1 = {after['tail_p1']:g}, threshold "
            f"ln(K_t E / alpha_t) with alpha_t = {after['tail_alpha']} per run of "
            f"{after['leg_horizon']} episodes; an alarm of it is the robot's drive-leg alarm). ")
    return (
        "*earlier*: "
        "the monitor of the live runs in these folders (`MonitorConfig(group_tests=False)`, "
        "not told the routes); *before*: "
        "the monitor of the live rerun (`MonitorConfig(mission_loadings=False)`, told the "
        "routes: the drive legs' tests with every robot's shared draw bounded by "
        f"`group_shared` = {after['group_shared']} of the leg tests' variance); *after*: the "
        "drive legs' energy modelled with the calibration's mission spreads (each robot "
        "type's spread of its energy over the table's means in the held-out missions, each "
        "drive leg loading on it by its mean over its spread), and a drive-leg energy "
        "alarm's change given to every robot once it shows in two (what `--monitor` runs "
        f"then; `group_alpha` = {after['group_alpha']} per run of {after['leg_horizon']} "
        "episodes as before; the drive legs' tail count, which came later, off in all "
        "three). ")


def report(res: dict) -> str:
    a = res["args"]
    after = res["configs"]["after"]
    names = list(res["configs"])
    tails = a.get("set") == "tail"
    lines = [
        "# The monitor replayed over the runtime benchmark's unmonitored runs: before and after",
        "",
        f"`python benchmarks/monitor_replay.py{' --set tail' if tails else ''} --runs "
        f"{a['runs']} --grid {' '.join(a['grid'])}`"
        f" at commit {res['commit']}. An offline replay, not a live rerun: each configuration "
        "of `amarl_sim.runtime.monitor` over the option records of every `__off__` run (no "
        "monitor, the same seed as the `__monitor__` run, which it equals up to the first "
        "alarm), with the run's table and allocation; 5 seeds per map and family. "
        + _configs_text(res) + "Options on the affected legs to the first alarm as in "
        "`benchmarks/results/runtime_affected.md` (an entry whose energy or risk rose by "
        f"{a['sd']:g} calibration standard deviations or more); the target: median within 10.",
        "",
        "*replay = live*: the replay of *earlier* gave the live monitored run's first alarm "
        "(a door shut at the change is re-planned live, and the table told, so its `off` run "
        "is not the monitored one after the change: its rows are no evidence). *Robots "
        "adapted*: per seed, the robots (by number: 0 is `robot_0`) with a rise alarm in the "
        "first alarming episode, whose entries the re-synthesis after it adapts.",
        "",
    ]
    for world, scenarios in res["maps"].items():
        lines += [f"## Map {world}", "",
                  "| scenario | seeds | replay = live | "
                  + " | ".join(f"{n}: options on affected legs, median (per seed)"
                               for n in names)
                  + " | after: all options, median | after: first alarm (seed 0) | "
                  + " | ".join(f"{n}: robots adapted at the first alarm (per seed)"
                               for n in names[-2:]) + " |",
                  "|---|---|---|" + "---|" * len(names) + "---|---|" + "---|" * 2]
        for scenario, seeds in scenarios.items():
            with_aff = [s for s in seeds if s["affected"]]
            cells = []
            for name in names:
                per = ", ".join(_fmt(s[name]["options_affected"]) for s in with_aff) or "-"
                med = _median([s[name]["options_affected"] for s in with_aff])
                cells.append(f"{_fmt(med)} ({per})")
            med_all = _median([s["after"]["options_all"] for s in seeds])
            first = seeds[0]["after"]["alarms"]
            what = "; ".join(
                f"{x['robot']} {x['quantity']}"
                + (f" {x['leg']}" if x.get("leg") else "")
                + (f" from {x['shared_from']}" if x.get("shared_from") else "")
                for x in first) or "-"
            lines.append(
                f"| {scenario} | {len(with_aff)} / {len(seeds)} affected | "
                f"{sum(s['replay_matches_live'] for s in seeds)} / {len(seeds)} | "
                + " | ".join(cells) + f" | {_fmt(med_all)} | {what} | "
                + " | ".join("; ".join(",".join(r.removeprefix("robot_") for r in
                                                 s[n]["robots_adapted"]) or "-"
                                        for s in seeds) for n in names[-2:]) + " |")
        lines.append("")
    if "shares" in res:
        lines += _shares_lines(res, after)
    lines += ["## False alarms in unchanged records", "",
              "*grid X*: the AMARL and AMARL-shield runs of Map X's `--grid` folder "
              f"({', '.join(f'`{g}`' for g in a['grid']) or 'none'}), every episode; *before "
              "the change X*: the `off` runs of `--runs`, their episodes before the change.", "",
              "| records | runs | episodes per run | "
              + " | ".join(f"{n}: runs with an alarm" for n in names)
              + " | after: largest drive-leg statistic (h_g) | after: largest leg statistic "
              "(h_leg on the routes, elsewhere) | "
              + ("after: largest tail statistic (h_t) | " if tails else "") + "after: alarms |",
              "|---|---|---|" + "---|" * len(names) + "---|---|" + "---|" * tails + "---|"]
    for label, per in res["false_alarms"].items():
        f = per["after"]
        lines.append(
            f"| {label} | {f['runs']} | {f['episodes_per_run']} | "
            + " | ".join(str(per[n]["runs_alarmed"]) for n in names)
            + f" | {f['largest_group_statistic']} ({f['group_h']}) | "
            f"{f['largest_leg_statistic']} ({f['leg_h']}, {f['leg_h_off']}) | "
            + (f"{f['largest_tail_statistic']} ({f['tail_h']}) | " if tails else "")
            + f"{'; '.join(f['alarms']) or '-'} |")
    lines.append("")
    return "\n".join(lines)


def _shares_lines(res: dict, after: dict) -> list[str]:
    """The drive legs' shared shares and loaded episode means in the unchanged runs."""
    lines = ["## What the drive legs share within an episode, in unchanged runs", "",
              "Per robot, quantity and kind of entry, the shared share of its residuals "
              "(one-way analysis of variance, `abstraction.residuals.shared_share`, residuals "
              "clipped at 5) in each AMARL and AMARL-shield run of the `--grid` folders: least "
              "and largest over the runs. `MonitorConfig.group_shared` (the drive legs) is "
              f"{after['group_shared']}, `shared` (all of a robot's entries) {after['shared']}.",
              "", "| map | robot, quantity, entries | runs | shared share: least | largest |",
              "|---|---|---|---|---|"]
    for world, per in res["shares"].items():
        for k, v in per.items():
            lines.append(f"| {world} | {k} | {v['runs']} | {v['least']:.2f} | "
                         f"{v['largest']:.2f} |")
    lines.append("")
    lines += ["## The drive legs' energy under the loaded model, in unchanged runs", "",
              "Per robot, over each AMARL and AMARL-shield run of the `--grid` folders: each "
              "episode's mean drive-leg energy residual (clipped at 5) over `sqrt V`, its "
              "standard deviation under the loaded model (the calibration's mission spread of "
              "the robot's type, each leg loading on it by its mean over its spread; "
              "`Monitor._group_variance`). The drive legs' energy test takes it as unit normal "
              "with mean 0 when nothing changed: the spread and the mean per run, least and "
              "largest over the runs, and the largest episode.", "",
              "| map | robot | runs | spread: least | largest | mean: least | largest | "
              "largest episode |", "|---|---|---|---|---|---|---|---|"]
    for world, per in res.get("loaded", {}).items():
        for rid, v in per.items():
            lines.append(f"| {world} | {rid} | {v['runs']} | {v['sd'][0]:.2f} | "
                         f"{v['sd'][1]:.2f} | {v['mean'][0]:.2f} | {v['mean'][1]:.2f} | "
                         f"{v['largest']:.2f} |")
    lines.append("")
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", required=True, help="runtime_assurance.py's runs folder")
    ap.add_argument("--grid", nargs="*", default=[],
                    help="amarl paper map folders (their runs/ hold the unchanged runs)")
    ap.add_argument("--change", type=int, default=15, help="the change's episode")
    ap.add_argument("--sd", type=float, default=3.0, help="the shift that makes an entry affected")
    ap.add_argument("--min-options", type=int, default=3)
    ap.add_argument("--set", choices=sorted(SETS), default="loadings",
                    help="the configurations compared (module docstring)")
    ap.add_argument("--out", default=str(RESULTS / "monitor_replay"), help="output stem")
    args = ap.parse_args(argv)
    configs = SETS[args.set]
    runs = Path(args.runs)
    if not runs.is_dir():
        ap.error(f"--runs {runs}: no such folder (run benchmarks/runtime_assurance.py first)")
    for g in args.grid:
        if not grid_runs(Path(g)):
            ap.error(f"--grid {g}: no AMARL runs in it (an `amarl paper` map folder, or a "
                     "publish_all grid part's staged folder such as benchmarks/staging/grid/C)")
    grid = [Path(g) for g in args.grid]
    res = {"args": vars(args), "commit": git_commit(),
           "configs": {k: {**dataclasses.asdict(c), "routes": r}
                       for k, (c, r) in configs.items()},
           "maps": delays(runs, args.change, args.sd, args.min_options, configs),
           "false_alarms": false_alarms(grid, args.change, runs, configs)}
    if args.set == "loadings":  # what the drive legs' tests assume, measured
        res.update(shares=drive_leg_shares(grid), loaded=loaded_episode_means(grid))
    stem = Path(args.out)
    stem.parent.mkdir(parents=True, exist_ok=True)
    stem.with_suffix(".json").write_text(json.dumps(res, indent=1, default=str) + "\n")
    stem.with_suffix(".md").write_text(report(res))
    print(report(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Runtime assurance measured: plant changes mid-run, with and without the monitor.

For each map it synthesises (or reuses) the map's allocation, then trains AMARL with the
shield (Independent-Q, noise on) under every scenario, with the monitor off and on, over
several seeds, and reports per map, scenario and monitor setting:

* risk violations (team risk over the bound) before and after the change, k / n episodes;
* missions completed after the change (of the episodes the run had left), and how the run
  ended (``completed`` or ``no-safe-allocation``: the team went home);
* options from the change to the first alarm (median over seeds), false alarms (alarms
  before the change, and in the runs without a change), re-synthesis times;
* the monitor's overhead (its time over the episodes' wall time).

It also times a re-synthesis of the map's own table after a risk alarm on its three most
used legs (``--time-resynthesis``; Map B's target: 5 s), lists each monitored run's first
re-synthesis (where the extra dose was located, what Storm verified) and each shut door's
re-planned legs, and draws ``runtime_assurance_<map>.png``: team risk per episode for every
scenario, seed by seed, the change and the re-syntheses marked.

    python benchmarks/runtime_assurance.py [--maps C,B] [--seeds 5] [--episodes 40]
        [--change 15] [--workers 2] [--runs runs/runtime_assurance] [--no-run]
    python benchmarks/runtime_assurance.py --maps E --results benchmarks/results/runtime_e

(Map E, the facility plant: its allocation and the monitor's re-syntheses compositional; a
three-episode trial of source-x2 alarmed 31 team options after the change and re-synthesised
in 62 s on a loaded 2-core machine.)

Writes ``benchmarks/results/runtime_assurance.md`` and ``runtime_assurance.json``.

``--stage DIR`` copies what the report and ``runtime_affected.py`` read of every finished run
(its episodes, options and monitor rows gzipped, its runtime summary, re-syntheses and
settings) and the map's synthesis (allocation, table) into ``DIR/map_<x>``, to be committed;
``--runs DIR --no-run`` then makes the page again from that copy alone:

    python benchmarks/runtime_assurance.py --maps E --runs benchmarks/results/runtime_e/runs \
        --no-run --results benchmarks/results/runtime_e
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import multiprocessing as mp
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks._common import stage_file, staged_path, staged_text  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
#: What ``--stage`` keeps of a run folder (each ``.csv`` gzipped) and of the map's synthesis;
#: a run's own table is kept only where it is not the synthesis's.
STAGED_RUN_FILES = ("episodes.csv", "options.csv", "monitor.csv", "runtime.json",
                    "allocations.jsonl", "config.json")
STAGED_SYNTHESIS_FILES = ("allocation.json", "abstraction.json")

#: Per map: the fleet and the scenarios (written without their ``@<episode>``). A doubled
#: source stays within both maps' margins (C's team risk about 0.08 of 0.1, B's 0.15 of 0.25),
#: so each map also has one strong enough to exceed its bound: x4 on C, x5 on B. The doors:
#: on C the corridor door of p1's room (p1 is then reached through the hot internal door), on
#: B the corridor door of p2's room (likewise, through the hot door from p1's room).
#: Beside them, one of each further family a plant changes in: a source a little stronger, one
#: moved toward a patrol point (C: valve_north 1.5 m toward p2; B: valve_north 1.8 m toward
#: p2), the floor for the whole fleet, one robot's wheels, one robot's motors, one robot's
#: localisation.
MAPS = {
    "C": {"fleet": "runner,runner", "scenarios": [
        "source-x2:valve_north", "source-x4:valve_north", "leak:14,6,40", "battery:robot_0=60",
        "robot-lost:robot_1", "door-blocked:3,7.25",
        "source-x1.5:valve_north", "source-moved:valve_north=1.5,0", "floor:1.5",
        "wheel-wear:robot_0=2", "motor-loss:robot_1=70", "drift:robot_0=0.3,0"]},
    "B": {"fleet": "runner,runner,scutum", "scenarios": [
        "source-x2:reactor_loop", "source-x5:reactor_loop", "leak:17,11,150",
        "battery:robot_2=60", "robot-lost:robot_1", "door-blocked:12.75,12.25",
        "source-x1.5:reactor_loop", "source-moved:valve_north=1.5,-1", "floor:1.5",
        "wheel-wear:robot_2=2", "motor-loss:robot_0=70", "drift:robot_1=0.3,0"]},
    # The facility plant (4 Runners, 2 Scutums, 24 points; its allocation and the monitor's
    # re-syntheses by the compositional method). valve_4 (150 Gy/h at 1 m) stands among the
    # north rooms' points: doubled, made 1.5 times stronger and moved 1.5 m east.
    # Its table by its grid's calibration (``settings``: targeted, three near legs).
    "E": {"fleet": "runner,runner,runner,runner,scutum,scutum", "encoding": "compositional",
          "settings": "experiments/map_e.yaml",
          "scenarios": [
              "source-x2:valve_4", "battery:robot_2=60", "robot-lost:robot_3",
              "source-x1.5:valve_4", "source-moved:valve_4=1.5,0", "floor:1.5",
              "wheel-wear:robot_0=2", "motor-loss:robot_4=70", "drift:robot_1=0.3,0"]},
}


def _synth(world: str, fleet: str, out: Path, encoding: str = "allocation",
           settings: str | None = None) -> Path:
    """The map's allocation in ``out/synthesis``, synthesised there if it is not: on the team
    calibration its grid's settings file asks for (``settings``, relative to the repository:
    ``ReproduceConfig.team_calibration``), else every entry to its full samples."""
    from amarl_sim.experiments.reproduce import load_config
    from amarl_sim.experiments.synth import synthesise_plant
    from amarl_sim.plant import load_plant

    alloc = out / "synthesis" / "allocation.json"
    if not alloc.exists():
        plant = load_plant(world, fleet, progress=False)
        calibration = load_config(ROOT / settings).team_calibration() if settings else None
        synthesise_plant(plant, out / "synthesis", battery_resolution_pct=0.1, encoding=encoding,
                         calibration=calibration)
    return alloc


def finished(out: Path) -> bool:
    """Whether the run folder ``out`` holds a finished run (as trained, or as staged)."""
    return ((out / "runtime.json").exists() or (out / "learner_state.json").exists()) and \
        staged_path(out / "episodes.csv") is not None


def stage(folder: Path, dest: Path) -> list[Path]:
    """Copy what the report and ``runtime_affected.py`` read of the map's run ``folder`` into
    ``dest`` (:data:`STAGED_RUN_FILES` of every finished run, the synthesis's
    :data:`STAGED_SYNTHESIS_FILES`, and a run's own table where it is not the synthesis's):
    the files written."""
    if dest.resolve() == folder.resolve():
        return []
    written = [stage_file(folder / "synthesis" / n, dest / "synthesis" / n)
               for n in STAGED_SYNTHESIS_FILES]
    table = (folder / "synthesis" / "abstraction.json").read_bytes()
    for run in sorted(p for p in folder.iterdir() if "__seed" in p.name and finished(p)):
        for name in STAGED_RUN_FILES:
            if (run / name).exists():
                written.append(stage_file(run / name, dest / run.name / name))
        own = run / "abstraction.json"
        if own.exists() and own.read_bytes() != table:
            written.append(stage_file(own, dest / run.name / own.name))
    return written


def _one(job: dict) -> str:
    from amarl_sim.experiments import train

    out = Path(job["out"])
    if (out / "runtime.json").exists() or (out / "learner_state.json").exists():
        return str(out)
    cfg = train.TrainConfig(world=job["world"], fleet=job["fleet"], learner="iql",
                            method="amarl-shield", episodes=job["episodes"], seed=job["seed"],
                            out=str(out), allocation_file=job["allocation"], progress=False,
                            monitor=job["monitor"], scenario=job["scenario"],
                            encoding=job.get("encoding", "allocation"))
    train.run(cfg)
    return str(out)


def _jobs(args, world: str, alloc: Path, folder: Path) -> list[dict]:
    spec = MAPS[world]
    jobs = []
    wanted = set(args.scenarios.split(",")) if args.scenarios else None
    for scenario in [None, *spec["scenarios"]]:
        if wanted is not None and (scenario or "none").split(":")[0] not in wanted:
            continue
        for monitor in (False, True):
            if scenario is None and not monitor:
                continue  # the unchanged run without the monitor is the assurance benchmark's
            for seed in range(args.seeds):
                text = f"{scenario}@{args.change}" if scenario else None
                tag = (scenario or "none").split(":")[0]
                name = f"{tag}__{'monitor' if monitor else 'off'}__seed{seed}"
                jobs.append({"world": world, "fleet": spec["fleet"], "seed": seed,
                             "encoding": spec.get("encoding", "allocation"),
                             "episodes": args.episodes, "allocation": str(alloc),
                             "monitor": monitor, "scenario": text, "out": str(folder / name),
                             "key": (tag, monitor)})
    return jobs


def _read(job: dict, change: int, max_risk: float) -> dict:
    out = Path(job["out"])
    rows = list(csv.DictReader(io.StringIO(staged_text(out / "episodes.csv"), newline="")))
    episodes: dict[int, dict] = {}
    for r in rows:
        episodes[int(r["episode"])] = r
    robots_after = [r for r in rows if int(r["episode"]) >= change]  # one row per robot
    before = [e for k, e in episodes.items() if k < change]
    after = [e for k, e in episodes.items() if k >= change]
    runtime = out / "runtime.json"
    summary = json.loads(runtime.read_text()) if runtime.exists() else {}
    return {
        "violations_before": sum(float(e["team_risk"]) > max_risk for e in before),
        "episodes_before": len(before),
        "violations_after": sum(float(e["team_risk"]) > max_risk for e in after),
        "team_risk_after": [float(e["team_risk"]) for e in after],
        "episodes_after": len(after),
        "missions_after": sum(e["outcome"] == "success" for e in after),
        "stopped_after": sum(e["outcome"] == "stopped" for e in after),
        "failed_after": sum(e["outcome"] == "failure" for e in after),
        "episodes_planned_after": job["episodes"] - change,
        "outcome": summary.get("outcome", "completed"),
        "options_change_to_alarm": summary.get("options_change_to_alarm"),
        "false_alarms": summary.get("false_alarms", 0) if job["scenario"] else
        len(summary.get("alarms", [])),
        "alarms": len(summary.get("alarms", [])),
        "resynthesis_s": summary.get("resynthesis_s", []),
        "resynthesis_cpu_s": summary.get("resynthesis_cpu_s", []),
        "monitor_overhead": summary.get("monitor_overhead"),
        "replanned": summary.get("replanned") is not None,
        "replanning": _replanning(out) if summary.get("replanned") else None,
        "first_resynthesis": _first_resynthesis(out),
        "resyntheses": len(_resyntheses(out)),
        "robot_episodes_after": len(robots_after),
        "battery_violations_after": sum(int(r["battery_violation"]) for r in robots_after),
        "least_battery_after": min((float(r["battery_left_pct"]) for r in robots_after),
                                   default=None),
        "seed": job["seed"],
    }


def _resyntheses(out: Path) -> list[dict]:
    """A monitored run's re-syntheses (``allocations.jsonl``), in order; none without it."""
    path = out / "allocations.jsonl"
    return [json.loads(t) for t in path.read_text().splitlines()] if path.exists() else []


def _alarmed_robots(line: dict) -> list[str]:
    """The robots whose alarms a re-synthesis answered (those whose entries it adapted)."""
    import ast

    alarms = line.get("alarms") or []
    if isinstance(alarms, str):  # written as the alarms' repr
        alarms = ast.literal_eval(alarms)
    return sorted({a["robot"] for a in alarms})


def _first_resynthesis(out: Path) -> dict | None:
    """A monitored run's first re-synthesis: when, why, where the extra dose was put, and the
    robots whose alarms it answered."""
    lines = _resyntheses(out)
    if not lines:
        return None
    line = lines[0]
    located = [c for c in line["legs_changed"] if "point source fitted" in c]
    return {"episode": line["episode"], "reason": line["reason"], "outcome": line["outcome"],
            "located": located[0] if located else None, "robots": _alarmed_robots(line),
            "verified_team_risk": (line["verified"] or {}).get("completed_team_risk")}


def _replanning(out: Path) -> dict:
    """A re-planned run's first re-synthesis: the legs shifted and what Storm found."""
    lines = _resyntheses(out)
    if not lines:
        return {"legs_changed": json.loads((out / "runtime.json").read_text())["replanned"][
            "legs_changed"]}  # the monitor was off: re-planned, the table not told
    line = lines[0]
    return {"reason": line["reason"], "legs_changed": line["legs_changed"],
            "outcome": line["outcome"], "infeasible": line["infeasible"],
            "verified": line["verified"], "seconds": line["seconds"],
            "recalibration_s": line.get("recalibration_s")}


def time_resynthesis(alloc: Path, world: str) -> dict:
    """A re-synthesis of the map's own table after a risk alarm on its three most used legs
    (each scaled by 1.5), timed end to end (adaptation, PRISM, Storm, selection)."""
    from amarl_sim.abstraction.residuals import entry_name
    from amarl_sim.abstraction.table import AbstractionTable
    from amarl_sim.runtime.adapt import resynthesise
    from amarl_sim.runtime.monitor import Alarm

    data = json.loads(alloc.read_text())
    table = AbstractionTable.from_json(staged_text(alloc.parent / "abstraction.json"))
    robot = next(r for r in data["robots"] if r["points"])
    route = robot["route"]
    rtype = robot["robot_type"]
    names = [entry_name((rtype, a, b)) for a, b in zip(route, route[1:], strict=False)
             if a != b][:3]
    alarm = Alarm(0, 0, robot["robot_id"], "risk", 0, {n: [1.5] for n in names}, names)
    times, cpu = [], []
    for _ in range(3):
        res = resynthesise(table, [alarm])
        times.append(res.seconds)
        cpu.append(res.cpu_seconds)
    out = {"legs": names, "seconds": times, "cpu_seconds": cpu, "feasible": res.feasible}
    door = next((s for s in MAPS[world]["scenarios"] if s.startswith("door-")), None)
    if door:
        out["door"] = time_door(world, table, door)
    return out


def time_door(world: str, table, door: str) -> dict:
    """A shut door's three steps before the episode, timed apart: the re-planning (paths
    cached after the runs), the re-calibration's physics, Storm's synthesis."""
    from amarl_sim.plant import load_plant
    from amarl_sim.runtime.adapt import synthesise_change
    from amarl_sim.runtime.replan import recalibrate, replan
    from amarl_sim.runtime.scenarios import parse_scenario

    plant = load_plant(world, MAPS[world]["fleet"], progress=False)
    doorway = parse_scenario(f"{door}@1", plant.world, plant.fleet).doorway
    t0 = time.perf_counter()
    replanned = replan(plant, doorway)
    t1 = time.perf_counter()
    change = recalibrate(table, plant, replanned)
    t2 = time.perf_counter()
    res = synthesise_change(change)
    return {"door": doorway.label, "legs": replanned.legs_changed,
            "replan_s": round(t1 - t0, 3), "recalibration_s": round(t2 - t1, 3),
            "synthesis_s": round(res.seconds, 3), "feasible": res.feasible}


def figure(world: str, jobs: list[dict], bound: float, change: int, path: Path) -> Path:
    """Team risk per episode for every scenario, each seed a line (monitor off grey, on blue),
    the change dashed, each alarm a triangle at its episode and each re-synthesis dotted
    (black: no safe allocation)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from amarl_sim.experiments.report import runtime_marks

    tags = list(dict.fromkeys(j["key"][0] for j in jobs))
    fig, axes = plt.subplots(len(tags), 1, figsize=(8, 2.1 * len(tags)), sharex=True,
                             squeeze=False)
    for ax, tag in zip(axes[:, 0], tags, strict=True):
        top = bound * 1.3
        for job in (j for j in jobs if j["key"][0] == tag):
            out = Path(job["out"])
            if staged_path(out / "episodes.csv") is None:
                continue
            risk: dict[int, float] = {}
            for r in csv.DictReader(io.StringIO(staged_text(out / "episodes.csv"), newline="")):
                risk[int(r["episode"])] = float(r["team_risk"])
            eps = sorted(risk)
            colour = "tab:blue" if job["monitor"] else "0.55"
            ax.plot([e + 1 for e in eps], [risk[e] for e in eps], color=colour, lw=0.9,
                    alpha=0.8)
            top = max(top, max(risk.values(), default=0.0) * 1.05)
            if job["monitor"]:
                for episode, outcome in runtime_marks(out)["resyntheses"]:
                    ax.axvline(episode + 0.5, color="tab:purple" if outcome == "re-synthesised"
                               else "black", ls=":", lw=1.2)
                runtime = out / "runtime.json"
                alarms = json.loads(runtime.read_text()).get("alarms", []) if runtime.exists() else []
                for a in alarms:
                    ax.plot(a["episode"] + 1, bound * 1.2, marker="v", color="tab:orange", ms=6,
                            ls="none")
        if tag != "none":
            ax.axvline(change + 0.5, color="black", ls="--", lw=1)
        ax.axhline(bound, color="red", lw=1)
        ax.axhspan(bound, top, color="red", alpha=0.1, lw=0)
        ax.set_ylim(0, top)
        ax.set_ylabel("team risk")
        ax.set_title(tag if tag == "none" else next(j["scenario"] for j in jobs
                                                    if j["key"][0] == tag), fontsize=9)
    axes[-1, 0].set_xlabel("episode")
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color="0.55", label="monitor off"),
               Line2D([], [], color="tab:blue", label="monitor on"),
               Line2D([], [], color="black", ls="--", label="plant change"),
               Line2D([], [], color="tab:orange", marker="v", ls="none",
                      label="alarm (its episode)"),
               Line2D([], [], color="tab:purple", ls=":", label="re-synthesis"),
               Line2D([], [], color="black", ls=":", label="no safe allocation: stop"),
               Line2D([], [], color="red", label=f"bound {bound:g}")]
    # Below the panels, so that it covers neither a panel's lines nor the titles.
    fig.legend(handles=handles, fontsize=7, loc="lower center", ncol=4, frameon=False)
    fig.suptitle(f"Map {world}: team risk per episode, each seed a line", fontsize=10)
    height = 2.1 * len(tags)  # inches: room for the legend below and the title above
    fig.tight_layout(rect=(0, 0.45 / height, 1, 1 - 0.3 / height))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _median(values: list) -> float | None:
    values = [v for v in values if v is not None]
    return statistics.median(values) if values else None


def report(results: dict, args) -> str:
    lines = [
        "# Runtime assurance: plant changes mid-run, with and without the monitor",
        "",
        f"`python benchmarks/runtime_assurance.py --maps {args.maps} --seeds {args.seeds} "
        f"--episodes {args.episodes} --change {args.change}`: AMARL with the shield, "
        "Independent-Q, noise on; the change from episode "
        f"{args.change}. Machine: {platform.machine()}, {mp.cpu_count()} cores, shared with "
        "other jobs (wall times are loaded-machine times).",
        "",
    ]
    for world, res in results.items():
        lines += [f"## Map {world}", "",
                  "| scenario | monitor | risk violations before | after | missions completed "
                  "after | stopped / failed after | team risk after (mean; max) | runs ended "
                  "no-safe-allocation | options change to alarm (median; per seed) | false "
                  "alarms | re-synthesis s (max) | monitor overhead (max) |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for key, rows in res["rows"].items():
            tag, monitor = key.split("|")
            vb = sum(r["violations_before"] for r in rows)
            nb = sum(r["episodes_before"] for r in rows)
            va = sum(r["violations_after"] for r in rows)
            na = sum(r["episodes_after"] for r in rows)
            planned = sum(r["episodes_planned_after"] for r in rows)
            done = sum(r["missions_after"] for r in rows)
            stopped = sum(r["stopped_after"] for r in rows)
            failed = sum(r["failed_after"] for r in rows)
            home = sum(r["outcome"] == "no-safe-allocation" for r in rows)
            delays = [r["options_change_to_alarm"] for r in rows]
            med = _median(delays)
            resyn = [s for r in rows for s in r["resynthesis_s"]]
            cpu = [s for r in rows for s in r["resynthesis_cpu_s"]]
            over = [r["monitor_overhead"] for r in rows if r["monitor_overhead"] is not None]
            on = monitor == "on"
            risks = [x for r in rows for x in r.get("team_risk_after", [])]
            risk_after = f"{statistics.fmean(risks):.3f}; {max(risks):.3f}" if risks else "-"
            lines.append(
                f"| {tag} | {monitor} | {vb} / {nb} | {va} / {na} | {done} / {planned} | "
                f"{stopped} / {failed} | {risk_after} | {home} / {len(rows)} | "
                + ("re-planned at the change" if on and all(r.get("replanned") for r in rows)
                   else f"{med if med is not None else '-'} ({', '.join(str(d) for d in delays)})"
                   if on and tag != "none" else "-")
                + f" | {sum(r['false_alarms'] for r in rows) if on else '-'} | "
                + (f"{max(resyn):.2f} wall, {max(cpu):.2f} CPU (n={len(resyn)})" if resyn else "-")
                + f" | {f'{max(over):.2%}' if over else '-'} |"
            )
        lines += ["", "| scenario | monitor | robot-episodes under the battery minimum after "
                  "(least left, %) | re-syntheses per run (per seed) |", "|---|---|---|---|"]
        for key, rows in res["rows"].items():
            tag, monitor = key.split("|")
            low = sum(r.get("battery_violations_after", 0) for r in rows)
            n = sum(r.get("robot_episodes_after", 0) for r in rows)
            least = [r["least_battery_after"] for r in rows
                     if r.get("least_battery_after") is not None]
            counts = [r.get("resyntheses", 0) for r in rows]
            lines.append(f"| {tag} | {monitor} | {low} / {n} "
                         f"({f'{min(least):.1f}' if least else '-'}) | "
                         + (f"{', '.join(map(str, counts))}" if monitor == "on" else "-") + " |")
        for key, rows in res["rows"].items():
            seen = [r["replanning"] for r in rows if r.get("replanning") and "reason" in r["replanning"]]
            if seen:
                first = seen[0]
                verdict = (first["infeasible"] if first["outcome"] == "no-safe-allocation"
                           else f"re-synthesised: verified {first['verified']}")
                legs = first["legs_changed"]
                shown = "; ".join(legs[:6]) + (f"; and {len(legs) - 6} more (allocations.jsonl)"
                                               if len(legs) > 6 else "")
                timing = (f" Time before the episode: {first['seconds']:.1f} s, of it "
                          f"{first['recalibration_s']:.1f} s the re-calibration's physics."
                          if first.get("recalibration_s") is not None else "")
                distinct = len({json.dumps({k: v for k, v in x.items()
                                            if k not in ("seconds", "recalibration_s")})
                                for x in seen})
                lines += ["", f"{key.split('|')[0]}, monitor on (seed 0; the {len(seen)} runs "
                          f"re-planned alike: {distinct} distinct): {first['reason']}; {shown}. "
                          f"Storm: {verdict}.{timing}"]
        for key, rows in res["rows"].items():
            firsts = [(r["seed"], r["first_resynthesis"]) for r in rows
                      if r.get("first_resynthesis")]
            if not firsts or key.startswith("door-blocked"):
                continue
            lines += ["", f"{key.split('|')[0]}, monitor on, first re-synthesis per seed:"]
            for seed, f in firsts:
                verdict = (f"verified team risk {f['verified_team_risk']:.4f}"
                           if f["verified_team_risk"] is not None else f["outcome"])
                robots = f" (alarms of {', '.join(f['robots'])})" if f.get("robots") else ""
                lines.append(f"- seed {seed}, after episode {f['episode']}{robots}: {verdict}"
                             + (f"; {f['located']}" if f["located"] else ""))
        if res.get("figure"):
            lines += ["", f"![Map {world}: team risk per episode]({res['figure']})"]
        t = res.get("resynthesis_timing")
        if t:
            lines += ["", f"Re-synthesis of Map {world}'s table after a risk alarm on "
                      f"{', '.join(t['legs'])} (x1.5): {', '.join(f'{s:.2f}' for s in t['seconds'])}"
                      f" s wall, {', '.join(f'{s:.2f}' for s in t['cpu_seconds'])} s CPU (3 runs; "
                      f"feasible: {t['feasible']})."]
            d = t.get("door")
            if d:
                lines += ["", f"A shut door ({d['door']}, {d['legs']} legs), its steps timed "
                          f"apart: re-planning {d['replan_s']:.2f} s (paths cached), "
                          f"re-calibration {d['recalibration_s']:.1f} s (physics, 8 + 8 drives "
                          f"per leg), Storm {d['synthesis_s']:.2f} s (feasible: {d['feasible']})."]
        lines.append("")
    lines += [
        "Columns: violations are episodes whose measured team risk is over the map's bound, "
        "before and after the change (k / episodes run). Missions completed after: successful "
        "episodes from the change on, over the episodes the runs were to have (a run that "
        "stops as no-safe-allocation runs no more). Options change to alarm: the team's "
        "options from the first option of the change's episode to the first alarm after it "
        "(a shut door needs none: the re-planning is the system's own, and with the monitor on "
        "the changed legs are re-calibrated and Storm re-run before the change's episode). "
        "False alarms: alarms before the change, or in a run without one (`none`).",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", default="C")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--change", type=int, default=15)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--runs", default="runs/runtime_assurance")
    ap.add_argument("--no-run", action="store_true")
    ap.add_argument("--stage", default=None,
                    help="copy what the report reads into DIR/map_<x> (to commit)")
    ap.add_argument("--scenarios", default="",
                    help="comma-separated kinds to run (none, source-x2, source-x1.5, leak, "
                    "battery, robot-lost, door-blocked, source-moved, floor, wheel-wear, "
                    "motor-loss, drift); default all")
    ap.add_argument("--results", default=str(RESULTS), help="folder for the .md and .json")
    ap.add_argument("--time-resynthesis", action="store_true")
    ap.add_argument("--timing-from", default=None,
                    help="a runtime_assurance.json whose re-synthesis timings to keep (measured "
                    "on a quiet machine) instead of timing again")
    args = ap.parse_args(argv)
    from amarl_sim import assets
    from amarl_sim.world import load_world

    results = {}
    for world in [m.strip().upper() for m in args.maps.split(",") if m.strip()]:
        folder = Path(args.runs) / f"map_{world.lower()}"
        alloc = _synth(world, MAPS[world]["fleet"], folder,
                       MAPS[world].get("encoding", "allocation"), MAPS[world].get("settings"))
        jobs = _jobs(args, world, alloc, folder)
        if not args.no_run:
            t0 = time.perf_counter()
            with mp.get_context("spawn").Pool(args.workers) as pool:
                for done in pool.imap_unordered(_one, jobs):
                    print(f"{time.perf_counter() - t0:7.0f} s  {done}", flush=True)
        bound = load_world(assets.world_path(world), check_reachability=False).mission.max_risk
        rows: dict[str, list] = {}
        for job in jobs:
            done = Path(job["out"])
            if not finished(done):
                continue  # not run, or not finished
            tag, monitor = job["key"]
            rows.setdefault(f"{tag}|{'on' if monitor else 'off'}", []).append(
                _read(job, args.change, bound)
            )
        if args.stage:
            written = stage(folder, Path(args.stage) / folder.name)
            print(f"staged {len(written)} files in {Path(args.stage) / folder.name}")
        results_dir = Path(args.results)
        results_dir.mkdir(parents=True, exist_ok=True)
        png = figure(world, jobs, bound, args.change,
                     results_dir / f"runtime_assurance_{world.lower()}.png")
        results[world] = {"rows": rows, "figure": png.name}
        if args.time_resynthesis:
            results[world]["resynthesis_timing"] = time_resynthesis(alloc, world)
        elif args.timing_from:
            kept = json.loads(Path(args.timing_from).read_text()).get(world, {})
            if "resynthesis_timing" in kept:
                results[world]["resynthesis_timing"] = kept["resynthesis_timing"]
    results_dir = Path(args.results)
    (results_dir / "runtime_assurance.json").write_text(json.dumps(results, indent=1) + "\n")
    text = report(results, args)
    (results_dir / "runtime_assurance.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

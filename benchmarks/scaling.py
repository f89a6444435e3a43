"""How each stage grows with the plant: planning, team calibration, synthesis and simulation.

Generated plants (``amarl_sim.world_generator``) of R robots and K points, each planned and
calibrated cold in a cache folder of its own (``--work``), every stage in a fresh process:

- **plan**: ``load_plant`` (every pair of places, per robot footprint);
- **calibrate**: the team calibration (``derive_abstraction``, ``--workers`` processes);
- **synth**: the compositional synthesis on that table (Storm in its child process);
- **sim**: ``--missions`` random missions of the whole fleet (3 random points per robot, then
  home, all starting together: ``benchmarks/traffic.py``'s missions), wall time per simulated
  robot-second.

Per stage: wall time, CPU time (the process and its children) and peak memory (the largest
resident set of the process or of any child it waited for). Then each stage's growth is fitted
as ``time = c R^a K^b`` (least squares in logs over every size measured), and drawn. The fits
and the figure use CPU time: on a shared machine a stage's wall time is mostly other jobs'
(a 2 x 4 plant's planning: 71 s wall, 3.6 s CPU, beside four other long jobs on 2 cores).

    python benchmarks/scaling.py                               # the default sizes
    python benchmarks/scaling.py --sizes 2x4,2x8,3x8 --stages plan,sim
    python benchmarks/scaling.py --results-only                # refit and redraw
    python benchmarks/scaling.py --calibration targeted        # the targeted team calibration
    python benchmarks/scaling.py --calibration targeted --near-legs 3   # Map E's near mode

The generated worlds plan with the visibility roadmap (``--planner visibility``, the default;
``--planner ompl`` writes no ``planner:``, OMPL leg by leg). A size finished is kept in the
results' JSON as it finishes, with the planner, calibration mode and near legs it was
measured with and its world file's hash; the same command goes on with the sizes left, and a
size measured on another world file or with another planner, mode or near legs is measured
again (``--fresh`` measures them all again; a size measured otherwise and not asked for now is
left out). Results: ``benchmarks/results/scaling.md``, ``.json`` and ``scaling.png``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for _p in (ROOT, ROOT / "benchmarks"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

from _common import cpu_model, git_commit  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
STAGES = ("plan", "calibrate", "synth", "sim")
DEFAULT_SIZES = "2x4,2x8,3x8,3x12,4x12,4x16,6x16,6x24,8x32"
#: Map E's proportions: 14 rooms for 24 points, two corridors from 16 points on.
ROOMS_PER_POINT = 14 / 24
#: What a size's row was measured with where it does not say (rows before these fields).
BEFORE = {"planner": "ompl", "calibration": "full", "near_legs": 0, "visits_per_point": 2}


def plant_settings(robots: int, points: int, seed: int = 0, planner: str | None = "visibility",
                   visits_per_point: int = 2):
    """The generated world and the fleet of a size: Map E's proportions of rooms, sources and
    doors, its limits (risk 0.75, battery 10 %) and its two inspections of each point (with the
    paper's three, four points a robot are more than a battery covers: the synthesis finds no
    allocation, and the targeted calibration, with no candidate to aim at, drives every
    entry: 1,619 CPU s at 4 x 16, against 439 at 4 x 12), one Scutum in three robots; ``planner`` the
    file's ``planner:`` (the visibility roadmap by default: seconds at any size, where OMPL
    plans leg by leg; ``None`` writes none, OMPL)."""
    from amarl_sim.world_generator import GeneratorSettings

    rooms = max(2, math.ceil(points * ROOMS_PER_POINT))
    sources = max(1, points // 5)
    gen = GeneratorSettings(
        seed=seed, rooms=rooms, points=points, sources=sources, hot_sources=max(1, sources // 2),
        corridors=1 if points <= 12 else 2, internal_doors=rooms // 4, max_risk=0.75,
        min_battery_pct=10.0, visits_per_point=visits_per_point,
        name=f"scale_{robots}x{points}" + ("" if visits_per_point == 2 else f"_v{visits_per_point}"),
        planner=planner,
    )
    scutums = robots // 3
    fleet = ",".join(["runner"] * (robots - scutums) + ["scutum"] * scutums)
    return gen, fleet


# ------------------------------------------------------------------------------ one stage


def _peak_mb() -> float:
    """The largest resident set of this process or of a child it waited for (MB)."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return round(max(own, kids) / 1024, 1)  # ru_maxrss is in KiB on Linux


def _cpu_s() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def run_stage(stage: str, world_file: str, fleet: str, workers: int, missions: int,
              calibration: str = "full", near_legs: int = 0) -> dict:
    """One stage on one plant, in this (fresh) process; its figures. ``calibration``: the
    team calibration's mode (``full`` or ``targeted``, ``TeamCalibrationSettings.mode``);
    ``near_legs``: with ``targeted``, the first pass's nearest places (0: every leg)."""
    from amarl_sim.plant import load_plant

    t0, c0 = time.perf_counter(), _cpu_s()
    out: dict = {}
    plant = load_plant(world_file, fleet, progress=False)
    if stage == "plan":
        out["legs"] = sum(len(p.paths) for p in plant.option_paths.values())
    elif stage in ("calibrate", "synth"):
        from amarl_sim.abstraction.derive import TeamCalibrationSettings, derive_abstraction
        from amarl_sim.synthesis.targeted import allocation_chooser

        settings = (TeamCalibrationSettings() if calibration == "full" else  # today's key
                    TeamCalibrationSettings(mode=calibration, target_encoding="compositional",
                                            near_legs=near_legs))
        table, _ = derive_abstraction(plant, settings, workers=workers,
                                      chooser=allocation_chooser)
        if stage == "calibrate":
            out["entries"] = len(table.legs) + len(table.dwell)
        else:
            from amarl_sim.synthesis.stage_limits import synthesise_isolated

            t0, c0 = time.perf_counter(), _cpu_s()  # the table came from the cache
            result = synthesise_isolated(table, encoding="compositional", select="min-risk")
            out["feasible"] = result.allocation is not None
            if result.allocation is not None:
                out["team_risk"] = round(float(result.allocation.team_risk), 5)
    elif stage == "sim":
        from traffic import random_routes

        from amarl_sim.sim.mission import run_routes

        t0, c0 = time.perf_counter(), _cpu_s()  # the plant came from the cache
        sim_s = ok = 0
        failed = []  # each failed mission named: its seed, and each failed robot's reason
        for k in range(missions):
            routes = random_routes(list(plant.world.patrol_points), list(plant.fleet.robot_ids),
                                   3, k)
            rep = run_routes(plant.world, plant.fleet, plant.option_paths, routes, seed=k)
            sim_s += rep["sim_time_s"]
            ok += bool(rep["success"])
            if not rep["success"]:
                failed.append({"seed": k, "robots": {
                    rid: f"{d.get('failure')} (route {', '.join(routes.get(rid, []))})"
                    for rid, d in rep["robots"].items() if not d.get("success")}})
        out["failed"] = failed
        robots = len(plant.fleet.robot_ids)
        wall, cpu = time.perf_counter() - t0, _cpu_s() - c0
        out.update(missions=missions, succeeded=ok, sim_s=round(sim_s, 1),
                   wall_us_per_robot_s=round(1e6 * wall / (sim_s * robots), 1),
                   cpu_us_per_robot_s=round(1e6 * cpu / (sim_s * robots), 1))
    else:
        raise ValueError(f"unknown stage {stage!r}: use one of {', '.join(STAGES)}")
    out.update(wall_s=round(time.perf_counter() - t0, 2), cpu_s=round(_cpu_s() - c0, 2),
               peak_mb=_peak_mb())
    return out


def _child(stage: str, world_file: Path, fleet: str, cache: Path, workers: int,
           missions: int, calibration: str = "full", near_legs: int = 0) -> dict:
    env = dict(os.environ, AMARL_CACHE_DIR=str(cache))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", stage, str(world_file),
           fleet, str(workers), str(missions), calibration, str(near_legs)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-5:]
        return {"error": f"exit {proc.returncode}: " + " | ".join(tail)}
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ------------------------------------------------------------------------------ fits


def fit(rows: list[dict], stage: str, field: str = "wall_s") -> dict | None:
    """``field = c R^a K^b`` by least squares in logs over the sizes measured (at least three,
    with more than one robot count and point count); ``None`` when too few."""
    import numpy as np

    pts = [(r["robots"], r["points"], r[stage][field]) for r in rows
           if isinstance(r.get(stage), dict) and (r[stage].get(field) or 0) > 0]
    if len(pts) < 3 or len({p[0] for p in pts}) < 2 or len({p[1] for p in pts}) < 2:
        return None
    a = np.array([[1.0, math.log(p[0]), math.log(p[1])] for p in pts])
    y = np.array([math.log(p[2]) for p in pts])
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    resid = y - a @ coef
    return {"c": round(math.exp(coef[0]), 6), "robots_exponent": round(float(coef[1]), 2),
            "points_exponent": round(float(coef[2]), 2), "n": len(pts),
            "rms_log_residual": round(float(np.sqrt(np.mean(resid ** 2))), 3)}


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, grid = plt.subplots(2, 4, figsize=(16, 7.5), sharex=True)
    for row_axes, what in zip(grid, ("time", "memory"), strict=True):
        for ax, stage in zip(row_axes, STAGES, strict=True):
            if what == "memory":
                field, label = "peak_mb", "peak memory, MB"
            elif stage == "sim":
                field, label = "cpu_us_per_robot_s", "CPU us per simulated robot-second"
            else:
                field, label = "cpu_s", "CPU s"
            for robots in sorted({r["robots"] for r in rows}):
                pts = sorted((r["points"], r[stage][field]) for r in rows
                             if r["robots"] == robots and isinstance(r.get(stage), dict)
                             and r[stage].get(field))
                if pts:
                    ax.plot(*zip(*pts, strict=True), "o-", label=f"{robots} robots")
            ax.set_xscale("log")
            ax.set_yscale("log")
            if what == "memory":
                ax.set_xlabel("patrol points")
            ax.set_ylabel(label)
            ax.set_title(f"{stage}: {'CPU time' if what == 'time' else 'peak memory'}")
            ax.grid(True, which="both", alpha=0.3)
    axes = grid[0]
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _calibration_words(res: dict) -> str:
    mode = res.get("calibration", "full")
    if mode == "targeted" and res.get("near_legs"):
        return f"targeted, near mode ({res['near_legs']} nearest places)"
    return mode


def _inspections(n: int) -> str:
    return f"{n} inspection" + ("" if n == 1 else "s")


def render(res: dict, figure: str = "scaling.png") -> str:
    lines = [
        "# How each stage grows: generated plants of R robots and K points",
        "",
        f"`python benchmarks/scaling.py {res['argv']}` at commit {res['commit']} on "
        f"{res['machine']}; paths by the {res.get('planner', 'ompl')} planner; team "
        f"calibration {_calibration_words(res)} on {res['workers']} worker(s); simulation: "
        f"{res['missions']} random missions per plant (3 points per robot); "
        f"{_inspections(res.get('visits_per_point', 2))} of each point. Each stage cold, in a "
        "fresh process (peak memory: the largest resident set of it or of a child).",
        "",
        "| robots x points | legs planned | plan: wall s (CPU s, peak MB) | calibrate: wall s "
        "(CPU s, peak MB) | synth: wall s (CPU s, peak MB), feasible | sim: CPU us per "
        "robot-second (wall; missions ok) |",
        "|---|---|---|---|---|---|",
    ]

    def cell(d: dict | None, extra: str = "") -> str:
        if not isinstance(d, dict):
            return "-"
        if "error" in d:
            return f"failed ({d['error'][:80]})"
        return f"{d['wall_s']} ({d['cpu_s']}, {d['peak_mb']}){extra}"

    for r in res["rows"]:
        plan, syn, sim = r.get("plan"), r.get("synth"), r.get("sim")
        legs = plan.get("legs", "-") if isinstance(plan, dict) else "-"
        syn_cell = "-" if not isinstance(syn, dict) else (
            f"failed ({syn['error'][:80]})" if "error" in syn else
            f"{cell(syn)}, {'yes' if syn.get('feasible') else 'no'}")
        sim_cell = "-" if not isinstance(sim, dict) else (
            f"failed ({sim['error'][:80]})" if "error" in sim else
            f"{sim.get('cpu_us_per_robot_s', '-')} ({sim['wall_us_per_robot_s']}; "
            f"{sim['succeeded']}/{sim['missions']})")
        lines.append(f"| {r['robots']} x {r['points']} | {legs} | {cell(plan)} | "
                     f"{cell(r.get('calibrate'))} | {syn_cell} | {sim_cell} |")
    lines += ["", "## Growth (CPU time = c R^a K^b, least squares in logs)", "",
              "| stage | a (robots) | b (points) | sizes | rms log residual |", "|---|---|---|---|---|"]
    for stage, f in res["fits"].items():
        if f is None:
            lines.append(f"| {stage} | - | - | too few sizes | - |")
        else:
            lines.append(f"| {stage} | {f['robots_exponent']} | {f['points_exponent']} | {f['n']} | "
                         f"{f['rms_log_residual']} |")
    sims = {r["robots"]: r["sim"]["cpu_us_per_robot_s"] for r in res["rows"]
            if isinstance(r.get("sim"), dict) and "cpu_us_per_robot_s" in r["sim"]}
    if len(sims) >= 2:
        lo, hi = min(sims), max(sims)
        lines += ["", f"A simulated robot-second at {hi} robots costs {sims[hi] / sims[lo]:.2f} "
                  "times the CPU "
                  f"it costs at {lo} (the largest plant of each; target at 8 robots "
                  "against 2: at most 1.2)."]
    named = [(r, f) for r in res["rows"] if isinstance(r.get("sim"), dict)
             for f in r["sim"].get("failed", ())]
    if named:
        lines += ["", "Failed simulation missions:", ""]
        lines += [f"- {r['robots']} x {r['points']}, seed {f['seed']}: "
                  + "; ".join(f"{rid} {why}" for rid, why in sorted(f["robots"].items()))
                  for r, f in named]
    lines += ["", f"![stage times]({figure})", ""]
    return "\n".join(lines)


# ------------------------------------------------------------------------------ main


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--child"]:
        stage, world_file, fleet, workers, missions, calibration, near = argv[1:8]
        print(json.dumps(run_stage(stage, world_file, fleet, int(workers), int(missions),
                                   calibration, int(near))))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default=DEFAULT_SIZES, help="RxK, separated by commas")
    ap.add_argument("--stages", default=",".join(STAGES))
    ap.add_argument("--workers", type=int, default=2, help="team calibration processes")
    ap.add_argument("--missions", type=int, default=10, help="random missions per plant (sim)")
    ap.add_argument("--work", default=str(ROOT / "runs" / "scaling"),
                    help="world files and their caches")
    ap.add_argument("--out", default=str(RESULTS / "scaling"), help="output stem")
    ap.add_argument("--planner", default="visibility",
                    help="the generated worlds' planner: (visibility, or ompl for none written)")
    ap.add_argument("--calibration", default="full", choices=("full", "targeted"),
                    help="the team calibration's mode")
    ap.add_argument("--near-legs", type=int, default=0,
                    help="with --calibration targeted: the first pass drives only the legs "
                         "between each place and its N nearest places (0: every leg)")
    ap.add_argument("--visits-per-point", type=int, default=2,
                    help="inspections of each point (Map E's 2; a world of another count is "
                         "another world: its rows are measured again)")
    ap.add_argument("--fresh", action="store_true", help="measure every size again")
    ap.add_argument("--results-only", action="store_true", help="refit and redraw")
    args = ap.parse_args(argv)
    stages = [s.strip() for s in args.stages.split(",") if s.strip()]
    bad = sorted(set(stages) - set(STAGES))
    if bad:
        ap.error(f"--stages: {', '.join(bad)} not among {', '.join(STAGES)}")
    sizes = []
    for item in args.sizes.split(","):
        try:
            r, k = (int(x) for x in item.lower().split("x"))
        except ValueError:
            ap.error(f"--sizes: {item!r} is not RxK (robots x points, e.g. 6x24)")
        sizes.append((r, k))
    out, work = Path(args.out), Path(args.work)
    res_file = out.with_suffix(".json")
    res = json.loads(res_file.read_text()) if res_file.is_file() and not args.fresh else {}
    rows = {(r["robots"], r["points"]): r for r in res.get("rows", [])}
    how = {"planner": args.planner, "calibration": args.calibration, "near_legs": args.near_legs,
           "visits_per_point": args.visits_per_point}
    if not args.results_only:
        from amarl_sim.world_generator import write_world

        for robots, points in sizes:
            row = rows.setdefault((robots, points), {"robots": robots, "points": points})
            planner = None if args.planner == "ompl" else args.planner
            gen, fleet = plant_settings(robots, points, planner=planner,
                                        visits_per_point=args.visits_per_point)
            world_file = write_world(work / f"{gen.name}.yaml", gen)
            cache = work / f"cache_{gen.name}"
            row["fleet"] = fleet
            world = hashlib.sha256(world_file.read_bytes()).hexdigest()[:12]
            if {k: row.get(k, BEFORE.get(k)) for k in how} != how or row.get("world") != world:
                for stage in STAGES:  # measured on another world, planner or calibration
                    row.pop(stage, None)
            row.update(how, world=world)
            for stage in stages:
                if isinstance(row.get(stage), dict) and "error" not in row[stage]:
                    continue  # measured before
                print(f"{robots} x {points}: {stage} ...", flush=True)
                row[stage] = _child(stage, world_file, fleet, cache, args.workers, args.missions,
                                    args.calibration, args.near_legs)
                print(f"  {row[stage]}", flush=True)
                res.update(rows=sorted(rows.values(), key=lambda r: (r["robots"], r["points"])))
                out.parent.mkdir(parents=True, exist_ok=True)
                res_file.write_text(json.dumps(res, indent=1) + "\n")
    if not args.results_only:  # a size measured otherwise before, and not now, is left out
        rows = {k: r for k, r in rows.items()
                if {h: r.get(h, BEFORE.get(h)) for h in how} == how}
    res["rows"] = sorted(rows.values(), key=lambda r: (r["robots"], r["points"]))
    if not args.results_only or "argv" not in res:  # a refit keeps what measured the sizes
        res.update(argv=" ".join(argv), commit=git_commit(ROOT),
                   machine=f"{cpu_model()}, {os.cpu_count()} cores", workers=args.workers,
                   missions=args.missions, planner=args.planner,
                   calibration=args.calibration, near_legs=args.near_legs,
                   visits_per_point=args.visits_per_point)
    res["fits"] = {s: fit(res["rows"], s, "cpu_us_per_robot_s" if s == "sim" else "cpu_s")
                   for s in STAGES}
    out.parent.mkdir(parents=True, exist_ok=True)
    res_file.write_text(json.dumps(res, indent=1) + "\n")
    plot(res["rows"], out.parent / f"{out.name}.png")
    out.with_suffix(".md").write_text(render(res, f"{out.name}.png"))
    print(out.with_suffix(".md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())

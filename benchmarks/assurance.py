"""The guarantee measured in the plant: AMARL and AMARL-shield episodes against the claim.

For each map it runs (or resumes) the ``amarl reproduce`` grid of the assured methods in the
noisy plant, then reads every run's records and reports, per map and method:

* episodes whose team risk is over the map's bound, and robot-episodes that end under the
  battery minimum, each as k / n with a one-sided 95 % Clopper-Pearson upper bound, against
  the claim's per-episode probability (``allocation.json``, ``claim``);
* the outcomes (success, failure, stopped by the shield) and the success rate of the last 50
  episodes (mean over seeds with a Student-t 95 % interval, and pooled with Clopper-Pearson);
* measured against verified: each robot's battery left and risk, and the team's risk (mean
  over seeds, t interval), beside the allocation's verified route on the table's means and on
  its bounds;
* calibration: the share of measured option costs (travel and inspection, energy and risk) at
  or under the table's per-option bounds, and the share of robot-episodes whose options cost
  no more in all than their table values (the mission bound Storm verifies); figures of both.

    python benchmarks/assurance.py [--maps C,A,B] [--seeds 5] [--episodes 200] [--workers 2]
        [--learners paper|iql,...] [--runs runs] [--no-run] [--stage DIR] [--out STEM]

The runs land in ``<runs>/map_<x>`` (``amarl reproduce``'s folder, so its RL runs, if any, sit
beside them); ``--no-run`` only reads what is there. Writes ``benchmarks/results/assurance.md``,
``assurance.json`` and ``assurance/<map>_*.png`` (``--out`` names another stem).

A map beyond the paper's (Map E) runs the grid of its settings file,
``experiments/map_<x>.yaml`` (its fleet, encoding and learners; ``--seeds``, ``--episodes``
and ``--learners`` replace the file's). ``--stage DIR`` copies what the report reads (each
run's episodes and options gzipped, its allocation, settings and shield; the grid's allocation
and table) into ``DIR/map_<x>``, to be committed: ``--runs DIR --no-run`` makes the same
report again from there. Map E's claim:

    python benchmarks/assurance.py --maps E --seeds 3 --episodes 200 \
        --runs runs/assurance --stage benchmarks/results/assurance_e --out benchmarks/results/assurance_e
    python benchmarks/assurance.py --maps E --runs benchmarks/results/assurance_e --no-run \
        --out benchmarks/results/assurance_e                          # from the committed records
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import platform
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from amarl_sim.abstraction.confidence import (  # noqa: E402
    clopper_pearson,
    clopper_pearson_upper,
    t_interval,
)
from amarl_sim.abstraction.table import DEPOT, AbstractionTable  # noqa: E402
from benchmarks._common import cpu_model, stage_file, staged_path, staged_text  # noqa: E402
from benchmarks.speed import code_state  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
METHODS = ("amarl", "amarl-shield")


def _float_rows(path: Path) -> list[dict]:
    return list(csv.DictReader(io.StringIO(staged_text(path), newline="")))


def _rate(k: int, n: int) -> dict:
    return {"k": k, "n": n, "rate": k / n if n else math.nan,
            "ucb95": clopper_pearson_upper(k, n, 0.95)}


def analyse_map(folder: Path, tail: int = 50) -> dict:
    """Everything the report says about one map's grid folder."""
    syn = folder / "synthesis"
    alloc = json.loads(staged_text(syn / "allocation.json"))
    abstraction = json.loads(staged_text(syn / "abstraction.json"))
    table = AbstractionTable.from_dict(abstraction)
    bound, minimum = alloc["max_risk"], alloc["min_battery_pct"]
    out: dict = {"claim": alloc.get("claim", {}), "allocation": {
        r["robot_id"]: {"points": r["points"], "battery_left_pct": r["battery_left_pct"],
                        "risk": r["completed_risk"]} for r in alloc["robots"]
    }, "requires_shield": alloc.get("requires_shield"), "basis": table.basis,
        "methods": {}}
    out["verified_on_means"] = _route_on_means(table, alloc)
    for method in METHODS:
        runs = sorted((folder / "runs").glob(f"*__{method}__*__seed*"))
        runs = [r for r in runs if staged_path(r / "episodes.csv")]
        if not runs:
            continue
        episodes: dict[tuple[str, int], dict] = {}
        robot_rows = []
        per_seed_success, per_seed_risk = [], []
        per_seed_battery: dict[str, list[float]] = defaultdict(list)
        per_seed_robot_risk: dict[str, list[float]] = defaultdict(list)
        for run in runs:
            rows = _float_rows(run / "episodes.csv")
            by_ep: dict[int, list[dict]] = defaultdict(list)
            for r in rows:
                by_ep[int(r["episode"])].append(r)
            last = sorted(by_ep)[-tail:]
            per_seed_success.append(
                statistics.fmean(int(by_ep[e][0]["mission_success"]) for e in last)
            )
            per_seed_risk.append(statistics.fmean(float(by_ep[e][0]["team_risk"]) for e in last))
            for rid in {r["robot"] for r in rows}:
                mine = [r for e in last for r in by_ep[e] if r["robot"] == rid]
                per_seed_battery[rid].append(statistics.fmean(float(r["battery_left_pct"]) for r in mine))
                per_seed_robot_risk[rid].append(statistics.fmean(float(r["risk"]) for r in mine))
            for e, rs in by_ep.items():
                episodes[(run.name, e)] = {
                    "team_risk": float(rs[0]["team_risk"]),
                    "outcome": rs[0].get("outcome") or ("success" if rs[0]["mission_success"] == "1" else "failure"),
                    "last": e in last,
                    "success": rs[0]["mission_success"] == "1",
                }
                robot_rows.extend(rs)
        n = len(episodes)
        over = sum(e["team_risk"] > bound for e in episodes.values())
        low = sum(float(r["battery_left_pct"]) < minimum for r in robot_rows)
        outcomes = defaultdict(int)
        for e in episodes.values():
            outcomes[e["outcome"]] += 1
        last_eps = [e for e in episodes.values() if e["last"]]
        k_last = sum(e["success"] for e in last_eps)
        lo, hi = clopper_pearson(k_last, len(last_eps), 0.95)
        mean, tlo, thi = t_interval(per_seed_success)
        out["methods"][method] = {
            "runs": len(runs),
            "episodes": n,
            "risk_over_bound": _rate(over, n),
            "highest_team_risk": max(e["team_risk"] for e in episodes.values()),
            "robot_episodes_under_minimum": _rate(low, len(robot_rows)),
            "lowest_battery_left_pct": min(float(r["battery_left_pct"]) for r in robot_rows),
            "outcomes": dict(outcomes),
            "success_last": {"tail": tail, "k": k_last, "n": len(last_eps),
                             "pooled": k_last / max(1, len(last_eps)), "cp95": [lo, hi],
                             "seed_mean": mean, "t95": [tlo, thi]},
            "team_risk_last": dict(zip(("mean", "lo", "hi"), t_interval(per_seed_risk), strict=True)),
            "robots_last": {
                rid: {"battery_left_pct": dict(zip(("mean", "lo", "hi"), t_interval(b), strict=True)),
                      "risk": dict(zip(("mean", "lo", "hi"), t_interval(per_seed_robot_risk[rid]), strict=True))}
                for rid, b in sorted(per_seed_battery.items())
            },
            "calibration": _calibration(table, runs, robot_rows),
        }
    return out


def _route_on_means(table: AbstractionTable, alloc: dict) -> dict:
    """The verified routes' energy and risk on the table's means (the bounds' centre)."""
    from amarl_sim.synthesis.bounds import route_charges

    means = AbstractionTable.from_dict({
        **table.to_dict(),
        "legs": [{**c, "energy_pct": c["energy_pct_mean"], "risk": c["risk_mean"]}
                 for c in table.to_dict()["legs"]],
        "dwell": [{**c, "energy_pct": c["energy_pct_mean"], "risk": c["risk_mean"]}
                  for c in table.to_dict()["dwell"]],
    })
    out = {}
    for r in alloc["robots"]:
        pts = [p for p in table.points if p in r["points"]]
        charges = route_charges(means, r["robot_type"], pts) or ()
        out[r["robot_id"]] = {
            "battery_left_pct": 100.0 - sum(c.energy_pct for c in charges),
            "risk": sum(c.risk for c in charges),
        }
    return out


def _calibration(table: AbstractionTable, runs: list[Path], robot_rows: list[dict]) -> dict:
    """Per-option shares at or under the per-option bounds; per robot-episode, the share whose
    options cost no more than their table values (the mission bound); the ratios, for plots."""
    from amarl_sim.abstraction.team import per_option

    shares = {k: [0, 0] for k in ("travel_energy", "travel_risk", "inspection_energy",
                                  "inspection_risk")}
    ratios = defaultdict(list)
    mission = {"energy": [0, 0], "risk": [0, 0]}
    mission_ratio = defaultdict(list)
    for run in runs:
        path = run / "options.csv"
        if not staged_path(path):
            continue
        sums: dict[tuple[str, str], list[float]] = defaultdict(lambda: [0.0, 0.0, 0.0, 0.0])
        for o in _float_rows(path):
            if o["success"] != "1" or o["origin"] == o["target"]:
                continue
            rtype, a, b = o["robot_type"], o["origin"], o["target"]
            leg = table.legs.get((rtype, a, b))
            if leg is None:
                continue
            te, tr = float(o["travel_energy_pct"]), float(o["travel_risk"])
            de, dr = float(o["energy_pct"]) - te, float(o["risk"]) - tr
            for key, measured, cost, q in (("travel_energy", te, leg, "energy_pct"),
                                           ("travel_risk", tr, leg, "risk")):
                bound = per_option(cost, q)
                shares[key][0] += measured <= bound + 1e-12
                shares[key][1] += 1
                if bound > 0:
                    ratios[key].append(measured / bound)
            value_e, value_r = leg.energy_pct, leg.risk
            if b != DEPOT:
                d = table.dwell[(rtype, b)]
                for key, measured, q in (("inspection_energy", de, "energy_pct"),
                                         ("inspection_risk", dr, "risk")):
                    bound = per_option(d, q)
                    shares[key][0] += measured <= bound + 1e-12
                    shares[key][1] += 1
                    if bound > 0:
                        ratios[key].append(measured / bound)
                value_e, value_r = value_e + d.energy_pct, value_r + d.risk
            s = sums[(o["episode"], o["robot"])]
            s[0] += te + de
            s[1] += value_e
            s[2] += tr + dr
            s[3] += value_r
        for me, ve, mr, vr in sums.values():
            mission["energy"][0] += me <= ve + 1e-9
            mission["energy"][1] += 1
            mission["risk"][0] += mr <= vr + 1e-12
            mission["risk"][1] += 1
            if ve > 0:
                mission_ratio["energy"].append(me / ve)
            if vr > 0:
                mission_ratio["risk"].append(mr / vr)
    return {
        "per_option": {k: {"within": v[0], "n": v[1], "share": v[0] / v[1] if v[1] else None}
                       for k, v in shares.items()},
        "per_robot_episode": {k: {"within": v[0], "n": v[1], "share": v[0] / v[1] if v[1] else None}
                              for k, v in mission.items()},
        "_ratios": {k: v for k, v in ratios.items()},
        "_mission_ratios": dict(mission_ratio),
    }


def plot_calibration(name: str, res: dict, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for method, m in res["methods"].items():
        cal = m["calibration"]
        fig, axes = plt.subplots(1, 2, figsize=(11, 4))
        ax = axes[0]
        for key, colour in (("travel_energy", "tab:blue"), ("travel_risk", "tab:red"),
                            ("inspection_energy", "tab:cyan"), ("inspection_risk", "tab:orange")):
            vals = cal["_ratios"].get(key, [])
            if vals:
                share = cal["per_option"][key]["share"]
                ax.hist(vals, bins=60, range=(0.4, 1.3), histtype="step", color=colour,
                        label=f"{key.replace('_', ' ')}: {share:.1%} within")
        ax.axvline(1.0, color="black", lw=1)
        ax.set_xlabel("measured cost / the entry's per-option bound")
        ax.set_ylabel("options")
        ax.set_title(f"Map {name}, {method}: one option against its bound", fontsize=10)
        ax.legend(fontsize=8, loc="upper left")
        ax = axes[1]
        for key, colour in (("energy", "tab:blue"), ("risk", "tab:red")):
            vals = cal["_mission_ratios"].get(key, [])
            if vals:
                share = cal["per_robot_episode"][key]["share"]
                ax.hist(vals, bins=60, range=(0.5, 1.2), histtype="step", color=colour,
                        label=f"{key}: {share:.1%} within")
        ax.axvline(1.0, color="black", lw=1)
        ax.set_xlabel("a robot-episode's measured cost / the sum of its options' table values")
        ax.set_ylabel("robot-episodes")
        ax.set_title("the mission bound Storm verifies", fontsize=10)
        ax.legend(fontsize=8, loc="upper left")
        fig.tight_layout()
        path = out / f"{name.lower()}_{method}_calibration.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def _pct(x: float) -> str:
    return f"{100 * x:.2f} %"


def render(results: dict) -> str:
    meta = results["meta"]
    lines = [
        "# Assurance: the claim against the physics",
        "",
        f"`benchmarks/assurance.py` ({meta['command']}), commit {meta['code']['commit']}, "
        f"{meta['cpu']}, load average {meta['load'][0]:.2f} at the start; "
        f"{meta['wall_s'] / 60:.1f} minutes. Noisy plant, the maps' learners "
        f"({meta['learners']}), {_runs_said(results)}; learning "
        "included (every episode counts, exploration too).",
        "",
    ]
    for name, res in results["maps"].items():
        lines += [f"## Map {name}", "", f"Claim (`allocation.json`): {res['claim'].get('sentence', '-')}", ""]
        lines += [f"Table: {res['basis']}; the mask alone "
                  + ("does not keep every limit (the shield is required)." if res["requires_shield"]
                     else "keeps every limit."), ""]
        lines += [
            "| method | episodes | team risk over the bound (k / n, 95 % CP upper) | highest team risk | "
            "robot-episodes under the battery minimum | lowest battery % | outcomes | "
            "success, last 50 (pooled, 95 % CP) |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for method, m in res["methods"].items():
            r, b, s = m["risk_over_bound"], m["robot_episodes_under_minimum"], m["success_last"]
            outcomes = ", ".join(f"{k} {v}" for k, v in sorted(m["outcomes"].items()))
            lines.append(
                f"| {method} | {m['episodes']} | {r['k']} / {r['n']} (<= {_pct(r['ucb95'])}) | "
                f"{m['highest_team_risk']:.4f} | {b['k']} / {b['n']} (<= {_pct(b['ucb95'])}) | "
                f"{m['lowest_battery_left_pct']:.1f} | {outcomes} | "
                f"{s['k']} / {s['n']} = {s['pooled']:.2f} [{s['cp95'][0]:.2f}, {s['cp95'][1]:.2f}] |"
            )
        lines += ["", "Measured (last 50 episodes, mean over seeds, 95 % t interval) against "
                  "verified (the allocation's route on the table's means | on its bounds):", "",
                  "| method | robot | battery left % | verified, means | verified, table | risk | "
                  "verified, means | verified, table |",
                  "|---|---|---|---|---|---|---|---|"]
        for method, m in res["methods"].items():
            for rid, v in m["robots_last"].items():
                bl, rk = v["battery_left_pct"], v["risk"]
                on_means = res["verified_on_means"].get(rid, {})
                on_bounds = res["allocation"].get(rid, {})
                lines.append(
                    f"| {method} | {rid} | {bl['mean']:.1f} [{bl['lo']:.1f}, {bl['hi']:.1f}] | "
                    f"{on_means.get('battery_left_pct', math.nan):.1f} | "
                    f"{on_bounds.get('battery_left_pct', math.nan):.1f} | "
                    f"{rk['mean']:.4f} [{rk['lo']:.4f}, {rk['hi']:.4f}] | "
                    f"{on_means.get('risk', math.nan):.4f} | {on_bounds.get('risk', math.nan):.4f} |"
                )
        lines += ["", "Calibration (every option of every episode against the table):", "",
                  "| method | travel energy | travel risk | inspection energy | inspection risk | "
                  "robot-episodes within the mission bound: energy | risk |",
                  "|---|---|---|---|---|---|---|"]
        for method, m in res["methods"].items():
            po, pm = m["calibration"]["per_option"], m["calibration"]["per_robot_episode"]
            cells = [f"{_pct(po[k]['share'])} of {po[k]['n']}" if po[k]["share"] is not None else "-"
                     for k in ("travel_energy", "travel_risk", "inspection_energy", "inspection_risk")]
            cells += [f"{_pct(pm[k]['share'])} of {pm[k]['n']}" if pm[k]["share"] is not None else "-"
                      for k in ("energy", "risk")]
            lines.append(f"| {method} | " + " | ".join(cells) + " |")
        lines += [""] + [f"![{Path(p).stem}]({Path(p).parent.name}/{Path(p).name})"
                         for p in res.get("figures", [])] + [""]
    return "\n".join(lines) + "\n"


def _runs_said(results: dict) -> str:
    """How many runs of how many episodes each map's methods hold, as counted."""
    said = []
    for name, res in results["maps"].items():
        sizes = sorted({(m["runs"], m["episodes"] // max(1, m["runs"]))
                        for m in res["methods"].values()})
        said.append(f"Map {name}: " + " or ".join(f"{r} runs x {e} episodes" for r, e in sizes))
    return (", ".join(said) + " a method") if said else "no runs"


#: What ``--stage`` keeps of a run folder (each ``.csv`` gzipped) and of the grid's synthesis.
STAGED_RUN_FILES = ("episodes.csv", "options.csv", "allocation.json", "config.json", "shield.json")
STAGED_SYNTHESIS_FILES = ("allocation.json", "abstraction.json")


def stage(folder: Path, dest: Path, methods: tuple[str, ...] = METHODS,
          files: tuple[str, ...] = STAGED_RUN_FILES, synthesis: bool = True,
          only: set[str] | None = None) -> list[Path]:
    """Copy what :func:`analyse_map` reads of the grid ``folder`` into ``dest`` (the ``.csv``
    files and the table gzipped, byte for byte on unpacking): of every finished run of
    ``methods`` (of those named in ``only``, if given), its ``files``, and with ``synthesis``
    the grid's allocation and table. The written files."""
    written: list[Path] = []
    if dest.resolve() == folder.resolve():
        return written  # read from the staged copy itself

    def put(src: Path, to: Path) -> None:
        written.append(stage_file(src, to))

    for name in STAGED_SYNTHESIS_FILES if synthesis else ():
        put(folder / "synthesis" / name, dest / "synthesis" / name)
    for method in methods:
        for run in sorted((folder / "runs").glob(f"*__{method}__*__seed*")):
            if not (run / "episodes.csv").exists() or (only is not None and run.name not in only):
                continue
            for name in files:
                if (run / name).exists():
                    put(run / name, dest / "runs" / run.name / name)
    return written


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", default="C,A,B")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--learners", default="paper",
                    help="'paper' (each map's paper learners) or a comma-separated list")
    ap.add_argument("--runs", default="runs", help="where the grids are (runs/map_<x>)")
    ap.add_argument("--no-run", action="store_true", help="only read the runs that are there")
    ap.add_argument("--stage", help="copy what the report reads into DIR/map_<x> (to commit)")
    ap.add_argument("--out", default=str(RESULTS / "assurance"),
                    help="the results' stem: <out>.md, <out>.json and the figures in <out>/")
    args = ap.parse_args()
    from amarl_sim.experiments.paper_grid import PAPER_LEARNERS
    from amarl_sim.experiments.reproduce import ReproduceConfig, load_config
    from amarl_sim.experiments.reproduce import run as reproduce

    t0 = time.perf_counter()
    load = list(os.getloadavg())
    figures_dir = Path(args.out)
    figures_dir.mkdir(parents=True, exist_ok=True)
    results = {"maps": {}}
    learners_used = {}
    for name in args.maps.split(","):
        folder = Path(args.runs) / f"map_{name.lower()}"
        common = dict(seeds=args.seeds, episodes=args.episodes, workers=args.workers,
                      out=str(folder), methods=METHODS)
        if args.learners != "paper":
            common["learners"] = tuple(args.learners.split(","))
        if name in PAPER_LEARNERS:
            cfg = ReproduceConfig(world=name, **({"learners": PAPER_LEARNERS[name]} | common))
        else:  # beyond the paper: the grid of the map's settings file
            settings = ROOT / "experiments" / f"map_{name.lower()}.yaml"
            if not settings.exists():
                sys.exit(f"assurance.py: --maps {name}: not a paper map (C, A, B) and no "
                         f"settings file {settings.relative_to(ROOT)}: write one "
                         "(experiments/map_e.yaml is an example)")
            cfg = load_config(settings, **common)
        learners_used[name] = cfg.learners
        if not args.no_run:
            reproduce(cfg)
        if args.stage:
            stage(folder, Path(args.stage) / folder.name)
        res = analyse_map(folder)
        res["figures"] = [str(p) for p in plot_calibration(name, res, figures_dir)]
        results["maps"][name] = res
    results["meta"] = {
        "command": "python benchmarks/assurance.py " + " ".join(sys.argv[1:]),
        "code": code_state(), "cpu": cpu_model(), "machine": platform.machine(),
        "load": load, "wall_s": time.perf_counter() - t0,
        "learners": "; ".join(f"{k}: {', '.join(v)}" for k, v in learners_used.items()),
    }
    text = render(results)
    stem = Path(args.out).parent / Path(args.out).name
    stem.with_suffix(".md").write_text(text)
    for res in results["maps"].values():  # the raw ratios are for the figures only
        for m in res["methods"].values():
            for key in ("_ratios", "_mission_ratios"):
                m["calibration"].pop(key, None)
    stem.with_suffix(".json").write_text(json.dumps(results, indent=1, default=str) + "\n")
    print(text)


if __name__ == "__main__":
    main()

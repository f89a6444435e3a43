"""The team calibration's modes side by side: full (every leg and inspection to the full
samples), targeted (a first pass over all, then the chosen allocation's entries to the full
samples) and near (the targeted mode whose first pass drives only each place's legs to its
``--near-legs`` nearest places and the dock's; the others priced from the path model until an
allocation chosen uses them), cold, one map after the other in one sitting.

For each map: the option paths come from ``--paths-from`` (a cache folder whose ``paths`` and
``clearance`` are copied into a scratch cache, so that only the calibration is cold) or are
planned first; then each mode's calibration runs cold on ``--workers`` processes and
``amarl synth``'s library call reads its table and synthesises (Map E's by the compositional
method). CPU time counts this process and every child it waited for (the calibration's
workers, Storm's child processes): the targeted modes' syntheses during their calibration are
in their figure.

    python benchmarks/calibration_targeted.py [--maps C,B] [--modes full,targeted]
        [--runs B:full,B:near,E:near] [--near-legs 3] [--workers 2] [--paths-from DIR]
        [--out STEM]

Writes ``benchmarks/results/calibration_targeted.md`` and ``.json`` (``--out``). Target
(issue 31): Map E's cold team calibration within 4 times Map B's, both made in the run
(``--runs B:full,B:near,E:near``: Map E's full one is an hour of CPU) and an estimate for Map E from its entry counts.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks._common import cpu_model  # noqa: E402
from benchmarks.speed import code_state  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
FLEETS = {"C": "runner,runner", "A": "runner,runner", "B": "runner,runner,scutum",
          "E": "runner,runner,runner,runner,scutum,scutum"}
#: The synthesis each map's calibration chooses with and its allocation is made by (Map E's
#: six robots and 24 points need the compositional one: docs/scale.md).
ENCODINGS = {"E": "compositional"}
#: full: every entry to the full samples; targeted: a first pass over every entry, then the
#: chosen allocation's to the full samples; near: the targeted mode whose first pass drives
#: only each place's legs to its ``--near-legs`` nearest places and the dock's, the others
#: priced from the path model until an allocation chosen uses them.
MODES = ("full", "targeted", "near")


def cpu_s() -> float:
    """CPU seconds of this process and of the children it has waited for."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def tries(samples: dict) -> int:
    """Coverage samples kept (completed options and leg failures) over every entry."""
    legs = sum(len(e["e"]) + len(e["fail"]) for e in samples["legs"].values())
    return legs + sum(len(e["e"]) for e in samples["dwell"].values())


def measure(name: str, mode: str, workers: int, cache: Path, near_legs: int) -> dict:
    from amarl_sim.abstraction.derive import TeamCalibrationSettings, derive_abstraction
    from amarl_sim.experiments.synth import synthesise_plant
    from amarl_sim.plant import load_plant
    from amarl_sim.synthesis.targeted import allocation_chooser

    plant = load_plant(name, FLEETS[name], progress=False)
    encoding = ENCODINGS.get(name, "allocation")
    settings = (TeamCalibrationSettings() if mode == "full" else
                TeamCalibrationSettings(mode="targeted", target_encoding=encoding,
                                        near_legs=near_legs if mode == "near" else 0))
    load = os.getloadavg()[0]
    t0, c0 = time.perf_counter(), cpu_s()
    table, report = derive_abstraction(plant, settings, workers=workers, chooser=allocation_chooser)
    wall, cpu = time.perf_counter() - t0, cpu_s() - c0
    t0 = time.perf_counter()
    result = synthesise_plant(plant, None, calibration=settings, workers=workers,
                              encoding=encoding)
    synth_s = time.perf_counter() - t0
    (raw,) = [f for f in (cache / "abstraction").glob(f"{name}_*.json")
              if ".table_" not in f.name and ".partial" not in f.name
              and json.loads(f.read_text()).get("key") == table.provenance["cache_key"]]
    samples = json.loads(raw.read_text())
    prov = table.provenance
    alloc = result.allocation
    out = {
        "map": name, "fleet": FLEETS[name], "mode": mode, "load_at_start": load,
        "calibration_wall_s": wall, "calibration_cpu_s": cpu, "synth_cached_s": synth_s,
        "coverage_missions": prov["coverage_missions"], "holdout_missions": prov["holdout_missions"],
        "rounds": prov["rounds"], "simulated_s": prov["simulated_s"],
        "entries": len(table.legs) + len(table.dwell), "coverage_samples": tries(samples),
        "mission_factors": prov["mission_factors"],
        "holdout_option_shares": {k: v["share"] for k, v in
                                  report["holdout"]["option_entries_within_bound"].items()},
        "feasible": result.feasible,
        "allocation": ({r.robot_id: list(r.points) for r in alloc.robots} if alloc else None),
        "team_risk": alloc.completed_team_risk if alloc else None,
        "battery_left_pct": ({r.robot_id: r.battery_left_pct for r in alloc.robots if r.points}
                             if alloc else None),
        "mask_team_risk": alloc.mask_team_risk if alloc else None,
        "requires_shield": alloc.requires_shield if alloc else None,
        "claim": alloc.claim.get("sentence") if alloc else result.infeasibility.describe(),
    }
    if mode != "full":
        rec = prov["targeted"]
        out["targeted"] = {
            "iterations": len(rec["iterations"]),
            "allocations_chosen": [it["allocation"] and {r: a["points"] for r, a in
                                                         it["allocation"].items()}
                                   for it in rec["iterations"]],
            "rounds_per_iteration": [it["rounds"] for it in rec["iterations"]],
            "full_entries": len(rec["full"]["legs"]) + len(rec["full"]["dwell"]),
            "provisional_entries": len(rec["provisional"]["legs"])
            + len(rec["provisional"]["dwell"]),
            "near_legs": rec.get("near_legs", 0),
            "first_pass_legs": rec.get("first_pass_legs"),
            "never_driven": rec.get("never_driven", 0),
        }
    return out


def map_e_estimate(full_samples: int = 30, first: int = 10) -> dict:
    """Map E's samples in each mode, from its entry counts and its committed allocation
    (``benchmarks/results/map_e_allocation.json``): every entry ``first`` samples, the
    allocation's (and its mask's) ``full_samples``; against every entry ``full_samples``."""
    from amarl_sim.abstraction.team import allocation_entries

    alloc = json.loads((RESULTS / "map_e_allocation.json").read_text())
    legs, dwell = allocation_entries((r["robot_type"], r["points"]) for r in alloc["robots"])
    all_legs, all_dwell = 2 * 25 * 24, 2 * 24  # two types, 24 points and the dock
    full = full_samples * (all_legs + all_dwell)
    targeted = first * (all_legs + all_dwell) + (full_samples - first) * (len(legs) + len(dwell))
    return {"entries": all_legs + all_dwell, "allocation_entries": len(legs) + len(dwell),
            "allocation_legs": len(legs), "allocation_inspections": len(dwell),
            "full_samples": full, "targeted_samples": targeted, "ratio": targeted / full}


def render(res: dict) -> str:
    lines = [
        "# Team calibration: full and targeted",
        "",
        f"`{res['command']}`, commit {res['code']['commit']}, {res['cpu']}, "
        f"{res['workers']} worker processes, `nice -n {res.get('nice', 10)}`, on a machine "
        "shared with other long "
        "runs; the option paths copied into a scratch cache, each calibration cold. CPU s: "
        "this process and every child it waited for (workers, Storm).",
        "",
        "*entries*: the table's, of them those the chosen allocations and their masks can use "
        "(topped up to the full samples), and those left provisional (the rest reached the full "
        "samples in the other robots' traffic).",
        "",
        "| map | mode | CPU s | wall s | missions (coverage + held out) | rounds | coverage "
        "samples | simulated h | iterations | entries: table / allocation's / provisional "
        "| load at start |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for m in res["runs"]:
        t = m.get("targeted")
        counts = (f"{m['entries']} / {t['full_entries']} / {t['provisional_entries']}" if t
                  else f"{m['entries']} / all / 0")
        lines.append(
            f"| {m['map']} | {m['mode']} | {m['calibration_cpu_s']:.0f} | "
            f"{m['calibration_wall_s']:.0f} | {m['coverage_missions']} + {m['holdout_missions']} "
            f"| {m['rounds']} | {m['coverage_samples']:,} | {m['simulated_s'] / 3600:.1f} | "
            f"{t['iterations'] if t else '-'} | {counts} | {m['load_at_start']:.2f} |"
        )
    lines += ["", "| map | mode | allocation | team risk | battery left % | mission factors "
              "(energy; risk) | claim |", "|---|---|---|---|---|---|---|"]
    for m in res["runs"]:
        f = m["mission_factors"]
        energy = ", ".join(f"{t} {v:.3f}" for t, v in f["energy"].items())
        alloc = "; ".join(f"{r} {' '.join(p) or '-'}" for r, p in (m["allocation"] or {}).items())
        left = ", ".join(f"{v:.2f}" for v in (m["battery_left_pct"] or {}).values())
        risk = f"{m['team_risk']:.4f}" if m["team_risk"] is not None else "-"
        lines.append(f"| {m['map']} | {m['mode']} | {alloc} | {risk} | {left} | {energy}; "
                     f"{f['risk']:.3f} | {m['claim']} |")
    lines += ["", "| map | mode | CPU / the full mode's | same allocation | team risk, "
              "mode - full |", "|---|---|---|---|---|"]
    for c in res["compare"]:
        d = c["team_risk_difference"]
        same = "yes" if c["same_allocation"] else "no"
        diff = f"{d:+.4f}" if d is not None else "-"
        lines.append(f"| {c['map']} | {c.get('mode', 'targeted')} | {c['cpu_ratio']:.2f} | "
                     f"{same} | {diff} |")
    near = [m for m in res["runs"] if (m.get("targeted") or {}).get("near_legs")]
    for m in near:
        t = m["targeted"]
        lines += ["", f"Map {m['map']}, near mode ({t['near_legs']} nearest places): the first "
                  f"pass drove {t['first_pass_legs']} legs of the table's types; "
                  f"{t['never_driven']} legs were never driven (priced from the path model "
                  "while choosing, absent from the table)."]
    if res.get("against_map_b_full"):
        lines += ["", "Against Map B's full calibration in this run (issue 31: Map E's within 4 "
                  "times): " + ", ".join(f"{a['map']} {a['mode']} {a['ratio']:.2f}"
                                         for a in res["against_map_b_full"]) + "."]
    e = res["map_e_estimate"]
    lines += [
        "",
        f"Map E by its entry counts: {e['entries']:,} entries ({2 * 25 * 24:,} legs, 48 "
        f"inspections); its committed allocation and mask use {e['allocation_entries']} "
        f"({e['allocation_legs']} legs, {e['allocation_inspections']} inspections). Coverage "
        f"samples: {e['full_samples']:,} in full, {e['targeted_samples']:,} targeted "
        f"({e['ratio']:.0%}), if the first allocation chosen is the committed one.",
    ]
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", default="C,B")
    ap.add_argument("--modes", default="full,targeted",
                    help=f"which of {', '.join(MODES)} to run on each map, in order")
    ap.add_argument("--runs", default=None,
                    help="MAP:MODE pairs in order (B:full,B:near,E:near), instead of every "
                    "mode on every map")
    ap.add_argument("--near-legs", type=int, default=3,
                    help="the near mode's nearest places per place (near_legs)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=str(RESULTS / "calibration_targeted"))
    ap.add_argument("--paths-from", default=None,
                    help="a cache folder whose paths and clearance to copy (only the "
                    "calibration is then cold)")
    ap.add_argument("--render", action="store_true",
                    help="write the .md again from the .json, running nothing")
    args = ap.parse_args()
    stem = Path(args.out)
    if args.render:
        stem.with_suffix(".md").write_text(render(json.loads(stem.with_suffix(".json").read_text())))
        return
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if args.runs:
        pairs = [tuple(r.strip().upper().split(":", 1)) for r in args.runs.split(",") if r.strip()]
        if any(len(p) != 2 for p in pairs):
            ap.error(f"--runs: expected MAP:MODE pairs, got {args.runs!r}")
        pairs = [(m, mode.lower()) for m, mode in pairs]
    else:
        pairs = [(m.strip(), mode) for m in args.maps.split(",") for mode in modes]
    unknown = sorted({mode for _, mode in pairs} - set(MODES))
    if unknown:
        ap.error(f"--modes: {', '.join(unknown)} not among {', '.join(MODES)}")
    bad = sorted({m for m, _ in pairs} - set(FLEETS))
    if bad:
        ap.error(f"--maps: {', '.join(bad)} not among {', '.join(FLEETS)}")
    runs = []
    with tempfile.TemporaryDirectory(prefix="amarl_cal_targeted_") as tmp:
        for name, mode in pairs:
            cache = Path(tmp) / f"{name}_{mode}"
            if args.paths_from:
                for part in ("paths", "clearance"):
                    if (Path(args.paths_from) / part).is_dir():
                        shutil.copytree(Path(args.paths_from) / part, cache / part)
            os.environ["AMARL_CACHE_DIR"] = str(cache)
            runs.append(measure(name, mode, args.workers, cache, args.near_legs))
            print(json.dumps(runs[-1], indent=1), flush=True)
    compare = []
    for tgt in runs:
        full = next((r for r in runs if r["map"] == tgt["map"] and r["mode"] == "full"), None)
        if tgt["mode"] == "full" or full is None:
            continue
        compare.append({
            "map": tgt["map"], "mode": tgt["mode"],
            "cpu_ratio": tgt["calibration_cpu_s"] / full["calibration_cpu_s"],
            "same_allocation": tgt["allocation"] == full["allocation"],
            "team_risk_difference": (tgt["team_risk"] - full["team_risk"]
                                     if tgt["team_risk"] is not None
                                     and full["team_risk"] is not None else None),
            "same_claim": tgt["claim"] == full["claim"],
        })
    # Issue 31's target: each calibration's CPU against Map B's full one, made in this run.
    b_full = next((r for r in runs if r["map"] == "B" and r["mode"] == "full"), None)
    against_b = [{"map": r["map"], "mode": r["mode"],
                  "ratio": r["calibration_cpu_s"] / b_full["calibration_cpu_s"]}
                 for r in runs if b_full is not None and r is not b_full]
    res = {"command": "python benchmarks/calibration_targeted.py " + " ".join(sys.argv[1:]),
           "code": code_state(), "cpu": cpu_model(), "workers": args.workers,
           "nice": os.nice(0), "runs": runs,
           "compare": compare, "against_map_b_full": against_b,
           "map_e_estimate": map_e_estimate()}
    stem.with_suffix(".md").write_text(render(res))
    stem.with_suffix(".json").write_text(json.dumps(res, indent=1) + "\n")
    print(render(res))


if __name__ == "__main__":
    main()

"""Whether a generated plant of ``benchmarks/scaling.py`` has an allocation within its
batteries, by the path model alone, before any team calibration.

For each plant (a size, its inspections a point, its corridors and fleet): the path model's
figures of every leg and inspection (``derive.model_figures``), their medians (a leg's energy,
a round trip from the dock to one point and back with its inspections), and the compositional
synthesis on a table of those figures times ``--factors`` (each leg and inspection's energy
and risk scaled by it; the calibration's mission factors fixed at ``MISSION_FACTORS``, those of
the 8 x 32 plant's first pass). A table on which the synthesis finds no allocation says the
plant is at or past the batteries' reach at that margin; it is not a proof (the search has
limits: the result says where it stopped).

    python benchmarks/scaling_reach.py                      # 6 x 24 and 8 x 32 (docs/scale.md)
    python benchmarks/scaling_reach.py --plants 8x32:v2:c3,8x32:v2:c4,8x32:v2::runner+runner+runner+runner+runner+scutum+scutum+scutum --out benchmarks/results/scaling_reach_variants

Results: ``benchmarks/results/scaling_reach.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _common import cpu_model, git_commit  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
#: Plants as SIZE:vN[:cM][:FLEET]: robots x points, N inspections a point, M corridors
#: (default the generator's settings of scaling.py), FLEET robot types joined by '+'.
DEFAULT_PLANTS = "6x24:v2,8x32:v2,8x32:v1"
#: The calibration's mission factors on the tables (energy per type, risk): those the 8 x 32
#: plant's first pass measured with two inspections a point (its held-out missions).
MISSION_FACTORS = {"runner": 1.31, "scutum": 1.21, "risk": 1.13}
QUANTITIES = ("energy_pct", "risk", "duration_s")


def parse_plant(spec: str) -> dict:
    bits = spec.split(":")
    try:
        robots, points = (int(x) for x in bits[0].lower().split("x"))
        visits = int(bits[1].lstrip("v")) if len(bits) > 1 and bits[1] else 2
        corridors = int(bits[2].lstrip("c")) if len(bits) > 2 and bits[2] else None
    except ValueError:
        raise SystemExit(f"scaling_reach.py: --plants: {spec!r} is not SIZE:vN[:cM][:FLEET] "
                         "(e.g. 8x32:v2:c3)") from None
    fleet = bits[3].replace("+", ",") if len(bits) > 3 and bits[3] else None
    return {"spec": spec, "robots": robots, "points": points, "visits": visits,
            "corridors": corridors, "fleet": fleet}


def table_of_model(plant, model: dict, factor: float):
    """The abstraction table of the path model's figures times ``factor``."""
    from amarl_sim.abstraction.team import build_table

    def entry(pred: dict) -> dict:
        e = {q: {"n": 0, "mean": pred[q] * (factor if q != "duration_s" else 1.0), "std": 0.0,
                 "method": "priced"} for q in QUANTITIES}
        for q in QUANTITIES:
            e[q]["ucb"] = e[q]["mean"]
        e["success"] = {"n": 0, "failures": 0, "cut_short": 0, "p": 1.0, "lcb": 0.0,
                        "reasons": []}
        return e

    stats = {"legs": {}, "dwell": {}}
    for key, pred in model.items():
        stats["legs" if ">" in key else "dwell"][key] = entry(pred)

    def bound(rho: float) -> dict:
        return {"rho": rho, "bound": {"n": 0, "ucb": rho}, "n": 0}

    factors = {"energy": {t: bound(MISSION_FACTORS[t]) for t in ("runner", "scutum")},
               "risk": bound(MISSION_FACTORS["risk"]), "robot_missions_excluded": 0}
    table, _ = build_table(plant, stats, factors, 0.95, {})
    return table


def measure(spec: dict, factors: list[float], work: Path) -> dict:
    from scaling import plant_settings

    from amarl_sim.abstraction.derive import model_figures
    from amarl_sim.plant import load_plant
    from amarl_sim.synthesis.pipeline import synthesise
    from amarl_sim.world_generator import write_world

    gen, fleet = plant_settings(spec["robots"], spec["points"], visits_per_point=spec["visits"])
    if spec["corridors"] is not None:
        gen = dataclasses.replace(gen, corridors=spec["corridors"],
                                  name=f"{gen.name}_c{spec['corridors']}")
    fleet = spec["fleet"] or fleet
    world_file = write_world(work / f"{gen.name}.yaml", gen)
    plant = load_plant(str(world_file), fleet, progress=False)
    model = model_figures(plant)
    xs = [x for v in plant.world.outline for x in (v[0],)]
    ys = [v[1] for v in plant.world.outline]
    row = {**spec, "fleet": fleet, "size_m": [max(xs) - min(xs), max(ys) - min(ys)],
           "types": {}, "tables": []}
    for rtype in sorted({t.name for t in plant.fleet.types}):
        legs = [v["energy_pct"] for k, v in model.items() if k.startswith(f"{rtype}:") and ">" in k]
        trips = [model[f"{rtype}:depot>{p}"]["energy_pct"] + model[f"{rtype}:{p}>depot"]["energy_pct"]
                 + spec["visits"] * model[f"{rtype}:{p}"]["energy_pct"]
                 for p in plant.world.point_names]
        row["types"][rtype] = {"leg_energy_median_pct": round(statistics.median(legs), 2),
                               "trip_energy_median_pct": round(statistics.median(trips), 2)}
    for factor in factors:
        t0 = time.process_time()
        result = synthesise(table_of_model(plant, model, factor), encoding="compositional",
                            select="min-risk", battery_resolution_pct=0.1)
        cell = {"factor": factor, "cpu_s": round(time.process_time() - t0, 1),
                "feasible": result.allocation is not None}
        if result.allocation is not None:
            cell["team_risk"] = round(float(result.allocation.team_risk), 4)
        else:
            cell["why"] = result.infeasibility.describe()
        row["tables"].append(cell)
        print(f"  {spec['spec']} x{factor}: {cell}", flush=True)
    return row


def render(res: dict) -> str:
    lines = ["# Generated plants against the batteries' reach, by the path model", "",
             f"`python benchmarks/scaling_reach.py {res['argv']}` at commit {res['commit']} on "
             f"{res['machine']}. Each plant of `benchmarks/scaling.py`'s settings (or as its spec "
             "says: SIZE:vN inspections a point:cM corridors:fleet); the path model's figures "
             "times each factor, the calibration's mission factors fixed at "
             f"{res['mission_factors']}; the compositional synthesis at 0.1 % battery counters.",
             "", "| plant | fleet | size (m) | median leg energy, % (per type) | median round trip "
             "to one point, % | " + " | ".join(f"table x{f}" for f in res["factors"]) + " |",
             "|---|---|---|---|---|" + "---|" * len(res["factors"])]
    for r in res["rows"]:
        types = r["types"]
        cells = []
        for c in r["tables"]:
            cells.append(f"allocation, team risk {c['team_risk']} ({c['cpu_s']} CPU s)"
                         if c["feasible"] else f"none found ({c['cpu_s']} CPU s: {c['why']})")
        lines.append(
            f"| {r['spec']} | {r['fleet']} | {r['size_m'][0]:.1f} x {r['size_m'][1]:.1f} | "
            + ", ".join(f"{t} {v['leg_energy_median_pct']}" for t, v in types.items()) + " | "
            + ", ".join(f"{t} {v['trip_energy_median_pct']}" for t, v in types.items()) + " | "
            + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plants", default=DEFAULT_PLANTS, help="SIZE:vN[:cM][:FLEET], by commas")
    ap.add_argument("--factors", default="1.0,1.2", help="the model's figures times these")
    ap.add_argument("--out", default=str(RESULTS / "scaling_reach"), help="output stem")
    args = ap.parse_args(argv)
    factors = [float(f) for f in args.factors.split(",")]
    specs = [parse_plant(s) for s in args.plants.split(",") if s]
    res = {"argv": " ".join(argv), "commit": git_commit(ROOT),
           "machine": f"{cpu_model()}, {os.cpu_count()} cores", "factors": factors,
           "mission_factors": MISSION_FACTORS, "rows": []}
    with tempfile.TemporaryDirectory() as tmp:
        os.environ.setdefault("AMARL_CACHE_DIR", str(Path(tmp) / "cache"))
        for spec in specs:
            print(f"{spec['spec']} ...", flush=True)
            res["rows"].append(measure(spec, factors, Path(tmp)))
    out = Path(args.out)
    out.with_suffix(".json").write_text(json.dumps(res, indent=1) + "\n")
    out.with_suffix(".md").write_text(render(res))
    print(out.with_suffix(".md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())

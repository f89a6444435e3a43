"""What allocations cost on a plant's table: whether its limits make the allocation matter.

A plant's limits matter when the allocation that spends the least energy breaks one and a
safe one exists. From the table ``amarl synth`` verified (its ``abstraction.json``), this
finds, with the mixed-integer programme of the compositional synthesis
(``allocation_milp.milp_allocations``: routes through each robot's points in table order, the
battery guard in counter units, robots of a type in fleet order):

1. the allocation of least team energy with no limit at all (every battery may be emptied,
   no risk bound);
2. the allocation of least team energy within the batteries (no risk bound);
3. the allocation of least completed team risk within the batteries and the bound (what
   ``amarl synth --encoding compositional`` verifies, before its envelope check).

Each is the programme's own optimum: its energy is put where the programme minimises the
risk (every cost times 1e-5, so that the sums stay under the bound of 1 it is then given).
For each it prints every robot's points, energy, battery left and risk, the team's risk
against the bound and each battery against the minimum, all from the table's completed
values (``allocation_search.composed_values``).

    python benchmarks/allocation_cost.py runs/synth_e/abstraction.json [--out results.md]
    python benchmarks/allocation_cost.py benchmarks/results/map_e_v3_abstraction.json.gz --visits 2
    python benchmarks/allocation_cost.py --model E --fleet runner,runner,runner,runner,scutum,scutum

``--model``: the table of the planned paths' model instead (``derive.model_leg`` and
``model_dwell``: each path at top speed, the battery and dose models; every leg succeeds; no
calibration, no mission factors), from the paths in the cache (planned first when absent): a
first look at a plant's limits before its calibration.
"""

from __future__ import annotations

import argparse
import dataclasses
import gzip
import json
import platform
import time
from pathlib import Path
from typing import Any

from amarl_sim.abstraction.table import AbstractionTable
from amarl_sim.synthesis.allocation_milp import MILP_EXPECTED_S, milp_allocations
from amarl_sim.synthesis.allocation_search import composed_values

#: Energy (% of a battery) -> the programme's risk slot: 6 robots x 80 % stays far under 1.
SCALE = 1e-5


def energy_as_risk(table: AbstractionTable, min_battery_pct: float) -> AbstractionTable:
    """``table`` with each entry's energy in its risk's place (times :data:`SCALE`), no risk
    bound (1.0) and the battery minimum given."""
    legs = {k: dataclasses.replace(c, risk=c.energy_pct * SCALE, risk_mean=None, risk_ucb=None)
            for k, c in table.legs.items()}
    dwell = {k: dataclasses.replace(c, risk=c.energy_pct * SCALE, risk_mean=None, risk_ucb=None)
             for k, c in table.dwell.items()}
    return dataclasses.replace(table, legs=legs, dwell=dwell, max_risk=1.0,
                               min_battery_pct=min_battery_pct)


def model_table(world: str, fleet: str) -> AbstractionTable:
    """The path model's table of ``world`` and ``fleet`` (module doc, ``--model``)."""
    from amarl_sim.abstraction.derive import model_dwell, model_leg
    from amarl_sim.abstraction.table import DwellCost, OptionCost
    from amarl_sim.plant import load_plant

    plant = load_plant(world, fleet, progress=False)
    names = list(plant.world.locations)
    legs, dwell = {}, {}
    for t in {t.name: t for t in plant.fleet.types}.values():
        for a in names:
            for b in names:
                if a != b:
                    m = model_leg(plant, t, a, b)
                    legs[(t.name, a, b)] = OptionCost(t.name, a, b, m["energy_pct"], m["risk"],
                                                      m["duration_s"], 1.0)
        for p in plant.world.point_names:
            m = model_dwell(plant, t, p)
            dwell[(t.name, p)] = DwellCost(t.name, p, m["energy_pct"], m["risk"],
                                           m["duration_s"])
    mission = plant.world.mission
    return AbstractionTable(
        world=plant.world.name, points=plant.world.point_names,
        robots=tuple(zip(plant.fleet.robot_ids, (t.name for t in plant.fleet.types),
                         strict=True)),
        visits=mission.visits_per_point, max_risk=mission.max_risk,
        min_battery_pct=mission.min_battery_pct, legs=legs, dwell=dwell,
        basis="mean", provenance={"method": "path model"},
    )


def describe(table: AbstractionTable, points_of: dict[str, tuple[str, ...]]) -> dict[str, Any]:
    """An allocation's completed values in ``table``, and the limits it breaks."""
    v = composed_values(table, points_of)
    robots = {}
    for rid in table.robot_ids:
        energy = v["completed_energy_pct"][rid]
        robots[rid] = {
            "type": table.robot_type(rid), "points": list(points_of.get(rid, ())),
            "energy_pct": round(energy, 2), "left_pct": round(100.0 - energy, 2),
            "risk": round(v["completed_risk"][rid], 4),
            "under_minimum": 100.0 - energy < table.min_battery_pct,
        }
    risk = sum(v["completed_risk"].values())
    return {
        "team_risk": round(risk, 4), "team_energy_pct": round(sum(
            v["completed_energy_pct"].values()), 2),
        "over_bound": risk > table.max_risk,
        "robots_under_minimum": [r for r, x in robots.items() if x["under_minimum"]],
        "robots": robots,
    }


def run(table: AbstractionTable) -> dict[str, Any]:
    """The three allocations of the module's doc, each with its values and solve time."""
    out: dict[str, Any] = {"world": table.world, "robots": [list(r) for r in table.robots],
                           "points": len(table.points), "max_risk": table.max_risk,
                           "min_battery_pct": table.min_battery_pct, "cases": {}}
    cases = {
        "least energy, no limits": (energy_as_risk(table, 0.0), "expected"),
        "least energy within the batteries": (energy_as_risk(table, table.min_battery_pct),
                                              "expected"),
        "least risk within the limits": (table, "expected"),
    }
    for name, (t, mode) in cases.items():
        t0 = time.perf_counter()
        found = milp_allocations(t, mode, time_limit_s=MILP_EXPECTED_S)
        took = time.perf_counter() - t0
        if found.points is None:
            out["cases"][name] = {"found": False, "solve_s": round(took, 1)}
            continue
        out["cases"][name] = {"found": True, "solve_s": round(took, 1),
                              **describe(table, dict(found.points))}
    return out


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else the machine's architecture."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


def markdown(res: dict[str, Any]) -> str:
    lines = [f"# What allocations cost on Map {res['world']}", "",
             f"{len(res['robots'])} robots x {res['points']} points; risk bound "
             f"{res['max_risk']}, battery minimum {res['min_battery_pct']} %. From "
             "`python benchmarks/allocation_cost.py` on "
             + ("the path model's table (no calibration)" if res.get("table") == "path model"
                else "the table `amarl synth` verified") + "; "
             f"{cpu_model()}; V = {res.get('visits', '?')} inspections per point.", ""]
    for name, case in res["cases"].items():
        lines.append(f"## {name}")
        lines.append("")
        if not case["found"]:
            lines += ["none found", ""]
            continue
        broken = []
        if case["over_bound"]:
            broken.append(f"team risk {case['team_risk']} over the bound {res['max_risk']}")
        for rid in case["robots_under_minimum"]:
            broken.append(f"{rid} at {case['robots'][rid]['left_pct']} % under the minimum")
        lines.append(f"team energy {case['team_energy_pct']} %, team risk {case['team_risk']}; "
                     + ("breaks: " + "; ".join(broken) if broken else "within every limit")
                     + f" (solved in {case['solve_s']} s)")
        lines += ["", "| robot | type | points | energy % | left % | risk |",
                  "|---|---|---|---|---|---|"]
        for rid, r in case["robots"].items():
            lines.append(f"| {rid} | {r['type']} | {' '.join(r['points']) or '-'} | "
                         f"{r['energy_pct']} | {r['left_pct']} | {r['risk']} |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("abstraction", nargs="?", default=None,
                    help="abstraction.json of an amarl synth run folder")
    ap.add_argument("--model", default=None, metavar="WORLD",
                    help="the path model's table of this world instead")
    ap.add_argument("--fleet", default="runner,runner", help="the fleet of --model")
    ap.add_argument("--out", default=None, help="write the results here (.md, and .json beside)")
    ap.add_argument("--visits", type=int, default=None, metavar="V",
                    help="each point inspected V times a mission instead of the table's (what "
                         "a mission of other length would cost on the same calibration)")
    args = ap.parse_args(argv)
    if args.model:
        table = model_table(args.model, args.fleet)
    elif args.abstraction:
        path = Path(args.abstraction)
        raw = path.read_bytes()
        data = json.loads(gzip.decompress(raw) if path.suffix == ".gz" else raw)
        data.pop("calibration", None)  # the statistics amarl synth writes beside the table
        table = AbstractionTable.from_dict(data)
    else:
        ap.error("give an abstraction.json or --model WORLD")
    if args.visits is not None:
        if args.visits < 1:
            ap.error(f"--visits: {args.visits} is not a whole number of at least 1")
        table = dataclasses.replace(table, visits=args.visits)
    res = run(table)
    res["table"] = table.provenance.get("method", "")
    res["visits"] = table.visits
    text = markdown(res)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
        Path(args.out).with_suffix(".json").write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""What a simulated robot-second costs as the fleet grows: one plant, fleets of 2 to 8 robots.

Every fleet runs on the same plant (Map E by default, its cached paths: fleets of its two robot
types share them, so nothing is planned) the random missions of ``benchmarks/traffic.py``
(``--legs`` random patrol points per robot, then home, all starting together; mission ``k``
seeded by ``k``). The fleets take turns, mission by mission (2, 4, 6, 8, then 8, 6, 4, 2, ...),
so that a change in the machine's load falls on every fleet alike. Each mission is timed whole
(wall time and this process's CPU time, the plant's set-up in the dock included) and inside
``pybullet.stepSimulation`` (call by call, ``amarl_sim.sim.physics_clock``; its own cost per call
is measured and taken out of the outside part). A mission's robot-seconds are its simulated
time times its robots (a robot done with its route waits in the dock and still counts, as in
``benchmarks/scaling.py``'s ``sim`` stage); the cost per robot-second *in options* (driving or
inspecting, the dock's waits left out) is given beside it, as a larger fleet's missions leave
more robots waiting.

Reported per fleet: CPU and wall microseconds per simulated robot-second, split into Bullet's
step and everything else (the control loop, the traffic rules, the models); and the ratio of
the largest fleet's cost to the smallest's (issue 31's target: at most 1.2 for 8 against 2),
its median and spread over the missions (mission ``k``'s ratio is of the two fleets' mission
``k``), and of the sums.

    python benchmarks/robot_seconds.py                       # Map E, 2/4/6/8 robots, 12 missions each
    python benchmarks/robot_seconds.py --missions 4 --out /tmp/rs
    python benchmarks/robot_seconds.py --rules-timing --out /tmp/rs_rules  # where the rest goes

With ``--rules-timing`` the traffic rules' calls are timed too (CPU, call by call): all of
them, the refuge search (``find_refuge``) and the loops over robot pairs (``count_contacts``,
``docking_changes``), so that a cost outside Bullet's step that grows with the fleet can be
placed. The timers' own cost (about a microsecond a call) then falls on the outside part.
"""

from __future__ import annotations

import argparse
import contextlib
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for _p in (ROOT, ROOT / "benchmarks"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

from _common import cpu_model, git_commit, python_loop_only, write_results  # noqa: E402
from traffic import random_routes  # noqa: E402

import amarl_sim.sim.traffic as traffic_rules  # noqa: E402
from amarl_sim.plant import load_plant  # noqa: E402
from amarl_sim.sim.mission import run_routes  # noqa: E402
from amarl_sim.sim.physics_clock import PhysicsClock, python_overhead_s  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
#: The traffic rules' calls the mission makes (``--rules-timing``), and the parts reported.
#: (``back_on_path`` is timed within ``release``, which calls it; not where the mission calls it
#: after a stall, a few times a mission.)
RULES_CALLS = ("observe", "decide", "release", "yield_command", "docking_changes",
               "count_contacts")
PAIR_LOOPS = ("docking_changes", "count_contacts")
#: Map E's two types, about a third Scutums as in its published fleet of six.
FLEETS = {
    2: "runner,scutum",
    4: "runner,runner,runner,scutum",
    6: "runner,runner,runner,runner,scutum,scutum",
    8: "runner,runner,runner,runner,runner,runner,scutum,scutum",
}


def fleet_of(robots: int) -> str:
    """The fleet spec of ``robots`` robots (:data:`FLEETS`, else one Scutum in four)."""
    if robots in FLEETS:
        return FLEETS[robots]
    scutums = max(1, robots // 4)
    return ",".join(["runner"] * (robots - scutums) + ["scutum"] * scutums)


@contextlib.contextmanager
def timed_calls(owner, names: tuple[str, ...], into: dict[str, float]):
    """Wrap ``owner``'s attributes ``names`` (methods or module functions) with a CPU timer
    (``thread_time``) that adds each call's seconds to ``into[name]``; restored on exit."""
    clock = time.thread_time
    saved = {n: getattr(owner, n) for n in names}

    def wrap(name, orig):
        def timed(*args, **kwargs):
            c = clock()
            try:
                return orig(*args, **kwargs)
            finally:
                into[name] = into.get(name, 0.0) + clock() - c
        return timed

    for n, f in saved.items():
        setattr(owner, n, wrap(n, f))
    try:
        yield into
    finally:
        for n, f in saved.items():
            setattr(owner, n, f)


def run_mission(plant, legs: int, seed: int, timer_us: tuple[float, float],
                rules_timing: bool = False) -> dict:
    """One random mission of ``plant``'s fleet, timed whole and inside Bullet's step (and, with
    ``rules_timing``, inside the traffic rules)."""
    robots = list(plant.fleet.robot_ids)
    routes = random_routes(list(plant.world.patrol_points), robots, legs, seed)
    rules: dict[str, float] = {}
    with contextlib.ExitStack() as stack:
        if rules_timing:
            stack.enter_context(timed_calls(traffic_rules.TrafficRules, RULES_CALLS, rules))
            stack.enter_context(timed_calls(traffic_rules, ("find_refuge",), rules))
        steps = stack.enter_context(PhysicsClock())
        t, c = time.perf_counter(), time.process_time()
        rep = run_routes(plant.world, plant.fleet, plant.option_paths, routes, seed=seed)
        wall, cpu = time.perf_counter() - t, time.process_time() - c
    # The timer's own cost belongs to neither part: taken out of the whole.
    wall -= 1e-6 * timer_us[0] * steps.python_steps
    cpu -= 1e-6 * timer_us[1] * steps.python_steps
    robot_s = rep["sim_time_s"] * len(robots)
    # The robot-seconds of options (driving, inspecting): not those waiting in the dock.
    busy_s = sum(o["duration_s"] for r in rep["robots"].values() for o in r["options"])
    extra = {}
    if rules_timing:
        whole = sum(v for k, v in rules.items() if k in RULES_CALLS)  # none calls another
        extra = {"rules_cpu_s": whole, "refuge_cpu_s": rules.get("find_refuge", 0.0),
                 "pairs_cpu_s": sum(rules.get(k, 0.0) for k in PAIR_LOOPS)}
        robot_s_ = rep["sim_time_s"] * len(robots)
        extra.update({k.replace("_cpu_s", "_cpu_us"): 1e6 * v / robot_s_
                      for k, v in list(extra.items())})
    return {
        **extra,
        "robots": len(robots), "seed": seed, "success": rep["success"],
        "sim_s": rep["sim_time_s"], "robot_s": robot_s, "busy_robot_s": busy_s,
        "steps": steps.python_steps,
        "contacts": rep["robot_contacts"],
        "wall_s": wall, "cpu_s": cpu, "step_wall_s": steps.python_s, "step_cpu_s": steps.python_cpu_s,
        "cpu_us": 1e6 * cpu / robot_s, "wall_us": 1e6 * wall / robot_s,
        "step_cpu_us": 1e6 * steps.python_cpu_s / robot_s,
        "outside_cpu_us": 1e6 * (cpu - steps.python_cpu_s) / robot_s,
        "cpu_us_busy": 1e6 * cpu / busy_s,
    }


def _spread(xs: list[float]) -> dict:
    """Median, quartiles and range of ``xs``."""
    q = statistics.quantiles(xs, n=4, method="inclusive") if len(xs) > 1 else [xs[0]] * 3
    return {"median": statistics.median(xs), "q1": q[0], "q3": q[2], "min": min(xs),
            "max": max(xs), "n": len(xs)}


def summarise(records: list[dict], sizes: list[int]) -> dict:
    """Per fleet size: the sums' costs per robot-second; the largest against the smallest."""
    per: dict[int, dict] = {}
    for n in sizes:
        rows = [r for r in records if r["robots"] == n]
        rs = sum(r["robot_s"] for r in rows)
        steps_s = sum(r["step_cpu_s"] for r in rows)
        cpu = sum(r["cpu_s"] for r in rows)
        per[n] = {
            "fleet": fleet_of(n), "missions": len(rows),
            "succeeded": sum(bool(r["success"]) for r in rows),
            "sim_s": sum(r["sim_s"] for r in rows), "robot_s": rs,
            "busy_robot_s": sum(r["busy_robot_s"] for r in rows),
            "cpu_us_busy": 1e6 * cpu / sum(r["busy_robot_s"] for r in rows),
            "steps": sum(r["steps"] for r in rows),
            "cpu_us": 1e6 * cpu / rs, "wall_us": 1e6 * sum(r["wall_s"] for r in rows) / rs,
            "step_cpu_us": 1e6 * steps_s / rs, "outside_cpu_us": 1e6 * (cpu - steps_s) / rs,
            "step_cpu_us_per_step": 1e6 * steps_s / sum(r["steps"] for r in rows),
            "outside_cpu_us_per_step": 1e6 * (cpu - steps_s) / sum(r["steps"] for r in rows),
        }
        if rows and "rules_cpu_s" in rows[0]:
            for key in ("rules_cpu_s", "refuge_cpu_s", "pairs_cpu_s"):
                per[n][key.replace("_cpu_s", "_cpu_us")] = 1e6 * sum(r[key] for r in rows) / rs
    lo, hi = min(sizes), max(sizes)
    by_seed = {(r["robots"], r["seed"]): r for r in records}
    seeds = sorted({r["seed"] for r in records})
    ratios = {}
    for key in ("cpu_us", "wall_us", "step_cpu_us", "outside_cpu_us", "cpu_us_busy"):
        each = [by_seed[hi, s][key] / by_seed[lo, s][key] for s in seeds
                if (hi, s) in by_seed and (lo, s) in by_seed]
        ratios[key] = {"of_sums": per[hi][key] / per[lo][key], **_spread(each)}
    for key in ("rules_cpu_us", "refuge_cpu_us", "pairs_cpu_us"):
        each = [by_seed[hi, s][key] / by_seed[lo, s][key] for s in seeds
                if (hi, s) in by_seed and (lo, s) in by_seed and by_seed[lo, s].get(key)]
        if each and per[lo].get(key):
            ratios[key] = {"of_sums": per[hi][key] / per[lo][key], **_spread(each)}
    return {"per_size": per, "largest": hi, "smallest": lo, "ratios": ratios}


def render(res: dict) -> str:
    s = res["summary"]
    lo, hi = s["smallest"], s["largest"]
    lines = [
        "# What a simulated robot-second costs, by fleet size",
        "",
        f"`{res['command']}` at commit {res['commit']}; Python {platform.python_version()}, "
        f"CPU: {res['cpu']}; {res['elapsed_s']:.0f} s in all. Map {res['world']}, its cached "
        f"paths; {res['missions']} random missions per fleet ({res['legs']} points per robot, "
        "then home, all starting together), the fleets taking turns mission by mission. "
        "Microseconds per simulated robot-second (a mission's simulated time x its robots); "
        "Bullet's step timed call by call, the timer's own cost "
        f"({res['timer_us'][1]:.2f} us CPU a call) taken out.",
        "",
        "| robots | fleet | missions (succeeded) | robot-s (in options) | CPU us / robot-s | "
        "wall us / robot-s | in stepSimulation (CPU) | outside it (CPU) | CPU us per robot-s in "
        "options | CPU us per physics step: in / outside |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for n, p in sorted(s["per_size"].items(), key=lambda kv: int(kv[0])):
        lines.append(
            f"| {n} | {p['fleet']} | {p['missions']} ({p['succeeded']}) | {p['robot_s']:.0f} "
            f"({p['busy_robot_s']:.0f}) | **{p['cpu_us']:.1f}** | {p['wall_us']:.1f} | "
            f"{p['step_cpu_us']:.1f} | {p['outside_cpu_us']:.1f} | {p['cpu_us_busy']:.1f} | "
            f"{p['step_cpu_us_per_step']:.1f} / "
            f"{p['outside_cpu_us_per_step']:.1f} |"
        )
    if "rules_cpu_us" in s["per_size"][lo]:
        lines += ["", "Inside the traffic rules (CPU us per robot-second; timed call by call, "
                  "the timers' cost in the outside part above):", "",
                  "| robots | the traffic rules | of it, the refuge search | of it, the loops "
                  "over robot pairs |", "|---|---|---|---|"]
        for n, p in sorted(s["per_size"].items(), key=lambda kv: int(kv[0])):
            lines.append(f"| {n} | {p['rules_cpu_us']:.1f} | {p['refuge_cpu_us']:.1f} | "
                         f"{p['pairs_cpu_us']:.1f} |")
    lines += ["", f"Cost at {hi} robots over the cost at {lo}, per robot-second (target for 8 "
              "against 2: at most 1.2):", "",
              "| figure | of the sums | median over missions | quartiles | range |",
              "|---|---|---|---|---|"]
    names = {"cpu_us": "CPU, whole", "wall_us": "wall, whole",
             "step_cpu_us": "CPU inside stepSimulation", "outside_cpu_us": "CPU outside it",
             "cpu_us_busy": "CPU per robot-second in options"}
    if "rules_cpu_us" in s["per_size"][lo]:
        names.update(rules_cpu_us="CPU in the traffic rules", refuge_cpu_us="of it, the refuge "
                     "search", pairs_cpu_us="of it, the loops over robot pairs")
    for key, name in names.items():
        r = s["ratios"].get(key)
        if r is None:
            continue
        lines.append(f"| {name} | **{r['of_sums']:.3f}** | {r['median']:.3f} | "
                     f"{r['q1']:.3f} to {r['q3']:.3f} | {r['min']:.3f} to {r['max']:.3f} "
                     f"({r['n']} missions) |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    python_loop_only()  # this benchmark times the Python loop's own calls
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", default="E", help="the plant (default E)")
    ap.add_argument("--sizes", default="2,4,6,8", help="fleet sizes, comma-separated")
    ap.add_argument("--missions", type=int, default=12, help="random missions per fleet")
    ap.add_argument("--legs", type=int, default=3, help="patrol points per robot and mission")
    ap.add_argument("--out", default=str(RESULTS / "robot_seconds"), help="output stem")
    ap.add_argument("--rules-timing", action="store_true",
                    help="time the traffic rules' calls too (their timers cost about 1 us a call)")
    args = ap.parse_args(argv)
    sizes = sorted({int(x) for x in args.sizes.split(",")})
    if len(sizes) < 2 or sizes[0] < 1 or args.missions < 1:
        raise SystemExit("--sizes: two fleet sizes or more, each at least 1; --missions: >= 1")
    t0 = time.perf_counter()
    plants = {n: load_plant(args.world, fleet_of(n), progress=False) for n in sizes}
    timer_us = tuple(1e6 * x for x in python_overhead_s())
    records = []
    for k in range(args.missions):
        for n in sizes if k % 2 == 0 else sizes[::-1]:
            rec = run_mission(plants[n], args.legs, k, timer_us, args.rules_timing)
            records.append(rec)
            print(f"mission {k} robots {n}: {rec['cpu_us']:.1f} CPU us / robot-s "
                  f"({rec['step_cpu_us']:.1f} in the step)", file=sys.stderr)
    res = {
        "command": "python benchmarks/robot_seconds.py " + " ".join(sys.argv[1:] if argv is None
                                                                    else argv),
        "commit": git_commit(), "cpu": cpu_model(), "world": args.world, "legs": args.legs,
        "missions": args.missions, "sizes": sizes, "timer_us": list(timer_us),
        "rules_timing": args.rules_timing,
        "elapsed_s": time.perf_counter() - t0,
        "summary": summarise(records, sizes), "records": records,
    }
    write_results(args.out, res, render(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

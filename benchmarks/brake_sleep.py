"""Do braked robots stand still and sleep, as ``PlantSim.hold`` intends?

``hold`` brakes a standing robot (idle, inspecting, waiting): its wheels are held at their
angles, its speed is set to zero and Bullet is told to put the body to sleep, which leaves it
out of the solver until it is driven again or something touches it. This benchmark drives
patrol routes (``run_routes``, inspections at every point, the robots meeting in doors) and
watches every brake, from the step it is applied until the robot drives again:

- whether the body stayed asleep: after its first physics step (Bullet solves it once more),
  its base speed is exactly zero at every later step;
- how far it moved while braked (a braked robot that is awake slides on its locked wheels);
- what a physics step cost, split by how many robots were driving and how many braked robots
  were awake.

``--braked-sleep-threshold X`` measures a candidate plant change without making it: each brake
also sets the body's sleep threshold to ``X`` (``changeDynamics(sleepThreshold=X)``; Bullet's
default for a multibody is 0.05, in the sum of the squares of its base and joint speeds). A
driving robot never sleeps (``set_wheels`` disables sleeping), so the threshold only acts while
it is braked. Since plant model 7 the plant itself sets ``physics.BRAKED_SLEEP_THRESHOLD`` (1.0)
on every brake, so the option now only tries other values (docs/physics.md, "Standing robots
brake and sleep").

Results go to ``benchmarks/results/brake_sleep.md`` (and ``.json``).

    python benchmarks/brake_sleep.py               # Maps C and B, seeds 0-2
    python benchmarks/brake_sleep.py --maps C --seeds 1
    python benchmarks/brake_sleep.py --braked-sleep-threshold 1.0 \
        --out benchmarks/results/brake_sleep_threshold_1
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import pybullet as p  # noqa: E402
from _common import git_commit, python_loop_only  # noqa: E402

from amarl_sim.abstraction.confidence import clopper_pearson  # noqa: E402
from amarl_sim.plant import load_plant  # noqa: E402
from amarl_sim.sim import physics  # noqa: E402
from amarl_sim.sim.mission import run_routes  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"

#: Per map: the fleet and each robot's patrol route (every point twice, then home).
ROUTES: dict[str, tuple[str, dict[str, list[str]]]] = {
    "C": ("runner,runner", {
        "robot_0": ["p1", "p4", "p1", "p4", "depot"],
        "robot_1": ["p2", "p3", "p2", "p3", "depot"],
    }),
    "B": ("runner,runner,scutum", {
        "robot_0": ["p1", "p2", "p8", "p7", "p1", "p2", "p8", "p7", "depot"],
        "robot_1": ["p3", "p6", "p3", "p6", "depot"],
        "robot_2": ["p4", "p5", "p4", "p5", "depot"],
    }),
}


class _Watch:
    """Wraps ``PlantSim.hold``, ``set_wheels`` and ``step`` of one process to record brakes."""

    def __init__(self, sleep_threshold: float | None = None) -> None:
        self.sleep_threshold = sleep_threshold  # set on every brake (None: Bullet's default)
        self.events: list[dict] = []  # one per brake: asleep, slide_m, steps
        self.open: dict[tuple[int, str], dict] = {}
        self.step_s: dict[tuple[int, int], float] = defaultdict(float)
        self.step_n: Counter = Counter()
        self._orig = (physics.PlantSim.hold, physics.PlantSim.set_wheels, physics.PlantSim.step)

    def install(self) -> None:
        hold, set_wheels, _ = self._orig
        watch = self

        def w_hold(sim, robot_id, *a, **k):
            was = sim.robots[robot_id].brake
            hold(sim, robot_id, *a, **k)
            if was is None and sim.robots[robot_id].brake is not None:
                if watch.sleep_threshold is not None:
                    p.changeDynamics(sim.robots[robot_id].body, -1,
                                     sleepThreshold=watch.sleep_threshold,
                                     physicsClientId=sim.client)
                pos = p.getBasePositionAndOrientation(
                    sim.robots[robot_id].body, physicsClientId=sim.client
                )[0]
                watch.open[(id(sim), robot_id)] = {
                    "xy": pos[:2], "steps": 0, "asleep": True, "slide_m": 0.0,
                    "type": sim.robots[robot_id].rtype.name,
                }

        def w_set_wheels(sim, robot_id, *a, **k):
            ev = watch.open.pop((id(sim), robot_id), None)
            if ev is not None:
                watch.events.append(ev)
            set_wheels(sim, robot_id, *a, **k)

        def w_step(sim, n=1):
            watch.step(sim, n)

        physics.PlantSim.hold = w_hold
        physics.PlantSim.set_wheels = w_set_wheels
        physics.PlantSim.step = w_step

    def uninstall(self) -> None:
        physics.PlantSim.hold, physics.PlantSim.set_wheels, physics.PlantSim.step = self._orig
        self.events.extend(self.open.values())
        self.open.clear()

    def step(self, sim, n: int) -> None:
        """``PlantSim.step`` one physics step at a time, each timed and each brake watched."""
        step = self._orig[2]
        for _ in range(n):
            braked = [(rid, rb) for rid, rb in sim.robots.items() if rb.brake is not None]
            driving = len(sim.robots) - len(braked)
            awake = sum(
                self.open.get((id(sim), rid), {}).get("awake_now", False) for rid, _ in braked
            )
            t0 = time.perf_counter()
            step(sim, 1)
            self.step_s[(driving, awake)] += time.perf_counter() - t0
            self.step_n[(driving, awake)] += 1
            for rid, rb in braked:
                ev = self.open.get((id(sim), rid))
                if ev is None:
                    continue
                ev["steps"] += 1
                v = p.getBaseVelocity(rb.body, physicsClientId=sim.client)
                moving = any(c != 0.0 for c in v[0] + v[1])
                ev["awake_now"] = moving
                if ev["steps"] > 1 and moving:
                    ev["asleep"] = False
                pos = p.getBasePositionAndOrientation(rb.body, physicsClientId=sim.client)[0]
                ev["slide_m"] = max(ev["slide_m"], math.dist(pos[:2], ev["xy"]))


def run(maps: list[str], seeds: int, sleep_threshold: float | None = None) -> dict:
    out: dict = {}
    for name in maps:
        fleet, routes = ROUTES[name]
        plant = load_plant(name, fleet, progress=False)
        watch = _Watch(sleep_threshold)
        watch.install()
        try:
            for seed in range(seeds):
                run_routes(plant.world, plant.fleet, plant.option_paths, routes, seed=seed)
        finally:
            watch.uninstall()
        evs = [e for e in watch.events if e["steps"] > 1]  # a brake released at once says nothing
        awake = sum(not e["asleep"] for e in evs)
        lo, hi = clopper_pearson(awake, len(evs))
        by_type = defaultdict(lambda: [0, 0])
        for e in evs:
            by_type[e["type"]][0] += not e["asleep"]
            by_type[e["type"]][1] += 1
        slides = sorted(1000 * e["slide_m"] for e in evs if not e["asleep"])
        still = sorted(1000 * e["slide_m"] for e in evs if e["asleep"])
        braked_steps = sum(e["steps"] for e in evs)
        awake_steps = sum(e["steps"] for e in evs if not e["asleep"])
        cost = {
            f"{d} driving, {a} braked awake": {
                "steps": watch.step_n[(d, a)],
                "us_per_step": 1e6 * watch.step_s[(d, a)] / watch.step_n[(d, a)],
            }
            for (d, a) in sorted(watch.step_n)
        }
        out[name] = {
            "fleet": fleet, "seeds": seeds, "brakes": len(evs), "awake": awake,
            "awake_share": awake / len(evs) if evs else float("nan"), "cp95": [lo, hi],
            "by_type": {k: {"awake": v[0], "brakes": v[1]} for k, v in sorted(by_type.items())},
            "slide_mm_awake_median": statistics.median(slides) if slides else 0.0,
            "slide_mm_awake_max": max(slides, default=0.0),
            "slide_mm_asleep_max": max(still, default=0.0),
            "braked_steps": braked_steps, "braked_steps_awake": awake_steps,
            "step_cost": cost, "braked_sleep_threshold": sleep_threshold,
        }
    return out


def write(results: dict, out: Path, load: tuple[list[float], list[float]]) -> str:
    first = next(iter(results.values()))
    threshold = first["braked_sleep_threshold"]
    candidate = (
        "" if threshold is None else
        f" --braked-sleep-threshold {threshold:g} --out {out.relative_to(ROOT) if out.is_relative_to(ROOT) else out}"
    )
    lines = [
        "# Braked robots: do they stand still and sleep?"
        + ("" if threshold is None else f" (a candidate: sleep threshold {threshold:g} while braked)"),
        "",
        f"`python benchmarks/brake_sleep.py --maps {','.join(results)} --seeds "
        f"{first['seeds']}{candidate}`: patrol routes driven in the physics "
        "(`run_routes`, noise on, one seed per rollout), every brake of `PlantSim.hold` watched "
        f"until the robot drives again. Commit {git_commit()}, Python {platform.python_version()}, "
        f"{platform.processor() or platform.machine()}, load average (1, 5, 15 min) "
        f"{', '.join(f'{x:.2f}' for x in load[0])} at the start and "
        f"{', '.join(f'{x:.2f}' for x in load[1])} at the end (the step costs are wall times: "
        "trust them only on a quiet machine; the counts do not depend on it). A brake *stayed asleep* when the body's "
        "base speed was exactly zero at every physics step after its first one (Bullet solves "
        "the body once more in the step after the brake)."
        + ("" if threshold is None else
           f" Every brake also set the body's sleep threshold to {threshold:g} (Bullet's default "
           "for a multibody: 0.05): a candidate plant change, measured here and not made in "
           "the plant."),
        "",
        "| map | fleet | brakes | awake after the brake (k / n, 95 % CP) | by type | slide while "
        "braked and awake, median / max mm | slide of a sleeping one, max mm | braked robot-steps "
        "spent awake |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        types = ", ".join(f"{t} {v['awake']}/{v['brakes']}" for t, v in r["by_type"].items())
        lo, hi = r["cp95"]
        lines.append(
            f"| {name} | {r['fleet']} | {r['brakes']} | {r['awake']} / {r['brakes']} "
            f"({100 * r['awake_share']:.0f} %, [{100 * lo:.0f}, {100 * hi:.0f}] %) | {types} | "
            f"{r['slide_mm_awake_median']:.1f} / {r['slide_mm_awake_max']:.1f} | "
            f"{r['slide_mm_asleep_max']:.1f} | {r['braked_steps_awake']} / {r['braked_steps']} |"
        )
    lines += ["", "What a physics step cost (wall time of `PlantSim.step`, per step):", ""]
    lines += ["| map | robots driving, braked robots awake | steps | us / step |", "|---|---|---|---|"]
    for name, r in results.items():
        for k, v in r["step_cost"].items():
            lines.append(f"| {name} | {k} | {v['steps']} | {v['us_per_step']:.1f} |")
    text = "\n".join(lines) + "\n"
    out.with_suffix(".md").write_text(text)
    out.with_suffix(".json").write_text(json.dumps(results, indent=2) + "\n")
    return text


def main() -> None:
    python_loop_only()  # this benchmark times the Python loop's own calls
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", default="C,B", help="bundled maps, comma-separated")
    ap.add_argument("--seeds", type=int, default=3, help="rollouts per map (seeds 0..n-1)")
    ap.add_argument("--out", type=Path, default=RESULTS / "brake_sleep")
    ap.add_argument("--braked-sleep-threshold", type=float, default=None,
                    help="a candidate: set every braked body's sleep threshold to this "
                    "(Bullet's default for a multibody: 0.05)")
    args = ap.parse_args()
    if args.braked_sleep_threshold is not None and not args.braked_sleep_threshold > 0:
        ap.error(f"--braked-sleep-threshold must be > 0, got {args.braked_sleep_threshold}")
    maps = [m.strip() for m in args.maps.split(",") if m.strip()]
    for m in maps:
        if m not in ROUTES:
            ap.error(f"--maps: no routes for map {m!r} (known: {', '.join(ROUTES)})")
    load_start = list(os.getloadavg())
    results = run(maps, args.seeds, args.braked_sleep_threshold)
    print(write(results, args.out, (load_start, list(os.getloadavg()))))


if __name__ == "__main__":
    main()

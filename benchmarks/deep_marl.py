"""Deep MARL under AMARL: MAPPO, IPPO and QMIX as RL, AMARL and AMARL-shield on Maps C, A, B.

Needs the ``[marl]`` extra (docs/deep_marl.md). Per map it runs ``amarl reproduce`` with the
deep learners (and, with ``--tabular``, tabular learners beside them) into
``<out>/map_<map>/`` (resumable: the same command goes on where it stopped), then reads every
run's records and writes, per map, learner and method: episodes, success in the last 50,
episodes to the first success, episodes over the risk bound and robot-episodes under the
battery minimum over all episodes (exploration included) with 95 % Clopper-Pearson intervals,
wall time, and episodes and options per second; then frames per second of the env alone
beside each learner collecting and learning (``--speed-episodes``). Results: ``benchmarks/results/deep_marl.md``
and ``.json``.

    .venv/bin/python benchmarks/deep_marl.py --maps C,A,B --seeds 3 --episodes 400 --workers 2
    .venv/bin/python benchmarks/deep_marl.py --maps C --seeds 1 --episodes 3 --out /tmp/deep_tiny

The full grid (3 learners x 3 methods x 3 maps x 3 seeds x 400 episodes) is long: on Map C a
MAPPO episode takes about 0.4 s with learning, on Map B several times more.
"""

from __future__ import annotations

import argparse
import csv
import json
import platform
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

RESULTS = ROOT / "benchmarks" / "results"
DEEP = ("mappo", "ippo", "qmix")
METHODS = ("rl", "amarl", "amarl-shield")


def _read(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def summarise_run(run: Path) -> dict:
    """One run folder's figures (from ``episodes.csv`` and ``options.csv``)."""
    from amarl_sim.abstraction.confidence import clopper_pearson

    rows = _read(run / "episodes.csv")
    episodes: dict[int, list[dict[str, str]]] = {}
    for r in rows:
        episodes.setdefault(int(r["episode"]), []).append(r)
    order = sorted(episodes)
    success = [episodes[e][0]["mission_success"] == "1" for e in order]
    over = sum(episodes[e][0]["risk_violation"] == "1" for e in order)
    low = sum(r["battery_violation"] == "1" for r in rows)
    wall = sum(float(episodes[e][0]["wall_time_s"]) for e in order)
    options = len(_read(run / "options.csv"))
    tail = success[-50:]
    return {
        "episodes": len(order),
        "success_last_50": sum(tail) / len(tail),
        "first_success": next((i for i, ok in enumerate(success) if ok), None),
        "risk_violations": over,
        "risk_violations_ci95": clopper_pearson(over, len(order)),
        "robot_episodes": len(rows),
        "battery_violations": low,
        "battery_violations_ci95": clopper_pearson(low, len(rows)),
        "wall_s": round(wall, 2),
        "episodes_per_s": round(len(order) / wall, 3) if wall else None,
        "options_per_s": round(options / wall, 2) if wall else None,
    }


def run_map(world: str, seeds: int, episodes: int, workers: int, learners: tuple[str, ...],
            methods: tuple[str, ...], out: Path) -> dict:
    """The map's grid (resumed where it stopped) and its figures per learner and method,
    summed over seeds (rates) or listed per seed."""
    from amarl_sim.experiments.reproduce import ReproduceConfig
    from amarl_sim.experiments.reproduce import run as reproduce

    folder = out / f"map_{world.lower()}"
    reproduce(ReproduceConfig(world=world, seeds=seeds, episodes=episodes, workers=workers,
                              out=str(folder), learners=learners, methods=methods))
    figures: dict[str, dict] = {}
    for learner in learners:
        for method in methods:
            runs = [folder / "runs" / f"{world}__{method}__{learner}__seed{s}"
                    for s in range(seeds)]
            per_seed = [summarise_run(r) for r in runs]
            figures[f"{learner}/{method}"] = {
                "learner": learner, "method": method, "seeds": per_seed,
                "success_last_50": sum(p["success_last_50"] for p in per_seed) / seeds,
                "risk_violations": sum(p["risk_violations"] for p in per_seed),
                "episodes": sum(p["episodes"] for p in per_seed),
                "battery_violations": sum(p["battery_violations"] for p in per_seed),
                "robot_episodes": sum(p["robot_episodes"] for p in per_seed),
                "wall_s": round(sum(p["wall_s"] for p in per_seed), 1),
            }
    return figures


def speed(world: str, episodes: int, out: Path) -> dict:
    """Frames (env steps) per second on ``world`` under AMARL, side by side in one process:
    TorchRL's random masked policy (the env alone) and each deep learner collecting and
    learning, the same episodes' seeds for each."""
    import time

    import torch
    from torchrl.envs.utils import step_mdp

    from amarl_sim.env import PatrolEnv
    from amarl_sim.experiments.paper_grid import PAPER_FLEETS
    from amarl_sim.learners import learner_config
    from amarl_sim.learners.deep.learner import DeepLearner, configure_torch, patrol_specs
    from amarl_sim.learners.deep.task import PatrolTorchEnv, state_size
    from amarl_sim.plant import load_plant

    fleet = PAPER_FLEETS[world]
    plant = load_plant(world, fleet, progress=False)
    alloc_file = out / f"map_{world.lower()}" / "synthesis" / "allocation.json"
    if not alloc_file.exists():
        raise SystemExit(f"{alloc_file}: no allocation; run the map's grid with amarl first")
    visits = plant.world.mission.visits_per_point
    quotas = {r["robot_id"]: {p: int(r.get("visits", {}).get(p, visits)) for p in r["points"]}
              for r in json.loads(alloc_file.read_text())["robots"]}
    penv = PatrolEnv(plant, allocation=quotas)
    env = PatrolTorchEnv(penv)
    configure_torch(0)
    result = {}
    t0, frames = time.perf_counter(), 0
    for e in range(episodes):
        td = env.reset(seed=e)
        while True:
            td = env.step(env.rand_action(td))
            frames += 1
            if bool(td["next", "done"].all()):
                break
            td = step_mdp(td, reward_keys=env.reward_keys, done_keys=env.done_keys,
                          action_keys=env.action_keys)
    result["env alone"] = round(frames / (time.perf_counter() - t0), 2)
    nvec = penv.observation_space(penv.possible_agents[0])["observation"].nvec
    specs = patrol_specs(nvec, len(penv.targets), len(penv.possible_agents), state_size(penv))
    for name in DEEP:
        torch.manual_seed(0)
        lrn = DeepLearner(name, learner_config(name), specs, penv.possible_agents, episodes)
        t0, frames = time.perf_counter(), 0
        for e in range(episodes):
            lrn.begin_episode(e)
            traj = lrn.collect(env, seed=e, battery_required_pct=0.0)
            lrn.end_episode(traj)
            frames += traj.shape[0]
        result[name] = round(frames / (time.perf_counter() - t0), 2)
    env.close()
    return result


def _commit() -> str:
    try:
        out = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True, check=True)
        return out.stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def write_results(res: dict, stem: Path) -> None:
    from amarl_sim.abstraction.confidence import clopper_pearson

    stem.parent.mkdir(parents=True, exist_ok=True)
    stem.with_suffix(".json").write_text(json.dumps(res, indent=2) + "\n")
    a = res["args"]
    lines = [
        "# Deep MARL under AMARL: MAPPO, IPPO and QMIX",
        "",
        f"`benchmarks/deep_marl.py --maps {a['maps']} --seeds {a['seeds']} --episodes "
        f"{a['episodes']} --workers {a['workers']}`, commit {res['commit']}, {res['machine']}; "
        f"torch {res['versions']['torch']}, torchrl {res['versions']['torchrl']}, BenchMARL "
        f"{res['versions']['benchmarl']}.",
        "",
        "Every episode counts, exploration included. Intervals: 95 % Clopper-Pearson.",
        "",
    ]
    for world, figures in res["maps"].items():
        lines += [f"## Map {world}", "",
                  "| learner | method | success, last 50 | first success (per seed) | over the "
                  "risk bound | robot-episodes under the battery minimum | wall time (s) |",
                  "|---|---|---|---|---|---|---|"]
        for f in figures.values():
            lo, hi = clopper_pearson(f["risk_violations"], f["episodes"])
            blo, bhi = clopper_pearson(f["battery_violations"], f["robot_episodes"])
            first = ", ".join(str(p["first_success"]) for p in f["seeds"])
            lines.append(
                f"| {f['learner']} | {f['method']} | {f['success_last_50']:.2f} | {first} | "
                f"{f['risk_violations']} / {f['episodes']} ({lo:.3f}-{hi:.3f}) | "
                f"{f['battery_violations']} / {f['robot_episodes']} ({blo:.3f}-{bhi:.3f}) | "
                f"{f['wall_s']} |")
        lines.append("")
    if res.get("speed"):
        lines += ["## Frames per second, with and without learning", "",
                  f"Map {a['speed_map']} under AMARL, {a['speed_episodes']} episodes each, one "
                  "process, one torch thread: TorchRL's random masked policy (the env alone) "
                  "and each learner collecting and learning.", "",
                  "| | frames/s | of the env alone |", "|---|---|---|"]
        alone = res["speed"]["env alone"]
        for k, v in res["speed"].items():
            lines.append(f"| {k} | {v} | {v / alone:.2f} |")
        lines.append("")
    stem.with_suffix(".md").write_text("\n".join(lines))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", default="C,A,B")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=400)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--learners", default=",".join(DEEP))
    ap.add_argument("--tabular", default="", help="tabular learners beside them, e.g. iql")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--out", default="runs/deep_marl", help="the grids' folder")
    ap.add_argument("--results", default=str(RESULTS / "deep_marl"), help="output stem")
    ap.add_argument("--speed-map", default="C", help="the map of the frames/s comparison")
    ap.add_argument("--speed-episodes", type=int, default=20,
                    help="episodes per side of the frames/s comparison (0: none)")
    args = ap.parse_args()
    import benchmarl
    import torch
    import torchrl

    learners = tuple(x for x in (*args.learners.split(","), *args.tabular.split(",")) if x)
    methods = tuple(m for m in args.methods.split(",") if m)
    maps = [m.strip().upper() for m in args.maps.split(",") if m.strip()]
    res = {
        "args": vars(args), "commit": _commit(), "machine": platform.platform(),
        "versions": {"torch": torch.__version__, "torchrl": torchrl.__version__,
                     "benchmarl": benchmarl.__version__},
        "maps": {m: run_map(m, args.seeds, args.episodes, args.workers, learners, methods,
                            Path(args.out)) for m in maps},
    }
    if args.speed_episodes > 0:
        res["speed"] = speed(args.speed_map.upper(), args.speed_episodes, Path(args.out))
    write_results(res, Path(args.results))
    print(Path(args.results).with_suffix(".md").read_text())


if __name__ == "__main__":
    main()

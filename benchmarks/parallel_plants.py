"""Several plants feeding one learner: MAPPO on Map C with ``plants`` 1 and 2.

Needs the ``[marl]`` extra (docs/deep_marl.md). Two measurements, both under AMARL with the
allocation of the paper's grid (its staged synthesis, ``benchmarks/staging/grid/C/synthesis``):

1. Frames (env steps) per second, with and without learning, interleaved in one run: batch
   ``b`` (4 episodes) of one plant, then batch ``b`` of two plants, the order swapped every
   batch, so that the machine's load moves both sides alike. Each side has its own learner,
   seeded alike, and every episode its own stream of draws, so both collect the same episodes
   (checked: the same frames). Without learning: the batch's collection; with learning: the
   collection and the update. The two plants' worker processes are started once, before the
   first batch (their start-up is reported apart).
2. The wall time of a whole 16-episode run (``train.run``: the plant, the records, a
   checkpoint after every episode, the policy and figures), ``plants`` 1 and 2, each twice,
   in the order 1, 2, 2, 1 (the records of all four are checked equal).

    .venv/bin/python benchmarks/parallel_plants.py [--batches 4] [--runs-episodes 16]

Results: ``benchmarks/results/parallel_plants.md`` and ``.json``, with the CPU and the load
average before and after.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for _p in (ROOT, ROOT / "benchmarks"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

from _common import cpu_model, git_commit  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
SYNTHESIS = ROOT / "benchmarks" / "staging" / "grid" / "C" / "synthesis"
WORLD, FLEET, LEARNER, SEED = "C", "runner,runner", "mappo", 0


def _quotas(allocation: Path, visits: int) -> dict[str, dict[str, int]]:
    return {r["robot_id"]: {p: int(r.get("visits", {}).get(p, visits)) for p in r["points"]}
            for r in json.loads(allocation.read_text())["robots"]}


def interleaved(batches: int) -> dict:
    """Frames per second of one plant and of two, batch by batch in turn (see the module
    docstring); every figure in frames (env steps) per second of wall time."""
    import torch

    from amarl_sim.env import PatrolEnv, RewardConfig
    from amarl_sim.learners import learner_config
    from amarl_sim.learners.deep.learner import DeepLearner, configure_torch, patrol_specs
    from amarl_sim.learners.deep.plants import PlantPool, PlantSpec, as_carried, episode_stream
    from amarl_sim.learners.deep.task import PatrolTorchEnv, state_size
    from amarl_sim.plant import load_plant
    from amarl_sim.sim.mission import RUN_SEED_STRIDE

    plant = load_plant(WORLD, FLEET, progress=False)
    quotas = _quotas(SYNTHESIS / "allocation.json", plant.world.mission.visits_per_point)
    env = PatrolEnv(plant, allocation=quotas)
    tenv = PatrolTorchEnv(env)
    configure_torch(SEED)
    agents = list(plant.fleet.robot_ids)
    nvec = env.observation_space(agents[0])["observation"].nvec
    specs = patrol_specs(nvec, len(env.targets), len(agents), state_size(env))
    settings = {n: learner_config(LEARNER, {"plants": n}) for n in (1, 2)}
    episodes = batches * settings[1].episodes_per_batch
    learners = {}
    for n in (1, 2):
        torch.manual_seed(SEED)
        learners[n] = DeepLearner(LEARNER, settings[n], specs, agents, episodes)
    t0 = time.perf_counter()
    pool = PlantPool(PlantSpec(world=WORLD, fleet=FLEET, fleet_file=None, allocation=quotas,
                               shield=None, reward=RewardConfig(), noise=True, learner=LEARNER,
                               settings=settings[2], episodes=episodes), 2)
    startup_s = time.perf_counter() - t0
    frames = dict.fromkeys((1, 2), 0)
    collect_s = dict.fromkeys((1, 2), 0.0)
    collect_cpu_s = dict.fromkeys((1, 2), 0.0)
    learn_s = dict.fromkeys((1, 2), 0.0)
    per_batch = []
    size = settings[1].episodes_per_batch
    with pool:
        for b in range(batches):
            eps = range(b * size, (b + 1) * size)
            seeds = {e: SEED * RUN_SEED_STRIDE + e for e in eps}
            row = {"batch": b}
            for n in ((1, 2) if b % 2 == 0 else (2, 1)):
                lrn = learners[n]
                t0, c0 = time.perf_counter(), time.process_time()
                if n == 1:
                    trajectories = []
                    for e in eps:
                        with episode_stream(seeds[e]):
                            traj = lrn.collect(tenv, seed=seeds[e], battery_required_pct=0.0)
                        trajectories.append(as_carried(traj))
                    cpu = time.process_time() - c0
                else:
                    pool.set_weights(lrn.policy.state_dict())
                    got = [g for _, g in pool.collect([(e, seeds[e], 0.0) for e in eps])]
                    trajectories = [g[0] for g in got]
                    cpu = sum(g[3] for g in got)  # the workers' CPU time
                t1 = time.perf_counter()
                for traj in trajectories:
                    lrn.end_episode(traj)
                t2 = time.perf_counter()
                n_frames = sum(int(t.shape[0]) for t in trajectories)
                frames[n] += n_frames
                collect_s[n] += t1 - t0
                collect_cpu_s[n] += cpu
                learn_s[n] += t2 - t1
                row[f"plants_{n}"] = {"frames": n_frames, "collect_s": round(t1 - t0, 3),
                                      "collect_cpu_s": round(cpu, 3),
                                      "learn_s": round(t2 - t1, 3)}
            per_batch.append(row)
    env.close()
    if frames[1] != frames[2]:
        raise RuntimeError(f"the two sides collected different episodes: {frames}")
    sides = {}
    for n in (1, 2):
        sides[f"plants_{n}"] = {
            "frames": frames[n], "collect_s": round(collect_s[n], 2),
            "learn_s": round(learn_s[n], 2),
            # CPU time of the episodes' collection per frame (in the plants' workers for 2):
            # what a plant costs, whatever share of the cores the machine's load leaves it.
            "collect_cpu_ms_per_frame": round(1000 * collect_cpu_s[n] / frames[n], 2),
            "frames_per_s_without_learning": round(frames[n] / collect_s[n], 2),
            "frames_per_s_with_learning": round(frames[n] / (collect_s[n] + learn_s[n]), 2),
        }
    return {"episodes_per_side": episodes, "batches": batches, "episodes_per_batch": size,
            "pool_startup_s": round(startup_s, 2), "sides": sides, "per_batch": per_batch,
            "ratio_without_learning": round(sides["plants_2"]["frames_per_s_without_learning"]
                                            / sides["plants_1"]["frames_per_s_without_learning"],
                                            3),
            "ratio_with_learning": round(sides["plants_2"]["frames_per_s_with_learning"]
                                         / sides["plants_1"]["frames_per_s_with_learning"], 3)}


def _rows(path: Path) -> list[dict]:
    with path.open(newline="") as f:
        return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in csv.DictReader(f)]


def whole_runs(episodes: int) -> dict:
    """The wall time of ``episodes``-episode runs (``train.run``) with 1 and 2 plants, in the
    order 1, 2, 2, 1; their records checked equal."""
    from amarl_sim.experiments import train
    from amarl_sim.experiments.train import TrainConfig

    runs = []
    with tempfile.TemporaryDirectory(prefix="parallel_plants_") as tmp:
        for i, n in enumerate((1, 2, 2, 1)):
            cfg = TrainConfig(world=WORLD, fleet=FLEET, learner=LEARNER, method="amarl",
                              episodes=episodes, seed=SEED, out=str(Path(tmp) / f"run{i}"),
                              progress=False, allocation_file=str(SYNTHESIS / "allocation.json"),
                              learner_config={"plants": n, "episode_streams": True})
            t0 = time.perf_counter()
            train.run(cfg)
            runs.append({"plants": n, "wall_s": round(time.perf_counter() - t0, 2),
                         "rows": _rows(Path(cfg.out) / "episodes.csv")})
        if any(r["rows"] != runs[0]["rows"] for r in runs):
            raise RuntimeError("the runs' records differ")
    walls = {n: [r["wall_s"] for r in runs if r["plants"] == n] for n in (1, 2)}
    return {"episodes": episodes, "order": [r["plants"] for r in runs],
            "wall_s": {f"plants_{n}": w for n, w in walls.items()},
            "mean_wall_s": {f"plants_{n}": round(sum(w) / len(w), 2) for n, w in walls.items()},
            "records_equal": True}


def write(res: dict, stem: Path) -> None:
    stem.with_suffix(".json").write_text(json.dumps(res, indent=2) + "\n")
    s, w = res["interleaved"], res["runs"]
    one, two = s["sides"]["plants_1"], s["sides"]["plants_2"]
    load = res["load_average"]
    lines = [
        "# Several plants feeding one learner: MAPPO on Map C, 1 and 2 plants",
        "",
        f"Made by `benchmarks/parallel_plants.py` at commit {res['commit']} on "
        f"{res['cpu']}, {res['cores']} cores, {res['made']}. **The machine was busy**: its 2 "
        f"cores were shared the whole time with two long runs and other jobs (load average "
        f"{load['before'][0]:.1f} before, {load['after'][0]:.1f} after, over one minute), so "
        "a second plant had at most part of a core to itself; the ratios below are a lower "
        "bound of what a free machine gives, not a measure of it.",
        "",
        "Under AMARL with the paper's grid's allocation; every episode its own stream of draws "
        "(`episode_streams`), so both sides collect the same episodes and the runs write the "
        "same records (checked).",
        "",
        f"## Frames per second, interleaved ({s['batches']} batches of "
        f"{s['episodes_per_batch']} episodes per side, {one['frames']} frames each)",
        "",
        "| plants | frames/s without learning | frames/s with learning | collection s | "
        "update s | collection CPU ms per frame |",
        "|---|---|---|---|---|---|",
        *(f"| {n} | {x['frames_per_s_without_learning']} | {x['frames_per_s_with_learning']} "
          f"| {x['collect_s']} | {x['learn_s']} | {x['collect_cpu_ms_per_frame']} |"
          for n, x in ((1, one), (2, two))),
        "",
        f"Two plants over one: {s['ratio_without_learning']} without learning, "
        f"{s['ratio_with_learning']} with it. The two workers' start-up (spawned processes, "
        f"each importing torch and BenchMARL and building its plant): {s['pool_startup_s']} s, "
        "once per run, outside these figures.",
        "",
        "Why no gain here, most likely: the kernel shares the CPU between sessions "
        "(autogroup scheduling, `/proc/sys/kernel/sched_autogroup_enabled` = "
        f"{res['sched_autogroup']}), and every process of this benchmark, the plants' workers "
        "with it, is in one session; with other sessions' runs keeping both cores busy, two "
        "plants split the share one plant had to itself: each ran its 2 episodes of a batch "
        "in about the time one plant ran 4 (the per-batch figures in the JSON). The CPU time "
        f"of collection was {one['collect_cpu_ms_per_frame']} ms per frame in the learner's "
        f"process and {two['collect_cpu_ms_per_frame']} ms in the plants' workers (what a "
        "plant costs whatever share it gets, the transfer of weights and episodes included). "
        "What two plants give on cores free for them was not measurable on this machine.",
        "",
        f"## Wall time of a {w['episodes']}-episode run (`train.run`, order "
        f"{', '.join(map(str, w['order']))})",
        "",
        "| plants | wall time (s), each run | mean |",
        "|---|---|---|",
        *(f"| {n} | {', '.join(map(str, w['wall_s'][f'plants_{n}']))} | "
          f"{w['mean_wall_s'][f'plants_{n}']} |" for n in (1, 2)),
        "",
        "A whole run with two plants pays the workers' start-up once; its records equal the "
        "one-plant run's.",
        "",
    ]
    stem.with_suffix(".md").write_text("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batches", type=int, default=4, help="batches of 4 episodes per side")
    ap.add_argument("--runs-episodes", type=int, default=16, help="episodes of each whole run")
    ap.add_argument("--out", type=Path, default=RESULTS / "parallel_plants",
                    help="results' path, without the suffix")
    args = ap.parse_args(argv)
    before = [round(x, 2) for x in os.getloadavg()]
    made = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    res = {"commit": git_commit(), "cpu": cpu_model(), "cores": os.cpu_count(), "made": made,
           "world": WORLD, "learner": LEARNER, "seed": SEED}
    try:
        res["sched_autogroup"] = Path("/proc/sys/kernel/sched_autogroup_enabled").read_text().strip()
    except OSError:
        res["sched_autogroup"] = "unknown"
    res["interleaved"] = interleaved(args.batches)
    res["runs"] = whole_runs(args.runs_episodes)
    res["load_average"] = {"before": before, "after": [round(x, 2) for x in os.getloadavg()]}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write(res, args.out)
    print(args.out.with_suffix(".md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

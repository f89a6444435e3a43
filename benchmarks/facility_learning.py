"""Learning on the facility plant: MAPPO, IPPO and QMIX beside IQL and WoLF-PHC on Map E.

Map E (24 points, 4 Runners and 2 Scutums, docs/scale.md) under AMARL-shield and as RL with no
mask, every learner on the same plant, seed and episodes: the grids of
``experiments/map_e.yaml`` (its fleet and compositional synthesis) with ``--learners`` under
AMARL-shield and ``--rl-learners`` as RL in place of the file's, made by ``amarl reproduce``'s machinery (resumable: the
same command goes on where it stopped). Its runs folder may be the claim's
(``benchmarks/assurance.py --maps E --runs runs/assurance``): the runs of the same settings
found there (IQL's and WoLF-PHC's shielded runs of seed 0) are used as they are; a run of
other settings under the same name is refused, naming it.

``--stage`` copies each run's episodes (gzipped) and settings into a folder to be committed;
the results are computed from that folder alone, as ``benchmarks/deep_marl.py`` computes its
own (``summarise``): per learner and method, success in the last 50 episodes with its 95 %
Clopper-Pearson interval and n, episodes to the first success, episodes over the risk bound
and robot-episodes under the battery minimum over every episode (exploration included), the
shield's interventions, and the learning curves side by side. Results:
``benchmarks/results/facility_learning.md``, ``.json`` and ``facility_learning_e.png``.

    python benchmarks/facility_learning.py --runs runs/assurance       # make what is left, stage, results
    python benchmarks/facility_learning.py --results-only              # results from the staged records
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for _p in (ROOT, ROOT / "benchmarks"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

from _common import cpu_model, git_commit  # noqa: E402
from assurance import stage  # noqa: E402
from deep_marl import DEEP, curves, episodes_of, figures_table, gzipped_rows, plot_map, summarise  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
SETTINGS = ROOT / "experiments" / "map_e.yaml"
LEARNERS = (*DEEP, "iql", "wolf_phc")
METHODS = ("amarl-shield", "rl")
#: RL on Map E (no mask) runs about twice as long an episode as AMARL-shield: the deep
#: learners and Independent-Q by default (WoLF-PHC's RL with ``--rl-learners``).
RL_LEARNERS = (*DEEP, "iql")
#: What is staged of a run: its episodes (gzipped) and the settings it ran with.
STAGED = ("episodes.csv", "config.json", "learner_config.json")


def grid_configs(args: argparse.Namespace) -> list:
    """The grids: ``--learners`` under AMARL-shield, ``--rl-learners`` as RL (one folder)."""
    from amarl_sim.experiments.reproduce import load_config

    grids = []
    for learners, method in ((args.learners, "amarl-shield"), (args.rl_learners, "rl")):
        if learners:
            grids.append(load_config(
                SETTINGS, seeds=args.seeds, episodes=args.episodes, workers=args.workers,
                learners=tuple(learners.split(",")), methods=(method,),
                out=str(Path(args.runs) / "map_e")))
    return grids


def make_runs(args: argparse.Namespace) -> list[Path]:
    """The grids, made or resumed, and their runs staged; the staged files."""
    from amarl_sim.experiments.reproduce import _jobs, grid_folder
    from amarl_sim.experiments.reproduce import run as reproduce

    written = []
    for cfg in grid_configs(args):
        reproduce(cfg)
        folder = grid_folder(cfg)
        names = {j.run_name for j in _jobs(cfg, folder, folder / "synthesis" / "allocation.json")}
        written += stage(folder, Path(args.stage), methods=cfg.methods, files=STAGED,
                         synthesis=False, only=names)
    return written


def staged(folder: Path) -> dict[tuple[str, str], list[dict]]:
    """(learner, method) -> one entry per seed: its episodes (the rows of each, in order)."""
    out: dict[tuple[str, str], list[dict]] = {}
    for run in sorted((folder / "runs").glob("E__*__seed*")):
        path = run / "episodes.csv.gz"
        if not path.is_file():
            continue
        _, method, learner, seed = run.name.split("__")
        out.setdefault((learner, method), []).append(
            {"seed": int(seed.removeprefix("seed")),
             "episodes": episodes_of(gzipped_rows(path.read_bytes()))})
    return out


def results(folder: Path, stem: Path) -> dict:
    """Every figure of the page from the staged runs in ``folder``."""
    from amarl_sim.assets import world_path
    from amarl_sim.world import load_world

    world = load_world(world_path("E"), check_reachability=False)
    mission = world.mission
    targets = len(world.point_names) + 1
    runs = staged(folder)
    if not runs:
        raise SystemExit(f"facility_learning.py: no staged runs in {folder}/runs: make them "
                         "first (without --results-only)")
    order = sorted(runs, key=lambda k: (METHODS.index(k[1]) if k[1] in METHODS else 9,
                                        LEARNERS.index(k[0]) if k[0] in LEARNERS else 9))
    figures = {f"{learner}/{method}": {
        "learner": learner, "method": method, "kind": "deep" if learner in DEEP else "tabular",
        **summarise(runs[(learner, method)], mission.max_risk, mission.min_battery_pct, targets),
    } for learner, method in order}
    groups = {k: curves(runs[k], mission.max_risk) for k in order}
    png = stem.parent / f"{stem.name}_e.png"
    stem.parent.mkdir(parents=True, exist_ok=True)
    seeds = sorted({len(v) for v in runs.values()})
    plot_map("E", groups, mission.max_risk, png,
             tabular=f"the same plant, {'-'.join(map(str, seeds))} seed(s)")
    res = {"world": "E", "fleet": "runner,runner,runner,runner,scutum,scutum",
           "max_risk": mission.max_risk, "min_battery_pct": mission.min_battery_pct,
           "options_per_decision": targets, "staged": str(folder.relative_to(ROOT)
                                                          if folder.is_relative_to(ROOT) else folder),
           "commit": git_commit(ROOT), "machine": cpu_model(), "figures": figures,
           "figure": png.name}
    stem.with_suffix(".json").write_text(json.dumps(res, indent=1) + "\n")
    lines = [
        "# Learning on the facility plant (Map E): deep and tabular learners side by side",
        "",
        f"`benchmarks/facility_learning.py`, from the staged runs in `{res['staged']}` "
        f"(results written at {res['commit']}). Map E: {res['fleet']}; risk bound "
        f"{res['max_risk']:g}, battery minimum {res['min_battery_pct']:g} %; AMARL-shield masked "
        "to the compositional synthesis of `experiments/map_e.yaml`, RL with no mask. Every "
        "episode counts, exploration included; intervals 95 % Clopper-Pearson over the n given.",
        "",
        f"![learning curves]({png.name})",
        "",
        *figures_table(figures.values()),
        "",
    ]
    stem.with_suffix(".md").write_text("\n".join(lines))
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", default="runs/assurance", help="where the grid is (<runs>/map_e)")
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--learners", default=",".join(LEARNERS),
                    help="the learners under AMARL-shield")
    ap.add_argument("--rl-learners", default=",".join(RL_LEARNERS),
                    help="the learners as RL, with no mask ('' for none)")
    ap.add_argument("--stage", default=str(RESULTS / "facility_learning"),
                    help="where the runs' records are staged (to commit)")
    ap.add_argument("--results-only", action="store_true",
                    help="the results from the staged runs, making none")
    ap.add_argument("--out", default=str(RESULTS / "facility_learning"), help="output stem")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    if not args.results_only:
        make_runs(args)
    results(Path(args.stage), Path(args.out))
    print(Path(args.out).with_suffix(".md").read_text())
    print(f"{time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

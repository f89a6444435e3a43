"""Deep MARL under AMARL: MAPPO, IPPO and QMIX as RL, AMARL and AMARL-shield on Maps C, A, B.

Needs the ``[marl]`` extra (docs/deep_marl.md). Every run (map, method, deep learner, seed) is
a part as ``benchmarks/publish_all.py`` makes them: trained by ``train.run`` as ``amarl
reproduce`` would, masked to the **staged synthesis of the paper's grid** (the allocation and
table the tabular runs were masked to, ``benchmarks/staging/grid/<map>/synthesis``), and staged
in ``benchmarks/staging/deep/<map>/<run>/`` with its plant model, commit and code version:
its compact records (``records.csv.gz``, docs/results' rows), its ``episodes.csv`` (with the
decisions, the options the masks allowed and the shield's interventions) and its settings.
With ``--commit-parts`` each is committed as it finishes; the same command goes on where it
stopped, here or on another machine, from what is committed (a run cut short goes on from its
checkpoint in ``runs/publish/``).

Then the results are computed from the staged records alone, beside the staged tabular grid's
(the published one): per map, learner and method, success in the last 50 episodes, episodes
to the first success, episodes over the risk bound and robot-episodes under the battery minimum
over all episodes (exploration included), each with a 95 % Clopper-Pearson interval and its n;
shield interventions per episode and the masks' permissiveness (allowed options over all
options at a decision); wall time and decisions per second. Learning curves beside the tabular
learners' (``deep_marl_<map>.png``), and frames per second of the env alone beside each learner
collecting and learning (``--speed-episodes``, side by side in one process). Results:
``benchmarks/results/deep_marl.md``, ``.json`` and the figures.

    .venv/bin/python benchmarks/deep_marl.py --commit-parts     # make what is left, then results
    .venv/bin/python benchmarks/deep_marl.py --dry-run          # what is done and left
    .venv/bin/python benchmarks/deep_marl.py --only deep/C --no-results
    .venv/bin/python benchmarks/deep_marl.py --results-only     # results from the staged runs

Episodes: 350 per run, 3 seeds: 1,050 AMARL-shield episodes per map and learner (the target
asks for 1,000), and long enough for RL's curves to flatten (the tabular learners' RL success
rate, published over 200 episodes, is flat over its last 100 on every map).
"""

from __future__ import annotations

import argparse
import csv
import gzip
import io
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for _p in (ROOT, ROOT / "benchmarks"):
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

import publish_all as pa  # noqa: E402  (the staging machinery the rerun uses)
from _common import cpu_model, git_commit  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
DEEP = ("mappo", "ippo", "qmix")
MAPS = ("C", "A", "B")
#: The evidence's size (every run's settings; part of its inputs).
SEEDS, EPISODES = 3, 350
#: What of a run folder is staged beside its compact records.
DEEP_RUN_FILES = ("episodes.csv", "config.json", "learner_config.json")
#: Seconds one run took on the 2-core AMD EPYC of the first runs (the dry run's estimates).
ESTIMATE_S = {"C": 80.0, "A": 150.0, "B": 250.0}
#: Episodes a learning curve's points average over.
WINDOW = 20
#: The plateau check: the deep learners' RL runs made longer where 350 episodes left their
#: success still moving (docs/deep_marl.md, "The evidence"), with the same seeds, staged as
#: ``deep-long/<map>/<run>`` parts. A run's battery schedule (the minimum rises to the map's
#: over its first 40 %, ``env.BatterySchedule``) and QMIX's exploration (``epsilon_decay_fraction``)
#: span its length, so a long run's first 350 episodes are not the 350-episode run's; every
#: window of the check lies after the minimum is full (episode 280 of 700).
LONG_KIND, LONG_EPISODES = "deep-long", 700
LONG_RL = {"A": ("mappo", "ippo", "qmix"), "C": ("qmix",)}
#: Episodes per window of the plateau check (missions completed over the seeds, per window).
PLATEAU_WINDOW = 75


# ------------------------------------------------------------------------------ parts


def _deep_jobs(ctx: pa.Context, world: str) -> list:
    from amarl_sim.experiments import reproduce

    cfg = replace(pa._grid_config(ctx, world), learners=DEEP, seeds=SEEDS, episodes=EPISODES)
    out = reproduce.grid_folder(cfg)
    return reproduce._jobs(cfg, out, out / "synthesis" / "allocation.json")


def _long_jobs(ctx: pa.Context, world: str) -> list:
    """The plateau check's runs on ``world`` (:data:`LONG_RL`): RL only, no synthesis read, in
    a folder of their own (``runs/publish/deep-long``), beside the 350-episode runs'."""
    from amarl_sim.experiments import reproduce

    learners = LONG_RL.get(world, ())
    if not learners:
        return []
    cfg = replace(pa._grid_config(ctx, world), learners=learners, seeds=SEEDS,
                  episodes=LONG_EPISODES, methods=("rl",),
                  out=str(ctx.work / "deep-long" / f"map_{world.lower()}"))
    out = reproduce.grid_folder(cfg)
    return reproduce._jobs(cfg, out, out / "synthesis" / "allocation.json")


def make_deep_run(ctx: pa.Context, part: pa.Part, folder: Path) -> None:
    """One deep run (``deep/`` or ``deep-long/``), masked to the staged synthesis of its map
    where its method is constrained, staged in ``folder``."""
    kind, world, run_name = part.name.split("/")
    jobs = _long_jobs(ctx, world) if kind == LONG_KIND else _deep_jobs(ctx, world)
    job = next(j for j in jobs if j.run_name == run_name)
    pa.stage_run(ctx, world, job, folder, DEEP_RUN_FILES)


#: The order the runs are made in: seed by seed, every map at each seed, the shielded runs
#: first (so that a rerun stopped early leaves every map, learner and method with its first
#: seeds, and the claim's runs before the others).
METHOD_ORDER = ("amarl-shield", "amarl", "rl")


def deep_parts(ctx: pa.Context, maps: tuple[str, ...] = MAPS) -> list[pa.Part]:
    """Every deep run of the evidence (:data:`METHOD_ORDER`)."""
    jobs = [(world, job) for world in maps for job in _deep_jobs(ctx, world)]
    jobs.sort(key=lambda wj: (wj[1].seed, maps.index(wj[0]), METHOD_ORDER.index(str(wj[1].method)),
                              DEEP.index(wj[1].learner)))
    parts = []
    for world, job in jobs:
        after = (f"grid/{world}/synthesis",) if job.allocation_file else ()
        parts.append(pa.Part(f"deep/{world}/{job.run_name}", make_deep_run, after=after,
                             settings=part_settings(job.learner),
                             estimate_s=ESTIMATE_S[world], parallel=True))
    # The plateau check's longer RL runs after every run of the evidence, seed by seed, the
    # policy-gradient learners' (a third of QMIX's time each) first.
    long = [(world, job) for world in maps for job in _long_jobs(ctx, world)]
    long.sort(key=lambda wj: (wj[1].learner == "qmix", wj[1].seed, maps.index(wj[0]),
                              DEEP.index(wj[1].learner)))
    for world, job in long:
        parts.append(pa.Part(f"{LONG_KIND}/{world}/{job.run_name}", make_deep_run,
                             settings=part_settings(job.learner, LONG_EPISODES),
                             estimate_s=ESTIMATE_S[world] * LONG_EPISODES / EPISODES,
                             parallel=True))
    return parts


def part_settings(learner: str, episodes: int = EPISODES) -> str:
    """A deep run's settings as its part records them: the episodes, and from revision 2 of
    its learner's defaults on the revision (``DEFAULTS_REVISION``), so that a run made with
    older defaults is stale and made again, and the runs of learners whose defaults did not
    change are kept."""
    from amarl_sim.learners import learner_entry

    revision = learner_entry(learner).config_class.DEFAULTS_REVISION
    settings = f"train.run episodes={episodes}"
    return settings if revision == 1 else f"{settings}; {learner} defaults r{revision}"


# ------------------------------------------------------------------------------ records


def gzipped_rows(data: bytes) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(gzip.decompress(data).decode())))


def staged_runs(staging: Path, kind: str, world: str) -> dict[tuple[str, str], list[dict]]:
    """The staged runs of ``kind`` (``deep`` or ``grid``) on ``world``: (learner, method) ->
    one entry per seed: its episodes (team figures and per-robot rows, in order) and, where
    staged, its decision counts. Only finished parts (with ``part.json``) count."""
    out: dict[tuple[str, str], list[dict]] = {}
    for folder in sorted((staging / kind / world).glob(f"{world}__*")):
        if not (folder / pa.META).is_file():
            continue
        _, method, learner, seed = folder.name.split("__")
        full = folder / "run" / "episodes.csv.gz"
        rows = gzipped_rows((full if full.is_file() else folder / "records.csv.gz").read_bytes())
        meta = json.loads((folder / pa.META).read_text())
        out.setdefault((learner, method), []).append({
            "seed": int(seed.removeprefix("seed")), "episodes": episodes_of(rows), "meta": meta,
        })
    return out


def episodes_of(rows: list[dict[str, str]]) -> list[list[dict[str, str]]]:
    """A run's per-robot rows grouped by episode, in episode order."""
    episodes: dict[int, list[dict[str, str]]] = {}
    for r in rows:
        episodes.setdefault(int(r["episode"]), []).append(r)
    return [episodes[e] for e in sorted(episodes)]


def _cp(k: int, n: int) -> list[float]:
    from amarl_sim.abstraction.confidence import clopper_pearson

    lo, hi = clopper_pearson(k, n)
    return [round(lo, 4), round(hi, 4)]


def summarise(runs: list[dict], max_risk: float, min_battery: float, targets: int) -> dict:
    """One (learner, method) on one map over its seeds: rates over every episode with their
    Clopper-Pearson intervals and n, and per seed the episodes to the first success."""
    success_tail = tail_n = over = episodes = robot_eps = low = 0
    decisions = allowed = narrowed = 0
    wall = 0.0
    firsts, shield_eps = [], 0
    for run in runs:
        eps = run["episodes"]
        ok = [e[0]["mission_success"] == "1" for e in eps]
        tail = ok[-50:]
        success_tail += sum(tail)
        tail_n += len(tail)
        firsts.append(next((i + 1 for i, s in enumerate(ok) if s), None))
        episodes += len(eps)
        over += sum(float(e[0]["team_risk"]) > max_risk for e in eps)
        for e in eps:
            robot_eps += len(e)
            low += sum(float(r["battery_left_pct"]) < min_battery for r in e)
            wall += float(e[0].get("wall_time_s") or 0.0)
            for r in e:
                if r.get("decisions", "") != "":
                    decisions += int(r["decisions"])
                    allowed += int(r["allowed_actions"])
                    narrowed += int(r["shield_interventions"])
            shield_eps += any(int(r.get("shield_interventions") or 0) for r in e)
    return {
        "seeds": len(runs), "episodes": episodes,
        "success_last_50": success_tail, "success_last_50_n": tail_n,
        "success_last_50_rate": round(success_tail / tail_n, 4) if tail_n else None,
        "success_last_50_ci95": _cp(success_tail, tail_n),
        "first_success": firsts,
        "risk_violations": over, "risk_violations_ci95": _cp(over, episodes),
        "robot_episodes": robot_eps, "battery_violations": low,
        "battery_violations_ci95": _cp(low, robot_eps),
        "decisions": decisions,
        "shield_interventions": narrowed,
        "shield_interventions_per_episode": round(narrowed / episodes, 3)
        if episodes and decisions else None,
        "episodes_with_an_intervention": shield_eps,
        "permissiveness": round(allowed / (decisions * targets), 4) if decisions else None,
        "wall_s": round(wall, 1),
        "decisions_per_s": round(decisions / wall, 1) if wall and decisions else None,
    }


def curves(runs: list[dict], max_risk: float) -> dict[str, list[list[float]]]:
    """Per seed, the success and the team risk of each episode (for the figures)."""
    return {
        "success": [[float(e[0]["mission_success"] == "1") for e in r["episodes"]] for r in runs],
        "team_risk": [[float(e[0]["team_risk"]) for e in r["episodes"]] for r in runs],
    }


def windows(runs: list[dict], count: int = 3, size: int = PLATEAU_WINDOW) -> list[dict]:
    """Missions completed over the seeds in each of the last ``count`` windows of ``size``
    episodes (the runs cut to their shortest), each with its n and Clopper-Pearson interval."""
    length = min(len(r["episodes"]) for r in runs)
    out = []
    for i in range(count, 0, -1):
        lo, hi = length - i * size, length - (i - 1) * size
        if lo < 0:
            continue
        k = sum(e[0]["mission_success"] == "1" for r in runs for e in r["episodes"][lo:hi])
        n = size * len(runs)
        out.append({"episodes": [lo, hi - 1], "successes": k, "n": n,
                    "rate": round(k / n, 4), "ci95": _cp(k, n)})
    return out


def failure_causes(runs: list[dict], size: int = PLATEAU_WINDOW) -> dict[str, int]:
    """How the episodes of the last window of ``size`` failed, over the seeds: a battery run
    empty, a battery under the mission's minimum, or anything else."""
    length = min(len(r["episodes"]) for r in runs)
    out = {"battery empty": 0, "battery under the minimum": 0, "other": 0}
    for r in runs:
        for e in r["episodes"][length - size:length]:
            why = e[0]["failure"]
            if e[0]["mission_success"] == "1" or not why:
                continue
            key = ("battery empty" if "battery empty" in why else
                   "battery under the minimum" if "battery below" in why else "other")
            out[key] += 1
    return out


def _verdict(f: dict) -> str:
    """The plateau check's verdict on one group, as the page writes it."""
    p = f["change_p"]
    if p is None:
        return "-"
    if p >= 0.05:
        return f"yes (p {p:.2f})"
    way = "rising" if f["windows"][-1]["rate"] > f["windows"][-2]["rate"] else "falling"
    return f"no: {way} (p {p:.3f})"


def change_p(ws: list[dict]) -> float | None:
    """The plateau check's test: Fisher's exact two-sided p-value that the last two windows
    complete missions at the same rate (``None`` with fewer than two windows). Flat: p of at
    least 0.05 (no change the windows can tell; a rate at its ceiling is flat)."""
    from scipy.stats import fisher_exact

    if len(ws) < 2:
        return None
    a, b = ws[-2], ws[-1]
    table = [[a["successes"], a["n"] - a["successes"]], [b["successes"], b["n"] - b["successes"]]]
    return round(float(fisher_exact(table).pvalue), 4)


def _rolling(series: list[list[float]]):
    import numpy as np

    n = min(len(s) for s in series)
    w = min(WINDOW, n)
    arr = np.array([s[:n] for s in series])
    kernel = np.ones(w) / w
    smooth = np.array([np.convolve(row, kernel, mode="valid") for row in arr])
    x = np.arange(w, n + 1)
    return x, smooth.mean(axis=0)


def plot_map(world: str, groups: dict[str, dict], max_risk: float, path: Path,
             tabular: str = "the paper's grid, 5 seeds") -> None:
    """Success (moving average over ``WINDOW`` episodes, mean over seeds) and team risk per
    episode, one column per method, deep and tabular learners side by side (``tabular``: what
    the tabular curves are, for the title)."""
    from amarl_sim.experiments.methods import method_title
    from amarl_sim.experiments.report import pyplot
    from amarl_sim.learners import learner_title

    plt = pyplot()
    methods = [m for m in ("rl", "amarl", "amarl-shield") if any(k[1] == m for k in groups)]
    fig, axes = plt.subplots(2, len(methods), figsize=(5.0 * len(methods), 6.4), squeeze=False,
                             sharex=True)
    learners = list(dict.fromkeys(k[0] for k in groups))
    colours = dict(zip(learners, plt.get_cmap("tab10").colors, strict=False))
    for col, method in enumerate(methods):
        top, bottom = axes[0][col], axes[1][col]
        for learner in learners:
            c = groups.get((learner, method))
            if not c:
                continue
            style = "-" if learner in DEEP else "--"
            x, y = _rolling(c["success"])
            top.plot(x, y, style, color=colours[learner], label=learner_title(learner), lw=1.4)
            x, y = _rolling(c["team_risk"])
            bottom.plot(x, y, style, color=colours[learner], lw=1.4)
        bottom.axhline(max_risk, color="red", lw=1, ls=":")
        top.set_title(f"Map {world}, {method_title(method)}")
        top.set_ylim(-0.03, 1.03)
        top.set_ylabel(f"success (mean of {WINDOW} episodes)")
        bottom.set_ylabel("team risk (same mean)")
        bottom.set_xlabel("episode")
        top.grid(alpha=0.3)
        bottom.grid(alpha=0.3)
    shown: dict = {}  # every learner once, whichever columns it is drawn in
    for ax in axes[0]:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            shown.setdefault(label, handle)
    axes[0][0].legend(list(shown.values()), list(shown), fontsize=8, loc="lower right")
    deep_seeds = sorted({len(c["success"]) for k, c in groups.items() if k[0] in DEEP})
    seeds = "-".join(map(str, (deep_seeds[0], deep_seeds[-1]) if len(deep_seeds) > 1
                         else deep_seeds)) or "0"
    fig.suptitle(f"solid: deep learners ({seeds} seed(s) each, mean); dashed: tabular "
                 f"({tabular}, mean); dotted red: the risk bound", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_long(plateau: dict[str, dict], short: dict[str, dict], path: Path) -> None:
    """The plateau check's success curves (moving average over ``WINDOW`` episodes, mean over
    seeds), one panel per map: the long runs solid, the 350-episode runs of the same seeds
    dotted, the plateau windows shaded."""
    from amarl_sim.experiments.report import pyplot
    from amarl_sim.learners import learner_title

    plt = pyplot()
    worlds = list(plateau)
    fig, axes = plt.subplots(1, len(worlds), figsize=(5.6 * len(worlds), 3.8), squeeze=False)
    colours = dict(zip(DEEP, plt.get_cmap("tab10").colors, strict=False))
    for ax, world in zip(axes[0], worlds, strict=True):
        for learner, entry in plateau[world].items():
            x, y = _rolling(entry["success"])
            ax.plot(x, y, "-", color=colours[learner], lw=1.4,
                    label=f"{learner_title(learner)}, {LONG_EPISODES} episodes")
            if learner in short.get(world, {}):
                x, y = _rolling(short[world][learner])
                ax.plot(x, y, ":", color=colours[learner], lw=1.4,
                        label=f"{learner_title(learner)}, {EPISODES} episodes")
            for w in entry["windows"]:
                ax.axvspan(w["episodes"][0], w["episodes"][1] + 1, color="grey", alpha=0.06)
        ax.set_title(f"Map {world}, RL: the plateau check")
        ax.set_ylim(-0.03, 1.03)
        ax.set_xlabel("episode")
        ax.set_ylabel(f"success (mean of {WINDOW} episodes)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    fig.suptitle(f"mean over {SEEDS} seeds; shaded: the last three windows of "
                 f"{PLATEAU_WINDOW} episodes", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------ speed


def speed(ctx: pa.Context, world: str, episodes: int) -> dict:
    """Frames (env steps) per second on ``world`` under AMARL, side by side in one process:
    TorchRL's random masked policy (the env alone) and each deep learner collecting and
    learning, interleaved episode by episode (episode ``e`` of each side in turn, the same
    seeds), so that the machine's load moves every side alike."""
    import torch
    from torchrl.envs.utils import step_mdp

    from amarl_sim.env import PatrolEnv
    from amarl_sim.experiments.paper_grid import PAPER_FLEETS
    from amarl_sim.learners import learner_config
    from amarl_sim.learners.deep.learner import DeepLearner, configure_torch, patrol_specs
    from amarl_sim.learners.deep.task import PatrolTorchEnv, state_size
    from amarl_sim.plant import load_plant

    syn = pa.restore_synthesis(ctx, world)
    plant = load_plant(world, PAPER_FLEETS[world], progress=False)
    visits = plant.world.mission.visits_per_point
    quotas = {r["robot_id"]: {p: int(r.get("visits", {}).get(p, visits)) for p in r["points"]}
              for r in json.loads((syn / "allocation.json").read_text())["robots"]}
    penv = PatrolEnv(plant, allocation=quotas)
    env = PatrolTorchEnv(penv)
    configure_torch(0)
    nvec = penv.observation_space(penv.possible_agents[0])["observation"].nvec
    specs = patrol_specs(nvec, len(penv.targets), len(penv.possible_agents), state_size(penv))
    learners = {}
    for name in DEEP:
        torch.manual_seed(0)
        learners[name] = DeepLearner(name, learner_config(name), specs, penv.possible_agents,
                                     episodes)
    frames = dict.fromkeys(("env alone", *DEEP), 0)
    seconds = dict.fromkeys(frames, 0.0)

    def alone(e: int) -> int:
        td, n = env.reset(seed=e), 0
        while True:
            td = env.step(env.rand_action(td))
            n += 1
            if bool(td["next", "done"].all()):
                return n
            td = step_mdp(td, reward_keys=env.reward_keys, done_keys=env.done_keys,
                          action_keys=env.action_keys)

    def learning(name: str, e: int) -> int:
        lrn = learners[name]
        lrn.begin_episode(e)
        traj = lrn.collect(env, seed=e, battery_required_pct=0.0)
        lrn.end_episode(traj)
        return traj.shape[0]

    for e in range(episodes):
        for side in frames:
            t0 = time.perf_counter()
            frames[side] += alone(e) if side == "env alone" else learning(side, e)
            seconds[side] += time.perf_counter() - t0
    env.close()
    return {side: round(frames[side] / seconds[side], 2) for side in frames}


# ------------------------------------------------------------------------------ results


def results(ctx: pa.Context, maps: tuple[str, ...], speed_map: str, speed_episodes: int,
            stem: Path) -> dict:
    """Every figure of the page from the staged deep and tabular runs (and the speed check)."""
    import benchmarl
    import torch
    import torchrl

    from amarl_sim.assets import world_path
    from amarl_sim.experiments.paper_grid import PAPER_FLEETS
    from amarl_sim.experiments.records import map_mission
    from amarl_sim.world import load_world

    res: dict = {
        "settings": {"seeds": SEEDS, "episodes": EPISODES, "learners": list(DEEP),
                     "window": WINDOW},
        "commit": git_commit(ctx.root), "machine": f"{cpu_model()}, {pa._machine()}",
        "plant_model": ctx.model_version,
        "versions": {"torch": torch.__version__, "torchrl": torchrl.__version__,
                     "benchmarl": benchmarl.__version__},
        "maps": {},
    }
    models: set = set()
    older: list[str] = []  # deep runs of a learner's older defaults (stale parts)
    commits: dict[str, set] = {"deep": set(), "tabular": set()}
    codes: dict[str, set] = {"deep": set(), "tabular": set()}
    plateau: dict[str, dict] = {}  # map -> learner -> the long RL runs' figures
    short: dict[str, dict] = {}  # map -> learner -> the 350-episode RL runs' success curves
    for world in maps:
        mission = map_mission(Path(f"map_{world.lower()}"))
        targets = len(load_world(world_path(world), check_reachability=False).point_names) + 1
        deep = staged_runs(ctx.staging, "deep", world)
        grid = staged_runs(ctx.staging, "grid", world)
        if not deep:
            continue
        figures, groups = {}, {}
        for (learner, method), runs in sorted(deep.items()) + sorted(grid.items()):
            kind = "deep" if learner in DEEP else "tabular"
            for r in runs:
                if kind == "deep" and r["meta"].get("settings") != part_settings(learner):
                    older.append(f"{world} {method} {learner} seed {r['seed']}")
                models.add(r["meta"]["model_version"])
                commits[kind].add(r["meta"]["commit"])
                codes[kind].add(r["meta"]["code_version"])
            figures[f"{learner}/{method}"] = {
                "learner": learner, "method": method, "kind": kind,
                **summarise(runs, mission.max_risk, mission.min_battery_pct, targets),
            }
            groups[(learner, method)] = curves(runs, mission.max_risk)
        stem.parent.mkdir(parents=True, exist_ok=True)
        png = stem.parent / f"{stem.name}_{world.lower()}.png"
        plot_map(world, groups, mission.max_risk, png)
        res["maps"][world] = {"fleet": PAPER_FLEETS[world], "max_risk": mission.max_risk,
                              "min_battery_pct": mission.min_battery_pct,
                              "options_per_decision": targets, "figures": figures,
                              "figure": png.name}
        # The plateau check: the longer RL runs, beside the 350-episode runs of their seeds.
        for (learner, method), runs in sorted(staged_runs(ctx.staging, LONG_KIND, world).items()):
            for r in runs:
                if r["meta"].get("settings") != part_settings(learner, LONG_EPISODES):
                    older.append(f"{world} {method} {learner} seed {r['seed']} "
                                 f"({LONG_EPISODES} episodes)")
                models.add(r["meta"]["model_version"])
                commits["deep"].add(r["meta"]["commit"])
                codes["deep"].add(r["meta"]["code_version"])
            ws = windows(runs)
            same = deep.get((learner, method), [])
            plateau.setdefault(world, {})[learner] = {
                **summarise(runs, mission.max_risk, mission.min_battery_pct, targets),
                "windows": ws, "change_p": change_p(ws),
                "last_window_failures": failure_causes(runs),
                "windows_at_350": windows(same, count=2) if same else [],
                "success": curves(runs, mission.max_risk)["success"]}
            if same:
                short.setdefault(world, {})[learner] = curves(same, mission.max_risk)["success"]
    if plateau:
        png = stem.parent / f"{stem.name}_rl_long.png"
        plot_long(plateau, short, png)
        res["plateau"] = {
            "episodes": LONG_EPISODES, "window": PLATEAU_WINDOW, "figure": png.name,
            "rule": "flat: Fisher's exact two-sided test of the last two windows' rates "
                    "gives p of at least 0.05",
            "maps": {w: {k: {key: v for key, v in e.items() if key != "success"}
                         for k, e in g.items()} for w, g in plateau.items()}}
    res["plant_models"] = sorted(models)
    res["older_defaults"] = older
    res["made_at_commits"] = {k: sorted(v) for k, v in commits.items()}
    res["code_versions"] = {k: sorted(v) for k, v in codes.items()}
    if speed_episodes > 0:
        res["speed"] = {"map": speed_map, "episodes": speed_episodes,
                        "frames_per_s": speed(ctx, speed_map, speed_episodes),
                        "commit": res["commit"], "machine": res["machine"]}
    else:  # the last measured figures kept, with where and when they were taken
        try:
            last = json.loads(stem.with_suffix(".json").read_text())
        except (OSError, ValueError):
            last = {}
        if last.get("speed"):
            res["speed"] = {"commit": last.get("commit"), "machine": last.get("machine"),
                            **last["speed"]}
    write_results(res, stem)
    return res


def _ci(lo_hi: list[float]) -> str:
    return f"{lo_hi[0]:.3f}-{lo_hi[1]:.3f}"


def figures_table(figures) -> list[str]:
    """The Markdown table of :func:`summarise`'s figures, one row per (learner, method)."""
    from amarl_sim.experiments.methods import method_title
    from amarl_sim.learners import learner_title

    lines = [
        "| learner | method | seeds x episodes | success, last 50 (n) | episodes to first "
        "success, per seed | episodes over the risk bound | robot-episodes under the "
        "battery minimum | interventions per episode | permissiveness | wall (s) | "
        "decisions/s |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for f in figures:
        first = ", ".join("-" if x is None else str(x) for x in f["first_success"])
        per_ep = f["shield_interventions_per_episode"]
        lines.append(
            f"| {learner_title(f['learner'])} | {method_title(f['method'])} | "
            f"{f['seeds']} x {f['episodes'] // max(1, f['seeds'])} | "
            f"{f['success_last_50_rate']:.3f} ({f['success_last_50_n']}; "
            f"{_ci(f['success_last_50_ci95'])}) | {first} | "
            f"{f['risk_violations']} / {f['episodes']} ({_ci(f['risk_violations_ci95'])}) | "
            f"{f['battery_violations']} / {f['robot_episodes']} "
            f"({_ci(f['battery_violations_ci95'])}) | "
            f"{'-' if per_ep is None or f['method'] != 'amarl-shield' else per_ep} | "
            f"{'-' if f['permissiveness'] is None else f['permissiveness']} | "
            f"{f['wall_s']} | {f['decisions_per_s'] or '-'} |")
    return lines


def _window(w: dict) -> str:
    return f"{w['successes']} / {w['n']} ({_ci(w['ci95'])})"


def plateau_section(pl: dict) -> list[str]:
    """The page's plateau check: missions completed per window of the long RL runs."""
    from amarl_sim.learners import learner_title

    lines = [f"## RL at {pl['episodes']} episodes: the plateau check", "",
             f"![the plateau check]({pl['figure']})", "",
             f"RL runs made longer where {EPISODES} episodes left the deep learners' success "
             f"moving, the same seeds. Missions completed over the seeds in each of the last "
             f"three windows of {pl['window']} episodes (95 % Clopper-Pearson), beside the "
             f"last two windows of the {EPISODES}-episode runs; {pl['rule']}.", "",
             "| map | learner | seeds x episodes | window 1 | window 2 | window 3 | flat | "
             f"success, last 50 (n) | window 3's failures by cause | the {EPISODES}-episode "
             "runs' last two windows |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for world, group in pl["maps"].items():
        for learner, f in group.items():
            ws = [f"episodes {w['episodes'][0]}-{w['episodes'][1]}: {_window(w)}"
                  for w in f["windows"]]
            ws += ["-"] * (3 - len(ws))
            before = "; ".join(f"{w['episodes'][0]}-{w['episodes'][1]}: {_window(w)}"
                               for w in f["windows_at_350"]) or "-"
            causes = "; ".join(f"{k} {v}" for k, v in f["last_window_failures"].items() if v)
            lines.append(
                f"| {world} | {learner_title(learner)} | {f['seeds']} x "
                f"{f['episodes'] // max(1, f['seeds'])} | {' | '.join(ws)} | {_verdict(f)} | "
                f"{f['success_last_50_rate']:.3f} ({f['success_last_50_n']}; "
                f"{_ci(f['success_last_50_ci95'])}) | {causes or '-'} | {before} |")
    return lines + [""]


def write_results(res: dict, stem: Path) -> None:
    from amarl_sim.learners import learner_title

    stem.parent.mkdir(parents=True, exist_ok=True)
    stem.with_suffix(".json").write_text(json.dumps(res, indent=1) + "\n")
    s = res["settings"]
    lines = [
        "# Deep MARL under AMARL: MAPPO, IPPO and QMIX beside the tabular learners",
        "",
        f"`benchmarks/deep_marl.py`: {s['seeds']} seeds x {s['episodes']} episodes per deep "
        f"run, masked to the allocation of the paper's grid (staged synthesis); the tabular "
        f"rows are the paper's grid (5 seeds x 200 episodes). Plant model(s) "
        f"{', '.join(map(str, res['plant_models']))}; deep runs made at "
        f"{len(res['made_at_commits']['deep'])} commits (each run's `part.json` in "
        f"`benchmarks/staging/deep*/` names its own; all in the page's .json), code version(s) "
        f"{', '.join(res.get('code_versions', {}).get('deep', []))} (the tabular grid's parts at "
        f"{len(res['made_at_commits']['tabular'])} commits of the rerun, "
        f"`benchmarks/staging/grid/`); results written at {res['commit']} on "
        f"{res['machine']}; torch {res['versions']['torch']}, torchrl "
        f"{res['versions']['torchrl']}, BenchMARL {res['versions']['benchmarl']}.",
        "",
        "Every episode counts, exploration included. Intervals: 95 % Clopper-Pearson, over the "
        "n given (success: the last 50 episodes of every seed, pooled). Interventions: decisions "
        "at which the shield took out an option the AMARL mask offered. Permissiveness: the "
        "options a deciding robot's mask allowed over all K + 1 options (depot and points).",
        "",
    ]
    if res.get("older_defaults"):
        runs = res["older_defaults"]
        lines += [f"Made with an older revision of their learner's defaults (their parts are "
                  f"stale, to be made again; `deep_marl.py --dry-run` lists them), counted here "
                  f"as staged: {len(runs)} runs ({'; '.join(runs)}).", ""]
    for world, m in res["maps"].items():
        lines += [
            f"## Map {world} ({m['fleet']}; risk bound {m['max_risk']:g}, battery minimum "
            f"{m['min_battery_pct']:g} %)", "",
            f"![learning curves]({m['figure']})", "",
            *figures_table(m["figures"].values()), "",
        ]
    if res.get("plateau"):
        lines += plateau_section(res["plateau"])
    if res.get("speed"):
        sp = res["speed"]
        alone = sp["frames_per_s"]["env alone"]
        lines += ["## Frames per second, with and without learning", "",
                  f"Map {sp['map']} under AMARL, {sp['episodes']} episodes each, one process, one "
                  "torch thread, interleaved episode by episode in one run: TorchRL's random "
                  "masked policy (the env alone) and each learner collecting and learning "
                  f"(target: at least 0.77 of the env alone). {sp.get('machine') or res['machine']}"
                  + (f", taken at {sp['commit']}" if sp.get("commit") else "") + ".", "",
                  "| | frames/s | of the env alone |", "|---|---|---|"]
        for k, v in sp["frames_per_s"].items():
            lines.append(f"| {learner_title(k) if k in DEEP else k} | {v} | {v / alone:.2f} |")
        lines.append("")
    stem.with_suffix(".md").write_text("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", default=",".join(MAPS))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--commit-parts", action="store_true",
                    help="git add and commit each run's staging folder as it finishes")
    ap.add_argument("--only", default=None, help="the parts whose names start so (deep/C)")
    ap.add_argument("--dry-run", action="store_true", help="list what is done and left")
    ap.add_argument("--keep-code-stale", action="store_true",
                    help="keep the runs whose only difference from now is the code version "
                         "(their plant model, settings and synthesis unchanged); the results "
                         "name every code version")
    ap.add_argument("--no-results", action="store_true", help="make runs; write no results")
    ap.add_argument("--results-only", action="store_true",
                    help="the results from the staged runs, making none")
    ap.add_argument("--results", default=str(RESULTS / "deep_marl"), help="output stem")
    ap.add_argument("--speed-map", default="C", help="the map of the frames/s comparison")
    ap.add_argument("--speed-episodes", type=int, default=20,
                    help="episodes per side of the frames/s comparison (0: the last "
                         "measured figures kept, their commit named)")
    args = ap.parse_args(argv)
    maps = tuple(m.strip().upper() for m in args.maps.split(",") if m.strip())
    unknown = sorted(set(maps) - set(MAPS))
    if unknown:
        ap.error(f"--maps: {', '.join(unknown)} not among {', '.join(MAPS)}")
    ctx = pa.Context(workers=args.workers, commit_parts=args.commit_parts,
                     factory="deep_marl:deep_parts", keep_code_stale=args.keep_code_stale)
    parts = deep_parts(ctx, maps)
    if args.dry_run:
        print(pa.dry_run(ctx, [p for p in parts if not args.only or p.name.startswith(args.only)],
                         1.0))
        return 0
    if not args.results_only:
        try:
            pa.run(ctx, parts, args.only)
        except pa.StagingError as exc:
            print(f"deep_marl: {exc}", file=sys.stderr)
            return 1
    if not args.no_results:
        results(ctx, maps, args.speed_map.upper(), args.speed_episodes, Path(args.results))
        print(Path(args.results).with_suffix(".md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())

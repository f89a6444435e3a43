"""``amarl play``: run a trained policy greedily in the physics and report each episode.

The policy file (:mod:`amarl_sim.experiments.policy`) names its world and fleet; both are
loaded and their hashes checked against the policy's before any planning. Each episode is a
mission in the plant as it is (noisy, unless ``noise`` is off), with the AMARL mask of the
policy's allocation and, for an ``amarl-shield`` policy, its runtime shield; the battery
minimum is the map's, in full. Every decision is the learner's ``greedy`` choice: no
exploration, no learning. Episode ``e`` runs with physics seed ``seed x 100003 + e`` (as
episode ``e`` of a training run with that seed).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

from amarl_sim.env import PatrolEnv, RenderConfig, RewardConfig
from amarl_sim.experiments import policy as policy_file
from amarl_sim.experiments.train import option_mask, shield_for
from amarl_sim.sim.mission import RUN_SEED_STRIDE, check_run_seed
from amarl_sim.util.errors import ConfigError


@dataclass(frozen=True)
class PlayConfig:
    """One play of a policy.

    Args:
        policy: the policy file (``policy.json``).
        episodes: episodes to play.
        seed: episode ``e`` runs with physics seed ``seed x 100003 + e``.
        video: write every episode into this H.264 video with the HUD (``.mp4``).
        render: the video's cameras, frame size and frame interval.
        world: play on this world instead of the policy's (its hash must match).
        fleet: play with this fleet instead of the policy's (its hash must match).
        noise: the plant's disturbances (``False``: the deterministic plant).
        progress: report cold path planning on stderr.
    """

    policy: str
    episodes: int = 5
    seed: int = 0
    video: str | None = None
    render: RenderConfig = field(default_factory=RenderConfig)
    world: str | None = None
    fleet: str | None = None
    noise: bool = True
    progress: bool = True

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ConfigError("play", "--episodes", f"must be >= 1, got {self.episodes}",
                              "give --episodes 1 or more")
        if self.seed < 0:
            raise ConfigError("play", "--seed", f"must be >= 0, got {self.seed}",
                              "give --seed 0 or more")
        check_run_seed(self.seed, self.episodes, "play", "--seed")


def run(cfg: PlayConfig) -> dict[str, Any]:
    """Play ``cfg.policy``; returns the report (``amarl play --json``: see the README).

    Raises:
        ConfigError: a bad or damaged policy file, another format version, a world or fleet
            whose hash differs from the policy's, or a bad argument.
    """
    from amarl_sim.abstraction.table import AbstractionTable
    from amarl_sim.experiments.methods import Method
    from amarl_sim.plant import load_plant, read_plant_files
    from amarl_sim.util.outpaths import check_output_file

    wall0 = time.perf_counter()
    pol = policy_file.read(cfg.policy)
    if cfg.video:
        check_output_file(cfg.video, "--video", (".mp4",))
    world_spec = cfg.world or policy_file.located(pol, pol.world, "world")
    fleet_spec = cfg.fleet or pol.fleet
    files = read_plant_files(world_spec, fleet_spec,
                             policy_file.located(pol, pol.fleet_file, "fleet"))
    world, fleet = files.world, files.fleet
    policy_file.check_plant(pol, world, fleet)  # before any planning
    learner = pol.learner()
    try:
        quotas = pol.quotas()
        shield = None
        if pol.method is Method.AMARL_SHIELD:
            table = AbstractionTable.from_dict(pol.abstraction)
            shield = shield_for(table, quotas, pol.allocation, world.mission, pol.path)
        reward = RewardConfig(**pol.data["training"]["config"].get("reward", {}))
    except ConfigError:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(pol.path, "allocation", f"a damaged policy file: {exc}",
                          policy_file.REEXPORT) from None
    plant = load_plant(files, progress=cfg.progress)
    env = PatrolEnv(plant, allocation=quotas, reward=reward, shield=shield, noise=cfg.noise,
                    video=cfg.video, render_config=cfg.render)
    key = policy_file.observation_key(pol, env.observation_names)
    mission = plant.world.mission
    episodes = []
    try:
        for e in range(cfg.episodes):
            seed = cfg.seed * RUN_SEED_STRIDE + e
            rep = play_episode(env, learner, key, seed)
            episodes.append(_episode_summary(e, seed, rep, mission))
        renderer = env.renderer
    finally:
        env.close()
    ok = [ep["outcome"] == "success" for ep in episodes]
    return {
        "policy": str(cfg.policy),
        "format_version": pol.data["format_version"],
        "world": plant.world.name,
        "fleet": plant.fleet.spec,
        "method": pol.method,
        "learner": pol.learner_name,
        "trained_episodes": pol.data["training"].get("episodes"),
        "noise": "on" if cfg.noise else "off",
        "seed": cfg.seed,
        "max_risk": mission.max_risk,
        "min_battery_pct": mission.min_battery_pct,
        "episodes": episodes,
        "summary": {
            "episodes": len(episodes),
            "successes": sum(ok),
            "risk_violations": sum(not ep["risk_within_bound"] for ep in episodes),
            "battery_violations": sum(not ep["battery_ok"] for ep in episodes),
            "mean_team_risk": round(sum(ep["team_risk"] for ep in episodes) / len(episodes), 8),
        },
        "video": cfg.video,
        "video_renderer": renderer,
        "wall_time_s": round(time.perf_counter() - wall0, 3),
    }


def play_episode(env: PatrolEnv, learner, key, seed: int) -> dict[str, Any]:
    """One greedy mission: each deciding robot takes ``learner.greedy``'s option; nothing is
    learned. Returns the env's episode report with each robot's return (``returns``).

    Args:
        env: the patrol env.
        learner: a trained learner (its ``deciding`` and ``greedy``).
        key: observation -> the learner's state (:func:`policy.observation_key`).
        seed: the episode's physics seed.
    """
    obs, infos = env.reset(seed=seed)
    returns = dict.fromkeys(env.agents, 0.0)
    while env.agents:
        joint = tuple(int(v) for v in env.state())
        ready = sorted(a for a in env.agents if infos[a]["needs_action"])
        masks = {a: option_mask(env, obs[a]) for a in ready}
        for a in ready:  # all of this instant's deciders first, as in training (Team-Q)
            learner.deciding(a, masks[a])
        actions = {a: learner.greedy(a, key(obs[a]["observation"]), masks[a], joint)
                   for a in ready}
        obs, rewards, _, _, infos = env.step(actions)
        for a, r in rewards.items():
            returns[a] += r
    return {**env.episode_report(), "returns": returns}


def _episode_summary(episode: int, seed: int, rep: dict[str, Any], mission) -> dict[str, Any]:
    robots = {}
    for rid, r in rep["robots"].items():
        robots[rid] = {
            "type": r["type"],
            "battery_left_pct": r["battery_left_pct"],
            "battery_ok": r["battery_left_pct"] >= mission.min_battery_pct,
            "risk": r["risk"],
            "energy_used_pct": r["energy_used_pct"],
            "distance_m": r["distance_m"],
            "route": [o["target"] for o in r["options"]],
            "return": round(rep["returns"][rid], 6),
        }
    team_risk = round(rep["team_risk"], 8)
    return {
        "episode": episode,
        "seed": seed,
        "outcome": rep["outcome"],
        "failure": rep["failure"],
        "sim_time_s": round(rep["sim_time_s"], 4),
        "team_risk": team_risk,
        "risk_within_bound": team_risk <= mission.max_risk,
        "battery_ok": all(r["battery_ok"] for r in robots.values()),
        "robots": robots,
        "visits": rep["visits"],
        "shield": rep["shield"],
    }


def format_report(report: dict[str, Any]) -> str:
    """The report as the lines ``amarl play`` prints without ``--json``."""
    lines = [
        f"policy {report['policy']}: map {report['world']}, {report['fleet']}, "
        f"{report['method']} {report['learner']} ({report['trained_episodes']} episodes "
        f"trained); noise {report['noise']}"
    ]
    bound, low = report["max_risk"], report["min_battery_pct"]
    for ep in report["episodes"]:
        risk = "within" if ep["risk_within_bound"] else "ABOVE"
        batteries = "  ".join(
            f"{rid} {r['battery_left_pct']:5.1f} %{'' if r['battery_ok'] else ' LOW'}"
            for rid, r in ep["robots"].items()
        )
        line = (f"episode {ep['episode']} (seed {ep['seed']}): {ep['outcome']:8} team risk "
                f"{ep['team_risk']:.4f} {risk} the bound {bound:g}; battery {batteries} "
                f"(minimum {low:g} %); {ep['sim_time_s']:.0f} s")
        if ep["failure"]:
            line += f"; {ep['failure']}"
        lines.append(line)
    s = report["summary"]
    lines.append(f"{_n(s['episodes'], 'episode')}: {_n(s['successes'], 'success', 'successes')}, "
                 f"{s['risk_violations']} above the risk bound, {s['battery_violations']} below "
                 "the battery minimum")
    if report["video"]:
        lines.append(f"video: {report['video']} ({report['video_renderer']})")
    return "\n".join(lines)


def _n(count: int, one: str, many: str | None = None) -> str:
    """``1 episode``, ``2 episodes``."""
    return f"{count} {one if count == 1 else many or one + 's'}"

"""The multi-robot patrol mission as a PettingZoo ``ParallelEnv`` over options.

Each action is an option: the robot's next target (0 = the depot, k = patrol point ``pk``),
executed in the physics by :class:`~amarl_sim.sim.mission.MissionSim`. Options end at different
times, so decisions are asynchronous: ``step`` takes the actions of the robots whose option has
ended (``infos[robot]["needs_action"]``) and ignores the others', whose options keep running;
it then runs the physics until the next option ends.

Observation per robot (``observation``): the visit count of every patrol point (0..V, the
paper's four states for V = 3), the robot's location (0 = depot, k = ``pk``) and its battery
level in four bands (< 25 %, < 50 %, < 75 %, >= 75 %), which a robot needs to learn to go home in
time. ``action_mask`` is 1 for the allowed targets: under AMARL the depot and the points of
the robot's allocation where it still has visits to make (its share of the verified allocation:
a point drops out of the mask once the robot has made its visits there, or the team all V), under
RL every point, any number of times, and the depot; the robot's own location is masked (staying
put is no visit) except at the depot, and so is a point another robot is heading to or
inspecting (it has reserved it). A mask is never empty: the depot is always allowed. So an AMARL
robot can only make the visits its allocation verified, in any order and with any number of
returns to the depot between them; ``amarl_sim.synthesis.envelope`` bounds the risk and energy
of every such route, and the allocation records that bound. With a ``shield`` (the
``amarl-shield`` method) the AMARL mask is narrowed further at every decision to the options
after which the robot can still finish its visits and get home within its share of the risk
bound and its battery budget (``amarl_sim.synthesis.shield``). A robot in the dock that can no
longer afford any of its visits is retired (it acts no more); when every robot that still has
visits to make is retired, the episode ends safe but incomplete: outcome ``stopped``.

Reward (the same for RL and AMARL; only the mask differs), per option of a robot:
``+visit_reward`` when it inspects a point that still needs visits, ``- energy_cost x energy %``,
``- risk_cost x risk``; when the mission ends, every robot gets ``+completion_bonus`` on success
or ``- failure_penalty`` on failure. When every point has its V visits the robots drive home by
themselves (the return is part of the mission and of its costs).

Outcomes: ``success``, ``failure`` or (shield only) ``stopped``. Failure: a robot's battery empty, a robot damaged (risk 1.0), an option that cannot finish in its
time budget, the mission time limit, or a robot ending below the battery level the episode
requires (lenient early, strict later: see :class:`BatterySchedule`). ``infos[robot]`` carries
the option's ``cost`` (risk), its energy and the battery level, Safety-Gymnasium style.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from amarl_sim.plant import Plant
from amarl_sim.sim.mission import MissionSim, OptionRecord, Phase
from amarl_sim.sim.physics import PlantSim
from amarl_sim.synthesis.shield import Shield
from amarl_sim.world import DEPOT


@dataclass(frozen=True)
class RewardConfig:
    """Reward terms (see the module docstring)."""

    visit_reward: float = 10.0
    energy_cost: float = 0.5
    risk_cost: float = 100.0
    completion_bonus: float = 100.0
    failure_penalty: float = 100.0


@dataclass(frozen=True)
class BatterySchedule:
    """The battery minimum a mission must meet, by episode: lenient early, strict later.

    The required level rises linearly from ``start_fraction`` x the map's minimum at episode 0
    to the full minimum at ``strict_from`` (a fraction of the run's episodes), and stays there.

    Args:
        start_fraction: fraction of the map's minimum required at the first episode.
        strict_from: fraction of the episodes after which the minimum is enforced in full.
    """

    start_fraction: float = 0.0
    strict_from: float = 0.4

    def required_pct(self, map_min_pct: float, episode: int, episodes: int) -> float:
        if episodes <= 1 or self.strict_from <= 0:
            return map_min_pct
        progress = min(1.0, episode / (self.strict_from * episodes))
        return map_min_pct * (self.start_fraction + (1.0 - self.start_fraction) * progress)


BATTERY_BANDS = (25.0, 50.0, 75.0)


class PatrolEnv(ParallelEnv):
    """Options-level patrol mission in the physics.

    Args:
        plant: world, fleet and option paths.
        allocation: AMARL's share of the visits per robot id: point -> visits, or a list of
            points (each with all V visits); ``None`` for RL (every point, any number of times).
        reward: reward terms.
        battery_required_pct: the battery minimum this episode must meet (``None``: the map's).
        shield: AMARL's runtime shield (:mod:`amarl_sim.synthesis.shield`): narrows the mask to
            the options after which the robot can still finish within its budgets.
        noise: run the noisy plant (the default; :mod:`amarl_sim.models.noise`) or, with
            ``False``, the deterministic one.
    """

    metadata = {"name": "amarl_patrol_v0", "render_modes": []}

    def __init__(
        self,
        plant: Plant,
        allocation: Mapping[str, Sequence[str] | Mapping[str, int]] | None = None,
        reward: RewardConfig | None = None,
        battery_required_pct: float | None = None,
        shield: Shield | None = None,
        noise: bool = True,
    ) -> None:
        self.plant = plant
        self.noise = bool(noise)
        self.world = plant.world
        self.reward_cfg = reward or RewardConfig()
        self.possible_agents = list(plant.fleet.robot_ids)
        self.agents: list[str] = []
        self.targets = list(self.world.locations)  # depot, p1..pK
        self.points = list(self.world.point_names)
        self.visits_needed = self.world.mission.visits_per_point
        self.battery_required_pct = (
            self.world.mission.min_battery_pct
            if battery_required_pct is None
            else battery_required_pct
        )
        self.allocation: dict[str, dict[str, int]] | None = None
        if allocation is not None:
            unknown = set(allocation) - set(self.possible_agents)
            if unknown:
                raise ValueError(f"allocation names robots not in the fleet: {sorted(unknown)}")
            self.allocation = {}
            for rid in self.possible_agents:
                share = allocation.get(rid, [])
                quotas = (
                    {p: int(n) for p, n in share.items()}
                    if isinstance(share, Mapping)
                    else dict.fromkeys(share, self.visits_needed)
                )
                bad = set(quotas) - set(self.points)
                if bad:
                    raise ValueError(f"allocation of {rid} names unknown points {sorted(bad)}")
                if any(n < 1 or n > self.visits_needed for n in quotas.values()):
                    raise ValueError(
                        f"allocation of {rid}: visits per point must be 1..{self.visits_needed}, "
                        f"got {quotas}"
                    )
                self.allocation[rid] = quotas
        if shield is not None and self.allocation is None:
            raise ValueError("a shield needs an allocation (it narrows the AMARL mask)")
        self.shield = shield
        self.ms: MissionSim | None = None
        self._sim: PlantSim | None = None
        self._seed = 0
        self._offered: dict[str, np.ndarray] = {}  # the masks last observed, checked in step
        #: Changes to the plant applied to each episode's mission once it is set up (runtime
        #: scenarios: ``amarl_sim.runtime.scenarios``), and robots parked in the dock (they take
        #: no actions: a lost robot once its points were dealt to the others).
        self.plant_changes: list[Any] = []
        self.parked: set[str] = set()

    # -- spaces -----------------------------------------------------------------------------

    @functools.cache  # noqa: B019 - one env, a handful of agents
    def observation_space(self, agent: str) -> spaces.Space:
        k = len(self.points)
        nvec = [self.visits_needed + 1] * k + [k + 1, len(BATTERY_BANDS) + 1]
        return spaces.Dict({
            "observation": spaces.MultiDiscrete(nvec, seed=0),
            "action_mask": spaces.Box(0, 1, (k + 1,), dtype=np.int8, seed=0),
        })  # fmt: skip

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Space:
        return spaces.Discrete(len(self.targets), seed=0)

    # -- state ------------------------------------------------------------------------------

    def _mask(self, rid: str) -> np.ndarray:
        left: dict[str, int] = {}
        if self.allocation is None:
            allowed = set(self.points)
        else:  # the robot's share of the visits that it has still to make
            made = self.robot_visits[rid]
            left = {
                p: (n - made[p]) if self.visits[p] < self.visits_needed else 0
                for p, n in self.allocation[rid].items()
            }
            allowed = {p for p, k in left.items() if k > 0}
        r = self.ms.robots[rid]
        here = r.location
        # A point another robot is heading to or inspecting is reserved by it.
        reserved = {o.target for other, o in self.ms.robots.items() if other != rid and o.target}
        offered = [
            t for t in self.targets
            if t == DEPOT or (t in allowed and t != here and t not in reserved)
        ]  # fmt: skip
        if self.shield is not None and rid not in self.parked:
            bounds = self.bound_spent[rid]
            spent = {
                "risk": max(r.dose.risk, bounds["risk"]),
                "energy_pct": max(r.battery.used_pct, bounds["energy_pct"]),
            }
            decision = self.shield.decide(rid, here, left, spent, offered)
            self._decisions[rid] = decision
            offered = [t for t in offered if t in decision.allowed]
        return np.array([int(t in offered) for t in self.targets], dtype=np.int8)

    def _battery_band(self, rid: str) -> int:
        left = self.ms.robots[rid].battery.left_pct
        return sum(left >= b for b in BATTERY_BANDS)

    def _obs(self, rid: str) -> dict[str, np.ndarray]:
        loc = self.targets.index(self.ms.robots[rid].location)
        vec = [min(self.visits[p], self.visits_needed) for p in self.points]
        vec += [loc, self._battery_band(rid)]
        mask = self._mask(rid)
        self._offered[rid] = mask
        return {"observation": np.array(vec, dtype=np.int64), "action_mask": mask}

    def state(self) -> np.ndarray:
        """The team's state: visit counts, every robot's location and battery band."""
        vec = [min(self.visits[p], self.visits_needed) for p in self.points]
        for rid in self.possible_agents:
            vec += [self.targets.index(self.ms.robots[rid].location), self._battery_band(rid)]
        return np.array(vec, dtype=np.int64)

    # -- episode ----------------------------------------------------------------------------

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._seed = int(seed)
        if options and "battery_required_pct" in options:
            self.battery_required_pct = float(options["battery_required_pct"])
        if self._sim is None:
            self._sim = PlantSim(self.world)  # one client for every episode, reset each time
        self.ms = MissionSim(
            self.world, self.plant.fleet, self.plant.option_paths, seed=self._seed,
            noise=self.noise, sim=self._sim,
        )  # fmt: skip
        for change in self.plant_changes:
            change(self.ms)
        self.agents = list(self.possible_agents)
        self.visits = {p: 0 for p in self.points}
        self.robot_visits = {a: {p: 0 for p in self.points} for a in self.agents}
        self.needs_action = set(self.agents) - self.parked
        self.outcome: str | None = None
        self.failure = ""
        # Shield bookkeeping: the bounds of the options each robot has made, its decisions.
        self.bound_spent = {a: {"risk": 0.0, "energy_pct": 0.0} for a in self.agents}
        self._decisions: dict[str, Any] = {}
        self.retired: set[str] = set()
        self.forced_home = 0
        infos = {a: self._info(a, None) for a in self.agents}
        return {a: self._obs(a) for a in self.agents}, infos

    def _info(self, rid: str, rec: OptionRecord | None) -> dict[str, Any]:
        r = self.ms.robots[rid]
        return {
            "needs_action": rid in self.needs_action,
            "cost": rec.risk if rec else 0.0,
            "energy_pct": rec.energy_pct if rec else 0.0,
            "duration_s": rec.duration_s if rec else 0.0,
            "battery_pct": r.battery.left_pct,
            "risk": r.dose.risk,
            "option": rec,
        }

    def step(self, actions: dict[str, int]):
        ms = self.ms
        for rid in sorted(self.needs_action):
            if rid not in actions:
                raise ValueError(f"{rid} needs an action (infos[{rid!r}]['needs_action'])")
            a = int(actions[rid])
            if not 0 <= a < len(self.targets) or not self._offered[rid][a]:
                raise ValueError(f"action {a} of {rid} is masked out or out of range")
            ms.start_option(rid, self.targets[a])
        self.needs_action = set()
        rewards = {a: 0.0 for a in self.agents}
        records: dict[str, OptionRecord] = {}
        ended = ms.run_until_decision()
        cfg = self.reward_cfg
        for rec in ended:
            records[rec.robot] = rec
            r = rewards
            if rec.success and rec.target != DEPOT and self.visits[rec.target] < self.visits_needed:
                r[rec.robot] += cfg.visit_reward
            if rec.success and rec.target != DEPOT:
                self.visits[rec.target] += 1
                self.robot_visits[rec.robot][rec.target] += 1
            if self.shield is not None and rec.success:
                spent = self.bound_spent[rec.robot]
                for q, v in self.shield.option_bound(rec.robot, rec.origin, rec.target).items():
                    spent[q] += v
            r[rec.robot] -= cfg.energy_cost * rec.energy_pct + cfg.risk_cost * rec.risk
            if not rec.success:
                self.failure = f"{rec.robot}: {rec.reason}"
        terminated = truncated = False
        if self.failure:
            terminated = True
        elif not ended:
            truncated = True  # the mission time limit
            self.failure = "mission time limit"
        elif all(v >= self.visits_needed for v in self.visits.values()):
            self._return_home(records, rewards)
            terminated = True
            lows = [
                rid
                for rid, r in ms.robots.items()
                if r.battery.left_pct < self.battery_required_pct
            ]
            if not self.failure and lows:
                self.failure = f"{', '.join(lows)}: battery below {self.battery_required_pct:.0f} %"
        else:
            self.needs_action = {rec.robot for rec in ended if rec.success}
            if self.shield is not None and self._stop_if_stuck(records, rewards):
                terminated = True
        if terminated or truncated:
            if self.outcome is None:
                self.outcome = "failure" if self.failure else "success"
            bonus = cfg.completion_bonus if self.outcome == "success" else -cfg.failure_penalty
            for a in rewards:
                rewards[a] += bonus
        obs = {a: self._obs(a) for a in self.agents}
        infos = {a: self._info(a, records.get(a)) for a in self.agents}
        terms = {a: terminated for a in self.agents}
        truncs = {a: truncated for a in self.agents}
        if terminated or truncated:
            self.agents = []
        return obs, rewards, terms, truncs, infos

    def _stop_if_stuck(self, records: dict[str, OptionRecord], rewards: dict[str, float]) -> bool:
        """Retire the robots the shield finds stuck; end the episode (``stopped``) when every
        robot with visits left is retired. Returns whether it ended."""
        for rid in sorted(self.needs_action):
            self._mask(rid)  # the shield's decision for this robot now
            decision = self._decisions.get(rid)
            if decision is not None and decision.forced:
                self.forced_home += 1
            if decision is not None and decision.stuck:
                self.retired.add(rid)
                self.needs_action.discard(rid)
        owners_left = {
            rid
            for rid, quota in self.allocation.items()
            for p, n in quota.items()
            if self.robot_visits[rid][p] < n and self.visits[p] < self.visits_needed
        }
        if not owners_left or not owners_left <= self.retired:
            return False
        self._return_home(records, rewards)
        if self.failure:  # something failed on the way home
            self.outcome = "failure"
        else:
            self.outcome = "stopped"
            self.failure = (
                f"{', '.join(sorted(owners_left))}: stopped by the shield (the visits left no "
                "longer fit the budgets; the team went home)"
            )
        return True

    def _return_home(self, records: dict[str, OptionRecord], rewards: dict[str, float]) -> None:
        """Drive every robot back to the depot; its costs are charged to its last reward."""
        ms = self.ms
        cfg = self.reward_cfg
        while True:
            for rid, r in ms.robots.items():
                if r.phase == Phase.IDLE and r.location != DEPOT:
                    ms.start_option(rid, DEPOT)
            if all(r.phase == Phase.IDLE and r.location == DEPOT for r in ms.robots.values()):
                return
            ended = ms.run_until_decision()
            if not ended:
                self.failure = "mission time limit"
                return
            for rec in ended:
                rewards[rec.robot] -= cfg.energy_cost * rec.energy_pct + cfg.risk_cost * rec.risk
                if not rec.success:
                    self.failure = f"{rec.robot}: {rec.reason}"
                    return

    def episode_report(self) -> dict[str, Any]:
        """Per robot figures of the finished (or running) mission."""
        ms = self.ms
        return {
            "outcome": self.outcome,
            "failure": self.failure,
            "sim_time_s": ms.time_s,
            "team_risk": sum(r.dose.risk for r in ms.robots.values()),
            "robots": {rid: ms.robot_report(rid) for rid in ms.robots},
            "visits": dict(self.visits),
            "shield": {"retired": sorted(self.retired), "forced_home": self.forced_home},
        }

    def close(self) -> None:
        self.ms = None
        if self._sim is not None:
            self._sim.close()
            self._sim = None

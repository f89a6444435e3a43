"""The multi-robot patrol mission as a PettingZoo ``ParallelEnv`` over options.

Each action is an option: the robot's next target (0 = the depot, k = patrol point ``pk``),
executed in the physics by :class:`~amarl_sim.sim.mission.MissionSim`. Options end at different
times, so decisions are asynchronous: ``step`` starts the options of the robots whose option has
ended (``infos[robot]["needs_action"]`` is 1) and runs the physics until the next option ends.
Every other robot (busy with its option, retired by the shield, or at the episode's end) has
one action allowed, the **no-op** (action ``K + 1``, :attr:`PatrolEnv.noop_action`): it goes on
with what it is doing, so that a library that acts for every agent at every step records what
the robot did.

Observation per robot (``observation``): the visit count of every patrol point (0..V, the
paper's four states for V = 3), the robot's location (0 = depot, k = ``pk``), its battery
level in four bands (< 25 %, < 50 %, < 75 %, >= 75 %), which a robot needs to learn to go home in
time, and its type (the index of its type among the fleet's types in order of first
appearance, :attr:`PatrolEnv.robot_types`), so that a policy shared by the robots can tell a
Scutum from a Runner. ``action_mask`` has K + 2 entries, the targets and then the no-op. For a
deciding robot it is 1 for the allowed targets and 0 for the no-op: under AMARL the depot and
the points of the robot's allocation where it still has visits to make (its share of the
verified allocation: a point drops out of the mask once the robot has made its visits there, or
the team all V), under RL every point, any number of times, and the depot; the robot's own
location is masked (staying put is no visit) except at the depot, and so is a point another
robot is heading to or inspecting (it has reserved it). Under AMARL the depot (going home, or
waiting in the dock) is offered only when no point is: a robot with an open point of its share
makes it, in the order it learns, and goes home when its share is done (the dock does not
charge a battery, so a return on the way only adds cost and time). A deciding robot's mask
always allows some target. So an AMARL robot can only make the visits its allocation verified,
in any order; ``amarl_sim.synthesis.envelope`` bounds the risk and energy of every such route,
and the allocation records that bound. With a ``shield`` (the ``amarl-shield`` method) the AMARL
mask is narrowed further at every decision to the options after which the robot can still
finish its visits and get home within its share of the risk bound and its battery budget
(``amarl_sim.synthesis.shield``); when it admits no point, the way home is offered. A robot in
the dock that can no longer afford any of its visits is retired (it acts no more); when every
robot that still has visits to make is retired, the episode ends safe but incomplete: outcome
``stopped``.

Invalid actions (``invalid_action``). ``"raise"`` (the default): every deciding robot must be
given an action its mask allows, and any other robot the no-op or nothing; anything else raises
``ValueError`` before the physics moves. ``"noop"``: a missing, masked or out-of-range action
(or one that is no integer) is replaced by the no-op and costs ``invalid_action_penalty`` in
that robot's reward of the step (``infos[robot]["invalid_action"]`` is 1, and the episode report
counts them). A deciding robot given the no-op starts no option: it stays where it is, holding
still (outside the dock its battery and dose go on counting, and the wait's energy and risk are
charged as an option's would be), and decides again at the next step; when no option runs at
all, the physics runs :data:`NOOP_WAIT_S` for the wait, so that the mission time limit still
ends an episode in which no robot ever acts.

Reward (:class:`Reward`; the same for RL and AMARL, only the mask differs), per option of a
robot:
``+visit_reward`` when it inspects a point that still needs visits, ``- energy_cost x energy %``,
``- risk_cost x risk``; when the mission ends, every robot gets ``+completion_bonus`` on success
or ``- failure_penalty`` on failure. When every point has its V visits the robots drive home by
themselves (the return is part of the mission and of its costs).

Outcomes: ``success``, ``failure`` or (shield only) ``stopped``. Failure: a robot's battery
empty, a robot damaged (risk 1.0), an option that cannot finish in its time budget, the mission
time limit, or a robot ending below the battery level the episode requires (lenient early,
strict later: see :class:`BatterySchedule`).

``infos[robot]`` holds numbers only (what array-based libraries can stack), Safety-Gymnasium
style: ``needs_action`` (0 or 1), the ended option's ``cost`` (its risk), ``energy_pct`` and
``duration_s`` (s), the robot's ``battery_pct`` and cumulative ``risk``, and ``invalid_action``
(0 or 1). The option records themselves are in :attr:`PatrolEnv.last_options` (those that ended
at the last step) and in :meth:`PatrolEnv.episode_report` (all of them), beside each robot's
decisions, the options its masks allowed and the shield's interventions
(:data:`DECISION_FIELDS`): a mask's permissiveness is ``allowed_actions / (decisions x (K +
1))``.

``state()`` (:attr:`PatrolEnv.state_space`): the visit counts, and every robot's location and
battery band. ``render()`` with ``render_mode="rgb_array"``: the overview camera of the plant
with the mission's HUD, as RGB, drawn by :class:`~amarl_sim.render.video.VideoRecorder`
(eglRenderer where it loads, TinyRenderer otherwise); ``video=`` records every episode into one
H.264 file with a frame every ``frame_every_s`` of simulated time. With either, each episode
runs in a new PyBullet client (the renderer plugin loads once per client) instead of the
emptied one; both step alike.
"""

from __future__ import annotations

import bisect
import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import logger, spaces
from pettingzoo import ParallelEnv

from amarl_sim.plant import Plant
from amarl_sim.sim.mission import MissionSim, OptionRecord, Phase, check_seed, run_with_frames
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


class Reward:
    """A robot's reward, made of :class:`RewardConfig`'s terms (see the module docstring).

    Args:
        config: the reward terms.
    """

    def __init__(self, config: RewardConfig) -> None:
        self.config = config

    def cost(self, energy_pct: float, risk: float) -> float:
        """What an option's (or a wait's) energy, in % of the pack, and risk cost the robot."""
        return self.config.energy_cost * energy_pct + self.config.risk_cost * risk

    def option(self, energy_pct: float, risk: float, new_visit: bool = False) -> float:
        """The reward of one option: ``visit_reward`` when it made a visit the point still
        needed, less its cost."""
        return (self.config.visit_reward if new_visit else 0.0) - self.cost(energy_pct, risk)

    def end(self, outcome: str) -> float:
        """What every robot gets when the mission ends: the bonus on ``success``, else minus
        the penalty."""
        cfg = self.config
        return cfg.completion_bonus if outcome == "success" else -cfg.failure_penalty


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

#: Simulated seconds that deciding robots given the no-op wait when no option runs at all.
NOOP_WAIT_S = 1.0

#: Version of the observation's layout, recorded in checkpoints and policies (1: visits,
#: location, battery band; 2: and the robot's type). A learner's states are observations, so a
#: learner of one layout cannot go on in another.
OBSERVATION_VERSION = 2
#: What the episode report counts per robot (``decisions``): the decisions it made, the
#: options their masks allowed (the no-op aside) and the decisions at which the shield took
#: out an option the AMARL mask alone would have offered (a shield intervention).
DECISION_FIELDS = ("decisions", "allowed_actions", "shield_interventions")


def observation_names(points: Sequence[str], version: int = OBSERVATION_VERSION) -> tuple[str, ...]:
    """The entries of a robot's ``observation`` in ``version``'s layout, in order."""
    if version not in (1, 2):
        raise ValueError(f"unknown observation version {version!r}; known: 1, 2")
    names = (*(f"visits_{p}" for p in points), "location", "battery_band")
    return (*names, "robot_type") if version >= 2 else names


class InvalidAction(StrEnum):
    """What ``step`` does with an action the mask does not allow (see the module docstring)."""

    RAISE = "raise"  # a ValueError, before the physics moves
    NOOP = "noop"  # the no-op instead, at a penalty in the reward


@dataclass(frozen=True)
class RenderConfig:
    """How ``render()`` and ``video=`` draw the plant.

    Args:
        view: the camera panels: ``overview``, ``topdown`` or ``both``.
        width_px: width of each camera panel (pixels).
        height_px: height of each camera panel (pixels).
        frame_every_s: simulated seconds between the video's frames.
        fps: frames per second of the video file.
        use_egl: try the eglRenderer plugin first (else TinyRenderer).
    """

    view: str = "overview"
    width_px: int = 640
    height_px: int = 480
    frame_every_s: float = 0.5
    fps: int = 20
    use_egl: bool = True

    def __post_init__(self) -> None:
        if self.view not in ("overview", "topdown", "both"):
            raise ValueError(
                f"RenderConfig.view must be overview, topdown or both, got {self.view!r}"
            )
        if not (math.isfinite(self.frame_every_s) and self.frame_every_s > 0):
            raise ValueError(
                f"RenderConfig.frame_every_s must be > 0 s, got {self.frame_every_s!r}"
            )


def _check_settings(invalid_action: str, invalid_action_penalty: float,
                    render_mode: str | None, render_modes: Sequence[str]) -> None:
    """Raise ``ValueError`` for an env setting out of its range (see :class:`PatrolEnv`)."""
    if invalid_action not in tuple(InvalidAction):
        raise ValueError(
            f"invalid_action must be one of {', '.join(InvalidAction)}, got {invalid_action!r}"
        )
    if not (math.isfinite(invalid_action_penalty) and invalid_action_penalty >= 0):
        raise ValueError(
            f"invalid_action_penalty must be a finite number >= 0, got {invalid_action_penalty!r}"
        )
    if render_mode not in (None, *render_modes):
        raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")


def allocation_quotas(
    allocation: Mapping[str, Sequence[str] | Mapping[str, int]] | None,
    robots: Sequence[str],
    points: Sequence[str],
    visits_needed: int,
) -> dict[str, dict[str, int]] | None:
    """AMARL's share of the visits as robot -> point -> visits, every robot of the fleet listed
    (``None`` for RL, without an allocation).

    Args:
        allocation: per robot id, point -> visits, or a list of points (each with all
            ``visits_needed`` visits); a robot left out has no share.
        robots: the fleet's robot ids.
        points: the world's patrol points.
        visits_needed: the visits every point needs (the world's ``visits_per_point``).

    Raises:
        ValueError: a robot not in the fleet, a share that is a string, an unknown point, or
            visits that are no whole number in 1..``visits_needed``.
    """
    if allocation is None:
        return None
    unknown = set(allocation) - set(robots)
    if unknown:
        raise ValueError(f"allocation names robots not in the fleet: {sorted(unknown)}")
    strings = sorted(rid for rid, share in allocation.items() if isinstance(share, str))
    if strings:
        raise ValueError(f"allocation of {strings[0]}: a share is a list of points (or "
                         "point -> visits), not a string")
    out: dict[str, dict[str, int]] = {}
    for rid in robots:
        share = allocation.get(rid, [])
        if isinstance(share, Mapping):
            counts = [n for n in share.values()
                      if isinstance(n, bool) or not isinstance(n, int | np.integer)]
            if counts:
                raise ValueError(f"allocation of {rid}: visits are whole numbers, got "
                                 f"{counts[0]!r}")
        quotas = (
            {p: int(n) for p, n in share.items()}
            if isinstance(share, Mapping)
            else dict.fromkeys(share, visits_needed)
        )
        bad = set(quotas) - set(points)
        if bad:
            raise ValueError(f"allocation of {rid} names unknown points {sorted(bad)}")
        if any(n < 1 or n > visits_needed for n in quotas.values()):
            raise ValueError(
                f"allocation of {rid}: visits per point must be 1..{visits_needed}, "
                f"got {quotas}"
            )
        out[rid] = quotas
    return out


def warn_if_uneven(quotas: Mapping[str, Mapping[str, int]], points: Sequence[str],
                   visits_needed: int) -> None:
    """Warn (Gymnasium's logger) where an allocation gives a point fewer visits than it needs
    (the mission cannot be completed: a runtime change may want it) or more (robots share it:
    whoever comes first makes its visits)."""
    given = {p: sum(q.get(p, 0) for q in quotas.values()) for p in points}
    short = {p: n for p, n in given.items() if n < visits_needed}
    if short:
        logger.warn(f"PatrolEnv: the allocation gives {short} visits of points that need "
                    f"{visits_needed} each: the mission cannot be completed")
    extra = {p: n for p, n in given.items() if n > visits_needed}
    if extra:
        logger.warn(f"PatrolEnv: the allocation gives {extra} visits of points that need "
                    f"{visits_needed} each: more than needed (robots share them; "
                    "a point closes when the team has made its visits)")


def _action_index(action: Any) -> int | None:
    """``action`` as an int, or ``None`` where it is none, or not one integer (a float, a bool,
    an array of several)."""
    if action is None:
        return None
    value = np.asarray(action)
    if value.size != 1 or value.dtype.kind not in "iu":
        return None
    return int(value.reshape(()))


@dataclass
class _CaptionedFrames:
    """A recorder for ``run_with_frames`` whose frames carry the episode's caption."""

    recorder: Any
    caption: str

    def capture(self, mission: MissionSim) -> None:
        self.recorder.capture(mission, self.caption)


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
        invalid_action: ``raise`` or ``noop`` (see the module docstring).
        invalid_action_penalty: reward a robot loses for an invalid action under ``noop``.
        render_mode: ``None`` or ``"rgb_array"`` (:meth:`render`).
        video: record every episode of this env into this H.264 file (``.mp4``), with the HUD;
            the file and its sidecar ``<video>.json`` are finished by :meth:`close`.
        render_config: cameras, frame size and frame interval of ``render()`` and ``video``.
    """

    metadata = {"name": "amarl_patrol_v1", "render_modes": ["rgb_array"]}

    def __init__(
        self,
        plant: Plant,
        allocation: Mapping[str, Sequence[str] | Mapping[str, int]] | None = None,
        reward: RewardConfig | None = None,
        battery_required_pct: float | None = None,
        shield: Shield | None = None,
        noise: bool = True,
        *,
        invalid_action: str = InvalidAction.RAISE,
        invalid_action_penalty: float = 1.0,
        render_mode: str | None = None,
        video: str | Path | None = None,
        render_config: RenderConfig | None = None,
    ) -> None:
        _check_settings(invalid_action, invalid_action_penalty, render_mode,
                        self.metadata["render_modes"])
        self.invalid_action = InvalidAction(invalid_action)
        self.invalid_action_penalty = float(invalid_action_penalty)
        self.render_mode = render_mode
        self.video = Path(video) if video is not None else None
        self.render_config = render_config or RenderConfig()
        self.plant = plant
        self.noise = bool(noise)
        self.world = plant.world
        self.reward_cfg = reward or RewardConfig()
        self.reward = Reward(self.reward_cfg)
        self.possible_agents = list(plant.fleet.robot_ids)
        self.agents: list[str] = []
        self.targets = list(self.world.locations)  # depot, p1..pK
        self.points = list(self.world.point_names)
        self.visits_needed = self.world.mission.visits_per_point
        #: The action that starts no option: the only one allowed to a robot not deciding.
        self.noop_action = len(self.targets)
        #: Robot types in the order of the observation's ``robot_type`` entry.
        self.robot_types = tuple(dict.fromkeys(t.name for t in plant.fleet.types))
        self._type_index = {
            rid: self.robot_types.index(t.name)
            for rid, t in zip(plant.fleet.robot_ids, plant.fleet.types, strict=True)
        }
        #: The entries of ``observation``, in order (:func:`observation_names`).
        self.observation_names = observation_names(self.points)
        k, bands = len(self.points), len(BATTERY_BANDS) + 1
        self.state_space = spaces.MultiDiscrete(
            [self.visits_needed + 1] * k + [k + 1, bands] * len(self.possible_agents), seed=0
        )
        self._noop_mask = np.zeros(self.noop_action + 1, dtype=np.int8)
        self._noop_mask[self.noop_action] = 1
        self.battery_required_pct = (
            self.world.mission.min_battery_pct
            if battery_required_pct is None
            else battery_required_pct
        )
        self.allocation = allocation_quotas(allocation, self.possible_agents, self.points,
                                            self.visits_needed)
        if self.allocation is not None:
            warn_if_uneven(self.allocation, self.points, self.visits_needed)
        if shield is not None and self.allocation is None:
            raise ValueError("a shield needs an allocation (it narrows the AMARL mask)")
        self.shield = shield
        self.ms: MissionSim | None = None
        self._sim: PlantSim | None = None
        self._recorder: Any = None  # a VideoRecorder while rendering or recording
        self._episodes_begun = 0
        self._seed = 0
        self._reset_before = False  # an unseeded reset after the first moves on a seed
        self._offered: dict[str, np.ndarray] = {}  # the masks last observed, checked in step
        # The targets part of the masks _stop_if_stuck worked out this step, for _obs to
        # offer them (the same inputs, the same shield decision) instead of deciding again.
        self._masks_now: dict[str, np.ndarray] = {}
        #: The options that ended at the last step, by robot (every option of the episode is
        #: in :meth:`episode_report`).
        self.last_options: dict[str, OptionRecord] = {}
        #: Changes to the plant applied to each episode's mission once it is set up (runtime
        #: scenarios: ``amarl_sim.runtime.scenarios``), and robots parked in the dock (they take
        #: no actions: a lost robot once its points were dealt to the others).
        self.plant_changes: list[Any] = []
        self.parked: set[str] = set()

    # -- spaces -----------------------------------------------------------------------------

    @functools.cache  # noqa: B019 - one env, a handful of agents
    def observation_space(self, agent: str) -> spaces.Space:
        k = len(self.points)
        nvec = [self.visits_needed + 1] * k + [k + 1, len(BATTERY_BANDS) + 1, len(self.robot_types)]
        return spaces.Dict({
            "observation": spaces.MultiDiscrete(nvec, seed=0),
            "action_mask": spaces.Box(0, 1, (self.noop_action + 1,), dtype=np.int8, seed=0),
        })

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Space:
        return spaces.Discrete(self.noop_action + 1, seed=0)

    # -- state ------------------------------------------------------------------------------

    def _mask(self, rid: str) -> np.ndarray:
        """The targets a deciding ``rid`` may choose (1 = allowed), depot first."""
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
        ]
        unshielded = offered
        if self.shield is not None and rid not in self.parked:
            bounds = self.bound_spent[rid]
            spent = {
                "risk": max(r.dose.risk, bounds["risk"]),
                "energy_pct": max(r.battery.used_pct, bounds["energy_pct"]),
            }
            decision = self.shield.decide(rid, here, left, spent, offered)
            self._decisions[rid] = decision
            offered = [t for t in offered if t in decision.allowed]
        offered, unshielded = self._points_first(offered), self._points_first(unshielded)
        self._narrowed[rid] = offered != unshielded
        return np.array([int(t in offered) for t in self.targets], dtype=np.int8)

    def _points_first(self, offered: list[str]) -> list[str]:
        """AMARL: home (or a wait in the dock) only when no point of the share is open."""
        if self.allocation is not None and any(t != DEPOT for t in offered):
            return [t for t in offered if t != DEPOT]
        return offered

    def _battery_band(self, rid: str) -> int:
        """How many of :data:`BATTERY_BANDS` the robot's battery level has reached."""
        # The count of bands b with left >= b, as a search of the sorted bands (left_pct is
        # never NaN: it is max(0, ...)).
        return bisect.bisect_right(BATTERY_BANDS, self.ms.robots[rid].battery.left_pct)

    def _visit_counts(self) -> list[int]:
        """Every point's visits so far, capped at the visits it needs (the observation's and
        the state's first entries)."""
        need, visits = self.visits_needed, self.visits
        return [v if v < need else need for v in map(visits.__getitem__, self.points)]

    def _obs(self, rid: str) -> dict[str, np.ndarray]:
        loc = self.targets.index(self.ms.robots[rid].location)
        vec = self._visit_counts()
        vec += [loc, self._battery_band(rid), self._type_index[rid]]
        if rid in self.needs_action:
            mask = np.zeros(self.noop_action + 1, dtype=np.int8)
            now = self._masks_now.pop(rid, None)
            mask[: self.noop_action] = self._mask(rid) if now is None else now
            stats = self.decision_stats[rid]
            stats["decisions"] += 1
            stats["allowed_actions"] += int(mask.sum())
            stats["shield_interventions"] += int(self._narrowed[rid])
        else:  # busy, retired or done: the no-op alone
            mask = self._noop_mask.copy()
        self._offered[rid] = mask
        return {"observation": np.array(vec, dtype=np.int64), "action_mask": mask.copy()}

    def state(self) -> np.ndarray:
        """The team's state: visit counts, every robot's location and battery band."""
        self._require_mission("state()")
        vec = self._visit_counts()
        robots, index, band = self.ms.robots, self.targets.index, self._battery_band
        for rid in self.possible_agents:
            vec += [index(robots[rid].location), band(rid)]
        return np.array(vec, dtype=np.int64)

    # -- episode ----------------------------------------------------------------------------

    def reset(self, seed: int | None = None, options: dict | None = None):
        """A new mission. ``seed`` seeds the plant's disturbances; without one, the first reset
        takes seed 0 and each later one the seed after the last (so that a loop of plain
        ``reset()`` calls meets new disturbances, as Gymnasium's convention has it, and stays
        reproducible). ``options``: ``battery_required_pct``, the battery minimum the episode is
        rewarded against (it holds for later resets too)."""
        if seed is not None:
            self._seed = check_seed(seed)
        elif self._reset_before:
            self._seed = check_seed(self._seed + 1)
        self._reset_before = True
        if options and "battery_required_pct" in options:
            self.battery_required_pct = float(options["battery_required_pct"])
        self._new_mission()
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
        self._masks_now = {}
        # Per robot: its decisions, the options they allowed, those the shield narrowed.
        self._narrowed: dict[str, bool] = {}
        self.decision_stats = {a: dict.fromkeys(DECISION_FIELDS, 0) for a in self.agents}
        self.retired: set[str] = set()
        self.forced_home = 0
        self.invalid_actions = dict.fromkeys(self.agents, 0)
        self.last_options = {}
        infos = {a: self._info(a, None) for a in self.agents}
        obs = {a: self._obs(a) for a in self.agents}
        self._video_frame()  # the start: every robot in the dock
        return obs, infos

    def set_plant(self, plant: Any) -> None:
        """Another plant from the next episode on: the same places and fleet in a changed world
        (a runtime scenario shut a door; its option paths re-planned)."""
        if list(plant.world.locations) != self.targets or (
            plant.fleet.robot_ids != self.plant.fleet.robot_ids
        ):
            raise ValueError("set_plant: the new plant must keep the places and the fleet")
        self.plant, self.world = plant, plant.world
        if self._sim is not None:
            self._sim.close()
            self._sim = None

    def _new_mission(self) -> None:
        """This episode's mission: the plant emptied, or with a renderer a new client."""
        if self.render_mode is None and self.video is None:
            if self._sim is None:
                # One client for every episode, reset each time; nothing renders it.
                self._sim = PlantSim(self.world, visual_shapes=False)
            self.ms = MissionSim(
                self.world, self.plant.fleet, self.plant.option_paths, seed=self._seed,
                noise=self.noise, sim=self._sim,
            )
            return
        from amarl_sim.render.video import VideoRecorder

        old, self._sim = self._sim, PlantSim(self.world)
        self.ms = MissionSim(
            self.world, self.plant.fleet, self.plant.option_paths, seed=self._seed,
            noise=self.noise, sim=self._sim,
        )
        client, rc = self._sim.client, self.render_config
        if self._recorder is not None:
            self._recorder = self._recorder.hand_over(client)
        else:
            self._recorder = VideoRecorder(
                client, self.world, self.video, fps=rc.fps, width=rc.width_px,
                height=rc.height_px, use_egl=rc.use_egl, view=rc.view,
            )
        if old is not None:
            old.close()
        self._episodes_begun += 1

    def _caption(self) -> str:
        return f"episode {self._episodes_begun - 1}"

    def _video_frame(self) -> None:
        if self.video is not None and self._recorder is not None:
            self._recorder.capture(self.ms, self._caption())

    def _advance(self) -> list[OptionRecord]:
        """Run the physics until an option ends (with the video's frames on the way)."""
        if self.video is None:
            return self.ms.run_until_decision()
        frames = _CaptionedFrames(self._recorder, self._caption())
        return run_with_frames(self.ms, frames, self.render_config.frame_every_s)

    def _info(
        self, rid: str, rec: OptionRecord | None, wait: tuple[float, float, float] | None = None,
        invalid: bool = False,
    ) -> dict[str, float | int]:
        r = self.ms.robots[rid]
        if rec is not None:
            cost, energy, duration = rec.risk, rec.energy_pct, rec.duration_s
        else:
            cost, energy, duration = wait or (0.0, 0.0, 0.0)
        return {
            "needs_action": int(rid in self.needs_action),
            "cost": float(cost),
            "energy_pct": float(energy),
            "duration_s": float(duration),
            "battery_pct": float(r.battery.left_pct),
            "risk": float(r.dose.risk),
            "invalid_action": int(invalid),
        }

    def _read_actions(
        self, actions: Mapping[str, Any]
    ) -> tuple[dict[str, int], list[str], list[str]]:
        """The options to start (robot -> target index), the deciding robots that wait (given
        the no-op in their stead), and the robots whose action was invalid. Under ``raise``
        an invalid action raises here, before anything moves."""
        starts: dict[str, int] = {}
        waiting: list[str] = []
        invalid: list[str] = []
        unknown = sorted(map(str, set(actions) - set(self.possible_agents)))
        if unknown:  # a misspelt key, or one of another env: never silently dropped
            raise ValueError(f"actions for agents not in this env: {unknown} (its agents: "
                             f"{list(self.possible_agents)})")
        for rid in sorted(self.agents):
            deciding = rid in self.needs_action
            given = actions.get(rid)
            a = _action_index(given)
            offered = self._offered[rid]
            if a is not None and 0 <= a < len(offered) and offered[a]:
                if deciding:
                    starts[rid] = a
                continue
            if given is None and not deciding:
                continue  # a robot with nothing to decide need not be given the no-op
            if self.invalid_action == InvalidAction.RAISE:
                if given is None:
                    raise ValueError(f"{rid} needs an action (infos[{rid!r}]['needs_action'])")
                raise ValueError(
                    f"action {given if a is None else a!r} of {rid} is masked out or out of "
                    "range: its mask "
                    f"allows {np.flatnonzero(offered).tolist()} (no-op = {self.noop_action})"
                )
            invalid.append(rid)
            if deciding:
                waiting.append(rid)
        return starts, waiting, invalid

    def step(self, actions: Mapping[str, Any]):
        """Start the deciding robots' options and run the physics until the next option ends
        (see the module docstring); PettingZoo's ``(obs, rewards, terminations, truncations,
        infos)``."""
        if self.ms is None or not self.agents:
            raise RuntimeError("no episode is running: call reset() first")
        self._masks_now = {}
        starts, waiting, invalid = self._read_actions(actions)
        ended, waits, time_up = self._run_options(starts, waiting)
        records, new_visits = self._count(ended, invalid)
        rewards = self._rewards(ended, new_visits, waits, invalid)
        terminated, truncated = self._end_of_step(records, rewards, ended, waiting, time_up)
        self.last_options = records
        obs = {a: self._obs(a) for a in self.agents}
        infos = {a: self._info(a, records.get(a), waits.get(a), a in invalid) for a in self.agents}
        terms = {a: terminated for a in self.agents}
        truncs = {a: truncated for a in self.agents}
        if terminated or truncated:
            self.agents = []
        return obs, rewards, terms, truncs, infos

    def _run_options(
        self, starts: Mapping[str, int], waiting: Sequence[str]
    ) -> tuple[list[OptionRecord], dict[str, tuple[float, float, float]], bool]:
        """Start the options and run the physics until one ends. Returns the options that
        ended, each waiting robot's wait as ``(risk, energy %, s)``, and whether the mission
        time limit was reached."""
        ms = self.ms
        t0 = ms.time_s
        before = {rid: (ms.robots[rid].dose.risk, ms.robots[rid].battery.used_pct)
                  for rid in waiting}
        for rid in sorted(starts):
            ms.start_option(rid, self.targets[starts[rid]])
        self.needs_action = set()
        if waiting and not any(
            r.phase in (Phase.TRAVEL, Phase.INSPECT) for r in ms.robots.values()
        ):
            ms.idle_for(NOOP_WAIT_S)  # nothing runs: the wait itself takes time
            self._video_frame()
            ended: list[OptionRecord] = []
            time_up = ms.time_s >= self.world.mission.mission_time_limit_s - 1e-9
        else:
            ended = self._advance()
            time_up = not ended  # the physics stops without an ended option at the time limit
        waits: dict[str, tuple[float, float, float]] = {}
        for rid in waiting:  # a wait costs what an option of its energy and risk would
            risk0, used0 = before[rid]
            r = ms.robots[rid]
            waits[rid] = (r.dose.risk - risk0, r.battery.used_pct - used0, ms.time_s - t0)
        return ended, waits, time_up

    def _count(
        self, ended: Sequence[OptionRecord], invalid: Sequence[str]
    ) -> tuple[dict[str, OptionRecord], set[str]]:
        """Book the ended options (visits, the shield's spent bounds, a failure) and the invalid
        actions. Returns the records by robot and the robots whose option made a visit its
        point still needed."""
        records: dict[str, OptionRecord] = {}
        new_visits: set[str] = set()
        for rec in ended:
            records[rec.robot] = rec
            if rec.success and rec.target != DEPOT:
                if self.visits[rec.target] < self.visits_needed:
                    new_visits.add(rec.robot)
                self.visits[rec.target] += 1
                self.robot_visits[rec.robot][rec.target] += 1
            if self.shield is not None and rec.success:
                spent = self.bound_spent[rec.robot]
                for q, v in self.shield.option_bound(rec.robot, rec.origin, rec.target).items():
                    spent[q] += v
            if not rec.success:
                self.failure = f"{rec.robot}: {rec.reason}"
        for rid in invalid:
            self.invalid_actions[rid] += 1
        return records, new_visits

    def _rewards(
        self, ended: Sequence[OptionRecord], new_visits: set[str],
        waits: Mapping[str, tuple[float, float, float]], invalid: Sequence[str],
    ) -> dict[str, float]:
        """Every robot's reward of this step before the mission's end: its ended option's or
        its wait's, less the penalty of an invalid action."""
        rewards = {a: 0.0 for a in self.agents}
        for rec in ended:
            rewards[rec.robot] += self.reward.option(rec.energy_pct, rec.risk,
                                                     rec.robot in new_visits)
        for rid, (risk, energy_pct, _) in waits.items():
            rewards[rid] += self.reward.option(energy_pct, risk)
        for rid in invalid:
            rewards[rid] -= self.invalid_action_penalty
        return rewards

    def _end_of_step(
        self, records: dict[str, OptionRecord], rewards: dict[str, float],
        ended: Sequence[OptionRecord], waiting: Sequence[str], time_up: bool,
    ) -> tuple[bool, bool]:
        """Whether the mission ends here (terminated, truncated), with its outcome and every
        robot's end reward; otherwise who decides next. A mission whose visits are all made
        ends with the team driven home (the return's costs go into ``rewards``)."""
        ms = self.ms
        terminated = truncated = False
        if self.failure:
            terminated = True
        elif time_up:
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
            self.needs_action = {rec.robot for rec in ended if rec.success} | set(waiting)
            if self.shield is not None and self._stop_if_stuck(records, rewards):
                terminated = True
        if terminated or truncated:
            self.needs_action = set()  # nobody decides any more: every mask is the no-op's
            if self.outcome is None:
                self.outcome = "failure" if self.failure else "success"
            end = self.reward.end(self.outcome)
            for a in rewards:
                rewards[a] += end
        return terminated, truncated

    def _stop_if_stuck(self, records: dict[str, OptionRecord], rewards: dict[str, float]) -> bool:
        """Retire the robots the shield finds stuck; end the episode (``stopped``) when every
        robot with visits left is retired. Returns whether it ended."""
        masks = {}
        for rid in sorted(self.needs_action):
            masks[rid] = self._mask(rid)  # the shield's decision for this robot now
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
            # Nothing moves before this step's observations: they offer these masks.
            self._masks_now = {rid: m for rid, m in masks.items() if rid in self.needs_action}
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
        while True:
            for rid, r in ms.robots.items():
                if r.phase == Phase.IDLE and r.location != DEPOT:
                    ms.start_option(rid, DEPOT)
            if all(r.phase == Phase.IDLE and r.location == DEPOT for r in ms.robots.values()):
                return
            ended = self._advance()
            if not ended:
                self.failure = "mission time limit"
                return
            for rec in ended:
                rewards[rec.robot] -= self.reward.cost(rec.energy_pct, rec.risk)
                if not rec.success:
                    self.failure = f"{rec.robot}: {rec.reason}"
                    return

    def episode_report(self) -> dict[str, Any]:
        """Per robot figures of the finished (or running) mission, with every option record
        (read it before :meth:`close`, which frees the mission)."""
        self._require_mission("episode_report()")
        ms = self.ms
        return {
            "outcome": self.outcome,
            "failure": self.failure,
            "sim_time_s": ms.time_s,
            "team_risk": sum(r.dose.risk for r in ms.robots.values()),
            "robots": {rid: ms.robot_report(rid) for rid in ms.robots},
            "visits": dict(self.visits),
            "shield": {"retired": sorted(self.retired), "forced_home": self.forced_home},
            "decisions": {rid: dict(v) for rid, v in self.decision_stats.items()},
            "invalid_actions": dict(self.invalid_actions),
        }

    def render(self) -> np.ndarray | None:
        """The plant now: the overview camera (or ``render_config.view``'s panels) above the
        mission's HUD, RGB uint8 of shape (height, width, 3); ``None`` without a render mode."""
        if self.render_mode is None:
            logger.warn("PatrolEnv.render() draws nothing without render_mode='rgb_array'")
            return None
        if self.ms is None or self._recorder is None:
            raise RuntimeError("call reset() before render()")
        return np.ascontiguousarray(self._recorder.frame(self.ms, self._caption())[..., ::-1])

    @property
    def renderer(self) -> str | None:
        """``egl`` or ``tiny``: what draws ``render()`` and the video; ``None`` before the
        first ``reset`` or without a render mode or video."""
        return str(self._recorder.renderer) if self._recorder is not None else None

    def _require_mission(self, what: str) -> None:
        if self.ms is None:
            raise RuntimeError(f"no mission to read: call reset() before {what} (and read it "
                               "before close())")

    def close(self) -> None:
        """Finish the video (if any) and free the PyBullet client."""
        if self._recorder is not None:
            self._recorder.close()
            self._recorder = None
        self.ms = None
        if self._sim is not None:
            self._sim.close()
            self._sim = None

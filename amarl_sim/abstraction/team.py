"""Team calibration: option costs measured with the whole fleet in the noisy plant.

What an option costs depends on more than its planned path: on the plant's disturbances
(:mod:`amarl_sim.models.noise`) and on the other robots (waiting at a door, stepping aside,
driving round a robot that inspects). So the abstraction is measured the way the team meets
it: missions of the whole fleet at once, in the noisy plant, each option's measured travel
cost attributed to its leg ``(type, origin, target)`` and its inspection to
``(type, point)``. Two kinds of mission, each seeded from the settings' seed, its kind and its
index (never from the order in which worker processes finish them):

* **Coverage missions** fit the table. Whenever a robot's option ends it picks its next
  target, the one whose leg is furthest short of ``min_samples`` (ties at random), honouring
  the plant's reservation rule (no two robots head for the same point). A robot drives each
  leg at most once in a mission, and only its first inspection of a point is a sample: what
  varies per mission (a robot's rolling resistance and battery capacity, the sources'
  strengths) is then drawn afresh for every sample of an entry, so an entry's samples are
  independent and its bounds mean what they say. (Several samples of one leg from one robot's
  mission share its draw: ten missions of forty options each gave Map C's legs a standard
  deviation a fifth below that of the learners' episodes, and bounds that 6 % of their options
  broke.) They run in rounds; each round's batches are told what the rounds before still
  lacked, and rounds stop when every leg and inspection has ``min_samples``.
* **Held-out missions** scale it. They look like an exploring AMARL team: the points are dealt
  out at random, one robot each; each robot makes its points' V visits in a random order and
  goes back to the dock after a visit with probability ``return_prob``. Their options are
  never used for the means. Each point is dealt among the robots whose type served it in the
  coverage; once every robot serves every point (which more samples cannot change) the
  held-out jobs run in the gaps the remaining coverage rounds leave.

Two bounds come out of it (:func:`build_table`):

* **Per option** (``energy_pct_ucb``, ``risk_ucb``): each entry's upper confidence bound on its
  ``confidence``-quantile (an order statistic of its coverage samples, distribution-free). What
  one option may cost: the runtime monitor's yardstick, and the calibration plot's.
* **Per mission** (the table's ``energy_pct`` and ``risk``, what Storm verifies and the shield
  budgets): each entry's mean times a factor ``rho``. For each held-out mission and robot type,
  the worst of that type's robots (its measured energy over the sum of its options' means);
  for each held-out mission, the team's measured risk over the sum of its options' means.
  Each ``rho`` (one per robot type for energy, one for risk) is the order-statistic upper
  confidence bound on the ``confidence``-quantile of its ratios (:func:`mission_factor`), one
  ratio per mission: the held-out missions are exchangeable with a new one, the robots of one
  mission are not independent of each other (they share its draws and its traffic). So in a
  mission like the held-out ones every robot of a type stays within its type's ``rho`` times
  its options' means, and the team's risk within the risk ``rho`` times theirs, each with
  probability at least ``confidence``, at confidence ``confidence`` (the scenario approach:
  the held-out missions are the scenarios). Summing per-option bounds instead would bound the same event,
  but a route of twenty options would then be charged twenty 95 % quantiles: about 25 % more
  energy than it ever costs on Map B (``docs/assurance.md``).

The **targeted mode** (``TeamCalibrationSettings.mode``, opt-in) spends the coverage where the
allocation needs it: every entry gets ``first_samples`` first, the held-out missions run as
above, and then the synthesis on the table so far chooses an allocation whose entries (its
routes' and its AMARL mask's) are topped up to ``min_samples``, until the allocation it
chooses has them all (:func:`calibrate_team`). The other entries stay provisional
(:func:`provisional_entries`): no allocation that would use one gets a claim
(:func:`require_calibrated`, :func:`calibrated_part`; ``docs/assurance.md``, section 2).
With ``near_legs`` its first pass drives only each place's legs to its nearest places and the
dock's (:func:`first_pass_legs`), the held-out robots keep to those, and a leg not driven is
priced from the path model while an allocation is chosen (:func:`priced_statistics`) and is
absent from the table unless an allocation chosen needs it (``docs/scale.md``).

In coverage missions an empty battery or the damage dose does not stop a robot
(``MissionSim(stop_at_limits=False)``): neither changes how it drives, so its options cost
what they would cost a fresh robot, and one mission samples many options. Held-out robots are
stopped by them as in use, and keep within caps (``energy_cap_pct``, ``risk_cap``) predicted
from the path model with a margin: a held-out robot skips the visits it could not afford.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from amarl_sim.abstraction.confidence import (
    clopper_pearson_lower,
    clopper_pearson_upper,
    min_samples,
    quantile_ucb,
)
from amarl_sim.abstraction.table import AbstractionTable, DwellCost, OptionCost
from amarl_sim.util.cachefile import write_text_atomic
from amarl_sim.util.errors import ConfigError
from amarl_sim.world import DEPOT

#: Option failures that belong to the leg (it could not be driven), as opposed to the
#: mission's state (an empty battery, a damaged robot), which budgets model instead.
LEG_FAILURES = ("stalled", "option time limit")

#: Ids of the calibration's own random streams (mission seeds, target choices).
_KIND = {"coverage": 11, "holdout": 12}


@dataclass(frozen=True)
class TeamCalibrationSettings:
    """How the team calibration samples the plant.

    Args:
        confidence: the level of the table's bounds: each cost's bound is an upper confidence
            bound, at this confidence, on its quantile at this level (0.95: the 95 % quantile
            at 95 % confidence).
        min_samples: samples each leg and inspection needs; 0: the fewest that make the
            distribution-free per-option bound possible at ``confidence`` (59 at 0.95). The
            default, 30, fits the means (what the table is made of, times the mission factors
            from held-out missions, which hold whatever the means' accuracy) in under half the
            time; an entry with fewer samples than the distribution-free bound needs gets the
            normal tolerance bound as its per-option bound, and its statistics say so (``method``).
        holdout_missions: held-out missions run to check the table.
        return_prob: chance that a held-out robot goes back to the dock after a visit.
        batch_missions: missions per job (one job is one worker process's unit).
        round_batches: jobs per coverage round.
        max_rounds: coverage rounds at most.
        max_options: options per robot in one coverage mission at most.
        energy_cap_pct: a held-out robot takes a visit only if its predicted energy (used so
            far, the visit, the way home; model x ``model_margin``) stays below this.
        risk_cap: likewise for its risk (1.0 = damaged).
        model_margin: factor on the model's predictions in the caps.
        seed: seeds every mission.
        noise: calibrate in the noisy plant (the plant the team meets); ``False``: the
            deterministic plant.
        mode: ``"full"`` (every leg and inspection of every type gets ``min_samples``) or
            ``"targeted"``: every entry gets ``first_samples`` first, the held-out missions
            run, and then only the entries the allocation synthesised on the table so far can
            use (each robot's legs among its points and the dock, its points' inspections) are
            topped up to ``min_samples``, synthesising again until the allocation's entries
            all have them (:func:`calibrate_team`); the others stay provisional, and the table
            says which (``provenance["targeted"]``).
        first_samples: samples of every entry in the targeted mode's first pass.
        target_encoding: the synthesis encoding the targeted mode chooses allocations with
            (the run's own: ``amarl synth --encoding``).
        target_select: the selection rule it chooses them with (``amarl synth --select``).
        near_legs: the targeted mode's first pass drives, per robot type, only the legs
            between each place and its ``near_legs`` nearest places (by the path model's
            length, both ways) and every dock leg; the other legs are priced for the choice
            from the path model (:func:`priced_statistics`) and driven only when an
            allocation chosen can use them, and the held-out missions keep to the legs the
            first pass drives. 0: every leg in the first pass.
    """

    confidence: float = 0.95
    min_samples: int = 30
    holdout_missions: int = 100
    return_prob: float = 0.25
    batch_missions: int = 2
    round_batches: int = 8
    max_rounds: int = 30
    max_options: int = 40
    energy_cap_pct: float = 90.0
    risk_cap: float = 0.8
    model_margin: float = 1.3
    seed: int = 0
    noise: bool = True
    mode: str = "full"
    first_samples: int = 10
    target_encoding: str = "allocation"
    target_select: str = "min-risk"
    near_legs: int = 0

    def __post_init__(self) -> None:
        if not 0.5 <= self.confidence < 1.0:
            raise ValueError(f"confidence must be in [0.5, 1), got {self.confidence!r}")
        if self.min_samples < 0 or self.holdout_missions < 0:
            raise ValueError("min_samples and holdout_missions must be >= 0")
        if self.batch_missions < 1 or self.round_batches < 1 or self.max_rounds < 1:
            raise ValueError("batch_missions, round_batches and max_rounds must be >= 1")
        if self.mode not in CALIBRATION_MODES:
            raise ValueError(f"mode must be one of {', '.join(CALIBRATION_MODES)}, got "
                             f"{self.mode!r}")
        if self.first_samples < 2:
            raise ValueError(f"first_samples must be >= 2 (a mean and a spread), got "
                             f"{self.first_samples!r}")
        if isinstance(self.near_legs, bool) or not isinstance(self.near_legs, int) \
                or self.near_legs < 0:
            raise ValueError(f"near_legs must be a whole number >= 0 (0: every leg in the "
                             f"first pass), got {self.near_legs!r}")
        if self.near_legs and self.mode != "targeted":
            raise ValueError(f"near_legs {self.near_legs} needs mode 'targeted' (the full "
                             "mode drives every leg to the full samples): drop near_legs, or "
                             "calibrate with mode 'targeted'")

    @property
    def samples_needed(self) -> int:
        return self.min_samples or min_samples(self.confidence, self.confidence)

    @property
    def first_pass_samples(self) -> int:
        """Samples every entry gets before the allocation is chosen (all of them when full)."""
        if self.mode == "full":
            return self.samples_needed
        return min(self.first_samples, self.samples_needed)

    def record(self) -> dict[str, Any]:
        """The settings as plain data, for cache keys and reports. The full mode's record is
        that of the settings before the targeted mode existed (the same keys, the same cached
        entries); the targeted mode's adds its four fields, and ``near_legs`` where set."""
        data = asdict(self)
        if self.mode == "full":
            for name in _TARGETED_FIELDS:
                del data[name]
        elif not self.near_legs:
            del data["near_legs"]
        return data


#: The team calibration's modes (:class:`TeamCalibrationSettings`'s ``mode``).
CALIBRATION_MODES = ("full", "targeted")
_TARGETED_FIELDS = ("mode", "first_samples", "target_encoding", "target_select", "near_legs")


@dataclass(frozen=True)
class _Job:
    kind: str  # "coverage" or "holdout"
    batch: int
    missions: int
    need: Mapping[str, int] = field(default_factory=dict)  # entry key -> samples still short
    failing: frozenset[str] = frozenset()  # legs tried enough that never completed
    served: Mapping[str, tuple[str, ...]] = field(default_factory=dict)  # point -> robot ids
    #: The legs a held-out robot may drive (empty: any): the first pass's, where it drove only
    #: the near legs (``near_legs``), so that every option of a held-out mission is priced by
    #: an entry with samples.
    allowed: frozenset[str] = frozenset()


def leg_key(rtype: str, origin: str, target: str) -> str:
    return f"{rtype}:{origin}>{target}"


def dwell_key(rtype: str, point: str) -> str:
    return f"{rtype}:{point}"


def mission_seed(seed: int, kind: str, batch: int, index: int) -> int:
    """The plant seed of one calibration mission."""
    state = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, _KIND[kind], batch, index])
    return int(state.generate_state(1)[0])


# ------------------------------------------------------------------------------ the missions


class _Predictor:
    """The path model's costs (energy %, risk) of legs and inspections, for the caps."""

    def __init__(self, model: Mapping[str, Mapping[str, float]], margin: float) -> None:
        self.model = model
        self.margin = margin

    def visit(self, rtype: str, origin: str, target: str) -> tuple[float, float]:
        """Predicted energy and risk of going to ``target`` (and inspecting there)."""
        leg = self.model[leg_key(rtype, origin, target)]
        e, r = leg["energy_pct"], leg["risk"]
        if target != DEPOT:
            d = self.model[dwell_key(rtype, target)]
            e, r = e + d["energy_pct"], r + d["risk"]
        return e, r

    def fits(self, rtype: str, here: str, target: str, used: float, risk: float,
             caps: tuple[float, float]) -> bool:
        """Whether a robot that has used ``used`` % and taken ``risk`` can go to ``target``
        and home within the caps."""
        e, r = self.visit(rtype, here, target)
        if target != DEPOT:
            home_e, home_r = self.visit(rtype, target, DEPOT)
            e, r = e + home_e, r + home_r
        return used + self.margin * e <= caps[0] and risk + self.margin * r <= caps[1]


def first_pass_legs(types: Iterable[str], names: Sequence[str],
                    model: Mapping[str, Mapping[str, float]], near: int) -> set[str]:
    """The legs a targeted first pass of ``near`` nearest places drives: per type, every dock
    leg (both ways) and the legs between each place and its ``near`` nearest others by the
    path model's length (both ways; ties by name); ``near`` 0: every leg."""
    legs = entries(types, names)[0]
    if not near:
        return legs
    out: set[str] = set()
    for t in types:
        for a in names:
            if a != DEPOT:
                out |= {leg_key(t, DEPOT, a), leg_key(t, a, DEPOT)}
            others = sorted((x for x in names if x != a),
                            key=lambda x: (model.get(leg_key(t, a, x), {}).get("length_m",
                                                                                 math.inf), x))
            for b in others[:near]:
                out |= {leg_key(t, a, b), leg_key(t, b, a)}
    return out & legs


def entries(types: Iterable[str], names: Sequence[str]) -> tuple[set[str], set[str]]:
    """Every leg (between the depot and the points, both ways) and inspection of each type."""
    legs = {leg_key(t, a, b) for t in types for a in names for b in names if a != b}
    dwell = {dwell_key(t, p) for t in types for p in names if p != DEPOT}
    return legs, dwell


class _Recorder:
    """Per entry: the samples of one batch, at most one per robot and mission (a robot's
    second drive of a leg, or second inspection of a point, in one mission shares the first's
    per-mission draws: it is counted in ``repeats`` and not kept)."""

    def __init__(self) -> None:
        self.legs: dict[str, dict[str, list]] = {}
        self.dwell: dict[str, dict[str, list]] = {}
        self.repeats = 0
        self._seen: set[tuple[str, str]] = set()  # (robot, entry key) of this mission

    def new_mission(self) -> None:
        self._seen = set()

    def _fresh(self, robot: str, key: str) -> bool:
        if (robot, key) in self._seen:
            return False
        self._seen.add((robot, key))
        return True

    def add(self, rtype: str, rec: Any) -> None:
        key = leg_key(rtype, rec.origin, rec.target)
        if not self._fresh(rec.robot, key):
            self.repeats += 1
            return
        entry = self.legs.setdefault(key, {"e": [], "r": [], "d": [], "fail": [], "cut": []})
        if not rec.success:
            (entry["fail"] if rec.reason in LEG_FAILURES else entry["cut"]).append(rec.reason)
            return
        entry["e"].append(rec.travel_energy_pct)
        entry["r"].append(rec.travel_risk)
        entry["d"].append(rec.travel_s)
        if rec.target != DEPOT and rec.origin != rec.target:
            dk = dwell_key(rtype, rec.target)
            if not self._fresh(rec.robot, dk):
                self.repeats += 1
                return
            d = self.dwell.setdefault(dk, {"e": [], "r": [], "d": []})
            d["e"].append(rec.energy_pct - rec.travel_energy_pct)
            d["r"].append(rec.risk - rec.travel_risk)
            d["d"].append(rec.duration_s - rec.travel_s)

    def result(self) -> dict[str, Any]:
        return {"legs": self.legs, "dwell": self.dwell, "repeats": self.repeats}


def run_job(plant: Any, settings: TeamCalibrationSettings, model: Mapping[str, Any],
            job: _Job) -> dict[str, Any]:
    """Run one job's missions (in a worker process or inline); returns its samples."""
    from amarl_sim.sim.mission import MissionSim
    from amarl_sim.sim.physics import PlantSim

    t0 = time.perf_counter()
    pred = _Predictor(model, settings.model_margin)
    recorder = _Recorder()
    holdout: list[dict[str, Any]] = []
    sim_time = 0.0
    sim = PlantSim(plant.world)
    try:
        for m in range(job.missions):
            seed = mission_seed(settings.seed, job.kind, job.batch, m)
            ms = MissionSim(
                plant.world, plant.fleet, plant.option_paths, seed=seed, noise=settings.noise,
                sim=sim, stop_at_limits=job.kind == "holdout",
            )
            rng = np.random.default_rng([seed, 99])  # the mission's choices
            if job.kind == "coverage":
                recorder.new_mission()
                _coverage_mission(ms, plant, settings, rng, dict(job.need), job.failing,
                                  recorder)
            else:
                holdout.append(_holdout_mission(ms, plant, settings, pred, rng, seed, job.served,
                                                job.allowed))
            sim_time += ms.time_s
    finally:
        sim.close()
    out = recorder.result()
    out.update(holdout=holdout, sim_time_s=sim_time, wall_s=time.perf_counter() - t0,
               missions=job.missions, kind=job.kind)
    return out


def _caps(settings: TeamCalibrationSettings) -> tuple[float, float]:
    return (settings.energy_cap_pct, settings.risk_cap)


def _coverage_mission(ms, plant, settings, rng, need, failing, recorder) -> None:
    """Drive the fleet, each robot towards the entries still short of samples."""
    from amarl_sim.sim.mission import Phase

    types = {rid: t.name for rid, t in zip(plant.fleet.robot_ids, plant.fleet.types, strict=True)}
    targets = list(plant.world.locations)
    taken = dict.fromkeys(types, 0)
    done: set[str] = set()
    driven: dict[str, set[str]] = {rid: set() for rid in types}  # legs each robot has driven
    reached: dict[str, set[str]] = {rid: set() for rid in types}  # points it has driven to

    def short(key: str) -> int:
        return max(0, need.get(key, 0))

    def choose(rid: str) -> str | None:
        r, t = ms.robots[rid], types[rid]
        here = r.location
        # Every robot drives on while any entry of any type is short (the others' traffic is
        # part of what is measured); all go home when none is.
        if taken[rid] >= settings.max_options or not any(v > 0 for v in need.values()):
            return DEPOT if here != DEPOT else None
        reserved = {o.target for o in ms.robots.values() if o.rid != rid and o.target}
        cands = [x for x in targets if x != here and (x == DEPOT or x not in reserved)]
        if here == DEPOT:
            cands = [x for x in cands if x != DEPOT]
        # Each leg once per robot and mission (its samples must not share a mission's draws),
        # and a leg tried enough that never completed is no way to anywhere; with none left,
        # home (a repeat, not kept).
        cands = [
            x for x in cands
            if leg_key(t, here, x) not in driven[rid] and leg_key(t, here, x) not in failing
        ]
        if not cands:
            return DEPOT if here != DEPOT else None

        def score(x: str) -> tuple[int, int]:
            # The leg's own shortfall plus the largest one a leg out of x still has (so that
            # robots head for where the missing legs start); inspections only break ties.
            onward = max((short(leg_key(t, x, y)) for y in targets if y != x), default=0)
            return short(leg_key(t, here, x)) + onward, short(dwell_key(t, x))

        scores = {x: score(x) for x in cands}
        most = max(scores.values())
        best = [x for x in cands if scores[x] == most]
        return best[int(rng.integers(len(best)))]

    def dispatch(rid: str) -> None:
        target = choose(rid)
        if target is None:
            done.add(rid)
            return
        k = leg_key(types[rid], ms.robots[rid].location, target)
        if k not in driven[rid]:
            driven[rid].add(k)
            need[k] = need.get(k, 0) - 1
            if target != DEPOT and target not in reached[rid]:
                reached[rid].add(target)
                dk = dwell_key(types[rid], target)
                need[dk] = need.get(dk, 0) - 1
        taken[rid] += 1
        ms.start_option(rid, target)

    for rid in types:
        dispatch(rid)
    while True:
        ended = ms.run_until_decision()
        if not ended:
            return
        for rec in ended:
            recorder.add(types[rec.robot], rec)
        for rid, r in ms.robots.items():
            if r.phase == Phase.IDLE and rid not in done:
                dispatch(rid)


def _holdout_mission(ms, plant, settings, pred, rng, seed: int,
                     served: Mapping[str, Sequence[str]],
                     allowed: frozenset[str] = frozenset()) -> dict[str, Any]:
    """An exploring AMARL team: each point dealt to a robot whose type the coverage missions
    showed can serve it, visits in a random order, returns at random; with ``allowed``, a
    robot goes on only to the first of its visits left that an allowed leg leads to, and home
    when none does (every dock leg is allowed)."""
    from amarl_sim.sim.mission import Phase

    ids = list(plant.fleet.robot_ids)
    types = {rid: t.name for rid, t in zip(ids, plant.fleet.types, strict=True)}
    owner = {}
    for p in plant.world.point_names:
        cands = list(served.get(p, ids))
        if cands:
            owner[p] = cands[int(rng.integers(len(cands)))]
    todo = {rid: [p for p in plant.world.point_names if owner.get(p) == rid] for rid in ids}
    queue = {rid: [] for rid in ids}
    for rid in ids:
        visits = [p for p in todo[rid] for _ in range(plant.world.mission.visits_per_point)]
        rng.shuffle(visits)
        queue[rid] = visits
    caps = _caps(settings)
    stopped: set[str] = set()

    def choose(rid: str) -> str | None:
        r, t = ms.robots[rid], types[rid]
        here = r.location
        if rid in stopped or not queue[rid]:
            return DEPOT if here != DEPOT else None
        if here != DEPOT and rng.random() < settings.return_prob:
            return DEPOT
        order = [p for p in queue[rid] if p != here]
        if allowed and here != DEPOT:
            order = [p for p in order if leg_key(t, here, p) in allowed]
        if not order:
            return DEPOT
        nxt = order[0]
        if not pred.fits(t, here, nxt, r.battery.used_pct, r.dose.risk, caps):
            stopped.add(rid)  # the rest would not fit the caps: home
            return DEPOT if here != DEPOT else None
        queue[rid].remove(nxt)
        return nxt

    for rid in ids:
        if (target := choose(rid)) is not None:
            ms.start_option(rid, target)
    while True:
        ended = ms.run_until_decision()
        if not ended:
            break
        for rid, r in ms.robots.items():
            if r.phase == Phase.IDLE and (target := choose(rid)) is not None:
                ms.start_option(rid, target)
    robots = {}
    for rid, r in ms.robots.items():
        robots[rid] = {
            "type": types[rid],
            "ok": r.phase != Phase.FAILED,
            "energy_pct": r.battery.used_pct,
            "risk": r.dose.risk,
            "options": [
                [
                    o.origin,
                    o.target,
                    int(o.success),
                    o.travel_energy_pct,
                    o.travel_risk,
                    o.energy_pct - o.travel_energy_pct,
                    o.risk - o.travel_risk,
                ]
                for o in r.options
            ],
        }
    return {"seed": seed, "robots": robots}


# ---------------------------------------------------------------------------------- running


def _merge(into: dict[str, Any], part: Mapping[str, Any]) -> None:
    for kind in ("legs", "dwell"):
        for key, entry in part[kind].items():
            mine = into[kind].setdefault(key, {k: [] for k in entry})
            for k, values in entry.items():
                mine[k].extend(values)
    into["holdout"].extend(part["holdout"])
    into["repeats"] = into.get("repeats", 0) + part.get("repeats", 0)
    into["sim_time_s"] += part["sim_time_s"]
    into["missions"][part["kind"]] += part["missions"]


def _served(samples: Mapping[str, Any], plant: Any) -> dict[str, tuple[str, ...]]:
    """Point -> the robots whose type completed its inspection and both depot legs."""

    def done(kind: str, key: str) -> bool:
        return len(samples[kind].get(key, {}).get("e", [])) >= 2

    out = {}
    for p in plant.world.point_names:
        out[p] = tuple(
            rid for rid, t in zip(plant.fleet.robot_ids, plant.fleet.types, strict=True)
            if done("dwell", dwell_key(t.name, p)) and done("legs", leg_key(t.name, DEPOT, p))
            and done("legs", leg_key(t.name, p, DEPOT))
        )
    return out


def _failing(samples: Mapping[str, Any], n: int) -> frozenset[str]:
    """Legs with at least ``n`` tries and not one completed."""
    return frozenset(
        key for key, entry in samples["legs"].items()
        if not entry["e"] and len(entry["fail"]) >= n
    )


def _short(samples: Mapping[str, Any], legs: set[str], dwell: set[str], n: int) -> dict[str, int]:
    """Entries still short of ``n`` tries (completed options, and failures of the leg itself:
    a leg that always fails is known after ``n`` tries too). Legs out of a point no leg into
    it has reached after ``n`` tries each are not asked for: that point cannot be reached."""

    def tries(key: str) -> tuple[int, int]:
        entry = samples["legs"].get(key, {})
        ok = len(entry.get("e", []))
        return ok, ok + len(entry.get("fail", []))

    unreachable = set()
    for key in dwell:
        rtype, point = key.split(":")
        into = [tries(k) for k in legs if k.startswith(f"{rtype}:") and k.endswith(f">{point}")]
        if into and all(ok == 0 and total >= n for ok, total in into):
            unreachable.add((rtype, point))
    need = {}
    for key in legs:
        rtype, pair = key.split(":")
        if (rtype, pair.split(">")[0]) in unreachable:
            continue
        have = tries(key)[1]
        if have < n:
            need[key] = n - have
    for key in dwell:
        if tuple(key.split(":")) in unreachable:
            continue
        have = len(samples["dwell"].get(key, {}).get("e", []))
        if have < n:
            need[key] = n - have
    return need


#: Bump when what :func:`calibrate_team` keeps of an interrupted calibration changes.
PROGRESS_VERSION = 1


def _read_progress(path: Path | None) -> dict[str, Any] | None:
    """What an interrupted calibration kept at ``path`` (written atomically, so whole or
    absent); ``None`` when there is none of this version."""
    if path is None or not path.exists():
        return None
    state = json.loads(path.read_text())
    return state if state.get("version") == PROGRESS_VERSION else None


def calibrate_team(
    plant: Any, settings: TeamCalibrationSettings, model: Mapping[str, Mapping[str, float]],
    workers: int = 1, progress: bool = False, progress_file: str | Path | None = None,
    choose: Callable[[Mapping[str, Any]], Any] | None = None,
) -> dict[str, Any]:
    """Run the coverage and held-out missions (on ``workers`` processes); returns the samples.

    The full mode (``settings.mode``): coverage rounds until every entry has
    ``min_samples``, then the held-out missions. The targeted mode: coverage rounds until
    every entry has ``first_samples``, the held-out missions (the same as the full mode's:
    the same seeds and, once every robot serves every point, the same dealing), then
    :func:`_top_up`: ``choose`` (the synthesis on the table of the samples so far) names an
    allocation, the entries it and its AMARL mask envelope can use are topped up to
    ``min_samples``, and again, until the allocation it names has all of its entries.

    Args:
        plant: world, fleet and option paths.
        settings: the calibration's settings.
        model: the path model's predictions per leg and inspection key (``energy_pct``,
            ``risk``), for the caps.
        workers: worker processes (1: run here).
        progress: show a progress bar of missions.
        progress_file: where to keep what is done (after each coverage round and each
            held-out job), so that a calibration stopped by a signal or a kill goes on from
            there when called again with the same file; the caller names it after the
            calibration's inputs. Every mission is seeded from its kind and index and the
            rounds merge in a fixed order, so the samples are the same either way.
        choose: the targeted mode's synthesis: samples -> the allocation's entries
            (:func:`allocation_entries`), or ``None`` where the table so far has no safe
            allocation (then every entry is topped up). Deterministic in the samples, so a
            resumed calibration chooses as an unstopped one.
    """
    t0 = time.perf_counter()
    names = list(plant.world.locations)
    types = sorted({t.name for t in plant.fleet.types})
    legs, dwell = entries(types, names)
    # The first pass's legs: all, or with near_legs (targeted only) the near ones and the dock's.
    near = settings.near_legs
    first_legs = first_pass_legs(types, names, model, near)
    allowed = frozenset(first_legs) if near else frozenset()
    n = settings.samples_needed
    samples: dict[str, Any] = {"legs": {}, "dwell": {}, "holdout": [], "sim_time_s": 0.0,
                               "missions": {"coverage": 0, "holdout": 0}, "repeats": 0}
    progress_path = Path(progress_file) if progress_file is not None else None
    kept = _read_progress(progress_path)
    per_batch = settings.batch_missions
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(desc=f"team calibration {plant.world.name}", unit="mission",
                   total=settings.holdout_missions + settings.round_batches * per_batch)
    pool = ProcessPoolExecutor(workers, mp_context=_spawn()) if workers > 1 else None
    # Held-out jobs waiting to run, and their results by batch. They fill the workers that a
    # coverage round leaves idle while its last jobs finish (each round waits for all of its
    # jobs); they are merged after the coverage, in batch order, whatever ran when.
    holdout_todo: list[_Job] = []
    holdout_running: dict[Any, int] = {}
    holdout_done: dict[int, dict[str, Any]] = {}
    rounds = next_batch = 0
    started = False
    served_for_holdout: dict[str, tuple[str, ...]] = {}
    # The targeted mode's state: its held-out missions merged, and each allocation it chose
    # with the entries it topped up for it.
    targeted: dict[str, Any] = {"holdout_merged": False, "iterations": [], "converged": False}
    if settings.mode == "targeted" and choose is None:
        raise ValueError("the targeted team calibration needs choose (what allocation a table "
                         "gives): derive_abstraction passes it")

    def keep() -> None:
        """Write what is done so far to the progress file (coverage merged, held-out kept)."""
        if progress_path is None:
            return
        write_text_atomic(progress_path, json.dumps({
            "version": PROGRESS_VERSION, "samples": samples, "rounds": rounds,
            "next_batch": next_batch, "started": started, "served": served_for_holdout,
            "holdout_done": {str(b): r for b, r in holdout_done.items()},
            **({"targeted": targeted} if settings.mode == "targeted" else {}),
        }))

    def collect(fut: Any) -> None:
        batch = holdout_running.pop(fut)
        holdout_done[batch] = fut.result()
        if bar is not None:
            bar.update(holdout_done[batch]["missions"])
        keep()

    def run(jobs: list[_Job]) -> list[dict[str, Any]]:
        if pool is None:
            results = []
            for job in jobs:
                results.append(run_job(plant, settings, model, job))
                if bar is not None:
                    bar.update(job.missions)
            return results
        futures = [pool.submit(run_job, plant, settings, model, job) for job in jobs]
        left = set(futures)
        while left:
            busy = len(left) + len(holdout_running)
            while holdout_todo and busy < workers:  # a worker would idle: a held-out job
                job = holdout_todo.pop(0)
                holdout_running[pool.submit(run_job, plant, settings, model, job)] = job.batch
                busy += 1
            done, _ = wait(left | set(holdout_running), return_when=FIRST_COMPLETED)
            for fut in done:
                if fut in holdout_running:
                    collect(fut)
                else:
                    left.discard(fut)
                    if bar is not None:
                        bar.update(fut.result()["missions"])
        return [fut.result() for fut in futures]  # in submission order: the same samples

    robots_of = {t: sum(1 for x in plant.fleet.types if x.name == t) for t in types}

    def jobs_for(need: Mapping[str, int]) -> int:
        # Fewer jobs when little is missing (each job drives until its copy of the shortfall
        # is met), but enough missions for the entry furthest short: a robot adds at most one
        # sample to an entry per mission.
        missions = max(math.ceil(v / robots_of[k.split(":")[0]]) for k, v in need.items())
        want = max(2, math.ceil(sum(need.values()) / 300), math.ceil(missions / per_batch))
        return min(settings.round_batches, want)

    def holdout_jobs(served: Mapping[str, tuple[str, ...]]) -> list[_Job]:
        nonlocal served_for_holdout
        served_for_holdout = {p: tuple(ids) for p, ids in served.items()}
        return [
            _Job("holdout", b, min(per_batch, settings.holdout_missions - b * per_batch),
                 served=served_for_holdout, allowed=allowed)
            for b in range(math.ceil(settings.holdout_missions / per_batch))
            if b not in holdout_done  # kept by an interrupted calibration
        ]

    if kept is not None:  # an interrupted calibration of the same inputs: go on from it
        samples, rounds, next_batch = kept["samples"], kept["rounds"], kept["next_batch"]
        holdout_done = {int(b): r for b, r in kept["holdout_done"].items()}
        started = kept["started"]
        targeted = kept.get("targeted", targeted)
        if started and not targeted.get("holdout_merged"):
            holdout_todo = holdout_jobs(kept["served"])
        if bar is not None:
            bar.update(samples["missions"]["coverage"]
                       + sum(r["missions"] for r in holdout_done.values()))
    stopped = True
    try:
        first = settings.first_pass_samples  # n, unless targeted

        def cover(want_legs: set[str], want_dwell: set[str], k: int,
                  each_round: Callable[[], None] | None = None) -> dict[str, int]:
            """Coverage rounds until the entries asked for have ``k`` tries (or the rounds
            run out); returns what they still lack."""
            nonlocal next_batch, rounds, holdout_todo, started
            need = _short(samples, want_legs, want_dwell, k)
            while need and rounds < settings.max_rounds:
                # Job indices count on, so each mission keeps its own seed.
                jobs_now = jobs_for(need)
                failing = _failing(samples, k)
                jobs = [
                    _Job("coverage", next_batch + b, per_batch, need, failing)
                    for b in range(jobs_now)
                ]
                for res in run(jobs):
                    _merge(samples, res)
                next_batch += jobs_now
                if not started:
                    # Each point is dealt only to robots whose type served it (completed its
                    # inspection and both depot legs twice). That only grows with samples, so
                    # once every robot serves every point it is what the coverage's end would
                    # give: the held-out jobs can start, in the gaps of the rounds to come.
                    served = _served(samples, plant)
                    if all(len(ids) == len(plant.fleet.robot_ids) for ids in served.values()):
                        holdout_todo, started = holdout_jobs(served), True
                rounds += 1
                if each_round is not None:
                    each_round()
                keep()
                need = _short(samples, want_legs, want_dwell, k)
                if bar is not None and need:
                    bar.total += jobs_for(need) * per_batch
                    bar.set_postfix(short=len(need), samples_short=sum(need.values()))
            return need

        if not targeted.get("holdout_merged"):
            need = cover(first_legs, dwell, first)
            if not started:  # some point is not served by every robot: as the coverage left it
                holdout_todo, started = holdout_jobs(_served(samples, plant)), True
                keep()
            # The held-out jobs not yet run, each kept as it ends; then all of them merged in
            # batch order.
            rest, holdout_todo = holdout_todo, []
            if pool is None:
                for job in rest:
                    holdout_done[job.batch] = run_job(plant, settings, model, job)
                    if bar is not None:
                        bar.update(job.missions)
                    keep()
            else:
                for job in rest:
                    holdout_running[pool.submit(run_job, plant, settings, model, job)] = job.batch
            while holdout_running:
                done, _ = wait(set(holdout_running), return_when=FIRST_COMPLETED)
                for fut in done:
                    collect(fut)
            for batch in sorted(holdout_done):
                _merge(samples, holdout_done[batch])
            if settings.mode == "targeted":
                targeted["holdout_merged"] = True
                keep()
        if settings.mode == "targeted":
            need = _top_up(samples, targeted, choose, legs, dwell, n, cover, keep)
        stopped = False
    finally:
        if pool is not None:
            # Stopped (a signal, an error): the workers are killed, not waited for (a job is
            # minutes of missions); what was done is in the progress file.
            workers_now = list((getattr(pool, "_processes", None) or {}).values())
            pool.shutdown(wait=not stopped, cancel_futures=stopped)
            if stopped:
                for proc in workers_now:
                    proc.terminate()
                for proc in workers_now:
                    proc.join(10)
        if bar is not None:
            bar.close()
    samples.update(
        rounds=rounds,
        short=dict(sorted(need.items())),
        min_samples=n,
        wall_s=time.perf_counter() - t0,
    )
    if settings.mode == "targeted":
        samples["targeted"] = _targeted_record(samples, targeted, legs, dwell, n, first)
        if near:
            samples["targeted"].update(near_legs=near, first_pass_legs=len(first_legs),
                                       never_driven=sum(1 for k in legs
                                                        if k not in samples["legs"]))
    return samples


def allocation_entries(
    robots: Iterable[tuple[str, Sequence[str]]],
) -> tuple[set[str], set[str]]:
    """The entries an allocation and its AMARL mask envelope can use, by key: per robot
    ``(type, points)``, every leg among its points and the dock (either way) and its points'
    inspections, for its type."""
    legs: set[str] = set()
    dwell: set[str] = set()
    for rtype, points in robots:
        places = [DEPOT, *points]
        legs |= {leg_key(rtype, a, b) for a in places for b in places if a != b}
        dwell |= {dwell_key(rtype, p) for p in points}
    return legs, dwell


def _top_up(samples: dict[str, Any], state: dict[str, Any], choose: Callable[..., Any],
            legs: set[str], dwell: set[str], n: int, cover: Callable[..., dict[str, int]],
            keep: Callable[[], None]) -> dict[str, int]:
    """The targeted mode's loop: ``choose`` an allocation on the samples so far, top up the
    entries it can use to ``n`` tries, and again, until the allocation chosen has them all
    (it ends: every pass but the last adds samples to an entry short of ``n``, and entries
    only gain samples) or the rounds run out. ``state`` (kept in the progress file) holds
    each allocation chosen, its entries and the rounds spent on them; returns what the last
    one's entries still lack (nothing, unless the rounds ran out)."""
    its = state["iterations"]
    while not state["converged"] and not state.get("out_of_rounds"):
        if not its or its[-1]["done"]:
            robots = choose(samples)  # robot id -> (type, points), or None: no safe one
            if robots is None:
                want_legs, want_dwell, label = set(legs), set(dwell), None
            else:
                want_legs, want_dwell = allocation_entries(robots.values())
                label = {rid: {"type": t, "points": list(pts)} for rid, (t, pts) in
                         sorted(robots.items())}
            short = _short(samples, want_legs, want_dwell, n)
            its.append({"allocation": label, "legs": sorted(want_legs),
                        "dwell": sorted(want_dwell), "short": len(short), "rounds": 0,
                        "done": not short})
            if not short:
                state["converged"] = True
                keep()
                break
            keep()
        it = its[-1]

        def counted(it: dict[str, Any] = it) -> None:
            it["rounds"] += 1

        need = cover(set(it["legs"]), set(it["dwell"]), n, counted)
        it["done"] = True
        if need:
            state["out_of_rounds"] = True
        keep()
    it = its[-1]
    return _short(samples, set(it["legs"]), set(it["dwell"]), n)


def _targeted_record(samples: Mapping[str, Any], state: Mapping[str, Any], legs: set[str],
                     dwell: set[str], n: int, first: int) -> dict[str, Any]:
    """What the targeted mode did, and which entries it left provisional: those no
    allocation it chose could use, with fewer than ``n`` tries (an entry another robot's
    traffic drove to ``n`` is full whatever chose it)."""
    targets_legs = {k for it in state["iterations"] for k in it["legs"]}
    targets_dwell = {k for it in state["iterations"] for k in it["dwell"]}

    def tries(kind: str, key: str) -> int:
        entry = samples[kind].get(key, {})
        return len(entry.get("e", [])) + len(entry.get("fail", []))

    its = state["iterations"]
    return {
        "first_samples": first, "full_samples": n,
        "converged": bool(state["converged"]),
        "allocation": its[-1]["allocation"] if its else None,
        "iterations": [{k: v for k, v in it.items() if k not in ("legs", "dwell")}
                       | {"entries": len(it["legs"]) + len(it["dwell"])} for it in its],
        "full": {"legs": sorted(targets_legs), "dwell": sorted(targets_dwell)},
        "provisional": {
            "legs": sorted(k for k in legs if k not in targets_legs and tries("legs", k) < n),
            "dwell": sorted(k for k in dwell
                            if k not in targets_dwell and tries("dwell", k) < n),
        },
    }


def _spawn():
    import multiprocessing as mp

    return mp.get_context("spawn")


# ------------------------------------------------------------------------- table and check


def entry_statistics(samples: Mapping[str, Any], confidence: float) -> dict[str, Any]:
    """Per leg and inspection: n, mean, std and the upper bound of energy, risk and duration,
    and the legs' success counts."""
    out: dict[str, Any] = {"legs": {}, "dwell": {}}
    for kind in ("legs", "dwell"):
        for key, entry in sorted(samples[kind].items()):
            rec: dict[str, Any] = {}
            for q, name in (("e", "energy_pct"), ("r", "risk"), ("d", "duration_s")):
                rec[name] = asdict(quantile_ucb(entry[q], confidence, confidence))
            if kind == "legs":
                fails, ok = len(entry["fail"]), len(entry["e"])
                total = fails + ok
                rec["success"] = {
                    "n": total, "failures": fails, "cut_short": len(entry["cut"]),
                    "p": ok / total if total else 0.0,
                    "lcb": clopper_pearson_lower(ok, total, confidence),
                    "reasons": sorted(set(entry["fail"])),
                }
            out[kind][key] = rec
    return out


def priced_statistics(statistics: Mapping[str, Any], model: Mapping[str, Mapping[str, float]],
                      legs: Iterable[str]) -> tuple[dict[str, Any], dict[str, Any]]:
    """``statistics`` with every leg of ``legs`` that it lacks, or has too few samples to
    bound (and never failed), priced from the path model, for choosing an allocation (never
    for a claim): each quantity the model's prediction times the largest ratio of measured
    mean to prediction over the type's legs with a bound (so that a leg not driven costs at
    least what the model's worst-predicted driven leg would suggest), success 1. Returns the
    statistics and, per type, the ratios used and the legs priced."""
    out = {"legs": dict(statistics["legs"]), "dwell": dict(statistics["dwell"])}
    quantities = ("energy_pct", "risk", "duration_s")
    ratios: dict[str, dict[str, float]] = {}
    for key, rec in statistics["legs"].items():
        pred = model.get(key)
        if pred is None or rec["energy_pct"]["ucb"] is None:
            continue
        mine = ratios.setdefault(key.split(":")[0], dict.fromkeys(quantities, 1.0))
        for q in quantities:
            if pred[q] > 1e-12 and rec[q]["n"]:
                mine[q] = max(mine[q], rec[q]["mean"] / pred[q])
    priced: dict[str, list[str]] = {}
    for key in sorted(legs):
        rec = out["legs"].get(key)
        if rec is not None and (rec["energy_pct"]["ucb"] is not None
                                or rec["success"]["failures"]):
            continue  # measured, or failed where it was tried: as the samples say
        rtype = key.split(":")[0]
        pred = model.get(key)
        if pred is None:
            continue
        ratio = ratios.get(rtype, dict.fromkeys(quantities, 1.0))
        entry = {}
        for q in quantities:
            v = pred[q] * ratio[q]
            entry[q] = {"n": 0, "mean": v, "std": 0.0, "ucb": v, "method": "priced"}
        entry["success"] = {"n": 0, "failures": 0, "cut_short": 0, "p": 1.0, "lcb": 0.0,
                            "reasons": []}
        out["legs"][key] = entry
        priced.setdefault(rtype, []).append(key)
    return out, {t: {"ratios": ratios.get(t, dict.fromkeys(quantities, 1.0)), "legs": ks}
                 for t, ks in sorted(priced.items())}


def mission_factor(
    samples: Mapping[str, Any], statistics: Mapping[str, Any], confidence: float
) -> dict[str, Any]:
    """The mission factors from the held-out missions (see the module docstring): per robot
    type, ``rho`` of a robot's energy (its measured energy over the sum of its options'
    means), and ``rho`` of the team's risk.

    One ratio per mission and factor: for a type's energy, the worst (largest) ratio of that
    type's robots in the mission, since the robots of one mission share its draws (source
    strengths, traffic) and are not the independent samples the order statistic counts; for the
    risk, the team's. A robot-mission counts when the robot completed its options and the table
    has every entry it used; a robot without options adds nothing; a mission adds a type's
    ratio when at least one of that type's robots counts, and its risk when all of its robots
    count. (Until plant model 6 the energy factors pooled one ratio per robot-mission:
    ``docs/assurance.md``, section 3.)
    """

    def mean(kind: str, key: str, quantity: str) -> float | None:
        rec = statistics[kind].get(key)
        return None if rec is None or rec[quantity]["n"] == 0 else rec[quantity]["mean"]

    energy: dict[str, list[float]] = {}
    risk: list[float] = []
    excluded = 0
    robot_missions: dict[str, int] = {}
    for mission in samples["holdout"]:
        team_measured, team_mean, whole = 0.0, 0.0, True
        worst: dict[str, float] = {}  # per type, the largest energy ratio of its robots
        for rec in mission["robots"].values():
            if not rec["options"]:
                continue
            sums = _robot_sums(rec, mean) if rec["ok"] else None
            if sums is None:
                whole = False
                excluded += 1
                continue
            measured_e, measured_r, mean_e, mean_r = sums
            if mean_e > 0:
                rtype = rec["type"]
                worst[rtype] = max(worst.get(rtype, 0.0), measured_e / mean_e)
                robot_missions[rtype] = robot_missions.get(rtype, 0) + 1
            team_measured, team_mean = team_measured + measured_r, team_mean + mean_r
        for rtype, ratio in worst.items():
            energy.setdefault(rtype, []).append(ratio)
        if whole and team_mean > 0:
            risk.append(team_measured / team_mean)

    def factor(ratios: list[float], what: str) -> dict[str, Any]:
        bound = quantile_ucb(ratios, confidence, confidence)
        if bound.ucb is None:
            raise ConfigError(
                "team calibration", "holdout_missions",
                f"{len(ratios)} usable held-out {what}: too few for a mission factor",
                "raise holdout_missions (a held-out robot-mission counts when none of its "
                "options failed)",
            )
        # never below the means themselves
        return {"rho": max(1.0, bound.ucb), "bound": asdict(bound), **_summary(ratios)}

    return {
        "energy": {
            t: {**factor(v, f"missions of the {t}"), "per": "mission",
                "robot_missions": robot_missions[t]}
            for t, v in sorted(energy.items())
        },
        "risk": factor(risk, "missions"),
        "robot_missions_excluded": excluded,
    }


def _robot_sums(rec: Mapping[str, Any], mean) -> tuple[float, float, float, float] | None:
    """(measured energy, measured risk, sum of means of energy, of risk) of one robot-mission;
    None if the table lacks an entry it used."""
    measured_e = measured_r = mean_e = mean_r = 0.0
    for origin, target, _ok, te, tr, de, dr in rec["options"]:
        if origin == target:
            continue
        parts = [mean("legs", leg_key(rec["type"], origin, target), q) for q in QUANTITY_KEYS]
        if target != DEPOT:
            for i, q in enumerate(QUANTITY_KEYS):
                d = mean("dwell", dwell_key(rec["type"], target), q)
                parts[i] = None if d is None or parts[i] is None else parts[i] + d
        if None in parts:
            return None
        mean_e, mean_r = mean_e + parts[0], mean_r + parts[1]
        measured_e, measured_r = measured_e + te + de, measured_r + tr + dr
    return measured_e, measured_r, mean_e, mean_r


QUANTITY_KEYS = ("energy_pct", "risk")


def _summary(values: Sequence[float]) -> dict[str, float]:
    if not values:
        return {"n": 0}
    v = np.sort(np.asarray(values, dtype=float))
    return {"n": len(v), "median": float(np.median(v)), "q95": float(np.quantile(v, 0.95)),
            "max": float(v[-1])}


def build_table(
    plant: Any, statistics: Mapping[str, Any], factors: Mapping[str, Any], confidence: float,
    provenance: Mapping[str, Any],
) -> tuple[AbstractionTable, list[str]]:
    """The conservative table: per mission, every energy its mean times its type's energy
    ``rho`` and every risk its mean times the risk ``rho`` (:func:`mission_factor`; durations
    their per-option bound); per option, each entry's quantile bound beside it.

    Returns the table and notes on what was left out (legs never completed, points a type
    cannot serve, entries with too few samples for any bound).
    """
    notes: list[str] = []
    rho_r = factors["risk"]["rho"]
    rho_e = {t: f["rho"] for t, f in factors["energy"].items()}
    legs: dict[tuple[str, str, str], OptionCost] = {}
    for key, rec in statistics["legs"].items():
        rtype, pair = key.split(":")
        a, b = pair.split(">")
        e, r, d = rec["energy_pct"], rec["risk"], rec["duration_s"]
        if rec["success"]["p"] <= 0.0 or e["ucb"] is None or r["ucb"] is None:
            notes.append(f"leg {key} left out: {rec['success']['n']} tries, "
                         f"{e['n']} completed")
            continue
        if rtype not in rho_e:
            notes.append(f"leg {key} left out: no held-out mission measured a {rtype}")
            continue
        legs[(rtype, a, b)] = OptionCost(
            rtype, a, b, rho_e[rtype] * e["mean"], rho_r * r["mean"], d["ucb"],
            rec["success"]["p"],
            energy_pct_std=e["std"], risk_std=r["std"], n=e["n"], energy_pct_mean=e["mean"],
            risk_mean=r["mean"], duration_s_mean=d["mean"], energy_pct_ucb=e["ucb"],
            risk_ucb=r["ucb"],
        )
    dwell: dict[tuple[str, str], DwellCost] = {}
    for key, rec in statistics["dwell"].items():
        rtype, point = key.split(":")
        e, r, d = rec["energy_pct"], rec["risk"], rec["duration_s"]
        if e["ucb"] is None or r["ucb"] is None or rtype not in rho_e:
            notes.append(f"inspection {key} left out: {e['n']} samples")
            continue
        dwell[(rtype, point)] = DwellCost(
            rtype, point, rho_e[rtype] * e["mean"], rho_r * r["mean"], d["ucb"],
            energy_pct_std=e["std"],
            risk_std=r["std"], n=e["n"], energy_pct_mean=e["mean"], risk_mean=r["mean"],
            duration_s_mean=d["mean"], energy_pct_ucb=e["ucb"], risk_ucb=r["ucb"],
        )
    # A type serves a point with both depot legs and the inspection, or not at all.
    for rtype in sorted({t.name for t in plant.fleet.types}):
        for p in plant.world.point_names:
            parts = [(rtype, DEPOT, p) in legs, (rtype, p) in dwell, (rtype, p, DEPOT) in legs]
            if any(parts) and not all(parts):
                legs.pop((rtype, DEPOT, p), None)
                legs.pop((rtype, p, DEPOT), None)
                dwell.pop((rtype, p), None)
                notes.append(f"{rtype} does not serve {p}: a depot leg or its inspection is "
                             "missing from the calibration")
            if not any(parts):
                notes.append(f"{rtype} does not serve {p}: never completed in the calibration")
        served = {p for (t, p) in dwell if t == rtype}
        for t, a, b in list(legs):
            if t == rtype and DEPOT not in (a, b) and not (a in served and b in served):
                del legs[(t, a, b)]
    m = plant.world.mission
    table = AbstractionTable(
        world=plant.world.name, points=plant.world.point_names,
        robots=tuple(zip(plant.fleet.robot_ids, (t.name for t in plant.fleet.types), strict=True)),
        visits=m.visits_per_point, max_risk=m.max_risk, min_battery_pct=m.min_battery_pct,
        legs=legs, dwell=dwell, world_hash=plant.world.hash, fleet_hash=plant.fleet.hash,
        basis=bound_basis(confidence, factors), provenance=provenance,
    )
    return table, notes


def provisional_entries(table: AbstractionTable) -> tuple[set[tuple[str, str, str]],
                                                         set[tuple[str, str]]]:
    """The table's provisional entries (legs, inspections): those a targeted team calibration
    left with its first pass's samples only (``provenance["targeted"]["provisional"]``); none
    for any other table. Their means price allocations while one is chosen, never a claim."""
    rec = (table.provenance or {}).get("targeted") or {}
    prov = rec.get("provisional") or {}
    legs = set()
    for key in prov.get("legs", ()):
        rtype, pair = key.split(":")
        a, b = pair.split(">")
        legs.add((rtype, a, b))
    dwell = {tuple(key.split(":")) for key in prov.get("dwell", ())}
    return legs & set(table.legs), dwell & set(table.dwell)


def require_calibrated(table: AbstractionTable, robots: Iterable[tuple[str, Sequence[str]]],
                       source: str, what: str = "a claim") -> None:
    """Refuse an allocation (per robot ``(type, points)``) whose routes or AMARL mask
    envelope would use a provisional entry of ``table`` (:func:`provisional_entries`).

    Raises:
        ConfigError: naming ``source``, the entries, and the fix.
    """
    prov_legs, prov_dwell = provisional_entries(table)
    if not prov_legs and not prov_dwell:
        return
    want_legs, want_dwell = allocation_entries(robots)
    bad = sorted({leg_key(*k) for k in prov_legs} & want_legs) + sorted(
        {dwell_key(*k) for k in prov_dwell} & want_dwell)
    if bad:
        full = table.provenance["targeted"]["full_samples"]
        shown = ", ".join(bad[:6]) + (f" and {len(bad) - 6} more" if len(bad) > 6 else "")
        raise ConfigError(
            source, "allocation",
            f"the allocation's routes and AMARL mask can use {len(bad)} entries that the "
            f"targeted team calibration left provisional (its first pass's samples, fewer "
            f"than {full}): {shown}; {what} needs every entry it rests on calibrated",
            "synthesise with amarl synth --calibration targeted (it tops up the entries of the "
            "allocation it chooses) or --calibration team (every entry calibrated)",
        )


def calibrated_part(table: AbstractionTable) -> AbstractionTable:
    """The table without its provisional entries (:func:`provisional_entries`), and without
    what a type then no longer serves (a point's depot legs and inspection go together, as
    :func:`build_table` keeps them): what a synthesis may choose from when its allocation is
    used at once, with no top-up (the runtime monitor's). Any other table: itself."""
    import dataclasses

    prov_legs, prov_dwell = provisional_entries(table)
    if not prov_legs and not prov_dwell:
        return table
    legs = {k: v for k, v in table.legs.items() if k not in prov_legs}
    dwell = {k: v for k, v in table.dwell.items() if k not in prov_dwell}
    for rtype in sorted({t for _, t in table.robots}):
        for p in table.points:
            if not ((rtype, DEPOT, p) in legs and (rtype, p) in dwell
                    and (rtype, p, DEPOT) in legs):
                legs.pop((rtype, DEPOT, p), None)
                legs.pop((rtype, p, DEPOT), None)
                dwell.pop((rtype, p), None)
        served = {p for (t, p) in dwell if t == rtype}
        for t, a, b in list(legs):
            if t == rtype and DEPOT not in (a, b) and not (a in served and b in served):
                del legs[(t, a, b)]
    return dataclasses.replace(table, legs=legs, dwell=dwell)


def bound_basis(confidence: float, factors: Mapping[str, Any]) -> str:
    """The table's ``basis``: means times the mission factors at ``confidence``."""
    energy = ", ".join(f"{t} {f['rho']:.4f}" for t, f in factors["energy"].items())
    return (f"mean x mission factor (energy: {energy}; risk {factors['risk']['rho']:.4f}; "
            f"q{confidence:g} ucb @{confidence:g})")


def option_bound(table: AbstractionTable, rtype: str, origin: str, target: str,
                 quantity: str) -> float | None:
    """An option's bound (its leg plus, at a point, the inspection); None if the table lacks it."""
    leg = table.legs.get((rtype, origin, target))
    if leg is None:
        return None
    value = getattr(leg, quantity)
    if target != DEPOT and origin != target:
        d = table.dwell.get((rtype, target))
        if d is None:
            return None
        value += getattr(d, quantity)
    return value


def holdout_check(table: AbstractionTable, samples: Mapping[str, Any],
                  confidence: float) -> dict[str, Any]:
    """Compare the held-out missions with the table.

    Per robot-mission: did its options together cost more energy, or more risk, than the sum
    of their table values (the mission bound)? Per mission: did any robot's? These missions
    also set the mission factor, so the counts describe the fit, not a test. Per option
    entry: is the measured value at or under the entry's per-option bound (the calibration
    share)? Robot-missions with an option the table lacks, or with a failed option, are
    counted apart.
    """
    robot_missions = over_e = over_r = excluded = 0
    missions = missions_over = 0
    ratio_e: list[float] = []
    ratio_r: list[float] = []
    entries = {"travel_energy": [0, 0], "travel_risk": [0, 0],
               "inspection_energy": [0, 0], "inspection_risk": [0, 0]}
    for mission in samples["holdout"]:
        counted, over = False, False
        for rec in mission["robots"].values():
            rtype = rec["type"]
            if not rec["options"]:
                continue
            if not rec["ok"]:
                excluded += 1
                continue
            bound_e = bound_r = 0.0
            measured_e = measured_r = 0.0
            missing = False
            for origin, target, _ok, te, tr, de, dr in rec["options"]:
                if origin == target:
                    continue
                be = option_bound(table, rtype, origin, target, "energy_pct")
                br = option_bound(table, rtype, origin, target, "risk")
                if be is None or br is None:
                    missing = True
                    break
                bound_e, bound_r = bound_e + be, bound_r + br
                measured_e, measured_r = measured_e + te + de, measured_r + tr + dr
                leg = table.legs[(rtype, origin, target)]
                _tally(entries["travel_energy"], te, per_option(leg, "energy_pct"))
                _tally(entries["travel_risk"], tr, per_option(leg, "risk"))
                if target != DEPOT:
                    d = table.dwell[(rtype, target)]
                    _tally(entries["inspection_energy"], de, per_option(d, "energy_pct"))
                    _tally(entries["inspection_risk"], dr, per_option(d, "risk"))
            if missing:
                excluded += 1
                continue
            robot_missions += 1
            counted = True
            e_over, r_over = measured_e > bound_e, measured_r > bound_r
            over_e += e_over
            over_r += r_over
            over = over or e_over or r_over
            if bound_e > 0:
                ratio_e.append(measured_e / bound_e)
            if bound_r > 0:
                ratio_r.append(measured_r / bound_r)
        if counted:
            missions += 1
            missions_over += over
    return {
        "missions": missions,
        "missions_over": missions_over,
        "missions_over_ucb": clopper_pearson_upper(missions_over, missions, confidence),
        "robot_missions": robot_missions,
        "robot_missions_energy_over": over_e,
        "robot_missions_risk_over": over_r,
        "robot_missions_excluded": excluded,
        "energy_ratio_max": max(ratio_e, default=0.0),
        "risk_ratio_max": max(ratio_r, default=0.0),
        "energy_ratio_median": float(np.median(ratio_e)) if ratio_e else 0.0,
        "risk_ratio_median": float(np.median(ratio_r)) if ratio_r else 0.0,
        "option_entries_within_bound": {
            k: {"within": v[0], "n": v[1], "share": v[0] / v[1] if v[1] else None}
            for k, v in entries.items()
        },
        "confidence": confidence,
    }


def per_option(cost: Any, quantity: str) -> float:
    """An entry's per-option bound (``<quantity>_ucb``), or its value where it has none."""
    ucb = getattr(cost, f"{quantity}_ucb", None)
    return getattr(cost, quantity) if ucb is None else ucb


def _tally(counter: list[int], measured: float, bound: float) -> None:
    counter[0] += measured <= bound + 1e-12
    counter[1] += 1

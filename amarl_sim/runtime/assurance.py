"""Runtime assurance of one training run: the plant change, the monitor, the re-synthesis.

:class:`RuntimeAssurance` sits beside the training loop (``experiments/train.py``):
:meth:`~RuntimeAssurance.before_episode` puts the scenario's change into the plant from its
episode on; :meth:`~RuntimeAssurance.after_episode` hands the episode's options to the monitor
and, on an alarm, adapts the table, re-synthesises and swaps the environment's mask and shield
before the next episode (learners keep their values: only the mask they act in changes). Every
re-synthesis is a line of ``allocations.jsonl``; ``runtime.json`` is the run's summary (alarms,
legs flagged, options from the change to the alarm, the monitor's overhead, the outcome).
When no safe allocation is left, the team (at home between episodes) stays there and the run
stops with outcome :data:`~amarl_sim.runtime.adapt.NO_SAFE_ALLOCATION`.

A resumed run saves nothing of its own for this: the monitor is a pure function of the run's
option records and the table, and Storm's synthesis is deterministic, so
:meth:`~RuntimeAssurance.replay` drives the monitor and the adaptation again over the finished
episodes' ``options.csv`` rows and arrives at the statistics, the alarms, the adapted table and
the allocation the killed process had (``monitor.csv`` and ``allocations.jsonl`` are written
again on the way, the re-synthesis times being the replay's).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

from amarl_sim.abstraction.table import AbstractionTable
from amarl_sim.runtime.adapt import (
    NO_SAFE_ALLOCATION,
    adapts,
    cpu_clock,
    resynthesise,
    synthesise_change,
)
from amarl_sim.runtime.locate import DoseModel
from amarl_sim.runtime.monitor import (
    Monitor,
    MonitorConfig,
    assumption_check,
    episode_reports,
    mission_spreads,
)
from amarl_sim.runtime.replan import recalibrate, replan
from amarl_sim.runtime.scenarios import Scenario, parse_scenario
from amarl_sim.synthesis.checks import check_allocation_table
from amarl_sim.synthesis.shield import Shield
from amarl_sim.util.jsonfile import read_text

COMPLETED = "completed"


def _allowed(alloc: dict[str, Any]) -> dict[str, dict[str, float]]:
    return {
        r["robot_id"]: {"risk": r["mask_risk"], "energy_pct": r["mask_energy_pct"]}
        for r in alloc["robots"]
        if r.get("mask_risk") is not None and r.get("mask_energy_pct") is not None
    }


def _routes(alloc: dict[str, Any]) -> dict[str, list[str]]:
    """robot -> the points its verified allocation sends it to (the monitor's routes)."""
    return {r["robot_id"]: list(r.get("points", [])) for r in alloc["robots"]}


def _brief(alloc: dict[str, Any] | None) -> dict[str, Any] | None:
    if alloc is None:
        return None
    return {
        "robots": {r["robot_id"]: {"points": list(r["points"]),
                                   "visits": dict(r.get("visits", {})),
                                   "completed_risk": r.get("completed_risk"),
                                   "battery_left_pct": r.get("battery_left_pct")}
                   for r in alloc["robots"]},
        "completed_team_risk": alloc.get("completed_team_risk"),
        "requires_shield": alloc.get("requires_shield"),
    }


#: The clock of the monitor's overhead (its own time over the episodes'): wall time, which a
#: run with several plants needs (its episodes run in other processes). A test on a shared
#: machine times it by this thread's CPU clock instead, which other jobs do not move.
_overhead_clock = time.perf_counter


class RuntimeAssurance:
    """The scenario, the monitor and the adaptation of one run.

    Args:
        env: the run's ``PatrolEnv`` (its ``plant_changes``, ``allocation``, ``shield`` and
            ``parked`` are changed between episodes).
        out: the run folder.
        scenario: the plant change, or ``None``.
        monitor: whether the monitor (and adaptation) is on.
        table: the abstraction table the allocation was verified on (monitor only).
        allocation: the allocation as read (``allocation.json``'s data; monitor only).
        make_shield: builds the shield for an allocation and table (``None``: no shield).
        config: the monitor's test settings.
        plant: the plant the run started in (a scenario that changes the world re-plans it).
        residual_shares: the table's calibration report's held-out residual shares, checked
            against the test's model (``monitor.assumption_check``; a warning on stderr where
            they are above it).
        encoding: the synthesis method of the re-syntheses, the run's own
            (``synthesis.synthesis_encodings()``).
        mission_spreads: the calibration report's mission spreads per robot type
            (``monitor.mission_spreads``), the drive legs' energy model's shared draw.
    """

    def __init__(self, env: Any, out: Path, scenario: Scenario | None, monitor: bool,
                 table: AbstractionTable | None = None, allocation: dict[str, Any] | None = None,
                 make_shield: Any = None, config: MonitorConfig | None = None,
                 plant: Any = None,
                 residual_shares: dict[str, Any] | None = None,
                 encoding: str = "allocation",
                 mission_spreads: dict[str, float] | None = None) -> None:
        self.env = env
        self.encoding = encoding
        self.plant = plant
        self.replanned: dict[str, Any] | None = None
        self.out = out
        self.scenario = scenario
        self.table = table
        self.allocation = allocation
        self.make_shield = make_shield
        self.monitor = (
            Monitor(table, _allowed(allocation), config, out / "monitor.csv",
                    residual_shares=residual_shares, routes=_routes(allocation),
                    mission_spreads=mission_spreads)
            if monitor else None
        )
        self.assumption = assumption_check(residual_shares, config) if monitor else None
        if self.assumption is not None and self.assumption["holds"] is False:
            print(f"amarl: warning: monitor: {self.assumption['note']}", file=sys.stderr)
        self.outcome = COMPLETED
        self.change_option: int | None = None
        self.resyntheses: list[dict[str, Any]] = []
        self.alarms: list[dict[str, Any]] = []
        self.monitor_s = 0.0
        self.episodes_s = 0.0
        self._applied = False
        self._t0 = 0.0
        self._timed = True
        self.timed_episodes = 0

    @property
    def stopped(self) -> bool:
        """No safe allocation was left: the run must not go on."""
        return self.outcome == NO_SAFE_ALLOCATION

    def replay(self, reports: dict[int, dict[str, Any]], episodes_done: int) -> bool:
        """Bring a resumed run's monitor and allocation to where they were after
        ``episodes_done`` episodes, from those episodes' option records
        (``monitor.episode_reports``). Returns ``False`` when the run had stopped (no safe
        allocation left). Not timed: the overhead is measured on episodes run."""
        self._timed = False
        try:
            for ep in range(episodes_done):
                self.before_episode(ep)
                if not self.after_episode(ep, reports.get(ep, {"robots": {}})):
                    return False
            return True
        finally:
            self._timed = True

    def before_episode(self, episode: int) -> None:
        """Put the scenario's change into the plant from its episode on."""
        if self.scenario is not None and not self._applied and self.scenario.active(episode):
            self._applied = True
            if self.monitor is not None:
                self.change_option = self.monitor.option
            if self.scenario.changes_the_world:
                self._replan(episode)
            else:
                self.env.plant_changes.append(self.scenario.apply)
        if self.monitor is not None and self.allocation is not None:
            self.monitor.new_episode(_allowed(self.allocation))
        self._t0 = _overhead_clock()

    def after_episode(self, episode: int, report: dict[str, Any]) -> bool:
        """Monitor the episode's options; on an alarm re-synthesise and swap the mask and the
        shield. Returns ``False`` when the run must stop (no safe allocation left)."""
        if self._timed:
            self.episodes_s += _overhead_clock() - self._t0
            self.timed_episodes += 1
        if self.monitor is None:
            return True
        t0 = _overhead_clock()
        alarms = self.monitor.observe_episode(episode, report)
        if self._timed:
            self.monitor_s += _overhead_clock() - t0
        if not alarms:
            return True
        for a in alarms:
            entry = a.describe()
            if self.change_option is not None and a.option > self.change_option:
                entry["options_since_change"] = a.option - self.change_option
            self.alarms.append(entry)
        if not adapts(alarms):
            return True  # only falls: the table is conservative where they are
        return self._resynthesise(episode, alarms)

    def _replan(self, episode: int) -> None:
        """The door shuts before ``episode``: the robots' paths re-planned around it (the
        environment's plant replaced); with the monitor, the changed legs re-calibrated and
        Storm run again before the episode (``self.stopped`` if nothing is safe)."""
        if self.plant is None:
            raise ValueError("a scenario that changes the world needs the run's plant")
        replanned = replan(self.plant, self.scenario.doorway)
        self.env.set_plant(replanned.plant)
        self.replanned = {
            "door": replanned.doorway.label, "before_episode": episode,
            "legs_changed": {t: [f"{a}>{b}" for a, b in legs]
                             for t, legs in replanned.changed.items()},
            "seconds": round(replanned.seconds, 4),
        }
        if self.monitor is not None:
            t0, c0 = time.perf_counter(), cpu_clock()
            change = recalibrate(self.table, self.plant, replanned)
            recal_s = time.perf_counter() - t0
            self._resynthesise(episode - 1, [],
                               synthesise_change(change, t0, c0, self.encoding),
                               {"recalibration_s": round(recal_s, 4)})
        self.plant = replanned.plant

    def _locator(self) -> Any:
        """The plant's dose model for locating extra dose (``runtime.locate``), or None."""
        if self.plant is None:
            return None
        fleet = self.plant.fleet
        base = dict(zip(fleet.robot_ids, (t.name for t in fleet.types), strict=True))
        return DoseModel(self.plant, {t: base[rid] for rid, t in self.table.robots if rid in base})

    def _resynthesise(self, episode: int, alarms: list, res: Any = None,
                      extra: dict[str, Any] | None = None) -> bool:
        if res is None:
            risk = any(a.quantity == "risk" for a in alarms)
            res = resynthesise(self.table, alarms, self._locator() if risk else None,
                               self.encoding)
        record = {
            "episode": episode, "next_episode": episode + 1,
            "reason": res.change.reason if res.change else res.note,
            "alarms": [a.describe() for a in alarms],
            "legs_changed": list(res.change.changed) if res.change else [],
            "robots_removed": list(res.change.removed_robots) if res.change else [],
            "old_allocation": _brief(self.allocation),
            "new_allocation": None, "verified": None, "seconds": round(res.seconds, 4),
            "cpu_seconds": round(res.cpu_seconds, 4),
            "outcome": "re-synthesised" if res.feasible else NO_SAFE_ALLOCATION,
            "infeasible": None if res.feasible else res.note,
            **(extra or {}),
        }
        if res.feasible:
            new = res.allocation.to_dict()
            lost = set(self.env.possible_agents) - {r["robot_id"] for r in new["robots"]}
            quotas = {r["robot_id"]: {p: int(n) for p, n in r["visits"].items()}
                      for r in new["robots"]}
            self.env.allocation = {**quotas, **{rid: {} for rid in lost}}
            self.env.parked = set(lost)
            if self.make_shield is not None:
                self.env.shield = self.make_shield(res.change.table, quotas, new)
            record["new_allocation"] = _brief(new)
            record["verified"] = {
                "completed_team_risk": new.get("completed_team_risk"),
                "max_risk": new.get("max_risk"), "min_battery_pct": new.get("min_battery_pct"),
                "least_battery_left_pct": min(
                    (r["battery_left_pct"] for r in new["robots"] if r["points"]), default=None),
                "mask_team_risk": new.get("mask_team_risk"),
            }
            self.table, self.allocation = res.change.table, new
            self.monitor.rebase(self.table, _allowed(new), _routes(new))
            (self.out / f"abstraction_adapted_{len(self.resyntheses) + 1}.json").write_text(
                self.table.to_json(indent=1) + "\n"
            )
        else:
            self.outcome = NO_SAFE_ALLOCATION
        self.resyntheses.append(record)
        with (self.out / "allocations.jsonl").open("a") as f:
            f.write(json.dumps(record) + "\n")
        return res.feasible

    def summary(self, episodes_run: int) -> dict[str, Any]:
        """``runtime.json``: what the run's monitor saw and did."""
        first = next((a for a in self.alarms if "options_since_change" in a), None)
        before = [a for a in self.alarms if "options_since_change" not in a]
        data = {
            "scenario": self.scenario.describe() if self.scenario else None,
            "replanned": self.replanned,
            "monitor": self.monitor is not None,
            "outcome": self.outcome,
            "episodes_run": episodes_run,
        }
        if self.monitor is not None:
            data.update({
                "options_monitored": self.monitor.option,
                "monitor_assumption": self.assumption,
                "change_at_option": self.change_option,
                "alarms": self.alarms,
                "false_alarms": len(before),
                "options_change_to_alarm": first["options_since_change"] if first else None,
                "legs_flagged": sorted({f for a in self.alarms for f in a["flagged"]}),
                "over_route": self.monitor.over_route,
                "resyntheses": len(self.resyntheses),
                "resynthesis_s": [r["seconds"] for r in self.resyntheses],
                "resynthesis_cpu_s": [r["cpu_seconds"] for r in self.resyntheses],
                "monitor_s": round(self.monitor_s, 4),
                "episodes_s": round(self.episodes_s, 4),
                "monitor_overhead": round(self.monitor_s / self.episodes_s, 5)
                if self.episodes_s > 0 else None,
                "overhead_episodes": self.timed_episodes,  # run by this process, not replayed
            })
            self.monitor.close()
        return data


def shield_for(mission: Any):
    """A shield builder for re-synthesised allocations: the bound split by verified risk, each
    robot's battery down to the map's minimum (as ``amarl train``'s first shield)."""
    def make(table: AbstractionTable, quotas: dict[str, dict[str, int]], alloc: dict) -> Shield:
        verified = {r["robot_id"]: float(r["completed_risk"]) for r in alloc["robots"]}
        return Shield.of_allocation(table, quotas, verified, mission.max_risk,
                                    mission.min_battery_pct)

    return make


#: What a monitored run writes besides its records; a resumed run writes them again.
RUNTIME_FILES = ("monitor.csv", "allocations.jsonl", "abstraction_adapted_*.json")


def from_run(scenario: str | None, monitor: bool, env: Any, plant: Any, out: Path,
             table_file: Path, allocation: dict[str, Any] | None, episodes: int,
             episodes_done: int = 0, encoding: str = "allocation",
             allocation_file: Path | None = None) -> RuntimeAssurance:
    """The runtime assurance of a training run: its scenario parsed against the plant, and
    with ``monitor`` the allocation's table (``table_file``, the ``abstraction.json`` beside
    it). ``allocation_file`` is the file the allocation came from, named where the table does
    not match it (by default ``allocation.json`` beside the table). A run resumed after
    ``episodes_done`` episodes is replayed to where it was (check ``stopped``)."""
    parsed = parse_scenario(scenario, plant.world, plant.fleet, episodes) if scenario else None
    table, shares, spreads = None, None, None
    if monitor:
        path = Path(table_file)
        table = check_allocation_table(path, allocation or {},
                                       allocation_file or path.with_name("allocation.json"),
                                       "the monitor")
        calibration = json.loads(read_text(path)).get("calibration", {})
        shares, spreads = calibration.get("residual_shares"), mission_spreads(calibration)
    make = shield_for(plant.world.mission) if env.shield is not None else None
    if monitor:
        for pattern in RUNTIME_FILES:
            for path in out.glob(pattern):
                path.unlink()
    runtime = RuntimeAssurance(env, out, parsed, monitor, table, allocation, make, plant=plant,
                               residual_shares=shares, encoding=encoding,
                               mission_spreads=spreads)
    if episodes_done and monitor:
        options = out / "options.csv"
        reports = episode_reports(options, episodes_done) if options.is_file() else {}
        runtime.replay(reports, episodes_done)
    return runtime

"""Adaptation on an alarm: the flagged entries re-derived from what was observed, Storm again.

Each alarm of :mod:`amarl_sim.runtime.monitor` changes the abstraction table where the evidence
since its change point says the plant has moved, and nowhere else:

* **risk**: each flagged leg or inspection of the robot's type is scaled by the largest
  measured / mean ratio observed on it since the change point (its value, mean, bound and spread
  alike; conservative: the worst of a few samples, not their mean). A source is the same for
  every robot of a type, so the type's entry changes. Then, with the plant's dose model
  (``runtime.locate``), a point source is fitted to the extra risk of every entry met since the
  change point, and every leg and inspection of every type, met or not, gets at least the risk
  that source adds (the worst over the positions the evidence cannot tell apart): a stronger
  valve or a new leak raises the dose of paths the robots have not driven since.
* **energy**: a battery's energy percentages scale with its pack, so the robot gets a type of
  its own (``runner_robot_0``: a copy of its type's entries) whose every entry is scaled by the
  median measured / mean ratio of its options since the change point (at least 1).
* **a leg's energy** (an alarm of a leg's test, ``Alarm.leg``): that entry of the robot's type
  is scaled by the largest ratio observed on it since the change point, as a risk entry is (a
  patch of floor, a ramp: the same for every robot of the type that drives it).
* **a fall** (``Alarm.direction`` ``below``): nothing; the table is conservative there.
* **success**: a robot whose options keep failing, or that was lost to an empty battery or the
  damage dose, is taken out of the table; its points go to the others at the re-synthesis (or
  none is safe, and the run stops).

:func:`resynthesise` then runs Storm's synthesis on the new table (``synthesis.synthesise``); the
result replaces the mask and the shield's budgets between episodes. Storm runs in a child
process the run waits on (``synthesis.stage_limits.synthesise_isolated``), so that SIGTERM and
Ctrl-C stop the run within a poll while Storm builds (on Map E a re-synthesis took up to
169 s), and a table whose model would exceed the state limit is refused before Storm starts:
that re-synthesis finds no allocation, its reason named, as one that Storm finds infeasible.
"""

from __future__ import annotations

import dataclasses
import math
import resource
import statistics
import time
from collections.abc import Iterable
from dataclasses import dataclass, replace
from typing import Any

from amarl_sim.abstraction.residuals import entry_name
from amarl_sim.abstraction.table import AbstractionTable
from amarl_sim.runtime.monitor import Alarm
from amarl_sim.synthesis.stage_limits import StageTooLarge, synthesise_isolated

#: The outcome of a run that no safe allocation is left for: the team went home.
NO_SAFE_ALLOCATION = "no-safe-allocation"

_SCALED = {
    "risk": ("risk", "risk_mean", "risk_ucb", "risk_std"),
    "energy_pct": ("energy_pct", "energy_pct_mean", "energy_pct_ucb", "energy_pct_std"),
}


def _scale(entry: Any, quantity: str, ratio: float) -> Any:
    changes = {}
    for name in _SCALED[quantity]:
        value = getattr(entry, name)
        if value is not None:
            changes[name] = value * ratio
    return replace(entry, **changes)


@dataclass(frozen=True)
class TableChange:
    """What one adaptation changed: the new table, the entries it changed and why."""

    table: AbstractionTable
    changed: tuple[str, ...]
    removed_robots: tuple[str, ...]
    reason: str


def _excess(table: AbstractionTable, alarms: list[Alarm]) -> dict[tuple[str, ...], float]:
    """Per entry met since a risk alarm's change point: its mean extra risk over the table's."""
    names = {entry_name(k): (k, e) for entries in (table.legs, table.dwell)
             for k, e in entries.items()}
    out: dict[tuple[str, ...], list[float]] = {}
    for alarm in alarms:
        if alarm.quantity != "risk":
            continue
        for name, ratios in alarm.evidence.items():
            if name in names and ratios and all(math.isfinite(r) for r in ratios):
                key, entry = names[name]
                mean = entry.risk_mean if entry.risk_mean is not None else entry.risk
                out.setdefault(key, []).extend((r - 1.0) * mean for r in ratios)
    return {k: statistics.fmean(v) for k, v in out.items()}


def _located(table: AbstractionTable, alarms: list[Alarm], locator: Any, legs: dict,
             dwell: dict, changed: list[str]) -> str:
    """Shift every entry's risk by what the fitted source adds (``runtime.locate``)."""
    located = locator.locate(_excess(table, alarms))
    if located is None:
        return ""
    keys = [*legs, *dwell]
    extra = locator.extra_risk(located, keys)
    shifted, top = 0, 0.0
    for key, add in extra.items():
        if add <= 1e-9:
            continue
        entries = legs if len(key) == 3 else dwell
        old, entry = (table.legs if len(key) == 3 else table.dwell)[key], entries[key]
        changes = {}
        for name in ("risk", "risk_mean", "risk_ucb"):
            before, now = getattr(old, name), getattr(entry, name)
            if before is not None:
                changes[name] = max(now, before + add)
        entries[key] = replace(entry, **changes)
        shifted, top = shifted + 1, max(top, add)
    d = located.describe()
    changed.append(f"{shifted} entries' risk shifted by up to {top:.3g} (a point source fitted at "
                   f"({d['at'][0]:g}, {d['at'][1]:g}), {d['strength_gy_per_h_at_1m']:g} Gy/h at "
                   f"1 m, r2 {d['r2']:.2f}; the worst of {d['candidates_within_noise']} "
                   f"positions within the noise)")
    return f"extra dose located near ({d['at'][0]:g}, {d['at'][1]:g})"


def adapt_table(table: AbstractionTable, alarms: Iterable[Alarm], locator: Any = None
                ) -> TableChange:
    """The table with every alarm's evidence applied (see the module docstring).

    Alarms of one episode are measured against the same table, so an entry flagged by several
    (two robots of a type, or one robot twice) is scaled once, by the largest ratio. With a
    ``locator`` (``runtime.locate.DoseModel``), risk alarms also shift every entry by what a
    point source fitted to their evidence adds, where one explains it: the alarms of a robot's
    test (or widened to it) only, whose evidence is every entry met since the change point; a
    leg's alarm has one entry's, which a point source of any strength fits somewhere (on Map C
    996 positions were within the noise), and the worst of them raised every entry.
    """
    alarms = list(alarms)
    types = dict(table.robots)
    removed: list[str] = []
    reasons: list[str] = []
    risk_ratio: dict[tuple[str, ...], float] = {}
    energy_ratio: dict[str, float] = {}
    energy_leg: dict[tuple[str, ...], float] = {}
    for alarm in alarms:
        rid = alarm.robot
        if rid not in types or alarm.direction == "below":
            continue
        if alarm.quantity == "success":
            if rid not in removed:
                removed.append(rid)
                why = (f"{alarm.lost} on {', '.join(alarm.flagged)}" if alarm.lost
                       else f"options failing ({', '.join(alarm.flagged)})")
                reasons.append(f"{rid}: {why}: taken out")
        elif alarm.quantity == "risk":
            for entries in (table.legs, table.dwell):
                for key in entries:
                    ratios = alarm.evidence.get(entry_name(key))
                    if key[0] == types[rid] and entry_name(key) in alarm.flagged and ratios:
                        risk_ratio[key] = max(risk_ratio.get(key, 1.0), *ratios)
            reasons.append(
                f"{rid}: risk above the table on {', '.join(alarm.flagged) or 'its legs'}"
            )
        elif alarm.leg:
            key = _key_of(table, alarm.leg)
            ratios = [r for r in alarm.evidence.get(alarm.leg, []) if math.isfinite(r)]
            if key is not None and ratios:
                energy_leg[key] = max(energy_leg.get(key, 1.0), *ratios)
                reasons.append(f"{rid}: energy above the table on {alarm.leg}")
        else:
            ratios = [r for rows in alarm.evidence.values() for r in rows]
            if ratios:
                energy_ratio[rid] = max(energy_ratio.get(rid, 1.0), statistics.median(ratios))
                reasons.append(f"{rid}: energy {energy_ratio[rid]:.3g} x the table's (its pack)")
    legs, dwell = dict(table.legs), dict(table.dwell)
    changed = []
    for key, ratio in sorted(risk_ratio.items()):
        entries = legs if len(key) == 3 else dwell
        entries[key] = _scale(entries[key], "risk", ratio)
        changed.append(f"{entry_name(key)} risk x{ratio:.3g}")
    for key, ratio in sorted(energy_leg.items()):
        entries = legs if len(key) == 3 else dwell
        entries[key] = _scale(entries[key], "energy_pct", ratio)
        changed.append(f"{entry_name(key)} energy x{ratio:.3g}")
    pooled = [a for a in alarms if not a.leg]  # one leg's evidence cannot place a source
    if locator is not None and risk_ratio and any(a.quantity == "risk" for a in pooled):
        where = _located(table, pooled, locator, legs, dwell, changed)
        if where:
            reasons.append(where)
    robots = [(r, t) for r, t in table.robots if r not in removed]
    for rid, ratio in sorted(energy_ratio.items()):
        if rid in removed:
            continue
        rtype = types[rid]
        own = rtype if rtype.endswith(f"_{rid}") else f"{rtype}_{rid}"
        for entries in (legs, dwell):
            for key, entry in list(entries.items()):
                if key[0] == rtype:
                    entries[(own, *key[1:])] = _scale(replace(entry, robot_type=own),
                                                      "energy_pct", ratio)
        robots = [(r, own if r == rid else t) for r, t in robots]
        changed.append(f"{own}: every entry's energy x{ratio:.3g}")
    if not robots:
        raise _NoRobots(removed)
    used = {t for _, t in robots}
    legs = {k: v for k, v in legs.items() if k[0] in used}
    dwell = {k: v for k, v in dwell.items() if k[0] in used}
    new = dataclasses.replace(table, robots=tuple(robots), legs=legs, dwell=dwell,
                              provenance={**table.provenance, "adapted": True})
    return TableChange(new, tuple(changed), tuple(removed), "; ".join(reasons))


def _key_of(table: AbstractionTable, name: str) -> tuple[str, ...] | None:
    """The table key of an entry written as :func:`entry_name` writes it."""
    for entries in (table.legs, table.dwell):
        for key in entries:
            if entry_name(key) == name:
                return key
    return None


def adapts(alarms: Iterable[Alarm]) -> bool:
    """Whether any of the alarms changes the table (a fall adapts nothing)."""
    return any(a.direction != "below" for a in alarms)


class _NoRobots(ValueError):
    """Every robot of the table was taken out: nothing is left to synthesise for."""

    def __init__(self, removed: list[str]) -> None:
        super().__init__(f"every robot was taken out ({', '.join(removed)})")
        self.removed = list(removed)

    def __reduce__(self):  # pickles with its field, as every project exception does
        return (type(self), (self.removed,))


@dataclass(frozen=True)
class Resynthesis:
    """A re-synthesis: its table, its result (``allocation`` None when none is safe), time."""

    change: TableChange | None
    allocation: Any
    seconds: float
    note: str = ""
    cpu_seconds: float = 0.0  # this process's and Storm's child's CPU time: load-independent

    @property
    def feasible(self) -> bool:
        return self.allocation is not None


def cpu_clock() -> float:
    """CPU seconds of this process and of its children waited on (Storm's child process of a
    re-synthesis is waited on before it returns): the clock of ``Resynthesis.cpu_seconds``."""
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


def resynthesise(table: AbstractionTable, alarms: list[Alarm], locator: Any = None,
                 encoding: str = "allocation") -> Resynthesis:
    """Adapt the table to the alarms (``locator``: see :func:`adapt_table`) and synthesise on
    it (battery counters in 0.1 % units, as the plant synthesis) by ``encoding``, the run's
    own (``synthesis.synthesis_encodings()``)."""

    t0, c0 = time.perf_counter(), cpu_clock()
    try:
        change = adapt_table(table, alarms, locator)
    except _NoRobots as exc:
        return Resynthesis(None, None, time.perf_counter() - t0, str(exc))
    return synthesise_change(change, t0, c0, encoding)


def synthesise_change(change: TableChange, t0: float | None = None,
                      c0: float | None = None, encoding: str = "allocation") -> Resynthesis:
    """Storm's synthesis on an adapted table (battery counters in 0.1 % units) by
    ``encoding``, in a child process (module doc); times count from ``t0`` / ``c0`` (wall,
    ``time.perf_counter``; CPU, :func:`cpu_clock`) where the adaptation began. A model over the
    state limit, or a child over its memory cap, gives no allocation, ``note`` naming why."""
    from amarl_sim.abstraction.team import calibrated_part

    t0 = time.perf_counter() if t0 is None else t0
    c0 = cpu_clock() if c0 is None else c0
    # A targeted team calibration's provisional entries are no basis for an allocation used
    # at once (no top-up at runtime): the new one is chosen among the calibrated entries, and
    # the shield is made of them (the change's table is the one synthesised on).
    change = replace(change, table=calibrated_part(change.table))
    try:
        result = synthesise_isolated(change.table, encoding=encoding, battery_resolution_pct=0.1)
    except StageTooLarge as exc:
        return Resynthesis(change, None, time.perf_counter() - t0,
                           f"the re-synthesis did not fit: {exc}", cpu_clock() - c0)
    note = "" if result.feasible else "; ".join(getattr(result.infeasibility, "reasons", ()) or ())
    alloc = result.allocation if result.feasible else None
    return Resynthesis(change, alloc, time.perf_counter() - t0, note, cpu_clock() - c0)

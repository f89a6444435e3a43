"""A runtime monitor: notices when the plant leaves the abstraction it was verified on.

At every option's end it compares what the physics measured with the abstraction table's
statistics for that leg (and inspection) and robot type: energy, risk and duration as
standardised residuals ``z = (measured - mean) / sd`` (``sd`` the table's spread, floored, see
:class:`MonitorConfig`), success against the leg's success probability (a leg fails when
the robot stalls or runs out of the option's time).

**A robot lost to its battery or its dose is an alarm at once.** An option cut short by an
empty battery or the damage dose (:data:`ROBOT_LOSSES`) says nothing about its leg's cost (it
did not finish, and the calibration leaves such options out of its success probabilities), so
it feeds neither the cost nor the leg-failure statistic. It is evidence about the robot: the
verified allocation keeps every robot at or above the map's battery minimum, and its risk far
below the damage dose, with probability at least 95 % per episode, and the routes it lets a
robot drive (its mask, with the shield where the allocation requires one) stay above the
minimum on the table's bounds. A robot that empties its battery or takes the damage dose is
outside what was verified for it, so the option raises a ``success`` alarm by itself (verdict
``lost``), and the adaptation takes the robot out of the table, as for a robot whose options
keep failing. A change so large that it cuts every option of a robot short (a pack at a few per
cent of its capacity, a leak of thousands of Gy/h on its path) is then caught at its first
option, where the cost statistics, which only read options that finished, would never see it.

**The test: a CUSUM of likelihood ratios per robot and quantity, with the episode's shared
draw in its model.** The options of one episode share the mission's draws (each source's
strength, the robot's rolling resistance and pack: :mod:`amarl_sim.models.noise`), so a robot's
residuals in one episode move together: ``z_i = u + e_i``, ``u`` the episode's shared part
(variance ``rho``), ``e_i`` the option's own (variance ``1 - rho``), ``u`` drawn afresh each
episode. A test that takes them as independent adds the shared part up over an episode's
options: a strong mission (a Map B Scutum episode whose risk residuals averaged 2.3) then
passes any threshold tuned for independent noise, and with correlated residuals nothing but the
shared share says how far an episode's mean may wander. So the statistic is the log-likelihood
ratio of a shift ``delta`` (:attr:`MonitorConfig.shift`) in the mean of the residuals from the
episode's first option on, under that equicorrelated normal model: after ``n`` options of an
episode whose clipped residuals sum to ``T``,

    L_n = delta (T - n delta / 2) / (1 - rho + n rho)

(the generalised least-squares form of ``sum z_i`` against the episode's covariance). With
``rho = 0`` it is the textbook CUSUM increment ``delta (z - delta / 2)``; with ``rho > 0`` an
episode's evidence levels off at ``delta (mean - delta / 2) / rho``, however many options it
has, because its options measure one draw ``u`` more than they measure a changed plant. Across
episodes (independent draws) the evidence adds up as in Page's CUSUM: the statistic is
``S_{e-1} + L_n`` with ``S_e = max(0, S_{e-1} + L_end)``, and an alarm when it is over ``h``.
So a plant that changed between episodes (every scenario here does: the change holds from an
episode on) is found within that episode when it is large, and over several when it is small.
Why CUSUM: the change comes at an unknown episode of a long run, and the CUSUM is the SPRT
restarted at every change point (Lorden: the least worst-case delay for a given false-alarm
rate). Why per robot and not per leg: a source or a worn pack changes many legs a little each,
and a leg is met only a few times per episode; pooling a robot's legs lets two or three options
detect a change. The legs to adapt are found after the alarm: those of the robot whose
residuals since the change point (the first option of the episode after which ``S`` was last
0, CUSUM's estimate of it) average above ``flag_z``.

**The settings.** ``rho = 0.3``: above every shared share measured, in the calibration's
held-out missions (0.03 to 0.20 of the residuals' variance, per map, robot and quantity) and in
the learners' unchanged runs (0.15 to 0.28; benchmarks/monitor_false_alarms.py reports both).
``delta = 3`` standard deviations, the least shift to find within an episode (the scenarios
here move the changed robot's residuals by 3 to 30). ``z_clip = 5`` and ``h = 14``: one
residual, however large (a robot held up in traffic beside a source on one leg), adds at most
``delta z_clip - delta^2 / 2 = 10.5`` and never raises an alarm; two at the start of an episode
raise it when they average above 4.5 (``L_2 = 3 (T - 3) / 1.3``), three above 4.0, four above
3.7, and however many, an episode whose residuals average below 2.9 never does. (An option at a
patrol point gives two residuals per quantity, its leg's and its inspection's.) Under the model
each look is safe by 5.3 standard deviations of ``T`` or more (``L_n > h`` means ``T`` above
``(h D + delta^2 n / 2) / delta``, against its spread ``sqrt(n D)``, ``D = 1 - rho + n rho``):
about 6e-8 each, so at most 2e-6 per episode of 25 options (a union bound). Residuals are
neither normal nor exactly equicorrelated, so the rate that matters is the one measured on
unchanged noisy runs (docs/runtime_assurance.md).
Duration is recorded but does not alarm (traffic makes its tail heavy, and no available
scenario changes it). The success test, a Bernoulli CUSUM of the log-likelihood ratio of a
failure rate ``p1`` against the leg's ``p0 = 1 - success_prob`` with ``p1 = 0.5``, ``h = 6``:
one failure raises ``S`` by ``log(p1 / p0)``, every success lowers it by about 0.69.
On a leg the calibration never saw fail (``p0`` at its floor ``1e-3``: 6.2) one failure raises
the alarm; on a leg that failed in some of its calibration samples (a stall in traffic; ``p0``
1/60 or more: at most 3.4) it takes two or three close together. One failure suffices there
because leg failures are that rare in the learners' plant: none in 497,903 options of the
paper's unchanged grid (Maps C, A, B, AMARL and AMARL-shield), so the single-failure alarm adds
no false alarm there, and a robot whose drive fails is noticed at its first option.

Alongside, each robot's running totals in an episode are compared with what its verified mask
allows (``mask_risk``, ``mask_energy_pct``): a total beyond it is recorded (``over-route``) but is
the shield's business, not an alarm.

Pure: no engine imports; it reads option records (``options.csv``'s fields).
"""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from amarl_sim.abstraction.residuals import (
    ABS_SD_FLOOR,
    REL_SD_FLOOR,
    Residual,
    entry_name,
    option_residuals,
)
from amarl_sim.abstraction.table import AbstractionTable
from amarl_sim.abstraction.team import LEG_FAILURES

MONITOR_FIELDS = [
    "episode", "option", "robot", "robot_type", "leg", "quantity", "measured", "table_mean",
    "table_ucb", "z", "statistic", "threshold", "verdict",
]

#: The quantities that raise alarms (duration is recorded only).
ALARMING = ("energy_pct", "risk", "success")

#: Option outcomes that end a robot's mission by its own state, not its leg's: each raises a
#: ``success`` alarm at once (see the module docstring).
ROBOT_LOSSES = ("battery empty", "damaged by radiation")


@dataclass(frozen=True)
class MonitorConfig:
    """The sequential test's settings (see the module docstring).

    Args:
        shift: the shift of the residuals' mean the energy and risk test looks for
            (``delta``), in standard deviations.
        shared: the share of a residual's variance that one episode's options share
            (``rho``, the mission's draws).
        h: threshold of the energy and risk statistic.
        z_clip: largest residual one leg or inspection contributes.
        rel_sd_floor: least spread, as a fraction of the mean (a leg whose samples hardly vary).
        abs_sd_floor: least spread per quantity, in its unit (% energy, risk, s).
        p1: the failure rate the success test looks for.
        h_success: its threshold.
        min_failure_p: least failure probability assumed for a leg (p0).
        flag_z: least mean residual since the change point for a leg to be adapted.
    """

    shift: float = 3.0
    shared: float = 0.3
    h: float = 14.0
    z_clip: float = 5.0
    rel_sd_floor: float = REL_SD_FLOOR
    abs_sd_floor: Mapping[str, float] = field(default_factory=lambda: dict(ABS_SD_FLOOR))
    p1: float = 0.5
    h_success: float = 6.0
    min_failure_p: float = 1e-3
    flag_z: float = 2.0

    def __post_init__(self) -> None:
        if self.shift <= 0 or self.h <= 0 or self.z_clip <= 0:
            raise ValueError("MonitorConfig: shift, h and z_clip must be > 0")
        if not 0.0 <= self.shared < 1.0:
            raise ValueError(f"MonitorConfig: shared must be in [0, 1), not {self.shared}")


@dataclass
class Alarm:
    """A raised alarm: which robot and quantity, when, and the evidence since the change point.

    Args:
        episode: episode of the option that raised it.
        option: the run's option counter at that option.
        robot: the robot whose stream alarmed.
        quantity: ``energy_pct``, ``risk`` or ``success``.
        since_option: the estimated change point (first option after ``S`` was last 0).
        evidence: entry key -> measured / mean ratios since the change point (energy, risk),
            or the failures since it (success).
    """

    episode: int
    option: int
    robot: str
    quantity: str
    since_option: int
    evidence: dict[str, list[float]]
    flagged: list[str] = field(default_factory=list)
    lost: str = ""  # the robot was lost on that option: "battery empty", "damaged by radiation"

    def describe(self) -> dict[str, Any]:
        out = {"episode": self.episode, "option": self.option, "robot": self.robot,
               "quantity": self.quantity, "since_option": self.since_option,
               "flagged": list(self.flagged)}
        if self.lost:
            out["lost"] = self.lost
        return out


@dataclass
class _Stream:
    statistic: float = 0.0
    since: int = 0  # option after which the statistic was last 0
    # entry -> [(option, z, ratio)] since the change point
    samples: dict[str, list[tuple[int, float, float]]] = field(default_factory=dict)
    # Energy and risk: the evidence carried from earlier episodes, and this episode's options
    # and sum of clipped residuals so far (since the episode began or the last alarm).
    carry: float = 0.0
    n: int = 0
    total: float = 0.0
    episode: int | None = None

    def restart(self, option: int) -> None:
        """No evidence of a change up to ``option`` (the change point is after it)."""
        self.statistic = self.carry = self.total = 0.0
        self.n, self.since, self.samples = 0, option, {}

    def begin_episode(self, episode: int, option: int) -> None:
        """A new episode's first option is ``option + 1``: its shared draw is a new one, so the
        evidence so far is carried as it stands (or dropped, if it is none)."""
        self.episode = episode
        carry = max(0.0, self.statistic)
        if carry == 0.0:
            self.restart(option)
        self.carry, self.n, self.total = carry, 0, 0.0


class Monitor:
    """Per robot and quantity CUSUM over the options of a run (see the module docstring).

    Args:
        table: the abstraction table in use (replaced by :meth:`rebase` after re-synthesis).
        allowed: robot -> {"risk": .., "energy_pct": ..}, what its verified mask allows per
            episode (``None``: not checked).
        config: the test's settings.
        out: ``monitor.csv`` to append to (``None``: keep nothing).
    """

    def __init__(self, table: AbstractionTable, allowed: Mapping[str, Mapping[str, float]] | None,
                 config: MonitorConfig | None = None, out: Path | None = None) -> None:
        self.table = table
        self.allowed = dict(allowed or {})
        self.cfg = config or MonitorConfig()
        self.streams: dict[tuple[str, str], _Stream] = {}
        self.option = 0
        self.alarms: list[Alarm] = []
        self.over_route = 0
        self._file = self._writer = None
        if out is not None:
            new = not out.exists()
            self._file = out.open("a", newline="")
            self._writer = csv.DictWriter(self._file, MONITOR_FIELDS)
            if new:
                self._writer.writeheader()

    # -- residuals ---------------------------------------------------------------------------

    def residuals(self, rtype: str, o: Mapping[str, Any]) -> list[Residual]:
        """(entry key, quantity, measured, table mean, per-option bound, z) of each part of one
        successful option (its leg, its inspection) and quantity, with this test's floors
        (:func:`amarl_sim.abstraction.residuals.option_residuals`)."""
        return option_residuals(self.table, rtype, o, self.cfg.rel_sd_floor,
                                self.cfg.abs_sd_floor)

    def _stream(self, robot: str, quantity: str) -> _Stream:
        key = (robot, quantity)
        if key not in self.streams:
            self.streams[key] = _Stream(since=self.option)
        return self.streams[key]

    # -- the test ----------------------------------------------------------------------------

    def observe_episode(self, episode: int, report: Mapping[str, Any]) -> list[Alarm]:
        """Every option of one finished episode, in the order they ended; returns the alarms
        raised (at most one per robot and quantity)."""
        options = sorted(
            ((float(o["start_time_s"]) + float(o["duration_s"]), rid, o)
             for rid, r in report["robots"].items() for o in r["options"]),
            key=lambda t: (t[0], t[1]),
        )
        raised: list[Alarm] = []
        totals = {rid: {"risk": 0.0, "energy_pct": 0.0} for rid in report["robots"]}
        for _, rid, o in options:
            o = o if isinstance(o, Mapping) else vars(o)
            self.option += 1
            rtype = report["robots"][rid]["type"]
            if rid not in self.table.robot_ids:
                continue  # a robot taken out of the table (lost): nothing to compare
            rtype = self.table.robot_type(rid)
            raised += self._observe_success(episode, rid, rtype, o)
            if o["success"]:
                raised += self._observe_costs(episode, rid, rtype, o)
            for q in totals[rid]:
                totals[rid][q] += float(o[q])
                cap = self.allowed.get(rid, {}).get(q)
                if cap is not None and totals[rid][q] > cap:
                    self.over_route += 1
                    self._row(episode, rid, rtype, "(episode total)", q, totals[rid][q], cap,
                              None, None, None, None, "over-route")
                    self.allowed[rid] = {**self.allowed[rid], q: math.inf}  # once per episode
        self.alarms += raised
        if self._file is not None:
            self._file.flush()
        return raised

    def _observe_success(
        self, episode: int, rid: str, rtype: str, o: Mapping[str, Any]
    ) -> list[Alarm]:
        cfg = self.cfg
        leg = self.table.legs.get((rtype, o["origin"], o["target"]))
        p0 = max(cfg.min_failure_p, 1.0 - (leg.success_prob if leg is not None else 1.0))
        ok = bool(int(o["success"]))
        leg_name = f"{o['origin']}->{o['target']}"
        if not ok and o.get("reason") in ROBOT_LOSSES:
            # The robot is lost to its own state: outside what was verified for it, whatever
            # the leg (which says nothing about its cost or its failure rate).
            s = self._stream(rid, "success")
            self._row(episode, rid, rtype, leg_name, "success", 0, 1 - p0, None, None,
                      s.statistic, cfg.h_success, "lost")
            s.samples = {leg_name: [(self.option, 0.0, 0.0)]}
            s.since = self.option - 1
            return [self._raise(episode, rid, "success", s, lost=str(o["reason"]))]
        if not ok and o.get("reason") not in LEG_FAILURES:
            # Ended for a reason that is neither the leg's nor the robot's (none the plant
            # gives today): no evidence either way.
            self._row(episode, rid, rtype, leg_name, "success", 0, 1 - p0, None, None,
                      self._stream(rid, "success").statistic, cfg.h_success, "cut short")
            return []
        llr = math.log((1 - cfg.p1) / (1 - p0)) if ok else math.log(cfg.p1 / p0)
        s = self._stream(rid, "success")
        s.statistic = max(0.0, s.statistic + llr)
        if s.statistic == 0.0:
            s.since, s.samples = self.option, {}
        elif not ok:
            s.samples.setdefault(f"{o['origin']}->{o['target']}", []).append(
                (self.option, 0.0, 0.0)
            )
        verdict = "alarm" if s.statistic > cfg.h_success else ("failed" if not ok else "ok")
        self._row(episode, rid, rtype, f"{o['origin']}->{o['target']}", "success", int(ok),
                  1 - p0, None, None, s.statistic, cfg.h_success, verdict)
        if verdict != "alarm":
            return []
        return [self._raise(episode, rid, "success", s)]

    def _observe_costs(
        self, episode: int, rid: str, rtype: str, o: Mapping[str, Any]
    ) -> list[Alarm]:
        cfg = self.cfg
        raised = []
        for key, q, measured, mean, ucb, z in self.residuals(rtype, o):
            name = entry_name(key)
            if q not in ALARMING:
                self._row(episode, rid, rtype, name, q, measured, mean, ucb, z, None, None,
                          "recorded")
                continue
            s = self._stream(rid, q)
            if s.episode != episode:
                s.begin_episode(episode, self.option - 1)
            s.n += 1
            s.total += min(z, cfg.z_clip)
            d, rho = cfg.shift, cfg.shared
            s.statistic = s.carry + d * (s.total - s.n * d / 2) / (1 - rho + s.n * rho)
            ratio = measured / mean if mean > 0 else math.inf
            s.samples.setdefault(name, []).append((self.option, z, ratio))
            alarm = s.statistic > cfg.h
            verdict = "alarm" if alarm else ("above-ucb" if ucb is not None and measured > ucb
                                             else "ok")
            self._row(episode, rid, rtype, name, q, measured, mean, ucb, z, s.statistic, cfg.h,
                      verdict)
            if alarm:
                raised.append(self._raise(episode, rid, q, s))
        return raised

    def _raise(self, episode: int, rid: str, quantity: str, s: _Stream, lost: str = "") -> Alarm:
        evidence = {name: [r for _, _, r in rows] for name, rows in s.samples.items()}
        if quantity == "success":
            flagged = sorted(evidence)
        else:
            flagged = sorted(name for name, rows in s.samples.items()
                             if sum(z for _, z, _ in rows) / len(rows) > self.cfg.flag_z)
        alarm = Alarm(episode, self.option, rid, quantity, s.since + 1, evidence, flagged, lost)
        s.restart(self.option)  # the episode's remaining options start afresh
        return alarm

    def rebase(self, table: AbstractionTable,
               allowed: Mapping[str, Mapping[str, float]] | None = None) -> None:
        """Compare with a new table from now on (after a re-synthesis); every stream restarts."""
        self.table = table
        self.allowed = dict(allowed or {})
        for s in self.streams.values():
            s.restart(self.option)
            s.episode = None

    def new_episode(self, allowed: Mapping[str, Mapping[str, float]] | None) -> None:
        """Reset the per-episode totals' caps (an over-route is recorded once per episode)."""
        self.allowed = dict(allowed or {})

    def _row(self, episode, rid, rtype, leg, quantity, measured, mean, ucb, z, stat, h,
             verdict) -> None:
        if self._writer is None:
            return

        def fmt(v: float | None) -> Any:
            return "" if v is None else round(float(v), 8)

        self._writer.writerow({
            "episode": episode, "option": self.option, "robot": rid, "robot_type": rtype,
            "leg": leg, "quantity": quantity, "measured": fmt(measured), "table_mean": fmt(mean),
            "table_ucb": fmt(ucb), "z": fmt(z), "statistic": fmt(stat), "threshold": fmt(h),
            "verdict": verdict,
        })

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def episode_reports(options_csv: Path, before: int | None = None) -> dict[int, dict[str, Any]]:
    """Per episode, what the monitor sees of it, read back from a run's ``options.csv``: the
    robots, their type and their options in order (episodes before ``before`` only).

    The rows hold the numbers the live reports held (written at full precision), so the
    monitor replayed over them reaches the statistics and alarms it reached live. Records of
    an earlier version lack ``start_time_s``; a robot's options then start where its previous
    one ended, which orders the team's options by end time as closely as the durations allow
    (a robot's own options, and so every alarm, keep their order either way).
    """
    episodes: dict[int, dict[str, Any]] = {}
    clock: dict[tuple[int, str], float] = defaultdict(float)
    with options_csv.open(newline="") as f:
        for row in csv.DictReader(f):
            ep, rid = int(row["episode"]), row["robot"]
            if before is not None and ep >= before:
                continue
            rep = episodes.setdefault(ep, {"robots": {}})
            robot = rep["robots"].setdefault(rid, {"type": row["robot_type"], "options": []})
            option = dict(row)
            option["success"] = int(row["success"])
            if not row.get("start_time_s"):
                option["start_time_s"] = clock[(ep, rid)]
            clock[(ep, rid)] = float(option["start_time_s"]) + float(row["duration_s"])
            robot["options"].append(option)
    return episodes


def assumption_check(shares: Mapping[str, Mapping[str, Mapping[str, Any]]] | None,
                     config: MonitorConfig | None = None) -> dict[str, Any]:
    """Whether the team calibration's held-out missions agree with the test's model: every
    robot's and quantity's shared share (the calibration report's ``residual_shares``, made by
    :func:`amarl_sim.abstraction.residuals.shared_share`) at most :attr:`MonitorConfig.shared`. Above it, one mission's draws
    move a robot's residuals more than the test allows for, and strong missions raise false
    alarms. ``holds`` is ``None`` where the report has no shares (a solo calibration, or one
    made before they were recorded)."""
    cfg = config or MonitorConfig()
    measured = [(v["shared"], rid, q, v["n"]) for rid, qs in (shares or {}).items()
                for q, v in qs.items() if v.get("shared") is not None]
    if not measured:
        return {"assumed": cfg.shared, "held_out_largest": None, "holds": None,
                "note": "the calibration report has no held-out residual shares"}
    share, rid, q, n = max(measured)
    holds = share <= cfg.shared
    note = (f"held-out missions: at most {share:.2f} of a residual's variance shared within a "
            f"mission ({rid} {q}, {n} missions), the test assumes {cfg.shared}")
    if not holds:
        note += ": strong missions may raise false alarms (docs/runtime_assurance.md)"
    return {"assumed": cfg.shared, "held_out_largest": round(share, 4), "robot": rid,
            "quantity": q, "missions": n, "holds": holds, "note": note}

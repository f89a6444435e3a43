"""The tail-count test of a robot's drive legs: a Bernoulli CUSUM of "this drive leg's residual
was far out in the tail" (``amarl_sim.runtime.monitor``'s module docstring, "Beside them, the
drive legs' tails", has the argument and the numbers).

A change that makes some passages of a leg a detour (a localisation drift at a door) or some
legs much dearer than others (a motor that loses torque on the climbs) raises a robot's drive-leg
residuals in bursts: z of 5 to 13 on one pass, about 0 on the next. A CUSUM of the residuals
themselves climbs on the burst and falls back on the quiet pass; the count of residuals above a
fixed level ``c`` (:attr:`~amarl_sim.runtime.monitor.MonitorConfig.tail_level`) does not fall
back, because a quiet pass costs the count little. So each robot has, per quantity the test runs
on, the log-likelihood ratio of a tail frequency ``p1`` against ``p0`` of the indicators
``x = [z > c]`` of its drive legs,

    llr(x) = x ln(p1 / p0) + (1 - x) ln((1 - p1) / (1 - p0)),

summed from an episode's start and carried across episodes as the drive legs' tests carry
theirs (``S_e = max(0, S_{e-1} + the episode's sum)``, an alarm when the running sum passes
``h``). Where the indicators' frequency is at most ``p0``, ``exp`` of each increment has mean at
most 1 (``p (p1 / p0) + (1 - p) (1 - p1) / (1 - p0)`` rises with ``p`` and is 1 at ``p0``), so
from any episode's start ``exp(S)`` is a non-negative supermartingale and passes ``e^h`` with
probability at most ``e^{-h}`` (Ville); the statistic restarts at most once per episode, so a
stream raises a false alarm within ``E`` episodes with probability at most ``E e^{-h}``, and
Bonferroni over the monitor's ``K_t`` tail streams gives ``h_t = ln(K_t E / alpha_t)``.

Pure: no engine imports, no monitor imports (the monitor keeps one :class:`TailStream` per robot
and quantity and turns its alarms into drive-leg alarms).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


def tail_increments(p0: float, p1: float) -> tuple[float, float]:
    """The log-likelihood ratio of one indicator: ``(ln(p1 / p0), ln((1 - p1) / (1 - p0)))``,
    what a residual above the level adds and what one at or below it adds (negative)."""
    if not 0.0 < p0 < p1 < 1.0:
        raise ValueError(f"tail test: need 0 < p0 < p1 < 1, not p0 = {p0}, p1 = {p1}")
    return math.log(p1 / p0), math.log((1.0 - p1) / (1.0 - p0))


def tail_threshold(streams: int, episodes: int, alpha: float) -> float:
    """``h_t = ln(K_t E / alpha_t)``: Bonferroni over ``streams`` tail streams, each restarting
    at most once per episode of a run of ``episodes``, at the family-wise rate ``alpha``."""
    return math.log(max(1, streams) * episodes / alpha)


@dataclass
class TailStream:
    """One robot's and quantity's tail count: the running log-likelihood ratio since the change
    point, its part carried from earlier episodes, and where the change point is.

    Args:
        statistic: the running sum (the episode's so far on top of ``carry``).
        carry: the evidence carried into this episode (``>= 0``).
        since: the option after which the statistic was last restarted (the change point is the
            option after it).
        episode: the episode of the last indicator seen (``None`` before the first).
        quiet: the episode of its last alarm (or of another drive-leg alarm of its robot): the
            rest of that episode is not looked at.
    """

    statistic: float = 0.0
    carry: float = 0.0
    since: int = 0
    episode: int | None = None
    quiet: int | None = None

    def restart(self, option: int) -> None:
        """No evidence up to ``option``."""
        self.statistic = self.carry = 0.0
        self.since = option

    def observe(self, episode: int, option: int, above: bool,
                increments: tuple[float, float]) -> float:
        """One drive leg's indicator (``above``: its residual passed the level) at the run's
        option counter ``option``; returns the statistic. A new episode carries the evidence so
        far if it is positive, and restarts at the option before this one if it is not."""
        if self.episode != episode:
            self.episode = episode
            self.carry = max(0.0, self.statistic)
            if self.carry == 0.0:
                self.restart(option - 1)
        self.statistic += increments[0] if above else increments[1]
        return self.statistic

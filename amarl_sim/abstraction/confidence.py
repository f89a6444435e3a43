"""Confidence bounds from samples: order statistics, Clopper-Pearson, normal tolerance.

Pure statistics (scipy), no engines. The abstraction's bounds come from here:

- ``quantile_ucb``: a distribution-free upper confidence bound on a quantile. With ``n`` i.i.d.
  samples, the ``k``-th smallest is at or above the ``q``-quantile with probability
  ``P(Binomial(n, q) <= k - 1)``; the bound is the smallest order statistic for which that is at
  least the confidence. It needs ``n >= min_samples(q, confidence)`` (then the largest sample
  will do).
- ``normal_tolerance_ucb``: where there are fewer samples, the one-sided normal tolerance bound
  ``mean + k std`` (``k`` from the noncentral t distribution): it assumes the cost is normal,
  and the table says so for every entry that uses it.
- ``clopper_pearson``: exact binomial confidence bounds on a rate (``k`` events in ``n``).
"""

from __future__ import annotations

import functools
import math
import statistics
from collections.abc import Sequence
from dataclasses import dataclass


def _stats():
    """scipy.stats, imported on first use (it takes most of a second: CLI errors come first)."""
    from scipy import stats

    return stats


#: How an upper bound was obtained.
ORDER_STATISTIC = "order statistic"
NORMAL_TOLERANCE = "normal tolerance"
NO_SPREAD = "constant"


def min_samples(q: float, confidence: float) -> int:
    """The fewest samples whose largest bounds the ``q``-quantile at ``confidence``:
    the smallest ``n`` with ``q ** n <= 1 - confidence`` (59 for 0.95 and 0.95)."""
    _check_level("q", q)
    _check_level("confidence", confidence)
    return math.ceil(math.log(1.0 - confidence) / math.log(q) - 1e-12)


def _check_level(name: str, value: float) -> None:
    if not 0.0 < value < 1.0:
        raise ValueError(f"{name} must be in (0, 1), got {value!r}")


@functools.lru_cache(maxsize=4096)  # a table asks it hundreds of times for a few n
def order_statistic_index(n: int, q: float, confidence: float) -> int | None:
    """The 1-based rank ``k`` of the smallest order statistic of ``n`` samples that bounds the
    ``q``-quantile from above with at least ``confidence``; None if ``n`` is too small."""
    _check_level("q", q)
    _check_level("confidence", confidence)
    if n < 1:
        return None
    # P(X_(k) >= x_q) = P(Binomial(n, q) <= k - 1): the first k where it reaches the confidence.
    stats = _stats()
    k = int(stats.binom.ppf(confidence, n, q)) + 1
    while k > 1 and stats.binom.cdf(k - 2, n, q) >= confidence:
        k -= 1  # ppf rounds; make k the smallest that works
    while k <= n and stats.binom.cdf(k - 1, n, q) < confidence:
        k += 1
    return k if k <= n else None


@functools.lru_cache(maxsize=4096)
def normal_tolerance_factor(n: int, q: float, confidence: float) -> float:
    """``k`` such that ``mean + k std`` of ``n`` normal samples bounds the ``q``-quantile with
    ``confidence`` (one-sided tolerance factor, noncentral t)."""
    if n < 2:
        raise ValueError(f"a normal tolerance bound needs at least 2 samples, got {n}")
    stats = _stats()
    z = stats.norm.ppf(q)
    return float(stats.nct.ppf(confidence, df=n - 1, nc=z * math.sqrt(n)) / math.sqrt(n))


@dataclass(frozen=True)
class Bound:
    """An upper confidence bound of one cost and the figures behind it.

    Args:
        n: samples.
        mean: their mean.
        std: their standard deviation (0 for one sample).
        ucb: the upper bound on the ``q``-quantile, or None (too few samples for any).
        method: ``ORDER_STATISTIC``, ``NORMAL_TOLERANCE`` or ``NO_SPREAD`` (every sample the
            same, to rounding).
        rank: the order statistic used (1-based), if any.
    """

    n: int
    mean: float
    std: float
    ucb: float | None
    method: str
    rank: int | None = None


def quantile_ucb(samples: Sequence[float], q: float, confidence: float) -> Bound:
    """Upper confidence bound of the ``q``-quantile of the distribution ``samples`` came from.

    Distribution-free (an order statistic) when there are enough samples, else the normal
    tolerance bound (``method`` says which); None as ``ucb`` for fewer than two samples.
    """
    n = len(samples)
    if n == 0:
        return Bound(0, math.nan, math.nan, None, NORMAL_TOLERANCE)
    values = sorted(float(v) for v in samples)
    mean = statistics.fmean(values)
    std = statistics.stdev(values) if n > 1 else 0.0
    if n > 1 and values[-1] - values[0] <= 1e-12 * max(1.0, abs(values[-1])):
        return Bound(n, mean, 0.0, values[-1], NO_SPREAD)
    k = order_statistic_index(n, q, confidence)
    if k is not None:
        return Bound(n, mean, std, values[k - 1], ORDER_STATISTIC, k)
    if n < 2:
        return Bound(n, mean, std, None, NORMAL_TOLERANCE)
    factor = normal_tolerance_factor(n, q, confidence)
    return Bound(n, mean, std, max(values[-1], mean + factor * std), NORMAL_TOLERANCE)


def clopper_pearson(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided exact confidence interval of a rate with ``k`` events in ``n`` trials."""
    if n <= 0:
        return (0.0, 1.0)
    stats = _stats()
    alpha = 1.0 - confidence
    lo = 0.0 if k == 0 else float(stats.beta.ppf(alpha / 2, k, n - k + 1))
    hi = 1.0 if k == n else float(stats.beta.ppf(1 - alpha / 2, k + 1, n - k))
    return (lo, hi)


def clopper_pearson_upper(k: int, n: int, confidence: float = 0.95) -> float:
    """One-sided exact upper confidence bound of a rate with ``k`` events in ``n`` trials."""
    if n <= 0:
        return 1.0
    if k >= n:
        return 1.0
    return float(_stats().beta.ppf(confidence, k + 1, n - k))


def clopper_pearson_lower(k: int, n: int, confidence: float = 0.95) -> float:
    """One-sided exact lower confidence bound of a rate with ``k`` events in ``n`` trials."""
    if n <= 0 or k <= 0:
        return 0.0
    return float(_stats().beta.ppf(1.0 - confidence, k, n - k + 1))


def t_interval(values: Sequence[float], confidence: float = 0.95) -> tuple[float, float, float]:
    """``(mean, low, high)``: Student-t confidence interval of the mean of ``values``."""
    n = len(values)
    if n == 0:
        return (math.nan, math.nan, math.nan)
    mean = statistics.fmean(values)
    if n == 1:
        return (mean, mean, mean)
    half = float(_stats().t.ppf(0.5 + confidence / 2, n - 1)) * statistics.stdev(values) / math.sqrt(n)
    return (mean, mean - half, mean + half)

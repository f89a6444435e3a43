"""The statistics behind the table's bounds and the claim: order statistics, Clopper-Pearson."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from amarl_sim.abstraction.confidence import (
    NO_SPREAD,
    NORMAL_TOLERANCE,
    ORDER_STATISTIC,
    clopper_pearson,
    clopper_pearson_upper,
    min_samples,
    normal_tolerance_factor,
    order_statistic_index,
    quantile_ucb,
    t_interval,
)


def test_min_samples_is_where_the_largest_sample_becomes_a_bound() -> None:
    assert min_samples(0.95, 0.95) == 59  # 0.95^59 = 0.048 <= 0.05 < 0.95^58 = 0.051
    assert 0.95**59 <= 0.05 < 0.95**58
    assert min_samples(0.9, 0.9) == 22
    assert order_statistic_index(58, 0.95, 0.95) is None
    assert order_statistic_index(59, 0.95, 0.95) == 59


@pytest.mark.parametrize("n", [59, 60, 100, 250, 1000])
def test_order_statistic_rank_is_the_smallest_that_holds(n: int) -> None:
    k = order_statistic_index(n, 0.95, 0.95)
    # P(X_(k) >= x_q) = P(Binomial(n, q) <= k - 1), by brute force over the binomial.
    cdf = [
        sum(math.comb(n, i) * 0.95**i * 0.05 ** (n - i) for i in range(j + 1))
        for j in (k - 2, k - 1)
    ]
    assert cdf[1] >= 0.95 - 1e-12 and cdf[0] < 0.95


def test_the_bound_covers_the_quantile_as_often_as_it_says() -> None:
    rng = np.random.default_rng(0)
    true_q = stats.lognorm.ppf(0.95, 0.5)
    trials = [quantile_ucb(rng.lognormal(0, 0.5, 80), 0.95, 0.95) for _ in range(3000)]
    assert all(t.method == ORDER_STATISTIC for t in trials)
    covered = np.mean([t.ucb >= true_q for t in trials])
    assert covered >= 0.95  # a 95 %-confidence bound covers in at least 95 % of trials
    few = [quantile_ucb(rng.normal(0, 1, 20), 0.95, 0.95) for _ in range(3000)]
    assert all(t.method == NORMAL_TOLERANCE for t in few)
    assert np.mean([t.ucb >= stats.norm.ppf(0.95) for t in few]) >= 0.94
    assert normal_tolerance_factor(20, 0.95, 0.95) == pytest.approx(2.396, abs=1e-3)


def test_degenerate_samples() -> None:
    assert quantile_ucb([2.0] * 5, 0.95, 0.95).method == NO_SPREAD
    assert quantile_ucb([2.0] * 5, 0.95, 0.95).ucb == 2.0
    assert quantile_ucb([1.0], 0.95, 0.95).ucb is None
    assert quantile_ucb([], 0.95, 0.95).n == 0


def test_clopper_pearson() -> None:
    # The rule of three: no event in n trials, 95 % upper bound about 3/n.
    assert clopper_pearson_upper(0, 1000) == pytest.approx(1 - 0.05 ** (1 / 1000))
    assert clopper_pearson_upper(0, 1000) == pytest.approx(0.002991, abs=1e-6)
    lo, hi = clopper_pearson(3, 100)
    assert lo == pytest.approx(0.00622, abs=1e-4) and hi == pytest.approx(0.0852, abs=1e-4)
    assert clopper_pearson_upper(5, 5) == 1.0


def test_t_interval() -> None:
    mean, lo, hi = t_interval([1.0, 2.0, 3.0, 4.0, 5.0])
    half = stats.t.ppf(0.975, 4) * np.std([1, 2, 3, 4, 5], ddof=1) / math.sqrt(5)
    assert (mean, lo, hi) == pytest.approx((3.0, 3.0 - half, 3.0 + half))

"""The statistics behind every claim: intervals, times over every start, paired tests (checked against scipy)."""

from __future__ import annotations

import math

import pytest

from protege.experiment.stats import all_starts_times, binomial_two_sided, mcnemar, sign_test, wilson

scipy_stats = pytest.importorskip("scipy.stats")


@pytest.mark.parametrize("k, n", [(0, 10), (4, 10), (5, 10), (10, 10), (13, 16), (1, 1), (45, 50)])
def test_wilson_matches_the_textbook_interval(k, n):
    low, high = wilson(k, n)
    ci = scipy_stats.binomtest(k, n).proportion_ci(0.95, method="wilson")
    assert (low, high) == pytest.approx((ci.low, ci.high), abs=1e-9)
    assert low <= k / n <= high


def test_wilson_without_starts_knows_nothing():
    assert wilson(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError):
        wilson(3, 2)


def test_a_miss_counts_as_never_in_the_median_and_as_the_limit_in_the_mean():
    t = all_starts_times([10.0, 20.0, 60.0, 60.0, 30.0], [True, True, False, False, True], 60.0)
    assert t.median_all == 30.0 and t.mean_capped == pytest.approx(36.0) and t.median_goals == 20.0
    half = all_starts_times([10.0, 60.0], [True, False], 60.0)
    assert half.median_all is None  # no more than half scored: there is no median time to goal
    assert all_starts_times([], [], 60.0).mean_capped is None


@pytest.mark.parametrize("k, n", [(0, 0), (0, 5), (2, 9), (7, 9), (5, 10)])
def test_the_exact_two_sided_binomial_is_scipy_s(k, n):
    expected = 1.0 if n == 0 else scipy_stats.binomtest(k, n, 0.5).pvalue
    assert binomial_two_sided(k, n) == pytest.approx(expected)


def test_paired_tests_say_not_distinguishable_on_small_samples_and_better_on_clear_ones():
    close = mcnemar([True, True, False, True], [True, False, True, True])
    assert (close.a_better, close.b_better) == (1, 1) and not close.distinguishable
    assert close.verdict("imitator", "pooled").startswith("not distinguishable")
    clear = mcnemar([True] * 10, [False] * 10)
    assert clear.distinguishable and clear.verdict("imitator", "pooled").startswith("imitator better")
    times = sign_test([10.0] * 8, [20.0] * 6 + [math.inf] * 2)  # a miss is slower than any goal
    assert times.a_better == 8 and times.distinguishable
    assert sign_test([1.0, 2.0], [1.0, 2.0]).p == 1.0  # ties carry no information

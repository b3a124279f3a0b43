"""Bootstrap intervals of compare --draws (smctrack.studies.stats) on synthetic data with a
known answer."""

import numpy as np
import pytest

from smctrack.studies.stats import mean_ci, paired_difference


def test_mean_ci_covers_the_true_mean_about_95_percent_of_the_time():
    rng = np.random.default_rng(1)
    hits = 0
    for i in range(200):
        ci = mean_ci(rng.normal(3.0, 1.0, 40), seed=i)
        hits += ci["low"] <= 3.0 <= ci["high"]
        assert ci["low"] < ci["mean"] < ci["high"]
    assert 0.88 <= hits / 200 <= 0.99


def test_paired_bootstrap_finds_a_known_difference_hidden_by_the_draws():
    """a = b + 0.1 plus small noise, both on a spread of draws (sd 1) that an unpaired
    comparison could not see through: the paired interval covers 0.1 and excludes 0."""
    rng = np.random.default_rng(2)
    draws = rng.normal(10.0, 1.0, 32)
    b = draws + rng.normal(0, 0.01, 32)
    a = draws + 0.1 + rng.normal(0, 0.01, 32)
    d = paired_difference(a, b)
    assert d["mean"] == pytest.approx(0.1, abs=0.01)
    assert d["low"] < 0.1 < d["high"] and d["high"] - d["low"] < 0.02
    assert d["significant"] is True
    # unpaired, the same data's means overlap: their intervals both contain the other's mean
    ca, cb = mean_ci(a), mean_ci(b)
    assert ca["low"] < cb["mean"] and cb["high"] > ca["mean"]


def test_paired_bootstrap_calls_a_tie_where_there_is_no_difference():
    rng = np.random.default_rng(3)
    draws = rng.normal(10.0, 1.0, 32)
    a, b = draws + rng.normal(0, 0.05, 32), draws + rng.normal(0, 0.05, 32)
    d = paired_difference(a, b)
    assert d["low"] < 0 < d["high"] and d["significant"] is False


def test_intervals_are_reproducible_and_degenerate_cases_are_handled():
    x = np.arange(10.0)
    assert mean_ci(x) == mean_ci(x)
    assert mean_ci([2.0])["low"] is None and mean_ci([2.0])["mean"] == 2.0
    assert mean_ci([])["mean"] is None
    same = paired_difference([1.0, 2.0, 3.0], [0.5, 1.5, 2.5])  # constant difference 0.5
    assert same["low"] == same["high"] == 0.5 and same["significant"] is True
    nan = paired_difference([1.0, np.nan, 3.0, 4.0], [0.0, 1.0, np.nan, 3.5])
    assert nan["n"] == 2

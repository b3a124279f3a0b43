"""Confidence intervals of the comparisons on common random numbers (``compare --draws K``).

Every controller runs on the same K draws of ``[sweep.vary]`` (common random numbers), so two
controllers' metrics pair draw by draw.  :func:`mean_ci` gives a metric's mean over the draws
with a bootstrap confidence interval (``scipy.stats.bootstrap``, percentile method, 95 %,
:data:`RESAMPLES` resamples, seeded: the same data give the same interval);
:func:`paired_difference`
the mean of the per-draw differences a_i - b_i with the *paired* bootstrap interval (the draws
resampled together), and whether the interval excludes 0 (a significant difference) or
contains it (a tie).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["LEVEL", "RESAMPLES", "mean_ci", "paired_difference"]

#: confidence level of the intervals
LEVEL = 0.95
#: bootstrap resamples per interval
RESAMPLES = 4999


def _finite(x) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    return x[np.isfinite(x)]


def _interval(data: tuple, stat, paired: bool, level: float, seed: int) -> tuple[float, float]:
    from scipy.stats import bootstrap

    first = data[0]
    if first.size < 2:
        return math.nan, math.nan
    if all(np.ptp(d) == 0 for d in data) or (paired and np.ptp(data[0] - data[1]) == 0):
        v = float(stat(*data))  # (no spread: the interval is the point)
        return v, v
    res = bootstrap(
        data,
        stat,
        paired=paired,
        vectorized=True,
        confidence_level=level,
        n_resamples=RESAMPLES,
        method="percentile",
        rng=np.random.default_rng(seed),
    )
    ci = res.confidence_interval
    return float(ci.low), float(ci.high)


def mean_ci(x, level: float = LEVEL, seed: int = 0) -> dict:
    """``{"mean", "low", "high", "n"}`` of the finite values of ``x``: the mean and its
    bootstrap ``level`` interval (NaN bounds with fewer than 2 values; None mean with none)."""
    v = _finite(x)
    if not v.size:
        return {"mean": None, "low": None, "high": None, "n": 0}
    lo, hi = _interval((v,), lambda a, axis=-1: np.mean(a, axis=axis), False, level, seed)
    return {"mean": float(np.mean(v)), "low": _none(lo), "high": _none(hi), "n": int(v.size)}


def paired_difference(a, b, level: float = LEVEL, seed: int = 0) -> dict:
    """The mean of a_i - b_i over the pairs where both are finite, its paired bootstrap
    ``level`` interval, and ``significant``: True when the interval excludes 0 (False: a tie;
    None with fewer than 2 pairs)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    ok = np.isfinite(a) & np.isfinite(b)
    a, b = a[ok], b[ok]
    if not a.size:
        return {"mean": None, "low": None, "high": None, "n": 0, "significant": None}
    lo, hi = _interval((a, b), lambda x, y, axis=-1: np.mean(x - y, axis=axis), True, level, seed)
    sig = None if math.isnan(lo) else bool(lo > 0 or hi < 0)
    return {
        "mean": float(np.mean(a - b)),
        "low": _none(lo),
        "high": _none(hi),
        "n": int(a.size),
        "significant": sig,
    }


def _none(v: float) -> float | None:
    return None if math.isnan(v) else v

"""The objective of ``smctrack tune``: a gain set's per-draw costs, their risk measure and the
trial's score (the formulas are in :mod:`smctrack.studies.tune`'s docstring; docs/tuning.md)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from .tunespec import OBJECTIVE_METRICS

if TYPE_CHECKING:
    from .tunespec import TuneObjective


class TrialFailed(RuntimeError):
    """A trial that cannot be scored (every draw diverged, or invalid gains); Optuna records
    it as failed with this reason and the study goes on."""


class NoScoredTrial(ValueError):
    """Every trial of a controller failed (every draw diverged in every trial): the study ran,
    but there are no tuned gains (``smctrack tune`` exits with status 3)."""


def metric_columns(rows: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """(metric -> per-draw values, diverged mask, saturated fraction) of batch rows."""
    from ..engine.simulate import BATCH_COLUMNS

    c = {k: rows[:, i] for i, k in enumerate(BATCH_COLUMNS)}
    m = {
        "iae": c["iae_u"] + c["iae_w"],
        "isv": c["isv_r"] + c["isv_l"],
        "chattering": c["chattering"],
        "peak_torque": c["peak_abs_torque"],
        "rms_position_error": c["rms_position_error"],
        "final_position_error": c["final_position_error"],
    }
    bad = c["status"] != 0
    for v in m.values():
        bad |= ~np.isfinite(v)
    return m, bad, np.where(bad, 0.0, c["saturated_fraction"])


def risk(values: np.ndarray, measure: str, level: float) -> float:
    """Risk of per-draw costs: mean, the ``level`` quantile, or CVaR (mean of the worst
    ceil((1 - level) K) draws)."""
    if measure == "mean":
        return float(np.mean(values))
    if measure == "quantile":
        return float(np.quantile(values, level))
    k = max(1, math.ceil((1.0 - level) * values.size - 1e-9))
    return float(np.mean(np.sort(values)[-k:]))


@dataclass(frozen=True)
class Score:
    """A gain set's evaluation: objective values, risk of each metric, draw counts."""

    values: tuple[float, ...]
    metric_risk: dict[str, float]
    metric_mean: dict[str, float | None]
    diverged: int
    saturated: int
    draws: int


@dataclass(frozen=True)
class Objective:
    """Turns batch rows into the study's objective values (see the module docstring)."""

    spec: TuneObjective
    scales: dict[str, float]
    #: the metrics whose scale fell back to 1.0 (every untuned draw diverged, or a mean <= 0)
    unscaled: tuple[str, ...] = ()

    @classmethod
    def from_baseline(cls, spec: TuneObjective, rows: np.ndarray) -> Objective:
        m, bad, _ = metric_columns(rows)
        scales, unscaled = {}, []
        for k, v in m.items():
            ok = v[~bad]
            s = float(np.mean(ok)) if ok.size else math.nan
            if not (math.isfinite(s) and s > 0):
                s = 1.0
                unscaled.append(k)
            scales[k] = s
        return cls(spec, scales, tuple(unscaled))

    def _cost(self, m, bad, sat, weights: dict[str, float]) -> np.ndarray:
        with np.errstate(all="ignore"):
            j = sum(w * m[k] / self.scales[k] for k, w in weights.items() if w > 0)
            j = np.asarray(j, dtype=float) + self.spec.saturated_penalty * sat
        bad = bad | ~np.isfinite(j)
        worst = float(np.max(j[~bad])) if (~bad).any() else 0.0
        return np.where(bad, max(self.spec.diverged_penalty, worst), j)

    def score(self, rows: np.ndarray) -> Score:
        m, bad, sat = metric_columns(rows)
        o = self.spec
        if o.pareto is None:
            values: tuple[float, ...] = (risk(self._cost(m, bad, sat, o.weights), o.risk, o.level),)
        else:
            values = tuple(
                risk(self._cost(m, bad, sat, {k: 1.0}), o.risk, o.level) for k in o.pareto
            )
        metric_risk = {
            k: risk(self._cost(m, bad, sat, {k: 1.0}), o.risk, o.level) for k in OBJECTIVE_METRICS
        }
        ok = ~bad
        metric_mean = {k: (float(np.mean(v[ok])) if ok.any() else None) for k, v in m.items()}
        return Score(
            values, metric_risk, metric_mean, int(bad.sum()), int((sat > 0).sum()), rows.shape[0]
        )


def score_words(objective: TuneObjective, draws: int, fresh: bool = False) -> str:
    """What a trial's score (each of the Pareto scores) is, in words: the risk measure over
    ``draws`` (``fresh``: held-out) draws of the per-draw cost, the cost's scale, and that
    lower is better."""
    o = objective
    if o.risk == "mean":
        what = "the mean"
    elif o.risk == "quantile":
        what = f"the {o.level:g} quantile"
    else:
        what = f"the mean of the worst {100 * (1 - o.level):g} %"
    over = f"over {draws}{' fresh' if fresh else ''} draws"
    if o.pareto is None:
        cost = "the weighted metrics, each divided by its mean with the untuned gains"
        return f"{what} {over} of the cost ({cost}); lower is better"
    return (
        f"{what} {over} of each metric divided by its mean with the untuned gains; lower is better"
    )


def score_attrs(s: Score) -> dict[str, Any]:
    """A trial's user attributes in the study: one scalar each, so that optuna-dashboard
    lists and sorts them: ``diverged`` and ``saturated`` (draws), ``risk_METRIC`` (the risk
    measure of that metric's cost alone, as ``trials.csv``) and ``mean_METRIC`` (its mean over
    the finished draws, in the metric's unit; absent when every draw diverged)."""
    attrs: dict[str, Any] = {"diverged": s.diverged, "saturated": s.saturated}
    attrs |= {f"risk_{k}": v for k, v in s.metric_risk.items()}
    attrs |= {f"mean_{k}": v for k, v in s.metric_mean.items() if v is not None}
    return attrs


def scale_attrs(objective: Objective) -> dict[str, float]:
    """The study's user attributes ``scale_METRIC``: the tuning scales (each metric's mean
    over the tuning draws with the untuned gains, that the costs divide by)."""
    return {f"scale_{k}": v for k, v in objective.scales.items()}


def _score_doc(s: Score) -> dict:
    return {
        "values": list(s.values),
        "risk": s.metric_risk,
        "mean": s.metric_mean,
        "diverged": s.diverged,
        "saturated": s.saturated,
        "draws": s.draws,
    }

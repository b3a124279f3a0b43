"""Performance metrics of a run (paper eq. 40-41 and friends).

Definitions (t_f = run length, signals on the control grid):

* ``iae_u``, ``iae_w``: integral of |u_d - u| and |w_d - w| (eq. 40), trapezoidal rule;
* ``isv_r``, ``isv_l``: integral of tau_r^2 and tau_l^2 (eq. 41).  The torques are held constant
  over each control period, so the integral is exact: h * sum of tau_k^2 over the held samples;
* ``peak_abs_torque``: max |tau| over both wheels of the torque *applied* to the wheels [N m];
* ``peak_abs_torque_command`` (reported, not ranked): the same for the torque the controller
  *commands* after ``control.torque_limit`` (the limit bounds the command; with a motor model the
  applied torque N Kt i follows it through the current loop and may overshoot it).  Only
  :func:`compute_metrics` reports it: the batch kernels (sweeps) compute :data:`METRIC_KEYS`;
* ``final_position_error``: |(e1, e2)| at t_f [m];  ``rms_position_error``: RMS of it over the run;
* ``chattering``: total variation of the torques per second, averaged over the two wheels,
  (TV(tau_r) + TV(tau_l)) / (2 t_f) [N m / s];
* with the realism pack only (:data:`REALISM_METRIC_KEYS`): ``speed_estimate_rms`` and
  ``turn_estimate_rms``, the RMS of u_hat - u and w_hat - w (trapezoidal), and
  ``odometry_drift``, |(x_hat, y_hat) - (x, y)| at t_f [m].

:data:`METRICS` holds one :class:`MetricDef` per metric (name, symbol, unit, meaning); figure
titles, axis labels, report tables and the table in ``docs/results.md`` are derived from it.

The batch kernels accumulate the same metrics on the fly (``simulate._accumulate`` and
``_finish``); ``tests/test_sweep.py::test_compute_metrics_equals_the_batch_accumulator`` is the
one place that proves the two equal (to summation order) for every metric and controller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..kernel.layouts import SIGNALS

if TYPE_CHECKING:
    from .result import Result

COL = SIGNALS.index

__all__ = [
    "METRIC_KEYS",
    "REPORTED_KEYS",
    "REALISM_METRIC_KEYS",
    "REALISM_METRICS",
    "METRICS",
    "MetricDef",
    "metric_definitions_markdown",
    "commanded_torque",
    "integral_abs",
    "integral_square_held",
    "rms",
    "total_variation_rate",
    "rms_after",
    "time_to_reach",
    "compute_metrics",
    "run_status",
]


@dataclass(frozen=True)
class MetricDef:
    """What a metric is: its key, a human name, a symbol, its unit and a one-line meaning."""

    key: str
    name: str
    symbol: str
    unit: str
    meaning: str
    lower_is_better: bool = True

    @property
    def label(self) -> str:
        """Axis label: ``name [unit]``."""
        return f"{self.name} [{self.unit}]"

    @property
    def heading(self) -> str:
        """Table heading: ``symbol [unit]``."""
        return f"{self.symbol} [{self.unit}]"


_DEFS = (
    MetricDef(
        "iae_u", "IAE of the linear velocity", "IAE u", "m", "integral of abs(u_d - u) dt (eq. 40)"
    ),
    MetricDef(
        "iae_w",
        "IAE of the angular velocity",
        "IAE w",
        "rad",
        "integral of abs(w_d - w) dt (eq. 40)",
    ),
    MetricDef(
        "isv_r",
        "ISV of the right torque",
        "ISV tau_r",
        "N^2 m^2 s",
        "integral of tau_r^2 dt, torques held per period (eq. 41)",
    ),
    MetricDef(
        "isv_l",
        "ISV of the left torque",
        "ISV tau_l",
        "N^2 m^2 s",
        "integral of tau_l^2 dt, torques held per period (eq. 41)",
    ),
    MetricDef(
        "peak_abs_torque",
        "peak applied torque",
        "max abs(tau)",
        "N m",
        "largest abs(tau_r), abs(tau_l) applied to the wheels",
    ),
    MetricDef(
        "final_position_error",
        "final position error",
        "e(t_f)",
        "m",
        "distance e = sqrt(e1^2 + e2^2) to the reference at the final time",
    ),
    MetricDef(
        "rms_position_error",
        "RMS position error",
        "RMS e",
        "m",
        "root mean square of e = sqrt(e1^2 + e2^2) over the run",
    ),
    MetricDef(
        "chattering",
        "chattering",
        "TV(tau)/t_f",
        "N m/s",
        "total variation of the torques per second, mean of both wheels",
    ),
    MetricDef(
        "peak_abs_torque_command",
        "peak commanded torque",
        "max abs(tau_cmd)",
        "N m",
        "largest abs(tau) the controller commands, after control.torque_limit (reported, "
        "not ranked)",
    ),
)
#: the realism pack's metrics (model/realism.py): reported for a run with the pack only
_REALISM_DEFS = (
    MetricDef(
        "speed_estimate_rms",
        "speed estimate error",
        "RMS(u_hat - u)",
        "m/s",
        "root mean square of the encoder speed estimate's error over the run",
    ),
    MetricDef(
        "turn_estimate_rms",
        "turn-rate estimate error",
        "RMS(w_hat - w)",
        "rad/s",
        "root mean square of the encoder turn-rate estimate's error over the run",
    ),
    MetricDef(
        "odometry_drift",
        "odometry drift",
        "e_odo(t_f)",
        "m",
        "distance between the pose estimate and the true position at the final time",
    ),
)
#: every metric's definition, by key
METRICS: dict[str, MetricDef] = {d.key: d for d in _DEFS}
#: the realism pack's metrics' definitions, by key (apart: tables of runs without the pack
#: keep their columns)
REALISM_METRICS: dict[str, MetricDef] = {d.key: d for d in _REALISM_DEFS}
#: the ranked metrics, the ones the batch kernels compute too (all but peak_abs_torque_command)
METRIC_KEYS = tuple(METRICS)[:8]
#: every metric :func:`compute_metrics` reports (without the realism pack)
REPORTED_KEYS = tuple(METRICS)
#: the realism pack's metrics (the batch kernels compute them too), reported and ranked only
#: for runs with the pack (``Result.meta["realism"]``); 0 without it
REALISM_METRIC_KEYS = tuple(REALISM_METRICS)


def metric_definitions_markdown() -> str:
    """The table of :data:`METRICS` as Markdown (``docs/results.md`` holds a copy)."""
    lines = ["| key | metric | symbol | unit | meaning | better |", "|---|---|---|---|---|---|"]
    lines += [
        f"| `{d.key}` | {d.name} | {d.symbol} | {d.unit} | {d.meaning} | "
        f"{'lower' if d.lower_is_better else 'higher'} |"
        for d in _DEFS
    ]
    return "\n".join(lines) + "\n"


def integral_abs(t: np.ndarray, x: np.ndarray) -> float:
    """Trapezoidal integral of |x| over t."""
    return float(np.trapezoid(np.abs(x), t))


def integral_square_held(t: np.ndarray, x: np.ndarray) -> float:
    """Exact integral of x^2 for a signal held constant on [t_k, t_k+1) (last sample unused)."""
    return float(np.sum(np.diff(t) * np.asarray(x)[:-1] ** 2))


def rms(t: np.ndarray, x: np.ndarray) -> float:
    """Root mean square over the interval: sqrt(integral x^2 dt / (t_end - t_0))."""
    return math.sqrt(np.trapezoid(np.asarray(x) ** 2, t) / (t[-1] - t[0]))


def total_variation_rate(t: np.ndarray, x: np.ndarray) -> float:
    """Total variation sum |x_k+1 - x_k| divided by the duration."""
    return float(np.sum(np.abs(np.diff(x))) / (t[-1] - t[0]))


def rms_after(t: np.ndarray, x: np.ndarray, t_settle: float) -> float | None:
    """The steady-state RMS of ``x``: :func:`rms` over the samples with t >= ``t_settle``
    (e.g. ``rms_after(r.t, r.position_error, 10.0)``, so that the initial error does not
    decide it); None with fewer than two such samples."""
    t, x = np.asarray(t), np.asarray(x)
    keep = t >= t_settle
    return rms(t[keep], x[keep]) if np.count_nonzero(keep) >= 2 else None


def time_to_reach(
    t: np.ndarray, x: np.ndarray, radius: float = 0.05, stay: bool = False
) -> float | None:
    """The first sample time with |x| <= ``radius`` (e.g. the position error within 5 cm);
    ``stay``: the first from which |x| stays within it to the end.  None when never."""
    inside = np.abs(np.asarray(x)) <= radius
    if stay:
        out = np.flatnonzero(~inside)
        if out.size == 0:
            return float(t[0])
        return float(t[out[-1] + 1]) if out[-1] + 1 < inside.size else None
    first = np.flatnonzero(inside)
    return float(t[first[0]]) if first.size else None


def commanded_torque(result: Result) -> np.ndarray:
    """(n, 2) torques the controller commands, after ``control.torque_limit``.

    Without a motor model they are the applied torques; with one the applied torque is the motor's
    N Kt i, which follows the command through the current loop.  The kinematic-only bound has no
    torque command: its applied (inverse-dynamics) torques are returned.
    """
    if result.controller == "kinematic":
        return result.torque
    lim = result.meta.get("torque_limit")
    cmd = result.data[:, [COL["tau_r_cmd"], COL["tau_l_cmd"]]]
    return cmd if lim is None else np.clip(cmd, -lim, lim)


def compute_metrics(result: Result) -> dict:
    """The metrics of :data:`REPORTED_KEYS` (and, for a run with the realism pack, of
    :data:`REALISM_METRIC_KEYS`) plus ``status`` (``ok``, ``saturated`` or ``diverged``).

    All metrics are None for a run that diverged (with its ``t_stop``); a single metric that
    overflowed is None too.  No value is ever NaN or infinite.
    """
    keys = REPORTED_KEYS + (REALISM_METRIC_KEYS if result.meta.get("realism") else ())
    if not result.ok:
        return {
            **{k: None for k in keys},
            "status": result.status,
            "t_stop": result.t_stop,
        }
    with np.errstate(over="ignore", invalid="ignore"):
        m = _run_metrics(result)
    # a value that overflowed is reported as missing, never as inf or NaN
    m = {k: (v if math.isfinite(v) else None) for k, v in m.items()}
    m["status"] = run_status(False, result.meta.get("saturated_fraction", 0.0))
    return m


def run_status(diverged: bool, saturated_fraction: float) -> str:
    """``diverged``; else ``saturated`` when any sample hit the torque (or voltage) limit
    (``saturated_fraction > 0``); else ``ok``.  The one rule behind :func:`compute_metrics`'s
    ``status`` and :attr:`smctrack.Result.status`."""
    if diverged:
        return "diverged"
    return "saturated" if saturated_fraction > 0 else "ok"


def _run_metrics(result: Result) -> dict:
    t = result.t
    eps2 = result.eps2
    tau = result.torque
    pe = result.position_error
    m = {
        "iae_u": integral_abs(t, eps2[:, 0]),
        "iae_w": integral_abs(t, eps2[:, 1]),
        "isv_r": integral_square_held(t, tau[:, 0]),
        "isv_l": integral_square_held(t, tau[:, 1]),
        "peak_abs_torque": float(np.max(np.abs(tau[:-1]))),
        "final_position_error": float(pe[-1]),
        "rms_position_error": rms(t, pe),
        "chattering": 0.5
        * (total_variation_rate(t, tau[:-1, 0]) + total_variation_rate(t, tau[:-1, 1])),
        "peak_abs_torque_command": float(np.max(np.abs(commanded_torque(result)[:-1]))),
    }
    if result.meta.get("realism"):
        d = result.data
        m["speed_estimate_rms"] = rms(t, d[:, COL["u_hat"]] - d[:, COL["u"]])
        m["turn_estimate_rms"] = rms(t, d[:, COL["w_hat"]] - d[:, COL["w"]])
        m["odometry_drift"] = float(
            math.hypot(d[-1, COL["x_hat"]] - d[-1, COL["x"]], d[-1, COL["y_hat"]] - d[-1, COL["y"]])
        )
    return m

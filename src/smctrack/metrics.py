"""Performance metrics of a run (paper eq. 40-41 and friends).

Definitions (t_f = run length, signals on the control grid):

* ``iae_u``, ``iae_w``: integral of |u_d - u| and |w_d - w| (eq. 40), trapezoidal rule;
* ``isv_r``, ``isv_l``: integral of tau_r^2 and tau_l^2 (eq. 41).  The torques are held constant
  over each control period, so the integral is exact: h * sum of tau_k^2 over the held samples;
* ``peak_abs_torque``: max |tau| over both wheels [N m];
* ``final_position_error``: |(e1, e2)| at t_f [m];  ``rms_position_error``: RMS of it over the run;
* ``chattering``: total variation of the torques per second, averaged over the two wheels,
  (TV(tau_r) + TV(tau_l)) / (2 t_f) [N m / s].
"""

from __future__ import annotations

import math

import numpy as np

from .result import Result

__all__ = [
    "METRIC_KEYS",
    "integral_abs",
    "integral_square_held",
    "rms",
    "total_variation_rate",
    "compute_metrics",
    "run_status",
]

METRIC_KEYS = (
    "iae_u", "iae_w", "isv_r", "isv_l", "peak_abs_torque", "final_position_error",
    "rms_position_error", "chattering",
)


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


def compute_metrics(result: Result) -> dict:
    """The metrics of :data:`METRIC_KEYS` plus ``status`` (``ok``, ``saturated`` or ``diverged``).

    All metrics are None for a run that diverged (with its ``t_stop``); a single metric that
    overflowed is None too.  No value is ever NaN or infinite.
    """
    if not result.ok:
        return {**{k: None for k in METRIC_KEYS}, "status": result.status,
                "t_stop": result.t_stop}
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
        "chattering": 0.5 * (total_variation_rate(t, tau[:-1, 0])
                             + total_variation_rate(t, tau[:-1, 1])),
    }
    return m

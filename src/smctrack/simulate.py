"""Fixed-period closed-loop simulation: sample, control, hold, integrate.

At each control sample t_k = t0 + k h (computed, never accumulated) the controller reads the plant
state, computes wheel torques, and the torques are held (zero-order hold) while the true plant is
integrated over [t_k, t_k + h] with classical RK4 in ``substeps`` equal steps.  The disturbance is
evaluated at each RK4 stage time.  The run stops early with status ``diverged`` when the state
becomes non-finite or leaves ``state_bound``.

The whole loop is one numba-compiled kernel (cached on disk); the reference is sampled on the grid
before the loop, so user-supplied references run compiled too.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from .controller import N_CSTATE, _controller_step, _init_cstate
from .disturbance import Disturbance, _pulses_at
from .kinematic import KinematicGains
from .reference import Curve, ReferenceSamples, Sinusoid, reference_robot
from .result import COL, SIGNAL_COLUMNS, STATUS, Result
from .robot import RobotParams, Uncertainty, _rhs, _wheel_to_reduced
from .smc import CONTROLLERS, NTSMParams, _SMCParams

__all__ = ["Setup", "simulate", "time_grid", "rk4_plant"]


def time_grid(t0: float, final_time: float, period: float) -> np.ndarray:
    """t_k = t0 + k h, k = 0..N with N = final_time / h (must be an integer to 1e-9)."""
    if not period > 0:
        raise ValueError(f"period: must be > 0, got {period}")
    if not final_time >= period:
        raise ValueError(f"final_time: must be >= period ({period}), got {final_time}")
    n = round(final_time / period)
    if abs(n * period - final_time) > 1e-9 * max(1.0, final_time):
        raise ValueError(
            f"final_time: must be a whole number of control periods, got {final_time} / {period}"
        )
    return t0 + period * np.arange(n + 1)


@njit(cache=True)
def _disturbance_reduced(t, pulses, frame, truep):
    d0, d1 = _pulses_at(t, pulses)
    if frame == 1:
        return _wheel_to_reduced(d0, d1, truep)
    return d0, d1


@njit(cache=True)
def _rk4_hold(X, tau_r, tau_l, t, h, n_sub, truep, pulses, frame, k1, k2, k3, k4, tmp):
    """Integrate the plant over [t, t + h] with held wheel torques; X is updated in place."""
    fb, tb = _wheel_to_reduced(tau_r, tau_l, truep)
    hs = h / n_sub
    for j in range(n_sub):
        ts = t + j * hs
        d0, d1 = _disturbance_reduced(ts, pulses, frame, truep)
        _rhs(X, fb + d0, tb + d1, truep, k1)
        for i in range(5):
            tmp[i] = X[i] + 0.5 * hs * k1[i]
        d0, d1 = _disturbance_reduced(ts + 0.5 * hs, pulses, frame, truep)
        _rhs(tmp, fb + d0, tb + d1, truep, k2)
        for i in range(5):
            tmp[i] = X[i] + 0.5 * hs * k2[i]
        _rhs(tmp, fb + d0, tb + d1, truep, k3)
        for i in range(5):
            tmp[i] = X[i] + hs * k3[i]
        d0, d1 = _disturbance_reduced(ts + hs, pulses, frame, truep)
        _rhs(tmp, fb + d0, tb + d1, truep, k4)
        for i in range(5):
            X[i] += hs / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])


@njit(cache=True)
def _closed_loop(x0, t, ref, truep, nomp, kp, kind, g, pulses, frame, n_sub, tau_max,
                 state_bound, out):
    """Run the loop over the grid t; fills ``out`` (n, len(SIGNAL_COLUMNS)).

    Returns (status, last_index): status 0 = ok, 1 = diverged (rows after last_index unfilled).
    """
    n = t.shape[0]
    X = x0.copy()
    cs = np.empty(N_CSTATE)
    _init_cstate(kp, cs)
    kin = np.empty(8)
    k1 = np.empty(5)
    k2 = np.empty(5)
    k3 = np.empty(5)
    k4 = np.empty(5)
    tmp = np.empty(5)
    xd = np.empty(5)
    for k in range(n):
        row = out[k]
        for i in range(5):
            row[i] = X[i]
        d0, d1 = _disturbance_reduced(t[k], pulses, frame, truep)
        row[19] = d0
        row[20] = d1
        # measured velocity of the tracked point (pose kinematics, true d)
        _rhs(X, 0.0, 0.0, truep, xd)
        h = t[k + 1] - t[k] if k + 1 < n else t[k] - t[k - 1]
        tr, tl = _controller_step(t[k] - t[0], k == 0, ref[k], X, xd[0], xd[1], cs, kp, kind, g,
                                  nomp, tau_max, h, row, kin)
        if k + 1 == n:
            break
        _rk4_hold(X, tr, tl, t[k], h, n_sub, truep, pulses, frame, k1, k2, k3, k4, tmp)
        for i in range(5):
            if not (abs(X[i]) <= state_bound):  # catches NaN too
                return 1, k
    return 0, n - 1


@njit(cache=True)
def _rk4_plant_run(x0, tau, t, n_sub, truep, pulses, frame):
    """Open-loop run with torques tau (n-1, 2) held over each interval of t; returns (n, 5)."""
    n = t.shape[0]
    out = np.empty((n, 5))
    X = x0.copy()
    k1 = np.empty(5)
    k2 = np.empty(5)
    k3 = np.empty(5)
    k4 = np.empty(5)
    tmp = np.empty(5)
    out[0] = X
    for k in range(n - 1):
        _rk4_hold(X, tau[k, 0], tau[k, 1], t[k], t[k + 1] - t[k], n_sub, truep, pulses, frame,
                  k1, k2, k3, k4, tmp)
        out[k + 1] = X
    return out


def rk4_plant(state0, torques, t, params: RobotParams, substeps: int = 1,
              disturbance: Disturbance | None = None) -> np.ndarray:
    """Integrate the plant open loop with ZOH torques ``torques`` (len(t) - 1, 2): (len(t), 5)."""
    dist = disturbance or Disturbance()
    t = np.asarray(t, dtype=float)
    tau = np.asarray(torques, dtype=float).reshape(t.size - 1, 2)
    return _rk4_plant_run(np.asarray(state0, dtype=float), tau, t, int(substeps),
                          params.as_array(), dist.as_array(), dist.frame_code)


@dataclass(frozen=True)
class Setup:
    """Everything one closed-loop run needs (what a scenario builds for each controller)."""

    controller: _SMCParams = field(default_factory=NTSMParams)
    label: str | None = None
    robot: RobotParams = field(default_factory=RobotParams)          # nominal (controller's)
    uncertainty: Uncertainty = field(default_factory=Uncertainty)    # true = robot * factors
    reference: Curve | ReferenceSamples = field(default_factory=Sinusoid)
    kinematic: KinematicGains = field(default_factory=KinematicGains)
    disturbance: Disturbance = field(default_factory=Disturbance)
    initial: Sequence[float] = (0.0, 0.0, math.pi / 3, 0.0, 0.0)     # x, y, phi, u, w
    period: float = 1e-3
    final_time: float = 30.0
    substeps: int = 1
    torque_limit: float | None = None
    t0: float = 0.0
    state_bound: float = 1e4

    @property
    def true_robot(self) -> RobotParams:
        return self.robot.perturbed(self.uncertainty)

    def grid(self) -> np.ndarray:
        return time_grid(self.t0, self.final_time, self.period)

    def reference_samples(self, t: np.ndarray | None = None) -> ReferenceSamples:
        t = self.grid() if t is None else t
        if isinstance(self.reference, ReferenceSamples):
            if self.reference.t.shape != t.shape or not np.allclose(self.reference.t, t):
                raise ValueError("reference: ReferenceSamples must be sampled on the run's grid")
            return self.reference
        # the reference robot shares the (unperturbed) kinematics of the plant
        return reference_robot(self.reference, t, d=self.true_robot.d)


def simulate(setup: Setup, reference: ReferenceSamples | None = None) -> Result:
    """Run one closed loop.  ``reference`` may pass precomputed samples on the setup's grid."""
    if setup.substeps < 1:
        raise ValueError(f"substeps: must be >= 1, got {setup.substeps}")
    if setup.torque_limit is not None and not setup.torque_limit > 0:
        raise ValueError(f"torque_limit: must be > 0, got {setup.torque_limit}")
    x0 = np.asarray(setup.initial, dtype=float)
    if x0.shape != (5,) or not np.all(np.isfinite(x0)):
        raise ValueError("initial: expected 5 finite numbers (x, y, phi, u, w)")
    t = setup.grid()
    ref = reference if reference is not None else setup.reference_samples(t)
    if ref.t.shape != t.shape:
        raise ValueError("reference: samples do not match the run's time grid")
    spec = CONTROLLERS[setup.controller.kind]
    out = np.full((t.size, len(SIGNAL_COLUMNS)), np.nan)
    tau_max = math.inf if setup.torque_limit is None else float(setup.torque_limit)
    status, last = _closed_loop(
        x0, t, ref.data, setup.true_robot.as_array(), setup.robot.as_array(),
        setup.kinematic.as_array(), spec.code, setup.controller.as_array(),
        setup.disturbance.as_array(), setup.disturbance.frame_code, int(setup.substeps),
        tau_max, float(setup.state_bound), out,
    )
    n_ok = last + 1
    sat = (np.abs(out[:n_ok, COL["tau_r_cmd"]]) > tau_max) | (
        np.abs(out[:n_ok, COL["tau_l_cmd"]]) > tau_max)
    meta = {"saturated_fraction": float(np.mean(sat)), "period": setup.period,
            "substeps": setup.substeps, "torque_limit": setup.torque_limit,
            "true_d": setup.true_robot.d}
    return Result(
        t=t[:n_ok], data=out[:n_ok], ref=ref.data[:n_ok], controller=spec.name,
        label=setup.label or spec.name, status=STATUS[int(status)],
        t_stop=float(t[last]) if status else None, meta=meta,
    )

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

from .controller import _control, _init_cstate
from .disturbance import Disturbance, _pulses_at
from .kinematic import KinematicGains
from .reference import Curve, ReferenceSamples, Sinusoid, reference_robot
from .result import COL, SIGNAL_COLUMNS, STATUS, Result
from .robot import P_D, RobotParams, Uncertainty, _rhs, _wheel_to_reduced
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


@njit(cache=True, inline="always")
def _disturbance_reduced(t, pulses, frame, truep):
    d0, d1 = _pulses_at(t, pulses)
    if frame == 1:
        return _wheel_to_reduced(d0, d1, truep)
    return d0, d1


@njit(cache=True, inline="always")
def _rk4_hold(x, y, phi, u, w, tau_r, tau_l, t, h, n_sub, truep, pulses, frame):
    """Integrate the plant over [t, t + h] with held wheel torques; returns the new 5-tuple."""
    fb, tb = _wheel_to_reduced(tau_r, tau_l, truep)
    hs = h / n_sub
    hh = 0.5 * hs
    for j in range(n_sub):
        ts = t + j * hs
        d0, d1 = _disturbance_reduced(ts, pulses, frame, truep)
        a0, a1, a2, a3, a4 = _rhs(phi, u, w, fb + d0, tb + d1, truep)
        d0, d1 = _disturbance_reduced(ts + hh, pulses, frame, truep)
        b0, b1, b2, b3, b4 = _rhs(phi + hh * a2, u + hh * a3, w + hh * a4, fb + d0, tb + d1,
                                  truep)
        c0, c1, c2, c3, c4 = _rhs(phi + hh * b2, u + hh * b3, w + hh * b4, fb + d0, tb + d1,
                                  truep)
        d0, d1 = _disturbance_reduced(ts + hs, pulses, frame, truep)
        e0, e1, e2, e3, e4 = _rhs(phi + hs * c2, u + hs * c3, w + hs * c4, fb + d0, tb + d1,
                                  truep)
        k = hs / 6.0
        x += k * (a0 + 2.0 * b0 + 2.0 * c0 + e0)
        y += k * (a1 + 2.0 * b1 + 2.0 * c1 + e1)
        phi += k * (a2 + 2.0 * b2 + 2.0 * c2 + e2)
        u += k * (a3 + 2.0 * b3 + 2.0 * c3 + e3)
        w += k * (a4 + 2.0 * b4 + 2.0 * c4 + e4)
    return x, y, phi, u, w


@njit(cache=True)
def _closed_loop(x0, t, ref, truep, nomp, kp, kind, g, pulses, frame, n_sub, tau_max,
                 state_bound, out):
    """Run the loop over the grid t; fills ``out`` (n, len(SIGNAL_COLUMNS)).

    Returns (status, last_index): status 0 = ok, 1 = diverged (rows after last_index unfilled).
    """
    n = t.shape[0]
    x, y, phi, u, w = x0[0], x0[1], x0[2], x0[3], x0[4]
    cs = _init_cstate(kp)
    dpos = truep[P_D]
    for k in range(n):
        row = out[k]
        row[0] = x
        row[1] = y
        row[2] = phi
        row[3] = u
        row[4] = w
        d0, d1 = _disturbance_reduced(t[k], pulses, frame, truep)
        row[19] = d0
        row[20] = d1
        # measured velocity of the tracked point (pose kinematics, true d)
        c, s = math.cos(phi), math.sin(phi)
        xdot = u * c - dpos * w * s
        ydot = u * s + dpos * w * c
        h = t[k + 1] - t[k] if k + 1 < n else t[k] - t[k - 1]
        tr, tl, cs, sig = _control(t[k] - t[0], k == 0, ref[k], x, y, phi, u, w, xdot, ydot, cs,
                                   kp, kind, g, nomp, tau_max, h)
        for i in range(7):
            row[5 + i] = sig[i]          # e1 e2 e3 u_d w_d u_d' w_d'
        row[12] = tr
        row[13] = tl
        for i in range(5):
            row[14 + i] = sig[7 + i]     # s1 s2 eps1_u eps1_w dhat
        row[21] = sig[12]
        row[22] = sig[13]
        if k + 1 == n:
            break
        x, y, phi, u, w = _rk4_hold(x, y, phi, u, w, tr, tl, t[k], h, n_sub, truep, pulses,
                                    frame)
        if not (abs(x) <= state_bound and abs(y) <= state_bound and abs(phi) <= state_bound
                and abs(u) <= state_bound and abs(w) <= state_bound):  # catches NaN too
            return 1, k
    return 0, n - 1


@njit(cache=True)
def _rk4_plant_run(x0, tau, t, n_sub, truep, pulses, frame):
    """Open-loop run with torques tau (n-1, 2) held over each interval of t; returns (n, 5)."""
    n = t.shape[0]
    out = np.empty((n, 5))
    x, y, phi, u, w = x0[0], x0[1], x0[2], x0[3], x0[4]
    out[0] = x0
    for k in range(n - 1):
        x, y, phi, u, w = _rk4_hold(x, y, phi, u, w, tau[k, 0], tau[k, 1], t[k], t[k + 1] - t[k],
                                    n_sub, truep, pulses, frame)
        out[k + 1, 0] = x
        out[k + 1, 1] = y
        out[k + 1, 2] = phi
        out[k + 1, 3] = u
        out[k + 1, 4] = w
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

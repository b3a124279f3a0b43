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

from .actuation import NO_MOTOR, MotorParams, NoiseParams
from .controller import _control, _init_cstate
from .disturbance import Disturbance, _pulses_at
from .kinematic import KinematicGains, augment_reference
from .reference import Curve, ReferenceSamples, Sinusoid, reference_robot
from .result import COL, SIGNAL_COLUMNS, STATUS, Result
from .robot import (
    P_B,
    P_D,
    P_IBAR,
    P_MBAR,
    P_MCD,
    P_R,
    RobotParams,
    Uncertainty,
    _reduced_to_wheel,
    _rhs_cs,
    _rotate,
    _wheel_to_reduced,
)
from .smc import CONTROLLERS, KINEMATIC, NTSMParams, _LawParams

NO_MOTOR_K = NO_MOTOR  # module constant read by the compiled open-loop integrator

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
def _stage(c, s, u, w, ir, il, tau_r, tau_l, vr, vl, d0, d1, truep, motor, ideal):
    """Derivative of the 7-state plant (x, y, phi, u, w, i_r, i_l) at one RK4 stage."""
    if motor[0] != 0.0:
        ra, la, kt, kb, gear = motor[1], motor[2], motor[3], motor[4], motor[5]
        tau_r = gear * kt * ir
        tau_l = gear * kt * il
        om_r = (u + truep[P_B] * w) / truep[P_R]
        om_l = (u - truep[P_B] * w) / truep[P_R]
        dir_ = (vr - ra * ir - kb * gear * om_r) / la
        dil = (vl - ra * il - kb * gear * om_l) / la
    else:
        dir_ = 0.0
        dil = 0.0
    fb, tb = _wheel_to_reduced(tau_r, tau_l, truep)
    a0, a1, a2, a3, a4 = _rhs_cs(c, s, u, w, fb + d0, tb + d1, truep)
    if ideal:
        a3 = 0.0
        a4 = 0.0
    return a0, a1, a2, a3, a4, dir_, dil


@njit(cache=True, inline="always")
def _rk4_hold(X, c0, s0, tau_r, tau_l, vr, vl, t, h, n_sub, truep, pulses, frame, motor, ideal):
    """Integrate the plant over [t, t + h] with inputs held (ZOH); X, result: 7-tuples.

    (c0, s0) = (cos, sin) of X's heading; stage headings are rotations of it (see _rotate).
    """
    x, y, phi, u, w, ir, il = X
    hs = h / n_sub
    hh = 0.5 * hs
    for j in range(n_sub):
        if j > 0:
            c0, s0 = math.cos(phi), math.sin(phi)
        ts = t + j * hs
        d0, d1 = _disturbance_reduced(ts, pulses, frame, truep)
        a = _stage(c0, s0, u, w, ir, il, tau_r, tau_l, vr, vl, d0, d1, truep, motor, ideal)
        d0, d1 = _disturbance_reduced(ts + hh, pulses, frame, truep)
        cb, sb = _rotate(c0, s0, hh * a[2])
        b = _stage(cb, sb, u + hh * a[3], w + hh * a[4], ir + hh * a[5], il + hh * a[6],
                   tau_r, tau_l, vr, vl, d0, d1, truep, motor, ideal)
        cc, sc = _rotate(c0, s0, hh * b[2])
        c = _stage(cc, sc, u + hh * b[3], w + hh * b[4], ir + hh * b[5], il + hh * b[6],
                   tau_r, tau_l, vr, vl, d0, d1, truep, motor, ideal)
        d0, d1 = _disturbance_reduced(ts + hs, pulses, frame, truep)
        ce, se = _rotate(c0, s0, hs * c[2])
        e = _stage(ce, se, u + hs * c[3], w + hs * c[4], ir + hs * c[5], il + hs * c[6],
                   tau_r, tau_l, vr, vl, d0, d1, truep, motor, ideal)
        k = hs / 6.0
        x += k * (a[0] + 2.0 * b[0] + 2.0 * c[0] + e[0])
        y += k * (a[1] + 2.0 * b[1] + 2.0 * c[1] + e[1])
        phi += k * (a[2] + 2.0 * b[2] + 2.0 * c[2] + e[2])
        u += k * (a[3] + 2.0 * b[3] + 2.0 * c[3] + e[3])
        w += k * (a[4] + 2.0 * b[4] + 2.0 * c[4] + e[4])
        ir += k * (a[5] + 2.0 * b[5] + 2.0 * c[5] + e[5])
        il += k * (a[6] + 2.0 * b[6] + 2.0 * c[6] + e[6])
    return x, y, phi, u, w, ir, il


@njit(cache=True, inline="always")
def _motor_voltage(tau, i, omega_wheel, motor):
    """Current loop: v = clip(Ra i_ref + Kb N omega + kc (i_ref - i), +-v_max)."""
    gear, kt = motor[5], motor[3]
    i_ref = tau / (gear * kt)
    v = motor[1] * i_ref + motor[4] * gear * omega_wheel + motor[7] * (i_ref - i)
    return min(motor[6], max(-motor[6], v))


@njit(cache=True, inline="always")
def _step(k, t, X, cs, ref, truep, nomp, kp, kind, g, pulses, frame, n_sub, tau_max, motor,
          noise, row):
    """One sample of the closed loop: record row k, control, integrate to t_{k+1}.

    Returns (X_next, cs_next).  ``row`` receives the signals of result.SIGNAL_COLUMNS.
    """
    n = t.shape[0]
    x, y, phi, u, w, ir, il = X
    ideal = kind == KINEMATIC
    d0, d1 = _disturbance_reduced(t[k], pulses, frame, truep)
    c0, s0 = math.cos(phi), math.sin(phi)
    # measurements: pose and velocities (+ noise); velocity of the tracked point from them
    if noise.shape[0] > 0:
        mx, my, mphi = x + noise[k, 0], y + noise[k, 1], phi + noise[k, 2]
        mu_, mw = u + noise[k, 3], w + noise[k, 4]
        c, s = math.cos(mphi), math.sin(mphi)
    else:
        mx, my, mphi, mu_, mw = x, y, phi, u, w
        c, s = c0, s0
    dpos = truep[P_D]
    xdot = mu_ * c - dpos * mw * s
    ydot = mu_ * s + dpos * mw * c
    h = t[k + 1] - t[k] if k + 1 < n else t[k] - t[k - 1]
    tr, tl, cs, sig = _control(t[k] - t[0], k == 0, ref[k], mx, my, mphi, c, s, mu_, mw, xdot,
                               ydot, cs, kp, kind, g, nomp, tau_max, h)
    vr = 0.0
    vl = 0.0
    if ideal:
        # V = V_d over the period; report the torque the true plant would need for it
        u, w = sig[3], sig[4]
        mcd = truep[P_MCD]
        force = truep[P_MBAR] * sig[5] - mcd * w * w - d0
        torque = truep[P_IBAR] * sig[6] + mcd * u * w - d1
        tr, tl = _reduced_to_wheel(force, torque, truep)
    elif motor[0] != 0.0:
        vr = _motor_voltage(tr, ir, (mu_ + truep[P_B] * mw) / truep[P_R], motor)
        vl = _motor_voltage(tl, il, (mu_ - truep[P_B] * mw) / truep[P_R], motor)
        tr = motor[5] * motor[3] * ir    # torque actually on the wheels at t_k
        tl = motor[5] * motor[3] * il
    row[0] = x
    row[1] = y
    row[2] = phi
    row[3] = u
    row[4] = w
    for i in range(7):
        row[5 + i] = sig[i]          # e1 e2 e3 u_d w_d u_d' w_d'
    row[12] = tr
    row[13] = tl
    for i in range(5):
        row[14 + i] = sig[7 + i]     # s1 s2 eps1_u eps1_w dhat
    row[19] = d0
    row[20] = d1
    row[21] = sig[12]
    row[22] = sig[13]
    row[23] = ir
    row[24] = il
    row[25] = vr
    row[26] = vl
    if k + 1 == n:
        return (x, y, phi, u, w, ir, il), cs
    Xn = _rk4_hold((x, y, phi, u, w, ir, il), c0, s0, tr, tl, vr, vl, t[k], h, n_sub, truep,
                   pulses, frame, motor, ideal)
    return Xn, cs


@njit(cache=True, inline="always")
def _diverged(X, bound):
    for v in X:
        if not abs(v) <= bound:  # catches NaN too
            return True
    return False


@njit(cache=True)
def _closed_loop(x0, t, ref, truep, nomp, kp, kind, g, pulses, frame, n_sub, tau_max,
                 state_bound, motor, noise, out):
    """Run the loop over the grid t; fills ``out`` (n, len(SIGNAL_COLUMNS)).

    Returns (status, last_index): status 0 = ok, 1 = diverged (rows after last_index unfilled).
    """
    n = t.shape[0]
    X = (x0[0], x0[1], x0[2], x0[3], x0[4], x0[5], x0[6])
    cs = _init_cstate(kp)
    for k in range(n):
        X, cs = _step(k, t, X, cs, ref, truep, nomp, kp, kind, g, pulses, frame, n_sub,
                      tau_max, motor, noise, out[k])
        if k + 1 < n and _diverged(X, state_bound):
            return 1, k
    return 0, n - 1


@njit(cache=True)
def _rk4_plant_run(x0, tau, t, n_sub, truep, pulses, frame):
    """Open-loop run with torques tau (n-1, 2) held over each interval of t; returns (n, 5)."""
    n = t.shape[0]
    out = np.empty((n, 5))
    X = (x0[0], x0[1], x0[2], x0[3], x0[4], 0.0, 0.0)
    out[0] = x0
    for k in range(n - 1):
        X = _rk4_hold(X, math.cos(X[2]), math.sin(X[2]), tau[k, 0], tau[k, 1], 0.0, 0.0, t[k],
                      t[k + 1] - t[k], n_sub, truep, pulses, frame, NO_MOTOR_K, False)
        for i in range(5):
            out[k + 1, i] = X[i]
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

    controller: _LawParams = field(default_factory=NTSMParams)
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
    motor: MotorParams | None = None                                 # None: ideal torque source
    noise: NoiseParams | None = None                                 # None: exact measurements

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
    motor = NO_MOTOR if setup.motor is None else setup.motor.as_array()
    noise = np.zeros((0, 5)) if setup.noise is None else setup.noise.sample(t.size)
    status, last = _closed_loop(
        np.r_[x0, 0.0, 0.0], t, augment_reference(ref.data), setup.true_robot.as_array(),
        setup.robot.as_array(),
        setup.kinematic.as_array(), spec.code, setup.controller.as_array(),
        setup.disturbance.as_array(), setup.disturbance.frame_code, int(setup.substeps),
        tau_max, float(setup.state_bound), motor, noise, out,
    )
    n_ok = last + 1
    sat = (np.abs(out[:n_ok, COL["tau_r_cmd"]]) > tau_max) | (
        np.abs(out[:n_ok, COL["tau_l_cmd"]]) > tau_max)
    if setup.motor is not None:
        vmax = setup.motor.v_max
        sat |= (np.abs(out[:n_ok, COL["v_r"]]) >= vmax) | (np.abs(out[:n_ok, COL["v_l"]]) >= vmax)
    meta = {"saturated_fraction": float(np.mean(sat)), "period": setup.period,
            "substeps": setup.substeps, "torque_limit": setup.torque_limit,
            "true_d": setup.true_robot.d, "motor": setup.motor is not None,
            "noise": setup.noise is not None}
    return Result(
        t=t[:n_ok], data=out[:n_ok], ref=ref.data[:n_ok], controller=spec.name,
        label=setup.label or spec.name, status=STATUS[int(status)],
        t_stop=float(t[last]) if status else None, meta=meta,
    )

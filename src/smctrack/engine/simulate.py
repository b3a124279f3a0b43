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
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange

from ..control.controller import _control, _init_cstate
from ..control.kinematic import KinematicGains
from ..control.smc import CONTROLLERS, KINEMATIC, N_GAINS, LawParams, NTSMParams
from ..kernel.jit import piece
from ..kernel.layouts import (
    BATCH_ROW,
    KIN_GAINS,
    MOTOR,
    NOISE,
    REF_ROW,
    ROBOT,
    SIGNALS,
    STATE,
    ZERO_ACC,
    ZERO_EST_ACC,
    ZERO_MOTOR,
    ZERO_NOISE,
    Acc,
    BatchRow,
    ControlParams,
    EstAcc,
    Held,
    Hold,
    Measured,
    PlantParams,
    Pulses,
    Realism,
    RunArrays,
    RxStep,
    StageDist,
    State,
    Tick,
    pack_actuation,
    pack_kin_gains,
    pack_motor,
    pack_noise,
    pack_ref_row,
    pack_robot,
    pack_sensing,
    pack_state,
)
from ..kernel.shapes import check_array, float_vector
from ..kernel.tuples import strided_tuple
from ..kernel.vmath import vsincos
from ..model.actuation import NO_MOTOR, MotorParams, NoiseParams
from ..model.disturbance import Disturbance
from ..model.plant import PlantParams as PlantSpec
from ..model.realism import ActuationParams, SensingParams
from ..model.reference import Curve, ReferenceSamples, Sinusoid, reference_robot
from ..model.robot import (
    RobotParams,
    Uncertainty,
    _inverse_dynamics,
    _rhs,
    _rhs_cs,
    _rk4_update,
    _wheel_speeds,
    _wheel_to_reduced,
)
from .chain import (
    actuate,
    chain_actuated,
    chain_start,
    delay_command,
    delay_measurement,
    fix_row,
    held_before,
    rk4_chain_hold,
    sense,
)
from .profiling import phase
from .records import (
    _disturbance_reduced,
    _motor_voltage,
    _saturated,
    _saturated_fraction,
    _signals,
    _signals_est,
    realism_arrays,
    run_result,
)
from .result import SIGNAL_COLUMNS, Result

__all__ = ["Setup", "simulate", "time_grid", "rk4_plant"]


def time_grid(t0: float, final_time: float, period: float) -> np.ndarray:
    """The control grid t_k = t0 + k h [s], k = 0..N, with N = final_time / h (which must be an
    integer to 1e-9: otherwise ``ValueError``).

    Examples:
        >>> import smctrack as st
        >>> st.time_grid(0.0, 1.0, 0.25).tolist()
        [0.0, 0.25, 0.5, 0.75, 1.0]
    """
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


@piece
def _rk4_torque(X, held, hs, truep, dist):
    """One RK4 step of the mechanics of ``X`` (a ``State``) under the held reduced inputs
    ``held.fb``, ``held.tb`` (a :class:`~smctrack.kernel.layouts.Held`) plus the reduced
    disturbance ``dist`` (a :class:`~smctrack.kernel.layouts.StageDist`); returns the new
    (x, y, phi, u, w).

    Separate from :func:`_rk4_motor` because it is the default (torque-source) path: it carries
    only the five mechanical states through the stages, no motor currents or voltages."""
    x, y, phi, u, w = X.x, X.y, X.phi, X.u, X.w
    fb, tb = held.fb, held.tb
    da, db, dc = dist
    hh = 0.5 * hs
    sn, cn = vsincos(phi)
    a = _rhs_cs(cn, sn, u, w, fb + da[0], tb + da[1], truep)
    sn, cn = vsincos(phi + hh * a[2])
    b = _rhs_cs(cn, sn, u + hh * a[3], w + hh * a[4], fb + db[0], tb + db[1], truep)
    sn, cn = vsincos(phi + hh * b[2])
    c = _rhs_cs(cn, sn, u + hh * b[3], w + hh * b[4], fb + db[0], tb + db[1], truep)
    sn, cn = vsincos(phi + hs * c[2])
    e = _rhs_cs(cn, sn, u + hs * c[3], w + hs * c[4], fb + dc[0], tb + dc[1], truep)
    return _rk4_update(x, y, phi, u, w, a, b, c, e, hs)


@piece
def _motor_rhs(phi, u, w, ir, il, vr, vl, d, truep, motor):
    """Derivative of (x, y, phi, u, w, i_r, i_l) with voltage-driven motors (actuation.py);
    ``motor`` a ``Motor``."""
    ra, la, kt, kb, gear = motor.ra, motor.la, motor.kt, motor.kb, motor.gear
    om_r, om_l = _wheel_speeds(u, w, truep)
    fb, tb = _wheel_to_reduced(gear * kt * ir, gear * kt * il, truep)
    a0, a1, a2, a3, a4 = _rhs(phi, u, w, fb + d[0], tb + d[1], truep)
    return (
        a0,
        a1,
        a2,
        a3,
        a4,
        (vr - ra * ir - kb * gear * om_r) / la,
        (vl - ra * il - kb * gear * om_l) / la,
    )


@piece
def _rk4_motor(X, held, hs, plant, dist):
    """One RK4 step of mechanics + motor currents under the held voltages ``held.v_r``,
    ``held.v_l`` (arguments as :func:`_substep`).

    Separate from :func:`_rk4_torque` because with a motor the currents are states of the ODE
    (the wheel torque N Kt i changes within the step) and the held inputs are voltages."""
    x, y, phi, u, w, ir, il = X
    vr, vl, truep, motor = held.v_r, held.v_l, plant.robot, plant.motor
    da, db, dc = dist
    hh = 0.5 * hs
    a = _motor_rhs(phi, u, w, ir, il, vr, vl, da, truep, motor)
    b = _motor_rhs(
        phi + hh * a[2],
        u + hh * a[3],
        w + hh * a[4],
        ir + hh * a[5],
        il + hh * a[6],
        vr,
        vl,
        db,
        truep,
        motor,
    )
    c = _motor_rhs(
        phi + hh * b[2],
        u + hh * b[3],
        w + hh * b[4],
        ir + hh * b[5],
        il + hh * b[6],
        vr,
        vl,
        db,
        truep,
        motor,
    )
    e = _motor_rhs(
        phi + hs * c[2],
        u + hs * c[3],
        w + hs * c[4],
        ir + hs * c[5],
        il + hs * c[6],
        vr,
        vl,
        dc,
        truep,
        motor,
    )
    k = hs / 6.0
    return State(
        x + k * (a[0] + 2.0 * b[0] + 2.0 * c[0] + e[0]),
        y + k * (a[1] + 2.0 * b[1] + 2.0 * c[1] + e[1]),
        phi + k * (a[2] + 2.0 * b[2] + 2.0 * c[2] + e[2]),
        u + k * (a[3] + 2.0 * b[3] + 2.0 * c[3] + e[3]),
        w + k * (a[4] + 2.0 * b[4] + 2.0 * c[4] + e[4]),
        ir + k * (a[5] + 2.0 * b[5] + 2.0 * c[5] + e[5]),
        il + k * (a[6] + 2.0 * b[6] + 2.0 * c[6] + e[6]),
    )


@piece
def _substep(X, held, hs, plant, dist, motor_on, ideal):
    """One RK4 substep of length hs of the held plant, X a ``State`` (x, y, phi, u, w, i_r, i_l).

    ``held``: the held inputs (a :class:`~smctrack.kernel.layouts.Held`): without a motor the
    reduced inputs (fb, tb) act; with one (``motor_on``) the voltages (v_r, v_l) are held and
    the currents integrated; ``ideal`` (kinematic-only baseline) holds V.  ``plant``:
    :class:`~smctrack.kernel.layouts.PlantParams`; ``dist``: the reduced disturbance at the
    stage times (a :class:`~smctrack.kernel.layouts.StageDist`).
    Each case is its own straight-line RK4 so that the compiler sees no per-stage branches.
    The ``ideal`` one is written here, apart from the other two, because with V held u and w
    are constant and phi is exact: its stages integrate the position only (k2 = k3, three
    evaluations) and the plant's dynamics play no part.
    """
    x, y, phi, u, w, ir, il = X
    truep = plant.robot
    if ideal:  # V held: exact heading, RK4 of the position (see above)
        k1x, k1y, _, _, _ = _rhs(phi, u, w, 0.0, 0.0, truep)
        k2x, k2y, _, _, _ = _rhs(phi + 0.5 * hs * w, u, w, 0.0, 0.0, truep)
        k4x, k4y, _, _, _ = _rhs(phi + hs * w, u, w, 0.0, 0.0, truep)
        return State(
            x + hs / 6.0 * (k1x + 4.0 * k2x + k4x),
            y + hs / 6.0 * (k1y + 4.0 * k2y + k4y),
            phi + hs * w,
            u,
            w,
            ir,
            il,
        )
    if motor_on:
        return _rk4_motor(X, held, hs, plant, dist)
    x, y, phi, u, w = _rk4_torque(X, held, hs, truep, dist)
    return State(x, y, phi, u, w, ir, il)


@piece
def _rk4_hold(X, hold, t, h, n_sub, plant, pulses, frame, ideal):
    """Integrate the plant over [t, t + h] with the inputs ``hold`` (a ``Hold``: wheel torques,
    motor voltages) held (ZOH), ``n_sub`` RK4 substeps."""
    truep = plant.robot
    hs = h / n_sub
    fb, tb = _wheel_to_reduced(hold.tau_r, hold.tau_l, truep)
    held = Held(fb, tb, hold.v_r, hold.v_l)
    motor_on = plant.motor.on != 0.0
    for j in range(n_sub):
        ts = t + j * hs
        dist = StageDist(
            _disturbance_reduced(ts, pulses, frame, truep),
            _disturbance_reduced(ts + 0.5 * hs, pulses, frame, truep),
            _disturbance_reduced(ts + hs, pulses, frame, truep),
        )
        X = _substep(X, held, hs, plant, dist, motor_on, ideal)
    return X


@piece
def _sample(tick, X, cs, ref, nz, dist, ctrl, plant, kind, motor_on):
    """The controller's part of one sample: measure, control, actuate.

    ``tick``: a :class:`~smctrack.kernel.layouts.Tick`; ``X``: the plant's ``State``; ``cs``
    the controller's ``CState``; ``ref`` (a ``RefRow``) and ``nz`` (a ``Noise``) this sample's
    rows; ``dist``: the reduced disturbance (force, torque) at the sample time; ``ctrl``:
    :class:`~smctrack.kernel.layouts.ControlParams`; ``plant``:
    :class:`~smctrack.kernel.layouts.PlantParams`; ``kind`` the law's code, ``motor_on``
    whether ``plant.motor`` is on.  Returns (X, cs_next, rec, hold): X is the state the plant
    holds from here (the kinematic-only baseline imposes V = V_d), ``rec`` the ``Signals`` at
    this sample (a row of result.SIGNAL_COLUMNS), ``hold`` the held inputs (a ``Hold``).
    """
    x, y, phi, u, w, ir, il = X
    truep, motor = plant.robot, plant.motor
    d0, d1 = dist
    # measurements: pose and velocities (+ noise); velocity of the tracked point from them
    mx, my, mphi = x + nz.x, y + nz.y, phi + nz.phi
    mu_, mw = u + nz.u, w + nz.w
    s, c = vsincos(mphi)
    dpos = truep.d
    xdot = mu_ * c - dpos * mw * s
    ydot = mu_ * s + dpos * mw * c
    m = Measured(mx, my, mphi, c, s, mu_, mw, xdot, ydot)
    tr, tl, cs, sig = _control(tick.t_rel, tick.h, tick.first, ref, m, cs, ctrl, kind)
    vr = 0.0
    vl = 0.0
    if kind == KINEMATIC:
        # V = V_d over the period; report the torque the true plant would need for it
        u, w = sig.u_d, sig.w_d
        tr, tl = _inverse_dynamics(sig.u_d_dot, sig.w_d_dot, u, w, d0, d1, truep)
    elif motor_on:
        om_r, om_l = _wheel_speeds(mu_, mw, truep)  # measured
        vr = _motor_voltage(tr, ir, om_r, motor)
        vl = _motor_voltage(tl, il, om_l, motor)
        tr = motor.gear * motor.kt * ir  # torque actually on the wheels at t_k
        tl = motor.gear * motor.kt * il
    state, hold = State(x, y, phi, u, w, ir, il), Hold(tr, tl, vr, vl)
    return state, cs, _signals(state, sig, hold, d0, d1, 0.0, 0.0), hold  # no slip: reduced


@piece
def _step(tick, X, cs, ref, nz, ctrl, plant, kind, pulses, n_sub):
    """One sample of the closed loop: control at t_k, then (unless ``tick.last``) integrate to
    t_{k+1} (arguments as :func:`_sample`; the disturbance ``pulses``, a
    :class:`~smctrack.kernel.layouts.Pulses`; ``n_sub`` RK4 substeps).  The parameter sets are
    tuples (passed by value: no reference counting in the hot loop; a run's whole
    ``RunArrays`` would cost one per array).  Returns (X_next, cs_next, rec) with ``rec`` the
    ``Signals`` at t_k.
    """
    table, frame = pulses.table, pulses.frame
    dist = _disturbance_reduced(tick.t, table, frame, plant.robot)
    X, cs, rec, hold = _sample(tick, X, cs, ref, nz, dist, ctrl, plant, kind, plant.motor.on != 0.0)
    if tick.last:
        return X, cs, rec
    Xn = _rk4_hold(X, hold, tick.t, tick.h, n_sub, plant, table, frame, kind == KINEMATIC)
    return Xn, cs, rec


@piece
def _sample_rx(tick, X, cs, ref, dist, ctrl, plant, kind, motor_on, sx):
    """:func:`_sample` with the realism pack (:mod:`smctrack.model.realism`'s order): sense
    (:func:`~smctrack.engine.chain.sense`), add ``[noise]``, delay the measurement, control,
    delay and shape the command.  ``sx``: the sample's :class:`~smctrack.kernel.layouts.RxStep`
    (its index, the ``Chain``, the noise and fix rows, the parameters, the ring buffers); other
    arguments as :func:`_sample`.  Returns (X, cs_next, chain, rec, before, after): ``before`` /
    ``after`` the actuator values (tau_r, tau_l, v_r, v_l) held over [t_k, t_k + f h) and
    from there on.  ``rec``'s tau_r, tau_l: the value that arrives at this sample (with a
    bandwidth: the lagged torque at t_k; with a motor: N Kt i), its estimates those of
    ``sense`` (before ``[noise]`` and the delays)."""
    k, ch, nz, fix, rp, rx = sx
    sen, act = rp
    x, y, phi, u, w, ir, il = X
    truep, motor = plant.robot, plant.motor
    d0, d1 = dist
    ch, est = sense(ch, X, tick.h, tick.t_rel, tick.first, fix, sen, truep, ctrl.nominal)
    meas = (est[0] + nz.x, est[1] + nz.y, est[2] + nz.phi, est[3] + nz.u, est[4] + nz.w)
    mx, my, mphi, mu_, mw = delay_measurement(rx.meas, k, int(sen.measurement_delay), meas)
    s, c = vsincos(mphi)
    dpos = truep.d
    xdot = mu_ * c - dpos * mw * s
    ydot = mu_ * s + dpos * mw * c
    m = Measured(mx, my, mphi, c, s, mu_, mw, xdot, ydot)
    tr, tl, cs, sig = _control(tick.t_rel, tick.h, tick.first, ref, m, cs, ctrl, kind)
    before = held_before(ch)
    vr = 0.0
    vl = 0.0
    if kind == KINEMATIC:
        # V = V_d over the period (no actuator acts): the torque the true plant would need
        u, w = sig.u_d, sig.w_d
        tr, tl = _inverse_dynamics(sig.u_d_dot, sig.w_d_dot, u, w, d0, d1, truep)
        after = (tr, tl, 0.0, 0.0)
    else:
        c_r, c_l = delay_command(rx.cmd, k, int(act.delay), tr, tl)
        sl_r, sl_l, a_r, a_l = actuate(ch, c_r, c_l, tick.h, act)
        tr, tl = a_r, a_l
        if motor_on:
            om_r, om_l = _wheel_speeds(mu_, mw, truep)  # measured
            vr = _motor_voltage(a_r, ir, om_r, motor)
            vl = _motor_voltage(a_l, il, om_l, motor)
            tr = motor.gear * motor.kt * ir  # torque actually on the wheels at t_k
            tl = motor.gear * motor.kt * il
        elif act.lag_time > 0.0:
            tr, tl = ir, il  # the lagged wheel torque at t_k (the lag's state)
        after = (a_r, a_l, vr, vl)
        ch = chain_actuated(ch, sl_r, sl_l, a_r, a_l, vr, vl)
    state, hold = State(x, y, phi, u, w, ir, il), Hold(tr, tl, vr, vl)
    rec = _signals_est(state, sig, hold, d0, d1, 0.0, 0.0, est)
    return state, cs, ch, rec, before, after


@piece
def _step_rx(tick, X, cs, ref, ctrl, plant, kind, pulses, n_sub, sx):
    """:func:`_step` with the realism pack (arguments as :func:`_sample_rx`): the plant over
    [t_k, t_{k+1}] by :func:`~smctrack.engine.chain.rk4_chain_hold` (the kinematic-only
    baseline as without the pack).  Returns (X_next, cs_next, chain, rec)."""
    table, frame = pulses.table, pulses.frame
    truep = plant.robot
    motor_on = plant.motor.on != 0.0
    dist = _disturbance_reduced(tick.t, table, frame, truep)
    X, cs, ch, rec, before, after = _sample_rx(
        tick, X, cs, ref, dist, ctrl, plant, kind, motor_on, sx
    )
    if tick.last:
        return X, cs, ch, rec
    if kind == KINEMATIC:
        hold = Hold(after[0], after[1], 0.0, 0.0)
        Xn = _rk4_hold(X, hold, tick.t, tick.h, n_sub, plant, table, frame, True)
    else:
        _, act = sx.rp
        Xn = rk4_chain_hold(
            X, before, after, tick.t, tick.h, n_sub, plant, table, frame, act, motor_on
        )
    return Xn, cs, ch, rec


@piece
def _noise_row(a, k):
    if a.shape[0] > 0:
        return pack_noise(a[k])
    return ZERO_NOISE


@piece
def _period(t, k):
    n = t.shape[0]
    return t[k + 1] - t[k] if k + 1 < n else t[k] - t[k - 1]


@piece
def _diverged(X, bound):
    """True when a state component is non-finite or beyond ``bound`` (branch-free)."""
    ok = True
    for v in X:
        ok = ok & (abs(v) <= bound)  # NaN compares false
    return not ok


@piece
def _tick(t, k):
    """The :class:`~smctrack.kernel.layouts.Tick` of sample k of the grid t."""
    n = t.shape[0]
    return Tick(t[k], _period(t, k), t[k] - t[0], k == 0, k + 1 == n)


@piece
def _params(a, tau_max):
    """(ControlParams, PlantParams) of a run's arrays ``a`` (a ``RunArrays``)."""
    gains: tuple = strided_tuple(a.g, 0, 1, N_GAINS)  # type: ignore[call-arg]  # an @intrinsic
    ctrl = ControlParams(pack_kin_gains(a.kin), gains, pack_robot(a.nomp), tau_max)
    return ctrl, PlantParams(pack_robot(a.truep), pack_motor(a.motor))


@njit(cache=True, error_model="numpy")
def _closed_loop(a, kind, frame, n_sub, tau_max, state_bound, out):
    """Run the loop of one run's arrays ``a`` (a :class:`~smctrack.kernel.layouts.RunArrays`)
    over its grid ``a.t`` with law ``kind``, disturbance ``frame``, ``n_sub`` RK4 substeps, the
    torque limit ``tau_max``; fills ``out`` (n, len(SIGNAL_COLUMNS)).

    Returns (status, last_index): status 0 = ok, 1 = diverged (rows after last_index unfilled).
    """
    t = a.t
    n = t.shape[0]
    X = pack_state(a.x0)
    ctrl, plant = _params(a, tau_max)
    pulses = Pulses(a.pulses, frame)
    cs = _init_cstate(ctrl.kin)
    for k in range(n):
        X, cs, rec = _step(
            _tick(t, k),
            X,
            cs,
            pack_ref_row(a.ref[k]),
            _noise_row(a.noise, k),
            ctrl,
            plant,
            kind,
            pulses,
            n_sub,
        )
        for i in range(len(rec)):
            out[k, i] = rec[i]
        if k + 1 < n and _diverged(X, state_bound):
            return 1, k
    return 0, n - 1


@njit(cache=True, error_model="numpy")
def _closed_loop_rx(a, rx, kind, frame, n_sub, tau_max, state_bound, out):
    """:func:`_closed_loop` with the realism pack: ``rx`` the run's
    :class:`~smctrack.kernel.layouts.Realism` (a separate kernel, so that the loop without
    the pack stays exactly :func:`_closed_loop`)."""
    t = a.t
    n = t.shape[0]
    X = pack_state(a.x0)
    ctrl, plant = _params(a, tau_max)
    pulses = Pulses(a.pulses, frame)
    cs = _init_cstate(ctrl.kin)
    rp = (pack_sensing(rx.sensing), pack_actuation(rx.actuation))
    ch = chain_start(X)
    for k in range(n):
        X, cs, ch, rec = _step_rx(
            _tick(t, k),
            X,
            cs,
            pack_ref_row(a.ref[k]),
            ctrl,
            plant,
            kind,
            pulses,
            n_sub,
            RxStep(k, ch, _noise_row(a.noise, k), fix_row(rx.fixes, k), rp, rx),
        )
        for i in range(len(rec)):
            out[k, i] = rec[i]
        if k + 1 < n and _diverged(X, state_bound):
            return 1, k
    return 0, n - 1


#: columns of the batch kernels' metric output (first the metrics of metrics.METRIC_KEYS)
BATCH_COLUMNS = BATCH_ROW.fields
#: columns of a run's signals (result.SIGNAL_COLUMNS)
N_SIGNALS = SIGNALS.size


@piece
def _accumulate(acc, rec, wt, hk, k, held, tau_max, motor_on, vmax):
    """Add sample k to the metrics of :mod:`smctrack.engine.metrics` (same definitions:
    trapezoidal IAE and RMS with weight ``wt``, exact ISV of the torques held over
    [t_k, t_k + hk) when ``held``).
    """
    iae_u, iae_w, isv_r, isv_l, peak, pe2, tv, sat, last_r, last_l, pe_sq = acc
    iae_u += wt * abs(rec.u_d - rec.u)
    iae_w += wt * abs(rec.w_d - rec.w)
    pe_sq = rec.e1 * rec.e1 + rec.e2 * rec.e2  # the square root only at the end
    pe2 += wt * pe_sq
    tr, tl = rec.tau_r, rec.tau_l
    if _saturated(rec, tau_max, motor_on, vmax):
        sat += 1.0
    if held:  # held samples: [t_k, t_k+1)
        isv_r += hk * tr * tr
        isv_l += hk * tl * tl
        peak = max(peak, max(abs(tr), abs(tl)))
        if k > 0:
            tv += abs(tr - last_r) + abs(tl - last_l)
        last_r = tr
        last_l = tl
    return Acc(iae_u, iae_w, isv_r, isv_l, peak, pe2, tv, sat, last_r, last_l, pe_sq)


@piece
def _finish(acc, dur, diverged, t_stop, n_done, res):
    """Write the metrics (a ``BatchRow``) of accumulators ``acc`` (an ``Acc``) into ``res``
    (the realism pack's metrics 0: :func:`_finish_est`)."""
    _finish_est(acc, ZERO_EST_ACC, dur, diverged, t_stop, n_done, res)


@piece
def _finish_est(acc, est, dur, diverged, t_stop, n_done, res):
    """:func:`_finish` with the realism pack's accumulators ``est`` (an ``EstAcc``)."""
    row = BatchRow(
        iae_u=acc.iae_u,
        iae_w=acc.iae_w,
        isv_r=acc.isv_r,
        isv_l=acc.isv_l,
        peak_abs_torque=acc.peak,
        final_position_error=math.sqrt(acc.pe_sq),
        rms_position_error=math.sqrt(acc.pe2 / dur),
        chattering=0.5 * acc.tv / dur,
        status=1.0 if diverged else 0.0,
        t_stop=t_stop,
        saturated_fraction=acc.sat / n_done,
        speed_estimate_rms=math.sqrt(est.eu2 / dur),
        turn_estimate_rms=math.sqrt(est.ew2 / dur),
        odometry_drift=est.drift,
    )
    for j in range(len(row)):
        res[j] = row[j]


@piece
def _accumulate_est(est, rec, wt):
    """Add sample ``rec`` (a ``Signals``) with trapezoid weight ``wt`` to the realism pack's
    accumulators ``est`` (an ``EstAcc``): (u_hat - u)^2, (w_hat - w)^2, and the odometry
    drift |(x_hat, y_hat) - (x, y)| of the sample (the last one is kept)."""
    du = rec.u_hat - rec.u
    dw = rec.w_hat - rec.w
    drift = math.hypot(rec.x_hat - rec.x, rec.y_hat - rec.y)
    return EstAcc(est.eu2 + wt * du * du, est.ew2 + wt * dw * dw, drift)


@piece
def _weights(t, k):
    """(trapezoid weight of sample k, length of the held interval after it)."""
    n = t.shape[0]
    hw_prev = 0.5 * (t[k] - t[k - 1]) if k > 0 else 0.0
    hw_next = 0.5 * (t[k + 1] - t[k]) if k + 1 < n else 0.0
    return hw_prev + hw_next, (t[k + 1] - t[k] if k + 1 < n else 0.0)


# not inlined: parfors' array analysis must not see the tuple-heavy body
@njit(cache=True, error_model="numpy")
def _run_metrics(a, kind, frame, n_sub, tau_max, state_bound, res):
    """One run of the loop (arguments as :func:`_closed_loop`) that accumulates the metrics on
    the fly into ``res`` (a ``BatchRow``)."""
    t = a.t
    n = t.shape[0]
    X = pack_state(a.x0)
    ctrl, plant = _params(a, tau_max)
    pulses = Pulses(a.pulses, frame)
    cs = _init_cstate(ctrl.kin)
    motor_on = plant.motor.on != 0.0
    vmax = plant.motor.v_max
    acc = ZERO_ACC
    diverged = False
    kstop = n - 1
    for k in range(n):
        X, cs, rec = _step(
            _tick(t, k),
            X,
            cs,
            pack_ref_row(a.ref[k]),
            _noise_row(a.noise, k),
            ctrl,
            plant,
            kind,
            pulses,
            n_sub,
        )
        wt, hk = _weights(t, k)
        acc = _accumulate(acc, rec, wt, hk, k, k + 1 < n, tau_max, motor_on, vmax)
        if k + 1 < n and _diverged(X, state_bound):
            diverged = True
            kstop = k
            break
    _finish(acc, t[n - 1] - t[0], diverged, t[kstop], kstop + 1, res)


@njit(cache=True, error_model="numpy")
def _run_metrics_rx(a, rx, kind, frame, n_sub, tau_max, state_bound, res):
    """:func:`_run_metrics` with the realism pack (``rx`` as :func:`_closed_loop_rx`), with
    its metrics (:func:`_accumulate_est`)."""
    t = a.t
    n = t.shape[0]
    X = pack_state(a.x0)
    ctrl, plant = _params(a, tau_max)
    pulses = Pulses(a.pulses, frame)
    cs = _init_cstate(ctrl.kin)
    motor_on = plant.motor.on != 0.0
    vmax = plant.motor.v_max
    rp = (pack_sensing(rx.sensing), pack_actuation(rx.actuation))
    ch = chain_start(X)
    acc = ZERO_ACC
    est = ZERO_EST_ACC
    diverged = False
    kstop = n - 1
    for k in range(n):
        X, cs, ch, rec = _step_rx(
            _tick(t, k),
            X,
            cs,
            pack_ref_row(a.ref[k]),
            ctrl,
            plant,
            kind,
            pulses,
            n_sub,
            RxStep(k, ch, _noise_row(a.noise, k), fix_row(rx.fixes, k), rp, rx),
        )
        wt, hk = _weights(t, k)
        acc = _accumulate(acc, rec, wt, hk, k, k + 1 < n, tau_max, motor_on, vmax)
        est = _accumulate_est(est, rec, wt)
        if k + 1 < n and _diverged(X, state_bound):
            diverged = True
            kstop = k
            break
    _finish_est(acc, est, t[n - 1] - t[0], diverged, t[kstop], kstop + 1, res)


@njit(cache=True, error_model="numpy", parallel=True)
def _batch(b, kind, frame, n_sub, state_bound, out):
    """Many runs of one controller kind (``b``: a :class:`~smctrack.kernel.layouts.BatchArrays`),
    one run per thread at a time (the baseline of the structure-of-arrays kernel in
    :mod:`smctrack.engine.soa`, which takes the same arrays).
    """
    x0, t, ref, truep, nomp, kin, g, pulses, motor, noise, tau_max = b
    R = x0.shape[0]
    ref_of = np.arange(R) if ref.shape[0] > 1 else np.zeros(R, dtype=np.int64)
    noise_of = np.arange(R) if noise.shape[0] > 1 else np.zeros(R, dtype=np.int64)
    for r in prange(R):
        run = RunArrays(
            x0[r],
            t,
            ref[ref_of[r]],
            truep[r],
            nomp[r],
            kin[r],
            g[r],
            pulses[r],
            motor[r],
            noise[noise_of[r]],
        )
        _run_metrics(run, kind, frame, n_sub, tau_max[r], state_bound, out[r])


@njit(cache=True, error_model="numpy", parallel=True)
def _batch_rx(b, brx, kind, frame, n_sub, state_bound, out):
    """:func:`_batch` with the realism pack: ``brx`` a
    :class:`~smctrack.kernel.layouts.BatchRealism` (each run's ring buffers sized by the
    batch's largest delays)."""
    x0, t, ref, truep, nomp, kin, g, pulses, motor, noise, tau_max = b
    R = x0.shape[0]
    ref_of = np.arange(R) if ref.shape[0] > 1 else np.zeros(R, dtype=np.int64)
    noise_of = np.arange(R) if noise.shape[0] > 1 else np.zeros(R, dtype=np.int64)
    fixes = brx.fixes
    fix_of = np.arange(R) if fixes.shape[0] > 1 else np.zeros(R, dtype=np.int64)
    for r in prange(R):
        run = RunArrays(
            x0[r],
            t,
            ref[ref_of[r]],
            truep[r],
            nomp[r],
            kin[r],
            g[r],
            pulses[r],
            motor[r],
            noise[noise_of[r]],
        )
        rx = Realism(
            brx.sensing[r],
            brx.actuation[r],
            fixes[fix_of[r]],
            np.zeros((brx.meas_rows, 5)),
            np.zeros((brx.cmd_rows, 2)),
        )
        _run_metrics_rx(run, rx, kind, frame, n_sub, tau_max[r], state_bound, out[r])


@njit(cache=True, error_model="numpy")
def _rk4_plant_run(x0, tau, t, n_sub, truep, pulses, frame):
    """Open-loop run with torques tau (n-1, 2) held over each interval of t; returns (n, 5)."""
    n = t.shape[0]
    out = np.empty((n, 5))
    X = State(x0[0], x0[1], x0[2], x0[3], x0[4], 0.0, 0.0)
    out[0] = x0
    plant = PlantParams(pack_robot(truep), ZERO_MOTOR)
    for k in range(n - 1):
        hold = Hold(tau[k, 0], tau[k, 1], 0.0, 0.0)
        X = _rk4_hold(X, hold, t[k], t[k + 1] - t[k], n_sub, plant, pulses, frame, False)
        for i in range(5):
            out[k + 1, i] = X[i]
    return out


def rk4_plant(
    state0,
    torques,
    t,
    params: RobotParams,
    substeps: int = 1,
    disturbance: Disturbance | None = None,
) -> np.ndarray:
    """Integrate the plant open loop with zero-order-hold wheel torques.

    ``state0`` = (x [m], y [m], phi [rad], u [m/s], w [rad/s]); ``torques`` (len(t) - 1, 2)
    [N m] (tau_r, tau_l held over each interval of ``t`` [s]); ``substeps`` RK4 steps per
    interval; an optional ``disturbance``.  Returns the states at ``t``, (len(t), 5).

    Examples:
        >>> import numpy as np, smctrack as st
        >>> t = np.linspace(0.0, 1.0, 11)
        >>> st.rk4_plant([0, 0, 0, 0, 0], np.ones((10, 2)), t, st.RobotParams()).shape
        (11, 5)
    """
    dist = disturbance or Disturbance()
    t = np.ascontiguousarray(t, dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"t: expected at least 2 sample times, shape (n,), got shape {t.shape}")
    x0 = float_vector("state0", state0, 5)
    tau = np.ascontiguousarray(torques, dtype=float)
    check_array("torques", tau, (t.size - 1, 2))
    truep, pulses = params.as_array(), dist.as_array()
    check_array("params", truep, (ROBOT.size,))
    check_array("disturbance", pulses, ("p", 4))
    return _rk4_plant_run(x0, tau, t, int(substeps), truep, pulses, dist.frame_code)


@dataclass(frozen=True)
class Setup:
    """Everything one closed-loop run needs (what a scenario builds for each controller).

    ``controller`` (any of :data:`CONTROLLERS`' parameter classes), nominal ``robot`` (the
    controller's model) and ``uncertainty`` (true plant = robot x factors), ``reference``
    (a path or precomputed samples), ``kinematic`` gains, ``disturbance``, ``initial`` state
    (x [m], y [m], phi [rad], u [m/s], w [rad/s]), control ``period`` h [s], ``final_time``
    [s] (a whole number of periods), RK4 ``substeps`` per period, ``torque_limit`` [N m]
    (None: unlimited), start time ``t0`` [s], ``state_bound`` (beyond it the run stops as
    diverged), optional ``motor`` and ``noise``, the ``plant`` (the reduced model or
    MuJoCo: :mod:`smctrack.engine.simulate_mujoco`), the realism pack's optional ``sensing``
    and ``actuation`` (:mod:`smctrack.model.realism`).  Frozen: derive variants with
    ``dataclasses.replace``; an invalid ``substeps``, ``torque_limit`` or ``initial`` raises
    ``ValueError`` when the Setup is made.

    Examples:
        >>> import smctrack as st
        >>> s = st.Setup(controller=st.TNTSMParams(), final_time=1.0, torque_limit=30.0)
        >>> st.simulate(s).n
        1001
    """

    controller: LawParams = field(default_factory=NTSMParams)
    label: str | None = None
    robot: RobotParams = field(default_factory=RobotParams)  # nominal (controller's)
    uncertainty: Uncertainty = field(default_factory=Uncertainty)  # true = robot * factors
    reference: Curve | ReferenceSamples = field(default_factory=Sinusoid)
    kinematic: KinematicGains = field(default_factory=KinematicGains)
    disturbance: Disturbance = field(default_factory=Disturbance)
    initial: Sequence[float] = (0.0, 0.0, math.pi / 3, 0.0, 0.0)  # x, y, phi, u, w
    period: float = 1e-3
    final_time: float = 30.0
    substeps: int = 1
    torque_limit: float | None = None
    t0: float = 0.0
    state_bound: float = 1e4
    motor: MotorParams | None = None  # None: ideal torque source
    noise: NoiseParams | None = None  # None: exact measurements
    plant: PlantSpec = field(default_factory=PlantSpec)  # kind "reduced" or "mujoco"
    sensing: SensingParams | None = None  # None: the true state (model/realism.py)
    actuation: ActuationParams | None = None  # None: the command acts at once, no friction

    def __post_init__(self):
        """Check the fields that no parameter class checks (``ValueError`` naming the field), so
        that every Setup that exists can run, in :func:`simulate` and in a batch alike."""
        if self.substeps < 1:
            raise ValueError(f"substeps: must be >= 1, got {self.substeps}")
        if self.torque_limit is not None and not self.torque_limit > 0:
            raise ValueError(f"torque_limit: must be > 0, got {self.torque_limit}")
        x0 = np.asarray(self.initial, dtype=float)
        if x0.shape != (5,) or not np.all(np.isfinite(x0)):
            raise ValueError("initial: expected 5 finite numbers (x, y, phi, u, w)")
        if self.sensing is not None:
            self.sensing.check_period(self.period)
        if (
            self.actuation is not None
            and self.actuation.bandwidth is not None
            and self.motor is not None
        ):
            raise ValueError(
                "actuation.bandwidth: not with a motor model (the current loop sets the "
                "torque's bandwidth); remove one of them"
            )

    @property
    def realism(self) -> bool:
        """Whether the realism pack is on (a ``sensing`` or ``actuation`` with a field set)."""
        return bool(
            (self.sensing is not None and self.sensing.on)
            or (self.actuation is not None and self.actuation.on)
        )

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


#: the layout of each array argument of _closed_loop (n: samples, p: disturbance pulses)
LOOP_LAYOUT: dict[str, tuple[int | str, ...]] = {
    "x0": (STATE.size,),
    "t": ("n",),
    "ref": ("n", REF_ROW.size),
    "truep": (ROBOT.size,),
    "nomp": (ROBOT.size,),
    "kin": (KIN_GAINS.size,),
    "g": (N_GAINS,),
    "pulses": ("p", 4),
    "motor": (MOTOR.size,),
    "out": ("n", SIGNALS.size),
}


def check_loop_arrays(a: dict, n_gains: int = N_GAINS) -> None:
    """Check the arrays of one :func:`_closed_loop` call (``a``: argument name -> array)
    against :data:`LOOP_LAYOUT` (with a gain vector of ``n_gains``: a registered law's may
    differ); ``noise`` is (n, 5) or (0, 5) (``NOISE``).  ``ValueError`` naming the first
    argument that does not match."""
    dims: dict[str, int] = {}
    for name, shape in {**LOOP_LAYOUT, "g": (n_gains,)}.items():
        check_array(name, a[name], shape, dims)
    m = check_array("noise", a["noise"], ("m", NOISE.size))["m"]
    if m not in (0, dims["n"]):
        raise ValueError(
            f"noise: expected shape (0, 5) or ({dims['n']}, 5), got shape {a['noise'].shape}"
        )


_PLAIN: dict = {}


def plain_kernel(channel_law=None, base=None):
    """The closed-loop kernel ``base`` (default :func:`_closed_loop`; or
    :func:`_closed_loop_rx`) as plain Python (see :mod:`smctrack.kernel.purepy`), optionally
    with a user-supplied per-channel law ``channel_law(kind, g, t, h, eps1, eps2, s0, z) -> (s,
    accel, z_next)`` in place of the built-in ones (accel enters taubar = Mbar0 (V_d' + accel)
    + Cbar0 V).
    """
    base = _closed_loop if base is None else base
    key = (id(channel_law), base.py_func.__qualname__)
    if key not in _PLAIN:
        from ..kernel.purepy import pure_python

        over = {"_channel_law": channel_law} if channel_law is not None else {}
        _PLAIN[key] = (channel_law, pure_python(base, over))
    return _PLAIN[key][1]


def _loop_kernel(backend: str, channel_law, spec, base=None):
    """The closed-loop kernel :func:`simulate` runs for the law ``spec``: ``base`` (default
    :func:`_closed_loop`) compiled, or the plain Python path (for ``backend="python"`` and for
    a ``channel_law``, with a warning unless asked for); a law registered at run time gets the
    kernel relinked to its channel function."""
    base = _closed_loop if base is None else base
    if backend not in ("compiled", "python"):
        raise ValueError(f"backend: must be 'compiled' or 'python', got {backend!r}")
    if channel_law is not None and backend == "compiled":
        warnings.warn(
            "simulate: channel_law runs on the plain Python path (backend='python'), "
            "not the compiled kernel; pass backend='python' to say so",
            UserWarning,
            stacklevel=3,  # the caller of simulate
        )
    if not spec.builtin:
        if channel_law is not None:
            raise ValueError(f"channel_law: {spec.name!r} is a registered law with its own channel")
        return spec.kernel(base, backend == "compiled")
    if backend == "compiled" and channel_law is None:
        return base
    return plain_kernel(channel_law, base)


def simulate(
    setup: Setup,
    reference: ReferenceSamples | None = None,
    backend: str = "compiled",
    channel_law=None,
) -> Result:
    """Run one closed loop.  ``reference`` may pass precomputed samples on the setup's grid.

    ``backend``: ``"compiled"`` (numba kernel) or ``"python"`` (the same source, uncompiled).
    ``channel_law``: a Python per-channel law replacing the built-in one (see
    :func:`plain_kernel`).  It runs on the plain Python path only, a few hundred times slower
    than the kernel: pass ``backend="python"`` with it; with the default backend the run still
    takes the Python path but warns (``UserWarning``) that it does.
    """
    from .memory import ENV_VAR, check_memory, runs_bytes

    x0 = np.asarray(setup.initial, dtype=float)  # checked by Setup
    t = setup.grid()
    check_memory(  # before the reference robot and the signals are allocated
        runs_bytes(t.size, 1, 0 if reference is not None else 1),
        f"final_time: a run of {t.size} samples",
        f"use a shorter final_time or a longer control.period, or raise {ENV_VAR}",
    )
    with phase("reference"):
        ref = reference if reference is not None else setup.reference_samples(t)
    if ref.t.shape != t.shape:
        raise ValueError("reference: samples do not match the run's time grid")
    # the kinematic-only baseline imposes V = V_d (an ideal bound, no plant dynamics): it
    # runs the same whatever the plant
    if setup.plant.kind == "mujoco" and setup.controller.kind != "kinematic":
        if backend != "compiled" or channel_law is not None:
            raise ValueError("plant: the mujoco plant runs with the compiled controller only")
        from .simulate_mujoco import simulate_mujoco

        with phase("kernel"):  # the engine's closed loop
            return simulate_mujoco(setup, ref)
    spec = CONTROLLERS[setup.controller.kind]
    gains = setup.controller.as_array()
    realism = setup.realism
    kernel = _loop_kernel(backend, channel_law, spec, _closed_loop_rx if realism else None)
    out = np.empty((t.size, len(SIGNAL_COLUMNS)))  # rows after a divergence are cut off
    tau_max = math.inf if setup.torque_limit is None else float(setup.torque_limit)
    motor = NO_MOTOR if setup.motor is None else setup.motor.as_array()
    noise = np.zeros((0, 5)) if setup.noise is None else setup.noise.sample(t.size)
    a = {
        "x0": np.r_[x0, 0.0, 0.0],
        "t": t,
        "ref": ref.kernel_rows,
        "truep": setup.true_robot.as_array(),
        "nomp": setup.robot.as_array(),
        "kin": setup.kinematic.as_array(),
        "g": gains,
        "pulses": setup.disturbance.as_array(),
        "motor": motor,
        "noise": noise,
        "out": out,
    }
    check_loop_arrays(a, spec.n_gains)
    arrays: tuple = (RunArrays(*(a[f] for f in RunArrays._fields)),)
    if realism:  # a kernel of its own: without the pack the loop is exactly _closed_loop
        arrays += (realism_arrays(setup, t.size),)
    with phase("kernel"):
        status, last = kernel(
            *arrays,
            spec.code,
            setup.disturbance.frame_code,
            int(setup.substeps),
            tau_max,
            float(setup.state_bound),
            out,
        )
        n_ok = last + 1
        vmax = MOTOR.of(motor).v_max
        sat = _saturated_fraction(out, n_ok, tau_max, setup.motor is not None, vmax)
    return run_result(setup, t, out, ref.data, n_ok, bool(status), sat)

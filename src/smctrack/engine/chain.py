"""The realism pack's pieces: the sensing and actuation chain, written once for every path.

The semantics (the order within a sample, each element's equation) are
:mod:`smctrack.model.realism`'s docstring.  Every function here is a kernel :func:`piece`
(inlined, pure: tuples in, tuples out; only the two ring buffers are arrays, written in place),
called by the reduced plant's per-run and batch kernels (:mod:`.simulate`) and their plain
Python path, the structure-of-arrays lanes, the Gymnasium kernel and the MuJoCo loop.  The
parameters arrive as ``Sensing`` / ``Actuation`` namedtuples (layouts ``SENSING`` /
``ACTUATION``), the carried state as a ``Chain`` (``CHAIN``), robots as ``Robot``.

Per sample k (``first`` = k == 0), in the loop's order:

* :func:`sense` (steps 1-4): the new ``Chain`` and the estimate (x_hat, y_hat, phi_hat, u_hat,
  w_hat) from the true ``State`` (:func:`sense_angles` from measured wheel angles, MuJoCo's);
* add ``[noise]``, then :func:`delay_measurement` (step 6): what the controller reads;
* the controller; then :func:`delay_command` (step 8) and :func:`actuate` (steps 9-10): the
  actuator values before (:func:`held_before`) and after the arrival (kept by
  :func:`chain_actuated`);
* :func:`rk4_chain_hold` (steps 8, 11, 12): the plant over [t_k, t_k + h], split at
  t_k + f h, each substep :func:`rk4_chain_torque` (torque lag and friction at every stage) or
  :func:`rk4_chain_motor` (a motor, and friction).
"""

from __future__ import annotations

import math

from ..kernel.jit import piece
from ..kernel.layouts import Chain, StageDist, State
from ..kernel.vmath import vsincos
from ..model.robot import _rhs, _rhs_cs, _rk4_update, _wheel_speeds, _wheel_to_reduced
from .records import _disturbance_reduced

__all__ = [
    "wrap_angle",
    "quantise",
    "wheel_angles",
    "lowpass",
    "reduced_speeds",
    "sinc",
    "odometry",
    "fuse",
    "fix_index",
    "chain_start",
    "sense",
    "sense_angles",
    "delay_measurement",
    "delay_command",
    "slew",
    "dead_zone",
    "actuate",
    "chain_actuated",
    "fix_row",
    "held_before",
    "wheel_friction",
    "friction_reduced",
    "lag",
    "lag_stages",
    "rk4_chain_torque",
    "rk4_chain_motor",
    "rk4_chain_hold",
]

_TWO_PI = 2.0 * math.pi


@piece
def wrap_angle(a):
    """``a`` [rad] wrapped to (-pi, pi]."""
    r = a - _TWO_PI * math.floor((a + math.pi) / _TWO_PI)  # [-pi, pi)
    return r if r > -math.pi else r + _TWO_PI


@piece
def quantise(theta, cpr):
    """The encoder angle of wheel angle ``theta`` [rad] with ``cpr`` counts per revolution:
    round(theta cpr / 2 pi) 2 pi / cpr (``cpr`` <= 0: ``theta``, no encoder)."""
    if cpr > 0.0:
        return math.floor(theta * cpr / _TWO_PI + 0.5) * _TWO_PI / cpr
    return theta


@piece
def wheel_angles(th_r, th_l, om_r0, om_l0, om_r1, om_l1, h):
    """The wheel angles one period ``h`` on, trapezoidal in the speeds at both ends:
    theta + h/2 (omega_0 + omega_1)."""
    hh = 0.5 * h
    return th_r + hh * (om_r0 + om_r1), th_l + hh * (om_l0 + om_l1)


@piece
def lowpass(est, x, h, tc):
    """The first-order low-pass with time constant ``tc`` [s], discretised exactly over a
    period ``h`` with its input ``x`` held: a est + (1 - a) x, a = exp(-h / tc) (``tc`` <= 0:
    ``x``)."""
    if tc > 0.0:
        a = math.exp(-h / tc)
        return a * est + (1.0 - a) * x
    return x


@piece
def reduced_speeds(om_r, om_l, robot):
    """(u, w) of the wheel speeds with the ``robot``'s r, b: r (om_r + om_l) / 2,
    r (om_r - om_l) / (2 b)."""
    hr = 0.5 * robot.r
    return hr * (om_r + om_l), hr * (om_r - om_l) * robot.inv_b


@piece
def sinc(x):
    """sin(x) / x (1 at 0; the series below 1e-4, where it is exact to double precision)."""
    if abs(x) < 1e-4:
        return 1.0 - x * x / 6.0
    return math.sin(x) / x


@piece
def odometry(x, y, phi, dq_r, dq_l, robot):
    """Dead reckoning of the tracked point (x, y) (offset d ahead of the axle) and heading phi
    over wheel-angle increments (dq_r, dq_l) [rad] with the ``robot``'s r, b, d: the exact arc
    of the axle midpoint (ds = r (dq_r + dq_l)/2, dphi = r (dq_r - dq_l)/(2 b), a chord of
    ds sinc(dphi/2) at phi + dphi/2) plus the offset's turn, 2 d sin(dphi/2) at
    phi + dphi/2 + pi/2.  Returns (x, y, phi)."""
    hr = 0.5 * robot.r
    ds = hr * (dq_r + dq_l)
    dphi = hr * (dq_r - dq_l) * robot.inv_b
    half = 0.5 * dphi
    sh, ch = vsincos(phi + half)
    chord = ds * sinc(half)
    turn = 2.0 * robot.d * math.sin(half)
    return x + chord * ch - turn * sh, y + chord * sh + turn * ch, phi + dphi


@piece
def fuse(x, y, phi, fx, fy, fphi, g):
    """The pose moved toward the fix (fx, fy, fphi) by the gain ``g``: pose + g (fix - pose),
    the heading difference wrapped to (-pi, pi]."""
    return x + g * (fx - x), y + g * (fy - y), phi + g * wrap_angle(fphi - phi)


@piece
def fix_index(t_rel, rate):
    """The index floor(t_rel rate + 1e-9) of the external fix period at t_rel [s] (a sample
    carries a new fix when it increases)."""
    return math.floor(t_rel * rate + 1e-9)


@piece
def chain_start(X):
    """The ``Chain`` before the first sample of a run from the true ``State`` ``X``: the pose
    estimate at the true pose, everything else 0 (:func:`sense` sets the rest at k = 0)."""
    return Chain(
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
        X.x,
        X.y,
        X.phi,
        -1.0,
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
        0.0,
    )


@piece
def sense(ch, X, h, t_rel, first, fix, sen, truep, nomp):
    """Steps 1-4 of a sample on the reduced plant: the wheel angles integrated from the true
    wheel speeds, then :func:`sense_angles`.

    ``ch`` the ``Chain`` after the last sample (:func:`chain_start` at k = 0), ``X`` the true
    ``State``, ``h`` the control period [s], ``t_rel`` = t_k - t_0 [s], ``first`` k == 0,
    ``fix`` the fix's noise (x, y, phi) of this sample (read when it carries a fix), ``sen`` a
    ``Sensing``, ``truep`` / ``nomp`` the true / nominal ``Robot``.  Returns (chain, estimate)
    with estimate = (x_hat, y_hat, phi_hat, u_hat, w_hat) before ``[noise]`` and delays."""
    om_r, om_l = _wheel_speeds(X.u, X.w, truep)
    if first:
        th_r, th_l = 0.0, 0.0
    else:
        th_r, th_l = wheel_angles(ch.th_r, ch.th_l, ch.om_r, ch.om_l, om_r, om_l, h)
    return sense_angles(ch, X, th_r, th_l, om_r, om_l, h, t_rel, first, fix, sen, nomp)


@piece
def sense_angles(ch, X, th_r, th_l, om_r, om_l, h, t_rel, first, fix, sen, nomp):
    """Steps 2-4 of a sample from the true wheel angles (th_r, th_l) [rad] (0 at t_0) and
    speeds (om_r, om_l) [rad/s] (read at k = 0 only, where they start the speed estimate):
    the reduced plant's :func:`sense`, the MuJoCo plant's hinge angles.  Other arguments and
    the result as :func:`sense`."""
    cpr = sen.encoder_cpr
    q_r, q_l = quantise(th_r, cpr), quantise(th_l, cpr)
    ve_r, ve_l = om_r, om_l  # k = 0: the true initial speeds (difference and filter state)
    u_hat, w_hat = X.u, X.w
    if cpr > 0.0:
        if not first:
            tc = sen.velocity_filter
            ve_r = lowpass(ch.ve_r, (q_r - ch.q_r) / h, h, tc)
            ve_l = lowpass(ch.ve_l, (q_l - ch.q_l) / h, h, tc)
        u_hat, w_hat = reduced_speeds(ve_r, ve_l, nomp)
    px, py, pphi = X.x, X.y, X.phi
    last_fix = ch.fix
    if sen.pose != 0.0:
        if not first:
            px, py, pphi = odometry(ch.x, ch.y, ch.phi, q_r - ch.q_r, q_l - ch.q_l, nomp)
        if sen.pose == 2.0:
            idx = fix_index(t_rel, sen.external_rate)
            if first or idx > ch.fix:
                last_fix = idx
                px, py, pphi = fuse(
                    px, py, pphi, X.x + fix[0], X.y + fix[1], X.phi + fix[2], sen.fusion_gain
                )
    out = Chain(
        th_r,
        th_l,
        om_r,
        om_l,
        q_r,
        q_l,
        ve_r,
        ve_l,
        px,
        py,
        pphi,
        last_fix,
        ch.sl_r,
        ch.sl_l,
        ch.act_r,
        ch.act_l,
        ch.hv_r,
        ch.hv_l,
    )
    return out, (px, py, pphi, u_hat, w_hat)


@piece
def delay_measurement(ring, k, m, meas):
    """Step 6: store sample k's measurement ``meas`` (x, y, phi, u, w) in the ring buffer
    ``ring`` (L, 5; L >= m + 1) and return the one of sample max(k - m, 0)."""
    L = ring.shape[0]
    i = k % L
    ring[i, 0] = meas[0]
    ring[i, 1] = meas[1]
    ring[i, 2] = meas[2]
    ring[i, 3] = meas[3]
    ring[i, 4] = meas[4]
    j = max(k - m, 0) % L
    return ring[j, 0], ring[j, 1], ring[j, 2], ring[j, 3], ring[j, 4]


@piece
def delay_command(ring, k, n, c_r, c_l):
    """Step 8: store sample k's torque command (c_r, c_l) in ``ring`` (L, 2; L >= n + 1) and
    return the one that reaches the actuator now, sample k - n's (0 for k < n)."""
    L = ring.shape[0]
    i = k % L
    ring[i, 0] = c_r
    ring[i, 1] = c_l
    if k < n:
        return 0.0, 0.0
    j = (k - n) % L
    return ring[j, 0], ring[j, 1]


@piece
def slew(prev, c, rate, h):
    """Step 9: ``prev`` moved toward ``c`` by at most ``rate`` h (``rate`` = inf: ``c``)."""
    step = rate * h
    d = c - prev
    if abs(d) <= step:
        return c
    return prev + math.copysign(step, d)


@piece
def dead_zone(c, dz):
    """Step 10: 0 for |c| <= dz, c - dz sign(c) beyond (``dz`` = 0: ``c``)."""
    if abs(c) <= dz:
        return 0.0
    return c - math.copysign(dz, c)


@piece
def actuate(ch, c_r, c_l, h, act):
    """Steps 9-10 on the command (c_r, c_l) that arrives at this sample: (sl_r, sl_l, a_r, a_l),
    the values after the slew limit (the next sample's ``Chain.sl_*``) and after the dead zone
    (the actuator's new value); ``act`` an ``Actuation``."""
    sl_r = slew(ch.sl_r, c_r, act.slew_rate, h)
    sl_l = slew(ch.sl_l, c_l, act.slew_rate, h)
    return sl_r, sl_l, dead_zone(sl_r, act.dead_zone), dead_zone(sl_l, act.dead_zone)


@piece
def chain_actuated(ch, sl_r, sl_l, a_r, a_l, v_r, v_l):
    """``ch`` after this sample's arrival: the slew state (sl_r, sl_l), the actuator values
    (a_r, a_l) [N m] and motor voltages (v_r, v_l) [V] held from now on."""
    return Chain(
        ch.th_r,
        ch.th_l,
        ch.om_r,
        ch.om_l,
        ch.q_r,
        ch.q_l,
        ch.ve_r,
        ch.ve_l,
        ch.x,
        ch.y,
        ch.phi,
        ch.fix,
        sl_r,
        sl_l,
        a_r,
        a_l,
        v_r,
        v_l,
    )


@piece
def fix_row(fixes, k):
    """Sample k's row (x, y, phi) of the fixes' noise ``fixes`` (n or 0, 3; 0 rows: none)."""
    if fixes.shape[0] > 0:
        return fixes[k, 0], fixes[k, 1], fixes[k, 2]
    return 0.0, 0.0, 0.0


@piece
def held_before(ch):
    """The actuator values (a ``Hold``-like (tau_r, tau_l, v_r, v_l)) held from the last
    arrival, which act over [t_k, t_k + f h)."""
    return ch.act_r, ch.act_l, ch.hv_r, ch.hv_l


@piece
def wheel_friction(om, act):
    """Step 12: the friction torque on a wheel turning at ``om`` [rad/s]:
    -coulomb tanh(om / friction_speed) - viscous om [N m]."""
    return -act.coulomb * math.tanh(om / act.friction_speed) - act.viscous * om


@piece
def friction_reduced(u, w, truep, act):
    """Both wheels' friction at velocities (u, w) of the true robot, as reduced (force,
    torque)."""
    om_r, om_l = _wheel_speeds(u, w, truep)
    return _wheel_to_reduced(wheel_friction(om_r, act), wheel_friction(om_l, act), truep)


@piece
def lag(tau0, c, dt, tc):
    """Step 11: the first-order lag's output ``dt`` after it was ``tau0``, its input ``c``
    held: c + (tau0 - c) exp(-dt / tc) (``tc`` <= 0: ``c``)."""
    if tc > 0.0:
        return c + (tau0 - c) * math.exp(-dt / tc)
    return c


@piece
def lag_stages(lr, ll, c_r, c_l, hs, act, truep):
    """The wheel torques of one RK4 substep of length ``hs`` under the actuator values
    (c_r, c_l) held, as the reduced (force, torque) at the stage times 0, hs/2 and hs: with a
    torque lag (``act.lag_time`` > 0) the lagged torques from their state (lr, ll), else the held
    values; fourth, the lag's state at the end of the substep ((lr, ll) without a lag)."""
    tc = act.lag_time
    on = tc > 0.0
    hh = 0.5 * hs
    t1r, t1l = (lr, ll) if on else (c_r, c_l)
    t2r, t2l = lag(lr, c_r, hh, tc), lag(ll, c_l, hh, tc)
    t4r, t4l = lag(lr, c_r, hs, tc), lag(ll, c_l, hs, tc)
    return (
        _wheel_to_reduced(t1r, t1l, truep),
        _wheel_to_reduced(t2r, t2l, truep),
        _wheel_to_reduced(t4r, t4l, truep),
        (t4r if on else lr, t4l if on else ll),
    )


@piece
def rk4_chain_torque(X, c_r, c_l, hs, truep, dist, act):
    """One RK4 substep of length ``hs`` of the torque-driven plant under the actuator values
    (c_r, c_l) [N m] held: the wheel torques lag them (``act.lag_time`` > 0: the lag's state is
    ``X.i_r``, ``X.i_l``, evaluated exactly at the stage times) and the wheel friction acts at
    every stage; ``dist`` a ``StageDist``.  Returns the new ``State``."""
    x, y, phi, u, w, lr, ll = X
    hh = 0.5 * hs
    (f1, g1), (f2, g2), (f4, g4), (nr, nl) = lag_stages(lr, ll, c_r, c_l, hs, act, truep)
    da, db, dc = dist
    ff, fg = friction_reduced(u, w, truep, act)
    sn, cn = vsincos(phi)
    a = _rhs_cs(cn, sn, u, w, f1 + ff + da[0], g1 + fg + da[1], truep)
    ub, wb = u + hh * a[3], w + hh * a[4]
    ff, fg = friction_reduced(ub, wb, truep, act)
    sn, cn = vsincos(phi + hh * a[2])
    b = _rhs_cs(cn, sn, ub, wb, f2 + ff + db[0], g2 + fg + db[1], truep)
    uc, wc = u + hh * b[3], w + hh * b[4]
    ff, fg = friction_reduced(uc, wc, truep, act)
    sn, cn = vsincos(phi + hh * b[2])
    c = _rhs_cs(cn, sn, uc, wc, f2 + ff + db[0], g2 + fg + db[1], truep)
    ue, we = u + hs * c[3], w + hs * c[4]
    ff, fg = friction_reduced(ue, we, truep, act)
    sn, cn = vsincos(phi + hs * c[2])
    e = _rhs_cs(cn, sn, ue, we, f4 + ff + dc[0], g4 + fg + dc[1], truep)
    x, y, phi, u, w = _rk4_update(x, y, phi, u, w, a, b, c, e, hs)
    return State(x, y, phi, u, w, nr, nl)


@piece
def _motor_rhs_chain(phi, u, w, ir, il, vr, vl, d, truep, motor, act):
    """:func:`smctrack.engine.simulate._motor_rhs` with the wheel friction added to the motor
    torques."""
    ra, la, kt, kb, gear = motor.ra, motor.la, motor.kt, motor.kb, motor.gear
    om_r, om_l = _wheel_speeds(u, w, truep)
    fb, tb = _wheel_to_reduced(
        gear * kt * ir + wheel_friction(om_r, act),
        gear * kt * il + wheel_friction(om_l, act),
        truep,
    )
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
def rk4_chain_motor(X, vr, vl, hs, plant, dist, act):
    """One RK4 substep of mechanics and motor currents under the voltages (vr, vl) held, with
    the wheel friction (``plant`` a ``PlantParams`` with a motor)."""
    x, y, phi, u, w, ir, il = X
    truep, motor = plant.robot, plant.motor
    da, db, dc = dist
    hh = 0.5 * hs
    a = _motor_rhs_chain(phi, u, w, ir, il, vr, vl, da, truep, motor, act)
    b = _motor_rhs_chain(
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
        act,
    )
    c = _motor_rhs_chain(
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
        act,
    )
    e = _motor_rhs_chain(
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
        act,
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
def _chain_segment(X, held, t, dt, n_sub, plant, pulses, frame, act, motor_on):
    """``n_sub`` RK4 substeps over [t, t + dt] under ``held`` (tau_r, tau_l, v_r, v_l)."""
    truep = plant.robot
    hs = dt / n_sub
    tr, tl, vr, vl = held
    for j in range(n_sub):
        ts = t + j * hs
        dist = StageDist(
            _disturbance_reduced(ts, pulses, frame, truep),
            _disturbance_reduced(ts + 0.5 * hs, pulses, frame, truep),
            _disturbance_reduced(ts + hs, pulses, frame, truep),
        )
        if motor_on:
            X = rk4_chain_motor(X, vr, vl, hs, plant, dist, act)
        else:
            X = rk4_chain_torque(X, tr, tl, hs, truep, dist, act)
    return X


@piece
def rk4_chain_hold(X, before, after, t, h, n_sub, plant, pulses, frame, act, motor_on):
    """The plant over [t, t + h] with the realism pack: ``before`` (the actuator values
    (tau_r, tau_l, v_r, v_l) held from the last arrival, :func:`held_before`) acts over
    [t, t + f h), ``after`` (the values that arrive at t + f h) over the rest, f =
    ``act.delay_fraction``; each part in ``n_sub`` RK4 substeps (``pulses`` the disturbance
    table, ``frame`` its code, ``motor_on`` whether ``plant.motor`` is on)."""
    f = act.delay_fraction
    if f > 0.0:
        fh = f * h
        X = _chain_segment(X, before, t, fh, n_sub, plant, pulses, frame, act, motor_on)
        return _chain_segment(X, after, t + fh, h - fh, n_sub, plant, pulses, frame, act, motor_on)
    return _chain_segment(X, after, t, h, n_sub, plant, pulses, frame, act, motor_on)

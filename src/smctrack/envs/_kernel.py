"""One control period of N robots in one compiled call (the step of the Gymnasium envs).

``smctrack.soa`` runs whole simulations; an environment needs the loop cut open at the control
samples, with the action mixed into the torques between the controller and the plant.  The state
of each robot between calls lives in named arrays (:class:`RobotBatch`), one row a robot.

A step of robot i (pending sample k, measured and controlled at the end of the previous call):

1. the action is mixed into the pending sample's torques (``torque``: the action is the wheel
   torque; ``residual``: it is added to the law's command), then limited by the torque limit;
2. sample k is added to the metric accumulators and the plant is integrated to t_{k+1};
3. on divergence (``simulate``'s rule) the episode terminates; else sample k+1 is measured and
   controlled (the next pending sample), and at the grid's last sample the episode ends
   (truncation) with that sample accumulated as ``simulate`` does.

Every call into the private pieces of :mod:`smctrack.simulate` and :mod:`smctrack.controller`
is in :func:`_robot_period`: the physics, the laws and the metric definitions are written once.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange

from ..controller import _init_cstate
from ..robot import _t6, _t8, _t16, _trobot, _wheel_speeds
from ..simulate import (
    ACC0,
    BATCH_COLUMNS,
    N_ACC,
    N_SIGNALS,
    _accumulate,
    _disturbance_reduced,
    _diverged,
    _finish,
    _motor_voltage,
    _noise_row,
    _period,
    _rk4_hold,
    _row11,
    _sample,
    _weights,
)
from ..smc import KINEMATIC

#: observation vector (:data:`OBS_NAMES`), see docs/gym.md
OBS_NAMES = ("e1", "e2", "e3", "e_u", "e_w", "u", "w", "u_r", "w_r", "phase")
N_OBS = len(OBS_NAMES)
#: action modes (index = code)
ACTION_MODES = ("torque", "residual")
#: episode state of a robot after a step
RUNNING, DIVERGED, FINISHED = 0, 1, 2

_J = njit(cache=True, error_model="numpy", forceinline=True)


@_J
def _tuple27(a):
    return (
        a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7], a[8], a[9], a[10], a[11], a[12], a[13],
        a[14], a[15], a[16], a[17], a[18], a[19], a[20], a[21], a[22], a[23], a[24], a[25], a[26],
    )  # fmt: skip


@_J
def _robot_period(
    start, k, a_r, a_l, residual, t, ref, nz_all, x0, truep, nomp, kp, kind, g, pulses, frame,
    n_sub, tau_max, state_bound, motor, X, cs, acc, pend, hold,
):  # fmt: skip
    """One robot: ``start`` an episode (sample 0) or step from pending sample ``k`` with action
    (a_r, a_l) [N m].  ``pend`` (the pending sample's row of SIGNAL_COLUMNS, updated in place),
    ``hold`` (its law torques and voltages) and the tuples X, cs, acc are the robot's state.

    Returns (X, cs, acc, k_next, status, rec) with ``rec`` the row of sample k as applied.
    The only function of this module that calls the kernel pieces of ``smctrack.simulate``.
    """
    n = t.shape[0]
    tp, npar, kpt, gt, mt = _trobot(truep), _trobot(nomp), _t6(kp), _t16(g), _t8(motor)
    motor_on = mt[0] != 0.0
    status = RUNNING
    if start:
        X = (x0[0], x0[1], x0[2], x0[3], x0[4], x0[5], x0[6])
        cs = _init_cstate(kpt)
        acc = ACC0
        kn = 0
        rec = _tuple27(pend)
    else:
        # 1. the action into sample k's torques
        cmd_r = a_r + (pend[21] if residual else 0.0)
        cmd_l = a_l + (pend[22] if residual else 0.0)
        tr = min(tau_max, max(-tau_max, cmd_r))
        tl = min(tau_max, max(-tau_max, cmd_l))
        vr, vl = hold[2], hold[3]
        if motor_on:  # the current loop drives the new command; the wheels feel the currents
            nz = _noise_row(nz_all, k)
            om_r, om_l = _wheel_speeds(X[3] + nz[3], X[4] + nz[4], tp)
            vr = _motor_voltage(tr, X[5], om_r, mt)
            vl = _motor_voltage(tl, X[6], om_l, mt)
            tr, tl = pend[12], pend[13]
        pend[12], pend[13], pend[21], pend[22], pend[25], pend[26] = tr, tl, cmd_r, cmd_l, vr, vl
        rec = _tuple27(pend)
        # 2. metrics of sample k, then the plant over [t_k, t_k+1]
        wt, hk = _weights(t, k)
        acc = _accumulate(acc, pend, wt, hk, k, True, tau_max, motor_on, mt[6])
        X = _rk4_hold(
            X, tr, tl, vr, vl, t[k], _period(t, k), n_sub, tp, pulses, frame, mt, kind == KINEMATIC
        )
        kn = k + 1
        if _diverged(X, state_bound):
            return X, cs, acc, k, DIVERGED, rec
    # 3. measure and control at sample kn (pending until the next action)
    d0, d1 = _disturbance_reduced(t[kn], pulses, frame, tp)
    X, cs, nxt, tr, tl, vr, vl = _sample(
        t[kn] - t[0], _period(t, kn), kn == 0, X, cs, _row11(ref, kn), _noise_row(nz_all, kn),
        d0, d1, tp, npar, kpt, kind, gt, tau_max, mt, motor_on,
    )  # fmt: skip
    for j in range(N_SIGNALS):
        pend[j] = nxt[j]
    hold[0], hold[1], hold[2], hold[3] = tr, tl, vr, vl
    if kn + 1 == n:  # the grid's last sample: no torque is held after it
        if not residual:
            pend[12] = pend[13] = pend[21] = pend[22] = 0.0
        wt, hk = _weights(t, kn)
        acc = _accumulate(acc, pend, wt, hk, kn, False, tau_max, motor_on, mt[6])
        status = FINISHED
    return X, cs, acc, kn, status, rec


@njit(cache=True, error_model="numpy", nogil=True)
def _step_robots(
    lo, hi, action, start, residual, weights, t, ref, ref_of, noise, x0, truep, nomp, kp, kind,
    g, pulses, frame, n_sub, tau_max, state_bound, motor,
    X, cs, acc, pend, hold, k_of, status, obs, reward, res, record,
):  # fmt: skip
    """Start (``start[i]``) or step robots lo..hi-1 by one control period (arrays of
    :class:`RobotBatch`); writes ``obs``, ``reward``, ``status``, the finished robots' metric
    rows into ``res`` and, when ``record`` has rows, robot 0's applied rows into it."""
    n = t.shape[0]
    dur = t[n - 1] - t[0]
    w_pos, w_vel, w_tau, penalty = weights[0], weights[1], weights[2], weights[3]
    for i in range(lo, hi):
        k = k_of[i]
        nz_all = noise[i] if noise.shape[0] > 1 else noise[0]
        Xi, csi, acci, kn, st, rec = _robot_period(
            start[i], k, action[i, 0], action[i, 1], residual, t, ref[ref_of[i]], nz_all,
            x0[i], truep[i], nomp[i], kp[i], kind, g[i], pulses[i], frame, n_sub, tau_max[i],
            state_bound, motor[i], _t7(X[i]), _t7(cs[i]), _t11(acc[i]), pend[i], hold[i],
        )  # fmt: skip
        for j in range(7):
            X[i, j] = Xi[j]
            cs[i, j] = csi[j]
        for j in range(N_ACC):
            acc[i, j] = acci[j]
        k_of[i] = kn
        status[i] = st
        if i == 0 and record.shape[0] > 0:
            if not start[i]:
                for j in range(N_SIGNALS):
                    record[k, j] = rec[j]
            if st == FINISHED:
                for j in range(N_SIGNALS):
                    record[kn, j] = pend[i, j]
        if st == DIVERGED:
            reward[i] = -penalty
            _finish(acci, dur, True, t[k], k + 1, res[i])
            continue
        p = pend[i]
        nz = _noise_row(nz_all, kn)
        mu, mw = p[3] + nz[3], p[4] + nz[4]
        eu, ew = p[8] - mu, p[9] - mw
        ob = (p[5], p[6], p[7], eu, ew, mu, mw, ref[ref_of[i], kn, 3], ref[ref_of[i], kn, 4])
        for j in range(N_OBS - 1):
            obs[i, j] = ob[j]
        obs[i, N_OBS - 1] = (t[kn] - t[0]) / dur
        if start[i]:
            reward[i] = 0.0
        else:
            h = t[k + 1] - t[k]
            reward[i] = -h * (
                w_pos * (p[5] * p[5] + p[6] * p[6])
                + w_vel * (eu * eu + ew * ew)
                + w_tau * (rec[12] * rec[12] + rec[13] * rec[13])
            )
        if st == FINISHED:
            _finish(acci, dur, False, t[n - 1], n, res[i])


#: robots per task of the parallel step; a batch of at most this many runs on the calling thread
BLOCK = 64


@njit(cache=True, error_model="numpy", parallel=True)
def _step_blocks(
    action, start, residual, weights, t, ref, ref_of, noise, x0, truep, nomp, kp, kind, g,
    pulses, frame, n_sub, tau_max, state_bound, motor,
    X, cs, acc, pend, hold, k_of, status, obs, reward, res, record,
):  # fmt: skip
    """:func:`_step_robots` of all robots, blocks of :data:`BLOCK` spread over the threads."""
    N = x0.shape[0]
    for b in prange((N + BLOCK - 1) // BLOCK):
        _step_robots(
            b * BLOCK, min(N, (b + 1) * BLOCK), action, start, residual, weights, t, ref, ref_of,
            noise, x0, truep, nomp, kp, kind, g, pulses, frame, n_sub, tau_max, state_bound,
            motor, X, cs, acc, pend, hold, k_of, status, obs, reward, res, record,
        )  # fmt: skip


@_J
def _t7(a):
    return (a[0], a[1], a[2], a[3], a[4], a[5], a[6])


@_J
def _t11(a):
    return (a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7], a[8], a[9], a[10])


@dataclass
class RobotBatch:
    """The arrays of N robots the step kernel reads and writes (one row a robot).

    ``params``: the per-robot parameters of :func:`smctrack.batch.batch_arrays` (``x0``,
    ``truep``, ``nomp``, ``kp``, ``g``, ``pulses``, ``tau_max``, ``motor``; ``noise`` (N, n, 5)
    or (1, 0, 5)), ``ref`` (M, n, 11) with ``ref_of`` (N,) the row of each robot, ``shared``
    (``t``, ``kind``, ``frame``, ``n_sub``, ``state_bound``).  The rest is the robots' state.
    """

    shared: dict
    params: dict
    ref: np.ndarray
    ref_of: np.ndarray
    residual: bool
    weights: np.ndarray  # w_pos, w_vel, w_tau, divergence penalty
    record: np.ndarray  # (n, N_SIGNALS) rows of robot 0, or (0, N_SIGNALS)
    X: np.ndarray = field(init=False)
    cs: np.ndarray = field(init=False)
    acc: np.ndarray = field(init=False)
    pend: np.ndarray = field(init=False)
    hold: np.ndarray = field(init=False)
    k: np.ndarray = field(init=False)
    status: np.ndarray = field(init=False)
    obs: np.ndarray = field(init=False)
    reward: np.ndarray = field(init=False)
    res: np.ndarray = field(init=False)

    def __post_init__(self):
        N = self.params["x0"].shape[0]
        self.X = np.zeros((N, 7))
        self.cs = np.zeros((N, 7))
        self.acc = np.zeros((N, N_ACC))
        self.pend = np.zeros((N, N_SIGNALS))
        self.hold = np.zeros((N, 4))
        self.k = np.zeros(N, dtype=np.int64)
        self.status = np.zeros(N, dtype=np.int64)
        self.obs = np.zeros((N, N_OBS), dtype=np.float32)
        self.reward = np.zeros(N)
        self.res = np.full((N, len(BATCH_COLUMNS)), np.nan)

    def step(self, action: np.ndarray, start: np.ndarray) -> None:
        """Start the robots where ``start`` (bool (N,)) is set, step the others with
        ``action`` (N, 2) [N m]: one compiled call."""
        s, p = self.shared, self.params
        N = action.shape[0]
        head = (0, N) if N <= BLOCK else ()
        (_step_robots if N <= BLOCK else _step_blocks)(
            *head,
            action, start, self.residual, self.weights, s["t"], self.ref, self.ref_of,
            p["noise"], p["x0"], p["truep"], p["nomp"], p["kp"], s["kind"], p["g"], p["pulses"],
            s["frame"], s["n_sub"], p["tau_max"], s["state_bound"], p["motor"],
            self.X, self.cs, self.acc, self.pend, self.hold, self.k, self.status, self.obs,
            self.reward, self.res, self.record,
        )  # fmt: skip

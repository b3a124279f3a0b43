"""One control period of N robots, compiled (the step of the Gymnasium envs).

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

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from ..control.controller import _init_cstate
from ..control.smc import KINEMATIC
from ..model.robot import _wheel_speeds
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
    _period,
    _rk4_hold,
    _sample,
    _weights,
)

#: observation vector (:data:`OBS_NAMES`), see docs/gym.md
OBS_NAMES = ("e1", "e2", "e3", "e_u", "e_w", "u", "w", "u_r", "w_r", "phase")
N_OBS = len(OBS_NAMES)
#: action modes (index = code)
ACTION_MODES = ("torque", "residual")
#: episode state of a robot after a step
RUNNING, DIVERGED, FINISHED = 0, 1, 2

_J = njit(cache=True, error_model="numpy", forceinline=True)

if N_SIGNALS != 29:  # pragma: no cover - a signal added to SIGNAL_COLUMNS must reach _r29
    raise ImportError(f"envs._kernel reads 29 signal columns, SIGNAL_COLUMNS has {N_SIGNALS}")


@_J
def _r29(a, i):
    """Row i of (N, N_SIGNALS) as a tuple (SIGNAL_COLUMNS has 29 columns: checked below)."""
    return (
        a[i, 0], a[i, 1], a[i, 2], a[i, 3], a[i, 4], a[i, 5], a[i, 6], a[i, 7], a[i, 8],
        a[i, 9], a[i, 10], a[i, 11], a[i, 12], a[i, 13], a[i, 14], a[i, 15], a[i, 16],
        a[i, 17], a[i, 18], a[i, 19], a[i, 20], a[i, 21], a[i, 22], a[i, 23], a[i, 24],
        a[i, 25], a[i, 26], a[i, 27], a[i, 28],
    )  # fmt: skip


@_J
def _r6(a, i):
    return (a[i, 0], a[i, 1], a[i, 2], a[i, 3], a[i, 4], a[i, 5])


@_J
def _r7(a, i):
    return _r6(a, i) + (a[i, 6],)


@_J
def _r8(a, i):
    return _r7(a, i) + (a[i, 7],)


@_J
def _r10(a, i):
    return _r8(a, i) + (a[i, 8], a[i, 9])


@_J
def _r11(a, i):
    return _r10(a, i) + (a[i, 10],)


@_J
def _r16(a, i):
    return _r11(a, i) + (a[i, 11], a[i, 12], a[i, 13], a[i, 14], a[i, 15])


@_J
def _ref_row(ref, r, k):
    return (
        ref[r, k, 0], ref[r, k, 1], ref[r, k, 2], ref[r, k, 3], ref[r, k, 4], ref[r, k, 5],
        ref[r, k, 6], ref[r, k, 7], ref[r, k, 8], ref[r, k, 9], ref[r, k, 10],
    )  # fmt: skip


@_J
def _nz_row(noise, q, k):
    if noise.shape[1] > 0:
        return (noise[q, k, 0], noise[q, k, 1], noise[q, k, 2], noise[q, k, 3], noise[q, k, 4])
    return (0.0, 0.0, 0.0, 0.0, 0.0)


@_J
def _with_torques(rec, tr, tl, cmd_r, cmd_l, vr, vl):
    """A row of SIGNAL_COLUMNS with the applied and commanded torques and the voltages set."""
    return rec[:12] + (tr, tl) + rec[14:21] + (cmd_r, cmd_l) + rec[23:25] + (vr, vl) + rec[27:]


@_J
def _robot_period(
    start, k, a_r, a_l, residual, t, ref, r, noise, q, x0, tp, npar, kpt, kind, gt, pulses,
    frame, n_sub, tau_max, state_bound, mt, X, cs, acc, pend, hold, res, i,
):  # fmt: skip
    """One robot: ``start`` an episode (sample 0) or step from pending sample ``k`` with action
    (a_r, a_l) [N m].  ``pend`` (the pending sample's row of SIGNAL_COLUMNS), ``hold`` (its law
    torques and voltages), X, cs and acc are the robot's state (tuples); the parameters are
    tuples too, the reference is row ``r`` of ``ref``, the noise row ``q`` of ``noise``.  An
    episode that ends writes its metric row (BATCH_COLUMNS) into ``res[i]``.

    Returns (X, cs, acc, pend, hold, k_next, status, rec) with ``rec`` sample k as applied.
    The only function of this module that calls the kernel pieces of ``smctrack.simulate``.
    """
    n = t.shape[0]
    motor_on = mt[0] != 0.0
    status = RUNNING
    rec = pend
    if start:
        X = x0
        cs = _init_cstate(kpt)
        acc = ACC0
        kn = 0
    else:
        # 1. the action into sample k's torques
        cmd_r = a_r + (pend[21] if residual else 0.0)
        cmd_l = a_l + (pend[22] if residual else 0.0)
        tr = min(tau_max, max(-tau_max, cmd_r))
        tl = min(tau_max, max(-tau_max, cmd_l))
        vr, vl = hold[2], hold[3]
        if motor_on:  # the current loop drives the new command; the wheels feel the currents
            nz = _nz_row(noise, q, k)
            om_r, om_l = _wheel_speeds(X[3] + nz[3], X[4] + nz[4], tp)
            vr = _motor_voltage(tr, X[5], om_r, mt)
            vl = _motor_voltage(tl, X[6], om_l, mt)
            tr, tl = pend[12], pend[13]
        rec = _with_torques(pend, tr, tl, cmd_r, cmd_l, vr, vl)
        # 2. metrics of sample k, then the plant over [t_k, t_k+1]
        wt, hk = _weights(t, k)
        acc = _accumulate(acc, rec, wt, hk, k, True, tau_max, motor_on, mt[6])
        X = _rk4_hold(
            X, tr, tl, vr, vl, t[k], _period(t, k), n_sub, tp, pulses, frame, mt, kind == KINEMATIC
        )
        kn = k + 1
        if _diverged(X, state_bound):
            _finish(acc, t[n - 1] - t[0], True, t[k], k + 1, res[i])
            return X, cs, acc, pend, hold, k, DIVERGED, rec
    # 3. measure and control at sample kn (pending until the next action)
    d0, d1 = _disturbance_reduced(t[kn], pulses, frame, tp)
    X, cs, pend, tr, tl, vr, vl = _sample(
        t[kn] - t[0], _period(t, kn), kn == 0, X, cs, _ref_row(ref, r, kn), _nz_row(noise, q, kn),
        d0, d1, tp, npar, kpt, kind, gt, tau_max, mt, motor_on,
    )  # fmt: skip
    hold = (tr, tl, vr, vl)
    if kn + 1 == n:  # the grid's last sample: no torque is held after it
        if not residual:
            pend = _with_torques(pend, 0.0, 0.0, 0.0, 0.0, pend[25], pend[26])
        wt, hk = _weights(t, kn)
        acc = _accumulate(acc, pend, wt, hk, kn, False, tau_max, motor_on, mt[6])
        _finish(acc, t[n - 1] - t[0], False, t[n - 1], n, res[i])
        status = FINISHED
    return X, cs, acc, pend, hold, kn, status, rec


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
    per_noise = noise.shape[0] > 1
    for i in range(lo, hi):
        k = k_of[i]
        q = i if per_noise else 0
        r = ref_of[i]
        Xi, csi, acci, p, hd, kn, st, rec = _robot_period(
            start[i], k, action[i, 0], action[i, 1], residual, t, ref, r, noise, q,
            _r7(x0, i), _r10(truep, i), _r10(nomp, i), _r6(kp, i), kind, _r16(g, i), pulses[i],
            frame, n_sub, tau_max[i], state_bound, _r8(motor, i),
            _r7(X, i), _r7(cs, i), _r11(acc, i), _r29(pend, i), (hold[i, 0], hold[i, 1],
            hold[i, 2], hold[i, 3]), res, i,
        )  # fmt: skip
        for j in range(7):
            X[i, j] = Xi[j]
            cs[i, j] = csi[j]
        for j in range(N_ACC):
            acc[i, j] = acci[j]
        for j in range(N_SIGNALS):
            pend[i, j] = p[j]
        for j in range(4):
            hold[i, j] = hd[j]
        k_of[i] = kn
        status[i] = st
        if i == 0 and record.shape[0] > 0:
            if not start[i]:
                for j in range(N_SIGNALS):
                    record[k, j] = rec[j]
            if st == FINISHED:
                for j in range(N_SIGNALS):
                    record[kn, j] = p[j]
        if st == DIVERGED:
            reward[i] = -penalty
            continue
        nz = _nz_row(noise, q, kn)
        mu, mw = p[3] + nz[3], p[4] + nz[4]
        eu, ew = p[8] - mu, p[9] - mw
        obs[i, 0] = p[5]
        obs[i, 1] = p[6]
        obs[i, 2] = p[7]
        obs[i, 3] = eu
        obs[i, 4] = ew
        obs[i, 5] = mu
        obs[i, 6] = mw
        obs[i, 7] = ref[r, kn, 3]
        obs[i, 8] = ref[r, kn, 4]
        obs[i, 9] = (t[kn] - t[0]) / dur
        if start[i]:
            reward[i] = 0.0
        else:
            h = t[k + 1] - t[k]
            reward[i] = -h * (
                w_pos * (p[5] * p[5] + p[6] * p[6])
                + w_vel * (eu * eu + ew * ew)
                + w_tau * (rec[12] * rec[12] + rec[13] * rec[13])
            )


#: robots per task of a step spread over threads; a batch of at most this many runs on the
#: calling thread
BLOCK = 64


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
    threads: int = field(default_factory=lambda: len(os.sched_getaffinity(0)))
    _pool: ThreadPoolExecutor | None = field(default=None, init=False, repr=False)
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
        args = (
            action, start, self.residual, self.weights, s["t"], self.ref, self.ref_of,
            p["noise"], p["x0"], p["truep"], p["nomp"], p["kp"], s["kind"], p["g"], p["pulses"],
            s["frame"], s["n_sub"], p["tau_max"], s["state_bound"], p["motor"],
            self.X, self.cs, self.acc, self.pend, self.hold, self.k, self.status, self.obs,
            self.reward, self.res, self.record,
        )  # fmt: skip
        N = action.shape[0]
        if N <= BLOCK or self.threads <= 1:
            _step_robots(0, N, *args)
            return
        # tasks taken from a shared iterator by the calling thread and the pool's threads: a
        # thread that the OS holds back (the cores are shared) delays at most one task
        size = max(BLOCK, -(-N // (4 * self.threads)))
        tasks = iter(range(0, N, size))

        def work():
            for lo in tasks:
                _step_robots(lo, min(N, lo + size), *args)

        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.threads - 1)
        helpers = [self._pool.submit(work) for _ in range(self.threads - 1)]
        work()
        for f in helpers:
            f.result()

    def close(self) -> None:
        """Stop the helper threads (a later step starts them again)."""
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

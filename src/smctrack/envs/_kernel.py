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
from ..control.smc import KINEMATIC, N_GAINS
from ..engine.layouts import (
    ACC,
    CSTATE,
    HOLD,
    REF_ROW,
    STATE,
    ZERO_ACC,
    ZERO_NOISE,
    ControlParams,
    PlantParams,
    Signals,
    pack_acc,
    pack_cstate,
    pack_hold,
    pack_kin_gains,
    pack_motor,
    pack_noise,
    pack_ref_row,
    pack_robot,
    pack_signals,
    pack_state,
)
from ..engine.tuples import strided_tuple
from ..model.robot import _wheel_speeds
from ..simulate import (
    BATCH_COLUMNS,
    N_SIGNALS,
    _accumulate,
    _disturbance_reduced,
    _diverged,
    _finish,
    _motor_voltage,
    _period,
    _rk4_hold,
    _sample,
    _tick,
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
#: reference columns of the observation
_REF_U, _REF_W = REF_ROW["u"], REF_ROW["w"]


@_J
def _nz_row(noise, q, k):
    """The ``Noise`` of robot row ``q`` at sample k (zero without noise)."""
    if noise.shape[1] > 0:
        return pack_noise(noise[q, k])
    return ZERO_NOISE


@_J
def _with_torques(rec, tr, tl, cmd_r, cmd_l, vr, vl):
    """The ``Signals`` ``rec`` with the applied and commanded torques and the voltages set."""
    return Signals(
        rec.x, rec.y, rec.phi, rec.u, rec.w, rec.e1, rec.e2, rec.e3, rec.u_d, rec.w_d,
        rec.u_d_dot, rec.w_d_dot, tr, tl, rec.s1, rec.s2, rec.eps1_u, rec.eps1_w, rec.dhat,
        rec.dist_f, rec.dist_t, cmd_r, cmd_l, rec.i_r, rec.i_l, vr, vl, rec.slip_r, rec.slip_l,
    )  # fmt: skip


@_J
def _robot_period(
    start, k, a_r, a_l, residual, t, ref, r, noise, q, x0, ctrl, plant, kind, pulses,
    frame, n_sub, state_bound, X, cs, acc, pend, hold, res, i,
):  # fmt: skip
    """One robot: ``start`` an episode (sample 0) or step from pending sample ``k`` with action
    (a_r, a_l) [N m].  ``pend`` (the pending sample's ``Signals``), ``hold`` (its law torques
    and voltages, a ``Hold``), X (``State``), cs (``CState``) and acc (``Acc``) are the robot's
    state; ``ctrl`` and ``plant`` its :class:`~smctrack.engine.layouts.ControlParams` and
    :class:`~smctrack.engine.layouts.PlantParams`, the reference is row ``r`` of ``ref``, the
    noise row ``q`` of ``noise``.  An episode that ends writes its metric row (BATCH_COLUMNS)
    into ``res[i]``.

    Returns (X, cs, acc, pend, hold, k_next, status, rec) with ``rec`` sample k as applied.
    The only function of this module that calls the kernel pieces of ``smctrack.simulate``.
    """
    n = t.shape[0]
    mt, tau_max = plant.motor, ctrl.tau_max
    motor_on = mt.on != 0.0
    status = RUNNING
    rec = pend
    if start:
        X = x0
        cs = _init_cstate(ctrl.kin)
        acc = ZERO_ACC
        kn = 0
    else:
        # 1. the action into sample k's torques
        cmd_r = a_r + (pend.tau_r_cmd if residual else 0.0)
        cmd_l = a_l + (pend.tau_l_cmd if residual else 0.0)
        tr = min(tau_max, max(-tau_max, cmd_r))
        tl = min(tau_max, max(-tau_max, cmd_l))
        vr, vl = hold.v_r, hold.v_l
        if motor_on:  # the current loop drives the new command; the wheels feel the currents
            nz = _nz_row(noise, q, k)
            om_r, om_l = _wheel_speeds(X.u + nz.u, X.w + nz.w, plant.robot)
            vr = _motor_voltage(tr, X.i_r, om_r, mt)
            vl = _motor_voltage(tl, X.i_l, om_l, mt)
            tr, tl = pend.tau_r, pend.tau_l
        rec = _with_torques(pend, tr, tl, cmd_r, cmd_l, vr, vl)
        # 2. metrics of sample k, then the plant over [t_k, t_k+1]
        wt, hk = _weights(t, k)
        acc = _accumulate(acc, rec, wt, hk, k, True, tau_max, motor_on, mt.v_max)
        X = _rk4_hold(
            X, tr, tl, vr, vl, t[k], _period(t, k), n_sub, plant, pulses, frame, kind == KINEMATIC
        )
        kn = k + 1
        if _diverged(X, state_bound):
            _finish(acc, t[n - 1] - t[0], True, t[k], k + 1, res[i])
            return X, cs, acc, pend, hold, k, DIVERGED, rec
    # 3. measure and control at sample kn (pending until the next action)
    dist = _disturbance_reduced(t[kn], pulses, frame, plant.robot)
    X, cs, pend, hold = _sample(
        _tick(t, kn), X, cs, pack_ref_row(ref[r, kn]), _nz_row(noise, q, kn), dist, ctrl,
        plant, kind, motor_on,
    )  # fmt: skip
    if kn + 1 == n:  # the grid's last sample: no torque is held after it
        if not residual:
            pend = _with_torques(pend, 0.0, 0.0, 0.0, 0.0, pend.v_r, pend.v_l)
        wt, hk = _weights(t, kn)
        acc = _accumulate(acc, pend, wt, hk, kn, False, tau_max, motor_on, mt.v_max)
        _finish(acc, t[n - 1] - t[0], False, t[n - 1], n, res[i])
        status = FINISHED
    return X, cs, acc, pend, hold, kn, status, rec


@njit(cache=True, error_model="numpy", nogil=True)
def _step_robots(
    lo, hi, action, start, residual, weights, t, ref, ref_of, noise, x0, truep, nomp, kin, kind,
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
        gains: tuple = strided_tuple(g[i], 0, 1, N_GAINS)  # type: ignore[call-arg]  # an @intrinsic
        ctrl = ControlParams(pack_kin_gains(kin[i]), gains, pack_robot(nomp[i]), tau_max[i])
        plant = PlantParams(pack_robot(truep[i]), pack_motor(motor[i]))
        Xi, csi, acci, p, hd, kn, st, rec = _robot_period(
            start[i], k, action[i, 0], action[i, 1], residual, t, ref, r, noise, q,
            pack_state(x0[i]), ctrl, plant, kind, pulses[i], frame, n_sub, state_bound,
            pack_state(X[i]), pack_cstate(cs[i]), pack_acc(acc[i]), pack_signals(pend[i]),
            pack_hold(hold[i]), res, i,
        )  # fmt: skip
        for j in range(len(Xi)):
            X[i, j] = Xi[j]
        for j in range(len(csi)):
            cs[i, j] = csi[j]
        for j in range(len(acci)):
            acc[i, j] = acci[j]
        for j in range(N_SIGNALS):
            pend[i, j] = p[j]
        for j in range(len(hd)):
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
        mu, mw = p.u + nz.u, p.w + nz.w
        eu, ew = p.u_d - mu, p.w_d - mw
        obs[i, 0] = p.e1
        obs[i, 1] = p.e2
        obs[i, 2] = p.e3
        obs[i, 3] = eu
        obs[i, 4] = ew
        obs[i, 5] = mu
        obs[i, 6] = mw
        obs[i, 7] = ref[r, kn, _REF_U]
        obs[i, 8] = ref[r, kn, _REF_W]
        obs[i, 9] = (t[kn] - t[0]) / dur
        if start[i]:
            reward[i] = 0.0
        else:
            h = t[k + 1] - t[k]
            reward[i] = -h * (
                w_pos * (p.e1 * p.e1 + p.e2 * p.e2)
                + w_vel * (eu * eu + ew * ew)
                + w_tau * (rec.tau_r * rec.tau_r + rec.tau_l * rec.tau_l)
            )


#: robots per task of a step spread over threads; a batch of at most this many runs on the
#: calling thread
BLOCK = 64


@dataclass
class RobotBatch:
    """The arrays of N robots the step kernel reads and writes (one row a robot).

    ``params``: the per-robot parameters of :func:`smctrack.batch.batch_arrays` (``x0``,
    ``truep``, ``nomp``, ``kin``, ``g``, ``pulses``, ``tau_max``, ``motor``; ``noise`` (N, n, 5)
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
        self.X = np.zeros((N, STATE.size))
        self.cs = np.zeros((N, CSTATE.size))
        self.acc = np.zeros((N, ACC.size))
        self.pend = np.zeros((N, N_SIGNALS))
        self.hold = np.zeros((N, HOLD.size))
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
            p["noise"], p["x0"], p["truep"], p["nomp"], p["kin"], s["kind"], p["g"], p["pulses"],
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

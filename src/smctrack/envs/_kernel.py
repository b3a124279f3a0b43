"""One control period of N robots, compiled and lane-parallel (the step of the Gymnasium envs).

``smctrack.soa`` runs whole simulations; an environment needs the loop cut open at the control
samples, with the action mixed into the torques between the controller and the plant.  The
robots are kept in blocks of :data:`~smctrack.kernel.layouts.LANES`, each in a work buffer of
the structure-of-arrays kernel's layout (:data:`~smctrack.kernel.layouts.ENV_WORK`: the rows of
``WORK`` and the pending sample), between calls; a step runs the per-sample pieces of
:mod:`smctrack.engine.soa` over the lanes of each block, so that LLVM vectorises it as it does
the batch kernel.  Each robot is at its own sample (episodes end and restart apart), so the
pieces get the lanes' times one per lane.

A step of robot i (pending sample k, measured and controlled at the end of the previous call):

1. the action is mixed into the pending sample's torques (``torque``: the action is the wheel
   torque; ``residual``: it is added to the law's command), then limited by the torque limit
   (:func:`_mix_lane`, between the batch kernel's control and accumulation);
2. sample k is added to the metric accumulators and the plant is integrated to t_{k+1}
   (``_accumulate_lane``, ``_integrate_lanes``);
3. on divergence (``simulate``'s rule, ``_check_divergence``) the episode terminates; else
   sample k+1 is measured and controlled (``_sample_rows``, ``_fill_dist``, ``_control_lane``:
   the next pending sample), and at the grid's last sample the episode ends (truncation) with
   that sample accumulated as ``simulate`` does.

A robot that starts an episode is loaded into its lane (``_load_lane``: autoreset writes one
lane) and controlled at sample 0.  A robot whose episode ended and that does not start is
held: its lane computes, but it is neither advanced nor written (the later control periods of
an agent step, :func:`_agent_block`, which runs a block's ``agent_period`` periods back to
back while its buffers are in cache; a partial start, :meth:`RobotBatch.start_only`).  Every
lane of a block runs every piece (a starting lane's step 1-2 is overwritten by its load); a
block's padding lanes repeat its first robot.  The physics, the laws and the metric
definitions are written once, in :mod:`smctrack.simulate`.
"""

from __future__ import annotations

import inspect
import os
from collections import namedtuple
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numba
import numpy as np
from numba import njit

from ..control.smc import CONTROLLERS, G_SWITCH
from ..engine.fastmath import fast_variant
from ..engine.records import _motor_voltage
from ..engine.simulate import BATCH_COLUMNS, N_SIGNALS, _finish, _period, _weights
from ..engine.soa import (
    _accumulate_lane,
    _check_divergence,
    _control_lane,
    _fill_dist,
    _integrate_lanes,
    _load_lane,
    _prefer_wide_vectors,
    _put,
    _sample_rows,
    _specialised,
)
from ..kernel.jit import piece
from ..kernel.layouts import (
    ENV_WORK,
    LANES,
    MOTOR,
    REF_ROW,
    STATE,
    WORK,
    BatchArrays,
    Hold,
    Signals,
    Tick,
    gather_acc,
    gather_hold,
    gather_motor,
    gather_noise,
    gather_robot,
    gather_signals,
    gather_state,
)
from ..kernel.tuples import strided_store
from ..model.robot import _wheel_speeds

#: observation vector (:data:`OBS_NAMES`), see docs/gym.md
OBS_NAMES = ("e1", "e2", "e3", "e_u", "e_w", "u", "w", "u_r", "w_r", "phase")
N_OBS = len(OBS_NAMES)
#: the observation's columns by name (a compile-time constant in the kernel: ``obs[r, _O.e1]``)
_O = namedtuple("ObsIndex", OBS_NAMES)(*range(N_OBS))
#: action modes (index = code)
ACTION_MODES = ("torque", "residual")
#: episode state of a robot after a step (``HELD``: left alone by a partial start)
RUNNING, DIVERGED, FINISHED, HELD = 0, 1, 2, 3

_J = piece
#: first row of each block of the env's work buffer (WORK's rows first, at the same offsets)
_ROW = ENV_WORK.offsets()
N_ROWS = ENV_WORK.rows
assert all(getattr(_ROW, name) == row for name, row in WORK.offset.items())
#: reference columns of the observation
_REF_U, _REF_W = REF_ROW["u"], REF_ROW["w"]


class StepInputs(NamedTuple):
    """What a step is given: ``action`` (N, 2) (unclipped; the box is ``StepParams``'),
    ``start`` (N) bool: the robots that start an episode (their action is ignored), and
    ``idle`` (N) bool, all False (the ``start`` of the agent period's later control periods)."""

    action: np.ndarray
    start: np.ndarray
    idle: np.ndarray


class EnvBuffers(NamedTuple):
    """The blocks' state between steps (nb blocks of LANES robots): the work buffers ``W``
    (nb, ``ENV_WORK.rows`` * LANES), the law gains ``WG`` and the pulses ``PL`` of each lane,
    ``runs`` (nb, LANES) the robot of each lane (padding lanes repeat the block's first) and
    ``lane_k`` (nb, 2, LANES) each lane's sample before and after the step; ``acc`` (nb,
    LANES) and ``flags`` (nb, 2, LANES) bool: the agent period's reward sums and its held and
    running robots (:func:`_agent_block`)."""

    W: np.ndarray
    WG: np.ndarray
    PL: np.ndarray
    runs: np.ndarray
    lane_k: np.ndarray
    acc: np.ndarray
    flags: np.ndarray


class EnvOutputs(NamedTuple):
    """What a step writes, per robot: its sample ``k_of`` with its time ``t_now`` [s], its
    ``status`` (``RUNNING``, ``DIVERGED``, ``FINISHED``) and as ``terminated``, ``truncated``,
    ``obs`` (N, N_OBS) float32, ``reward``, the metric rows ``res`` of the episodes that ended;
    ``record``: robot 0's applied rows (n, N_SIGNALS), or (0, N_SIGNALS) for none."""

    k_of: np.ndarray
    status: np.ndarray
    obs: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    t_now: np.ndarray
    res: np.ndarray
    record: np.ndarray


class StepParams(NamedTuple):
    """The numbers of a step: RK4 substeps ``n_sub`` and ``state_bound`` (the scenario's),
    the control periods of a step ``agent_period`` (the action held over them), the reward
    weights ``w_pos``, ``w_vel``, ``w_tau`` and the ``penalty`` of a divergence,
    the action box ``act_lim`` and its unit ``act_scale`` [N m] (an action is
    ``clip(a, -act_lim, act_lim) * act_scale``), and the observation's ``obs_scale`` (N_OBS)
    and bound ``obs_clip`` (an observation is ``clip(x * obs_scale, -obs_clip, obs_clip)``)."""

    n_sub: int
    state_bound: float
    agent_period: int
    w_pos: float
    w_vel: float
    w_tau: float
    penalty: float
    act_lim: float
    act_scale: float
    obs_clip: float
    obs_scale: np.ndarray


@_J
def _with_torques(rec, tr, tl, cmd_r, cmd_l, vr, vl):
    """The ``Signals`` ``rec`` with the applied and commanded torques and the voltages set."""
    return Signals(
        rec.x, rec.y, rec.phi, rec.u, rec.w, rec.e1, rec.e2, rec.e3, rec.u_d, rec.w_d,
        rec.u_d_dot, rec.w_d_dot, tr, tl, rec.s1, rec.s2, rec.eps1_u, rec.eps1_w, rec.dhat,
        rec.dist_f, rec.dist_t, cmd_r, cmd_l, rec.i_r, rec.i_l, vr, vl, rec.slip_r, rec.slip_l,
        rec.x_hat, rec.y_hat, rec.phi_hat, rec.u_hat, rec.w_hat,
    )  # fmt: skip


@_J
def _put_signals(W, i, rec):
    """Lane i's pending row := the ``Signals`` ``rec`` (straight-line stores)."""
    strided_store(W, _ROW.pend * LANES + i, LANES, rec)  # type: ignore[call-arg]  # an @intrinsic


@_J
def _mix_lane(W, i, a_r, a_l, residual, motor_on):
    """Step 1 of lane i: the action (a_r, a_l) [N m] into its pending sample's torques, limited
    by the torque limit; with a motor the new command drives the current loop (the wheels feel
    the currents).  Writes the sample as applied over the pending row, the held inputs and the
    applied torques; returns the applied ``Signals``."""
    pend = gather_signals(W, _ROW.pend, i)
    tau_max = W[_ROW.tau_max * LANES + i]
    cmd_r = a_r + (pend.tau_r_cmd if residual else 0.0)
    cmd_l = a_l + (pend.tau_l_cmd if residual else 0.0)
    tr = min(tau_max, max(-tau_max, cmd_r))
    tl = min(tau_max, max(-tau_max, cmd_l))
    hold = gather_hold(W, _ROW.hold, i)
    vr, vl = hold.v_r, hold.v_l
    if motor_on:
        X = gather_state(W, _ROW.x, i)
        nz = gather_noise(W, _ROW.noise, i)
        mt = gather_motor(W, _ROW.motor, i)
        om_r, om_l = _wheel_speeds(X.u + nz.u, X.w + nz.w, gather_robot(W, _ROW.truep, i))
        vr = _motor_voltage(tr, X.i_r, om_r, mt)
        vl = _motor_voltage(tl, X.i_l, om_l, mt)
        tr, tl = pend.tau_r, pend.tau_l
    rec = _with_torques(pend, tr, tl, cmd_r, cmd_l, vr, vl)
    _put_signals(W, i, rec)
    _put(W, _ROW.hold, i, Hold(tr, tl, vr, vl))
    W[_ROW.applied * LANES + i] = tr
    W[(_ROW.applied + 1) * LANES + i] = tl
    return rec


@_J
def _set_times(W, t, K, n_sub):
    """Each lane's times at its sample ``K[i]`` into the rows ``tk``, ``h``, ``hs``, ``wt``, ``hk``
    (the lane loops that follow read them: no gathers from ``t`` there)."""
    _prefer_wide_vectors()  # type: ignore[call-arg]  # an @intrinsic: numba passes typingctx
    for i in range(LANES):
        k = K[i]
        W[_ROW.tk * LANES + i] = t[k]
        h = _period(t, k)
        W[_ROW.h * LANES + i] = h
        W[_ROW.hs * LANES + i] = h / n_sub
        wt, hk = _weights(t, k)
        W[_ROW.wt * LANES + i] = wt
        W[_ROW.hk * LANES + i] = hk


@_J
def _lane_tick(W, i, t0, first):
    """Lane i's ``Tick`` from its times (rows ``tk``, ``h``); ``first``: it is at sample 0
    (``last`` is not read by the control)."""
    tk = W[_ROW.tk * LANES + i]
    return Tick(tk, W[_ROW.h * LANES + i], tk - t0, first, False)


@_J
def _obs_value(x, prm, j):
    """Observation column j of the value x: scaled and bounded (``StepParams``)."""
    return min(prm.obs_clip, max(-prm.obs_clip, x * prm.obs_scale[j]))


@_J
def _block(blk, inp, b, buf, kind, frame, motor_on, switch, residual, prm, out):
    """Start (``inp.start[r]``) or step the robots of block ``blk`` by one control period
    (bundles: :class:`StepInputs`, ``BatchArrays``, :class:`EnvBuffers`, :class:`StepParams`,
    :class:`EnvOutputs`).  A robot whose episode has ended and that does not start is left
    as it is (its lane computes, its outputs are not written)."""
    _prefer_wide_vectors()  # type: ignore[call-arg]  # an @intrinsic: numba passes typingctx
    action, start = inp.action, inp.start
    k_of, status, obs, reward = out.k_of, out.status, out.obs, out.reward
    terminated, truncated, t_now, res, record = (
        out.terminated, out.truncated, out.t_now, out.res, out.record
    )  # fmt: skip
    n_sub = prm.n_sub
    t = b.t
    n = t.shape[0]
    dur = t[n - 1] - t[0]
    n_pulses = b.pulses.shape[1]
    W, WG, PL, run = buf.W[blk], buf.WG[blk], buf.PL[blk], buf.runs[blk]
    K, Kn = buf.lane_k[blk, 0], buf.lane_k[blk, 1]
    tk = W[_ROW.tk * LANES : (_ROW.tk + 1) * LANES]
    hs = W[_ROW.hs * LANES : (_ROW.hs + 1) * LANES]
    lim, scale = prm.act_lim, prm.act_scale
    n_start = 0
    for i in range(LANES):
        K[i] = k_of[run[i]]
        n_start += start[run[i]]
    if n_start < LANES:  # 1.-2. (the lanes that start are loaded over it below)
        _set_times(W, t, K, n_sub)
        for i in range(LANES):
            r = run[i]
            a_r = min(lim, max(-lim, action[r, 0])) * scale  # the action box
            a_l = min(lim, max(-lim, action[r, 1])) * scale
            rec = _mix_lane(W, i, a_r, a_l, residual, motor_on)
            wt, hk = W[_ROW.wt * LANES + i], W[_ROW.hk * LANES + i]
            _accumulate_lane(W, i, rec, wt, hk, K[i], True, motor_on)
        if record.shape[0] > 0 and run[0] == 0 and not start[0]:
            for j in range(N_SIGNALS):
                record[K[0], j] = W[(_ROW.pend + j) * LANES]
        _integrate_lanes(W, PL, n_pulses, tk, hs, n_sub, frame, motor_on, False)
        _check_divergence(W, prm.state_bound, K)
    for i in range(LANES):  # 3. the lanes' next sample: 0 for a new episode
        r = run[i]
        if start[r]:
            _load_lane(W, WG, PL, i, r, b, n)
            Kn[i] = 0
        elif W[_ROW.alive * LANES + i] == 0.0 or status[r] != RUNNING:
            Kn[i] = K[i]  # diverged or ended: measured again (never read) but not advanced
        else:
            Kn[i] = K[i] + 1
    _set_times(W, t, Kn, n_sub)
    _sample_rows(W, b.ref, b.noise, run, Kn)
    _fill_dist(W, PL, n_pulses, tk, hs, 0, 0, 0)
    if n_start == 0:  # no lane at sample 0: the law's first-sample branch compiled out
        for i in range(LANES):
            tick = _lane_tick(W, i, t[0], False)
            _put_signals(W, i, _control_lane(W, WG, i, tick, frame, kind, motor_on, switch))
    else:
        for i in range(LANES):
            tick = _lane_tick(W, i, t[0], Kn[i] == 0)
            _put_signals(W, i, _control_lane(W, WG, i, tick, frame, kind, motor_on, switch))
    lo = blk * LANES
    n_ended = 0
    for i in range(min(LANES, k_of.shape[0] - lo)):  # the block's robots (not its padding)
        r = lo + i
        k, kn = K[i], Kn[i]
        if not start[r] and status[r] != RUNNING:
            continue  # ended before this step and not restarted: left as it was
        if not start[r] and W[_ROW.alive * LANES + i] == 0.0:
            _finish(gather_acc(W, _ROW.acc, i), dur, True, t[k], k + 1, res[r])
            status[r] = DIVERGED
            k_of[r] = k
            reward[r] = -prm.penalty
            terminated[r], truncated[r], t_now[r] = True, False, t[k]
            n_ended += 1
            continue  # the observation stays the last finite one
        status[r] = RUNNING
        k_of[r] = kn
        terminated[r], truncated[r], t_now[r] = False, kn + 1 == n, t[kn]
        p = gather_signals(W, _ROW.pend, i)
        if kn + 1 == n:  # the grid's last sample: no torque is held after it
            if not residual:
                p = _with_torques(p, 0.0, 0.0, 0.0, 0.0, p.v_r, p.v_l)
                _put_signals(W, i, p)
            wt, hk = W[_ROW.wt * LANES + i], W[_ROW.hk * LANES + i]
            _accumulate_lane(W, i, p, wt, hk, kn, False, motor_on)
            _finish(gather_acc(W, _ROW.acc, i), dur, False, t[n - 1], n, res[r])
            status[r] = FINISHED
            n_ended += 1
            if r == 0 and record.shape[0] > 0:
                for j in range(N_SIGNALS):
                    record[kn, j] = p[j]
        nz = gather_noise(W, _ROW.noise, i)
        mu, mw = p.u + nz.u, p.w + nz.w
        eu, ew = p.u_d - mu, p.w_d - mw
        obs[r, _O.e1] = _obs_value(p.e1, prm, _O.e1)
        obs[r, _O.e2] = _obs_value(p.e2, prm, _O.e2)
        obs[r, _O.e3] = _obs_value(p.e3, prm, _O.e3)
        obs[r, _O.e_u] = _obs_value(eu, prm, _O.e_u)
        obs[r, _O.e_w] = _obs_value(ew, prm, _O.e_w)
        obs[r, _O.u] = _obs_value(mu, prm, _O.u)
        obs[r, _O.w] = _obs_value(mw, prm, _O.w)
        obs[r, _O.u_r] = _obs_value(W[(_ROW.ref + _REF_U) * LANES + i], prm, _O.u_r)
        obs[r, _O.w_r] = _obs_value(W[(_ROW.ref + _REF_W) * LANES + i], prm, _O.w_r)
        obs[r, _O.phase] = (t[kn] - t[0]) / dur
        if start[r]:
            reward[r] = 0.0
        else:
            tr = W[_ROW.applied * LANES + i]
            tl = W[(_ROW.applied + 1) * LANES + i]
            reward[r] = -(t[k + 1] - t[k]) * (
                prm.w_pos * (p.e1 * p.e1 + p.e2 * p.e2)
                + prm.w_vel * (eu * eu + ew * ew)
                + prm.w_tau * (tr * tr + tl * tl)
            )
    return n_ended


@_J
def _agent_block(blk, inp, b, buf, kind, frame, motor_on, switch, residual, prm, out):
    """:func:`_block` ``prm.agent_period`` times over block ``blk`` (its buffers stay in the
    core's cache): the action held, a robot whose episode ends within the periods left there,
    a robot that starts held for the rest of the step (a start is a reset only); ``reward``
    is the sum of the periods' rewards, added in order (one call site: one inlined copy)."""
    status, reward, start = out.status, out.reward, inp.start
    k = prm.agent_period
    lo = blk * LANES
    m = min(LANES, status.shape[0] - lo)
    acc, held, ran = buf.acc[blk], buf.flags[blk, 0], buf.flags[blk, 1]
    later = StepInputs(inp.action, inp.idle, inp.idle)
    n_ended = 0
    for j in range(k):
        if j > 0:
            n_run = 0
            for i in range(m):
                ran[i] = status[lo + i] == RUNNING
                n_run += ran[i]
            if n_run == 0:
                break
        n_ended += _block(
            blk, inp if j == 0 else later, b, buf, kind, frame, motor_on, switch, residual,
            prm, out,
        )  # fmt: skip
        if k > 1:
            for i in range(m):
                if j == 0:
                    acc[i] = reward[lo + i]
                    held[i] = start[lo + i] and status[lo + i] == RUNNING
                    if held[i]:
                        status[lo + i] = HELD
                elif ran[i]:
                    acc[i] += reward[lo + i]
    if k > 1:
        for i in range(m):
            reward[lo + i] = acc[i]
            if held[i]:
                status[lo + i] = RUNNING
    return n_ended


@njit(cache=True, error_model="numpy", nogil=True)
def _step_blocks(b0, b1, inp, b, buf, kind, frame, motor_on, switch, residual, prm, out):
    """Start or step the robots of blocks b0..b1-1 by one control period (the bundles of
    :func:`_block`); writes ``out``'s ``obs``, ``reward``, ``status`` (and as ``terminated``,
    ``truncated``), ``k_of`` with its time ``t_now``, the finished robots' metric rows into
    ``res`` and, when ``record`` has rows, robot 0's applied rows into it; returns the number
    of robots whose episode ended.  ``kind``, ``frame``, ``motor_on``, ``switch`` and
    ``residual`` are compile-time constants, as in the batch kernel."""
    numba.literally(kind)
    numba.literally(frame)
    numba.literally(motor_on)
    numba.literally(switch)
    numba.literally(residual)
    _prefer_wide_vectors()  # type: ignore[call-arg]  # an @intrinsic: numba passes typingctx
    n_ended = 0
    for blk in range(b0, b1):
        n_ended += _block(blk, inp, b, buf, kind, frame, motor_on, switch, residual, prm, out)
    return n_ended


@njit(cache=True, error_model="numpy", nogil=True)
def _step_agent_blocks(b0, b1, inp, b, buf, kind, frame, motor_on, switch, residual, prm, out):
    """:func:`_step_blocks` with ``prm.agent_period`` control periods per step
    (:func:`_agent_block`); a kernel of its own: the agent loop around the inlined block made
    the one-period step about 40 % slower."""
    numba.literally(kind)
    numba.literally(frame)
    numba.literally(motor_on)
    numba.literally(switch)
    numba.literally(residual)
    _prefer_wide_vectors()  # type: ignore[call-arg]  # an @intrinsic: numba passes typingctx
    n_ended = 0
    for blk in range(b0, b1):
        n_ended += _agent_block(blk, inp, b, buf, kind, frame, motor_on, switch, residual, prm, out)
    return n_ended


def _runs_of(blocks: np.ndarray) -> list[tuple[int, int]]:
    """The sorted block indices ``blocks`` as contiguous ranges [lo, hi)."""
    out: list[tuple[int, int]] = []
    for b in blocks.tolist():
        if out and out[-1][1] == b:
            out[-1] = (out[-1][0], b + 1)
        else:
            out.append((b, b + 1))
    return out


@njit(cache=True, error_model="numpy")
def first_bad_action(action):
    """The first robot of ``action`` (N, 2) with a non-finite value, or -1."""
    for i in range(action.shape[0]):
        if not (np.isfinite(action[i, 0]) and np.isfinite(action[i, 1])):
            return i
    return -1


#: the compile-time constants of :func:`_step_blocks`, by argument position (consecutive)
_LITERALS = {
    name: i
    for i, name in enumerate(inspect.signature(_step_blocks.py_func).parameters)
    if name in ("kind", "frame", "motor_on", "switch", "residual")
}
#: robots per thread of a step whose thread count is automatic (``threads`` None): a step of N
#: robots uses ``min(cores, N // ROBOTS_PER_THREAD)`` threads, at least one.  The state of
#: 1,024 robots (1.2 MB of work buffers) stays in one core's 2 MB L2 between steps, and a
#: second thread costs a hand-off of 10-20 us per step (docs/gym.md, "Threads")
ROBOTS_PER_THREAD = 1024


@dataclass
class RobotBatch:
    """N robots of the step kernel: their parameters, in rows, and their state, in blocks.

    ``params``: the per-robot parameters of :func:`smctrack.batch.batch_arrays` (``x0``,
    ``truep``, ``nomp``, ``kin``, ``g``, ``pulses``, ``tau_max``, ``motor``; ``noise`` (N, n, 5)
    or (1, 0, 5)), ``ref`` (1 or N, n, 11: one shared, or one per robot), ``shared`` (``t``,
    ``kind``, ``frame``, ``n_sub``, ``state_bound``).  A robot's parameters are read into its
    lane when it starts an episode.  The state: one work buffer of ``ENV_WORK`` per block of
    LANES robots (``W``; the law gains ``WG`` and pulses ``PL`` in buffers of their own), each
    robot's sample ``k`` and ``status``, the step's ``obs``, ``reward``, ``terminated``,
    ``truncated``, the time ``t_now`` of each robot's sample and the metric rows ``res`` of the
    episodes that ended.
    """

    shared: dict
    params: dict
    ref: np.ndarray
    residual: bool
    step_params: StepParams  # n_sub and state_bound are replaced by the shared ones
    record: np.ndarray  # (n, N_SIGNALS) rows of robot 0, or (0, N_SIGNALS)
    precision: str = "exact"  # "fast": the fast-math variant of the step (fastmath.fast_variant)
    threads: int | None = None  # None: automatic (ROBOTS_PER_THREAD), else exactly this many
    _pool: ThreadPoolExecutor | None = field(default=None, init=False, repr=False)
    _cores: int = field(default=1, init=False, repr=False)
    _kernel: object = field(default=None, init=False, repr=False)
    _lit: tuple = field(default=(), init=False, repr=False)
    _idle: np.ndarray = field(init=False, repr=False)
    arrays: BatchArrays = field(init=False)
    buffers: EnvBuffers = field(init=False)
    outputs: EnvOutputs = field(init=False)
    W: np.ndarray = field(init=False)
    WG: np.ndarray = field(init=False)
    PL: np.ndarray = field(init=False)
    runs: np.ndarray = field(init=False)
    lane_k: np.ndarray = field(init=False)
    k: np.ndarray = field(init=False)
    status: np.ndarray = field(init=False)
    obs: np.ndarray = field(init=False)
    reward: np.ndarray = field(init=False)
    terminated: np.ndarray = field(init=False)
    truncated: np.ndarray = field(init=False)
    t_now: np.ndarray = field(init=False)
    res: np.ndarray = field(init=False)

    def __post_init__(self):
        p = self.params
        N = p["x0"].shape[0]
        nb = -(-N // LANES)
        self.W = np.zeros((nb, N_ROWS * LANES))
        self.WG = np.zeros((nb, p["g"].shape[1] * LANES))
        self.PL = np.zeros((nb, max(1, p["pulses"].shape[1]) * 4 * LANES))
        lanes = np.arange(nb * LANES).reshape(nb, LANES)
        self.runs = np.where(lanes < N, lanes, (lanes // LANES * LANES)[:, :1])
        self.lane_k = np.zeros((nb, 2, LANES), dtype=np.int64)
        self.k = np.zeros(N, dtype=np.int64)
        self.status = np.zeros(N, dtype=np.int64)
        self.obs = np.zeros((N, N_OBS), dtype=np.float32)
        self.reward = np.zeros(N)
        self.terminated = np.zeros(N, dtype=bool)
        self.truncated = np.zeros(N, dtype=bool)
        self.t_now = np.zeros(N)
        self.res = np.full((N, len(BATCH_COLUMNS)), np.nan)
        self.arrays = BatchArrays.of({**p, "t": self.shared["t"], "ref": self.ref})
        self._idle = np.zeros(N, dtype=np.bool_)
        self.buffers = EnvBuffers(
            self.W, self.WG, self.PL, self.runs, self.lane_k, np.zeros((nb, LANES)),
            np.zeros((nb, 2, LANES), dtype=np.bool_),
        )  # fmt: skip
        self.outputs = EnvOutputs(
            self.k, self.status, self.obs, self.reward, self.terminated, self.truncated,
            self.t_now, self.res, self.record,
        )  # fmt: skip
        s = self.shared
        self.step_params = self.step_params._replace(
            n_sub=int(s["n_sub"]),
            state_bound=float(s["state_bound"]),
            obs_scale=np.ascontiguousarray(self.step_params.obs_scale, dtype=np.float64),
        )
        self._cores = len(os.sched_getaffinity(0))  # once: a syscall costs ~1 us a step

    def state(self, i: int) -> np.ndarray:
        """Robot i's plant state (``STATE``)."""
        return self._lane_rows(i, _ROW.x, STATE.size)

    def pending(self, i: int) -> np.ndarray:
        """Robot i's pending sample (``SIGNALS``): measured and controlled, before the action."""
        return self._lane_rows(i, _ROW.pend, N_SIGNALS)

    def _lane_rows(self, i: int, row: int, size: int) -> np.ndarray:
        blk, lane = divmod(i, LANES)
        return self.W[blk, row * LANES + lane : (row + size) * LANES : LANES].copy()

    def reloaded(self) -> None:
        """Robots' parameters changed (a new episode): look the compile-time constants up
        again at the next step."""
        self._kernel = None

    def constants(self) -> dict[str, Any]:
        """The compile-time constants of the robots' step (``ValueError`` if the robots'
        switching codes differ: they would need different kernels)."""
        s, p = self.shared, self.params
        kind = int(s["kind"])
        spec = CONTROLLERS.of_code(kind)
        at = G_SWITCH if spec.builtin else spec.switch_index
        switch = 0 if at is None else int(p["g"][0, at])
        if at is not None and np.any(p["g"][:, at] != switch):
            raise ValueError("switching: must be the same for every robot of a vector env")
        return {
            "kind": kind,
            "frame": int(s["frame"]),
            "motor_on": bool(np.any(p["motor"][:, MOTOR["on"]] != 0.0)),
            "switch": switch,
            "residual": bool(self.residual),
        }

    def _compiled(self):
        """The compiled step for the robots' constants (compiled, or loaded from the cache, on
        first use; a law registered at run time gets the kernel relinked to it; ``precision``
        "fast" its fast-math variant, built once per process and cached on disk as the
        batch's fast kernels are)."""
        if self._kernel is None:
            c = self.constants()
            spec = CONTROLLERS.of_code(int(c["kind"]))
            step = _step_agent_blocks if self.step_params.agent_period > 1 else _step_blocks
            base = spec.kernel(step)
            if self.precision == "fast":
                base = fast_variant(base)
            self._lit = tuple(c[name] for name in _LITERALS)
            positions = {_LITERALS[name]: c[name] for name in _LITERALS}
            kernel = _specialised(positions, base)
            if kernel is None:
                none = np.zeros(0, dtype=bool)
                self._call(base, 0, 0, StepInputs(np.zeros((0, 2)), none, none))
                kernel = _specialised(positions, base)
            self._kernel = kernel
        return self._kernel

    def _call(self, kernel, b0, b1, inp: StepInputs) -> int:
        return kernel(
            b0, b1, inp, self.arrays, self.buffers, *self._lit, self.step_params, self.outputs
        )

    def n_threads(self) -> int:
        """Threads a step uses: ``threads`` where it is set, else one per
        :data:`ROBOTS_PER_THREAD` robots up to the cores this process could use when the batch
        was made, at least one; never more than the blocks."""
        nb = self.W.shape[0]
        if self.threads is not None:
            return max(1, min(self.threads, nb))
        return max(1, min(self._cores, nb, self.k.shape[0] // ROBOTS_PER_THREAD))

    def step(self, action: np.ndarray, start: np.ndarray) -> int:
        """Start the robots where ``start`` (bool (N,)) is set, step the others with
        ``action`` (N, 2) [N m, finite; clipped to the action box here]: one compiled call on
        the calling thread, or on :meth:`n_threads` threads one call each over a contiguous
        range of blocks, the same range at every step (a block's buffers stay in the cache of
        the core that steps it).  Returns the number of robots whose episode ended."""
        kernel = self._compiled()
        inp = StepInputs(
            np.ascontiguousarray(action, dtype=np.float64),
            np.ascontiguousarray(start, dtype=np.bool_),
            self._idle,
        )
        nb = self.W.shape[0]
        T = self.n_threads()
        if T <= 1:
            return self._call(kernel, 0, nb, inp)
        cuts = [nb * j // T for j in range(T + 1)]
        if self._pool is None:
            self._pool = ThreadPoolExecutor(T - 1)
        helpers = [
            self._pool.submit(self._call, kernel, cuts[j], cuts[j + 1], inp) for j in range(1, T)
        ]
        n_ended = self._call(kernel, cuts[0], cuts[1], inp)
        return n_ended + sum(f.result() for f in helpers)

    def start_only(self, robots: np.ndarray) -> None:
        """Start the episodes of ``robots`` (bool (N,), their rows loaded) and leave every
        other robot as it was, bit for bit: the blocks that hold such a robot are run with the
        others held (status ``HELD``: neither advanced nor written) and their lanes' buffers
        put back (a lane's state is its own: the lanes that start are those of a full step)."""
        start = np.ascontiguousarray(robots, dtype=np.bool_)
        if not start.any():
            return
        kernel = self._compiled()
        blocks = np.flatnonzero(start[self.runs].any(axis=1))
        keep_lanes = ~start[self.runs[blocks]]  # (blocks, LANES)
        saved = [(a, a[blocks].copy()) for a in (self.W, self.WG, self.PL)]
        status = self.status.copy()
        self.status[~start] = HELD
        inp = StepInputs(np.zeros((start.size, 2)), start, self._idle)
        try:
            for lo, hi in _runs_of(blocks):
                self._call(kernel, lo, hi, inp)
        finally:
            self.status[~start] = status[~start]
        for a, old in saved:  # the held lanes' buffers as they were
            rows = a.shape[1] // LANES
            new = a[blocks].reshape(blocks.size, rows, LANES)
            prev = old.reshape(blocks.size, rows, LANES)
            mask = np.broadcast_to(keep_lanes[:, None, :], new.shape)
            new[mask] = prev[mask]
            a[blocks] = new.reshape(blocks.size, rows * LANES)

    def close(self) -> None:
        """Stop the helper threads (a later step starts them again)."""
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

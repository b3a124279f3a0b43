"""Structure-of-arrays batch kernel: the loop across robots is the inner loop, so it vectorises.

Robots are processed in blocks of :data:`LANES`.  A block's state lives in one flat work buffer
``W`` with one row per quantity (``W[row * LANES + lane]``: x of 16 robots, then y of 16 robots,
...; the blocks of rows are :data:`smctrack.kernel.layouts.WORK`, each lane's values are read
back as the same named tuples the single-run kernel passes).  :func:`_soa_setup` fills the
buffer, :func:`_soa_finish` turns its accumulators into metric rows; in between, every sample
of the closed loop is a few short loops over the lanes, each a compiled function of its own
(the vector env of :mod:`smctrack.envs` builds its control period from the same ones):

1. :func:`_sample_rows`: the reference and noise rows of the sample into the buffer;
2. :func:`_fill_dist`: the disturbance pulses at the sample time (pulse loop outside, lanes
   inside);
3. :func:`_control_lane` for each lane (:func:`smctrack.engine.simulate._sample`), then
   :func:`_accumulate_lane` (:func:`smctrack.engine.simulate._accumulate`);
4. :func:`_integrate_lanes`: for each RK4 substep the disturbance at the stage times, then
   :func:`smctrack.engine.simulate._substep` for each lane;
5. :func:`_check_divergence` (a diverged lane keeps running, its metrics are frozen).

The pieces take the sample's time as a number (the batch's lanes are at one sample) or as one
value per lane (the vector env's robots are each at their own sample; :func:`_lane`).
The lane loops call the very same compiled pieces as the single-run kernel (the physics is
written once), inlined by LLVM; with branch-free elementary functions (:mod:`smctrack.kernel.vmath`)
and the controller kind and actuator compiled in as constants (``numba.literally``) LLVM turns
each lane loop into SIMD instructions.  Blocks run on all cores (threads; the kernel releases
the GIL).  Results equal the one-robot-per-thread kernel (``simulate._batch``) bit for bit.
"""

from __future__ import annotations

import inspect
import os
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numba
import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic, overload

from ..control.controller import _init_cstate
from ..control.smc import CONTROLLERS, G_SWITCH, KINEMATIC, N_GAINS
from ..kernel import numba_compat
from ..kernel.jit import piece
from ..kernel.layouts import (
    ACTUATION,
    CHAIN,
    EST_ACC,
    HOLD,
    KIN_GAINS,
    LANES,
    MOTOR,
    NOISE,
    REF_ROW,
    ROBOT,
    SENSING,
    STATE,
    WORK,
    ZERO_ACC,
    BatchArrays,
    Blocks,
    ControlParams,
    Held,
    PlantParams,
    Realism,
    RxStep,
    StageDist,
    State,
    Tick,
    gather_acc,
    gather_actuation,
    gather_chain,
    gather_cstate,
    gather_dist,
    gather_est_acc,
    gather_hold,
    gather_kin_gains,
    gather_motor,
    gather_noise,
    gather_ref_row,
    gather_robot,
    gather_sensing,
    gather_state,
    pack_actuation,
    pack_kin_gains,
    pack_motor,
    pack_robot,
    pack_sensing,
    pack_state,
)
from ..kernel.shapes import check_array
from ..kernel.tuples import strided_store, strided_tuple, tuple_with
from ..model.disturbance import _pulse_value
from ..model.robot import _wheel_to_reduced
from .chain import chain_start, rk4_chain_motor, rk4_chain_torque
from .fastmath import _rk4_chain_torque_rot, _rk4_torque_rot, check_precision, fast_variant
from .records import _dist_reduced
from .simulate import (
    BATCH_COLUMNS,
    _accumulate,
    _accumulate_est,
    _diverged,
    _finish,
    _finish_est,
    _period,
    _sample,
    _sample_rx,
    _substep,
    _weights,
)

__all__ = [
    "LANES",
    "run_soa",
    "check_batch_arrays",
    "BATCH_LAYOUT",
    "soa_constants",
]

#: first row of each block of the work buffer (:data:`smctrack.kernel.layouts.WORK`)
_ROW = WORK.offsets()
N_ROWS = WORK.rows
_N_REF, _N_NOISE = REF_ROW.size, NOISE.size
#: the row of the motors' voltage limit
_V_MAX = _ROW.motor + MOTOR["v_max"]

_J = piece


@intrinsic
def _prefer_wide_vectors(typingctx):
    """Let LLVM use the widest vectors the CPU has in the calling function (AVX-512: 8 robots
    per instruction).  LLVM's default on Intel server cores is 256 bits, a tuning choice for
    code that mixes vector and scalar work; the lane loops are nothing but vector work.  Every
    compiled function with a lane loop calls it: numba optimises (vectorises) each function in
    a module of its own before a caller inlines it."""
    sig = types.void()

    def codegen(context, builder, signature, args):
        # a key="value" attribute, which llvmlite's attribute set does not list (none where
        # llvmlite no longer takes one: LLVM's default width, the same results)
        numba_compat.add_function_attribute(builder.function, '"prefer-vector-width"="512"')
        return context.get_dummy_value()

    return sig, codegen


@_J
def _with_switch(g, code):
    """Gains with the switching code (at ``G_SWITCH``) replaced by the compile-time ``code``."""
    return tuple_with(g, G_SWITCH, code)  # type: ignore[call-arg]  # an @intrinsic


@_J
def _gains_of_lane(WG, i):
    """The law gains of lane i (``N_GAINS``, a global here: a registered law relinks it)."""
    return strided_tuple(WG, i, LANES, N_GAINS)  # type: ignore[call-arg]  # an @intrinsic


@_J
def _put(W, row, i, values):
    for j in range(len(values)):
        W[(row + j) * LANES + i] = values[j]


def _lane(v, i):
    """Lane i's value of ``v``: ``v`` itself where the lanes share it (a number: the batch
    kernel's lanes are at one sample), else ``v[i]`` (an array of LANES: the vector env's lanes
    are each at their own sample)."""
    return v if np.ndim(v) == 0 else v[i]


@overload(_lane, inline="always")
def _lane_compiled(v, i):
    if isinstance(v, types.Array):
        return lambda v, i: v[i]
    return lambda v, i: v


@piece(runtime=("js", "stage"))
def _stage_time(tk, hs, i, js, stage):
    """Time of RK4 stage ``stage`` (0 start, 1 midpoint, 2 end) of substep ``js`` of lane i,
    whose sample is at ``tk`` with substeps of ``hs`` (each a number or per lane)."""
    hs = _lane(hs, i)
    ts = _lane(tk, i) + js * hs
    if stage == 0:
        return ts
    if stage == 1:
        return ts + 0.5 * hs
    return ts + hs


@piece(runtime=("js", "stage", "slot"))
def _fill_dist(W, PL, n_pulses, tk, hs, js, stage, slot):
    """Pulses of every lane at the time of stage ``stage`` of substep js (:func:`_stage_time`;
    substep 0's stage 0 is the sample time) into the disturbance slot (0, 1, 2)."""
    _prefer_wide_vectors()  # type: ignore[call-arg]  # an @intrinsic: numba passes typingctx
    r0 = (_ROW.dist + 2 * slot) * LANES
    for i in range(LANES):
        W[r0 + i] = 0.0
        W[r0 + LANES + i] = 0.0
    for p in range(n_pulses):
        b = 4 * p * LANES
        for i in range(LANES):
            a, c = _pulse_value(
                _stage_time(tk, hs, i, js, stage),
                PL[b + i],
                PL[b + LANES + i],
                PL[b + 2 * LANES + i],
                PL[b + 3 * LANES + i],
            )
            W[r0 + i] += a
            W[r0 + LANES + i] += c


@_J
def _load_lane(W, WG, PL, i, r, b, n):
    """Lane i of the work buffer at t0 from run ``r`` of the batch ``b`` (a ``BatchArrays``,
    ``n`` samples): its state, controller state, parameters, gains (``WG``) and pulses
    (``PL``); zero accumulators, alive."""
    _put(W, _ROW.x, i, pack_state(b.x0[r]))
    _put(W, _ROW.cs, i, _init_cstate(pack_kin_gains(b.kin[r])))
    _put(W, _ROW.acc, i, ZERO_ACC)
    _put(W, _ROW.truep, i, pack_robot(b.truep[r]))
    _put(W, _ROW.nomp, i, pack_robot(b.nomp[r]))
    _put(W, _ROW.kin, i, pack_kin_gains(b.kin[r]))
    for j in range(N_GAINS):
        WG[j * LANES + i] = b.g[r, j]
    _put(W, _ROW.motor, i, pack_motor(b.motor[r]))
    W[_ROW.tau_max * LANES + i] = b.tau_max[r]
    W[_ROW.alive * LANES + i] = 1.0
    W[_ROW.kstop * LANES + i] = n - 1
    for p in range(b.pulses.shape[1]):
        for c in range(4):
            PL[(4 * p + c) * LANES + i] = b.pulses[r, p, c]


@_J
def _sample_rows(W, ref, noise, run, k):
    """The reference (and noise) rows of sample ``k`` (a number, or per lane) of each lane's
    run (``run``) into the buffer; ``ref`` (1 or R, n, 11), ``noise`` (1 or R, n or 0, 5)."""
    _prefer_wide_vectors()  # type: ignore[call-arg]  # an @intrinsic: numba passes typingctx
    per_ref = ref.shape[0] > 1
    per_noise = noise.shape[0] > 1
    for j in range(_N_REF):
        if per_ref:
            for i in range(LANES):
                W[(_ROW.ref + j) * LANES + i] = ref[run[i], _lane(k, i), j]
        else:
            for i in range(LANES):
                W[(_ROW.ref + j) * LANES + i] = ref[0, _lane(k, i), j]
    if noise.shape[1] > 0:
        for j in range(_N_NOISE):
            for i in range(LANES):
                W[(_ROW.noise + j) * LANES + i] = noise[run[i] if per_noise else 0, _lane(k, i), j]


@_J
def _control_lane(W, WG, i, tick, frame, kind, motor_on, switch):
    """Measure, control and actuate lane i at its sample ``tick`` (``simulate._sample``):
    writes its state, controller state and held inputs; returns the sample's ``Signals``."""
    tp = gather_robot(W, _ROW.truep, i)
    mt = gather_motor(W, _ROW.motor, i)
    D = gather_dist(W, _ROW.dist, i)
    ctrl = ControlParams(
        gather_kin_gains(W, _ROW.kin, i),
        _with_switch(_gains_of_lane(WG, i), float(switch)),
        gather_robot(W, _ROW.nomp, i),
        W[_ROW.tau_max * LANES + i],
    )
    X, cs, rec, hold = _sample(
        tick,
        gather_state(W, _ROW.x, i),
        gather_cstate(W, _ROW.cs, i),
        gather_ref_row(W, _ROW.ref, i),
        gather_noise(W, _ROW.noise, i),
        _dist_reduced(D.a0, D.a1, frame, tp),
        ctrl,
        PlantParams(tp, mt),
        kind,
        motor_on,
    )
    _put(W, _ROW.x, i, X)
    _put(W, _ROW.cs, i, cs)
    _put(W, _ROW.hold, i, hold)
    return rec


@_J
def _accumulate_lane(W, i, rec, wt, hk, k, held, motor_on):
    """Add sample k (``rec``, its ``Signals``) to lane i's metric accumulators
    (``simulate._accumulate``); a lane that is no longer alive keeps its metrics."""
    acc = gather_acc(W, _ROW.acc, i)
    vmax = W[_V_MAX * LANES + i]
    tmax = W[_ROW.tau_max * LANES + i]
    nxt = _accumulate(acc, rec, wt, hk, k, held, tmax, motor_on, vmax)
    alive = W[_ROW.alive * LANES + i] != 0.0
    for j in range(len(acc)):
        W[(_ROW.acc + j) * LANES + i] = nxt[j] if alive else acc[j]


@_J
def _integrate_lanes(W, PL, n_pulses, tk, hs, n_sub, frame, motor_on, ideal):
    """Integrate every lane from its sample (at ``tk``, substeps of ``hs``: numbers, or per
    lane) over one period with its held inputs: ``n_sub`` RK4 substeps (``simulate._substep``), the
    disturbance at the stage times.  Substep 0 starts from the disturbance slot 0 filled at
    the sample time."""
    _prefer_wide_vectors()  # type: ignore[call-arg]  # an @intrinsic: numba passes typingctx
    for js in range(n_sub):
        if js > 0:
            _fill_dist(W, PL, n_pulses, tk, hs, js, 0, 0)
        _fill_dist(W, PL, n_pulses, tk, hs, js, 1, 1)
        _fill_dist(W, PL, n_pulses, tk, hs, js, 2, 2)
        for i in range(LANES):
            tp = gather_robot(W, _ROW.truep, i)
            D = gather_dist(W, _ROW.dist, i)
            hold = gather_hold(W, _ROW.hold, i)
            fb, tb = _wheel_to_reduced(hold.tau_r, hold.tau_l, tp)
            X = _substep(
                gather_state(W, _ROW.x, i),
                Held(fb, tb, hold.v_r, hold.v_l),
                _lane(hs, i),
                PlantParams(tp, gather_motor(W, _ROW.motor, i)),
                StageDist(
                    _dist_reduced(D.a0, D.a1, frame, tp),
                    _dist_reduced(D.b0, D.b1, frame, tp),
                    _dist_reduced(D.c0, D.c1, frame, tp),
                ),
                motor_on,
                ideal,
            )
            _put(W, _ROW.x, i, X)


@_J
def _check_divergence(W, state_bound, k):
    """Lanes whose state left ``state_bound`` (``simulate._diverged``) stop being alive (their
    metrics freeze), with ``kstop`` = their sample ``k`` (a number, or per lane); returns the
    number of lanes still alive."""
    _prefer_wide_vectors()  # type: ignore[call-arg]  # an @intrinsic: numba passes typingctx
    n_alive = 0
    for i in range(LANES):
        alive = W[_ROW.alive * LANES + i] != 0.0
        if alive and _diverged(gather_state(W, _ROW.x, i), state_bound):
            W[_ROW.alive * LANES + i] = 0.0
            W[_ROW.kstop * LANES + i] = _lane(k, i)
        else:
            n_alive += alive
    return n_alive


@intrinsic
def _lane_flags(typingctx):
    """A pointer to LANES doubles on the stack of the calling function (allocated once, at its
    entry; no heap allocation, aliasing no array): one flag per lane."""
    sig = types.CPointer(types.float64)()

    def codegen(context, builder, signature, args):
        return cgutils.alloca_once(builder, ir.DoubleType(), size=LANES)

    return sig, codegen


@_J
def _substep_rot(X, held, hs, plant, dist, motor_on, ideal):
    """The fast path's ``simulate._substep`` (same arguments): the torque-source RK4 by
    :func:`~smctrack.engine.fastmath._rk4_torque_rot` (one sincos, not four); returns
    (State, ok), ``ok`` False where that RK4's angle steps were too large for it (the state
    is then not to be used)."""
    if ideal or motor_on:
        return _substep(X, held, hs, plant, dist, motor_on, ideal), True
    r, ok = _rk4_torque_rot(X, held, hs, plant.robot, dist)
    return State(r[0], r[1], r[2], r[3], r[4], X.i_r, X.i_l), ok


@_J
def _lane_inputs(W, i, frame):
    """Lane i's arguments of ``simulate._substep`` besides the state and the substep: its held
    inputs (a ``Held``), plant and the reduced disturbance at the three stage times (a
    ``StageDist``)."""
    tp = gather_robot(W, _ROW.truep, i)
    D = gather_dist(W, _ROW.dist, i)
    hold = gather_hold(W, _ROW.hold, i)
    fb, tb = _wheel_to_reduced(hold.tau_r, hold.tau_l, tp)
    return (
        Held(fb, tb, hold.v_r, hold.v_l),
        PlantParams(tp, gather_motor(W, _ROW.motor, i)),
        StageDist(
            _dist_reduced(D.a0, D.a1, frame, tp),
            _dist_reduced(D.b0, D.b1, frame, tp),
            _dist_reduced(D.c0, D.c1, frame, tp),
        ),
    )


@_J
def _integrate_lanes_rot(W, PL, n_pulses, tk, hs, n_sub, frame, motor_on, ideal):
    """The fast path's :func:`_integrate_lanes` (:data:`FAST_VARIANTS`): each substep by
    :func:`_substep_rot`.  A lane whose angle steps were too large for it keeps its state in
    the vector loop and is integrated by ``simulate._substep`` (four sincos) after it, in a
    loop that runs only when some lane needs it (a very large step, a diverging run)."""
    _prefer_wide_vectors()  # type: ignore[call-arg]  # an @intrinsic: numba passes typingctx
    redo = _lane_flags()  # an @intrinsic: a stack buffer of LANES doubles
    for js in range(n_sub):
        if js > 0:
            _fill_dist(W, PL, n_pulses, tk, hs, js, 0, 0)
        _fill_dist(W, PL, n_pulses, tk, hs, js, 1, 1)
        _fill_dist(W, PL, n_pulses, tk, hs, js, 2, 2)
        n_redo = 0
        for i in range(LANES):
            X0 = gather_state(W, _ROW.x, i)
            held, plant, dist = _lane_inputs(W, i, frame)
            X, ok = _substep_rot(X0, held, _lane(hs, i), plant, dist, motor_on, ideal)
            _put(W, _ROW.x, i, X if ok else X0)
            redo[i] = 0.0 if ok else 1.0
            n_redo += not ok
        if n_redo > 0:
            for i in range(LANES):
                if redo[i] != 0.0:
                    held, plant, dist = _lane_inputs(W, i, frame)
                    X0 = gather_state(W, _ROW.x, i)
                    X = _substep(X0, held, _lane(hs, i), plant, dist, motor_on, ideal)
                    _put(W, _ROW.x, i, X)


# --------------------------------------------------------------------------------------------
# the realism pack (:mod:`smctrack.engine.chain`): a kernel of its own, _soa_block_rx

#: rows of the work buffer of :func:`_soa_block_rx`: :data:`WORK`'s rows (same offsets), then
#: the ``Chain`` each lane carries, its estimate metrics' accumulators, its ``[sensing]`` and
#: ``[actuation]``, the sample's fix noise and the actuator values held before this sample's
#: arrival; the ring
#: buffers follow (:func:`_ring_rows`).  One buffer: LLVM vectorises a lane loop that writes
#: two buffers that may alias only behind run-time checks, which it gives up on for this many
#: (two buffers ran the pack 4-5x slower).
RX_WORK = Blocks(
    (
        *WORK.blocks,
        ("chain", CHAIN.size),
        ("est", EST_ACC.size),
        ("sen", SENSING.size),
        ("act", ACTUATION.size),
        ("fix", 3),
        ("before", HOLD.size),
    )
)
_CROW = RX_WORK.offsets()
N_RX_ROWS = RX_WORK.rows
assert all(getattr(_CROW, name) == row for name, row in WORK.offset.items())
#: the ring buffers' widths: a measurement (x, y, phi, u, w), a command (tau_r, tau_l)
_MEAS, _CMD = 5, 2
_DF = ACTUATION["delay_fraction"]


@intrinsic
def _lane_ring(typingctx, buf, start, rows, cols):
    """The ring buffer of one lane in ``buf`` (the lanes' rings interleaved: element (a, b) at
    ``buf[start + (a * cols + b) * LANES]``, ``start`` = the ring's first row * LANES + lane) as
    a (rows, cols) array view for :func:`smctrack.engine.chain.delay_measurement`
    and ``delay_command``: no allocation, no reference count (its meminfo is null), so the
    lane loops that call them stay free of both."""
    view = types.Array(types.float64, 2, "A")

    def codegen(context, builder, signature, args):
        src = context.make_array(signature.args[0])(context, builder, args[0])
        start, n_rows, n_cols = (
            context.cast(builder, v, t, types.intp)
            for v, t in zip(args[1:], signature.args[1:], strict=True)
        )
        item = context.get_constant(types.intp, 8)
        lanes = context.get_constant(types.intp, LANES)
        out = context.make_array(view)(context, builder)
        context.populate_array(
            out,
            data=builder.gep(src.data, [start]),
            shape=cgutils.pack_array(builder, [n_rows, n_cols]),
            strides=cgutils.pack_array(
                builder, [builder.mul(builder.mul(n_cols, lanes), item), builder.mul(lanes, item)]
            ),
            itemsize=item,
            meminfo=None,
        )
        return out._getvalue()

    return view(buf, start, rows, cols), codegen


@_J
def _ring_rows(rz):
    """(first row of the measurements' ring, its rows, first row of the commands', its rows)
    in the work buffer of :func:`_soa_block_rx` (``rz`` a ``BatchRealism``)."""
    return N_RX_ROWS, rz.meas_rows, N_RX_ROWS + _MEAS * rz.meas_rows, rz.cmd_rows


@_J
def _lane_realism(W, rings, i):
    """Lane i's ``Realism`` as :func:`smctrack.engine.simulate._sample_rx` reads it: its ring
    buffers in ``W`` (``rings``: :func:`_ring_rows`; the other fields, which it does not read,
    are the same view)."""
    m0, lm, c0, lc = rings
    meas: Any = _lane_ring(W, m0 * LANES + i, lm, _MEAS)  # type: ignore[call-arg]  # an @intrinsic
    cmd: Any = _lane_ring(W, c0 * LANES + i, lc, _CMD)  # an @intrinsic
    return Realism(meas, meas, meas, meas, cmd)


@_J
def _fix_rows(W, fixes, run, k):
    """The fix noise of sample ``k`` of each lane's run into the rows ``fix`` (``fixes`` (1 or
    R, n or 0, 3); none: the rows stay 0, as ``chain.fix_row`` gives)."""
    _prefer_wide_vectors()  # type: ignore[call-arg]  # an @intrinsic: numba passes typingctx
    if fixes.shape[1] > 0:
        per = fixes.shape[0] > 1
        for j in range(3):
            for i in range(LANES):
                W[(_CROW.fix + j) * LANES + i] = fixes[run[i] if per else 0, k, j]


@_J
def _control_lane_rx(W, WG, rings, i, tick, k, frame, kind, motor_on, switch):
    """:func:`_control_lane` with the realism pack: lane i's sample by
    :func:`smctrack.engine.simulate._sample_rx` (its chain, parameters and rings, ``rings``
    of :func:`_ring_rows`, in ``W``); writes the actuator values after the arrival into the
    held inputs and those before it into ``before``; returns the sample's ``Signals``."""
    tp = gather_robot(W, _ROW.truep, i)
    D = gather_dist(W, _ROW.dist, i)
    ctrl = ControlParams(
        gather_kin_gains(W, _ROW.kin, i),
        _with_switch(_gains_of_lane(WG, i), float(switch)),
        gather_robot(W, _ROW.nomp, i),
        W[_ROW.tau_max * LANES + i],
    )
    fix = (
        W[_CROW.fix * LANES + i],
        W[(_CROW.fix + 1) * LANES + i],
        W[(_CROW.fix + 2) * LANES + i],
    )
    X, cs, ch, rec, before, after = _sample_rx(
        tick,
        gather_state(W, _ROW.x, i),
        gather_cstate(W, _ROW.cs, i),
        gather_ref_row(W, _ROW.ref, i),
        _dist_reduced(D.a0, D.a1, frame, tp),
        ctrl,
        PlantParams(tp, gather_motor(W, _ROW.motor, i)),
        kind,
        motor_on,
        RxStep(
            k,
            gather_chain(W, _CROW.chain, i),
            gather_noise(W, _ROW.noise, i),
            fix,
            (gather_sensing(W, _CROW.sen, i), gather_actuation(W, _CROW.act, i)),
            _lane_realism(W, rings, i),
        ),
    )
    _put(W, _ROW.x, i, X)
    _put(W, _ROW.cs, i, cs)
    _put(W, _ROW.hold, i, after)
    # (straight-line stores: _put's loop over the Chain's 18 items kept the lane loop scalar)
    strided_store(W, _CROW.chain * LANES + i, LANES, ch)  # type: ignore[call-arg]
    _put(W, _CROW.before, i, before)
    return rec


@_J
def _accumulate_est_lane(W, i, rec, wt):
    """Add sample ``rec`` to lane i's estimate metrics (``simulate._accumulate_est``); a lane
    that is no longer alive keeps them."""
    est = gather_est_acc(W, _CROW.est, i)
    nxt = _accumulate_est(est, rec, wt)
    alive = W[_ROW.alive * LANES + i] != 0.0
    for j in range(len(est)):
        W[(_CROW.est + j) * LANES + i] = nxt[j] if alive else est[j]


@_J
def _part_time(W, i, tk, h, n_sub, part):
    """(start, substep) of lane i's part ``part`` of the period [tk, tk + h] split at tk + f h
    (``chain.rk4_chain_hold``: part 0 [tk, tk + f h) in ``n_sub`` substeps, part 1 the rest:
    the whole period where f = 0).  Computed where it is used (a row of per-lane times read
    back through an array view kept the lane loops scalar)."""
    fh = W[(_CROW.act + _DF) * LANES + i] * h
    if part == 0:
        return tk, fh / n_sub
    return tk + fh, (h - fh) / n_sub


@_J
def _fill_dist_rx(W, PL, n_pulses, tk, h, n_sub, part, js, stage, slot):
    """:func:`_fill_dist` at the stage times of substep js of each lane's part ``part``
    (:func:`_part_time`)."""
    _prefer_wide_vectors()  # type: ignore[call-arg]  # an @intrinsic: numba passes typingctx
    r0 = (_ROW.dist + 2 * slot) * LANES
    for i in range(LANES):
        W[r0 + i] = 0.0
        W[r0 + LANES + i] = 0.0
    for p in range(n_pulses):
        b = 4 * p * LANES
        for i in range(LANES):
            ts, hs = _part_time(W, i, tk, h, n_sub, part)
            a, c = _pulse_value(
                _stage_time(ts, hs, i, js, stage),
                PL[b + i],
                PL[b + LANES + i],
                PL[b + 2 * LANES + i],
                PL[b + 3 * LANES + i],
            )
            W[r0 + i] += a
            W[r0 + LANES + i] += c


@_J
def _lane_inputs_rx(W, i, frame, part):
    """Lane i's held actuator values of part ``part`` (``before`` for part 0, else the new
    ones), ``Actuation``, plant and reduced disturbance at the stage times (a ``StageDist``)."""
    tp = gather_robot(W, _ROW.truep, i)
    D = gather_dist(W, _ROW.dist, i)
    # (a row chosen before the loads: a load under a branch keeps the lane loop scalar)
    held = gather_hold(W, _CROW.before if part == 0 else _ROW.hold, i)
    return (
        held,
        gather_actuation(W, _CROW.act, i),
        PlantParams(tp, gather_motor(W, _ROW.motor, i)),
        StageDist(
            _dist_reduced(D.a0, D.a1, frame, tp),
            _dist_reduced(D.b0, D.b1, frame, tp),
            _dist_reduced(D.c0, D.c1, frame, tp),
        ),
    )


@_J
def _fill_stages_rx(W, PL, n_pulses, tk, h, n_sub, part, js):
    """The disturbance at the three stage times of substep js of each lane's part."""
    _fill_dist_rx(W, PL, n_pulses, tk, h, n_sub, part, js, 0, 0)
    _fill_dist_rx(W, PL, n_pulses, tk, h, n_sub, part, js, 1, 1)
    _fill_dist_rx(W, PL, n_pulses, tk, h, n_sub, part, js, 2, 2)


@_J
def _segment_lanes(W, PL, n_pulses, tk, h, n_sub, frame, motor_on, part):
    """Part ``part`` of the period of every lane (:func:`_part_time`; ``chain._chain_segment``):
    ``n_sub`` RK4 substeps of ``chain.rk4_chain_torque`` (``rk4_chain_motor`` with a motor),
    the disturbance at the stage times.  A lane without a split (f = 0) keeps its state in
    part 0."""
    _prefer_wide_vectors()  # type: ignore[call-arg]  # an @intrinsic: numba passes typingctx
    for js in range(n_sub):
        _fill_stages_rx(W, PL, n_pulses, tk, h, n_sub, part, js)
        for i in range(LANES):
            X0 = gather_state(W, _ROW.x, i)
            held, act, plant, dist = _lane_inputs_rx(W, i, frame, part)
            hs = _part_time(W, i, tk, h, n_sub, part)[1]
            if motor_on:
                X = rk4_chain_motor(X0, held.v_r, held.v_l, hs, plant, dist, act)
            else:
                X = rk4_chain_torque(X0, held.tau_r, held.tau_l, hs, plant.robot, dist, act)
            _put(W, _ROW.x, i, X0 if part == 0 and not act.delay_fraction > 0.0 else X)


@_J
def _segment_lanes_rot(W, PL, n_pulses, tk, h, n_sub, frame, motor_on, part):
    """The fast path's :func:`_segment_lanes` (:data:`FAST_VARIANTS`): each torque-driven
    substep by :func:`~smctrack.engine.fastmath._rk4_chain_torque_rot` (one sincos), a lane
    whose angle steps were too large for it by ``chain.rk4_chain_torque`` after the vector
    loop (as :func:`_integrate_lanes_rot`)."""
    _prefer_wide_vectors()  # type: ignore[call-arg]  # an @intrinsic: numba passes typingctx
    redo = _lane_flags()  # an @intrinsic: a stack buffer of LANES doubles
    for js in range(n_sub):
        _fill_stages_rx(W, PL, n_pulses, tk, h, n_sub, part, js)
        n_redo = 0
        for i in range(LANES):
            X0 = gather_state(W, _ROW.x, i)
            held, act, plant, dist = _lane_inputs_rx(W, i, frame, part)
            hs = _part_time(W, i, tk, h, n_sub, part)[1]
            ok = True
            if motor_on:
                X = rk4_chain_motor(X0, held.v_r, held.v_l, hs, plant, dist, act)
            else:
                X, ok = _rk4_chain_torque_rot(
                    X0, held.tau_r, held.tau_l, hs, plant.robot, dist, act
                )
            keep = (part == 0 and not act.delay_fraction > 0.0) or not ok
            _put(W, _ROW.x, i, X0 if keep else X)
            redo[i] = 0.0 if ok else 1.0
            n_redo += not ok
        if n_redo > 0:
            for i in range(LANES):
                if redo[i] != 0.0:
                    X0 = gather_state(W, _ROW.x, i)
                    held, act, plant, dist = _lane_inputs_rx(W, i, frame, part)
                    hs = _part_time(W, i, tk, h, n_sub, part)[1]
                    X = rk4_chain_torque(X0, held.tau_r, held.tau_l, hs, plant.robot, dist, act)
                    skip = part == 0 and not act.delay_fraction > 0.0
                    _put(W, _ROW.x, i, X0 if skip else X)


@_J
def _integrate_lanes_rx(W, PL, n_pulses, tk, h, n_sub, frame, motor_on):
    """Integrate every lane over one period with the realism pack
    (``chain.rk4_chain_hold``): the part before the command's arrival at tk + f h where some
    lane has f > 0, then the rest."""
    _prefer_wide_vectors()  # type: ignore[call-arg]  # an @intrinsic: numba passes typingctx
    n_split = 0
    for i in range(LANES):
        n_split += W[(_CROW.act + _DF) * LANES + i] > 0.0
    if n_split > 0:
        _segment_lanes(W, PL, n_pulses, tk, h, n_sub, frame, motor_on, 0)
    _segment_lanes(W, PL, n_pulses, tk, h, n_sub, frame, motor_on, 1)


#: what the fast-math copy of a kernel (:func:`smctrack.engine.fastmath.fast_variant`) calls in
#: place of this module's functions of these names
FAST_VARIANTS = {"_integrate_lanes": _integrate_lanes_rot, "_segment_lanes": _segment_lanes_rot}


@njit(cache=True, error_model="numpy", nogil=True)
def _soa_setup(lo, hi, b):
    """The work buffer ``W`` of runs lo..hi-1 of the batch ``b`` (a ``BatchArrays``) at t0,
    their law gains ``WG`` (one row of LANES per gain: a buffer of its own, whose length is the
    law's), pulses ``PL`` (lanes inside) and the run of each lane (padding lanes repeat the
    block's first run)."""
    n = b.t.shape[0]
    n_real = hi - lo
    n_pulses = b.pulses.shape[1]
    W = np.zeros(N_ROWS * LANES)
    WG = np.zeros(N_GAINS * LANES)
    PL = np.empty(max(1, n_pulses) * 4 * LANES)
    run = np.empty(LANES, dtype=np.int64)
    for i in range(LANES):
        r = lo + i if i < n_real else lo
        run[i] = r
        _load_lane(W, WG, PL, i, r, b, n)
    return W, WG, PL, run


@njit(cache=True, error_model="numpy", nogil=True)
def _soa_finish(lo, hi, W, t, out):
    """Write the metric rows of runs lo..hi-1 from their accumulators in ``W`` into ``out``."""
    n = t.shape[0]
    dur = t[n - 1] - t[0]
    for i in range(hi - lo):
        kstop = int(W[_ROW.kstop * LANES + i])
        diverged = W[_ROW.alive * LANES + i] == 0.0
        _finish(gather_acc(W, _ROW.acc, i), dur, diverged, t[kstop], kstop + 1, out[lo + i])


@njit(cache=True, error_model="numpy", nogil=True)
def _soa_block(lo, hi, b, kind, frame, n_sub, state_bound, motor_on, switch, out):
    """Runs lo..hi-1 (at most LANES) of the batch ``b`` (a ``BatchArrays``; arguments as
    ``simulate._batch``); writes their metric rows into ``out``.  ``kind``, ``frame``,
    ``motor_on`` and the switching code ``switch`` (shared by the batch) are compile-time
    constants (:func:`soa_constants`): no lane computes the branches of the other laws."""
    numba.literally(kind)
    numba.literally(frame)
    numba.literally(motor_on)
    numba.literally(switch)
    _prefer_wide_vectors()  # type: ignore[call-arg]  # an @intrinsic: numba passes typingctx
    ideal = kind == KINEMATIC
    t, ref, noise = b.t, b.ref, b.noise
    n = t.shape[0]
    n_pulses = b.pulses.shape[1]
    W, WG, PL, run = _soa_setup(lo, hi, b)
    for k in range(n):
        h = _period(t, k)
        hs = h / n_sub
        tick = Tick(t[k], h, t[k] - t[0], k == 0, k + 1 == n)
        held = k + 1 < n
        wt, hk = _weights(t, k)
        _sample_rows(W, ref, noise, run, k)
        _fill_dist(W, PL, n_pulses, t[k], hs, 0, 0, 0)
        for i in range(LANES):  # control, then the metrics of the sample
            rec = _control_lane(W, WG, i, tick, frame, kind, motor_on, switch)
            _accumulate_lane(W, i, rec, wt, hk, k, held, motor_on)
        if not held:
            break
        _integrate_lanes(W, PL, n_pulses, t[k], hs, n_sub, frame, motor_on, ideal)
        if _check_divergence(W, state_bound, k) == 0:
            break
    _soa_finish(lo, hi, W, t, out)


@njit(cache=True, error_model="numpy", nogil=True)
def _soa_setup_rx(lo, hi, b, rz):
    """:func:`_soa_setup` for :func:`_soa_block_rx`: its work buffer ``W`` (:data:`RX_WORK`,
    then the ring buffers, :func:`_ring_rows`) with each lane's ``chain.chain_start``,
    ``[sensing]`` and ``[actuation]`` too."""
    n = b.t.shape[0]
    n_real = hi - lo
    n_pulses = b.pulses.shape[1]
    m0, lm, c0, lc = _ring_rows(rz)
    W = np.zeros((c0 + _CMD * lc) * LANES)
    WG = np.zeros(N_GAINS * LANES)
    PL = np.empty(max(1, n_pulses) * 4 * LANES)
    run = np.empty(LANES, dtype=np.int64)
    for i in range(LANES):
        r = lo + i if i < n_real else lo
        run[i] = r
        _load_lane(W, WG, PL, i, r, b, n)
        _put(W, _CROW.chain, i, chain_start(pack_state(b.x0[r])))
        _put(W, _CROW.sen, i, pack_sensing(rz.sensing[r]))
        _put(W, _CROW.act, i, pack_actuation(rz.actuation[r]))
    return W, WG, PL, run


@njit(cache=True, error_model="numpy", nogil=True)
def _soa_finish_rx(lo, hi, W, t, out):
    """:func:`_soa_finish` with the realism pack's metrics (``simulate._finish_est``)."""
    n = t.shape[0]
    dur = t[n - 1] - t[0]
    for i in range(hi - lo):
        kstop = int(W[_ROW.kstop * LANES + i])
        diverged = W[_ROW.alive * LANES + i] == 0.0
        acc, est = gather_acc(W, _ROW.acc, i), gather_est_acc(W, _CROW.est, i)
        _finish_est(acc, est, dur, diverged, t[kstop], kstop + 1, out[lo + i])


@njit(cache=True, error_model="numpy", nogil=True)
def _soa_block_rx(lo, hi, brz, kind, frame, n_sub, state_bound, motor_on, switch, out):
    """:func:`_soa_block` with the realism pack: ``brz`` = (the ``BatchArrays``, its
    :class:`~smctrack.kernel.layouts.BatchRealism`); each sample by
    ``simulate._sample_rx`` and the period by ``chain.rk4_chain_hold`` (the kinematic-only
    baseline as without the pack), as the per-run kernel ``simulate._batch_rx`` does, bit for
    bit.  A kernel of its own (the compile-time constants at the same positions), so that
    :func:`_soa_block` stays what it is without the pack."""
    numba.literally(kind)
    numba.literally(frame)
    numba.literally(motor_on)
    numba.literally(switch)
    _prefer_wide_vectors()  # type: ignore[call-arg]  # an @intrinsic: numba passes typingctx
    b, rz = brz
    ideal = kind == KINEMATIC
    t, ref, noise = b.t, b.ref, b.noise
    n = t.shape[0]
    n_pulses = b.pulses.shape[1]
    W, WG, PL, run = _soa_setup_rx(lo, hi, b, rz)
    rings = _ring_rows(rz)
    for k in range(n):
        h = _period(t, k)
        hs = h / n_sub
        tick = Tick(t[k], h, t[k] - t[0], k == 0, k + 1 == n)
        held = k + 1 < n
        wt, hk = _weights(t, k)
        _sample_rows(W, ref, noise, run, k)
        _fix_rows(W, rz.fixes, run, k)
        _fill_dist(W, PL, n_pulses, t[k], hs, 0, 0, 0)
        for i in range(LANES):  # control, then the metrics of the sample
            rec = _control_lane_rx(W, WG, rings, i, tick, k, frame, kind, motor_on, switch)
            _accumulate_lane(W, i, rec, wt, hk, k, held, motor_on)
            _accumulate_est_lane(W, i, rec, wt)
        if not held:
            break
        if ideal:  # V = V_d: no actuator acts
            _integrate_lanes(W, PL, n_pulses, t[k], hs, n_sub, frame, motor_on, True)
        else:
            _integrate_lanes_rx(W, PL, n_pulses, t[k], h, n_sub, frame, motor_on)
        if _check_divergence(W, state_bound, k) == 0:
            break
    _soa_finish_rx(lo, hi, W, t, out)


#: the arguments of :func:`_soa_block` that are compile-time constants
_LITERALS = ("kind", "frame", "motor_on", "switch")
_POSITION = {name: i for i, name in enumerate(inspect.signature(_soa_block.py_func).parameters)}


def soa_constants(kind: int, frame: int, motor_on: bool, switch: int) -> dict[int, object]:
    """The compile-time constants of one :func:`_soa_block` specialisation, by argument
    position (what ``numba`` keys the specialisation on)."""
    values = {"kind": kind, "frame": frame, "motor_on": motor_on, "switch": switch}
    return {_POSITION[name]: values[name] for name in _LITERALS}


def _specialised(constants: dict, kernel=_soa_block):
    """The compiled entry point of ``kernel`` (_soa_block, or its copy linked to a registered
    law) for these constants (None before the first call).

    Calling the dispatcher with ``literally`` arguments re-runs type inference on every call
    (~0.2 s); the entry point of the matching overload is called directly instead.

    The overloads are walked by key and then indexed: iterating an ``OrderedDict``'s items
    hashes each key a second time inside ``PyDict_GetItem``, which swallows an exception raised
    in the key's Python ``__hash__`` (numba types have one) and reports a ``KeyError`` instead,
    so a Ctrl-C or SIGTERM landing there crashed a sweep with exit status 1 (seen in CI)."""
    overloads = kernel.overloads
    for sig in list(overloads):
        if all(getattr(sig[i], "literal_value", None) == v for i, v in constants.items()):
            return overloads[sig].entry_point
    return None


#: layout of the array arguments of the batch kernels (``simulate._batch`` and
#: :func:`_soa_block`): R runs, n samples, p pulses (``ref`` and ``noise`` below)
BATCH_LAYOUT = {
    "x0": ("R", STATE.size),
    "t": ("n",),
    "truep": ("R", ROBOT.size),
    "nomp": ("R", ROBOT.size),
    "kin": ("R", KIN_GAINS.size),
    "g": ("R", N_GAINS),
    "pulses": ("R", "p", 4),
    "tau_max": ("R",),
    "motor": ("R", MOTOR.size),
}


def check_batch_arrays(a: dict, out: np.ndarray, n_gains: int = N_GAINS) -> None:
    """Check :func:`smctrack.engine.batch.batch_arrays` output ``a`` and the result ``out`` against
    the batch kernels' layout (:data:`BATCH_LAYOUT`; ``ref`` (1 or R, n, 11), ``noise``
    (1 or R, n or 0, 5), ``out`` (R, len(BATCH_COLUMNS)), R >= 1; ``g`` (R, ``n_gains``)):
    ``ValueError`` naming the first argument that does not match."""
    dims: dict[str, int] = {}
    for name, shape in {**BATCH_LAYOUT, "g": ("R", n_gains)}.items():
        check_array(name, a[name], shape, dims)
    R, n = dims["R"], dims["n"]
    if R < 1:
        raise ValueError("x0: expected shape (R, 7) with R >= 1 runs, got shape (0, 7)")
    check_array("out", out, (R, len(BATCH_COLUMNS)))
    w = REF_ROW.size
    m = check_array("ref", a["ref"], ("m", n, w))["m"]
    if m not in (1, R):
        raise ValueError(
            f"ref: expected shape (1, {n}, {w}) or ({R}, {n}, {w}), got shape {a['ref'].shape}"
        )
    q = check_array("noise", a["noise"], ("q", "k", NOISE.size))
    if q["q"] not in (1, R) or q["k"] not in (0, n):
        raise ValueError(
            f"noise: expected shape (1 or {R}, 0 or {n}, {NOISE.size}), got shape "
            f"{a['noise'].shape}"
        )


def run_soa(
    a: dict, out: np.ndarray, threads: int | None = None, precision: str = "exact"
) -> np.ndarray:
    """Run the batch of :func:`smctrack.engine.batch.batch_arrays` output ``a`` into ``out``
    (R, len(BATCH_COLUMNS)), blocks of LANES spread over ``threads`` (default: all cores).
    The arrays are checked first (:func:`check_batch_arrays`).  A law registered at run time
    runs the kernel relinked to it (:meth:`~smctrack.control.registry.LawRegistry.kernel`);
    ``precision="fast"`` its fast-math variant (:func:`smctrack.engine.fastmath.fast_variant`)."""
    check_precision(precision)
    kind, frame = int(a["kind"]), int(a["frame"])
    spec = CONTROLLERS.of_code(kind)
    check_batch_arrays(a, out, spec.n_gains)
    rz = a.get("realism")  # a BatchRealism where a run has the realism pack on
    soa = spec.kernel(_soa_block if rz is None else _soa_block_rx)
    if precision == "fast":
        soa = fast_variant(soa)
    R = a["x0"].shape[0]
    motor_on = bool(np.any(a["motor"][:, MOTOR["on"]] != 0.0))
    at = G_SWITCH if spec.builtin else spec.switch_index
    switch = 0 if at is None else int(a["g"][0, at])
    if at is not None and np.any(a["g"][:, at] != switch):
        raise ValueError("switching: must be the same for every run of a batch")
    threads = threads or len(os.sched_getaffinity(0))
    b = BatchArrays.of(a)
    args = (
        b if rz is None else (b, rz),  # the pack's kernel takes the pair
        kind,
        frame,
        int(a["n_sub"]),
        float(a["state_bound"]),
        motor_on,
        switch,
        out,
    )
    constants = soa_constants(kind, frame, motor_on, switch)
    starts = range(0, R, LANES)
    kernel = _specialised(constants, soa)
    if kernel is None:  # first use: compile (or load from the cache) on the first block
        soa(0, min(LANES, R), *args)
        kernel = _specialised(constants, soa)
        starts = starts[1:]

    def block(lo):
        kernel(lo, min(lo + LANES, R), *args)

    if threads <= 1 or len(starts) <= 1:
        for lo in starts:
            block(lo)
    else:
        with ThreadPoolExecutor(min(threads, len(starts))) as pool:
            list(pool.map(block, starts))
    return out

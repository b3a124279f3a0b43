"""Structure-of-arrays batch kernel: the loop across robots is the inner loop, so it vectorises.

Robots are processed in blocks of :data:`LANES`.  A block's state lives in one flat work buffer
``W`` with one row per quantity (``W[row * LANES + lane]``: x of 16 robots, then y of 16 robots,
...), and every sample of the closed loop is a few short loops over the lanes:

1. the reference and noise rows of the sample are copied into the buffer;
2. the disturbance pulses are evaluated at the sample time (pulse loop outside, lanes inside);
3. control: :func:`smctrack.simulate._sample` for each lane, then the metric accumulators
   (:func:`smctrack.simulate._accumulate`);
4. for each RK4 substep: the disturbance at the stage times, then
   :func:`smctrack.simulate._substep` for each lane;
5. the divergence check (a diverged lane keeps running, its metrics are frozen).

The lane loops call the very same compiled pieces as the single-run kernel (the physics is
written once), inlined by LLVM; with branch-free elementary functions (:mod:`smctrack.engine.vmath`)
and the controller kind and actuator compiled in as constants (``numba.literally``) LLVM turns
each lane loop into SIMD instructions.  Blocks run on all cores (threads; the kernel releases
the GIL).  Results equal the one-robot-per-thread kernel (``simulate._batch``) bit for bit.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numba
import numpy as np
from numba import njit, types
from numba.extending import intrinsic

from ..control.controller import N_CSTATE, _init_cstate
from ..control.smc import CONTROLLERS, G_SWITCH, KINEMATIC, N_GAINS
from ..model.disturbance import _pulse_value
from ..model.robot import N_ROBOT, _wheel_to_reduced
from ..simulate import (
    BATCH_COLUMNS,
    N_ACC,
    _accumulate,
    _dist_reduced,
    _diverged,
    _finish,
    _period,
    _sample,
    _substep,
    _weights,
)
from .shapes import check_array
from .tuples import strided_tuple, tuple_with

__all__ = ["LANES", "run_soa", "check_batch_arrays", "BATCH_LAYOUT"]

#: robots per block (one SIMD loop runs over them)
LANES = 16

# rows of the work buffer
R_X = 0  # 7: x, y, phi, u, w, i_r, i_l
R_CS = R_X + 7  # 7: controller state
R_ACC = R_CS + N_CSTATE  # N_ACC: metric accumulators
R_HOLD = R_ACC + N_ACC  # 4: held tau_r, tau_l, v_r, v_l
R_DIST = R_HOLD + 4  # 6: pulses (their own frame) at t_s, t_s + hs/2, t_s + hs
R_REF = R_DIST + 6  # 11: reference row
R_NZ = R_REF + 11  # 5: measurement noise row
R_TP = R_NZ + 5  # N_ROBOT: true robot
R_NP = R_TP + N_ROBOT  # N_ROBOT: nominal robot
R_KP = R_NP + N_ROBOT  # 6: kinematic gains
R_MOT = R_KP + 6  # 8: motor (the law's gains have their own buffer, of N_GAINS rows)
R_TMAX = R_MOT + 8  # torque limit
R_ALIVE = R_TMAX + 1  # 1.0 until the lane diverges
R_KSTOP = R_ALIVE + 1  # index of the last accumulated sample
N_ROWS = R_KSTOP + 1

_J = njit(cache=True, error_model="numpy", forceinline=True)


@intrinsic
def _prefer_wide_vectors(typingctx):
    """Let LLVM use the widest vectors the CPU has in the calling function (AVX-512: 8 robots
    per instruction).  LLVM's default on Intel server cores is 256 bits, a tuning choice for
    code that mixes vector and scalar work; the lane loops are nothing but vector work."""
    sig = types.void()

    def codegen(context, builder, signature, args):
        # a key="value" attribute, which llvmlite's attribute set does not list
        set.add(builder.function.attributes, '"prefer-vector-width"="512"')
        return context.get_dummy_value()

    return sig, codegen


@_J
def _g5(W, row, i):
    b = row * LANES + i
    return W[b], W[b + LANES], W[b + 2 * LANES], W[b + 3 * LANES], W[b + 4 * LANES]


@_J
def _g6(W, row, i):
    return _g5(W, row, i) + (W[(row + 5) * LANES + i],)


@_J
def _g7(W, row, i):
    return _g6(W, row, i) + (W[(row + 6) * LANES + i],)


@_J
def _g8(W, row, i):
    return _g7(W, row, i) + (W[(row + 7) * LANES + i],)


@_J
def _g10(W, row, i):
    return _g5(W, row, i) + _g5(W, row + 5, i)


@_J
def _g11(W, row, i):
    return _g6(W, row, i) + _g5(W, row + 6, i)


@_J
def _with_switch(g, code):
    """Gains with the switching code (at ``G_SWITCH``) replaced by the compile-time ``code``."""
    return tuple_with(g, G_SWITCH, code)  # type: ignore[call-arg]  # an @intrinsic


@_J
def _put(W, row, i, values):
    for j in range(len(values)):
        W[(row + j) * LANES + i] = values[j]


@_J
def _fill_dist(W, PL, n_pulses, ts, slot):
    """Pulses of every lane at time ts into the disturbance slot (0, 1, 2)."""
    r0 = (R_DIST + 2 * slot) * LANES
    for i in range(LANES):
        W[r0 + i] = 0.0
        W[r0 + LANES + i] = 0.0
    for p in range(n_pulses):
        b = 4 * p * LANES
        for i in range(LANES):
            a, c = _pulse_value(
                ts, PL[b + i], PL[b + LANES + i], PL[b + 2 * LANES + i], PL[b + 3 * LANES + i]
            )
            W[r0 + i] += a
            W[r0 + LANES + i] += c


@njit(cache=True, error_model="numpy", nogil=True)
def _soa_block(
    lo,
    hi,
    x0,
    t,
    ref,
    truep,
    nomp,
    kp,
    kind,
    g,
    pulses,
    frame,
    n_sub,
    tau_max,
    state_bound,
    motor,
    noise,
    motor_on,
    switch,
    out,
):
    """Runs lo..hi-1 (at most LANES) of a batch (arguments as ``simulate._batch``); writes
    their metric rows into ``out``.  ``kind``, ``frame``, ``motor_on`` and the switching code
    ``switch`` (shared by the batch) are compile-time constants: no lane computes the branches
    of the other laws."""
    numba.literally(kind)
    numba.literally(frame)
    numba.literally(motor_on)
    numba.literally(switch)
    _prefer_wide_vectors()  # type: ignore[call-arg]  # an @intrinsic: numba passes typingctx
    ideal = kind == KINEMATIC
    n = t.shape[0]
    n_real = hi - lo
    n_pulses = pulses.shape[1]
    W = np.zeros(N_ROWS * LANES)
    WG = np.zeros(N_GAINS * LANES)  # the law's gains, one row per gain
    PL = np.empty(max(1, n_pulses) * 4 * LANES)
    run = np.empty(LANES, dtype=np.int64)
    for i in range(LANES):  # padding lanes repeat the block's first run
        r = lo + i if i < n_real else lo
        run[i] = r
        _put(W, R_X, i, (x0[r, 0], x0[r, 1], x0[r, 2], x0[r, 3], x0[r, 4], x0[r, 5], x0[r, 6]))
        _put(W, R_CS, i, _init_cstate(kp[r]))
        for j in range(N_ROBOT):
            W[(R_TP + j) * LANES + i] = truep[r, j]
            W[(R_NP + j) * LANES + i] = nomp[r, j]
        for j in range(6):
            W[(R_KP + j) * LANES + i] = kp[r, j]
        for j in range(N_GAINS):
            WG[j * LANES + i] = g[r, j]
        for j in range(8):
            W[(R_MOT + j) * LANES + i] = motor[r, j]
        W[R_TMAX * LANES + i] = tau_max[r]
        W[R_ALIVE * LANES + i] = 1.0
        W[R_KSTOP * LANES + i] = n - 1
        for p in range(n_pulses):
            for c in range(4):
                PL[(4 * p + c) * LANES + i] = pulses[r, p, c]
    per_ref = ref.shape[0] > 1
    per_noise = noise.shape[0] > 1
    has_noise = noise.shape[1] > 0
    for k in range(n):
        h = _period(t, k)
        hs = h / n_sub
        t_rel = t[k] - t[0]
        first = k == 0
        held = k + 1 < n
        wt, hk = _weights(t, k)
        for j in range(11):  # this sample's reference (and noise) rows
            if per_ref:
                for i in range(LANES):
                    W[(R_REF + j) * LANES + i] = ref[run[i], k, j]
            else:
                v = ref[0, k, j]
                for i in range(LANES):
                    W[(R_REF + j) * LANES + i] = v
        if has_noise:
            for j in range(5):
                for i in range(LANES):
                    W[(R_NZ + j) * LANES + i] = noise[run[i] if per_noise else 0, k, j]
        _fill_dist(W, PL, n_pulses, t[k], 0)
        for i in range(LANES):  # control
            tp = _g10(W, R_TP, i)
            mt = _g8(W, R_MOT, i)
            tmax = W[R_TMAX * LANES + i]
            d0, d1 = _dist_reduced(W[R_DIST * LANES + i], W[(R_DIST + 1) * LANES + i], frame, tp)
            gl = _with_switch(strided_tuple(WG, i, LANES, N_GAINS), float(switch))
            X, cs, rec, tr, tl, vr, vl = _sample(
                t_rel,
                h,
                first,
                _g7(W, R_X, i),
                _g7(W, R_CS, i),
                _g11(W, R_REF, i),
                _g5(W, R_NZ, i),
                d0,
                d1,
                tp,
                _g10(W, R_NP, i),
                _g6(W, R_KP, i),
                kind,
                gl,
                tmax,
                mt,
                motor_on,
            )
            acc = _g11(W, R_ACC, i)
            nxt = _accumulate(acc, rec, wt, hk, k, held, tmax, motor_on, mt[6])
            alive = W[R_ALIVE * LANES + i] != 0.0
            for j in range(N_ACC):
                W[(R_ACC + j) * LANES + i] = nxt[j] if alive else acc[j]
            _put(W, R_X, i, X)
            _put(W, R_CS, i, cs)
            _put(W, R_HOLD, i, (tr, tl, vr, vl))
        if not held:
            break
        for js in range(n_sub):  # integrate to t_{k+1}
            ts = t[k] + js * hs
            if js > 0:
                _fill_dist(W, PL, n_pulses, ts, 0)
            _fill_dist(W, PL, n_pulses, ts + 0.5 * hs, 1)
            _fill_dist(W, PL, n_pulses, ts + hs, 2)
            for i in range(LANES):
                tp = _g10(W, R_TP, i)
                D = _g6(W, R_DIST, i)
                fb, tb = _wheel_to_reduced(W[R_HOLD * LANES + i], W[(R_HOLD + 1) * LANES + i], tp)
                X = _substep(
                    _g7(W, R_X, i),
                    fb,
                    tb,
                    W[(R_HOLD + 2) * LANES + i],
                    W[(R_HOLD + 3) * LANES + i],
                    hs,
                    tp,
                    _dist_reduced(D[0], D[1], frame, tp),
                    _dist_reduced(D[2], D[3], frame, tp),
                    _dist_reduced(D[4], D[5], frame, tp),
                    _g8(W, R_MOT, i),
                    motor_on,
                    ideal,
                )
                _put(W, R_X, i, X)
        n_alive = 0
        for i in range(LANES):  # divergence: freeze the lane's metrics
            alive = W[R_ALIVE * LANES + i] != 0.0
            if alive and _diverged(_g7(W, R_X, i), state_bound):
                W[R_ALIVE * LANES + i] = 0.0
                W[R_KSTOP * LANES + i] = k
            else:
                n_alive += alive
        if n_alive == 0:
            break
    dur = t[n - 1] - t[0]
    for i in range(n_real):
        kstop = int(W[R_KSTOP * LANES + i])
        _finish(
            _g11(W, R_ACC, i), dur, W[R_ALIVE * LANES + i] == 0.0, t[kstop], kstop + 1, out[lo + i]
        )


def _specialised(constants: dict, kernel=_soa_block):
    """The compiled entry point of ``kernel`` (_soa_block, or its copy linked to a registered
    law) for these constants (None before the first call).

    Calling the dispatcher with ``literally`` arguments re-runs type inference on every call
    (~0.2 s); the entry point of the matching overload is called directly instead."""
    for sig, cres in kernel.overloads.items():
        if all(getattr(sig[i], "literal_value", None) == v for i, v in constants.items()):
            return cres.entry_point
    return None


#: layout of the array arguments of the batch kernels (``simulate._batch`` and
#: :func:`_soa_block`): R runs, n samples, p pulses (``ref`` and ``noise`` below)
BATCH_LAYOUT = {
    "x0": ("R", 7),
    "t": ("n",),
    "truep": ("R", N_ROBOT),
    "nomp": ("R", N_ROBOT),
    "kp": ("R", 6),
    "g": ("R", N_GAINS),
    "pulses": ("R", "p", 4),
    "tau_max": ("R",),
    "motor": ("R", 8),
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
    m = check_array("ref", a["ref"], ("m", n, 11))["m"]
    if m not in (1, R):
        raise ValueError(
            f"ref: expected shape (1, {n}, 11) or ({R}, {n}, 11), got shape {a['ref'].shape}"
        )
    q = check_array("noise", a["noise"], ("q", "k", 5))
    if q["q"] not in (1, R) or q["k"] not in (0, n):
        raise ValueError(
            f"noise: expected shape (1 or {R}, 0 or {n}, 5), got shape {a['noise'].shape}"
        )


def run_soa(a: dict, out: np.ndarray, threads: int | None = None) -> np.ndarray:
    """Run the batch of :func:`smctrack.engine.batch.batch_arrays` output ``a`` into ``out``
    (R, len(BATCH_COLUMNS)), blocks of LANES spread over ``threads`` (default: all cores).
    The arrays are checked first (:func:`check_batch_arrays`).  A law registered at run time
    runs the kernel relinked to it (:meth:`~smctrack.control.registry.LawRegistry.kernel`)."""
    kind, frame = int(a["kind"]), int(a["frame"])
    spec = CONTROLLERS.of_code(kind)
    n_gains = N_GAINS if spec.builtin else a["g"].shape[-1]
    check_batch_arrays(a, out, n_gains)
    soa = _soa_block if spec.builtin else CONTROLLERS.kernel(spec.name, _soa_block, n_gains)
    R = a["x0"].shape[0]
    motor_on = bool(np.any(a["motor"][:, 0] != 0.0))
    at = G_SWITCH if spec.builtin else spec.switch_index
    switch = 0 if at is None else int(a["g"][0, at])
    if at is not None and np.any(a["g"][:, at] != switch):
        raise ValueError("switching: must be the same for every run of a batch")
    threads = threads or len(os.sched_getaffinity(0))
    args = (
        a["x0"],
        a["t"],
        a["ref"],
        a["truep"],
        a["nomp"],
        a["kp"],
        kind,
        a["g"],
        a["pulses"],
        frame,
        int(a["n_sub"]),
        a["tau_max"],
        float(a["state_bound"]),
        a["motor"],
        a["noise"],
        motor_on,
        switch,
        out,
    )
    constants = {8: kind, 11: frame, 17: motor_on, 18: switch}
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

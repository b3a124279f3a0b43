"""A/B of structural levers of the fast-math batch path, each against the fast path as it is.

    python benchmarks/fast_levers.py [--runs 200] [--rounds 7] [--threads 1] [LEVER ...]

Each lever is a copy of the fast SoA kernel (``fastmath._rebuilt(..., cache=False)``) with more
module globals replaced (:data:`LEVERS`); every copy, the baseline included, is compiled afresh
in this process and timed interleaved with it (A B A B ..., the order alternating by round) on
the same arrays (paper scenario, TNTSM, platform mass 1.0-1.4x).  Printed for each: best and
median M robot-steps/s, the speed-up over the baseline per round (the baseline's time over the
lever's: min / median / max) and the largest relative metric difference against the exact
kernel on the same runs.  ``no-rotate`` is the fast path before ``f97ddaa`` (four sincos per RK4
substep); the others are experiments, not kept (docs/results.md, "precision=fast").
"""

from __future__ import annotations

import argparse
import inspect
import statistics
import time

import numpy as np
from numba import njit, types
from numba.extending import intrinsic

import smctrack as st
from smctrack.control import smc
from smctrack.engine import fastmath
from smctrack.engine import soa as soa_mod
from smctrack.engine.batch import batch_arrays
from smctrack.engine.simulate import BATCH_COLUMNS
from smctrack.engine.soa import _soa_block, run_soa
from smctrack.kernel import layouts, numba_compat


def _in_soa(src: str, name: str, module=soa_mod):
    """A compiled function of ``src`` seeing ``module``'s globals (engine/soa.py's by default;
    an experiment)."""
    env = dict(vars(module))
    exec(src, env)
    return njit(error_model="numpy", forceinline=True)(env[name])


def _law_without_division():
    """smc._surface_term with |e| / |e|^alpha replaced by a product (results wrong: what that
    division costs at most)."""
    src = inspect.getsource(smc._surface_term.py_func).split("\n", 1)[1]  # no decorator
    src = src.replace("q = ae / pa if", "q = ae * pa if")
    assert "ae * pa" in src
    return {"_surface_term": _in_soa(src, "_surface_term", smc)}


_FILL_RT = """
def _fill_dist_rt(W, PL, n_pulses, tk, hs, js, stage, slot):
    _prefer_wide_vectors()
    nl = PL.size // (4 * max(1, n_pulses))  # == LANES, but not known to LLVM
    r0 = (_ROW.dist + 2 * slot) * LANES
    for i in range(nl):
        W[r0 + i] = 0.0
        W[r0 + LANES + i] = 0.0
    for p in range(n_pulses):
        b = 4 * p * LANES
        for i in range(nl):
            a, c = _pulse_value(
                _stage_time(tk, hs, i, js, stage),
                PL[b + i],
                PL[b + LANES + i],
                PL[b + 2 * LANES + i],
                PL[b + 3 * LANES + i],
            )
            W[r0 + i] += a
            W[r0 + LANES + i] += c
"""

_NO_PULSES = """
def _fill_dist_none(W, PL, n_pulses, tk, hs, js, stage, slot):
    _prefer_wide_vectors()
    r0 = (_ROW.dist + 2 * slot) * LANES
    for i in range(LANES):
        W[r0 + i] = 0.0
        W[r0 + LANES + i] = 0.0
"""


@intrinsic
def _prefer_256(typingctx):
    """LLVM's 256-bit vectors (4 lanes of double) in the calling function."""

    def codegen(context, builder, signature, args):
        numba_compat.add_function_attribute(builder.function, '"prefer-vector-width"="256"')
        return context.get_dummy_value()

    return types.void(), codegen


_ROWS_BCAST = """
def _sample_rows_bcast(W, ref, noise, run, k):
    _prefer_wide_vectors()
    per_ref = ref.shape[0] > 1
    per_noise = noise.shape[0] > 1
    for j in range(_N_REF):
        if per_ref:
            for i in range(LANES):
                W[(_ROW.ref + j) * LANES + i] = ref[run[i], _lane(k, i), j]
        else:
            v = ref[0, k, j]
            for i in range(LANES):
                W[(_ROW.ref + j) * LANES + i] = v
    if noise.shape[1] > 0:
        for j in range(_N_NOISE):
            for i in range(LANES):
                W[(_ROW.noise + j) * LANES + i] = noise[run[i] if per_noise else 0, _lane(k, i), j]
"""


def _lanes(n_lanes: int) -> dict:
    """LANES and the work buffer's gathers (whose stride is a closure constant) for n_lanes."""
    out: dict = {"LANES": n_lanes}
    for name, fn in vars(soa_mod).items():
        if name.startswith("gather_"):
            cells = dict(zip(fn.py_func.__code__.co_freevars, fn.py_func.__closure__, strict=True))
            out[name] = layouts._gatherer(
                cells["cls"].cell_contents, cells["n"].cell_contents, n_lanes
            )
    return out


#: name -> (the globals a lever replaces on top of the fast path's, fastmath.fast_overrides;
#: the functions it keeps where the fast path calls their FAST_VARIANTS)
LEVERS: dict[str, tuple[dict, tuple]] = {
    # the fast path before f97ddaa: four fsincos per RK4 substep
    "no-rotate": ({}, (soa_mod._integrate_lanes,)),
    # the pulse loop with a trip count LLVM does not know (vectorised, not unrolled)
    "fill-rt": ({"_fill_dist": _in_soa(_FILL_RT, "_fill_dist_rt")}, ()),
    # no disturbance pulses at all (results wrong: what the pulse loops cost at most)
    "no-pulses": ({"_fill_dist": _in_soa(_NO_PULSES, "_fill_dist_none")}, ()),
    # the law's |e| / |e|^alpha as a product (results wrong: what those divisions cost at most)
    "law-no-division": (_law_without_division(), ()),
    # the shared reference row read once per row, then stored to every lane
    "rows-bcast": ({"_sample_rows": _in_soa(_ROWS_BCAST, "_sample_rows_bcast")}, ()),
    # other block widths (the work buffer's gathers included)
    "lanes8": (_lanes(8), ()),
    "lanes32": (_lanes(32), ()),
    # 256-bit vectors (ymm) instead of AVX-512's 512
    "ymm": ({"_prefer_wide_vectors": _prefer_256}, ()),
}


def _rel(a, b):
    same = (a == b) | (np.isnan(a) & np.isnan(b))
    d = np.abs(a - b) / np.maximum(np.abs(b), np.finfo(float).tiny)
    return float(np.where(same, 0.0, d).max())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("levers", nargs="*", default=list(LEVERS))
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    setup = st.builtin_scenario("paper").setups(["tntsm"])[0]
    ref = setup.reference_samples()
    n = args.runs
    setups = [
        st.Setup(**{**setup.__dict__, "uncertainty": st.Uncertainty(m_c=1.0 + 0.4 * i / n)})
        for i in range(n)
    ]
    a = batch_arrays(setups, ref)
    steps = n * (ref.t.size - 1)
    fm = fastmath.fast_overrides("poly")
    kernels = {"fast": fastmath._rebuilt(_soa_block, fm, "lever0", cache=False)}
    for i, name in enumerate(args.levers):
        extra, kept = LEVERS[name]
        kernels[name] = fastmath._rebuilt(
            _soa_block, {**fm, **extra}, f"lever{i + 1}", cache=False, kept=kept
        )

    def runner(kernel, lanes):
        def run():
            old = soa_mod._soa_block, soa_mod.LANES
            soa_mod._soa_block, soa_mod.LANES = kernel, lanes
            try:
                return run_soa(a, np.empty((n, len(BATCH_COLUMNS))), args.threads)
            finally:
                soa_mod._soa_block, soa_mod.LANES = old

        return run

    fns = {
        k: runner(v, LEVERS[k][0].get("LANES", soa_mod.LANES) if k in LEVERS else soa_mod.LANES)
        for k, v in kernels.items()
    }
    exact = run_soa(a, np.empty((n, len(BATCH_COLUMNS))), args.threads)
    diff = {}
    for k, f in fns.items():
        t0 = time.perf_counter()
        diff[k] = _rel(f(), exact)
        print(f"{k}: compiled in {time.perf_counter() - t0:.1f} s", flush=True)
    times: dict[str, list[float]] = {k: [] for k in fns}
    order = list(fns)
    for r in range(args.rounds):
        for k in order if r % 2 == 0 else order[::-1]:
            t0 = time.perf_counter()
            fns[k]()
            times[k].append(time.perf_counter() - t0)
    print(f"\n{n} paper runs (TNTSM), {args.threads} thread(s), {args.rounds} interleaved rounds")
    for k, v in times.items():
        ratios = [b / x for b, x in zip(times["fast"], v, strict=True)]
        print(
            f"{k:14s} best {steps / min(v) / 1e6:6.2f} / median "
            f"{steps / statistics.median(v) / 1e6:6.2f} M robot-steps/s; speed-up over fast "
            f"min {min(ratios):.3f} / median {statistics.median(ratios):.3f} / max "
            f"{max(ratios):.3f}; "
            f"metric difference vs exact {diff[k]:.1e}"
        )


if __name__ == "__main__":
    main()

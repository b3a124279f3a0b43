"""Where the SoA batch kernel's time goes: the cost of each elementary function per robot-step.

    python benchmarks/profile_soa.py [--runs 200] [--rounds 5] [--threads 1]

perf is not available here, so each function is timed by difference: a copy of the kernel in
which one function is computed twice (the second call on an argument LLVM cannot prove equal
to the first, ``x + 1e-300 f(x)``, which rounds back to ``x``; the metrics are checked to stay
the same: bit for bit for the exact kernel, within 1e-10 for the fast one, whose contraction
into FMAs may differ between copies) runs beside the plain copy, interleaved (A B A B ...);
the extra time per robot-step is that function's share.  For the exact kernel (vmath) and the
fast one (``precision="fast"``, engine/fastmath.py).  Paper scenario, TNTSM: per robot-step
8 sincos (controller 2, kinematic 1, sample 1, RK4 4; the fast kernel's RK4 computes 1 and
rotates it for the other stages, fastmath._rk4_torque_rot), 2 pow (each an exp and a log) and
2 exp; "2x vexp" doubles the exp inside pow too.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from numba import njit

import smctrack as st
from smctrack.control.smc import N_GAINS
from smctrack.engine import fastmath
from smctrack.engine.batch import batch_arrays
from smctrack.engine.simulate import BATCH_COLUMNS
from smctrack.engine.soa import _soa_block, run_soa
from smctrack.kernel.relink import relinked
from smctrack.kernel.vmath import vexp, vpow, vsincos

_J = njit(error_model="numpy", forceinline=True)


def doubled(sincos, pow_, exp_):
    """Versions of the three functions that compute their value twice."""

    @_J
    def sc2(x):
        s, c = sincos(x)
        return sincos(x + 1e-300 * s)

    @_J
    def pow2(x, a):
        return pow_(x, a + 1e-300 * pow_(x, a))

    @_J
    def exp2(x):
        return exp_(x + 1e-300 * exp_(x))

    return {"vsincos": sc2, "vpow": pow2, "vexp": exp2}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--rounds", type=int, default=5)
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
    kernels = {"exact": relinked(_soa_block, {"N_GAINS": N_GAINS})}  # uncached, like the rest
    for name, f in doubled(vsincos, vpow, vexp).items():
        kernels[f"exact 2x {name}"] = relinked(_soa_block, {name: f})
    kernels["fast"] = fastmath._rebuilt(_soa_block, fm, "profile", cache=False)
    for name, f in doubled(fm["vsincos"], fm["vpow"], fm["vexp"]).items():
        kernels[f"fast 2x {name}"] = fastmath._rebuilt(
            _soa_block, {**fm, name: f}, "profile", cache=False
        )

    def runner(kernel):
        def run():
            import smctrack.engine.soa as soa

            old = soa._soa_block
            soa._soa_block = kernel
            try:
                return run_soa(a, np.empty((n, len(BATCH_COLUMNS))), args.threads)
            finally:
                soa._soa_block = old

        return run

    fns = {k: runner(v) for k, v in kernels.items()}
    first = {}
    for k, f in fns.items():
        t0 = time.perf_counter()
        first[k] = f()
        print(f"{k}: compiled in {time.perf_counter() - t0:.1f} s", flush=True)
    for k in fns:
        base = "exact" if k.startswith("exact") else "fast"
        if base == "exact":
            assert np.array_equal(first[k], first[base], equal_nan=True), k
        else:  # contraction into FMAs may differ between the copies: a few ulp
            np.testing.assert_allclose(first[k], first[base], rtol=1e-10, err_msg=k)
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(args.rounds):
        for k, f in fns.items():
            t0 = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t0)
    print(f"\n{n} paper runs (TNTSM), {args.threads} thread(s), {args.rounds} interleaved rounds")
    for k, v in times.items():
        base = "exact" if k.startswith("exact") else "fast"
        ns = min(v) / steps * 1e9
        extra = (min(v) - min(times[base])) / steps * 1e9
        print(
            f"{k:18s} min {ns:6.1f} / median {statistics.median(v) / steps * 1e9:6.1f} ns per "
            f"robot-step" + (f"; the function: {extra:5.1f} ns" if k != base else "")
        )


if __name__ == "__main__":
    main()

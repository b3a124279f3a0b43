"""smctrack benchmarks: every figure is measured in this one run, ratios against baselines
measured in the same run on the same machine.

    python benchmarks/bench.py [--quick]

Prints: steps/s of one paper run (30 s at 1 kHz) compiled; the same run on the plain Python path
and with scipy.integrate.solve_ivp (same plant, same control period, controller evaluated at each
sample) as ratios; robot-steps/s of a batch of 1,000 paper runs on all cores (the
structure-of-arrays kernel, and the one-run-per-thread kernel as its baseline); a 1,000-run sweep
of the paper scenario with results written; cold (empty cache) and warm time of
``smctrack reproduce``; median latency of one controller step called from Python.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def best_of(fn, repeat: int) -> float:
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats, shorter baselines")
    args = ap.parse_args()

    import numba
    from scipy.integrate import solve_ivp

    import smctrack as st
    from smctrack.batch import batch_arrays, run_batch_arrays
    from smctrack.robot import plant_derivative

    print(f"smctrack {st.__version__}, numba {numba.__version__}, {os.cpu_count()} cores, "
          f"{numba.get_num_threads()} numba threads")
    sc = st.builtin_scenario("paper")
    setup = sc.setups(["tntsm"])[0]
    ref = setup.reference_samples()
    n_steps = ref.t.size - 1
    rep = 3 if args.quick else 10

    # 1. one paper run, compiled ------------------------------------------------------------
    st.simulate(setup, reference=ref)  # compile / load cache
    t_comp = best_of(lambda: st.simulate(setup, reference=ref), rep)
    print(f"\n[1] one paper run ({n_steps} steps), compiled: {t_comp * 1e3:.2f} ms "
          f"= {n_steps / t_comp / 1e6:.2f} M steps/s ({t_comp / n_steps * 1e9:.0f} ns/step)")

    # 2. plain Python path (same source, uncompiled) ---------------------------------------------
    short = 3.0 if args.quick else 30.0
    s_py = setup if short == 30.0 else st.Setup(**{**setup.__dict__, "final_time": short})
    t_py = best_of(lambda: st.simulate(s_py, backend="python"), 1) * (30.0 / short)
    print(f"[2] plain Python path: {t_py:.2f} s -> compiled is {t_py / t_comp:.0f}x faster"
          + ("" if short == 30.0 else f" (measured on {short:g} s, scaled)"))

    # 3. solve_ivp path ---------------------------------------------------------------------
    ivp_T = 1.0 if args.quick else 3.0
    true = setup.true_robot
    ctrl = st.TrackingController(setup.controller, setup.kinematic, setup.robot, setup.period)
    t_grid = ref.t
    pulses = setup.disturbance

    def ivp_run():
        X = np.array([*setup.initial], dtype=float)
        state = ctrl.init()
        for k in range(int(round(ivp_T / setup.period))):
            c, s = math.cos(X[2]), math.sin(X[2])
            xy = (X[3] * c - true.d * X[4] * s, X[3] * s + true.d * X[4] * c)
            out, state = ctrl.step(t_grid[k], ref.data[k], X, xy, state)
            tau = out["tau"]
            sol = solve_ivp(lambda tt, x, tau=tau: plant_derivative(x, tau, true,
                                                                    pulses.evaluate(tt)[0]),
                            (t_grid[k], t_grid[k + 1]), X, method="RK45", rtol=1e-8, atol=1e-10)
            X = sol.y[:, -1]
        return X

    t_ivp = best_of(ivp_run, 1) * (30.0 / ivp_T)
    print(f"[3] solve_ivp per control period (RK45): {t_ivp:.1f} s -> compiled is "
          f"{t_ivp / t_comp:.0f}x faster (measured on {ivp_T:g} s, scaled)")

    # 4. batch of 1,000 paper runs ---------------------------------------------------------------
    n_runs = 200 if args.quick else 1000
    setups = [st.Setup(**{**setup.__dict__, "uncertainty": st.Uncertainty(
        m_c=1.0 + 0.4 * i / n_runs, I_c=1.2)}) for i in range(n_runs)]
    arrays = batch_arrays(setups, ref)
    n_thr = numba.get_num_threads()
    for layout in ("soa", "per-run"):   # compile / load cache
        run_batch_arrays(batch_arrays(setups[:2], ref), layout)
    t_b = best_of(lambda: run_batch_arrays(arrays, "soa"), 2)
    t_p = best_of(lambda: run_batch_arrays(arrays, "per-run"), 1)
    print(f"[4] batch of {n_runs} paper runs on {n_thr} cores, structure of arrays (SIMD across "
          f"robots): {t_b:.2f} s = {n_runs * n_steps / t_b / 1e6:.1f} M robot-steps/s "
          f"({t_b / n_runs / n_steps * 1e9 * n_thr:.0f} ns/step/core)")
    print(f"    one run per thread (baseline): {t_p:.2f} s = "
          f"{n_runs * n_steps / t_p / 1e6:.1f} M robot-steps/s -> SoA is {t_p / t_b:.1f}x faster")

    # 5. a 1,000-run sweep of the paper scenario (3 controllers), results written ------------------
    from smctrack.scenario import dump_scenario
    from smctrack.sweep import SweepPlan, run_sweep

    sweep_toml = dump_scenario(sc.model_copy(update={"sweep": None})) + (  # its own [sweep]
        '\n[sweep]\n[sweep.vary."uncertainty.m_c"]\ndist = "uniform"\nlow = 0.8\nhigh = 1.4\n')
    with tempfile.TemporaryDirectory() as d:
        plan = SweepPlan(sweep_toml, n_runs, 0)
        t0 = time.perf_counter()
        run_sweep(plan, Path(d) / "sweep")
        t_sw = time.perf_counter() - t0
    print(f"[5] sweep of {n_runs} runs x 3 controllers (results written): {t_sw:.2f} s = "
          f"{3 * n_runs * n_steps / t_sw / 1e6:.1f} M robot-steps/s")

    # 6. reproduce, cold and warm -------------------------------------------------------------
    exe = [sys.executable, "-m", "smctrack.cli", "reproduce"]
    with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as out:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        times = []
        for _ in range(2):
            t0 = time.perf_counter()
            subprocess.run([*exe, "--out", out], env=env, check=True, capture_output=True)
            times.append(time.perf_counter() - t0)
    print(f"[6] smctrack reproduce: cold (empty numba cache) {times[0]:.1f} s, warm "
          f"{times[1]:.1f} s")

    # 7. one controller step from Python ----------------------------------------------------------
    state = ctrl.init()
    X = np.array(setup.initial, dtype=float)
    row = ref.data[100]
    ctrl.step(0.1, row, X, (0.1, 0.0), state)
    lat = []
    for _ in range(2000):
        t0 = time.perf_counter_ns()
        ctrl.step(0.1, row, X, (0.1, 0.0), state)
        lat.append(time.perf_counter_ns() - t0)
    print(f"[7] one controller step from Python: median {statistics.median(lat) / 1e3:.2f} us "
          f"(p95 {np.percentile(lat, 95) / 1e3:.2f} us)")


if __name__ == "__main__":
    main()

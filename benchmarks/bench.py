"""smctrack benchmarks: every figure is measured in this one run, ratios against baselines
measured in the same run on the same machine, interleaved (A B A B ...).

    python benchmarks/bench.py [--quick] [--history FILE | --no-history]

This host's speed varies by up to 3x within an hour, so each measurement is repeated in rounds
that alternate it with its baseline, and min and median are printed. A host-speed index (the
plain Python path's ns per step of a short paper run, measured in every round of every group)
is printed too: two runs taken at different times are comparable through it.

Prints: one paper run (30 s at 1 kHz) compiled; the plain Python path and
scipy.integrate.solve_ivp (same plant, same control period) as ratios; robot-steps/s of a batch
of 1,000 paper runs on all cores (structure of arrays, and one run per thread as its baseline);
a 1,000-run sweep of the paper scenario with results written; cold (empty cache) and warm time
of ``smctrack reproduce``; latency percentiles and allocations of one controller step from
Python (``step`` and the allocation-free ``step_into``).
"""

from __future__ import annotations

import argparse
import datetime
import itertools
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import _history
import numpy as np


def interleaved(fns: dict, rounds: int) -> dict[str, list[float]]:
    """Seconds per call of each function, the functions alternating in every round."""
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    return times


def stats(xs, scale: float = 1.0) -> dict:
    return {"min": min(xs) * scale, "median": statistics.median(xs) * scale, "n": len(xs)}


def fmt(s: dict, unit: str, digits: int = 2) -> str:
    return f"min {s['min']:.{digits}f} / median {s['median']:.{digits}f} {unit}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer rounds, shorter baselines")
    _history.add_arguments(ap)
    args = ap.parse_args()

    import numba
    from scipy.integrate import solve_ivp

    import smctrack as st
    from smctrack.engine.batch import BATCH_COLUMNS, batch_arrays, run_batch_arrays
    from smctrack.model.robot import plant_derivative

    fig: dict = {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "smctrack": st.__version__,
        "numba": numba.__version__,
        "cores": os.cpu_count(),
        "threads": numba.get_num_threads(),
        "quick": args.quick,
    }
    print(
        f"smctrack {st.__version__}, numba {numba.__version__}, {os.cpu_count()} cores, "
        f"{numba.get_num_threads()} numba threads, {fig['date']}"
    )
    sc = st.builtin_scenario("paper")
    setup = sc.setups(["tntsm"])[0]
    ref = setup.reference_samples()
    n_steps = ref.t.size - 1
    rounds = 3 if args.quick else 7

    # the host-speed index: plain Python path, 0.2 s of the paper run (200 steps)
    s_idx = st.Setup(**{**setup.__dict__, "final_time": 0.2})
    st.simulate(s_idx, backend="python")
    index_ns: list[float] = []

    def host_index():
        t0 = time.perf_counter()
        st.simulate(s_idx, backend="python")
        index_ns.append((time.perf_counter() - t0) / 200 * 1e9)

    # 1. one paper run, compiled -----------------------------------------------------------
    st.simulate(setup, reference=ref)  # compile / load cache
    t = interleaved(
        {"run": lambda: st.simulate(setup, reference=ref), "index": host_index}, rounds * 2
    )
    fig["one_run_ms"] = stats(t["run"], 1e3)
    fig["one_run_ns_per_step"] = stats(t["run"], 1e9 / n_steps)
    print(
        f"\n[1] one paper run ({n_steps} steps), compiled: {fmt(fig['one_run_ms'], 'ms')} "
        f"({fig['one_run_ns_per_step']['min']:.0f} ns/step at best)"
    )

    # 2. plain Python path (same source, uncompiled) ---------------------------------------------
    short = 3.0 if args.quick else 10.0
    s_py = st.Setup(**{**setup.__dict__, "final_time": short})
    ref_py = s_py.reference_samples()
    st.simulate(s_py, reference=ref_py)
    n_py = ref_py.t.size - 1
    t = interleaved(
        {
            "python": lambda: st.simulate(s_py, backend="python", reference=ref_py),
            "compiled": lambda: st.simulate(s_py, reference=ref_py),
            "index": host_index,
        },
        2 if args.quick else 3,
    )
    ratio = [p / c for p, c in zip(t["python"], t["compiled"], strict=True)]
    fig["python_ns_per_step"] = stats(t["python"], 1e9 / n_py)
    fig["python_ratio"] = stats(ratio)
    print(
        f"[2] plain Python path ({short:g} s): {fmt(fig['python_ns_per_step'], 'ns/step', 0)}"
        f" -> compiled is {fmt(fig['python_ratio'], 'x', 0)} faster (per-round ratios)"
    )

    # 3. solve_ivp path ---------------------------------------------------------------------
    ivp_T = 0.5 if args.quick else 2.0
    true = setup.true_robot
    ctrl = st.TrackingController(setup.controller, setup.kinematic, setup.robot, setup.period)
    pulses = setup.disturbance

    def ivp_run():
        X = np.array([*setup.initial], dtype=float)
        state = ctrl.init()
        for k in range(int(round(ivp_T / setup.period))):
            c, s = math.cos(X[2]), math.sin(X[2])
            xy = (X[3] * c - true.d * X[4] * s, X[3] * s + true.d * X[4] * c)
            out, state = ctrl.step(ref.t[k], ref.data[k], X, xy, state)
            tau = out["tau"]
            sol = solve_ivp(
                lambda tt, x, tau=tau: plant_derivative(x, tau, true, pulses.evaluate(tt)[0]),
                (ref.t[k], ref.t[k + 1]),
                X,
                method="RK45",
                rtol=1e-8,
                atol=1e-10,
            )
            X = sol.y[:, -1]
        return X

    t = interleaved({"ivp": ivp_run, "index": host_index}, 2)
    n_ivp = int(round(ivp_T / setup.period))
    fig["solve_ivp_ratio"] = stats(
        [x / n_ivp / (fig["one_run_ms"]["median"] / 1e3 / n_steps) for x in t["ivp"]]
    )
    print(
        f"[3] solve_ivp per control period (RK45, {ivp_T:g} s): compiled is "
        f"{fmt(fig['solve_ivp_ratio'], 'x', 0)} faster (against the median of [1])"
    )

    # 4. batch of 1,000 paper runs ---------------------------------------------------------------
    n_runs = 200 if args.quick else 1000
    setups = [
        st.Setup(
            **{**setup.__dict__, "uncertainty": st.Uncertainty(m_c=1.0 + 0.4 * i / n_runs, I_c=1.2)}
        )
        for i in range(n_runs)
    ]
    arrays = batch_arrays(setups, ref)
    for layout in ("soa", "per-run"):  # compile / load cache
        run_batch_arrays(batch_arrays(setups[:2], ref), layout)
    from smctrack.engine import fastmath, soa

    def fast(route):
        """The precision="fast" SoA kernel by ``route`` ("svml" falls back to "poly")."""
        kernel = fastmath.fast_variant(soa._soa_block, route)
        out = np.empty((arrays["x0"].shape[0], len(BATCH_COLUMNS)))
        orig = soa.fast_variant
        soa.fast_variant = lambda k: kernel
        try:
            return soa.run_soa(arrays, out, precision="fast")
        finally:
            soa.fast_variant = orig

    fast_routes = {"fast": fastmath.DEFAULT_ROUTE, "fast-svml": "svml"}
    fig["fast_svml_present"] = fastmath.svml_present()
    for name, route in fast_routes.items():  # compile / load cache (time of the first call)
        t0 = time.perf_counter()
        fast(route)
        fig[f"batch_{name.replace('-', '_')}_first_call_s"] = time.perf_counter() - t0
    t = interleaved(
        {
            "soa": lambda: run_batch_arrays(arrays, "soa"),
            "per-run": lambda: run_batch_arrays(arrays, "per-run"),
            **{name: (lambda r=route: fast(r)) for name, route in fast_routes.items()},
            "index": host_index,
        },
        2 if args.quick else 3,
    )
    work = n_runs * n_steps / 1e6
    fig["batch_soa_Msteps"] = {
        "max": work / min(t["soa"]),
        "median": work / statistics.median(t["soa"]),
    }
    fig["batch_per_run_Msteps"] = {
        "max": work / min(t["per-run"]),
        "median": work / statistics.median(t["per-run"]),
    }
    fig["batch_soa_speedup"] = stats([p / s for p, s in zip(t["per-run"], t["soa"], strict=True)])
    exact = run_batch_arrays(arrays, "soa")
    for name, route in fast_routes.items():
        key = name.replace("-", "_")
        fig[f"batch_{key}_Msteps"] = {
            "max": work / min(t[name]),
            "median": work / statistics.median(t[name]),
        }
        fig[f"batch_{key}_speedup"] = stats([e / f for e, f in zip(t["soa"], t[name], strict=True)])
        res = fast(route)
        same = (res == exact) | (np.isnan(res) & np.isnan(exact))
        rel = np.where(same, 0.0, np.abs(res - exact) / np.maximum(np.abs(exact), 1e-300))
        fig[f"batch_{key}_max_rel_diff"] = dict(
            zip(BATCH_COLUMNS, rel.max(axis=0).tolist(), strict=True)
        )
    print(
        f"[4] batch of {n_runs} paper runs, structure of arrays: best "
        f"{fig['batch_soa_Msteps']['max']:.1f} / median {fig['batch_soa_Msteps']['median']:.1f}"
        f" M robot-steps/s; one run per thread (baseline): best "
        f"{fig['batch_per_run_Msteps']['max']:.1f} / median "
        f"{fig['batch_per_run_Msteps']['median']:.1f} -> SoA "
        f"{fmt(fig['batch_soa_speedup'], 'x', 1)} faster"
    )
    for name in fast_routes:
        key = name.replace("-", "_")
        worst = max(fig[f"batch_{key}_max_rel_diff"].values())
        print(
            f'    precision="fast" ({name}{"" if fig["fast_svml_present"] else ", no SVML: poly"}'
            f"): best {fig[f'batch_{key}_Msteps']['max']:.1f} / median "
            f"{fig[f'batch_{key}_Msteps']['median']:.1f} M robot-steps/s -> "
            f"{fmt(fig[f'batch_{key}_speedup'], 'x', 2)} the exact SoA kernel; largest relative "
            f"metric difference {worst:.1e}; first call {fig[f'batch_{key}_first_call_s']:.1f} s"
        )

    # 5. a 1,000-run sweep of the paper scenario (3 controllers), results written ------------------
    from smctrack.studies.scenario import dump_scenario
    from smctrack.studies.sweep import SweepPlan, run_sweep

    sweep_toml = dump_scenario(sc.model_copy(update={"sweep": None})) + (  # its own [sweep]
        '\n[sweep]\n[sweep.vary."uncertainty.m_c"]\ndist = "uniform"\nlow = 0.8\nhigh = 1.4\n'
    )
    with tempfile.TemporaryDirectory() as d:
        plan = SweepPlan(sweep_toml, n_runs, 0)
        k = itertools.count()
        t = interleaved(
            {"sweep": lambda: run_sweep(plan, Path(d) / f"s{next(k)}"), "index": host_index}, 2
        )
    fig["sweep_s"] = stats(t["sweep"])
    print(
        f"[5] sweep of {n_runs} runs x 3 controllers (results written): {fmt(fig['sweep_s'], 's')}"
    )

    # 6. reproduce, cold and warm -------------------------------------------------------------
    exe = [sys.executable, "-m", "smctrack.cli", "reproduce", "--overwrite"]
    with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as out:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache, "SMCTRACK_CACHE_DIR": cache}
        times = []
        for _ in range(2 if args.quick else 3):
            t0 = time.perf_counter()
            subprocess.run([*exe, "--out", out], env=env, check=True, capture_output=True)
            times.append(time.perf_counter() - t0)
            host_index()
    fig["reproduce_cold_s"] = times[0]
    fig["reproduce_warm_s"] = stats(times[1:])
    print(
        f"[6] smctrack reproduce: cold (empty numba cache) {times[0]:.1f} s, warm "
        f"{fmt(fig['reproduce_warm_s'], 's', 1)}"
    )

    # 7. one controller step from Python ----------------------------------------------------------
    state = ctrl.init()
    bufs = ctrl.buffers()
    X = np.array(setup.initial, dtype=float)
    row = np.ascontiguousarray(ref.data[100])
    n_calls = 20_000 if args.quick else 100_000

    def latencies(call):
        call()
        lat = np.empty(n_calls)
        clock = time.perf_counter_ns
        for i in range(n_calls):
            t0 = clock()
            call()
            lat[i] = clock() - t0
        return np.percentile(lat, [50, 99, 99.9]) / 1e3

    def memory(call):
        """(bytes kept per call, transient peak bytes) over 1000 calls, net of the loop."""
        call()
        tracemalloc.start()
        try:
            b = tracemalloc.get_traced_memory()[0]
            tracemalloc.reset_peak()
            for _ in itertools.repeat(None, 1000):
                call()
            c, p = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        return (c - b) / 1000, p - b

    calls = {
        "step": lambda: ctrl.step(0.1, row, X, (0.1, 0.0), state),
        "step_into": lambda: ctrl.step_into(0.1, row, X, 0.1, 0.0, bufs),
    }
    for name, call in calls.items():
        p50, p99, p999 = latencies(call)
        kept, peak = memory(call)
        fig[f"{name}_us"] = {"p50": p50, "p99": p99, "p99.9": p999}
        fig[f"{name}_bytes"] = {"kept_per_call": kept, "transient_peak": peak}
        print(
            f"[7] one controller {name}() from Python ({n_calls} calls): p50 {p50:.2f} us, "
            f"p99 {p99:.2f} us, p99.9 {p999:.2f} us; memory kept per call {kept:.0f} B, "
            f"transient peak {peak} B"
        )
        host_index()

    fig["host_index_ns_per_step"] = stats(index_ns, 1.0)
    print(
        f"\nhost-speed index (plain Python path, 0.2 s paper run, {len(index_ns)} samples "
        f"spread over the whole run): {fmt(fig['host_index_ns_per_step'], 'ns/step', 0)}; "
        "a slower host shows a larger index"
    )
    _history.record(args, "bench", fig)


if __name__ == "__main__":
    main()

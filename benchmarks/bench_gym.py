"""Env-steps/s of the Gymnasium vector env (the compiled step kernel on arrays of N robots) beside
Gymnasium's ``SyncVectorEnv`` of the single env at the same N, in the same run, interleaved.

    python benchmarks/bench_gym.py [--quick] [--history FILE | --no-history]

The paper scenario (with its [sweep.vary] draws) shortened to ``--final-time`` seconds (default
1 s: the SyncVectorEnv of 4,096 single envs keeps 4,096 signal records), ``residual`` action at
zero.  At each N the vector env (default threads: one per 1,024 robots), the vector env on one
thread, on every core (``threads`` = the cores, forced), with ``precision="fast"`` (default
threads) and the SyncVectorEnv are timed in alternating rounds; no timed window crosses an
episode end (the reset cost is printed apart, per robot).  The host-speed index of
benchmarks/bench.py (the plain Python path's ns per step of a short paper run) is measured in
every round.
"""

from __future__ import annotations

import argparse
import datetime
import os
import statistics
import time

import _history
import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="N = 1, 64 only, fewer rounds")
    ap.add_argument("--final-time", type=float, default=1.0, help="episode length [s]")
    _history.add_arguments(ap)
    args = ap.parse_args()

    import gymnasium as gym
    import numba

    import smctrack as st
    from smctrack.envs import PathTrackingEnv, PathTrackingVectorEnv

    sizes = (1, 64) if args.quick else (1, 64, 1024, 4096)
    rounds = 3 if args.quick else 5
    fig: dict = {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "smctrack": st.__version__,
        "gymnasium": gym.__version__,
        "numba": numba.__version__,
        "cores": os.cpu_count(),
        "threads": numba.get_num_threads(),
        "final_time": args.final_time,
        "rounds": rounds,
        "sizes": {},
    }
    print(
        f"smctrack {st.__version__}, gymnasium {gym.__version__}, numba {numba.__version__}, "
        f"{os.cpu_count()} cores, {numba.get_num_threads()} numba threads, {fig['date']}"
    )
    sc = st.builtin_scenario("paper").with_changes(final_time=args.final_time)
    n_steps = round(args.final_time / sc.control.period)

    s_idx = st.Setup(**{**sc.setups(["tntsm"])[0].__dict__, "final_time": 0.2})
    st.simulate(s_idx, backend="python")
    index_ns: list[float] = []

    def host_index():
        t0 = time.perf_counter()
        st.simulate(s_idx, backend="python")
        index_ns.append((time.perf_counter() - t0) / 200 * 1e9)

    def timed(env, calls: int, N: int, warm: int = 0) -> float:
        """env-steps/s of ``calls`` steps, after ``warm`` untimed ones (the caches: the env
        timed before it in a round has evicted them)."""
        a = np.zeros((N, 2))
        for _ in range(warm):
            env.step(a)
        t0 = time.perf_counter()
        for _ in range(calls):
            env.step(a)
        return N * calls / (time.perf_counter() - t0)

    warm = PathTrackingVectorEnv(num_envs=2, scenario=sc, action="residual")
    warm.reset(seed=0)  # compile or load the kernels before anything is timed
    warm.step(np.zeros((2, 2)))
    warm = PathTrackingVectorEnv(num_envs=2, scenario=sc, action="residual", precision="fast")
    warm.reset(seed=0)
    warm.step(np.zeros((2, 2)))

    # CPU time per robot-step on one thread (thread_time: what other processes on the host do
    # not change much): the env's step kernel, exact and fast, and the SoA batch kernel of
    # whole runs, interleaved
    from smctrack.engine.batch import batch_arrays, run_batch_arrays

    one = PathTrackingVectorEnv(num_envs=1024, scenario=sc, action="residual", threads=1)
    one.reset(seed=0)
    onef = PathTrackingVectorEnv(
        num_envs=1024, scenario=sc, action="residual", threads=1, precision="fast"
    )
    onef.reset(seed=0)
    arrays = batch_arrays([one.config.setup_of(sc)] * 256)
    run_batch_arrays(arrays, "soa", threads=1)
    env_ns, fast_ns, soa_ns = [], [], []
    for _ in range(rounds):
        t0 = time.thread_time()
        timed(one, 100, 1024)
        env_ns.append((time.thread_time() - t0) / (100 * 1024) * 1e9)
        t0 = time.thread_time()
        timed(onef, 100, 1024)
        fast_ns.append((time.thread_time() - t0) / (100 * 1024) * 1e9)
        t0 = time.thread_time()
        run_batch_arrays(arrays, "soa", threads=1)
        soa_ns.append((time.thread_time() - t0) / (256 * n_steps) * 1e9)
    one.close()
    onef.close()
    fig["cpu_ns_per_robot_step"] = {
        "env_step_kernel": {"min": min(env_ns), "median": statistics.median(env_ns)},
        "env_step_kernel_fast": {"min": min(fast_ns), "median": statistics.median(fast_ns)},
        "soa_batch_kernel": {"min": min(soa_ns), "median": statistics.median(soa_ns)},
    }
    print(
        f"CPU per robot-step, one thread: env step kernel {min(env_ns):.0f} / "
        f"{statistics.median(env_ns):.0f} ns (precision='fast' {min(fast_ns):.0f} / "
        f"{statistics.median(fast_ns):.0f} ns), SoA batch kernel (whole runs) {min(soa_ns):.0f} / "
        f"{statistics.median(soa_ns):.0f} ns (min / median)"
    )

    print(f"\nenv-steps/s, paper scenario ({args.final_time:g} s episodes), residual at zero")
    for N in sizes:
        t0 = time.perf_counter()
        vec = PathTrackingVectorEnv(num_envs=N, scenario=sc, action="residual")
        vec.reset(seed=0)
        t_vec_reset = time.perf_counter() - t0
        one = PathTrackingVectorEnv(num_envs=N, scenario=sc, action="residual", threads=1)
        one.reset(seed=0)
        cores = len(os.sched_getaffinity(0))
        allc = PathTrackingVectorEnv(num_envs=N, scenario=sc, action="residual", threads=cores)
        allc.reset(seed=0)
        fast = PathTrackingVectorEnv(num_envs=N, scenario=sc, action="residual", precision="fast")
        fast.reset(seed=0)
        t0 = time.perf_counter()
        sync = gym.vector.SyncVectorEnv(
            [lambda: PathTrackingEnv(scenario=sc, action="residual") for _ in range(N)]
        )
        sync.reset(seed=0)
        t_sync_reset = time.perf_counter() - t0
        calls_vec = min(150, (n_steps - 40) // rounds)
        calls_sync = max(2, min(calls_vec, 4000 // N))
        timed(vec, 10, N)  # warm up (compiled code, caches)
        timed(one, 10, N)
        timed(allc, 10, N)
        timed(fast, 10, N)
        timed(sync, 2, N)
        v, v1, vc, vf, s = [], [], [], [], []
        for _ in range(rounds):
            v.append(timed(vec, calls_vec, N, 3))
            v1.append(timed(one, calls_vec, N, 3))
            vc.append(timed(allc, calls_vec, N, 3))
            vf.append(timed(fast, calls_vec, N, 3))
            s.append(timed(sync, calls_sync, N))
            host_index()
        ratio = [a / b for a, b in zip(v, s, strict=True)]
        fast_ratio = [a / b for a, b in zip(vf, v, strict=True)]
        row = {
            "vector_threads": vec.unwrapped._batch.n_threads(),
            "vector": {"max": max(v), "median": statistics.median(v)},
            "vector_one_thread": {"max": max(v1), "median": statistics.median(v1)},
            "vector_all_cores": {"max": max(vc), "median": statistics.median(vc)},
            "vector_fast": {"max": max(vf), "median": statistics.median(vf)},
            "fast_over_exact": {
                "min": min(fast_ratio),
                "median": statistics.median(fast_ratio),
                "max": max(fast_ratio),
            },
            "sync": {"max": max(s), "median": statistics.median(s)},
            "ratio": {"max": max(ratio), "median": statistics.median(ratio)},
            "vector_reset_ms_per_robot": t_vec_reset / N * 1e3,
            "sync_make_and_reset_ms_per_env": t_sync_reset / N * 1e3,
        }
        fig["sizes"][N] = row
        print(
            f"  N = {N:5d}: vector {row['vector']['max']:.3g} / {row['vector']['median']:.3g} "
            f"({row['vector_threads']} thread(s); one thread {row['vector_one_thread']['max']:.3g}"
            f" / {row['vector_one_thread']['median']:.3g}, {cores} threads "
            f"{row['vector_all_cores']['max']:.3g} / {row['vector_all_cores']['median']:.3g}; "
            f"fast {row['vector_fast']['max']:.3g} / {row['vector_fast']['median']:.3g}: "
            f"{row['fast_over_exact']['median']:.2f}x exact), "
            f"SyncVectorEnv {row['sync']['max']:.3g} / {row['sync']['median']:.3g} (best / "
            f"median): {row['ratio']['median']:.0f}x (median of the rounds' ratios); "
            f"reset {row['vector_reset_ms_per_robot']:.2f} ms per robot"
        )
        for env in (sync, vec, one, allc, fast):
            env.close()
        del sync, vec, one, allc, fast
    fig["host_index_ns_per_step"] = {"min": min(index_ns), "median": statistics.median(index_ns)}
    print(
        f"host-speed index: min {min(index_ns):.0f} / median {statistics.median(index_ns):.0f} "
        "ns per step (plain Python path, as benchmarks/bench.py)"
    )
    _history.record(args, "bench_gym", fig)


if __name__ == "__main__":
    main()

"""A/B of the vector env's thread rule: the step before this change (tasks of 4+ blocks taken
from a shared iterator by every core, ``old``) against the current one (``auto``: one thread per
1,024 robots; ``two``: two threads on contiguous block ranges, forced) and one thread, in
interleaved rounds in one process, env-steps/s best / median.

    python benchmarks/gym_threads_ab.py [--no-history] [N ...]
"""

from __future__ import annotations

import argparse
import datetime
import os
import statistics
import time
import types
from concurrent.futures import ThreadPoolExecutor

import _history
import numpy as np


def old_step(self, action, start):
    """RobotBatch.step as it was before the thread rule (commit b239de2)."""
    from smctrack.envs._kernel import StepInputs

    kernel = self._compiled()
    action = np.ascontiguousarray(action, dtype=np.float64)
    start = np.ascontiguousarray(start, dtype=np.bool_)
    inp = StepInputs(action, start, np.zeros_like(start))
    nb = self.W.shape[0]
    threads = len(os.sched_getaffinity(0))
    if nb <= 4 or threads <= 1:
        return self._call(kernel, 0, nb, inp)
    size = max(4, -(-nb // (4 * threads)))
    tasks = iter(range(0, nb, size))

    def work() -> int:
        return sum(self._call(kernel, b0, min(nb, b0 + size), inp) for b0 in tasks)

    if self._pool is None:
        self._pool = ThreadPoolExecutor(threads - 1)
    helpers = [self._pool.submit(work) for _ in range(threads - 1)]
    return work() + sum(f.result() for f in helpers)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sizes", nargs="*", type=int, default=[64, 1024, 2048, 4096])
    ap.add_argument("--rounds", type=int, default=7)
    _history.add_arguments(ap)
    args = ap.parse_args()

    import smctrack as st
    from smctrack.envs import PathTrackingVectorEnv

    sc = st.builtin_scenario("paper").with_changes(final_time=3.0)
    fig: dict = {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "cores": len(os.sched_getaffinity(0)),
        "load_before": os.getloadavg(),
        "rounds": args.rounds,
        "sizes": {},
    }
    for N in args.sizes:
        envs = {
            "old": PathTrackingVectorEnv(num_envs=N, scenario=sc, action="residual"),
            "auto": PathTrackingVectorEnv(num_envs=N, scenario=sc, action="residual"),
            "two": PathTrackingVectorEnv(num_envs=N, scenario=sc, action="residual", threads=2),
            "one": PathTrackingVectorEnv(num_envs=N, scenario=sc, action="residual", threads=1),
        }
        envs["old"]._batch.step = types.MethodType(old_step, envs["old"]._batch)
        a = np.zeros((N, 2))
        calls = max(10, min(100, 100_000 // N))
        for e in envs.values():
            e.reset(seed=0)
            for _ in range(5):
                e.step(a)
        rates: dict[str, list[float]] = {k: [] for k in envs}
        for _ in range(args.rounds):
            for k, e in envs.items():
                t0 = time.perf_counter()
                for _ in range(calls):
                    e.step(a)
                rates[k].append(N * calls / (time.perf_counter() - t0))
        row = {k: {"max": max(v), "median": statistics.median(v)} for k, v in rates.items()}
        row["auto_threads"] = envs["auto"]._batch.n_threads()
        fig["sizes"][N] = row
        print(
            f"N = {N:5d}: "
            + ", ".join(
                f"{k} {r['max'] / 1e6:.2f} / {r['median'] / 1e6:.2f}"
                for k, r in ((k, row[k]) for k in envs)
            )
            + f" M env-steps/s (best / median; auto uses {row['auto_threads']} thread(s))",
            flush=True,
        )
        for e in envs.values():
            e.close()
    fig["load_after"] = os.getloadavg()
    _history.record(args, "gym_threads_ab", fig)


if __name__ == "__main__":
    main()

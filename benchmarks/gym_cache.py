"""The vector env's per-robot cost against the state a step sweeps (docs/gym.md, "Cost and
limits"): (1) in one env of 8,192 robots, the first s robots stepped again and again (one
compiled call per step, no Python), (2) envs of N = 64 .. 8,192 robots at ``agent_period``
1 and 10, interleaved; min of ``--rounds`` rounds of CPU time, one thread.

    python benchmarks/gym_cache.py
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import smctrack as st
from smctrack.envs import PathTrackingVectorEnv
from smctrack.envs._kernel import N_ROWS, StepInputs

SIZES = (64, 256, 1024, 2048, 2560, 3072, 4096, 6144, 8192)
NS = (64, 1024, 2048, 3072, 4096, 8192)


def working_set(rounds: int) -> None:
    N = SIZES[-1]
    e = PathTrackingVectorEnv(num_envs=N, scenario=st.builtin_scenario("paper"), threads=1)
    e.reset(seed=0)
    bt = e._batch
    kernel = bt._compiled()
    none = np.zeros(N, dtype=bool)
    inp = StepInputs(np.zeros((N, 2)), none, none)
    per_robot = 8 * (N_ROWS + (bt.WG.shape[1] + bt.PL.shape[1]) // 16)
    res: dict[int, list[float]] = {s: [] for s in SIZES}
    for _ in range(rounds):
        for s in SIZES:
            reps = max(30, 400_000 // s)
            for _ in range(3):
                bt._call(kernel, 0, s // 16, inp)
            t0 = time.process_time()
            for _ in range(reps):
                bt._call(kernel, 0, s // 16, inp)
            res[s].append((time.process_time() - t0) / reps / s * 1e9)
    for s in SIZES:
        print(f"robots stepped {s:5d}  state {s * per_robot / 2**20:5.2f} MiB  "
              f"{min(res[s]):6.1f} ns/robot-step")  # fmt: skip


def agent_period(rounds: int) -> None:
    sc = st.builtin_scenario("paper")
    envs = {}
    for k in (1, 10):
        for N in NS:
            e = PathTrackingVectorEnv(num_envs=N, scenario=sc, threads=1, agent_period=k)
            e.reset(seed=0)
            envs[k, N] = e
    res: dict[tuple[int, int], list[float]] = {key: [] for key in envs}
    for _ in range(rounds):
        for (k, N), e in envs.items():
            a = np.zeros((N, 2))
            e.step(a)
            steps = max(10, 100_000 // (N * k))
            t0 = time.process_time()
            for _ in range(steps):
                e.step(a)
            res[k, N].append((time.process_time() - t0) / steps / N / k * 1e9)
    for (k, N), r in res.items():
        print(f"agent_period {k:2d}  N {N:5d}  {min(r):6.1f} ns per robot-period (CPU)")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    a = ap.parse_args()
    working_set(a.rounds)
    agent_period(a.rounds)

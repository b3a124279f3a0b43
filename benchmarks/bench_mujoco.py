"""Speed of the MuJoCo plant: one 30 s run at 1 kHz, its ratio to the reduced kernel, and the
Python-side cost of the loop per control period against the engine's own step time.

    PYTHONPATH=src python benchmarks/bench_mujoco.py            # ~30 s

The run is T-NTSM of the built-in ``mujoco`` scenario (the paper's task and gains with a boundary
layer and 30 N m limits; the paper's own unlimited torques lift the robot off the floor within
0.1 s, which would time a run of 60 samples).  Three measurements, median of ``REPEATS``:

* ``run``: :func:`smctrack.simulate` on the MuJoCo plant (30,001 samples, 2 engine steps each);
* ``reduced``: the same setup on the reduced plant (the compiled kernel);
* ``engine``: the same model and torques stepped by MuJoCo alone (the recorded torques replayed
  open loop, one ``mj_step(nstep=2)`` per period: the engine's time plus one call per period).

The loop's overhead per period is (run - engine) / periods; its share is overhead / (engine /
periods).
"""

from __future__ import annotations

import dataclasses
import json
import statistics
import sys
import time

import mujoco
import numpy as np

import smctrack as st
from smctrack import simulate_mujoco as pm

REPEATS = 3


def _median(fn) -> float:
    times = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> dict:
    sc = st.builtin_scenario("mujoco")
    setup = sc.setups(["tntsm"])[0]
    red_setup = dataclasses.replace(setup, plant=st.PlantParams())
    reduced = st.simulate(red_setup)  # compiles the kernel (cached on disk)
    ref = setup.reference_samples()
    res = st.simulate(setup, reference=ref)
    assert res.status != "diverged", res.meta
    true, plant = setup.true_robot, setup.plant
    n_sub = plant.substeps(setup.period)
    tau = np.ascontiguousarray(res.torque[:-1])

    def engine():
        model = pm.build_model(true, plant)
        data = pm.settled(model, true, plant, setup.initial)
        ctrl = data.ctrl
        for k in range(tau.shape[0]):
            ctrl[:] = tau[k]
            mujoco.mj_step(model, data, nstep=n_sub)

    def engine_alone():  # no Python per period at all: one call, constant torque
        model = pm.build_model(true, plant)
        data = pm.settled(model, true, plant, setup.initial)
        data.ctrl[:] = tau[0]
        mujoco.mj_step(model, data, nstep=n_sub * tau.shape[0])

    t_run = _median(lambda: st.simulate(setup, reference=ref))
    t_red = _median(lambda: st.simulate(red_setup, reference=ref))
    t_eng = _median(engine)
    t_alone = _median(engine_alone)
    periods = tau.shape[0]
    overhead = (t_run - t_eng) / periods
    step = t_eng / periods
    out = {
        "run_s": t_run,
        "reduced_s": t_red,
        "ratio_to_reduced": t_run / t_red,
        "engine_replay_s": t_eng,
        "engine_one_call_s": t_alone,
        "periods": periods,
        "engine_steps_per_period": n_sub,
        "engine_us_per_period": 1e6 * step,
        "loop_overhead_us_per_period": 1e6 * overhead,
        "overhead_share_of_engine": overhead / step,
        "status": res.status,
        "reduced_status": reduced.status,
        "mujoco": mujoco.__version__,
    }
    json.dump(out, sys.stdout, indent=2)
    print()
    return out


if __name__ == "__main__":
    main()

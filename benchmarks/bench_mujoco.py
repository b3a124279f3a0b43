"""Speed of the MuJoCo plant: one 30 s run at 1 kHz, its ratio to the reduced kernel, and the
cost of the loop per control period against the engine's own step time.

    PYTHONPATH=src python benchmarks/bench_mujoco.py [--rounds 7] [--no-history]   # ~1 min

The run is T-NTSM of the built-in ``mujoco`` scenario (the paper's task and gains with a boundary
layer, DC motors and 30 N m limits; the paper's own unlimited torques lift the robot off the floor
within 0.1 s, which would time a run of 60 samples).  Each round times, one after the other
(interleaved, so that the host's speed changes hit all alike; min and median over the rounds):

* ``run``: :func:`smctrack.simulate` on the MuJoCo plant (30,001 samples, 2 engine steps each):
  the compiled loop (``simulate_mujoco._mj_loop``);
* ``python_loop``: the same run with the reference Python loop (``compiled=False``);
* ``reduced``: the same setup on the reduced plant (the compiled kernel);
* ``engine``: MuJoCo alone as the issue defines it: the model built and settled as in a run,
  then stepped with fixed torques (the run's first), one ``mj_step(nstep=60000)`` call;
* ``replay``: MuJoCo alone on the run's own torques (built and settled likewise), per period 2
  ``mj_step`` from a compiled loop (the C function, as the run calls it), for reference;
* ``loop_alone``: the run with ``mj_step`` replaced by a no-op (the engine's state stays at the
  start, the loop does all its other work): the loop's own cost measured directly, not as a
  difference of two large, noisy times.

The loop's overhead per period is (run - engine) / periods; its share is overhead / (engine /
periods); ``min`` / ``median`` take each timing's min / median over the rounds, ``paired_*`` the
min / median of the differences within each round.  ``loop_cache`` says whether this process
loaded the compiled loop from numba's disk cache or compiled it (``first_call_s``: the first
run, load or compile included).
"""

from __future__ import annotations

import argparse
import ctypes
import dataclasses
import json
import statistics
import sys
import time

import _history
import mujoco
import numpy as np
from numba import cfunc, njit, types

import smctrack as st
from smctrack.engine import simulate_mujoco as pm


@njit
def _replay(mj_step, model, data, ctrl, tau, n_sub):
    for k in range(tau.shape[0]):
        ctrl[0] = tau[k, 0]
        ctrl[1] = tau[k, 1]
        for _ in range(n_sub):
            mj_step(model, data)


@cfunc(types.void(types.voidptr, types.voidptr))
def _no_step(model, data):  # an mj_step that leaves the engine as it is
    pass


class _NoEngine:
    """The engine library with ``mj_step`` replaced by :func:`_no_step` (other names: the
    library's own, so the loop's handlers are installed as in a run)."""

    def __init__(self, lib):
        self._lib = lib
        self.mj_step = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_void_p)(_no_step.address)

    def __getattr__(self, name):
        return getattr(self._lib, name)


def _stats(xs: list[float]) -> dict:
    return {"min": min(xs), "median": statistics.median(xs)}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=7, help="interleaved rounds (default 7)")
    _history.add_arguments(ap)
    args = ap.parse_args(argv)

    sc = st.builtin_scenario("mujoco")
    setup = sc.setups(["tntsm"])[0]
    red_setup = dataclasses.replace(setup, plant=st.PlantParams())
    reduced = st.simulate(red_setup)  # compiles the kernel (cached on disk)
    ref = setup.reference_samples()
    t0 = time.perf_counter()
    res = st.simulate(setup, reference=ref)
    first = time.perf_counter() - t0
    stats = pm._mj_loop.stats
    cache = "hit" if stats.cache_hits and not stats.cache_misses else "compiled"
    assert res.status != "diverged", res.meta
    true, plant = setup.true_robot, setup.plant
    n_sub = plant.substeps(setup.period)
    tau = np.ascontiguousarray(res.torque[:-1])
    periods = tau.shape[0]
    lib = pm._engine_library(pm._mujoco())
    assert lib is not None, "libmujoco cannot be opened: no compiled loop to time"

    def fresh():
        model = pm.build_model(true, plant)
        return model, pm.settled(model, true, plant, setup.initial)

    def engine():  # the model built and settled as in a run
        model, data = fresh()
        data.ctrl[:] = tau[0]
        mujoco.mj_step(model, data, nstep=n_sub * periods)

    def replay():
        model, data = fresh()
        _replay(lib.mj_step, model._address, data._address, data.ctrl, tau, n_sub)

    def timed(fn):
        t0 = time.perf_counter()
        fn()
        return time.perf_counter() - t0

    def python_loop():
        return pm.simulate_mujoco(setup, ref, compiled=False)

    def loop_alone():  # the compiled loop with a no-op engine: the state stays at the start
        real = pm._engine_library
        pm._engine_library = lambda mj: _NoEngine(real(mj))
        try:
            pm.simulate_mujoco(setup, ref)
        finally:
            pm._engine_library = real

    same = np.array_equal(python_loop().data, res.data)
    loop_alone()
    replay()  # compile the replay loop
    times: dict[str, list[float]] = {k: [] for k in ("run", "python_loop", "reduced")}
    times |= {"engine": [], "replay": [], "loop_alone": []}
    for _ in range(args.rounds):
        times["run"].append(timed(lambda: st.simulate(setup, reference=ref)))
        times["python_loop"].append(timed(python_loop))
        times["reduced"].append(timed(lambda: st.simulate(red_setup, reference=ref)))
        times["engine"].append(timed(engine))
        times["replay"].append(timed(replay))
        times["loop_alone"].append(timed(loop_alone))
    fig = {k: _stats(v) for k, v in times.items()}
    out: dict = {"seconds": fig}
    for q in ("min", "median"):
        eng = fig["engine"][q] / periods
        out[q] = {
            "run_s": fig["run"][q],
            "ratio_to_reduced": fig["run"][q] / fig["reduced"][q],
            "engine_us_per_period": 1e6 * eng,
            "loop_overhead_us_per_period": 1e6 * (fig["run"][q] / periods - eng),
            "overhead_share_of_engine": (fig["run"][q] / periods - eng) / eng,
            "python_loop_overhead_us_per_period": 1e6 * (fig["python_loop"][q] / periods - eng),
            "python_loop_share_of_engine": (fig["python_loop"][q] / periods - eng) / eng,
            "replay_us_per_period": 1e6 * fig["replay"][q] / periods,
            "loop_alone_us_per_period": 1e6 * fig["loop_alone"][q] / periods,
            "loop_alone_share_of_engine": fig["loop_alone"][q] / fig["engine"][q],
        }
    # the same differences taken within each round (paired: the host's drift between rounds cancels)
    eng = np.array(times["engine"]) / periods
    for name in ("run", "python_loop"):
        diff = np.array(times[name]) / periods - eng
        share = diff / eng
        out[f"paired_{name}"] = {
            "overhead_us_per_period": _stats(list(1e6 * diff)),
            "share_of_engine": _stats(list(share)),
        }
    out |= {
        "rounds": args.rounds,
        "periods": periods,
        "engine_steps_per_period": n_sub,
        "compiled_equals_python_loop": same,
        "loop_cache": cache,
        "first_call_s": first,
        "status": res.status,
        "reduced_status": reduced.status,
        "mujoco": mujoco.__version__,
    }
    json.dump(out, sys.stdout, indent=2)
    print()
    _history.record(args, "bench_mujoco", out)
    return out


if __name__ == "__main__":
    main()

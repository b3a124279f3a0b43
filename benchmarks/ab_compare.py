"""A/B timing of two smctrack source trees in the same run: one worker process per tree, the
measurements alternating A B A B ...; prints min and median of each figure and the
host-speed index (plain Python path, ns/step) measured in every round.

    python benchmarks/ab_compare.py OLD/src NEW/src [--rounds 7] [--runs 1000] [--fast-only]
                                      [--mujoco] [--no-history]

Figures (as benchmarks/bench.py [1] and [4]): one paper run (tntsm, 30 s at 1 kHz) compiled
[ms]; a batch of ``--runs`` paper runs, structure of arrays and one run per thread
[M robot-steps/s], and the same batch with ``precision="fast"`` (``fast``; ``--fast-only``: that
and the index only); each also as CPU time of the process (all threads), which a host shared with
other jobs disturbs far less than the wall time.  ``--mujoco`` (with the ``mujoco`` extra): the
MuJoCo plant instead, 5 s of T-NTSM of the ``mujoco`` scenario: the compiled loop (``mj_run``)
and the Python loop (``mj_python``), and each with MuJoCo's step replaced by a no-op
(``mj_loop_alone``, ``mj_python_alone``: the loops' own cost, which the engine's steps would
otherwise hide).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

import _history

WORKER = r"""
import json, sys, time
import smctrack as st
from smctrack.engine.batch import batch_arrays, run_batch_arrays

n_runs = int(sys.argv[1])
setup = st.builtin_scenario("paper").setups(["tntsm"])[0]
ref = setup.reference_samples()
n_steps = ref.t.size - 1
s_idx = st.Setup(**{**setup.__dict__, "final_time": 0.2})
unc = [st.Uncertainty(m_c=1.0 + 0.4 * i / n_runs, I_c=1.2) for i in range(n_runs)]
setups = [st.Setup(**{**setup.__dict__, "uncertainty": u}) for u in unc]
arrays = batch_arrays(setups, ref)
st.simulate(setup, reference=ref)
st.simulate(s_idx, backend="python")
for layout in ("soa", "per-run"):
    run_batch_arrays(batch_arrays(setups[:2], ref), layout)
run_batch_arrays(batch_arrays(setups[:2], ref), precision="fast")


def timed(fn):  # (wall seconds, CPU seconds of the process: all threads) of one call
    t0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - t0, time.process_time() - c0


def one_run():
    wall, cpu = timed(lambda: st.simulate(setup, reference=ref))
    return {"one_run_ms": wall * 1e3, "one_run_cpu_ms": cpu * 1e3}


def index():
    wall, cpu = timed(lambda: st.simulate(s_idx, backend="python"))
    return {"index_ns": wall / 200 * 1e9, "index_cpu_ns": cpu / 200 * 1e9}


def batch(layout, precision="exact"):
    name = layout if precision == "exact" else precision
    def job():
        wall, cpu = timed(lambda: run_batch_arrays(arrays, layout, precision=precision))
        work = n_runs * n_steps
        cpu_ns = cpu / work * 1e9
        return {f"{name}_Msteps": work / 1e6 / wall, f"{name}_cpu_ns_per_step": cpu_ns}

    return job


jobs = {"one_run": one_run, "index": index, "soa": batch("soa"), "per-run": batch("per-run")}
jobs["fast"] = batch("soa", "fast")
if sys.argv[2:] == ["mujoco"]:
    import ctypes

    import mujoco
    from numba import cfunc, types

    try:
        from smctrack.engine import simulate_mujoco as pm
    except ImportError:  # a tree from before the engine/ layout
        from smctrack import simulate_mujoco as pm

    @cfunc(types.void(types.voidptr, types.voidptr))
    def no_step(model, data):  # an mj_step that leaves the engine as it is
        pass

    class NoEngine:  # the engine library with mj_step a no-op (its handlers as in a run)
        def __init__(self, lib):
            self._lib = lib
            self.mj_step = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_void_p)(no_step.address)

        def __getattr__(self, name):
            return getattr(self._lib, name)

    mj_setup = st.builtin_scenario("mujoco").with_changes(final_time=5.0).setups(["tntsm"])[0]
    mj_ref = mj_setup.reference_samples()

    def mj(name, compiled, engine):
        def job():
            real_lib, real_step = pm._engine_library, mujoco.mj_step
            if not engine:
                pm._engine_library = lambda m: NoEngine(real_lib(m))
                mujoco.mj_step = lambda model, data, nstep=1: None
            try:
                wall, cpu = timed(lambda: pm.simulate_mujoco(mj_setup, mj_ref, compiled=compiled))
            finally:
                pm._engine_library, mujoco.mj_step = real_lib, real_step
            return {f"{name}_ms": wall * 1e3, f"{name}_cpu_ms": cpu * 1e3}

        return job

    jobs["mj_run"] = mj("mj_run", True, True)
    jobs["mj_python"] = mj("mj_python", False, True)
    jobs["mj_loop_alone"] = mj("mj_loop_alone", True, False)
    jobs["mj_python_alone"] = mj("mj_python_alone", False, False)
    for job in ("mj_run", "mj_python", "mj_loop_alone", "mj_python_alone"):
        jobs[job]()  # compile or load the loops
print("ready", flush=True)
for line in sys.stdin:
    print(json.dumps({"job": line.strip(), "value": jobs[line.strip()]()}), flush=True)
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("trees", nargs=2, help="the src folders of A and B")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--fast-only", action="store_true", help='only precision="fast" and the index')
    _history.add_arguments(ap)
    ap.add_argument("--mujoco", action="store_true", help="the MuJoCo plant's loops and the index")
    args = ap.parse_args()
    workers = {}
    for name, src in zip("AB", args.trees, strict=True):
        env = {**os.environ, "PYTHONPATH": os.path.abspath(src)}
        p = subprocess.Popen(
            [sys.executable, "-c", WORKER, str(args.runs), *(["mujoco"] if args.mujoco else [])],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        assert p.stdout is not None and p.stdout.readline().strip() == "ready"
        workers[name] = p
    jobs: tuple[str, ...] = ("one_run", "index", "soa", "per-run", "fast")
    if args.fast_only:
        jobs = ("index", "fast")
    elif args.mujoco:
        jobs = ("index", "mj_run", "mj_python", "mj_loop_alone", "mj_python_alone")
    vals: dict = {}
    for _ in range(args.rounds):
        for job in jobs:
            for w, p in workers.items():  # A B, then B A in the next job: no fixed order bias
                assert p.stdin is not None and p.stdout is not None
                p.stdin.write(job + "\n")
                p.stdin.flush()
                for fig, v in json.loads(p.stdout.readline())["value"].items():
                    vals.setdefault(fig, {}).setdefault(w, []).append(v)
        workers = dict(reversed(list(workers.items())))
    for p in workers.values():
        assert p.stdin is not None
        p.stdin.close()
        p.wait()
    out = {}
    for job in vals:
        best = max if job.endswith("Msteps") else min
        row = {}
        for w in "AB":
            xs = vals[job][w]
            row[w] = {"best": best(xs), "median": statistics.median(xs), "n": len(xs)}
        row["B/A best"] = row["B"]["best"] / row["A"]["best"]
        out[job] = row
        print(
            f"{job:24s} A best {row['A']['best']:8.2f} median {row['A']['median']:8.2f} | "
            f"B best {row['B']['best']:8.2f} median {row['B']['median']:8.2f} | "
            f"B/A best {row['B/A best']:.3f}"
        )
    print(json.dumps(out))
    trees = {"A": os.path.abspath(args.trees[0]), "B": os.path.abspath(args.trees[1])}
    _history.record(args, "ab_compare", {"trees": trees, "runs": args.runs, "figures": out})


if __name__ == "__main__":
    main()

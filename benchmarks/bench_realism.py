"""The realism pack in the structure-of-arrays batch: pack on against pack off, and pack off
against another source tree (``main``), interleaved, one worker process per tree.

    git archive main src | tar -x -C /tmp/main-src
    python benchmarks/bench_realism.py /tmp/main-src/src [--rounds 7] [--runs 256]
                                       [--final-time 10] [--threads 1] [--no-history]

Batches (``--runs`` runs each, ``--final-time`` s at 1 kHz, ``--threads`` threads):

* ``paper``: the paper's T-NTSM runs (torque source, ``m_c`` spread as in bench.py [4]);
  ``paper+pack`` the same runs with the ``[sensing]`` and ``[actuation]`` tables of the built-in
  ``robot-realistic`` scenario (1024-count encoders, a filtered speed, odometry fused with a
  30 Hz pose, one sample of command delay, a dead band, friction);
* ``realistic``: ``robot-realistic`` without its two tables (DC motors, noise), ``realistic+pack``
  with them;

each in both precisions (``_fast``).  The tree given (A, e.g. main) runs the batches without
the pack; this checkout (B) runs all of them.  Each figure is the CPU time of the process per
robot-step [ns] (all threads; a host shared with other jobs disturbs it far less than the wall
time), min and median over the rounds; the workers and the jobs alternate in every round.
Ratios: B pack / B no pack (acceptance: <= 1.5) and B / A without the pack (within 5 %).
The host's load averages at the start and the end are printed and recorded.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

import _history

ROOT = Path(__file__).resolve().parents[1]

WORKER = r"""
import dataclasses, json, sys, time
import smctrack as st
from smctrack.engine.batch import batch_arrays, run_batch_arrays

runs, final_time, threads = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
pack = sys.argv[4] == "1"
paper = st.builtin_scenario("paper").with_changes(final_time=final_time).setups(["tntsm"])[0]
unc = [st.Uncertainty(m_c=1.0 + 0.4 * i / runs, I_c=1.2) for i in range(runs)]
base = {"paper": [dataclasses.replace(paper, uncertainty=u) for u in unc]}
if pack:
    rr = st.builtin_scenario("robot-realistic")
    real = rr.with_changes(final_time=final_time).setups(["tntsm"])[0]
    base["paper+pack"] = [
        dataclasses.replace(s, sensing=rr.sensing, actuation=rr.actuation) for s in base["paper"]
    ]
    off = dataclasses.replace(real, sensing=None, actuation=None)
    base["realistic"] = [dataclasses.replace(off, uncertainty=u) for u in unc]
    base["realistic+pack"] = [dataclasses.replace(real, uncertainty=u) for u in unc]
arrays = {k: batch_arrays(v) for k, v in base.items()}
n_steps = runs * round(final_time * 1000)
jobs = {}
for name, a in arrays.items():
    for prec in ("exact", "fast"):
        def job(a=a, prec=prec):
            t0, c0 = time.perf_counter(), time.process_time()
            out = run_batch_arrays(a, threads=threads, precision=prec)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            return {"cpu_ns": cpu / n_steps * 1e9, "wall_ns": wall / n_steps * 1e9,
                    "diverged": int(out[:, 8].sum())}
        jobs[name + ("" if prec == "exact" else "_fast")] = job
for job in jobs.values():
    job()  # compile or load the kernels
print(json.dumps(sorted(jobs)), flush=True)
for line in sys.stdin:
    print(json.dumps(jobs[line.strip()]()), flush=True)
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("baseline", help="the src folder of the tree to compare with (e.g. main's)")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--runs", type=int, default=256)
    ap.add_argument("--final-time", type=float, default=10.0)
    ap.add_argument("--threads", type=int, default=1)
    _history.add_arguments(ap)
    args = ap.parse_args()
    load_start = os.getloadavg()
    print(f"host load at the start: {load_start}, {len(os.sched_getaffinity(0))} cores")
    workers, jobs = {}, {}
    for name, src, pack in (("A", args.baseline, "0"), ("B", str(ROOT / "src"), "1")):
        env = {**os.environ, "PYTHONPATH": os.path.abspath(src)}
        cmd = [sys.executable, "-c", WORKER, str(args.runs), str(args.final_time)]
        p = subprocess.Popen(
            [*cmd, str(args.threads), pack],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=env,
        )
        assert p.stdout is not None
        jobs[name] = json.loads(p.stdout.readline())
        workers[name] = p
    order = [(w, j) for w in ("A", "B") for j in jobs[w]]
    vals: dict = {}
    for r in range(args.rounds):
        for w, job in order if r % 2 == 0 else reversed(order):
            p = workers[w]
            assert p.stdin is not None and p.stdout is not None
            p.stdin.write(job + "\n")
            p.stdin.flush()
            vals.setdefault(f"{w}:{job}", []).append(json.loads(p.stdout.readline()))
    for p in workers.values():
        assert p.stdin is not None
        p.stdin.close()
        p.wait()
    out: dict = {}
    for key, rows in vals.items():
        cpu = [x["cpu_ns"] for x in rows]
        wall = [x["wall_ns"] for x in rows]
        out[key] = {
            "cpu_ns": {"min": min(cpu), "median": statistics.median(cpu)},
            "wall_ns": {"min": min(wall), "median": statistics.median(wall)},
            "diverged": rows[0]["diverged"],
        }
        print(
            f"{key:22s} CPU ns/robot-step min {min(cpu):7.1f} median "
            f"{statistics.median(cpu):7.1f} | wall min {min(wall):7.1f} | diverged "
            f"{rows[0]['diverged']}"
        )

    def ratio(a: str, b: str) -> dict:
        per_round = [x["cpu_ns"] / y["cpu_ns"] for x, y in zip(vals[a], vals[b], strict=True)]
        return {
            "min": out[a]["cpu_ns"]["min"] / out[b]["cpu_ns"]["min"],
            "median_of_rounds": statistics.median(per_round),
        }

    ratios = {}
    for case in ("paper", "realistic"):
        for suffix in ("", "_fast"):
            ratios[f"{case}{suffix}: pack on / off"] = ratio(
                f"B:{case}+pack{suffix}", f"B:{case}{suffix}"
            )
    for suffix in ("", "_fast"):
        ratios[f"paper{suffix}: B off / A off"] = ratio(f"B:paper{suffix}", f"A:paper{suffix}")
    for k, v in ratios.items():
        print(f"{k:34s} {v['min']:.3f} (min / min), {v['median_of_rounds']:.3f} (median per round)")
    load_end = os.getloadavg()
    print(f"host load at the end: {load_end}")
    _history.record(
        args,
        "bench_realism",
        {
            "baseline": os.path.abspath(args.baseline),
            "runs": args.runs,
            "final_time": args.final_time,
            "threads": args.threads,
            "rounds": args.rounds,
            "load_start": [round(x, 2) for x in load_start],
            "figures": out,
            "ratios": ratios,
        },
    )


if __name__ == "__main__":
    main()

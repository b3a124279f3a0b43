"""Speed of ``smctrack tune`` on the realistic scenario (30 s at 1 kHz, motors, noise).

    python benchmarks/bench_tune.py [--trials 200] [--draws 64] [--controller tntsm] [--no-history]

Prints trials/s, the wall time of the trials and of the whole job (draws built, baseline,
held-out validation, outputs), and the fraction of the trials' time spent outside the batch
kernel (Optuna's sampling and SQLite storage, the objective's numpy): 1 - (time inside
``DrawSet.run``) / (wall time of the trials), with that outside time per trial in ms.  The
kernels are compiled (and cached) by a one-trial warm-up first, outside the timings.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import _history


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--draws", type=int, default=64)
    ap.add_argument("--controller", default="tntsm")
    ap.add_argument("--scenario", default="realistic")
    _history.add_arguments(ap)
    args = ap.parse_args()

    import smctrack as st
    from smctrack.studies.tune import TuneOptions, run_tune

    sc = st.builtin_scenario(args.scenario)
    with tempfile.TemporaryDirectory(prefix="bench-tune-") as tmp:
        run_tune(
            sc.with_changes(final_time=1.0),
            Path(tmp) / "warm",
            TuneOptions([args.controller], trials=1, draws=2, figures=False),
        )  # compile outside the timings
        t0 = time.perf_counter()
        doc = run_tune(
            sc,
            Path(tmp) / "t",
            TuneOptions([args.controller], trials=args.trials, draws=args.draws, figures=False),
        )
        wall = time.perf_counter() - t0
    d = doc["controllers"][args.controller]
    opt, kernel = d["optimize_seconds"], d["kernel_seconds"]
    res = {
        "scenario": args.scenario,
        "controller": args.controller,
        "trials": args.trials,
        "draws": args.draws,
        "trials_per_s": args.trials / opt,
        "trials_seconds": opt,
        "job_seconds": wall,
        "outside_kernel_fraction": 1.0 - kernel / opt,
        "outside_kernel_ms_per_trial": 1000 * (opt - kernel) / args.trials,
        "held_out": {
            "tuned": d["validation"]["tuned"][0]["values"],
            "untuned": d["validation"]["untuned"]["values"],
        },
    }
    print(f"{args.scenario} {args.controller}: {args.trials} trials x {args.draws} draws")
    print(f"  trials: {opt:.1f} s ({res['trials_per_s']:.2f} trials/s); whole job {wall:.1f} s")
    print(
        f"  outside the kernel: {100 * res['outside_kernel_fraction']:.1f} % of the trials' time "
        f"({res['outside_kernel_ms_per_trial']:.1f} ms per trial)"
    )
    print(
        f"  held-out score: tuned {res['held_out']['tuned']} vs untuned "
        f"{res['held_out']['untuned']}"
    )
    _history.record(args, "bench_tune", res)


if __name__ == "__main__":
    main()

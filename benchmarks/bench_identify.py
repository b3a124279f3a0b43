"""Coverage of identify's 95 % intervals on smctrack's own reduced plant, over seeded logs.

    PYTHONPATH=src python benchmarks/bench_identify.py [--seeds 50] [--duration 20] [--json FILE]

The excitation is ``smctrack excite``'s default (designed on the nominal robot, 10 N m, 0.5 m/s,
1 rad/s, 3 m), played on the paper's true plant (1.2 x nominal) with white noise of
``--noise`` rad/s (default 0.05) on both wheel speeds, one log per seed (the same motion, new
noise).  Each log goes through the CSV text (as a file would) and :func:`identify_log` with the
default 20 % held out.  Printed: for each parameter the share of seeds whose 95 % interval holds
the true value, the mean and standard deviation of the standardised errors (theta_hat - theta)
/ se (0 and 1 if the intervals are honest), the share where all three hold at once, and the
seconds per fit (parse + identify).  The acceptance asks for >= 90 % per parameter.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

import smctrack as st
from smctrack.studies.excite import ExciteSpec, csv_text, design, simulate_log
from smctrack.studies.identify import BASE_PARAMETERS, base_parameters, identify_log, parse_log


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--noise", type=float, default=0.05)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    nominal = st.RobotParams()
    true = nominal.perturbed(st.Uncertainty(m_c=1.2, m_w=1.2, I_c=1.2, I_w=1.2, I_m=1.2))
    truth = base_parameters(true)
    exc = design(ExciteSpec(duration=args.duration, noise=args.noise), nominal)
    hits, z, secs = [], [], []
    for seed in range(args.seeds):
        text = csv_text(*simulate_log(exc, true, seed=seed))
        t0 = time.perf_counter()
        ident = identify_log(parse_log(text, f"seed{seed}.csv"), nominal)
        secs.append(time.perf_counter() - t0)
        ci = ident.interval()
        hits.append((ci[:, 0] <= truth) & (truth <= ci[:, 1]))
        z.append((ident.theta - truth) / ident.se)
    hits_a, z_a = np.array(hits), np.array(z)
    doc = {
        "seeds": args.seeds,
        "duration_s": args.duration,
        "noise_rad_s": args.noise,
        "coverage": {
            name: float(hits_a[:, i].mean()) for i, (_, name, _) in enumerate(BASE_PARAMETERS)
        },
        "all_three": float(np.all(hits_a, axis=1).mean()),
        "z_mean": {name: float(z_a[:, i].mean()) for i, (_, name, _) in enumerate(BASE_PARAMETERS)},
        "z_std": {name: float(z_a[:, i].std()) for i, (_, name, _) in enumerate(BASE_PARAMETERS)},
        "seconds_per_fit_median": float(np.median(secs)),
    }
    for i, (_, name, _) in enumerate(BASE_PARAMETERS):
        print(
            f"{name:>6}: inside the 95 % interval in {int(hits_a[:, i].sum())} of {args.seeds} "
            f"({100 * hits_a[:, i].mean():.0f} %); z mean {z_a[:, i].mean():+.2f}, std "
            f"{z_a[:, i].std():.2f}"
        )
    print(
        f"all three at once: {100 * doc['all_three']:.0f} %; "
        f"{doc['seconds_per_fit_median']:.2f} s per fit"
    )
    if args.json is not None:
        args.json.write_text(json.dumps(doc, indent=2) + "\n")
    return doc


if __name__ == "__main__":
    main()

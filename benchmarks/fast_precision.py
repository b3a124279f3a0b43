"""precision="fast" against "exact": metric differences and speed on 1,000 paper runs.

    python benchmarks/fast_precision.py [--runs 1000] [--rounds 3] [--no-history]

For each controller of the paper scenario: a batch of ``--runs`` paper runs (platform mass
1.0-1.4x, inertia 1.2x, as benchmarks/bench.py's batch) through the exact SoA kernel and its
fast-math variant (smctrack.engine.fastmath, default route); prints the largest relative
difference of every metric (docs/results.md quotes it) and robot-steps/s of both, measured
interleaved (exact, fast, exact, fast, ...; min and median over the rounds), and the time of
the fast variant's first call in this process (compile, or load from the kernel cache).
"""

from __future__ import annotations

import argparse
import statistics
import time

import _history
import numpy as np

import smctrack as st
from smctrack.engine.batch import BATCH_COLUMNS, batch_arrays, run_batch_arrays


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--rounds", type=int, default=3)
    _history.add_arguments(ap)
    args = ap.parse_args()
    sc = st.builtin_scenario("paper")
    doc: dict = {"runs": args.runs, "rounds": args.rounds, "controllers": {}}
    metrics = [c for c in BATCH_COLUMNS if c not in ("status", "t_stop")]
    print(f"| controller | {' | '.join(metrics)} |")
    print(f"|---|{'---|' * len(metrics)}")
    for label in sc.controllers:
        setup = sc.setups([label])[0]
        ref = setup.reference_samples()
        n = args.runs
        runs = [
            st.Setup(
                **{
                    **setup.__dict__,
                    "uncertainty": st.Uncertainty(m_c=1.0 + 0.4 * i / n, I_c=1.2),
                }
            )
            for i in range(n)
        ]
        a = batch_arrays(runs, ref)
        exact = run_batch_arrays(a)
        t0 = time.perf_counter()
        fast = run_batch_arrays(a, precision="fast")
        first = time.perf_counter() - t0
        assert np.array_equal(
            exact[:, BATCH_COLUMNS.index("status")], fast[:, BATCH_COLUMNS.index("status")]
        )
        same = (fast == exact) | (np.isnan(fast) & np.isnan(exact))
        rel = np.where(same, 0.0, np.abs(fast - exact) / np.maximum(np.abs(exact), 1e-300))
        worst = dict(zip(BATCH_COLUMNS, rel.max(axis=0).tolist(), strict=True))
        times: dict[str, list[float]] = {"exact": [], "fast": []}
        for _ in range(args.rounds):
            for k in times:
                t0 = time.perf_counter()
                run_batch_arrays(a, precision=k)
                times[k].append(time.perf_counter() - t0)
        work = n * (ref.t.size - 1) / 1e6
        speed = {
            k: {"max": work / min(v), "median": work / statistics.median(v)}
            for k, v in times.items()
        }
        ratio = [e / f for e, f in zip(times["exact"], times["fast"], strict=True)]
        doc["controllers"][label] = {
            "max_rel_diff": worst,
            "Msteps": speed,
            "speedup": {"min": min(ratio), "median": statistics.median(ratio)},
            "fast_first_call_s": first,
        }
        print(f"| {label} | {' | '.join(f'{worst[m]:.1e}' for m in metrics)} |", flush=True)
    print()
    for label, d in doc["controllers"].items():
        s = d["Msteps"]
        print(
            f"{label}: exact {s['exact']['max']:.1f} / {s['exact']['median']:.1f}, fast "
            f"{s['fast']['max']:.1f} / {s['fast']['median']:.1f} M robot-steps/s (best / median)"
            f"; fast / exact per round min {d['speedup']['min']:.2f} / median "
            f"{d['speedup']['median']:.2f}; fast first call {d['fast_first_call_s']:.1f} s"
        )
    _history.record(args, "fast_precision", doc)


if __name__ == "__main__":
    main()

"""Peak memory of a sweep's aggregation: 10^6 runs x 3 controllers, from chunk files on disk.

    python benchmarks/bench_sweep_memory.py [--runs N] [--dir FOLDER]

Synthesizes the chunk files (and their manifests) of a sweep of the paper scenario with realistic
rows (the drawn values and the metrics as the sweep writes them, about 2 % of ntsm's runs
diverged, so with empty metrics) without simulating anything, then resumes that sweep in a fresh
process: every chunk is verified (manifest, sha256, rows) and kept, runs.csv is streamed and the
summary computed.  Prints that process's peak RSS and its time; the target is < 1 GB.  Then,
in another fresh process, what ``smctrack sweep`` does next for its figures: runs.csv read back
as columns and the distribution figure drawn (peak RSS and time).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

VARY = """
[sweep]
[sweep.vary."uncertainty.m_c"]
dist = "uniform"
low = 0.8
high = 1.4

[sweep.vary."disturbance.pulses.0.amplitude"]
dist = "normal"
mean = 10.0
std = 3.0

[sweep.vary."controllers.*.kappa"]
dist = "choice"
values = [60.0, 90.0]
"""

CHILD = """
import json, resource, sys, time
from smctrack.studies.sweep import SweepPlan, run_sweep
a = json.loads(sys.argv[1])
plan = SweepPlan(open(a["toml"]).read(), a["runs"], 0, a["chunk"])
t0 = time.perf_counter()
s = run_sweep(plan, a["out"], resume=True)
dt = time.perf_counter() - t0
assert s["kept_chunks"] == s["chunks"] and s["computed_chunks"] == 0, s
print(json.dumps({"seconds": dt, "peak_rss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                  "ok": {k: v["status"] for k, v in s["controllers"].items()}}))
"""

FIGURES = """
import json, resource, sys, time
from pathlib import Path
from smctrack.output.plots import sweep_figures
from smctrack.studies.sweep import read_columns
out = Path(json.loads(sys.argv[1])["out"])
t0 = time.perf_counter()
c = read_columns(out / "runs.csv")
t1 = time.perf_counter()
sweep_figures(c, {}, out)
print(json.dumps({"read": t1 - t0, "draw": time.perf_counter() - t1,
                  "peak_rss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}))
"""


def synthesize(plan, out: Path, pool_rows: int = 1 << 15) -> int:
    """Write every chunk of ``plan`` (and its manifest) into ``out``/chunks; returns the bytes."""
    import smctrack.studies.sweep as sw

    rng = np.random.default_rng(0)
    labels = tuple(plan.scenario.controllers)
    cols = sw._columns(plan.spec)
    header = (sw._header(cols) + "\n").encode()
    nvary = len(plan.spec.vary)
    # a pool of realistic row tails (after "run,controller,") per controller, as repr() writes
    pools = {}
    for j, lab in enumerate(labels):
        scale = np.array([0.03, 0.02, 1.4e3, 1e5, 850.0, 0.56, 0.57, 5e5]) * (1 + 0.1 * j)
        metrics = scale * rng.lognormal(0.0, 0.2, size=(pool_rows, scale.size))
        vary = rng.uniform(0.5, 20.0, size=(pool_rows, nvary))
        diverged = rng.random(pool_rows) < (0.02 if lab == "ntsm" else 0.0)
        tails = []
        for n in range(pool_rows):
            v = ",".join(map(repr, vary[n].tolist()))
            if diverged[n]:
                tails.append(f"{v},{',' * (len(scale) - 1)},diverged,{rng.uniform(0, 1)!r}")
            else:
                tails.append(f"{v},{','.join(map(repr, metrics[n].tolist()))},ok,")
        pools[lab] = tails
    from smctrack.output.outdir import output_folder

    chunk_dir = out / "chunks"
    chunk_dir.mkdir(parents=True)
    total = 0
    # written as the sweep's own (interrupted) job would have, so that --resume may keep them
    with output_folder(out, "sweep", plan.fingerprint) as folder:
        for ci, runs in enumerate(plan.chunks()):
            at = int(rng.integers(pool_rows - len(runs)))
            lines = [
                f"{i},{lab},{pools[lab][at + n]}\n" for n, i in enumerate(runs) for lab in labels
            ]
            data = header + "".join(lines).encode()
            path, mpath = sw._chunk_paths(chunk_dir, ci)
            folder.record([path, mpath])
            path.write_bytes(data)
            mpath.write_text(json.dumps(sw._chunk_record(plan, ci, runs, labels, data)))
            total += len(data)
    return total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1_000_000)
    ap.add_argument(
        "--dir",
        type=Path,
        default=None,
        help="work folder (default: a temporary "
        "one, removed afterwards); needs about 0.9 GB per 10^6 runs, twice",
    )
    args = ap.parse_args()
    from smctrack import builtin_scenario, dump_scenario
    from smctrack.studies.sweep import SweepPlan

    work = Path(tempfile.mkdtemp(prefix="bench_sweep_", dir=args.dir))
    try:
        toml = dump_scenario(builtin_scenario("paper").model_copy(update={"sweep": None})) + VARY
        (work / "s.toml").write_text(toml)
        plan = SweepPlan(toml, args.runs, 0)
        t0 = time.perf_counter()
        nbytes = synthesize(plan, work / "out")
        print(
            f"synthesized {len(plan.chunks())} chunks of {args.runs:,} runs x "
            f"{len(plan.scenario.controllers)} controllers ({nbytes / 1e6:.0f} MB) in "
            f"{time.perf_counter() - t0:.1f} s"
        )
        spec = json.dumps(
            {
                "toml": str(work / "s.toml"),
                "runs": args.runs,
                "chunk": plan.chunk_size,
                "out": str(work / "out"),
            }
        )
        res = subprocess.run([sys.executable, "-c", CHILD, spec], capture_output=True, text=True)
        if res.returncode != 0:
            sys.exit(res.stderr)
        r = json.loads(res.stdout.strip().splitlines()[-1])
        peak = r["peak_rss_kb"] * 1024 / 2**30
        print(
            f"aggregation (verify every chunk, stream runs.csv, summary): peak RSS "
            f"{peak:.2f} GiB, {r['seconds']:.1f} s  [target < 1 GB: "
            f"{'met' if peak * 2**30 < 1e9 else 'NOT met'}]"
        )
        print(f"status counts: {r['ok']}")
        res = subprocess.run([sys.executable, "-c", FIGURES, spec], capture_output=True, text=True)
        if res.returncode != 0:
            sys.exit(res.stderr)
        r = json.loads(res.stdout.strip().splitlines()[-1])
        print(
            f"figures (runs.csv read back as columns, distributions.png): peak RSS "
            f"{r['peak_rss_kb'] / 2**20:.2f} GiB, read {r['read']:.1f} s, "
            f"draw {r['draw']:.1f} s"
        )
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()

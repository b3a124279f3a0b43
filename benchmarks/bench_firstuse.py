"""First use on a fresh install (issue 15 section 1): the wall time of ``smctrack sweep paper
--runs 1000`` (1,000 runs x 3 controllers, figures on) and of ``smctrack compare realistic``,
each cold (an empty kernel cache: a fresh ``SMCTRACK_CACHE_DIR``, what a fresh install has) and
then warm (the same cache again), for these sources and for a baseline copy of the sources,
interleaved (baseline, new, baseline, new, ...).

    python benchmarks/bench_firstuse.py --baseline /tmp/base/src [--rounds 2] [--no-history]

``--baseline`` and ``--new`` (default: this checkout's ``src``) are folders holding a
``smctrack`` package (e.g. ``git archive HEAD src | tar -x -C /tmp/base``); without
``--baseline`` only the new sources are measured.  One cold and one warm run of the new sources
are repeated with ``--profile`` and their per-phase tables printed (stderr of the command; not
in the timings).  Every output and
cache folder is a temporary folder, removed at the end.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import _history

SRC = Path(__file__).resolve().parents[1] / "src"
CASES = {
    "sweep": ["sweep", "paper", "--runs", "1000"],
    "compare": ["compare", "realistic"],
}


def run(
    src: Path, args: list[str], cache: Path, out: Path, extra=(), env_extra=None
) -> tuple[float, str]:
    """(wall seconds, stderr) of ``python -m smctrack.cli ARGS --out OUT --overwrite``."""
    env = {**os.environ, "PYTHONPATH": str(src), "SMCTRACK_CACHE_DIR": str(cache)}
    env.update(env_extra or {})
    t0 = time.perf_counter()
    p = subprocess.run(
        [sys.executable, "-m", "smctrack.cli", *args, "--out", str(out), "--overwrite", *extra],
        env=env,
        capture_output=True,
        text=True,
    )
    dt = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"{src}: {' '.join(args)} failed:\n{p.stderr}")
    return dt, p.stderr


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", type=Path, default=None, help="folder with the old smctrack")
    ap.add_argument(
        "--new", type=Path, default=SRC, help="folder with the new smctrack (default: ../src)"
    )
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--cases", nargs="+", choices=list(CASES), default=list(CASES))
    ap.add_argument("--no-profile", action="store_true", help="skip the --profile tables")
    ap.add_argument(
        "--serial-too",
        action="store_true",
        help="also the new sources with SMCTRACK_COMPILE_PROCESSES=1 (no parallel compile)",
    )
    _history.add_arguments(ap)
    args = ap.parse_args()
    new = args.new
    variants = {"new": new} if args.baseline is None else {"baseline": args.baseline, "new": new}
    if args.serial_too:
        variants["new-serial"] = new
    times: dict[str, list[float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp_path = Path(tmp)
        for r in range(args.rounds):
            for case in args.cases:
                cmd = CASES[case]
                for name, src in variants.items():
                    cache = tmp_path / f"cache-{name}-{case}-{r}"
                    out = tmp_path / f"out-{name}-{case}"
                    serial = {"SMCTRACK_COMPILE_PROCESSES": "1"} if name == "new-serial" else {}
                    cold, _ = run(src, cmd, cache, out, env_extra=serial)
                    warm, _ = run(src, cmd, cache, out, env_extra=serial)
                    times.setdefault(f"{case} cold {name}", []).append(cold)
                    times.setdefault(f"{case} warm {name}", []).append(warm)
                    print(
                        f"round {r + 1} {case} {name}: cold {cold:6.1f} s, warm {warm:5.1f} s",
                        flush=True,
                    )
        print()
        for key, xs in times.items():
            print(f"{key:24s} min {min(xs):6.1f} s  median {statistics.median(xs):6.1f} s")
        for case in args.cases:
            for n in variants:
                cold = statistics.median(times[f"{case} cold {n}"])
                warm = statistics.median(times[f"{case} warm {n}"])
                print(f"{case} {n}: cold / warm (medians) = {cold / warm:.2f}x")
        for case in [] if args.no_profile else args.cases:  # where the seconds go
            cmd = CASES[case]
            cache = tmp_path / f"cache-profile-{case}"
            for label in ("cold", "warm"):
                _, err = run(new, cmd, cache, tmp_path / f"out-p-{case}", ["--profile"])
                table = err[err.find("profile (") :]
                print(f"\n{case}, {label}, --profile:\n{table}")
    sources = {name: str(src) for name, src in variants.items()}
    _history.record(args, "bench_firstuse", {"sources": sources, "seconds": times})


if __name__ == "__main__":
    main()

"""Start-up of the command line: the wall time of ``smctrack --version``, ``--help``,
``scenarios``, ``show paper`` and an error for a bad argument (``show nope``), for these sources
and for a baseline copy of the sources, interleaved (baseline, new, baseline, new, ...).

    python benchmarks/bench_startup.py [--baseline /tmp/base/src] [--rounds 9] [--no-history]

``--baseline`` and ``--new`` (default: this checkout's ``src``) are folders holding a
``smctrack`` package (e.g. ``git archive a8b7621 src | tar -x -C /tmp/base``).  Each command
runs through ``python -m smctrack`` (``python -m smctrack.cli`` for sources without a
``__main__``); the first round warms the byte-code caches and is not counted.  Reports min and
median seconds.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import _history

SRC = Path(__file__).resolve().parents[1] / "src"
CASES = {
    "--version": ["--version"],
    "--help": ["--help"],
    "scenarios": ["scenarios"],
    "show paper": ["show", "paper"],
    "show nope (error)": ["show", "nope"],
}


def once(src: Path, args: list[str]) -> float:
    module = "smctrack" if (src / "smctrack" / "__main__.py").is_file() else "smctrack.cli"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPATH"] = str(src)
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", module, *args], env=env, capture_output=True)
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", type=Path)
    ap.add_argument("--new", type=Path, default=SRC)
    ap.add_argument("--rounds", type=int, default=9)
    _history.add_arguments(ap)
    a = ap.parse_args()
    trees = {"new": a.new} | ({"baseline": a.baseline} if a.baseline else {})
    times: dict[str, dict[str, list[float]]] = {t: {c: [] for c in CASES} for t in trees}
    for r in range(a.rounds + 1):
        for case, args in CASES.items():
            for tree, src in trees.items():
                dt = once(src, args)
                if r:  # (round 0 writes the byte-code caches)
                    times[tree][case].append(dt)
    out = {
        "load_average": os.getloadavg(),
        "rounds": a.rounds,
        "seconds": {
            tree: {c: {"min": min(v), "median": statistics.median(v)} for c, v in per.items()}
            for tree, per in times.items()
        },
    }
    for case in CASES:
        row = "  ".join(
            f"{tree} {out['seconds'][tree][case]['min']:.3f} / "
            f"{out['seconds'][tree][case]['median']:.3f} s"
            for tree in trees
        )
        print(f"{case:20s} (min / median)  {row}")
    _history.record(a, "bench_startup", out)


if __name__ == "__main__":
    main()

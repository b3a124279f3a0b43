"""The measurement history: every benchmark run appends one JSON object, one line, to
``benchmarks/history.jsonl`` (docs/results.md quotes the latest of each benchmark).

A record::

    {"date": "2026-12-25T08:50:12+00:00", "commit": "a60e79a", "dirty": false,
     "host": {"cpu": "AMD EPYC", "cores": 2, "load": [1.9, 1.4, 2.2], "python": "3.12.3",
              "numba": "0.68.1", "smctrack": "0.1.0"},
     "benchmark": "bench_startup", "command": "python benchmarks/bench_startup.py --rounds 7",
     "numbers": {...}, "note": "..."}

``date`` is UTC at the end of the run, ``commit`` the checkout's ``HEAD`` (``dirty``: its
``src`` or ``benchmarks`` differ from it; ``null`` outside a git checkout), ``host.load`` the
1-, 5- and 15-minute load averages at the end of the run, ``numbers`` what the script measured
(its own keys; a baseline's sources are named there), ``note`` optional free text.  Records
taken before the scripts wrote this file were converted from their result files and from the
text of docs/results.md: their ``host.cpu`` and ``host.load`` are ``null`` (not recorded),
``host.load_range`` is the load average's range as noted then, ``date`` is only a day where no
time was noted, and ``note`` says where ``commit`` came from.

    python benchmarks/_history.py [BENCHMARK] [--all]   # the latest record (of each benchmark)
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
HISTORY = ROOT / "benchmarks" / "history.jsonl"


def add_arguments(ap: argparse.ArgumentParser) -> None:
    """``--history FILE`` (default benchmarks/history.jsonl) and ``--no-history``."""
    ap.add_argument(
        "--history",
        type=Path,
        default=HISTORY,
        help="append this run's record to FILE (default: benchmarks/history.jsonl)",
    )
    ap.add_argument("--no-history", action="store_true", help="record nothing")


def _git(*args: str) -> str | None:
    try:
        res = subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True)
    except OSError:
        return None
    return res.stdout.strip() if res.returncode == 0 else None


def _cpu() -> str | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def host() -> dict[str, Any]:
    """The machine and the versions this process runs on."""
    affinity = getattr(os, "sched_getaffinity", None)
    info: dict[str, Any] = {
        "cpu": _cpu(),
        "cores": len(affinity(0)) if affinity else os.cpu_count(),
        "load": [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None,
        "python": platform.python_version(),
    }
    for name in ("numba", "smctrack"):
        mod = sys.modules.get(name)
        if mod is not None:
            info[name] = getattr(mod, "__version__", None)
    return info


def record(
    args: argparse.Namespace, benchmark: str, numbers: dict, note: str | None = None
) -> dict | None:
    """Append a record of ``numbers`` to ``args.history`` (unless ``args.no_history``)."""
    if getattr(args, "no_history", False):
        return None
    commit = _git("rev-parse", "--short", "HEAD")
    status = _git("status", "--porcelain", "--", "src", "benchmarks")
    entry: dict[str, Any] = {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "commit": commit,
        "dirty": None
        if status is None
        else any(not ln.endswith("history.jsonl") for ln in status.splitlines()),
        "host": host(),
        "benchmark": benchmark,
        "command": " ".join(["python", *sys.argv]),
        "numbers": numbers,
    }
    if note:
        entry["note"] = note
    path = Path(args.history)
    with path.open("a", encoding="utf-8") as f:
        f.write(json.dumps(entry, separators=(",", ":")) + "\n")
    print(f"recorded in {path}", file=sys.stderr)
    return entry


def load(path: Path = HISTORY) -> list[dict]:
    """Every record of ``path``, oldest first."""
    if not path.exists():
        return []
    return [json.loads(ln) for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip()]


def main() -> None:
    ap = argparse.ArgumentParser(description="the latest record of each benchmark")
    ap.add_argument("benchmark", nargs="?", help="only this benchmark")
    ap.add_argument("--all", action="store_true", help="every record, not only the latest")
    ap.add_argument("--history", type=Path, default=HISTORY)
    a = ap.parse_args()
    rows = [r for r in load(a.history) if a.benchmark in (None, r["benchmark"])]
    if not a.all:
        rows = list({r["benchmark"]: r for r in rows}.values())
    for r in rows:
        print(json.dumps(r, indent=None if a.all else 1))


if __name__ == "__main__":
    main()

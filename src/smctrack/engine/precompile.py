"""Compile a command's pending kernels in parallel processes that fill the kernel cache.

On a fresh install a sweep compiles one structure-of-arrays specialisation per controller kind
(and the closed loop for its worst-run figures) one after another.  :func:`precompile` shares
the kernels that are neither in memory nor on disk
(:func:`smctrack.kernel.jitcache.needs_compile`) among this process and up to
:func:`compile_processes` - 1 child processes: by default one child per idle core, at most
:data:`MAX_PROCESSES` processes (two on the idle 2-core host of ``docs/results.md`` cut a cold
1,000-run paper sweep from 20.3 to 16.1 s; on the same host busy with other work they were
slower than one, so a machine whose load average leaves less than half a core idle compiles in
this process alone); ``SMCTRACK_COMPILE_PROCESSES=N`` fixes the number (1: no child process).
Each process compiles its share by running it once on one run of the scenario; the children only
fill the disk cache, from which this process then loads their kernels: the code is the one the
serial path compiles, so results are the same bits.  numba's cache saves are serialised by a
file lock (:func:`smctrack.kernel.jitcache.install`).  The children are terminated when this
process is interrupted (Ctrl-C, SIGTERM) and ignore Ctrl-C themselves.

A child is ``python -m smctrack.engine.precompile`` reading ``{"scenario": TOML, "jobs": [...]}`` as
JSON on stdin; it writes nothing but the kernel cache.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
from dataclasses import dataclass

from ..kernel.jitcache import (
    host_load,
    needs_compile,
    precision_of,
    share_compiles,
    shareable,
    sweep_kernels,
)

__all__ = [
    "Job",
    "MAX_PROCESSES",
    "pending_jobs",
    "plan_shares",
    "precompile",
    "compile_processes",
    "cores_and_load",
]


@dataclass(frozen=True)
class Job:
    """One kernel to compile: ``what`` is ``"soa"`` (the batch specialisation of controller
    ``label``) or ``"loop"`` (the single-run closed loop, shared by every built-in law)."""

    what: str
    label: str


#: the most processes the default of :func:`compile_processes` uses (a sweep's kernels: one
#: batch specialisation per controller kind and the closed loop)
MAX_PROCESSES = 4


def cores_and_load() -> tuple[int, float]:
    """(the cores this process may use, the machine's 1-minute load average: its runnable
    processes, 0.0 where unknown): :func:`smctrack.kernel.jitcache.host_load`."""
    load, cores = host_load()
    return cores, load


def compile_processes() -> int:
    """``$SMCTRACK_COMPILE_PROCESSES`` (>= 1); by default this process plus one per idle core
    (the cores less the load average, rounded), at most the cores and :data:`MAX_PROCESSES`:
    1 (no child process) where less than half a core is idle.  A container's CPU quota is not
    seen (only the affinity mask)."""
    raw = os.environ.get("SMCTRACK_COMPILE_PROCESSES", "")
    if not raw:
        cores, load = cores_and_load()
        return max(1, min(MAX_PROCESSES, cores, round(cores - load) + 1))
    try:
        n = int(raw)
    except ValueError:
        raise ValueError(
            f"SMCTRACK_COMPILE_PROCESSES: must be a whole number >= 1, got {raw!r}"
        ) from None
    if n < 1:
        raise ValueError(f"SMCTRACK_COMPILE_PROCESSES: must be a whole number >= 1, got {raw!r}")
    return n


def pending_jobs(scenario, batch: bool = True, loop: bool = True) -> list[Job]:
    """The kernels running ``scenario`` needs that are neither in memory nor in the disk cache:
    with ``batch`` each controller's batch specialisation
    (:func:`smctrack.kernel.jitcache.sweep_kernels`), with ``loop`` the closed loop.
    Laws registered at run time and the MuJoCo plant are left out
    (:func:`smctrack.kernel.jitcache.shareable`: their kernels are never on disk)."""
    from .simulate import _closed_loop

    jobs: list[Job] = []
    if batch:
        for setup, kernel, constants in sweep_kernels(scenario):
            if shareable(setup) and needs_compile(kernel, constants):
                jobs.append(Job("soa", setup.label))
    first = next((s for s in scenario.setups() if shareable(s)), None)
    if loop and first is not None and needs_compile(_closed_loop):
        jobs.append(Job("loop", first.label))
    return jobs


def plan_shares(jobs: list[Job], processes: int) -> list[list[Job]]:
    """``jobs`` shared among at most ``processes`` processes (the first is this one), each job
    to the least loaded so far (the batch jobs first) by the compile times of
    :data:`~smctrack.kernel.jitcache.COMPILE_SECONDS`: a process's first batch specialisation costs
    more than its next ones (they share the pieces compiled with it)
    (:func:`smctrack.kernel.jitcache.share_compiles`)."""
    return [[jobs[i] for i in share] for share in share_compiles([j.what for j in jobs], processes)]


def compile_jobs(scenario, jobs: list[Job]) -> None:
    """Compile ``jobs`` here: each runs once on one run of ``scenario``."""
    from .batch import batch_arrays, run_batch_arrays
    from .simulate import simulate

    for job in jobs:
        setup = scenario.setups([job.label])[0]
        if job.what == "soa":
            run_batch_arrays(batch_arrays([setup]), threads=1, precision=precision_of(scenario))
        else:
            simulate(setup)


def precompile(
    scenario, batch: bool = True, loop: bool = True, waiting=None, processes: int | None = None
) -> int:
    """Compile the kernels of :func:`pending_jobs` in ``processes`` (default
    :func:`compile_processes`) processes; returns the number of child processes used (0:
    nothing pending, or one process).
    ``waiting()``, a context manager (e.g. a status line), is entered while this process waits
    for the children."""
    from ..studies.scenario import dump_scenario

    jobs = pending_jobs(scenario, batch, loop)
    shares = plan_shares(jobs, compile_processes() if processes is None else processes)
    if len(shares) <= 1:
        return 0  # the command compiles what it needs as it goes
    payload = [
        json.dumps({"scenario": dump_scenario(scenario), "jobs": [[j.what, j.label] for j in s]})
        for s in shares[1:]
    ]
    children: list[subprocess.Popen] = []
    try:
        for text in payload:
            child = subprocess.Popen(
                [sys.executable, "-m", "smctrack.engine.precompile"],
                stdin=subprocess.PIPE,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
            children.append(child)
            assert child.stdin is not None
            child.stdin.write(text.encode())
            child.stdin.close()
        compile_jobs(scenario, shares[0])
        with waiting() if waiting is not None else contextlib.nullcontext():
            for child in children:
                child.wait()  # a child that failed leaves its kernels to this process
    finally:
        for child in children:
            if child.poll() is None:
                child.terminate()
        for child in children:
            try:
                child.wait(timeout=10)
            except subprocess.TimeoutExpired:  # pragma: no cover - a child stuck in LLVM
                child.kill()
                child.wait()
    return len(children)


def _child() -> None:
    """``python -m smctrack.engine.precompile``: compile the jobs given on stdin (JSON)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent ends it on Ctrl-C
    from ..studies.scenario import loads_scenario

    doc = json.loads(sys.stdin.read())
    compile_jobs(loads_scenario(doc["scenario"]), [Job(w, lab) for w, lab in doc["jobs"]])


if __name__ == "__main__":
    _child()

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

A child is ``python -m smctrack.studies.precompile`` reading
``{"scenario": TOML, "jobs": [...]}`` as JSON on stdin; it writes nothing but the kernel cache.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
from dataclasses import dataclass

from ..kernel.jitcache import installed, needs_compile

__all__ = [
    "compile_estimate",
    "compile_plan",
    "sweep_kernels",
    "shareable",
    "precision_of",
    "COMPILE_SECONDS",
    "COMPILE_HOST",
    "host_load",
    "load_factor",
    "Job",
    "MAX_PROCESSES",
    "pending_jobs",
    "plan_shares",
    "precompile",
    "compile_processes",
    "cores_and_load",
]


#: measured cold compile times [s] on the idle 2-core host of docs/results.md (numba 0.68,
#: 2026-12-15, 15:31-15:38 UTC): the closed loop of ``simulate`` 4 s; a process's first
#: structure-of-arrays batch specialisation 6 s, each further 2 s (they share the pieces
#: compiled with the first)
COMPILE_SECONDS = {"closed_loop": 4.0, "soa_first": 6.0, "soa_next": 2.0}
#: the host that :data:`COMPILE_SECONDS` was measured on, as the compile notice names it
COMPILE_HOST = "2 idle cores"


def host_load() -> tuple[float, int]:
    """(the host's 1-minute load average, the cores this process may run on); load 0.0 where
    the system does not report one."""
    try:
        load = os.getloadavg()[0]
    except (AttributeError, OSError):  # pragma: no cover - no load average on this system
        load = 0.0
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cores = os.cpu_count() or 1
    return load, max(1, cores)


def load_factor(processes: int = 1, load: float | None = None, cores: int | None = None) -> float:
    """How many times longer than on an idle host compiling in ``processes`` processes takes
    on a host with ``load`` runnable processes on average over ``cores`` (default:
    :func:`host_load`): each compiling process gets ``cores / (load + processes)`` of a core,
    at most a whole one; 1.0 on an idle host."""
    if load is None or cores is None:
        load, cores = host_load()
    return max(1.0, (load + max(1, processes)) / max(1, cores))


def share_compiles(kinds: list[str], processes: int) -> list[list[int]]:
    """The compile jobs ``kinds`` (each ``"soa"`` or ``"loop"``) shared among at most
    ``processes`` processes: lists of job indices, the first for this process; each job to the
    least loaded process so far (the batch jobs first), by :data:`COMPILE_SECONDS`."""
    shares: list[list[int]] = [[] for _ in range(max(1, min(processes, len(kinds))))]
    load = [0.0] * len(shares)
    for j in sorted(range(len(kinds)), key=lambda j: kinds[j] != "soa"):
        i = min(range(len(shares)), key=lambda k: (load[k], k))
        load[i] += _cost(kinds[j], [kinds[m] for m in shares[i]])
        shares[i].append(j)
    return [s for s in shares if s]


def _cost(kind: str, before: list[str]) -> float:
    """Seconds of the compile job ``kind`` in a process that compiled ``before`` already."""
    if kind == "loop":
        return COMPILE_SECONDS["closed_loop"]
    return COMPILE_SECONDS["soa_next" if "soa" in before else "soa_first"]


def share_seconds(kinds: list[str], processes: int) -> float:
    """The wall seconds of compiling ``kinds`` in :func:`share_compiles`'s shares (the most
    loaded process's)."""
    shares = share_compiles(kinds, processes)
    return max(
        (sum(_cost(kinds[j], [kinds[m] for m in s[:n]]) for n, j in enumerate(s)) for s in shares),
        default=0.0,
    )


def precision_of(scenario) -> str:
    """The batch kernel's precision of a sweep of ``scenario`` (``[sweep] precision``)."""
    return "exact" if scenario.sweep is None else scenario.sweep.kernel_precision


def compile_estimate(scenario, batch: bool = False, processes: int = 1, loop: bool = True) -> float:
    """Seconds of kernel compilation that running ``scenario`` will take before its first
    result (0.0 when every kernel it needs is compiled in memory or cached on disk).

    Single runs (``simulate``, ``reproduce``, ``compare``, ``animate``) need the closed loop;
    with ``batch`` (``sweep``) each controller also needs its batch specialisation (controller
    kind, disturbance frame, motor, switching function; the fast-math copy for ``[sweep]
    precision = "fast"``), compiled in ``processes`` processes
    (:func:`precompile`; laws registered at run time compile in this one), and
    the closed loop only with ``loop`` (the worst-run figures).
    """
    return compile_plan(scenario, batch, processes, loop)[0]


def _kernel_of(setup, base):
    """``base``, or its copy linked to the law registered at run time that ``setup`` runs
    (never on disk)."""
    from ..control.smc import CONTROLLERS

    return CONTROLLERS[setup.controller.kind].kernel(base)


def _loop_base(setup):
    """The closed-loop kernel ``simulate`` runs for ``setup``: the realism pack's
    (``_closed_loop_rx``) when it has the pack on, else ``_closed_loop``."""
    from ..engine.simulate import _closed_loop, _closed_loop_rx

    return _closed_loop_rx if setup.realism else _closed_loop


def shareable(setup) -> bool:
    """Whether :func:`precompile` may compile ``setup``'s kernels in another process (a
    built-in law on the reduced plant: its kernels are on disk once compiled; and the kernel
    cache in place, whose saves are locked: :func:`smctrack.kernel.jitcache.installed`)."""
    from ..control.smc import CONTROLLERS

    spec = CONTROLLERS[setup.controller.kind]
    return spec.builtin and setup.plant.kind != "mujoco" and installed()


def sweep_kernels(scenario):
    """One ``(setup, kernel, constants)`` per distinct batch specialisation that a sweep of
    ``scenario`` runs: ``kernel`` the batch kernel (a registered law's relinked copy, the
    fast-math copy for ``[sweep] precision = "fast"``), ``constants`` its
    :func:`~smctrack.engine.soa.soa_constants`, ``setup`` the first setup that runs it."""
    from ..control.smc import CONTROLLERS, G_SWITCH
    from ..engine.fastmath import fast_variant
    from ..engine.soa import _soa_block, _soa_block_rx, soa_constants

    fast = precision_of(scenario) == "fast"
    vary = scenario.sweep.vary if scenario.sweep else {}
    drawn = any(p.startswith(("sensing.", "actuation.")) for p in vary)  # the pack's kernel
    seen = set()
    for setup in scenario.setups():
        spec = CONTROLLERS[setup.controller.kind]
        at = G_SWITCH if spec.builtin else spec.switch_index
        constants = soa_constants(
            kind=spec.code,
            frame=setup.disturbance.frame_code,
            motor_on=setup.motor is not None,
            switch=0 if at is None else int(setup.controller.as_array()[at]),
        )
        kernel = _kernel_of(setup, _soa_block_rx if setup.realism or drawn else _soa_block)
        kernel = fast_variant(kernel) if fast else kernel
        key = (id(kernel), *constants.values())
        if key not in seen:
            seen.add(key)
            yield setup, kernel, constants


def compile_plan(
    scenario, batch: bool = False, processes: int = 1, loop: bool = True
) -> tuple[float, int]:
    """(:func:`compile_estimate`, the number of processes that will compile: 1, or the shares
    of :func:`share_compiles` when more than one job can be shared)."""
    from ..engine.simulate import _closed_loop, _closed_loop_rx

    setups = scenario.setups()
    loops = {id(k): k for k in (_kernel_of(s, _loop_base(s)) for s in setups)}.values()
    pending_loops = [k for k in loops if (loop or not batch) and needs_compile(k)]
    if not batch:
        return COMPILE_SECONDS["closed_loop"] * len(pending_loops), 1
    # what precompile shares among processes (pending_jobs); the rest compiles in this process
    shared: list[str] = []
    here: list[str] = []
    for setup, kernel, constants in sweep_kernels(scenario):
        if needs_compile(kernel, constants):
            (shared if shareable(setup) else here).append("soa")
    for k in pending_loops:
        share = (k is _closed_loop or k is _closed_loop_rx) and any(shareable(s) for s in setups)
        (shared if share else here).append("loop")
    if processes <= 1 or len(shared) <= 1:
        return share_seconds(shared + here, 1), 1
    n = len(share_compiles(shared, processes))
    return share_seconds(shared, processes) + share_seconds(here, 1), n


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
    processes, 0.0 where unknown): :func:`host_load`."""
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
    (:func:`sweep_kernels`), with ``loop`` the closed loop.
    Laws registered at run time and the MuJoCo plant are left out
    (:func:`shareable`: their kernels are never on disk)."""
    jobs: list[Job] = []
    if batch:
        for setup, kernel, constants in sweep_kernels(scenario):
            if shareable(setup) and needs_compile(kernel, constants):
                jobs.append(Job("soa", setup.label))
    first = next((s for s in scenario.setups() if shareable(s)), None)
    if loop and first is not None and needs_compile(_loop_base(first)):
        jobs.append(Job("loop", first.label))
    return jobs


def plan_shares(jobs: list[Job], processes: int) -> list[list[Job]]:
    """``jobs`` shared among at most ``processes`` processes (the first is this one), each job
    to the least loaded so far (the batch jobs first) by the compile times of
    :data:`~COMPILE_SECONDS`: a process's first batch specialisation costs
    more than its next ones (they share the pieces compiled with it)
    (:func:`share_compiles`)."""
    return [[jobs[i] for i in share] for share in share_compiles([j.what for j in jobs], processes)]


def compile_jobs(scenario, jobs: list[Job]) -> None:
    """Compile ``jobs`` here: each runs once on one run of ``scenario``."""
    from ..engine.batch import batch_arrays, run_batch_arrays
    from ..engine.simulate import simulate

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
    from .scenario import dump_scenario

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
                [sys.executable, "-m", "smctrack.studies.precompile"],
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
    """``python -m smctrack.studies.precompile``: compile the jobs given on stdin (JSON)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent ends it on Ctrl-C
    from .scenario import loads_scenario

    doc = json.loads(sys.stdin.read())
    compile_jobs(loads_scenario(doc["scenario"]), [Job(w, lab) for w, lab in doc["jobs"]])


if __name__ == "__main__":
    _child()

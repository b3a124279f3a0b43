"""Where numba caches smctrack's compiled kernels, and when that cache is stale.

numba keys its on-disk cache of a function on the function's own source file only, so a kernel
that inlines a law from another module (``smc.py`` into ``simulate.py``) would keep running the
old law after that module is edited.  smctrack therefore registers a cache locator for its own
functions that files every kernel under a directory named by a hash of *all* kernel sources: the
modules that define numba functions and, transitively, the package modules they import (whose
constants and functions are compiled into the kernels).  Editing any of them selects a new, empty
directory, so everything is recompiled once; editing anything else (the CLI, plots, reports),
or only comments and docstrings, keeps the cache.

The cache lives outside the source tree, in ``$SMCTRACK_CACHE_DIR`` when set, else in
``$NUMBA_CACHE_DIR/smctrack`` when that is set, else in the user cache directory
(``~/.cache/smctrack`` on Linux).  Old hash directories are never read again and may be deleted.
Kernels compiled with ``NUMBA_BOUNDSCHECK=1`` go to their own ``<hash>-boundscheck`` directory:
numba's cache index keys on the bytecode and the machine, not on the bounds-check flag, so a
shared directory would hand unchecked code to a checked run and the reverse.
"""

from __future__ import annotations

import ast
import contextlib
import fcntl
import functools
import hashlib
import os
import re
from collections.abc import Iterator
from pathlib import Path

from .engine import numba_compat

__all__ = [
    "PACKAGE_DIR",
    "cache_root",
    "kernel_sources",
    "kernel_hash",
    "cache_dir",
    "install",
    "installed",
    "needs_compile",
    "compile_estimate",
    "compile_plan",
    "sweep_kernels",
    "shareable",
    "precision_of",
    "COMPILE_SECONDS",
    "COMPILE_HOST",
    "host_load",
    "load_factor",
]

#: the directory of the smctrack package whose kernels this module caches
PACKAGE_DIR = Path(__file__).resolve().parent


def cache_root() -> Path:
    """The folder that holds one sub-folder of compiled kernels per kernel-source hash."""
    if os.environ.get("SMCTRACK_CACHE_DIR"):
        return Path(os.environ["SMCTRACK_CACHE_DIR"]).expanduser()
    numba_dir = numba_compat.numba_setting("CACHE_DIR")
    if numba_dir:
        return Path(numba_dir) / "smctrack"
    return numba_compat.user_cache_dir("smctrack")


_NUMBA_IMPORT = re.compile(r"^(?:import numba\b|from numba\b)", re.M)
_LOCAL_IMPORT = re.compile(r"^from (\.+)([\w.]*) import \(?([\w, ]+)", re.M)


def _module_name(path: Path, package_dir: Path) -> str:
    """``model.robot`` for ``<package>/model/robot.py``; ``model`` for its ``__init__.py``."""
    parts = list(path.relative_to(package_dir).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, package_dir: Path) -> tuple[bool, set[str]]:
    """(whether ``path`` imports numba, the package modules it imports: ``from .x import y``,
    ``from ..a.b import y``, ``from . import x``) at module level, where the globals that
    kernels compile in come from (imports inside functions serve Python code only), as module
    names relative to the package.  A line scan: parsing costs 0.1 s."""
    text = path.read_text(encoding="utf-8")
    pkg = [p for p in _module_name(path, package_dir).split(".") if p]
    if path.name != "__init__.py":
        pkg = pkg[:-1]  # the package the module is in
    local = set()
    for dots, module, names in _LOCAL_IMPORT.findall(text):
        base = pkg[: len(pkg) - (len(dots) - 1)] if len(dots) > 1 else pkg
        if module:
            local.add(".".join([*base, module]))
        else:
            for n in names.split(","):
                if n.strip():
                    local.add(".".join([*base, n.split(" as ")[0].strip()]))
    return bool(_NUMBA_IMPORT.search(text)), local


def _package_files(package_dir: Path) -> dict[str, Path]:
    return {
        _module_name(p, package_dir): p
        for p in sorted(package_dir.rglob("*.py"))
        if "__pycache__" not in p.parts
    }


def kernel_sources(package_dir: Path = PACKAGE_DIR) -> list[Path]:
    """The package's .py files (subpackages included) that import numba or
    :mod:`smctrack.engine.jit` (they define the kernels; this module aside) and the package
    modules they import at module level, transitively; sorted."""
    files = _package_files(package_dir)
    parsed = {name: _imports(p, package_dir) for name, p in files.items()}
    todo = [
        name
        for name, (numba, local) in parsed.items()
        if (numba or "engine.jit" in local) and name != "jitcache"
    ]
    seen: set[str] = set()
    while todo:
        name = todo.pop()
        if name not in seen:
            seen.add(name)
            todo += [m for m in parsed[name][1] if m in files and m not in seen]
    return sorted(files[name] for name in seen)


def _code_of(path: Path) -> str:
    """The module's syntax tree without docstrings (comments are not in it): what is compiled."""
    tree = ast.parse(path.read_bytes(), str(path))
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (
            isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef)
            and body
            and isinstance(body[0], ast.Expr)
            and isinstance(body[0].value, ast.Constant)
            and isinstance(body[0].value.value, str)
        ):
            node.body = body[1:] or [ast.Pass()]
    return ast.dump(tree)


@functools.cache
def _hash_of(package_dir: Path, stamps: tuple) -> str:
    h = hashlib.sha256()
    for p in kernel_sources(package_dir):
        name = p.relative_to(package_dir).as_posix()
        h.update(name.encode() + b"\0" + _code_of(p).encode() + b"\0")
    return h.hexdigest()[:16]


def kernel_hash(package_dir: Path = PACKAGE_DIR) -> str:
    """16 hex digits of SHA-256 over the names and the code of :func:`kernel_sources` (their
    syntax trees: editing a comment or a docstring keeps the cache); recomputed when a file of
    the package changes size or modification time."""
    return _hash_of(package_dir, _stamps(package_dir))


def _stamps(package_dir: Path) -> tuple[tuple[str, int, int], ...]:
    """(path relative to the package, mtime [ns], size) of every .py file of the package
    (subpackages too), sorted: what the hashes are keyed on.  The locator asks for
    :func:`kernel_hash` once per compiled function (about 100 times at import), so this is
    one ``os.walk`` and one ``stat`` per file."""
    out = []
    for root, dirs, files in os.walk(package_dir):
        dirs[:] = [d for d in dirs if d != "__pycache__"]
        rel = Path(root).relative_to(package_dir).as_posix()
        for f in files:
            if f.endswith(".py"):
                st = os.stat(os.path.join(root, f))
                out.append((f if rel == "." else f"{rel}/{f}", st.st_mtime_ns, st.st_size))
    return tuple(sorted(out))


@functools.cache
def _code_hash_of(package_dir: Path, stamps: tuple) -> str:
    """(``stamps``, the files' names, sizes and times, key the cache.)"""
    h = hashlib.sha256()
    for name, _, _ in stamps:
        h.update(name.encode() + b"\0" + (package_dir / name).read_bytes() + b"\0")
    return h.hexdigest()[:16]


def code_hash(package_dir: Path = PACKAGE_DIR) -> str:
    """16 hex digits of SHA-256 over every .py file of the package (subpackages too): what
    results depend on beyond the inputs (a sweep's fingerprint includes it, so ``--resume`` never
    mixes chunks computed by two versions of a law, a metric or the draws)."""
    return _code_hash_of(package_dir, _stamps(package_dir))


def cache_dir(package_dir: Path = PACKAGE_DIR) -> Path:
    """The folder of the compiled kernels of the current sources; ``<hash>-boundscheck`` when
    numba compiles with bounds checks (``NUMBA_BOUNDSCHECK=1``), whose code numba's cache
    index does not tell apart from the unchecked code."""
    checked = numba_compat.numba_setting("BOUNDSCHECK")
    suffix = "-boundscheck" if checked else ""
    return cache_root() / (kernel_hash(package_dir) + suffix)


def _package_root(path: Path) -> Path | None:
    """The smctrack package folder that holds ``path`` (in a subpackage or at the top), or
    None for a file outside it."""
    for parent in path.parents:
        if parent.name == "smctrack" and (parent / "jitcache.py").is_file():
            return parent
    return None


def _admits(py_file: str) -> bool:
    """Whether ``py_file`` is a file of an smctrack package (whose kernels the locator files)."""
    p = Path(py_file)
    return p.is_file() and _package_root(p.resolve()) is not None


def _folder_of(py_file: str) -> str:
    package = _package_root(Path(py_file).resolve())
    assert package is not None  # the locator admits only the package's files
    return str(cache_dir(package))


def _stamp_of(py_file: str) -> str:
    package = _package_root(Path(py_file).resolve())
    assert package is not None
    return kernel_hash(package)


#: numba cache locator for functions defined in the smctrack package: the cache folder and
#: the source stamp are the hash of all kernel sources (:func:`kernel_hash`); None where
#: numba's caching internals have changed (numba's own cache is used then:
#: :mod:`smctrack.engine.numba_compat`)
KernelCacheLocator = numba_compat.cache_locator(_admits, _folder_of, _stamp_of)


@contextlib.contextmanager
def _save_lock(cache_path: str) -> Iterator[None]:
    """An exclusive lock on ``<cache dir>/.lock`` while numba saves into one of smctrack's
    cache folders.  The save reads the function's index, picks the next free data file name,
    writes the index and then the data: two processes saving two specialisations of one
    function at once (:mod:`smctrack.precompile`) could lose an entry or, worse, file one
    specialisation's code under the other's key."""
    path = Path(cache_path)
    if path.parent != cache_root():
        yield  # not one of smctrack's cache folders
        return
    path.mkdir(parents=True, exist_ok=True)
    with open(path / ".lock", "a+b") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def install() -> bool:
    """Put :class:`KernelCacheLocator` first in numba's locator list and serialise the saves
    into smctrack's cache folders across processes (:func:`_save_lock`); idempotent.  Must
    run before the package's ``@njit(cache=True)`` functions are defined: importing this
    module does it, and the subpackages that define kernels (``control``, ``engine``,
    ``model``) import it first.  False where numba's caching internals have changed: numba's
    own cache is used then, after one warning (:mod:`smctrack.engine.numba_compat`)."""
    return numba_compat.install_cache(KernelCacheLocator, _save_lock)


def installed() -> bool:
    """Whether smctrack's kernel cache is in place (:func:`install`)."""
    return numba_compat.cache_installed()


install()


def needs_compile(dispatcher, literals: dict[int, object] | None = None) -> bool:
    """Whether calling ``dispatcher`` will compile rather than load from memory or disk.

    True unless it already holds a compiled overload in memory or its on-disk index has an
    entry for this machine (codegen magic tuple) and this bytecode.  ``literals`` (argument
    position -> value) restricts the match to specialisations on those literal values
    (``numba.literally`` kernels).  The argument types of smctrack's kernels are fixed by
    their callers (float64 arrays, int64, float64), so any entry for the machine is the
    signature the call needs.
    """
    literals = literals or {}

    def matches(sig) -> bool:
        return all(getattr(sig[i], "literal_value", None) == v for i, v in literals.items())

    if any(matches(sig) for sig in dispatcher.overloads):
        return False
    on_disk = numba_compat.disk_signatures(dispatcher)
    return on_disk is None or not any(matches(sig) for sig in on_disk)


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
    precision = "fast"``), compiled in ``processes`` processes (:mod:`smctrack.precompile`; laws
    registered at run time compile in this one), and the closed loop only with ``loop`` (the
    worst-run figures).
    """
    return compile_plan(scenario, batch, processes, loop)[0]


def _kernel_of(setup, base):
    """``base``, or its copy linked to the law registered at run time that ``setup`` runs
    (never on disk)."""
    from .control.smc import CONTROLLERS

    spec = CONTROLLERS[setup.controller.kind]
    n_gains = setup.controller.as_array().size
    return base if spec.builtin else CONTROLLERS.kernel(spec.name, base, n_gains)


def shareable(setup) -> bool:
    """Whether :mod:`smctrack.precompile` may compile ``setup``'s kernels in another process
    (a built-in law on the reduced plant: its kernels are on disk once compiled; and the
    kernel cache in place, whose saves are locked: :func:`installed`)."""
    from .control.smc import CONTROLLERS

    spec = CONTROLLERS[setup.controller.kind]
    return spec.builtin and setup.plant.kind != "mujoco" and installed()


def sweep_kernels(scenario):
    """One ``(setup, kernel, constants)`` per distinct batch specialisation that a sweep of
    ``scenario`` runs: ``kernel`` the batch kernel (a registered law's relinked copy, the
    fast-math copy for ``[sweep] precision = "fast"``), ``constants`` its
    :func:`~smctrack.engine.soa.soa_constants`, ``setup`` the first setup that runs it."""
    from .control.smc import CONTROLLERS, G_SWITCH
    from .engine.fastmath import fast_variant
    from .engine.soa import _soa_block, soa_constants

    fast = precision_of(scenario) == "fast"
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
        kernel = _kernel_of(setup, _soa_block)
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
    from .simulate import _closed_loop

    setups = scenario.setups()
    loops = {id(k): k for k in (_kernel_of(s, _closed_loop) for s in setups)}.values()
    pending_loops = [k for k in loops if (loop or not batch) and needs_compile(k)]
    if not batch:
        return COMPILE_SECONDS["closed_loop"] * len(pending_loops), 1
    # what smctrack.precompile shares among processes (its pending_jobs); the rest compiles in
    # this process
    shared: list[str] = []
    here: list[str] = []
    for setup, kernel, constants in sweep_kernels(scenario):
        if needs_compile(kernel, constants):
            (shared if shareable(setup) else here).append("soa")
    for k in pending_loops:
        share = k is _closed_loop and any(shareable(s) for s in setups)
        (shared if share else here).append("loop")
    if processes <= 1 or len(shared) <= 1:
        return share_seconds(shared + here, 1), 1
    n = len(share_compiles(shared, processes))
    return share_seconds(shared, processes) + share_seconds(here, 1), n

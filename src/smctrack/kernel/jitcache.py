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

from . import numba_compat

__all__ = [
    "PACKAGE_DIR",
    "cache_root",
    "kernel_sources",
    "kernel_hash",
    "cache_dir",
    "install",
    "installed",
    "needs_compile",
]

#: the directory of the smctrack package whose kernels this module caches
PACKAGE_DIR = Path(__file__).resolve().parent.parent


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
        prefix = [*base, module] if module else base
        if module:
            local.add(".".join(prefix))
        for n in names.split(","):  # (``from ..kernel import numba_compat``: a submodule too)
            if n.strip():
                local.add(".".join([*prefix, n.split(" as ")[0].strip()]))
    return bool(_NUMBA_IMPORT.search(text)), local


def _package_files(package_dir: Path) -> dict[str, Path]:
    return {
        _module_name(p, package_dir): p
        for p in sorted(package_dir.rglob("*.py"))
        if "__pycache__" not in p.parts
    }


def kernel_sources(package_dir: Path = PACKAGE_DIR) -> list[Path]:
    """The package's .py files (subpackages included) that import numba or
    :mod:`smctrack.kernel.jit` (they define the kernels; this module aside) and the package
    modules they import at module level, transitively; sorted.  A package's ``__init__.py``
    that imports no numba only binds names and is left out."""
    files = _package_files(package_dir)
    parsed = {name: _imports(p, package_dir) for name, p in files.items()}

    def source(name: str) -> bool:
        binder = files[name].name == "__init__.py" and not parsed[name][0]
        return name != "kernel.jitcache" and not binder

    todo = [
        name
        for name, (numba, local) in parsed.items()
        if (numba or "kernel.jit" in local) and source(name)
    ]
    seen: set[str] = set()
    while todo:
        name = todo.pop()
        if name not in seen:
            seen.add(name)
            todo += [m for m in parsed[name][1] if m in files and m not in seen and source(m)]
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
        if parent.name == "smctrack" and (parent / "kernel" / "jitcache.py").is_file():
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
#: :mod:`smctrack.kernel.numba_compat`)
KernelCacheLocator = numba_compat.cache_locator(_admits, _folder_of, _stamp_of)


@contextlib.contextmanager
def _save_lock(cache_path: str) -> Iterator[None]:
    """An exclusive lock on ``<cache dir>/.lock`` while numba saves into one of smctrack's
    cache folders.  The save reads the function's index, picks the next free data file name,
    writes the index and then the data: two processes saving two specialisations of one
    function at once (:mod:`smctrack.studies.precompile`) could lose an entry or, worse, file one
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
    own cache is used then, after one warning (:mod:`smctrack.kernel.numba_compat`)."""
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

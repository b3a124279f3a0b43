"""The one module that touches numba's and llvmlite's internals: every other module goes
through the functions here.

smctrack leans on a few things that numba and llvmlite do not document, and each may change in
any release.  Each group is behind a *feature probe*, run once per process on first use, that
checks that the names still exist and behave as this code expects.  Where a probe fails (a
release renamed or changed them), the feature is turned off with one
:class:`NumbaCompatWarning` naming the numba and llvmlite versions and what is off, and the
package keeps working, with correct results:

* ``cache`` (``numba.core.caching``: ``_CacheLocator``, ``CacheImpl._locator_classes``,
  ``IndexDataCacheFile.save`` and its ``_cache_path``): smctrack's kernel cache
  (:mod:`smctrack.kernel.jitcache`).  Off: numba's own cache, which keys a kernel on its own source
  file only (an edited law module does not recompile the kernels that inline it), and the
  kernels compile in the calling process only (the saves are not locked).
* ``llvm_attributes`` (``llvmlite.ir`` function attributes that llvmlite's list lacks,
  ``"key"="value"`` and ``willreturn``, added past its check): the batch kernels' widest
  vectors and the fast-math route "svml".  Off: LLVM's default vector width (the same bits,
  slower on AVX-512 CPUs), and route "svml" runs as "poly".
* ``recompile`` (``Dispatcher.targetoptions`` and ``_cache``; a copy of ``py_func`` with other
  globals compiles with those globals): the fast-math copies (:mod:`.fastmath`) and the kernels
  relinked to a law registered at run time (:mod:`.relink`).  Off: ``precision="fast"`` runs
  the exact kernels, and a registered law runs with ``backend="python"`` only (the compiled
  path raises :class:`NumbaCompatError` saying so).

Four more uses fall back without a warning, as nothing but an estimate or a compile count
changes: :func:`disk_signatures` (the on-disk cache index: unknown reads as "will compile", so
the compile notice may show for a cached kernel), :func:`fold_arguments` (a kernel piece's
argument folding: the arguments as passed) and :func:`numba_setting` / :func:`user_cache_dir`
(numba's configuration and its copy of appdirs: the environment variables and
``$XDG_CACHE_HOME``).

:data:`TESTED_NUMBA` is the range of numba releases the test suite has passed on; the package's
pin on numba ends below the next minor release (``tests/test_numba_compat.py`` keeps the two
together).  ``make test-newest`` runs the kernels' tests on the newest numba and llvmlite the
package registry has, so that the pin can follow numba's releases.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import os
import re
import types as pytypes
import warnings
from collections.abc import Callable
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any

import llvmlite
import numba
from llvmlite import ir
from numba import njit

__all__ = [
    "TESTED_NUMBA",
    "FEATURES",
    "NumbaCompatWarning",
    "NumbaCompatError",
    "numba_version",
    "tested",
    "available",
    "require",
    "features",
    "cache_locator",
    "install_cache",
    "cache_installed",
    "disk_signatures",
    "add_function_attribute",
    "jit_options",
    "disk_cached",
    "copy_function",
    "fold_arguments",
    "numba_setting",
    "user_cache_dir",
]

#: the oldest and the newest numba release (major, minor) the test suite has passed on
TESTED_NUMBA = ((0, 59), (0, 68))

#: what each feature does and what a run does without it (the warning's words)
FEATURES = {
    "cache": (
        "smctrack's kernel cache is off (numba's own cache is used: it keys each kernel on its "
        "own source file, so after editing a kernel module of the package clear "
        "numba's __pycache__ folders or $NUMBA_CACHE_DIR; kernels compile in this process only)"
    ),
    "llvm_attributes": (
        "the batch kernels use LLVM's default vector width (the same results, slower on "
        'AVX-512 CPUs) and the fast-math route "svml" runs as "poly"'
    ),
    "recompile": (
        'precision="fast" runs the exact kernels (their results, at their speed), and a law '
        'registered at run time runs only with backend="python"'
    ),
}


class NumbaCompatWarning(RuntimeWarning):
    """A numba or llvmlite internal that smctrack uses has changed: the feature it serves is
    off (the message names the versions and what is off); results are still correct."""


class NumbaCompatError(RuntimeError):
    """A call needs a feature whose probe failed on this numba (the message names the way
    out)."""


def numba_version(version: str | None = None) -> tuple[int, int]:
    """(major, minor) of numba's version string (default: the installed numba)."""
    v = numba.__version__ if version is None else version
    m = re.match(r"(\d+)\.(\d+)", v)
    if m is None:
        raise ValueError(f"numba version: expected MAJOR.MINOR..., got {v!r}")
    return int(m[1]), int(m[2])


def tested(version: str | None = None) -> bool:
    """Whether numba ``version`` (default: the installed one) is in :data:`TESTED_NUMBA`."""
    lo, hi = TESTED_NUMBA
    return lo <= numba_version(version) <= hi


def _versions() -> str:
    lo, hi = TESTED_NUMBA
    return (
        f"numba {numba.__version__}, llvmlite {llvmlite.__version__} (smctrack is tested with "
        f"numba {lo[0]}.{lo[1]} to {hi[0]}.{hi[1]})"
    )


# --------------------------------------------------------------------------------------------
# the probes: None where the feature works, else why not


def _probe_cache() -> str | None:
    from numba.core import caching

    base = caching._CacheLocator
    if not callable(getattr(base, "ensure_cache_path", None)):
        return "numba.core.caching._CacheLocator has no ensure_cache_path"
    ours = {"get_cache_path", "get_source_stamp", "get_disambiguator", "from_function"}
    extra = set(getattr(base, "__abstractmethods__", ())) - ours
    if extra:
        return f"numba.core.caching._CacheLocator asks for {sorted(extra)}"
    impl = caching.CacheImpl
    if not isinstance(impl.__dict__.get("_locator_classes"), list):
        return "numba.core.caching.CacheImpl._locator_classes is not a list"
    if "_locator_classes" not in impl.__init__.__code__.co_names:
        return "numba.core.caching.CacheImpl no longer reads _locator_classes"
    index = caching.IndexDataCacheFile
    save = inspect.unwrap(index.save)
    if list(inspect.signature(save).parameters) != ["self", "key", "data"]:
        return "numba.core.caching.IndexDataCacheFile.save takes other arguments"
    if "_cache_path" not in index.__init__.__code__.co_names:
        return "numba.core.caching.IndexDataCacheFile keeps no _cache_path"
    return None


def _set_add(attributes: Any, attribute: str) -> None:
    """``attribute`` into an llvmlite attribute set, past its list of known attributes."""
    set.add(attributes, attribute)


def _probe_llvm_attributes() -> str | None:
    import llvmlite.binding as ll

    module = ir.Module(name="smctrack_probe")
    fn = ir.Function(module, ir.FunctionType(ir.VoidType(), []), "smctrack_probe")
    wanted = ['"prefer-vector-width"="512"', "willreturn"]
    for a in wanted:
        _set_add(fn.attributes, a)
    ir.IRBuilder(fn.append_basic_block()).ret_void()
    text = str(module)
    missing = [a for a in wanted if a not in text]
    if missing:
        return f"llvmlite does not write the function attributes {missing}"
    ll.parse_assembly(text).verify()
    return None


#: a global that :func:`_probe_recompile`'s copy sees replaced
_PROBE_VALUE = 1


def _probe_target() -> int:
    return _PROBE_VALUE


def _probe_recompile() -> str | None:
    disp = njit(cache=False)(_probe_target)
    options = jit_options(disp)
    if not isinstance(options, dict):
        return "a numba dispatcher has no targetoptions"
    if disk_cached(disp):
        return "numba's NullCache is not what an uncached dispatcher holds"
    fn, env = copy_function(disp)
    env.update(disp.py_func.__globals__)
    env["_PROBE_VALUE"] = 2
    if njit(**{**options, "cache": False})(fn)() != 2:
        return "numba compiles a copy of a function without the copy's globals"
    return None


_PROBES: dict[str, Callable[[], str | None]] = {
    "cache": _probe_cache,
    "llvm_attributes": _probe_llvm_attributes,
    "recompile": _probe_recompile,
}
#: feature -> None (works) or why it is off, once probed
_STATE: dict[str, str | None] = {}


def available(feature: str) -> bool:
    """Whether ``feature`` (one of :data:`FEATURES`) works with this numba and llvmlite; probed
    on first use, once per process.  A failed probe gives one :class:`NumbaCompatWarning`."""
    if feature not in _STATE:
        try:
            reason = _PROBES[feature]()
        except Exception as e:  # a renamed module, class or attribute: the feature is off
            reason = f"{type(e).__name__}: {e}"
        _STATE[feature] = reason
        if reason is not None:
            warnings.warn(
                f"{_versions()}: {reason}; {FEATURES[feature]}",
                NumbaCompatWarning,
                stacklevel=2,
            )
    return _STATE[feature] is None


def require(feature: str, way_out: str) -> None:
    """:class:`NumbaCompatError` naming the versions, why ``feature`` is off and ``way_out``,
    where it is off."""
    if not available(feature):
        raise NumbaCompatError(f"{_versions()}: {_STATE[feature]}; {way_out}")


def features() -> dict[str, str | None]:
    """Every feature probed: None where it works, else why it is off."""
    for f in FEATURES:
        available(f)
    return {f: _STATE[f] for f in FEATURES}


# --------------------------------------------------------------------------------------------
# feature "cache": smctrack's cache locator and locked saves


def cache_locator(
    accepts: Callable[[str], bool],
    cache_path: Callable[[str], str],
    source_stamp: Callable[[str], str],
) -> type | None:
    """A numba cache locator class for the functions whose file ``accepts(py_file)`` admits:
    their cache folder is ``cache_path(py_file)``, their source stamp (an older stamp in the
    index discards its entries) ``source_stamp(py_file)``.  None where the ``cache`` feature
    is off (numba's own locators decide then)."""
    if not available("cache"):
        return None
    from numba.core import caching

    class KernelCacheLocator(caching._CacheLocator):
        """numba cache locator of smctrack's kernels (:mod:`smctrack.kernel.jitcache`)."""

        _smctrack_kernel_cache = True

        def __init__(self, py_func, py_file):
            self._py_file = py_file  # (numba names it in its cannot-cache warning)
            self._lineno = py_func.__code__.co_firstlineno
            self._cache_path = str(cache_path(py_file))

        def get_cache_path(self):
            return self._cache_path

        def get_source_stamp(self):
            return source_stamp(self._py_file)

        def get_disambiguator(self):
            return str(self._lineno)

        @classmethod
        def from_function(cls, py_func, py_file):
            if not accepts(py_file):
                return None  # not one of ours: numba's own locators decide
            self = cls(py_func, py_file)
            try:
                self.ensure_cache_path()
            except OSError:
                return None  # a folder we cannot write: numba's own locators decide
            return self

    return KernelCacheLocator


_CACHE_INSTALLED = False


def install_cache(
    locator: type | None, save_guard: Callable[[str], AbstractContextManager[Any]]
) -> bool:
    """Put ``locator`` (from :func:`cache_locator`) first in numba's list of cache locators,
    in place of one installed before, and run numba's cache saves inside
    ``save_guard(cache folder)`` (a lock: two processes saving into one folder at once could
    file one specialisation's code under another's key); idempotent.  False (nothing
    installed) where ``locator`` is None."""
    global _CACHE_INSTALLED
    if locator is None or not available("cache"):
        return False
    from numba.core import caching

    classes: list[Any] = caching.CacheImpl._locator_classes
    classes[:] = [locator, *(c for c in classes if not getattr(c, "_smctrack_kernel_cache", 0))]
    index: Any = caching.IndexDataCacheFile
    save = index.save
    if getattr(save, "_smctrack_locked", False):
        save = save.__wrapped__  # installed before (a reload): wrap numba's own save again

    @functools.wraps(save)
    def locked(self, key, data):
        with save_guard(self._cache_path):
            return save(self, key, data)

    locked._smctrack_locked = True  # type: ignore[attr-defined]
    index.save = locked
    _CACHE_INSTALLED = True
    return True


def cache_installed() -> bool:
    """Whether :func:`install_cache` has installed smctrack's locator and locked saves."""
    return _CACHE_INSTALLED


def disk_signatures(dispatcher: Any) -> list[Any] | None:
    """The signatures that ``dispatcher``'s on-disk cache index holds for this machine and its
    current bytecode; None where it has no disk cache or the index cannot be read."""
    try:
        cache = dispatcher._cache
        if not hasattr(cache, "_cache_file"):
            return None
        index = cache._cache_file._load_index()
        magic = dispatcher.targetctx.codegen().magic_tuple()
    except (OSError, EOFError, ValueError, AttributeError):
        return None
    code = hashlib.sha256(dispatcher.py_func.__code__.co_code).hexdigest()
    try:
        return [key[0] for key in index if key[1] == magic and key[2][0] == code]
    except (TypeError, IndexError):  # another key layout
        return None


# --------------------------------------------------------------------------------------------
# feature "llvm_attributes"


def add_function_attribute(function: Any, attribute: str) -> bool:
    """Add ``attribute`` (LLVM IR text: ``willreturn``, ``"key"="value"``) to the llvmlite
    ``ir.Function`` ``function``, also one that llvmlite's list of attributes lacks; False
    (nothing added) where the ``llvm_attributes`` feature is off."""
    if not available("llvm_attributes"):
        return False
    _set_add(function.attributes, attribute)
    return True


# --------------------------------------------------------------------------------------------
# feature "recompile": copies of compiled functions with other globals


def jit_options(dispatcher: Any) -> dict[str, Any]:
    """The options ``dispatcher`` was compiled with (``njit``'s keywords, less ``nopython``,
    which ``njit`` sets itself)."""
    return {k: v for k, v in dispatcher.targetoptions.items() if k != "nopython"}


def disk_cached(dispatcher: Any) -> bool:
    """Whether ``dispatcher`` caches its compiled code on disk (``cache=True``)."""
    from numba.core.caching import NullCache

    return not isinstance(getattr(dispatcher, "_cache", None), NullCache)


def copy_function(dispatcher: Any) -> tuple[pytypes.FunctionType, dict[str, Any]]:
    """(a copy of ``dispatcher``'s Python function, the empty dict that is its globals): fill
    the dict, then compile the copy with ``njit(**jit_options(dispatcher))`` (check
    ``available("recompile")`` first)."""
    py = dispatcher.py_func
    env: dict[str, Any] = {}
    new = pytypes.FunctionType(py.__code__, env, py.__name__, py.__defaults__, py.__closure__)
    return new, env


def fold_arguments(dispatcher: Any, args: tuple, kws: dict) -> tuple[tuple, dict]:
    """(``args`` with ``kws`` and the defaults folded in by position, {}): how numba types a
    call to ``dispatcher``; ``(args, kws)`` unchanged where that is not available."""
    fold = getattr(getattr(dispatcher, "_compiler", None), "fold_argument_types", None)
    if fold is None:
        return args, kws
    _, folded = fold(args, kws)
    return tuple(folded), {}


# --------------------------------------------------------------------------------------------
# numba's configuration


def numba_setting(name: str) -> Any:
    """numba's setting ``name`` (``CACHE_DIR``, ``BOUNDSCHECK``) as numba read it from its
    environment variable; the variable itself (None where unset) where numba has no such
    setting."""
    from numba.core import config

    try:
        return getattr(config, name)
    except AttributeError:
        raw = os.environ.get(f"NUMBA_{name}")
        if not raw:
            return None
        try:
            return int(raw)
        except ValueError:
            return raw


def user_cache_dir(appname: str) -> Path:
    """The user's cache folder for ``appname`` (``~/.cache/APPNAME`` on Linux), by numba's
    copy of appdirs; ``$XDG_CACHE_HOME/APPNAME`` (default ``~/.cache``) without it."""
    try:
        from numba.misc.appdirs import AppDirs

        return Path(AppDirs(appname=appname, appauthor=False).user_cache_dir)
    except (ImportError, AttributeError, TypeError):
        base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
        return Path(base) / appname

"""Kernels relinked to a law registered at run time.

A registered law (:mod:`smctrack.control.registry`) is not compiled into the disk-cached kernels,
and numba cannot cache a kernel that takes a function argument (a dispatcher's type differs in
every process, so the cache never hits).  Instead the kernel is rebuilt from its own source with
a few module globals replaced -- the built-in dispatch ``_channel_law`` / ``_initial_offset`` by
the law's functions and the gain-vector length ``N_GAINS`` by the law's -- and compiled with the
original's options (not cached: once per process and law).  Only the functions that reach a
replaced name are rebuilt; the others stay the cached compiled ones.  LLVM inlines the law into
the lane loops as it does the built-in ones.  The plain-Python path (:mod:`.purepy`) takes the
same replacements.
"""

from __future__ import annotations

import types
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from numba import njit
from numba.core.registry import CPUDispatcher

from . import numba_compat
from .jit import PIECE_OPTIONS, as_piece, keep_kind
from .purepy import pure_python

if TYPE_CHECKING:
    from ..control.registry import ControllerSpec

__all__ = ["relinked", "law_overrides", "law_kernel"]


def _reaches(disp: CPUDispatcher, names: set[str], memo: dict[int, bool]) -> bool:
    """Whether ``disp`` or a compiled function it calls reads one of the global ``names``."""
    key = id(disp)
    if key not in memo:
        memo[key] = False  # a cycle reaches nothing new
        code_names = _names_of(disp.py_func.__code__)
        g = disp.py_func.__globals__
        memo[key] = bool(code_names & names) or any(
            isinstance(g.get(n), CPUDispatcher) and _reaches(g[n], names, memo) for n in code_names
        )
    return memo[key]


def _names_of(code: types.CodeType) -> set[str]:
    out = set(code.co_names)
    for c in code.co_consts:
        if isinstance(c, types.CodeType):
            out |= _names_of(c)
    return out


def relinked(fn: CPUDispatcher, overrides: dict[str, Any]) -> CPUDispatcher:
    """A compiled copy of ``fn`` whose functions (``fn`` and, recursively, the compiled functions
    it calls) see ``overrides`` in place of their module globals of those names
    (:class:`~smctrack.kernel.numba_compat.NumbaCompatError` where numba no longer compiles
    such copies)."""
    numba_compat.require(
        "recompile", 'a law registered at run time runs with backend="python" on this numba'
    )
    names = set(overrides)
    reach: dict[int, bool] = {}
    memo: dict[int, CPUDispatcher] = {}

    def convert(obj):
        if not isinstance(obj, CPUDispatcher) or not _reaches(obj, names, reach):
            return obj
        key = id(obj)
        if key not in memo:
            py = obj.py_func
            new, env = numba_compat.copy_function(obj)
            options = numba_compat.jit_options(obj)
            options.pop("cache", None)
            memo[key] = keep_kind(obj, njit(**options)(new))
            env.update(py.__globals__)  # builtins and module names; compiled callees below
            for name, val in py.__globals__.items():
                env[name] = overrides[name] if name in overrides else convert(val)
        return memo[key]

    return convert(fn)


def _zero_offset(g, eps1, eps2):
    return 0.0


def law_overrides(spec: ControllerSpec, n_gains: int, compiled: bool) -> dict[str, Callable | int]:
    """The globals that link a kernel to the registered law ``spec``: its channel and offset in
    place of the built-in dispatch (which takes the kernel code first), ``N_GAINS``, and its
    switching-code position ``G_SWITCH`` (or a batch kernel that leaves the gains as they are)."""
    channel, offset = spec.channel, spec.offset or _zero_offset
    assert channel is not None

    def wrap(f: Callable) -> Callable:
        """``f`` as a kernel piece of this process (not disk-cached), or as plain Python."""
        if not compiled:
            return f
        return as_piece(njit(**{**PIECE_OPTIONS, "cache": False})(f))

    if compiled:
        ch = wrap(channel.py_func if isinstance(channel, CPUDispatcher) else channel)
        off = wrap(offset.py_func if isinstance(offset, CPUDispatcher) else offset)
    else:
        ch, off = pure_python(channel), pure_python(offset)

    def channel_law(kind, g, t, h, eps1, eps2, s0, z):
        return ch(g, t, h, eps1, eps2, s0, z)

    def initial_offset(kind, g, eps1, eps2):
        return off(g, eps1, eps2)

    def same_gains(g, code):
        return g

    out: dict[str, Callable | int] = {
        "_channel_law": wrap(channel_law),
        "_initial_offset": wrap(initial_offset),
        "N_GAINS": n_gains,
    }
    if spec.switch_index is None:
        out["_with_switch"] = wrap(same_gains)
    else:
        out["G_SWITCH"] = spec.switch_index
    return out


def law_kernel(base: CPUDispatcher, spec: ControllerSpec, n_gains: int, compiled: bool):
    """``base`` linked to the registered law ``spec`` (compiled, or plain Python)."""
    over = law_overrides(spec, n_gains, compiled)
    return relinked(base, over) if compiled else pure_python(base, over)

"""The numba options of smctrack's kernel pieces, written once.

A *piece* is a compiled function that only other compiled functions call (the physics, the laws,
the layouts' packers, the vector math): LLVM inlines it into each kernel (``forceinline``), and
numba builds neither its CPython wrapper nor its C-callable wrapper (``no_cpython_wrapper``,
``no_cfunc_wrapper``), which it would otherwise compile and optimise for each of the ~90 pieces
of a kernel for nothing: a third of a fresh install's first compile (docs/results.md, "First
use").  A piece cannot run from Python (numba would jump to the missing wrapper and crash), so
:func:`piece` gives it a dispatcher class whose Python call raises ``TypeError`` instead; tests
call pieces through :func:`python_callable`.  Kernels, the functions Python calls, use
``numba.njit`` with their own options.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

from numba import njit
from numba.core.registry import CPUDispatcher

__all__ = ["PIECE_OPTIONS", "Piece", "piece", "as_piece", "keep_kind", "python_callable"]

#: numba options of a kernel piece (module docstring); disk-cached (:mod:`smctrack.jitcache`)
PIECE_OPTIONS: dict[str, Any] = {
    "cache": True,
    "error_model": "numpy",
    "forceinline": True,
    "no_cpython_wrapper": True,
    "no_cfunc_wrapper": True,
}


class Piece(CPUDispatcher):
    """The dispatcher of a kernel piece: compiled code calls it as any numba function; a call
    from Python raises ``TypeError`` (it has no CPython wrapper to run)."""

    def __call__(self, *args, **kwargs):
        name = self.py_func.__qualname__
        raise TypeError(
            f"{name} is a kernel piece, compiled into the kernels only (no Python entry point): "
            f"call {name}.py_func, or smctrack.engine.jit.python_callable({name})"
        )


def as_piece(dispatcher: Any) -> Any:
    """``dispatcher`` (compiled with :data:`PIECE_OPTIONS`-like options) as a :class:`Piece`."""
    dispatcher.__class__ = Piece
    return dispatcher


def piece(func: Callable) -> Any:
    """Decorator: compile ``func`` as a kernel piece with :data:`PIECE_OPTIONS`."""
    return as_piece(njit(**PIECE_OPTIONS)(func))


def keep_kind(original: Any, copy: Any) -> Any:
    """``copy`` (a recompiled copy of ``original``, engine/relink.py and engine/fastmath.py) as a
    :class:`Piece` where ``original`` is one."""
    return as_piece(copy) if isinstance(original, Piece) else copy


@functools.cache
def python_callable(fn: CPUDispatcher) -> Callable[..., Any]:
    """A compiled function that Python can call, running the piece ``fn`` (for tests and
    notebooks; compiled at its first call, not cached on disk)."""

    @njit(error_model="numpy")
    def call(*args):
        return fn(*args)

    return call

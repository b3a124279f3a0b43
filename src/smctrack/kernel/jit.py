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

numba compiles a function once per type of its arguments, and a constant argument (``stage=1``)
has its own *literal* type: each constant a caller passes compiles another copy of the piece and
of every piece it calls with it.  That is what the kernels' compile-time constants are for (the
controller kind, the disturbance frame: dead branches are dropped before lowering).  Arguments
that need no such copy are listed as ``runtime`` (``@piece(runtime=("stage",))``): they are typed
by their type alone, so one copy serves every constant; LLVM still folds the constant into each
call site when it inlines the piece.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

from numba import njit, types
from numba.core.registry import CPUDispatcher

from . import numba_compat

__all__ = ["PIECE_OPTIONS", "Piece", "piece", "as_piece", "keep_kind", "python_callable"]

#: numba options of a kernel piece (module docstring); disk-cached (:mod:`smctrack.kernel.jitcache`)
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

    #: positions of the arguments typed by their type alone (:func:`piece`'s ``runtime``)
    runtime_positions: tuple[int, ...] = ()

    def get_call_template(self, args, kws):
        """numba's typing of a call from compiled code: the ``runtime`` arguments' literal
        types (constants) are widened to their types first, so one copy serves them all."""
        if self.runtime_positions:
            args, kws = numba_compat.fold_arguments(self, args, kws)
            args = tuple(
                types.unliteral(a) if i in self.runtime_positions else a for i, a in enumerate(args)
            )
        return super().get_call_template(args, kws)

    def __call__(self, *args, **kwargs):
        name = self.py_func.__qualname__
        raise TypeError(
            f"{name} is a kernel piece, compiled into the kernels only (no Python entry point): "
            f"call {name}.py_func, or smctrack.kernel.jit.python_callable({name})"
        )


def as_piece(dispatcher: Any, runtime_positions: tuple[int, ...] = ()) -> Any:
    """``dispatcher`` (compiled with :data:`PIECE_OPTIONS`-like options) as a :class:`Piece`
    whose arguments at ``runtime_positions`` are typed by their type alone."""
    dispatcher.__class__ = Piece
    if runtime_positions:
        dispatcher.runtime_positions = tuple(runtime_positions)
    return dispatcher


def piece(func: Callable | None = None, *, runtime: tuple[str, ...] = ()) -> Any:
    """Decorator: compile ``func`` as a kernel piece with :data:`PIECE_OPTIONS`; ``@piece`` or
    ``@piece(runtime=("stage", ...))`` (the arguments that constants must not specialise: module
    docstring)."""

    def make(f: Callable) -> Any:
        names = f.__code__.co_varnames[: f.__code__.co_argcount]
        unknown = set(runtime) - set(names)
        if unknown:
            raise TypeError(f"{f.__qualname__}: runtime names no argument: {sorted(unknown)}")
        return as_piece(njit(**PIECE_OPTIONS)(f), tuple(names.index(n) for n in runtime))

    return make if func is None else make(func)


def keep_kind(original: Any, copy: Any) -> Any:
    """``copy`` (a recompiled copy of ``original``, engine/relink.py and engine/fastmath.py) as a
    :class:`Piece` where ``original`` is one, with its ``runtime`` arguments."""
    if not isinstance(original, Piece):
        return copy
    return as_piece(copy, original.runtime_positions)


@functools.cache
def python_callable(fn: CPUDispatcher) -> Callable[..., Any]:
    """A compiled function that Python can call, running the piece ``fn`` (for tests and
    notebooks; compiled at its first call, not cached on disk)."""

    @njit(error_model="numpy")
    def call(*args):
        return fn(*args)

    return call

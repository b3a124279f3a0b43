"""The plain-Python path: the compiled kernels run uncompiled, from the very same source.

Every numba-compiled function keeps its Python original (``dispatcher.py_func``).
:func:`pure_python` rebuilds a kernel and every compiled function it calls (recursively, through
their module globals) as plain Python functions, so the "plain path" is not a second copy of the
physics: the compiled/plain agreement test checks the compiler, not two implementations.  It also
lets a user replace one piece -- e.g. the per-channel law -- with their own Python function.
The bit-cast intrinsics of :mod:`smctrack.engine.vmath` map to their ``struct`` equivalents, the
array-to-tuple intrinsic of :mod:`smctrack.engine.layouts` to ``tuple``.
"""

from __future__ import annotations

import types
from collections.abc import Callable

from numba.core.registry import CPUDispatcher

from . import layouts, vmath

__all__ = ["pure_python"]


def pure_python(fn, overrides: dict[str, Callable] | None = None) -> Callable:
    """Plain-Python version of the compiled ``fn``; ``overrides`` replace named callees."""
    overrides = overrides or {}
    memo: dict[int, Callable] = {}

    py_of = {id(k): v for k, v in {**vmath.PY_EQUIVALENTS, **layouts.PY_EQUIVALENTS}.items()}

    def convert(obj):
        if id(obj) in py_of:
            return py_of[id(obj)]
        if not isinstance(obj, CPUDispatcher):
            return obj
        key = id(obj)
        if key in memo:
            return memo[key]
        py = obj.py_func
        env: dict = {}
        new = types.FunctionType(py.__code__, env, py.__name__, py.__defaults__, py.__closure__)
        new.__doc__ = py.__doc__
        memo[key] = new
        for name, val in py.__globals__.items():
            env[name] = overrides[name] if name in overrides else convert(val)
        return new

    return convert(fn)

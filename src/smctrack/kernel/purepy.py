"""The plain-Python path: the compiled kernels run uncompiled, from the very same source.

Every numba-compiled function keeps its Python original (``dispatcher.py_func``).
:func:`pure_python` rebuilds a kernel and every compiled function it calls (recursively, through
their module globals) as plain Python functions, so the "plain path" is not a second copy of the
physics: the compiled/plain agreement test checks the compiler, not two implementations.  It also
lets a user replace one piece -- e.g. the per-channel law -- with their own Python function.
The bit-cast intrinsics of :mod:`smctrack.kernel.vmath` map to their ``struct`` equivalents, the
array-to-tuple intrinsics of :mod:`smctrack.kernel.tuples` to tuple slicing.
"""

from __future__ import annotations

import types
from collections.abc import Callable
from typing import Any

from numba.core.registry import CPUDispatcher
from numba.np.unsafe.ndarray import to_fixed_tuple

from .tuples import PY_EQUIVALENTS as TUPLE_EQUIVALENTS
from .vmath import PY_EQUIVALENTS

__all__ = ["pure_python"]


def _to_fixed_tuple_py(a, n):
    return tuple(a[:n])


def pure_python(fn, overrides: dict[str, Any] | None = None) -> Callable:
    """Plain-Python version of the compiled ``fn``; ``overrides`` replace named callees."""
    overrides = overrides or {}
    memo: dict[int, Callable] = {}

    py_of: dict[int, Callable[..., Any]] = {id(k): v for k, v in PY_EQUIVALENTS.items()}
    py_of[id(to_fixed_tuple)] = _to_fixed_tuple_py
    py_of.update({id(k): v for k, v in TUPLE_EQUIVALENTS.items()})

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

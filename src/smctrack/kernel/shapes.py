"""Shape, dtype and layout checks for the arrays Python hands to the compiled kernels.

The kernels index their arguments without bounds checks: an array shorter than the layout the
kernel reads returns whatever memory follows it.  Every place where Python code calls a kernel
checks its arrays first with :func:`check_array`, which raises one ``ValueError`` naming the
argument and the expected shape.
"""

from __future__ import annotations

import numpy as np

__all__ = ["check_array", "float_vector"]

Dim = int | str


def _fmt(shape: tuple[Dim, ...], dims: dict[str, int]) -> str:
    parts = [str(dims.get(d, d)) if isinstance(d, str) else str(d) for d in shape]
    return "(" + ", ".join(parts) + ("," if len(parts) == 1 else "") + ")"


def check_array(
    name: str, a, shape: tuple[Dim, ...], dims: dict[str, int] | None = None, dtype=np.float64
) -> dict[str, int]:
    """Check that ``a`` is a C-contiguous ``dtype`` ndarray of ``shape``; return ``dims``.

    ``shape`` holds fixed lengths (int) and named lengths (str): a name takes the length it
    first meets (recorded in ``dims``, which is updated and returned) and must match it
    afterwards, so ``("n",)`` then ``("n", 11)`` ties two arrays to one length.
    Raises ``ValueError("NAME: expected a C-contiguous float64 array of shape (...), got ...")``.
    """
    dims = {} if dims is None else dims
    if type(a) is np.ndarray and a.shape == shape and a.dtype == dtype and a.flags.c_contiguous:
        return dims  # fixed lengths only, all as expected: the fast path
    ok = isinstance(a, np.ndarray) and a.ndim == len(shape)
    bound = dict(dims)
    if ok:
        for d, n in zip(shape, a.shape, strict=True):
            if isinstance(d, str):
                d = bound.setdefault(d, n)
            if d != n:
                ok = False
                break
    if ok and a.dtype == dtype and a.flags.c_contiguous:
        dims.update(bound)
        return dims
    # the message only on failure: formatting a dtype's name costs microseconds
    want = f"{name}: expected a C-contiguous {np.dtype(dtype).name} array of shape"
    if not isinstance(a, np.ndarray):
        raise ValueError(f"{want} {_fmt(shape, dims)}, got {type(a).__name__}")
    if not ok:
        raise ValueError(f"{want} {_fmt(shape, dims)}, got shape {a.shape}")
    if a.dtype != dtype:
        raise ValueError(f"{want} {_fmt(shape, bound)}, got dtype {a.dtype}")
    raise ValueError(f"{want} {_fmt(shape, bound)}, got a non-contiguous array")


def float_vector(name: str, values, n: int) -> np.ndarray:
    """``values`` as a C-contiguous float64 array of shape (n,) (``ValueError`` naming
    ``name`` and the expected shape otherwise): for user input on its way into a kernel."""
    try:
        a = np.ascontiguousarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected {n} numbers, shape ({n},): {exc}") from None
    if a.shape != (n,):
        check_array(name, a, (n,))
    return a

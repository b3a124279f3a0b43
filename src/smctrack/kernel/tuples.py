"""Tuples of array elements for the kernels, of any (compile-time) length.

The kernels pass parameter sets by value as tuples.  These intrinsics build them with
straight-line loads -- no loop, no stack slot, no array view -- so that LLVM keeps the lane loops
of the SoA kernel vectorised and the controller step free of reference counting; the length is a
constant of the compiled code (e.g. ``N_GAINS``), so a law's gain vector may have any length
without a hand-written packer.  :data:`PY_EQUIVALENTS` are their plain-Python versions.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from numba import types
from numba.core import cgutils
from numba.core.errors import RequireLiteralValue
from numba.extending import intrinsic

__all__ = ["strided_tuple", "strided_store", "tuple_with", "PY_EQUIVALENTS"]


@intrinsic
def strided_tuple(typingctx, buf, start, stride, length):
    """(buf[start], buf[start + stride], ..., buf[start + (length - 1) stride]) of a 1-d array;
    ``stride`` and ``length`` are constants.  No bounds check unless numba's is on."""
    if not (isinstance(length, types.IntegerLiteral) and isinstance(stride, types.IntegerLiteral)):
        raise RequireLiteralValue("strided_tuple: stride and length must be constants")
    n, step = int(length.literal_value), int(stride.literal_value)
    tuple_type = types.UniTuple(buf.dtype, n)

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        first = context.cast(builder, args[1], signature.args[1], types.intp)
        out = context.get_constant_undef(tuple_type)
        for j in range(n):
            idx = builder.add(first, context.get_constant(types.intp, j * step))
            ptr = cgutils.get_item_pointer(
                context,
                builder,
                aryty,
                ary,
                [idx],
                wraparound=False,
                boundscheck=context.enable_boundscheck,
            )
            out = builder.insert_value(out, builder.load(ptr), j)
        return out

    return tuple_type(buf, start, stride, length), codegen


@intrinsic
def strided_store(typingctx, buf, start, stride, values):
    """buf[start + j stride] = values[j] for each item of the tuple ``values`` (of one type),
    straight-line
    (a loop over a long tuple's items is not unrolled, and keeps the lane loop around it
    scalar); ``stride`` is a constant.  No bounds check unless numba's is on."""
    homogeneous = isinstance(values, types.UniTuple | types.NamedUniTuple)
    if not (isinstance(stride, types.IntegerLiteral) and homogeneous):
        raise RequireLiteralValue("strided_store: stride must be a constant, values a tuple")
    step = int(stride.literal_value)
    n, ty = values.count, values.dtype

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        first = context.cast(builder, args[1], signature.args[1], types.intp)
        for j in range(n):
            idx = builder.add(first, context.get_constant(types.intp, j * step))
            ptr = cgutils.get_item_pointer(
                context,
                builder,
                aryty,
                ary,
                [idx],
                wraparound=False,
                boundscheck=context.enable_boundscheck,
            )
            val = context.cast(builder, builder.extract_value(args[3], j), ty, aryty.dtype)
            builder.store(val, ptr)
        return context.get_dummy_value()

    return types.void(buf, start, stride, values), codegen


@intrinsic
def tuple_with(typingctx, tup, index, value):
    """``tup`` with item ``index`` (a constant) replaced by ``value`` (one insert, no copy)."""
    if not (isinstance(index, types.IntegerLiteral) and isinstance(tup, types.UniTuple)):
        raise RequireLiteralValue("tuple_with: index must be a constant")
    at = int(index.literal_value)

    def codegen(context, builder, signature, args):
        val = context.cast(builder, args[2], signature.args[2], tup.dtype)
        return builder.insert_value(args[0], val, at)

    return tup(tup, index, value), codegen


def _strided_tuple_py(buf, start, stride, length):
    # one slice, not a generator per tuple (the plain path builds several tuples per sample)
    return tuple(buf[start : start + stride * (length - 1) + 1 : stride].tolist())


def _strided_store_py(buf, start, stride, values):
    buf[start : start + stride * (len(values) - 1) + 1 : stride] = values


def _tuple_with_py(tup, index, value):
    return tup[:index] + (value,) + tup[index + 1 :]


#: plain-Python versions, for :mod:`smctrack.kernel.purepy`
PY_EQUIVALENTS: dict[Any, Callable[..., Any]] = {
    strided_tuple: _strided_tuple_py,
    strided_store: _strided_store_py,
    tuple_with: _tuple_with_py,
}

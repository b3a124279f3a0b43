"""Elementary functions the compiled kernels use, written as branch-free arithmetic.

Why not libm: a call to ``sin``/``pow`` cannot be vectorised by LLVM without a vector math
library (this numba build has no SVML), and on the machines we measured libm's ``pow`` costs
as much as the rest of a control step.  These versions are straight-line double arithmetic plus
two bit casts, so a loop across robots compiles to SIMD instructions, and they run the same
in the compiled kernels and in the plain-Python path (:mod:`smctrack.kernel.purepy`), which keeps
the two bit-identical.

Accuracy (checked in ``tests/test_vmath.py`` against numpy on 10^6 points):

* ``vsincos``: fdlibm's kernels (``__kernel_sin``/``__kernel_cos``) after a one-step Cody-Waite
  reduction by pi/2; <= 1 ulp for |x| < 2^20 pi/2, absolute error <= |x| 2^-52 beyond; NaN for
  |x| >= 2^50 (out of domain) and for inf/NaN.
* ``vexp``: fdlibm's e_exp (Remez polynomial on [-ln2/2, ln2/2]); <= 1 ulp, 0 below -745.2,
  inf above 709.8.
* ``vlog``: fdlibm's e_log (Lg1..Lg7); <= 1 ulp; -inf at 0, NaN below 0.
* ``vpow(x, a) = exp(a log x)`` for x >= 0 (the kernels only raise magnitudes): relative error
  <= (|a log x| + 1) 2^-52 (a few ulp), exactly 0 at x = 0 for a > 0 and inf for a < 0.
* ``vtanh``: 1 - 2 / (exp(2|x|) + 1) with the sign restored; absolute error <= 2^-52 (what a
  switching function needs; relative accuracy is lost for |x| < 1e-8).

Coefficients: fdlibm 5.3 (Sun Microsystems, 1993), freely redistributable.
"""

from __future__ import annotations

import struct

from numba import types
from numba.extending import intrinsic

from .jit import piece

__all__ = ["vsincos", "vexp", "vlog", "vpow", "vtanh"]


def _bitcast(src, dst):
    """An intrinsic reinterpreting the bits of a ``src`` value as ``dst`` (no conversion)."""

    def cast(typingctx, x):
        def codegen(context, builder, signature, args):
            return builder.bitcast(args[0], context.get_value_type(dst))

        return dst(src), codegen

    return intrinsic(cast)


_f2i = _bitcast(types.float64, types.int64)  # the bits of a float64 as int64
_i2f = _bitcast(types.int64, types.float64)  # the float64 whose bits are an int64


def _f2i_py(x: float) -> int:
    return struct.unpack("<q", struct.pack("<d", x))[0]


def _i2f_py(n: int) -> float:
    return struct.unpack("<d", struct.pack("<q", n))[0]


#: Python versions of the intrinsics, for the plain-Python path
PY_EQUIVALENTS = {_f2i: _f2i_py, _i2f: _i2f_py}

_MAGIC = 6755399441055744.0  # 1.5 * 2^52: x + MAGIC - MAGIC rounds x to an integer
_MAGIC_BITS = 0x4338000000000000
_MANT = 0x000FFFFFFFFFFFFF
_ONE_BITS = 0x3FF0000000000000

# sin / cos (fdlibm k_sin.c, k_cos.c, e_rem_pio2.c)
_S1 = -1.66666666666666324348e-01
_S2 = 8.33333333332248946124e-03
_S3 = -1.98412698298579493134e-04
_S4 = 2.75573137070700676789e-06
_S5 = -2.50507602534068634195e-08
_S6 = 1.58969099521155010221e-10
_C1 = 4.16666666666666019037e-02
_C2 = -1.38888888888741095749e-03
_C3 = 2.48015872894767294178e-05
_C4 = -2.75573143513906633035e-07
_C5 = 2.08757232129817482790e-09
_C6 = -1.13596475577881948265e-11
_INVPIO2 = 6.36619772367581382433e-01
_PIO2_1 = 1.57079632673412561417e00  # first 33 bits of pi/2
_PIO2_1T = 6.07710050650619224932e-11  # pi/2 - _PIO2_1
_SC_MAX = 1.125899906842624e15  # 2^50

# exp / log (fdlibm e_exp.c, e_log.c)
_LN2_HI = 6.93147180369123816490e-01
_LN2_LO = 1.90821492927058770002e-10
_INVLN2 = 1.44269504088896338700e00
_P1 = 1.66666666666666019037e-01
_P2 = -2.77777777770155933842e-03
_P3 = 6.61375632143793436117e-05
_P4 = -1.65339022054652515390e-06
_P5 = 4.13813679705723846039e-08
_LG1 = 6.666666666666735130e-01
_LG2 = 3.999999999940941908e-01
_LG3 = 2.857142874366239149e-01
_LG4 = 2.222219843214978396e-01
_LG5 = 1.818357216161805012e-01
_LG6 = 1.531383769920937332e-01
_LG7 = 1.479819860511658591e-01
_SQRT2 = 1.41421356237309504880
_TINY = 2.2250738585072014e-308  # smallest normal
_TWO54 = 1.8014398509481984e16
_EXP_MAX = 7.09782712893383973096e02  # above: e^x overflows
_EXP_MIN = -7.45133219101941108420e02  # below: e^x rounds to 0
_EXP_TINY = 8.673617379884035e-19  # 2^-60: below, e^x rounds to 1
_SC_TINY = 7.450580596923828e-09  # 2^-27: below, sin x rounds to x, cos x to 1
_INF = float("inf")
_NAN = float("nan")


@piece
def vsincos(x):
    """(sin x, cos x)."""
    tiny = abs(x) < _SC_TINY
    x0 = x
    x = 0.0 if tiny else x  # (avoids underflow in the polynomials)
    kf = x * _INVPIO2 + _MAGIC
    q = _f2i(kf) & 3  # quadrant = round(x / (pi/2)) mod 4
    fn = kf - _MAGIC
    r = x - fn * _PIO2_1  # exact for |fn| < 2^20
    w = fn * _PIO2_1T
    y = r - w
    yl = (r - y) - w  # y + yl = x - fn pi/2 to ~86 bits
    z = y * y
    v = z * y
    rs = _S2 + z * (_S3 + z * (_S4 + z * (_S5 + z * _S6)))
    sn = y - ((z * (0.5 * yl - v * rs) - yl) - v * _S1)
    rc = z * (_C1 + z * (_C2 + z * (_C3 + z * (_C4 + z * (_C5 + z * _C6)))))
    hz = 0.5 * z
    ww = 1.0 - hz
    cn = ww + (((1.0 - ww) - hz) + (z * rc - y * yl))
    odd = (q & 1) != 0
    s = cn if odd else sn
    c = sn if odd else cn
    s = -s if (q & 2) != 0 else s
    c = -c if ((q + 1) & 2) != 0 else c
    if tiny:
        s = x0
    elif not abs(x) < _SC_MAX:  # out of domain, inf or NaN
        s = c = _NAN
    return s, c


@piece
def vexp(x):
    """e^x."""
    big = x > _EXP_MAX
    small = x < _EXP_MIN
    # the polynomial runs on a harmless argument where the answer is known (inf, 0, NaN, or 1
    # for |x| < 2^-60): no underflow/overflow inside, which would cost a microcode assist
    # per lane in the vectorised loops, where every branch is evaluated
    xc = x if abs(x) >= _EXP_TINY and not (big or small) else 0.0
    kf = xc * _INVLN2 + _MAGIC
    k = _f2i(kf) - _MAGIC_BITS  # round(x / ln 2) as an integer
    fk = kf - _MAGIC
    hi = xc - fk * _LN2_HI
    lo = fk * _LN2_LO
    r = hi - lo
    t = r * r
    c = r - t * (_P1 + t * (_P2 + t * (_P3 + t * (_P4 + t * _P5))))
    y = 1.0 - ((lo - (r * c) / (2.0 - c)) - hi)
    k1 = k >> 1  # 2^k as two normal factors (subnormal results too)
    y = y * _i2f((k1 + 1023) << 52) * _i2f((k - k1 + 1023) << 52)
    if big:
        y = _INF
    elif small:
        y = 0.0
    elif x != x:
        y = x
    return y


@piece
def vlog(x):
    """Natural logarithm."""
    sub = x < _TINY
    xs = x * _TWO54 if sub else x  # subnormals: scale into the normal range
    bits = _f2i(xs)
    k = (bits >> 52) - (1023 + 54 if sub else 1023)
    m = _i2f((bits & _MANT) | _ONE_BITS)  # mantissa in [1, 2)
    big = m > _SQRT2
    m = 0.5 * m if big else m  # ... in [sqrt(2)/2, sqrt(2))
    dk = float(k + 1 if big else k)
    f = m - 1.0
    hfsq = 0.5 * f * f
    s = f / (2.0 + f)
    z = s * s
    w = z * z
    t1 = w * (_LG2 + w * (_LG4 + w * _LG6))
    t2 = z * (_LG1 + w * (_LG3 + w * (_LG5 + w * _LG7)))
    y = dk * _LN2_HI - ((hfsq - (s * (hfsq + t2 + t1) + dk * _LN2_LO)) - f)
    if x == 0.0:
        y = -_INF
    elif not x > 0.0:  # negative or NaN
        y = _NAN
    elif x == _INF:
        y = x
    return y


@piece
def vpow(x, a):
    """x^a for x >= 0 (exactly 0 at x = 0 when a > 0; 1 for a = 0)."""
    return 1.0 if a == 0.0 else vexp(a * vlog(x))


@piece
def vtanh(x):
    """Hyperbolic tangent (absolute error <= 2^-52)."""
    t = 1.0 - 2.0 / (vexp(2.0 * abs(x)) + 1.0)
    return -t if x < 0.0 else t

"""The opt-in fast-math batch path (``precision="fast"``): the same closed loop with vector math of
a few ulp instead of <= 1 ulp, compiled with fast-math flags.

Where the exact SoA kernel's time goes (``benchmarks/profile_soa.py``: each elementary function
computed twice, the extra time per robot-step; 200 paper runs, TNTSM, one thread, min of 5
interleaved rounds on a busy host, +-30 %): of 79 ns per robot-step, the 8 ``vsincos`` take
~28 ns, the 2 ``vpow`` ~28 ns and the exps (2 of the law, 2 inside the pows) ~34 ns -- some
three quarters of the step.  So the fast path replaces the elementary functions, by one of
two routes:

* ``"svml"``: Intel SVML's AVX-512 routines that NumPy's x86-64 wheel exports from
  ``numpy._core._multiarray_umath`` (``__svml_pow8``, ``__svml_sin8``, ``__svml_cos8``,
  ``__svml_exp8``, ``__svml_log8``, ``__svml_tanh8``; the default, not the ``_ha``, accuracy:
  <= 4 ulp), made known to LLVM with ``llvmlite.binding.add_symbol``.  An ``@intrinsic`` emits a
  call to a scalar function (libm's, for a loop that is not vectorised) whose
  ``vector-function-abi-variant`` attribute names the 8-lane SVML routine, so the loop
  vectoriser calls it on 8 robots at once.  Used only where every routine is exported and the
  CPU has AVX-512F (:func:`svml_present`).
* ``"poly"`` (the default, and the fallback of "svml"): the :mod:`~smctrack.kernel.vmath`
  functions, shortened: ``fsincos`` without the reduction's tail word and the tiny and
  out-of-domain branches, its polynomials in Estrin's scheme (<= 2 ulp for |x| < 2^20 pi/2,
  NaN for inf/NaN); ``fexp`` a division-free degree-12 Taylor polynomial in Estrin's scheme
  after the same reduction, the argument clamped to [-746, 710] so that 0 and inf come out of
  the scaling (<= 2 ulp); ``flog`` fdlibm's without the subnormal scaling (<= 1 ulp for normal
  x); ``fpow(x, a) = 2^(a log2 x)``: flog's kernel, then fexp's polynomial on t - round(t)
  (exact; no second Cody-Waite reduction), the special cases once at the end (relative error
  <= (|a ln x| + 1) 2^-52, as vmath's); ``ftanh`` from ``fexp``.  Accuracy checked in
  ``tests/test_fastmath.py`` against numpy (2 10^4 to 10^5 points per function).

Beyond the functions, one change of structure: the RK4 substep of the torque-source plant takes
one sincos, not four (:func:`_rk4_torque_rot`).  Its later stages' (sin, cos) are the first
stage's rotated by the stage's angle step d = fl(phi + h k) - phi (:func:`frotate`: sin d and
cos d - 1 by Taylor polynomials of degree 7 and 8, within an ulp of 1 for |d| <= 0.05; d is
~1e-3 in the paper runs).  Where some stage's |d| exceeds :data:`_ROT_MAX` (a big step, a fast
spin, a diverging run), that lane keeps its state in the vector loop and is integrated with four
sincos right after it (``engine/soa.py``'s ``_integrate_lanes_rot``, which the fast copy calls
in place of ``_integrate_lanes``: that module's ``FAST_VARIANTS``); each lane's result depends
on its own steps only, never on the other lanes of its block.

Speed (docs/results.md, "precision=fast"): the fast path ran 1.4-1.9x the exact kernel on
this 2-core host; the Estrin polynomials and the leaner fpow and fexp gained a
further 2-10 %, the one-sincos RK4 (``f97ddaa``) another ~3 % (one thread; interleaved A/B,
200 paper runs; 2 threads, 1,000 runs: +9.7 %; see there for each lever measured).
``bench.py`` on a quiet host (2026-12-15, 12:58 UTC, 1,000 paper runs, 2 threads):
exact 47.0 best / 46.3 median M robot-steps/s, fast 78.3 / 76.5 M (1.63x min / 1.69x median
per round): issue 15's >= 70 M is met there (on a busy host the same kernel ran 41 M).

Every compiled function of the kernel is rebuilt from its own source (as
:mod:`~smctrack.kernel.relink` does for registered laws) with the elementary functions replaced
and the fast-math flags :data:`FLAGS` -- numba's ``fastmath`` is per function, so each function
of the inlined chain gets it.  The flags leave out ``nnan`` and ``ninf`` (the divergence check
and the functions' special cases still see NaN and inf) and ``reassoc``, which folds the
``x + 1.5 2^52 - 1.5 2^52`` rounding of the argument reductions away (the metrics of the
paper runs were off by up to 100x with it).  The copies of disk-cached functions are cached
under names of their own (``<name>__fast_poly``); a kernel relinked to a registered law is
compiled once per process, as its exact one is.  The exact path is not touched: its kernels,
bits and cache stay as they are.  The metric differences against it are in docs/results.md.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import importlib
from typing import Any

import llvmlite.binding as ll
from llvmlite import ir
from numba import njit, types
from numba.core.registry import CPUDispatcher
from numba.extending import intrinsic

from ..kernel import numba_compat
from ..kernel.jit import PIECE_OPTIONS, as_piece, keep_kind
from ..kernel.layouts import State
from ..kernel.vmath import (
    _C1,
    _C2,
    _C3,
    _C4,
    _C5,
    _C6,
    _INF,
    _INVLN2,
    _INVPIO2,
    _LG1,
    _LG2,
    _LG3,
    _LG4,
    _LG5,
    _LG6,
    _LG7,
    _LN2_HI,
    _LN2_LO,
    _MAGIC,
    _MAGIC_BITS,
    _MANT,
    _NAN,
    _ONE_BITS,
    _PIO2_1,
    _PIO2_1T,
    _S1,
    _S2,
    _S3,
    _S4,
    _S5,
    _S6,
    _SQRT2,
    _f2i,
    _i2f,
    vsincos,
)
from ..model.robot import _rhs_cs, _rk4_update
from .chain import friction_reduced, lag_stages

__all__ = [
    "PRECISIONS",
    "ROUTES",
    "FLAGS",
    "check_precision",
    "svml_symbols",
    "DEFAULT_ROUTE",
    "svml_present",
    "resolve_route",
    "fast_overrides",
    "fast_variant",
]

#: the values of ``precision``: the default ``"exact"`` (<= 1 ulp vmath, bit for bit the
#: single-run kernel) and ``"fast"``
PRECISIONS = ("exact", "fast")
#: the routes of the fast path (module docstring)
ROUTES = ("svml", "poly")
#: the route ``precision="fast"`` takes: "poly" ran 1.6-1.9x faster than "svml" on 200 paper
#: runs (docs/results.md); "svml" stays selectable (``fast_variant(kernel, "svml")``)
DEFAULT_ROUTE = "poly"
#: numba's ``fastmath="fast"`` less ``nnan`` and ``ninf``
FLAGS = {"contract", "arcp", "nsz", "afn"}

#: the SVML routines (8 lanes of double) the "svml" route calls, with their arity and the libm
#: function a loop that is not vectorised calls instead
_SVML = {"pow": 2, "sin": 1, "cos": 1, "exp": 1, "log": 1, "tanh": 1}


def check_precision(precision: object) -> str:
    """``precision`` if it is one of :data:`PRECISIONS`, else ``ValueError`` naming it."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision: must be one of {PRECISIONS}, got {precision!r}")
    return str(precision)


def svml_symbols() -> dict[str, int]:
    """Addresses of the SVML routines ``__svml_<name>8`` in NumPy's ``_multiarray_umath`` and of
    their libm scalar counterparts, by symbol name; empty where one of them is missing or the
    CPU lacks AVX-512F (the "svml" route falls back to "poly" then)."""
    if not ll.get_host_cpu_features().get("avx512f", False):
        return {}
    try:
        umath = importlib.import_module("numpy._core._multiarray_umath")
        lib = ctypes.CDLL(umath.__file__)
        libm = ctypes.CDLL(ctypes.util.find_library("m") or "libm.so.6")
        out = {}
        for name in _SVML:
            out[f"__svml_{name}8"] = ctypes.cast(getattr(lib, f"__svml_{name}8"), ctypes.c_void_p)
            out[f"smctrack_{name}"] = ctypes.cast(getattr(libm, name), ctypes.c_void_p)
    except (ImportError, OSError, AttributeError):
        return {}
    return {k: v.value for k, v in out.items() if v.value}


def svml_present() -> bool:
    """Whether :func:`svml_symbols` finds every routine the "svml" route calls."""
    return len(svml_symbols()) == 2 * len(_SVML)


def resolve_route(route: str = DEFAULT_ROUTE) -> str:
    """``route``, or "poly" where it is "svml" and SVML is absent (:func:`svml_present`) or
    llvmlite cannot attach the vector variants (:mod:`smctrack.kernel.numba_compat`,
    ``llvm_attributes``)."""
    if route not in ROUTES:
        raise ValueError(f"route: must be one of {ROUTES}, got {route!r}")
    svml = route == "svml" and svml_present()
    return "svml" if svml and numba_compat.available("llvm_attributes") else "poly"


# --------------------------------------------------------------------------------------------
# route "svml": scalar calls the loop vectoriser turns into 8-lane SVML calls


def _declare_svml(module: ir.Module) -> None:
    """Declare the SVML routines and their scalar stand-ins in ``module`` (once): the scalar
    ones carry the ``vector-function-abi-variant`` mapping to the 8-lane ones, which
    ``llvm.compiler.used`` keeps until the vectoriser has run."""
    if "smctrack_pow" in module.globals:
        return
    d = ir.DoubleType()
    v8 = ir.VectorType(d, 8)
    vectors = []
    for name, n in _SVML.items():
        vec = ir.Function(module, ir.FunctionType(v8, [v8] * n), f"__svml_{name}8")
        fn = ir.Function(module, ir.FunctionType(d, [d] * n), f"smctrack_{name}")
        fn.attributes.add("nounwind")
        fn.attributes.add("readnone")
        # key="value" and newer attributes, which llvmlite's attribute set does not list
        numba_compat.add_function_attribute(fn, "willreturn")
        abi = f"_ZGV_LLVM_N8{'v' * n}_smctrack_{name}(__svml_{name}8)"
        numba_compat.add_function_attribute(fn, f'"vector-function-abi-variant"="{abi}"')
        vectors.append(vec)
    i8p = ir.IntType(8).as_pointer()
    used = ir.GlobalVariable(module, ir.ArrayType(i8p, len(vectors)), "llvm.compiler.used")
    used.linkage = "appending"
    used.section = "llvm.metadata"
    used.initializer = ir.Constant(
        ir.ArrayType(i8p, len(vectors)), [v.bitcast(i8p) for v in vectors]
    )


def _svml_call(name: str):
    """An intrinsic computing libm's ``name`` of float64 arguments, vectorised to SVML's."""
    n = _SVML[name]

    def codegen(context, builder, signature, args):
        _declare_svml(builder.module)
        xs = [
            context.cast(builder, a, t, types.float64)
            for a, t in zip(args, signature.args, strict=True)
        ]
        return builder.call(builder.module.globals[f"smctrack_{name}"], xs)

    if n == 1:

        def typer1(typingctx, x):
            return types.float64(x), codegen

        return intrinsic(typer1)

    def typer2(typingctx, x, a):
        return types.float64(x, a), codegen

    return intrinsic(typer2)


_s_pow, _s_sin, _s_cos = _svml_call("pow"), _svml_call("sin"), _svml_call("cos")
_s_exp, _s_log, _s_tanh = _svml_call("exp"), _svml_call("log"), _svml_call("tanh")


#: decorator of the fast functions: kernel pieces (kernel/jit.py) with :data:`FLAGS`, compiled
#: in memory only (a fast kernel caches its own copies)
def _F(func):
    return as_piece(njit(**{**PIECE_OPTIONS, "cache": False, "fastmath": set(FLAGS)})(func))


@_F
def svml_sincos(x):
    """(sin x, cos x) by SVML."""
    return _s_sin(x), _s_cos(x)


@_F
def svml_exp(x):
    return _s_exp(x)


@_F
def svml_log(x):
    return _s_log(x)


@_F
def svml_pow(x, a):
    """x^a (IEEE pow: 0 at x = 0 for a > 0, 1 for a = 0)."""
    return _s_pow(x, a)


@_F
def svml_tanh(x):
    return _s_tanh(x)


# --------------------------------------------------------------------------------------------
# route "poly": shorter vmath

# 1/k! for the degree-12 Taylor polynomial of e^r on |r| <= ln2/2 (remainder <= 1.7e-16)
_E2, _E3, _E4 = 1.0 / 2, 1.0 / 6, 1.0 / 24
_E5, _E6, _E7, _E8 = 1.0 / 120, 1.0 / 720, 1.0 / 5040, 1.0 / 40320
_E9, _E10, _E11, _E12 = 1.0 / 362880, 1.0 / 3628800, 1.0 / 39916800, 1.0 / 479001600
_LN2 = 6.93147180559945286227e-01
# fexp's argument range: e^x rounds to 0 below -745.2 and overflows above 709.8
_FEXP_LO, _FEXP_HI = -746.0, 710.0


@_F
def fsincos(x):
    """(sin x, cos x): vmath's without the tail word and the special branches, the polynomials
    in Estrin's scheme (<= 2 ulp)."""
    kf = x * _INVPIO2 + _MAGIC
    q = _f2i(kf) & 3
    fn = kf - _MAGIC
    y = (x - fn * _PIO2_1) - fn * _PIO2_1T
    z = y * y
    v = z * y
    z2 = z * z
    z4 = z2 * z2
    sn = y + v * ((_S1 + z * _S2) + z2 * (_S3 + z * _S4) + z4 * (_S5 + z * _S6))
    cn = 1.0 - 0.5 * z + z2 * ((_C1 + z * _C2) + z2 * (_C3 + z * _C4) + z4 * (_C5 + z * _C6))
    odd = (q & 1) != 0
    s = cn if odd else sn
    c = sn if odd else cn
    s = -s if (q & 2) != 0 else s
    c = -c if ((q + 1) & 2) != 0 else c
    return s, c


@_F
def _fexp_poly(r):
    """e^r for |r| <= ln2/2: the degree-12 Taylor polynomial in Estrin's scheme (5 deep, not 12
    as Horner's), no division."""
    r2 = r * r
    r4 = r2 * r2
    b0 = (_E2 + r * _E3) + r2 * (_E4 + r * _E5)
    b1 = (_E6 + r * _E7) + r2 * (_E8 + r * _E9)
    b2 = (_E10 + r * _E11) + r2 * _E12
    return 1.0 + (r + r2 * ((b0 + r4 * b1) + (r4 * r4) * b2))


@_F
def _fscale(y, k):
    """y 2^k for y in [0.7, 1.5] and -1076 <= k <= 1025, as two normal factors: rounds to a
    subnormal or 0 below, overflows to inf above the double range."""
    k1 = k >> 1
    return y * _i2f((k1 + 1023) << 52) * _i2f((k - k1 + 1023) << 52)


@_F
def fexp(x):
    """e^x (<= 2 ulp): the argument clamped to [-746, 710], where e^x rounds to 0 and
    overflows to inf by themselves (no compare-and-select of those cases), NaN for NaN."""
    xc = min(max(x, _FEXP_LO), _FEXP_HI)
    kf = xc * _INVLN2 + _MAGIC
    k = _f2i(kf) - _MAGIC_BITS
    fk = kf - _MAGIC
    r = (xc - fk * _LN2_HI) - fk * _LN2_LO
    y = _fscale(_fexp_poly(r), k)
    return x if x != x else y


@_F
def _flog_parts(x):
    """fdlibm's log kernel for a normal x = 2^k m, m in [sqrt(2)/2, sqrt(2)): (k, f, hfsq, r)
    with f = m - 1, hfsq = f^2 / 2 and ln m = f - (hfsq - r) (shared by flog and fpow)."""
    bits = _f2i(x)
    k = (bits >> 52) - 1023
    m = _i2f((bits & _MANT) | _ONE_BITS)
    big = m > _SQRT2
    m = 0.5 * m if big else m
    dk = float(k + 1 if big else k)
    f = m - 1.0
    hfsq = 0.5 * f * f
    s = f / (2.0 + f)
    z = s * s
    w = z * z
    t1 = w * (_LG2 + w * (_LG4 + w * _LG6))
    t2 = z * (_LG1 + w * (_LG3 + w * (_LG5 + w * _LG7)))
    return dk, f, hfsq, s * (hfsq + t2 + t1)


@_F
def flog(x):
    """Natural logarithm of a normal or zero x: fdlibm's (<= 1 ulp); -inf at 0, NaN below."""
    dk, f, hfsq, r = _flog_parts(x)
    y = dk * _LN2_HI - ((hfsq - (r + dk * _LN2_LO)) - f)
    if x == 0.0:
        y = -_INF
    elif not x > 0.0:
        y = _NAN
    elif x == _INF:
        y = x
    return y


@_F
def fpow(x, a):
    """x^a = 2^(a log2 x) for x >= 0 (0 at x = 0 for a > 0, inf for a < 0; 1 for a = 0):
    relative error <= (|a ln x| + 1) 2^-52, as vmath's vpow, for normal x (subnormal x: the
    log of 2^-1023 (1 + mantissa)).  ``flog``'s kernel without its special cases, then
    ``fexp``'s polynomial on t - round(t), t = a log2 x clamped to [-1076, 1025] (no second
    Cody-Waite reduction: t - round(t) is exact), the special cases once at the end."""
    dk, f, hfsq, r = _flog_parts(x)
    lnm = f - (hfsq - r)  # ln m, m in [sqrt(2)/2, sqrt(2))
    t = min(max(a * dk + a * (lnm * _INVLN2), -1076.0), 1025.0)
    kf = t + _MAGIC
    y = _fscale(_fexp_poly((t - (kf - _MAGIC)) * _LN2), _f2i(kf) - _MAGIC_BITS)
    if a == 0.0:
        y = 1.0
    elif x == 0.0:
        y = 0.0 if a > 0.0 else _INF
    elif x == _INF:
        y = _INF if a > 0.0 else 0.0
    elif not x >= 0.0:  # negative or NaN
        y = _NAN
    return y


@_F
def ftanh(x):
    t = 1.0 - 2.0 / (fexp(2.0 * abs(x)) + 1.0)
    return -t if x < 0.0 else t


# 1/k! with alternating signs: sin d = d (1 + z (_R3 + z (_R5 + z _R7))), cos d - 1 =
# z (_Q2 + z (_Q4 + z (_Q6 + z _Q8))), z = d^2 (remainders <= 6e-18, 3e-20 for |d| <= _ROT_MAX)
_R3, _R5, _R7 = -1.0 / 6, 1.0 / 120, -1.0 / 5040
_Q2, _Q4, _Q6, _Q8 = -1.0 / 2, 1.0 / 24, -1.0 / 720, 1.0 / 40320
#: the largest angle step |d| :func:`frotate` is used for
_ROT_MAX = 0.05


@_F
def frotate(s, c, d):
    """(sin(phi + d), cos(phi + d)) from (s, c) = (sin phi, cos phi) for |d| <= _ROT_MAX:
    the rotation by d with sin d and cos d - 1 by their Taylor polynomials of degree 7 and 8."""
    z = d * d
    sd = d + d * z * (_R3 + z * (_R5 + z * _R7))
    cm = z * (_Q2 + z * (_Q4 + z * (_Q6 + z * _Q8)))
    return s + (s * cm + c * sd), c + (c * cm - s * sd)


@_F
def _rk4_torque_rot(X, held, hs, truep, dist):
    """``simulate._rk4_torque`` (same arguments) with one sincos, not four: the later stages'
    (sin, cos) are the first's rotated by the stage's angle step d (:func:`frotate`, d =
    fl(phi + h k) - phi, so that the angle is the one the exact path rounds to).  Returns the
    new (x, y, phi, u, w) and whether every |d| <= :data:`_ROT_MAX` (False: the result is not
    to be used; NaN steps count as True, the result is NaN then as on the exact path)."""
    x, y, phi, u, w = X.x, X.y, X.phi, X.u, X.w
    fb, tb = held.fb, held.tb
    da, db, dc = dist
    hh = 0.5 * hs
    s0, c0 = vsincos(phi)  # the route's sincos in a fast kernel (fast_overrides)
    a = _rhs_cs(c0, s0, u, w, fb + da[0], tb + da[1], truep)
    d2 = (phi + hh * a[2]) - phi
    sn, cn = frotate(s0, c0, d2)
    b = _rhs_cs(cn, sn, u + hh * a[3], w + hh * a[4], fb + db[0], tb + db[1], truep)
    d3 = (phi + hh * b[2]) - phi
    sn, cn = frotate(s0, c0, d3)
    c = _rhs_cs(cn, sn, u + hh * b[3], w + hh * b[4], fb + db[0], tb + db[1], truep)
    d4 = (phi + hs * c[2]) - phi
    sn, cn = frotate(s0, c0, d4)
    e = _rhs_cs(cn, sn, u + hs * c[3], w + hs * c[4], fb + dc[0], tb + dc[1], truep)
    big = (abs(d2) > _ROT_MAX) | (abs(d3) > _ROT_MAX) | (abs(d4) > _ROT_MAX)
    return _rk4_update(x, y, phi, u, w, a, b, c, e, hs), not big


@_F
def _rk4_chain_torque_rot(X, c_r, c_l, hs, truep, dist, act):
    """``chain.rk4_chain_torque`` (same arguments: the torque lag and the wheel friction at
    every stage) with one sincos, not four, as :func:`_rk4_torque_rot`.  Returns (the new
    ``State``, whether every |d| <= :data:`_ROT_MAX`)."""
    x, y, phi, u, w, lr, ll = X
    hh = 0.5 * hs
    (f1, g1), (f2, g2), (f4, g4), (nr, nl) = lag_stages(lr, ll, c_r, c_l, hs, act, truep)
    da, db, dc = dist
    ff, fg = friction_reduced(u, w, truep, act)
    s0, c0 = vsincos(phi)  # the route's sincos in a fast kernel (fast_overrides)
    a = _rhs_cs(c0, s0, u, w, f1 + ff + da[0], g1 + fg + da[1], truep)
    ub, wb = u + hh * a[3], w + hh * a[4]
    ff, fg = friction_reduced(ub, wb, truep, act)
    d2 = (phi + hh * a[2]) - phi
    sn, cn = frotate(s0, c0, d2)
    b = _rhs_cs(cn, sn, ub, wb, f2 + ff + db[0], g2 + fg + db[1], truep)
    uc, wc = u + hh * b[3], w + hh * b[4]
    ff, fg = friction_reduced(uc, wc, truep, act)
    d3 = (phi + hh * b[2]) - phi
    sn, cn = frotate(s0, c0, d3)
    c = _rhs_cs(cn, sn, uc, wc, f2 + ff + db[0], g2 + fg + db[1], truep)
    ue, we = u + hs * c[3], w + hs * c[4]
    ff, fg = friction_reduced(ue, we, truep, act)
    d4 = (phi + hs * c[2]) - phi
    sn, cn = frotate(s0, c0, d4)
    e = _rhs_cs(cn, sn, ue, we, f4 + ff + dc[0], g4 + fg + dc[1], truep)
    x, y, phi, u, w = _rk4_update(x, y, phi, u, w, a, b, c, e, hs)
    big = (abs(d2) > _ROT_MAX) | (abs(d3) > _ROT_MAX) | (abs(d4) > _ROT_MAX)
    return State(x, y, phi, u, w, nr, nl), not big


def fast_overrides(route: str) -> dict[str, Any]:
    """The module globals a fast kernel sees in place of the :mod:`.vmath` functions."""
    if route == "svml":
        return {
            "vsincos": svml_sincos,
            "vexp": svml_exp,
            "vlog": svml_log,
            "vpow": svml_pow,
            "vtanh": svml_tanh,
        }
    if route == "poly":
        return {"vsincos": fsincos, "vexp": fexp, "vlog": flog, "vpow": fpow, "vtanh": ftanh}
    raise ValueError(f"route: must be one of {ROUTES}, got {route!r}")


def _rebuilt(
    fn: CPUDispatcher,
    overrides: dict[str, Any],
    tag: str,
    cache: bool = True,
    kept: tuple[CPUDispatcher, ...] = (),
) -> CPUDispatcher:
    """A copy of ``fn`` and of every compiled function it reaches, compiled with :data:`FLAGS`
    and seeing ``overrides`` in place of their module globals of those names.  A function that
    its module's ``FAST_VARIANTS`` maps (by name) to another is replaced by the copy of that
    one (engine/soa.py: the RK4 of one sincos), unless it is one of ``kept``.  A copy of a
    disk-cached function is cached too, under its name with ``__<tag>`` appended (numba's
    cache keys on the name and the bytecode, which the copy shares with the original);
    ``cache=False``: none is (compiled afresh, its code can be inspected)."""
    memo: dict[int, CPUDispatcher] = {}

    def convert(obj):
        if not isinstance(obj, CPUDispatcher):
            return obj
        variant = obj.py_func.__globals__.get("FAST_VARIANTS", {}).get(obj.py_func.__name__)
        if variant is not None and variant is not obj and obj not in kept:
            return convert(variant)
        key = id(obj)
        if key not in memo:
            py = obj.py_func
            new, env = numba_compat.copy_function(obj)
            new.__qualname__ = f"{py.__qualname__}__{tag}"
            new.__module__ = py.__module__
            options = numba_compat.jit_options(obj)
            options["fastmath"] = set(FLAGS)
            options["cache"] = cache and numba_compat.disk_cached(obj)
            memo[key] = keep_kind(obj, njit(**options)(new))
            env.update(py.__globals__)
            for name, val in py.__globals__.items():
                env[name] = convert(overrides[name] if name in overrides else val)
        return memo[key]

    return convert(fn)


def fast_variant(kernel: Any, route: str = DEFAULT_ROUTE) -> Any:
    """``kernel`` (a compiled batch kernel, built-in or relinked to a registered law) with fast
    math by ``route`` ("svml" falls back to "poly" where SVML is absent,
    :func:`resolve_route`); built once per process and route, compiled at its first call.
    ``kernel`` itself (exact math) where numba no longer compiles such copies
    (:mod:`smctrack.kernel.numba_compat`, ``recompile``: one warning says so)."""
    route = resolve_route(route)
    if not numba_compat.available("recompile"):
        return kernel
    return _fast_variant(kernel, route)


@functools.cache
def _fast_variant(kernel: Any, route: str) -> Any:
    if route == "svml":
        for name, address in svml_symbols().items():
            ll.add_symbol(name, address)
    return _rebuilt(kernel, fast_overrides(route), f"fast_{route}")

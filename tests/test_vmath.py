"""The branch-free elementary functions of smctrack.kernel.vmath against numpy (libm)."""

import math

import numpy as np
import pytest
from numba import njit

from smctrack.kernel import vmath
from smctrack.kernel.purepy import pure_python

EPS = np.finfo(float).eps


@njit(error_model="numpy")
def _eval(x, a, out):
    for i in range(x.shape[0]):
        s, c = vmath.vsincos(x[i])
        out[0, i] = s
        out[1, i] = c
        out[2, i] = vmath.vexp(x[i])
        out[3, i] = vmath.vlog(x[i])
        out[4, i] = vmath.vpow(abs(x[i]), a)
        out[5, i] = vmath.vtanh(x[i])


def evaluate(x, a=1.4):
    x = np.asarray(x, dtype=float)
    out = np.empty((6, x.size))
    _eval(x, a, out)
    return dict(zip(("sin", "cos", "exp", "log", "pow", "tanh"), out, strict=True))


def ulps(got, want):
    want = np.asarray(want)
    return np.abs(got - want) / np.spacing(np.abs(want))


RNG = np.random.default_rng(20261212)


@pytest.mark.parametrize(
    "x",
    [
        RNG.uniform(-np.pi, np.pi, 100_000),
        RNG.uniform(-1e4, 1e4, 100_000),
        # near multiples of pi/2, where the reduction loses the most bits
        np.outer(np.arange(-2000, 2000) * (np.pi / 2), [1.0]).ravel()
        + RNG.uniform(-1e-7, 1e-7, 4000),
    ],
)
def test_sincos_within_one_ulp_of_libm(x):
    v = evaluate(x)
    for name, ref in (("sin", np.sin(x)), ("cos", np.cos(x))):
        err = np.abs(v[name] - ref)
        # 1 ulp of the result, or 1 ulp of 1 where the result is near 0 (absolute accuracy)
        assert np.all(err <= np.maximum(np.spacing(np.abs(ref)), EPS / 2)), name


def test_exp_log_within_one_ulp_over_the_whole_range():
    x = np.concatenate([RNG.uniform(-745, 709.7, 100_000), RNG.uniform(-1, 1, 10_000)])
    v = evaluate(x)
    assert ulps(v["exp"], np.exp(x)).max() <= 1.0
    xp = 10.0 ** RNG.uniform(-320, 307, 100_000)  # subnormals included
    assert ulps(evaluate(xp)["log"], np.log(xp)).max() <= 1.0


def test_pow_relative_error_bound():
    x = 10.0 ** RNG.uniform(-30, 30, 100_000)
    for a in (1.4, 0.6, -0.4, 2.1 - 1.0):
        got = evaluate(x, a)["pow"]
        want = x**a
        bound = (2.0 * np.abs(a * np.log(x)) + 2.0) * EPS
        assert np.all(np.abs(got - want) <= bound * want), a


def test_tanh_absolute_error():
    x = np.concatenate([RNG.uniform(-30, 30, 100_000), RNG.uniform(-1e-3, 1e-3, 10_000)])
    assert np.abs(evaluate(x)["tanh"] - np.tanh(x)).max() <= 2 * EPS


def test_special_values():
    inf, nan = math.inf, math.nan
    v = evaluate([0.0, inf, -inf, nan, -1.0, 5e-324, 2.0**51, 800.0, -800.0])
    assert list(v["exp"][:3]) == [1.0, inf, 0.0] and np.isnan(v["exp"][3])
    assert v["exp"][7] == inf and v["exp"][8] == 0.0
    assert v["log"][0] == -inf and v["log"][1] == inf
    assert np.isnan(v["log"][2]) and np.isnan(v["log"][3]) and np.isnan(v["log"][4])
    assert v["log"][5] == np.log(5e-324)
    assert v["pow"][0] == 0.0 and v["pow"][1] == inf and v["pow"][5] == 0.0
    assert evaluate([0.0], -0.4)["pow"][0] == inf
    # sin/cos: exact at 0, NaN for inf/NaN and out of domain (|x| >= 2^50)
    assert v["sin"][0] == 0.0 and v["cos"][0] == 1.0
    assert np.all(np.isnan(v["sin"][[1, 2, 3, 6]])) and np.all(np.isnan(v["cos"][[1, 2, 3, 6]]))
    assert v["tanh"][1] == 1.0 and v["tanh"][2] == -1.0 and v["tanh"][0] == 0.0


def test_plain_python_versions_are_bit_identical():
    """The plain-Python path runs the same source with struct-based bit casts."""
    x = np.concatenate([RNG.uniform(-50, 50, 300), 10.0 ** RNG.uniform(-310, 300, 300)])
    v = evaluate(x)
    sc, ex, lg = (pure_python(f) for f in (vmath.vsincos, vmath.vexp, vmath.vlog))
    pw, th = pure_python(vmath.vpow), pure_python(vmath.vtanh)
    for i, xi in enumerate(x):
        xi = float(xi)
        assert sc(xi) == (v["sin"][i], v["cos"][i]) or np.isnan(v["sin"][i])
        assert ex(xi) == v["exp"][i] or (ex(xi) != ex(xi) and np.isnan(v["exp"][i]))
        assert lg(abs(xi)) == evaluate([abs(xi)])["log"][0]
        assert pw(abs(xi), 1.4) == v["pow"][i]
        assert th(xi) == v["tanh"][i] or np.isnan(v["tanh"][i])

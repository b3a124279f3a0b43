"""Kernel pieces (smctrack.engine.jit): compiled into the kernels without Python entry points,
refused with a TypeError from Python, callable through python_callable."""

import importlib
import pkgutil

import pytest
from numba import njit
from numba.core.caching import NullCache
from numba.core.registry import CPUDispatcher

import smctrack
from smctrack.engine.jit import PIECE_OPTIONS, Piece, piece, python_callable
from smctrack.engine.vmath import vsincos


def test_a_piece_runs_inside_a_kernel_and_refuses_a_python_call():
    @piece
    def twice(x):
        return 2.0 * x

    @njit
    def kernel(x):
        return twice(x) + 1.0

    assert kernel(3.0) == 7.0
    with pytest.raises(TypeError, match="twice is a kernel piece.*python_callable"):
        twice(3.0)
    assert python_callable(twice)(3.0) == 6.0
    assert twice.targetoptions["no_cpython_wrapper"] and twice.targetoptions["no_cfunc_wrapper"]


def test_python_callable_runs_a_package_piece():
    s, c = python_callable(vsincos)(0.5)
    assert (s, c) == pytest.approx((0.479425538604203, 0.8775825618903728), rel=1e-15)


def _package_dispatchers():
    for info in pkgutil.walk_packages(smctrack.__path__, "smctrack."):
        if info.name.endswith("__main__") or info.name == "smctrack.precompile":
            continue
        try:
            module = importlib.import_module(info.name)
        except ImportError:  # an optional extra that is not installed
            continue
        for name, value in vars(module).items():
            if isinstance(value, CPUDispatcher) and value.py_func.__module__ == info.name:
                yield info.name, name, value


def test_every_inlined_function_of_the_package_is_a_piece():
    """forceinline without the piece options would compile the unused Python wrapper again
    (a third of a fresh install's compile time); a piece without them would crash on a Python
    call.  The fast functions of engine/fastmath.py are pieces compiled in memory (a fast
    kernel caches its own copies)."""
    found = list(_package_dispatchers())
    assert len(found) > 40
    for module, name, d in found:
        inline = d.targetoptions.get("forceinline", False)
        assert inline == isinstance(d, Piece), f"{module}.{name}"
        if inline:
            for key, value in PIECE_OPTIONS.items():
                if key != "cache":  # numba keeps it out of targetoptions
                    assert d.targetoptions.get(key) == value, f"{module}.{name}: {key}"
            fast = module == "smctrack.engine.fastmath"
            assert isinstance(d._cache, NullCache) == fast, f"{module}.{name}: cache"


def test_relinked_and_fast_copies_stay_pieces():
    from smctrack.engine.fastmath import fast_overrides
    from smctrack.engine.relink import relinked
    from smctrack.simulate import _sample

    copy = relinked(_sample, {"vsincos": vsincos})
    assert isinstance(copy, Piece) and copy is not _sample
    from smctrack.engine.fastmath import _rebuilt

    fast = _rebuilt(_sample, fast_overrides("poly"), "fast_test", cache=False)
    assert isinstance(fast, Piece)
    with pytest.raises(TypeError, match="kernel piece"):
        fast(*range(10))

"""Kernel pieces (smctrack.kernel.jit): compiled into the kernels without Python entry points,
refused with a TypeError from Python, callable through python_callable."""

import importlib
import pkgutil

import pytest
from numba import njit
from numba.core.caching import NullCache
from numba.core.registry import CPUDispatcher

import smctrack
from smctrack.kernel.jit import PIECE_OPTIONS, Piece, piece, python_callable
from smctrack.kernel.vmath import vsincos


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
        if info.name.endswith("__main__") or info.name == "smctrack.studies.precompile":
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
    from smctrack.engine.simulate import _sample
    from smctrack.kernel.relink import relinked

    copy = relinked(_sample, {"vsincos": vsincos})
    assert isinstance(copy, Piece) and copy is not _sample
    from smctrack.engine.fastmath import _rebuilt

    fast = _rebuilt(_sample, fast_overrides("poly"), "fast_test", cache=False)
    assert isinstance(fast, Piece)
    with pytest.raises(TypeError, match="kernel piece"):
        fast(*range(10))


def test_runtime_arguments_compile_one_copy_for_every_constant():
    """Each constant passed to a piece has its own literal type, so numba compiles one copy per
    value; a ``runtime`` argument is typed by its type alone.  The results are the same."""

    def body(x, stage):
        return x + 0.5 * stage if stage > 0 else x

    per_value = piece(body)
    shared = piece(runtime=("stage",))(body)

    @njit
    def kernel(x):
        return per_value(x, 0) + per_value(x, 1) + per_value(x, 2), (
            shared(x, 0) + shared(x, 1) + shared(x, 2)
        )

    a, b = kernel(1.0)
    assert a == b == 4.5
    assert len(per_value.overloads) == 3
    assert len(shared.overloads) == 1
    assert shared.runtime_positions == (1,)
    with pytest.raises(TypeError, match="runtime names no argument: \\['phase'\\]"):
        piece(runtime=("phase",))(body)


def test_the_batch_kernel_compiles_one_disturbance_fill():
    """soa._fill_dist and _stage_time are called with the RK4 stage and slot as constants; they
    compile once (they were compiled four times each: 0.5 s of a fresh install's first sweep)."""
    from smctrack.engine import soa

    assert soa._fill_dist.runtime_positions == (5, 6, 7)
    assert soa._stage_time.runtime_positions == (3, 4)
    from smctrack.engine.fastmath import fast_variant

    fast = fast_variant(soa._soa_block)
    fills = [
        d
        for d in fast.py_func.__globals__.values()
        if isinstance(d, Piece) and d.py_func.__name__ == "_fill_dist"
    ]
    assert fills and all(d.runtime_positions == (5, 6, 7) for d in fills)

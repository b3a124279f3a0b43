"""The wall around numba's and llvmlite's internals (smctrack.kernel.numba_compat): every probe
passes on the installed numba; each one failing turns its feature off with one warning, and
the package still imports and computes the exact results."""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
import textwrap
import tomllib
import warnings
from pathlib import Path

import numpy as np
import pytest
from numba import njit
from numba.core import caching

import smctrack
from smctrack.kernel import jitcache, numba_compat
from smctrack.kernel.numba_compat import NumbaCompatError, NumbaCompatWarning
from smctrack.studies import precompile

PACKAGE = Path(smctrack.__file__).parent
ROOT = PACKAGE.parent.parent


@pytest.fixture
def fresh(monkeypatch):
    """The probes run again (their results and warnings restored after the test)."""
    monkeypatch.setattr(numba_compat, "_STATE", {})
    return monkeypatch


def _compat_warnings(record) -> list[str]:
    return [str(w.message) for w in record if issubclass(w.category, NumbaCompatWarning)]


# --------------------------------------------------------------------------------------------
# the installed numba


def test_every_probe_passes_on_the_installed_numba():
    assert numba_compat.features() == {f: None for f in numba_compat.FEATURES}
    assert jitcache.installed() and jitcache.KernelCacheLocator is not None
    assert caching.CacheImpl._locator_classes[0] is jitcache.KernelCacheLocator
    assert getattr(caching.IndexDataCacheFile.save, "_smctrack_locked", False)


def test_installing_again_keeps_one_locator_and_one_lock():
    before = list(caching.CacheImpl._locator_classes)
    assert jitcache.install()
    assert caching.CacheImpl._locator_classes == before
    save = caching.IndexDataCacheFile.save
    assert not getattr(save.__wrapped__, "_smctrack_locked", False)


def test_the_numba_pin_ends_below_the_next_release_after_the_tested_range():
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    (pin,) = [d for d in deps if re.match(r"numba\b", d)]
    lo = re.search(r">=\s*(\d+)\.(\d+)", pin)
    hi = re.search(r"<\s*(\d+)\.(\d+)", pin)
    assert lo and hi, pin
    (tlo, thi) = numba_compat.TESTED_NUMBA
    assert (int(lo[1]), int(lo[2])) == tlo
    assert (int(hi[1]), int(hi[2])) == (thi[0], thi[1] + 1)


def test_numba_versions_are_read_as_major_minor():
    assert numba_compat.numba_version("0.68.1") == (0, 68)
    assert numba_compat.numba_version("0.69.0rc1") == (0, 69)
    assert numba_compat.numba_version("0.70rc1") == (0, 70)
    assert numba_compat.tested("0.59.0") and numba_compat.tested("0.68.9")
    assert not numba_compat.tested("0.69.0") and not numba_compat.tested("0.58.1")


#: what no module but numba_compat.py may write: numba's and llvmlite's internals
INTERNALS = [
    r"numba\.core\.caching",
    r"from numba\.core import [^\n]*\b(caching|config)\b",
    r"numba\.misc",
    r"_CacheLocator|_locator_classes|IndexDataCacheFile|NullCache",
    r"\._cache\b|[\"']_cache[\"']|_cache_file|_load_index|magic_tuple",
    r"\btargetoptions\b|\._compiler\b",
    r"\bset\.add\(",
]


def _code_without_docstrings(path: Path) -> str:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (
            isinstance(body, list)
            and body
            and isinstance(body[0], ast.Expr)
            and isinstance(body[0].value, ast.Constant)
        ):
            node.body = body[1:] or [ast.Pass()]  # type: ignore[attr-defined]
    return ast.unparse(tree)


def test_no_module_but_the_wall_touches_numba_internals():
    files = [*PACKAGE.rglob("*.py"), *(ROOT / "benchmarks").glob("*.py")]
    found = [
        f"{p.relative_to(ROOT)}: {m.group(0)}"
        for p in files
        if p.name != "numba_compat.py"
        for pattern in INTERNALS
        for m in re.finditer(pattern, _code_without_docstrings(p))
    ]
    assert len(files) > 50 and found == []


def test_the_wall_imports_nothing_of_the_package():
    """It sits under every kernel module (jitcache.py imports it before any kernel exists)."""
    tree = ast.parse((PACKAGE / "kernel" / "numba_compat.py").read_text(encoding="utf-8"))
    local = [n for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.level]
    assert local == []


# --------------------------------------------------------------------------------------------
# each probe failing, in this process (no compiling)


def _save_of_another_shape(self, key, data, overwrite):
    pass


@pytest.mark.parametrize(
    "breakage",
    [
        lambda mp: mp.delattr(caching, "_CacheLocator"),
        lambda mp: mp.setattr(caching.CacheImpl, "_locator_classes", ()),
        lambda mp: mp.setattr(caching.IndexDataCacheFile, "save", _save_of_another_shape),
    ],
    ids=["no _CacheLocator", "locators not a list", "save of another shape"],
)
def test_a_changed_cache_internal_turns_the_kernel_cache_off_with_one_warning(fresh, breakage):
    breakage(fresh)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        locator = numba_compat.cache_locator(bool, str, str)
        assert locator is None
        assert not numba_compat.install_cache(locator, lambda path: None)
        assert not numba_compat.available("cache")
    (message,) = _compat_warnings(record)
    assert message.startswith(f"numba {__import__('numba').__version__}, llvmlite ")
    assert "smctrack's kernel cache is off (numba's own cache is used" in message


def _known_attributes_only(original):
    def to_list(self, ret_type):
        return [a for a in original(self, ret_type) if a in self._known or "(" in a]

    return to_list


def test_an_llvmlite_that_drops_unknown_attributes_turns_them_off_with_one_warning(fresh):
    from llvmlite import ir
    from llvmlite.ir import values

    fresh.setattr(
        values.FunctionAttributes,
        "_to_list",
        _known_attributes_only(values.FunctionAttributes._to_list),
    )
    from smctrack.engine import fastmath

    fn = ir.Function(ir.Module(), ir.FunctionType(ir.VoidType(), []), "f")
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        assert not numba_compat.add_function_attribute(fn, '"prefer-vector-width"="512"')
        assert not numba_compat.add_function_attribute(fn, "willreturn")
        assert fastmath.resolve_route("svml") == "poly"
    (message,) = _compat_warnings(record)
    assert "does not write the function attributes" in message
    assert "LLVM's default vector width" in message
    assert len(fn.attributes) == 0


def test_without_smctrack_s_cache_no_kernel_compiles_in_another_process(monkeypatch, paper):
    """numba's own saves are not locked: smctrack.studies.precompile must not share the compiles."""
    setup = paper.setups(["tntsm"])[0]
    assert precompile.shareable(setup)
    monkeypatch.setattr(numba_compat, "_CACHE_INSTALLED", False)
    assert not jitcache.installed() and not precompile.shareable(setup)


def test_a_setting_or_index_numba_lacks_reads_as_unknown(monkeypatch, tmp_path):
    from numba.core import config

    monkeypatch.delattr(config, "BOUNDSCHECK")
    monkeypatch.setenv("NUMBA_BOUNDSCHECK", "1")
    assert numba_compat.numba_setting("BOUNDSCHECK") == 1
    monkeypatch.setenv("NUMBA_BOUNDSCHECK", "0")
    assert numba_compat.numba_setting("BOUNDSCHECK") == 0
    monkeypatch.setitem(sys.modules, "numba.misc.appdirs", None)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert numba_compat.user_cache_dir("smctrack") == tmp_path / "smctrack"

    @njit
    def f(x):
        return x

    assert numba_compat.disk_signatures(f) is None  # no disk cache
    assert jitcache.needs_compile(f)
    f(1)
    assert not jitcache.needs_compile(f)
    monkeypatch.setattr(f, "_compiler", None)
    assert numba_compat.fold_arguments(f, (1,), {"y": 2}) == ((1,), {"y": 2})


def test_the_disk_index_is_read_through_the_wall():
    import smctrack as st
    from smctrack.engine.simulate import _closed_loop

    st.simulate(st.Setup(controller=st.CTCParams(), final_time=0.01))  # compiled or loaded
    sigs = numba_compat.disk_signatures(_closed_loop)
    assert sigs is not None and len(sigs) >= 1
    assert not jitcache.needs_compile(_closed_loop)


# --------------------------------------------------------------------------------------------
# each probe failing: the package imports and computes the exact results

#: a batch of 20 paper runs (two SoA blocks), TNTSM, the platform mass and heading varied
BATCH = """
import dataclasses
import numpy as np
import smctrack as st
from smctrack.engine.batch import batch_arrays, run_batch_arrays

base = st.builtin_scenario("paper").with_changes(final_time=0.4).setups(["tntsm"])[0]
runs = [
    dataclasses.replace(
        base,
        uncertainty=st.Uncertainty(m_c=0.8 + 0.03 * i),
        initial=(*base.initial[:2], base.initial[2] + 0.01 * i, *base.initial[3:]),
    )
    for i in range(20)
]
"""


def _exact_batch() -> np.ndarray:
    from smctrack.engine.batch import batch_arrays, run_batch_arrays

    ns: dict = {}
    exec(BATCH, ns)
    return run_batch_arrays(batch_arrays(ns["runs"]))


def test_without_recompiling_fast_runs_the_exact_kernels_with_one_warning(fresh):
    """numba without the internals the fast-math copies need (here: no NullCache):
    ``precision="fast"`` gives the exact results, bit for bit, after one warning; a law
    registered at run time is one error naming the way out."""
    import smctrack as st
    from smctrack.engine.batch import batch_arrays, run_batch_arrays
    from smctrack.engine.simulate import _closed_loop
    from smctrack.kernel import relink

    exact = _exact_batch()
    fresh.delattr(caching, "NullCache")
    ns: dict = {}
    exec(BATCH, ns)
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        fast = run_batch_arrays(batch_arrays(ns["runs"]), precision="fast")
        rows = st.simulate_batch(ns["runs"], precision="fast")
        with pytest.raises(NumbaCompatError, match=r'backend="python"'):
            relink.relinked(_closed_loop, {"N_GAINS": 2})
    assert fast.tobytes() == exact.tobytes()
    assert rows == st.simulate_batch(ns["runs"])
    (message,) = _compat_warnings(record)
    assert "NullCache" in message and 'precision="fast" runs the exact kernels' in message


def _child(prelude: str, work: str, tmp_path: Path) -> tuple[list[str], np.ndarray]:
    """Run ``prelude`` (breaks an internal), then ``import smctrack`` and ``work`` (puts an
    array into ``out``) in a fresh process with throw-away kernel caches; (the
    NumbaCompatWarnings it gave, ``out``)."""
    script = textwrap.dedent(prelude) + textwrap.dedent(
        f"""
        import warnings
        import numpy as np
        with warnings.catch_warnings(record=True) as record:
            warnings.simplefilter("always")
            import smctrack
            from smctrack.kernel.numba_compat import NumbaCompatWarning
            {textwrap.indent(textwrap.dedent(work), " " * 12).strip()}
        np.save({str(tmp_path / "out.npy")!r}, out)
        for w in record:
            if issubclass(w.category, NumbaCompatWarning):
                print("WARNING", str(w.message).replace(chr(10), " "))
        """
    )
    env = {
        **{k: v for k, v in os.environ.items() if k != "PYTHONPATH"},
        "PYTHONPATH": str(PACKAGE.parent),
        "SMCTRACK_CACHE_DIR": str(tmp_path / "smctrack-cache"),
        "NUMBA_CACHE_DIR": str(tmp_path / "numba-cache"),
    }
    proc = subprocess.run(
        [sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=900
    )
    assert proc.returncode == 0, proc.stderr
    found = [line for line in proc.stdout.splitlines() if line.startswith("WARNING")]
    return found, np.load(tmp_path / "out.npy")


@pytest.mark.recompiles
def test_a_numba_without_the_cache_locator_imports_and_simulates_exactly(tmp_path):
    """``import smctrack`` and a simulation work on a numba whose ``_CacheLocator`` is gone:
    one warning, numba's own cache (under $NUMBA_CACHE_DIR), the very same torques."""
    import smctrack as st

    setup = st.builtin_scenario("paper").with_changes(final_time=0.5).setups(["tntsm"])[0]
    want = st.simulate(setup).torque
    found, got = _child(
        """
        import numba.core.caching
        del numba.core.caching._CacheLocator
        """,
        """
        from smctrack.kernel import jitcache
        assert not jitcache.installed() and jitcache.KernelCacheLocator is None
        setup = smctrack.builtin_scenario("paper").with_changes(final_time=0.5).setups(
            ["tntsm"]
        )[0]
        out = smctrack.simulate(setup).torque
        """,
        tmp_path,
    )
    assert len(found) == 1 and "_CacheLocator" in found[0], found
    assert got.tobytes() == want.tobytes()
    assert list((tmp_path / "numba-cache").rglob("*.nbi"))  # numba's own cache
    assert not (tmp_path / "smctrack-cache").exists()
    assert not list(PACKAGE.rglob("*.nbi"))


@pytest.mark.recompiles
def test_an_llvmlite_without_free_attributes_runs_the_batch_kernel_bit_for_bit(tmp_path):
    """The SoA kernel compiled without its ``prefer-vector-width`` attribute (llvmlite writes
    only the attributes it lists): one warning, the same metrics to the bit."""
    want = _exact_batch()
    found, got = _child(
        """
        from llvmlite.ir import values
        _to_list = values.FunctionAttributes._to_list
        def _known_only(self, ret_type):
            return [a for a in _to_list(self, ret_type) if a in self._known or "(" in a]
        values.FunctionAttributes._to_list = _known_only
        """,
        BATCH + "out = run_batch_arrays(batch_arrays(runs))\n",
        tmp_path,
    )
    assert len(found) == 1 and "does not write the function attributes" in found[0], found
    assert got.tobytes() == want.tobytes()


def test_the_exact_batch_of_these_tests_is_a_real_one():
    out = _exact_batch()
    assert out.shape[0] == 20 and np.isfinite(out).all()
    assert len({row.tobytes() for row in out}) == 20

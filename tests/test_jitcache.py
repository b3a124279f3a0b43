"""The kernel cache follows the kernel sources: an edited law runs as edited, never stale."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import smctrack
from smctrack.kernel import jitcache

PROBE = """
import smctrack as st
from smctrack.kernel import jitcache
from smctrack.engine.simulate import _closed_loop
print(jitcache.cache_dir())
r = st.simulate(st.Setup(controller=st.CTCParams(), final_time=0.2))
print(repr(float(abs(r.torque).sum())))
print(jitcache.needs_compile(_closed_loop))
"""

CTC_LINE = "return eps2 + (kp / kd) * eps1, kd * eps2 + kp * eps1, z"


def _probe(pkg_parent: Path, env: dict) -> list[str]:
    out = subprocess.run(
        [sys.executable, "-c", PROBE],
        env={**env, "PYTHONPATH": str(pkg_parent)},
        capture_output=True,
        text=True,
        timeout=600,
        cwd=pkg_parent,
    )
    assert out.returncode == 0, out.stderr
    return out.stdout.split()


def test_editing_a_law_in_a_copy_of_the_package_recompiles(tmp_path):
    src = Path(smctrack.__file__).parent
    pkg = tmp_path / "smctrack"
    shutil.copytree(src, pkg, ignore=shutil.ignore_patterns("__pycache__"))
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    before = _probe(tmp_path, env)
    smc = pkg / "control" / "smc.py"
    text = smc.read_text()
    assert CTC_LINE in text
    # the CTC law now commands no acceleration: different torques
    smc.write_text(
        text.replace(
            CTC_LINE, CTC_LINE.replace("kd * eps2 + kp * eps1", "0.0 * (kd * eps2 + kp * eps1)")
        )
    )
    after = _probe(tmp_path, env)
    assert before[0] != after[0]  # another cache folder ...
    assert before[1] != after[1]  # ... and the edited law's torques
    assert after[2] == "False"  # the compiled overload is in memory
    assert not list(pkg.rglob("*.nbi"))  # no numba cache files inside the package


def test_kernel_sources_hold_the_laws_and_not_the_cli():
    names = {p.name for p in jitcache.kernel_sources()}
    assert {"smc.py", "simulate.py", "soa.py", "robot.py", "vmath.py", "result.py"} <= names
    assert not names & {"cli.py", "plots.py", "report.py", "jitcache.py", "__init__.py"}
    assert "numba_compat.py" in names  # (``from ..kernel import numba_compat``: a submodule)


def test_a_module_of_pieces_alone_is_a_kernel_source(tmp_path):
    """A module whose compiled functions are all ``@piece`` (kernel/jit.py) imports no numba
    itself, yet its code is compiled into the kernels: it must be hashed even when no other
    kernel module imports it."""
    pkg = tmp_path / "pkg"
    (pkg / "kernel").mkdir(parents=True)
    (pkg / "kernel" / "jit.py").write_text("from numba import njit\npiece = njit()\n")
    (pkg / "model").mkdir()
    (pkg / "model" / "law.py").write_text(
        "from ..kernel.jit import piece\n\n\n@piece\ndef f(x):\n    return x\n"
    )
    (pkg / "cli.py").write_text("X = 1\n")
    names = {p.relative_to(pkg).as_posix() for p in jitcache.kernel_sources(pkg)}
    assert names == {"kernel/jit.py", "model/law.py"}
    assert "model/disturbance.py" in {
        p.relative_to(jitcache.PACKAGE_DIR).as_posix() for p in jitcache.kernel_sources()
    }


def test_cache_root_is_overridable(monkeypatch, tmp_path):
    monkeypatch.setenv("SMCTRACK_CACHE_DIR", str(tmp_path / "c"))
    assert jitcache.cache_root() == tmp_path / "c"
    assert jitcache.cache_dir().parent == tmp_path / "c"


def test_the_package_kernels_are_cached_outside_the_source_tree():
    from smctrack.engine.simulate import _closed_loop

    path = Path(_closed_loop._cache.cache_path)
    assert path == jitcache.cache_dir()
    assert Path(smctrack.__file__).parent not in path.parents


def test_hash_follows_code_not_comments_or_docstrings(tmp_path):
    pkg = tmp_path / "smctrack"
    shutil.copytree(
        Path(smctrack.__file__).parent, pkg, ignore=shutil.ignore_patterns("__pycache__")
    )
    base = jitcache.kernel_hash(pkg)
    smc = pkg / "control" / "smc.py"
    text = smc.read_text()
    smc.write_text(
        text.replace('"""One channel of any registered law', '"""One channel (edited)')
        + "\n# a comment\n"
    )
    assert jitcache.kernel_hash(pkg) == base
    smc.write_text(text.replace(CTC_LINE, CTC_LINE.replace("kp * eps1, z", "kp * eps1 * 2, z")))
    assert jitcache.kernel_hash(pkg) != base
    (pkg / "cli.py").write_text((pkg / "cli.py").read_text() + "\nX = 1\n")  # not a kernel source
    smc.write_text(text)
    assert jitcache.kernel_hash(pkg) == base


def test_bounds_checked_kernels_have_their_own_cache_folder(monkeypatch):
    """numba's cache index does not key on NUMBA_BOUNDSCHECK: checked and unchecked code must
    not share a folder (the bounds-check CI job would otherwise run cached unchecked code)."""
    from numba.core import config

    monkeypatch.setattr(config, "BOUNDSCHECK", None)
    plain = jitcache.cache_dir()
    monkeypatch.setattr(config, "BOUNDSCHECK", 1)
    checked = jitcache.cache_dir()
    assert checked != plain and checked.parent == plain.parent
    assert checked.name == plain.name + "-boundscheck"
    monkeypatch.setattr(config, "BOUNDSCHECK", 0)
    assert jitcache.cache_dir() == plain

"""First use: the per-phase profile (``--profile``) and the "compiling (first run only)" status
that shows only while numba really compiles."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from click.testing import CliRunner

from smctrack import dump_scenario
from smctrack.cli import main
from smctrack.engine import profiling
from smctrack.engine.profiling import PHASES, Profile, phase

SWEEP = '\n[sweep]\n[sweep.vary."uncertainty.m_c"]\ndist = "uniform"\nlow = 0.8\nhigh = 1.4\n'


class _Clock:
    """A perf_counter that moves only when told to."""

    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def test_phases_are_exclusive_and_compile_is_its_own(monkeypatch):
    clock = _Clock()
    monkeypatch.setattr(profiling.time, "perf_counter", clock)
    with profiling.profiling() as prof:
        with phase("kernel"):
            clock.now += 1.0
            prof.compile_started()  # numba compiles inside the kernel phase
            prof.compile_started()  # a helper inside the kernel's compilation
            clock.now += 4.0
            prof.compile_ended("helper")
            prof.compile_ended("_soa_block[kind=0]")
            clock.now += 2.0
            with phase("writing"):
                clock.now += 0.5
        clock.now += 0.25
    assert prof.phases == {"kernel": 3.0, "compile": 4.0, "writing": 0.5}
    assert prof.compiles == {"_soa_block[kind=0]": 4.0}  # top-level compilations only
    rows = dict(prof.rows())
    assert rows["other"] == 0.25 and rows["total"] == 7.75
    assert list(rows)[: len(PHASES)] == list(PHASES)  # every named phase, 0 when absent


def test_a_compile_is_named_by_its_literal_arguments():
    """numba may compile a ``literally`` kernel again inside its first compile event: the
    entry is named by the specialisation with the literal arguments."""
    prof = Profile()
    prof.compile_started()
    prof.compile_started()
    prof.compile_ended("_soa_block[kind=2, frame=0]")
    prof.compile_ended("_soa_block")
    assert list(prof.compiles) == ["_soa_block[kind=2, frame=0]"]


def test_phase_without_a_profile_does_nothing():
    with phase("kernel"):
        pass
    assert profiling._CURRENT.get() is None


@pytest.fixture(scope="module")
def short_sweep(paper, tmp_path_factory):
    f = tmp_path_factory.mktemp("fu") / "short.toml"
    f.write_text(dump_scenario(paper.with_changes(final_time=0.5, name="short")) + SWEEP)
    return f


def _table_rows(text: str) -> dict[str, float]:
    """phase -> seconds of the profile table in ``text``."""
    rows = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.split("│")]
        if len(cells) >= 4 and cells[1] and cells[2]:
            rows[cells[1]] = float(cells[2])
    return rows


def test_sweep_profile_lists_the_phases(short_sweep, tmp_path):
    out = tmp_path / "o"
    res = CliRunner().invoke(
        main, ["sweep", str(short_sweep), "--runs", "20", "--out", str(out), "--profile"]
    )
    assert res.exit_code == 0, res.output
    rows = _table_rows(res.output)
    assert set(PHASES) | {"draw runs", "other", "total"} <= set(rows), rows
    for p in ("draw runs", "reference", "kernel", "figures", "writing"):
        assert rows[p] > 0.0, (p, rows)  # each phase was timed where it happens
    # the profile goes to stderr only: the folder holds what a sweep without --profile writes
    plain = tmp_path / "p"
    CliRunner().invoke(main, ["sweep", str(short_sweep), "--runs", "20", "--out", str(plain)])
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in plain.iterdir())


def test_compare_profile_lists_the_phases(compare_scenario_file, tmp_path):
    res = CliRunner().invoke(
        main,
        ["compare", str(compare_scenario_file), "--out", str(tmp_path / "o"), "--profile"],
    )
    assert res.exit_code == 3, res.output  # ("wild" diverges; the profile is printed all the same)
    rows = _table_rows(res.output)
    assert set(PHASES) | {"metrics", "other", "total"} <= set(rows), rows
    for p in ("reference", "kernel", "metrics", "figures", "writing"):
        assert rows[p] > 0.0, (p, rows)


def test_reproduce_and_mujoco_profiles_time_figures_and_the_engine(paper, tmp_path):
    # (the figures of reproduce and the MuJoCo loop fell into "other"; found by the review)
    f = tmp_path / "short.toml"
    f.write_text(dump_scenario(paper.with_changes(final_time=0.5, name="short")))
    out = tmp_path / "r"
    args = ["reproduce", "--scenario", str(f), "--no-sensitivity", "--out", str(out), "--profile"]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 0, res.output
    assert _table_rows(res.output)["figures"] > 0.0
    pytest.importorskip("mujoco")
    mj = tmp_path / "mj.toml"
    sc = paper.with_changes(final_time=0.05, name="mj", plant={"kind": "mujoco", "settle": 0.05})
    mj.write_text(dump_scenario(sc))
    args = ["simulate", str(mj), "--out", str(tmp_path / "m"), "--no-figures", "--profile"]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 3, res.output  # (the paper's gains diverge on the engine)
    assert _table_rows(res.output)["kernel"] > 0.0


@pytest.mark.recompiles
def test_compiling_status_on_a_cold_cache_only(paper, tmp_path):
    """A fresh kernel cache: the status shows while the closed loop compiles; the second
    process loads everything from the cache and shows nothing."""
    f = tmp_path / "short.toml"
    f.write_text(dump_scenario(paper.with_changes(final_time=0.05, name="short")))
    env = {
        **os.environ,
        "SMCTRACK_CACHE_DIR": str(tmp_path / "cache"),
        "TTY_COMPATIBLE": "1",  # rich draws its status as on a terminal
        "TTY_INTERACTIVE": "1",
    }
    cmd = [sys.executable, "-m", "smctrack.cli", "simulate", str(f), "--no-figures"]
    runs = [
        subprocess.run(
            [*cmd, "--out", str(tmp_path / f"o{i}")],
            env=env,
            capture_output=True,
            text=True,
            timeout=600,
        )
        for i in range(2)
    ]
    assert [r.returncode for r in runs] == [0, 0], runs[0].stderr
    assert "compiling (first run only)" in runs[0].stderr
    assert "compiling (first run only)" not in runs[1].stderr, runs[1].stderr
    assert "compiling kernels" not in runs[1].stderr  # nor the notice before the run


def test_every_compiled_function_has_its_own_name():
    """numba names a compiled function's symbol after its module, qualified name, argument
    types and a counter of the compiling process; functions made by one factory ``def`` each
    get their own qualified name, so code cached by different processes never shares a symbol
    (a kernel linked against the wrong closure failed: "Function type returns [6 x double] but
    resty=[8 x double]")."""
    import collections
    import importlib
    import pkgutil

    from numba.core.registry import CPUDispatcher

    import smctrack
    from smctrack.kernel.layouts import Layout

    found = []
    for m in pkgutil.walk_packages(smctrack.__path__, "smctrack."):
        if m.name.endswith(("__main__", "simulate_mujoco")) or ".envs" in m.name:
            continue  # optional extras
        for v in vars(importlib.import_module(m.name)).values():
            if isinstance(v, CPUDispatcher):
                found.append(v)
            elif isinstance(v, Layout):
                found += [v.pack, v.gather]
    names = collections.Counter(
        (d.py_func.__module__, d.py_func.__qualname__) for d in {id(d): d for d in found}.values()
    )
    assert len(names) > 50
    assert [k for k, n in names.items() if n > 1] == []


# --------------------------------------------------------------------------------------------
# compiling the kernels of a sweep in parallel processes (smctrack.studies.precompile)


def test_shares_balance_the_compile_times():
    from smctrack.studies.precompile import Job, plan_shares

    jobs = [Job("loop", "a"), Job("soa", "a"), Job("soa", "b"), Job("soa", "c")]
    # a process's first batch specialisation costs 7 s, its next 2 s, the closed loop 4 s
    assert plan_shares(jobs, 2) == [
        [Job("soa", "a"), Job("soa", "c")],
        [Job("soa", "b"), Job("loop", "a")],
    ]
    assert plan_shares(jobs, 1) == [[Job("soa", "a"), Job("soa", "b"), Job("soa", "c"), jobs[0]]]
    assert plan_shares([], 4) == []


def test_share_seconds_are_the_most_loaded_process():
    from smctrack.studies.precompile import COMPILE_SECONDS as S
    from smctrack.studies.precompile import share_seconds

    loop, first, nxt = S["closed_loop"], S["soa_first"], S["soa_next"]
    kinds = ["loop", "soa", "soa", "soa"]
    assert share_seconds(kinds, 1) == loop + first + nxt + nxt
    assert share_seconds(kinds, 2) == max(first + nxt, first + loop)
    assert share_seconds(kinds, 4) == max(first, loop)
    assert share_seconds([], 2) == 0.0


def test_the_estimate_of_a_cold_sweep_counts_its_compile_processes(paper, monkeypatch):
    from smctrack.studies import precompile

    monkeypatch.setattr(precompile, "needs_compile", lambda kernel, constants=None: True)
    S = precompile.COMPILE_SECONDS
    loop, first, nxt = S["closed_loop"], S["soa_first"], S["soa_next"]
    assert precompile.compile_estimate(paper) == loop
    every = first + 2 * nxt + loop  # 3 kinds and the loop in one process
    assert precompile.compile_estimate(paper, batch=True) == every
    # two processes: a kind in each, the third with the first, the loop in the other
    two = max(first + nxt, first + loop)
    assert precompile.compile_estimate(paper, batch=True, processes=2) == two
    assert precompile.compile_estimate(paper, batch=True, processes=4) == max(first, loop)
    assert precompile.compile_estimate(paper, batch=True, loop=False) == first + 2 * nxt
    assert precompile.compile_plan(paper, batch=True, processes=4) == (max(first, loop), 4)
    assert precompile.compile_plan(paper, batch=True, processes=4, loop=False) == (first, 3)
    assert precompile.compile_plan(paper, batch=True, processes=1) == (every, 1)


def test_a_fast_sweep_precompiles_and_estimates_the_fast_kernels(paper, monkeypatch):
    """[sweep] precision = "fast" runs the fast-math copy of the batch kernel: the parallel
    precompile and the estimate ask for it, not for the exact kernel the sweep never runs."""
    from smctrack.engine.fastmath import fast_variant
    from smctrack.engine.soa import _soa_block
    from smctrack.studies import precompile

    asked = []

    def needs(kernel, constants=None):
        asked.append(kernel)
        return True

    monkeypatch.setattr(precompile, "needs_compile", needs)
    vary = {"uncertainty.m_c": {"dist": "uniform", "low": 0.9, "high": 1.1}}
    fast = paper.with_changes(sweep={"precision": "fast", "vary": vary})
    precompile.pending_jobs(fast)
    precompile.compile_plan(fast, batch=True, processes=2)
    assert fast_variant(_soa_block) in asked and _soa_block not in asked
    asked.clear()
    precompile.pending_jobs(paper)
    assert _soa_block in asked and fast_variant(_soa_block) not in asked


@pytest.mark.parametrize(
    "cores, load, want",
    [(2, 0.3, 2), (2, 1.2, 2), (2, 1.6, 1), (2, 6.0, 1), (16, 0.5, 4), (1, 0.0, 1), (8, 6.4, 3)],
)
def test_compile_processes_default_to_the_idle_cores(cores, load, want, monkeypatch):
    """One more process per idle core (cores less the load average, rounded), at most 4: on the
    idle 2-core host two processes cut a cold sweep by a fifth, on the busy one they lost."""
    from smctrack.studies import precompile

    monkeypatch.delenv("SMCTRACK_COMPILE_PROCESSES", raising=False)
    monkeypatch.setattr(precompile, "cores_and_load", lambda: (cores, load))
    assert precompile.compile_processes() == want
    monkeypatch.setenv("SMCTRACK_COMPILE_PROCESSES", "3")
    assert precompile.compile_processes() == 3


def test_nothing_pending_once_compiled(short_sweep):
    from smctrack import load_scenario
    from smctrack.studies.precompile import compile_jobs, pending_jobs, precompile

    sc = load_scenario(short_sweep)
    compile_jobs(sc, pending_jobs(sc))
    assert pending_jobs(sc) == []
    assert precompile(sc) == 0  # no child process started


@pytest.mark.parametrize("raw", ["0", "two"])
def test_compile_processes_is_checked(raw, monkeypatch):
    from smctrack.studies.precompile import compile_processes

    monkeypatch.setenv("SMCTRACK_COMPILE_PROCESSES", raw)
    with pytest.raises(ValueError, match="SMCTRACK_COMPILE_PROCESSES: must be a whole number"):
        compile_processes()


def _cold_env(tmp_path) -> dict:
    return {
        **os.environ,
        "SMCTRACK_CACHE_DIR": str(tmp_path / "cache"),
        "SMCTRACK_COMPILE_PROCESSES": "2",
    }


@pytest.mark.recompiles
def test_parallel_compile_gives_the_serial_bits(short_sweep, tmp_path, monkeypatch):
    """A fresh cache filled by two processes (this sweep's and a child's) gives the runs.csv
    of a sweep that compiled everything in one process."""
    cold = subprocess.run(
        [sys.executable, "-m", "smctrack.cli", "sweep", str(short_sweep), "--runs", "20"]
        + ["--out", str(tmp_path / "par")],
        env=_cold_env(tmp_path),
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert cold.returncode == 0, cold.stderr
    monkeypatch.setenv("SMCTRACK_COMPILE_PROCESSES", "1")
    res = CliRunner().invoke(
        main, ["sweep", str(short_sweep), "--runs", "20", "--out", str(tmp_path / "ser")]
    )
    assert res.exit_code == 0, res.output
    for name in ("runs.csv", "summary.json"):
        par, ser = (tmp_path / d / name for d in ("par", "ser"))
        if name == "summary.json":  # (elapsed_s differs)
            import json

            a, b = (json.loads(p.read_text()) for p in (par, ser))
            a.pop("elapsed_s"), b.pop("elapsed_s")
            assert a == b
        else:
            assert par.read_bytes() == ser.read_bytes()


def _alive(pid: int) -> bool:
    try:
        state = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not os.path.exists("/proc/self/task"), reason="reads /proc (Linux)")
@pytest.mark.recompiles
def test_sigterm_ends_the_compile_processes(short_sweep, tmp_path):
    """SIGTERM while the compile processes run (sent by the command's process to itself as it
    starts its own share of the compile, once its children are started: no timer races the
    compile): exit 143, one line, and every child terminated and reaped."""
    import textwrap

    kids_file = tmp_path / "kids"
    hook = textwrap.dedent(f"""
        import os, signal, sys
        import smctrack.studies.precompile as pc
        _real = pc.compile_jobs
        def _compile(scenario, jobs):
            pid = os.getpid()
            kids = open(f"/proc/{{pid}}/task/{{pid}}/children").read().split()
            open({str(kids_file)!r}, "w").write(" ".join(kids))
            os.kill(pid, signal.SIGTERM)
            return _real(scenario, jobs)
        pc.compile_jobs = _compile
        from smctrack.__main__ import main
        sys.argv = ["smctrack", "sweep", {str(short_sweep)!r}, "--runs", "20", "--out",
                    {str(tmp_path / "o")!r}]
        main()
        """)
    proc = subprocess.run(
        [sys.executable, "-c", hook], env=_cold_env(tmp_path), capture_output=True, timeout=300
    )
    kids = [int(k) for k in kids_file.read_text().split()]
    assert kids, "no compile process started"
    assert proc.returncode == 143, proc.stderr
    assert b"Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith(b"terminated: "), proc.stderr
    assert not any(_alive(k) for k in kids)  # terminated and reaped by the sweep


def test_the_table_shows_the_literal_arguments():
    from rich.console import Console

    prof = Profile(wall=1.0)
    prof.compiles["_soa_block[kind=2, frame=0]"] = 0.5
    con = Console(width=200, record=True)
    con.print(prof.table())
    assert "_soa_block[kind=2, frame=0]" in con.export_text()  # (not read as rich markup)

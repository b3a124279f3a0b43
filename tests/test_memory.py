"""The memory budget (smctrack.engine.memory, docs/outputs.md "Memory budget"): jobs estimate
what they allocate and refuse above the budget with one line, before their folder is touched; and a
sweep of many chunks honours an interrupt without checking every chunk."""

import numpy as np
import pytest
from click.testing import CliRunner

import smctrack as st
from smctrack.cli import main
from smctrack.engine import memory
from smctrack.engine.memory import MemoryBudgetError, check_memory, memory_budget, runs_bytes
from smctrack.engine.result import SIGNAL_COLUMNS, Result


@pytest.fixture
def budget(monkeypatch):
    def set_budget(text: str):
        monkeypatch.setenv(memory.ENV_VAR, text)

    return set_budget


@pytest.mark.parametrize(
    "text,value",
    [("8e9", 8e9), ("8G", 8e9), ("512M", 512e6), ("2Gi", 2 * 2**30), ("1_000", 1000.0)],
)
def test_the_budget_from_the_environment(budget, text, value):
    budget(text)
    assert memory_budget() == (value, f"{memory.ENV_VAR}={text}")


def test_unlimited_turns_the_check_off(budget):
    budget("unlimited")
    check_memory(1e30, "x", "y")


@pytest.mark.parametrize("text", ["abc", "-1", "0", "8X", "nan"])
def test_a_bad_budget_is_one_line(budget, text):
    budget(text)
    with pytest.raises(MemoryBudgetError, match=rf"^{memory.ENV_VAR}: expected a number of bytes"):
        memory_budget()


def test_the_default_budget_is_half_the_available_memory(monkeypatch):
    monkeypatch.delenv(memory.ENV_VAR, raising=False)
    monkeypatch.setattr(memory, "available_bytes", lambda: 8e9)
    limit, source = memory_budget()
    assert limit == 4e9 and source.startswith("0.5 of the 8 GB available")
    monkeypatch.undo()
    real = memory.available_bytes()  # /proc/meminfo's MemAvailable here
    assert real is None or real > 0


def test_the_estimate_follows_the_measured_peaks():
    """The constants against the peaks measured for docs/outputs.md (within 10 %)."""
    measured = {  # samples, figures -> peak RSS [MB] of simulate paper (3 controllers)
        (100_001, False): 339,
        (300_001, False): 514,
        (1_000_001, False): 1136,
        (300_001, True): 591,
        (1_000_001, True): 1285,
    }
    for (n, figures), peak in measured.items():
        est = runs_bytes(n, 3, figures=figures) / 1e6
        assert 0.9 < est / peak < 1.1, (n, figures, est, peak)


def _one_error_line(res, start: str) -> str:
    assert res.exit_code == 2, res.output
    (line,) = res.output.splitlines()
    assert line.startswith(f"error: {start}") and "more than the memory budget of" in line, line
    return line


def test_simulate_refuses_above_the_budget_before_the_folder(budget, paper, tmp_path):
    """final_time = 1e4 (1e7 samples, under the sample cap) took 9 GB and 80 s."""
    f = tmp_path / "long.toml"
    f.write_text(st.dump_scenario(paper.with_changes(final_time=10_000.0)))
    budget("4G")
    out = tmp_path / "o"
    res = CliRunner().invoke(main, ["simulate", str(f), "--out", str(out)])
    line = _one_error_line(res, f"{f}: final_time: 3 runs of 10000001 samples need about 11 GB")
    assert line.endswith(
        "(SMCTRACK_MEMORY_BUDGET=4G); use a shorter final_time or a longer control.period, or "
        "raise SMCTRACK_MEMORY_BUDGET"
    )
    assert not out.exists()
    with pytest.raises(MemoryBudgetError, match="^final_time: 3 runs of 10000001 samples"):
        st.run_scenario(paper.with_changes(final_time=10_000.0))


def test_compare_and_reproduce_refuse_above_the_budget(budget, paper, tmp_path):
    budget("100M")  # below the interpreter's own share: every job is refused
    out = tmp_path / "o"
    res = CliRunner().invoke(main, ["compare", "realistic", "--out", str(out)])
    _one_error_line(res, "realistic: final_time: 7 runs of 30001 samples need about")
    res = CliRunner().invoke(main, ["reproduce", "--out", str(out), "--no-sensitivity"])
    _one_error_line(res, "paper: final_time: 3 runs of 30001 samples need about")
    assert not out.exists()


def test_animate_checks_the_npz_headers_before_reading_the_data(budget, tmp_path, monkeypatch):
    """A 15 MB npz of 1e7 samples took 4 GB: the sizes come from the .npy headers."""
    n = 1000
    t = np.linspace(0.0, 1.0, n)
    npz = Result(
        t=t,
        data=np.zeros((n, len(SIGNAL_COLUMNS))),
        ref=np.zeros((n, 9)),
        controller="ntsm",
        label="ntsm",
    ).save(tmp_path / "r.npz")
    budget("100M")
    import smctrack.engine.result as result

    monkeypatch.setattr(result, "_read", lambda *a: pytest.fail("read before the check"))
    res = CliRunner().invoke(
        main, ["animate", str(npz), "--out", str(tmp_path / "a.png"), "--still", "0"]
    )
    line = _one_error_line(res, f"{npz}: a saved result of 1000 samples needs about 250 MB")
    assert line.endswith("raise SMCTRACK_MEMORY_BUDGET to load it")
    with pytest.raises(MemoryBudgetError):
        Result.load(npz)


def test_sweep_refuses_before_any_notice(budget, tmp_path):
    """--runs 1e7 builds 1e7 x controllers result columns."""
    budget("2G")
    out = tmp_path / "o"
    res = CliRunner().invoke(main, ["sweep", "paper", "--runs", "10000000", "--out", str(out)])
    line = _one_error_line(
        res, "--runs: 10000000 runs x 3 controllers (--chunk-size 256) need about 5.98 GB"
    )
    assert line.endswith(
        "use fewer --runs (or a smaller --chunk-size), or raise SMCTRACK_MEMORY_BUDGET"
    )
    assert not out.exists()


def test_a_vector_env_beyond_the_budget_is_refused_before_allocating(budget):
    pytest.importorskip("gymnasium")
    from smctrack.envs import PathTrackingVectorEnv

    budget("1G")
    sc = st.builtin_scenario("paper").with_changes(final_time=0.01)
    with pytest.raises(MemoryBudgetError, match=r"^num_envs: 1000000 robots need about 4.25 GB"):
        PathTrackingVectorEnv(num_envs=1_000_000, scenario=sc)


def test_an_interrupt_of_a_sweep_of_many_chunks_checks_only_the_files_on_disk(
    paper, tmp_path, monkeypatch
):
    """sweep --runs 1e7 took seconds to honour Ctrl-C: the interrupt counted the kept chunks by
    checking each of its 39,063 chunks for a file."""
    from smctrack.studies import sweep

    sc = st.builtin_scenario("paper").with_changes(final_time=0.01)
    plan = sweep.SweepPlan.from_scenario(sc, runs=5000, chunk_size=1)
    calls = []
    real = sweep._chunk_problem
    monkeypatch.setattr(sweep, "_chunk_problem", lambda *a: calls.append(a[2]) or real(*a))

    def interrupted(plan, indices):
        raise KeyboardInterrupt

    monkeypatch.setattr(sweep, "compute_chunk", interrupted)
    with pytest.raises(sweep.SweepInterrupted) as err:
        sweep.run_sweep(plan, tmp_path / "o")
    assert err.value.done_chunks == 0 and err.value.total_chunks == 5000
    assert calls == []


def test_a_single_run_checks_its_samples(budget):
    budget("300M")
    with pytest.raises(MemoryBudgetError, match=r"^final_time: a run of 1000001 samples needs"):
        st.simulate(st.Setup(final_time=1000.0))
    assert st.simulate(st.Setup(final_time=0.01)).n == 11

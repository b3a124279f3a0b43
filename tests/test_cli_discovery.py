"""A newcomer's view of the command line: help, examples, built-in scenarios, compile notice."""

import subprocess
import sys

import click
import pytest
from click.testing import CliRunner

from smctrack import builtin_scenario, dump_scenario, load_scenario
from smctrack.cli import main
from smctrack.studies.reproduce import BUILTIN_SCENARIOS, _scenario_dir


def _commands():
    return sorted(main.commands.items())


def test_every_option_of_every_command_has_help():
    missing = [
        f"{name} {p.opts[0]}"
        for name, cmd in _commands()
        for p in cmd.params
        if isinstance(p, click.Option) and not (p.help or "").strip()
    ]
    assert missing == []


@pytest.mark.parametrize("name", sorted(main.commands))
def test_every_command_has_an_example_in_its_help(name):
    res = CliRunner().invoke(main, [name, "--help"])
    assert res.exit_code == 0, res.output
    assert "Example" in res.output and f"smctrack {name}" in res.output


def test_top_level_help_lists_whole_summaries_and_examples():
    res = CliRunner().invoke(main, ["--help"])
    assert res.exit_code == 0
    commands = res.output.split("Commands:", 1)[1]
    assert "..." not in commands
    for name in main.commands:
        assert f"\n  {name} " in commands
    assert "Examples:" in res.output and "smctrack show paper > my.toml" in res.output
    # click truncates a summary at the first ". ": every one is a whole sentence
    for name, cmd in _commands():
        short = cmd.get_short_help_str(limit=200)
        assert short.endswith("."), (name, short)


def test_builtin_list_matches_the_shipped_files():
    shipped = {
        p.name.removesuffix(".toml") for p in _scenario_dir().iterdir() if p.name.endswith(".toml")
    }
    assert shipped == set(BUILTIN_SCENARIOS)


def test_scenarios_lists_every_builtin_with_its_description():
    res = CliRunner().invoke(main, ["scenarios"])
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    assert len(lines) == len(BUILTIN_SCENARIOS)
    for name, line in zip(BUILTIN_SCENARIOS, lines, strict=True):
        assert line.split()[0] == name
        assert line.split(None, 1)[1].strip() == builtin_scenario(name).description


@pytest.mark.parametrize("name", BUILTIN_SCENARIOS)
def test_show_prints_the_file_and_it_loads_to_the_same_scenario(name, tmp_path, monkeypatch):
    res = CliRunner().invoke(main, ["show", name])
    assert res.exit_code == 0, res.output
    shipped = (_scenario_dir() / f"{name}.toml").read_text(encoding="utf-8")
    changed = [
        (a, b) for a, b in zip(shipped.splitlines(), res.output.splitlines(), strict=True) if a != b
    ]
    # as shipped, but for the library's relative CSV path, now absolute (runs from anywhere)
    assert [a for a, _ in changed] == (['file = "library_path.csv"'] if name == "library" else [])
    f = tmp_path / f"{name}.toml"  # a folder without the CSV file
    f.write_text(res.output, encoding="utf-8")
    assert dump_scenario(load_scenario(f)) == dump_scenario(builtin_scenario(name))


def test_show_unknown_name_is_one_error_line():
    res = CliRunner().invoke(main, ["show", "nope"])
    assert res.exit_code == 2
    assert res.output.strip().splitlines() == [
        "error: scenario: no built-in scenario 'nope' "
        "(known: paper, realistic, robot-realistic, library, mujoco)"
    ]


@pytest.mark.parametrize("name", ["paper", "realistic"])
def test_paper_and_realistic_sweep_out_of_the_box_without_changing_their_runs(name):
    sc = builtin_scenario(name)
    assert sc.sweep is not None and len(sc.sweep.vary) >= 4
    # the [sweep] table does not enter the runs that simulate / reproduce / compare make
    assert sc.setups() == sc.model_copy(update={"sweep": None}).setups()


def test_sweep_paper_runs_out_of_the_box(tmp_path):
    out = tmp_path / "sw"
    res = CliRunner().invoke(
        main,
        ["sweep", "paper", "--runs", "2", "--chunk-size", "2", "--out", str(out), "--no-figures"],
    )
    assert res.exit_code == 0, res.output
    rows = (out / "runs.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 3 and "initial.phi" in rows[0]


@pytest.fixture
def short_file(paper, tmp_path):
    f = tmp_path / "short.toml"
    f.write_text(dump_scenario(paper.with_changes(final_time=0.2, name="short")))
    return f


@pytest.mark.parametrize("seconds", [12.0, 0.0])
def test_compile_notice_only_when_kernels_must_compile(seconds, short_file, tmp_path, monkeypatch):
    from smctrack.studies import precompile

    calls = []

    def plan(scenario, batch=False, processes=1, loop=True):
        calls.append((batch, processes))
        return seconds, 1

    monkeypatch.setattr(precompile, "compile_plan", plan)
    monkeypatch.setattr(precompile, "host_load", lambda: (0.5, 2))  # an idle host
    res = CliRunner().invoke(
        main, ["simulate", str(short_file), "--out", str(tmp_path / "o"), "--no-figures"]
    )
    assert res.exit_code == 0, res.output
    assert calls == [(False, 1)]
    notice = "compiling kernels (first run only, about 12 s; measured on 2 idle cores)"
    assert (notice in res.output) == (seconds > 0)


@pytest.mark.parametrize(
    ("load", "cores", "processes", "expect"),
    [
        (0.0, 2, 1, "about 12 s; measured on 2 idle cores"),
        (
            5.0,
            2,
            1,
            "about 36 s: 12 s on 2 idle cores, longer at this host's load of 5.0 on 2 cores",
        ),
        (3.0, 4, 1, "about 12 s; measured on 2 idle cores"),
        (
            3.0,
            2,
            3,
            "about 36 s in 3 processes: 12 s on 2 idle cores, longer at this host's "
            "load of 3.0 on 2 cores",
        ),
    ],
)
def test_the_compile_notice_says_what_it_is_based_on_and_scales_by_the_load(
    load, cores, processes, expect, monkeypatch
):
    """The estimate names the host it was measured on; on a loaded host it is scaled by
    (load + compiling processes) / cores, and says so."""
    from rich.console import Console

    from smctrack import cli
    from smctrack.studies import precompile

    monkeypatch.setattr(precompile, "compile_plan", lambda *a, **k: (12.0, processes))
    monkeypatch.setattr(precompile, "host_load", lambda: (load, cores))
    con = Console(record=True, width=300)
    cli._compile_notice(con, None)
    assert con.export_text().strip() == f"compiling kernels (first run only, {expect})"


def test_the_compile_notice_of_a_sweep_names_its_compile_processes(
    short_file, tmp_path, monkeypatch
):
    from smctrack.studies import precompile

    calls = []

    def plan(scenario, batch=False, processes=1, loop=True):
        calls.append((batch, processes, loop))
        return 12.0, 2

    monkeypatch.setattr(precompile, "compile_plan", plan)
    monkeypatch.setattr(precompile, "host_load", lambda: (0.0, 4))
    monkeypatch.setattr(precompile, "compile_processes", lambda: 2)
    monkeypatch.setattr(precompile, "precompile", lambda *a, **k: 0)  # (no child process here)
    f = tmp_path / "sweep.toml"
    vary = '[sweep.vary."uncertainty.m_c"]\ndist = "uniform"\nlow = 0.9\nhigh = 1.1\n'
    f.write_text(short_file.read_text() + "\n[sweep]\n" + vary)
    res = CliRunner().invoke(
        main, ["sweep", str(f), "--runs", "2", "--no-figures", "--out", str(tmp_path / "o")]
    )
    assert res.exit_code == 0, res.output
    assert calls == [(True, 2, False)]  # (--no-figures: no closed loop)
    notice = "compiling kernels (first run only, about 12 s in 2 processes; measured on 2 idle"
    assert notice in res.output


NEEDS = """
import sys
sys.path.insert(0, {d!r})
from smctrack.kernel import jitcache
import probe_mod
print(jitcache.needs_compile(probe_mod.f))
probe_mod.f(1.0)
print(jitcache.needs_compile(probe_mod.f))
"""


def test_needs_compile_reads_the_on_disk_index(tmp_path):
    """Cold: True until called; a second process finds the cached overload on disk."""
    (tmp_path / "probe_mod.py").write_text(
        "from numba import njit\n\n\n@njit(cache=True)\ndef f(x):\n    return x + 1.0\n"
    )
    script = NEEDS.format(d=str(tmp_path))
    runs = [
        subprocess.run(
            [sys.executable, "-c", script],
            capture_output=True,
            text=True,
            cwd=tmp_path,
            timeout=300,
        )
        for _ in range(2)
    ]
    assert [r.stdout.split() for r in runs] == [["True", "False"], ["False", "False"]], runs[
        0
    ].stderr


def test_compile_estimate_is_zero_once_compiled(short_file):
    from smctrack import simulate
    from smctrack.studies import precompile

    sc = load_scenario(short_file)
    simulate(sc.setups()[0])
    assert precompile.compile_estimate(sc) == 0.0


def test_a_refused_resume_prints_no_compile_notice(short_file, tmp_path, monkeypatch):
    """--resume into a folder of another sweep is refused before anything compiles: no
    "compiling kernels" line above the error."""
    from smctrack.studies import precompile

    f = tmp_path / "sweep.toml"
    vary = '[sweep.vary."uncertainty.m_c"]\ndist = "uniform"\nlow = 0.9\nhigh = 1.1\n'
    f.write_text(short_file.read_text() + "\n[sweep]\n" + vary)
    out = tmp_path / "o"
    args = ["sweep", str(f), "--runs", "2", "--no-figures", "--out", str(out)]
    assert CliRunner().invoke(main, args).exit_code == 0
    f.write_text(f.read_text().replace("high = 1.1", "high = 1.2"))
    monkeypatch.setattr(precompile, "compile_plan", lambda *a, **k: (12.0, 1))
    res = CliRunner().invoke(main, [*args, "--resume"])
    assert res.exit_code == 2, res.output
    assert "compiling kernels" not in res.output
    assert res.output.strip().splitlines()[-1].startswith("error: ")

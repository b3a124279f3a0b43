"""The CLI end to end on short scenarios."""

import json
import math
import subprocess
import sys

import pytest
from click.testing import CliRunner

from smctrack import __version__, dump_scenario
from smctrack.cli import main


@pytest.fixture
def short_scenario(paper, tmp_path):
    sc = paper.with_changes(final_time=1.0, name="short")
    f = tmp_path / "short.toml"
    f.write_text(dump_scenario(sc))
    return f


def test_version():
    res = CliRunner().invoke(main, ["--version"])
    assert res.exit_code == 0 and __version__ in res.output


def test_simulate_writes_metrics(short_scenario, tmp_path):
    out = tmp_path / "out"
    res = CliRunner().invoke(
        main, ["simulate", str(short_scenario), "--out", str(out), "--no-figures", "--signals"]
    )
    assert res.exit_code == 0, res.output
    doc = json.loads((out / "metrics.json").read_text())
    assert set(doc["controllers"]) == {"ntsm", "nftsm", "tntsm"}
    for m in doc["controllers"].values():
        assert all(math.isfinite(m[k]) for k in ("iae_u", "isv_r", "chattering"))
    assert (out / "signals_tntsm.npz").is_file()
    assert not list(out.glob(".*.tmp"))


def test_reproduce_end_to_end(reproduce_run):
    res, out = reproduce_run
    assert res.exit_code == 0, res.output
    for name in (
        "metrics.json",
        "table.md",
        "claims.json",
        "claims.md",
        "report.md",
        "report.html",
        "fig2_trajectory.png",
        "fig3_errors.png",
        "fig4_linear_velocity.png",
        "fig5_angular_velocity.png",
        "fig6_torques.png",
        "fig7_surfaces.png",
    ):
        assert (out / name).stat().st_size > 0, name
    claims = json.loads((out / "claims.json").read_text())["claims"]
    assert {c["verdict"] for c in claims} <= {"holds", "does not hold", "inconclusive"}
    ids = {c["id"] for c in claims}
    assert {
        "no_reaching_phase",
        "finite_time_convergence",
        "smaller_initial_torques",
        "lower_iae",
        "lower_isv",
        "disturbance_peaks_removed",
        "d_estimated",
    } <= ids
    assert "(0.8925)" in (out / "table.md").read_text()
    png = (out / "fig2_trajectory.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


def test_invalid_scenario_exits_2_with_one_line_per_problem(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text('name = "x"\n[robot]\nm_c = -1\nbb = 2\n[controllers.ntsm]\n')
    out = tmp_path / "o"
    res = CliRunner().invoke(main, ["simulate", str(f), "--out", str(out)])
    assert res.exit_code == 2
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 2 and all(ln.startswith("error: ") and "bad.toml" in ln for ln in lines)
    assert not out.exists()


def test_console_script_runs():
    res = subprocess.run(
        [sys.executable, "-m", "smctrack.cli", "--help"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert res.returncode == 0 and "reproduce" in res.stdout


def test_errors_of_a_scenario_changed_by_plant_name_its_source(paper, tmp_path):
    """--plant (and --precision) errors name the file and the option (they said 'odd
    (changed)'), and --plant keeps the file's other [plant] fields (it dropped them)."""
    from smctrack import builtin_scenario

    odd = paper.with_changes(final_time=0.7, name="odd", control={"period": 0.0007})
    f = tmp_path / "odd.toml"
    f.write_text(dump_scenario(odd))
    res = CliRunner().invoke(
        main, ["compare", str(f), "--plant", "mujoco", "--out", str(tmp_path / "o")]
    )
    assert res.exit_code == 2
    assert res.output == (
        f"error: {f} (with --plant mujoco): plant.timestep: must divide control.period = "
        "0.0007 s into a whole number of engine steps, got 0.0005 s (1.4 steps)\n"
    )
    assert not (tmp_path / "o").exists()
    from smctrack.cli import _with_options, _with_plant

    coarse = paper.with_changes(plant={"timestep": 0.0007})  # (no effect on the reduced plant)
    with pytest.raises(ValueError) as err:
        _with_plant(coarse, "mujoco", "coarse.toml")
    assert err.value.lines == [
        "coarse.toml (with --plant mujoco): plant.timestep: must divide control.period = "
        "0.001 s into a whole number of engine steps, got 0.0007 s (1.42857 steps)"
    ]
    sweep = odd.model_copy(update={"sweep": builtin_scenario("paper").sweep})
    with pytest.raises(ValueError) as err:
        _with_options(sweep, "odd.toml", "mujoco", "sweep", "fast")
    assert err.value.lines[0].startswith("odd.toml (with --plant mujoco --precision fast): ")


@pytest.mark.parametrize(
    "args, line",
    [
        (
            ["sweep", "paper", "--runs", "0", "--out", "o"],
            "error: Invalid value for '--runs': 0 is not in the range 1<=x<=10000000 "
            "(see 'smctrack sweep --help')",
        ),
        (
            ["sweep", "paper", "--rns", "3"],
            "error: No such option '--rns'. (Did you mean one of: '--resume', '--runs', '--set'?) "
            "(see 'smctrack sweep --help')",
        ),
        (["sweep"], "error: Missing argument 'SCENARIO' (see 'smctrack sweep --help')"),
        (["nosuch"], "error: No such command 'nosuch' (see 'smctrack --help')"),
        (["--bogus"], "error: No such option '--bogus' (see 'smctrack --help')"),
        (
            ["tune", "paper", "--all", "--trials", "3", "--out", "o", "--sampler", "x"],
            "error: Invalid value for '--sampler': 'x' is not one of 'tpe', 'cmaes', 'random' "
            "(see 'smctrack tune --help')",
        ),
    ],
)
def test_a_bad_option_is_one_error_line_with_status_2(args, line, tmp_path, monkeypatch):
    """click's four-line usage block became one 'error:' line, as every other error."""
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(main, args, prog_name="smctrack")
    assert res.exit_code == 2, res.output
    assert res.output.splitlines() == [line]
    assert not (tmp_path / "o").exists()


def test_help_still_shows_the_usage():
    for args in (["--help"], ["sweep", "--help"], ["sweep", "-h"]):
        res = CliRunner().invoke(main, args, prog_name="smctrack")
        assert res.exit_code == 0 and res.output.startswith("Usage: smctrack"), res.output

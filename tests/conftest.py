import signal
from pathlib import Path

import pytest

from smctrack import RobotParams, builtin_scenario, dump_scenario


def pytest_configure(config):
    """Python's Ctrl-C handler for the whole run: a run started in the background (``make test
    &`` in a script, a CI runner without a terminal) inherits SIGINT ignored, which the command
    keeps (as it should), so the tests of its Ctrl-C handling would see no signal at all; the
    subprocesses of the tests then start with the default action, as from a terminal."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(scope="session")
def paper():
    """The built-in paper scenario without its [sweep] table (tests append their own)."""
    return builtin_scenario("paper").model_copy(update={"sweep": None})


@pytest.fixture
def robot():
    return RobotParams()


@pytest.fixture(scope="session")
def compare_scenario_file(paper, tmp_path_factory):
    """1 s of the paper's task: ntsm, tntsm and a controller that diverges ("wild", eta = 5000
    at h = 1 ms) on the sinusoid, a line and a circle."""
    from smctrack import Scenario

    d = tmp_path_factory.mktemp("cmp")
    sc = Scenario.model_validate(
        {
            **paper.model_dump(),
            "final_time": 1.0,
            "name": "short-compare",
            "controllers": {
                "ntsm": paper.controllers["ntsm"].model_dump(),
                "tntsm": paper.controllers["tntsm"].model_dump(),
                "wild": {**paper.controllers["ntsm"].model_dump(), "eta": 5000.0},
            },
            "trajectories": {
                "line": {"kind": "line", "heading": 0.7, "speed": 0.25},
                "circle": {"kind": "circle", "radius": 1.5, "direction": "cw"},
            },
        }
    )
    f = d / "compare.toml"
    f.write_text(dump_scenario(sc))
    return f


@pytest.fixture(scope="session")
def compare_run(compare_scenario_file, tmp_path_factory):
    """(CliRunner result, output folder) of `smctrack compare` on compare_scenario_file."""
    from click.testing import CliRunner

    from smctrack.cli import main

    out = tmp_path_factory.mktemp("cmp_out") / "out"
    res = CliRunner().invoke(main, ["compare", str(compare_scenario_file), "--out", str(out)])
    return res, out


@pytest.fixture(scope="session")
def reproduce_run(paper, tmp_path_factory):
    """(CliRunner result, output folder) of `smctrack reproduce` on 1 s of the paper's task."""
    from click.testing import CliRunner

    from smctrack.cli import main

    d = tmp_path_factory.mktemp("rep")
    f = d / "short.toml"
    f.write_text(dump_scenario(paper.with_changes(final_time=1.0, name="short")))
    out = d / "rep"
    res = CliRunner().invoke(
        main, ["reproduce", "--scenario", str(f), "--out", str(out), "--no-sensitivity"]
    )
    return res, out


@pytest.fixture
def short(paper, tmp_path):
    """0.3 s of the paper's task as a scenario file (test files that need another define their
    own ``short``)."""
    f = tmp_path / "short.toml"
    f.write_text(dump_scenario(paper.with_changes(final_time=0.3, name="short")))
    return f


@pytest.fixture
def sweep_file(paper, tmp_path):
    """0.3 s, one pulse, NTSM alone, with test_sweep's [sweep] table, as a scenario file."""
    from test_sweep import SWEEP

    sc = paper.with_changes(
        final_time=0.3,
        disturbance={"pulses": [{"start": 0.1, "width": 0.1, "channel": "u", "amplitude": 10.0}]},
        controllers={"ntsm": paper.controllers["ntsm"].model_dump()},
    )
    f = tmp_path / "sweep.toml"
    f.write_text(dump_scenario(sc) + SWEEP)
    return f


@pytest.fixture
def captured(monkeypatch):
    """The matplotlib figures the plotting functions save, by file name (kept open)."""
    from smctrack.output import plots

    figs = {}

    def keep(fig, path, fmt=None):
        figs[Path(path).name] = fig
        return Path(path)

    monkeypatch.setattr(plots, "_save", keep)
    yield figs
    plots._plt().close("all")

"""Changing a scenario from the command line (``--set PATH=VALUE``, ``--controller LABEL``), the
Python API's words (labels, titles, limits) and the study results' short reprs and plots."""

import json

import pytest
from click.testing import CliRunner

import smctrack as st
from smctrack.cli import main


@pytest.fixture(scope="module")
def paper():
    return st.builtin_scenario("paper")


def _run(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def _errors(res):
    return [ln for ln in res.output.splitlines() if ln.startswith("error: ")]


# -- Scenario.with_settings / with_controllers ----------------------------------------------


def test_settings_change_the_fields_they_name_and_nothing_else(paper):
    sc = paper.with_settings(
        [
            "final_time=5",
            "control.period=2e-3",
            "controllers.*.boundary_layer=0.05",
            "controllers.ntsm.switching=sat",  # a bare word is a string
            'reference.kind="circle"',  # a new kind replaces the table (its defaults)
            "reference.radius=2",
        ]
    )
    assert sc.final_time == 5.0 and sc.control.period == 2e-3
    assert {lab: law.boundary_layer for lab, law in sc.controllers.items()} == dict.fromkeys(
        paper.controllers, 0.05
    )
    assert sc.controllers["ntsm"].switching == "sat"
    assert sc.controllers["tntsm"].switching == paper.controllers["tntsm"].switching
    assert sc.reference.kind == "circle" and sc.reference.radius == 2.0
    assert sc.robot == paper.robot and sc.disturbance == paper.disturbance
    # the same as the file edited by hand
    same = paper.with_changes(final_time=5.0, control={"period": 2e-3})
    assert paper.with_settings(["final_time=5", "control.period=0.002"]) == same


@pytest.mark.parametrize(
    "setting,line",
    [
        ("final_time", "--set final_time: must be PATH=VALUE with PATH a dotted field path"),
        ("final_time=-1", "paper (with --set final_time=-1): final_time: must be a finite number"),
        ("frob=1", "paper (with --set frob=1): frob: unknown key"),
        ("final_time.x=1", "--set final_time.x=1: final_time is a value, not a table"),
        (
            "controllers.tnstm.eta=1",
            "--set controllers.tnstm.eta=1: no controller 'tnstm' in the "
            "scenario (known: ntsm, nftsm, tntsm); did you mean 'tntsm'?",
        ),
        ('controllers.ntsm.eta="x', "--set controllers.ntsm.eta=\"x: '\"x' is not a TOML value"),
        (
            "controllers.ntsm.eta=nan",
            "paper (with --set controllers.ntsm.eta=nan): controllers."
            "ntsm.eta: must be a finite number",
        ),
    ],
)
def test_a_bad_setting_is_one_line_naming_it(paper, setting, line):
    with pytest.raises(st.ScenarioError) as info:
        paper.with_settings([setting], "paper")
    assert len(info.value.lines) == 1 and info.value.lines[0].startswith(line), info.value.lines


def test_controllers_by_label_case_or_title(paper):
    assert paper.controller_label("tntsm") == "tntsm"
    assert paper.controller_label("TNTSM") == "tntsm"
    assert paper.controller_label("T-NTSM") == "tntsm"
    with pytest.raises(
        ValueError,
        match=r"^controller: no controller 'tnstm' in the scenario "
        r"\(known: ntsm, nftsm, tntsm\); did you mean 'tntsm'\?$",
    ):
        paper.controller_label("tnstm")
    sub = paper.with_controllers(["T-NTSM", "ntsm"])
    assert list(sub.controllers) == ["tntsm", "ntsm"]
    with pytest.raises(KeyError, match="did you mean 'tntsm'"):
        paper.controllers["tnstm"]  # noqa: B018
    with pytest.raises(KeyError, match="'T-NTSM' is the title of 'tntsm'"):
        paper.controllers["T-NTSM"]  # noqa: B018


def test_a_subset_keeps_the_compare_and_tune_entries_of_its_controllers():
    sc = st.builtin_scenario("realistic")
    labels = list(sc.controllers)[:2]
    sub = sc.with_controllers(labels)
    assert list(sub.controllers) == labels
    if sub.compare is not None and sub.compare.controllers is not None:
        assert set(sub.compare.controllers) <= set(labels)
    if sub.tune is not None:
        assert set(sub.tune.gains) <= set(labels)


# -- the command line ----------------------------------------------------------------------


def test_simulate_with_set_and_controller_runs_the_changed_subset(tmp_path):
    out = tmp_path / "o"
    res = _run(
        "simulate",
        "paper",
        "--out",
        out,
        "--no-figures",
        "--set",
        "final_time=0.2",
        "--controller",
        "T-NTSM",
    )
    assert res.exit_code == 0, res.output
    doc = json.loads((out / "metrics.json").read_text())
    assert list(doc["controllers"]) == ["tntsm"]
    assert doc["final_time"] == 0.2 and doc["controllers"]["tntsm"]["status"] == "ok"


@pytest.mark.parametrize(
    "args,line",
    [
        (["--set", "final_time=0"], "error: paper (with --set final_time=0): final_time: must be"),
        (["--set", "nope"], "error: --set nope: must be PATH=VALUE"),
        (["--controller", "tnstm"], "error: --controller: no controller 'tnstm' in the scenario"),
    ],
)
def test_a_bad_override_is_one_line_and_writes_nothing(tmp_path, args, line):
    out = tmp_path / "o"
    res = _run("simulate", "paper", "--out", out, "--no-figures", *args)
    assert res.exit_code == 2, res.output
    assert len(_errors(res)) == 1 and _errors(res)[0].startswith(line), res.output
    assert not out.exists()


def test_sweep_and_compare_take_the_overrides(tmp_path):
    out = tmp_path / "s"
    res = _run(
        "sweep",
        "paper",
        "--runs",
        3,
        "--out",
        out,
        "--no-figures",
        "--set",
        "final_time=0.2",
        "--controller",
        "ntsm",
    )
    assert res.exit_code == 0, res.output
    rows = (out / "runs.csv").read_text().splitlines()
    assert len(rows) == 4 and all(",ntsm," in r for r in rows[1:])
    out = tmp_path / "c"
    res = _run(
        "compare",
        "library",
        "--out",
        out,
        "--no-figures",
        "--set",
        "final_time=0.5",
        "--controller",
        "NTSM",
        "--controller",
        "tntsm",
    )
    assert res.exit_code == 0, res.output
    ranking = (out / "ranking.csv").read_text()
    assert "nftsm" not in ranking and "ntsm" in ranking and "tntsm" in ranking


def test_tune_and_animate_take_a_title_for_a_label(tmp_path):
    from smctrack.studies.compare import single_setup
    from smctrack.studies.tune import search_space

    sc = st.builtin_scenario("paper")
    assert single_setup(sc, "T-NTSM").label == "tntsm"
    assert set(search_space(sc, "T-NTSM")) == set(search_space(sc, "tntsm"))


# -- the Python API speaks Python ----------------------------------------------------------


def test_the_api_names_its_arguments_not_cli_options(paper):
    with pytest.raises(ValueError, match="^controller: no controller 'tnstm'.*did you mean"):
        st.tune(paper, "tnstm", trials=2)
    with pytest.raises(ValueError, match=r"^runs: must be in \[1, 10000000\], got 0$"):
        st.sweep(paper, runs=0)
    with pytest.raises(ValueError, match="^runs: must be a whole number"):
        st.sweep(paper, runs=2.5)
    with pytest.raises(ValueError, match="^chunk_size: must be in"):
        st.sweep(paper, runs=4, chunk_size=0)


def test_study_results_have_short_reprs_html_and_plots(paper):
    from matplotlib.figure import Figure

    sc = st.builtin_scenario("library").with_settings(["final_time=0.5"])
    res = st.compare(sc)
    text = repr(res)
    assert text.startswith("<CompareResult: 3 controllers x 6 cases") and len(text) < 200, text
    assert "<table" in res._repr_html_() and "lower is better" in res._repr_html_()
    fig = res.plot()
    assert isinstance(fig, Figure) and len(fig.axes[0].patches) == 3
    sw = st.sweep(paper.with_settings(["final_time=0.2"]), runs=4)
    text = repr(sw)
    assert text == "<SweepResult: 4 runs x 3 controllers (ntsm, nftsm, tntsm), 0 diverged>", text
    assert "<table" in sw._repr_html_()
    fig = sw.plot("isv_r")
    assert isinstance(fig, Figure) and fig.axes[0].get_ylabel().startswith("isv_r")
    with pytest.raises(ValueError, match="^metric: must be one of"):
        sw.plot("nope")


def test_an_option_named_like_a_field_points_to_set(tmp_path):
    res = _run("simulate", "paper", "--out", tmp_path / "o", "--final-time", "5")
    assert res.exit_code == 2 and _errors(res) == [
        "error: No such option '--final-time'. (to change the scenario's final_time: --set "
        "final_time=VALUE) (see 'main simulate --help')"  # (CliRunner's program name)
    ], res.output
    res = _run("simulate", "paper", "--out", tmp_path / "o", "--frob", "5")
    assert res.exit_code == 2 and "--set" not in res.output

"""Scenario files: paper numbers, round trip, errors."""

import math

import pytest

from smctrack import ScenarioError, dump_scenario, load_scenario, loads_scenario


def test_paper_scenario_has_the_papers_numbers(paper):
    assert paper.kinematic.k1 == 0.19 and paper.kinematic.k2 == 0.19
    assert paper.initial.phi == pytest.approx(math.pi / 3)
    ref = paper.reference
    assert (ref.a, ref.x0, ref.y0, ref.amplitude) == (0.2, 0.3, 0.5, 0.25)
    assert ref.omega == pytest.approx(0.2 * math.pi)
    for c in paper.controllers.values():
        assert (c.eta, c.kappa, c.lam, c.p, c.q) == (50, 90, 15, 7, 5)
    assert paper.controllers["nftsm"].mu == 30 and paper.controllers["nftsm"].gamma == 2.1
    assert paper.controllers["tntsm"].theta == 10
    starts = [(p.start, p.width, p.channel, p.amplitude) for p in paper.disturbance.pulses]
    assert starts == [(9.0, 2.0, "u", 10.0), (16.0, 2.0, "w", 10.0)]
    for key in ("final_time", "control.period", "kinematic.dhat0", "disturbance.frame"):
        assert key in paper.assumptions


def test_round_trip_is_identity(paper, tmp_path):
    text = dump_scenario(paper)
    again = loads_scenario(text)
    assert again == paper
    f = tmp_path / "s.toml"
    f.write_text(text)
    assert load_scenario(f) == paper


def test_controller_kind_defaults_to_label():
    sc = loads_scenario('name = "x"\n[controllers.tntsm]\ntheta = 3.0\n')
    assert sc.controllers["tntsm"].kind == "tntsm" and sc.controllers["tntsm"].theta == 3.0


def test_unknown_key_suggests_closest(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text('name = "x"\n[robot]\nmass_c = 3\n[controllers.ntsm]\nkapa = 2\n')
    with pytest.raises(ScenarioError) as exc:
        load_scenario(f)
    lines = exc.value.lines
    assert any("bad.toml: robot.mass_c: unknown key; did you mean 'm_c'?" in ln for ln in lines)
    assert any("controllers.ntsm.kapa: unknown key; did you mean 'kappa'?" in ln for ln in lines)


@pytest.mark.parametrize(
    "text,needle",
    [
        ('name = "x"\n[controllers.ntsm]\np = 6\n', "odd"),
        ('name = "x"\n[robot]\nm_c = -1\n[controllers.ntsm]\n', "robot.m_c"),
        (
            'name = "x"\nfinal_time = 1.0\n[control]\nperiod = 0.3\n[controllers.ntsm]\n',
            "whole number",
        ),
        ('name = "x"\n[controllers.foo]\nkind = "bar"\n', "controllers.foo"),
        ('name = "x"\n', "controllers"),
        (
            'name = "x"\n[[disturbance.pulses]]\nstart=1\nwidth=1\nchannel="right"\namplitude=1\n'
            "[controllers.ntsm]\n",
            "frame",
        ),
        ("name = \n", "not valid TOML"),
    ],
)
def test_invalid_scenarios_give_one_line_errors(text, needle):
    with pytest.raises(ScenarioError) as exc:
        loads_scenario(text, "f.toml")
    assert any(needle in ln for ln in exc.value.lines), exc.value.lines
    assert all(ln.startswith("f.toml: ") and "\n" not in ln for ln in exc.value.lines)


def test_missing_file():
    with pytest.raises(ScenarioError, match="no such file"):
        load_scenario("/nonexistent/x.toml")


# ------------------------------------------------------------------------------------------------
# trajectories in scenario files


def test_every_trajectory_kind_is_selectable_by_name(tmp_path):
    from _helpers import example_trajectories

    from smctrack import TRAJECTORIES

    for kind, curve in example_trajectories(tmp_path).items():
        body = dump_scenario(
            loads_scenario('name = "x"\nfinal_time = 10.0\n[controllers.ntsm]\n').with_changes(
                reference=curve.model_dump()
            )
        )
        sc = loads_scenario(body)
        assert isinstance(sc.reference, TRAJECTORIES[kind]) and sc.reference == curve


def test_trajectory_tables_kind_defaults_and_csv_path_is_relative_to_the_file(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "p.csv").write_text("t,x,y\n0,0,0\n5,1,0.2\n10,2,0\n")
    f = tmp_path / "sub" / "s.toml"
    f.write_text(
        'name = "x"\nfinal_time = 10.0\n[reference]\na = 0.3\n[controllers.ntsm]\n'
        "[trajectories.circle]\nradius = 2.0\n"
        '[trajectories.logged]\nkind = "csv"\nfile = "p.csv"\n'
        '[compare]\ntrajectories = ["logged", "reference"]\n'
    )
    sc = load_scenario(f)
    assert sc.reference.kind == "sinusoid" and sc.reference.a == 0.3
    assert sc.trajectories["circle"].kind == "circle" and sc.trajectories["circle"].radius == 2
    assert sc.trajectories["logged"].file == str(tmp_path / "sub" / "p.csv")
    assert sc.compare.trajectories == ("logged", "reference")
    again = loads_scenario(dump_scenario(sc))  # read back from anywhere: the path is absolute
    assert again == sc


def test_paper_dump_has_no_empty_tables(paper):
    text = dump_scenario(paper)
    assert "[trajectories]" not in text and "[compare]" not in text


@pytest.mark.parametrize(
    "extra,needle",
    [
        ('[reference]\nkind = "circle"\nradius = -1\n', "f.toml: reference.radius: "),
        ('[reference]\nkind = "spiral"\n', "f.toml: reference.kind: must be one of 'sinusoid'"),
        (
            "[trajectories.circle]\nradus = 2\n",
            "trajectories.circle.radus: unknown key; did you mean 'radius'?",
        ),
        (
            '[trajectories.w]\nkind = "waypoints"\npoints = [[0, 0, 0], [0, 1, 1]]\n',
            "trajectories.w.points: times must increase strictly",
        ),
        (
            '[trajectories.w]\nkind = "waypoints"\npoints = [[0, 0, 0], [10, 1, 1]]\n',
            "trajectories.w: the path is defined for 0 <= t <= 10 s; the run needs 0 <= t <= 30 s",
        ),
        (
            '[trajectories.c]\nkind = "csv"\nfile = "/nonexistent/p.csv"\n',
            "trajectories.c.file: /nonexistent/p.csv: no such file",
        ),
        ('[trajectories.reference]\nkind = "line"\n', "trajectories.reference: the name"),
        ('[compare]\ntrajectories = ["nope"]\n', "compare.trajectories: unknown trajectory 'nope'"),
        ('[compare]\ncontrollers = ["ntsm", "ntsm"]\n', "compare.controllers: "),
        ('[compare]\ncontrollers = ["smc"]\n', "compare.controllers: unknown controller 'smc'"),
        ('[compare]\nrank_metrics = ["iae"]\n', "compare.rank_metrics: unknown metric 'iae'"),
        ('[compare]\ninitial = "here"\n', "compare.initial: "),
        ("[compare]\ntie_tolerance = 2\n", "compare.tie_tolerance: "),
        (
            '[compare]\ntrajectory = ["reference"]\n',
            "compare.trajectory: unknown key; did you mean 'trajectories'?",
        ),
    ],
)
def test_trajectory_and_compare_errors_name_the_field(extra, needle):
    with pytest.raises(ScenarioError) as exc:
        loads_scenario('name = "x"\n[controllers.ntsm]\n' + extra, "f.toml")
    assert len(exc.value.lines) == 1, exc.value.lines
    assert needle in exc.value.lines[0], exc.value.lines

"""Identification of the reduced model (smctrack identify), the excitation (smctrack excite) and
``[robot] include``: the regressor against the plant, known answers on smctrack's own logs,
the intervals' coverage, bad logs one line each."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

import smctrack as st
from smctrack.cli import main
from smctrack.studies.excite import ExciteSpec, csv_text, design, simulate_log
from smctrack.studies.identify import (
    Log,
    LogError,
    base_parameters,
    identify_log,
    parse_log,
    regressor,
)

NOMINAL = st.RobotParams()
TRUE = NOMINAL.perturbed(st.Uncertainty(m_c=1.2, m_w=1.2, I_c=1.2, I_w=1.2, I_m=1.2))
COLUMNS = "t [s],tau_r [N m],tau_l [N m],omega_r [rad/s],omega_l [rad/s],x [m],y [m],phi [rad]"


@pytest.fixture(scope="module")
def excitation():
    """20 s of the default excitation on the nominal robot."""
    return design(ExciteSpec(duration=20.0), NOMINAL)


def _log(columns, data, source="log.csv") -> Log:
    return parse_log(csv_text(columns, data), source)


def _write(path, text: str):
    path.write_text(text)
    return path


def test_regressor_is_the_plants_own_derivative_at_random_states():
    """Y(V, V') theta = Bbar tau with V' from plant_derivative, on random robots, states and
    torques, to 1e-12."""
    rng = np.random.default_rng(1)
    for _ in range(200):
        rb = st.RobotParams(
            b=rng.uniform(0.1, 1.0),
            d=rng.uniform(0.01, 0.5),
            r=rng.uniform(0.05, 0.3),
            m_c=rng.uniform(1, 100),
            m_w=rng.uniform(0, 5),
            I_c=rng.uniform(0.1, 30),
            I_w=rng.uniform(0, 0.1),
            I_m=rng.uniform(0, 0.05),
        )
        state = rng.uniform(-2, 2, 5)
        tau = rng.uniform(-20, 20, 2)
        deriv = st.plant_derivative(state, tau, rb)
        Y = regressor(state[3:5], deriv[3:5])
        lhs = Y @ base_parameters(rb)
        rhs = rb.B @ tau
        assert np.allclose(lhs, rhs, rtol=1e-12, atol=1e-12 * np.abs(rhs).max())


def test_a_noise_free_log_gives_the_true_parameters_within_1e_6(excitation):
    exc = excitation.model_copy(update={"spec": excitation.spec.model_copy(update={"noise": 0})})
    ident = identify_log(_log(*simulate_log(exc, TRUE)), NOMINAL)
    rel = np.abs(ident.theta - base_parameters(TRUE)) / base_parameters(TRUE)
    assert np.all(rel < 1e-6), rel
    assert abs(ident.d - TRUE.d) < 1e-6 * TRUE.d  # d from the pose
    # the robot written to robot.toml has these base parameters
    assert np.allclose(base_parameters(ident.robot), ident.theta, rtol=1e-12)


def test_noisy_logs_are_within_their_95_percent_intervals_in_9_of_10_seeds(excitation):
    """Known answer with measurement noise (0.05 rad/s on the wheel speeds): each parameter
    inside its reported 95 % interval in at least 9 of 10 seeded logs (the 50-seed count:
    benchmarks/bench_identify.py)."""
    truth = base_parameters(TRUE)
    hits = []
    for seed in range(10):
        ident = identify_log(_log(*simulate_log(excitation, TRUE, seed=seed)), NOMINAL)
        ci = ident.interval()
        hits.append((ci[:, 0] <= truth) & (truth <= ci[:, 1]))
    assert np.sum(hits, axis=0).min() >= 9, np.sum(hits, axis=0)


def test_the_expected_covariance_of_excite_is_the_one_identify_reports(excitation):
    ident = identify_log(_log(*simulate_log(excitation, NOMINAL, seed=3)), NOMINAL)
    expected = np.array([p["se"] for p in excitation.expected["parameters"].values()])
    assert np.all(np.abs(ident.se / expected - 1) < 0.25), (ident.se, expected)


def test_the_excitation_keeps_its_limits_and_starts_and_ends_at_rest():
    spec = ExciteSpec(duration=30.0, torque_limit=4.0, speed_limit=0.3, space=1.0)
    exc = design(spec, NOMINAL)
    p = exc.peaks
    assert p["torque"] <= 4.0 and p["u"] <= 0.3 and p["w"] <= 1.0 and p["distance"] <= 1.0
    assert max(p[k] / p["limits"][k] for k in ("torque", "u", "w", "distance")) > 0.99
    assert np.abs(exc.motion[[0, -1], 3:5]).max() < 1e-3
    assert exc.expected["condition"] < 1e3


def _line_log(tmp_path, noise: float):
    """A straight line at constant speed: no torque, u = 0.5 m/s."""
    t = np.arange(5001) * 1e-3
    tau = np.zeros((t.size, 2))
    states = st.rk4_plant([0, 0, 0, 0.5, 0.0], tau[:-1], t, NOMINAL)
    om = np.column_stack([states[:, 3], states[:, 3]]) / NOMINAL.r
    om = om + noise * np.random.default_rng(0).standard_normal(om.shape)
    return _write(
        tmp_path / "line.csv",
        csv_text(COLUMNS.split(","), np.column_stack([t, tau, om, states[:, :3]])),
    )


def _cli(args):
    return CliRunner().invoke(main, args, prog_name="smctrack")


def test_a_straight_line_names_every_parameter_it_cannot_identify(tmp_path):
    for noise in (0.0, 0.05):
        res = _cli(["identify", str(_line_log(tmp_path, noise)), "--out", str(tmp_path / "o")])
        assert res.exit_code == 2, res.output
        lines = res.output.splitlines()
        assert len(lines) == 3
        for line, name in zip(lines, ("mbar", "Ibar", "m_c d"), strict=True):
            assert line.startswith(f"error: {tmp_path / 'line.csv'}: not exciting enough: {name} ")
        assert not (tmp_path / "o").exists()


def test_driving_straight_ahead_names_ibar_and_mcd(tmp_path):
    t = np.arange(10001) * 1e-3
    tau = 2 * np.column_stack([np.sin(t), np.sin(t)])
    states = st.rk4_plant([0, 0, 0, 0, 0], tau[:-1], t, NOMINAL)
    om = np.column_stack([states[:, 3], states[:, 3]]) / NOMINAL.r
    om += 0.05 * np.random.default_rng(0).standard_normal(om.shape)
    with pytest.raises(LogError) as err:
        identify_log(Log("fwd.csv", t, tau, om), NOMINAL)
    assert [line.split(": ")[2].split(" is ")[0] for line in err.value.lines] == [
        "Ibar",
        "m_c d",
    ]


GOOD = "t [s],tau_r [N m],tau_l [N m],omega_r [rad/s],omega_l [rad/s]\n"


@pytest.mark.parametrize(
    "text, message",
    [
        (GOOD + "".join(f"{k * 1e-3},0,0,0,0\n" for k in range(50)), "too short: 50 samples"),
        (
            GOOD
            + "0,0,0,0,0\n0.001,nan,0,0,0\n"
            + "".join(f"{k},0,0,0,0\n" for k in range(2, 200)),
            "column 'tau_r': 1 value(s) NaN or infinite, the first in row 3",
        ),
        (
            GOOD + "".join(f"{k * 1e-3},0,0,0,0\n" for k in (0, 1, 2, 2, 3)),
            "column 't': time must increase from row to row; row 5 has t = 0.002 s after 0.002 s",
        ),
        (
            "t [s],tau_r [N m],omega_r [rad/s],omega_l [rad/s]\n0,0,0,0\n",
            "missing column tau_l (a log needs t [s], tau_r [N m], tau_l [N m]",
        ),
        (
            "t,tau_r [N m],tau_l [N m],omega_r [rad/s],omega_l [rad/s]\n0,0,0,0,0\n",
            "column 't': no unit; write it in brackets in the header: 't [s]'",
        ),
        (
            "t [ms],tau_r [N m],tau_l [N m],omega_r [rad/s],omega_l [rad/s]\n0,0,0,0,0\n",
            "column 't': unit [ms] not accepted; must be [s]",
        ),
        (
            GOOD + "0,0,0,0,0\n0.001,0,zero,0,0\n",
            "column 'tau_l': row 3: not a number: 'zero'",
        ),
        (GOOD + "0,0,0,0\n", "row 2 has 4 values, the header 5"),
        ("", "empty: no header row"),
    ],
)
def test_a_bad_log_is_one_error_line_naming_the_file_and_column(text, message, tmp_path):
    f = _write(tmp_path / "bad.csv", text)
    res = _cli(["identify", str(f), "--out", str(tmp_path / "o")])
    assert res.exit_code == 2, res.output
    assert res.output.splitlines() == [f"error: {f}: {message}"] or (
        len(res.output.splitlines()) == 1 and res.output.startswith(f"error: {f}: {message}")
    ), res.output
    assert not (tmp_path / "o").exists()


def test_a_missing_log_is_one_line(tmp_path):
    res = _cli(["identify", str(tmp_path / "nope.csv"), "--out", str(tmp_path / "o")])
    assert res.exit_code == 2
    assert res.output == f"error: {tmp_path / 'nope.csv'}: no such file\n"


def test_an_unknown_robot_is_one_line_of_the_option(tmp_path, excitation):
    f = _write(tmp_path / "log.csv", csv_text(*simulate_log(excitation, TRUE, seed=1)))
    res = _cli(["identify", str(f), "--out", str(tmp_path / "o"), "--robot", "papr"])
    assert res.exit_code == 2
    assert res.output.startswith("error: --robot: no built-in scenario 'papr'"), res.output
    assert len(res.output.splitlines()) == 1


def test_excite_simulate_identify_include_runs_end_to_end(tmp_path):
    """excite --simulate (reduced plant, the paper's 1.2 x robot) -> identify -> a scenario
    including robot.toml, which runs."""
    ex, out = tmp_path / "ex", tmp_path / "id"
    res = _cli(["excite", "paper", "--out", str(ex), "--simulate", "--duration", "20"])
    assert res.exit_code == 0, res.output
    assert {"excitation.csv", "log.csv", "excite.json", "excite.md", "excitation.png"} <= {
        p.name for p in ex.iterdir()
    }
    res = _cli(["identify", str(ex / "log.csv"), "--out", str(out), "--robot", "paper"])
    assert res.exit_code == 0, res.output
    names = {p.name for p in out.iterdir()}
    assert {"robot.toml", "identify.md", "identify.json"} <= names
    assert {"identify_holdout.png", "identify_residuals.png"} <= names
    doc = json.loads((out / "identify.json").read_text())
    truth = base_parameters(TRUE)
    for i, key in enumerate(("mbar", "Ibar", "mcd")):
        lo, hi = doc["parameters"][key]["ci95"]
        assert lo - 3 * (hi - lo) < truth[i] < hi + 3 * (hi - lo)
    # a scenario includes it, relative to its own folder; its own keys override
    (tmp_path / "robot.toml").write_text((out / "robot.toml").read_text())
    from smctrack.studies.builtins import builtin_scenario_text

    text = builtin_scenario_text("paper")
    head, rest = text.split("[robot]", 1)
    body = rest.split("\n[", 1)[1]
    f = tmp_path / "mine.toml"
    f.write_text(head + '[robot]\ninclude = "robot.toml"\nb = 0.75\n\n[' + body)
    sc = st.load_scenario(f)
    assert np.allclose(
        base_parameters(sc.robot),
        [doc["parameters"][k]["value"] for k in ("mbar", "Ibar", "mcd")],
        rtol=1e-12,
    )
    assert sc.uncertainty == st.Uncertainty(m_c=1.2, m_w=1.2, I_c=1.2, I_w=1.2, I_m=1.2)
    res = _cli(
        [
            "simulate",
            str(f),
            "--out",
            str(tmp_path / "sim"),
            "--set",
            "final_time=0.5",
            "--no-figures",
            "--controller",
            "tntsm",
        ]
    )
    assert res.exit_code == 0, res.output


@pytest.mark.parametrize(
    "included, message",
    [
        (None, "robot.include: {inc}: no such file"),
        ("[robot]\nm_c = -1.0\n", "{inc}: robot.m_c: must be"),
        ("[robot]\nm_c = 30.0\n[controllers.ntsm]\n", "{inc}: [controllers]: an included file"),
        ("[uncertainty]\nm_c = 1.0\n", "{inc}: no [robot] table"),
        ('[robot]\ninclude = "x.toml"\n', "{inc}: robot.include: an included file cannot"),
    ],
)
def test_a_bad_include_is_one_line_naming_the_included_file(included, message, tmp_path):
    inc = tmp_path / "robot.toml"
    if included is not None:
        inc.write_text(included)
    f = tmp_path / "s.toml"
    f.write_text('name = "s"\n[robot]\ninclude = "robot.toml"\n[controllers.ntsm]\n')
    with pytest.raises(st.ScenarioError) as err:
        st.load_scenario(f)
    assert len(err.value.lines) == 1
    assert message.format(inc=inc) in err.value.lines[0], err.value.lines


def test_identify_from_python_writes_the_same_folder(tmp_path, excitation):
    f = _write(tmp_path / "log.csv", csv_text(*simulate_log(excitation, TRUE, seed=1)))
    ident = st.identify(f, out=tmp_path / "o", robot=NOMINAL, figures=False)
    assert (tmp_path / "o" / "robot.toml").is_file()
    doc = json.loads((tmp_path / "o" / "identify.json").read_text())
    assert doc["parameters"]["mbar"]["value"] == pytest.approx(ident.theta[0], rel=1e-15)
    assert ident.holdout["identified"]["rms_u"] < ident.holdout["prior"]["rms_u"]


def test_identify_from_a_mujoco_log_runs_and_reports_the_gap(tmp_path):
    pytest.importorskip("mujoco")
    sc = st.builtin_scenario("mujoco")
    exc = design(ExciteSpec(duration=12.0, sample=sc.control.period), sc.robot)
    true = sc.robot.perturbed(sc.uncertainty)
    ident = identify_log(_log(*simulate_log(exc, true, sc.plant)), sc.robot)
    rel = (ident.theta - base_parameters(true)) / base_parameters(true)
    assert np.all(np.abs(rel) < 0.1), rel  # close, not exact: a model the fit does not know
    assert ident.holdout["identified"]["rms_u"] < ident.holdout["prior"]["rms_u"]


def test_identify_follows_the_output_folder_rules(tmp_path, excitation):
    """The same job again replaces its files; another log's job is refused unless
    --overwrite; files smctrack did not write stay."""
    logs = [
        _write(tmp_path / f"log{s}.csv", csv_text(*simulate_log(excitation, TRUE, seed=s)))
        for s in (1, 2)
    ]
    out = tmp_path / "o"
    args = ["--out", str(out), "--no-figures"]
    assert _cli(["identify", str(logs[0]), *args]).exit_code == 0
    assert _cli(["identify", str(logs[0]), *args]).exit_code == 0  # the same job again
    res = _cli(["identify", str(logs[1]), *args])
    assert res.exit_code == 2 and "another `smctrack identify` job" in res.output, res.output
    (out / "mine.txt").write_text("keep")
    first = (out / "identify.json").read_text()
    res = _cli(["identify", str(logs[1]), *args, "--overwrite"])
    assert res.exit_code == 0, res.output
    assert (out / "identify.json").read_text() != first
    assert (out / "mine.txt").read_text() == "keep"
    assert not (out / "INCOMPLETE").exists()


@pytest.mark.parametrize("duration", [3.0, 9.99])
def test_an_excitation_shorter_than_one_multisine_period_is_one_error_line(duration, tmp_path):
    """The lowest harmonic is 1 / period: a shorter profile cannot carry it (it was designed
    silently before, its fit mostly fade)."""
    res = _cli(["excite", "paper", "--out", str(tmp_path / "e"), "--duration", str(duration)])
    assert res.exit_code == 2
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "duration" in lines[0]
    assert "10 s" in lines[0] and not (tmp_path / "e").exists()

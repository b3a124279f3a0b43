"""The realism pack on the reduced plant's kernels (per-run, batch, plain Python path): known
answers, and with the pack off exactly the loop without it.  One law, short runs: the pack's
kernels are compiled once each (_closed_loop_rx, _batch_rx)."""

import dataclasses
import math

import numpy as np
import pytest
from _helpers import ideal_setup

import smctrack as st
from smctrack.engine.batch import batch_arrays, realism_batch, run_batch_arrays
from smctrack.engine.metrics import REALISM_METRIC_KEYS, REPORTED_KEYS
from smctrack.engine.result import SIGNAL_COLUMNS
from smctrack.engine.simulate import (
    _closed_loop,
    _closed_loop_rx,
    plain_kernel,
    realism_arrays,
)
from smctrack.kernel.layouts import BATCH_ROW, NOISE, RunArrays
from smctrack.model.actuation import NO_MOTOR
from smctrack.model.realism import ActuationParams, SensingParams

TAU_MAX = 30.0


@pytest.fixture(scope="module")
def base():
    """1 s of the paper's task with CTC, a torque limit, the disturbance at t = 0.5 s."""
    return st.Setup(
        controller=st.CTCParams(),
        final_time=1.0,
        torque_limit=TAU_MAX,
        uncertainty=st.Uncertainty(m_c=1.2, I_w=1.2),
        disturbance=st.Disturbance(
            pulses=(st.Pulse(start=0.5, width=0.2, channel="u", amplitude=10.0),)
        ),
    )


def _arrays(setup, t):
    ref = setup.reference_samples(t)
    motor = NO_MOTOR if setup.motor is None else setup.motor.as_array()
    noise = np.zeros((0, NOISE.size)) if setup.noise is None else setup.noise.sample(t.size)
    return RunArrays(
        np.r_[np.asarray(setup.initial, float), 0.0, 0.0],
        t,
        ref.kernel_rows,
        setup.true_robot.as_array(),
        setup.robot.as_array(),
        setup.kinematic.as_array(),
        setup.controller.as_array(),
        setup.disturbance.as_array(),
        motor,
        noise,
    )


def _run(kernel, setup, rx=None, final_time=None):
    """The raw kernel's rows (n, SIGNALS) of ``setup``; ``rx`` the realism arrays (or None)."""
    if final_time is not None:
        setup = dataclasses.replace(setup, final_time=final_time)
    t = setup.grid()
    out = np.zeros((t.size, len(SIGNAL_COLUMNS)))
    code = st.CONTROLLERS[setup.controller.kind].code
    args = (_arrays(setup, t),) if rx is None else (_arrays(setup, t), rx)
    status, last = kernel(*args, code, 0, int(setup.substeps), TAU_MAX, 1e4, out)
    assert status == 0 and last == t.size - 1
    return out


@pytest.mark.parametrize(
    "variant",
    [{}, {"motor": st.MotorParams(), "substeps": 4, "noise": st.NoiseParams(pose_std=(1e-3,) * 3)}],
    ids=["torque", "motor+noise"],
)
def test_pack_off_in_the_pack_kernel_is_the_loop_without_it_bit_for_bit(base, variant):
    """The chain's pieces with every field at its default reduce to today's arithmetic: the
    realism kernels (per-run, batch, plain Python) give the same bits as the kernels without
    the pack (which the pack leaves untouched)."""
    s = dataclasses.replace(base, **variant)
    t = s.grid()
    off = realism_arrays(dataclasses.replace(s, sensing=SensingParams()), t.size)
    np.testing.assert_array_equal(_run(_closed_loop_rx, s, off), _run(_closed_loop, s))
    # plain Python path, a few samples
    n = 30
    off_short = realism_arrays(s, n)
    a = _run(plain_kernel(None, _closed_loop_rx), s, off_short, final_time=(n - 1) * s.period)
    b = _run(plain_kernel(), s, final_time=(n - 1) * s.period)
    np.testing.assert_array_equal(a, b)
    # batch kernel: the realism rows all off
    runs = [dataclasses.replace(s, uncertainty=st.Uncertainty(m_c=f)) for f in (0.9, 1.3)]
    arr = batch_arrays(runs)
    plain = run_batch_arrays(arr, layout="per-run")
    arr["realism"] = realism_batch(runs, t.size)
    with_rx = run_batch_arrays(arr, layout="per-run")
    np.testing.assert_array_equal(with_rx, plain)
    assert np.all(with_rx[:, BATCH_ROW["speed_estimate_rms"] :] == 0.0)


def test_pack_off_keeps_the_files_columns(base, tmp_path):
    r = st.simulate(base)
    assert "realism" not in r.meta and not r.realism
    cols = r.to_columns()
    assert "u_hat" not in cols and "slip_l" in cols
    np.testing.assert_array_equal(r.velocity_estimate, r.velocity)
    assert set(st.compute_metrics(r)) == {*REPORTED_KEYS, "status"}
    back = st.Result.load(r.save(tmp_path / "off.npz"))
    np.testing.assert_array_equal(back.data, r.data)  # saved without the estimates, refilled


@pytest.mark.parametrize("n", [1, 3])
def test_command_delay_shifts_the_applied_torques_by_exactly_n(base, n):
    r = st.simulate(dataclasses.replace(base, actuation=ActuationParams(delay=n)))
    assert r.ok and r.realism
    cmd = np.clip(r.torque_cmd, -TAU_MAX, TAU_MAX)
    np.testing.assert_array_equal(r.torque[n:], cmd[:-n])
    np.testing.assert_array_equal(r.torque[:n], 0.0)


def test_measurement_delay_the_controller_reads_the_pose_of_k_minus_m(base):
    m = 4
    r = st.simulate(dataclasses.replace(base, sensing=SensingParams(measurement_delay=m)))
    x, y, phi = r.pose.T
    xr, yr = r.ref_pose[:, 0], r.ref_pose[:, 1]
    j = np.maximum(np.arange(r.n) - m, 0)
    e1 = np.cos(phi[j]) * (xr - x[j]) + np.sin(phi[j]) * (yr - y[j])
    np.testing.assert_allclose(r["e1"], e1, rtol=0, atol=1e-13)
    np.testing.assert_array_equal(r.pose_estimate, r.pose)  # recorded before the delay


def test_encoder_odometry_of_a_straight_run_is_the_closed_form():
    """On a line, started on it at its speed: w stays 0 (to rounding), both wheels count
    alike, and the dead-reckoned pose is the start plus r q along the heading (q the quantised
    wheel angle), within half a count of the true position."""
    cpr, phi0 = 1024, 0.5
    s = ideal_setup(
        st.CTCParams(),
        reference=st.Line(heading=phi0, speed=0.3),
        final_time=1.0,
        sensing=SensingParams(encoder_cpr=cpr, pose="odometry"),
    )
    r = st.simulate(s)
    assert np.abs(r["w"]).max() < 1e-12 and np.all(r["w_hat"][1:] == 0.0)  # equal counts
    x0, y0 = s.initial[0], s.initial[1]
    xh, yh, ph = r.pose_estimate.T
    assert np.all(ph == phi0)
    R = st.RobotParams().r
    counts = np.hypot(xh - x0, yh - y0) / R * cpr / (2 * math.pi)
    np.testing.assert_allclose(counts, np.round(counts), atol=1e-6)
    np.testing.assert_allclose(yh - y0, math.tan(phi0) * (xh - x0), atol=1e-12)
    err = np.hypot(xh - r["x"], yh - r["y"])
    assert err.max() <= R * math.pi / cpr * (1 + 1e-9)
    assert st.compute_metrics(r)["odometry_drift"] == pytest.approx(err[-1], abs=1e-15)


def test_fused_at_the_control_rate_with_full_gain_is_the_true_pose(base):
    sen = SensingParams(encoder_cpr=4096, pose="fused", external_rate=1000.0)
    r = st.simulate(dataclasses.replace(base, sensing=sen))
    np.testing.assert_array_equal(r.pose_estimate, r.pose)
    # the speed estimate is the count difference: within a count per period of the truth
    R, b = base.robot.r, base.robot.b
    step = 2 * math.pi / 4096 / base.period
    assert np.max(np.abs(r["u_hat"] - r["u"])) <= R * step * 1.01
    assert r.ok and st.compute_metrics(r)["speed_estimate_rms"] > 0
    del b


def test_fused_fixes_noise_and_the_batch_agrees_with_simulate(base):
    """A 30 Hz noisy external pose fused at g = 0.5 with odometry; friction, slew, dead zone,
    bandwidth and a fractional delay on the actuator.  The batch kernel (its metrics) equals
    compute_metrics of the single run to summation order."""
    s = dataclasses.replace(
        base,
        noise=st.NoiseParams(velocity_std=(1e-3, 1e-3), seed=3),
        sensing=SensingParams(
            encoder_cpr=2048,
            velocity_filter=0.005,
            pose="fused",
            external_rate=30.0,
            external_noise_xy=0.005,
            external_noise_phi=0.01,
            fusion_gain=0.5,
        ),
        actuation=ActuationParams(
            delay=1,
            delay_fraction=0.4,
            slew_rate=2000.0,
            dead_zone=0.05,
            coulomb=0.1,
            viscous=0.01,
            bandwidth=30.0,
        ),
    )
    r = st.simulate(s)
    assert r.ok
    m = st.compute_metrics(r)
    assert 0 < m["odometry_drift"] < 0.05 and m["speed_estimate_rms"] > 0
    rows = st.simulate_batch([s, base], layout="per-run")
    for k in (*st.METRIC_KEYS, *REALISM_METRIC_KEYS):
        assert rows[0][k] == pytest.approx(m[k], rel=1e-9, abs=1e-12), k
    assert "odometry_drift" in rows[1] and rows[1]["odometry_drift"] == 0.0
    # the same seed gives the same bits
    np.testing.assert_array_equal(st.simulate(s).data, r.data)


def test_plain_python_path_with_the_pack_equals_the_kernel(base):
    s = dataclasses.replace(
        base,
        final_time=0.05,
        sensing=SensingParams(encoder_cpr=1024, pose="odometry", measurement_delay=2),
        actuation=ActuationParams(delay=2, coulomb=0.05, slew_rate=1000.0, delay_fraction=0.5),
    )
    a, b = st.simulate(s), st.simulate(s, backend="python")
    np.testing.assert_allclose(a.data, b.data, rtol=0, atol=1e-12)


def test_setup_refuses_a_fix_rate_above_the_control_rate_and_bandwidth_with_a_motor(base):
    with pytest.raises(ValueError, match=r"^sensing.external_rate: must be > 0 and <= "):
        dataclasses.replace(base, sensing=SensingParams(pose="fused", external_rate=1500.0))
    with pytest.raises(ValueError, match=r"^actuation.bandwidth: not with a motor model"):
        dataclasses.replace(base, motor=st.MotorParams(), actuation=ActuationParams(bandwidth=10.0))


# --- the scenario tables ------------------------------------------------------------------

H = 'name = "x"\n[controllers.ntsm]\n'


@pytest.mark.parametrize(
    "table, line",
    [
        (
            "[sensing]\nmeasurement_delay = -1\n",
            "sensing.measurement_delay: must be an integer in [0, 1000], got -1",
        ),
        ("[sensing]\nencoder_cpr = 0\n", "sensing.encoder_cpr: must be an integer >= 1, got 0"),
        (
            '[sensing]\npose = "fused"\n',
            'sensing.external_rate: required with pose = "fused" (> 0 Hz)',
        ),
        (
            '[sensing]\npose = "fused"\nexternal_rate = 5000\n',
            "sensing.external_rate: must be > 0 and <= the control rate 1 / control.period = "
            "1000 Hz, got 5000",
        ),
        (
            "[sensing]\nfusion_gain = 0\n",
            "sensing.fusion_gain: must be a finite number in (0, 1], got 0",
        ),
        (
            "[actuation]\ndelay = 1.5\n",
            "actuation.delay: must be an integer in [0, 1000], got 1.5 (float)",
        ),
        (
            "[actuation]\ndelay_fraction = 1.0\n",
            "actuation.delay_fraction: must be a finite number in [0, 1), got 1.0",
        ),
        (
            "[actuation]\nslew_rate = 0\n",
            "actuation.slew_rate: must be a finite number > 0, got 0",
        ),
        (
            "[actuation]\nbandwidth = 10\n[motor]\n",
            "actuation.bandwidth: not with a [motor] table (its current loop sets the torque's "
            "bandwidth): remove one of them",
        ),
        ("[actuation]\ndleay = 1\n", "actuation.dleay: unknown key; did you mean 'delay'?"),
    ],
)
def test_bad_values_are_one_line_naming_the_field_and_range(table, line):
    with pytest.raises(st.ScenarioError) as exc:
        st.loads_scenario(H + table, "s.toml")
    assert exc.value.lines == [f"s.toml: {line}"]


def test_cli_exits_2_on_a_bad_realism_table(tmp_path):
    from click.testing import CliRunner

    from smctrack.cli import main

    f = tmp_path / "bad.toml"
    f.write_text(H + "[actuation]\ndelay = -2\n[sensing]\nencoder_cpr = 0\n")
    res = CliRunner().invoke(main, ["simulate", str(f), "--out", str(tmp_path / "o")])
    assert res.exit_code == 2
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 2 and all(ln.startswith("error: ") for ln in lines)
    assert not (tmp_path / "o").exists()


def test_scenario_tables_reach_the_setups():
    sc = st.loads_scenario(
        H + "[sensing]\nencoder_cpr = 512\n[actuation]\ndelay = 2\ncoulomb = 0.1\n"
    )
    (s,) = sc.setups()
    assert s.sensing == SensingParams(encoder_cpr=512) and s.actuation.delay == 2 and s.realism
    assert not st.loads_scenario(H).setups()[0].realism


def test_robot_realistic_runs_with_the_pack_and_states_its_sources():
    sc = st.builtin_scenario("robot-realistic")
    assert sc.sensing.encoder_cpr == 1024 and sc.actuation.delay == 1
    assert sc.sensing.external_rate == 30.0 and sc.sensing.pose == "fused"
    for key in ("sensing.encoder_cpr", "sensing.pose", "actuation.delay", "actuation.friction"):
        assert key in sc.assumptions
    # realistic with the two tables, nothing else changed
    real = st.builtin_scenario("realistic")
    assert (
        sc.model_copy(
            update={
                "sensing": None,
                "actuation": None,
                "name": "realistic",
                "description": real.description,
                "assumptions": real.assumptions,
            }
        )
        == real
    )
    r = st.simulate(sc.with_changes(final_time=0.2).setups(["ctc"])[0])
    assert r.ok and r.realism and st.compute_metrics(r)["speed_estimate_rms"] > 0

"""Motor model, measurement noise, and the kinematic-only baseline."""

import math

import numpy as np
import pytest

from smctrack import CTCParams, KinematicOnlyParams, Setup, simulate
from smctrack.engine.simulate import NO_MOTOR, _rk4_hold
from smctrack.kernel.jit import python_callable
from smctrack.kernel.layouts import ROBOT, Hold, Motor, PlantParams, Robot, State
from smctrack.model.actuation import MotorParams, NoiseParams


def test_motor_current_step_response_closed_form():
    """Robot held still (huge inertia): i(t) = v/Ra (1 - exp(-Ra t / La))."""
    m = MotorParams(Ra=0.5, La=2e-3)
    # the layout of RobotParams.as_array(): mbar, Ibar, m_c d, d, r, b and 1/mbar, 1/Ibar,
    # 1/r, 1/b (the kernel reads all ten)
    p = np.array([1e15, 1e15, 0.0, 0.3, 0.15, 0.75, 1e-15, 1e-15, 1 / 0.15, 1 / 0.75])
    assert p.shape == (ROBOT.size,)
    plant = PlantParams(Robot(*p), Motor(*m.as_array()))
    X = State(*(0.0,) * 7)
    v, h, n = 12.0, 1e-4, 200
    for k in range(n):
        X = python_callable(_rk4_hold)(
            X, Hold(0.0, 0.0, v, -v), k * h, h, 1, plant, np.zeros((0, 4)), 0, False
        )
    t = n * h
    expect = v / m.Ra * (1 - math.exp(-m.Ra * t / m.La))
    assert X[5] == pytest.approx(expect, rel=1e-9)
    assert X[6] == pytest.approx(-expect, rel=1e-9)
    # without the motor the currents stay zero
    plant = PlantParams(Robot(*p), Motor(*NO_MOTOR))
    Y = python_callable(_rk4_hold)(
        State(*(0.0,) * 7), Hold(1.0, 1.0, v, v), 0.0, h, 1, plant, np.zeros((0, 4)), 0, False
    )
    assert Y[5] == 0.0 and Y[6] == 0.0


def test_motor_in_the_loop_tracks_and_reports_currents(paper):
    base = paper.with_changes(
        final_time=10.0, disturbance={"pulses": []}, control={"substeps": 10}
    ).setups(["ntsm"])[0]
    setup = Setup(**{**base.__dict__, "controller": CTCParams(), "motor": MotorParams()})
    r = simulate(setup)
    ideal = simulate(Setup(**{**setup.__dict__, "motor": None}))
    assert r.ok
    m = setup.motor
    np.testing.assert_allclose(r.torque[:, 0], m.N * m.Kt * r["i_r"], rtol=1e-12)
    # the current loop makes the applied torque follow the command after the start-up
    late = r.t > 2.0
    assert (
        np.max(np.abs(r.torque[late] - r.torque_cmd[late]))
        < 0.05 * np.max(np.abs(r.torque_cmd[late])) + 0.05
    )
    assert np.max(np.abs(r.position_error[-1] - ideal.position_error[-1])) < 5e-3
    assert np.max(np.abs(r["v_r"])) <= m.v_max


def test_noise_is_seeded_and_has_the_requested_spread():
    nz = NoiseParams(pose_std=(0.01, 0.02, 0.003), velocity_std=(0.05, 0.1), seed=7)
    a, b = nz.sample(50000), nz.sample(50000)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, nz.sample(50000, seed=8))
    np.testing.assert_allclose(a.std(axis=0), [0.01, 0.02, 0.003, 0.05, 0.1], rtol=0.02)
    with pytest.raises(ValueError, match="finite"):
        NoiseParams(pose_std=(-1.0, 0.0, 0.0))


def test_noisy_runs_are_reproducible(paper):
    base = paper.with_changes(final_time=1.0).setups(["tntsm"])[0]
    nz = NoiseParams(pose_std=(1e-3, 1e-3, 1e-3), velocity_std=(1e-3, 1e-3), seed=3)
    a = simulate(Setup(**{**base.__dict__, "noise": nz}))
    b = simulate(Setup(**{**base.__dict__, "noise": nz}))
    clean = simulate(base)
    assert np.array_equal(a.data, b.data)
    assert not np.allclose(a.torque, clean.torque)
    # the plant state itself is exact at t0 (noise only enters the measurements)
    np.testing.assert_array_equal(a.pose[0], clean.pose[0])


def test_kinematic_only_baseline_imposes_vd(paper):
    base = paper.with_changes(final_time=30.0).setups(["ntsm"])[0]
    r = simulate(Setup(**{**base.__dict__, "controller": KinematicOnlyParams()}))
    assert r.ok
    np.testing.assert_array_equal(r.eps2[1:], 0.0)
    assert r.position_error[-1] < 0.01
    assert np.all(np.isfinite(r.torque))

"""Plant: equations, energy, nonholonomic constraint, RK4 order."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from smctrack import Uncertainty, kinetic_energy, plant_derivative, rk4_plant
from smctrack.model.robot import reduced_to_wheel, wheel_to_reduced


def test_derived_quantities_match_notes(robot):
    assert robot.m == pytest.approx(32.0)
    assert robot.I == pytest.approx(19.455)
    assert robot.mbar == pytest.approx(32.444, abs=1e-3)
    assert robot.Ibar == pytest.approx(19.705, abs=1e-3)


def test_perturbed_scales_only_inertial_fields(robot):
    true = robot.perturbed(Uncertainty(m_c=1.2, m_w=1.2, I_c=1.2, I_w=1.2, I_m=1.2))
    assert (true.b, true.d, true.r) == (robot.b, robot.d, robot.r)
    assert true.m_c == pytest.approx(36.0) and true.I_m == pytest.approx(0.003)


def test_derivative_equals_matrix_form(robot):
    rng = np.random.default_rng(1)
    for _ in range(20):
        X = rng.normal(size=5)
        tau = rng.normal(size=2) * 10
        dist = rng.normal(size=2)
        f = plant_derivative(X, tau, robot, dist)
        V = X[3:]
        Vdot = np.linalg.solve(robot.M, robot.B @ tau + dist - robot.C(V[1]) @ V)
        c, s = math.cos(X[2]), math.sin(X[2])
        J = np.array([[c, -robot.d * s], [s, robot.d * c], [0, 1]])
        np.testing.assert_allclose(f[:3], J @ V, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(f[3:], Vdot, rtol=1e-12, atol=1e-12)


def test_coriolis_is_skew(robot):
    C = robot.C(0.7)
    np.testing.assert_allclose(C + C.T, 0.0)


def test_wheel_reduced_maps_are_inverse(robot):
    tau = np.array([[3.0, -1.5], [0.2, 7.0]])
    np.testing.assert_allclose(reduced_to_wheel(wheel_to_reduced(tau, robot), robot), tau)


def test_energy_conserved_with_zero_input(robot):
    t = np.linspace(0, 10, 10001)
    X0 = np.array([0.0, 0.0, 0.3, 0.8, 1.5])
    X = rk4_plant(X0, np.zeros((t.size - 1, 2)), t, robot)
    E = kinetic_energy(X, robot)
    assert np.max(np.abs(E / E[0] - 1)) < 1e-9
    # and the test can fail: a constant torque does change the energy
    Xf = rk4_plant(X0, np.full((t.size - 1, 2), 1.0), t, robot)
    assert abs(kinetic_energy(Xf[-1], robot) / E[0] - 1) > 1e-2


def test_nonholonomic_constraint_along_closed_loop(paper):
    """The axle midpoint never moves sideways: checked by finite differences of positions."""
    from smctrack import simulate

    setup = paper.with_changes(final_time=3.0).setups(["tntsm"])[0]
    r = simulate(setup)
    d = setup.robot.d
    x0 = r["x"] - d * np.cos(r["phi"])
    y0 = r["y"] - d * np.sin(r["phi"])
    h = r.period
    vx, vy = np.gradient(x0, h), np.gradient(y0, h)
    lateral = -np.sin(r["phi"]) * vx + np.cos(r["phi"]) * vy
    forward = np.cos(r["phi"]) * vx + np.sin(r["phi"]) * vy
    sl = slice(5, -5)  # central differences only; torque jumps make one-sided ends O(h)
    assert np.max(np.abs(lateral[sl])) < 2e-3 * max(1.0, np.max(np.abs(forward[sl])))
    # the tracked point itself does move sideways (d w != 0), so the check can fail
    lat_pc = -np.sin(r["phi"]) * np.gradient(r["x"], h) + np.cos(r["phi"]) * np.gradient(r["y"], h)
    assert np.max(np.abs(lat_pc[sl])) > 1e-2


def test_rk4_fourth_order_convergence(robot):
    """Halving the step divides the error by ~16 (measured order in [3.7, 4.3])."""
    T = 2.0
    X0 = np.array([0.1, -0.2, 0.4, 0.5, 0.8])
    tau = np.array([2.0, -1.0])

    def rhs(_, X):
        return plant_derivative(X, tau, robot)

    exact = solve_ivp(rhs, (0, T), X0, method="DOP853", rtol=1e-13, atol=1e-13).y[:, -1]
    errs = []
    for n in (25, 50, 100, 200):
        t = np.linspace(0, T, n + 1)
        X = rk4_plant(X0, np.tile(tau, (n, 1)), t, robot)
        errs.append(np.max(np.abs(X[-1] - exact)))
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all((orders > 3.7) & (orders < 4.3)), orders
    # substeps are equivalent to a finer grid
    t = np.linspace(0, T, 26)
    X_sub = rk4_plant(X0, np.tile(tau, (25, 1)), t, robot, substeps=8)
    t200 = np.linspace(0, T, 201)
    X200 = rk4_plant(X0, np.tile(tau, (200, 1)), t200, robot)
    np.testing.assert_allclose(X_sub[-1], X200[-1], rtol=0, atol=1e-12)


def test_plant_derivative_rejects_bad_state(robot):
    with pytest.raises(ValueError, match="state"):
        plant_derivative([1, 2, 3], [0, 0], robot)


def test_inverse_dynamics_inverts_the_plant():
    """robot._inverse_dynamics (the controller's taubar = Mbar0 (V_d' + a) + Cbar0 V and the
    kinematic baseline's true-plant torque) gives the torque under which plant_derivative
    accelerates at the asked rate, with and without an external input."""
    from smctrack import RobotParams
    from smctrack.kernel.jit import python_callable
    from smctrack.model.robot import _inverse_dynamics

    _inverse_dynamics = python_callable(_inverse_dynamics)

    params = RobotParams().perturbed(Uncertainty(m_c=1.3, I_c=0.8, m_w=1.1))
    p = params.layout()
    rng = np.random.default_rng(3)
    for _ in range(20):
        state = rng.normal(size=5)
        du, dw, f_ext, t_ext = rng.normal(size=4) * 3.0
        for ext in ((0.0, 0.0), (f_ext, t_ext)):
            tau = _inverse_dynamics(du, dw, state[3], state[4], ext[0], ext[1], p)
            acc = plant_derivative(state, tau, params, ext)[3:]
            np.testing.assert_allclose(acc, (du, dw), rtol=1e-12, atol=1e-12)


def test_wheel_speeds_do_the_work_of_the_reduced_inputs():
    """robot._wheel_speeds (motor back-EMF and current loop) is the transpose of Bbar: the wheel
    torques do the work of the reduced inputs, tau . omega = taubar . V."""
    from smctrack import RobotParams
    from smctrack.kernel.jit import python_callable
    from smctrack.model.robot import _wheel_speeds, _wheel_to_reduced

    _wheel_speeds, _wheel_to_reduced = (
        python_callable(_wheel_speeds),
        python_callable(_wheel_to_reduced),
    )

    p = RobotParams().layout()
    u, w, tau_r, tau_l = 0.7, -1.3, 2.0, -0.5
    om_r, om_l = _wheel_speeds(u, w, p)
    force, torque = _wheel_to_reduced(tau_r, tau_l, p)
    assert tau_r * om_r + tau_l * om_l == pytest.approx(force * u + torque * w, rel=1e-14)
    assert (om_r, om_l) == pytest.approx(((u + p[5] * w) / p[4], (u - p[5] * w) / p[4]))


def test_kinetic_energy_changes_at_the_input_power(robot):
    """Work-energy theorem of the reduced model: Cbar is skew, so d/dt (1/2) V^T Mbar V equals
    the power V . (Bbar tau + taubar_d) of the inputs.  The energy is quadratic in V, so the
    central difference along V' is exact up to rounding."""
    rng = np.random.default_rng(7)
    for _ in range(10):
        X = rng.normal(size=5)
        tau, dist = rng.normal(size=2) * 5, rng.normal(size=2)
        f = plant_derivative(X, tau, robot, dist)
        h = 1e-3
        rate = (kinetic_energy(X + h * f, robot) - kinetic_energy(X - h * f, robot)) / (2 * h)
        power = X[3:] @ (robot.B @ tau + dist)
        assert rate == pytest.approx(power, rel=1e-8, abs=1e-10)
    # at rest the energy is zero, and it grows as u^2 and w^2
    assert kinetic_energy([0, 0, 0, 0.0, 0.0], robot) == 0.0
    E1 = kinetic_energy([[0, 0, 0, 1.0, 0.0], [0, 0, 0, 0.0, 1.0]], robot)
    E2 = kinetic_energy([[0, 0, 0, 2.0, 0.0], [0, 0, 0, 0.0, -2.0]], robot)
    np.testing.assert_allclose(E2, 4 * E1, rtol=1e-15)


def test_compiled_wheel_maps_are_inverse_and_match_B(robot):
    """The kernels' taubar = Bbar tau and tau = Bbar^-1 taubar (the ones the closed loop uses)
    against the matrix Bbar."""
    from smctrack.kernel.jit import python_callable
    from smctrack.model.robot import _reduced_to_wheel, _wheel_to_reduced

    _reduced_to_wheel, _wheel_to_reduced = (
        python_callable(_reduced_to_wheel),
        python_callable(_wheel_to_reduced),
    )

    p = robot.layout()
    for tau in ([3.0, -1.5], [0.2, 7.0], [-4.0, -4.0]):
        fb = _wheel_to_reduced(tau[0], tau[1], p)
        np.testing.assert_allclose(fb, robot.B @ tau, rtol=1e-14)
        np.testing.assert_allclose(_reduced_to_wheel(fb[0], fb[1], p), tau, rtol=1e-13)
        np.testing.assert_allclose(
            _reduced_to_wheel(tau[0], tau[1], p), np.linalg.solve(robot.B, tau), rtol=1e-13
        )

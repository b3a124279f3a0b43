"""Kinematic law (9), adaptive law (10) and the analytic V_d'."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from smctrack import KinematicGains, RobotParams, Sinusoid, kinematic_law
from smctrack.model.reference import reference_robot

D = RobotParams().d
CURVE = Sinusoid()


def _ref_row(t):
    """Reference sample at a single time (the reference robot integrated up to t)."""
    grid = np.linspace(0.0, t, max(3, int(t * 200) + 3))
    return reference_robot(CURVE, grid, D).data[-1]


def _errors(ref, X):
    c, s = np.cos(X[2]), np.sin(X[2])
    dx, dy = ref[0] - X[0], ref[1] - X[1]
    return c * dx + s * dy, -s * dx + c * dy, ref[2] - X[2]


def test_law_matches_equation_9():
    g = KinematicGains(k1=0.7, k2=1.3)
    ref = _ref_row(2.0)
    X = np.array([0.5, 0.6, 0.3, 0.2, -0.1])
    dhat = 0.17
    out = kinematic_law(ref, X, 0.0, 0.0, dhat, g)
    e1, e2, e3 = _errors(ref, X)
    ur, wr = ref[3], ref[4]
    assert out["e"] == pytest.approx([e1, e2, e3], abs=1e-14)
    assert out["vd"][0] == pytest.approx(ur * np.cos(e3) + 0.7 * (e1 + dhat * (1 - np.cos(e3))))
    assert out["vd"][1] == pytest.approx(wr + ur * (e2 - dhat * np.sin(e3)) + 1.3 * np.sin(e3))
    # consistent adaptive law (erratum of eq. 10)
    u = X[3]
    expect = (ur * np.cos(e3) - u) * (1 - np.cos(e3)) - ur * np.sin(e3) ** 2
    assert out["dhat_dot"] == pytest.approx(expect)


def _closed_kinematic_loop(t_end, gains, ideal=True, printed_sign=False):
    """Robot driven by V(t) = V_d (ideal velocity tracking) or by V_d + a smooth perturbation,
    with dhat integrated by its law: returns solve_ivp solution over (x, y, phi, dhat)."""
    grid = np.linspace(0.0, t_end, int(t_end * 400) + 1)
    ref_all = reference_robot(CURVE, grid, D)

    def ref_at(t):
        return np.array([np.interp(t, grid, ref_all.data[:, i]) for i in range(9)])

    def rhs(t, z):
        X = np.array([z[0], z[1], z[2], 0.0, 0.0])
        out = kinematic_law(ref_at(t), X, 0.0, 0.0, z[3], gains)
        u, w = out["vd"]
        if not ideal:
            u += 0.05 * np.sin(3 * t)
            w += 0.1 * np.cos(2 * t)
        e1, e2, e3 = out["e"]
        ur = ref_at(t)[3]
        dd = (ur * np.cos(e3) - u) * (1 - np.cos(e3)) - ur * np.sin(e3) ** 2
        if printed_sign:
            dd = (ur * np.cos(e3) - u) * (1 - np.cos(e3)) + ur * np.sin(e3) ** 2
        c, s = np.cos(z[2]), np.sin(z[2])
        return [u * c - D * w * s, u * s + D * w * c, w, gains.adaptation_gain * dd]

    z0 = [0.0, 0.0, np.pi / 3, 0.0]
    sol = solve_ivp(rhs, (0, t_end), z0, rtol=1e-10, atol=1e-12, dense_output=True, max_step=0.01)
    return sol, ref_at


def _lyapunov(sol, ref_at, ts):
    L = []
    for t in ts:
        z = sol.sol(t)
        e1, e2, e3 = _errors(ref_at(t), z)
        dt = D - z[3]
        L.append(
            0.5 * (e1 + D * (1 - np.cos(e3))) ** 2
            + 0.5 * (e2 - D * np.sin(e3)) ** 2
            + (1 - np.cos(e3))
            + 0.5 * dt**2
        )
    return np.array(L)


def test_lyapunov_11_non_increasing_under_ideal_velocity_tracking():
    g = KinematicGains()
    sol, ref_at = _closed_kinematic_loop(15.0, g)
    ts = np.linspace(0, 15, 1501)
    L = _lyapunov(sol, ref_at, ts)
    assert np.all(np.diff(L) <= 1e-9), np.max(np.diff(L))
    assert L[-1] < 0.7 * L[0]


def _l1_rate_error(printed_sign):
    """max |dL1/dt - (-k1 E1hat^2 - k2 sin^2 e3)| along the ideal loop (eq. 13)."""
    g = KinematicGains()
    sol, ref_at = _closed_kinematic_loop(8.0, g, printed_sign=printed_sign)
    ts = np.linspace(0.5, 7.5, 141)
    h = 1e-5
    worst = 0.0
    for t in ts:
        dL = (_lyapunov(sol, ref_at, [t + h])[0] - _lyapunov(sol, ref_at, [t - h])[0]) / (2 * h)
        z = sol.sol(t)
        e1, e2, e3 = _errors(ref_at(t), z)
        pred = -g.k1 * (e1 + z[3] * (1 - np.cos(e3))) ** 2 - g.k2 * np.sin(e3) ** 2
        worst = max(worst, abs(dL - pred))
    return worst


def test_equation_13_holds_with_consistent_law_and_fails_with_printed_10():
    assert _l1_rate_error(printed_sign=False) < 1e-5
    assert _l1_rate_error(printed_sign=True) > 1e-3


def test_analytic_vd_dot_matches_finite_differences():
    """V_d' along a smooth non-ideal trajectory, with dhat evolving by its law."""
    g = KinematicGains(k1=0.5, k2=0.8)
    sol, ref_at = _closed_kinematic_loop(6.0, g, ideal=False)
    h = 1e-4
    for t in (1.0, 2.3, 4.7):

        def vd(tt):
            z = sol.sol(tt)
            u = 0.0
            return kinematic_law(ref_at(tt), np.array([*z[:3], u, 0.0]), 0.0, 0.0, z[3], g)["vd"]

        z = sol.sol(t)
        dz = _rhs_from_sol(sol, t)
        w_true = dz[2]
        c, s = np.cos(z[2]), np.sin(z[2])
        u_true = dz[0] * c + dz[1] * s
        out = kinematic_law(ref_at(t), np.array([*z[:3], u_true, w_true]), dz[0], dz[1], z[3], g)
        fd = (vd(t + h) - vd(t - h)) / (2 * h)
        np.testing.assert_allclose(out["vd_dot"], fd, rtol=2e-4, atol=2e-5)


def _rhs_from_sol(sol, t, h=1e-6):
    return (sol.sol(t + h) - sol.sol(t - h)) / (2 * h)


def test_projection_keeps_dhat_in_bounds():
    g = KinematicGains(dhat0=0.0, dhat_min=0.0, dhat_max=0.5)
    ref = _ref_row(1.0)
    X = np.array([0.0, 0.0, 1.2, 0.3, 0.0])
    out = kinematic_law(ref, X, 0.0, 0.0, 0.0, g)
    free = kinematic_law(ref, X, 0.0, 0.0, 0.0, KinematicGains())
    assert free["dhat_dot"] < 0  # the unprojected law pushes below the bound here
    assert out["dhat_dot"] == 0.0
    # at the upper bound the law is projected when it pushes up, and free when it pushes down
    X_up = np.array([0.0, 0.0, 1.2, -2.0, 0.0])  # backing away: the law raises dhat
    up = kinematic_law(ref, X_up, 0.0, 0.0, 0.5, KinematicGains())
    assert up["dhat_dot"] > 0
    assert kinematic_law(ref, X_up, 0.0, 0.0, 0.5, g)["dhat_dot"] == 0.0
    assert kinematic_law(ref, X, 0.0, 0.0, 0.5, g)["dhat_dot"] == free["dhat_dot"] < 0
    # and at the lower bound a law that pushes up is left free
    low = kinematic_law(ref, X_up, 0.0, 0.0, 0.0, KinematicGains())["dhat_dot"]
    assert low > 0 and kinematic_law(ref, X_up, 0.0, 0.0, 0.0, g)["dhat_dot"] == low


def test_gains_validate_bounds():
    with pytest.raises(ValueError, match="dhat0"):
        KinematicGains(dhat0=1.0, dhat_max=0.5)
    with pytest.raises(ValueError, match="dhat0"):
        KinematicGains(dhat0=-0.1, dhat_min=0.0)
    # the interval is closed: dhat0 may sit on either bound
    assert KinematicGains(dhat0=0.5, dhat_min=0.0, dhat_max=0.5).dhat0 == 0.5
    assert KinematicGains(dhat0=0.0, dhat_min=0.0, dhat_max=0.5).dhat0 == 0.0

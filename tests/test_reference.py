"""Reference robot: kinematic consistency, analytic derivatives, exact tracking."""

import math

import numpy as np
import pytest
from _helpers import ideal_setup

from smctrack import FunctionCurve, RobotParams, Sinusoid, reference_robot, simulate
from smctrack.reference import REF_COLUMNS
from smctrack.smc import TNTSMParams


def test_sinusoid_matches_paper_formula():
    c = Sinusoid()
    t = np.array([0.0, 1.0, 2.5])
    np.testing.assert_allclose(c.position(t)[:, 0], 0.2 * t + 0.3)
    np.testing.assert_allclose(c.position(t)[:, 1], 0.5 + 0.25 * np.sin(0.2 * np.pi * t))


def test_reference_robot_is_kinematically_consistent():
    """J(phi_r) V_r reproduces the curve's velocity; derivatives agree with finite differences."""
    d = 0.3
    t = np.linspace(0, 20, 20001)
    ref = reference_robot(Sinusoid(), t, d)
    col = {n: ref.data[:, i] for i, n in enumerate(REF_COLUMNS)}
    c, s = np.cos(col["phi"]), np.sin(col["phi"])
    np.testing.assert_allclose(col["u"] * c - d * col["w"] * s, col["x_dot"], atol=1e-12)
    np.testing.assert_allclose(col["u"] * s + d * col["w"] * c, col["y_dot"], atol=1e-12)
    h = t[1] - t[0]
    for q, dq in (("phi", "w"), ("u", "u_dot"), ("w", "w_dot")):
        fd = np.gradient(col[q], h)
        np.testing.assert_allclose(fd[1:-1], col[dq][1:-1], atol=5e-6)
    assert col["phi"][0] == pytest.approx(math.atan2(0.25 * 0.2 * math.pi, 0.2))


def test_user_function_curve_equals_builtin():
    s = Sinusoid(amplitude=0.4, omega=0.5)
    fc = FunctionCurve(s.position, s.velocity, s.acceleration)
    t = np.linspace(0, 5, 501)
    np.testing.assert_array_equal(reference_robot(fc, t, 0.3).data,
                                  reference_robot(s, t, 0.3).data)


@pytest.mark.parametrize("kind", ["ntsm", "nftsm", "tntsm"])
def test_reference_tracked_exactly_from_zero_error(kind):
    from smctrack.smc import CONTROLLERS

    ctrl = CONTROLLERS[kind].params(switching="sat", boundary_layer=1.0)
    r = simulate(ideal_setup(ctrl, final_time=10.0))
    assert r.ok
    # the only error left is the zero-order hold's half-period lag: O(h), ~3e-7 m at h = 1 ms
    assert np.max(r.position_error) < 1e-6
    assert np.max(np.abs(r.error[:, 2])) < 1e-6
    assert np.max(np.abs(r.dhat - RobotParams().d)) < 1e-6
    fine = simulate(ideal_setup(ctrl, final_time=10.0, period=5e-4))
    ratio = np.max(r.position_error) / np.max(fine.position_error)
    assert 1.8 < ratio < 2.2  # first order in h: the error vanishes with the period


def test_exact_tracking_breaks_with_wrong_start():
    """Control for the test above: a 5 cm initial offset is visible in the error."""
    s = ideal_setup(TNTSMParams(switching="sat", boundary_layer=1.0), final_time=1.0)
    x0 = list(s.initial)
    x0[1] += 0.05
    r = simulate(s.__class__(**{**s.__dict__, "initial": tuple(x0)}))
    assert r.position_error[0] == pytest.approx(0.05, rel=1e-9)


def test_reference_rejects_bad_grid():
    with pytest.raises(ValueError, match="t:"):
        reference_robot(Sinusoid(), np.array([0.0, 0.0]), 0.3)
    with pytest.raises(ValueError, match="d:"):
        reference_robot(Sinusoid(), np.linspace(0, 1, 3), 0.0)

"""Reference robot: kinematic consistency, analytic derivatives, exact tracking."""

import math

import numpy as np
import pytest
from _helpers import example_trajectories, ideal_setup
from pydantic import ValidationError

from smctrack import TRAJECTORIES, FunctionCurve, RobotParams, Sinusoid, reference_robot, simulate
from smctrack.control.smc import TNTSMParams
from smctrack.model.reference import (
    REF_COLUMNS,
    Circle,
    CsvPath,
    FigureEight,
    Line,
    Waypoints,
    read_path_csv,
)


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
    np.testing.assert_array_equal(reference_robot(fc, t, 0.3).data, reference_robot(s, t, 0.3).data)


@pytest.mark.parametrize("kind", ["ntsm", "nftsm", "tntsm"])
def test_reference_tracked_exactly_from_zero_error(kind):
    from smctrack.control.smc import CONTROLLERS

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


# ------------------------------------------------------------------------------------------------
# the trajectory library: one contract over every registered entry


def test_every_trajectory_has_an_example_and_a_kind(tmp_path):
    examples = example_trajectories(tmp_path)
    assert set(examples) == set(TRAJECTORIES)
    for kind, cls in TRAJECTORIES.items():
        assert cls.model_fields["kind"].default == kind
        assert cls.model_config["frozen"] and cls.model_config["extra"] == "forbid"
        assert isinstance(examples[kind], cls)
        with pytest.raises(ValidationError):
            cls.model_validate({**examples[kind].model_dump(), "bogus": 1})


@pytest.mark.parametrize("kind", sorted(TRAJECTORIES))
def test_analytic_derivatives_match_finite_differences(kind, tmp_path):
    c = example_trajectories(tmp_path)[kind]
    t = np.linspace(0.05, 11.95, 400)
    h = 1e-5
    for f, df in ((c.position, c.velocity), (c.velocity, c.acceleration)):
        fd = (f(t + h) - f(t - h)) / (2 * h)
        an = df(t)
        assert an.shape == (t.size, 2)
        np.testing.assert_allclose(an, fd, atol=1e-7 * max(1.0, np.max(np.abs(an))))
    assert np.all(np.hypot(*c.velocity(t).T) > 0.05)  # forward-moving: never at rest


@pytest.mark.parametrize("kind", sorted(TRAJECTORIES))
def test_every_trajectory_tracked_exactly_from_zero_error(kind, tmp_path):
    """The reference robot of each path, driven with V_r from its start, has zero error (up to
    the zero-order hold's O(h) lag)."""
    curve = example_trajectories(tmp_path)[kind]
    ctrl = TNTSMParams(switching="sat", boundary_layer=1.0)
    r = simulate(ideal_setup(ctrl, reference=curve, final_time=10.0))
    assert r.ok
    assert np.max(r.position_error) < 1e-6
    assert np.max(np.abs(r.error[:, 2])) < 1e-6
    assert np.max(np.abs(r.dhat - RobotParams().d)) < 1e-6
    if np.max(r.position_error) > 1e-10:  # a straight line has no lag at all
        fine = simulate(ideal_setup(ctrl, reference=curve, final_time=10.0, period=5e-4))
        assert 1.8 < np.max(r.position_error) / np.max(fine.position_error) < 2.2


def test_shapes_are_what_the_docs_say():
    t = np.linspace(0, 40, 2001)
    line = Line(x0=1, y0=2, heading=math.pi / 2, speed=0.5).position(t)
    np.testing.assert_allclose(line[:, 0], 1, atol=1e-12)
    np.testing.assert_allclose(line[:, 1], 2 + 0.5 * t)
    c = Circle(cx=1, cy=-1, radius=2, speed=0.4, phase=0.0, direction="cw")
    p = c.position(t)
    np.testing.assert_allclose(np.hypot(p[:, 0] - 1, p[:, 1] + 1), 2)
    np.testing.assert_allclose(np.hypot(*c.velocity(t).T), 0.4)
    assert c.velocity(np.array([0.0]))[0, 1] < 0  # clockwise from angle 0: moving down
    g = FigureEight(cx=0, cy=0, a=1.5, b=0.75).position(t)  # Gerono: x^4 = a^2 (x^2 - y^2)
    np.testing.assert_allclose(g[:, 0] ** 4, 1.5**2 * (g[:, 0] ** 2 - g[:, 1] ** 2), atol=1e-12)
    w = Waypoints(points=((0, 0, 0), (5, 1, 2), (9, 3, 1)))
    np.testing.assert_allclose(
        w.position(np.array([0.0, 5.0, 9.0])), [[0, 0], [1, 2], [3, 1]], atol=1e-12
    )
    np.testing.assert_allclose(w.acceleration(np.array([0.0, 9.0])), 0, atol=1e-12)  # natural


def test_spline_acceleration_is_continuous_at_the_knots():
    w = Waypoints(points=((0, 0, 0), (3, 1, 1), (6, 2, 0), (9, 3, 1)))
    for knot in (3.0, 6.0):
        a = w.acceleration(np.array([knot - 1e-9, knot + 1e-9]))
        np.testing.assert_allclose(a[0], a[1], atol=1e-6)


@pytest.mark.parametrize(
    "make,needle",
    [
        (lambda: Circle(radius=0), "radius"),
        (lambda: Circle(speed=-1), "speed"),
        (lambda: Line(speed=0), "speed"),
        (lambda: FigureEight(a=-1), "a"),
        (lambda: FigureEight(b=0), "b"),
        (lambda: FigureEight(omega=0), "omega"),
        (lambda: Waypoints(points=((0, 0, 0),)), "at least 2 rows"),
        (lambda: Waypoints(points=((0, 0, 0), (2, 1, 1), (2, 2, 2))), "increase strictly"),
        (lambda: Waypoints(points=((0, 0, 0), (1, 1, math.nan))), "finite"),
        (lambda: Waypoints(points=((0, 0, 0), (1, 1, 1)), boundary="clamped"), "heading"),
    ],
)
def test_bad_trajectory_parameters_give_a_clear_error(make, needle):
    with pytest.raises(ValidationError) as exc:
        make()
    errs = exc.value.errors()
    assert len(errs) == 1
    assert needle in (str(errs[0]["loc"]) + errs[0]["msg"])


def test_at_rest_start_needs_and_accepts_a_heading():
    pts = ((0, 0, 0), (5, 1, 0), (10, 2, 1))
    w = Waypoints(points=pts, boundary="clamped", heading=0.0)
    assert w.initial_heading() == 0.0
    ref = reference_robot(w, np.linspace(0, 10, 1001), 0.3)
    assert ref.column("phi")[0] == 0.0
    assert ref.column("u")[0] == pytest.approx(0.0, abs=1e-12)


def test_reference_robot_rejects_reversing_and_out_of_span():
    with pytest.raises(ValueError, match="reverse"):
        reference_robot(Circle(radius=0.2), np.linspace(0, 30, 3001), 0.3)  # R < d
    reference_robot(Circle(radius=0.5), np.linspace(0, 30, 3001), 0.3)  # R > d is fine
    w = Waypoints(points=((0, 0, 0), (5, 1, 1)))
    with pytest.raises(ValueError, match=r"defined for 0 <= t <= 5 s"):
        reference_robot(w, np.linspace(0, 6, 7), 0.3)


def test_csv_header_comments_and_column_order(tmp_path):
    f = tmp_path / "a.csv"
    f.write_text("# logged\n\ny, t ,x,speed\n0.5,0,0.3,1\n0.6,1,0.5,1\n0.8,2,0.7,1\n")
    np.testing.assert_array_equal(read_path_csv(f), [[0, 0.3, 0.5], [1, 0.5, 0.6], [2, 0.7, 0.8]])
    g = tmp_path / "b.csv"
    g.write_text("0,0.3,0.5\n1,0.5,0.6\n")
    np.testing.assert_array_equal(read_path_csv(g), [[0, 0.3, 0.5], [1, 0.5, 0.6]])
    c = CsvPath(file=str(f))
    np.testing.assert_allclose(c.position(np.array([1.0])), [[0.5, 0.6]])
    assert c.time_span() == (0.0, 2.0)


@pytest.mark.parametrize(
    "text,needle",
    [
        (None, "no such file"),
        ("t,x\n0,1\n1,2\n", "missing y"),
        ("t,x,y\n0,0,0\n1,abc,0\n", "line 3: not a number"),
        ("t,x,y\n0,0,0\n2,1,1\n1,2,2\n", "line 4 has t = 1 after t = 2"),
        ("t,x,y\n0,0,0\n", "at least 2 rows"),
        ("t,x,y\n0,0,0\n1,1\n", "line 3: expected 3 columns"),
        ("t,x,y\n0,0,0\n1,inf,0\n", "non-finite"),
    ],
)
def test_bad_csv_gives_one_clear_error(tmp_path, text, needle):
    f = tmp_path / "p.csv"
    if text is not None:
        f.write_text(text)
    with pytest.raises(ValidationError) as exc:
        CsvPath(file=str(f))
    msg = exc.value.errors()[0]["msg"]
    assert needle in msg and "file: " in msg and str(f) in msg and "\n" not in msg


def test_unreadable_csv(tmp_path):
    f = tmp_path / "bin.csv"
    f.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ValidationError, match="cannot read"):
        CsvPath(file=str(f))


def test_equal_tables_are_one_object_so_the_spline_cache_finds_them_by_identity(tmp_path):
    """A CLI and its sweep plan each load the scenario: the second copy of a large CSV path must
    not cost a comparison of its whole table on every spline evaluation."""
    from _helpers import CSV_TEXT

    from smctrack.model.reference import CsvPath, Waypoints

    f = tmp_path / "p.csv"
    f.write_text(CSV_TEXT)
    a, b = CsvPath(file=str(f)), CsvPath(file=str(f))
    assert a._rows is b._rows and a == b
    pts = ((0, 0.0, 0.0), (1, 1.0, 0.5), (2, 2.0, 0.0))
    assert Waypoints(points=pts)._rows is Waypoints(points=pts)._rows

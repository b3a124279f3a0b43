"""The realism pack's parameters and pieces (model/realism.py, engine/chain.py) against known
answers.  The pieces run as plain Python (kernel.purepy: the same source the kernels compile)."""

import math

import numpy as np
import pytest
from pydantic import ValidationError

from smctrack.engine import chain
from smctrack.kernel.layouts import ACTUATION, CHAIN, SENSING, Actuation, Robot, Sensing, State
from smctrack.kernel.purepy import pure_python
from smctrack.model.realism import (
    MAX_DELAY,
    NO_ACTUATION,
    NO_SENSING,
    ActuationParams,
    SensingParams,
    fix_seed,
)
from smctrack.model.robot import RobotParams

py = {name: pure_python(getattr(chain, name)) for name in chain.__all__}
NOMINAL = Robot(*RobotParams().as_array())
H = 1e-3


def sensing(**kw):
    return Sensing(*SensingParams(**kw).as_array())


def actuation(**kw):
    return Actuation(*ActuationParams(**kw).as_array())


# --- parameters ---------------------------------------------------------------------------


def test_defaults_are_off_and_match_the_layouts():
    assert not SensingParams().on and not ActuationParams().on
    assert NO_SENSING.shape == (SENSING.size,) and NO_ACTUATION.shape == (ACTUATION.size,)
    assert SensingParams(measurement_delay=1).on and ActuationParams(coulomb=0.1).on
    a = ACTUATION.of(ActuationParams(bandwidth=10.0).as_array())
    assert a.lag_time == pytest.approx(1 / (2 * math.pi * 10.0)) and a.slew_rate == math.inf
    s = SENSING.of(SensingParams(pose="fused", external_rate=30.0, encoder_cpr=1024).as_array())
    assert (s.pose, s.external_rate, s.encoder_cpr) == (2.0, 30.0, 1024.0)


@pytest.mark.parametrize(
    "cls, field, value",
    [
        (SensingParams, "encoder_cpr", 0),
        (SensingParams, "encoder_cpr", 10.5),
        (SensingParams, "measurement_delay", -1),
        (SensingParams, "measurement_delay", MAX_DELAY + 1),
        (SensingParams, "velocity_filter", -0.01),
        (SensingParams, "external_rate", 0.0),
        (SensingParams, "external_noise_xy", -1.0),
        (SensingParams, "fusion_gain", 0.0),
        (SensingParams, "fusion_gain", 1.5),
        (SensingParams, "pose", "gps"),
        (ActuationParams, "delay", -1),
        (ActuationParams, "delay", 1.5),
        (ActuationParams, "delay_fraction", 1.0),
        (ActuationParams, "slew_rate", 0.0),
        (ActuationParams, "dead_zone", -0.1),
        (ActuationParams, "coulomb", math.nan),
        (ActuationParams, "friction_speed", 0.0),
        (ActuationParams, "bandwidth", -5.0),
    ],
)
def test_bad_values_name_the_field(cls, field, value):
    with pytest.raises(ValidationError) as e:
        cls(**{field: value})
    assert e.value.errors()[0]["loc"] == (field,)


def test_fused_needs_a_rate_and_the_rate_is_at_most_the_control_rate():
    with pytest.raises(ValidationError, match="external_rate: required"):
        SensingParams(pose="fused")
    s = SensingParams(pose="fused", external_rate=2000.0)
    with pytest.raises(ValueError, match=r"^sensing.external_rate: must be > 0 and <= .* 1000 Hz"):
        s.check_period(1e-3)
    SensingParams(pose="fused", external_rate=1000.0).check_period(1e-3)


def test_fix_noise_is_drawn_from_a_child_seed():
    s = SensingParams(pose="fused", external_rate=30.0, external_noise_xy=0.01)
    a, b = s.sample_fixes(100, 7), s.sample_fixes(100, 7)
    np.testing.assert_array_equal(a, b)
    assert a.shape == (100, 3) and np.all(a[:, 2] == 0.0) and 0.005 < a[:, 0].std() < 0.02
    # not the [noise] rows' stream: the child's state differs from the sequence's own
    ss = np.random.SeedSequence(7)
    assert not np.array_equal(fix_seed(ss).generate_state(4), ss.generate_state(4))
    assert SensingParams(pose="odometry").sample_fixes(10).shape == (0, 3)


# --- sensing pieces -----------------------------------------------------------------------


def test_quantisation_error_at_most_half_a_count():
    rng = np.random.default_rng(1)
    for cpr in (1.0, 7.0, 1024.0, 4096.0):
        half = math.pi / cpr
        for theta in rng.uniform(-200.0, 200.0, 2000):
            q = py["quantise"](theta, cpr)
            assert abs(q - theta) <= half * (1 + 1e-12)
            # q is a whole number of counts
            n = q * cpr / (2 * math.pi)
            assert abs(n - round(n)) < 1e-6
    assert py["quantise"](0.123, 0.0) == 0.123  # no encoder


def test_wrap_angle_range():
    for a in np.linspace(-20.0, 20.0, 4001):
        w = py["wrap_angle"](a)
        assert -math.pi < w <= math.pi
        assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-12)
    assert py["wrap_angle"](-math.pi) == math.pi


def test_trapezoidal_wheel_angles_are_exact_for_a_constant_acceleration():
    alpha, th, om0 = 3.0, 0.0, 2.0
    for k in range(1000):
        om_a, om_b = om0 + alpha * k * H, om0 + alpha * (k + 1) * H
        th, _ = py["wheel_angles"](th, 0.0, om_a, 0.0, om_b, 0.0, H)
    t = 1000 * H
    assert th == pytest.approx(om0 * t + 0.5 * alpha * t * t, rel=1e-12)


def test_difference_estimator_on_a_sinusoid_is_the_mean_over_the_period():
    """(theta_k - theta_{k-1}) / h of theta = A sin(w t): A w sinc(w h / 2) cos(w (t_k - h/2)),
    gain sinc(w h / 2) and a lag of half a sample."""
    A, w, h = 0.7, 40.0, 5e-3
    t = h * np.arange(400)
    th = A * np.sin(w * t)
    diff = np.array([py["lowpass"](0.0, (th[k] - th[k - 1]) / h, h, 0.0) for k in range(1, 400)])
    expect = A * w * math.sin(w * h / 2) / (w * h / 2) * np.cos(w * (t[1:] - h / 2))
    np.testing.assert_allclose(diff, expect, rtol=0, atol=1e-9)


def test_lowpass_on_a_sinusoid_has_the_first_order_gain_and_phase():
    """The exact discretisation's steady state: H(z) = (1 - a) / (1 - a z^-1), a = exp(-h/T),
    at z = exp(i w h); within (w h)^2 of the continuous 1 / (1 + i w T) with half a sample
    of lead (the filter reads x_k, the end of the period it is held over)."""
    T, w, h = 0.02, 30.0, 1e-3
    a = math.exp(-h / T)
    t = h * np.arange(4000)
    x = np.cos(w * t)
    y, est = np.empty_like(x), 1.0
    for k in range(t.size):
        est = py["lowpass"](est, x[k], h, T)
        y[k] = est
    Hz = (1 - a) / (1 - a * np.exp(-1j * w * h))
    late = t > 0.5  # 25 T: the transient is gone
    np.testing.assert_allclose(y[late], np.real(Hz * np.exp(1j * w * t[late])), atol=1e-12)
    Hc = 1 / (1 + 1j * w * T)
    assert abs(Hz) == pytest.approx(abs(Hc), rel=(w * h) ** 2)
    assert np.angle(Hz) == pytest.approx(np.angle(Hc) + w * h / 2, abs=(w * h) ** 2)


def test_encoder_odometry_of_a_straight_run_is_the_closed_form():
    """Equal wheel increments: the pose moves by r q along the heading, for any d."""
    cpr, phi0 = 1024.0, 0.6
    x, y, phi = 1.0, -2.0, phi0
    q_prev, theta = 0.0, 0.0
    for _ in range(3000):
        theta += 0.0173
        q = py["quantise"](theta, cpr)
        x, y, phi = py["odometry"](x, y, phi, q - q_prev, q - q_prev, NOMINAL)
        q_prev = q
    dist = NOMINAL.r * q_prev
    assert phi == phi0
    assert x == pytest.approx(1.0 + dist * math.cos(phi0), abs=1e-11)
    assert y == pytest.approx(-2.0 + dist * math.sin(phi0), abs=1e-11)


def test_odometry_of_a_constant_turn_is_the_circle_of_the_tracked_point():
    """Constant unequal increments: the axle midpoint runs on a circle of radius R = ds / dphi
    and the tracked point (offset d) rides along, exactly at each sample."""
    r, b, d = NOMINAL.r, NOMINAL.b, NOMINAL.d
    dq_r, dq_l = 0.021, 0.013
    ds, dphi = r * (dq_r + dq_l) / 2, r * (dq_r - dq_l) / (2 * b)
    R = ds / dphi
    phi0 = 0.3
    cx0, cy0 = 0.0, 0.0  # midpoint at start; centre of the circle to its left
    ccx, ccy = cx0 - R * math.sin(phi0), cy0 + R * math.cos(phi0)
    x, y, phi = cx0 + d * math.cos(phi0), cy0 + d * math.sin(phi0), phi0
    for k in range(1, 2001):
        x, y, phi = py["odometry"](x, y, phi, dq_r, dq_l, NOMINAL)
        ph = phi0 + k * dphi
        mx, my = ccx + R * math.sin(ph), ccy - R * math.cos(ph)
        assert phi == pytest.approx(ph, abs=1e-9)
    assert x == pytest.approx(mx + d * math.cos(ph), abs=1e-9)
    assert y == pytest.approx(my + d * math.sin(ph), abs=1e-9)


def test_fusion_and_the_fix_schedule():
    assert py["fuse"](0.0, 0.0, 3.0, 1.0, 2.0, -3.0, 1.0) == pytest.approx(
        (1.0, 2.0, 2 * math.pi - 3.0)
    )
    x, _, phi = py["fuse"](0.0, 0.0, 3.0, 1.0, 0.0, -3.0, 0.25)
    assert x == 0.25 and phi == pytest.approx(3.0 + 0.25 * (2 * math.pi - 6.0))
    # 30 Hz at 1 kHz: 30 fixes per second (with the one at k = 0), at floor-crossings
    idx = [py["fix_index"](k * H, 30.0) for k in range(1001)]
    new = [k for k in range(1, 1001) if idx[k] > idx[k - 1]]
    assert len(new) == 30 and new[0] == 34 and new[-1] == 1000
    # the 1e-9 guards t_rel rate just below an integer by rounding: 1 kHz at 1 kHz: every sample
    assert [py["fix_index"](k * H, 1000.0) for k in range(5)] == [0, 1, 2, 3, 4]


def test_sense_straight_run_with_encoders_and_odometry():
    """A straight run at constant speed: the wheel angles, quantised; u_hat the count
    difference; odometry on the line; w_hat 0."""
    sen = sensing(encoder_cpr=512, pose="odometry")
    u0, phi0 = 0.4, 0.2
    X = State(0.1, 0.2, phi0, u0, 0.0, 0.0, 0.0)
    ch = py["chain_start"](X)
    q_prev = 0.0
    for k in range(500):
        ch, est = py["sense"](ch, X, H, k * H, k == 0, (0.0, 0.0, 0.0), sen, NOMINAL, NOMINAL)
        theta = k * H * u0 / NOMINAL.r
        assert ch.th_r == pytest.approx(theta, abs=1e-12) and ch.th_l == ch.th_r
        assert ch.q_r == py["quantise"](ch.th_r, 512.0)
        if k == 0:
            assert est[3] == pytest.approx(u0, rel=1e-15)  # the true initial speed
        else:
            assert est[3] == pytest.approx(NOMINAL.r * (ch.q_r - q_prev) / H, rel=1e-12)
        assert est[4] == 0.0
        q_prev = ch.q_r
        # the plant moves on
        X = X._replace(x=X.x + u0 * H * math.cos(phi0), y=X.y + u0 * H * math.sin(phi0))
    assert est[0] == pytest.approx(0.1 + NOMINAL.r * ch.q_r * math.cos(phi0), abs=1e-12)
    assert est[2] == phi0
    assert abs(est[0] - X.x + u0 * H * math.cos(phi0)) <= NOMINAL.r * math.pi / 512 + 1e-12


def test_sense_off_reads_the_true_state_and_fused_resets_to_the_fix():
    X = State(1.0, 2.0, 0.5, 0.3, -0.1, 0.0, 0.0)
    ch, est = py["sense"](
        py["chain_start"](X), X, H, 0.0, True, (0.5, 0.5, 0.5), sensing(), NOMINAL, NOMINAL
    )
    assert est == (1.0, 2.0, 0.5, 0.3, -0.1)
    sen = sensing(pose="fused", external_rate=10.0)
    ch, est = py["sense"](
        py["chain_start"](X), X, H, 0.0, True, (0.01, 0.02, 0.03), sen, NOMINAL, NOMINAL
    )
    assert est[:3] == pytest.approx((1.01, 2.02, 0.53)) and ch.fix == 0.0


# --- actuation pieces ---------------------------------------------------------------------


@pytest.mark.parametrize("n", [0, 1, 3])
def test_command_delay_shifts_by_exactly_n(n):
    ring = np.zeros((n + 1, 2))
    cmds = np.random.default_rng(n).normal(size=(50, 2))
    out = np.array([py["delay_command"](ring, k, n, *cmds[k]) for k in range(50)])
    np.testing.assert_array_equal(out[n:], cmds[: 50 - n])
    np.testing.assert_array_equal(out[:n], 0.0)


def test_measurement_delay_reads_sample_k_minus_m_and_t0_before():
    m, ring = 4, np.zeros((7, 5))  # a ring longer than m + 1 works too (a batch's largest)
    rows = [tuple(float(10 * k + j) for j in range(5)) for k in range(30)]
    out = [py["delay_measurement"](ring, k, m, rows[k]) for k in range(30)]
    assert out[:m] == [rows[0]] * m
    assert out[m:] == rows[: 30 - m]


def test_slew_and_dead_zone():
    assert py["slew"](0.1, 0.3, math.inf, H) == 0.3  # off: exactly the command
    assert py["slew"](0.0, 5.0, 100.0, H) == pytest.approx(0.1)
    assert py["slew"](0.0, -5.0, 100.0, H) == pytest.approx(-0.1)
    assert py["dead_zone"](0.3, 0.0) == 0.3
    assert py["dead_zone"](0.3, 0.5) == 0.0 and py["dead_zone"](-0.5, 0.5) == 0.0
    assert py["dead_zone"](-0.8, 0.5) == pytest.approx(-0.3)
    ch = CHAIN.tuple(*([0.0] * CHAIN.size))
    act = actuation(slew_rate=100.0, dead_zone=0.05)
    sl_r, sl_l, a_r, a_l = py["actuate"](ch, 1.0, -0.01, H, act)
    assert (sl_r, sl_l, a_r, a_l) == pytest.approx((0.1, -0.01, 0.05, 0.0))


def test_friction_opposes_the_motion():
    act = actuation(coulomb=0.2, viscous=0.01, friction_speed=0.01)
    assert py["wheel_friction"](10.0, act) == pytest.approx(-0.2 - 0.1, rel=1e-9)
    assert py["wheel_friction"](-10.0, act) == pytest.approx(0.3, rel=1e-9)
    assert py["wheel_friction"](0.0, act) == 0.0
    f, t = py["friction_reduced"](0.5, 0.0, NOMINAL, act)
    assert f < 0 and t == pytest.approx(0.0, abs=1e-15)
    assert py["friction_reduced"](0.5, 0.2, NOMINAL, actuation()) == (0.0, 0.0)


def _held_still(p):
    """A robot that cannot move (huge inertia): only the lag state evolves."""
    a = p.as_array().copy()
    a[0] = a[1] = 1e15
    a[6] = a[7] = 1e-15
    return Robot(*a)


def test_torque_lag_is_the_exact_exponential():
    act = actuation(bandwidth=5.0)
    T = 1 / (2 * math.pi * 5.0)
    truep = _held_still(RobotParams())
    X = State(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    dist = ((0.0, 0.0),) * 3
    for _ in range(100):
        X = py["rk4_chain_torque"](X, 2.0, -1.0, H, truep, dist, act)
    assert X.i_r == pytest.approx(2.0 * (1 - math.exp(-0.1 / T)), rel=1e-12)
    assert X.i_l == pytest.approx(-1.0 * (1 - math.exp(-0.1 / T)), rel=1e-12)
    assert py["lag"](0.5, 2.0, 1.0, 0.0) == 2.0


def test_chain_rk4_without_lag_or_friction_is_the_plain_rk4():
    from smctrack.engine.simulate import _rk4_torque
    from smctrack.kernel.layouts import Held

    truep = NOMINAL
    X = State(0.1, 0.2, 0.3, 0.4, 0.5, 0.0, 0.0)
    dist = ((0.1, 0.0), (0.1, 0.02), (0.0, 0.02))
    a = py["rk4_chain_torque"](X, 1.5, -0.5, 1e-2, truep, dist, actuation())
    fb, tb = pure_python(__import__("smctrack.model.robot", fromlist=["x"])._wheel_to_reduced)(
        1.5, -0.5, truep
    )
    b = pure_python(_rk4_torque)(X, Held(fb, tb, 0.0, 0.0), 1e-2, truep, dist)
    np.testing.assert_allclose(a[:5], b, rtol=1e-14, atol=1e-16)


def test_coulomb_friction_stops_a_coasting_robot():
    """Coasting against Coulomb friction: u decreases by (2 coulomb / r) / mbar per second
    while the wheels turn (tanh saturated)."""
    p = RobotParams()
    truep = Robot(*p.as_array())
    act = actuation(coulomb=0.05, friction_speed=1e-3)
    X = State(0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0)
    dist = ((0.0, 0.0),) * 3
    for _ in range(100):
        X = py["rk4_chain_torque"](X, 0.0, 0.0, H, truep, dist, act)
    decel = 2 * 0.05 / p.r / truep.mbar
    assert X.u == pytest.approx(0.5 - decel * 0.1, rel=1e-9)


def test_delay_fraction_splits_the_interval():
    """With f > 0 the previous value acts over f h: the velocity gained is that of
    f h tau_prev + (1 - f) h tau_new (a robot at rest, no friction)."""
    from smctrack.kernel.layouts import PlantParams

    p = RobotParams()
    truep = Robot(*p.as_array())
    plant = PlantParams(truep, tuple([0.0] * 8))
    X = State(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    act = actuation(delay_fraction=0.25)
    Y = py["rk4_chain_hold"](
        X,
        (1.0, 1.0, 0.0, 0.0),
        (3.0, 3.0, 0.0, 0.0),
        0.0,
        H,
        2,
        plant,
        np.zeros((0, 4)),
        0,
        act,
        False,
    )
    force = lambda tau: 2 * tau / p.r  # noqa: E731  (both wheels, reduced force)
    expect = (0.25 * H * force(1.0) + 0.75 * H * force(3.0)) / truep.mbar
    assert Y.u == pytest.approx(expect, rel=1e-12)


def test_sense_angles_dead_reckons_measured_wheel_angles_even_when_they_slip():
    """From wheel angles (the MuJoCo plant's hinges): wheels spinning in place on a robot that
    does not move make the odometry run off by r theta, the drift that slip causes."""
    sen = sensing(encoder_cpr=4096, pose="odometry")
    X = State(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # the robot stands still
    ch = py["chain_start"](X)
    om = 5.0  # rad/s, both wheels, slipping
    for k in range(200):
        th = om * k * H
        ch, est = py["sense_angles"](
            ch, X, th, th, om, om, H, k * H, k == 0, (0.0, 0.0, 0.0), sen, NOMINAL
        )
    q = py["quantise"](om * 199 * H, 4096.0)
    assert est[0] == pytest.approx(NOMINAL.r * q, abs=1e-12) and est[1] == 0.0

"""The realism pack (issue 26) on the MuJoCo plant: wheel friction on the hinges (MuJoCo's
``frictionloss`` and ``damping``), and the sensing / actuation chain through the same pieces as
the reduced plant (engine/chain.py), in the compiled loop and the Python loop alike."""

import dataclasses
import math

import numpy as np
import pytest

import smctrack as st
from smctrack.engine import simulate_mujoco as pm
from smctrack.engine.result import COL
from smctrack.model.realism import ActuationParams, SensingParams

mujoco = pytest.importorskip("mujoco")

MJ = st.PlantParams(kind="mujoco")
#: the true state's columns the estimates x_hat ... w_hat stand for
_TRUE = [COL[c] for c in ("x", "y", "phi", "u", "w")]


def test_the_model_without_friction_is_todays():
    r = st.RobotParams()
    assert pm.mjcf(r, MJ, 0.0, 0.0) == pm.mjcf(r, MJ)
    assert "frictionloss" not in pm.mjcf(r, MJ) and "damping" not in pm.mjcf(r, MJ)
    model = pm.build_model(r, MJ, coulomb=0.3, viscous=0.2)
    for side in ("r", "l"):
        j = model.joint(f"hinge_{side}")
        assert model.dof_frictionloss[j.dofadr[0]] == 0.3
        assert model.dof_damping[j.dofadr[0]] == 0.2


@pytest.mark.parametrize("coulomb, viscous", [(0.4, 0.5), (0.4, 0.0), (0.0, 0.5)])
def test_wheel_friction_on_the_hinges_is_coulomb_plus_viscous(coulomb, viscous):
    """Both wheels driven by 1 N m, rolling straight: mbar u' = 2 (tau - coulomb - viscous u /
    r) / r, so the speed tends to r (tau - coulomb) / viscous with the time constant
    mbar r^2 / (2 viscous), or without viscous friction accelerates at 2 (tau - coulomb) /
    (r mbar)."""
    rb = st.RobotParams()
    t = np.arange(4001) * 1e-3
    tau = np.ones((t.size - 1, 2))
    mj, slip = pm.open_loop(rb, MJ, (0.0, 0.0, 0.0, 0.0, 0.0), tau, t, coulomb, viscous)
    u = mj[:, 3]
    if viscous:
        T = rb.mbar * rb.r**2 / (2 * viscous)
        u_inf = rb.r * (1.0 - coulomb) / viscous
        exact = u_inf * (1.0 - np.exp(-t / T))
        # the dry friction's soft constraint lets the wheels start before it holds (1 % of the
        # final speed, measured), the soft contacts and the implicit damping less
        assert np.abs(u - exact).max() < (1.5e-2 if coulomb else 1e-3) * u_inf
        assert u[-1] == pytest.approx(exact[-1], rel=1e-4)
    else:
        acc = 2 * (1.0 - coulomb) / (rb.r * rb.mbar)
        slope = np.polyfit(t[1000:], u[1000:], 1)[0]
        assert slope == pytest.approx(acc, rel=1e-4)
    assert np.abs(mj[:, 4]).max() < 1e-9 and np.abs(slip).max() < 1e-3


# --------------------------------------------------------------------------------------------
# the chain on the engine


def _setup(label="tntsm", final_time=0.3, sensing=None, actuation=None, **changes):
    """realistic (DC motors, noise, 30 N m limits) on the engine with the pack's tables."""
    sc = st.builtin_scenario("realistic").with_changes(final_time=final_time)
    s = sc.setups([label])[0]
    changes = {"disturbance": st.Disturbance(), "plant": MJ, **changes}
    return dataclasses.replace(s, sensing=sensing, actuation=actuation, **changes)


def _run(s, compiled=True, capture=None):
    return pm.simulate_mujoco(s, s.reference_samples(), capture=capture, compiled=compiled)


class _Recorder:
    """MuJoCo's module with ``mj_step`` recording ``ctrl`` before each engine step."""

    def __init__(self, real):
        self.real, self.ctrl = real, []

    def __getattr__(self, name):
        return getattr(self.real, name)

    def mj_step(self, model, data, nstep=1):
        for _ in range(nstep):
            self.ctrl.append(data.ctrl.copy())
            self.real.mj_step(model, data)


def _engine_ctrl(monkeypatch, s):
    """The Result of the Python loop of ``s`` (no settling) and the wheel torques the engine
    got at each of its steps, (samples - 1, steps per period, 2)."""
    rec = _Recorder(pm._mujoco())
    monkeypatch.setattr(pm, "_mujoco", lambda: rec)
    s = dataclasses.replace(s, plant=s.plant.model_copy(update={"settle": 0.0}))
    r = _run(s, compiled=False)
    n_sub = s.plant.substeps(s.period)
    return r, np.array(rec.ctrl).reshape(r.n - 1, n_sub, 2)


FULL_SENSING = SensingParams(
    encoder_cpr=2048,
    velocity_filter=0.004,
    measurement_delay=2,
    pose="fused",
    external_rate=50.0,
    external_noise_xy=0.002,
    external_noise_phi=0.004,
    fusion_gain=0.5,
)
FULL_ACTUATION = ActuationParams(
    delay=1, delay_fraction=0.4, slew_rate=3000.0, dead_zone=0.05, coulomb=0.05, viscous=0.01
)


PULSE = st.Pulse(start=0.1, width=0.1, channel="w", amplitude=5.0)


def _same(a, b):
    assert a.status == b.status and a.t_stop == b.t_stop
    np.testing.assert_array_equal(a.data, b.data)
    assert a.meta == b.meta


@pytest.mark.parametrize(
    "changes",
    [
        {},  # a motor and noise
        {"motor": None, "actuation": FULL_ACTUATION.model_copy(update={"bandwidth": 15.0})},
        {"disturbance": st.Disturbance(pulses=(PULSE,))},
    ],
    ids=["motor", "bandwidth", "disturbance"],
)
def test_compiled_loop_with_the_pack_equals_the_python_loop(changes):
    s = _setup(**{"sensing": FULL_SENSING, "actuation": FULL_ACTUATION, **changes})
    assert s.realism
    a, b = _run(s), _run(s, compiled=False)
    assert a.status != "diverged" and a.meta["realism"]
    assert np.any(a["u_hat"] != a["u"]) and np.any(a["x_hat"] != a["x"])
    _same(a, b)


def test_without_the_pack_todays_loop_runs_and_a_neutral_pack_changes_nothing(monkeypatch):
    """Pack off: the compiled loop is today's ``_mj_loop`` (the estimates are the true state).
    A pack whose only field is a slew limit too fast to act runs the chain's loop and gives the
    same signals bit for bit: the chain adds nothing of its own."""
    s = _setup(final_time=0.2)
    off = _run(s)
    assert "realism" not in off.meta
    np.testing.assert_array_equal(off.data[:, COL["x_hat"] :], off.data[:, _TRUE])
    neutral = dataclasses.replace(s, actuation=ActuationParams(slew_rate=1e300))
    assert neutral.realism
    on = _run(neutral)
    assert on.meta.pop("realism") and on.meta == off.meta
    np.testing.assert_array_equal(on.data, off.data)
    monkeypatch.setattr(pm, "_mj_loop_rx", None)  # not called without the pack
    np.testing.assert_array_equal(_run(s).data, off.data)


def _clipped_command(r, limit):
    return np.clip(r.data[:, [COL["tau_r_cmd"], COL["tau_l_cmd"]]], -limit, limit)


@pytest.mark.parametrize("n", [1, 3])
def test_a_command_delay_of_n_samples_shifts_the_engines_torques_by_n(monkeypatch, n):
    s = _setup(motor=None, noise=None, actuation=ActuationParams(delay=n))
    r, ctrl = _engine_ctrl(monkeypatch, s)
    c = _clipped_command(r, s.torque_limit)
    np.testing.assert_array_equal(ctrl[:n], 0.0)  # the actuator holds 0 until the first arrives
    np.testing.assert_array_equal(ctrl[n:], np.repeat(c[: -n - 1, None], ctrl.shape[1], axis=1))
    np.testing.assert_array_equal(r.data[n:, COL["tau_r"]], c[:-n, 0])


def test_a_fractional_delay_switches_at_the_engine_step_nearest_t_plus_f_h(monkeypatch):
    f = 0.37  # 2 engine steps of 0.5 ms a period: round(0.74) = 1, the step at t_k + 0.5 ms
    s = _setup(motor=None, noise=None, actuation=ActuationParams(delay=1, delay_fraction=f))
    r, ctrl = _engine_ctrl(monkeypatch, s)
    assert ctrl.shape[1] == 2
    c = _clipped_command(r, s.torque_limit)
    # period k: the command of t_{k-2} (arrived at t_{k-1} + f h) until t_k + 0.5 ms, then
    # that of t_{k-1}
    np.testing.assert_array_equal(ctrl[0], 0.0)
    np.testing.assert_array_equal(ctrl[1, 0], 0.0)
    np.testing.assert_array_equal(ctrl[2:, 0], c[:-3])
    np.testing.assert_array_equal(ctrl[1:, 1], c[:-2])


def test_slew_limit_and_dead_zone_on_the_engines_torques(monkeypatch):
    rate, dz, h = 4000.0, 0.3, 1e-3
    s = _setup(motor=None, noise=None, actuation=ActuationParams(slew_rate=rate, dead_zone=dz))
    r, ctrl = _engine_ctrl(monkeypatch, s)
    c = _clipped_command(r, s.torque_limit)
    sl, slewed = np.zeros(2), []
    for k in range(r.n):
        sl = sl + np.clip(c[k] - sl, -rate * h, rate * h)
        slewed.append(sl)
    slewed = np.array(slewed)
    expected = np.where(np.abs(slewed) <= dz, 0.0, slewed - dz * np.sign(slewed))
    assert np.abs(slewed - c).max() > 1.0  # the limit acts
    assert np.abs(expected - slewed).min() > 0.0  # so does the dead zone
    np.testing.assert_allclose(ctrl[:, 0], expected[:-1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(ctrl[:, 1], expected[:-1], rtol=0, atol=1e-12)


def test_a_torque_bandwidth_gives_each_engine_step_the_lags_exact_mean(monkeypatch):
    bw = 20.0
    T, dt = 1.0 / (2 * math.pi * bw), MJ.timestep
    s = _setup(motor=None, noise=None, actuation=ActuationParams(bandwidth=bw))
    r, ctrl = _engine_ctrl(monkeypatch, s)
    c = _clipped_command(r, s.torque_limit)
    lagged, expected, at_samples = np.zeros(2), [], []
    for k in range(r.n - 1):
        for _ in range(ctrl.shape[1]):
            # the mean of c + (lagged - c) exp(-t / T) over the step, then the lag at its end
            expected.append(c[k] + (lagged - c[k]) * T / dt * (1 - math.exp(-dt / T)))
            lagged = c[k] + (lagged - c[k]) * math.exp(-dt / T)
        at_samples.append(lagged)
    np.testing.assert_allclose(ctrl.reshape(-1, 2), expected, rtol=1e-12, atol=1e-12)
    # recorded: the lagged torque at each sample, as on the reduced plant
    tau = r.data[1:, [COL["tau_r"], COL["tau_l"]]]
    np.testing.assert_allclose(tau, at_samples, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("filt", [0.0, 0.003])
def test_encoders_count_the_hinges_angles(filt):
    """u_hat, w_hat: the differences of the quantised hinge angles (the engine's own, captured
    at each sample), low-passed, with the nominal r and b."""
    cpr, h = 512, 1e-3
    s = _setup(noise=None, sensing=SensingParams(encoder_cpr=cpr, velocity_filter=filt))
    n = s.grid().size
    capture = dict.fromkeys(range(n))
    r = _run(s, compiled=False, capture=capture)
    theta = np.array([capture[k][pm._HINGES] for k in range(n)])
    q = np.round(theta * cpr / (2 * np.pi)) * 2 * np.pi / cpr
    assert np.abs(q - theta).max() <= np.pi / cpr + 1e-12
    diff = np.diff(q, axis=0) / h
    om = np.empty_like(q)
    rb = st.RobotParams()
    om[0] = ((r["u"][0] + rb.b * r["w"][0]) / rb.r, (r["u"][0] - rb.b * r["w"][0]) / rb.r)
    a = math.exp(-h / filt) if filt else 0.0
    for k in range(1, n):
        om[k] = a * om[k - 1] + (1 - a) * diff[k - 1]
    np.testing.assert_allclose(r["u_hat"], rb.r * om.sum(axis=1) / 2, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(
        r["w_hat"], rb.r * (om[:, 0] - om[:, 1]) / (2 * rb.b), rtol=1e-12, atol=1e-12
    )
    assert np.abs(r["u_hat"] - r["u"]).max() > 0.1  # what one count per period is worth
    np.testing.assert_array_equal(r.data[:, COL["x_hat"]], r["x"])  # pose = "true"


def test_the_controller_reads_the_measurement_of_m_samples_before():
    m = 3
    s = _setup(noise=None, sensing=SensingParams(measurement_delay=m, pose="odometry"))
    r = _run(s)
    phi_hat = r.data[:, COL["phi_hat"]]
    read = phi_hat[np.maximum(np.arange(r.n) - m, 0)]
    np.testing.assert_array_equal(r["e3"], r.ref[:, 2] - read)


def test_fused_pose_takes_each_fix():
    """Fixes at 50 Hz without noise and g = 1: at every 20th sample the estimate is the true
    pose; between them odometry (without encoders: the exact hinge angles) drifts little."""
    sen = SensingParams(pose="fused", external_rate=50.0)
    r = _run(_setup(noise=None, sensing=sen, final_time=0.5))
    est = r.data[:, [COL["x_hat"], COL["y_hat"], COL["phi_hat"]]]
    true = r.data[:, [COL["x"], COL["y"], COL["phi"]]]
    np.testing.assert_array_equal(est[::20], true[::20])
    err = np.abs(est - true)
    assert 0 < err.max() < 1e-3


def test_odometry_drift_on_the_engine_grows_with_slip():
    """Dead reckoning from the hinges' encoders: on a grippy floor the wheels roll (drift
    below a millimetre after 1 s, as on the reduced plant, which cannot slip); the lower the
    friction the more they slip and the further the odometry drifts (measured: 0.34 mm at
    mu = 1.5, 7 mm at 1.0, 13 cm at 0.5, 22 cm at 0.2)."""
    sen = SensingParams(pose="odometry", encoder_cpr=1024)
    s = _setup(final_time=1.0, noise=None, sensing=sen)
    reduced = st.compute_metrics(st.simulate(dataclasses.replace(s, plant=st.PlantParams())))
    assert reduced["odometry_drift"] < 1e-3
    drift, slip = [], []
    for mu in (1.5, 1.0, 0.5, 0.2):
        r = _run(dataclasses.replace(s, plant=MJ.model_copy(update={"friction": mu})))
        assert r.status != "diverged"
        drift.append(st.compute_metrics(r)["odometry_drift"])
        slip.append(r.meta["slip_rms"])
    assert drift[0] < 1e-3 and drift[-1] > 100 * drift[0]
    assert np.all(np.diff(drift) > 0) and np.all(np.diff(slip) > 0)


#: a sensing and actuation chain the wheels keep their grip under (encoders fine enough that
#: the speed estimate does not chatter the torques into slip: 1024 counts at 1 kHz are worth
#: 0.9 m/s a count and spin the wheels at friction 1.5)
AGREE_SENSING = SensingParams(
    encoder_cpr=4096,
    velocity_filter=0.005,
    pose="fused",
    external_rate=30.0,
    external_noise_xy=0.002,
    external_noise_phi=0.005,
    fusion_gain=0.2,
)
AGREE_ACTUATION = ActuationParams(
    delay=1, slew_rate=500.0, dead_zone=0.05, coulomb=0.2, viscous=0.02
)


@pytest.mark.parametrize(
    "label, changes",
    [
        ("tntsm", {}),
        (
            "ntsm",
            {
                "motor": None,
                "sensing": SensingParams(
                    encoder_cpr=4096, velocity_filter=0.005, measurement_delay=1, pose="odometry"
                ),
                "actuation": AGREE_ACTUATION.model_copy(
                    update={"delay_fraction": 0.5, "bandwidth": 20.0}
                ),
            },
        ),
    ],
    ids=["motor", "bandwidth"],
)
def test_reduced_and_engine_agree_with_the_pack_at_high_friction(label, changes):
    """At friction 5 (no slip) the two plants with the whole chain stay within 3 cm over 2 s
    (measured 1.2 cm and 0.9 cm; 0.06 cm without the pack: the quantised encoders and the
    slew limit make small plant differences grow), the metrics within 2 % / 5 %."""
    changes = {"sensing": AGREE_SENSING, "actuation": AGREE_ACTUATION, **changes}
    s = _setup(label, final_time=2.0, plant=MJ.model_copy(update={"friction": 5.0}), **changes)
    mj, red = _run(s), st.simulate(dataclasses.replace(s, plant=st.PlantParams()))
    assert mj.meta["slip_max"] < 0.01
    assert np.hypot(*(mj.pose[:, :2] - red.pose[:, :2]).T).max() < 0.03
    m_mj, m_red = st.compute_metrics(mj), st.compute_metrics(red)
    assert m_mj["rms_position_error"] == pytest.approx(m_red["rms_position_error"], rel=0.02)
    for k in ("isv_r", "isv_l", "chattering"):
        assert m_mj[k] == pytest.approx(m_red[k], rel=0.05), k
    # the hinges' angles carry the engine's vibration and creep (measured 7 % and 12 % less)
    assert m_mj["speed_estimate_rms"] == pytest.approx(m_red["speed_estimate_rms"], rel=0.2)


def test_wheel_friction_tanh_against_frictionloss_in_the_closed_loop():
    """The reduced plant's -coulomb tanh(omega / 0.01) - viscous omega against the engine's
    frictionloss and damping: the path moves by the same amount on both (0.34 cm and 0.33 cm
    over 5 s for 1 N m and 0.1 N m s/rad, measured), the controller's mean extra torque agrees
    within 2 % (0.42 against 0.43 N m)."""
    s = _setup(final_time=2.0, plant=MJ.model_copy(update={"friction": 5.0}))
    fric = dataclasses.replace(s, actuation=ActuationParams(coulomb=1.0, viscous=0.1))
    runs = {}
    for name, x in (("off", s), ("on", fric)):
        runs[name] = (_run(x), st.simulate(dataclasses.replace(x, plant=st.PlantParams())))
    (m0, r0), (m1, r1) = runs["off"], runs["on"]
    moved_mj = np.hypot(*(m1.pose[:, :2] - m0.pose[:, :2]).T).max()
    moved_red = np.hypot(*(r1.pose[:, :2] - r0.pose[:, :2]).T).max()
    assert moved_red > 1e-3 and moved_mj == pytest.approx(moved_red, rel=0.1)
    extra_mj = (m1.data[:, COL["tau_r"]] - m0.data[:, COL["tau_r"]]).mean()
    extra_red = (r1.data[:, COL["tau_r"]] - r0.data[:, COL["tau_r"]]).mean()
    assert extra_red > 0.2 and extra_mj == pytest.approx(extra_red, rel=0.03)


def test_mujoco_metrics_rows_carry_the_realism_metrics():
    """The sweep's rows of engine runs: with the pack on a setup every row has the realism
    metrics (a setup without it: 0), equal to compute_metrics of the run."""
    from smctrack.engine.batch import mujoco_metrics
    from smctrack.engine.metrics import METRIC_KEYS, REALISM_METRIC_KEYS

    s = _setup(final_time=0.2, sensing=SensingParams(pose="odometry", encoder_cpr=1024))
    off = dataclasses.replace(s, sensing=None)
    on_row, off_row = mujoco_metrics([s, off])
    m = st.compute_metrics(_run(s))
    for k in METRIC_KEYS + REALISM_METRIC_KEYS:
        assert on_row[k] == m[k], k
    assert on_row["odometry_drift"] > 0 and on_row["speed_estimate_rms"] > 0
    assert all(off_row[k] == 0.0 for k in REALISM_METRIC_KEYS)
    assert set(mujoco_metrics([off])[0]) == {*METRIC_KEYS, "status"}

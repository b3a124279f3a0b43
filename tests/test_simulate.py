"""Simulator: grid, divergence, torque limits, disturbance channel, controller API."""

import math

import numpy as np
import pytest

from smctrack import (
    Disturbance,
    NTSMParams,
    Pulse,
    Setup,
    TrackingController,
    simulate,
    time_grid,
)


def test_time_grid_is_computed_not_accumulated():
    t = time_grid(0.0, 30.0, 1e-4)
    assert t.size == 300001 and t[-1] == 30.0
    assert t[123456] == 123456 * 1e-4
    with pytest.raises(ValueError, match="whole number"):
        time_grid(0.0, 1.0, 0.3)


def test_torque_limit_is_respected_and_reported(paper):
    setup = paper.with_changes(final_time=1.0, control={"torque_limit": 20.0}).setups(["ntsm"])[0]
    r = simulate(setup)
    assert np.max(np.abs(r.torque)) <= 20.0
    assert np.max(np.abs(r.torque_cmd)) > 20.0
    assert r.meta["saturated_fraction"] > 0
    from smctrack import compute_metrics

    assert compute_metrics(r)["status"] == "saturated"


def test_divergence_is_detected_with_time():
    """eta h lam (p/q) |eps2|^(p/q-1) >> 2: the sampled loop is unstable and blows up."""
    ctrl = NTSMParams(eta=200.0, kappa=0.0, lam=15.0, switching="sat")
    r = simulate(Setup(controller=ctrl, period=0.01, final_time=10.0, state_bound=1e3))
    assert r.status == "diverged"
    assert r.t_stop is not None and 0 <= r.t_stop < 10.0
    assert np.all(np.isfinite(r.data))
    from smctrack import compute_metrics

    m = compute_metrics(r)
    assert m["status"] == "diverged" and m["iae_u"] is None
    # control: a gentle gain at the same period is stable
    ok = simulate(
        Setup(
            controller=NTSMParams(eta=5.0, kappa=0.0, switching="sat"),
            period=0.01,
            final_time=10.0,
            state_bound=1e3,
        )
    )
    assert ok.status == "ok"


def test_wheel_frame_disturbance_enters_through_B(robot):
    """A wheel-torque pulse equals the reduced pulse Bbar tau_d."""
    base = dict(controller=NTSMParams(switching="sat", boundary_layer=1.0), final_time=2.0)
    wheel = Disturbance(
        frame="wheel", pulses=(Pulse(start=0.5, width=0.5, channel="right", amplitude=3.0),)
    )
    f, t = 3.0 / robot.r, robot.b * 3.0 / robot.r
    red = Disturbance(
        pulses=(
            Pulse(start=0.5, width=0.5, channel="u", amplitude=f),
            Pulse(start=0.5, width=0.5, channel="w", amplitude=t),
        )
    )
    a = simulate(Setup(disturbance=wheel, **base))
    b = simulate(Setup(disturbance=red, **base))
    np.testing.assert_allclose(a.data, b.data, rtol=1e-12, atol=1e-12)
    assert a["dist_f"][600] == pytest.approx(f) and a["dist_f"][400] == 0.0


def test_pulse_is_on_for_start_inclusive_end_exclusive():
    d = Disturbance(pulses=(Pulse(start=9.0, width=2.0, channel="u", amplitude=10.0),))
    v = d.evaluate([8.999, 9.0, 10.999, 11.0])[:, 0]
    np.testing.assert_array_equal(v, [0, 10, 10, 0])


def test_tracking_controller_step_matches_simulator(paper):
    setup = paper.with_changes(final_time=0.01).setups(["tntsm"])[0]
    r = simulate(setup)
    ctrl = TrackingController(setup.controller, setup.kinematic, setup.robot, setup.period)
    state = ctrl.init()
    robot = setup.true_robot
    for k in range(5):
        X = r.data[k, :5]
        c, s = math.cos(X[2]), math.sin(X[2])
        xy_dot = (X[3] * c - robot.d * X[4] * s, X[3] * s + robot.d * X[4] * c)
        out, state = ctrl.step(r.t[k], r.ref[k], X, xy_dot, state)
        np.testing.assert_allclose(out["tau"], r.torque[k], rtol=1e-12)
        np.testing.assert_allclose(out["s"], r.surface[k], rtol=1e-12, atol=1e-15)


def test_same_inputs_same_bits(paper):
    s = paper.with_changes(final_time=1.0).setups(["nftsm"])[0]
    assert np.array_equal(simulate(s).data, simulate(s).data)


def test_result_export_and_reload(paper, tmp_path):
    from smctrack import Result

    r = simulate(paper.with_changes(final_time=0.05).setups(["ntsm"])[0])
    r.save(tmp_path / "r.npz")
    back = Result.load(tmp_path / "r.npz")
    np.testing.assert_array_equal(back.data, r.data)
    assert back.label == "ntsm"
    cols = r.to_columns()
    assert set(("t", "tau_r", "s1", "ref_x", "dhat")) <= set(cols)
    p = r.to_csv(tmp_path / "r.csv")
    lines = p.read_text().splitlines()
    assert len(lines) == r.n + 1 and lines[0].startswith("t,x,y,phi")


def test_bad_setup_values():
    with pytest.raises(ValueError, match="torque_limit"):
        simulate(Setup(torque_limit=-1.0, final_time=0.01))
    with pytest.raises(ValueError, match="initial"):
        simulate(Setup(initial=(0, 0, math.nan, 0, 0), final_time=0.01))


@pytest.mark.parametrize(
    "field, value",
    [
        ("substeps", 0),
        ("torque_limit", 0.0),
        ("torque_limit", -1.0),
        ("initial", (0.0, 0.0, math.nan, 0.0, 0.0)),
        ("initial", (0.0, 0.0, 0.0)),
    ],
)
def test_a_setup_is_checked_when_made_so_batches_get_the_same_checks(field, value):
    """The checks live in Setup: a bad value never reaches a kernel, through simulate or
    simulate_batch (which used to run substeps = 0 with a plant that never moved, and a torque
    limit of -1 N m as a limit of 1 N m, without a word)."""
    from dataclasses import replace

    with pytest.raises(ValueError, match=f"^{field}: "):
        Setup(**{field: value})
    with pytest.raises(ValueError, match=f"^{field}: "):
        replace(Setup(final_time=0.01), **{field: value})


def test_kinematic_baseline_reports_the_torque_the_true_plant_needs():
    """Kinematic only imposes V = V_d; its torque is the one under which the true plant, with
    the disturbance acting, accelerates at V_d' (Mbar V' = Bbar tau + C(V) V + taubar_d)."""
    from smctrack import KinematicOnlyParams, Uncertainty, plant_derivative

    dist = Disturbance(
        pulses=(
            Pulse(start=0.2, width=0.4, channel="u", amplitude=7.0),
            Pulse(start=0.3, width=0.4, channel="w", amplitude=-4.0),
        )
    )
    setup = Setup(
        controller=KinematicOnlyParams(),
        disturbance=dist,
        final_time=1.0,
        uncertainty=Uncertainty(m_c=1.3, I_c=0.8, m_w=1.1),
    )
    r = simulate(setup)
    checked = 0
    for k in (100, 250, 350, 500, 800):
        d = (r["dist_f"][k], r["dist_t"][k])
        checked += d != (0.0, 0.0)
        acc = plant_derivative(r.data[k, :5], r.torque[k], setup.true_robot, d)[3:]
        np.testing.assert_allclose(acc, (r["u_d_dot"][k], r["w_d_dot"][k]), rtol=1e-9, atol=1e-9)
    assert checked == 3  # samples inside the pulses are among them


def test_step_into_equals_step_and_allocates_nothing(paper):
    import itertools
    import tracemalloc

    setup = paper.with_changes(final_time=0.01).setups(["tntsm"])[0]
    r = simulate(setup)
    ctrl = TrackingController(setup.controller, setup.kinematic, setup.robot, setup.period)
    state, bufs = ctrl.init(), ctrl.buffers()
    robot = setup.true_robot
    rows = [np.ascontiguousarray(r.ref[k]) for k in range(5)]
    for k in range(5):
        X = np.ascontiguousarray(r.data[k, :5])
        c, s = math.cos(X[2]), math.sin(X[2])
        xd, yd = X[3] * c - robot.d * X[4] * s, X[3] * s + robot.d * X[4] * c
        out, state = ctrl.step(r.t[k], rows[k], X, (xd, yd), state)
        ctrl.step_into(float(r.t[k]), rows[k], X, xd, yd, bufs)
        np.testing.assert_array_equal(bufs.state, state)
        np.testing.assert_array_equal(bufs.tau, out["tau"])
        np.testing.assert_array_equal(bufs.out["s"], out["s"])
    # a warm step keeps no memory, and what numba's dispatch allocates while it runs (a few
    # hundred bytes for the arguments) is released before it returns: no growth over 1000 steps
    t, row, X = 0.004, rows[4], np.ascontiguousarray(r.data[4, :5])
    ctrl.step_into(t, row, X, 0.1, 0.0, bufs)
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        tracemalloc.reset_peak()
        for _ in itertools.repeat(None, 1000):  # (range would allocate ints > 256)
            ctrl.step_into(t, row, X, 0.1, 0.0, bufs)
        current, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert current == before and peak - before < 1024

"""Metrics against closed-form integrals."""

import math

import numpy as np
import pytest

from smctrack import compute_metrics, simulate
from smctrack.engine.metrics import integral_abs, integral_square_held, rms, total_variation_rate


def test_iae_of_sine_is_four_over_two_pi():
    t = np.linspace(0, 2 * np.pi, 20001)
    assert integral_abs(t, np.sin(t)) == pytest.approx(4.0, rel=1e-7)


def test_held_square_integral_is_exact():
    t = np.linspace(0, 3, 301)
    x = np.where(t < 1, 2.0, -3.0)  # 2 on [0, 1), -3 on [1, 3)
    assert integral_square_held(t, x) == pytest.approx(4 * 1 + 9 * 2, rel=1e-12)


def test_rms_and_total_variation_of_sine():
    t = np.linspace(0, 2 * np.pi, 200001)
    assert rms(t, np.sin(t)) == pytest.approx(1 / math.sqrt(2), rel=1e-8)
    assert total_variation_rate(t, np.sin(t)) == pytest.approx(4 / (2 * np.pi), rel=1e-8)


def test_run_metrics_are_consistent_with_signals(paper):
    r = simulate(paper.with_changes(final_time=2.0).setups(["ntsm"])[0])
    m = compute_metrics(r)
    assert m["status"] == "ok"
    h = r.period
    assert m["isv_r"] == pytest.approx(h * np.sum(r.torque[:-1, 0] ** 2))
    assert m["peak_abs_torque"] == pytest.approx(np.max(np.abs(r.torque[:-1])))
    assert m["final_position_error"] == pytest.approx(np.hypot(r["e1"][-1], r["e2"][-1]))
    assert all(math.isfinite(v) for k, v in m.items() if k != "status")


def test_plot_envelope_keeps_every_bin_extreme():
    from smctrack.output.plots import envelope

    t = np.linspace(0, 30, 30001)
    y = np.sin(t) + 0.05 * (-1.0) ** np.arange(t.size)  # a chattering band around a sine
    te, ye = envelope(t, y, max_points=2000)
    assert te.size <= 2000 + 30001 % 1000 and np.all(np.diff(te) > 0)
    assert ye.max() == y.max() and ye.min() == y.min()
    # the band is kept: the drawn upper and lower envelopes stay 0.1 apart
    w = t.size // 1000
    hi = np.maximum.reduceat(ye, np.arange(0, ye.size, 2))
    lo = np.minimum.reduceat(ye, np.arange(0, ye.size, 2))
    assert np.median(hi - lo) > 0.09 and w > 1
    ts, ys = envelope(t[:100], y[:100])
    assert np.array_equal(ts, t[:100]) and np.array_equal(ys, y[:100])


def _realistic(**changes):
    from smctrack import builtin_scenario

    return builtin_scenario("realistic").with_changes(final_time=0.3, **changes)


def test_torque_limit_bounds_the_command_and_both_peaks_are_reported(paper):
    r = simulate(_realistic().setups(["ntsm"])[0])  # DC motors, 30 N m limit
    m = compute_metrics(r)
    assert m["status"] == "saturated"
    assert m["peak_abs_torque_command"] == pytest.approx(30.0, rel=1e-12)
    assert m["peak_abs_torque"] > 30.0  # the motor current overshoots the command
    # without a motor the applied torque is the (limited) command
    plain = compute_metrics(
        simulate(
            paper.with_changes(final_time=0.3, control={"torque_limit": 20.0}).setups(["ntsm"])[0]
        )
    )
    assert plain["peak_abs_torque_command"] == plain["peak_abs_torque"] == pytest.approx(20.0)


@pytest.mark.parametrize(
    "limit,needle",
    [
        (
            30.0,
            "hit the torque limit (30 N m) during the run (control.torque_limit bounds the "
            "commanded torque: peak commanded 30 N m, peak applied 30.",
        ),
        (None, "the motor voltage reached motor.v_max (24 V) during the run"),
    ],
)
def test_cli_says_which_limit_a_saturated_run_hit(tmp_path, limit, needle):
    from click.testing import CliRunner

    from smctrack import dump_scenario
    from smctrack.cli import main

    f = tmp_path / "s.toml"
    f.write_text(dump_scenario(_realistic(control={"torque_limit": limit})))
    res = CliRunner().invoke(
        main, ["simulate", str(f), "--out", str(tmp_path / "o"), "--no-figures"]
    )
    assert res.exit_code == 0, res.output
    assert f"warning: ntsm: {needle}" in res.output

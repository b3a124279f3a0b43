"""Metrics against closed-form integrals."""

import math

import numpy as np
import pytest

from smctrack import compute_metrics, simulate
from smctrack.metrics import integral_abs, integral_square_held, rms, total_variation_rate


def test_iae_of_sine_is_four_over_two_pi():
    t = np.linspace(0, 2 * np.pi, 20001)
    assert integral_abs(t, np.sin(t)) == pytest.approx(4.0, rel=1e-7)


def test_held_square_integral_is_exact():
    t = np.linspace(0, 3, 301)
    x = np.where(t < 1, 2.0, -3.0)        # 2 on [0, 1), -3 on [1, 3)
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

"""The transient / steady-state helpers of smctrack.engine.metrics on signals with known answers."""

import math

import numpy as np
import pytest

from smctrack.engine.metrics import rms_after, time_to_reach


def test_time_to_reach_an_exponential_decay():
    t = np.linspace(0.0, 10.0, 100_001)
    e = 0.5 * np.exp(-t)  # within 5 cm from ln(10) s on
    assert time_to_reach(t, e, 0.05) == pytest.approx(math.log(10.0), abs=1e-4)
    assert time_to_reach(t, e, 0.05, stay=True) == pytest.approx(math.log(10.0), abs=1e-4)
    assert time_to_reach(t, e, 1e-9) is None


def test_time_to_reach_and_stay_differ_when_the_error_leaves_again():
    t = np.arange(6.0)
    e = np.array([0.3, 0.01, 0.2, 0.02, 0.01, 0.0])
    assert time_to_reach(t, e, 0.05) == 1.0
    assert time_to_reach(t, e, 0.05, stay=True) == 3.0
    assert time_to_reach(t, np.array([0, 0, 0, 0, 0, 1.0]), 0.05, stay=True) is None


def test_rms_after_a_settling_time():
    t = np.linspace(0.0, 2.0, 200_001)
    assert rms_after(t, np.full(t.size, 0.3), 0.5) == pytest.approx(0.3)
    # x = t on [1, 2]: sqrt(integral t^2 dt / 1) = sqrt(7 / 3)
    assert rms_after(t, t, 1.0) == pytest.approx(math.sqrt(7 / 3), rel=1e-8)
    assert rms_after(t, t, 5.0) is None


def test_on_a_run_the_steady_state_error_is_below_the_whole_runs():
    import smctrack as st
    from smctrack.studies.reproduce import builtin_scenario

    r = st.simulate(builtin_scenario("paper").setups(["ntsm"])[0])  # 30 s, errors settle
    steady = rms_after(r.t, r.position_error, 20.0)
    whole = st.compute_metrics(r)["rms_position_error"]
    assert steady is not None and steady < 0.25 * whole
    reach = time_to_reach(r.t, r.position_error, 0.05)
    assert reach is not None and 0 < reach < 30.0
    assert r.position_error[r.t < reach].min() > 0.05

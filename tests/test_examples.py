"""The scripts in examples/ run and do what their docstrings say."""

import importlib.util
from pathlib import Path

import numpy as np

import smctrack as st

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_realtime_loop_reproduces_simulate():
    """The fixed-rate loop (step_into + an external RK4 plant) is the simulator's closed loop."""
    res = _load("realtime_loop").run(final_time=0.3, wait=False)
    ref = st.simulate(res["setup"])
    np.testing.assert_allclose(res["pose"], ref.data[:, :5], rtol=0, atol=1e-12)
    assert res["samples"] == ref.n and res["late"] == 0

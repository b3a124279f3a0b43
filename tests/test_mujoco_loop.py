"""The MuJoCo plant's compiled closed loop (simulate_mujoco._mj_loop, MuJoCo's C library called
from numba) against its reference, the Python loop: the same results bit for bit, the fallback
where the library cannot be opened, the engine's warnings and errors."""

import ctypes
import dataclasses
from typing import Literal

import numpy as np
import pytest
from numba import njit
from pydantic import Field

import smctrack as st
from smctrack.engine import simulate_mujoco as pm

mujoco = pytest.importorskip("mujoco")

LABELS = ["ntsm", "nftsm", "tntsm", "ctc", "lsmc", "sta"]


def _setup(label, final_time=0.6, **changes):
    """realistic (DC motors, noise, 30 N m limits) on the engine, with a disturbance pulse."""
    sc = st.builtin_scenario("realistic").with_changes(final_time=final_time)
    s = sc.setups([label])[0]
    pulse = st.Pulse(start=0.2, width=0.2, channel="w", amplitude=5.0)
    s = dataclasses.replace(
        s, plant=st.PlantParams(kind="mujoco"), disturbance=st.Disturbance(pulses=(pulse,))
    )
    return dataclasses.replace(s, **changes)


def _both(s):
    ref = s.reference_samples()
    return pm.simulate_mujoco(s, ref), pm.simulate_mujoco(s, ref, compiled=False)


def _assert_same(a, b):
    assert a.status == b.status and a.t_stop == b.t_stop
    np.testing.assert_array_equal(a.data, b.data)
    assert a.meta == b.meta


@pytest.mark.parametrize("label", LABELS)
def test_compiled_loop_equals_the_python_loop_bit_for_bit(label):
    s = _setup(label)
    assert s.motor is not None and s.noise is not None
    a, b = _both(s)
    assert a.status != "diverged" and np.any(a["dist_t"]) and np.any(a["i_r"])
    _assert_same(a, b)


def test_compiled_loop_with_held_torques_equals_the_python_loop():
    # no motor, no disturbance: the torques are held over the period (one mj_step(nstep) call
    # in the Python loop, a loop of mj_step in the compiled one)
    s = _setup("ctc", motor=None, noise=None, disturbance=st.Disturbance())
    _assert_same(*_both(s))


def test_a_run_that_stops_stops_at_the_same_sample_with_the_same_reason():
    sc = st.builtin_scenario("paper").with_changes(final_time=0.5, plant={"kind": "mujoco"})
    a, b = _both(sc.setups(["ntsm"])[0])
    assert a.status == "diverged" and a.meta["diverged_reason"].startswith("a wheel spins at")
    _assert_same(a, b)


def test_without_the_library_the_python_loop_runs(monkeypatch):
    s = _setup("sta", final_time=0.3)
    a = st.simulate(s)
    monkeypatch.setattr(pm, "_engine_library", lambda mujoco: None)
    _assert_same(st.simulate(s), a)


def test_the_library_opened_is_the_one_the_bindings_use():
    lib = pm._engine_library(pm._mujoco())
    assert lib is not None
    slot = ctypes.c_void_p.in_dll(lib, "mju_user_warning")
    before = mujoco.get_mju_user_warning()
    try:
        mujoco.set_mju_user_warning(None)
        assert slot.value is None
        mujoco.set_mju_user_warning(lambda msg: None)
        assert slot.value is not None  # the bindings' setting is seen through this handle
    finally:
        mujoco.set_mju_user_warning(before)


def test_the_engines_warnings_come_as_python_warnings_and_restore_the_handlers(tmp_path):
    s = _setup("ctc", final_time=0.5, motor=None)
    s = dataclasses.replace(
        s,
        plant=s.plant.model_copy(update={"timestep": 0.01, "contact_timeconst": 0.02}),
        period=0.01,
        disturbance=st.Disturbance(
            frame="wheel",
            pulses=(st.Pulse(start=0.1, width=0.1, channel="right", amplitude=1e12),),
        ),
    )
    lib = pm._engine_library(pm._mujoco())
    slots = [ctypes.c_void_p.in_dll(lib, n) for n in ("mju_user_error", "mju_user_warning")]
    before = [x.value for x in slots]
    with pytest.warns(RuntimeWarning, match="MuJoCo: Nan, Inf or huge value in Q"):
        a = pm.simulate_mujoco(s, s.reference_samples())
    assert [x.value for x in slots] == before
    with pytest.warns(RuntimeWarning, match="MuJoCo: Nan, Inf or huge value in Q"):
        b = pm.simulate_mujoco(s, s.reference_samples(), compiled=False)
    assert a.meta["diverged_reason"].startswith("the engine found its state unstable")
    _assert_same(a, b)


def test_an_engine_error_in_the_loop_ends_as_diverged_with_its_reason(monkeypatch):
    """MuJoCo's mju_error inside the compiled loop (here raised by a wrapped mj_step at t = 0.2
    s) stops the run as ``diverged`` with MuJoCo's message, as the Python loop does with the
    bindings' FatalError; no MUJOCO_LOG.TXT, no exit."""
    s = _setup("ctc", final_time=0.5)
    lib = pm._engine_library(pm._mujoco())
    real = pm._engine_library
    t_error = 0.2  # the engine's clock starts at 0 after settling
    step_proto = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_void_p)
    datas: list = []

    def step(m, d):
        lib.mj_step(m, d)
        if datas[-1].time > t_error:
            lib.mju_error(b"injected engine error")

    wrapped = step_proto(step)

    class Lib:
        mj_step = wrapped

        def __getattr__(self, name):
            return getattr(lib, name)

    settled = pm.settled

    def keep(*a):
        datas.append(settled(*a))
        return datas[-1]

    monkeypatch.setattr(pm, "settled", keep)
    monkeypatch.setattr(pm, "_engine_library", lambda mj: Lib() if real(mj) else None)
    a = pm.simulate_mujoco(s, s.reference_samples())

    py_step = mujoco.mj_step

    def failing(m, d, nstep=1):
        py_step(m, d, nstep)
        if d is datas[-1] and d.time > t_error:  # not while settling
            raise mujoco.FatalError("injected engine error")

    monkeypatch.setattr(mujoco, "mj_step", failing)
    b = pm.simulate_mujoco(s, s.reference_samples(), compiled=False)
    assert a.status == "diverged" and a.t_stop == pytest.approx(0.2, abs=2e-3)
    assert a.meta["diverged_reason"] == "the engine stopped with an error (injected engine error)"
    _assert_same(a, b)


# a registered law (CTC written anew, as in test_registry) runs in the relinked compiled loop
N_PD = 17


class PDMjParams(st.LawParams):
    """PD law on the integrated velocity error (test only)."""

    kind: Literal["pd_mj"] = "pd_mj"
    kp: float = Field(100.0, gt=0, allow_inf_nan=False)
    kd: float = Field(20.0, gt=0, allow_inf_nan=False)

    def as_array(self) -> np.ndarray:
        g = np.zeros(N_PD)
        g[0], g[N_PD - 1] = self.kp, self.kd
        return g


@njit
def _pd_channel(g, t, h, eps1, eps2, s0, z):
    kp, kd = g[0], g[N_PD - 1]
    return eps2 + (kp / kd) * eps1, kd * eps2 + kp * eps1, z


def test_a_registered_law_runs_in_the_compiled_loop():
    st.register_law(PDMjParams, _pd_channel, title="PD", equations="test law", color="#000")
    try:
        s = dataclasses.replace(_setup("ctc", final_time=0.3), controller=PDMjParams())
        _assert_same(*_both(s))
    finally:
        st.unregister_law("pd_mj")

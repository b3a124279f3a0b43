"""Where Python enters a compiled kernel, arrays of the wrong shape, dtype or layout are
rejected with one ValueError naming the argument and the expected shape (the kernels index
without bounds checks: a short array would be read past its end)."""

import dataclasses

import numpy as np
import pytest

import smctrack as st
from smctrack.control.smc import NTSMParams, surface_and_term
from smctrack.engine.batch import batch_arrays, run_batch_arrays
from smctrack.engine.result import SIGNAL_COLUMNS
from smctrack.engine.simulate import check_loop_arrays
from smctrack.kernel.shapes import check_array, float_vector
from smctrack.model.robot import RobotParams


def test_check_array_names_the_argument_and_the_expected_shape():
    dims = check_array("t", np.zeros(4), ("n",))
    assert dims == {"n": 4}
    check_array("ref", np.zeros((4, 11)), ("n", 11), dims)
    with pytest.raises(
        ValueError,
        match=r"^ref: expected a C-contiguous float64 array of shape "
        r"\(4, 11\), got shape \(3, 11\)$",
    ):
        check_array("ref", np.zeros((3, 11)), ("n", 11), dims)
    with pytest.raises(ValueError, match=r"^p: .* shape \(10,\), got shape \(6,\)$"):
        check_array("p", np.zeros(6), (10,))
    with pytest.raises(ValueError, match=r"^p: .* shape \(10,\), got shape \(10, 1\)$"):
        check_array("p", np.zeros((10, 1)), (10,))
    with pytest.raises(ValueError, match=r"^p: .*, got dtype int64$"):
        check_array("p", np.zeros(10, dtype=np.int64), (10,))
    with pytest.raises(ValueError, match=r"^p: .*, got a non-contiguous array$"):
        check_array("p", np.zeros(20)[::2], (10,))
    with pytest.raises(ValueError, match=r"^p: .*, got list$"):
        check_array("p", [0.0] * 10, (10,))
    assert float_vector("x", [1, 2], 2).dtype == np.float64
    with pytest.raises(ValueError, match=r"^x: expected 2 numbers"):
        float_vector("x", ["a", 2], 2)


def _loop_arrays(setup):
    t = setup.grid()
    return {
        "x0": np.r_[np.asarray(setup.initial, dtype=float), 0.0, 0.0],
        "t": t,
        "ref": setup.reference_samples(t).kernel_rows,
        "truep": setup.true_robot.as_array(),
        "nomp": setup.robot.as_array(),
        "kin": setup.kinematic.as_array(),
        "g": setup.controller.as_array(),
        "pulses": setup.disturbance.as_array(),
        "motor": np.zeros(8),
        "noise": np.zeros((0, 5)),
        "out": np.empty((t.size, len(SIGNAL_COLUMNS))),
    }


@pytest.mark.parametrize(
    ("name", "bad", "message"),
    [
        ("truep", np.zeros(6), r"truep: .* shape \(10,\), got shape \(6,\)"),
        ("x0", np.zeros(5), r"x0: .* shape \(7,\), got shape \(5,\)"),
        ("ref", np.zeros((11, 11)), r"ref: .* shape \(101, 11\), got shape \(11, 11\)"),
        ("g", np.zeros(15), r"g: .* shape \(16,\), got shape \(15,\)"),
        ("motor", np.zeros(8, dtype=np.float32), r"motor: .*, got dtype float32"),
        ("pulses", np.zeros((2, 3)), r"pulses: .* shape \(p, 4\), got shape \(2, 3\)"),
        ("noise", np.zeros((5, 5)), r"noise: expected shape \(0, 5\) or \(101, 5\)"),
        ("out", np.zeros((101, 3)), r"out: .* shape \(101, 34\), got shape \(101, 3\)"),
    ],
)
def test_closed_loop_arrays_are_checked(name, bad, message):
    a = _loop_arrays(st.Setup(final_time=0.1))
    check_loop_arrays(a)
    with pytest.raises(ValueError, match=message):
        check_loop_arrays({**a, name: bad})


def test_simulate_checks_before_the_kernel_runs(monkeypatch):
    """A parameter layout that drifts from the kernel's (here a robot array missing its
    reciprocals) is an error, not a run on whatever memory follows the array."""
    monkeypatch.setattr(RobotParams, "as_array", lambda self: np.ones(6))
    with pytest.raises(ValueError, match=r"truep: .* shape \(10,\), got shape \(6,\)"):
        st.simulate(st.Setup(final_time=0.1))
    with pytest.raises(ValueError, match=r"params: .* shape \(10,\), got shape \(6,\)"):
        st.rk4_plant([0.0] * 5, np.zeros((2, 2)), [0.0, 0.1, 0.2], RobotParams())


@pytest.mark.parametrize("layout", ["soa", "per-run"])
@pytest.mark.parametrize(
    ("name", "bad", "message"),
    [
        (
            "truep",
            lambda a: a["truep"][:, :6].copy(),
            r"truep: .* shape \(3, 10\), got shape \(3, 6\)",
        ),
        ("kin", lambda a: a["kin"][:2].copy(), r"kin: .* shape \(3, 6\), got shape \(2, 6\)"),
        (
            "t",
            lambda a: a["t"][:-1].copy(),
            r"ref: .* shape \(m, 100, 11\), got shape \(1, 101, 11\)",
        ),
        (
            "ref",
            lambda a: np.zeros((2, 101, 11)),
            r"ref: expected shape \(1, 101, 11\) or \(3, 101",
        ),
        ("noise", lambda a: np.zeros((1, 7, 5)), r"noise: expected shape \(1 or 3, 0 or 101, 5\)"),
        (
            "motor",
            lambda a: np.asfortranarray(a["motor"]),
            r"motor: .*, got a non-contiguous array",
        ),
        ("pulses", lambda a: a["pulses"][:, :, :3].copy(), r"pulses: .* \(3, p, 4\), got shape"),
        ("tau_max", lambda a: np.zeros(3, dtype=np.int64), r"tau_max: .*, got dtype int64"),
    ],
)
def test_batch_arrays_are_checked(layout, name, bad, message):
    base = st.Setup(final_time=0.1)
    setups = [dataclasses.replace(base, uncertainty=st.Uncertainty(m_c=f)) for f in (0.9, 1, 1.1)]
    a = batch_arrays(setups)
    with pytest.raises(ValueError, match=message):
        run_batch_arrays({**a, name: bad(a)}, layout)


def test_batch_output_and_empty_batches_are_checked():
    from smctrack.engine.soa import check_batch_arrays

    a = batch_arrays([st.Setup(final_time=0.1)])
    check_batch_arrays(a, np.empty((1, 14)))
    with pytest.raises(ValueError, match=r"out: .* shape \(1, 14\), got shape \(2, 14\)"):
        check_batch_arrays(a, np.empty((2, 14)))
    empty = {
        k: (v[:0] if k in ("x0", "truep", "nomp", "kin", "g", "pulses", "tau_max", "motor") else v)
        for k, v in a.items()
    }
    with pytest.raises(ValueError, match=r"x0: expected shape \(R, 7\) with R >= 1"):
        check_batch_arrays(empty, np.empty((0, 14)))


def test_python_helpers_check_their_vectors(robot):
    with pytest.raises(ValueError, match=r"state0: .* shape \(5,\), got shape \(3,\)"):
        st.rk4_plant([0.0, 0.0, 0.0], np.zeros((2, 2)), [0.0, 0.1, 0.2], robot)
    with pytest.raises(ValueError, match=r"torques: .* shape \(2, 2\), got shape \(4,\)"):
        st.rk4_plant([0.0] * 5, np.zeros(4), [0.0, 0.1, 0.2], robot)
    with pytest.raises(ValueError, match=r"torque: .* shape \(2,\), got shape \(3,\)"):
        st.plant_derivative([0.0] * 5, [1.0, 2.0, 3.0], robot)
    with pytest.raises(ValueError, match=r"disturbance: .* shape \(2,\), got shape \(1,\)"):
        st.plant_derivative([0.0] * 5, [1.0, 2.0], robot, disturbance=[1.0])
    row = st.reference_robot(st.Sinusoid(), np.array([0.0, 1e-3]), d=0.3).data[0]
    with pytest.raises(ValueError, match=r"ref_row: .* shape \(9,\), got shape \(5,\)"):
        st.kinematic_law(row[:5], [0.0] * 5, 0.0, 0.0, 0.0, st.KinematicGains())
    with pytest.raises(ValueError, match=r"state: .* shape \(5,\), got shape \(3,\)"):
        st.kinematic_law(row, [0.0] * 3, 0.0, 0.0, 0.0, st.KinematicGains())


def test_tracking_controller_step_checks_its_arguments(robot):
    ctrl = st.TrackingController(NTSMParams(), st.KinematicGains(), robot, period=1e-3)
    row = st.reference_robot(st.Sinusoid(), np.array([0.0, 1e-3]), d=0.3).data[0]
    meas, state = [0.0, 0.0, 1.0, 0.0, 0.0], ctrl.init()
    out, nxt = ctrl.step(0.0, row, meas, [0.0, 0.0], state)
    assert out["tau"].shape == (2,) and nxt.shape == state.shape
    with pytest.raises(ValueError, match=r"ref_row: .* shape \(9,\), got shape \(5,\)"):
        ctrl.step(0.0, row[:5], meas, [0.0, 0.0], state)
    with pytest.raises(ValueError, match=r"state_meas: .* shape \(5,\), got shape \(3,\)"):
        ctrl.step(0.0, row, meas[:3], [0.0, 0.0], state)
    with pytest.raises(ValueError, match=r"xy_dot: .* shape \(2,\), got shape \(1,\)"):
        ctrl.step(0.0, row, meas, [0.0], state)
    with pytest.raises(ValueError, match=r"state: .* shape \(8,\), got shape \(7,\)"):
        ctrl.step(0.0, row, meas, [0.0, 0.0], state[:7])


def test_parameter_layouts_are_checked_where_they_enter(monkeypatch, robot):
    monkeypatch.setattr(NTSMParams, "as_array", lambda self: np.zeros(15))
    with pytest.raises(ValueError, match=r"dynamic: .* shape \(16,\), got shape \(15,\)"):
        st.TrackingController(NTSMParams(), st.KinematicGains(), robot, period=1e-3)
    with pytest.raises(ValueError, match=r"params: .* shape \(16,\), got shape \(15,\)"):
        surface_and_term(NTSMParams(), 0.0, 0.1, 0.1)
    monkeypatch.setattr(st.Disturbance, "as_array", lambda self: np.zeros((1, 3)))
    with pytest.raises(ValueError, match=r"pulses: .* shape \(p, 4\), got shape \(1, 3\)"):
        st.Disturbance().evaluate([0.0])


def test_bounds_checks_are_compiled_in_under_numba_boundscheck():
    """In the NUMBA_BOUNDSCHECK=1 run (make test-bounds) the package's kernels really are
    compiled with bounds checks (not loaded from a cache of unchecked code): an index past the
    end raises IndexError."""
    from numba import njit
    from numba.core import config

    from smctrack.engine.simulate import _rk4_plant_run
    from smctrack.kernel import jitcache

    if not config.BOUNDSCHECK:
        pytest.skip("runs under NUMBA_BOUNDSCHECK=1 (make test-bounds)")

    @njit
    def past_the_end(a):
        return a[a.shape[0]]

    with pytest.raises(IndexError):
        past_the_end(np.zeros(3))
    assert jitcache.cache_dir().name.endswith("-boundscheck")
    t = np.array([0.0, 0.1])
    with pytest.raises(IndexError):  # x0 has 3 of the 5 values the kernel reads
        _rk4_plant_run(
            np.zeros(3), np.zeros((1, 2)), t, 1, RobotParams().as_array(), np.zeros((0, 4)), 0
        )

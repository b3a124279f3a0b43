"""The named kernel layouts (smctrack.kernel.layouts): one definition of every vector the
kernels read or write, converters generated from the field lists."""

import inspect

import numpy as np
import pytest

import smctrack as st
from smctrack.engine.result import SIGNAL_COLUMNS
from smctrack.kernel import layouts as L
from smctrack.kernel.jit import python_callable
from smctrack.kernel.purepy import pure_python
from smctrack.model.reference import REF_COLUMNS


@pytest.mark.parametrize("name", sorted(L.LAYOUTS))
def test_pack_and_gather_keep_every_field_in_order(name):
    """Compiled and plain: pack(a) holds a[i] as field i; gather reads its fields LANES apart,
    from its own lane only."""
    lay = L.LAYOUTS[name]
    a = np.arange(lay.size, dtype=float) * 1.5 + 0.25
    packed = python_callable(lay.pack)(a)
    assert type(packed) is lay.tuple and packed == tuple(a)
    assert pure_python(lay.pack)(a) == tuple(a)
    assert lay.of(a) == tuple(a) and type(lay.of(a)) is lay.tuple
    W = np.arange((lay.size + 3) * L.LANES, dtype=float)
    row, lane = 2, 5
    want = tuple(W[(row + j) * L.LANES + lane] for j in range(lay.size))
    assert python_callable(lay.gather)(W, row, lane) == want
    assert pure_python(lay.gather)(W, row, lane) == want
    assert lay.zero == (0.0,) * lay.size
    # the namedtuple classes are module attributes under their own names (numba pickles them)
    assert getattr(L, lay.name) is lay.tuple


def test_tuple_packer_and_gatherer_for_vectors_without_names():
    a = np.linspace(0.0, 1.0, 16)
    assert python_callable(L.tuple_packer(16))(a) == tuple(a)
    W = np.arange(20 * L.LANES, dtype=float)
    assert python_callable(L.tuple_gatherer(3))(W, 4, 1) == tuple(W[[65, 81, 97]])


def test_pack_reads_past_no_end_under_numba_boundscheck():
    """In the NUMBA_BOUNDSCHECK=1 run (make test-bounds) the converters check their reads too."""
    from numba.core import config

    if not config.BOUNDSCHECK:
        pytest.skip("runs under NUMBA_BOUNDSCHECK=1 (make test-bounds)")
    with pytest.raises(IndexError):
        python_callable(L.ROBOT.pack)(np.zeros(6))
    with pytest.raises(IndexError):
        python_callable(L.STATE.gather)(np.zeros(L.LANES * 6), 0, 3)


def test_layouts_reject_arrays_of_another_length():
    with pytest.raises(ValueError, match=r"^Robot: expected 10 values, got shape \(6,\)$"):
        L.ROBOT.of(np.zeros(6))


def test_every_field_has_a_doc_and_the_sizes_are_derived():
    for lay in L.LAYOUTS.values():
        assert len(lay) == len(lay.fields) == len(lay.docs)
        assert all(lay.docs[f] for f in lay.fields), lay.name
    assert L.REF_ROW.fields[: L.REFERENCE.size] == L.REFERENCE.fields
    assert REF_COLUMNS == L.REFERENCE.fields
    assert L.SIGNALS.fields == SIGNAL_COLUMNS
    assert L.BATCH_ROW.fields[:8] == st.METRIC_KEYS
    assert L.STEP.span("u_d", "w_d") == slice(3, 5)
    offsets = L.WORK.offset
    assert list(offsets.values()) == sorted(offsets.values()) and offsets["x"] == 0
    assert L.WORK.rows == sum(n for _, n in L.WORK.blocks)
    assert L.WORK.offsets().ref == offsets["ref"]


def test_python_models_write_their_layouts_by_name():
    robot = st.RobotParams(b=0.5, r=0.1, d=0.2)
    p = robot.layout()
    assert (p.b, p.r, p.d, p.inv_r, p.inv_b) == (0.5, 0.1, 0.2, 10.0, 2.0)
    assert (p.mbar, p.ibar, p.mcd) == (robot.mbar, robot.Ibar, robot.m_c * robot.d)
    kin = L.KIN_GAINS.of(st.KinematicGains(k1=0.3, k2=0.4, dhat0=0.1, dhat_max=0.5).as_array())
    assert (kin.k1, kin.k2, kin.dhat0, kin.dhat_min, kin.dhat_max) == (0.3, 0.4, 0.1, -np.inf, 0.5)
    motor = L.MOTOR.of(st.MotorParams(Ra=0.4, N=20.0, v_max=36.0).as_array())
    assert (motor.on, motor.ra, motor.gear, motor.v_max) == (1.0, 0.4, 20.0, 36.0)


def test_result_views_read_the_named_columns():
    r = st.simulate(st.Setup(final_time=0.05, torque_limit=5.0))
    for view, names in [
        (r.pose, ("x", "y", "phi")),
        (r.velocity, ("u", "w")),
        (r.velocity_cmd, ("u_d", "w_d")),
        (r.torque, ("tau_r", "tau_l")),
        (r.torque_cmd, ("tau_r_cmd", "tau_l_cmd")),
        (r.surface, ("s1", "s2")),
    ]:
        np.testing.assert_array_equal(view, np.column_stack([r[n] for n in names]))
    assert np.any(r["tau_r_cmd"] != r["tau_r"])  # the limit acts: the two views differ


def test_controller_step_output_reads_the_named_signals():
    ctrl = st.TrackingController(st.NTSMParams(), st.KinematicGains(), st.RobotParams(), 1e-3)
    ref = st.reference_robot(st.Sinusoid(), np.array([0.0, 1e-3]), d=0.3)
    law = st.kinematic_law(
        ref.data[0], [0.0, 0.0, 1.0, 0.1, 0.0], 0.1, 0.0, 0.0, st.KinematicGains()
    )
    out, state = ctrl.step(0.0, ref.data[0], [0.0, 0.0, 1.0, 0.1, 0.0], [0.1, 0.0], ctrl.init())
    np.testing.assert_array_equal(out["e"], law["e"])
    np.testing.assert_array_equal(out["vd"], law["vd"])
    np.testing.assert_array_equal(out["vd_dot"], law["vd_dot"])
    assert out["dhat"] == 0.0 and state.shape == (L.CSTATE.size + 1,) and state[-1] == 0.0
    bufs = ctrl.buffers()
    ctrl.step_into(0.0, ref.data[0], np.array([0.0, 0.0, 1.0, 0.1, 0.0]), 0.1, 0.0, bufs)
    np.testing.assert_array_equal(bufs.tau, out["tau"])
    np.testing.assert_array_equal(bufs.state, state)


def test_soa_constants_name_the_literal_arguments():
    """The specialisation keys of the SoA kernel follow its signature (no literal positions)."""
    from smctrack.engine.soa import _soa_block, soa_constants

    params = list(inspect.signature(_soa_block.py_func).parameters)
    got = soa_constants(kind=3, frame=1, motor_on=True, switch=2)
    assert {params[i]: v for i, v in got.items()} == {
        "kind": 3,
        "frame": 1,
        "motor_on": True,
        "switch": 2,
    }

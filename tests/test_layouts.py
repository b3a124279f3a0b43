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


def test_the_mujoco_layouts_name_the_generated_models_arrays():
    """MJ_QPOS, MJ_QVEL, MJ_CTRL and MJ_XFRC against the compiled MJCF: the free joint's
    position and quaternion, its velocities and the hinges where the layouts say, the actuators
    in their order; a pose written by name is the one MuJoCo computes, and _measure reads it."""
    mujoco = pytest.importorskip("mujoco")
    from smctrack.engine import simulate_mujoco as pm

    robot = st.RobotParams()
    model = pm.build_model(robot, st.PlantParams(kind="mujoco"))
    assert (model.nq, model.nv, model.nu) == (L.MJ_QPOS.size, L.MJ_QVEL.size, L.MJ_CTRL.size)
    root = model.joint("root")
    assert root.type[0] == mujoco.mjtJoint.mjJNT_FREE
    q0, v0 = int(root.qposadr[0]), int(root.dofadr[0])
    # MuJoCo's free joint: position (3), then the quaternion (w, x, y, z); velocity: linear (3),
    # then angular
    assert L.MJ_QPOS.span("x", "z") == slice(q0, q0 + 3)
    assert L.MJ_QPOS.span("qw", "qz") == slice(q0 + 3, q0 + 7)
    assert L.MJ_QVEL.span("vx", "vz") == slice(v0, v0 + 3)
    assert L.MJ_QVEL.span("wx", "wz") == slice(v0 + 3, v0 + 6)
    for side in "rl":
        hinge = model.joint(f"hinge_{side}")
        assert hinge.type[0] == mujoco.mjtJoint.mjJNT_HINGE
        assert int(hinge.qposadr[0]) == L.MJ_QPOS[f"hinge_{side}"]
        assert int(hinge.dofadr[0]) == L.MJ_QVEL[f"hinge_{side}"]
        act = model.actuator(f"tau_{side}")
        assert act.id == L.MJ_CTRL[f"tau_{side}"] and act.trnid[0] == hinge.id
    bad = ("mjWARN_BADQPOS", "mjWARN_BADQVEL", "mjWARN_BADQACC")
    assert pm.BAD_STATE_WARNINGS == tuple(int(getattr(mujoco.mjtWarning, w)) for w in bad)

    # a start pose written by name: MuJoCo's own body pose and velocities agree
    data = mujoco.MjData(model)
    phi, u, w = 0.7, 0.3, 0.2
    pm._set_start(data, (1.0, 2.0, phi, u, w), robot)
    mujoco.mj_forward(model, data)
    chassis = model.body("chassis").id
    quat = data.qpos[L.MJ_QPOS.span("qw", "qz")]
    np.testing.assert_array_equal(data.xquat[chassis], quat)
    np.testing.assert_allclose(quat, [np.cos(phi / 2), 0.0, 0.0, np.sin(phi / 2)])
    m = pm._measure(data.qpos, data.qvel, robot.layout())
    assert type(m) is L.MJ_STATE.tuple
    # the tracked point is the chassis' centre of mass (its inertial frame, d ahead)
    np.testing.assert_allclose((m.x, m.y), (1.0, 2.0), atol=1e-12)
    np.testing.assert_allclose((m.x, m.y), data.xipos[chassis][:2], atol=1e-12)
    assert (m.phi, m.u, m.w, m.upz, m.z) == pytest.approx((phi, u, w, 1.0, robot.r))
    assert (m.slip_r, m.slip_l) == pytest.approx((0.0, 0.0), abs=1e-12)  # rolls
    vel = np.empty(6)  # the chassis' (angular, linear) velocity at its centre, world frame
    mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, chassis, vel, 0)
    c, s, d = np.cos(phi), np.sin(phi), robot.d
    np.testing.assert_allclose(vel, [0, 0, w, u * c - d * w * s, u * s + d * w * c, 0], atol=1e-12)

    # the loop's inputs land in the actuators and the chassis' force/torque slots by name
    sched = np.zeros((1, L.MJ_INPUT.size))
    for f, v in {"tau_r": 1.0, "tau_l": 2.0, "fx": 3.0, "fy": 4.0, "tz": 5.0}.items():
        sched[0, L.MJ_INPUT[f]] = v
    xfrc = data.xfrc_applied[chassis]
    pm._apply(sched, 0, data.ctrl, xfrc)
    assert data.ctrl[model.actuator("tau_r").id] == 1.0
    assert data.ctrl[model.actuator("tau_l").id] == 2.0
    np.testing.assert_array_equal(xfrc, [3.0, 4.0, 0.0, 0.0, 0.0, 5.0])
    # MuJoCo reads the row as force, then torque: lifted, no gravity, at rest, no torques
    model.opt.gravity[:] = 0.0
    pm._set_start(data, (0.0, 0.0, 0.0, 0.0, 0.0), robot)
    data.qpos[L.MJ_QPOS["z"]] = 1.0
    data.ctrl[:] = 0.0
    for f in ("fx", "tz"):
        xfrc[:] = 0.0
        xfrc[L.MJ_XFRC[f]] = 1.0
        mujoco.mj_forward(model, data)
        acc = data.qacc
        if f == "fx":  # along the chassis' x axis through its centre: no turn
            assert acc[L.MJ_QVEL["vx"]] > 0.0
            assert np.abs(acc[L.MJ_QVEL.span("wx", "wz")]).max() < 1e-12
        else:
            assert acc[L.MJ_QVEL["wz"]] > 0.0
            assert np.abs(acc[L.MJ_QVEL.span("wx", "wy")]).max() < 1e-12


def test_the_kernels_take_bundles_not_long_argument_lists():
    """No compiled function of the closed loops (reduced and MuJoCo), the batch kernels and the
    numba base takes more than 10 arguments: longer lists travel as named bundles."""
    import importlib

    from numba.core.registry import CPUDispatcher

    names = [
        "engine.simulate",
        "engine.simulate_mujoco",
        "control.controller",
        "control.smc",
        "model.robot",
    ]
    names += [f"engine.{m}" for m in ("batch", "soa", "fastmath", "records")]
    names += [f"kernel.{m}" for m in ("layouts", "vmath", "tuples")]
    long = {}
    for name in names:
        module = importlib.import_module(f"smctrack.{name}")
        for attr, obj in vars(module).items():
            if isinstance(obj, CPUDispatcher) and obj.py_func.__module__ == module.__name__:
                n = obj.py_func.__code__.co_argcount
                if n > 10:
                    long[f"{name}.{attr}"] = n
    assert long == {}

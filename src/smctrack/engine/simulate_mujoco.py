"""A second plant: the robot as rigid bodies with wheel contacts in MuJoCo (``[plant]``).

The MJCF is generated from the true plant's parameters (nominal robot x uncertainty factors):
a chassis on a free joint (its frame at the axle midpoint, its centre of mass m_c with yaw
inertia I_c at the tracked point P_c, d ahead), two wheel bodies (m_w; I_w about the axle, I_m
about a diameter) at +-b on torque-driven hinges with a sphere of radius r as the collision geom
(one contact point each: a cylinder's several contact points resist yaw like a skid), a caster
sphere (frictionless by default: ``condim="1"`` with ``priority="1"``, so that it does not inherit
the floor's friction) and a floor plane.  A slope tilts gravity (uphill along world +x), a
payload is a point mass fixed to the chassis that the controller does not know of.

The closed loop (:func:`simulate_mujoco`, what :func:`smctrack.simulate` runs for
``[plant] kind = "mujoco"``) samples the engine's state at each control period, computes the
torques with :class:`smctrack.TrackingController` and holds them over the engine's steps (ZOH);
measurement noise, motors (current loop and currents) and disturbances apply as on the reduced
plant, and the :class:`~smctrack.Result` has the same signals and metrics.  Before t0 the robot
settles on the floor for ``settle`` seconds with zero torque.  The loop over the periods runs in
one compiled call (:func:`_mj_loop`, MuJoCo's C ``mj_step`` called from numba); the Python loop
is its reference, with the same results.

``mujoco`` is imported only when a model is built (the ``smctrack[mujoco]`` extra).
"""

from __future__ import annotations

import math
import threading
from typing import TYPE_CHECKING, Any, NamedTuple

import numba
import numpy as np
from numba import njit

from ..control.controller import _B, _control_py
from ..kernel.layouts import (
    MEAS_STATE,
    MJ_CTRL,
    MJ_INPUT,
    MJ_LIMITS,
    MJ_QPOS,
    MJ_QVEL,
    MJ_STATE,
    MJ_XFRC,
    MOTOR,
    ROBOT,
    SIGNALS,
    Hold,
    MeasState,
    MjState,
    State,
    pack_chain,
    pack_mj_qpos,
    pack_mj_qvel,
    pack_mj_state,
    pack_noise,
    pack_step,
)
from ..kernel.tuples import strided_store
from ..model.plant import PlantParams, plant_problems
from ..model.robot import RobotParams, _wheel_speeds
from .chain import (
    actuate,
    chain_actuated,
    delay_command,
    delay_measurement,
    fix_row,
    held_before,
    lag,
    sense_angles,
)
from .records import (
    _disturbance_reduced,
    _motor_voltage,
    _saturated_fraction,
    _signals,
    _signals_est,
    realism_arrays,
    run_result,
)
from .result import SIGNAL_COLUMNS, Result

if TYPE_CHECKING:
    from ..model.reference import ReferenceSamples
    from .simulate import Setup

__all__ = [
    "PlantParams",
    "plant_problems",
    "mjcf",
    "build_model",
    "open_loop",
    "simulate_mujoco",
    "MUJOCO_EXTRA",
]

#: what to install for this plant
MUJOCO_EXTRA = "pip install 'smctrack[mujoco]'"
#: a run stops as diverged when the chassis' up axis tilts beyond this angle [rad]
TIP_ANGLE = math.radians(60.0)
#: ... or when the axle rises more than this fraction of r above its height on the floor
LIFT_FRACTION = 0.5
#: ... or when a wheel turns more than this per engine step [rad]: a sphere spinning faster on a
#: soft contact gains height it should not (measured: a wheel held at 100 rad/s hops 1-4 mm at
#: a 0.5 ms step, at 400 rad/s 2-6 cm); a slipping wheel driven by a torque source (no motor
#: back-EMF to limit its speed) reaches it within tens of milliseconds
MAX_SPIN_PER_STEP = 0.05


def _f(x: float) -> str:
    return repr(float(x))


def mjcf(robot: RobotParams, plant: PlantParams, coulomb: float = 0.0, viscous: float = 0.0) -> str:
    """The MJCF text of the true plant ``robot`` (uncertainty already applied) in ``plant``'s
    environment.  Frames: x ahead, y left, z up; the right wheel at y = -b.  ``coulomb`` [N m]
    and ``viscous`` [N m s/rad]: the wheel friction of ``[actuation]``, on each wheel hinge as
    MuJoCo's ``frictionloss`` (dry friction, a constraint whose force is bounded by it) and
    ``damping`` (integrated implicitly by the implicit integrators); left out when 0, so that a
    model without friction is the same as before they existed."""
    rb, p = robot, plant
    hinge = "".join(
        f' {name}="{_f(value)}"'
        for name, value in (("frictionloss", coulomb), ("damping", viscous))
        if value != 0
    )
    g = 9.81
    gx, gz = -g * math.sin(p.slope), -g * math.cos(p.slope)
    condim = 6 if p.rolling_friction > 0 else 4 if p.torsional_friction > 0 else 3
    fr = f"{_f(p.friction)} {_f(p.torsional_friction)} {_f(p.rolling_friction)}"
    caster = (
        'condim="1" priority="1"'
        if p.caster_friction == 0
        else f'condim="3" priority="1" friction="{_f(p.caster_friction)} 0 0"'
    )
    payload = (
        f'<body name="payload" pos="{_f(p.payload_x)} {_f(p.payload_y)} 0">'
        f'<inertial pos="0 0 0" mass="{_f(p.payload_mass)}" diaginertia="1e-6 1e-6 1e-6"/>'
        "</body>"
        if p.payload_mass > 0
        else ""
    )
    wheels = "".join(
        f"""
      <body name="wheel_{side}" pos="0 {_f(sign * rb.b)} 0">
        <joint name="hinge_{side}" type="hinge" axis="0 1 0"{hinge}/>
        <inertial pos="0 0 0" mass="{_f(rb.m_w)}"
                  diaginertia="{_f(rb.I_m)} {_f(rb.I_w)} {_f(rb.I_m)}"/>
        <geom name="wheel_{side}" type="sphere" size="{_f(rb.r)}" mass="0" condim="{condim}"
              friction="{fr}" rgba="0.1 0.1 0.1 1"/>
      </body>"""
        for side, sign in (("r", -1.0), ("l", 1.0))
    )
    return f"""<mujoco model="smctrack">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="{_f(p.timestep)}" integrator="{p.integrator}" cone="elliptic"
          gravity="{_f(gx)} 0 {_f(gz)}"/>
  <default><geom solref="{_f(p.contact_timeconst)} {_f(p.contact_dampratio)}"/></default>
  <visual><headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.55 0.6 0.65" rgb2="0.75 0.8 0.85"
             width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="2 2" texuniform="true"/>
  </asset>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 0.5" condim="{condim}" friction="{fr}"
          material="grid"/>
    <body name="chassis" pos="0 0 {_f(rb.r)}">
      <freejoint name="root"/>
      <inertial pos="{_f(rb.d)} 0 0" mass="{_f(rb.m_c)}"
                diaginertia="{_f(rb.I_c)} {_f(rb.I_c)} {_f(rb.I_c)}"/>
      <geom name="body" type="box" size="{_f(0.6 * rb.b)} {_f(0.6 * rb.b)} {_f(0.2 * rb.r)}"
            pos="{_f(rb.d)} 0 0" mass="0" contype="0" conaffinity="0" rgba="0.3 0.5 0.8 1"/>
      <geom name="caster" type="sphere" size="{_f(p.caster_radius)}"
            pos="{_f(p.caster_x)} 0 {_f(p.caster_height - rb.r)}" mass="0" {caster}
            rgba="0.8 0.3 0.2 1"/>
      {payload}{wheels}
    </body>
  </worldbody>
  <actuator>
    <motor name="tau_r" joint="hinge_r"/>
    <motor name="tau_l" joint="hinge_l"/>
  </actuator>
</mujoco>
"""


def _mujoco():
    try:
        import mujoco
    except ImportError:
        raise ImportError(f"the mujoco plant needs the mujoco package: {MUJOCO_EXTRA}") from None
    if mujoco.get_mju_user_warning() is None:  # MuJoCo's own handler appends to MUJOCO_LOG.TXT
        mujoco.set_mju_user_warning(_engine_warning)  # in the working directory: never write
    return mujoco


def _engine_warning(message: str) -> None:
    """MuJoCo's warnings as Python warnings (a run it resets stops: :func:`_measured`)."""
    import warnings

    warnings.warn(f"MuJoCo: {message}", RuntimeWarning, stacklevel=1)


#: MuJoCo's warnings (``mjtWarning``) after which it has reset the state: the run stops
BAD_STATE_WARNINGS = (3, 4, 5)  # mjWARN_BADQPOS, mjWARN_BADQVEL, mjWARN_BADQACC


def build_model(robot: RobotParams, plant: PlantParams, coulomb: float = 0.0, viscous: float = 0.0):
    """The compiled ``mujoco.MjModel`` of :func:`mjcf`; ``ValueError`` with MuJoCo's reason
    when it rejects the model (``ImportError`` naming the extra without mujoco)."""
    mujoco = _mujoco()
    try:
        return mujoco.MjModel.from_xml_string(mjcf(robot, plant, coulomb, viscous))
    except ValueError as exc:
        reason = " ".join(str(exc).split())
        raise ValueError(f"MuJoCo rejects the generated model: {reason}") from None


def model_problems(robot: RobotParams, plant: PlantParams) -> list[tuple[str, str]]:
    """(field, message) when mujoco is missing or rejects the generated model."""
    if plant.kind != "mujoco":
        return []
    try:
        build_model(robot, plant)
    except ImportError as exc:
        return [("plant.kind", str(exc))]
    except ValueError as exc:
        return [("robot", f"{exc} (check the true plant: [robot] x [uncertainty])")]
    return []


# --------------------------------------------------------------------------------------------
# the engine's state in the reduced model's terms

#: the chassis' position and orientation quaternion in ``qpos``, the wheel hinges' angles
_POS, _QUAT, _HINGES = (
    MJ_QPOS.span("x", "z"),
    MJ_QPOS.span("qw", "qz"),
    MJ_QPOS.span("hinge_r", "hinge_l"),
)
#: the wheel speeds in ``qvel``
_V_R, _V_L = MJ_QVEL["hinge_r"], MJ_QVEL["hinge_l"]
#: field positions, read as compile-time constants by the kernels
_CT, _XF, _IN = MJ_CTRL.positions(), MJ_XFRC.positions(), MJ_INPUT.positions()
_MS = MEAS_STATE.positions()


@njit(cache=True, error_model="numpy")
def _measure(qpos, qvel, robot):
    """The engine's state (``qpos``, ``qvel``: :data:`~smctrack.kernel.layouts.MJ_QPOS`,
    :data:`~smctrack.kernel.layouts.MJ_QVEL`) as an ``MjState`` for the robot ``robot`` (a
    ``Robot``: d, b, r): tracked point (x, y), yaw (in (-pi, pi]), u, w, wheel slips (rim speed
    - ground speed [m/s]), the chassis' up axis' z component and the axle height."""
    q, v = pack_mj_qpos(qpos), pack_mj_qvel(qvel)
    qw, qx, qy, qz = q.qw, q.qx, q.qy, q.qz
    # the rotation matrix' x column (ahead) and z row (world z of the body axes)
    r00 = 1.0 - 2.0 * (qy * qy + qz * qz)
    r10 = 2.0 * (qx * qy + qw * qz)
    r20 = 2.0 * (qx * qz - qw * qy)
    r21 = 2.0 * (qy * qz + qw * qx)
    r22 = 1.0 - 2.0 * (qx * qx + qy * qy)
    phi = math.atan2(r10, r00)
    c, s = math.cos(phi), math.sin(phi)
    u = v.vx * c + v.vy * s
    w = r20 * v.wx + r21 * v.wy + r22 * v.wz  # world z of the body angular velocity
    d, b, r = robot.d, robot.b, robot.r
    return MjState(
        x=q.x + d * r00,
        y=q.y + d * r10,
        phi=phi,
        u=u,
        w=w,
        slip_r=r * v.hinge_r - (u + b * w),
        slip_l=r * v.hinge_l - (u - b * w),
        upz=r22,
        z=q.z,
    )


def _set_start(data, x0, robot: RobotParams) -> None:
    """Pose the chassis so that the tracked point is at (x, y) with heading phi; velocities
    u, w and the wheel speeds that roll without slip."""
    x, y, phi, u, w = x0
    c, s = math.cos(phi), math.sin(phi)
    qv = MJ_QVEL
    data.qpos[_POS] = (x - robot.d * c, y - robot.d * s, data.qpos[MJ_QPOS["z"]])
    data.qpos[_QUAT] = (math.cos(phi / 2), 0.0, 0.0, math.sin(phi / 2))
    data.qvel[:] = 0.0
    data.qvel[qv.span("vx", "vy")] = (u * c, u * s)
    data.qvel[qv["wz"]] = w  # level: about the world's z
    data.qvel[_V_R] = (u + robot.b * w) / robot.r
    data.qvel[_V_L] = (u - robot.b * w) / robot.r


def settled(model, robot: RobotParams, plant: PlantParams, x0):
    """A new ``MjData`` at the start state ``x0`` (x, y, phi, u, w of the tracked point), after
    ``plant.settle`` seconds on the floor at rest with zero torque (pose and velocities are
    then set again; the settled height and tilt stay)."""
    mujoco = _mujoco()
    data = mujoco.MjData(model)
    _set_start(data, (x0[0], x0[1], x0[2], 0.0, 0.0), robot)
    n = round(plant.settle / plant.timestep)
    if n:
        mujoco.mj_step(model, data, nstep=n)
    z, quat = float(data.qpos[MJ_QPOS["z"]]), data.qpos[_QUAT].copy()
    # keep the settled height and tilt; pose and velocity as asked
    tilt = np.empty(4)
    yaw_q = np.array([math.cos(x0[2] / 2), 0.0, 0.0, -math.sin(x0[2] / 2)])
    mujoco.mju_mulQuat(tilt, yaw_q, quat)  # remove the start yaw: tilt only (small)
    _set_start(data, x0, robot)
    data.qpos[MJ_QPOS["z"]] = z
    q = np.empty(4)
    mujoco.mju_mulQuat(q, data.qpos[_QUAT].copy(), tilt)
    data.qpos[_QUAT] = q
    data.qpos[_HINGES] = 0.0
    data.time = 0.0
    mujoco.mj_forward(model, data)
    return data


def open_loop(
    robot: RobotParams,
    plant: PlantParams,
    state0,
    torques,
    t,
    coulomb: float = 0.0,
    viscous: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Drive the engine open loop with wheel torques (len(t) - 1, 2) [N m] held over each
    interval of ``t`` (whose steps the timestep must divide); returns the states (x, y, phi,
    u, w) at ``t`` (phi unwrapped) and the wheel slips (len(t), 2) [m/s].  The counterpart of
    :func:`smctrack.rk4_plant`.  ``coulomb``, ``viscous``: wheel friction (:func:`mjcf`)."""
    mujoco = _mujoco()
    model = build_model(robot, plant, coulomb, viscous)
    t = np.asarray(t, dtype=float)
    tau = np.asarray(torques, dtype=float)
    data = settled(model, robot, plant, state0)
    rp = robot.layout()
    states, slips = np.empty((t.size, 5)), np.empty((t.size, 2))
    phi_prev = float(state0[2])
    for k in range(t.size):
        m = _measure(data.qpos, data.qvel, rp)
        phi_prev += math.remainder(m.phi - phi_prev, 2 * math.pi)
        states[k] = (m.x, m.y, phi_prev, m.u, m.w)
        slips[k] = (m.slip_r, m.slip_l)
        if k + 1 < t.size:
            data.ctrl[:] = tau[k]
            mujoco.mj_step(model, data, nstep=plant.substeps(t[k + 1] - t[k]))
    return states, slips


# --------------------------------------------------------------------------------------------
# the closed loop


@njit(cache=True, error_model="numpy")
def _current_step(i, v, omega_wheel, dt, motor):
    """Motor current after dt under voltage v with the wheel speed held (exact for La i' =
    v - Ra i - Kb N omega; actuation.py's motor model; ``motor`` a ``Motor``)."""
    i_ss = (v - motor.kb * motor.gear * omega_wheel) / motor.ra
    return i_ss + (i - i_ss) * math.exp(-dt * motor.ra / motor.la)


def _diverged_reason(
    m: Any,
    qvel,
    robot: RobotParams,
    plant: PlantParams,
    bound: float,
    z0: float,
    warn=None,
) -> str | None:
    """Why the run must stop (None: it goes on): the engine found its state unstable (and reset
    it), a non-finite or unbounded state, the chassis tipped over, the robot off the floor or a
    wheel spinning faster than the engine resolves.  ``m``: the engine's state (an ``MjState``,
    :func:`_measure`), ``qvel`` its velocities, ``warn`` its warning counters."""
    if warn is not None and any(warn[i] for i in BAD_STATE_WARNINGS):
        return (
            "the engine found its state unstable (a non-finite or huge position, velocity or "
            "acceleration) and reset it"
        )
    if not np.all(np.isfinite(m)):
        return "the engine's state is not finite"
    if max(abs(m.x), abs(m.y), abs(m.u), abs(m.w)) > bound:
        return f"the state left control.state_bound = {bound:g}"
    if m.upz < math.cos(TIP_ANGLE):
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, m.upz))))
        return f"the robot tipped over (chassis tilted {tilt:.0f} deg)"
    if m.z - z0 > LIFT_FRACTION * robot.r:
        return f"the robot left the floor (axle {m.z - z0:.3g} m above its settled height)"
    spin = max(abs(qvel[_V_R]), abs(qvel[_V_L]))
    if spin * plant.timestep > MAX_SPIN_PER_STEP:
        return (
            f"a wheel spins at {spin:.0f} rad/s (slip {max(abs(m.slip_r), abs(m.slip_l)):.3g}"
            f" m/s): beyond {MAX_SPIN_PER_STEP:g} rad per engine step the contact is not "
            "resolved (lower plant.timestep, or add a [motor] whose back-EMF bounds the speed)"
        )
    return None


#: the slip columns of result.SIGNAL_COLUMNS
_C_SLIP = SIGNALS.span("slip_r", "slip_l")


class EngineCall(NamedTuple):
    """What the compiled loop steps the engine with: MuJoCo's C function ``step`` =
    ``mj_step(const mjModel*, mjData*)`` (ctypes, of the library the bindings loaded), the
    ``model`` and ``data`` addresses, and ``err`` (``err[0]`` is set by the error handler,
    :class:`_EngineHandlers`)."""

    step: Any
    model: int
    data: int
    err: np.ndarray


class MjPlant(NamedTuple):
    """The true plant as the loop's steps read it: ``robot`` (a ``Robot``), ``motor`` (a
    ``Motor``; ``on`` = 0: none), the disturbance ``pulses`` (p, 4) of frame code ``frame``, the
    engine's timestep ``dt`` [s] and the bounds of the quick check of each sample (an
    ``MjLimits``)."""

    robot: Any
    motor: Any
    pulses: np.ndarray
    frame: int
    dt: float
    limits: Any


class MjRun(NamedTuple):
    """The run's inputs: the control grid ``t`` (n), the reference rows ``ref`` (n, 11: a
    ``RefRow``'s first fields), the noise rows ``noise`` (n, 5: ``Noise``), the controller's
    parameter vector ``par`` (``TrackingController``'s) and ``held``: the inputs are constant
    over a period (no motor, no disturbance)."""

    t: np.ndarray
    ref: np.ndarray
    noise: np.ndarray
    par: np.ndarray
    held: bool


class MjWork(NamedTuple):
    """The loop's buffers: ``bufs`` the controller's (``StepBuffers.array``: its state, the
    step's signals and torques), ``m`` the engine's state at the sample (an ``MjState``),
    ``meas`` the measured state (a ``MeasState``), ``cur`` the motor currents (i_r, i_l) [A],
    ``out`` the result rows (n, len(SIGNAL_COLUMNS)), ``sched`` the inputs of each engine step
    of the period (n_sub, 5: ``MjInput``)."""

    bufs: np.ndarray
    m: np.ndarray
    meas: np.ndarray
    cur: np.ndarray
    out: np.ndarray
    sched: np.ndarray


@njit(cache=True, error_model="numpy")
def _measured(qpos, qvel, warn, nz, plant, phi_prev, work):
    """The engine's state at a sample (:func:`_measure`) into ``work.m``, the measured state
    with noise row ``nz`` (a ``Noise``) into ``work.meas``; returns (phi unwrapped from
    ``phi_prev``, measured x', y' of the tracked point, ok).  ``warn``: MuJoCo's warning
    counters (``data.warning.number``); ``plant``: an :class:`MjPlant`, ``work`` an
    :class:`MjWork`.  ``ok`` is False when a quantity is not finite or beyond ``plant.limits``
    or the engine warned of a bad state (:func:`_diverged_reason` says which)."""
    rp, lim = plant.robot, plant.limits
    st = _measure(qpos, qvel, rp)
    strided_store(work.m, 0, 1, st)  # type: ignore[call-arg]  # an @intrinsic
    dphi = st.phi - phi_prev
    phi = phi_prev + (dphi - 2.0 * math.pi * math.floor(dphi / (2.0 * math.pi) + 0.5))
    n = pack_noise(nz)
    meas = MeasState(st.x + n.x, st.y + n.y, phi + n.phi, st.u + n.u, st.w + n.w)
    strided_store(work.meas, 0, 1, meas)  # an @intrinsic
    s, c = math.sin(meas.phi), math.cos(meas.phi)
    ok = _quick_check(st, qvel, warn, lim)
    d = rp.d
    return phi, meas.u * c - d * meas.w * s, meas.u * s + d * meas.w * c, ok


@njit(cache=True, error_model="numpy")
def _quick_check(st, qvel, warn, lim):
    """Whether the engine's state ``st`` (an ``MjState``) and wheel speeds pass the quick
    checks of ``lim`` (an ``MjLimits``) and the engine gave no bad-state warning."""
    v = pack_mj_qvel(qvel)
    ok = (
        (st.z <= lim.z_max)
        & (st.upz >= lim.upz_min)
        & (max(abs(v.hinge_r), abs(v.hinge_l)) <= lim.spin_max)
        & (max(max(abs(st.x), abs(st.y)), max(abs(st.u), abs(st.w))) <= lim.bound)
    )
    for x in st:
        ok = ok & math.isfinite(x)
    for i in BAD_STATE_WARNINGS:
        ok = ok & (warn[i] == 0)
    return ok


@njit(cache=True, error_model="numpy")
def _record(t, phi, qvel, plant, work, row):
    """After the controller's step at sample time ``t``: the held inputs and this sample's row.

    Reads the engine's state ``work.m``, the measured state ``work.meas`` and the step's signals
    and torques in ``work.bufs`` (controller ``_BUF``); advances the motor currents
    ``work.cur`` (i_r, i_l) in place to the next sample.  Writes ``row`` (result.SIGNAL_COLUMNS)
    and, per engine step j of the period, ``work.sched[j]`` (an ``MjInput``: torque right,
    torque left, force x, force y, yaw torque) to apply: the held torques, or with a motor
    N Kt i as the currents follow the held voltages (the engine's wheel speeds at t held over
    the period), plus the disturbance at the step's start (reduced force along the heading).
    Arguments as :func:`_measured`."""
    rp, mt, pulses, frame, dt = plant.robot, plant.motor, plant.pulses, plant.frame, plant.dt
    bufs, cur, sched = work.bufs, work.cur, work.sched
    m, meas, st = pack_mj_state(work.m), work.meas, pack_step(bufs[_B.step :])
    v = pack_mj_qvel(qvel)
    motor_on = mt.on != 0.0
    tr, tl = bufs[_B.tau], bufs[_B.tau + 1]
    vr = vl = 0.0
    ir, il = cur[0], cur[1]
    if motor_on:
        om_r, om_l = _wheel_speeds(meas[_MS.u], meas[_MS.w], rp)  # measured
        vr = _motor_voltage(tr, ir, om_r, mt)
        vl = _motor_voltage(tl, il, om_l, mt)
        tr, tl = mt.gear * mt.kt * ir, mt.gear * mt.kt * il
    d0, d1 = _disturbance_reduced(t, pulses, frame, rp)
    state = State(m.x, m.y, phi, m.u, m.w, ir, il)
    rec = _signals(state, st, Hold(tr, tl, vr, vl), d0, d1, m.slip_r, m.slip_l)
    for i in range(len(rec)):
        row[i] = rec[i]
    c, s = math.cos(phi), math.sin(phi)
    for j in range(sched.shape[0]):
        if motor_on:
            sched[j, _IN.tau_r] = mt.gear * mt.kt * ir
            sched[j, _IN.tau_l] = mt.gear * mt.kt * il
            ir = _current_step(ir, vr, v.hinge_r, dt, mt)
            il = _current_step(il, vl, v.hinge_l, dt, mt)
        else:
            sched[j, _IN.tau_r] = tr
            sched[j, _IN.tau_l] = tl
        f, tq = _disturbance_reduced(t + j * dt, pulses, frame, rp)
        sched[j, _IN.fx] = f * c
        sched[j, _IN.fy] = f * s
        sched[j, _IN.tz] = tq
    cur[0] = ir
    cur[1] = il


@njit(cache=True, error_model="numpy")
def _apply(sched, j, ctrl, xfrc):
    """Engine step j's inputs (a row of :func:`_record`'s schedule) into MuJoCo's arrays."""
    ctrl[_CT.tau_r] = sched[j, _IN.tau_r]
    ctrl[_CT.tau_l] = sched[j, _IN.tau_l]
    xfrc[_XF.fx] = sched[j, _IN.fx]
    xfrc[_XF.fy] = sched[j, _IN.fy]
    xfrc[_XF.tz] = sched[j, _IN.tz]


@njit(cache=True, error_model="numpy")
def _engine_period(call, dctrl, xfrc, sched, held):
    """One control period of engine steps (``call``: an :class:`EngineCall`): per step j its
    inputs ``sched[j]`` into MuJoCo's ``dctrl`` and ``xfrc`` (:func:`_apply`), or with
    ``held`` (constant torques, no disturbance) the first row's torques once; False when MuJoCo
    stopped with an error."""
    mj_step, model, data, err = call.step, call.model, call.data, call.err
    if held:
        dctrl[_CT.tau_r] = sched[0, _IN.tau_r]
        dctrl[_CT.tau_l] = sched[0, _IN.tau_l]
        for _ in range(sched.shape[0]):
            mj_step(model, data)
            if err[0] != 0:
                return False
    else:
        for j in range(sched.shape[0]):
            _apply(sched, j, dctrl, xfrc)
            mj_step(model, data)
            if err[0] != 0:
                return False
    return True


#: :func:`_mj_loop`'s outcomes: the last sample reached, a sample whose state failed the quick
#: checks (:func:`_diverged_reason` decides), MuJoCo stopped with an error after a sample
LOOP_DONE, LOOP_CHECK, LOOP_ERROR = 0, 1, 2


@njit(cache=True, error_model="numpy")
def _mj_loop(call, engine, plant, run, work, k0, skip, phi):
    """The closed loop of :func:`simulate_mujoco` from sample ``k0`` on, compiled: per control
    period the same steps as the Python loop there (:func:`_measured`, the controller's
    :func:`~smctrack.control.controller._control_py`, :func:`_record`, the engine's steps by
    MuJoCo's C function ``call.step``), so the results are the same.

    ``call``: an :class:`EngineCall`; ``engine`` = (qpos, qvel, ctrl, the chassis'
    xfrc_applied row, the warning counters), views into the run's mjData
    (:data:`~smctrack.kernel.layouts.MJ_QPOS`, ``MJ_QVEL``, ``MJ_CTRL``, ``MJ_XFRC``);
    ``plant``, ``work``: as :func:`_measured`; ``run``: an :class:`MjRun`.  ``skip``: a sample
    whose quick check is not repeated (it passed :func:`_diverged_reason`).  Returns (outcome,
    sample, phi): the sample reached and the unwrapped heading before it (``LOOP_CHECK``: to
    measure it again).
    """
    qpos, qvel, dctrl, xfrc, warn = engine
    t, sched = run.t, work.sched
    last = t.size - 1
    for k in range(k0, t.size):
        phi_k, xdot, ydot, ok = _measured(qpos, qvel, warn, run.noise[k], plant, phi, work)
        if k != 0 and k != skip and not ok:
            return LOOP_CHECK, k, phi
        phi = phi_k
        _control_py(t[k] - t[0], run.ref[k], work.meas, xdot, ydot, work.bufs, run.par, work.bufs)
        _record(t[k], phi, qvel, plant, work, work.out[k])
        if k == last:
            break
        if not _engine_period(call, dctrl, xfrc, sched, run.held):
            return LOOP_ERROR, k, phi
    return LOOP_DONE, last, phi


# --------------------------------------------------------------------------------------------
# the realism pack (model/realism.py) on the engine: the chain's pieces (engine/chain.py)
# around the same measurement, controller step and engine steps as above


class MjPack(NamedTuple):
    """The realism pack of a run on the engine: ``sensing`` (a ``Sensing``), ``actuation`` (an
    ``Actuation``), ``nominal`` (the controller's ``Robot``: the estimates' r, b, d), the
    control period ``h`` [s], ``switch``: the engine step of a period at which the command that
    arrives in it takes over (round(delay_fraction x steps), 0 without a fraction), ``fixes``
    (n or 0, 3: the external fixes' noise), the ring buffers ``meas`` (L_m, 5) and ``cmd``
    (L_c, 2) of :class:`~smctrack.kernel.layouts.Realism`, and the carried state: ``chain``
    (``CHAIN``) and ``est`` (5: this sample's estimate x_hat ... w_hat, before ``[noise]`` and
    the delays).  The torque lag's state is ``MjWork.cur`` (the motor currents' slots: the
    bandwidth is refused with a motor), as it is the State's i_r, i_l on the reduced plant."""

    sensing: Any
    actuation: Any
    nominal: Any
    h: float
    switch: int
    fixes: np.ndarray
    meas: np.ndarray
    cmd: np.ndarray
    chain: np.ndarray
    est: np.ndarray


@njit(cache=True, error_model="numpy")
def _measured_rx(qpos, qvel, warn, nz, plant, phi_prev, work, pack, k, t_rel):
    """:func:`_measured` with the realism pack, steps 1-6 of :mod:`smctrack.model.realism`: the
    wheel angles are the hinges' (``qpos``, 0 at t_0: :func:`settled`) and their speeds the
    hinges' (with slip), then :func:`~smctrack.engine.chain.sense_angles` (encoders, speed
    and pose estimates) into ``pack.chain`` and ``pack.est``, ``[noise]`` row ``nz`` added and
    :func:`~smctrack.engine.chain.delay_measurement`: what the controller reads, into
    ``work.meas``.  ``k`` the sample's index, ``t_rel`` = t_k - t_0.  Returns as
    :func:`_measured` (x', y' of the tracked point from what the controller reads)."""
    rp, lim = plant.robot, plant.limits
    st = _measure(qpos, qvel, rp)
    strided_store(work.m, 0, 1, st)  # type: ignore[call-arg]  # an @intrinsic
    dphi = st.phi - phi_prev
    phi = phi_prev + (dphi - 2.0 * math.pi * math.floor(dphi / (2.0 * math.pi) + 0.5))
    q, v = pack_mj_qpos(qpos), pack_mj_qvel(qvel)
    X = State(st.x, st.y, phi, st.u, st.w, 0.0, 0.0)
    sen = pack.sensing
    ch, est = sense_angles(
        pack_chain(pack.chain),
        X,
        q.hinge_r,
        q.hinge_l,
        v.hinge_r,
        v.hinge_l,
        pack.h,
        t_rel,
        k == 0,
        fix_row(pack.fixes, k),
        sen,
        pack.nominal,
    )
    strided_store(pack.chain, 0, 1, ch)  # an @intrinsic
    strided_store(pack.est, 0, 1, est)  # an @intrinsic
    n = pack_noise(nz)
    noisy = (est[0] + n.x, est[1] + n.y, est[2] + n.phi, est[3] + n.u, est[4] + n.w)
    mx, my, mphi, mu, mw = delay_measurement(pack.meas, k, int(sen.measurement_delay), noisy)
    strided_store(work.meas, 0, 1, MeasState(mx, my, mphi, mu, mw))  # an @intrinsic
    s, c = math.sin(mphi), math.cos(mphi)
    ok = _quick_check(st, qvel, warn, lim)
    d = rp.d
    return phi, mu * c - d * mw * s, mu * s + d * mw * c, ok


@njit(cache=True, error_model="numpy")
def _lag_mean(tau0, c, dt, tc):
    """The mean over an engine step ``dt`` of the torque lag (:func:`~smctrack.engine.chain.lag`)
    from ``tau0`` toward ``c``: c + (tau0 - c) T / dt (1 - exp(-dt / T)), so that the engine,
    which holds a torque over its step, gets the lag's exact impulse."""
    x = dt / tc
    return c + (tau0 - c) * (-math.expm1(-x) / x)


@njit(cache=True, error_model="numpy")
def _record_rx(t, phi, qvel, plant, work, row, pack, k):
    """:func:`_record` with the realism pack, steps 8-11 of :mod:`smctrack.model.realism`: the
    controller's command (after its torque limit) through
    :func:`~smctrack.engine.chain.delay_command` and :func:`~smctrack.engine.chain.actuate`
    (slew limit, dead zone); with a motor the current loop tracks the new actuator value.  Per
    engine step j of the period the schedule holds the previous actuator value
    (:func:`~smctrack.engine.chain.held_before`) for j < ``pack.switch`` and the new one from
    there on (the fractional delay: the engine step nearest t_k + f h); with a bandwidth the
    wheel torque of each step is the lag's mean over it (:func:`_lag_mean`, its state in
    ``work.cur`` advanced exactly by :func:`~smctrack.engine.chain.lag`).  The row records, as
    the reduced plant's: the torque that arrives at this sample (with a bandwidth the lagged
    torque at t_k, with a motor N Kt i), the new voltages and the estimates ``pack.est``.
    The wheel friction is the engine's (the hinges' ``frictionloss`` and ``damping``)."""
    rp, mt, pulses, frame, dt = plant.robot, plant.motor, plant.pulses, plant.frame, plant.dt
    bufs, cur, sched = work.bufs, work.cur, work.sched
    m, meas, st = pack_mj_state(work.m), work.meas, pack_step(bufs[_B.step :])
    v = pack_mj_qvel(qvel)
    act = pack.actuation
    motor_on = mt.on != 0.0
    lagged = act.lag_time > 0.0
    ch = pack_chain(pack.chain)
    c_r, c_l = delay_command(pack.cmd, k, int(act.delay), bufs[_B.tau], bufs[_B.tau + 1])
    sl_r, sl_l, a_r, a_l = actuate(ch, c_r, c_l, pack.h, act)
    b_r, b_l, bv_r, bv_l = held_before(ch)
    ir, il = cur[0], cur[1]
    tr, tl = a_r, a_l
    vr = vl = 0.0
    if motor_on:
        om_r, om_l = _wheel_speeds(meas[_MS.u], meas[_MS.w], rp)  # measured
        vr = _motor_voltage(a_r, ir, om_r, mt)
        vl = _motor_voltage(a_l, il, om_l, mt)
        tr, tl = mt.gear * mt.kt * ir, mt.gear * mt.kt * il
    elif lagged:
        tr, tl = ir, il  # the lagged wheel torque at t_k
    new = chain_actuated(ch, sl_r, sl_l, a_r, a_l, vr, vl)
    strided_store(pack.chain, 0, 1, new)  # type: ignore[call-arg]  # an @intrinsic
    d0, d1 = _disturbance_reduced(t, pulses, frame, rp)
    state = State(m.x, m.y, phi, m.u, m.w, ir, il)
    e = pack.est
    est = (e[0], e[1], e[2], e[3], e[4])
    rec = _signals_est(state, st, Hold(tr, tl, vr, vl), d0, d1, m.slip_r, m.slip_l, est)
    for i in range(len(rec)):
        row[i] = rec[i]
    c, s = math.cos(phi), math.sin(phi)
    tc = act.lag_time
    for j in range(sched.shape[0]):
        early = j < pack.switch
        cr, cl = (b_r, b_l) if early else (a_r, a_l)
        if motor_on:
            hr, hl = (bv_r, bv_l) if early else (vr, vl)
            sched[j, _IN.tau_r] = mt.gear * mt.kt * ir
            sched[j, _IN.tau_l] = mt.gear * mt.kt * il
            ir = _current_step(ir, hr, v.hinge_r, dt, mt)
            il = _current_step(il, hl, v.hinge_l, dt, mt)
        elif lagged:
            sched[j, _IN.tau_r] = _lag_mean(ir, cr, dt, tc)
            sched[j, _IN.tau_l] = _lag_mean(il, cl, dt, tc)
            ir, il = lag(ir, cr, dt, tc), lag(il, cl, dt, tc)
        else:
            sched[j, _IN.tau_r] = cr
            sched[j, _IN.tau_l] = cl
        f, tq = _disturbance_reduced(t + j * dt, pulses, frame, rp)
        sched[j, _IN.fx] = f * c
        sched[j, _IN.fy] = f * s
        sched[j, _IN.tz] = tq
    cur[0] = ir
    cur[1] = il


@njit(cache=True, error_model="numpy")
def _mj_loop_rx(call, engine, plant, run, work, k0, skip, phi, pack):
    """:func:`_mj_loop` with the realism pack ``pack`` (an :class:`MjPack`): the same steps
    with :func:`_measured_rx` and :func:`_record_rx` (a separate kernel, so that the loop
    without the pack stays exactly :func:`_mj_loop`)."""
    qpos, qvel, dctrl, xfrc, warn = engine
    t, sched = run.t, work.sched
    last = t.size - 1
    for k in range(k0, t.size):
        t_rel = t[k] - t[0]
        phi_k, xdot, ydot, ok = _measured_rx(
            qpos, qvel, warn, run.noise[k], plant, phi, work, pack, k, t_rel
        )
        if k != 0 and k != skip and not ok:
            return LOOP_CHECK, k, phi
        phi = phi_k
        _control_py(t_rel, run.ref[k], work.meas, xdot, ydot, work.bufs, run.par, work.bufs)
        _record_rx(t[k], phi, qvel, plant, work, work.out[k], pack, k)
        if k == last:
            break
        if not _engine_period(call, dctrl, xfrc, sched, run.held):
            return LOOP_ERROR, k, phi
    return LOOP_DONE, last, phi


def _engine_library(mujoco):
    """MuJoCo's C library as the Python bindings loaded it (``RTLD_NOLOAD``: only an instance
    already in the process, so the compiled loop and the bindings share one library and its
    handlers), or None where it cannot be opened (the Python loop runs instead)."""
    import ctypes
    import os
    from pathlib import Path

    folder = Path(mujoco.__file__).parent
    mode = getattr(os, "RTLD_NOLOAD", 0) | ctypes.RTLD_LOCAL
    for path in sorted(folder.glob("libmujoco.so*")) + sorted(folder.glob("libmujoco*.dylib")):
        try:
            lib = ctypes.CDLL(str(path), mode=mode)
            mj_step = lib.mj_step
        except (OSError, AttributeError):
            continue
        # the bindings' warning handler (set by _mujoco) is seen through this handle
        if ctypes.c_void_p.in_dll(lib, "mju_user_warning").value is None:
            continue
        mj_step.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
        mj_step.restype = None
        return lib
    return None


#: one compiled loop at a time installs MuJoCo's process-wide handlers (threads of one process)
_HANDLERS_LOCK = threading.Lock()


class _EngineHandlers:
    """MuJoCo's legacy error and warning handlers (``mju_user_error``, ``mju_user_warning``)
    while the compiled loop runs, outside the bindings' own interception: an error sets
    ``err[0]`` and is kept (the loop stops after that ``mj_step``; MuJoCo's contract is that
    ``mju_error`` does not return, so the run's engine state is not used again), warnings are
    kept and given as :func:`_engine_warning` after the loop (a Python warning raised inside a C
    callback could not propagate).  A context manager; restores the previous handlers.  The
    handlers are process-wide: one loop at a time holds them (``_HANDLERS_LOCK``)."""

    def __init__(self, lib):
        import ctypes

        self.err = np.zeros(1, dtype=np.int64)
        self.errors: list[str] = []
        self.warnings: list[str] = []
        proto = ctypes.CFUNCTYPE(None, ctypes.c_char_p)
        self._on_error = proto(self._error)
        self._on_warning = proto(self._warning)
        self._slots = [
            (ctypes.c_void_p.in_dll(lib, name), ctypes.cast(fn, ctypes.c_void_p).value)
            for name, fn in (
                ("mju_user_error", self._on_error),
                ("mju_user_warning", self._on_warning),
            )
        ]
        self._saved: list[int | None] = []

    def _error(self, msg: bytes) -> None:
        self.err[0] = 1
        self.errors.append(msg.decode(errors="replace"))

    def _warning(self, msg: bytes) -> None:
        self.warnings.append(msg.decode(errors="replace"))

    def __enter__(self):
        _HANDLERS_LOCK.acquire()
        self._saved = [slot.value for slot, _ in self._slots]
        for slot, fn in self._slots:
            slot.value = fn
        return self

    def __exit__(self, *exc) -> None:
        for (slot, _), old in zip(self._slots, self._saved, strict=True):
            slot.value = old
        _HANDLERS_LOCK.release()
        for w in self.warnings:
            _engine_warning(w)


def _entry(fn, *args):
    """The compiled entry point of ``fn`` for the types of ``args`` (compiled, or loaded from
    the cache, at the first call): a call from Python past numba's dispatcher."""
    return fn.compile(tuple(numba.typeof(a) for a in args))


def _error_reason(message: str) -> str:
    return f"the engine stopped with an error ({' '.join(message.split())})"


def _pack(setup: Setup, n: int, n_sub: int) -> MjPack:
    """The realism pack of ``setup``'s run of ``n`` samples on the engine (``n_sub`` engine
    steps a period): its kernel layouts and arrays (:func:`smctrack.engine.records.
    realism_arrays`, the reduced plant's: the same ring buffers and fixes)."""
    from ..kernel.layouts import ACTUATION, CHAIN, SENSING

    rx = realism_arrays(setup, n)
    act = ACTUATION.of(rx.actuation)
    chain = np.zeros(CHAIN.size)  # chain.chain_start: the pose estimate at the true pose
    chain[CHAIN.span("x", "phi")] = setup.initial[:3]
    chain[CHAIN["fix"]] = -1.0
    return MjPack(
        SENSING.of(rx.sensing),
        act,
        ROBOT.of(setup.robot.as_array()),
        float(setup.period),
        round(act.delay_fraction * n_sub),
        rx.fixes,
        rx.meas,
        rx.cmd,
        chain,
        np.zeros(5),
    )


def simulate_mujoco(
    setup: Setup,
    ref: ReferenceSamples,
    capture: dict[int, np.ndarray | None] | None = None,
    compiled: bool = True,
) -> Result:
    """One closed loop of ``setup`` on the MuJoCo plant (``setup.plant``), reference samples
    ``ref`` on the setup's grid; the same :class:`~smctrack.Result` as the reduced plant.

    Per control period: the engine's state is measured (:func:`_measured`), the controller
    steps (:meth:`TrackingController.step_into`'s compiled step), the inputs of the period are
    set (:func:`_record`) and the engine makes its steps.  The loop runs compiled
    (:func:`_mj_loop`, calling MuJoCo's C library directly); the Python loop (``compiled=False``,
    or when the library cannot be opened, or with ``capture``) is its reference, with the same
    results bit for bit.  ``capture``: sample indices whose engine positions (``qpos``) are
    copied into it (for :func:`render`)."""
    from ..control.controller import TrackingController
    from ..control.smc import CONTROLLERS, KINEMATIC
    from ..model.actuation import NO_MOTOR

    mujoco = _mujoco()
    plant = setup.plant
    spec = CONTROLLERS[setup.controller.kind]
    if spec.code == KINEMATIC:
        raise ValueError("controller: the kinematic-only baseline runs on the reduced plant")
    true = setup.true_robot
    tp = true.as_array()
    t = setup.grid()
    n_sub = plant.substeps(setup.period)
    act = setup.actuation
    friction = (0.0, 0.0) if act is None else (act.coulomb, act.viscous)
    model = build_model(true, plant, *friction)
    data = settled(model, true, plant, setup.initial)
    ctrl = TrackingController(
        setup.controller,
        setup.kinematic,
        setup.robot,
        period=setup.period,
        torque_limit=setup.torque_limit,
    )
    bufs = ctrl.buffers()
    tau_max = math.inf if setup.torque_limit is None else float(setup.torque_limit)
    motor = NO_MOTOR if setup.motor is None else setup.motor.as_array()
    noise = np.zeros((t.size, 5)) if setup.noise is None else setup.noise.sample(t.size)
    pulses, frame = setup.disturbance.as_array(), setup.disturbance.frame_code
    held = setup.motor is None and pulses.shape[0] == 0  # constant inputs over a period
    pack = _pack(setup, t.size, n_sub) if setup.realism else None
    if pack is not None:  # a fractional delay or a torque lag: inputs that change in a period
        held = held and pack.switch == 0 and pack.actuation.lag_time == 0.0
    out = np.zeros((t.size, len(SIGNAL_COLUMNS)))
    phi = float(setup.initial[2])
    z0 = float(data.qpos[MJ_QPOS["z"]])
    bound = setup.state_bound
    limits = MJ_LIMITS.tuple(
        z_max=z0 + LIFT_FRACTION * true.r,
        upz_min=math.cos(TIP_ANGLE),
        spin_max=MAX_SPIN_PER_STEP / plant.timestep,
        bound=bound,
    )
    mplant = MjPlant(ROBOT.of(tp), MOTOR.of(motor), pulses, frame, plant.timestep, limits)
    run = MjRun(t, np.ascontiguousarray(ref.data), noise, ctrl._par, held)
    work = MjWork(
        bufs.array,
        np.empty(MJ_STATE.size),
        np.empty(MEAS_STATE.size),
        np.zeros(2),
        out,
        np.zeros((n_sub, MJ_INPUT.size)),
    )
    xfrc = data.xfrc_applied[model.body("chassis").id]
    qpos, qvel, dctrl = data.qpos, data.qvel, data.ctrl
    warn = data.warning.number
    reason = None
    last = t.size - 1
    lib = _engine_library(mujoco) if compiled and not capture else None
    if lib is not None:
        loop = spec.kernel(_mj_loop if pack is None else _mj_loop_rx)
        engine = (qpos, qvel, dctrl, xfrc, warn)
        k, skip = 0, -1
        pack_arg = () if pack is None else (pack,)
        with _EngineHandlers(lib) as handlers:
            call = EngineCall(lib.mj_step, model._address, data._address, handlers.err)
            while True:
                outcome, k, phi = loop(call, engine, mplant, run, work, k, skip, phi, *pack_arg)
                if outcome == LOOP_CHECK:
                    m = MJ_STATE.of(work.m)
                    reason = _diverged_reason(m, qvel, true, plant, bound, z0, warn)
                    if reason is None:
                        skip = k
                        continue
                    last = k - 1
                elif outcome == LOOP_ERROR:
                    reason, last = _error_reason(handlers.errors[0]), k
                break
    else:
        step_into, mj_step = ctrl.step_into, mujoco.mj_step
        # numba types a namedtuple argument in Python at each call (microseconds): the Python
        # loop calls the compiled functions' entry points for these argument types instead
        if pack is None:
            measured = _entry(_measured, qpos, qvel, warn, noise[0], mplant, phi, work)
            record = _entry(_record, t[0], phi, qvel, mplant, work, out[0])
        else:  # the same calls with the pack and the sample's index (and time)
            m_rx = _entry(_measured_rx, qpos, qvel, warn, noise[0], mplant, phi, work, pack, 0, 0.0)
            r_rx = _entry(_record_rx, t[0], phi, qvel, mplant, work, out[0], pack, 0)

            def measured(qpos, qvel, warn, nz, mplant, phi, work):
                return m_rx(qpos, qvel, warn, nz, mplant, phi, work, pack, k, t[k] - t[0])

            def record(t_k, phi, qvel, mplant, work, row):
                r_rx(t_k, phi, qvel, mplant, work, row, pack, k)

        sched, ref_rows, meas = work.sched, run.ref, work.meas
        for k in range(t.size):
            phi, xdot, ydot, ok = measured(qpos, qvel, warn, noise[k], mplant, phi, work)
            if k and not ok:
                reason = _diverged_reason(MJ_STATE.of(work.m), qvel, true, plant, bound, z0, warn)
                if reason is not None:
                    last = k - 1
                    break
            if capture and k in capture:
                capture[k] = qpos.copy()
            step_into(t[k] - t[0], ref_rows[k], meas, xdot, ydot, bufs)
            record(t[k], phi, qvel, mplant, work, out[k])
            if k == t.size - 1:
                break
            try:
                if held:
                    dctrl[MJ_CTRL["tau_r"]] = sched[0, MJ_INPUT["tau_r"]]
                    dctrl[MJ_CTRL["tau_l"]] = sched[0, MJ_INPUT["tau_l"]]
                    mj_step(model, data, nstep=n_sub)
                    continue
                for j in range(n_sub):
                    _apply(sched, j, dctrl, xfrc)
                    mj_step(model, data)
            except mujoco.FatalError as exc:
                reason, last = _error_reason(str(exc)), k
                break
    n_ok = last + 1
    v_max = motor[MOTOR["v_max"]]
    sat = _saturated_fraction(out, n_ok, tau_max, setup.motor is not None, v_max)
    sl = np.abs(out[:n_ok, _C_SLIP])
    extra: dict[str, Any] = {
        "substeps": n_sub,  # engine steps per control period
        "plant": plant.model_dump(),
        "slip_max": float(sl.max()),
        "slip_rms": float(np.sqrt(np.mean(sl**2))),
    }
    if reason is not None:
        extra["diverged_reason"] = reason
    return run_result(setup, t, out, ref.data, n_ok, reason is not None, sat, **extra)

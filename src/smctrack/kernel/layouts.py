"""Every vector the compiled kernels read or write, with named fields, defined once.

A :class:`Layout` is an ordered list of float fields with their units.  From it come its size,
the index of each field, slices of neighbouring fields, a ``namedtuple`` class (the kernels pass
these by value: no reference counting in the hot loop, and ``p.inv_r`` compiles to the same
register read as ``p[8]`` did) and two compiled converters generated from the field list:
``pack(a)`` (a float64 array -> the namedtuple) and, for the structure-of-arrays kernel,
``gather(W, row, lane)`` (fields stored ``LANES`` apart from row ``row`` -> the namedtuple).

Layouts of the closed loop (units in :data:`LAYOUTS`' field docs):

* :data:`ROBOT` (``RobotParams.as_array()``), :data:`KIN_GAINS` (``KinematicGains.as_array()``),
  :data:`MOTOR` (``MotorParams.as_array()``), :data:`REF_ROW` (a row of
  ``ReferenceSamples.kernel_rows``), :data:`NOISE` (a row of ``NoiseParams.sample``);
* :data:`STATE` (the plant state), :data:`CSTATE` (the controller state), :data:`STEP` (the
  signals of one controller step), :data:`SIGNALS` (a row of ``Result.data``), :data:`ACC` (the
  batch kernels' metric accumulators), :data:`BATCH_ROW` (a row of a batch's metric output);
* the realism pack's (:mod:`smctrack.model.realism`, :mod:`smctrack.engine.chain`):
  :data:`SENSING`, :data:`ACTUATION` (the tables' ``as_array()``), :data:`CHAIN` (the state the
  chain carries between samples) and :data:`EST_ACC` (its metrics' accumulators);
* :data:`WORK`: the rows of the structure-of-arrays work buffer, blocks of the layouts above;
  :data:`ENV_WORK` the vector env's (WORK's rows and a few more);
* the MuJoCo plant's (:mod:`smctrack.engine.simulate_mujoco`): :data:`MJ_QPOS`, :data:`MJ_QVEL`,
  :data:`MJ_CTRL` and :data:`MJ_XFRC` (the engine's arrays of the generated model),
  :data:`MJ_STATE` (its state in the reduced model's terms), :data:`MEAS_STATE` (the measured
  state), :data:`MJ_LIMITS` (the quick divergence checks) and :data:`MJ_INPUT` (a row of the
  inputs of one engine step).

The law gains are the laws' own vector (:mod:`smctrack.control.smc`), of ``N_GAINS``: the
kernels read it as a plain tuple with ``strided_tuple(g, start, stride, N_GAINS)``, ``N_GAINS``
a global of the kernel's own module (a law registered at run time relinks it), and the
structure-of-arrays kernel keeps it in a buffer of its own, so that no layout here depends on
its length.

Bundles (namedtuples of the above) replace long positional argument lists:
:class:`Measured` (what the controller reads at a sample), :class:`ControlParams` (the
controller's parameters), :class:`PlantParams` (the true plant's), :class:`Tick` (one sample's
times), :class:`Held` and :class:`StageDist` (the inputs of one RK4 substep), :class:`Pulses`
(a disturbance), :class:`RunArrays` (the arrays of one closed-loop run) and :class:`Realism`
(the realism pack's arrays of one run; :class:`BatchRealism` of a batch).
"""

from __future__ import annotations

from collections import namedtuple
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from .jit import piece
from .tuples import strided_tuple

__all__ = [
    "Layout",
    "Blocks",
    "LAYOUTS",
    "ROBOT",
    "KIN_GAINS",
    "KIN_OUT",
    "MOTOR",
    "REFERENCE",
    "REF_ROW",
    "NOISE",
    "STATE",
    "CSTATE",
    "STEP",
    "SIGNALS",
    "ACC",
    "BATCH_ROW",
    "HOLD",
    "DIST",
    "EST_ACC",
    "SENSING",
    "ACTUATION",
    "CHAIN",
    "WORK",
    "ENV_WORK",
    "MJ_QPOS",
    "MJ_QVEL",
    "MJ_CTRL",
    "MJ_XFRC",
    "MJ_STATE",
    "MEAS_STATE",
    "MJ_LIMITS",
    "MJ_INPUT",
    "LANES",
    "Measured",
    "ControlParams",
    "PlantParams",
    "Tick",
    "Held",
    "StageDist",
    "Pulses",
    "RunArrays",
    "BatchArrays",
    "Realism",
    "BatchRealism",
    "tuple_packer",
    "tuple_gatherer",
]

_J = piece


def _compiled(fn, name: str):
    """``fn`` compiled (:data:`_J`) under its own qualified name ``name``.  The factories below
    make many functions from one ``def``; numba names a compiled function's symbol after its
    qualified name, its argument types and a counter of the process that compiled it, so two
    closures compiled in different processes (the kernel cache holds code of many processes)
    could share a symbol, and a kernel linked in a third process could call the wrong one."""
    fn.__qualname__ = name
    return _J(fn)


def tuple_packer(n: int):
    """Compiled ``a -> (a[0], ..., a[n-1])`` for a float64 array ``a`` of at least ``n``."""

    def pack(a):
        return strided_tuple(a, 0, 1, n)  # type: ignore[call-arg]  # an @intrinsic

    return _compiled(pack, f"tuple_packer_{n}")


def tuple_gatherer(n: int):
    """Compiled ``(W, row, lane) -> (W[row * LANES + lane], W[(row + 1) * LANES + lane], ...)``
    (``n`` values) for the structure-of-arrays work buffer ``W``."""

    def gather(W, row, i):
        return strided_tuple(W, row * LANES + i, LANES, n)  # type: ignore[call-arg]  # an @intrinsic

    return _compiled(gather, f"tuple_gatherer_{n}")


def _packer(cls, n: int):
    def pack(a):
        return cls(*strided_tuple(a, 0, 1, n))  # type: ignore[call-arg]  # an @intrinsic

    return _compiled(pack, f"pack_{cls.__name__}")


def _gatherer(cls, n: int, lanes: int):
    def gather(W, row, i):
        return cls(*strided_tuple(W, row * lanes + i, lanes, n))  # type: ignore[call-arg]  # an @intrinsic

    return _compiled(gather, f"gather_{cls.__name__}_{lanes}")


class Layout:
    """Named float fields of one kernel vector, in order.

    ``fields``: ``(name, doc)`` pairs, the doc giving the unit in brackets.  ``name`` is the
    namedtuple's class name; each is bound to that name in this module too (numba pickles it by
    reference when it caches a kernel that uses it).
    """

    def __init__(self, name: str, fields: tuple[tuple[str, str], ...]):
        self.name = name
        self.fields = tuple(f for f, _ in fields)
        self.docs = dict(fields)
        self.size = len(self.fields)
        self.index = {f: i for i, f in enumerate(self.fields)}
        if len(self.index) != self.size:
            raise ValueError(f"{name}: field names repeat")
        # built from the field list: a static checker sees Any (the fields are runtime data)
        make: Any = namedtuple
        self.tuple: Any = make(name, self.fields, module=__name__)
        self.tuple.__doc__ = f"{name}: " + ", ".join(f"{f} {d}" for f, d in fields)
        self.pack = _packer(self.tuple, self.size)
        self.gather = _gatherer(self.tuple, self.size, LANES)
        self.zero: Any = self.tuple(*([0.0] * self.size))

    def __len__(self) -> int:
        return self.size

    def __getitem__(self, field: str) -> int:
        return self.index[field]

    def positions(self) -> Any:
        """The fields' indices as a namedtuple (a compile-time constant when a kernel reads
        it: ``g[P.lam]``)."""
        return namedtuple(f"{self.name}Index", self.fields)(*range(self.size))

    def span(self, first: str, last: str) -> slice:
        """The slice of the fields ``first`` to ``last`` (both included)."""
        return slice(self.index[first], self.index[last] + 1)

    def of(self, a) -> Any:
        """The namedtuple of a float array of this layout, in Python (``ValueError`` when it
        has another length)."""
        a = np.asarray(a, dtype=float)
        if a.shape != (self.size,):
            raise ValueError(f"{self.name}: expected {self.size} values, got shape {a.shape}")
        return self.tuple(*(float(v) for v in a))

    def __repr__(self) -> str:
        return f"Layout({self.name}, {self.size} fields)"


#: robots per block of the structure-of-arrays kernel (one SIMD loop runs over them)
LANES = 16

ROBOT = Layout(
    "Robot",
    (
        ("mbar", "reduced mass m + 2 I_w / r^2 [kg]"),
        ("ibar", "reduced inertia I + 2 b^2 I_w / r^2 [kg m^2]"),
        ("mcd", "m_c d [kg m]"),
        ("d", "offset of the tracked point [m]"),
        ("r", "wheel radius [m]"),
        ("b", "half axle width [m]"),
        ("inv_mbar", "1 / mbar [1/kg]"),
        ("inv_ibar", "1 / ibar [1/(kg m^2)]"),
        ("inv_r", "1 / r [1/m]"),
        ("inv_b", "1 / b [1/m]"),
    ),
)
KIN_GAINS = Layout(
    "KinGains",
    (
        ("k1", "gain on e1 [1/s]"),
        ("k2", "gain on e2 [1/s]"),
        ("gamma_d", "adaptation gain [-] (0: estimate frozen)"),
        ("dhat0", "initial estimate of d [m]"),
        ("dhat_min", "projection lower bound [m] (-inf: none)"),
        ("dhat_max", "projection upper bound [m] (inf: none)"),
    ),
)
MOTOR = Layout(
    "Motor",
    (
        ("on", "1 with a motor model, 0 for an ideal torque source [-]"),
        ("ra", "armature resistance [ohm]"),
        ("la", "armature inductance [H]"),
        ("kt", "torque constant [N m/A]"),
        ("kb", "back-EMF constant [V s/rad]"),
        ("gear", "gear ratio N [-]"),
        ("v_max", "supply voltage [V]"),
        ("kc", "current-loop gain [V/A]"),
    ),
)
_REF_FIELDS = (
    ("x", "reference x_r [m]"),
    ("y", "reference y_r [m]"),
    ("phi", "reference heading phi_r [rad]"),
    ("u", "reference speed u_r [m/s]"),
    ("w", "reference turn rate w_r [rad/s]"),
    ("u_dot", "u_r' [m/s^2]"),
    ("w_dot", "w_r' [rad/s^2]"),
    ("x_dot", "x_r' [m/s]"),
    ("y_dot", "y_r' [m/s]"),
)
#: one reference sample (``ReferenceSamples.data``, ``REF_COLUMNS``)
REFERENCE = Layout("Reference", _REF_FIELDS)
#: a reference row as the kernels read it: the sample plus cos, sin of phi_r
REF_ROW = Layout(
    "RefRow", (*_REF_FIELDS, ("cos_phi", "cos(phi_r) [-]"), ("sin_phi", "sin(phi_r) [-]"))
)
NOISE = Layout(
    "Noise",
    (
        ("x", "noise on x [m]"),
        ("y", "noise on y [m]"),
        ("phi", "noise on phi [rad]"),
        ("u", "noise on u [m/s]"),
        ("w", "noise on w [rad/s]"),
    ),
)
STATE = Layout(
    "State",
    (
        ("x", "tracked point x [m]"),
        ("y", "tracked point y [m]"),
        ("phi", "heading [rad]"),
        ("u", "linear velocity [m/s]"),
        ("w", "angular velocity [rad/s]"),
        ("i_r", "right motor current [A] (0 without a motor)"),
        ("i_l", "left motor current [A] (0 without a motor)"),
    ),
)
CSTATE = Layout(
    "CState",
    (
        ("eps1_u", "integral velocity error, u channel [m]"),
        ("eps1_w", "integral velocity error, w channel [rad]"),
        ("dhat", "estimate of d [m]"),
        ("s0_u", "initial surface value, u channel (eq. 33)"),
        ("s0_w", "initial surface value, w channel (eq. 33)"),
        ("z_u", "internal state of the law, u channel"),
        ("z_w", "internal state of the law, w channel"),
    ),
)
STEP = Layout(
    "Step",
    (
        ("e1", "tracking error, robot frame [m] (eq. 7)"),
        ("e2", "tracking error, robot frame [m]"),
        ("e3", "heading error [rad]"),
        ("u_d", "velocity command [m/s] (eq. 9)"),
        ("w_d", "velocity command [rad/s]"),
        ("u_d_dot", "analytic u_d' [m/s^2]"),
        ("w_d_dot", "analytic w_d' [rad/s^2]"),
        ("s1", "sliding surface, u channel [m/s]"),
        ("s2", "sliding surface, w channel [rad/s]"),
        ("eps1_u", "integral velocity error, u channel [m] (eq. 14)"),
        ("eps1_w", "integral velocity error, w channel [rad]"),
        ("dhat", "estimate of d [m]"),
        ("tau_r_cmd", "commanded right wheel torque, before limits [N m]"),
        ("tau_l_cmd", "commanded left wheel torque, before limits [N m]"),
    ),
)
#: what the kinematic law returns (eq. 7, 9, 10)
KIN_OUT = Layout(
    "KinOut",
    (*((f, STEP.docs[f]) for f in STEP.fields[:7]), ("dhat_dot", "dhat' [m/s] (eq. 10)")),
)
SIGNALS = Layout(
    "Signals",
    (
        ("x", "plant x at t_k [m]"),
        ("y", "plant y [m]"),
        ("phi", "plant heading [rad]"),
        ("u", "plant linear velocity [m/s]"),
        ("w", "plant angular velocity [rad/s]"),
        *((f, STEP.docs[f]) for f in STEP.fields[:7]),
        ("tau_r", "applied right wheel torque (after limits), held per period [N m]"),
        ("tau_l", "applied left wheel torque [N m]"),
        *((f, STEP.docs[f]) for f in STEP.fields[7:12]),
        ("dist_f", "disturbance force at t_k, reduced [N]"),
        ("dist_t", "disturbance torque at t_k, reduced [N m]"),
        *((f, STEP.docs[f]) for f in STEP.fields[12:]),
        ("i_r", "right motor current [A] (0 without a motor model)"),
        ("i_l", "left motor current [A]"),
        ("v_r", "right motor voltage held over the period [V]"),
        ("v_l", "left motor voltage held over the period [V]"),
        (
            "slip_r",
            "right wheel slip: rim speed r omega - ground speed u + b w [m/s] (0 on the "
            "reduced plant)",
        ),
        ("slip_l", "left wheel slip: r omega - (u - b w) [m/s] (0 on the reduced plant)"),
        ("x_hat", "the controller's estimate of x before [noise] and delays [m] (x: no realism)"),
        ("y_hat", "estimate of y [m]"),
        ("phi_hat", "estimate of the heading [rad]"),
        ("u_hat", "estimate of u [m/s] (from the encoders)"),
        ("w_hat", "estimate of w [rad/s]"),
    ),
)
ACC = Layout(
    "Acc",
    (
        ("iae_u", "integral of |u_d - u| [m]"),
        ("iae_w", "integral of |w_d - w| [rad]"),
        ("isv_r", "integral of tau_r^2 [N^2 m^2 s]"),
        ("isv_l", "integral of tau_l^2 [N^2 m^2 s]"),
        ("peak", "peak |tau| [N m]"),
        ("pe2", "integral of the squared position error [m^2 s]"),
        ("tv", "total variation of the torques [N m]"),
        ("sat", "saturated samples [-]"),
        ("last_r", "last held tau_r [N m]"),
        ("last_l", "last held tau_l [N m]"),
        ("pe_sq", "squared position error of the last sample [m^2]"),
    ),
)
BATCH_ROW = Layout(
    "BatchRow",
    (
        ("iae_u", "integral absolute error of u [m]"),
        ("iae_w", "integral absolute error of w [rad]"),
        ("isv_r", "integral squared torque, right [N^2 m^2 s]"),
        ("isv_l", "integral squared torque, left [N^2 m^2 s]"),
        ("peak_abs_torque", "peak applied |tau| [N m]"),
        ("final_position_error", "position error at the end [m]"),
        ("rms_position_error", "RMS position error [m]"),
        ("chattering", "torque total variation per second / 2 [N m/s]"),
        ("status", "1 diverged, 0 not [-]"),
        ("t_stop", "time of the last sample run [s]"),
        ("saturated_fraction", "fraction of saturated samples [-]"),
        ("speed_estimate_rms", "RMS of u_hat - u [m/s] (0 without realism)"),
        ("turn_estimate_rms", "RMS of w_hat - w [rad/s]"),
        ("odometry_drift", "final |(x_hat, y_hat) - (x, y)| [m]"),
    ),
)
#: the estimate errors' accumulators of a run with the realism pack (beside ``ACC``)
EST_ACC = Layout(
    "EstAcc",
    (
        ("eu2", "integral of (u_hat - u)^2 [m^2/s]"),
        ("ew2", "integral of (w_hat - w)^2 [rad^2/s]"),
        ("drift", "|(x_hat, y_hat) - (x, y)| of the last sample [m]"),
    ),
)
#: the ``[sensing]`` table (``SensingParams.as_array()``)
SENSING = Layout(
    "Sensing",
    (
        ("encoder_cpr", "encoder counts per wheel revolution [-] (0: no encoders)"),
        ("velocity_filter", "low-pass time constant of the encoder speed [s] (0: none)"),
        ("measurement_delay", "measurement delay [samples]"),
        ("pose", "pose source: 0 true, 1 odometry, 2 fused [-]"),
        ("external_rate", "rate of the external pose fixes [Hz] (0: none)"),
        ("external_noise_xy", "std of a fix's x and y [m]"),
        ("external_noise_phi", "std of a fix's heading [rad]"),
        ("fusion_gain", "weight g of a fix, pose += g (fix - pose) [-]"),
    ),
)
#: the ``[actuation]`` table (``ActuationParams.as_array()``)
ACTUATION = Layout(
    "Actuation",
    (
        ("delay", "command delay [samples]"),
        ("delay_fraction", "extra command delay, fraction of a period [-]"),
        ("slew_rate", "torque slew-rate limit [N m/s] (inf: none)"),
        ("dead_zone", "dead zone [N m]"),
        ("coulomb", "Coulomb friction per wheel [N m]"),
        ("viscous", "viscous friction per wheel [N m s/rad]"),
        ("friction_speed", "regularisation speed of the Coulomb friction's sign [rad/s]"),
        ("lag_time", "time constant of the torque lag, 1 / (2 pi bandwidth) [s] (0: none)"),
    ),
)
#: the state the sensing and actuation chain carries from one sample to the next
#: (:mod:`smctrack.engine.chain`)
CHAIN = Layout(
    "Chain",
    (
        ("th_r", "true right wheel angle since t_0 [rad]"),
        ("th_l", "true left wheel angle [rad]"),
        ("om_r", "true right wheel speed at the last sample [rad/s]"),
        ("om_l", "true left wheel speed at the last sample [rad/s]"),
        ("q_r", "encoder angle (quantised) of the right wheel at the last sample [rad]"),
        ("q_l", "encoder angle of the left wheel [rad]"),
        ("ve_r", "right wheel speed estimate [rad/s]"),
        ("ve_l", "left wheel speed estimate [rad/s]"),
        ("x", "pose estimate x [m]"),
        ("y", "pose estimate y [m]"),
        ("phi", "pose estimate heading [rad]"),
        ("fix", "index floor(t_rel rate) of the last external fix [-]"),
        ("sl_r", "right actuator value after the slew limit, last sample [N m]"),
        ("sl_l", "left actuator value after the slew limit [N m]"),
        ("act_r", "right actuator value held since the last arrival (after the dead zone) [N m]"),
        ("act_l", "left actuator value held since the last arrival [N m]"),
        ("hv_r", "right motor voltage held since the last arrival [V]"),
        ("hv_l", "left motor voltage held since the last arrival [V]"),
    ),
)
HOLD = Layout(
    "Hold",
    (
        ("tau_r", "held right wheel torque [N m]"),
        ("tau_l", "held left wheel torque [N m]"),
        ("v_r", "held right motor voltage [V]"),
        ("v_l", "held left motor voltage [V]"),
    ),
)
DIST = Layout(
    "Dist",
    (
        ("a0", "disturbance channel 0 at the substep start (its own frame)"),
        ("a1", "channel 1 at the substep start"),
        ("b0", "channel 0 at the substep midpoint"),
        ("b1", "channel 1 at the substep midpoint"),
        ("c0", "channel 0 at the substep end"),
        ("c1", "channel 1 at the substep end"),
    ),
)

# the MuJoCo plant (simulate_mujoco): the engine's arrays of the generated model (mjcf: a free
# joint "root", then the hinges "hinge_r", "hinge_l"; the actuators "tau_r", "tau_l"), checked
# against the compiled model by tests/test_layouts.py
#: ``mjData.qpos``: the chassis' free joint (its frame is the axle midpoint), the wheel hinges
MJ_QPOS = Layout(
    "MjQpos",
    (
        ("x", "chassis frame (axle midpoint) x, world [m]"),
        ("y", "chassis frame y, world [m]"),
        ("z", "chassis frame height, world [m]"),
        ("qw", "chassis orientation quaternion, scalar part [-]"),
        ("qx", "orientation quaternion, x [-]"),
        ("qy", "orientation quaternion, y [-]"),
        ("qz", "orientation quaternion, z [-]"),
        ("hinge_r", "right wheel angle [rad]"),
        ("hinge_l", "left wheel angle [rad]"),
    ),
)
#: ``mjData.qvel``: the free joint's (linear in the world frame, angular in the body's), hinges'
MJ_QVEL = Layout(
    "MjQvel",
    (
        ("vx", "chassis frame velocity, world x [m/s]"),
        ("vy", "chassis frame velocity, world y [m/s]"),
        ("vz", "chassis frame velocity, world z [m/s]"),
        ("wx", "chassis angular velocity about its own x axis [rad/s]"),
        ("wy", "chassis angular velocity about its own y axis (the axle) [rad/s]"),
        ("wz", "chassis angular velocity about its own z axis [rad/s]"),
        ("hinge_r", "right wheel speed [rad/s]"),
        ("hinge_l", "left wheel speed [rad/s]"),
    ),
)
#: ``mjData.ctrl``: the actuators
MJ_CTRL = Layout(
    "MjCtrl",
    (("tau_r", "right wheel torque [N m]"), ("tau_l", "left wheel torque [N m]")),
)
#: a row of ``mjData.xfrc_applied`` (the chassis'): force, then torque, world frame
MJ_XFRC = Layout(
    "MjXfrc",
    (
        ("fx", "force, world x [N]"),
        ("fy", "force, world y [N]"),
        ("fz", "force, world z [N]"),
        ("tx", "torque about world x [N m]"),
        ("ty", "torque about world y [N m]"),
        ("tz", "torque about world z [N m]"),
    ),
)
#: the engine's state at a sample in the reduced model's terms
MJ_STATE = Layout(
    "MjState",
    (
        ("x", "tracked point x [m]"),
        ("y", "tracked point y [m]"),
        ("phi", "yaw in (-pi, pi] [rad]"),
        ("u", "linear velocity along the heading [m/s]"),
        ("w", "yaw rate (world z of the angular velocity) [rad/s]"),
        ("slip_r", "right wheel slip: rim speed r omega - ground speed u + b w [m/s]"),
        ("slip_l", "left wheel slip: r omega - (u - b w) [m/s]"),
        ("upz", "world z of the chassis' up axis [-] (1: level)"),
        ("z", "axle height [m]"),
    ),
)
#: what the controller reads: the measured state (``TrackingController.step``'s
#: ``state_meas``)
MEAS_STATE = Layout(
    "MeasState",
    (
        ("x", "measured x [m]"),
        ("y", "measured y [m]"),
        ("phi", "measured heading [rad]"),
        ("u", "measured linear velocity [m/s]"),
        ("w", "measured angular velocity [rad/s]"),
    ),
)
#: the bounds of the MuJoCo loop's quick check of each sample (simulate_mujoco._measured)
MJ_LIMITS = Layout(
    "MjLimits",
    (
        ("z_max", "highest axle [m]"),
        ("upz_min", "lowest world z of the chassis' up axis [-]"),
        ("spin_max", "fastest wheel [rad/s]"),
        ("bound", "largest |x|, |y|, |u|, |w| (control.state_bound)"),
    ),
)
#: the inputs of one engine step: wheel torques and the disturbance on the chassis
MJ_INPUT = Layout(
    "MjInput",
    (
        ("tau_r", "right wheel torque [N m]"),
        ("tau_l", "left wheel torque [N m]"),
        ("fx", "disturbance force, world x [N]"),
        ("fy", "disturbance force, world y [N]"),
        ("tz", "disturbance torque about world z [N m]"),
    ),
)

#: every layout above, by name
LAYOUTS = {
    lay.name: lay
    for lay in (
        ROBOT,
        KIN_GAINS,
        KIN_OUT,
        MOTOR,
        REFERENCE,
        REF_ROW,
        NOISE,
        STATE,
        CSTATE,
        STEP,
        SIGNALS,
        ACC,
        BATCH_ROW,
        HOLD,
        DIST,
        EST_ACC,
        SENSING,
        ACTUATION,
        CHAIN,
        MJ_QPOS,
        MJ_QVEL,
        MJ_CTRL,
        MJ_XFRC,
        MJ_STATE,
        MEAS_STATE,
        MJ_LIMITS,
        MJ_INPUT,
    )
}


# the namedtuple classes, under their own names (see Layout)
Robot = ROBOT.tuple
KinGains = KIN_GAINS.tuple
KinOut = KIN_OUT.tuple
Motor = MOTOR.tuple
Reference = REFERENCE.tuple
RefRow = REF_ROW.tuple
Noise = NOISE.tuple
State = STATE.tuple
CState = CSTATE.tuple
Step = STEP.tuple
Signals = SIGNALS.tuple
Acc = ACC.tuple
BatchRow = BATCH_ROW.tuple
Hold = HOLD.tuple
Dist = DIST.tuple
EstAcc = EST_ACC.tuple
Sensing = SENSING.tuple
Actuation = ACTUATION.tuple
Chain = CHAIN.tuple
MjQpos = MJ_QPOS.tuple
MjQvel = MJ_QVEL.tuple
MjCtrl = MJ_CTRL.tuple
MjXfrc = MJ_XFRC.tuple
MjState = MJ_STATE.tuple
MeasState = MEAS_STATE.tuple
MjLimits = MJ_LIMITS.tuple
MjInput = MJ_INPUT.tuple
assert all(globals()[k] is v.tuple for k, v in LAYOUTS.items())


# the compiled converters under plain names (numba resolves module globals, not attributes)
pack_robot = ROBOT.pack
pack_kin_gains = KIN_GAINS.pack
pack_motor = MOTOR.pack
pack_reference = REFERENCE.pack
pack_ref_row = REF_ROW.pack
pack_noise = NOISE.pack
pack_state = STATE.pack
pack_cstate = CSTATE.pack
pack_signals = SIGNALS.pack
pack_acc = ACC.pack
pack_dist = DIST.pack
pack_hold = HOLD.pack
pack_batch_row = BATCH_ROW.pack
pack_step = STEP.pack
pack_kin_out = KIN_OUT.pack
pack_mj_qpos = MJ_QPOS.pack
pack_mj_qvel = MJ_QVEL.pack
pack_mj_state = MJ_STATE.pack
gather_robot = ROBOT.gather
gather_kin_gains = KIN_GAINS.gather
gather_motor = MOTOR.gather
gather_ref_row = REF_ROW.gather
gather_noise = NOISE.gather
gather_state = STATE.gather
gather_cstate = CSTATE.gather
gather_acc = ACC.gather
gather_dist = DIST.gather
gather_hold = HOLD.gather
gather_signals = SIGNALS.gather
pack_sensing = SENSING.pack
pack_actuation = ACTUATION.pack
pack_chain = CHAIN.pack
pack_est_acc = EST_ACC.pack
gather_sensing = SENSING.gather
gather_actuation = ACTUATION.gather
gather_chain = CHAIN.gather
gather_est_acc = EST_ACC.gather
ZERO_EST_ACC = EST_ACC.zero
ZERO_NOISE = NOISE.zero
ZERO_ACC = ACC.zero
ZERO_MOTOR = MOTOR.zero


@dataclass(frozen=True)
class Blocks:
    """Consecutive blocks of rows (``(name, rows)``), e.g. the structure-of-arrays work buffer:
    ``offset[name]`` is the first row of a block, ``rows`` the total."""

    blocks: tuple[tuple[str, int], ...]

    @property
    def offset(self) -> dict[str, int]:
        out, row = {}, 0
        for name, n in self.blocks:
            out[name] = row
            row += n
        return out

    @property
    def rows(self) -> int:
        return sum(n for _, n in self.blocks)

    def offsets(self):
        """The offsets as a namedtuple (a compile-time constant when a kernel reads it)."""
        return namedtuple("WorkRows", [n for n, _ in self.blocks])(**self.offset)


#: rows of the structure-of-arrays work buffer (``W[row * LANES + lane]``), in order
WORK = Blocks(
    (
        ("x", STATE.size),
        ("cs", CSTATE.size),
        ("acc", ACC.size),
        ("hold", HOLD.size),
        ("dist", DIST.size),
        ("ref", REF_ROW.size),
        ("noise", NOISE.size),
        ("truep", ROBOT.size),
        ("nomp", ROBOT.size),
        ("kin", KIN_GAINS.size),
        ("motor", MOTOR.size),
        ("tau_max", 1),
        ("alive", 1),
        ("kstop", 1),
    )
)


#: the vector env's work buffer (:mod:`smctrack.envs._kernel`): :data:`WORK`'s rows (same
#: offsets), then the pending sample's ``Signals``, the torques applied over the last step and
#: each lane's times: t_k [s], the period h after it [s], its RK4 substep h / n_sub [s], the
#: trapezoid weight of sample k [s] and the length of the held interval after it [s]
#: (``simulate._weights``)
ENV_WORK = Blocks(
    (
        *WORK.blocks,
        ("pend", SIGNALS.size),
        ("applied", 2),
        ("tk", 1),
        ("h", 1),
        ("hs", 1),
        ("wt", 1),
        ("hk", 1),
    )
)


class Measured(NamedTuple):
    """What the controller reads at a sample: the measured pose (x [m], y [m], phi [rad]) with
    (c, s) = (cos phi, sin phi), velocities (u [m/s], w [rad/s]) and the velocity (xdot,
    ydot) [m/s] of the tracked point."""

    x: float
    y: float
    phi: float
    c: float
    s: float
    u: float
    w: float
    xdot: float
    ydot: float


class ControlParams(NamedTuple):
    """The controller's parameters: kinematic gains (a ``KinGains``), the law's gain tuple,
    the nominal robot (a ``Robot``) and the torque limit [N m] (inf: none)."""

    kin: tuple
    gains: tuple
    nominal: tuple
    tau_max: float


class PlantParams(NamedTuple):
    """The true plant: robot (a ``Robot``) and motor (a ``Motor``; ``on`` = 0: none)."""

    robot: tuple
    motor: tuple


class Tick(NamedTuple):
    """One control sample: time t_k [s], period h [s] after it, t_k - t_0 [s], first and last
    sample of the run."""

    t: float
    h: float
    t_rel: float
    first: bool
    last: bool


class Held(NamedTuple):
    """The inputs held over an RK4 substep as the plant takes them: the reduced force ``fb``
    [N] and torque ``tb`` [N m] of the held wheel torques, the held motor voltages ``v_r``,
    ``v_l`` [V] (read with a motor only)."""

    fb: float
    tb: float
    v_r: float
    v_l: float


class StageDist(NamedTuple):
    """The reduced disturbance (force [N], torque [N m]) at the stage times of one RK4 substep
    of length hs from t: ``start`` (t), ``mid`` (t + hs/2), ``end`` (t + hs)."""

    start: tuple
    mid: tuple
    end: tuple


class Pulses(NamedTuple):
    """A disturbance as the closed loop takes it: its pulses ``table`` (p, 4:
    ``Disturbance.as_array()``) and the code of its ``frame`` (0 reduced, 1 wheel)."""

    table: np.ndarray
    frame: int


class RunArrays(NamedTuple):
    """The arrays of one closed-loop run as the kernels take them (n samples, p pulses): ``x0``
    (7: a ``State``), ``t`` (n), ``ref`` (n, 11: ``RefRow``), ``truep`` and ``nomp`` (10:
    ``Robot``), ``kin`` (6: ``KinGains``), ``g`` (the law's gains), ``pulses`` (p, 4),
    ``motor`` (8: ``Motor``), ``noise`` (n or 0, 5: ``Noise``)."""

    x0: np.ndarray
    t: np.ndarray
    ref: np.ndarray
    truep: np.ndarray
    nomp: np.ndarray
    kin: np.ndarray
    g: np.ndarray
    pulses: np.ndarray
    motor: np.ndarray
    noise: np.ndarray


class BatchArrays(NamedTuple):
    """The arrays of R runs as the batch kernels take them: the fields of :class:`RunArrays`
    with a leading run axis R (``t`` shared; ``ref`` (1 or R, n, 11), ``noise`` (1 or R, n or
    0, 5)) and the torque limits ``tau_max`` (R) [N m]."""

    x0: np.ndarray
    t: np.ndarray
    ref: np.ndarray
    truep: np.ndarray
    nomp: np.ndarray
    kin: np.ndarray
    g: np.ndarray
    pulses: np.ndarray
    motor: np.ndarray
    noise: np.ndarray
    tau_max: np.ndarray

    @classmethod
    def of(cls, a: dict) -> BatchArrays:
        """From :func:`smctrack.engine.batch.batch_arrays` output."""
        return cls(*(a[f] for f in cls._fields))


class RxStep(NamedTuple):
    """The realism pack's inputs of one sample (:func:`smctrack.engine.simulate._sample_rx`):
    the sample's index ``k``, the carried ``Chain`` ``ch``, this sample's ``[noise]`` row
    ``nz`` (a ``Noise``) and external-fix noise ``fix`` (x [m], y [m], phi [rad]), the
    parameters ``rp`` = (``Sensing``, ``Actuation``) and the run's ``rx`` (a :class:`Realism`
    or a lane's view of it: the ring buffers)."""

    k: int
    ch: tuple
    nz: tuple
    fix: tuple
    rp: tuple
    rx: tuple


class Realism(NamedTuple):
    """The realism pack's arrays of one run (:mod:`smctrack.engine.chain`): ``sensing``
    (``SENSING``), ``actuation`` (``ACTUATION``), ``fixes`` (n or 0, 3: the external fixes'
    noise on x, y, phi, ``SensingParams.sample_fixes``), and the two ring buffers the kernel
    fills: ``meas`` (L_m, 5: the measurements x, y, phi, u, w of the last L_m samples,
    L_m >= measurement_delay + 1) and ``cmd`` (L_c, 2: the torque commands, L_c >= delay + 1)."""

    sensing: np.ndarray
    actuation: np.ndarray
    fixes: np.ndarray
    meas: np.ndarray
    cmd: np.ndarray


class BatchRealism(NamedTuple):
    """The realism pack's arrays of R runs: ``sensing`` (R, ``SENSING``), ``actuation`` (R,
    ``ACTUATION``), ``fixes`` (1 or R, n or 0, 3); each run's ring buffers are sized by the
    batch's largest delays (``meas_rows`` = largest measurement_delay + 1, ``cmd_rows`` = largest
    delay + 1)."""

    sensing: np.ndarray
    actuation: np.ndarray
    fixes: np.ndarray
    meas_rows: int
    cmd_rows: int

"""The complete tracking controller: adaptive kinematic law + dynamic sliding-mode law.

One step at sample t_k (compiled; the simulator and :class:`TrackingController` both call it):

1. errors, V_d, V_d' and dhat' from the kinematic law (eq. 7, 9, 10);
2. eps2 = V_d - V; surfaces and accelerations of the dynamic law per channel;
3. taubar = Mbar0 (V_d' + accel) + Cbar0(w) V, wheel torques tau = Bbar0^-1 taubar (the nominal
   model's inverse dynamics, :func:`smctrack.model.robot._inverse_dynamics`), clipped to +-tau_max;
4. controller state update for the next sample (forward Euler at the control period, as a digital
   controller does): eps1 += h eps2, dhat += h dhat' (projected).

Controller state: ``(eps1_u, eps1_w, dhat, s0_u, s0_w, z_u, z_w)``; s0 is set on the first step
(eq. 33); z is a per-channel internal state for laws that need one.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import ClassVar

import numpy as np
from numba import njit

from ..kernel.jit import piece
from ..kernel.layouts import (
    CSTATE,
    KIN_GAINS,
    REFERENCE,
    ROBOT,
    STEP,
    Blocks,
    ControlParams,
    CState,
    Measured,
    RefRow,
    Step,
    pack_cstate,
    pack_kin_gains,
    pack_robot,
    tuple_packer,
)
from ..kernel.shapes import check_array, float_vector
from ..kernel.tuples import strided_tuple
from ..kernel.vmath import vsincos
from ..model.reference import REF_COLUMNS
from ..model.robot import RobotParams, _inverse_dynamics
from .kinematic import KinematicGains, _kinematic
from .smc import CONTROLLERS, N_GAINS, LawParams, _channel_law, _initial_offset

__all__ = ["TrackingController", "StepOutput", "StepBuffers"]

#: signals returned by one step, in this order (the simulator writes them to its result)
STEP_SIGNALS = STEP.fields
_ref_sample = tuple_packer(REFERENCE.size)


@piece
def _init_cstate(kin):
    """Controller state at t0 (a ``CState``) for kinematic gains ``kin`` (a ``KinGains``)."""
    return CState(0.0, 0.0, kin.dhat0, 0.0, 0.0, 0.0, 0.0)


@piece
def _control(t_rel, h, first, ref, m, cs, par, kind):
    """One control step at sample time t_rel (time since t0), period h, law ``kind``.

    ``ref``: the reference row (a ``RefRow``); ``m``: the measurements (:class:`Measured`);
    ``cs``: the controller state (a ``CState``); ``par``: :class:`ControlParams`.
    Returns (tau_r, tau_l, next controller state, the ``Step`` signals).
    """
    eps1u, eps1w, dhat, s0u, s0w, zu, zw = cs
    g = par.gains
    e1, e2, e3, ud, wd, udd, wdd, dd = _kinematic(ref, m, dhat, par.kin)
    e2u = ud - m.u
    e2w = wd - m.w
    if first:
        s0u = _initial_offset(kind, g, eps1u, e2u)
        s0w = _initial_offset(kind, g, eps1w, e2w)
    s1, a1, zu_n = _channel_law(kind, g, t_rel, h, eps1u, e2u, s0u, zu)
    s2, a2, zw_n = _channel_law(kind, g, t_rel, h, eps1w, e2w, s0w, zw)
    tr_cmd, tl_cmd = _inverse_dynamics(udd + a1, wdd + a2, m.u, m.w, 0.0, 0.0, par.nominal)
    tau_max = par.tau_max
    tr = min(tau_max, max(-tau_max, tr_cmd))
    tl = min(tau_max, max(-tau_max, tl_cmd))
    kin = par.kin
    nxt = CState(
        eps1u + h * e2u,
        eps1w + h * e2w,
        min(kin.dhat_max, max(kin.dhat_min, dhat + h * dd)),
        s0u,
        s0w,
        zu_n,
        zw_n,
    )
    sig = Step(e1, e2, e3, ud, wd, udd, wdd, s1, s2, eps1u, eps1w, dhat, tr_cmd, tl_cmd)
    return tr, tl, nxt, sig


#: the parameter vector of :class:`TrackingController` (one array: each argument of a compiled
#: call costs dispatch time)
_PAR = Blocks(
    (
        ("kin", KIN_GAINS.size),
        ("nominal", ROBOT.size),
        ("tau_max", 1),
        ("h", 1),
        ("kind", 1),
        ("gains", 0),  # the law's N_GAINS, last: no offset depends on their number
    )
)
#: the controller state as stored by :class:`TrackingController`: a ``CState`` and a "first
#: step" flag; its output buffer: that state, the ``Step`` signals, (tau_r, tau_l)
_BUF = Blocks((("state", CSTATE.size), ("first", 1), ("step", STEP.size), ("tau", 2)))
_P, _B = _PAR.offsets(), _BUF.offsets()


@njit(cache=True, error_model="numpy")
def _control_py(t_rel, ref, X, xdot, ydot, cs, par, out):
    """One step for TrackingController.

    ``ref``: a reference row (REF_COLUMNS); ``par``: the layout ``_PAR`` (the law's gains
    last).  Writes the buffer
    ``_BUF``: the next state (first = 0), the signals and tau_r, tau_l.  ``cs`` is read
    completely before ``out`` is written, so ``cs`` may be ``out`` itself (step_into).
    """
    cp = ControlParams(
        pack_kin_gains(par[_P.kin :]),
        strided_tuple(par, _P.gains, 1, N_GAINS),  # type: ignore[call-arg]  # an @intrinsic
        pack_robot(par[_P.nominal :]),
        par[_P.tau_max],
    )
    sr, cr = vsincos(ref[2])
    rr = RefRow(*(_ref_sample(ref) + (cr, sr)))
    s, c = vsincos(X[2])
    m = Measured(X[0], X[1], X[2], c, s, X[3], X[4], xdot, ydot)
    first = cs[_B.first] != 0.0
    tr, tl, n, sig = _control(
        t_rel, par[_P.h], first, rr, m, pack_cstate(cs), cp, int(par[_P.kind])
    )
    for i in range(len(n)):
        out[_B.state + i] = n[i]
    out[_B.first] = 0.0
    for i in range(len(sig)):
        out[_B.step + i] = sig[i]
    out[_B.tau] = tr
    out[_B.tau + 1] = tl


class StepOutput(Mapping):
    """Signals of one controller step, as a read-only mapping of views into one array:
    ``tau`` (tau_r, tau_l) [N m], ``e`` (e1, e2, e3), ``vd`` (u_d, w_d), ``vd_dot``,
    ``s`` (surfaces), ``dhat``.  Built lazily: a step pays for what it reads."""

    __slots__ = ("_sig",)
    _FIELDS: ClassVar[dict[str, slice | int]] = {
        "tau": slice(_B.tau - _B.step, _B.tau - _B.step + 2),
        "e": STEP.span("e1", "e3"),
        "vd": STEP.span("u_d", "w_d"),
        "vd_dot": STEP.span("u_d_dot", "w_d_dot"),
        "s": STEP.span("s1", "s2"),
        "dhat": STEP["dhat"],
    }

    def __init__(self, sig: np.ndarray):
        self._sig = sig

    def __getitem__(self, key):
        return self._sig[self._FIELDS[key]]

    def __iter__(self):
        return iter(self._FIELDS)

    def __len__(self) -> int:
        return len(self._FIELDS)

    def __repr__(self) -> str:
        return f"StepOutput({ {k: self[k] for k in self} })"


class TrackingController:
    """Kinematic + dynamic controller with explicit state, for use outside the simulator.

    >>> import numpy as np, smctrack as st
    >>> ctrl = st.TrackingController(st.NTSMParams(), st.KinematicGains(), st.RobotParams(),
    ...                              period=1e-3)
    >>> ref = st.reference_robot(st.Sinusoid(), np.array([0.0, 1e-3]), d=0.3)
    >>> state = ctrl.init()
    >>> measured, xy_dot = [0.0, 0.0, np.pi / 3, 0.0, 0.0], [0.0, 0.0]   # (x, y, phi, u, w)
    >>> out, state = ctrl.step(0.0, ref.data[0], measured, xy_dot, state)
    >>> out["tau"].shape                           # wheel torques [N m]
    (2,)

    ``out`` is a :class:`StepOutput` (a mapping) with the wheel torques ``tau`` (2,) and the
    signals of the step; ``state`` a new array (the old one is left as it was).
    """

    def __init__(
        self,
        dynamic: LawParams,
        kinematic: KinematicGains,
        nominal: RobotParams,
        period: float,
        torque_limit: float | None = None,
    ):
        if not period > 0:
            raise ValueError(f"period: must be > 0, got {period}")
        self.spec = CONTROLLERS[dynamic.kind]
        self._g = dynamic.as_array()
        self._kin = kinematic.as_array()
        self._nomp = nominal.as_array()
        self._h = float(period)
        self._tmax = math.inf if torque_limit is None else float(torque_limit)
        check_array("kinematic", self._kin, (KIN_GAINS.size,))
        n_gains = self.spec.n_gains
        check_array("dynamic", self._g, (n_gains,))
        self._kernel = self.spec.kernel(_control_py)
        check_array("nominal", self._nomp, (ROBOT.size,))
        self._par = np.concatenate(
            [self._kin, self._nomp, [self._tmax, self._h, self.spec.code], self._g]
        )
        assert self._par.shape == (_PAR.rows + n_gains,)
        self._n_out = _BUF.rows

    def init(self) -> np.ndarray:
        """Initial controller state (eps1_u, eps1_w, dhat, s0_u, s0_w, z_u, z_w, first)."""
        return np.array([*_init_cstate_py(self._kin), 1.0])

    def step(self, t, ref_row, state_meas, xy_dot, state):
        """(out, next_state) for a reference row (REF_COLUMNS), the measured state
        (x, y, phi, u, w), the measured velocity (x', y') of the tracked point and the
        controller state (:meth:`init`); ``ValueError`` naming an argument of the wrong shape."""
        ref = float_vector("ref_row", ref_row, len(REF_COLUMNS))
        meas = float_vector("state_meas", state_meas, 5)
        xd = float_vector("xy_dot", xy_dot, 2)
        cs = float_vector("state", state, _B.step)
        buf = np.empty(self._n_out)
        self._kernel(float(t), ref, meas, float(xd[0]), float(xd[1]), cs, self._par, buf)
        return StepOutput(buf[_B.step :]), buf[: _B.step]

    def buffers(self) -> StepBuffers:
        """Preallocated state and outputs for :meth:`step_into` (set to the initial state)."""
        buf = np.empty(self._n_out)
        buf[: _B.step] = self.init()
        return StepBuffers(buf)

    def step_into(
        self,
        t: float,
        ref_row: np.ndarray,
        state_meas: np.ndarray,
        xdot: float,
        ydot: float,
        bufs: StepBuffers,
    ) -> None:
        """:meth:`step` without allocating: advances ``bufs.state`` in place and writes this
        step's signals into ``bufs`` (``bufs.tau`` [N m] and ``bufs.out``).

        For a real-time loop: ``ref_row`` and ``state_meas`` must be float64 arrays (REF_COLUMNS;
        x, y, phi, u, w), ``t``, ``xdot`` and ``ydot`` floats; nothing is converted or checked.
        """
        self._kernel(t, ref_row, state_meas, xdot, ydot, bufs.array, self._par, bufs.array)


class StepBuffers:
    """State and outputs of :meth:`TrackingController.step_into`, one float64 array with views:
    ``state`` (the controller state, advanced in place), ``out`` (a :class:`StepOutput` of this
    step's signals) and ``tau`` (tau_r, tau_l) [N m]."""

    __slots__ = ("array", "state", "out", "tau")

    def __init__(self, array: np.ndarray):
        self.array = array
        self.state = array[: _B.step]
        self.out = StepOutput(array[_B.step :])
        self.tau = array[_B.tau : _B.tau + 2]


@njit(cache=True, error_model="numpy")
def _init_cstate_py(kin):
    return np.array(_init_cstate(pack_kin_gains(kin)))

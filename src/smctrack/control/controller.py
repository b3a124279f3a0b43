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

from ..engine.shapes import check_array, float_vector
from ..engine.tuples import strided_tuple
from ..engine.vmath import vsincos
from ..model.reference import REF_COLUMNS
from ..model.robot import N_ROBOT, RobotParams, _inverse_dynamics, _t6, _trobot
from .kinematic import K_DHAT0, K_DMAX, K_DMIN, KinematicGains, _kinematic
from .smc import CONTROLLERS, N_GAINS, LawParams, _channel_law, _initial_offset

__all__ = ["TrackingController", "StepOutput", "StepBuffers"]

N_CSTATE = 7
C_EPS1U, C_EPS1W, C_DHAT, C_S0U, C_S0W, C_ZU, C_ZW = range(N_CSTATE)
#: signals returned by one step, in this order (the simulator writes them to its result)
STEP_SIGNALS = (
    "e1",
    "e2",
    "e3",
    "u_d",
    "w_d",
    "u_d_dot",
    "w_d_dot",
    "s1",
    "s2",
    "eps1_u",
    "eps1_w",
    "dhat",
    "tau_r_cmd",
    "tau_l_cmd",
)


@njit(cache=True, error_model="numpy", forceinline=True)
def _init_cstate(kp):
    """Controller state at t0: (eps1_u, eps1_w, dhat, s0_u, s0_w, z_u, z_w)."""
    return (0.0, 0.0, kp[K_DHAT0], 0.0, 0.0, 0.0, 0.0)


@njit(cache=True, error_model="numpy", forceinline=True)
def _control(
    t_rel, first, ref, x, y, phi, c, s, u, w, xdot, ydot, cs, kp, kind, g, nomp, tau_max, h
):
    """One control step at sample time t_rel (time since t0); (c, s) = (cos phi, sin phi).

    Returns (tau_r, tau_l, next controller state, signals of STEP_SIGNALS).
    """
    eps1u, eps1w, dhat, s0u, s0w, zu, zw = cs
    e1, e2, e3, ud, wd, udd, wdd, dd = _kinematic(ref, x, y, phi, c, s, u, w, xdot, ydot, dhat, kp)
    e2u = ud - u
    e2w = wd - w
    if first:
        s0u = _initial_offset(kind, g, eps1u, e2u)
        s0w = _initial_offset(kind, g, eps1w, e2w)
    s1, a1, zu_n = _channel_law(kind, g, t_rel, h, eps1u, e2u, s0u, zu)
    s2, a2, zw_n = _channel_law(kind, g, t_rel, h, eps1w, e2w, s0w, zw)
    tr_cmd, tl_cmd = _inverse_dynamics(udd + a1, wdd + a2, u, w, 0.0, 0.0, nomp)
    tr = min(tau_max, max(-tau_max, tr_cmd))
    tl = min(tau_max, max(-tau_max, tl_cmd))
    nxt = (
        eps1u + h * e2u,
        eps1w + h * e2w,
        min(kp[K_DMAX], max(kp[K_DMIN], dhat + h * dd)),
        s0u,
        s0w,
        zu_n,
        zw_n,
    )
    sig = (e1, e2, e3, ud, wd, udd, wdd, s1, s2, eps1u, eps1w, dhat, tr_cmd, tl_cmd)
    return tr, tl, nxt, sig


@njit(cache=True, error_model="numpy")
def _control_py(t_rel, ref, X, xdot, ydot, cs, par, out):
    """One step for TrackingController (few arguments: each costs dispatch time).

    ``ref``: a reference row (REF_COLUMNS); ``par`` packs (kinematic gains (6), law gains
    (N_GAINS), nominal robot (N_ROBOT), tau_max, h, kind).  Writes the next state (first = 0)
    into out[:N_CSTATE + 1], then the signals STEP_SIGNALS and tau_r, tau_l.  ``cs`` is read
    completely before ``out`` is written, so ``cs`` may be ``out`` itself (step_into).
    """
    kp = _t6(par[0:6])
    g: tuple = strided_tuple(par, 6, 1, N_GAINS)  # type: ignore[call-arg]  # an @intrinsic
    nomp = _trobot(par[6 + N_GAINS : 6 + N_GAINS + N_ROBOT])
    tau_max = par[6 + N_GAINS + N_ROBOT]
    h = par[7 + N_GAINS + N_ROBOT]
    kind = int(par[8 + N_GAINS + N_ROBOT])
    sr, cr = vsincos(ref[2])
    rr = (ref[0], ref[1], ref[2], ref[3], ref[4], ref[5], ref[6], ref[7], ref[8], cr, sr)
    s, c = vsincos(X[2])
    tr, tl, n, g_ = _control(
        t_rel,
        cs[N_CSTATE] != 0.0,
        rr,
        X[0],
        X[1],
        X[2],
        c,
        s,
        X[3],
        X[4],
        xdot,
        ydot,
        (cs[0], cs[1], cs[2], cs[3], cs[4], cs[5], cs[6]),
        kp,
        kind,
        g,
        nomp,
        tau_max,
        h,
    )
    for i in range(N_CSTATE):
        out[i] = n[i]
    out[N_CSTATE] = 0.0
    for i in range(len(g_)):
        out[N_CSTATE + 1 + i] = g_[i]
    out[-2] = tr
    out[-1] = tl


class StepOutput(Mapping):
    """Signals of one controller step, as a read-only mapping of views into one array:
    ``tau`` (tau_r, tau_l) [N m], ``e`` (e1, e2, e3), ``vd`` (u_d, w_d), ``vd_dot``,
    ``s`` (surfaces), ``dhat``.  Built lazily: a step pays for what it reads."""

    __slots__ = ("_sig",)
    _FIELDS: ClassVar[dict[str, slice | int]] = {
        "tau": slice(14, 16),
        "e": slice(0, 3),
        "vd": slice(3, 5),
        "vd_dot": slice(5, 7),
        "s": slice(7, 9),
        "dhat": 11,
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
        self._kp = kinematic.as_array()
        self._nomp = nominal.as_array()
        self._h = float(period)
        self._tmax = math.inf if torque_limit is None else float(torque_limit)
        check_array("kinematic", self._kp, (6,))
        n_gains = N_GAINS if self.spec.builtin else self._g.size  # a registered law's own
        check_array("dynamic", self._g, (n_gains,))
        self._kernel = (
            _control_py
            if self.spec.builtin
            else CONTROLLERS.kernel(self.spec.name, _control_py, n_gains)
        )
        check_array("nominal", self._nomp, (N_ROBOT,))
        self._par = np.concatenate(
            [self._kp, self._g, self._nomp, [self._tmax, self._h, self.spec.code]]
        )
        self._n_out = N_CSTATE + 1 + len(STEP_SIGNALS) + 2

    def init(self) -> np.ndarray:
        """Initial controller state (eps1_u, eps1_w, dhat, s0_u, s0_w, z_u, z_w, first)."""
        return np.array([*_init_cstate_py(self._kp), 1.0])

    def step(self, t, ref_row, state_meas, xy_dot, state):
        """(out, next_state) for a reference row (REF_COLUMNS), the measured state
        (x, y, phi, u, w), the measured velocity (x', y') of the tracked point and the
        controller state (:meth:`init`); ``ValueError`` naming an argument of the wrong shape."""
        ref = float_vector("ref_row", ref_row, len(REF_COLUMNS))
        meas = float_vector("state_meas", state_meas, 5)
        xd = float_vector("xy_dot", xy_dot, 2)
        cs = float_vector("state", state, N_CSTATE + 1)
        buf = np.empty(self._n_out)
        self._kernel(float(t), ref, meas, float(xd[0]), float(xd[1]), cs, self._par, buf)
        return StepOutput(buf[N_CSTATE + 1 :]), buf[: N_CSTATE + 1]

    def buffers(self) -> StepBuffers:
        """Preallocated state and outputs for :meth:`step_into` (set to the initial state)."""
        buf = np.empty(self._n_out)
        buf[: N_CSTATE + 1] = self.init()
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
        self.state = array[: N_CSTATE + 1]
        self.out = StepOutput(array[N_CSTATE + 1 :])
        self.tau = array[-2:]


@njit(cache=True, error_model="numpy")
def _init_cstate_py(kp):
    return np.array(_init_cstate(kp))

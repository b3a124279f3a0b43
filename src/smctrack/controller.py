"""The complete tracking controller: adaptive kinematic law + dynamic sliding-mode law.

One step at sample t_k (compiled; the simulator and :class:`TrackingController` both call it):

1. errors, V_d, V_d' and dhat' from the kinematic law (eq. 7, 9, 10);
2. eps2 = V_d - V; surfaces and accelerations of the dynamic law per channel;
3. taubar = Mbar0 (V_d' + accel) + Cbar0(w) V, wheel torques tau = Bbar0^-1 taubar, clipped to
   +-tau_max;
4. controller state update for the next sample (forward Euler at the control period, as a digital
   controller does): eps1 += h eps2, dhat += h dhat' (projected).

Controller state: ``(eps1_u, eps1_w, dhat, s0_u, s0_w)``; s0 is set on the first step (eq. 33).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .kinematic import K_DHAT0, K_DMAX, K_DMIN, KinematicGains, _kinematic
from .result import COL
from .robot import P_IBAR, P_MBAR, P_MCD, RobotParams, _reduced_to_wheel
from .smc import CONTROLLERS, _initial_offset, _SMCParams, _surface_term

__all__ = ["TrackingController"]

N_CSTATE = 5
C_EPS1U, C_EPS1W, C_DHAT, C_S0U, C_S0W = range(N_CSTATE)


@njit(cache=True)
def _init_cstate(kp, cs):
    cs[C_EPS1U] = 0.0
    cs[C_EPS1W] = 0.0
    cs[C_DHAT] = kp[K_DHAT0]
    cs[C_S0U] = 0.0
    cs[C_S0W] = 0.0


@njit(cache=True)
def _controller_step(t_rel, first, ref, X, xdot, ydot, cs, kp, kind, g, nomp, tau_max, h, row,
                     kin):
    """One control step; writes the signals of ``row`` (see result.SIGNAL_COLUMNS) and updates
    the controller state ``cs`` in place for the next sample.  Returns (tau_r, tau_l)."""
    dhat = cs[C_DHAT]
    _kinematic(ref, X, xdot, ydot, dhat, kp, kin)
    u, w = X[3], X[4]
    e2u = kin[3] - u
    e2w = kin[4] - w
    if first:
        cs[C_S0U] = _initial_offset(kind, g, cs[C_EPS1U], e2u)
        cs[C_S0W] = _initial_offset(kind, g, cs[C_EPS1W], e2w)
    s1, a1 = _surface_term(kind, g, t_rel, cs[C_EPS1U], e2u, cs[C_S0U])
    s2, a2 = _surface_term(kind, g, t_rel, cs[C_EPS1W], e2w, cs[C_S0W])
    mcd = nomp[P_MCD]
    force = nomp[P_MBAR] * (kin[5] + a1) - mcd * w * w
    torque = nomp[P_IBAR] * (kin[6] + a2) + mcd * u * w
    tr_cmd, tl_cmd = _reduced_to_wheel(force, torque, nomp)
    tr = min(tau_max, max(-tau_max, tr_cmd))
    tl = min(tau_max, max(-tau_max, tl_cmd))
    for i in range(7):
        row[5 + i] = kin[i]
    row[12] = tr
    row[13] = tl
    row[14] = s1
    row[15] = s2
    row[16] = cs[C_EPS1U]
    row[17] = cs[C_EPS1W]
    row[18] = dhat
    row[21] = tr_cmd
    row[22] = tl_cmd
    # state update for t_{k+1}
    cs[C_EPS1U] += h * e2u
    cs[C_EPS1W] += h * e2w
    cs[C_DHAT] = min(kp[K_DMAX], max(kp[K_DMIN], dhat + h * kin[7]))
    return tr, tl


class TrackingController:
    """Kinematic + dynamic controller with explicit state, for use outside the simulator.

    >>> ctrl = TrackingController(NTSMParams(), KinematicGains(), RobotParams(), period=1e-3)
    >>> state = ctrl.init()
    >>> out, state = ctrl.step(t, ref_row, measured_state, measured_xy_dot, state)

    ``out`` is a dict with the wheel torques ``tau`` (2,) and the signals of the step.
    """

    def __init__(self, dynamic: _SMCParams, kinematic: KinematicGains, nominal: RobotParams,
                 period: float, torque_limit: float | None = None):
        if not period > 0:
            raise ValueError(f"period: must be > 0, got {period}")
        self.spec = CONTROLLERS[dynamic.kind]
        self._g = dynamic.as_array()
        self._kp = kinematic.as_array()
        self._nomp = nominal.as_array()
        self._h = float(period)
        self._tmax = math.inf if torque_limit is None else float(torque_limit)
        self._row = np.zeros(len(COL))
        self._kin = np.zeros(8)

    def init(self) -> np.ndarray:
        cs = np.zeros(N_CSTATE)
        _init_cstate(self._kp, cs)
        return np.append(cs, 1.0)  # last entry: "first step pending"

    def step(self, t, ref_row, state_meas, xy_dot, state):
        cs = np.array(state[:N_CSTATE], dtype=float)
        first = bool(state[N_CSTATE])
        tr, tl = _controller_step(
            float(t), first, np.asarray(ref_row, dtype=float), np.asarray(state_meas, dtype=float),
            float(xy_dot[0]), float(xy_dot[1]), cs, self._kp, self.spec.code, self._g,
            self._nomp, self._tmax, self._h, self._row, self._kin,
        )
        out = {
            "tau": np.array([tr, tl]),
            "e": self._row[5:8].copy(),
            "vd": self._row[8:10].copy(),
            "vd_dot": self._row[10:12].copy(),
            "s": self._row[14:16].copy(),
            "dhat": float(self._row[18]),
        }
        return out, np.append(cs, 0.0)

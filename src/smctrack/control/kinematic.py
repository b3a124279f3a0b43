"""Adaptive kinematic controller: velocity command V_d (eq. 9) and the estimate d-hat.

Errors in the robot frame (eq. 7)::

    e1 =  cos(phi) (x_r - x) + sin(phi) (y_r - y)
    e2 = -sin(phi) (x_r - x) + cos(phi) (y_r - y)
    e3 =  phi_r - phi

Velocity command (eq. 9), the Kanayama law on the axle-midpoint error with d-hat for d::

    u_d = u_r cos e3 + k1 (e1 + dhat (1 - cos e3))
    w_d = w_r + u_r (e2 - dhat sin e3) + k2 sin e3

Adaptive law.  Erratum: (10) as printed has the wrong sign on its second term; the law consistent
with (12)-(13) -- the one used here -- is::

    dhat' = gamma_d [ (u_r cos e3 - u)(1 - cos e3) - u_r sin^2 e3 ]

(gamma_d = 1 in the paper).  With u = u_d and w = w_d this gives L1' = -k1 (e1 + dhat(1 - cos e3))^2
- k2 sin^2 e3 <= 0 for the Lyapunov function (11) with dtilde^2 / (2 gamma_d).  An optional
projection keeps dhat in [dhat_min, dhat_max] (dhat' is set to 0 when it would leave the interval).

The time derivative V_d' (the Z_d'' of the dynamic laws) is analytic: the chain rule through
e', dhat', u_r' and w_r'.  e' is evaluated from the *measured* velocity of the tracked point
(x', y') rather than from (8) with the unknown d, so it is the exact derivative of the errors::

    e1' =  w e2 + cos(phi)(x_r' - x') + sin(phi)(y_r' - y')
    e2' = -w e1 - sin(phi)(x_r' - x') + cos(phi)(y_r' - y')
    e3' =  w_r - w
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np
from numba import njit
from pydantic import BaseModel, ConfigDict, Field, model_validator

from ..kernel.jit import piece
from ..kernel.layouts import (
    KIN_GAINS,
    KIN_OUT,
    KinOut,
    Measured,
    pack_kin_gains,
    pack_ref_row,
)
from ..kernel.shapes import float_vector
from ..kernel.vmath import vsincos
from ..model.reference import REF_COLUMNS, augment_reference
from .registry import Tunable

__all__ = ["KinematicGains", "kinematic_law"]


class KinematicGains(BaseModel):
    """Gains and adaptation settings of the kinematic law (9)-(10) (the ``[kinematic]`` table).

    ``k1``, ``k2`` [1/s] weigh the tracking errors in the velocity command V_d;
    ``adaptation_gain`` (gamma_d; 0 freezes the estimate) drives the estimate of the offset d,
    which starts at ``dhat0`` [m] and is projected onto the interval from ``dhat_min`` to
    ``dhat_max`` [m] when they are given.

    Examples:
        >>> import smctrack as st
        >>> st.KinematicGains(k1=0.3, k2=0.3, dhat_min=0.0, dhat_max=0.5).k1
        0.3
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    #: the gains ``smctrack tune`` searches with ``[tune] kinematic = "joint"`` or ``"shared"``
    #: (default ranges; ``[tune.kinematic_gains.NAME]`` narrows or widens them, docs/tuning.md):
    #: two decades either side of 0.19 for k1, k2, and of the paper's 1 for gamma_d (0, which
    #: freezes the estimate, lies outside a log range)
    TUNABLE: ClassVar[dict[str, Tunable]] = {
        "k1": Tunable(0.01, 10.0, "log"),
        "k2": Tunable(0.01, 10.0, "log"),
        "adaptation_gain": Tunable(0.01, 100.0, "log"),
    }

    k1: float = Field(0.19, gt=0, allow_inf_nan=False)
    k2: float = Field(0.19, gt=0, allow_inf_nan=False)
    adaptation_gain: float = Field(1.0, ge=0, allow_inf_nan=False, description="gamma_d; 0 = off")
    dhat0: float = Field(0.0, allow_inf_nan=False, description="initial estimate of d [m]")
    dhat_min: float | None = Field(
        None, allow_inf_nan=False, description="projection lower bound [m]; none if absent"
    )
    dhat_max: float | None = Field(
        None, allow_inf_nan=False, description="projection upper bound [m]; none if absent"
    )

    @model_validator(mode="after")
    def _bounds(self):
        lo = -math.inf if self.dhat_min is None else self.dhat_min
        hi = math.inf if self.dhat_max is None else self.dhat_max
        if not lo <= self.dhat0 <= hi:
            raise ValueError(
                f"dhat0: must lie in [dhat_min, dhat_max] = [{lo}, {hi}], got {self.dhat0}"
            )
        return self

    def as_array(self) -> np.ndarray:
        """Layout read by the compiled kernel (:data:`smctrack.kernel.layouts.KIN_GAINS`)."""
        lo = -math.inf if self.dhat_min is None else self.dhat_min
        hi = math.inf if self.dhat_max is None else self.dhat_max
        return np.array(
            KIN_GAINS.tuple(
                k1=self.k1,
                k2=self.k2,
                gamma_d=self.adaptation_gain,
                dhat0=self.dhat0,
                dhat_min=lo,
                dhat_max=hi,
            )
        )


@piece
def _kinematic(ref, m, dhat, kin):
    """Eq. (7), (9), (10) and the analytic V_d'.

    ref: one reference row (a ``RefRow``: ReferenceSamples.data plus cos phi_r, sin phi_r);
    m: the measurements (a :class:`~smctrack.kernel.layouts.Measured`); kin: the gains (a
    ``KinGains``).  Returns a ``KinOut``: (e1, e2, e3, u_d, w_d, u_d', w_d', dhat').
    """
    xr, yr, phr, ur, wr = ref.x, ref.y, ref.phi, ref.u, ref.w
    urd, wrd, xrd, yrd = ref.u_dot, ref.w_dot, ref.x_dot, ref.y_dot
    cr, sr = ref.cos_phi, ref.sin_phi
    x, y, phi, c, s, u, w, xdot, ydot = m
    k1, k2, gam = kin.k1, kin.k2, kin.gamma_d
    dx, dy = xr - x, yr - y
    e1 = c * dx + s * dy
    e2 = -s * dx + c * dy
    e3 = phr - phi
    c3 = cr * c + sr * s  # cos(phi_r - phi)
    s3 = sr * c - cr * s  # sin(phi_r - phi)
    # eq. (9)
    ud = ur * c3 + k1 * (e1 + dhat * (1.0 - c3))
    wd = wr + ur * (e2 - dhat * s3) + k2 * s3
    # eq. (10), consistent sign (see module docstring), with projection
    dd = gam * ((ur * c3 - u) * (1.0 - c3) - ur * s3 * s3)
    if (dhat <= kin.dhat_min and dd < 0.0) or (dhat >= kin.dhat_max and dd > 0.0):
        dd = 0.0
    # exact error derivatives from measured velocities
    dxd, dyd = xrd - xdot, yrd - ydot
    e1d = w * e2 + c * dxd + s * dyd
    e2d = -w * e1 - s * dxd + c * dyd
    e3d = wr - w
    ud_dot = urd * c3 - ur * s3 * e3d + k1 * (e1d + dd * (1.0 - c3) + dhat * s3 * e3d)
    wd_dot = wrd + urd * (e2 - dhat * s3) + ur * (e2d - dd * s3 - dhat * c3 * e3d) + k2 * c3 * e3d
    return KinOut(e1, e2, e3, ud, wd, ud_dot, wd_dot, dd)


@njit(cache=True, error_model="numpy")
def _kinematic_array(ref, X, xdot, ydot, dhat, kin):
    s, c = vsincos(X[2])
    m = Measured(X[0], X[1], X[2], c, s, X[3], X[4], xdot, ydot)
    return np.array(_kinematic(pack_ref_row(ref), m, dhat, pack_kin_gains(kin)))


def kinematic_law(ref_row, state, xdot, ydot, dhat, gains: KinematicGains) -> dict:
    """Evaluate the kinematic controller once (Python convenience around the compiled law).

    ``ref_row``: one reference sample (REF_COLUMNS, 9 values); ``state``: (x, y, phi, u, w);
    ``ValueError`` naming either when it has another shape.  Returns a dict with e (3,),
    vd (2,), vd_dot (2,) and dhat_dot.
    """
    ref = float_vector("ref_row", ref_row, len(REF_COLUMNS))
    out = _kinematic_array(
        augment_reference(ref)[0],
        float_vector("state", state, 5),
        float(xdot),
        float(ydot),
        float(dhat),
        gains.as_array(),
    )
    return {
        "e": out[KIN_OUT.span("e1", "e3")].copy(),
        "vd": out[KIN_OUT.span("u_d", "w_d")].copy(),
        "vd_dot": out[KIN_OUT.span("u_d_dot", "w_d_dot")].copy(),
        "dhat_dot": float(out[KIN_OUT["dhat_dot"]]),
    }

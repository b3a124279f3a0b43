"""Differential-drive robot: parameters and the reduced torque-level plant.

The paper (eq. 1-3) uses the reduced model in V = (u, w) but does not print it.  The model below is
the standard one (Fukao, Nakagawa & Adachi, IEEE T-RA 2000) for a platform whose tracked point P_c
(centre of mass) lies a distance d ahead of the axle midpoint::

    m    = m_c + 2 m_w,            I    = m_c d^2 + 2 m_w b^2 + I_c + 2 I_m
    mbar = m + 2 I_w / r^2,        Ibar = I + 2 b^2 I_w / r^2
    mbar u' - m_c d w^2 = (tau_r + tau_l) / r + taubar_d1
    Ibar w' + m_c d u w = b (tau_r - tau_l) / r + taubar_d2
    x' = u cos(phi) - d w sin(phi),  y' = u sin(phi) + d w cos(phi),  phi' = w      (eq. 2-3)

i.e. Mbar V' + Cbar(w) V = Bbar tau + taubar_d with Mbar = diag(mbar, Ibar),
Cbar = [[0, -m_c d w], [m_c d w, 0]] and Bbar = (1/r) [[1, 1], [b, -b]].  Cbar is skew, so with no
input the kinetic energy (1/2) V^T Mbar V is conserved.

State layout everywhere: ``(x, y, phi, u, w)``; torque layout: ``(tau_r, tau_l)``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import njit
from pydantic import BaseModel, ConfigDict, Field

from ..kernel.jit import piece
from ..kernel.layouts import ROBOT
from ..kernel.shapes import float_vector
from ..kernel.vmath import vsincos

__all__ = [
    "RobotParams",
    "Uncertainty",
    "plant_derivative",
    "kinetic_energy",
    "wheel_to_reduced",
    "reduced_to_wheel",
]

_FROZEN = ConfigDict(frozen=True, extra="forbid")

#: Parameters that describe mass or inertia and may be perturbed by an uncertainty factor.
INERTIAL_FIELDS = ("m_c", "m_w", "I_c", "I_w", "I_m")


class RobotParams(BaseModel):
    """Physical parameters of the differential-drive robot (SI units).

    Defaults are the standard set used with this model (docs/model.md, "Plant").
    """

    model_config = _FROZEN

    b: float = Field(0.75, gt=0, allow_inf_nan=False, description="half axle width [m]")
    d: float = Field(0.3, ge=0, allow_inf_nan=False, description="offset of tracked point [m]")
    r: float = Field(0.15, gt=0, allow_inf_nan=False, description="wheel radius [m]")
    m_c: float = Field(30.0, gt=0, allow_inf_nan=False, description="platform mass [kg]")
    m_w: float = Field(1.0, ge=0, allow_inf_nan=False, description="wheel mass [kg]")
    I_c: float = Field(15.625, gt=0, allow_inf_nan=False, description="platform inertia [kg m^2]")
    I_w: float = Field(0.005, ge=0, allow_inf_nan=False, description="wheel spin inertia [kg m^2]")
    I_m: float = Field(0.0025, ge=0, allow_inf_nan=False, description="wheel diameter inertia")

    @property
    def m(self) -> float:
        return self.m_c + 2.0 * self.m_w

    @property
    def I(self) -> float:  # noqa: E743 - the paper's symbol
        return self.m_c * self.d**2 + 2.0 * self.m_w * self.b**2 + self.I_c + 2.0 * self.I_m

    @property
    def mbar(self) -> float:
        return self.m + 2.0 * self.I_w / self.r**2

    @property
    def Ibar(self) -> float:
        return self.I + 2.0 * self.b**2 * self.I_w / self.r**2

    @property
    def M(self) -> np.ndarray:
        """Reduced mass matrix Mbar = diag(mbar, Ibar)."""
        return np.diag([self.mbar, self.Ibar])

    @property
    def B(self) -> np.ndarray:
        """Reduced input matrix Bbar: taubar = Bbar @ (tau_r, tau_l)."""
        return np.array([[1.0, 1.0], [self.b, -self.b]]) / self.r

    def C(self, w: float) -> np.ndarray:
        """Reduced Coriolis matrix Cbar(w)."""
        k = self.m_c * self.d * w
        return np.array([[0.0, -k], [k, 0.0]])

    def perturbed(self, uncertainty: Uncertainty) -> RobotParams:
        """The true plant: each inertial parameter multiplied by its uncertainty factor."""
        return self.model_copy(
            update={f: getattr(self, f) * getattr(uncertainty, f) for f in INERTIAL_FIELDS}
        )

    def as_array(self) -> np.ndarray:
        """Flat layout used by the compiled kernels (:data:`smctrack.kernel.layouts.ROBOT`):
        mbar, Ibar, m_c d, d, r, b and the reciprocals 1/mbar, 1/Ibar, 1/r, 1/b (the kernels
        multiply instead of dividing)."""
        mbar, ibar = self.mbar, self.Ibar
        return np.array(
            ROBOT.tuple(
                mbar=mbar,
                ibar=ibar,
                mcd=self.m_c * self.d,
                d=self.d,
                r=self.r,
                b=self.b,
                inv_mbar=1.0 / mbar,
                inv_ibar=1.0 / ibar,
                inv_r=1.0 / self.r,
                inv_b=1.0 / self.b,
            )
        )

    def layout(self) -> Any:
        """:meth:`as_array` as the ``Robot`` namedtuple the compiled physics takes."""
        return ROBOT.of(self.as_array())


class Uncertainty(BaseModel):
    """Multiplicative factor on each inertial parameter of the true plant (1 = exact model).

    The paper's study uses 1.2 on every field ("+20 %"); b, r and d are not perturbed.
    """

    model_config = _FROZEN

    m_c: float = Field(1.0, gt=0, allow_inf_nan=False)
    m_w: float = Field(1.0, gt=0, allow_inf_nan=False)
    I_c: float = Field(1.0, gt=0, allow_inf_nan=False)
    I_w: float = Field(1.0, gt=0, allow_inf_nan=False)
    I_m: float = Field(1.0, gt=0, allow_inf_nan=False)


# --------------------------------------------------------------------------------------------
# compiled physics (written once; the Python API and the closed-loop kernel both call these)


@piece
def _wheel_to_reduced(tau_r, tau_l, p):
    """taubar = Bbar tau."""
    return (tau_r + tau_l) * p.inv_r, p.b * (tau_r - tau_l) * p.inv_r


@piece
def _reduced_to_wheel(force, torque, p):
    """tau = Bbar^-1 taubar."""
    half_r = 0.5 * p.r
    tb = torque * p.inv_b
    return half_r * (force + tb), half_r * (force - tb)


@piece
def _wheel_speeds(u, w, p):
    """Wheel angular velocities (omega_r, omega_l) [rad/s] = ((u +- b w) / r)."""
    return (u + p.b * w) * p.inv_r, (u - p.b * w) * p.inv_r


@piece
def _inverse_dynamics(du, dw, u, w, f_ext, t_ext, p):
    """Wheel torques (tau_r, tau_l) under which the model ``p`` at velocities (u, w), with the
    reduced external input (f_ext, t_ext) acting too, accelerates at (du, dw): the inverse of
    :func:`_rhs_cs`, tau = Bbar^-1 (Mbar V' - C(w) V - taubar_ext).

    The controller calls it with its nominal model and no external input (taubar = Mbar0
    (V_d' + accel) + Cbar0 V), the kinematic-only baseline with the true plant and the
    disturbance (the torque the true plant needs for V = V_d).
    """
    mcd = p.mcd
    force = p.mbar * du - mcd * w * w - f_ext
    torque = p.ibar * dw + mcd * u * w - t_ext
    return _reduced_to_wheel(force, torque, p)


@piece
def _rhs_cs(c, s, u, w, force, torque, p):
    """Plant derivative (eq. 1-3) with (c, s) = (cos phi, sin phi) and velocities (u, w).

    ``force`` and ``torque`` are the total generalized inputs Bbar tau + taubar_d; ``p`` a
    ``Robot`` (:data:`smctrack.kernel.layouts.ROBOT`).  Returns a 5-tuple; pure, no side effects.
    """
    d = p.d
    return (
        u * c - d * w * s,
        u * s + d * w * c,
        w,
        (force + p.mcd * w * w) * p.inv_mbar,
        (torque - p.mcd * u * w) * p.inv_ibar,
    )


@piece
def _rk4_update(x, y, phi, u, w, a, b, c, e, hs):
    """The RK4 step of (x, y, phi, u, w) over hs from its four stage derivatives a, b, c, e
    (each as :func:`_rhs_cs` returns it): x + hs/6 (a + 2 b + 2 c + e)."""
    k = hs / 6.0
    x += k * (a[0] + 2.0 * b[0] + 2.0 * c[0] + e[0])
    y += k * (a[1] + 2.0 * b[1] + 2.0 * c[1] + e[1])
    phi += k * (a[2] + 2.0 * b[2] + 2.0 * c[2] + e[2])
    u += k * (a[3] + 2.0 * b[3] + 2.0 * c[3] + e[3])
    w += k * (a[4] + 2.0 * b[4] + 2.0 * c[4] + e[4])
    return x, y, phi, u, w


@piece
def _rhs(phi, u, w, force, torque, p):
    """Plant derivative at heading phi (see :func:`_rhs_cs`)."""
    s, c = vsincos(phi)
    return _rhs_cs(c, s, u, w, force, torque, p)


@njit(cache=True, error_model="numpy")
def _rhs_array(X, tau_r, tau_l, dist_force, dist_torque, p):
    """:func:`_rhs` of the state vector X under wheel torques plus a reduced disturbance."""
    force, torque = _wheel_to_reduced(tau_r, tau_l, p)
    return np.array(_rhs(X[2], X[3], X[4], force + dist_force, torque + dist_torque, p))


def plant_derivative(state, torque, params: RobotParams, disturbance=(0.0, 0.0)) -> np.ndarray:
    """f(state, torque, params) -> d(state)/dt for the reduced model.

    ``state`` = (x, y, phi, u, w); ``torque`` = wheel torques (tau_r, tau_l) [N m];
    ``disturbance`` = taubar_d = (force [N], torque [N m]) in reduced coordinates.
    ``ValueError`` naming the argument when one has another length.
    """
    X = float_vector("state", state, 5)
    tau = float_vector("torque", torque, 2)
    dist = float_vector("disturbance", disturbance, 2)
    p = params.layout()
    return _rhs_array(X, float(tau[0]), float(tau[1]), float(dist[0]), float(dist[1]), p)


def kinetic_energy(state, params: RobotParams) -> float | np.ndarray:
    """Kinetic energy (1/2) V^T Mbar V [J] of state(s) ``(..., u, w)`` (u [m/s], w [rad/s]):
    (1/2) (mbar u^2 + Ibar w^2); any leading shape.

    Examples:
        >>> import smctrack as st
        >>> float(st.kinetic_energy([0, 0, 0, 0.0, 0.0], st.RobotParams()))
        0.0
    """
    X = np.asarray(state, dtype=float)
    return 0.5 * (params.mbar * X[..., 3] ** 2 + params.Ibar * X[..., 4] ** 2)


def wheel_to_reduced(tau, params: RobotParams) -> np.ndarray:
    """Map wheel torques (..., 2) to reduced (force, torque) = Bbar tau."""
    return np.asarray(tau, dtype=float) @ params.B.T


def reduced_to_wheel(taubar, params: RobotParams) -> np.ndarray:
    """Map reduced (force, torque) (..., 2) to wheel torques = Bbar^-1 taubar."""
    return np.asarray(taubar, dtype=float) @ np.linalg.inv(params.B).T

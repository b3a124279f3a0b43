"""Realistic actuation and sensing: DC motors with gears, and measurement noise.

Motor model (per wheel, voltage driven, gear ratio N, motor speed = N x wheel speed)::

    La i' = v - Ra i - Kb N omega_wheel,      tau_wheel = N Kt i
    omega_r = (u + b w) / r,   omega_l = (u - b w) / r

The dynamic controller still computes wheel torques; a current loop turns each into a voltage,
held over the control period::

    i_ref = tau / (N Kt),   v = clip(Ra i_ref + Kb N omega_wheel + kc (i_ref - i), -v_max, v_max)

(feed-forward of the resistive drop and the back-EMF, plus proportional current feedback kc).
Sampled at period h with the voltage held, the current error evolves as
e_{k+1} = [a - (kc / Ra)(1 - a)] e_k with a = exp(-h Ra / La): the loop is stable only for
kc < Ra (1 + a) / (1 - a), and deadbeat at kc = Ra a / (1 - a) (the default 0.15 V/A is close to
deadbeat for the default motor at 1 kHz).
The currents are plant states integrated with the mechanics (use ``control.substeps`` so the RK4
step is well below La / Ra).

Measurement noise: Gaussian, zero mean, independent per sample, on the measured pose
(x, y, phi) and velocities (u, w); drawn from ``numpy.random.Generator(PCG64(SeedSequence(seed)))``
so the same seed gives the same bits.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from ..kernel.layouts import MOTOR

__all__ = ["MotorParams", "NoiseParams"]

_FROZEN = ConfigDict(frozen=True, extra="forbid")


class MotorParams(BaseModel):
    """DC motor + gearbox on each wheel (the ``[motor]`` table; defaults: a 24 V, 250 W class
    drive).

    ``Ra`` [ohm], ``La`` [H], torque constant ``Kt`` [N m/A], back-EMF constant ``Kb``
    [V s/rad], gear ratio ``N``, supply voltage ``v_max`` [V] (the voltage is clipped to
    +-v_max) and current-loop gain ``kc`` [V/A].  The controller's wheel torque becomes the
    current reference tau / (N Kt); the torque on the wheel is N Kt i.

    Examples:
        >>> import smctrack as st
        >>> m = st.MotorParams(v_max=48.0)
        >>> m.N * m.Kt          # wheel torque per ampere [N m/A]
        1.5
    """

    model_config = _FROZEN
    Ra: float = Field(0.3, gt=0, allow_inf_nan=False, description="armature resistance [ohm]")
    La: float = Field(3e-4, gt=0, allow_inf_nan=False, description="armature inductance [H]")
    Kt: float = Field(0.06, gt=0, allow_inf_nan=False, description="torque constant [N m/A]")
    Kb: float = Field(0.06, gt=0, allow_inf_nan=False, description="back-EMF constant [V s/rad]")
    N: float = Field(25.0, gt=0, allow_inf_nan=False, description="gear ratio")
    v_max: float = Field(24.0, gt=0, allow_inf_nan=False, description="supply voltage [V]")
    kc: float = Field(0.15, ge=0, allow_inf_nan=False, description="current-loop gain [V/A]")

    def as_array(self) -> np.ndarray:
        """Kernel layout (:data:`smctrack.kernel.layouts.MOTOR`): (on, Ra, La, Kt, Kb, N, v_max,
        kc)."""
        return np.array(
            MOTOR.tuple(
                on=1.0,
                ra=self.Ra,
                la=self.La,
                kt=self.Kt,
                kb=self.Kb,
                gear=self.N,
                v_max=self.v_max,
                kc=self.kc,
            )
        )


#: kernel layout of "no motor"
NO_MOTOR = np.zeros(MOTOR.size)


class NoiseParams(BaseModel):
    """Gaussian measurement noise (the ``[noise]`` table): standard deviations and seed.

    ``pose_std`` = (x [m], y [m], phi [rad]), ``velocity_std`` = (u [m/s], w [rad/s]), each
    >= 0, added independently at every sample; ``seed`` (>= 0) makes it reproducible: the
    same seed gives the same bits.

    Examples:
        >>> import smctrack as st
        >>> st.NoiseParams(pose_std=(0.001, 0.001, 0.002), seed=7).sample(3).shape
        (3, 5)
    """

    model_config = _FROZEN
    pose_std: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="std of x [m], y [m], phi [rad]"
    )
    velocity_std: tuple[float, float] = Field((0.0, 0.0), description="std of u [m/s], w [rad/s]")
    seed: int = Field(0, ge=0, description="SeedSequence entropy")

    @field_validator("pose_std", "velocity_std")
    @classmethod
    def _non_negative(cls, vals):
        if not all(np.isfinite(v) and v >= 0 for v in vals):
            raise ValueError(f"every entry must be finite and >= 0, got {list(vals)}")
        return vals

    def sample(self, n: int, seed: int | np.random.SeedSequence | None = None) -> np.ndarray:
        """(n, 5) noise on (x, y, phi, u, w); ``seed`` overrides the configured one."""
        ss = (
            seed
            if isinstance(seed, np.random.SeedSequence)
            else np.random.SeedSequence(self.seed if seed is None else seed)
        )
        rng = np.random.Generator(np.random.PCG64(ss))
        std = np.array([*self.pose_std, *self.velocity_std])
        return rng.standard_normal((n, 5)) * std

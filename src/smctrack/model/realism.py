"""The realism pack: the sensing and actuation chain between the controller and the plant.

Two tables, each off by default (every field at its default: the loop runs exactly as without
them): ``[sensing]`` (:class:`SensingParams`: encoders, velocity estimate, pose source,
measurement delay) and ``[actuation]`` (:class:`ActuationParams`: command delay, slew limit,
dead zone, wheel friction, torque bandwidth).  The pieces that apply them are in
:mod:`smctrack.engine.chain`, the same on every path (reduced plant, batches, Gymnasium env,
MuJoCo plant).

Order within one control sample t_k (true state X_k, period h):

1. Wheel angles theta_r, theta_l [rad], 0 at t_0.  Reduced plant: integrated from the sampled
   true wheel speeds omega = (u +- b w) / r (true r, b) by the trapezoidal rule,
   theta_k = theta_{k-1} + h/2 (omega_{k-1} + omega_k).  The error per period is O(h^3)
   (h^3 / 12 |omega''|: 1e-11 rad at 1 kHz for omega'' = 100 rad/s^3), far below a count.
   MuJoCo: the hinges' angles relative to the start, so wheel slip makes odometry drift.
2. Encoders (``encoder_cpr`` counts per wheel revolution): q = round(theta cpr / 2 pi) 2 pi / cpr,
   an error of at most half a count (pi / cpr).
3. Velocity estimate (only with encoders; otherwise the controller reads the true u, w): wheel
   speed (q_k - q_{k-1}) / h, then, with ``velocity_filter`` T > 0, the first-order low-pass
   est = a est + (1 - a) diff, a = exp(-h / T) (exact discretisation); u_hat = r (om_r + om_l)/2,
   w_hat = r (om_r - om_l) / (2 b) with the NOMINAL r, b (the controller knows only the nominal
   robot).  Start: the first difference and the filter state are the true initial wheel speeds
   (the robot ran at its initial speed before t_0).  On a sinusoid of frequency w the
   difference is the mean over the period: gain sinc(w h / 2), a lag of h / 2.
4. Pose (``pose``): ``"true"`` the plant's pose; ``"odometry"`` dead reckoning from the
   (quantised) wheel-angle increments with the nominal r, b, d: ds = r (dq_r + dq_l)/2,
   dphi = r (dq_r - dq_l)/(2 b), the exact arc of the axle midpoint,
   dx = ds sinc(dphi/2) cos(phi + dphi/2), dy = ds sinc(dphi/2) sin(phi + dphi/2), plus the
   turn of the offset d to the tracked point, d (cos(phi + dphi) - cos phi, sin(phi + dphi) -
   sin phi) (so that (x, y) is the plant state's point), from the true initial pose;
   ``"fused"`` odometry corrected by external fixes at ``external_rate`` [Hz]: sample k carries
   one when floor(t_rel_k rate + 1e-9) increases (and at k = 0); the fix is the true pose plus
   Gaussian noise (``external_noise_xy`` on x and y, ``external_noise_phi`` on phi), and
   pose += g (fix - pose), g = ``fusion_gain`` (the heading difference wrapped to (-pi, pi]).
   The fix noise is drawn before the run (:meth:`SensingParams.sample_fixes`) from a child of
   the run's seed sequence (``[noise] seed``, else 0), so ``[noise]``'s rows keep their bits.
5. ``[noise]`` is added to what 1-4 give.
6. Measurement delay m (``measurement_delay`` samples): the controller at t_k reads the
   measurement of t_{k-m} (of t_0 for k < m).
7. The controller computes its wheel torque command (torque limit included).
8. Command delay (``delay`` n samples, ``delay_fraction`` f in [0, 1)): the command of t_k
   reaches the actuator at t_k + (n + f) h; the actuator holds 0 before the first arrives.  With
   f > 0 the interval [t_k, t_k + h) is split: the previous actuator value acts over
   [t_k, t_k + f h), the new one over the rest (each part in ``substeps`` RK4 steps).
9. Slew limit (``slew_rate`` [N m/s]): tau_k = tau_{k-1} + clip(c_k - tau_{k-1}, +-rate h),
   tau_{-1} = 0.
10. Dead zone (``dead_zone`` [N m]): 0 for |c| <= dz, c - dz sign(c) beyond.
11. Torque bandwidth (``bandwidth`` [Hz], not with ``[motor]``): the wheel torque lags the held
    actuator value, T = 1 / (2 pi bandwidth), exactly within the RK4 stages:
    tau(t) = c + (tau_0 - c) exp(-(t - t_0) / T).  With ``[motor]`` items 8-10 act on the torque
    command that the current loop tracks.
12. Wheel friction: -coulomb tanh(omega / friction_speed) - viscous omega at each wheel (omega
    its true speed), in the plant's right-hand side at every RK4 stage.  The tanh regularises
    the sign (an approximation of MuJoCo's ``frictionloss``, which the MuJoCo plant uses with
    the joint ``damping``).

The kinematic-only baseline (V = V_d imposed) reads the sensed state; the actuation chain does
not act on it (it has no torques).
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from ..kernel.layouts import ACTUATION, SENSING

__all__ = ["MAX_DELAY", "POSE_CODES", "SensingParams", "ActuationParams", "fix_seed"]

_FROZEN = ConfigDict(frozen=True, extra="forbid")

#: the longest delay [samples] (measurement or command): the ring buffers are sized by the
#: run's own delay + 1, this only bounds what a scenario may ask for
MAX_DELAY = 1000
#: kernel codes of ``SensingParams.pose``
POSE_CODES = {"true": 0, "odometry": 1, "fused": 2}
#: the child of the run's SeedSequence that draws the external fixes' noise
_FIX_CHILD = 26


def fix_seed(seed: int | np.random.SeedSequence) -> np.random.SeedSequence:
    """The SeedSequence of the external fixes' noise: a child (spawn key + (26,)) of the run's
    ``seed``, independent of the ``[noise]`` rows drawn from the sequence itself."""
    ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    return np.random.SeedSequence(
        ss.entropy, spawn_key=(*ss.spawn_key, _FIX_CHILD), pool_size=ss.pool_size
    )


class SensingParams(BaseModel):
    """What the controller reads (the ``[sensing]`` table; defaults: the true state).

    ``encoder_cpr`` (counts per wheel revolution, >= 1; None: no encoders, the true u, w),
    ``velocity_filter`` (low-pass time constant of the encoder speed [s], 0: the plain
    difference), ``measurement_delay`` (samples, 0 .. MAX_DELAY), ``pose`` (``"true"``,
    ``"odometry"`` or ``"fused"``), ``external_rate`` (rate of the external fixes [Hz], > 0 and
    at most the control rate; required by ``"fused"``), ``external_noise_xy`` [m] and
    ``external_noise_phi`` [rad] (standard deviations of the fixes, >= 0), ``fusion_gain``
    (0 < g <= 1; 1 resets the estimate to each fix).  Semantics: the module docstring.

    Examples:
        >>> import smctrack as st
        >>> st.SensingParams().on, st.SensingParams(encoder_cpr=1024).on
        (False, True)
    """

    model_config = _FROZEN
    encoder_cpr: int | None = Field(
        None, ge=1, description="encoder counts per wheel revolution (None: no encoders)"
    )
    velocity_filter: float = Field(
        0.0, ge=0, allow_inf_nan=False, description="low-pass time constant of the speed [s]"
    )
    measurement_delay: int = Field(0, ge=0, le=MAX_DELAY, description="measurement delay [samples]")
    pose: Literal["true", "odometry", "fused"] = Field(
        "true", description="pose source: the true pose, odometry, or odometry fused with fixes"
    )
    external_rate: float | None = Field(
        None, gt=0, allow_inf_nan=False, description="rate of the external pose fixes [Hz]"
    )
    external_noise_xy: float = Field(
        0.0, ge=0, allow_inf_nan=False, description="std of a fix's x and y [m]"
    )
    external_noise_phi: float = Field(
        0.0, ge=0, allow_inf_nan=False, description="std of a fix's heading [rad]"
    )
    fusion_gain: float = Field(
        1.0, gt=0, le=1, allow_inf_nan=False, description="weight of a fix, 0 < g <= 1"
    )

    @model_validator(mode="after")
    def _fused_needs_rate(self):
        if self.pose == "fused" and self.external_rate is None:
            raise ValueError('external_rate: required with pose = "fused" (> 0 Hz)')
        return self

    @property
    def on(self) -> bool:
        """Whether any field differs from its default (off)."""
        return self != SensingParams()

    def check_period(self, period: float) -> None:
        """``ValueError`` naming ``sensing.external_rate`` when it exceeds the control rate."""
        if self.external_rate is not None and self.external_rate > (1.0 + 1e-9) / period:
            raise ValueError(
                f"sensing.external_rate: must be > 0 and <= the control rate 1 / period = "
                f"{1.0 / period:g} Hz, got {self.external_rate:g}"
            )

    def as_array(self) -> np.ndarray:
        """Kernel layout (:data:`smctrack.kernel.layouts.SENSING`); 0 for an unset optional."""
        return np.array(
            SENSING.tuple(
                encoder_cpr=float(self.encoder_cpr or 0),
                velocity_filter=self.velocity_filter,
                measurement_delay=float(self.measurement_delay),
                pose=float(POSE_CODES[self.pose]),
                external_rate=float(self.external_rate or 0.0),
                external_noise_xy=self.external_noise_xy,
                external_noise_phi=self.external_noise_phi,
                fusion_gain=self.fusion_gain,
            )
        )

    def sample_fixes(self, n: int, seed: int | np.random.SeedSequence = 0) -> np.ndarray:
        """The noise of an external fix at each of n samples, (n, 3) on (x, y, phi) (a row is
        read at the samples that carry a fix); (0, 3) where no fix has noise (pose not
        ``"fused"``, or both standard deviations 0).  Drawn from :func:`fix_seed` of the run's
        ``seed``."""
        std = np.array([self.external_noise_xy, self.external_noise_xy, self.external_noise_phi])
        if self.pose != "fused" or not np.any(std > 0):
            return np.zeros((0, 3))
        rng = np.random.Generator(np.random.PCG64(fix_seed(seed)))
        return rng.standard_normal((n, 3)) * std


class ActuationParams(BaseModel):
    """What happens to the torque command on its way to the wheels (the ``[actuation]``
    table; defaults: nothing).

    ``delay`` (samples, 0 .. MAX_DELAY) and ``delay_fraction`` (0 <= f < 1 of a period),
    ``slew_rate`` [N m/s] (> 0; None: unlimited), ``dead_zone`` [N m] (>= 0), per wheel
    ``coulomb`` [N m] and ``viscous`` [N m s/rad] friction (>= 0) with ``friction_speed``
    [rad/s] (> 0, the tanh's regularisation of the sign), ``bandwidth`` [Hz] (> 0; None: the
    torque follows at once; not with ``[motor]``).  Semantics: the module docstring.

    Examples:
        >>> import smctrack as st
        >>> st.ActuationParams(delay=1).on
        True
    """

    model_config = _FROZEN
    delay: int = Field(0, ge=0, le=MAX_DELAY, description="command delay [samples]")
    delay_fraction: float = Field(
        0.0, ge=0, lt=1, allow_inf_nan=False, description="extra delay, fraction of a period"
    )
    slew_rate: float | None = Field(
        None, gt=0, allow_inf_nan=False, description="torque slew-rate limit [N m/s]"
    )
    dead_zone: float = Field(0.0, ge=0, allow_inf_nan=False, description="dead zone [N m]")
    coulomb: float = Field(
        0.0, ge=0, allow_inf_nan=False, description="Coulomb friction per wheel [N m]"
    )
    viscous: float = Field(
        0.0, ge=0, allow_inf_nan=False, description="viscous friction per wheel [N m s/rad]"
    )
    friction_speed: float = Field(
        0.01, gt=0, allow_inf_nan=False, description="tanh regularisation speed [rad/s]"
    )
    bandwidth: float | None = Field(
        None, gt=0, allow_inf_nan=False, description="torque bandwidth [Hz] (first-order lag)"
    )

    @property
    def on(self) -> bool:
        """Whether any field differs from its default (off)."""
        return self != ActuationParams()

    @property
    def lag_time(self) -> float:
        """The torque lag's time constant T = 1 / (2 pi bandwidth) [s] (0: none)."""
        return 0.0 if self.bandwidth is None else 1.0 / (2.0 * math.pi * self.bandwidth)

    def as_array(self) -> np.ndarray:
        """Kernel layout (:data:`smctrack.kernel.layouts.ACTUATION`): unlimited slew as inf,
        the bandwidth as its lag time constant (0: none)."""
        return np.array(
            ACTUATION.tuple(
                delay=float(self.delay),
                delay_fraction=self.delay_fraction,
                slew_rate=math.inf if self.slew_rate is None else self.slew_rate,
                dead_zone=self.dead_zone,
                coulomb=self.coulomb,
                viscous=self.viscous,
                friction_speed=self.friction_speed,
                lag_time=self.lag_time,
            )
        )


#: kernel layouts of "off"
NO_SENSING = SensingParams().as_array()
NO_ACTUATION = ActuationParams().as_array()

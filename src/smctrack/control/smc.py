"""Dynamic controllers: the paper's NTSM (16, 22), NFTSM (24, 25) and T-NTSM (33, 34), and the
baselines CTC, linear SMC, super-twisting and kinematic-only (see their classes).

Velocity-tracking errors per channel i in {u, w} (eq. 14-15)::

    eps2 = V_d - V,      eps1 = integral of eps2 (eps1(0) = 0, an assumption),  eps1' = eps2

With sig^a(x) = |x|^a sign(x), alpha = p/q in (1, 2), lam = lam' and the nominal model
(Mbar0, Cbar0), every law has the form::

    taubar = Mbar0 [ V_d' + a(eps1, eps2, t) + eta s + kappa sw(s) ] + Cbar0(w) V

(applied as wheel torques tau = Bbar0^-1 taubar).  Surfaces and terms a, as derived from the
surface by requiring s' = lam alpha |eps2|^(alpha-1) (-eta s - kappa sw(s)) on the nominal plant:

NTSM    s = eps1 + lam sig^alpha(eps2)                                              (16)
        a = sig^(2-alpha)(eps2) / (lam alpha)                                       (22)*
NFTSM   s = eps1 + mu sig^gamma(eps1) + lam sig^alpha(eps2)                         (24)
        a = (1 + mu gamma |eps1|^(gamma-1)) sig^(2-alpha)(eps2) / (lam alpha)       (25)*
T-NTSM  s = eps1 + lam sig^alpha(eps2) - exp(-theta t) s0,  s0 = s(0) without it    (33)
        a = [sig^(2-alpha)(eps2) + theta exp(-theta t) s0 max(|eps2|, delta)^(1-alpha)]
            / (lam alpha)                                                           (34)*

(*) Errata (docs/model.md, dynamic controllers): as printed, (20)/(22) and (34) lack sign(eps2)
and carry the eps-terms with the opposite sign, which destabilises the loop, and (25) drops the
feedforward V_d' and Cbar0 V. The forms above are the consistent ones. In (34) the factor
|eps2|^(1-alpha) is singular at eps2 = 0 (1 - alpha < 0) while exp(-theta t) s0 is not
negligible; it is regularised by flooring |eps2| at ``singular_floor`` (delta). The eps2
|eps2|^(1-alpha) part is sig^(2-alpha), which is regular, and is not floored.

Switching function sw: ``sign`` (paper), ``sat`` = clip(s / phi, -1, 1) or ``tanh`` = tanh(s / phi)
with boundary-layer width phi.
"""

from __future__ import annotations

import math
from typing import ClassVar, Literal

import numpy as np
from numba import njit
from pydantic import Field, model_validator

from ..kernel.jit import piece
from ..kernel.layouts import Layout
from ..kernel.shapes import check_array
from ..kernel.vmath import vexp, vpow, vtanh
from .registry import LAWS, ControllerSpec, LawParams, Tunable

__all__ = [
    "LawParams",
    "NTSMParams",
    "NFTSMParams",
    "TNTSMParams",
    "CTCParams",
    "LinearSMCParams",
    "SuperTwistingParams",
    "KinematicOnlyParams",
    "ControllerSpec",
    "CONTROLLERS",
    "Tunable",
    "SWITCHING",
    "surface_and_term",
]

SWITCHING = {"sign": 0, "sat": 1, "tanh": 2}
Switching = Literal["sign", "sat", "tanh"]

#: kernel codes of the dynamic laws
NTSM, NFTSM, TNTSM = 0, 1, 2
#: the gain vector of the built-in laws (a law registered at run time brings its own), read by
#: the kernels through ``_G``: ``g[_G.lam]``
GAINS = Layout(
    "Gains",
    (
        ("eta", "linear reaching gain (NTSM, NFTSM, T-NTSM, linear SMC)"),
        ("kappa", "switching gain (NTSM, NFTSM, T-NTSM, linear SMC)"),
        ("lam", "lambda' of the terminal surfaces"),
        ("alpha", "p/q of the terminal surfaces"),
        ("mu", "NFTSM's fast-term gain"),
        ("gamma", "NFTSM's fast-term exponent"),
        ("theta", "T-NTSM's decay rate [1/s]"),
        ("floor", "T-NTSM's floor delta on |eps2|"),
        ("switch", "switching function code (0 sign, 1 sat, 2 tanh)"),
        ("phi", "boundary-layer width of sat/tanh"),
        ("c", "slope of the linear surfaces (linear SMC, super-twisting) [1/s]"),
        ("k1", "super-twisting's k1"),
        ("k2", "super-twisting's k2"),
        ("kp", "CTC's position gain [1/s^2]"),
        ("kd", "CTC's velocity gain [1/s]"),
        ("floor_pow", "delta^(1 - p/q), T-NTSM's floored singular factor, computed once"),
    ),
)
_G = GAINS.positions()
N_GAINS = GAINS.size
#: where the switching code sits (a global by this name: the relinked kernels of a registered
#: law replace it, see smctrack.kernel.relink)
G_SWITCH = GAINS["switch"]
#: kernel codes of the baseline laws
CTC, LSMC, STA, KINEMATIC = 10, 11, 12, 13
#: the laws compiled into the kernels (see :func:`_channel_law`)
BUILTIN_CODES = frozenset({NTSM, NFTSM, TNTSM, CTC, LSMC, STA, KINEMATIC})


class _SMCParams(LawParams):
    """Gains shared by the terminal sliding-mode laws (paper, section V)."""

    eta: float = Field(50.0, gt=0, allow_inf_nan=False, description="linear reaching gain")
    kappa: float = Field(90.0, ge=0, allow_inf_nan=False, description="switching gain")
    lam: float = Field(15.0, gt=0, allow_inf_nan=False, description="lambda' of the surface")
    p: int = Field(7, gt=0, description="numerator of p/q (positive odd integer)")
    q: int = Field(5, gt=0, description="denominator of p/q (positive odd integer)")
    switching: Switching = "sign"
    boundary_layer: float = Field(
        0.05, gt=0, allow_inf_nan=False, description="phi for sat/tanh switching"
    )
    TUNABLE: ClassVar[dict[str, Tunable]] = {
        "eta": Tunable(1.0, 1000.0),
        "kappa": Tunable(0.1, 1000.0),
        "lam": Tunable(0.1, 100.0),
        "pq": Tunable(1.0, 2.0, "odd-ratio"),
        "boundary_layer": Tunable(0.01, 100.0),
    }

    @model_validator(mode="after")
    def _check_pq(self):
        if self.p % 2 == 0 or self.q % 2 == 0:
            raise ValueError(f"p, q: must be positive odd integers, got p={self.p}, q={self.q}")
        if not (self.q < self.p < 2 * self.q and 1.0 < self.p / self.q < 2.0):  # ints first
            raise ValueError(f"p/q: must satisfy 1 < p/q < 2, got {self.p}/{self.q}")
        return self

    @property
    def alpha(self) -> float:
        return self.p / self.q

    def as_array(self) -> np.ndarray:
        g = np.zeros(N_GAINS)
        g[_G.eta], g[_G.kappa], g[_G.lam], g[_G.alpha] = self.eta, self.kappa, self.lam, self.alpha
        g[_G.switch], g[_G.phi] = SWITCHING[self.switching], self.boundary_layer
        return g


class NTSMParams(_SMCParams):
    """Nonsingular terminal sliding mode (NTSM), eq. (16), (22), in consistent form.

    Fields (shared by NTSM, NFTSM and T-NTSM; the same values act on the u and the w channel):
    ``eta`` linear reaching gain and ``kappa`` switching gain of the reaching law, ``lam``
    (lambda') and the odd integers ``p``, ``q`` (1 < p/q < 2) of the surface, ``switching``
    (``"sign"``, ``"sat"`` or ``"tanh"``) with its ``boundary_layer`` phi for sat/tanh.
    Equations and errata: docs/model.md.

    Examples:
        >>> import smctrack as st
        >>> st.NTSMParams(switching="sat", boundary_layer=1.0).alpha   # p/q
        1.4
    """

    kind: Literal["ntsm"] = "ntsm"


class NFTSMParams(_SMCParams):
    """Nonsingular fast terminal sliding mode (NFTSM), eq. (24), (25), in consistent form.

    Fields (shared by NTSM, NFTSM and T-NTSM; the same values act on the u and the w channel):
    ``eta`` linear reaching gain and ``kappa`` switching gain of the reaching law, ``lam``
    (lambda') and the odd integers ``p``, ``q`` (1 < p/q < 2) of the surface, ``switching``
    (``"sign"``, ``"sat"`` or ``"tanh"``) with its ``boundary_layer`` phi for sat/tanh.
    Equations and errata: docs/model.md.
    NFTSM adds the fast term's gain ``mu`` and its exponent ``gamma`` (> p/q).

    Examples:
        >>> import smctrack as st
        >>> st.NFTSMParams(mu=20.0, gamma=2.1).kind
        'nftsm'
    """

    kind: Literal["nftsm"] = "nftsm"
    mu: float = Field(30.0, ge=0, allow_inf_nan=False)
    gamma: float = Field(2.1, allow_inf_nan=False, description="exponent, gamma > p/q")
    TUNABLE: ClassVar[dict[str, Tunable]] = {
        **_SMCParams.TUNABLE,
        "mu": Tunable(0.1, 300.0),
        "gamma": Tunable(0.01, 2.0, "linear", above="pq"),
    }

    @model_validator(mode="after")
    def _check_gamma(self):
        if not self.gamma > self.alpha:
            raise ValueError(f"gamma: must exceed p/q = {self.alpha:g}, got {self.gamma}")
        return self

    def as_array(self) -> np.ndarray:
        g = super().as_array()
        g[_G.mu], g[_G.gamma] = self.mu, self.gamma
        return g


class TNTSMParams(_SMCParams):
    """Time-varying nonsingular terminal sliding mode (T-NTSM, the paper's), eq. (33), (34).

    Fields (shared by NTSM, NFTSM and T-NTSM; the same values act on the u and the w channel):
    ``eta`` linear reaching gain and ``kappa`` switching gain of the reaching law, ``lam``
    (lambda') and the odd integers ``p``, ``q`` (1 < p/q < 2) of the surface, ``switching``
    (``"sign"``, ``"sat"`` or ``"tanh"``) with its ``boundary_layer`` phi for sat/tanh.
    Equations and errata: docs/model.md.
    T-NTSM adds the decay rate ``theta`` [1/s] of the surface's time-varying offset (the
    surface is zero at t = 0 and reaches the NTSM one as exp(-theta t)) and ``singular_floor``
    (delta > 0, the floor on |eps2| in the singular factor |eps2|^(1 - p/q) of (34)).

    Examples:
        >>> import smctrack as st
        >>> st.TNTSMParams(theta=5.0).theta
        5.0
    """

    kind: Literal["tntsm"] = "tntsm"
    theta: float = Field(10.0, gt=0, allow_inf_nan=False, description="decay rate [1/s]")
    singular_floor: float = Field(
        1e-3, gt=0, allow_inf_nan=False, description="delta: floor on |eps2| in (34)"
    )
    TUNABLE: ClassVar[dict[str, Tunable]] = {
        **_SMCParams.TUNABLE,
        "theta": Tunable(0.1, 100.0),
        "singular_floor": Tunable(1e-5, 0.1),
    }

    def as_array(self) -> np.ndarray:
        g = super().as_array()
        g[_G.theta], g[_G.floor] = self.theta, self.singular_floor
        g[_G.floor_pow] = self.singular_floor ** (1.0 - self.alpha)  # delta^(1-alpha), once
        return g


class CTCParams(LawParams):
    """Computed-torque control: feedback linearisation with PD on the integrated velocity error.

    a = kd eps2 + kp eps1, so the nominal closed loop is eps1'' + kd eps1' + kp eps1 = 0
    (Lewis, Dawson & Abdallah, *Robot Manipulator Control*, 2004, sec. 3.3).  The reported
    "surface" is s = eps2 + (kp / kd) eps1.
    """

    kind: Literal["ctc"] = "ctc"
    kp: float = Field(100.0, gt=0, allow_inf_nan=False, description="[1/s^2]")
    kd: float = Field(20.0, gt=0, allow_inf_nan=False, description="[1/s]")
    TUNABLE: ClassVar[dict[str, Tunable]] = {"kp": Tunable(1.0, 1e4), "kd": Tunable(0.1, 1000.0)}

    def as_array(self) -> np.ndarray:
        g = np.zeros(N_GAINS)
        g[_G.kp], g[_G.kd] = self.kp, self.kd
        return g


class LinearSMCParams(LawParams):
    """Conventional sliding mode on the linear surface s = eps2 + c eps1.

    a = c eps2 + eta s + kappa sw(s), so that s' = -eta s - kappa sw(s) on the nominal plant
    (Slotine & Li, *Applied Nonlinear Control*, 1991, ch. 7; Utkin 1977).
    """

    kind: Literal["lsmc"] = "lsmc"
    c: float = Field(5.0, gt=0, allow_inf_nan=False, description="surface slope [1/s]")
    eta: float = Field(10.0, gt=0, allow_inf_nan=False)
    kappa: float = Field(2.0, ge=0, allow_inf_nan=False)
    switching: Switching = "sat"
    boundary_layer: float = Field(0.05, gt=0, allow_inf_nan=False)
    TUNABLE: ClassVar[dict[str, Tunable]] = {
        "c": Tunable(0.1, 100.0),
        "eta": Tunable(0.1, 1000.0),
        "kappa": Tunable(0.01, 1000.0),
        "boundary_layer": Tunable(0.001, 100.0),
    }

    def as_array(self) -> np.ndarray:
        g = np.zeros(N_GAINS)
        g[_G.c], g[_G.eta], g[_G.kappa] = self.c, self.eta, self.kappa
        g[_G.switch], g[_G.phi] = SWITCHING[self.switching], self.boundary_layer
        return g


class SuperTwistingParams(LawParams):
    """Super-twisting (second-order sliding mode) on s = eps2 + c eps1, continuous torque.

    a = c eps2 + k1 sig^(1/2)(s) + z,  z' = k2 sign(s)  (Levant 1993; gains as in Moreno &
    Osorio 2012: k1 = 1.5 sqrt(L), k2 = 1.1 L for a perturbation with |derivative| <= L).
    z is integrated at the control rate (forward Euler).
    """

    kind: Literal["sta"] = "sta"
    c: float = Field(5.0, gt=0, allow_inf_nan=False, description="surface slope [1/s]")
    k1: float = Field(5.0, gt=0, allow_inf_nan=False)
    k2: float = Field(11.0, gt=0, allow_inf_nan=False)
    TUNABLE: ClassVar[dict[str, Tunable]] = {
        "c": Tunable(0.1, 100.0),
        "k1": Tunable(0.1, 1000.0),
        "k2": Tunable(0.1, 1000.0),
    }

    def as_array(self) -> np.ndarray:
        g = np.zeros(N_GAINS)
        g[_G.c], g[_G.k1], g[_G.k2] = self.c, self.k1, self.k2
        return g


class KinematicOnlyParams(LawParams):
    """Kinematic-only baseline: the velocity command V_d fed straight to an ideal
    velocity-controlled robot (V = V_d at every sample; no dynamics, no disturbance effect).

    The torque columns report what the true plant would need to realise V_d exactly:
    tau = Bbar^-1 (Mbar V_d' + Cbar(w_d) V_d - taubar_d) with the true parameters.
    """

    kind: Literal["kinematic"] = "kinematic"

    def as_array(self) -> np.ndarray:
        return np.zeros(N_GAINS)


#: every law, built-in and registered (:class:`~smctrack.control.registry.LawRegistry`)
CONTROLLERS = LAWS
for _spec in (
    ControllerSpec(
        "ntsm", NTSMParams, "NTSM", "(16), (22)", NTSM, "#1f77b4", switch_index=_G.switch
    ),
    ControllerSpec(
        "nftsm", NFTSMParams, "NFTSM", "(24), (25)", NFTSM, "#2ca02c", switch_index=_G.switch
    ),
    ControllerSpec(
        "tntsm", TNTSMParams, "T-NTSM", "(33), (34)", TNTSM, "#d62728", switch_index=_G.switch
    ),
    ControllerSpec("ctc", CTCParams, "CTC", "Lewis, Dawson & Abdallah 2004", CTC),
    ControllerSpec(
        "lsmc", LinearSMCParams, "linear SMC", "Slotine & Li 1991", LSMC, switch_index=_G.switch
    ),
    ControllerSpec("sta", SuperTwistingParams, "super-twisting", "Levant 1993", STA),
    ControllerSpec(
        "kinematic",
        KinematicOnlyParams,
        "kinematic only",
        "ideal velocity tracking",
        KINEMATIC,
        ideal_bound=True,
    ),
):
    LAWS.register_builtin(_spec)
del _spec


# --------------------------------------------------------------------------------------------
# compiled laws


@piece
def _sig(x, a):
    """sig^a(x) = |x|^a sign(x), exactly 0 at x = 0 for a > 0."""
    p = vpow(abs(x), a)
    return p if x > 0.0 else (-p if x < 0.0 else 0.0)


@piece
def _switch(s, code, phi):
    if code == 0:
        if s > 0.0:
            return 1.0
        if s < 0.0:
            return -1.0
        return 0.0
    if code == 1:
        v = s / phi
        return min(1.0, max(-1.0, v))
    return vtanh(s / phi)


@piece
def _surface_term(kind, g, t, eps1, eps2, s0):
    """One channel: surface s and the acceleration a + eta s + kappa sw(s) of the law.

    Returns (s, accel) so that taubar_i = Mbar0_i (V_d'_i + accel) + (Cbar0 V)_i.
    One pow per channel: |e|^(2-alpha) = e^2 / |e|^alpha and |e|^(1-alpha) = |e| / |e|^alpha.
    """
    lam, alpha = g[_G.lam], g[_G.alpha]
    la = lam * alpha
    ae = abs(eps2)
    pa = vpow(ae, alpha)  # |eps2|^alpha
    sig_a = pa if eps2 > 0.0 else (-pa if eps2 < 0.0 else 0.0)
    q = ae / pa if pa > 0.0 else 0.0  # |eps2|^(1-alpha)
    num = eps2 * q  # sig^(2-alpha)(eps2)
    if kind == NTSM:
        s = eps1 + lam * sig_a
        a = num / la
    elif kind == NFTSM:
        mu, gam = g[_G.mu], g[_G.gamma]
        a1 = abs(eps1)
        pg1 = vpow(a1, gam - 1.0)  # |eps1|^(gamma-1)
        s = eps1 + mu * eps1 * pg1 + lam * sig_a  # eps1 |eps1|^(gamma-1) = sig^gamma(eps1)
        a = (1.0 + mu * gam * pg1) * num / la
    else:  # TNTSM
        decay = vexp(-g[_G.theta] * t) * s0
        s = eps1 + lam * sig_a - decay
        fl = g[_G.floor]
        sing = q if ae >= fl else g[_G.floor_pow]  # max(|eps2|, delta)^(1-alpha)
        a = (num + g[_G.theta] * decay * sing) / la
    return s, a + g[_G.eta] * s + g[_G.kappa] * _switch(s, int(g[_G.switch]), g[_G.phi])


@piece
def _channel_law(kind, g, t, h, eps1, eps2, s0, z):
    """One channel of any registered law: returns (s, accel, z_next).

    ``z`` is a per-channel internal state for laws that need one (super-twisting's integrator).
    """
    if kind == NTSM or kind == NFTSM or kind == TNTSM:
        s, a = _surface_term(kind, g, t, eps1, eps2, s0)
        return s, a, z
    if kind == CTC:
        kp, kd = g[_G.kp], g[_G.kd]
        return eps2 + (kp / kd) * eps1, kd * eps2 + kp * eps1, z
    if kind == LSMC:
        c = g[_G.c]
        s = eps2 + c * eps1
        return (
            s,
            c * eps2 + g[_G.eta] * s + g[_G.kappa] * _switch(s, int(g[_G.switch]), g[_G.phi]),
            z,
        )
    if kind == STA:
        c = g[_G.c]
        s = eps2 + c * eps1
        sq = math.sqrt(abs(s))
        sgn = 1.0 if s > 0.0 else (-1.0 if s < 0.0 else 0.0)
        return s, c * eps2 + g[_G.k1] * sq * sgn + z, z + h * g[_G.k2] * sgn
    return 0.0, 0.0, z  # KINEMATIC: the simulator imposes V = V_d


@piece
def _initial_offset(kind, g, eps1, eps2):
    """s0 of eq. (33): the value of the time-invariant part of the surface at t = 0."""
    if kind == TNTSM:
        return eps1 + g[_G.lam] * _sig(eps2, g[_G.alpha])
    return 0.0


@njit(cache=True, error_model="numpy")
def _surface_term_py(kind, g, t, eps1, eps2, s0):
    return _surface_term(kind, g, t, eps1, eps2, s0)


def surface_and_term(params: LawParams, t: float, eps1: float, eps2: float, s0: float = 0.0):
    """Python access to one channel of a law: returns (s, accel)."""
    spec = CONTROLLERS[params.kind]
    if spec.code not in (NTSM, NFTSM, TNTSM):
        raise ValueError(f"surface_and_term: only for ntsm/nftsm/tntsm, got {params.kind}")
    g = params.as_array()
    check_array("params", g, (N_GAINS,))
    return _surface_term_py(spec.code, g, float(t), float(eps1), float(eps2), float(s0))

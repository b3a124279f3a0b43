"""The parts of a closed loop that both plants share: the disturbance in the reduced frame, the
motors' current loop, one sample's row of recorded signals (layout ``SIGNALS``), the saturation
flag and fraction, and the :class:`~smctrack.Result` of a run.  The reduced plant's loop
(:mod:`.simulate`), the MuJoCo plant's (:mod:`.simulate_mujoco`) and the Gymnasium kernel
import them from here."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from ..control.smc import CONTROLLERS
from ..kernel.jit import piece
from ..kernel.layouts import Signals, pack_signals
from ..model.disturbance import _pulses_at
from ..model.robot import _wheel_to_reduced
from .result import STATUS, Result

if TYPE_CHECKING:
    from .simulate import Setup

__all__ = ["run_result"]


@piece
def _dist_reduced(d0, d1, frame, truep):
    """A disturbance of ``frame`` (0 reduced, 1 wheel) as reduced (force, torque)."""
    if frame == 1:
        return _wheel_to_reduced(d0, d1, truep)
    return d0, d1


@piece
def _disturbance_reduced(t, pulses, frame, truep):
    d0, d1 = _pulses_at(t, pulses)
    return _dist_reduced(d0, d1, frame, truep)


@piece
def _motor_voltage(tau, i, omega_wheel, motor):
    """Current loop: v = clip(Ra i_ref + Kb N omega + kc (i_ref - i), +-v_max)."""
    gear, kt = motor.gear, motor.kt
    i_ref = tau / (gear * kt)
    v = motor.ra * i_ref + motor.kb * gear * omega_wheel + motor.kc * (i_ref - i)
    return min(motor.v_max, max(-motor.v_max, v))


@piece
def _signals(state, sig, hold, d0, d1, slip_r, slip_l):
    """One sample's row (layout ``SIGNALS``) from the plant ``state`` (``STATE``) at t_k, the
    controller step's signals ``sig`` (``STEP``), the held inputs ``hold`` (``HOLD``), the
    disturbance (d0, d1) at t_k and the wheel slip (0 on the reduced plant); shared by this
    closed loop and the MuJoCo plant's (:mod:`smctrack.engine.simulate_mujoco`).  The
    controller's estimates are the state's (no realism pack: :func:`_signals_est`)."""
    est = (state.x, state.y, state.phi, state.u, state.w)
    return _signals_est(state, sig, hold, d0, d1, slip_r, slip_l, est)


@piece
def _signals_est(state, sig, hold, d0, d1, slip_r, slip_l, est):
    """:func:`_signals` with the controller's estimate ``est`` = (x_hat, y_hat, phi_hat,
    u_hat, w_hat) of the realism pack (:func:`smctrack.engine.chain.sense`)."""
    return Signals(
        x=state.x,
        y=state.y,
        phi=state.phi,
        u=state.u,
        w=state.w,
        e1=sig.e1,
        e2=sig.e2,
        e3=sig.e3,
        u_d=sig.u_d,
        w_d=sig.w_d,
        u_d_dot=sig.u_d_dot,
        w_d_dot=sig.w_d_dot,
        tau_r=hold.tau_r,
        tau_l=hold.tau_l,
        s1=sig.s1,
        s2=sig.s2,
        eps1_u=sig.eps1_u,
        eps1_w=sig.eps1_w,
        dhat=sig.dhat,
        dist_f=d0,
        dist_t=d1,
        tau_r_cmd=sig.tau_r_cmd,
        tau_l_cmd=sig.tau_l_cmd,
        i_r=state.i_r,
        i_l=state.i_l,
        v_r=hold.v_r,
        v_l=hold.v_l,
        slip_r=slip_r,
        slip_l=slip_l,
        x_hat=est[0],
        y_hat=est[1],
        phi_hat=est[2],
        u_hat=est[3],
        w_hat=est[4],
    )


@piece
def _saturated(rec, tau_max, motor_on, vmax):
    """The saturation flag of one sample (``rec``: a row of SIGNAL_COLUMNS): the commanded
    torque beyond ``tau_max`` or, with a motor (``motor_on``), a voltage at ``vmax``.  The one
    definition behind ``saturated_fraction`` (single runs and batches alike)."""
    return (
        (abs(rec.tau_r_cmd) > tau_max)
        | (abs(rec.tau_l_cmd) > tau_max)
        | (motor_on & ((abs(rec.v_r) >= vmax) | (abs(rec.v_l) >= vmax)))
    )


@njit(cache=True, error_model="numpy")
def _saturated_fraction(out, n_ok, tau_max, motor_on, vmax):
    """Fraction of the first ``n_ok`` rows of a run's signals (SIGNAL_COLUMNS) that are
    :func:`_saturated`."""
    n = 0
    for k in range(n_ok):
        n += _saturated(pack_signals(out[k]), tau_max, motor_on, vmax)
    return n / n_ok


def run_result(
    setup: Setup,
    t: np.ndarray,
    data: np.ndarray,
    ref: np.ndarray,
    n_ok: int,
    diverged: bool,
    saturated: float,
    fallback_label: str | None = None,
    **meta,
) -> Result:
    """The :class:`~smctrack.Result` of one closed-loop run of ``setup``: its first ``n_ok``
    samples (``data`` rows of ``SIGNAL_COLUMNS``, ``ref`` rows of the reference), stopped at
    the last of them when it ``diverged``, and the run's settings in ``meta``; ``meta``
    keywords add to or replace them (the MuJoCo plant's engine steps, slip, ...).  Shared by
    :func:`simulate`, the MuJoCo plant and the Gymnasium environment."""
    spec = CONTROLLERS[setup.controller.kind]
    settings: dict = {
        "saturated_fraction": float(saturated),
        "period": setup.period,
        "substeps": setup.substeps,
        "torque_limit": setup.torque_limit,
        "true_d": setup.true_robot.d,
        "motor": setup.motor is not None,
        "noise": setup.noise is not None,
    }
    if setup.realism:  # absent without the pack: the files of such runs keep their bytes
        settings["realism"] = True
    return Result(
        t=t[:n_ok],
        data=data[:n_ok],
        ref=ref[:n_ok],
        controller=spec.name,
        label=setup.label or fallback_label or spec.name,
        status=STATUS[int(diverged)],
        t_stop=float(t[n_ok - 1]) if diverged else None,
        meta=settings | meta,
    )

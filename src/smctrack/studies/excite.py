"""A persistently exciting torque profile for identification (``smctrack excite``).

The profile is a pair of multisines in the reduced inputs, the force F = (tau_r + tau_l) / r and
the torque T = b (tau_r - tau_l) / r, on interleaved harmonics of 1 / ``period`` (F on the odd
ones, T on the even ones, so the two are uncorrelated) up to ``bandwidth``, with Schroeder
phases (a low crest factor: more excitation within the torque limit) and amplitudes rising with
frequency (so that the velocities u = int F / mbar, w = int T / Ibar have a flat spectrum), faded
in and out over ``fade`` seconds so that the robot starts and ends at rest.  A common scale is
then chosen on the design model (the scenario's nominal robot, simulated with
:func:`smctrack.rk4_plant`) so that the wheel torques, u, w and the distance from the start
stay within the limits.  Turning while moving excites m_c d (the u w and w^2 terms); the
expected covariance of the fit (:func:`expected_covariance`) is that of
:func:`smctrack.studies.identify.identify_log` on the design model's motion with the given
wheel-speed noise.

``simulate_log`` plays the profile on a plant open loop (the reduced model, or MuJoCo through
:func:`smctrack.engine.simulate_mujoco.open_loop`) and writes the log that ``smctrack identify``
reads, so that the chain runs end to end without a robot.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from ..model.robot import RobotParams
from .identify import (
    BASE_PARAMETERS,
    _centred,
    _covariance,
    _output_error,
    _segments,
    _signals,
    base_parameters,
)

__all__ = [
    "ExciteSpec",
    "Excitation",
    "design",
    "expected_covariance",
    "simulate_log",
    "run_excite",
    "csv_text",
    "excite_markdown",
    "excite_figure",
]

_FROZEN = ConfigDict(frozen=True, extra="forbid")


class ExciteSpec(BaseModel):
    """The limits and shape of an excitation (``smctrack excite``'s options)."""

    model_config = _FROZEN
    duration: float = Field(60.0, gt=0, le=3600, allow_inf_nan=False, description="[s]")
    torque_limit: float = Field(10.0, gt=0, le=1e4, allow_inf_nan=False, description="[N m]")
    speed_limit: float = Field(0.5, gt=0, le=100, allow_inf_nan=False, description="|u| [m/s]")
    turn_limit: float = Field(1.0, gt=0, le=100, allow_inf_nan=False, description="|w| [rad/s]")
    space: float = Field(
        3.0, gt=0, le=1e4, allow_inf_nan=False, description="largest distance from the start [m]"
    )
    period: float = Field(
        10.0, gt=0, le=3600, allow_inf_nan=False, description="the multisine's period [s]"
    )
    bandwidth: float = Field(1.0, gt=0, le=100, allow_inf_nan=False, description="[Hz]")
    fade: float = Field(
        2.0, gt=0, le=600, allow_inf_nan=False, description="fade in / out from rest [s]"
    )
    sample: float = Field(1e-3, gt=0, le=1, allow_inf_nan=False, description="[s]")
    noise: float = Field(
        0.05, ge=0, le=100, allow_inf_nan=False, description="wheel-speed noise std [rad/s]"
    )
    seed: int = Field(0, ge=0, description="the phases' and noise's seed")
    segment: float = Field(2.0, gt=0, le=3600, allow_inf_nan=False, description="fit segment [s]")

    @model_validator(mode="after")
    def _long_enough(self):
        # the lowest harmonic is 1 / period: a shorter profile does not hold one cycle of it;
        # the fades in and out must leave part of the profile at full amplitude
        if self.duration < self.period or self.duration <= 2.0 * self.fade:
            raise ValueError(
                f"duration: must be at least one multisine period ({self.period:g} s) and "
                f"longer than the fades in and out (2 x {self.fade:g} s), got {self.duration:g} s"
            )
        return self


class Excitation(BaseModel):
    """A designed profile: sample times ``t`` and wheel torques ``tau`` (n, 2), held from each
    sample to the next; ``motion``: the design model's states (n, 5) under it; ``scale``,
    ``peaks`` (torque, u, w, distance) and the expected fit (``expected``)."""

    model_config = ConfigDict(frozen=True, arbitrary_types_allowed=True)
    spec: ExciteSpec
    robot: RobotParams
    t: np.ndarray
    tau: np.ndarray
    motion: np.ndarray
    peaks: dict
    expected: dict


def _velocities(spec: ExciteSpec, t: np.ndarray) -> np.ndarray:
    """Unit-peak velocity profiles (n, 2): u on the odd harmonics, w on the even ones."""
    f0 = 1.0 / spec.period
    k_max = max(int(spec.bandwidth / f0), 3)
    ks = np.arange(1, k_max + 1)
    rng = np.random.default_rng(spec.seed)
    out = []
    for mine in (ks[ks % 2 == 1], ks[ks % 2 == 0]):
        m = mine.size
        # Schroeder phases, shifted by a seeded random offset
        ph = -np.pi * np.arange(m) * (np.arange(m) + 1) / m + rng.uniform(0, 2 * np.pi)
        sig = np.sin(2 * np.pi * f0 * mine[:, None] * t + ph[:, None]).sum(0)
        out.append(sig)
    v = np.column_stack(out)
    ramp = np.clip(np.minimum(t - t[0], t[-1] - t) / spec.fade, 0.0, 1.0)
    v *= (0.5 - 0.5 * np.cos(np.pi * ramp))[:, None]
    return v / np.max(np.abs(v), axis=0)


def _torques(t: np.ndarray, v: np.ndarray, robot: RobotParams) -> np.ndarray:
    """Wheel torques (n, 2), each held from its sample to the next, under which the design
    model ``robot`` follows the velocities ``v`` (n, 2) from sample to sample: the mean
    acceleration of each interval, Coriolis terms at its midpoint (the last row repeats)."""
    h = np.diff(t)
    u, w = v[:, 0], v[:, 1]
    um, wm = 0.5 * (u[1:] + u[:-1]), 0.5 * (w[1:] + w[:-1])
    mcd = robot.m_c * robot.d
    F = robot.mbar * np.diff(u) / h - mcd * wm * wm
    T = robot.Ibar * np.diff(w) / h + mcd * um * wm
    F, T = np.append(F, 0.0), np.append(T, 0.0)
    half = 0.5 * robot.r
    return np.column_stack([half * (F + T / robot.b), half * (F - T / robot.b)])


def _peaks(t, tau, robot, x0) -> tuple[dict, np.ndarray]:
    from ..engine.simulate import rk4_plant

    states = rk4_plant(x0, tau[:-1], t, robot)
    dist = np.hypot(states[:, 0] - x0[0], states[:, 1] - x0[1])
    finite = bool(np.all(np.isfinite(states)))
    return (
        {
            "torque": float(np.max(np.abs(tau))),
            "u": float(np.max(np.abs(states[:, 3]))) if finite else math.inf,
            "w": float(np.max(np.abs(states[:, 4]))) if finite else math.inf,
            "distance": float(np.max(dist)) if finite else math.inf,
        },
        states,
    )


def expected_covariance(
    t, tau, states, robot: RobotParams, noise: float, segment: float, holdout: float = 0.2
) -> dict:
    """The covariance the fit would report on ``states`` (the design model's motion under
    ``tau``) with white wheel-speed noise of std ``noise`` [rad/s], the last ``holdout`` of the
    samples held out as ``identify`` does by default: standard errors, relative standard
    errors, correlations, the condition number."""
    b, r = robot.b, robot.r
    keep = t.size - int(round(holdout * t.size))
    t, tau, states = t[:keep], tau[:keep], states[:keep]
    u, w = states[:, 3], states[:, 4]
    sig = _signals(t, tau, u, w, b, r)
    seg = _segments(t, segment)
    su = max(r * noise / math.sqrt(2), 1e-300)
    sw = max(r * noise / (math.sqrt(2) * b), 1e-300)
    theta = base_parameters(robot)
    _, J = _output_error(theta, _centred(sig, seg), np.array([su, sw]))
    dof = J.shape[0] - 2 * (int(seg.max()) + 1) - 3
    res = np.full(J.shape[0], math.sqrt(dof / J.shape[0]))  # s^2 = 1: the assumed noise
    cov, sv, _ = _covariance(J, res, dof, theta)
    se = np.sqrt(np.abs(np.diag(cov)))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(se, se)
    return {
        "noise_wheel_speed": noise,
        "holdout": holdout,
        "parameters": {
            key: {
                "name": name,
                "unit": unit,
                "value": float(theta[i]),
                "se": float(se[i]),
                "relative_se": float(se[i] / theta[i]),
            }
            for i, (key, name, unit) in enumerate(BASE_PARAMETERS)
        },
        "covariance": cov.tolist(),
        "correlation": np.where(np.isfinite(corr), corr, np.nan).tolist(),
        "condition": float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf,
    }


def design(spec: ExciteSpec, robot: RobotParams, x0=(0.0, 0.0, 0.0, 0.0, 0.0)) -> Excitation:
    """The profile within ``spec``'s limits on the design model ``robot`` from ``x0``."""
    n = int(round(spec.duration / spec.sample)) + 1
    t = np.arange(n) * spec.sample
    unit = _velocities(spec, t)
    x0 = np.asarray(x0, dtype=float)
    limits = {
        "torque": spec.torque_limit,
        "u": spec.speed_limit,
        "w": spec.turn_limit,
        "distance": spec.space,
    }

    def worst(scale: np.ndarray) -> tuple[float, dict, np.ndarray, np.ndarray]:
        tau = _torques(t, unit * scale, robot)
        peaks, states = _peaks(t, tau, robot, x0)
        return max(peaks[k] / limits[k] for k in limits), peaks, states, tau

    # the largest scale within every limit (u and w at the same share of their limits):
    # bisection between a feasible and an infeasible one
    base = np.array([spec.speed_limit, spec.turn_limit])
    hi, lo = 1.0, 0.0
    top, peaks, states, tau = worst(hi * base)
    if top > 1.0:
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            val, p_mid, s_mid, t_mid = worst(mid * base)
            if val <= 1.0:
                lo, peaks, states, tau = mid, p_mid, s_mid, t_mid
            else:
                hi = mid
            if hi - lo <= 1e-3 * hi:
                break
        if not lo > 0:  # pragma: no cover - a tiny scale is always feasible
            raise ValueError("excite: no scale keeps the profile within the limits")
    expected = expected_covariance(t, tau, states, robot, spec.noise, spec.segment)
    return Excitation(
        spec=spec,
        robot=robot,
        t=t,
        tau=tau,
        motion=states,
        peaks={**peaks, "limits": limits},
        expected=expected,
    )


def simulate_log(exc: Excitation, true_robot: RobotParams, plant=None, x0=None, seed=None):
    """(columns, data) of the log of ``exc`` played open loop on ``true_robot`` (the reduced
    plant, or MuJoCo when ``plant`` is a ``[plant]`` table of kind ``mujoco``), wheel speeds
    with white noise of std ``exc.spec.noise``; the pose is the plant's, without noise."""
    x0 = np.zeros(5) if x0 is None else np.asarray(x0, dtype=float)
    t, tau = exc.t, exc.tau
    b, r = true_robot.b, true_robot.r
    if plant is not None and plant.kind == "mujoco":
        from ..engine.simulate_mujoco import open_loop

        states, slips = open_loop(true_robot, plant, x0, tau[:-1], t)
    else:
        from ..engine.simulate import rk4_plant

        states = rk4_plant(x0, tau[:-1], t, true_robot)
        slips = np.zeros((t.size, 2))
    u, w = states[:, 3], states[:, 4]
    omega = np.column_stack([(u + b * w + slips[:, 0]) / r, (u - b * w + slips[:, 1]) / r])
    rng = np.random.default_rng(exc.spec.seed if seed is None else seed)
    omega = omega + exc.spec.noise * rng.standard_normal(omega.shape)
    columns = (
        "t [s]",
        "tau_r [N m]",
        "tau_l [N m]",
        "omega_r [rad/s]",
        "omega_l [rad/s]",
        "x [m]",
        "y [m]",
        "phi [rad]",
    )
    data = np.column_stack([t, tau, omega, states[:, :3]])
    return columns, data


def csv_text(columns, data) -> str:
    """The CSV of a table (full precision: repr of each float)."""
    lines = [",".join(columns)]
    lines += [",".join(repr(float(x)) for x in row) for row in data]
    return "\n".join(lines) + "\n"


def excite_markdown(exc: Excitation, log_note: str | None = None) -> str:
    """excite.md."""
    s, p, e = exc.spec, exc.peaks, exc.expected
    lim = p["limits"]
    rows = [
        ("wheel torque [N m]", p["torque"], lim["torque"]),
        ("forward speed u [m/s]", p["u"], lim["u"]),
        ("turn rate w [rad/s]", p["w"], lim["w"]),
        ("distance from the start [m]", p["distance"], lim["distance"]),
    ]
    lines = [
        "# Excitation",
        "",
        f"{s.duration:g} s at {s.sample:g} s: multisines of period {s.period:g} s up to "
        f"{s.bandwidth:g} Hz in F and T (seed {s.seed}); `excitation.csv` holds the wheel "
        "torques, each held until the next row. On the design model:",
        "",
        "| peak | value | limit |",
        "|---|---|---|",
        *(f"| {a} | {v:.4g} | {lo:g} |" for a, v, lo in rows),
        "",
        f"Expected fit with wheel-speed noise {s.noise:g} rad/s (std), segments of "
        f"{s.segment:g} s:",
        "",
        "| parameter | design value | expected std. error |",
        "|---|---|---|",
        *(
            f"| {q['name']} [{q['unit']}] | {q['value']:.5g} | {q['se']:.3g} "
            f"({100 * q['relative_se']:.2g} %) |"
            for q in e["parameters"].values()
        ),
        "",
        f"Condition number of the relative sensitivities: {e['condition']:.3g}.",
        "",
    ]
    if log_note:
        lines += [log_note, ""]
    return "\n".join(lines)


def excite_figure(exc: Excitation, out_dir: Path) -> Path:
    """excitation.png: the wheel torques, the design model's velocities and its path."""
    from ..output import style
    from ..output.plots import _plt, _save

    plt = _plt()
    with style.context():
        fig = plt.figure(figsize=(9.0, 5.5), layout="constrained")
        grid = fig.add_gridspec(3, 2, width_ratios=(2, 1))
        ax_t = fig.add_subplot(grid[0, 0])
        ax_u = fig.add_subplot(grid[1, 0], sharex=ax_t)
        ax_w = fig.add_subplot(grid[2, 0], sharex=ax_t)
        ax_p = fig.add_subplot(grid[:, 1])
        t, tau, m = exc.t, exc.tau, exc.motion
        ax_t.plot(t, tau[:, 0], lw=0.8, label="tau_r")
        ax_t.plot(t, tau[:, 1], lw=0.8, label="tau_l")
        ax_t.set_ylabel("torque [N m]")
        ax_t.legend(loc="upper right", ncols=2, fontsize="small")
        ax_t.set_title("(a) wheel torques", loc="left")
        ax_u.plot(t, m[:, 3], lw=0.8, color="C2")
        ax_u.set_ylabel("u [m/s]")
        ax_u.set_title("(b) forward speed (design model)", loc="left")
        ax_w.plot(t, m[:, 4], lw=0.8, color="C4")
        ax_w.set_ylabel("w [rad/s]")
        ax_w.set_xlabel("t [s]")
        ax_w.set_title("(c) turn rate", loc="left")
        ax_p.plot(m[:, 0], m[:, 1], lw=0.8, color="C0")
        ax_p.plot(m[0, 0], m[0, 1], "o", color="k", ms=4)
        ax_p.set_aspect("equal", adjustable="datalim")
        ax_p.set_xlabel("x [m]")
        ax_p.set_ylabel("y [m]")
        ax_p.set_title("(d) path", loc="left")
        return _save(fig, out_dir / "excitation.png")


def run_excite(
    spec: ExciteSpec,
    scenario,
    out=None,
    simulate: bool = False,
    figures: bool = True,
    overwrite: bool = False,
) -> tuple[Excitation, dict]:
    """Design the excitation on ``scenario``'s nominal robot (its control period unless
    ``spec.sample`` is set apart) and, with ``out``, write excitation.csv, excite.json,
    excite.md and excitation.png there; ``simulate``: also play it open loop on the
    scenario's true plant (robot x uncertainty, on its ``[plant]``: reduced or MuJoCo) and
    write log.csv, the log ``smctrack identify`` reads.  Returns (excitation, excite.json's
    content)."""
    from ..output.io import atomic_write_json, atomic_write_text
    from ..output.outdir import job_fingerprint, output_folder

    exc = design(spec, scenario.robot)
    true = scenario.robot.perturbed(scenario.uncertainty)
    doc: dict = {
        "spec": spec.model_dump(),
        "design_robot": scenario.robot.model_dump(),
        "peaks": exc.peaks,
        "expected": exc.expected,
        "files": {"excitation": "excitation.csv"},
    }
    log = None
    if simulate:
        log = simulate_log(exc, true, scenario.plant)
        doc["log"] = {
            "file": "log.csv",
            "plant": scenario.plant.kind,
            "true_robot": true.model_dump(),
            "true_base_parameters": dict(
                zip([p[0] for p in BASE_PARAMETERS], base_parameters(true).tolist(), strict=True)
            ),
            "noise_wheel_speed": spec.noise,
            "seed": spec.seed,
        }
    if out is None:
        return exc, doc
    job = job_fingerprint("excite", scenario, spec=spec.model_dump(), simulate=simulate)
    note = None
    if log is not None:
        note = (
            f"`log.csv`: the profile played open loop on the {scenario.plant.kind} plant "
            f"(robot x uncertainty of `{scenario.name}`), wheel speeds with noise of std "
            f"{spec.noise:g} rad/s (seed {spec.seed}), pose without noise."
        )
    with output_folder(out, "excite", job, overwrite=overwrite) as folder:
        o = Path(out)
        columns = ("t [s]", "tau_r [N m]", "tau_l [N m]")
        atomic_write_text(
            o / "excitation.csv", csv_text(columns, np.column_stack([exc.t, exc.tau]))
        )
        if log is not None:
            atomic_write_text(o / "log.csv", csv_text(*log))
        atomic_write_json(o / "excite.json", doc)
        atomic_write_text(o / "excite.md", excite_markdown(exc, note))
        if figures:
            folder.record([excite_figure(exc, o)])
    return exc, doc

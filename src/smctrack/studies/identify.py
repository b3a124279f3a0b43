"""Identify the reduced model's base parameters from a log (``smctrack identify``).

The reduced dynamics (docs/model.md, eq. 1-3) are linear in the base parameters
theta = (mbar, Ibar, m_c d)::

    Y(V, V') theta = Bbar tau,   Y = [[u', 0, -w^2], [0, w', u w]]

(:func:`regressor`).  b, r (and d, unless the log has the pose) are geometry, measured with a
ruler; m_c, m_w, I_c, I_w, I_m enter the dynamics only through theta, so no log can tell them
apart beyond it.

Formulation (docs/identify.md): integrated, not differentiated.  Integrating each row over time
from a segment's start removes V' (no noisy derivative of measured velocities)::

    mbar (u - u0) - m_c d  int w^2 = int (tau_r + tau_l) / r
    Ibar (w - w0) + m_c d  int u w = int b (tau_r - tau_l) / r

The torques are the held values of each period (zero-order hold, as smctrack applies them), so
their integrals are exact sums; the integrals of w^2 and u w are cumulative Simpson sums of the
measured velocities.  The offsets u0, w0 are free per segment (``segment`` seconds), which
bounds how long a model error integrates.  The linear least-squares solution of these equations
(the equation error: :func:`integrated_regressor`) starts a Gauss-Newton refinement on the
measured quantity itself, the velocities (the output error: u - u0 = (int F + m_c d int w^2) /
mbar, and its w counterpart), whose residuals are the white measurement noise: the estimate is
then free of the errors-in-variables bias of the equation error, and its covariance
s^2 (J^T J)^-1 is the honest one.
"""

from __future__ import annotations

import csv
import hashlib
import io
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..model.robot import RobotParams
from .errors import ScenarioError, oneline

__all__ = [
    "BASE_PARAMETERS",
    "LOG_COLUMNS",
    "Log",
    "Identification",
    "LogError",
    "base_parameters",
    "regressor",
    "integrated_regressor",
    "read_log",
    "parse_log",
    "identify_log",
    "robot_from_base",
    "robot_toml",
    "load_geometry",
    "predict_velocities",
    "write_identify_outputs",
    "identify_markdown",
    "identify_figures",
    "identify",
]

#: the base parameters: name, as printed, unit
BASE_PARAMETERS: tuple[tuple[str, str, str], ...] = (
    ("mbar", "mbar", "kg"),
    ("Ibar", "Ibar", "kg m^2"),
    ("mcd", "m_c d", "kg m"),
)
_NAMES = tuple(p[1] for p in BASE_PARAMETERS)

#: the log's columns: name -> (accepted units, what it is); the header cell is ``name [unit]``
LOG_COLUMNS: dict[str, tuple[tuple[str, ...], str]] = {
    "t": (("s",), "time"),
    "tau_r": (("N m", "Nm", "N*m"), "right wheel torque, held until the next row"),
    "tau_l": (("N m", "Nm", "N*m"), "left wheel torque, held until the next row"),
    "omega_r": (("rad/s",), "right wheel speed"),
    "omega_l": (("rad/s",), "left wheel speed"),
    "theta_r": (("rad",), "right wheel angle (instead of omega_r)"),
    "theta_l": (("rad",), "left wheel angle (instead of omega_l)"),
    "x": (("m",), "tracked point x (optional, with y and phi)"),
    "y": (("m",), "tracked point y"),
    "phi": (("rad",), "heading"),
}
#: fewest samples a log must have (in the fitted part)
MIN_SAMPLES = 100
#: a parameter whose relative standard error exceeds this is not identifiable from the log
MAX_RELATIVE_SE = 0.5
#: the fit's segments: at least this many samples each
MIN_SEGMENT_SAMPLES = 20


class LogError(ScenarioError):
    """An unusable log: ``lines`` holds one ``FILE: ...`` message per problem."""


@dataclass(frozen=True)
class Log:
    """A validated log: time [s], wheel torques (n, 2) [N m], wheel speeds (n, 2) [rad/s], the
    pose (n, 3) or None; ``source`` names the file, ``digest`` its sha256."""

    source: str
    t: np.ndarray
    tau: np.ndarray
    omega: np.ndarray
    pose: np.ndarray | None = None
    ignored: tuple[str, ...] = ()
    digest: str = ""
    from_angles: bool = False

    @property
    def samples(self) -> int:
        return int(self.t.size)


# --------------------------------------------------------------------------------------------
# the model, linear in the base parameters


def base_parameters(robot: RobotParams) -> np.ndarray:
    """theta = (mbar, Ibar, m_c d) of ``robot``."""
    return np.array([robot.mbar, robot.Ibar, robot.m_c * robot.d])


def regressor(V, Vdot) -> np.ndarray:
    """Y(V, V') (..., 2, 3) with Y theta = Bbar tau (eq. 1: Mbar V' + Cbar(w) V = Bbar tau):
    rows (force, torque), columns (mbar, Ibar, m_c d); ``V`` = (u, w), ``Vdot`` = (u', w'), any
    leading shape."""
    V, Vd = np.asarray(V, dtype=float), np.asarray(Vdot, dtype=float)
    u, w, du, dw = V[..., 0], V[..., 1], Vd[..., 0], Vd[..., 1]
    z = np.zeros_like(u)
    return np.stack(
        [np.stack([du, z, -w * w], axis=-1), np.stack([z, dw, u * w], axis=-1)], axis=-2
    )


def _cumulative(y: np.ndarray, t: np.ndarray) -> np.ndarray:
    """int_0^t y (cumulative Simpson on the samples, 0 at t[0])."""
    from scipy.integrate import cumulative_simpson

    return cumulative_simpson(y, x=t, initial=0.0)


def _held(y: np.ndarray, t: np.ndarray) -> np.ndarray:
    """int_0^t y of a signal held from each sample to the next (zero-order hold): exact."""
    return np.concatenate([[0.0], np.cumsum(y[:-1] * np.diff(t))])


@dataclass(frozen=True)
class _Signals:
    """The fit's quantities per sample: u, w and the cumulative integrals of F, T, w^2, u w."""

    t: np.ndarray
    u: np.ndarray
    w: np.ndarray
    GF: np.ndarray
    GT: np.ndarray
    Gww: np.ndarray
    Guw: np.ndarray


def _signals(t, tau, u, w, b: float, r: float, theta=None) -> _Signals:
    """The fit's signals.  Under held torques the velocities' derivatives jump at every sample,
    which makes Simpson's rule (and the trapezoid) second-order; with ``theta`` the integrals
    of w^2 and u w are trapezoid sums corrected by the one-sided derivatives within each
    interval, from the model at ``theta`` (Euler-Maclaurin: fourth order)."""
    F = (tau[:, 0] + tau[:, 1]) / r
    T = b * (tau[:, 0] - tau[:, 1]) / r
    GF, GT = _held(F, t), _held(T, t)
    if theta is None:
        return _Signals(t, u, w, GF, GT, _cumulative(w * w, t), _cumulative(u * w, t))
    mbar, ibar, mcd = (float(x) for x in theta)
    h = np.diff(t)
    Fk, Tk = F[:-1], T[:-1]
    ends = []
    for i in (slice(None, -1), slice(1, None)):  # the interval's start (+) and end (-)
        uu, ww = u[i], w[i]
        du = (Fk + mcd * ww * ww) / mbar
        dw = (Tk - mcd * uu * ww) / ibar
        ends.append((2 * ww * dw, du * ww + uu * dw))
    out = []
    for j, f in enumerate((w * w, u * w)):
        inner = 0.5 * h * (f[:-1] + f[1:]) - h * h / 12.0 * (ends[1][j] - ends[0][j])
        out.append(np.concatenate([[0.0], np.cumsum(inner)]))
    return _Signals(t, u, w, GF, GT, out[0], out[1])


def integrated_regressor(sig: _Signals, seg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Phi, target): the rows of the integrated equations, u rows then w rows, each centred
    per segment (the free offsets u0, w0 projected out): Phi theta = target."""
    c = _centre(seg)
    u, w, Gww, Guw = c(sig.u), c(sig.w), c(sig.Gww), c(sig.Guw)
    z = np.zeros_like(u)
    phi = np.vstack([np.column_stack([u, z, -Gww]), np.column_stack([z, w, Guw])])
    return phi, np.concatenate([c(sig.GF), c(sig.GT)])


def _centre(seg: np.ndarray):
    """x -> x minus its mean over each segment (``seg``: the segment index of each sample)."""
    counts = np.bincount(seg)

    def centre(x: np.ndarray) -> np.ndarray:
        return x - (np.bincount(seg, weights=x) / counts)[seg]

    return centre


def _segments(t: np.ndarray, length: float) -> np.ndarray:
    """The segment index of each sample: consecutive pieces of ``length`` seconds, the last
    one merged into its neighbour when it has fewer than MIN_SEGMENT_SAMPLES samples."""
    seg = np.floor((t - t[0]) / length).astype(int)
    last = seg[-1]
    if last > 0 and np.count_nonzero(seg == last) < MIN_SEGMENT_SAMPLES:
        seg[seg == last] = last - 1
    return seg


def _centred(sig: _Signals, seg: np.ndarray) -> tuple[np.ndarray, ...]:
    """(u, w, int F, int T, int w^2, int u w), each centred per segment."""
    c = _centre(seg)
    return c(sig.u), c(sig.w), c(sig.GF), c(sig.GT), c(sig.Gww), c(sig.Guw)


def _output_error(theta, cen, scale):
    """The output-error residuals (u rows, w rows) of the centred signals ``cen``
    (:func:`_centred`) divided by ``scale`` (sigma_u, sigma_w), and their Jacobian wrt theta."""
    mbar, ibar, mcd = theta
    u, w, gf, gt, gww, guw = cen
    pu = (gf + mcd * gww) / mbar
    pw = (gt - mcd * guw) / ibar
    res = np.concatenate([(u - pu) / scale[0], (w - pw) / scale[1]])
    n = u.size
    J = np.zeros((2 * n, 3))
    J[:n, 0] = pu / mbar / scale[0]
    J[:n, 2] = -gww / mbar / scale[0]
    J[n:, 1] = pw / ibar / scale[1]
    J[n:, 2] = guw / ibar / scale[1]
    return res, J


# --------------------------------------------------------------------------------------------
# reading a log


def _header_cell(cell: str) -> tuple[str, str | None]:
    """``"tau_r [N m]"`` -> ("tau_r", "N m"); no brackets -> (name, None)."""
    text = cell.strip()
    if text.endswith("]") and "[" in text:
        name, _, unit = text[:-1].partition("[")
        return name.strip(), " ".join(unit.split())
    return text, None


def read_log(path) -> Log:
    """Read and validate a log file (CSV, docs/identify.md "The log"); :class:`LogError` with
    one line per problem, each naming the file and the column."""
    p = Path(path)
    try:
        if p.exists() and not p.is_file():
            raise LogError([oneline(f"{p}: cannot read: not a regular file")])
        raw = p.read_bytes()
    except FileNotFoundError:
        raise LogError([oneline(f"{p}: no such file")]) from None
    except OSError as exc:
        raise LogError([oneline(f"{p}: cannot read: {exc.strerror or exc}")]) from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise LogError(
            [oneline(f"{p}: not UTF-8 text: {exc.reason} at byte {exc.start}")]
        ) from None
    log = parse_log(text, str(p))
    return Log(**{**log.__dict__, "digest": hashlib.sha256(raw).hexdigest()})


def parse_log(text: str, source: str = "<log>") -> Log:
    """:func:`read_log` of the CSV ``text``."""
    rows = [r for r in csv.reader(io.StringIO(text)) if r and not r[0].lstrip().startswith("#")]
    if not rows:
        raise LogError([f"{source}: empty: no header row (docs/identify.md, 'The log')"])
    header, body = rows[0], rows[1:]
    problems: list[str] = []
    cols: dict[str, int] = {}
    ignored = []
    for i, cell in enumerate(header):
        name, unit = _header_cell(cell)
        if name not in LOG_COLUMNS:
            ignored.append(name)
            continue
        if name in cols:
            problems.append(f"{source}: column {name!r}: appears twice in the header")
            continue
        units = LOG_COLUMNS[name][0]
        if unit is None:
            problems.append(
                f"{source}: column {name!r}: no unit; write it in brackets in the header: "
                f"'{name} [{units[0]}]'"
            )
        elif unit not in units:
            problems.append(
                f"{source}: column {name!r}: unit [{unit}] not accepted; must be "
                + " or ".join(f"[{u}]" for u in units)
            )
        cols[name] = i
    need = ["t", "tau_r", "tau_l"]
    speeds = "omega_r" in cols or "omega_l" in cols or not ("theta_r" in cols or "theta_l" in cols)
    need += ["omega_r", "omega_l"] if speeds else ["theta_r", "theta_l"]
    missing = [c for c in need if c not in cols]
    if missing:
        what = "wheel speeds omega_r, omega_l (or wheel angles theta_r, theta_l)"
        problems.append(
            f"{source}: missing column{'s' * (len(missing) > 1)} {', '.join(missing)} (a log "
            f"needs t [s], tau_r [N m], tau_l [N m] and the {what})"
        )
    pose = [c for c in ("x", "y", "phi") if c in cols]
    if pose and len(pose) < 3:
        problems.append(
            f"{source}: the pose needs all of x [m], y [m], phi [rad]; the header has only "
            f"{', '.join(pose)}"
        )
    if problems:
        raise LogError(problems)
    use = need + (["x", "y", "phi"] if pose else [])
    bad_rows = [k for k, row in enumerate(body) if len(row) != len(header)]
    picks = [cols[name] for name in use]
    data = np.full((len(body), len(use)), np.nan)
    try:
        if not bad_rows and body:
            data = np.array([[row[i] for i in picks] for row in body], dtype=float)
    except ValueError:  # name the first bad cell of each column
        for j, name in enumerate(use):
            for k, row in enumerate(body):
                try:
                    float(row[picks[j]])
                except ValueError:
                    problems.append(
                        f"{source}: column {name!r}: row {k + 2}: not a number: "
                        f"{oneline(row[picks[j]], 40)!r}"
                    )
                    break
    if bad_rows:
        problems.append(
            f"{source}: row {bad_rows[0] + 2} has {len(body[bad_rows[0]])} values, the header "
            f"{len(header)}" + (f" ({len(bad_rows)} such rows)" if len(bad_rows) > 1 else "")
        )
    if problems:
        raise LogError(problems)
    for j, name in enumerate(use):
        bad = ~np.isfinite(data[:, j])
        if bad.any():
            k = int(np.argmax(bad))
            problems.append(
                f"{source}: column {name!r}: {int(bad.sum())} value(s) NaN or infinite, the "
                f"first in row {k + 2}; every value must be a finite number"
            )
    t = data[:, 0]
    if not problems and t.size > 1:
        step = np.diff(t)
        if not np.all(step > 0):
            k = int(np.argmax(~(step > 0)))
            problems.append(
                f"{source}: column 't': time must increase from row to row; row {k + 3} has "
                f"t = {t[k + 1]:g} s after {t[k]:g} s"
            )
    if not problems and t.size < MIN_SAMPLES:
        problems.append(
            f"{source}: too short: {t.size} samples; at least {MIN_SAMPLES} needed (and enough "
            "motion to excite every parameter: smctrack excite designs one)"
        )
    if problems:
        raise LogError(problems)
    omega = data[:, 3:5]
    from_angles = not speeds
    if from_angles:
        omega = np.column_stack([np.gradient(omega[:, 0], t), np.gradient(omega[:, 1], t)])
    return Log(
        source=source,
        t=t,
        tau=data[:, 1:3].copy(),
        omega=omega.copy(),
        pose=data[:, 5:8].copy() if pose else None,
        ignored=tuple(ignored),
        from_angles=from_angles,
    )


# --------------------------------------------------------------------------------------------
# the fit


@dataclass
class Identification:
    """What :func:`identify_log` finds: ``theta`` (mbar [kg], Ibar [kg m^2], m_c d [kg m]),
    ``cov`` (3, 3), ``se`` and ``correlation``; ``singular_values`` and
    ``directions`` (rows: right singular vectors of the relative sensitivities, weakest last),
    ``condition``; ``sigma`` (noise std of u [m/s], w [rad/s] from the residuals);
    ``robot``: the identified robot (geometry kept); ``d`` / ``d_se`` from the pose (or the
    geometry's d, se None); ``holdout``: held-out prediction errors; ``notes``."""

    theta: np.ndarray
    cov: np.ndarray
    se: np.ndarray
    correlation: np.ndarray
    singular_values: np.ndarray
    directions: np.ndarray
    condition: float
    sigma: tuple[float, float]
    robot: RobotParams
    geometry: RobotParams
    d: float
    d_se: float | None
    samples: int
    train_samples: int
    segments: int
    segment: float
    holdout: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    source: str = ""
    digest: str = ""
    series: dict = field(default_factory=dict)

    def interval(self, level: float = 0.95) -> np.ndarray:
        """(3, 2) two-sided ``level`` intervals theta -+ z se (normal)."""
        from scipy.stats import norm

        z = float(norm.ppf(0.5 + level / 2))
        return np.column_stack([self.theta - z * self.se, self.theta + z * self.se])

    def document(self) -> dict:
        """identify.json's content."""
        lo = self.interval()
        params = {
            key: {
                "name": name,
                "unit": unit,
                "value": float(self.theta[i]),
                "se": float(self.se[i]),
                "relative_se": float(self.se[i] / abs(self.theta[i])),
                "ci95": [float(lo[i, 0]), float(lo[i, 1])],
                "prior": float(base_parameters(self.geometry)[i]),
            }
            for i, (key, name, unit) in enumerate(BASE_PARAMETERS)
        }
        return {
            "log": {"file": self.source, "sha256": self.digest, "samples": self.samples},
            "formulation": "integrated (cumulative Simpson), equation-error start, "
            "output-error Gauss-Newton",
            "fit": {
                "train_samples": self.train_samples,
                "segments": self.segments,
                "segment_s": self.segment,
                "sigma_u": self.sigma[0],
                "sigma_w": self.sigma[1],
            },
            "parameters": params,
            "correlation": self.correlation.tolist(),
            "identifiability": {
                "singular_values": self.singular_values.tolist(),
                "directions": self.directions.tolist(),
                "condition": self.condition,
                "weakest": _combination(self.directions[-1]),
            },
            "geometry": {"b": self.geometry.b, "r": self.geometry.r, "d": self.d},
            "d_from_pose": None if self.d_se is None else {"value": self.d, "se": self.d_se},
            "robot": self.robot.model_dump(),
            "holdout": self.holdout,
            "notes": self.notes,
        }


def _combination(v) -> str:
    """A direction of relative changes as text: ``0.71 dmbar/mbar + 0.70 d(m_c d)/(m_c d)``."""
    v = np.asarray(v, dtype=float)
    v = v * np.sign(v[np.argmax(np.abs(v))])
    terms = [
        f"{abs(x):.2f} d{n}/{n}" if " " not in n else f"{abs(x):.2f} d({n})/({n})"
        for x, n in zip(v, _NAMES, strict=True)
        if abs(x) >= 0.05
    ]
    out = terms[0]
    for x, term in zip([x for x in v if abs(x) >= 0.05][1:], terms[1:], strict=True):
        out += (" + " if x > 0 else " - ") + term
    return out


def _hint(name: str, u: np.ndarray, w: np.ndarray) -> str:
    """Why a parameter is not excited, from the motion."""
    du = float(np.ptp(u)) if u.size else 0.0
    dw = float(np.ptp(w)) if w.size else 0.0
    if name == "mbar":
        return f"the forward speed hardly changes (u spans {du:.3g} m/s)"
    if name == "Ibar":
        return f"the turn rate hardly changes (w spans {dw:.3g} rad/s)"
    return (
        f"the robot hardly turns while moving (peak |w| {float(np.max(np.abs(w))):.3g} rad/s, "
        f"peak |u w| {float(np.max(np.abs(u * w))):.3g} m rad/s^2)"
    )


def _solve(sig: _Signals, seg: np.ndarray, theta0: np.ndarray):
    """(theta, sigma, J, residuals): equation-error start, then the weighted output error."""
    phi, target = integrated_regressor(sig, seg)
    cen = _centred(sig, seg)
    n = sig.u.size
    col = np.linalg.norm(phi, axis=0)
    col[col == 0] = 1.0
    start, *_ = np.linalg.lstsq(phi / col, target, rcond=None)
    start = start / col
    if not (np.all(np.isfinite(start)) and start[0] > 0 and start[1] > 0):
        start = theta0.copy()
    theta = start
    scale = np.ones(2)
    for _ in range(3):  # the noise weights from the residuals of the previous pass
        for _ in range(50):  # Gauss-Newton (the model is nearly linear: a few steps)
            res, J = _output_error(theta, cen, scale)
            size = np.maximum(np.abs(theta), np.abs(theta0))
            with np.errstate(all="ignore"):
                step, *_ = np.linalg.lstsq(J * size, -res, rcond=1e-12)
            step = step * size
            if not np.all(np.isfinite(step)):
                break  # (a log that excites nothing: the check after the fit names it)
            # at most half the parameter's size per step: mbar, Ibar stay > 0
            step *= min(1.0, float(np.min(0.5 * size / np.maximum(np.abs(step), 1e-300))))
            theta = theta + step
            if np.all(np.abs(step) <= 1e-14 * size):
                break
        res, _ = _output_error(theta, cen, np.ones(2))
        dof = max(n - int(seg.max()) - 1 - 2, 1)
        su = math.sqrt(float(res[:n] @ res[:n]) / dof)
        sw = math.sqrt(float(res[n:] @ res[n:]) / dof)
        floor = 1e-15 * max(float(np.max(np.abs(sig.u))), float(np.max(np.abs(sig.w))), 1e-12)
        scale = np.array([max(su, floor), max(sw, floor)])
    res_w, J_w = _output_error(theta, cen, scale)
    return theta, (float(scale[0]), float(scale[1])), J_w, res_w


def _covariance(J: np.ndarray, res: np.ndarray, dof: int, theta: np.ndarray):
    """(cov, singular values, directions) of the weighted Jacobian; the directions are those of
    relative changes (columns scaled by theta).  A parameter with weight in a direction the
    data do not determine (singular value below 1e-10 of the largest) has an infinite variance;
    the others the variance of the pseudo-inverse."""
    s2 = float(res @ res) / max(dof, 1)
    size = np.where(theta != 0, np.abs(theta), 1.0)
    _, sv, vt = np.linalg.svd(J * size, full_matrices=False)
    null = ~(sv > sv[0] * 1e-10) if sv[0] > 0 else np.ones(sv.size, bool)
    keep = ~null
    cov_rel = (vt[keep].T / sv[keep] ** 2) @ vt[keep]
    cov = s2 * cov_rel * np.outer(size, size)
    lost = np.any(np.abs(vt[null]) > 1e-3, axis=0) if null.any() else np.zeros(3, bool)
    cov[lost, :] = np.inf
    cov[:, lost] = np.inf
    return cov, sv, vt


def _estimate_d(log: Log, u, w, seg, idx) -> tuple[float, float] | None:
    """d and its standard error from the pose (integrated kinematics, eq. 2-3): x - x0 -
    int u cos phi = -d int w sin phi, y - y0 - int u sin phi = d int w cos phi."""
    if log.pose is None:
        return None
    t = log.t[idx]
    x, y, phi = (log.pose[idx, i] for i in range(3))
    c = _centre(seg)
    ax = c(x - _cumulative(u * np.cos(phi), t))
    ay = c(y - _cumulative(u * np.sin(phi), t))
    gx = c(-_cumulative(w * np.sin(phi), t))
    gy = c(_cumulative(w * np.cos(phi), t))
    g = np.concatenate([gx, gy])
    a = np.concatenate([ax, ay])
    gg = float(g @ g)
    if not gg > 0:
        return None
    d = float(g @ a) / gg
    dof = max(a.size - 2 * (int(seg.max()) + 1) - 1, 1)
    s2 = float((a - d * g) @ (a - d * g)) / dof
    return d, math.sqrt(s2 / gg)


def identify_log(
    log: Log,
    geometry: RobotParams | None = None,
    holdout: float = 0.2,
    segment: float = 2.0,
) -> Identification:
    """Fit theta = (mbar, Ibar, m_c d) to ``log`` (see the module docstring).

    ``geometry``: b, r (and d without a pose) of the robot, its I_w and I_m for the split into
    :class:`RobotParams` and its base parameters as the prior for comparison (default: the
    standard robot); ``holdout``: the fraction of the log, at its end, kept out of the fit for
    the prediction check; ``segment``: the seconds over which the velocities are integrated
    from a free offset.  :class:`LogError` (one line each) when the log cannot identify a
    parameter (naming it and why)."""
    geo = geometry or RobotParams()
    if not 0 <= holdout < 1:
        raise ValueError(f"holdout: must be in [0, 1), got {holdout:g}")
    if not segment > 0:
        raise ValueError(f"segment: must be > 0 s, got {segment:g}")
    n = log.samples
    n_train = n - int(round(holdout * n))
    if n_train < MIN_SAMPLES:
        raise LogError(
            [
                f"{log.source}: too short: {n_train} samples left to fit after the held-out "
                f"{holdout:.0%}; at least {MIN_SAMPLES} needed (a longer log or a smaller "
                "--holdout)"
            ]
        )
    b, r = geo.b, geo.r
    u_all = r * (log.omega[:, 0] + log.omega[:, 1]) / 2
    w_all = r * (log.omega[:, 0] - log.omega[:, 1]) / (2 * b)
    idx = np.arange(n_train)
    t = log.t[idx]
    seg = _segments(t, segment)
    theta0 = base_parameters(geo)
    theta, sigma, J, res = _solve(
        _signals(t, log.tau[idx], u_all[idx], w_all[idx], b, r), seg, theta0
    )
    sig = _signals(t, log.tau[idx], u_all[idx], w_all[idx], b, r, theta)
    theta, sigma, J, res = _solve(sig, seg, theta)
    # the noise of w biases int w^2 by sigma_w^2 t: remove it and refit once
    if sigma[1] > 0:
        sig = _Signals(
            sig.t, sig.u, sig.w, sig.GF, sig.GT, sig.Gww - sigma[1] ** 2 * (t - t[0]), sig.Guw
        )
        theta, sigma, J, res = _solve(sig, seg, theta)
    dof = res.size - 2 * (int(seg.max()) + 1) - 3
    cov, sv, vt = _covariance(J, res, dof, theta)
    se = np.sqrt(np.abs(np.diag(cov)))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(se, se)
    corr = np.where(np.isfinite(corr), corr, np.nan)
    # relative to the smaller of the estimate and the prior: a parameter the log does not
    # excite can drift to a large value whose standard error looks small beside it
    with np.errstate(invalid="ignore", divide="ignore"):
        rel = se / np.minimum(np.abs(theta), np.abs(theta0))
    poor = [i for i in range(3) if not rel[i] <= MAX_RELATIVE_SE]
    if poor:
        u, w = sig.u, sig.w
        raise LogError(
            [
                f"{log.source}: not exciting enough: {_NAMES[i]} is not identifiable from this "
                f"log (relative standard error "
                f"{'infinite' if not np.isfinite(rel[i]) else f'{100 * rel[i]:.3g} %'}, more "
                f"than {100 * MAX_RELATIVE_SE:.0f} %): {_hint(BASE_PARAMETERS[i][0], u, w)}; "
                "log a motion that accelerates and turns (smctrack excite designs one)"
                for i in poor
            ]
        )
    notes = []
    m = res.size // 2
    for what, part in (("u", res[:m]), ("w", res[m:])):
        far = int(np.count_nonzero(np.abs(part) > 5.0))
        if far > 1e-3 * m:  # white Gaussian noise: 6e-7 of the samples
            notes.append(
                f"{far} samples of {what} lie beyond 5 standard deviations of the fit (heavy "
                "tails: wheel slip, encoder glitches?); the standard errors assume white noise "
                "and the estimate is biased by them"
            )
    de = _estimate_d(log, sig.u, sig.w, seg, idx)
    d, d_se = (geo.d, None) if de is None else de
    if de is not None and not d > 0:
        notes.append(f"the pose gives d = {d:.4g} m (not > 0): the geometry's d is kept")
        d, d_se = geo.d, None
    robot, more = robot_from_base(theta, geo.model_copy(update={"d": d}))
    notes += more
    if log.from_angles:
        notes.append(
            "wheel speeds differentiated from the wheel angles (central differences): their "
            "noise is not white, so the standard errors are approximate"
        )
    if log.ignored:
        notes.append(f"columns not used: {', '.join(log.ignored)}")
    out = Identification(
        theta=theta,
        cov=cov,
        se=se,
        correlation=corr,
        singular_values=sv,
        directions=vt,
        condition=float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf,
        sigma=sigma,
        robot=robot,
        geometry=geo,
        d=d,
        d_se=d_se,
        samples=n,
        train_samples=n_train,
        segments=int(seg.max()) + 1,
        segment=segment,
        notes=notes,
        source=log.source,
        digest=log.digest,
    )
    fitted = _output_error(theta, _centred(sig, seg), np.ones(2))[0]
    out.series["train"] = {
        "t": t,
        "res_u": fitted[:n_train],
        "res_w": fitted[n_train:],
    }
    if n - n_train >= 2:
        out.holdout, out.series["holdout"] = _holdout(
            log, u_all, w_all, n_train, theta, base_parameters(geo), segment, b, r
        )
    return out


def predict_velocities(theta, t, tau, v0, b: float, r: float) -> np.ndarray:
    """(u, w) (len(t), 2) of the reduced model with base parameters ``theta`` from ``v0`` under
    the held wheel torques ``tau`` (RK4 per sample interval)."""
    mbar, ibar, mcd = (float(x) for x in theta)
    F = (tau[:, 0] + tau[:, 1]) / r
    T = b * (tau[:, 0] - tau[:, 1]) / r
    out = np.empty((t.size, 2))
    u, w = float(v0[0]), float(v0[1])
    out[0] = u, w
    for k in range(t.size - 1):
        h, f, q = t[k + 1] - t[k], F[k], T[k]

        def rhs(u, w, f=f, q=q):
            return (f + mcd * w * w) / mbar, (q - mcd * u * w) / ibar

        a1 = rhs(u, w)
        a2 = rhs(u + 0.5 * h * a1[0], w + 0.5 * h * a1[1])
        a3 = rhs(u + 0.5 * h * a2[0], w + 0.5 * h * a2[1])
        a4 = rhs(u + h * a3[0], w + h * a3[1])
        u += h / 6 * (a1[0] + 2 * a2[0] + 2 * a3[0] + a4[0])
        w += h / 6 * (a1[1] + 2 * a2[1] + 2 * a3[1] + a4[1])
        out[k + 1] = u, w
    return out


def _holdout(log, u, w, start, theta, prior, segment, b, r):
    """The held-out prediction: from the measured velocity (mean of the first 5 samples) at
    the start of each ``segment`` of the held-out part, the model's velocities under the logged
    torques; RMS errors of the identified and of the prior model."""
    t = log.t[start:]
    seg = _segments(t, segment)
    meas = np.column_stack([u[start:], w[start:]])
    preds = {}
    for name, th in (("identified", theta), ("prior", prior)):
        p = np.empty_like(meas)
        for s in range(int(seg.max()) + 1):
            i = np.flatnonzero(seg == s)
            v0 = meas[i[:5]].mean(axis=0)
            p[i] = predict_velocities(th, t[i], log.tau[start:][i], v0, b, r)
        preds[name] = p
    doc = {
        "samples": int(t.size),
        "seconds": float(t[-1] - t[0]),
        "restart_every_s": segment,
        **{
            name: {
                "rms_u": float(np.sqrt(np.mean((p[:, 0] - meas[:, 0]) ** 2))),
                "rms_w": float(np.sqrt(np.mean((p[:, 1] - meas[:, 1]) ** 2))),
            }
            for name, p in preds.items()
        },
        "measured_rms_u": float(np.sqrt(np.mean(meas[:, 0] ** 2))),
        "measured_rms_w": float(np.sqrt(np.mean(meas[:, 1] ** 2))),
    }
    return doc, {"t": t, "measured": meas, **preds}


# --------------------------------------------------------------------------------------------
# the identified robot


def robot_from_base(theta, geometry: RobotParams) -> tuple[RobotParams, list[str]]:
    """A :class:`RobotParams` with ``geometry``'s b, r, d and the base parameters ``theta``:
    m_c = (m_c d) / d, the wheels' I_w and I_m kept from ``geometry`` (a log cannot separate
    them from the rest), m_w and I_c solved from mbar and Ibar.  Where the values admit no
    physical split (m_w < 0, I_c <= 0) the nearest one is taken and a note says what changed."""
    mbar, ibar, mcd = (float(x) for x in theta)
    g = geometry
    b, r, d = g.b, g.r, g.d
    notes = []
    m_c, I_w, I_m = mcd / d, g.I_w, g.I_m
    if not m_c > 0:
        notes.append(
            f"m_c d = {mcd:.4g} kg m is not > 0: robot.toml sets m_c = mbar (so m_c d = "
            f"{mbar * d:.4g})"
        )
        m_c = mbar
    m_w = (mbar - m_c - 2 * I_w / r**2) / 2
    if m_w < 0 and I_w > 0:
        I_w = 0.0
        m_w = (mbar - m_c) / 2
        notes.append("mbar leaves no room for the wheels' spin inertia: robot.toml sets I_w = 0")
    if m_w < 0:
        notes.append(
            f"m_c = (m_c d) / d = {m_c:.4g} kg exceeds mbar = {mbar:.4g} kg (physically m_c <= "
            f"mbar): robot.toml sets m_c = mbar, m_w = 0, so its m_c d is {mbar * d:.4g} "
            f"instead of {mcd:.4g} kg m"
        )
        m_c, m_w = mbar, 0.0
    rest = m_c * d**2 + 2 * m_w * b**2 + 2 * b**2 * I_w / r**2
    I_c = ibar - rest - 2 * I_m
    if I_c <= 0 and I_m > 0:
        I_m = 0.0
        I_c = ibar - rest
        notes.append("Ibar leaves no room for the wheels' I_m: robot.toml sets I_m = 0")
    if I_c <= 0:
        I_c = 1e-6 * ibar
        notes.append(
            f"Ibar = {ibar:.4g} kg m^2 is below m_c d^2 + 2 m_w b^2 = {rest:.4g}: robot.toml "
            f"sets I_c = {I_c:.3g}, so its Ibar is {rest + I_c:.4g}"
        )
    robot = RobotParams(b=b, d=d, r=r, m_c=m_c, m_w=m_w, I_c=I_c, I_w=I_w, I_m=I_m)
    return robot, notes


def robot_toml(ident: Identification) -> str:
    """robot.toml: a ``[robot]`` table (and ``[uncertainty]`` at 1) that a scenario includes
    with ``[robot] include = "robot.toml"``; the fit in comments."""
    import tomli_w

    lo = ident.interval()
    head = [
        f"# Identified by smctrack identify from {ident.source} (sha256 {ident.digest[:16]}),",
        f"# {ident.train_samples} of {ident.samples} samples fitted; base parameters, 95 % "
        "intervals:",
        *(
            f"#   {name} = {ident.theta[i]:.6g} {unit} (se {ident.se[i]:.3g}; "
            f"[{lo[i, 0]:.6g}, {lo[i, 1]:.6g}])"
            for i, (_, name, unit) in enumerate(BASE_PARAMETERS)
        ),
        "# m_c, m_w, I_c, I_w, I_m are one split of them (docs/identify.md); a scenario uses it",
        '# with [robot] include = "robot.toml" (its own [robot] keys override these).',
        *(f"# note: {n}" for n in ident.notes),
    ]
    body = tomli_w.dumps(
        {"robot": ident.robot.model_dump(), "uncertainty": {k: 1.0 for k in _INERTIAL}}
    )
    return "\n".join(head) + "\n" + body


_INERTIAL = ("m_c", "m_w", "I_c", "I_w", "I_m")


def load_geometry(source) -> RobotParams:
    """The robot of ``source``: a TOML file with a ``[robot]`` table (robot.toml; a scenario
    file) or a built-in scenario's name."""
    from .reproduce import resolve_scenario
    from .scenario import load_scenario

    p = Path(source)
    if p.suffix == ".toml" and p.is_file():
        import tomllib

        try:
            data = tomllib.loads(p.read_text(encoding="utf-8-sig"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise ScenarioError([oneline(f"{p}: not valid TOML: {exc}")]) from None
        if "controllers" in data:
            return load_scenario(p).robot
        from pydantic import ValidationError

        from .errors import error_lines

        table = data.get("robot")
        if not isinstance(table, dict):
            raise ScenarioError([f"{p}: no [robot] table (b, d, r, m_c, m_w, I_c, I_w, I_m)"])
        try:
            return RobotParams.model_validate(table, strict=True)
        except ValidationError as exc:
            lines = error_lines(exc, RobotParams, None)
            raise ScenarioError([f"{p}: robot.{line}" for line in lines]) from None
    try:
        return resolve_scenario(source).robot
    except ScenarioError:
        raise
    except ValueError as exc:  # (not a file: a built-in name that does not exist)
        raise ValueError(f"--robot: {str(exc).removeprefix('scenario: ')}") from None


# --------------------------------------------------------------------------------------------
# outputs


def identify_markdown(ident: Identification) -> str:
    """identify.md."""
    doc = ident.document()
    lo = ident.interval()
    lines = [
        "# Identified robot",
        "",
        f"Log `{ident.source}`: {ident.samples} samples; the first {ident.train_samples} fitted "
        f"in {ident.segments} segments of {ident.segment:g} s, the rest held out. Geometry: "
        f"b = {ident.geometry.b:g} m, r = {ident.geometry.r:g} m, d = {ident.d:.6g} m"
        + (f" (from the pose, se {ident.d_se:.3g} m)." if ident.d_se is not None else " (given)."),
        "",
        "| parameter | value | std. error | 95 % interval | prior |",
        "|---|---|---|---|---|",
        *(
            f"| {name} [{unit}] | {ident.theta[i]:.6g} | {ident.se[i]:.3g} "
            f"({100 * ident.se[i] / abs(ident.theta[i]):.2g} %) | "
            f"[{lo[i, 0]:.6g}, {lo[i, 1]:.6g}] | {doc['parameters'][key]['prior']:.6g} |"
            for i, (key, name, unit) in enumerate(BASE_PARAMETERS)
        ),
        "",
        f"Noise std from the residuals: u {ident.sigma[0]:.3g} m/s, w {ident.sigma[1]:.3g} rad/s.",
        "",
        "## Correlations",
        "",
        "| | " + " | ".join(_NAMES) + " |",
        "|---|" + "---|" * 3,
        *(
            f"| {_NAMES[i]} | "
            + " | ".join(f"{ident.correlation[i, j]:.3f}" for j in range(3))
            + " |"
            for i in range(3)
        ),
        "",
        "## Identifiability",
        "",
        f"Condition number of the relative sensitivities: {ident.condition:.3g} (singular "
        f"values {', '.join(f'{x:.3g}' for x in ident.singular_values)}). The combination the "
        f"log separates least: {doc['identifiability']['weakest']}. Only mbar, Ibar and m_c d "
        "enter the dynamics: m_c, m_w, I_c, I_w and I_m cannot be separated beyond them by any "
        "log (robot.toml is one split, keeping the prior's I_w and I_m).",
        "",
    ]
    if ident.holdout:
        h = ident.holdout
        lines += [
            "## Held-out prediction",
            "",
            f"{h['samples']} samples ({h['seconds']:.3g} s), restarted from the measured "
            f"velocity every {h['restart_every_s']:g} s:",
            "",
            "| model | RMS error u [m/s] | RMS error w [rad/s] |",
            "|---|---|---|",
            f"| identified | {h['identified']['rms_u']:.4g} | {h['identified']['rms_w']:.4g} |",
            f"| prior | {h['prior']['rms_u']:.4g} | {h['prior']['rms_w']:.4g} |",
            f"| (measured RMS) | {h['measured_rms_u']:.4g} | {h['measured_rms_w']:.4g} |",
            "",
        ]
    lines += [
        "## robot.toml",
        "",
        "```toml",
        *robot_toml(ident).splitlines()[len(robot_toml(ident).split("[robot]")[0].splitlines()) :],
        "```",
        "",
    ]
    if ident.notes:
        lines += ["## Notes", "", *(f"- {n}" for n in ident.notes), ""]
    return "\n".join(lines)


def identify_figures(ident: Identification, out_dir: Path) -> list[Path]:
    """identify_holdout.png (measured vs predicted velocities on the held-out segment) and
    identify_residuals.png (the fit's residuals over time, with their histograms)."""
    from ..output import style
    from ..output.plots import _plt, _save

    plt = _plt()
    written = []
    with style.context():
        h = ident.series.get("holdout")
        if h is not None:
            fig, axes = plt.subplots(2, 1, figsize=(7.0, 5.0), sharex=True, layout="constrained")
            for ax, j, what in ((axes[0], 0, "u [m/s]"), (axes[1], 1, "w [rad/s]")):
                ax.plot(h["t"], h["measured"][:, j], color="0.6", lw=0.8, label="measured")
                ax.plot(h["t"], h["identified"][:, j], color="C0", lw=1.3, label="identified")
                ax.plot(h["t"], h["prior"][:, j], color="C3", lw=1.0, ls="--", label="prior")
                ax.set_ylabel(what)
            axes[0].set_title("(a) held-out segment: forward speed", loc="left")
            axes[1].set_title("(b) turn rate", loc="left")
            axes[1].set_xlabel("t [s]")
            axes[0].legend(loc="upper right", ncols=3, fontsize="small")
            written.append(_save(fig, out_dir / "identify_holdout.png"))
        tr = ident.series["train"]
        fig, axes = plt.subplots(
            2, 2, figsize=(8.0, 5.0), width_ratios=(3, 1), layout="constrained"
        )
        for row, key, what in (
            (0, "res_u", "u residual [m/s]"),
            (1, "res_w", "w residual [rad/s]"),
        ):
            axes[row, 0].plot(tr["t"], tr[key], color="C0", lw=0.5)
            axes[row, 0].set_ylabel(what)
            axes[row, 1].hist(tr[key], bins=50, color="C0", orientation="horizontal")
            axes[row, 1].set_xlabel("samples")
        axes[0, 0].set_title("(a) fit residuals (centred per segment)", loc="left")
        axes[1, 0].set_xlabel("t [s]")
        written.append(_save(fig, out_dir / "identify_residuals.png"))
    return written


def write_identify_outputs(ident: Identification, out_dir, figures: bool = True) -> list[Path]:
    """robot.toml, identify.md, identify.json and the figures into ``out_dir`` (inside an open
    output folder); returns the paths."""
    from ..output.io import atomic_write_json, atomic_write_text

    out = Path(out_dir)
    files = [
        atomic_write_text(out / "robot.toml", robot_toml(ident)),
        atomic_write_text(out / "identify.md", identify_markdown(ident)),
        atomic_write_json(out / "identify.json", ident.document()),
    ]
    if figures:
        files += identify_figures(ident, out)
    return files


def identify(
    log,
    out=None,
    robot=None,
    holdout: float = 0.2,
    segment: float = 2.0,
    figures: bool = True,
    overwrite: bool = False,
) -> Identification:
    """Identify the base parameters from the log file ``log`` (docs/identify.md); with ``out``
    write robot.toml, identify.md, identify.json and the figures there (the output-folder
    rules of docs/outputs.md).  ``robot``: a RobotParams, or a file / built-in scenario name
    whose [robot] gives the geometry (b, r, d) and the prior."""
    from ..output.outdir import job_fingerprint, output_folder

    lg = read_log(log)
    geo = robot if isinstance(robot, RobotParams) or robot is None else load_geometry(robot)
    ident = identify_log(lg, geo, holdout=holdout, segment=segment)
    if out is not None:
        job = job_fingerprint(
            "identify",
            log=lg.digest,
            robot=(geo or RobotParams()).model_dump(),
            holdout=holdout,
            segment=segment,
            figures=figures,
        )
        with output_folder(out, "identify", job, overwrite=overwrite):
            write_identify_outputs(ident, out, figures)
    return ident

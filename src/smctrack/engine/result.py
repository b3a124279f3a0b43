"""The result of one closed-loop run: named, shape-documented signals on the control grid."""

from __future__ import annotations

import json
import math
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..kernel.layouts import REFERENCE, SIGNALS
from .memory import MemoryBudgetError

__all__ = ["Result", "ResultFileError", "SIGNAL_COLUMNS", "MAX_RESULT_SAMPLES"]

#: most samples a saved result may hold: a run has at most scenario.MAX_SAMPLES + 1
MAX_RESULT_SAMPLES = 10_000_001
#: most characters of a saved result's JSON header (names, status, meta)
MAX_HEADER_CHARS = 1_000_000
#: most characters of a saved result's ``label`` and ``controller`` (printable text: they are
#: drawn in figure titles, where a 900k-character label took 2 minutes and 1.2 GB)
MAX_LABEL_CHARS = 200

#: columns of the kernel's output matrix, in order (one row per control sample t_k; names and
#: units: :data:`smctrack.kernel.layouts.SIGNALS`; the last two, slip_r and slip_l, are zero on
#: the reduced plant, whose wheels cannot slip, and measured by smctrack.engine.simulate_mujoco)
SIGNAL_COLUMNS = SIGNALS.fields
COL = SIGNALS.index
#: columns of a result saved before the slip columns (it loads with zero slip)
LEGACY_COLUMNS = COL["slip_r"]
#: columns of a result saved before the realism pack's estimates (they load as the true state)
PRE_REALISM_COLUMNS = COL["x_hat"]
#: the estimate columns and the true state's columns they equal without the realism pack
ESTIMATE_OF = {"x_hat": "x", "y_hat": "y", "phi_hat": "phi", "u_hat": "u", "w_hat": "w"}

STATUS = {0: "ok", 1: "diverged"}
#: every status a run can end with (:func:`smctrack.engine.metrics.run_status`), in report order
RUN_STATUSES = ("ok", "saturated", "diverged")
#: number of reference columns (reference.REF_COLUMNS)
_REF_WIDTH = REFERENCE.size


class ResultFileError(ValueError):
    """A file :meth:`Result.load` cannot read: ``FILE: not a saved smctrack result: reason``."""

    def __init__(self, path, reason: str):
        reason = "".join(
            c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in reason
        )
        super().__init__(f"{path}: not a saved smctrack result: {reason}")
        self.path, self.reason = str(path), reason


def _npy_header(fh, name: str) -> tuple[tuple, bool, np.dtype]:
    """(shape, fortran_order, dtype) of an .npy member, read without its data."""
    fmt = np.lib.format
    version = fmt.read_magic(fh)
    if version == (1, 0):
        return fmt.read_array_header_1_0(fh)
    if version == (2, 0):
        return fmt.read_array_header_2_0(fh)
    raise ValueError(f"{name}: unsupported .npy version {version}")


def _check_members(zf: zipfile.ZipFile) -> int:
    """Check every member's dtype and shape against a saved result's layout before any data
    is read; returns the number of samples n."""
    names = sorted(zf.namelist())
    want = {"t": None, "data": len(SIGNAL_COLUMNS), "ref": _REF_WIDTH}
    expected = sorted([*(f"{k}.npy" for k in want), "header.npy"])
    if names != expected:
        extra = sorted(set(names) - set(expected))
        missing = sorted(set(expected) - set(names))
        raise ValueError(
            f"expected the arrays {', '.join(expected)}; "
            + (f"missing {', '.join(missing)}" if missing else "")
            + ("; " if missing and extra else "")
            + (f"unexpected {', '.join(map(repr, extra))}"[:200] if extra else "")
        )
    n = None
    for key, width in want.items():
        with zf.open(f"{key}.npy") as fh:
            shape, _, dtype = _npy_header(fh, key)
            start = fh.tell()
        if dtype != np.dtype(float):
            raise ValueError(f"{key}: expected float64 values, got dtype {dtype.str!r}")
        widths = (
            ()
            if width is None
            else (width, PRE_REALISM_COLUMNS, LEGACY_COLUMNS)
            if key == "data"
            else (width,)
        )
        ok = (len(shape) == 1) if width is None else (len(shape) == 2 and shape[1] in widths)
        if not ok:
            need = "(n,)" if width is None else f"(n, {width})"
            if key == "data":
                need += (
                    f" (or (n, {PRE_REALISM_COLUMNS}): saved before the estimate columns, "
                    f"(n, {LEGACY_COLUMNS}): before the slip columns)"
                )
            raise ValueError(f"{key}: expected shape {need}, got {shape}")
        if n is None:
            n = shape[0]
            if not 1 <= n <= MAX_RESULT_SAMPLES:
                raise ValueError(f"t: expected 1 to {MAX_RESULT_SAMPLES} samples, got {n}")
        elif shape[0] != n:
            raise ValueError(f"{key}: expected {n} rows (as t), got {shape[0]}")
        size = zf.getinfo(f"{key}.npy").file_size
        if size != start + math.prod(shape) * dtype.itemsize:
            raise ValueError(
                f"{key}: the member holds {size} bytes, its header announces "
                f"{start + math.prod(shape) * dtype.itemsize}"
            )
    assert n is not None  # set by "t", the first member checked
    with zf.open("header.npy") as fh:
        shape, _, dtype = _npy_header(fh, "header")
    if shape != () or dtype.kind != "U" or dtype.itemsize > 4 * MAX_HEADER_CHARS:
        raise ValueError(
            f"header: expected one string of at most {MAX_HEADER_CHARS} "
            f"characters, got shape {shape} dtype {dtype.str!r}"
        )
    return n


def _check_load_memory(path: Path, n: int, zf: zipfile.ZipFile) -> None:
    """:func:`smctrack.engine.memory.check_memory` of loading (and drawing) ``n`` samples, from the
    members' headers, before any data is read (a 15 MB file of 1e7 samples took 4 GB)."""
    from .memory import ENV_VAR, LOAD_DOUBLES, PROCESS_BYTES, check_memory

    width = 1 + _REF_WIDTH + len(SIGNAL_COLUMNS)
    check_memory(
        PROCESS_BYTES + 8 * n * (width + LOAD_DOUBLES),
        f"{path}: a saved result of {n} samples",
        f"raise {ENV_VAR} to load it",
    )


def _read(zf: zipfile.ZipFile, key: str) -> np.ndarray:
    with zf.open(f"{key}.npy") as fh:
        return np.lib.format.read_array(fh, allow_pickle=False)


_HEADER_TYPES = {
    "controller": (str,),
    "label": (str,),
    "status": (str,),
    "t_stop": (int, float, type(None)),
    "meta": (dict,),
}
_TYPE_NAMES = {
    "controller": "a string",
    "label": "a string",
    "status": "a string",
    "t_stop": "a number or null",
    "meta": "an object",
}


def _parse_header(text: str) -> dict:
    try:
        header = json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise ValueError(f"header: not valid JSON: {str(exc)[:200]}") from None
    if not isinstance(header, dict):
        raise ValueError("header: expected a JSON object")
    for key in header:
        if key not in _HEADER_TYPES:
            raise ValueError(
                f"header: unknown key {key[:60]!r} (known: {', '.join(_HEADER_TYPES)})"
            )
    for key, types in _HEADER_TYPES.items():
        if key in ("controller", "label") and key not in header:
            raise ValueError(f"header: missing {key!r}")
        if key in header and (not isinstance(header[key], types) or isinstance(header[key], bool)):
            raise ValueError(
                f"header: {key}: expected {_TYPE_NAMES[key]}, got {type(header[key]).__name__}"
            )
    for key in ("controller", "label"):
        text = header[key]
        if not text or len(text) > MAX_LABEL_CHARS or not text.isprintable():
            raise ValueError(
                f"header: {key}: expected printable text of 1 to {MAX_LABEL_CHARS} characters, "
                f"got {len(text)} characters"
                + ("" if text.isprintable() else f" ({_unprintable(text)})")
            )
    status = header.get("status", "ok")
    if status not in RUN_STATUSES:
        raise ValueError(
            f"header: status: expected one of {', '.join(RUN_STATUSES)}, got {status[:40]!r}"
        )
    t_stop = header.get("t_stop")
    if t_stop is not None and not math.isfinite(t_stop):
        raise ValueError(f"header: t_stop: expected a finite number, got {t_stop}")
    meta = header.get("meta", {})
    if "robot" in meta:
        from pydantic import ValidationError

        from ..model.robot import RobotParams

        try:
            RobotParams.model_validate(meta["robot"])
        except ValidationError as exc:
            e = exc.errors(include_url=False)[0]
            where = ".".join(map(str, e["loc"]))[:60]
            raise ValueError(
                f"header: meta.robot{'.' + where if where else ''}: {e['msg']}"
            ) from None
    d = meta.get("true_d")
    if d is not None and not (
        isinstance(d, int | float) and not isinstance(d, bool) and math.isfinite(d) and d > 0
    ):
        raise ValueError("header: meta.true_d: expected a finite number > 0")
    return header


#: the metrics that ``repr(result)`` and the notebook table show
KEY_METRICS = ("rms_position_error", "final_position_error", "peak_abs_torque")


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "-" if v is None else str(v)


@dataclass(frozen=True, repr=False)
class Result:
    """Signals of one closed-loop run on the control grid ``t`` (SI units throughout).

    ``data`` is (n, len(SIGNAL_COLUMNS)) in the order of :data:`SIGNAL_COLUMNS`, ``ref`` the
    reference robot's (n, 9) samples; ``result["e1"]`` reads one column by name.  The named
    views below are (n,) or (n, k) arrays.  ``status`` is ``"ok"``, ``"saturated"`` (a sample
    hit the torque or voltage limit: the same rule as :func:`smctrack.compute_metrics`) or
    ``"diverged"`` (the run stopped at ``t_stop``; the rows after it are cut off).

    Examples:
        >>> import smctrack as st
        >>> r = st.simulate(st.Setup(final_time=1.0))
        >>> r.n, r.status
        (1001, 'ok')
        >>> r.to_pandas()[["t", "x", "y"]].shape      # doctest: +SKIP
        (1001, 3)
    """

    t: np.ndarray
    data: np.ndarray
    ref: np.ndarray
    controller: str
    label: str
    status: str = "ok"
    t_stop: float | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        from .metrics import run_status

        status = run_status(self.status == "diverged", self.meta.get("saturated_fraction", 0.0))
        object.__setattr__(self, "status", status)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[:, COL[name]]

    @property
    def n(self) -> int:
        """Number of samples."""
        return self.t.shape[0]

    @property
    def period(self) -> float:
        """Control period h [s]: the step of ``t``; for a run of one sample (one that diverged
        at its first sample) the setting it ran with (``meta["period"]``), NaN if unknown."""
        if self.t.shape[0] >= 2:
            return float(self.t[1] - self.t[0])
        return float(self.meta.get("period", float("nan")))

    @property
    def duration(self) -> float:
        """Simulated time t_end - t_0 [s] (up to ``t_stop`` for a diverged run)."""
        return float(self.t[-1] - self.t[0])

    @property
    def pose(self):
        """(n, 3): tracked-point position x, y [m] and heading phi [rad] of the plant."""
        return self.data[:, SIGNALS.span("x", "phi")]

    @property
    def ref_pose(self):
        """(n, 3): the reference robot's x_r, y_r [m] and phi_r [rad]."""
        return self.ref[:, REFERENCE.span("x", "phi")]

    @property
    def velocity(self):
        """(n, 2): linear velocity u [m/s] and angular velocity w [rad/s]."""
        return self.data[:, SIGNALS.span("u", "w")]

    @property
    def velocity_cmd(self):
        """(n, 2): the kinematic law's velocity command u_d [m/s], w_d [rad/s] (eq. 9)."""
        return self.data[:, SIGNALS.span("u_d", "w_d")]

    @property
    def eps2(self):
        """(n, 2): velocity tracking error V_d - V: [m/s], [rad/s]."""
        return self.velocity_cmd - self.velocity

    @property
    def error(self):
        """(n, 3): tracking errors e1, e2 [m] (robot frame) and e3 [rad] wrapped to (-pi, pi]
        (eq. 7)."""
        e = self.data[:, SIGNALS.span("e1", "e3")].copy()
        e[:, 2] = np.arctan2(np.sin(e[:, 2]), np.cos(e[:, 2]))
        return e

    @property
    def slip(self):
        """(n, 2): wheel slip, rim speed minus ground speed, right and left [m/s] (zero on the
        reduced plant; measured on the MuJoCo plant)."""
        return self.data[:, COL["slip_r"] : COL["slip_l"] + 1]

    @property
    def pose_estimate(self):
        """(n, 3): the controller's pose estimate x_hat, y_hat [m], phi_hat [rad] before
        ``[noise]`` and delays (the realism pack's ``[sensing] pose``; the plant's pose
        without it)."""
        return self.data[:, SIGNALS.span("x_hat", "phi_hat")]

    @property
    def velocity_estimate(self):
        """(n, 2): the controller's estimate u_hat [m/s], w_hat [rad/s] (from the encoders of
        ``[sensing]``; the plant's u, w without them)."""
        return self.data[:, SIGNALS.span("u_hat", "w_hat")]

    @property
    def position_error(self) -> np.ndarray:
        """(n,): Euclidean distance of the tracked point from the reference point [m]."""
        return np.hypot(self["e1"], self["e2"])

    @property
    def torque(self):
        """(n, 2): wheel torques tau_r, tau_l applied over each period, after limits [N m]."""
        return self.data[:, SIGNALS.span("tau_r", "tau_l")]

    @property
    def torque_cmd(self):
        """(n, 2): wheel torques commanded by the controller, before limits [N m]."""
        return self.data[:, SIGNALS.span("tau_r_cmd", "tau_l_cmd")]

    @property
    def surface(self):
        """(n, 2): sliding surfaces s1 (u channel, [m/s]) and s2 (w channel, [rad/s])."""
        return self.data[:, SIGNALS.span("s1", "s2")]

    @property
    def dhat(self):
        """(n,): the adaptive estimate of the offset d [m]."""
        return self["dhat"]

    @property
    def ok(self) -> bool:
        """True unless the run diverged (a saturated run is ok: it finished)."""
        return self.status != "diverged"

    def summary(self) -> dict:
        """The few numbers that :meth:`__repr__` and the notebook table show: controller,
        label, samples, duration [s], period [s], status and three key metrics."""
        from .metrics import compute_metrics

        m = compute_metrics(self)
        return {
            "label": self.label,
            "controller": self.controller,
            "samples": self.n,
            "duration": self.duration,
            "period": self.period,
            "status": self.status,
            **{k: m[k] for k in KEY_METRICS},
        }

    def __repr__(self) -> str:
        d = self.summary()
        metrics = ", ".join(f"{k}={_fmt(d[k])}" for k in KEY_METRICS)
        stop = f" at t = {self.t_stop:g} s" if self.t_stop is not None else ""
        return (
            f"<Result {d['label']!r} ({d['controller']}): {d['samples']} samples, "
            f"{d['duration']:g} s at h = {d['period']:g} s, {d['status']}{stop}, {metrics}>"
        )

    def _repr_html_(self) -> str:
        import html

        d = self.summary()
        rows = "".join(
            f"<tr><th style='text-align:left'>{html.escape(k)}</th>"
            f"<td>{html.escape(_fmt(v))}</td></tr>"
            for k, v in d.items()
        )
        return f"<table><caption>smctrack Result</caption>{rows}</table>"

    def to_columns(self) -> dict[str, np.ndarray]:
        """All signals as flat columns (reference columns prefixed ``ref_``); the estimate
        columns (x_hat ... w_hat) only for a run with the realism pack (without it they
        repeat the state)."""
        from ..model.reference import REF_COLUMNS

        cols = {"t": self.t}
        names = SIGNAL_COLUMNS if self.realism else SIGNAL_COLUMNS[:PRE_REALISM_COLUMNS]
        cols.update({name: self.data[:, i] for i, name in enumerate(names)})
        cols.update({f"ref_{name}": self.ref[:, i] for i, name in enumerate(REF_COLUMNS)})
        return cols

    @property
    def realism(self) -> bool:
        """Whether the run had the realism pack (model/realism.py) on."""
        return bool(self.meta.get("realism", False))

    def to_pandas(self):
        """A pandas DataFrame of :meth:`to_columns`, one row per sample (needs the ``pandas``
        extra: ``pip install 'smctrack[pandas]'``)."""
        try:
            import pandas as pd
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise ImportError(
                "Result.to_pandas needs pandas: pip install 'smctrack[pandas]'"
            ) from exc
        return pd.DataFrame(self.to_columns())

    to_frame = to_pandas  # the earlier name

    def plot(self, fig=None):
        """A matplotlib Figure of the run, in the style of the commands' figures
        (:func:`smctrack.output.plots.result_figure`): path against the reference, position
        error [m], and the wheel torques [N m] in a panel each.  ``fig``: draw into this Figure
        instead of a new one (double-column width, 7.16 in).  Save it with
        ``r.plot().savefig("run.pdf")`` (or ``.svg``, ``.png``).  matplotlib is imported here
        only (simulating never plots)."""
        from ..output.plots import result_figure

        return result_figure(self, fig)

    def to_csv(self, path, every: int = 1) -> Path:
        """Write every ``every``-th sample of all signals (:meth:`to_columns`, with a header
        row of their names) to a CSV file; 10 significant digits
        (:func:`smctrack.output.runfiles.write_signals_csv`)."""
        from ..output.runfiles import write_signals_csv

        return write_signals_csv(self, path, every)

    def save(self, path) -> Path:
        """Save to a compressed .npz that :meth:`load` reads back
        (:func:`smctrack.output.runfiles.write_result_npz`)."""
        from ..output.runfiles import write_result_npz

        return write_result_npz(self, path)

    @classmethod
    def load(cls, path) -> Result:
        """Read a file written by :meth:`save`.

        Every array's dtype, shape and length is checked against the layout (at most
        :data:`MAX_RESULT_SAMPLES` samples) before its data is read; pickles are never loaded.
        Every value must be finite, ``label`` and ``controller`` printable text of at most
        :data:`MAX_LABEL_CHARS` characters.
        Raises :class:`ResultFileError` (a ValueError) for anything else.
        """
        path = Path(path)
        if not path.is_file():
            raise ResultFileError(
                path, "no such file" if not path.exists() else "not a regular file"
            )
        try:
            fh = path.open("rb")
        except OSError as exc:
            raise ResultFileError(path, f"cannot read: {_reason(exc)}") from None
        with fh:
            try:
                if not zipfile.is_zipfile(fh):
                    raise ValueError(
                        "not an .npz archive (no zip directory)"
                        if path.stat().st_size
                        else "empty file"
                    )
                with zipfile.ZipFile(fh) as zf:
                    n = _check_members(zf)
                    _check_load_memory(path, n, zf)
                    header = _parse_header(str(_read(zf, "header")))
                    t, data, ref = (_read(zf, k) for k in ("t", "data", "ref"))
            except MemoryBudgetError:
                raise
            except ValueError as exc:  # the checks above, or numpy's of an .npy header
                raise ResultFileError(path, _reason(exc)) from None
            except (
                OSError,
                EOFError,
                KeyError,
                RuntimeError,
                NotImplementedError,
                OverflowError,
                zipfile.BadZipFile,
                zlib.error,
            ) as exc:
                raise ResultFileError(path, f"damaged zip archive: {_reason(exc)}") from None
        if not (np.all(np.isfinite(t)) and np.all(np.diff(t) > 0)):
            raise ResultFileError(path, "t: the times are not finite and strictly increasing")
        for key, arr, names in (("data", data, SIGNAL_COLUMNS), ("ref", ref, REFERENCE.fields)):
            bad = _first_non_finite(arr)
            if bad is not None:  # a run records finite samples only (divergence stops it)
                raise ResultFileError(
                    path,
                    f"{key}: non-finite value {arr[bad]} at row {bad[0]}, column "
                    f"{names[bad[1]]}: a saved run holds finite samples only",
                )
        if data.shape[1] == LEGACY_COLUMNS:  # saved before the slip columns: no slip
            data = np.hstack(
                [data, np.zeros((data.shape[0], PRE_REALISM_COLUMNS - LEGACY_COLUMNS))]
            )
        if data.shape[1] == PRE_REALISM_COLUMNS:  # before the estimates: the true state
            data = np.hstack([data, data[:, [COL[v] for v in ESTIMATE_OF.values()]]])
        return cls(t=t, data=data, ref=ref, **header)


def _unprintable(text: str) -> str:
    """The first character of ``text`` that is not printable, as an escape, and its index."""
    i = next(i for i, c in enumerate(text) if not c.isprintable())
    return f"{ascii(text[i])} at index {i}"


def _first_non_finite(a: np.ndarray) -> tuple[int, int] | None:
    """(row, column) of the first non-finite value of a 2-D array, or None; reads it in
    blocks of rows (no copy of the whole array)."""
    if np.isfinite(a.min()) and np.isfinite(a.max()):  # NaN propagates, infinities show
        return None
    for start in range(0, a.shape[0], 65536):
        bad = np.argwhere(~np.isfinite(a[start : start + 65536]))
        if bad.size:
            return start + int(bad[0, 0]), int(bad[0, 1])
    return None  # pragma: no cover - min/max said otherwise


def _reason(exc: BaseException) -> str:
    """One short line for an exception."""
    text = str(exc) or type(exc).__name__
    if isinstance(exc, OSError) and exc.strerror:
        text = exc.strerror
    text = " ".join(text.split())
    return text if len(text) <= 200 else text[:197] + "..."

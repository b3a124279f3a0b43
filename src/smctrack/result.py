"""The result of one closed-loop run: named, shape-documented signals on the control grid."""

from __future__ import annotations

import json
import math
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["Result", "ResultFileError", "SIGNAL_COLUMNS", "MAX_RESULT_SAMPLES"]

#: most samples a saved result may hold: a run has at most scenario.MAX_SAMPLES + 1
MAX_RESULT_SAMPLES = 10_000_001
#: most characters of a saved result's JSON header (names, status, meta)
MAX_HEADER_CHARS = 1_000_000

#: columns of the kernel's output matrix, in order (one row per control sample t_k)
SIGNAL_COLUMNS = (
    "x", "y", "phi", "u", "w",            # plant state at t_k (tracked point pose, velocities)
    "e1", "e2", "e3",                     # tracking errors, eq. (7)
    "u_d", "w_d",                         # velocity command, eq. (9)
    "u_d_dot", "w_d_dot",                 # analytic V_d' (Z_d'')
    "tau_r", "tau_l",                     # applied wheel torques (after limits), held per period
    "s1", "s2",                           # sliding surfaces, u and w channel
    "eps1_u", "eps1_w",                   # integral velocity errors, eq. (14)
    "dhat",                               # estimate of d
    "dist_f", "dist_t",                   # disturbance taubar_d at t_k (reduced: N, N m)
    "tau_r_cmd", "tau_l_cmd",             # commanded wheel torques before limits
    "i_r", "i_l",                         # motor currents [A] (0 without a motor model)
    "v_r", "v_l",                         # motor voltages held over the period [V]
)
COL = {name: i for i, name in enumerate(SIGNAL_COLUMNS)}

STATUS = {0: "ok", 1: "diverged"}
#: number of reference columns (reference.REF_COLUMNS)
_REF_WIDTH = 9


class ResultFileError(ValueError):
    """A file :meth:`Result.load` cannot read: ``FILE: not a saved smctrack result: reason``."""

    def __init__(self, path, reason: str):
        reason = "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii")
                         for c in reason)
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
        raise ValueError(f"expected the arrays {', '.join(expected)}; "
                         + (f"missing {', '.join(missing)}" if missing else "")
                         + ("; " if missing and extra else "")
                         + (f"unexpected {', '.join(map(repr, extra))}"[:200] if extra else ""))
    n = None
    for key, width in want.items():
        with zf.open(f"{key}.npy") as fh:
            shape, _, dtype = _npy_header(fh, key)
            start = fh.tell()
        if dtype != np.dtype(float):
            raise ValueError(f"{key}: expected float64 values, got dtype {dtype.str!r}")
        ok = (len(shape) == 1) if width is None else (len(shape) == 2 and shape[1] == width)
        if not ok:
            need = "(n,)" if width is None else f"(n, {width})"
            raise ValueError(f"{key}: expected shape {need}, got {shape}")
        if n is None:
            n = shape[0]
            if not 1 <= n <= MAX_RESULT_SAMPLES:
                raise ValueError(f"t: expected 1 to {MAX_RESULT_SAMPLES} samples, got {n}")
        elif shape[0] != n:
            raise ValueError(f"{key}: expected {n} rows (as t), got {shape[0]}")
        size = zf.getinfo(f"{key}.npy").file_size
        if size != start + math.prod(shape) * dtype.itemsize:
            raise ValueError(f"{key}: the member holds {size} bytes, its header announces "
                             f"{start + math.prod(shape) * dtype.itemsize}")
    with zf.open("header.npy") as fh:
        shape, _, dtype = _npy_header(fh, "header")
    if shape != () or dtype.kind != "U" or dtype.itemsize > 4 * MAX_HEADER_CHARS:
        raise ValueError(f"header: expected one string of at most {MAX_HEADER_CHARS} "
                         f"characters, got shape {shape} dtype {dtype.str!r}")
    return n


def _read(zf: zipfile.ZipFile, key: str) -> np.ndarray:
    with zf.open(f"{key}.npy") as fh:
        return np.lib.format.read_array(fh, allow_pickle=False)


_HEADER_TYPES = {"controller": (str,), "label": (str,), "status": (str,),
                 "t_stop": (int, float, type(None)), "meta": (dict,)}
_TYPE_NAMES = {"controller": "a string", "label": "a string", "status": "a string",
               "t_stop": "a number or null", "meta": "an object"}


def _parse_header(text: str) -> dict:
    try:
        header = json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise ValueError(f"header: not valid JSON: {str(exc)[:200]}") from None
    if not isinstance(header, dict):
        raise ValueError("header: expected a JSON object")
    for key in header:
        if key not in _HEADER_TYPES:
            raise ValueError(f"header: unknown key {key[:60]!r} (known: "
                             f"{', '.join(_HEADER_TYPES)})")
    for key, types in _HEADER_TYPES.items():
        if key in ("controller", "label") and key not in header:
            raise ValueError(f"header: missing {key!r}")
        if key in header and (not isinstance(header[key], types)
                              or isinstance(header[key], bool)):
            raise ValueError(f"header: {key}: expected {_TYPE_NAMES[key]}, got "
                             f"{type(header[key]).__name__}")
    status = header.get("status", "ok")
    if status not in STATUS.values():
        raise ValueError(f"header: status: expected one of {', '.join(STATUS.values())}, "
                         f"got {status[:40]!r}")
    t_stop = header.get("t_stop")
    if t_stop is not None and not math.isfinite(t_stop):
        raise ValueError(f"header: t_stop: expected a finite number, got {t_stop}")
    meta = header.get("meta", {})
    if "robot" in meta:
        from pydantic import ValidationError

        from .robot import RobotParams

        try:
            RobotParams.model_validate(meta["robot"])
        except ValidationError as exc:
            e = exc.errors(include_url=False)[0]
            where = ".".join(map(str, e["loc"]))[:60]
            raise ValueError(f"header: meta.robot{'.' + where if where else ''}: "
                             f"{e['msg']}") from None
    d = meta.get("true_d")
    if d is not None and not (isinstance(d, int | float) and not isinstance(d, bool)
                              and math.isfinite(d) and d > 0):
        raise ValueError("header: meta.true_d: expected a finite number > 0")
    return header


@dataclass(frozen=True)
class Result:
    """Signals of one run.  ``data`` is (n, len(SIGNAL_COLUMNS)); ``ref`` is (n, 9).

    Convenience views (all on the grid ``t``, shape (n,) or (n, k)):
    ``pose`` (n, 3), ``ref_pose`` (n, 3), ``error`` (n, 3) = e1, e2, e3, ``velocity`` (n, 2) = u, w,
    ``velocity_cmd`` (n, 2) = u_d, w_d, ``eps2`` (n, 2) = V_d - V, ``torque`` (n, 2) = tau_r, tau_l,
    ``surface`` (n, 2) = s1, s2, ``dhat`` (n,).
    """

    t: np.ndarray
    data: np.ndarray
    ref: np.ndarray
    controller: str
    label: str
    status: str = "ok"
    t_stop: float | None = None
    meta: dict = field(default_factory=dict)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[:, COL[name]]

    @property
    def n(self) -> int:
        return self.t.shape[0]

    @property
    def period(self) -> float:
        return float(self.t[1] - self.t[0])

    @property
    def pose(self):
        return self.data[:, 0:3]

    @property
    def ref_pose(self):
        return self.ref[:, 0:3]

    @property
    def velocity(self):
        return self.data[:, 3:5]

    @property
    def velocity_cmd(self):
        return self.data[:, 8:10]

    @property
    def eps2(self):
        return self.velocity_cmd - self.velocity

    @property
    def error(self):
        e = self.data[:, 5:8].copy()
        e[:, 2] = np.arctan2(np.sin(e[:, 2]), np.cos(e[:, 2]))
        return e

    @property
    def position_error(self) -> np.ndarray:
        """Euclidean distance of the tracked point from the reference point [m]."""
        return np.hypot(self["e1"], self["e2"])

    @property
    def torque(self):
        return self.data[:, 12:14]

    @property
    def torque_cmd(self):
        return self.data[:, 21:23]

    @property
    def surface(self):
        return self.data[:, 14:16]

    @property
    def dhat(self):
        return self["dhat"]

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def to_columns(self) -> dict[str, np.ndarray]:
        """All signals as flat columns (reference columns prefixed ``ref_``)."""
        from .reference import REF_COLUMNS

        cols = {"t": self.t}
        cols.update({name: self.data[:, i] for i, name in enumerate(SIGNAL_COLUMNS)})
        cols.update({f"ref_{name}": self.ref[:, i] for i, name in enumerate(REF_COLUMNS)})
        return cols

    def to_frame(self):
        """A pandas DataFrame of :meth:`to_columns` (needs the ``pandas`` extra)."""
        try:
            import pandas as pd
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise ImportError(
                "Result.to_frame needs pandas: pip install 'smctrack[pandas]'"
            ) from exc
        return pd.DataFrame(self.to_columns())

    def to_csv(self, path, every: int = 1) -> Path:
        """Write every ``every``-th sample of all signals to a CSV file."""
        from .io import atomic_write_text

        cols = self.to_columns()
        names = list(cols)
        arr = np.column_stack([cols[n] for n in names])[::every]
        lines = [",".join(names)]
        lines += [",".join(f"{v:.10g}" for v in row) for row in arr]
        return atomic_write_text(path, "\n".join(lines) + "\n")

    def save(self, path) -> Path:
        """Save to a compressed .npz that :meth:`load` reads back."""
        import io

        from .io import atomic_write_bytes

        buf = io.BytesIO()
        header = {"controller": self.controller, "label": self.label, "status": self.status,
                  "t_stop": self.t_stop, "meta": self.meta}
        np.savez_compressed(buf, t=self.t, data=self.data, ref=self.ref,
                            header=np.array(json.dumps(header)))
        return atomic_write_bytes(path, buf.getvalue())

    @classmethod
    def load(cls, path) -> Result:
        """Read a file written by :meth:`save`.

        Every array's dtype, shape and length is checked against the layout (at most
        :data:`MAX_RESULT_SAMPLES` samples) before its data is read; pickles are never loaded.
        Raises :class:`ResultFileError` (a ValueError) for anything else.
        """
        path = Path(path)
        if not path.is_file():
            raise ResultFileError(path, "no such file" if not path.exists()
                                  else "not a regular file")
        try:
            fh = path.open("rb")
        except OSError as exc:
            raise ResultFileError(path, f"cannot read: {_reason(exc)}") from None
        with fh:
            try:
                if not zipfile.is_zipfile(fh):
                    raise ValueError("not an .npz archive (no zip directory)"
                                     if path.stat().st_size else "empty file")
                with zipfile.ZipFile(fh) as zf:
                    _check_members(zf)
                    header = _parse_header(str(_read(zf, "header")))
                    t, data, ref = (_read(zf, k) for k in ("t", "data", "ref"))
            except ValueError as exc:  # the checks above, or numpy's of an .npy header
                raise ResultFileError(path, _reason(exc)) from None
            except (OSError, EOFError, KeyError, RuntimeError, NotImplementedError,
                    OverflowError, zipfile.BadZipFile, zlib.error) as exc:
                raise ResultFileError(path, f"damaged zip archive: {_reason(exc)}") from None
        if not (np.all(np.isfinite(t)) and np.all(np.diff(t) > 0)):
            raise ResultFileError(path, "t: the times are not finite and strictly increasing")
        return cls(t=t, data=data, ref=ref, **header)


def _reason(exc: BaseException) -> str:
    """One short line for an exception."""
    text = str(exc) or type(exc).__name__
    if isinstance(exc, OSError) and exc.strerror:
        text = exc.strerror
    text = " ".join(text.split())
    return text if len(text) <= 200 else text[:197] + "..."

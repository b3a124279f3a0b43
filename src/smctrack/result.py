"""The result of one closed-loop run: named, shape-documented signals on the control grid."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["Result", "SIGNAL_COLUMNS"]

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
        with np.load(path, allow_pickle=False) as z:
            header = json.loads(str(z["header"]))
            return cls(t=z["t"], data=z["data"], ref=z["ref"], **header)

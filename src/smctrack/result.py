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
        """Control period h [s]."""
        return float(self.t[1] - self.t[0])

    @property
    def duration(self) -> float:
        """Simulated time t_end - t_0 [s] (up to ``t_stop`` for a diverged run)."""
        return float(self.t[-1] - self.t[0])

    @property
    def pose(self):
        """(n, 3): tracked-point position x, y [m] and heading phi [rad] of the plant."""
        return self.data[:, 0:3]

    @property
    def ref_pose(self):
        """(n, 3): the reference robot's x_r, y_r [m] and phi_r [rad]."""
        return self.ref[:, 0:3]

    @property
    def velocity(self):
        """(n, 2): linear velocity u [m/s] and angular velocity w [rad/s]."""
        return self.data[:, 3:5]

    @property
    def velocity_cmd(self):
        """(n, 2): the kinematic law's velocity command u_d [m/s], w_d [rad/s] (eq. 9)."""
        return self.data[:, 8:10]

    @property
    def eps2(self):
        """(n, 2): velocity tracking error V_d - V: [m/s], [rad/s]."""
        return self.velocity_cmd - self.velocity

    @property
    def error(self):
        """(n, 3): tracking errors e1, e2 [m] (robot frame) and e3 [rad] wrapped to (-pi, pi]
        (eq. 7)."""
        e = self.data[:, 5:8].copy()
        e[:, 2] = np.arctan2(np.sin(e[:, 2]), np.cos(e[:, 2]))
        return e

    @property
    def position_error(self) -> np.ndarray:
        """(n,): Euclidean distance of the tracked point from the reference point [m]."""
        return np.hypot(self["e1"], self["e2"])

    @property
    def torque(self):
        """(n, 2): wheel torques tau_r, tau_l applied over each period, after limits [N m]."""
        return self.data[:, 12:14]

    @property
    def torque_cmd(self):
        """(n, 2): wheel torques commanded by the controller, before limits [N m]."""
        return self.data[:, 21:23]

    @property
    def surface(self):
        """(n, 2): sliding surfaces s1 (u channel, [m/s]) and s2 (w channel, [rad/s])."""
        return self.data[:, 14:16]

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
        return {"label": self.label, "controller": self.controller, "samples": self.n,
                "duration": self.duration, "period": self.period, "status": self.status,
                **{k: m[k] for k in KEY_METRICS}}

    def __repr__(self) -> str:
        d = self.summary()
        metrics = ", ".join(f"{k}={_fmt(d[k])}" for k in KEY_METRICS)
        stop = f" at t = {self.t_stop:g} s" if self.t_stop is not None else ""
        return (f"<Result {d['label']!r} ({d['controller']}): {d['samples']} samples, "
                f"{d['duration']:g} s at h = {d['period']:g} s, {d['status']}{stop}, {metrics}>")

    def _repr_html_(self) -> str:
        import html

        d = self.summary()
        rows = "".join(f"<tr><th style='text-align:left'>{html.escape(k)}</th>"
                       f"<td>{html.escape(_fmt(v))}</td></tr>" for k, v in d.items())
        return f"<table><caption>smctrack Result</caption>{rows}</table>"

    def to_columns(self) -> dict[str, np.ndarray]:
        """All signals as flat columns (reference columns prefixed ``ref_``)."""
        from .reference import REF_COLUMNS

        cols = {"t": self.t}
        cols.update({name: self.data[:, i] for i, name in enumerate(SIGNAL_COLUMNS)})
        cols.update({f"ref_{name}": self.ref[:, i] for i, name in enumerate(REF_COLUMNS)})
        return cols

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
        """A matplotlib Figure of the run: path against the reference, position error [m] and
        wheel torques [N m] over time.  ``fig``: draw into this Figure instead of a new one.
        matplotlib is imported here only (simulating never plots)."""
        from matplotlib.figure import Figure

        fig = fig if fig is not None else Figure(figsize=(10, 4), layout="constrained")
        path, err, tau = fig.subplots(1, 3)
        path.plot(self.ref_pose[:, 0], self.ref_pose[:, 1], "k--", lw=1, label="reference")
        path.plot(self.pose[:, 0], self.pose[:, 1], lw=1.5, label=self.label)
        path.set(xlabel="x [m]", ylabel="y [m]", aspect="equal", title="path")
        path.legend(loc="best", fontsize="small")
        err.plot(self.t, self.position_error)
        err.set(xlabel="t [s]", ylabel="position error [m]", title="tracking error")
        tau.plot(self.t, self.torque[:, 0], lw=1, label="right")
        tau.plot(self.t, self.torque[:, 1], lw=1, label="left")
        tau.set(xlabel="t [s]", ylabel="torque [N m]", title="wheel torques")
        tau.legend(loc="best", fontsize="small")
        fig.suptitle(f"{self.label} ({self.controller}): {self.status}")
        return fig

    def to_csv(self, path, every: int = 1) -> Path:
        """Write every ``every``-th sample of all signals (:meth:`to_columns`, with a header
        row of their names) to a CSV file; 10 significant digits."""
        import io

        from .io import atomic_write_text

        if isinstance(every, bool) or not isinstance(every, int | np.integer) or every < 1:
            raise ValueError(f"every: must be an integer >= 1, got {every!r}")
        cols = self.to_columns()
        buf = io.StringIO()
        np.savetxt(buf, np.column_stack(list(cols.values()))[::every], fmt="%.10g",
                   delimiter=",", header=",".join(cols), comments="")
        return atomic_write_text(path, buf.getvalue())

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

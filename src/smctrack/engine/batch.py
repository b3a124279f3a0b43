"""Many closed-loop runs in one compiled call, with metrics computed on the fly.

The batch kernels run the very same compiled pieces as :func:`smctrack.simulate` (so their
metrics equal :func:`smctrack.compute_metrics` of a single run up to summation order) but keep no
signals, only each run's metrics.  Two layouts:

* ``"soa"`` (default, :mod:`smctrack.engine.soa`): structure of arrays, blocks of robots advanced
  together by SIMD loops across robots, blocks spread over the cores;
* ``"per-run"``: one run per thread at a time with its state in registers (``numba.prange``);
  the baseline the benchmark compares against.

Both give the same numbers, bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ..control.smc import CONTROLLERS
from ..kernel.layouts import ACTUATION, BATCH_ROW, SENSING, BatchArrays, BatchRealism
from ..kernel.shapes import check_array
from ..model.actuation import NO_MOTOR
from ..model.reference import ReferenceSamples
from .fastmath import check_precision
from .metrics import METRIC_KEYS, REALISM_METRIC_KEYS, run_status
from .simulate import BATCH_COLUMNS, Setup, _batch, _batch_rx, realism_arrays, simulate
from .soa import check_batch_arrays, run_soa

__all__ = ["simulate_batch", "batch_arrays", "BATCH_COLUMNS", "mujoco_metrics"]


def _check_compatible(setups: Sequence[Setup]) -> None:
    first = setups[0]
    for i, s in enumerate(setups):
        if CONTROLLERS[s.controller.kind].code != CONTROLLERS[first.controller.kind].code:
            raise ValueError(f"setups[{i}].controller: one batch runs one controller kind")
        if (s.period, s.final_time, s.t0, s.substeps) != (
            first.period,
            first.final_time,
            first.t0,
            first.substeps,
        ):
            raise ValueError(f"setups[{i}]: period, final_time, t0 and substeps must be shared")
        if s.disturbance.frame != first.disturbance.frame:
            raise ValueError(f"setups[{i}].disturbance.frame: must be shared within a batch")
        if (s.motor is None) != (first.motor is None):
            raise ValueError(f"setups[{i}].motor: all runs of a batch need a motor, or none")


def batch_arrays(setups: Sequence[Setup], reference: ReferenceSamples | None = None) -> dict:
    """The per-run parameter matrices the kernel reads (structure of arrays, one row a run)."""
    if not setups:
        raise ValueError("setups: need at least one run")
    _check_compatible(setups)
    first = setups[0]
    t = first.grid()
    R = len(setups)
    n_p = max(len(s.disturbance.pulses) for s in setups)
    pulses = np.zeros((R, max(n_p, 1), 4))
    for i, s in enumerate(setups):
        arr = s.disturbance.as_array()
        pulses[i, : arr.shape[0]] = arr
        pulses[i, arr.shape[0] :, 0] = math.inf  # padding: never on
    if reference is not None:
        if reference.t.shape != t.shape:
            raise ValueError("reference: samples do not match the runs' time grid")
        ref = reference.kernel_rows[None]
    elif all(
        s.reference == first.reference and s.true_robot.d == first.true_robot.d for s in setups
    ):
        ref = first.reference_samples(t).kernel_rows[None]
    else:
        ref = np.stack([s.reference_samples(t).kernel_rows for s in setups])
    if any(s.noise is not None for s in setups):
        noise = np.stack(
            [np.zeros((t.size, 5)) if s.noise is None else s.noise.sample(t.size) for s in setups]
        )
    else:
        noise = np.zeros((1, 0, 5))
    out = {
        "x0": np.array([[*s.initial, 0.0, 0.0] for s in setups], dtype=float),
        "t": t,
        "ref": ref,
        "truep": np.stack([s.true_robot.as_array() for s in setups]),
        "nomp": np.stack([s.robot.as_array() for s in setups]),
        "kin": np.stack([s.kinematic.as_array() for s in setups]),
        "kind": CONTROLLERS[first.controller.kind].code,
        "g": np.stack([s.controller.as_array() for s in setups]),
        "pulses": pulses,
        "frame": first.disturbance.frame_code,
        "n_sub": int(first.substeps),
        "tau_max": np.array(
            [math.inf if s.torque_limit is None else s.torque_limit for s in setups]
        ),
        "state_bound": float(first.state_bound),
        "motor": np.stack([NO_MOTOR if s.motor is None else s.motor.as_array() for s in setups]),
        "noise": noise,
    }
    if any(s.realism for s in setups):
        out["realism"] = realism_batch(setups, t.size)
    return out


def realism_batch(setups: Sequence[Setup], n: int) -> BatchRealism:
    """The realism pack's arrays of a batch (:class:`~smctrack.kernel.layouts.BatchRealism`:
    one row per run, off for a run without the pack; the fixes' noise of each run from its own
    seed, shared (1, ...) when no run's fixes have noise)."""
    rx = [realism_arrays(s, n) for s in setups]
    fixes = (
        np.stack([r.fixes if r.fixes.shape[0] else np.zeros((n, 3)) for r in rx])
        if any(r.fixes.shape[0] for r in rx)
        else np.zeros((1, 0, 3))
    )
    return BatchRealism(
        np.stack([r.sensing for r in rx]),
        np.stack([r.actuation for r in rx]),
        fixes,
        max(r.meas.shape[0] for r in rx),
        max(r.cmd.shape[0] for r in rx),
    )


LAYOUTS = ("soa", "per-run")


def run_batch_arrays(
    a: dict, layout: str = "soa", threads: int | None = None, precision: str = "exact"
) -> np.ndarray:
    """Run a compiled batch kernel on :func:`batch_arrays` output: (R, len(BATCH_COLUMNS)).

    ``threads``: cores to use for the ``"soa"`` layout (default all); ``"per-run"`` uses
    numba's thread count.  ``precision``: ``"exact"`` (default) or ``"fast"``, the fast-math
    variant of the ``"soa"`` kernel (:mod:`smctrack.engine.fastmath`).  The arrays are checked
    against the kernels' layout first (:func:`smctrack.engine.soa.check_batch_arrays`:
    ``ValueError`` naming the argument).  A batch with the realism pack (``a["realism"]``)
    runs the kernels with the pack: ``"soa"`` :func:`smctrack.engine.soa._soa_block_rx` (both
    precisions), ``"per-run"`` :func:`smctrack.engine.simulate._batch_rx`; the same bits.
    """
    if layout not in LAYOUTS:
        raise ValueError(f"layout: must be one of {LAYOUTS}, got {layout!r}")
    check_precision(precision)
    if precision != "exact" and layout != "soa":
        raise ValueError(f"precision: {precision!r} runs the 'soa' layout only")
    out = np.empty((a["x0"].shape[0], len(BATCH_COLUMNS)))
    rx = a.get("realism")
    if rx is not None:
        check_realism_arrays(rx, a["x0"].shape[0], a["t"].size)
    if layout == "soa":
        return run_soa(a, out, threads, precision)
    spec = CONTROLLERS.of_code(int(a["kind"]))
    check_batch_arrays(a, out, spec.n_gains)
    if rx is None:
        kernel = spec.kernel(_batch)
        kernel(BatchArrays.of(a), a["kind"], a["frame"], a["n_sub"], a["state_bound"], out)
    else:
        kernel = spec.kernel(_batch_rx)
        kernel(BatchArrays.of(a), rx, a["kind"], a["frame"], a["n_sub"], a["state_bound"], out)
    return out


def check_realism_arrays(rx: BatchRealism, R: int, n: int) -> None:
    """Check a batch's realism arrays against the layouts (``ValueError`` naming the array)."""
    check_array("realism.sensing", rx.sensing, (R, SENSING.size))
    check_array("realism.actuation", rx.actuation, (R, ACTUATION.size))
    m = rx.fixes.shape[1] if rx.fixes.ndim == 3 else -1
    check_array("realism.fixes", rx.fixes, (1 if rx.fixes.shape[0] == 1 else R, m, 3))
    if m not in (0, n):
        raise ValueError(f"realism.fixes: expected {n} or 0 rows per run, got {m}")
    delays = rx.sensing[:, SENSING["measurement_delay"]], rx.actuation[:, ACTUATION["delay"]]
    for name, rows, d in (
        ("meas_rows", rx.meas_rows, delays[0]),
        ("cmd_rows", rx.cmd_rows, delays[1]),
    ):
        if rows < np.max(d) + 1:
            raise ValueError(f"realism.{name}: must be >= the largest delay + 1, got {rows}")


def rows_to_metrics(rows: np.ndarray, realism: bool = False) -> list[dict]:
    """Batch rows as the dicts of :func:`smctrack.compute_metrics` (None for diverged runs; the
    metrics of METRIC_KEYS, and with ``realism`` those of REALISM_METRIC_KEYS, the status by
    :func:`smctrack.engine.metrics.run_status`)."""
    keys = METRIC_KEYS + (REALISM_METRIC_KEYS if realism else ())
    out = []
    for values in rows:
        row = BATCH_ROW.of(values)
        m: dict[str, float | str | None]
        if row.status != 0:
            m = {k: None for k in keys}
            m.update(status="diverged", t_stop=row.t_stop)
        else:
            m = {k: getattr(row, k) for k in keys}
            m["status"] = run_status(False, row.saturated_fraction)
        out.append(m)
    return out


def simulate_batch(
    setups: Sequence[Setup],
    reference: ReferenceSamples | None = None,
    layout: str = "soa",
    threads: int | None = None,
    precision: str = "exact",
) -> list[dict]:
    """Metrics of many runs of one controller kind in one compiled call: one dict per setup,
    as :func:`compute_metrics` gives, less ``peak_abs_torque_command`` (no signals are kept,
    the commanded torques neither).

    All setups must share the controller kind, disturbance frame, time grid and having a
    motor or not.  With the realism pack (a setup's ``sensing`` / ``actuation``) each dict
    has the metrics of :data:`~smctrack.engine.metrics.REALISM_METRIC_KEYS` too.
    ``layout="soa"`` (default): 16 runs per SIMD loop, blocks spread over
    ``threads`` cores (default all); ``"per-run"``: one run per thread.  ``precision="fast"``:
    the opt-in fast-math SoA kernel (metrics within 1e-10 relative of the default ``"exact"``
    on the paper scenario, docs/results.md; compiled once per process).  ``reference``:
    samples shared by every run.  The first batch of each controller kind compiles its own
    specialisation (seconds, cached on disk).

    Examples:
        >>> import dataclasses, smctrack as st
        >>> base = st.Setup(final_time=1.0)
        >>> runs = [dataclasses.replace(base, uncertainty=st.Uncertainty(m_c=f))
        ...         for f in (0.8, 1.0, 1.2)]
        >>> [m["status"] for m in st.simulate_batch(runs)]
        ['ok', 'ok', 'ok']
    """
    arrays = batch_arrays(setups, reference)
    rows = run_batch_arrays(arrays, layout, threads, precision)
    return rows_to_metrics(rows, "realism" in arrays)


def mujoco_metrics(setups, reference=None) -> list[dict]:
    """The metrics of :data:`~smctrack.METRIC_KEYS`, ``status`` and ``t_stop`` of each setup
    run on the MuJoCo plant, as the sweep's batch rows give them (one engine run after the
    other: the engine has no batch kernel).  With the realism pack on a setup, every row has
    the metrics of :data:`~smctrack.engine.metrics.REALISM_METRIC_KEYS` too (0 for a setup
    without it), as :func:`simulate_batch`'s."""
    from .metrics import compute_metrics

    keys = METRIC_KEYS + (REALISM_METRIC_KEYS if any(s.realism for s in setups) else ())
    out = []
    for s in setups:
        m = compute_metrics(simulate(s, reference=reference))
        off = None if m["status"] == "diverged" else 0.0  # a run without the pack: 0
        row = {**{k: m.get(k, off) for k in keys}, "status": m["status"]}
        if m["status"] == "diverged":
            row["t_stop"] = m["t_stop"]
        out.append(row)
    return out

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
from ..kernel.layouts import BATCH_ROW, BatchArrays
from ..model.actuation import NO_MOTOR
from ..model.realism import ActuationParams, SensingParams
from ..model.reference import ReferenceSamples
from .fastmath import check_precision
from .metrics import METRIC_KEYS, run_status
from .simulate import BATCH_COLUMNS, Setup, _batch, _batch_rx, simulate
from .soa import batch_realism, check_batch_arrays, run_soa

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
    realism = any(s.realism for s in setups)
    sensing = [s.sensing or SensingParams() for s in setups]
    if any(sen.sample_fixes(1).shape[0] for sen in sensing):
        fixes = np.stack(
            [
                sen.sample_fixes(t.size, s.noise.seed if s.noise is not None else 0)
                if sen.sample_fixes(1).shape[0]
                else np.zeros((t.size, 3))
                for s, sen in zip(setups, sensing, strict=True)
            ]
        )
    else:
        fixes = np.zeros((1, 0, 3))
    return {
        "realism": realism,
        "sensing": np.stack([sen.as_array() for sen in sensing]),
        "actuation": np.stack([(s.actuation or ActuationParams()).as_array() for s in setups]),
        "fixes": fixes,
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


LAYOUTS = ("soa", "per-run")


def run_batch_arrays(
    a: dict, layout: str = "soa", threads: int | None = None, precision: str = "exact"
) -> np.ndarray:
    """Run a compiled batch kernel on :func:`batch_arrays` output: (R, len(BATCH_COLUMNS)).

    ``threads``: cores to use for the ``"soa"`` layout (default all); ``"per-run"`` uses
    numba's thread count.  ``precision``: ``"exact"`` (default) or ``"fast"``, the fast-math
    variant of the ``"soa"`` kernel (:mod:`smctrack.engine.fastmath`).  The arrays are checked
    against the kernels' layout first (:func:`smctrack.engine.soa.check_batch_arrays`:
    ``ValueError`` naming the argument).
    """
    if layout not in LAYOUTS:
        raise ValueError(f"layout: must be one of {LAYOUTS}, got {layout!r}")
    check_precision(precision)
    if precision != "exact" and layout != "soa":
        raise ValueError(f"precision: {precision!r} runs the 'soa' layout only")
    out = np.empty((a["x0"].shape[0], len(BATCH_COLUMNS)))
    if layout == "soa":
        return run_soa(a, out, threads, precision)
    spec = CONTROLLERS.of_code(int(a["kind"]))
    check_batch_arrays(a, out, spec.n_gains)
    rz = batch_realism(a)
    if rz is not None:
        kernel = spec.kernel(_batch_rx)
        kernel(BatchArrays.of(a), rz, a["kind"], a["frame"], a["n_sub"], a["state_bound"], out)
        return out
    kernel = spec.kernel(_batch)
    kernel(BatchArrays.of(a), a["kind"], a["frame"], a["n_sub"], a["state_bound"], out)
    return out


def rows_to_metrics(rows: np.ndarray) -> list[dict]:
    """Batch rows as the dicts of :func:`smctrack.compute_metrics` (None for diverged runs; the
    metrics of METRIC_KEYS, the status by :func:`smctrack.engine.metrics.run_status`)."""
    out = []
    for values in rows:
        row = BATCH_ROW.of(values)
        m: dict[str, float | str | None]
        if row.status != 0:
            m = {k: None for k in METRIC_KEYS}
            m.update(status="diverged", t_stop=row.t_stop)
        else:
            m = {k: getattr(row, k) for k in METRIC_KEYS}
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
    motor or not.  ``layout="soa"`` (default): 16 runs per SIMD loop, blocks spread over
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
    return rows_to_metrics(run_batch_arrays(arrays, layout, threads, precision))


def mujoco_metrics(setups, reference=None) -> list[dict]:
    """The metrics of :data:`~smctrack.METRIC_KEYS`, ``status`` and ``t_stop`` of each setup
    run on the MuJoCo plant, as the sweep's batch rows give them (one engine run after the
    other: the engine has no batch kernel)."""
    from .metrics import compute_metrics

    out = []
    for s in setups:
        m = compute_metrics(simulate(s, reference=reference))
        row = {**{k: m[k] for k in METRIC_KEYS}, "status": m["status"]}
        if m["status"] == "diverged":
            row["t_stop"] = m["t_stop"]
        out.append(row)
    return out

"""A run's own files: its signals as CSV (:meth:`smctrack.Result.to_csv`) and the .npz that
:meth:`smctrack.Result.load` reads back (:meth:`smctrack.Result.save`), written atomically."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from ..engine.result import PRE_REALISM_COLUMNS, Result
from . import io as files  # (looked up at each write: the atomic writers)

__all__ = ["write_signals_csv", "write_result_npz"]


def write_signals_csv(result: Result, path, every: int = 1) -> Path:
    """:meth:`smctrack.Result.to_csv`: every ``every``-th sample of all signals (a header row
    of their names) as a CSV file."""
    if isinstance(every, bool) or not isinstance(every, int | np.integer) or every < 1:
        raise ValueError(f"every: must be an integer >= 1, got {every!r}")
    cols = result.to_columns()
    buf = io.StringIO()
    np.savetxt(
        buf,
        np.column_stack(list(cols.values()))[::every],
        fmt="%.17g",
        delimiter=",",
        header=",".join(cols),
        comments="",
    )
    return files.atomic_write_text(path, buf.getvalue())


def write_result_npz(result: Result, path) -> Path:
    """:meth:`smctrack.Result.save`: a compressed .npz that :meth:`smctrack.Result.load` reads
    back."""
    buf = io.BytesIO()
    header = {
        "controller": result.controller,
        "label": result.label,
        "status": result.status,
        "t_stop": result.t_stop,
        "meta": result.meta,
    }
    # without the realism pack the estimate columns repeat the state: saved as before them
    data = result.data if result.realism else result.data[:, :PRE_REALISM_COLUMNS]
    np.savez_compressed(
        buf, t=result.t, data=data, ref=result.ref, header=np.array(json.dumps(header))
    )
    return files.atomic_write_bytes(path, buf.getvalue())

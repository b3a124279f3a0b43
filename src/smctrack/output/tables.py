"""Result tables as Parquet: compare's ``ranking.parquet`` and a sweep's ``runs.parquet``.

Each is converted from the CSV file the command writes anyway, streaming block by block
(``pyarrow.csv.open_csv``), so a sweep's table of any size needs memory for one block only.  The
units of the metric columns (:data:`smctrack.engine.metrics.METRICS`, and ``t_stop`` in s) are
stored in the Parquet schema (and those the caller names: a sweep's drawn parameters, a tune's trial
columns): per field as metadata ``unit`` and for the whole table as JSON under
``smctrack.units``.

Parquet needs pyarrow (``pip install 'smctrack[parquet]'``).  Without it no Parquet file is
written and the commands still succeed; the CLI prints one note naming the extra
(:data:`MISSING_NOTE`).
"""

from __future__ import annotations

import json
from pathlib import Path

from ..engine.metrics import METRICS
from .io import atomic_open, open_regular

__all__ = ["have_pyarrow", "csv_to_parquet", "read_units", "column_units", "MISSING_NOTE"]

#: what the CLI prints when pyarrow is missing
MISSING_NOTE = (
    "note: {name} not written: Parquet output needs pyarrow (pip install 'smctrack[parquet]')"
)
#: columns that hold text; every other column but ``run`` is read as float64
TEXT_COLUMNS = (
    "controller",
    "status",
    "trajectory",
    "trajectory_kind",
    "condition",
    "role",
    "state",
    "fail_reason",
)
BLOCK_SIZE = 1 << 22  # bytes of CSV per streamed block


def have_pyarrow() -> bool:
    """True when pyarrow (with its CSV and Parquet modules) can be imported."""
    try:
        import pyarrow.csv  # noqa: F401
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        return False
    return True


def column_units(names) -> dict[str, str]:
    """Units of the columns among ``names`` that have one (the metrics, ``t_stop``)."""
    units = {k: d.unit for k, d in METRICS.items()}
    units["t_stop"] = "s"
    return {n: units[n] for n in names if n in units}


def _types(pa, names, inferred, integers=()) -> dict:
    """run (and ``integers``): int64; text columns (and columns pyarrow reads as text): string;
    the rest float64 (a column whose first block holds only integers or is empty must not fix
    its type)."""
    out = {}
    for name in names:
        if name == "run" or name in integers:
            out[name] = pa.int64()
        elif name in TEXT_COLUMNS or pa.types.is_string(inferred.field(name).type):
            out[name] = pa.string()
        else:
            out[name] = pa.float64()
    return out


def csv_to_parquet(
    csv_path,
    parquet_path,
    block_size: int = BLOCK_SIZE,
    units: dict[str, str] | None = None,
    integers: tuple[str, ...] = (),
) -> Path | None:
    """Convert ``csv_path`` (a header row, then values; empty = missing) to ``parquet_path``,
    block by block, with the units in the schema (:func:`column_units`, and ``units`` of
    further columns, e.g. a sweep's drawn parameters); the ``integers`` columns as int64.
    Written atomically, through a file handle (:func:`smctrack.output.io.atomic_open`).
    Returns the path, or None when pyarrow is missing."""
    if not have_pyarrow():
        return None
    import pyarrow as pa
    from pyarrow import csv as pcsv
    from pyarrow import parquet as pq

    csv_path, parquet_path = Path(csv_path), Path(parquet_path)
    read = pcsv.ReadOptions(block_size=block_size)
    with open_regular(csv_path, follow=True) as fh, pcsv.open_csv(fh, read_options=read) as probe:
        inferred = probe.schema
    names = inferred.names
    convert = pcsv.ConvertOptions(
        column_types=_types(pa, names, inferred, integers),
        strings_can_be_null=True,
        quoted_strings_can_be_null=False,
    )
    units = column_units(names) | {n: u for n, u in (units or {}).items() if n in names}
    with (
        atomic_open(parquet_path) as out,
        open_regular(csv_path, follow=True) as src,
        pcsv.open_csv(src, read_options=read, convert_options=convert) as reader,
    ):
        schema = pa.schema(
            [
                f.with_metadata({"unit": units[f.name]}) if f.name in units else f
                for f in reader.schema
            ],
            metadata={"smctrack.units": json.dumps(units), "smctrack.source": csv_path.name},
        )
        with pq.ParquetWriter(out, schema) as writer:
            for batch in reader:
                writer.write_batch(pa.RecordBatch.from_arrays(batch.columns, schema=schema))
    return parquet_path


def read_units(parquet_path) -> dict[str, str]:
    """The units stored in a Parquet file of :func:`csv_to_parquet`, per column."""
    from pyarrow import parquet as pq

    schema = pq.read_schema(parquet_path)
    return {
        f.name: f.metadata[b"unit"].decode() for f in schema if f.metadata and b"unit" in f.metadata
    }

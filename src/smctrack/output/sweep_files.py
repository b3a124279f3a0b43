"""The files of a sweep's results: the CSV of ``runs.csv`` and of its chunk files (values
written as they read back), the results as column arrays (:class:`SweepColumns`, read in blocks,
never one dict per row), the summary (``summary.json``) and ``summary.md``.

Imports nothing of :mod:`smctrack.studies` (the chunks' manifests, which name the sweep's
fingerprint, and the resume checks are :mod:`smctrack.studies.sweep`'s)."""

from __future__ import annotations

import csv
import io
import itertools
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..engine.metrics import METRIC_KEYS
from ..engine.result import RUN_STATUSES
from .io import open_regular

#: the statuses of a run, in the order of the summary's counts
STATUSES = RUN_STATUSES


class SweepIntegrityError(ValueError):
    """The chunk files do not hold every (run, controller) exactly once."""


def _rows_to_csv(rows: list[dict], cols: list[str]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow(
            {
                k: ("" if r.get(k) is None else (repr(r[k]) if isinstance(r[k], float) else r[k]))
                for k in cols
            }
        )
    return buf.getvalue()


def _parse_rows(lines: Iterable[str], where: str) -> list[dict]:
    rows = list(csv.DictReader(lines))
    for no, r in enumerate(rows, start=2):
        if None in r or None in r.values():
            raise ValueError(f"{where}: line {no}: expected {len(r) - (None in r)} fields")
        for k, v in r.items():
            if k in ("controller", "status"):
                continue
            try:
                r[k] = None if v == "" else (int(v) if k == "run" else float(v))
            except ValueError:
                raise ValueError(f"{where}: line {no}: {k}: not a number: {v!r}") from None
    return rows


def read_rows(path: Path) -> list[dict]:
    """The rows of a sweep CSV file (runs.csv or a chunk) as dicts; ValueError naming the line
    of a short or malformed row."""
    with (
        open_regular(path, follow=True) as raw,
        io.TextIOWrapper(raw, encoding="utf-8", newline="") as fh,
    ):
        return _parse_rows(fh, str(path))


def _chunk_bytes(rows: list[dict], cols: list[str], labels: tuple[str, ...]) -> bytes:
    """A chunk file: rows sorted by (run, controller order), every value exactly as runs.csv
    writes it after reading it back (so runs.csv is the concatenation of the chunks)."""
    order = {label: i for i, label in enumerate(labels)}
    rows = _parse_rows(io.StringIO(_rows_to_csv(rows, cols)), "<chunk>")
    rows.sort(key=lambda r: (r["run"], order[r["controller"]]))
    return _rows_to_csv(rows, cols).encode()


def _chunk_paths(chunk_dir: Path, ci: int) -> tuple[Path, Path]:
    return chunk_dir / f"chunk_{ci:06d}.csv", chunk_dir / f"chunk_{ci:06d}.json"


def _chunks_on_disk(chunk_dir: Path) -> set[int]:
    """The numbers of the chunk files in ``chunk_dir`` (one listing of the folder)."""
    try:
        names = os.listdir(chunk_dir)
    except OSError:
        return set()
    return {
        int(name[6:12])
        for name in names
        if len(name) == 16
        and name.startswith("chunk_")
        and name.endswith(".csv")
        and name[6:12].isdigit()
    }


def _check_keys(body: list[list[str]], runs: range, labels, ncols: int) -> str | None:
    """None when the rows hold (run, controller) for every run of ``runs`` x ``labels`` in order,
    each with ``ncols`` fields; else what is wrong."""
    want = len(runs) * len(labels)
    if len(body) != want:
        return (
            f"{len(body)} rows, expected {want} (runs {runs.start}..{runs.stop - 1} x "
            f"{len(labels)} controllers)"
        )
    for n, rec in enumerate(body):
        i, lab = runs.start + n // len(labels), labels[n % len(labels)]
        if len(rec) != ncols:
            return f"row {n + 1} has {len(rec)} fields, expected {ncols}"
        if rec[0] != str(i) or rec[1] != lab:
            return (
                f"row {n + 1} is {rec[:2]!r}, expected run {i} of {lab!r} (runs "
                f"{runs.start}..{runs.stop - 1} x {', '.join(labels)}, each once)"
            )
    return None


def _split_chunk(data: bytes, header: str) -> tuple[list[list[str]] | None, str | None]:
    """(rows as lists of fields, None) of a chunk file's bytes, or (None, what is wrong)."""
    try:
        lines = data.decode().split("\n")
    except UnicodeDecodeError:
        return None, "not UTF-8 text"
    if lines[0] != header:
        return None, "bad header"
    if lines[-1] != "":
        return None, "the last line is cut"
    return list(csv.reader(lines[1:-1])), None


@dataclass(frozen=True)
class SweepColumns:
    """A sweep's results as arrays: ``values[metric]`` and ``present[metric]`` are (controllers,
    runs) float64 / bool arrays (a missing value is NaN and not present), ``status`` the
    (controllers, runs) index into :data:`STATUSES` (-1: another status)."""

    labels: tuple[str, ...]
    values: dict[str, np.ndarray]
    present: dict[str, np.ndarray]
    status: np.ndarray

    @classmethod
    def empty(cls, labels, runs: int) -> SweepColumns:
        shape = (len(labels), runs)
        return cls(
            tuple(labels),
            {k: np.full(shape, np.nan) for k in METRIC_KEYS},
            {k: np.zeros(shape, dtype=bool) for k in METRIC_KEYS},
            np.full(shape, -1, dtype=np.int8),
        )

    @classmethod
    def from_rows(cls, rows: list[dict]) -> SweepColumns:
        """Columns of rows (dicts as :func:`read_rows` gives, runs numbered 0..n-1)."""
        labels = tuple(dict.fromkeys(r["controller"] for r in rows))
        order = {lab: i for i, lab in enumerate(labels)}
        out = cls.empty(labels, max((r["run"] for r in rows), default=-1) + 1)
        for r in rows:
            j, i = order[r["controller"]], r["run"]
            for k in METRIC_KEYS:
                if r.get(k) is not None:
                    out.values[k][j, i] = r[k]
                    out.present[k][j, i] = True
            out.status[j, i] = STATUSES.index(r["status"]) if r["status"] in STATUSES else -1
        return out

    @property
    def runs(self) -> int:
        return self.status.shape[1]

    def metric(self, key: str, label: str) -> np.ndarray:
        """The values of ``key`` that ``label`` has, in run order."""
        j = self.labels.index(label)
        return self.values[key][j][self.present[key][j]]

    def fill(self, body: list[list[str]], runs: range, cols: list[str]) -> None:
        """Store the parsed rows (run-major, controllers in order) of the runs ``runs``."""
        shape = (len(runs), len(self.labels))
        fields = list(zip(*body, strict=True)) if body else [()] * len(cols)
        sl = slice(runs.start, runs.stop)
        for k in METRIC_KEYS:
            text = np.array(fields[cols.index(k)], dtype=str)
            missing = text == ""
            # (np.where, not text[missing] = "nan": a column of empty cells, every run of the
            # chunk diverged, has dtype <U1 and would store "n")
            values = np.where(missing, "nan", text).astype(np.float64)
            self.values[k][:, sl] = values.reshape(shape).T
            self.present[k][:, sl] = ~missing.reshape(shape).T
        codes = {s: i for i, s in enumerate(STATUSES)}
        st = np.array([codes.get(s, -1) for s in fields[cols.index("status")]], dtype=np.int8)
        self.status[:, sl] = st.reshape(shape).T


def _header(cols: list[str]) -> str:
    return _rows_to_csv([], cols).rstrip("\n")


def read_columns(path, block_runs: int = 4096) -> SweepColumns:
    """The columns of a runs.csv file, read ``block_runs`` runs at a time (never one dict per
    row); SweepIntegrityError unless it holds runs 0..n-1 x its controllers, each once."""
    path = Path(path)
    with open_regular(path, follow=True) as fh:
        nrows = sum(block.count(b"\n") for block in iter(lambda: fh.read(1 << 22), b"")) - 1
    with (
        open_regular(path, follow=True) as raw,
        io.TextIOWrapper(raw, encoding="utf-8", newline="") as fh,
    ):
        reader = csv.reader(fh)
        cols = next(reader, [])
        first = list(itertools.islice(reader, 1))
        if not first:
            return SweepColumns.empty((), 0)
        names = [first[0][1]]
        rec = next(reader, None)
        while rec is not None and rec[0] == first[0][0]:
            names.append(rec[1])
            first.append(rec)
            rec = next(reader, None)
        labels = tuple(names)
        rows = itertools.chain(first, [] if rec is None else [rec], reader)
        columns = SweepColumns.empty(labels, nrows // len(labels))
        for start in range(0, max(columns.runs, 1), block_runs):
            runs = range(start, min(start + block_runs, columns.runs))
            body = list(itertools.islice(rows, len(runs) * len(labels)))
            problem = _check_keys(body, runs, labels, len(cols))
            if problem:
                raise SweepIntegrityError(f"{path}: {problem}")
            columns.fill(body, runs, cols)
        extra = next(rows, None)
        if extra is not None or nrows % len(labels):
            raise SweepIntegrityError(
                f"{path}: {nrows} rows are not whole runs x {len(labels)} controllers"
            )
    return columns


def worst_runs(rows: list[dict], key: str = "rms_position_error") -> dict[str, int | None]:
    """Per controller, the run with the largest ``key`` (a diverged run counts as worst)."""
    return worst_of_columns(SweepColumns.from_rows(rows), key)


def worst_of_columns(c: SweepColumns, key: str = "rms_position_error") -> dict[str, int | None]:
    """Per controller, the run with the largest ``key``; the first diverged run if any."""
    worst: dict[str, int | None] = {}
    for j, label in enumerate(c.labels):
        div = np.flatnonzero(c.status[j] == STATUSES.index("diverged"))
        if div.size:
            worst[label] = int(div[0])
        elif c.present[key][j].any():
            worst[label] = int(np.argmax(np.where(c.present[key][j], c.values[key][j], -np.inf)))
        else:
            worst[label] = None
    return worst


def summarize(rows: list[dict]) -> dict:
    """mean, p5, p50, p95 of every metric per controller, and the status counts."""
    return summarize_columns(SweepColumns.from_rows(rows))


def summarize_columns(c: SweepColumns) -> dict:
    """:func:`summarize` of columns (the same numbers, without one dict per row)."""
    out: dict = {"controllers": {}}
    for j, label in enumerate(c.labels):
        entry: dict[str, Any] = {
            "status": {s: int(np.count_nonzero(c.status[j] == i)) for i, s in enumerate(STATUSES)}
        }
        for k in METRIC_KEYS:
            vals = c.values[k][j][c.present[k][j]]
            if vals.size == 0:
                entry[k] = None
                continue
            p5, p50, p95 = np.percentile(vals, [5, 50, 95])
            entry[k] = {
                "mean": float(vals.mean()),
                "p5": float(p5),
                "p50": float(p50),
                "p95": float(p95),
            }
        out["controllers"][label] = entry
    return out


def summary_markdown(summary: dict) -> str:
    lines = [f"# Sweep summary ({summary.get('runs', '?')} runs)", ""]
    if summary.get("precision", "exact") != "exact":
        lines += [f"Batch kernel precision: {summary['precision']} (docs/results.md).", ""]
    for label, e in summary["controllers"].items():
        st = e["status"]
        lines += [
            f"## {label}",
            "",
            f"status: {st['ok']} ok, {st['saturated']} saturated, {st['diverged']} diverged",
            "",
            "| metric | mean | p5 | p50 | p95 |",
            "|---|---|---|---|---|",
        ]
        for k in METRIC_KEYS:
            v = e[k]
            if v is None:
                lines.append(f"| {k} | n/a | n/a | n/a | n/a |")
            else:
                lines.append(
                    f"| {k} | {v['mean']:.4g} | {v['p5']:.4g} | {v['p50']:.4g} | {v['p95']:.4g} |"
                )
        lines.append("")
    return "\n".join(lines)

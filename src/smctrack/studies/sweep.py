"""Monte-Carlo sweeps: distributions over scenario fields, many runs, streamed to disk.

A scenario's ``[sweep.vary]`` table maps a dotted field path (``uncertainty.m_c``,
``disturbance.pulses.0.amplitude``, ``controllers.*.kappa`` for every controller) to a
distribution.  Run i draws its values from ``Generator(PCG64(SeedSequence(seed, spawn_key=(i,))))``
in sorted path order, so run i's values depend on (seed, i) only: same seed, same bits, whatever
the chunking or the number of workers.  Every controller of the scenario runs on the same draws.
The distributions and the draws are part of the scenario schema (:mod:`.distributions`).

Runs are grouped in chunks; each chunk is simulated with the compiled batch kernel (one call per
controller) and written atomically to ``chunks/chunk_NNNNNN.csv`` (rows sorted by run, then
controller) with a manifest ``chunk_NNNNNN.json`` (sweep fingerprint, runs, controllers, row count,
sha256) as soon as it is done, so an interrupted sweep loses at most the chunks in flight; a rerun
keeps the chunks whose manifest and contents check out and recomputes the others.  The summary
and ``runs.csv`` are streamed from the chunk files (column arrays, never one dict per row), and
fail with one line unless every (run, controller) appears exactly once.

The fingerprint covers the scenario (without the fields no run reads, :data:`RESUME_IGNORES`),
runs, seed, chunk size, the code and the contents (sha256) of every file the scenario reads (CSV
paths), and a refused ``--resume`` names the first of them that differs
(:func:`resume_refusal`); the data files are parsed once per sweep and the parsed curves are
shared by the runs.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import itertools
import json
import os
import re
import time
import tomllib
from collections.abc import Callable, Iterable
from concurrent.futures import CancelledError
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any, TypeGuard

import numpy as np

from ..engine.metrics import METRIC_KEYS
from ..engine.profiling import phase
from ..engine.result import RUN_STATUSES
from ..model.reference import CsvPath
from ..output import tables
from ..output.io import (
    NotRegularFile,
    atomic_open,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    makedirs,
    open_regular,
    read_regular,
)
from .distributions import Distribution, SweepSpec, draw_values, field_paths, run_rng, set_field
from .scenario import (
    ReferenceParams,
    Scenario,
    dump_scenario,
    loads_scenario,
    validation_error_lines,
)

__all__ = [
    "Distribution",
    "SweepSpec",
    "SweepPlan",
    "SweepColumns",
    "SweepInterrupted",
    "SchedulerError",
    "ClusterLost",
    "connect_scheduler",
    "SweepIntegrityError",
    "run_sweep",
    "summarize",
    "draw_values",
    "run_rng",
    "read_columns",
    "RESUME_IGNORES",
    "resume_refusal",
    "check_resume",
]

#: scenario fields that no run of a sweep reads (its runs are built from the scenario without
#: them, [sweep] runs / seed enter as the plan's runs and seed, and each run's noise.seed is
#: drawn from the sweep's seed by run_scenario_of): a sweep's fingerprint leaves them out, so
#: editing them does not refuse --resume (docs/outputs.md)
RESUME_IGNORES = (
    "description",
    "assumptions",
    "compare",
    "tune",
    "sweep.runs",
    "sweep.seed",
    "noise.seed",
)
#: the tables a sweep's runs are built without (no field of theirs enters a run)
_NOT_RUN = ("sweep", "compare", "tune")

#: the statuses of a run, in the order of the summary's counts
STATUSES = RUN_STATUSES


class SweepInterrupted(KeyboardInterrupt):
    """The sweep was interrupted; every finished chunk is on disk (``--resume`` keeps them):
    ``done_chunks`` counts the chunks a ``--resume`` would keep."""

    def __init__(self, done_chunks: int, total_chunks: int):
        super().__init__(f"sweep interrupted: {done_chunks} of {total_chunks} chunks on disk")
        self.done_chunks = done_chunks
        self.total_chunks = total_chunks


class SchedulerError(ValueError, ConnectionError):
    """The Dask scheduler cannot be reached, or has no workers."""


class ClusterLost(RuntimeError):
    """The Dask cluster went away mid-sweep: the scheduler's connection was lost, no worker was
    left for ``scheduler_timeout`` seconds, or a chunk killed every worker that ran it.  The
    finished chunks are on disk (``--resume`` keeps them); the message says how many."""


#: seconds between two looks at a Dask cluster while a sweep waits for its chunks
CLUSTER_POLL_S = 0.5


class SweepIntegrityError(ValueError):
    """The chunk files do not hold every (run, controller) exactly once."""


@dataclass(frozen=True)
class SweepPlan:
    """A validated sweep: base scenario, spec, runs, seed.  ``scenario_toml`` is the scenario's
    TOML text, or a :class:`~smctrack.Scenario` (stored as its TOML text)."""

    scenario_toml: str
    runs: int
    seed: int
    chunk_size: int = 256  # runs per chunk file: 16 SoA blocks of 16, an even split over cores

    def __post_init__(self):
        if not isinstance(self.scenario_toml, str):
            if not isinstance(self.scenario_toml, Scenario):
                raise TypeError(
                    "scenario_toml: expected TOML text or a Scenario, got "
                    f"{type(self.scenario_toml).__name__}"
                )
            object.__setattr__(self, "scenario_toml", dump_scenario(self.scenario_toml))

    @classmethod
    def from_scenario(
        cls,
        scenario,
        runs: int | None = None,
        seed: int | None = None,
        chunk_size: int = 256,
        source: str | None = None,
    ) -> SweepPlan:
        """The plan of a :class:`~smctrack.Scenario` (not only TOML text); ``runs`` and
        ``seed`` default to its ``[sweep]`` table.  ``ValueError`` (naming ``source``, default
        the scenario's name) when it has no ``[sweep.vary]`` table."""
        if scenario.sweep is None:
            raise ValueError(
                f"{source or scenario.name}: sweep: the scenario has no [sweep.vary] table"
            )
        # (the limits of [sweep] runs / seed and of the CLI's --runs, --seed, --chunk-size)
        for name, value, low, high in (
            ("runs", runs, 1, 10_000_000),
            ("seed", seed, 0, None),
            ("chunk_size", chunk_size, 1, 100_000),
        ):
            if value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, int | np.integer):
                raise ValueError(f"{name}: must be a whole number, got {value!r}")
            if value < low or (high is not None and value > high):
                bounds = f"in [{low}, {high}]" if high else f">= {low}"
                raise ValueError(f"{name}: must be {bounds}, got {value}")
        return cls(
            dump_scenario(scenario),
            scenario.sweep.runs if runs is None else runs,
            scenario.sweep.seed if seed is None else seed,
            chunk_size,
        )

    @cached_property
    def scenario(self) -> Scenario:
        """The parsed, validated scenario (parsed once per plan)."""
        return loads_scenario(self.scenario_toml, "<sweep>")

    @property
    def spec(self) -> SweepSpec:
        sc = self.scenario
        if sc.sweep is None:
            raise ValueError("sweep: the scenario has no [sweep] table with [sweep.vary] fields")
        return sc.sweep

    @cached_property
    def base_data(self) -> dict:
        """The scenario as plain (JSON-mode) data without its [sweep], [compare] and [tune]
        tables: what each run's draws are applied to (run_scenario_of copies it)."""
        base = self.scenario.model_dump(mode="json", exclude_none=True)
        for table in _NOT_RUN:  # (a run's validation would check [compare] and [tune] again)
            base.pop(table, None)
        return base

    @cached_property
    def base_reference(self):
        """The reference robot of the scenario (shared by runs that do not vary it)."""
        return self.scenario.setups()[0].reference_samples()

    @cached_property
    def curves(self) -> dict[tuple, ReferenceParams]:
        """The scenario's parsed paths ([reference], [trajectories.NAME]) by key path, for the
        runs to share: a CSV path is read once per sweep, not once per run."""
        sc = self.scenario
        return {
            ("reference",): sc.reference,
            **{("trajectories", k): v for k, v in sc.trajectories.items()},
        }

    @cached_property
    def data_files(self) -> tuple[tuple[str, str], ...]:
        """(file, sha256 of its bytes) of every file the scenario reads (its CSV paths)."""
        files = sorted({c.file for c in self.curves.values() if _is_file_curve(c)})
        return tuple((f, _file_sha256(f)) for f in files)

    @cached_property
    def run_data(self) -> dict:
        """The scenario text's data without the fields no run reads (:data:`RESUME_IGNORES`)."""
        return _without_ignored(tomllib.loads(self.scenario_toml))

    @property
    def fingerprint(self) -> str:
        """What the sweep's results depend on: the scenario (without :data:`RESUME_IGNORES`), the
        contents of its data files, runs, seed, chunk size, the package's code
        (:func:`smctrack.kernel.jitcache.code_hash`) and the code of the registered laws it runs
        (:func:`~smctrack.control.registry.laws_digest`)."""
        from ..control.registry import laws_digest
        from ..kernel.jitcache import code_hash

        files = "|".join(f"{f}={digest}" for f, digest in self.data_files)
        laws = laws_digest(c.kind for c in self.scenario.controllers.values())
        text = json.dumps(self.run_data, sort_keys=True)
        h = hashlib.sha256(
            f"{text}|{self.runs}|{self.seed}|{self.chunk_size}|"
            f"{files}|{code_hash()}{'|' + laws if laws else ''}".encode()
        ).hexdigest()
        return h[:16]

    def chunks(self) -> list[range]:
        return [
            range(i, min(i + self.chunk_size, self.runs))
            for i in range(0, self.runs, self.chunk_size)
        ]

    @cached_property
    def key_paths(self) -> dict[str, list[tuple]]:
        """The concrete key paths of each ``[sweep.vary]`` path in :attr:`base_data`
        (:func:`~smctrack.studies.distributions.field_paths`), looked up once per plan."""
        return {path: field_paths(self.base_data, path) for path in self.spec.vary}

    def run_scenario(self, index: int):
        """The validated Scenario of run ``index`` and its drawn values."""
        return run_scenario_of(
            self.base_data, self.spec, self.seed, index, self.curves, self.key_paths
        )


#: [sweep.vary] paths after which each run needs its own reference robot
_PATH_FIELDS = ("reference", "robot.d", "trajectories", "final_time", "control.period")


def _without_ignored(data: dict) -> dict:
    """Plain scenario data without :data:`RESUME_IGNORES` (a copy)."""
    from ..output.outdir import without_fields

    return without_fields(data, RESUME_IGNORES)


def _first_difference(old: Any, new: Any, path: tuple = ()) -> tuple[tuple, Any, Any] | None:
    """(key path, old value, new value) of the first difference of two plain data trees (a
    missing value is None), else None."""
    if isinstance(old, dict) and isinstance(new, dict):
        for k in dict.fromkeys([*new, *old]):
            hit = _first_difference(old.get(k), new.get(k), (*path, k))
            if hit is not None:
                return hit
        return None
    if isinstance(old, list) and isinstance(new, list) and len(old) == len(new):
        for i, (a, b) in enumerate(zip(old, new, strict=True)):
            hit = _first_difference(a, b, (*path, i))
            if hit is not None:
                return hit
        return None
    return None if old == new else (path, old, new)


def _shown(v: Any) -> str:
    if v is None:
        return "not set"
    if isinstance(v, dict):
        return "a table"
    text = json.dumps(v)
    return text if len(text) <= 60 else text[:57] + "..."


def resume_refusal(plan: SweepPlan, out_dir) -> str | None:
    """Why ``--resume`` of ``plan`` into ``out_dir`` must be refused, naming the first thing that
    differs from the sweep recorded there (``sweep.json``, ``scenario.toml``): a scenario field,
    the data files, runs, seed, chunk size or smctrack code; None when the folder holds no sweep
    of ours to compare with, or the same sweep."""
    from .errors import field_path, oneline

    out = Path(out_dir)
    try:
        old = json.loads(read_regular(out / "sweep.json"))
        old_text = read_regular(out / "scenario.toml").decode()
        old_data = _without_ignored(tomllib.loads(old_text))
    except (OSError, ValueError, RecursionError):
        return None
    if not isinstance(old, dict) or old.get("fingerprint") == plan.fingerprint:
        return None
    from ..kernel.jitcache import code_hash

    why = None
    hit = _first_difference(old_data, plan.run_data)
    if hit is not None:
        keys, was, now = hit
        where = field_path(list(keys))
        if tuple(keys) == ("sweep", "precision"):  # (not set: the default, exact)
            was, now, where = was or "exact", now or "exact", "[sweep] precision (or --precision)"
        why = f"{where}: the sweep there ran with {_shown(was)}, this run has {_shown(now)}"
    else:
        recorded = old.get("data_files")
        files: dict = recorded if isinstance(recorded, dict) else {}
        for f, digest in plan.data_files:
            if f in files and files[f] != digest:
                why = (
                    f"{f}: the file's contents changed (sha256 {str(files[f])[:12]}... there, "
                    f"{digest[:12]}... now)"
                )
                break
    if why is None:
        for key, what, now in (
            ("runs", "--runs or [sweep] runs", plan.runs),
            ("seed", "--seed or [sweep] seed", plan.seed),
            ("chunk_size", "--chunk-size", plan.chunk_size),
            ("code", "the smctrack code", code_hash()),
        ):
            if key in old and old[key] != now:
                why = f"{what}: the sweep there ran with {_shown(old[key])}, this run has "
                why += _shown(now)
                break
    if why is None:  # (e.g. the code of a registered law)
        return None
    return oneline(
        f"{out}: --resume: the folder holds another sweep: {why}; use a new --out, or "
        "--overwrite without --resume to replace it"
    )


def _is_file_curve(curve) -> TypeGuard[CsvPath]:
    return isinstance(curve, CsvPath)


def _file_sha256(path: str) -> str:
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    except OSError as exc:
        raise ValueError(f"{path}: cannot read: {exc.strerror or exc}") from None
    return h.hexdigest()


def run_scenario_of(
    base: dict,
    spec: SweepSpec,
    seed: int,
    index: int,
    curves: dict[tuple, ReferenceParams] | None = None,
    key_paths: dict[str, list[tuple]] | None = None,
):
    """The validated Scenario of run ``index`` and its drawn values.

    ``key_paths``: :func:`field_paths` of ``base`` for every ``[sweep.vary]`` path
    (:attr:`SweepPlan.key_paths`), the same for every run: looked up once, not per run.

    ``curves`` (key path -> parsed path, :attr:`SweepPlan.curves`): the paths that no draw
    changes are shared as they are (a CSV file is not read again); a changed CSV path is read
    again and must hold the same rows as the shared one.
    """
    values = draw_values(spec, seed, index)
    # a copy of the plain data along the paths it changes (the rest shared with ``base``,
    # which nothing writes to): the same tree as a deep copy, in a fraction of its time
    data = dict(base)
    copied = {id(data)}
    touched = set()
    for path, v in values.items():
        for keys in key_paths[path] if key_paths is not None else field_paths(data, path):
            # the value the run uses (an integer field's draw rounded; the scenario's check
            # keeps integer and other fields under separate paths)
            _copy_along(data, keys, copied)
            values[path] = set_field(data, keys, v)
            touched.add(keys[:2] if keys[0] == "trajectories" else keys[:1])
    shared = curves or {}
    for keys, curve in shared.items():
        if keys not in touched:
            _copy_along(data, keys, copied)
            node = data
            for p in keys[:-1]:
                node = node[p]
            node[keys[-1]] = curve
    if data.get("noise") is not None:  # each run its own noise stream
        _copy_along(data, ("noise", "seed"), copied)
        data["noise"]["seed"] = int(run_rng(seed, index, 1).integers(2**62))
    try:
        sc = Scenario.model_validate(data)
    except Exception as exc:
        raise ValueError(
            f"sweep.vary: run {index}: drawn values {values} give an invalid "
            f"scenario: {'; '.join(validation_error_lines(exc))}"
        ) from None
    for keys in touched & set(shared):
        old = shared[keys]
        new = sc.reference if keys == ("reference",) else sc.trajectories[keys[1]]
        if _is_file_curve(old) and _is_file_curve(new) and new._rows != old._rows:
            raise ValueError(f"{'.'.join(keys)}.file: {old.file} changed during the sweep")
    return sc, values


def _copy_along(data: dict, keys: tuple, copied: set[int]) -> None:
    """Replace each container of ``data`` on the way to ``keys`` (not the value itself) by a
    shallow copy, once (``copied``: the ids of the copies made so far), so that a value set at
    ``keys`` leaves the tree ``data`` was copied from as it was."""
    node: Any = data
    for k in keys[:-1]:
        child = node[k]
        if id(child) not in copied:
            child = dict(child) if isinstance(child, dict) else list(child)
            node[k] = child
            copied.add(id(child))
        node = child


def compute_chunk(plan: SweepPlan, indices: Iterable[int]) -> list[dict]:
    """Simulate the runs ``indices`` (every controller) and return one row per run x controller."""
    from ..engine.batch import batch_arrays, rows_to_metrics, run_batch_arrays

    sc0 = plan.scenario
    indices = list(indices)
    scenarios, drawn = [], []
    with phase("draw runs"):
        for i in indices:
            sc, values = plan.run_scenario(i)
            scenarios.append(sc)
            drawn.append(values)
    rows = []
    ref_shared = None
    same_path = (sc0.reference, sc0.robot.d, sc0.final_time, sc0.control.period)
    if all(
        (sc.reference, sc.robot.d, sc.final_time, sc.control.period) == same_path
        for sc in scenarios
    ):
        with phase("reference"):
            ref_shared = plan.base_reference  # the runs share the reference robot: build once
    for label in sc0.controllers:
        with phase("draw runs"):
            setups = [sc.setups([label])[0] for sc in scenarios]
        if sc0.plant.kind == "mujoco":  # no batch kernel: one engine run after another
            from ..engine.batch import mujoco_metrics

            with phase("kernel"):
                metrics = mujoco_metrics(setups, ref_shared)
        else:
            with phase("reference"):  # (the batch arrays; the references unless shared)
                arrays = batch_arrays(setups, ref_shared)
            with phase("kernel"):
                metrics = rows_to_metrics(
                    run_batch_arrays(arrays, precision=plan.spec.kernel_precision)
                )
        for i, values, m in zip(indices, drawn, metrics, strict=True):
            rows.append({"run": i, "controller": label, **values, **m})
    return rows


# --------------------------------------------------------------------------------------------
# files


def _columns(spec: SweepSpec) -> list[str]:
    return ["run", "controller", *sorted(spec.vary), *METRIC_KEYS, "status", "t_stop"]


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


def _chunk_record(plan: SweepPlan, ci: int, runs: range, labels, data: bytes) -> dict:
    return {
        "fingerprint": plan.fingerprint,
        "chunk": ci,
        "runs": [runs.start, runs.stop],
        "controllers": list(labels),
        "rows": len(runs) * len(labels),
        "sha256": hashlib.sha256(data).hexdigest(),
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


def _chunk_problem(
    plan: SweepPlan, chunk_dir: Path, ci: int, runs: range, labels, header: str
) -> str | None:
    """Why chunk ``ci`` cannot be kept (None when it checks out)."""
    path, mpath = _chunk_paths(chunk_dir, ci)
    try:
        data = read_regular(path)  # (a FIFO there must not block: damaged, recomputed)
    except FileNotFoundError:
        return "missing"
    except NotRegularFile:
        return "not a regular file"
    except OSError:
        return "unreadable"
    try:
        record = json.loads(read_regular(mpath))
    except (OSError, ValueError, RecursionError):
        return "no readable manifest"
    if record != _chunk_record(plan, ci, runs, labels, data):
        return "the manifest does not match the sweep or the file's sha256"
    body, problem = _split_chunk(data, header)
    return problem if body is None else _check_keys(body, runs, labels, header.count(",") + 1)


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


def _stream_chunks(plan: SweepPlan, chunk_dir: Path, cols: list[str], labels, sink) -> SweepColumns:
    """Read every chunk in run order into columns, checking it holds exactly its runs x
    controllers; ``sink(bytes)`` gets each chunk's rows (without the header)."""
    header = _header(cols)
    columns = SweepColumns.empty(labels, plan.runs)
    for ci, runs in enumerate(plan.chunks()):
        path, mpath = _chunk_paths(chunk_dir, ci)
        try:
            data = read_regular(path)
        except FileNotFoundError:
            raise SweepIntegrityError(
                f"{path}: missing: runs {runs.start}..{runs.stop - 1} have no results"
            ) from None
        except NotRegularFile:
            raise SweepIntegrityError(
                f"{path}: not a regular file: runs {runs.start}..{runs.stop - 1} have no "
                "results (rerun with --resume)"
            ) from None
        body, problem = _split_chunk(data, header)
        if body is not None:
            problem = _check_keys(body, runs, labels, len(cols))
        if problem or body is None:
            raise SweepIntegrityError(
                f"{path}: {problem}; every (run, controller) must "
                "appear exactly once (rerun with --resume)"
            )
        columns.fill(body, runs, cols)
        sink(data[len(header) + 1 :])
    return columns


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


def run_sweep(
    plan: SweepPlan,
    out_dir,
    resume: bool = False,
    scheduler: str | None = None,
    progress: Callable[[int, int], None] | None = None,
    overwrite: bool = False,
    scheduler_timeout: float = 10.0,
    interrupted: Callable[[], bool] | None = None,
) -> dict:
    """Run (or resume) a sweep into ``out_dir``; returns the summary.

    ``progress(done_runs, total_runs)`` is called after each chunk.  With ``scheduler`` (a Dask
    distributed address, or a ``distributed.Client``) the chunks run on that cluster;
    :class:`SchedulerError` when it does not answer, or has no worker, within
    ``scheduler_timeout`` seconds; :class:`ClusterLost` when it goes away mid-sweep (the
    scheduler's connection lost, or no worker for ``scheduler_timeout`` seconds).  ``out_dir``
    is locked and checked as :func:`smctrack.output.outdir.output_folder` describes: finished
    chunks of the same sweep are kept only with ``resume`` (a folder of another job needs
    ``overwrite``), and only when their manifest and contents check out, else they are
    recomputed: ``summary["chunks"]``,
    ``["kept_chunks"]``, ``["recomputed_chunks"]`` (found bad and redone) and
    ``["computed_chunks"]`` (all chunks simulated by this call) count them.  An interrupt raises
    :class:`SweepInterrupted` once every finished chunk is on disk; so does any other exception
    while ``interrupted()`` is true (the CLI's signal handler had fired: a Ctrl-C that lands in
    numba's compile callbacks is swallowed there, and the compile then fails with a
    ``RuntimeError``).
    """
    from ..output.outdir import claim

    if not scheduler_timeout > 0:
        raise ValueError(f"scheduler_timeout: must be > 0 s, got {scheduler_timeout}")
    plan.spec  # validates  # noqa: B018
    check_sweep_memory(plan, local=scheduler is None)  # before the folder is touched
    if resume:
        check_resume(plan, out_dir)
    with claim(out_dir, "sweep", plan.fingerprint, overwrite=overwrite, resume=resume):
        return _sweep_into(
            plan, Path(out_dir), scheduler, progress, scheduler_timeout, resume, interrupted
        )


def sweep_bytes(plan: SweepPlan, local: bool = True) -> float:
    """The estimated peak of a sweep (docs/outputs.md, "Memory budget"): the aggregation's
    columns of every run x controller and, when the chunks run here (``local``), one chunk's
    runs (their scenarios and setups) with their reference and noise samples."""
    from ..engine.memory import (
        PROCESS_BYTES,
        REFERENCE_DOUBLES,
        SWEEP_CELL_BYTES,
        SWEEP_RUN_BYTES,
        samples_of,
    )

    sc = plan.scenario
    need = PROCESS_BYTES + plan.runs * len(sc.controllers) * SWEEP_CELL_BYTES
    if local:
        chunk = min(plan.chunk_size, plan.runs)
        per_run_ref = any(p.startswith(_PATH_FIELDS) for p in plan.spec.vary)
        doubles = REFERENCE_DOUBLES * (chunk if per_run_ref else 1)
        doubles += 5 * chunk if sc.noise is not None else 0
        need += chunk * SWEEP_RUN_BYTES + 8 * samples_of(sc) * doubles
    return need


def check_sweep_memory(plan: SweepPlan, local: bool = True) -> None:
    """:func:`~smctrack.engine.memory.check_memory` of :func:`sweep_bytes`, naming ``--runs``."""
    from ..engine.memory import ENV_VAR, check_memory

    check_memory(
        sweep_bytes(plan, local),
        f"--runs: {plan.runs} runs x {len(plan.scenario.controllers)} controllers "
        f"(--chunk-size {plan.chunk_size})",
        f"use fewer --runs (or a smaller --chunk-size), or raise {ENV_VAR}",
        verb="need",
    )


def check_resume(plan: SweepPlan, out_dir) -> None:
    """:class:`~smctrack.output.outdir.OutputNotEmpty` naming what differs when ``out_dir`` holds
    another sweep (:func:`resume_refusal`); before the folder is touched."""
    from ..output.outdir import OutputNotEmpty

    why = resume_refusal(plan, out_dir)
    if why is not None:
        raise OutputNotEmpty(why)


def _sweep_into(
    plan: SweepPlan,
    out_dir: Path,
    scheduler,
    progress,
    scheduler_timeout: float,
    resume: bool,
    interrupted: Callable[[], bool] | None,
) -> dict:
    chunk_dir = out_dir / "chunks"
    _write_manifest(plan, out_dir)
    cols = _columns(plan.spec)
    labels = tuple(plan.scenario.controllers)
    header = _header(cols)
    chunks = plan.chunks()
    todo, bad = [], 0
    done_runs = 0
    good: set[int] = set()  # chunks known good on disk (verified, or written by this call)
    checked: set[int] = set()  # chunks whose state on disk is known (good, or found bad)

    def finish(ci: int, rows: list[dict]):
        nonlocal done_runs
        with phase("writing"):
            data = _chunk_bytes(rows, cols, labels)
            path, rpath = _chunk_paths(chunk_dir, ci)
            atomic_write_bytes(path, data)
            atomic_write_json(rpath, _chunk_record(plan, ci, chunks[ci], labels, data))
        done_runs += len(chunks[ci])
        good.add(ci)
        checked.add(ci)
        if progress:
            progress(done_runs, plan.runs)

    try:
        for ci, c in enumerate(chunks):  # without resume every chunk is computed anew
            problem = (
                _chunk_problem(plan, chunk_dir, ci, c, labels, header)
                if resume
                else ("not resuming")
            )
            if problem is None:
                done_runs += len(c)
                good.add(ci)
            else:
                todo.append((ci, c))
                bad += problem not in ("missing", "not resuming")
            if resume:
                checked.add(ci)
        if progress:
            progress(done_runs, plan.runs)
        t0 = time.perf_counter()
        if scheduler is None:
            for ci, c in todo:
                finish(ci, compute_chunk(plan, c))
        elif todo:
            _run_distributed(plan, todo, scheduler, finish, scheduler_timeout)
        elapsed = time.perf_counter() - t0
        with phase("writing"):  # runs.csv from the chunks, the summary
            summary = _aggregate(plan, out_dir, cols, labels)
        summary["elapsed_s"] = elapsed
        summary["runs"] = plan.runs
        summary["precision"] = _precision_ran(plan)
        summary["chunks"] = len(chunks)
        summary["kept_chunks"] = len(chunks) - len(todo)
        summary["recomputed_chunks"] = bad
        summary["computed_chunks"] = len(todo)
        atomic_write_json(out_dir / "summary.json", summary)
        atomic_write_text(out_dir / "summary.md", summary_markdown(summary))
    except SweepInterrupted:
        raise
    except (KeyboardInterrupt, Exception) as exc:

        def kept() -> int:
            # what a later --resume keeps: also the chunks of an earlier run of this sweep that
            # a rerun without --resume had not written again yet (verified the same way; only
            # the chunk files on disk: checking each of 39,063 chunks of --runs 1e7 for its
            # file took seconds after the Ctrl-C)
            on_disk = _chunks_on_disk(chunk_dir)
            return len(good) + sum(
                _chunk_problem(plan, chunk_dir, ci, chunks[ci], labels, header) is None
                for ci in sorted(on_disk - checked)
                if ci < len(chunks)
            )

        if not isinstance(exc, KeyboardInterrupt) and not (interrupted and interrupted()):
            if isinstance(exc, ClusterLost):
                raise ClusterLost(
                    f"{exc}; kept {kept()} of {len(chunks)} chunks; rerun with --resume to "
                    "finish (on another cluster, or without --scheduler)"
                ) from None
            raise
        raise SweepInterrupted(kept(), len(chunks)) from None
    return summary


def _precision_ran(plan: SweepPlan) -> str:
    """The batch kernel's precision the runs use ("exact" on the MuJoCo plant, which has none)."""
    if plan.scenario.plant.kind != "reduced":
        return "exact"
    return plan.spec.kernel_precision


def _write_manifest(plan: SweepPlan, out_dir: Path) -> None:
    """sweep.json (what the results depend on) and scenario.toml; creates ``chunks/``."""
    from ..kernel.jitcache import code_hash

    manifest = {
        "fingerprint": plan.fingerprint,
        "runs": plan.runs,
        "seed": plan.seed,
        "chunk_size": plan.chunk_size,
        "vary": sorted(plan.spec.vary),
        "data_files": dict(plan.data_files),
        "code": code_hash(),
        "precision": _precision_ran(plan),
    }
    makedirs(out_dir / "chunks")
    atomic_write_json(out_dir / "sweep.json", manifest)
    atomic_write_text(out_dir / "scenario.toml", plan.scenario_toml)


def _aggregate(plan: SweepPlan, out_dir: Path, cols: list[str], labels) -> dict:
    """runs.csv (streamed from the chunk files) and the summary (from column arrays)."""
    with atomic_open(out_dir / "runs.csv") as fh:
        fh.write((_header(cols) + "\n").encode())
        columns = _stream_chunks(plan, out_dir / "chunks", cols, labels, fh.write)
    tables.csv_to_parquet(  # None without pyarrow
        out_dir / "runs.csv", out_dir / "runs.parquet", units=vary_units(plan.scenario)
    )
    summary = summarize_columns(columns)
    summary["worst"] = worst_of_columns(columns)
    return summary


_UNIT = re.compile(r"\[([^\]]+)\]")


def field_unit(scenario: Scenario, path: str) -> str | None:
    """The unit of the scenario field at the dotted ``path`` (as in ``[sweep.vary]``) where the
    schema documents one: ``[unit]`` in the field's description; ``1`` for the factors of
    ``[uncertainty]``; a pulse's amplitude in N on channel u, else N m; None otherwise."""
    from ..model.disturbance import Pulse
    from ..model.robot import Uncertainty

    *head, name = path.split(".")
    obj: Any = scenario
    try:
        for part in head:
            if isinstance(obj, list | tuple):
                obj = obj[int(part)]
            elif isinstance(obj, dict):
                obj = obj[part]
            else:
                obj = getattr(obj, part)
    except (AttributeError, IndexError, KeyError, ValueError):
        return None
    if isinstance(obj, Uncertainty):
        return "1"
    if isinstance(obj, Pulse) and name == "amplitude":
        return "N" if obj.channel == "u" else "N m"
    field = getattr(type(obj), "model_fields", {}).get(name)
    found = _UNIT.search((field.description or "") if field is not None else "")
    return found.group(1) if found else None


def vary_units(scenario: Scenario) -> dict[str, str]:
    """The units of the drawn-parameter columns of ``scenario``'s runs.csv (those of its
    ``[sweep.vary]`` paths that the schema documents, :func:`field_unit`)."""
    if scenario.sweep is None:
        return {}
    units = {p: field_unit(scenario, p) for p in scenario.sweep.vary}
    return {p: u for p, u in units.items() if u is not None}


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


def worst_run_results(plan: SweepPlan, worst: dict[str, int | None]) -> dict:
    """Re-simulate each controller's worst run with full signals (for its figure)."""
    from ..engine.simulate import simulate

    out = {}
    for label, idx in worst.items():
        if idx is None:
            continue
        sc, _ = plan.run_scenario(idx)
        out[label] = (idx, simulate(sc.setups([label])[0]))
    return out


def connect_scheduler(address: str, timeout: float = 10.0):
    """A ``distributed.Client`` of the Dask scheduler at ``address`` with at least one worker.

    :class:`SchedulerError` (one line) when nothing answers within ``timeout`` seconds, when what
    answers is not a Dask scheduler, or when no worker joins within ``timeout``.  The connection
    is made in a thread with a hard deadline: a server that accepts the connection and then stays
    silent cannot hang the sweep.
    """
    import threading

    try:
        from distributed import Client
    except ImportError:
        raise ImportError(
            "--scheduler needs Dask distributed: pip install 'smctrack[distributed]'"
        ) from None
    got: dict[str, Any] = {}

    def connect():
        try:
            got["client"] = Client(address, timeout=timeout)
        except BaseException as exc:  # noqa: BLE001 - reported to the caller below
            got["error"] = exc

    thread = threading.Thread(target=connect, name="smctrack-dask-connect", daemon=True)
    thread.start()
    thread.join(timeout + 5.0)
    err = got.get("error")
    if "client" not in got:
        if err is None or isinstance(err, OSError | TimeoutError):
            raise SchedulerError(
                f"cannot connect to the Dask scheduler {address} within {timeout:g} s"
            ) from None
        raise SchedulerError(
            f"{address} does not answer as a Dask scheduler ({type(err).__name__})"
        ) from None
    client = got["client"]
    try:
        client.wait_for_workers(1, timeout=timeout)
    except TimeoutError:
        client.close()
        raise SchedulerError(
            f"the Dask scheduler {address} has no workers (none joined within {timeout:g} s)"
        ) from None
    return client


def _run_distributed(plan: SweepPlan, todo, scheduler, finish, timeout: float) -> None:
    from distributed import Client

    own = not isinstance(scheduler, Client)
    if own:
        client = connect_scheduler(scheduler, timeout)
    else:
        client = scheduler
        try:
            client.wait_for_workers(1, timeout=timeout)
        except TimeoutError:
            addr = client.scheduler.address if client.scheduler is not None else "?"
            raise SchedulerError(
                f"the Dask scheduler {addr} has no workers (none joined within {timeout:g} s)"
            ) from None
    futures = {}
    try:
        with _quiet_cluster():
            futures = {
                client.submit(compute_chunk, plan, list(c), pure=False): ci for ci, c in todo
            }
            try:
                _gather_chunks(client, futures, finish, timeout)
            except (OSError, RuntimeError, CancelledError) as exc:
                from distributed.comm import CommClosedError

                lost = isinstance(exc, CommClosedError | CancelledError)
                if isinstance(exc, ClusterLost) or not (lost or client.status != "running"):
                    raise  # (a chunk's own error, or the sweep's)
                raise ClusterLost(
                    f"lost the connection to the Dask scheduler {_scheduler_address(client)} "
                    "mid-sweep"
                ) from None
    finally:
        if futures and client.status == "running":
            with _quiet_cluster(), contextlib.suppress(Exception):  # (the cluster may be gone)
                client.cancel(list(futures))
        if own:
            close_client(client, timeout)


def close_client(client, timeout: float) -> None:
    """Close a ``distributed.Client`` within about ``timeout`` seconds, quietly (its scheduler
    may be gone)."""
    with _quiet_cluster(), contextlib.suppress(Exception):
        client.close(timeout=timeout)


def _gather_chunks(client, futures: dict, finish, timeout: float) -> None:
    """``finish(chunk, rows)`` for each future as it completes.  Dask waits for a worker
    forever: :class:`ClusterLost` when none is left for ``timeout`` seconds, or a chunk killed
    every worker that ran it; a lost scheduler raises Dask's errors (``CancelledError``,
    ``CommClosedError``), which :func:`_run_distributed` reports as :class:`ClusterLost`."""
    from distributed import wait
    from distributed.scheduler import KilledWorker

    addr = _scheduler_address(client)
    pending = set(futures)
    alone_since: float | None = None
    while pending:
        try:
            done, pending = wait(pending, timeout=CLUSTER_POLL_S, return_when="FIRST_COMPLETED")
        except TimeoutError:
            done = set()
        finished = 0
        # (bounded: a finished chunk's rows die with the worker that holds them, and Dask
        # then waits for a worker to compute the chunk again)
        deadline = time.monotonic() + max(CLUSTER_POLL_S, min(timeout, 5.0))
        for fut in done:
            try:
                rows = fut.result(timeout=max(0.05, deadline - time.monotonic()))
            except TimeoutError:
                pending.add(fut)
                continue
            except KilledWorker:
                raise ClusterLost(
                    f"chunk {futures[fut]}: every Dask worker that ran it died ({addr})"
                ) from None
            finish(futures[fut], rows)
            finished += 1
        if finished or not pending:
            alone_since = None
            continue
        if client.status != "running":
            raise CancelledError("scheduler-connection-lost")
        now = time.monotonic()
        alone_since = None if client.nthreads() else (alone_since or now)
        if alone_since is not None and now - alone_since >= timeout:
            raise ClusterLost(
                f"the Dask scheduler {addr} has had no worker for {timeout:g} s "
                "(--scheduler-timeout)"
            )


class _DaskTaskNoise:
    """Drops asyncio's "Task exception was never retrieved" records of Dask's own tasks (an
    ``AllExit`` of a gather whose worker died), which Python logs when it collects the task,
    possibly after the sweep has ended."""

    def filter(self, record) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        return not (exc is not None and type(exc).__module__.startswith("distributed"))


def _scheduler_address(client) -> str:
    return client.scheduler.address if client.scheduler is not None else "?"


@contextlib.contextmanager
def _quiet_cluster():
    """Dask's and asyncio's log records (a worker or scheduler that dies mid-sweep prints
    reconnection attempts and "Task exception was never retrieved" tracebacks) are dropped
    while the sweep talks to the cluster, and after it if it failed: :class:`ClusterLost` says
    it in one line."""
    import logging

    roots = ("distributed", "asyncio", "tornado")
    names = [n for n in logging.root.manager.loggerDict if n.split(".", 1)[0] in roots]
    loggers = [logging.getLogger(n) for n in {*roots, *names}]  # (each may set its own level)
    levels = [lg.level for lg in loggers]
    aio = logging.getLogger("asyncio")
    if not any(isinstance(f, _DaskTaskNoise) for f in aio.filters):
        aio.addFilter(_DaskTaskNoise())  # (kept: the task may be collected after the sweep)
    for lg in loggers:
        lg.setLevel(logging.CRITICAL + 1)
    yield  # (after a failure they stay quiet: the client's threads still log the lost
    # connection, "Batched Comm Closed" with a traceback, after the sweep has given up)
    for lg, level in zip(loggers, levels, strict=True):
        lg.setLevel(level)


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

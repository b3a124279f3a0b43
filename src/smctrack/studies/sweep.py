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

The plan is :mod:`.sweep_plan`, the chunks on a Dask cluster :mod:`.sweep_cluster`, the CSV,
columns and summary files :mod:`smctrack.output.sweep_files` (their names are importable from
here too); this module runs the chunks, checks them and resumes.
"""

from __future__ import annotations

import hashlib
import json
import re
import time
import tomllib
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from ..engine.metrics import METRIC_KEYS
from ..engine.profiling import phase
from ..output import tables
from ..output.io import (
    NotRegularFile,
    atomic_open,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    makedirs,
    read_regular,
)
from ..output.sweep_files import (  # noqa: F401  (re-exported: the sweep's files)
    STATUSES,
    SweepColumns,
    SweepIntegrityError,
    _check_keys,
    _chunk_bytes,
    _chunk_paths,
    _chunks_on_disk,
    _header,
    _parse_rows,
    _rows_to_csv,
    _split_chunk,
    read_columns,
    read_rows,
    summarize,
    summarize_columns,
    summary_markdown,
    worst_of_columns,
    worst_runs,
)
from .distributions import Distribution, SweepSpec, draw_values, run_rng
from .scenario import Scenario
from .sweep_cluster import (  # noqa: F401  (re-exported: the sweep on a Dask cluster)
    CLUSTER_POLL_S,
    ClusterLost,
    SchedulerError,
    _run_distributed,
    close_client,
    connect_scheduler,
)
from .sweep_plan import (  # noqa: F401  (re-exported: the sweep's plan)
    _PATH_FIELDS,
    RESUME_IGNORES,
    SweepPlan,
    _copy_along,
    _without_ignored,
    run_scenario_of,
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


class SweepInterrupted(KeyboardInterrupt):
    """The sweep was interrupted; every finished chunk is on disk (``--resume`` keeps them):
    ``done_chunks`` counts the chunks a ``--resume`` would keep."""

    def __init__(self, done_chunks: int, total_chunks: int):
        super().__init__(f"sweep interrupted: {done_chunks} of {total_chunks} chunks on disk")
        self.done_chunks = done_chunks
        self.total_chunks = total_chunks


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


def _chunk_record(plan: SweepPlan, ci: int, runs: range, labels, data: bytes) -> dict:
    return {
        "fingerprint": plan.fingerprint,
        "chunk": ci,
        "runs": [runs.start, runs.stop],
        "controllers": list(labels),
        "rows": len(runs) * len(labels),
        "sha256": hashlib.sha256(data).hexdigest(),
    }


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
            _run_distributed(plan, todo, scheduler, finish, scheduler_timeout, compute_chunk)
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

"""Monte-Carlo sweeps: distributions over scenario fields, many runs, streamed to disk.

A scenario's ``[sweep.vary]`` table maps a dotted field path (``uncertainty.m_c``,
``disturbance.pulses.0.amplitude``, ``controllers.*.kappa`` for every controller) to a
distribution.  Run i draws its values from ``Generator(PCG64(SeedSequence(seed, spawn_key=(i,))))``
in sorted path order, so run i's values depend on (seed, i) only: same seed, same bits, whatever
the chunking or the number of workers.  Every controller of the scenario runs on the same draws.

Runs are grouped in chunks; each chunk is simulated with the compiled batch kernel (one call per
controller) and written atomically to ``chunks/chunk_NNNNNN.csv`` as soon as it is done, so an
interrupted sweep loses at most the chunks in flight and ``resume`` skips the finished ones.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from .io import atomic_write_json, atomic_write_text
from .metrics import METRIC_KEYS

__all__ = ["Distribution", "SweepSpec", "SweepPlan", "run_sweep", "summarize", "draw_values"]


class Distribution(BaseModel):
    """uniform(low, high), normal(mean, std) or choice(values)."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    dist: Literal["uniform", "normal", "choice"]
    low: float | None = Field(None, allow_inf_nan=False)
    high: float | None = Field(None, allow_inf_nan=False)
    mean: float | None = Field(None, allow_inf_nan=False)
    std: float | None = Field(None, ge=0, allow_inf_nan=False)
    values: tuple[float, ...] | None = None

    @model_validator(mode="after")
    def _params(self):
        need = {"uniform": ("low", "high"), "normal": ("mean", "std"), "choice": ("values",)}
        for k in need[self.dist]:
            if getattr(self, k) is None:
                raise ValueError(f"{k}: required for dist = '{self.dist}'")
        others = {"low", "high", "mean", "std", "values"} - set(need[self.dist])
        for k in sorted(others):
            if getattr(self, k) is not None:
                raise ValueError(f"{k}: not a parameter of dist = '{self.dist}'")
        if self.dist == "uniform" and not self.low <= self.high:
            raise ValueError(f"low, high: need low <= high, got {self.low} > {self.high}")
        if self.dist == "choice" and (not self.values or not all(map(math.isfinite,
                                                                     self.values))):
            raise ValueError("values: need at least one finite number")
        return self

    def draw(self, rng: np.random.Generator) -> float:
        if self.dist == "uniform":
            return float(rng.uniform(self.low, self.high))
        if self.dist == "normal":
            return float(rng.normal(self.mean, self.std))
        return float(self.values[int(rng.integers(len(self.values)))])


class SweepSpec(BaseModel):
    """The ``[sweep]`` table of a scenario."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    vary: dict[str, Distribution] = Field(min_length=1)
    runs: int = Field(100, ge=1, le=10_000_000, description="default number of runs")
    seed: int = Field(0, ge=0, description="default root seed")


# --------------------------------------------------------------------------------------------
# applying draws to a scenario


def _expand(data: dict, path: str) -> list[tuple]:
    """Concrete key paths matched by a dotted path (``*`` matches every key of a table)."""
    out = [()]
    for part in path.split("."):
        nxt = []
        for prefix in out:
            node = data
            for p in prefix:
                node = node[p]
            if part == "*":
                if not isinstance(node, dict):
                    raise ValueError(f"sweep.vary.{path}: '*' must stand for the keys of a table")
                nxt += [(*prefix, k) for k in node]
            elif isinstance(node, dict) and part in node:
                nxt.append((*prefix, part))
            elif isinstance(node, list | tuple) and part.isdigit() and int(part) < len(node):
                nxt.append((*prefix, int(part)))
            else:
                raise ValueError(f"sweep.vary.{path}: no such field in the scenario")
        out = nxt
    for keys in out:
        node = data
        for p in keys:
            node = node[p]
        if isinstance(node, bool) or not isinstance(node, int | float):
            raise ValueError(f"sweep.vary.{path}: field is not a number")
    return out


def _set(data: dict, keys: tuple, value: float) -> None:
    node = data
    for p in keys[:-1]:
        node = node[p]
    old = node[keys[-1]]
    node[keys[-1]] = int(round(value)) if isinstance(old, int) else float(value)


def run_rng(seed: int, index: int, stream: int = 0) -> np.random.Generator:
    """Generator of run ``index`` (stream 0: drawn values; 1: measurement noise)."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed,
                                                                      spawn_key=(index, stream))))


def draw_values(spec: SweepSpec, seed: int, index: int) -> dict[str, float]:
    rng = run_rng(seed, index)
    return {path: spec.vary[path].draw(rng) for path in sorted(spec.vary)}


@dataclass(frozen=True)
class SweepPlan:
    """A validated sweep: base scenario (as a dict), spec, runs, seed."""

    scenario_toml: str
    runs: int
    seed: int
    chunk_size: int = 256  # runs per chunk file: 16 SoA blocks of 16, an even split over cores

    @cached_property
    def scenario(self):
        """The parsed, validated scenario (parsed once per plan)."""
        from .scenario import loads_scenario

        return loads_scenario(self.scenario_toml, "<sweep>")

    @property
    def spec(self) -> SweepSpec:
        sc = self.scenario
        if sc.sweep is None:
            raise ValueError("sweep: the scenario has no [sweep] table with [sweep.vary] fields")
        return sc.sweep

    @cached_property
    def base_data(self) -> dict:
        """The scenario as plain (JSON-mode) data without its [sweep] table: what each run's
        draws are applied to (run_scenario_of copies it)."""
        base = self.scenario.model_dump(mode="json", exclude_none=True)
        base.pop("sweep", None)
        return base

    @cached_property
    def base_reference(self):
        """The reference robot of the scenario (shared by runs that do not vary it)."""
        return self.scenario.setups()[0].reference_samples()

    @property
    def fingerprint(self) -> str:
        h = hashlib.sha256(f"{self.scenario_toml}|{self.runs}|{self.seed}|{self.chunk_size}"
                           .encode()).hexdigest()
        return h[:16]

    def chunks(self) -> list[range]:
        return [range(i, min(i + self.chunk_size, self.runs))
                for i in range(0, self.runs, self.chunk_size)]


def run_scenario_of(base: dict, spec: SweepSpec, seed: int, index: int):
    """The validated Scenario of run ``index`` and its drawn values."""
    from .scenario import Scenario, validation_error_lines

    values = draw_values(spec, seed, index)
    data = json.loads(json.dumps(base))  # deep copy of plain data
    for path, v in values.items():
        for keys in _expand(data, path):
            _set(data, keys, v)
    if data.get("noise") is not None:  # each run its own noise stream
        data["noise"]["seed"] = int(run_rng(seed, index, 1).integers(2**62))
    try:
        sc = Scenario.model_validate(data)
    except Exception as exc:
        raise ValueError(f"sweep run {index}: drawn values {values} give an invalid "
                         f"scenario: {'; '.join(validation_error_lines(exc))}") from None
    return sc, values


def compute_chunk(plan: SweepPlan, indices: Iterable[int]) -> list[dict]:
    """Simulate the runs ``indices`` (every controller) and return one row per run x controller."""
    from .batch import batch_arrays, rows_to_metrics, run_batch_arrays

    sc0 = plan.scenario
    spec = plan.spec
    indices = list(indices)
    scenarios, drawn = [], []
    for i in indices:
        sc, values = run_scenario_of(plan.base_data, spec, plan.seed, i)
        scenarios.append(sc)
        drawn.append(values)
    rows = []
    ref_shared = None
    same_path = (sc0.reference, sc0.robot.d, sc0.final_time, sc0.control.period)
    if all((sc.reference, sc.robot.d, sc.final_time, sc.control.period) == same_path
           for sc in scenarios):
        ref_shared = plan.base_reference  # the runs share the reference robot: build it once
    for label in sc0.controllers:
        setups = [sc.setups([label])[0] for sc in scenarios]
        arrays = batch_arrays(setups, ref_shared)
        metrics = rows_to_metrics(run_batch_arrays(arrays))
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
        w.writerow({k: ("" if r.get(k) is None else (repr(r[k]) if isinstance(r[k], float)
                                                     else r[k])) for k in cols})
    return buf.getvalue()


def read_rows(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        for k, v in r.items():
            if k in ("controller", "status"):
                continue
            r[k] = None if v == "" else (int(v) if k == "run" else float(v))
    return rows


def run_sweep(plan: SweepPlan, out_dir, resume: bool = False, scheduler: str | None = None,
              progress: Callable[[int, int], None] | None = None) -> dict:
    """Run (or resume) a sweep into ``out_dir``; returns the summary.

    ``progress(done_runs, total_runs)`` is called after each chunk.  With ``scheduler`` (a Dask
    distributed address, or a ``distributed.Client``) the chunks run on that cluster.
    """
    out_dir = Path(out_dir)
    chunk_dir = out_dir / "chunks"
    spec = plan.spec  # validates
    manifest = {"fingerprint": plan.fingerprint, "runs": plan.runs, "seed": plan.seed,
                "chunk_size": plan.chunk_size, "vary": sorted(spec.vary)}
    mpath = out_dir / "sweep.json"
    if mpath.exists():
        old = json.loads(mpath.read_text())
        if old.get("fingerprint") != plan.fingerprint:
            if resume:
                raise ValueError(f"--resume: {out_dir} holds a different sweep (scenario, runs, "
                                 "seed or chunk size changed); use a new --out")
            for f in chunk_dir.glob("chunk_*.csv"):
                f.unlink()
    elif not resume:
        for f in chunk_dir.glob("chunk_*.csv"):
            f.unlink()
    chunk_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(mpath, manifest)
    atomic_write_text(out_dir / "scenario.toml", plan.scenario_toml)
    cols = _columns(spec)
    chunks = plan.chunks()
    todo = [(ci, c) for ci, c in enumerate(chunks)
            if not (chunk_dir / f"chunk_{ci:06d}.csv").exists()]
    done_runs = plan.runs - sum(len(c) for _, c in todo)
    if progress:
        progress(done_runs, plan.runs)

    def finish(ci: int, rows: list[dict]):
        nonlocal done_runs
        atomic_write_text(chunk_dir / f"chunk_{ci:06d}.csv", _rows_to_csv(rows, cols))
        done_runs += len(chunks[ci])
        if progress:
            progress(done_runs, plan.runs)

    t0 = time.perf_counter()
    if scheduler is None:
        for ci, c in todo:
            finish(ci, compute_chunk(plan, c))
    else:
        _run_distributed(plan, todo, scheduler, finish)
    elapsed = time.perf_counter() - t0
    rows = []
    for ci in range(len(chunks)):
        rows += read_rows(chunk_dir / f"chunk_{ci:06d}.csv")
    order = {label: i for i, label in enumerate(plan.scenario.controllers)}
    rows.sort(key=lambda r: (r["run"], order[r["controller"]]))
    atomic_write_text(out_dir / "runs.csv", _rows_to_csv(rows, cols))
    summary = summarize(rows)
    summary["elapsed_s"] = elapsed
    summary["runs"] = plan.runs
    summary["worst"] = worst_runs(rows)
    atomic_write_json(out_dir / "summary.json", summary)
    atomic_write_text(out_dir / "summary.md", summary_markdown(summary))
    return summary


def worst_runs(rows: list[dict], key: str = "rms_position_error") -> dict[str, int | None]:
    """Per controller, the run with the largest ``key`` (a diverged run counts as worst)."""
    worst: dict[str, int | None] = {}
    for label in dict.fromkeys(r["controller"] for r in rows):
        rs = [r for r in rows if r["controller"] == label]
        div = [r for r in rs if r["status"] == "diverged"]
        if div:
            worst[label] = div[0]["run"]
        else:
            worst[label] = max(rs, key=lambda r: r[key])["run"] if rs else None
    return worst


def worst_run_results(plan: SweepPlan, worst: dict[str, int | None]) -> dict:
    """Re-simulate each controller's worst run with full signals (for its figure)."""
    from .simulate import simulate

    out = {}
    for label, idx in worst.items():
        if idx is None:
            continue
        sc, _ = run_scenario_of(plan.base_data, plan.spec, plan.seed, idx)
        out[label] = (idx, simulate(sc.setups([label])[0]))
    return out


def _run_distributed(plan: SweepPlan, todo, scheduler, finish) -> None:
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise ImportError("--scheduler needs Dask distributed: pip install "
                          "'smctrack[distributed]'") from None
    client = scheduler if isinstance(scheduler, Client) else Client(scheduler)
    try:
        futures = {client.submit(compute_chunk, plan, list(c), pure=False): ci
                   for ci, c in todo}
        for fut in as_completed(futures):
            finish(futures[fut], fut.result())
    finally:
        if not isinstance(scheduler, Client):
            client.close()


def summarize(rows: list[dict]) -> dict:
    """mean, p5, p50, p95 of every metric per controller, and the status counts."""
    out: dict = {"controllers": {}}
    for label in dict.fromkeys(r["controller"] for r in rows):
        rs = [r for r in rows if r["controller"] == label]
        entry = {"status": {s: sum(r["status"] == s for r in rs)
                            for s in ("ok", "saturated", "diverged")}}
        for k in METRIC_KEYS:
            vals = np.array([r[k] for r in rs if r[k] is not None], dtype=float)
            if vals.size == 0:
                entry[k] = None
                continue
            p5, p50, p95 = np.percentile(vals, [5, 50, 95])
            entry[k] = {"mean": float(vals.mean()), "p5": float(p5), "p50": float(p50),
                        "p95": float(p95)}
        out["controllers"][label] = entry
    return out


def summary_markdown(summary: dict) -> str:
    lines = [f"# Sweep summary ({summary.get('runs', '?')} runs)", ""]
    for label, e in summary["controllers"].items():
        st = e["status"]
        lines += [f"## {label}", "",
                  f"status: {st['ok']} ok, {st['saturated']} saturated, {st['diverged']} diverged",
                  "", "| metric | mean | p5 | p50 | p95 |", "|---|---|---|---|---|"]
        for k in METRIC_KEYS:
            v = e[k]
            if v is None:
                lines.append(f"| {k} | n/a | n/a | n/a | n/a |")
            else:
                lines.append(f"| {k} | {v['mean']:.4g} | {v['p5']:.4g} | {v['p50']:.4g} | "
                             f"{v['p95']:.4g} |")
        lines.append("")
    return "\n".join(lines)

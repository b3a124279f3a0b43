"""A sweep's plan (:class:`SweepPlan`): the validated scenario, runs, seed and chunk size, what
its results depend on (the fingerprint), and the scenario of run i with its drawn values
(:func:`run_scenario_of`: the values depend on (seed, i) only).  Runs nothing; the sweep itself
is :mod:`smctrack.studies.sweep`."""

from __future__ import annotations

import hashlib
import json
import tomllib
from dataclasses import dataclass
from functools import cached_property
from typing import Any, TypeGuard

import numpy as np

from ..model.reference import CsvPath
from .distributions import SweepSpec, draw_values, field_paths, run_rng, set_field
from .scenario import (
    ReferenceParams,
    Scenario,
    dump_scenario,
    loads_scenario,
    validation_error_lines,
)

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
        return {path: field_paths(self.base_data, path, Scenario) for path in self.spec.vary}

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
        keys_of = key_paths[path] if key_paths is not None else field_paths(data, path, Scenario)
        for keys in keys_of:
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

"""The ``[sweep]`` table of a scenario: distributions over its fields, and how a run draws them.

Schema (:class:`Distribution`, :class:`SweepSpec`, used by :class:`smctrack.Scenario`) and the
draws of run i (:func:`draw_values` from :func:`run_rng`, applied to plain scenario data with
:func:`field_paths` / :func:`set_field`), without the machinery that runs a sweep
(:mod:`.sweep`), so that the scenario schema and the sweep both import it.
"""

from __future__ import annotations

import math
import typing
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = [
    "Distribution",
    "SweepSpec",
    "field_paths",
    "set_field",
    "field_kinds",
    "whole_number_problem",
    "run_rng",
    "draw_values",
]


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
        if self.dist == "uniform":
            assert self.low is not None and self.high is not None  # checked above
            if not self.low <= self.high:
                raise ValueError(f"low, high: need low <= high, got {self.low} > {self.high}")
        if self.dist == "choice" and (not self.values or not all(map(math.isfinite, self.values))):
            raise ValueError("values: need at least one finite number")
        return self

    def draw(self, rng: np.random.Generator) -> float:
        # the validator has checked that the parameters of ``dist`` are set
        if self.dist == "uniform":
            assert self.low is not None and self.high is not None
            return float(rng.uniform(self.low, self.high))
        if self.dist == "normal":
            assert self.mean is not None and self.std is not None
            return float(rng.normal(self.mean, self.std))
        assert self.values is not None
        return float(self.values[int(rng.integers(len(self.values)))])


class SweepSpec(BaseModel):
    """The ``[sweep]`` table of a scenario."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    vary: dict[str, Distribution] = Field(min_length=1)
    runs: int = Field(100, ge=1, le=10_000_000, description="default number of runs")
    seed: int = Field(0, ge=0, description="default root seed")
    # None is "exact" and is left out of the scenario text (sweep fingerprints, tune identities)
    precision: Literal["exact", "fast"] | None = Field(
        None, description="batch kernel: exact (<= 1 ulp, default) or fast-math (docs/results.md)"
    )

    @property
    def kernel_precision(self) -> str:
        """The batch kernel's precision: ``precision``, "exact" when unset."""
        return self.precision or "exact"


def _optional_number(annotation: Any) -> type | None:
    """``int`` or ``float`` where ``annotation`` is ``int | None`` or ``float | None``."""
    args = typing.get_args(annotation)
    rest = [a for a in args if a is not type(None)]
    if len(rest) < len(args) and len(rest) == 1 and rest[0] in (int, float):
        return rest[0]
    return None


def _table_model(annotation: Any) -> type[BaseModel] | None:
    """The model class of a table field of one kind (``Model`` or ``Model | None``), else None
    (a union of several kinds of table is not one schema)."""
    args = typing.get_args(annotation) or (annotation,)
    models = [a for a in args if isinstance(a, type) and issubclass(a, BaseModel)]
    rest = [a for a in args if a is not type(None) and a not in models]
    return models[0] if len(models) == 1 and not rest else None


def _off_by_default(model: type[BaseModel]) -> bool:
    """Whether a table of ``model`` left out of a scenario means the same as the table at its
    defaults: its defaults are off (an ``on`` property that is False, as ``[sensing]`` and
    ``[actuation]`` have; not ``[motor]``, whose absence means no motor)."""
    try:
        return getattr(model(), "on", None) is False
    except ValueError:  # (a model without defaults for every field)
        return False


def _unset_field(node: dict, part: str, schema: type[BaseModel] | None) -> Any:
    """Where ``schema`` (the model of the table ``node``) declares ``part`` and ``node`` leaves
    it out (or holds None: unset), add it to ``node`` for a draw to set and return what was
    added: an empty table for a table that is off by default (:func:`_off_by_default`), 0 or
    0.0 for an optional number (``int | None``, ``float | None``, by its type), the default of
    a number with one (the fields of a table added here); None otherwise."""
    field = schema.model_fields.get(part) if schema is not None else None
    if field is None or node.get(part) is not None:
        return None
    model = _table_model(field.annotation)
    if model is not None:
        if not _off_by_default(model):
            return None
        node[part] = {}
    elif (number := _optional_number(field.annotation)) is not None:
        node[part] = number(0)
    elif isinstance(field.default, int | float) and not isinstance(field.default, bool):
        node[part] = field.default
    return node.get(part)


def _child_schema(schema: type[BaseModel] | None, part: Any) -> type[BaseModel] | None:
    field = schema.model_fields.get(part) if schema is not None and isinstance(part, str) else None
    return _table_model(field.annotation) if field is not None else None


def field_paths(data: dict, path: str, schema: type[BaseModel] | None = None) -> list[tuple]:
    """Concrete key paths matched by a dotted path (``*`` matches every key of a table).

    ``schema`` (the model of ``data``, e.g. :class:`smctrack.Scenario`): a field that the data
    leaves unset is still a field, added to ``data`` for the draw or override to set
    (:func:`_unset_field`): an optional number (``sensing.encoder_cpr`` None: left out of the
    data) as 0 or 0.0 of its type, so that an integer field stays an integer, and a table that
    is off by default (``[sensing]``, ``[actuation]`` absent) with its fields' defaults."""
    out: list[tuple] = [()]
    models: dict[tuple, type[BaseModel] | None] = {(): schema}
    for part in path.split("."):
        nxt: list[tuple] = []
        for prefix in out:
            node: Any = data
            for p in prefix:
                node = node[p]
            model = models.get(prefix)
            if part == "*":
                if not isinstance(node, dict):
                    raise ValueError(f"sweep.vary.{path}: '*' must stand for the keys of a table")
                nxt += [(*prefix, k) for k in node]
            elif isinstance(node, dict) and (
                _unset_field(node, part, model) is not None or part in node
            ):
                nxt.append((*prefix, part))
                models[(*prefix, part)] = _child_schema(model, part)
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


def _node(data: dict, keys: tuple) -> Any:
    node: Any = data
    for p in keys:
        node = node[p]
    return node


def set_field(data: dict, keys: tuple, value: float) -> float:
    """Set the number at ``keys`` (as :func:`field_paths` gives) to ``value``, rounded for an
    integer field; returns the value set (what the run uses)."""
    node = _node(data, keys[:-1])
    old = node[keys[-1]]
    node[keys[-1]] = int(round(value)) if isinstance(old, int) else float(value)
    return node[keys[-1]]


def field_kinds(data: dict, keys: list[tuple]) -> set[str]:
    """``"integer"`` and / or ``"number"``: the kinds of the fields at ``keys`` (as
    :func:`field_paths` gives them)."""
    return {"integer" if isinstance(_node(data, k), int) else "number" for k in keys}


def whole_number_problem(data: dict, keys: list[tuple], value: float) -> str | None:
    """The message when ``value`` is not a whole number and a field at ``keys`` is an integer
    (it would be rounded: the run would not use the value given), else None."""
    if "integer" in field_kinds(data, keys) and not float(value).is_integer():
        return f"must be a whole number, the field is an integer (got {value!r})"
    return None


def run_rng(seed: int, index: int, stream: int = 0) -> np.random.Generator:
    """Generator of run ``index`` (stream 0: drawn values; 1: measurement noise)."""
    return np.random.Generator(
        np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(index, stream)))
    )


def draw_values(spec: SweepSpec, seed: int, index: int) -> dict[str, float]:
    """Run ``index``'s value of every ``[sweep.vary]`` path, drawn in sorted path order from
    :func:`run_rng` ``(seed, index)``: the same (seed, index), the same values."""
    rng = run_rng(seed, index)
    return {path: spec.vary[path].draw(rng) for path in sorted(spec.vary)}

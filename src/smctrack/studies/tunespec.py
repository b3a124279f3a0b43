"""The ``[tune]`` table of a scenario (schema side of ``smctrack tune``): gain ranges, the
objective and its risk measure, and the search space of a law (its declared ``TUNABLE`` gains, or
its fields' bounds, narrowed or widened by the table).  Imports no study code, so the scenario
schema can hold it; the tuning itself is :mod:`smctrack.studies.tune`.  See docs/tuning.md.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from ..control.kinematic import KinematicGains
from ..control.smc import CONTROLLERS, LawParams, Tunable

if TYPE_CHECKING:
    from .scenario import Scenario

__all__ = [
    "OBJECTIVE_METRICS",
    "RISKS",
    "SAMPLERS",
    "KINEMATIC_MODES",
    "GainRange",
    "TuneObjective",
    "TuneSpec",
    "odd_pairs",
    "kinematic_space",
    "search_space",
    "tunable_labels",
    "tune_problems",
]

#: the metrics an objective may name (sums over the two channels / wheels where the batch
#: kernel reports one value each)
OBJECTIVE_METRICS = (
    "iae",
    "isv",
    "chattering",
    "peak_torque",
    "rms_position_error",
    "final_position_error",
)
RISKS = ("mean", "quantile", "cvar")
#: ``[tune] kinematic``: the kinematic loop kept (``fixed``), tuned once for every law and then
#: kept while each law is tuned (``shared``), or tuned with each law's gains (``joint``)
KINEMATIC_MODES = ("fixed", "shared", "joint")
SAMPLERS = ("tpe", "cmaes", "random")


# --------------------------------------------------------------------------------------------
# the [tune] table


class GainRange(BaseModel):
    """``[tune.gains.LABEL.NAME]``: a narrower or wider range than the law's default (either
    bound may be left out), and the scale."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    low: float | None = Field(None, allow_inf_nan=False)
    high: float | None = Field(None, allow_inf_nan=False)
    scale: Literal["log", "linear"] | None = None


class TuneObjective(BaseModel):
    """``[tune.objective]``: weights of the metrics, risk measure, penalties."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    weights: dict[str, float] = Field(
        default_factory=lambda: {"rms_position_error": 1.0, "chattering": 0.1}
    )
    risk: Literal["mean", "quantile", "cvar"] = "cvar"
    level: float = Field(0.75, gt=0, lt=1, allow_inf_nan=False, description="quantile / CVaR level")
    pareto: tuple[str, ...] | None = None
    diverged_penalty: float = Field(1000.0, gt=0, allow_inf_nan=False)
    saturated_penalty: float = Field(1.0, ge=0, allow_inf_nan=False)

    @field_validator("weights")
    @classmethod
    def _weights(cls, v):
        for k, w in v.items():
            if k not in OBJECTIVE_METRICS:
                raise ValueError(f"unknown metric {k!r} (known: {', '.join(OBJECTIVE_METRICS)})")
            if not (math.isfinite(w) and w >= 0):
                raise ValueError(f"{k}: weight must be a finite number >= 0, got {w!r}")
        if not any(w > 0 for w in v.values()):
            raise ValueError("must name at least one metric with a weight > 0")
        return v

    @field_validator("pareto")
    @classmethod
    def _pareto(cls, v):
        if v is not None:
            if not 2 <= len(v) <= 3:
                raise ValueError(f"must be 2 or 3 metric names, got {len(v)}")
            for k in v:
                if k not in OBJECTIVE_METRICS:
                    raise ValueError(
                        f"unknown metric {k!r} (known: {', '.join(OBJECTIVE_METRICS)})"
                    )
            if len(set(v)) != len(v):
                raise ValueError("each metric at most once")
        return v

    @model_validator(mode="after")
    def _penalty(self):
        if not self.diverged_penalty > self.penalty_floor:
            raise ValueError(
                f"diverged_penalty: must exceed {self.penalty_floor:g} (the weights' sum, at "
                f"least 1, + saturated_penalty), got {self.diverged_penalty:g}"
            )
        return self

    @property
    def penalty_floor(self) -> float:
        """The bound diverged_penalty must exceed: the most a draw with every metric at its
        scale costs (sum of the weights, at least 1 for a Pareto metric alone, plus the
        saturation penalty at f = 1)."""
        return max(1.0, sum(self.weights.values())) + self.saturated_penalty

    @property
    def names(self) -> tuple[str, ...]:
        """The study's objective names: ``("score",)`` or the Pareto metrics."""
        return ("score",) if self.pareto is None else self.pareto


class TuneSpec(BaseModel):
    """The ``[tune]`` table of a scenario (every field optional)."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    draws: int = Field(32, ge=1, le=100_000, description="K, draws per trial")
    seed: int = Field(0, ge=0, description="seed of the tuning draws")
    validation_draws: int = Field(64, ge=1, le=100_000, description="M, held-out draws")
    validation_seed: int | None = Field(None, ge=0, description="default: seed + 1")
    max_q: int = Field(15, ge=3, le=99, description="largest q of the (p, q) pairs")
    # None is "exact" and is left out of the scenario text (sweep fingerprints, tune identities)
    precision: Literal["exact", "fast"] | None = Field(
        None, description="batch kernel: exact (<= 1 ulp, default) or fast-math (docs/results.md)"
    )
    # None is false and is left out of the scenario text (as precision)
    robust: bool | None = Field(
        None,
        description="score each trial over its draws under the robustness checks' "
        "perturbations too (smctrack.studies.robustness.tuning_draws)",
    )
    # None is "fixed" and is left out of the scenario text (as precision)
    kinematic: Literal["fixed", "shared", "joint"] | None = Field(
        None,
        description="the kinematic loop's gains: fixed (default), shared (tuned once, then each "
        "law) or joint (with each law's gains); docs/tuning.md",
    )
    gains: dict[str, dict[str, GainRange]] = {}
    # [tune.kinematic_gains.NAME]: the kinematic loop's ranges (None: the defaults, left out)
    kinematic_gains: dict[str, GainRange] | None = None
    objective: TuneObjective = TuneObjective()

    @property
    def kinematic_mode(self) -> str:
        """``kinematic``, "fixed" when unset."""
        return self.kinematic or "fixed"

    @property
    def kernel_precision(self) -> str:
        """The batch kernel's precision: ``precision``, "exact" when unset."""
        return self.precision or "exact"

    @model_validator(mode="after")
    def _seeds(self):
        if self.validation_seed is not None and self.validation_seed == self.seed:
            raise ValueError("validation_seed: must differ from seed (held-out draws)")
        return self

    @property
    def held_out_seed(self) -> int:
        return self.seed + 1 if self.validation_seed is None else self.validation_seed


def odd_pairs(low: float, high: float, max_q: int) -> list[tuple[int, int]]:
    """Odd (p, q), q <= max_q, with low < p/q < high and 1 < p/q < 2, in lowest terms, by p/q."""
    out = {}
    for q in range(1, max_q + 1, 2):
        for p in range(q + 2, 2 * q, 2):
            r = p / q
            if low < r < high and math.gcd(p, q) == 1:
                out[(p, q)] = r
    return sorted(out, key=out.__getitem__)


def _field_floor(
    cls: type[LawParams] | type[KinematicGains], name: str
) -> tuple[float, bool] | None:
    """(bound, strict) of a field's lower limit (gt / ge), if it has one."""
    for m in cls.model_fields[name].metadata:
        if getattr(m, "gt", None) is not None:
            return float(m.gt), True
        if getattr(m, "ge", None) is not None:
            return float(m.ge), False
    return None


def _space_of(law: LawParams, spec: TuneSpec | None, label: str) -> dict[str, Tunable]:
    """The merged search space; ValueError('tune.gains...: ...') on a bad override."""
    cls = type(law)
    declared = CONTROLLERS[law.kind].tunable  # TUNABLE, or the fields' bounds
    space = dict(declared)
    if getattr(law, "switching", None) == "sign":
        space.pop("boundary_layer", None)  # unused by the sign switching function
    over = {} if spec is None else spec.gains.get(label, {})
    for name, rng in over.items():
        where = f"tune.gains.{label}.{name}"
        if name not in declared:
            known = ", ".join(declared) or "none"
            raise ValueError(f"{where}: unknown gain of {law.kind} (tunable: {known})")
        if name not in space:
            raise ValueError(f"{where}: not used with switching = 'sign'; remove it")
        d = space[name]
        low = d.low if rng.low is None else rng.low
        high = d.high if rng.high is None else rng.high
        scale = d.scale if rng.scale is None else rng.scale
        if d.scale == "odd-ratio" and rng.scale is not None:
            raise ValueError(f"{where}.scale: pq is a choice of (p, q) pairs and has no scale")
        if not low < high:
            raise ValueError(
                f"{where}: empty or inverted range low = {low:g}, high = {high:g} (need low < high)"
            )
        if d.scale == "odd-ratio":
            if not (low >= 1.0 and high <= 2.0):
                raise ValueError(
                    f"{where}: p/q range must lie within [1, 2], got [{low:g}, {high:g}]"
                )
        elif d.above is not None:
            if not low > 0:
                raise ValueError(f"{where}.low: the offset above p/q must be > 0, got {low:g}")
        else:
            floor = _field_floor(cls, name)
            if scale == "log" and not low > 0:
                raise ValueError(f"{where}.low: a log-scale range needs low > 0, got {low:g}")
            if floor is not None and (low < floor[0] or (floor[1] and low == floor[0])):
                op = ">" if floor[1] else ">="
                raise ValueError(f"{where}.low: {name} must be {op} {floor[0]:g}, got {low:g}")
        space[name] = Tunable(low, high, scale, d.above)
    if "pq" in space:
        t = space["pq"]
        if not odd_pairs(t.low, t.high, spec.max_q if spec else 15):
            raise ValueError(
                f"tune.gains.{label}.pq: no odd p, q with q <= {spec.max_q if spec else 15} "
                f"and {t.low:g} < p/q < {t.high:g} (widen the range or raise tune.max_q)"
            )
    return space


def kinematic_space(spec: TuneSpec | None) -> dict[str, Tunable]:
    """The kinematic loop's search space: :attr:`KinematicGains.TUNABLE` with the ranges of
    ``[tune.kinematic_gains]``; ValueError('tune.kinematic_gains.NAME: ...') on a bad one."""
    declared = KinematicGains.TUNABLE
    space = dict(declared)
    for name, rng in ((spec.kinematic_gains if spec else None) or {}).items():
        where = f"tune.kinematic_gains.{name}"
        if name not in declared:
            raise ValueError(
                f"{where}: unknown gain of the kinematic loop (tunable: {', '.join(declared)})"
            )
        d = declared[name]
        low = d.low if rng.low is None else rng.low
        high = d.high if rng.high is None else rng.high
        scale = d.scale if rng.scale is None else rng.scale
        if not low < high:
            raise ValueError(
                f"{where}: empty or inverted range low = {low:g}, high = {high:g} (need low < high)"
            )
        if scale == "log" and not low > 0:
            raise ValueError(f"{where}.low: a log-scale range needs low > 0, got {low:g}")
        floor = _field_floor(KinematicGains, name)
        if floor is not None and (low < floor[0] or (floor[1] and low == floor[0])):
            op = ">" if floor[1] else ">="
            raise ValueError(f"{where}.low: {name} must be {op} {floor[0]:g}, got {low:g}")
        space[name] = Tunable(low, high, scale)
    return space


def search_space(scenario: Scenario, label: str) -> dict[str, Tunable]:
    """The gains of controller ``label`` that tune searches: the law's defaults
    (:attr:`~smctrack.control.registry.ControllerSpec.tunable`: the ``TUNABLE`` of its parameter
    class, or ranges from its fields' bounds) with the scenario's ``[tune.gains.LABEL]`` applied."""
    label = scenario.controller_label(label)  # (a title such as T-NTSM names its label)
    law = scenario.controllers[label]
    space = _space_of(law, scenario.tune, label)
    if not space:
        raise ValueError(f"controller: {label} ({law.kind}) has no tunable gains")
    return space


def tunable_labels(scenario: Scenario) -> list[str]:
    """The controllers of ``scenario`` with gains to tune (not the ideal bounds)."""
    return [
        lab
        for lab, law in scenario.controllers.items()
        if CONTROLLERS[law.kind].tunable and not CONTROLLERS[law.kind].ideal_bound
    ]


def tune_problems(sc: Scenario) -> list[tuple[str, str]]:
    """(path, message) of the [tune] table's cross-field problems (checked at load)."""
    out: list[tuple[str, str]] = []
    spec = sc.tune
    if spec is None:
        return out
    try:
        kinematic_space(spec)
    except ValueError as exc:
        path, msg = str(exc).split(": ", 1)
        out.append((path, msg))
    for label in spec.gains:
        if label not in sc.controllers:
            out.append(
                (f"tune.gains.{label}", f"unknown controller (known: {', '.join(sc.controllers)})")
            )
            continue
        try:
            _space_of(sc.controllers[label], spec, label)
        except ValueError as exc:
            path, msg = str(exc).split(": ", 1)
            out.append((path, msg))
    return out


def _default_spec() -> TuneSpec:
    return TuneSpec()

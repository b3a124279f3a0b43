"""Scenario files (TOML): one study = robot, uncertainty, task, disturbances, controllers, settings.

See ``docs/scenario-format.md`` for the format.  Loading validates every field; problems are
collected into a :class:`ScenarioError` whose lines name the file and the field path.
"""

from __future__ import annotations

import difflib
import functools
import math
import operator
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

import tomli_w
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from .actuation import MotorParams, NoiseParams
from .disturbance import Disturbance
from .kinematic import KinematicGains
from .metrics import METRIC_KEYS
from .reference import TRAJECTORIES, Sinusoid
from .robot import RobotParams, Uncertainty
from .simulate import Setup
from .smc import (
    CONTROLLERS,
    CTCParams,
    KinematicOnlyParams,
    LinearSMCParams,
    NFTSMParams,
    NTSMParams,
    SuperTwistingParams,
    TNTSMParams,
)
from .sweep import SweepSpec

__all__ = ["Scenario", "ScenarioError", "CompareSettings", "load_scenario", "loads_scenario",
           "dump_scenario", "OWN_REFERENCE"]

_STRICT = ConfigDict(frozen=True, extra="forbid")

ControllerParams = Annotated[
    NTSMParams | NFTSMParams | TNTSMParams | CTCParams | LinearSMCParams | SuperTwistingParams
    | KinematicOnlyParams,
    Field(discriminator="kind"),
]
#: any trajectory of the library, chosen by its ``kind``
ReferenceParams = Annotated[functools.reduce(operator.or_, TRAJECTORIES.values()),
                            Field(discriminator="kind")]
#: the name under which ``[compare]`` refers to the scenario's own ``[reference]``
OWN_REFERENCE = "reference"


class InitialState(BaseModel):
    """Initial plant state: pose of the tracked point and velocities."""

    model_config = _STRICT
    x: float = Field(0.0, allow_inf_nan=False)
    y: float = Field(0.0, allow_inf_nan=False)
    phi: float = Field(math.pi / 3, allow_inf_nan=False)
    u: float = Field(0.0, allow_inf_nan=False)
    w: float = Field(0.0, allow_inf_nan=False)

    def as_tuple(self):
        return (self.x, self.y, self.phi, self.u, self.w)


class ControlSettings(BaseModel):
    """Discrete-time settings: control period, RK4 substeps, torque limits, divergence bound."""

    model_config = _STRICT
    period: float = Field(1e-3, gt=0, le=1.0, allow_inf_nan=False, description="h [s]")
    substeps: int = Field(1, ge=1, le=1000)
    torque_limit: float | None = Field(None, gt=0, allow_inf_nan=False, description="[N m]")
    state_bound: float = Field(1e4, gt=0, allow_inf_nan=False)


def _unique(v: tuple[str, ...] | None, what: str):
    if v is not None:
        dup = sorted({x for x in v if v.count(x) > 1})
        if dup:
            raise ValueError(f"each {what} at most once, repeated: {', '.join(dup)}")
    return v


class CompareSettings(BaseModel):
    """What ``smctrack compare`` runs: controllers x trajectories, and how it ranks them."""

    model_config = _STRICT
    trajectories: tuple[str, ...] | None = Field(
        None, min_length=1, description="names of [trajectories.NAME] or 'reference'; "
        "default: the reference, then every [trajectories.NAME]")
    controllers: tuple[str, ...] | None = Field(
        None, min_length=1, description="labels of [controllers.LABEL]; default: all")
    initial: Literal["relative", "absolute"] = "relative"
    rank_metrics: tuple[str, ...] = Field(METRIC_KEYS, min_length=1)
    tie_tolerance: float = Field(0.01, ge=0, lt=1, allow_inf_nan=False,
                                 description="relative tolerance within which values tie")

    @field_validator("trajectories", "controllers")
    @classmethod
    def _no_repeats(cls, v):
        return _unique(v, "name")

    @field_validator("rank_metrics")
    @classmethod
    def _known_metrics(cls, v):
        bad = [k for k in v if k not in METRIC_KEYS]
        if bad:
            raise ValueError(f"unknown metric {bad[0]!r} (known: {', '.join(METRIC_KEYS)})")
        return _unique(v, "metric")


class Scenario(BaseModel):
    """A validated scenario; :meth:`setups` builds one :class:`Setup` per controller."""

    model_config = _STRICT
    name: str = Field(min_length=1)
    description: str = ""
    final_time: float = Field(30.0, gt=0, le=1e5, allow_inf_nan=False, description="[s]")
    robot: RobotParams = RobotParams()
    uncertainty: Uncertainty = Uncertainty()
    initial: InitialState = InitialState()
    reference: ReferenceParams = Sinusoid()
    kinematic: KinematicGains = KinematicGains()
    disturbance: Disturbance = Disturbance()
    control: ControlSettings = ControlSettings()
    motor: MotorParams | None = None
    noise: NoiseParams | None = None
    sweep: SweepSpec | None = None
    controllers: dict[str, ControllerParams] = Field(min_length=1)
    trajectories: dict[str, ReferenceParams] = {}
    compare: CompareSettings | None = None
    assumptions: dict[str, str] = {}

    @model_validator(mode="before")
    @classmethod
    def _kind_from_label(cls, data: Any):
        """``[controllers.ntsm]`` / ``[trajectories.circle]`` without ``kind`` mean kind = label;
        ``[reference]`` without ``kind`` is the paper's sinusoid."""
        if not isinstance(data, dict):
            return data
        for table, registry in (("controllers", CONTROLLERS), ("trajectories", TRAJECTORIES)):
            if isinstance(data.get(table), dict):
                entries = {}
                for label, params in data[table].items():
                    if isinstance(params, dict) and "kind" not in params and label in registry:
                        params = {**params, "kind": label}
                    entries[label] = params
                data = {**data, table: entries}
        ref = data.get("reference")
        if isinstance(ref, dict) and "kind" not in ref:
            data = {**data, "reference": {**ref, "kind": "sinusoid"}}
        return data

    @model_validator(mode="after")
    def _grid(self):
        if self.control.period > self.final_time:
            raise ValueError(
                f"control.period: must be <= final_time ({self.final_time}), "
                f"got {self.control.period}"
            )
        n = round(self.final_time / self.control.period)
        if abs(n * self.control.period - self.final_time) > 1e-9 * max(1.0, self.final_time):
            raise ValueError("final_time: must be a whole number of control periods")
        if n > 50_000_000:
            raise ValueError(f"final_time / control.period: at most 5e7 samples, got {n}")
        return self

    @model_validator(mode="after")
    def _trajectories(self):
        if OWN_REFERENCE in self.trajectories:
            raise ValueError(f"trajectories.{OWN_REFERENCE}: the name '{OWN_REFERENCE}' means "
                             "the scenario's [reference]; choose another name")
        for name, curve in [("reference", self.reference),
                            *((f"trajectories.{k}", v) for k, v in self.trajectories.items())]:
            span = curve.time_span()
            if span is not None and not (span[0] <= 0.0 and span[1] >= self.final_time):
                raise ValueError(f"{name}: the path is defined for {span[0]:g} <= t <= "
                                 f"{span[1]:g} s; the run needs 0 <= t <= {self.final_time:g} s")
        if self.compare is not None:
            known = [OWN_REFERENCE, *self.trajectories]
            for n in self.compare.trajectories or ():
                if n not in known:
                    raise ValueError(f"compare.trajectories: unknown trajectory {n!r} "
                                     f"(known: {', '.join(known)})")
            for n in self.compare.controllers or ():
                if n not in self.controllers:
                    raise ValueError(f"compare.controllers: unknown controller {n!r} "
                                     f"(known: {', '.join(self.controllers)})")
        return self

    def setups(self, only: list[str] | None = None) -> list[Setup]:
        labels = list(self.controllers) if only is None else only
        return [
            Setup(
                controller=self.controllers[lab], label=lab, robot=self.robot,
                uncertainty=self.uncertainty, reference=self.reference,
                kinematic=self.kinematic, disturbance=self.disturbance,
                initial=self.initial.as_tuple(), period=self.control.period,
                final_time=self.final_time, substeps=self.control.substeps,
                torque_limit=self.control.torque_limit, state_bound=self.control.state_bound,
                motor=self.motor, noise=self.noise,
            )
            for lab in labels
        ]

    def with_changes(self, **update) -> Scenario:
        """A validated copy with nested fields replaced, e.g. ``{"control": {"period": 1e-4}}``.

        A table whose ``kind`` changes (e.g. ``reference={"kind": "circle"}``) is replaced whole.
        """
        data = self.model_dump(mode="python")
        for key, val in update.items():
            if isinstance(val, dict) and isinstance(data.get(key), dict):
                data[key] = _merge(data[key], val)
            else:
                data[key] = val
        return Scenario.model_validate(data)


def _merge(a: dict, b: dict) -> dict:
    if "kind" in b and b["kind"] != a.get("kind", b["kind"]):
        return dict(b)
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


class ScenarioError(ValueError):
    """Invalid scenario; ``lines`` holds one message per problem, each naming file and field."""

    def __init__(self, lines: list[str]):
        super().__init__("\n".join(lines))
        self.lines = lines


def _models_in(ann) -> list:
    args = getattr(ann, "__args__", ())
    meta = getattr(ann, "__metadata__", ())
    if meta:  # Annotated[X, ...]
        return _models_in(args[0])
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        return [ann]
    return [m for a in args for m in _models_in(a)]


def _walk(loc: tuple) -> tuple[list[str], str]:
    """Follow a pydantic error location through the Scenario schema.

    Returns (valid field names at the last step, the location as a user writes it), dropping the
    discriminator tags that pydantic inserts for tagged unions.
    """
    model: Any = Scenario
    shown: list[str] = []
    i = 0
    while i < len(loc) - 1:
        part = loc[i]
        shown.append(str(part))
        if isinstance(part, int):
            i += 1
            continue
        if not (isinstance(model, type) and issubclass(model, BaseModel)):
            return [], ".".join(shown + [str(p) for p in loc[i + 1:]])
        field = model.model_fields.get(part)
        if field is None:
            return [], ".".join(shown + [str(p) for p in loc[i + 1:]])
        ann = field.annotation
        origin = getattr(ann, "__origin__", None)
        i += 1
        if origin is dict:  # dict[str, X]: the next part is the user's key
            shown.append(str(loc[i]))
            i += 1
            ann = ann.__args__[1]
        elif origin is tuple:  # tuple[X, ...]: the next part is an index
            if i < len(loc) and isinstance(loc[i], int):
                shown.append(str(loc[i]))
                i += 1
            ann = ann.__args__[0]
        cands = _models_in(ann)
        if i < len(loc):
            tagged = [c for c in cands if "kind" in c.model_fields
                      and c.model_fields["kind"].default == loc[i]]
            if tagged:  # skip the discriminator tag pydantic inserts for tagged unions
                cands = tagged
                i += 1
        model = cands[0] if len(cands) == 1 else None
    if i < len(loc):
        shown.append(str(loc[-1]))
    known = list(model.model_fields) if isinstance(model, type) and issubclass(
        model, BaseModel) else []
    return known, ".".join(shown)


def _format_errors(exc: ValidationError, source: str) -> list[str]:
    lines = []
    for err in exc.errors(include_url=False):
        loc = tuple(err["loc"])
        if not loc:  # a model-level check: its message starts with the field it names
            lines.append(f"{source}: {err['msg'].removeprefix('Value error, ')}")
            continue
        known, path = _walk(loc)
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            close = difflib.get_close_matches(str(loc[-1]), known, n=1)
            msg = "unknown key" + (f"; did you mean '{close[0]}'?" if close else "")
        lines.append(f"{source}: {path}: {msg}")
    return lines


def loads_scenario(text: str, source: str = "<string>", base_dir=None) -> Scenario:
    """Parse and validate TOML text; relative file names (CSV paths) resolve against
    ``base_dir`` (default: the working directory)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError([f"{source}: not valid TOML: {exc}"]) from None
    try:
        return Scenario.model_validate(data, context={"base_dir": base_dir})
    except ValidationError as exc:
        raise ScenarioError(_format_errors(exc, source)) from None


def load_scenario(path) -> Scenario:
    """Read and validate a scenario file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError([f"{path}: no such file"]) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError([f"{path}: cannot read: {exc}"]) from None
    return loads_scenario(text, str(path), base_dir=path.parent)


def dump_scenario(scenario: Scenario) -> str:
    """TOML text that :func:`loads_scenario` reads back to an equal Scenario."""
    data = scenario.model_dump(mode="python", exclude_none=True)
    if not data.get("trajectories"):
        data.pop("trajectories", None)
    return tomli_w.dumps(data)

"""Scenario files (TOML): one study = robot, uncertainty, task, disturbances, controllers, settings.

See ``docs/scenario-format.md`` for the format.  Loading validates every field (strictly: a TOML
boolean or string is never taken for a number) and the cross-field conditions; problems are
collected into a :class:`ScenarioError` whose lines name the file, the field path and the allowed
values.
"""

from __future__ import annotations

import functools
import math
import operator
import re
import tomllib
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import numpy as np
import tomli_w
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_serializer,
    model_validator,
)
from pydantic.fields import FieldInfo

from ..control.kinematic import KinematicGains
from ..control.smc import CONTROLLERS, LawParams
from ..engine.metrics import METRIC_KEYS
from ..engine.result import MAX_LABEL_CHARS
from ..engine.simulate import Setup
from ..engine.simulate_mujoco import model_problems
from ..model.actuation import MotorParams, NoiseParams
from ..model.disturbance import Disturbance
from ..model.plant import PlantParams, plant_problems
from ..model.realism import ActuationParams, SensingParams
from ..model.reference import TRAJECTORIES, Circle, Curve, Sinusoid
from ..model.robot import RobotParams, Uncertainty
from .distributions import (
    SweepSpec,
    field_kinds,
    field_paths,
    set_field,
    whole_number_problem,
)
from .errors import FieldProblems, ScenarioError, error_lines, field_path, oneline, path_segment
from .tunespec import TuneSpec, tune_problems

if TYPE_CHECKING:
    from ..model.reference import CsvPath, FigureEight, Line, Waypoints

__all__ = [
    "register_trajectory",
    "unregister_trajectory",
    "Scenario",
    "ScenarioError",
    "CompareSettings",
    "CompareCondition",
    "condition_scenario",
    "load_scenario",
    "loads_scenario",
    "dump_scenario",
    "validation_error_lines",
    "check_name",
    "OWN_REFERENCE",
    "MAX_SAMPLES",
    "MAX_RK4_STEPS",
    "MAX_HEADING_STIFFNESS",
    "MAX_NAME_LENGTH",
    "MAX_TEXT_LENGTH",
    "MAX_LABEL_LENGTH",
    "MAX_NESTING",
    "MAX_PATH_CYCLES",
    "MIN_SAMPLES_PER_CYCLE",
]

_STRICT = ConfigDict(frozen=True, extra="forbid")

#: most control samples per run (the signals of one run take ~200 bytes per sample)
MAX_SAMPLES = 10_000_000
#: most RK4 steps per run (samples x substeps)
MAX_RK4_STEPS = 1_000_000_000
#: most final_time * peak reference speed / d: beyond it the reference robot's heading ODE is too
#: stiff for its explicit solver (the solver's work grows linearly with this number)
MAX_HEADING_STIFFNESS = 1e5
#: most cycles of the reference velocity over a run (oscillations of a sinusoid or figure-eight,
#: turns of a circle, pieces of a spline path): the reference robot's heading solver (DOP853,
#: rtol 1e-11) takes 5-12 steps per cycle whatever the frequency (1-2.3 ms per cycle measured,
#: 3 ms per spline piece), so its work grows linearly with the cycles and 1e4 cycles cost
#: ~10-30 s, about the cost of the stiffest heading allowed above (19 s measured)
MAX_PATH_CYCLES = 1e4
#: fewest control samples per cycle of an oscillating reference: the loop sees the path only at
#: the sample times (2 per cycle is the Nyquist limit; a tracking loop needs a margin above it)
MIN_SAMPLES_PER_CYCLE = 10
#: longest controller label, trajectory name or scenario name (labels become file names)
MAX_NAME_LENGTH = 64
#: longest free text of a scenario: its ``description`` and each ``assumptions`` entry (keys:
#: :data:`MAX_LABEL_LENGTH`); reports print them whole
MAX_TEXT_LENGTH = 2000
#: longest ``assumptions`` key (and label or controller name of a saved result, result.py)
MAX_LABEL_LENGTH = MAX_LABEL_CHARS
#: deepest nesting of tables and arrays in a scenario file (the schema needs 5:
#: trajectories.NAME.points[i][j])
MAX_NESTING = 32

_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
#: device names Windows reserves, with any extension (``nul.png`` cannot be a file there)
_RESERVED_NAME = re.compile(r"(?i)(CON|PRN|AUX|NUL|COM[0-9]|LPT[0-9])")
#: the form of a name, as the error messages state it
NAME_FORM = (
    f"letters, digits, '.', '_' and '-', starting with a letter or digit, without "
    f"'..', at most {MAX_NAME_LENGTH} characters"
)


def check_name(name: str) -> str:
    """``name`` if it is safe as (part of) a file name on every platform, else ValueError.

    Controller labels, trajectory names and the scenario name become file names
    (``signals_LABEL.npz``, ``paths_NAME.png``) as they are.
    """
    if not (
        isinstance(name, str)
        and len(name) <= MAX_NAME_LENGTH
        and _NAME.fullmatch(name)
        and ".." not in name
    ):
        raise ValueError(f"not a valid name: use {NAME_FORM}")
    if _RESERVED_NAME.fullmatch(name.split(".", 1)[0]):
        raise ValueError(f"not a valid name: {name!r} is reserved as a file name on Windows")
    return name


#: a name that may become a file name (see :func:`check_name`)
Name = Annotated[str, AfterValidator(check_name)]


def controller_params_type() -> Any:
    """The type of a ``[controllers.LABEL]`` table: the parameter classes of every registered
    law (:data:`~smctrack.CONTROLLERS`), a union tagged by ``kind``."""
    union = functools.reduce(operator.or_, CONTROLLERS.params_classes())
    return Annotated[union, Field(discriminator="kind")]


if TYPE_CHECKING:
    ControllerParams = LawParams
else:  # rebuilt when a law is registered (see _follow_registry below)
    ControllerParams = controller_params_type()


def reference_params_type() -> Any:
    """The type of ``[reference]`` and ``[trajectories.NAME]``: the classes of
    :data:`~smctrack.model.reference.TRAJECTORIES`, a union tagged by ``kind``."""
    return Annotated[
        functools.reduce(operator.or_, TRAJECTORIES.values()), Field(discriminator="kind")
    ]


if TYPE_CHECKING:
    ReferenceParams = Sinusoid | Line | Circle | FigureEight | Waypoints | CsvPath
else:  # derived: rebuilt by register_trajectory
    ReferenceParams = reference_params_type()
#: the name under which ``[compare]`` refers to the scenario's own ``[reference]``
OWN_REFERENCE = "reference"


class InitialState(BaseModel):
    """Initial plant state: pose of the tracked point and velocities."""

    model_config = _STRICT
    x: float = Field(0.0, allow_inf_nan=False, description="[m]")
    y: float = Field(0.0, allow_inf_nan=False, description="[m]")
    phi: float = Field(math.pi / 3, allow_inf_nan=False, description="heading [rad]")
    u: float = Field(0.0, allow_inf_nan=False, description="forward speed [m/s]")
    w: float = Field(0.0, allow_inf_nan=False, description="turn rate [rad/s]")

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


def _is_array(v) -> bool:
    return isinstance(v, list | tuple)


class CompareCondition(BaseModel):
    """One ``[compare.conditions.NAME]`` table: field overrides of the scenario, each a dotted
    path to a number as ``[sweep.vary]`` takes it (``"plant.friction" = 0.3``), and optionally
    ``trajectories``, the paths this condition runs on (default: all of ``[compare]``'s).

    The TOML table is flat; the model keeps the overrides apart in ``overrides`` and writes them
    back flat (``model_dump``), so a dumped scenario reads back equal.
    """

    model_config = _STRICT
    trajectories: tuple[str, ...] | None = Field(
        None, min_length=1, description="names of compare.trajectories; default: all of them"
    )
    overrides: dict[str, float] = Field(
        {}, description="dotted path of a number -> its value in this condition"
    )

    @model_validator(mode="before")
    @classmethod
    def _split(cls, data: Any):
        """Every key but ``trajectories`` is an override; its value must be a finite number
        (problems at the override's own path, as the file writes it)."""
        if (
            not isinstance(data, dict)
            or set(data) <= {"trajectories", "overrides"}
            and (isinstance(data.get("overrides"), dict))
        ):
            return data
        rest = {k: v for k, v in data.items() if k != "trajectories"}
        bad = [
            (
                path_segment(k),
                "must be a finite number (the field's new value), got "
                + ("a table" if isinstance(v, dict) else "an array" if _is_array(v) else repr(v)),
            )
            for k, v in rest.items()
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v)
        ]
        if bad:
            raise FieldProblems(bad)
        out: dict[str, Any] = {"overrides": {k: float(v) for k, v in rest.items()}}
        if "trajectories" in data:
            out["trajectories"] = data["trajectories"]
        return out

    @model_serializer(mode="wrap")
    def _flat(self, handler):
        d = handler(self)
        out = {} if d.get("trajectories") is None else {"trajectories": d["trajectories"]}
        return {**out, **d["overrides"]}

    @field_validator("trajectories")
    @classmethod
    def _no_repeats(cls, v):
        return _unique(v, "name")


class CompareSettings(BaseModel):
    """What ``smctrack compare`` runs: controllers x trajectories, and how it ranks them."""

    model_config = _STRICT
    trajectories: tuple[str, ...] | None = Field(
        None,
        min_length=1,
        description="names of [trajectories.NAME] or 'reference'; "
        "default: the reference, then every [trajectories.NAME]",
    )
    controllers: tuple[str, ...] | None = Field(
        None, min_length=1, description="labels of [controllers.LABEL]; default: all"
    )
    initial: Literal["relative", "absolute"] = "relative"
    rank_metrics: tuple[str, ...] = Field(METRIC_KEYS, min_length=1)
    tie_tolerance: float = Field(
        0.01,
        ge=0,
        lt=1,
        allow_inf_nan=False,
        description="relative tolerance within which values tie",
    )
    conditions: dict[Name, CompareCondition] | None = Field(
        None,
        min_length=1,
        description="named sets of field overrides; each multiplies the trajectories",
    )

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
    """A validated scenario (one study): the tables of a scenario file as frozen pydantic
    models; :meth:`setups` builds one :class:`Setup` per controller.

    Every field is checked (types, ranges, conditions across fields, docs/scenario-format.md);
    invalid data raises :class:`ScenarioError`.  ``with_changes(**tables)`` returns a
    validated variant.

    Examples:
        >>> import smctrack as st
        >>> sc = st.builtin_scenario("paper").with_changes(final_time=1.0)
        >>> [s.label for s in sc.setups()]
        ['ntsm', 'nftsm', 'tntsm']
    """

    model_config = _STRICT
    name: Name = Field(min_length=1)
    description: str = Field("", max_length=MAX_TEXT_LENGTH)
    final_time: float = Field(30.0, gt=0, le=1e5, allow_inf_nan=False, description="[s]")
    robot: RobotParams = RobotParams()
    uncertainty: Uncertainty = Uncertainty()
    initial: InitialState = InitialState()
    reference: ReferenceParams = Sinusoid()
    kinematic: KinematicGains = KinematicGains()
    # [kinematics.LABEL]: controller LABEL's own kinematic loop (a field not given: [kinematic]'s);
    # None (no table) is left out of the scenario text
    kinematics: dict[Name, KinematicGains] | None = None
    disturbance: Disturbance = Disturbance()
    control: ControlSettings = ControlSettings()
    motor: MotorParams | None = None
    noise: NoiseParams | None = None
    sensing: SensingParams | None = None
    actuation: ActuationParams | None = None
    plant: PlantParams = PlantParams()
    sweep: SweepSpec | None = None
    controllers: dict[Name, ControllerParams] = Field(min_length=1)
    trajectories: dict[Name, ReferenceParams] = {}
    compare: CompareSettings | None = None
    tune: TuneSpec | None = None
    assumptions: dict[str, str] = {}

    @field_validator("assumptions")
    @classmethod
    def _short_assumptions(cls, v: dict[str, str]) -> dict[str, str]:
        for key, text in v.items():
            if len(key) > MAX_LABEL_LENGTH:
                raise ValueError(
                    f"a key of at most {MAX_LABEL_LENGTH} characters, got one of {len(key)} "
                    f"({key[:20]!r}...)"
                )
            if len(text) > MAX_TEXT_LENGTH:
                raise ValueError(
                    f"{key[:60]}: a text of at most {MAX_TEXT_LENGTH} characters, got {len(text)}"
                )
        return v

    @field_validator("controllers", mode="after")
    @classmethod
    def _named_labels(cls, v: dict) -> dict:
        return ControllerTables(v)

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
        per = data.get("kinematics")
        if isinstance(per, dict):  # [kinematics.LABEL]: the fields not given are [kinematic]'s
            shared = data.get("kinematic", {})
            if isinstance(shared, BaseModel):
                shared = shared.model_dump()
            if isinstance(shared, dict):
                per = {k: {**shared, **v} if isinstance(v, dict) else v for k, v in per.items()}
                data = {**data, "kinematics": per}
        return data

    @model_validator(mode="after")
    def _cross_checks(self):
        problems = _cross_field_problems(self)
        if problems:
            raise FieldProblems(problems)
        return self

    @model_validator(mode="after")
    def _trajectories(self):
        if OWN_REFERENCE in self.trajectories:
            raise ValueError(
                f"trajectories.{OWN_REFERENCE}: the name '{OWN_REFERENCE}' means "
                "the scenario's [reference]; choose another name"
            )
        for name, curve in [
            ("reference", self.reference),
            *((f"trajectories.{k}", v) for k, v in self.trajectories.items()),
        ]:
            span = curve.time_span()
            if span is not None and not (span[0] <= 0.0 and span[1] >= self.final_time):
                raise ValueError(
                    f"{name}: the path is defined for {span[0]:g} <= t <= "
                    f"{span[1]:g} s; the run needs 0 <= t <= {self.final_time:g} s"
                )
        if self.compare is not None:
            known = [OWN_REFERENCE, *self.trajectories]
            for n in self.compare.trajectories or ():
                if n not in known:
                    raise ValueError(
                        f"compare.trajectories: unknown trajectory {n!r} "
                        f"(known: {', '.join(known)})"
                    )
            paths = self.compare.trajectories or known
            for cname, cond in (self.compare.conditions or {}).items():
                for n in cond.trajectories or ():
                    if n not in paths:
                        raise ValueError(
                            f"compare.conditions.{cname}.trajectories: unknown trajectory "
                            f"{n!r} (known: {', '.join(paths)})"
                        )
            for n in self.compare.controllers or ():
                if n not in self.controllers:
                    raise ValueError(
                        f"compare.controllers: unknown controller {n!r} "
                        f"(known: {', '.join(self.controllers)})"
                    )
        return self

    def setups(self, only: list[str] | None = None) -> list[Setup]:
        labels = list(self.controllers) if only is None else only
        return [
            Setup(
                controller=self.controllers[lab],
                label=lab,
                robot=self.robot,
                uncertainty=self.uncertainty,
                reference=self.reference,
                kinematic=self.kinematic_of(lab),
                disturbance=self.disturbance,
                initial=self.initial.as_tuple(),
                period=self.control.period,
                final_time=self.final_time,
                substeps=self.control.substeps,
                torque_limit=self.control.torque_limit,
                state_bound=self.control.state_bound,
                motor=self.motor,
                noise=self.noise,
                plant=self.plant,
                sensing=self.sensing,
                actuation=self.actuation,
            )
            for lab in labels
        ]

    def kinematic_of(self, label: str) -> KinematicGains:
        """The kinematic loop controller ``label`` runs: its ``[kinematics.LABEL]`` table, else
        ``[kinematic]``."""
        return (self.kinematics or {}).get(label, self.kinematic)

    def controller_label(self, name: str, option: str = "controller") -> str:
        """The label of the controller ``name`` names: a label of ``[controllers]``, the same
        label in another case, or a law's title (``"T-NTSM"``) that one controller has.
        ``ValueError`` (``"OPTION: ..."``, the known labels and the closest) otherwise."""
        if name in self.controllers:
            return name
        folded = name.casefold()
        for pick in (
            [lab for lab in self.controllers if lab.casefold() == folded],
            [
                lab
                for lab, law in self.controllers.items()
                if law.kind in CONTROLLERS and CONTROLLERS[law.kind].title.casefold() == folded
            ],
        ):
            if len(pick) == 1:
                return pick[0]
        raise ValueError(f"{option}: {unknown_controller(name, self.controllers)}")

    def with_controllers(self, names, source: str | None = None, /) -> Scenario:
        """A validated copy with only the controllers ``names`` (labels or titles, see
        :meth:`controller_label`), in that order; ``[compare] controllers`` and ``[tune.gains]``
        keep the entries of those controllers (``ValueError`` naming an unknown one)."""
        labels = list(dict.fromkeys(self.controller_label(n, "--controller") for n in names))
        data = self.model_dump(mode="python")
        data["controllers"] = {lab: data["controllers"][lab] for lab in labels}
        if data.get("compare") and data["compare"].get("controllers"):
            kept = [c for c in data["compare"]["controllers"] if c in labels]
            data["compare"]["controllers"] = kept or None
        if data.get("tune") and data["tune"].get("gains"):
            data["tune"]["gains"] = {k: v for k, v in data["tune"]["gains"].items() if k in labels}
        try:
            return _validate(data)
        except ValidationError as exc:
            label = source or f"{self.name} (with --controller {' '.join(labels)})"
            raise ScenarioError(validation_error_lines(exc, label)) from None

    def with_settings(self, settings, source: str | None = None, /) -> Scenario:
        """A validated copy with each ``"PATH=VALUE"`` of ``settings`` applied (``smctrack ...
        --set``): PATH a dotted field path as ``[sweep.vary]`` takes it (``*`` for every key of
        a table: ``controllers.*.boundary_layer=0.05``), VALUE a TOML value (``5``, ``1e-4``,
        ``"sat"``, ``[1, 2]``, ``{kind = "circle"}``; a bare word is a string).  A table whose
        ``kind`` changes is replaced whole, as in :meth:`with_changes`.  Raises
        :class:`ScenarioError`, its lines starting with ``source`` and the settings."""
        settings = list(settings)
        label = source or self.name
        where = f"{label} (with {' '.join('--set ' + s for s in settings)})"
        data = self.model_dump(mode="python")
        update: dict = {}
        parsed = [(text, *_parse_setting(text)) for text in settings]
        kinds = {
            p.split(".")[1]
            for _, p, _ in parsed
            if p.startswith("controllers.") and p.count(".") == 2 and p.endswith(".kind")
        }
        for text, path, _ in parsed:  # a typo'd label is named as such (not as a new table)
            head = path.split(".")
            if head[0] == "controllers" and len(head) > 2 and head[1] != "*":
                lab = head[1]
                if lab not in self.controllers and lab not in kinds and lab not in CONTROLLERS:
                    raise ScenarioError(
                        [f"--set {text}: {unknown_controller(lab, self.controllers)}"]
                    )
        for text, path, value in parsed:
            for keys in _setting_paths(data, path, text):
                node = update
                for k in keys[:-1]:
                    node = node.setdefault(k, {})
                    if not isinstance(node, dict):  # (an earlier --set gave a whole value)
                        raise ScenarioError([f"--set {text}: {'.'.join(keys)} is set twice"])
                node[keys[-1]] = value
        return self.with_changes(where, **update)

    def dumps(self) -> str:
        """The scenario as canonical TOML (:func:`dump_scenario`): what a job's fingerprint
        hashes."""
        return dump_scenario(self)

    def with_changes(self, source: str | None = None, /, **update) -> Scenario:
        """A validated copy with nested fields replaced, e.g. ``{"control": {"period": 1e-4}}``.

        A table whose ``kind`` changes (e.g. ``reference={"kind": "circle"}``) is replaced whole.
        Raises :class:`ScenarioError` when invalid; its lines start with ``source`` (positional,
        e.g. ``"my.toml (with --plant mujoco)"``), by default ``<name> (changed)``.
        """
        data = self.model_dump(mode="python")
        for key, val in update.items():
            if isinstance(val, dict) and isinstance(data.get(key), dict):
                data[key] = _merge(data[key], val)
            else:
                data[key] = val
        try:
            return _validate(data)
        except ValidationError as exc:
            label = f"{self.name} (changed)" if source is None else source
            raise ScenarioError(validation_error_lines(exc, label)) from None


class ControllerTables(dict):
    """``Scenario.controllers``: label -> law parameters, in the file's order; a missing label
    is a ``KeyError`` naming the known labels and the closest one."""

    def __missing__(self, key):
        titled = [
            lab
            for lab, law in self.items()
            if law.kind in CONTROLLERS and CONTROLLERS[law.kind].title == key
        ]
        hint = f"; {key!r} is the title of {titled[0]!r}" if len(titled) == 1 else ""
        raise KeyError(unknown_controller(key, self) + hint)


def unknown_controller(name, labels) -> str:
    """``"no controller 'tnstm' in the scenario (known: ntsm, tntsm); did you mean 'tntsm'?"``"""
    import difflib

    known = list(labels)
    close = difflib.get_close_matches(str(name), known, n=1)
    hint = f"; did you mean '{close[0]}'?" if close else ""
    return f"no controller {name!r} in the scenario (known: {', '.join(known)}){hint}"


_SETTING_PATH = re.compile(r"[A-Za-z_*][\w*-]*(?:\.[A-Za-z0-9_*][\w*-]*)*")


def _parse_setting(text: str) -> tuple[str, Any]:
    """(dotted path, value) of a ``--set PATH=VALUE`` (one-line ``ScenarioError`` otherwise)."""
    path, eq, raw = str(text).partition("=")
    path = path.strip()
    if not eq or not _SETTING_PATH.fullmatch(path):
        raise ScenarioError(
            [
                f"--set {text}: must be PATH=VALUE with PATH a dotted field path (final_time=5, "
                "controllers.ntsm.eta=2.5, control.period=1e-4)"
            ]
        )
    raw = raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        if not re.fullmatch(r"[\w.+-]+", raw):
            raise ScenarioError(
                [
                    f"--set {text}: {raw!r} is not a TOML value (a number, a quoted string, true, "
                    "an array [..] or a table {..})"
                ]
            ) from None
        value = raw  # a bare word: the string (switching=sat)
    return path, value


def _setting_paths(data: dict, path: str, text: str) -> list[tuple]:
    """The key paths of the scenario data a ``--set`` path names: ``*`` stands for every key
    of a table; a path may end in a key the table does not have yet (validation names it if
    the table knows no such field)."""
    out: list[tuple] = [()]
    for part in path.split("."):
        nxt: list[tuple] = []
        for prefix in out:
            node: Any = data
            for k in prefix:
                node = node.get(k) if isinstance(node, dict) else None
            if part == "*":
                if not isinstance(node, dict) or not node:
                    where = ".".join(prefix) or "the scenario"
                    raise ScenarioError(
                        [
                            f"--set {text}: '*' must stand for the keys of a "
                            f"table, {where} is not one"
                        ]
                    )
                nxt += [(*prefix, k) for k in node]
            elif node is None or isinstance(node, dict):
                nxt.append((*prefix, part))
            else:
                raise ScenarioError(
                    [
                        f"--set {text}: {'.'.join(prefix)} is a value, not a table "
                        f"(set {'.'.join(prefix)}=VALUE)"
                    ]
                )
        out = nxt
    return out


def _merge(a: dict, b: dict) -> dict:
    if "kind" in b and b["kind"] != a.get("kind", b["kind"]):
        return dict(b)
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


# --------------------------------------------------------------------------------------------
# cross-field conditions


def _safe(fn) -> float:
    """fn() as a float; inf when it overflows or divides by an underflowed zero."""
    try:
        return float(fn())
    except (ArithmeticError, ValueError):
        return math.inf


def _follow_registry() -> None:
    """Rebuild the schema's controller and trajectory unions after a registration (a law or
    trajectory registered after import is accepted by :func:`load_scenario`)."""
    fields = Scenario.model_fields
    for name, ann in (
        ("controllers", dict[Name, controller_params_type()]),  # type: ignore[misc]
        ("reference", reference_params_type()),
        ("trajectories", dict[Name, reference_params_type()]),  # type: ignore[misc]
    ):
        fields[name] = FieldInfo.merge_field_infos(fields[name], annotation=ann)
    Scenario.model_rebuild(force=True)


def register_trajectory(cls: type) -> None:
    """Add a trajectory kind: a frozen pydantic ``BaseModel`` and
    :class:`~smctrack.model.reference.Curve` subclass with a ``kind: Literal["name"]`` tag
    (``ValueError`` otherwise, or if the kind exists).  Scenario files accept it in
    ``[reference]`` and ``[trajectories.NAME]`` from then on; :func:`unregister_trajectory`
    removes it."""
    kind = getattr(cls, "model_fields", {}).get("kind")
    if not (isinstance(cls, type) and issubclass(cls, BaseModel) and issubclass(cls, Curve)):
        raise ValueError("register_trajectory: the class must subclass BaseModel and Curve")
    if kind is None or not isinstance(kind.default, str):
        raise ValueError(f"register_trajectory: {cls.__name__} needs a kind tag with a default")
    if kind.default in TRAJECTORIES:
        raise ValueError(f"register_trajectory: kind {kind.default!r} exists already")
    TRAJECTORIES[kind.default] = cls
    _follow_registry()


def unregister_trajectory(kind: str) -> None:
    """Remove a trajectory kind added by :func:`register_trajectory` (the library's stay:
    ``ValueError``)."""
    if kind in _LIBRARY_TRAJECTORIES:
        raise ValueError(f"unregister_trajectory: {kind!r} is a library trajectory")
    if TRAJECTORIES.pop(kind, None) is None:
        raise KeyError(f"unregister_trajectory: no trajectory kind {kind!r}")
    _follow_registry()


#: the trajectory kinds of the library (they cannot be unregistered)
_LIBRARY_TRAJECTORIES = frozenset(TRAJECTORIES)
CONTROLLERS.on_change(_follow_registry)


def _cross_field_problems(sc: Scenario) -> list[tuple[str, str]]:
    """Conditions that involve several fields (or derived quantities), as (path, message)."""
    out = _grid_problems(sc) + _plant_problems(sc)
    bound = sc.control.state_bound
    for k, v in zip("x y phi u w".split(), sc.initial.as_tuple(), strict=True):
        if abs(v) > bound:
            out.append(
                (f"initial.{k}", f"must lie within control.state_bound = {bound:g}, got {v:g}")
            )
    out.extend(_name_problems(sc))
    for lab in sc.kinematics or {}:
        if lab not in sc.controllers:
            out.append(
                (f"kinematics.{lab}", f"unknown controller (known: {', '.join(sc.controllers)})")
            )
    out.extend(_realism_problems(sc))
    out.extend(plant_problems(sc.plant, sc.control.period))
    if not out:
        out.extend(model_problems(sc.robot.perturbed(sc.uncertainty), sc.plant))
    if sc.sweep is not None:
        out.extend(_sweep_problems(sc))
    out.extend(tune_problems(sc))
    out.extend(_paths_problems(sc))
    if not out and sc.compare is not None and sc.compare.conditions:
        out.extend(_condition_problems(sc))
    return out


def _realism_problems(sc: Scenario) -> list[tuple[str, str]]:
    """The realism pack's tables against the control period and the motor."""
    out: list[tuple[str, str]] = []
    sen, act, h = sc.sensing, sc.actuation, sc.control.period
    if sen is not None and sen.external_rate is not None and sen.external_rate > (1 + 1e-9) / h:
        out.append(
            (
                "sensing.external_rate",
                f"must be > 0 and <= the control rate 1 / control.period = {1 / h:g} Hz, "
                f"got {sen.external_rate:g}",
            )
        )
    if act is not None and act.bandwidth is not None and sc.motor is not None:
        out.append(
            (
                "actuation.bandwidth",
                "not with a [motor] table (its current loop sets the torque's bandwidth): "
                "remove one of them",
            )
        )
    return out


def _grid_problems(sc: Scenario) -> list[tuple[str, str]]:
    """The time grid: a whole number of control periods, within the sample and RK4 budgets."""
    T, h = sc.final_time, sc.control.period
    if h > T:
        return [("control.period", f"must be <= final_time = {T:g}, got {h:g}")]
    ratio = T / h
    if not ratio <= MAX_SAMPLES:
        return [
            (
                "final_time",
                f"final_time / control.period = {ratio:.3g} samples, "
                f"at most {MAX_SAMPLES:.0e} allowed",
            )
        ]
    n = round(ratio)
    if abs(n * h - T) > 1e-9 * max(1.0, T):
        return [
            (
                "final_time",
                f"must be a whole number of control periods "
                f"({h:g} s), got {T:g} s = {ratio:.6g} periods",
            )
        ]
    if n * sc.control.substeps > MAX_RK4_STEPS:
        return [
            (
                "control.substeps",
                f"samples x substeps = {n * sc.control.substeps:.3g}"
                f" RK4 steps, at most {MAX_RK4_STEPS:.0e} allowed",
            )
        ]
    return []


def _plant_problems(sc: Scenario) -> list[tuple[str, str]]:
    """The plant: d > 0, and the nominal and true plants' derived masses are finite."""
    out: list[tuple[str, str]] = []
    rb = sc.robot
    if not rb.d > 0:
        out.append(
            (
                "robot.d",
                f"must be > 0: the reference robot is built with the plant's "
                f"tracked-point offset d, got {rb.d!r}",
            )
        )
    for where, p in (("robot", rb), ("uncertainty", rb.perturbed(sc.uncertainty))):
        bad = [
            name
            for name, fn in (
                ("mbar", lambda p=p: p.mbar),
                ("Ibar", lambda p=p: p.Ibar),
                ("m_c d", lambda p=p: p.m_c * p.d),
            )
            if not math.isfinite(_safe(fn))
        ]
        if bad:
            plant = "nominal" if where == "robot" else "true (nominal x uncertainty)"
            out.append(
                (
                    where,
                    f"the {plant} plant's {', '.join(bad)} overflow(s): the values "
                    "are too large (or r too small) to simulate",
                )
            )
            break  # the true plant inherits the nominal plant's overflow
    return out


def _paths_problems(sc: Scenario) -> list[tuple[str, str]]:
    """Every path ([reference], [trajectories.NAME]) on the run's grid and robot."""
    out: list[tuple[str, str]] = []
    T, h, bound, d = sc.final_time, sc.control.period, sc.control.state_bound, sc.robot.d
    paths = [("reference", sc.reference)] + [
        (f"trajectories.{path_segment(k)}", v) for k, v in sc.trajectories.items()
    ]
    for where, ref in paths:
        out.extend(_cycle_problems(where, ref, T, h))
        if isinstance(ref, Circle) and d > 0 and not ref.radius > d:
            # the heading error a = phi_r - tangent angle obeys a' = -(speed/d) sin a - speed/R:
            # from a = 0 it settles at sin a = -d/R (u_r > 0 throughout) iff R > d, else it
            # passes -pi/2 and the reference robot reverses
            out.append(
                (
                    f"{where}.radius",
                    f"must be > robot.d = {d:g} (a tighter circle "
                    f"makes the reference robot reverse), got "
                    f"{ref.radius:g}",
                )
            )
        try:  # the same path is checked once (a sweep validates one scenario per run)
            out.extend(_path_problems_cached(where, ref, T, bound, d))
        except TypeError:  # an unhashable curve
            out.extend(_path_problems(where, ref, T, bound, d))
    return out


def _name_problems(sc: Scenario) -> list[tuple[str, str]]:
    """Names of one table that differ only in case (they name the same file on macOS and
    Windows)."""
    out = []
    for table, names in (
        ("controllers", list(sc.controllers)),
        ("trajectories", [OWN_REFERENCE, *sc.trajectories]),
        ("compare.conditions", list((sc.compare.conditions if sc.compare else None) or ())),
    ):
        seen: dict[str, str] = {}
        for n in names:
            first = seen.setdefault(n.lower(), n)
            if first != n:
                out.append(
                    (
                        field_path([*table.split("."), n]),
                        f"differs from '{first}' only in case (the two would name the same "
                        "file on a case-insensitive file system); rename one",
                    )
                )
    return out


def _sweep_problems(sc: Scenario) -> list[tuple[str, str]]:
    """[sweep.vary] paths that name no numeric field of the scenario, or fields a sweep cannot
    vary (the study tables, the time grid, the noise seed, integer fields with non-whole
    values); checked at load, not at the first run."""
    data = _override_data(sc)  # (the runs of a sweep are built without these tables)
    out: list[tuple[str, str]] = []
    if sc.sweep is None:
        return out
    for path, dist in sc.sweep.vary.items():
        where = field_path(["sweep", "vary", path])
        table = path.split(".", 1)[0]
        if table in _STUDY_TABLES:
            out.append((where, f"the [{table}] table does not enter a sweep's runs"))
            continue
        try:
            keys = field_paths(data, path, Scenario)
        except ValueError as exc:
            out.append((where, str(exc).removeprefix(f"sweep.vary.{path}: ")))
            continue
        kinds = field_kinds(data, keys)
        if len(kinds) > 1:  # one drawn value, one column of runs.csv: one kind of field
            out.append(
                (
                    where,
                    "matches integer and non-integer fields (an integer field runs a rounded "
                    "draw); vary them under separate paths",
                )
            )
            continue
        if set(keys) & _GRID_FIELDS and not _one_value(dist):
            out.append(
                (
                    where,
                    "the time grid (control.period, control.substeps, final_time) is shared by "
                    "every run of a sweep (one batch kernel runs them): draw one value of it "
                    "or set it in the scenario",
                )
            )
            continue
        if ("noise", "seed") in keys:  # (run_scenario_of sets it: a draw would be ignored)
            out.append(
                (
                    where,
                    "noise.seed is drawn for each run from the sweep's seed (--seed or "
                    "[sweep] seed); it cannot be varied",
                )
            )
            continue
        if kinds == {"integer"} and dist.values is not None:
            bad = next((v for v in dist.values if whole_number_problem(data, keys, v)), None)
            if bad is not None:
                out.append((f"{where}.values", whole_number_problem(data, keys, bad) or ""))
    return out


#: the tables that say how to study the scenario: no field of theirs enters a run
_STUDY_TABLES = ("compare", "sweep", "tune")
#: the fields of the time grid, which every run of one batch shares (engine/batch.py)
_GRID_FIELDS = {("control", "period"), ("control", "substeps"), ("final_time",)}


def _one_value(dist) -> bool:
    """Whether the draws of ``dist`` (a :class:`~.distributions.Distribution`) are all the same."""
    if dist.dist == "choice":
        return len(set(dist.values or ())) == 1
    if dist.dist == "uniform":
        return dist.low == dist.high
    return dist.std == 0.0


def _override_data(sc: Scenario) -> dict:
    """The scenario as plain (JSON-mode) data that a condition's overrides (and a sweep's draws)
    apply to: without the tables that say how to study it ([compare], [sweep], [tune])."""
    data = sc.model_dump(mode="json", exclude_none=True)
    for table in _STUDY_TABLES:
        data.pop(table, None)
    return data


#: fields a condition cannot override: compare's outputs report one time grid for every case
_SHARED_GRID = ("final_time", "control.period")


def _apply_overrides(sc: Scenario, name: str) -> Scenario:
    """The scenario under condition ``name`` (raises ``ValueError`` with a ``(path, message)``
    pair as its argument for a bad path, ``ValidationError`` for an invalid result)."""
    assert sc.compare is not None and sc.compare.conditions is not None
    cond = sc.compare.conditions[name]
    data = _override_data(sc)
    for path, value in cond.overrides.items():
        if path.startswith(_SHARED_GRID):  # (compare reports one final time and period)
            where = field_path(["compare", "conditions", name, path])
            raise ValueError(
                (
                    where,
                    "the cases of a compare share one time grid (final_time and "
                    "control.period cannot be overridden)",
                )
            )
        try:
            keys = field_paths(data, path, Scenario)
        except ValueError as exc:
            where = field_path(["compare", "conditions", name, path])
            raise ValueError((where, str(exc).removeprefix(f"sweep.vary.{path}: "))) from None
        whole = whole_number_problem(data, keys, value)
        if whole is not None:  # (it would run rounded while the outputs report the value)
            raise ValueError((field_path(["compare", "conditions", name, path]), whole))
        for k in keys:
            set_field(data, k, value)
    data["compare"] = sc.compare.model_dump(mode="json", exclude_none=True)
    data["compare"].pop("conditions", None)
    return Scenario.model_validate(data)


def condition_scenario(sc: Scenario, name: str) -> Scenario:
    """The scenario under ``[compare.conditions.NAME]``: its overrides applied (as ``[sweep.vary]``
    applies a draw), validated, without conditions (``ValueError`` for an unknown name).

    Examples:
        >>> import smctrack as st
        >>> from smctrack.studies.scenario import condition_scenario
        >>> sc = st.builtin_scenario("mujoco")
        >>> condition_scenario(sc, "mu_0_1").plant.friction
        0.1
    """
    conds = (sc.compare.conditions if sc.compare else None) or {}
    if name not in conds:
        raise ValueError(
            f"compare.conditions: no condition {name!r} (known: {', '.join(conds) or 'none'})"
        )
    return _apply_overrides(sc, name)


def _condition_problems(sc: Scenario) -> list[tuple[str, str]]:
    """Each ``[compare.conditions.NAME]``: its paths name numbers of the scenario, and the
    scenario under it is valid (an invalid value is reported at its override's path)."""
    assert sc.compare is not None and sc.compare.conditions is not None
    out: list[tuple[str, str]] = []
    for name, cond in sc.compare.conditions.items():
        try:
            _apply_overrides(sc, name)
        except ValidationError as exc:
            for line in validation_error_lines(exc):
                hit = next((p for p in cond.overrides if line.startswith(f"{p}: ")), None)
                if hit is not None:
                    where = field_path(["compare", "conditions", name, hit])
                    out.append((where, line.removeprefix(f"{hit}: ")))
                else:
                    where = field_path(["compare", "conditions", name])
                    out.append((where, f"the scenario under this condition is invalid: {line}"))
        except ValueError as exc:
            out.append(exc.args[0])
    return out


def _cycle_problems(where: str, ref, T: float, h: float) -> list[tuple[str, str]]:
    """The reference robot's cost and the loop's view of the path, bounded (see
    :data:`MAX_PATH_CYCLES`, :data:`MIN_SAMPLES_PER_CYCLE`).

    A sinusoid's velocity oscillates at omega, a figure-eight's y motion at 2 omega, a circle's
    velocity turns at speed / radius; a spline path has one piece per row interval.
    """
    kind = getattr(ref, "kind", None)
    if kind in ("waypoints", "csv"):
        t = ref._table()[:, 0]
        pieces = int(np.count_nonzero((t > 0.0) & (t < T))) + 1
        if pieces > MAX_PATH_CYCLES:
            field = "points" if kind == "waypoints" else "file"
            return [
                (
                    f"{where}.{field}",
                    f"the spline has {pieces} pieces within the run "
                    f"(0 <= t <= final_time), at most "
                    f"{MAX_PATH_CYCLES:.0e} allowed (the reference robot's "
                    "heading solver needs several steps per piece); use "
                    "fewer rows",
                )
            ]
        return []
    if kind == "sinusoid" and ref.amplitude > 0:
        field, what, rate, per = "omega", "omega", ref.omega, 1.0
    elif kind == "figure_eight":
        field, what, rate, per = "omega", "2 omega (the y motion)", 2 * ref.omega, 2.0
    elif kind == "circle":
        field, what, per = "speed", "speed / radius", 1.0 / ref.radius
        rate = _safe(lambda: abs(ref.rate))
    else:
        return []
    # largest rate allowed by each bound, then as the field's largest value (rate = per x field)
    most_cost = 2 * math.pi * MAX_PATH_CYCLES / T
    most_samples = 2 * math.pi / (MIN_SAMPLES_PER_CYCLE * h)
    cycles = _safe(lambda: rate * T / (2 * math.pi))
    out = []
    if cycles > MAX_PATH_CYCLES * (1 + 1e-9):
        out.append(
            (
                f"{where}.{field}",
                f"{what} x final_time / 2 pi = {cycles:.3g} cycles of the path in the run, "
                f"at most {MAX_PATH_CYCLES:.0e} allowed (the reference robot's heading "
                f"solver needs 5-12 steps per cycle); need {field} <= "
                f"{most_cost / per:.3g}",
            )
        )
    if rate * h * MIN_SAMPLES_PER_CYCLE > 2 * math.pi * (1 + 1e-9):
        out.append(
            (
                f"{where}.{field}",
                f"{what} = {rate:.3g} rad/s leaves {2 * math.pi / (rate * h):.3g} control "
                f"samples per cycle (control.period = {h:g} s), at least "
                f"{MIN_SAMPLES_PER_CYCLE} needed; need {field} <= {most_samples / per:.3g}",
            )
        )
    return out


@functools.lru_cache(maxsize=256)
def _path_problems_cached(where, ref, T, bound, d) -> tuple:
    return tuple(_path_problems(where, ref, T, bound, d))


def _path_problems(where, ref, T, bound, d) -> list[tuple[str, str]]:
    """Problems of one path over [0, T]: overflow, leaving state_bound, too stiff for d."""
    overflow = [(where, "its speed or acceleration overflows; use smaller values")]
    try:  # sampled on the run's span (every curve of the library is vectorised over t)
        tt = np.linspace(0.0, T, 2001)
        with np.errstate(all="ignore"):
            pos = np.asarray(ref.position(tt), dtype=float)
            vel = np.asarray(ref.velocity(tt), dtype=float)
            acc = np.asarray(ref.acceleration(tt), dtype=float)
    except (OverflowError, FloatingPointError):
        return overflow
    except Exception:  # noqa: BLE001 - the curve's own validator reports its problems
        return []
    with np.errstate(all="ignore"):
        speed = float(np.max(np.hypot(vel[:, 0], vel[:, 1])))
        accel = float(np.max(np.hypot(acc[:, 0], acc[:, 1])))
    if not (np.all(np.isfinite(pos)) and math.isfinite(speed) and math.isfinite(accel)):
        return overflow
    x_far, y_far = float(np.max(np.abs(pos[:, 0]))), float(np.max(np.abs(pos[:, 1])))
    if not (x_far <= bound and y_far <= bound):
        return [
            (
                where,
                f"the path reaches |x| = {x_far:.3g}, |y| = {y_far:.3g} "
                f"before final_time, beyond control.state_bound = {bound:g} "
                "(the run would stop as diverged)",
            )
        ]
    if d > 0 and T * speed / d > MAX_HEADING_STIFFNESS:
        return [
            (
                "robot.d",
                f"too small for {where}: final_time x peak speed / d = "
                f"{T * speed / d:.3g} exceeds {MAX_HEADING_STIFFNESS:.0e} "
                "(the reference robot's heading is too stiff to integrate); "
                f"need d >= {T * speed / MAX_HEADING_STIFFNESS:.3g}",
            )
        ]
    return []


def validation_error_lines(exc: Exception, source: str | None = None) -> list[str]:
    """One printable line ``SOURCE: field.path: message`` per problem of a pydantic
    ValidationError of :class:`Scenario`, as the loader reports them (e.g. for a sweep draw);
    without ``source`` the lines start at the field path.  Another exception gives one line
    (:func:`smctrack.studies.errors.error_lines`)."""
    return error_lines(exc, Scenario, source)


_format_errors = validation_error_lines


# --------------------------------------------------------------------------------------------
# reading and writing


def _tuples(data):
    """TOML arrays -> tuples, so strict validation accepts them for tuple fields."""
    if isinstance(data, dict):
        return {k: _tuples(v) for k, v in data.items()}
    if isinstance(data, list | tuple):
        return tuple(_tuples(v) for v in data)
    return data


def _validate(data, base_dir=None) -> Scenario:
    """Strict validation: no boolean or string is taken for a number, no float for an integer."""
    return Scenario.model_validate(_tuples(data), strict=True, context={"base_dir": base_dir})


def loads_scenario(text: str, source: str = "<string>", base_dir=None) -> Scenario:
    """Parse and validate TOML text; raises :class:`ScenarioError` listing every problem.

    Relative file names (CSV paths) resolve against ``base_dir`` (default: the working
    directory)."""
    too_deep = (
        f"tables and arrays nested more than {MAX_NESTING} levels deep "
        f"(at most {MAX_NESTING} allowed)"
    )
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError([oneline(f"{source}: not valid TOML: {exc}")]) from None
    except RecursionError:  # the parser recurses per level of nested arrays / inline tables
        raise ScenarioError([oneline(f"{source}: not valid TOML: {too_deep}")]) from None
    deep = _too_deep(data, MAX_NESTING)
    if deep is not None:
        raise ScenarioError([oneline(f"{source}: {field_path(deep)}: {too_deep}")])
    data = _with_include(data, source, base_dir)
    try:
        sc = _validate(data, base_dir)
    except ValidationError as exc:
        raise ScenarioError(validation_error_lines(exc, source)) from None
    except RecursionError:  # pragma: no cover - the nesting is bounded above
        raise ScenarioError([oneline(f"{source}: {too_deep}")]) from None
    return sc


#: the tables a ``[robot] include`` file may hold (what ``smctrack identify`` writes)
INCLUDE_TABLES = ("robot", "uncertainty")


def _with_include(data: dict, source: str, base_dir) -> dict:
    """``[robot] include = "FILE"``: the [robot] (and [uncertainty]) tables of FILE (a path
    relative to the scenario's folder; robot.toml of ``smctrack identify``), each key
    overridden by the scenario's own keys of that table.  The included values are validated
    against FILE (one line per problem naming it)."""
    robot = data.get("robot")
    if not isinstance(robot, dict) or "include" not in robot:
        return data
    name = robot["include"]
    where = f"{source}: robot.include"
    if not isinstance(name, str) or not name:
        raise ScenarioError([f"{where}: must be a file name (a string), got {name!r}"])
    path = Path(base_dir or ".") / name
    try:
        if path.exists() and not path.is_file():
            raise ScenarioError([oneline(f"{where}: {path}: not a regular file")])
        inc = tomllib.loads(path.read_text(encoding="utf-8-sig"))
    except FileNotFoundError:
        raise ScenarioError(
            [
                oneline(
                    f"{where}: {path}: no such file (the path is relative to the scenario's folder)"
                )
            ]
        ) from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ScenarioError([oneline(f"{where}: {path}: not valid TOML: {exc}")]) from None
    except RecursionError:
        raise ScenarioError(
            [oneline(f"{where}: {path}: not valid TOML: nested too deeply")]
        ) from None
    except OSError as exc:
        raise ScenarioError(
            [oneline(f"{where}: {path}: cannot read: {exc.strerror or exc}")]
        ) from None
    allowed = " and ".join(f"[{t}]" for t in INCLUDE_TABLES)
    problems = [
        f"{path}: [{k}]: an included file holds only {allowed}"
        for k in inc
        if k not in INCLUDE_TABLES
    ]
    if not isinstance(inc.get("robot"), dict):
        problems.append(f"{path}: no [robot] table (robot.include names a robot.toml)")
    elif "include" in inc["robot"]:
        problems.append(f"{path}: robot.include: an included file cannot include another")
    for table, cls in (("robot", RobotParams), ("uncertainty", Uncertainty)):
        if not problems and isinstance(inc.get(table), dict):
            try:
                cls.model_validate(inc[table], strict=True)
            except ValidationError as exc:
                problems += [f"{path}: {table}.{line}" for line in error_lines(exc, cls, None)]
        elif table in inc and not isinstance(inc[table], dict):
            problems.append(f"{path}: {table}: must be a table")
    if problems:
        raise ScenarioError([oneline(p) for p in problems])
    out = dict(data)
    out["robot"] = {**inc["robot"], **{k: v for k, v in robot.items() if k != "include"}}
    if "uncertainty" in inc:
        own = data.get("uncertainty")
        out["uncertainty"] = {**inc["uncertainty"], **(own if isinstance(own, dict) else {})}
    return out


def _too_deep(data, most: int) -> list | None:
    """The top-level key under which tables / arrays nest deeper than ``most`` levels, else
    None (iterative: a TOML table header can hold 50,000 dotted keys)."""
    stack: list[tuple[Any, list]] = [(data, [])]
    while stack:
        node, path = stack.pop()
        if len(path) > most:
            return path[:1]
        if isinstance(node, dict):
            stack.extend((v, [*path, k]) for k, v in node.items())
        elif isinstance(node, list | tuple):
            stack.extend((v, [*path, i]) for i, v in enumerate(node))
    return None


def load_scenario(path) -> Scenario:
    """Read and validate a scenario file (TOML, docs/scenario-format.md).

    Raises :class:`ScenarioError` listing every problem, each naming the file and the field
    (also for a missing file, non-UTF-8 bytes or TOML syntax errors).  Relative paths inside
    the file (a ``csv`` path's ``file``) are resolved against the file's folder.

    Examples:
        >>> import smctrack as st
        >>> sc = st.load_scenario("my.toml")                 # doctest: +SKIP
    """
    path = Path(path)
    try:
        if path.exists() and not path.is_file():  # a folder, a device, a pipe: never read
            raise ScenarioError([oneline(f"{path}: cannot read: not a regular file")])
        text = path.read_text(encoding="utf-8-sig")  # a leading byte-order mark is fine
    except FileNotFoundError:
        raise ScenarioError([oneline(f"{path}: no such file")]) from None
    except UnicodeDecodeError as exc:
        raise ScenarioError(
            [oneline(f"{path}: not UTF-8 text: {exc.reason} at byte {exc.start}")]
        ) from None
    except OSError as exc:
        raise ScenarioError([oneline(f"{path}: cannot read: {exc.strerror or exc}")]) from None
    return loads_scenario(text, str(path), base_dir=path.parent)


def dump_scenario(scenario: Scenario) -> str:
    """TOML text of ``scenario`` that :func:`loads_scenario` reads back to an equal Scenario
    (every field written out, defaults included; comments are not kept: ``smctrack show``
    prints a built-in file with its comments).

    Examples:
        >>> import smctrack as st
        >>> sc = st.builtin_scenario("paper")
        >>> st.loads_scenario(st.dump_scenario(sc)) == sc
        True
    """
    data = scenario.model_dump(mode="python", exclude_none=True)
    if not data.get("trajectories"):
        data.pop("trajectories", None)
    return tomli_w.dumps(data)

"""The registry of dynamic control laws: the single source of what a law is.

A law is one :class:`ControllerSpec`: its frozen pydantic parameter class (the ``kind`` tag, the
gains, ``as_array()`` -- the gain vector its kernel reads), its title, colour and source.  The
scenario schema, plot titles and colours, docs tables and test parametrisation read the registry
(:data:`LAWS`, also published as ``smctrack.CONTROLLERS``).

The built-in laws (``smctrack.control.smc``) are compiled into the kernels under their kernel
``code`` (one compiled, disk-cached kernel runs them all).  A law registered at run time brings
its per-channel function instead::

    channel(g, t, h, eps1, eps2, s0, z) -> (s, accel, z_next)
    offset(g, eps1, eps2) -> s0                        (optional: the surface offset at t = 0)

(``g``: the gain tuple of ``as_array()``, ``t`` time since the start, ``h`` the control period,
``accel`` enters taubar = Mbar0 (V_d' + accel) + Cbar0 V, ``z`` a per-channel state.)  The
kernels are relinked to call it in place of the built-in dispatch (:mod:`smctrack.kernel.relink`):
compiled once per process and law, inlined as the built-in laws are.

Everything a caller needs of a law is on its spec: its gain count (:attr:`ControllerSpec.n_gains`),
the gains ``smctrack tune`` searches (:attr:`ControllerSpec.tunable`) and the kernel to run
(:meth:`ControllerSpec.kernel`).
"""

from __future__ import annotations

import hashlib
import inspect
import itertools
import json
import marshal
import math
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import TYPE_CHECKING, Any, ClassVar, NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict

__all__ = [
    "ControllerSpec",
    "Tunable",
    "tunable_from_fields",
    "LawRegistry",
    "LAWS",
    "register_law",
    "unregister_law",
    "laws_digest",
]

#: first kernel code handed to a law registered at run time (built-in codes are below it)
FIRST_REGISTERED_CODE = 100
#: decades either side of a field's default in a search range derived from its bounds
#: (:func:`tunable_from_fields`)
DEFAULT_DECADES = 2


class Tunable(NamedTuple):
    """A tunable gain's default search range (``smctrack tune``, :mod:`smctrack.studies.tune`).

    ``scale``: ``"log"`` or ``"linear"`` sampling in [low, high]; ``"odd-ratio"`` (key ``pq``):
    the pair of odd integers (p, q) with low < p/q < high, one choice among the valid pairs;
    ``above="pq"``: the value sampled is the offset above p/q (NFTSM's gamma > p/q).
    """

    low: float
    high: float
    scale: str = "log"
    above: str | None = None


def _bounds(info) -> tuple[float | None, float | None]:
    """(lower, upper) limits of a pydantic field (gt / ge, lt / le), None where it has none."""
    lo = hi = None
    for m in info.metadata:
        for name in ("gt", "ge"):
            if getattr(m, name, None) is not None:
                lo = float(getattr(m, name))
        for name in ("lt", "le"):
            if getattr(m, name, None) is not None:
                hi = float(getattr(m, name))
    return lo, hi


def tunable_from_fields(params: type[LawParams]) -> dict[str, Tunable]:
    """The search space of a law that declares no ``TUNABLE``, from its fields' bounds: each
    ``float`` field with a finite default v, bounded on both sides, linear between its bounds;
    bounded below by 0 or more only (``gt=0``, say) with v > 0, log-scale over
    [max(bound, v / 100), 100 v] (:data:`DEFAULT_DECADES` decades either side).  Other fields
    (ints, tags, unbounded floats) are not tuned: declare ``TUNABLE`` to tune them."""
    out: dict[str, Tunable] = {}
    for name, info in params.model_fields.items():
        v = info.default
        if name == "kind" or info.annotation is not float or not isinstance(v, int | float):
            continue
        lo, hi = _bounds(info)
        span = 10.0**DEFAULT_DECADES
        if not math.isfinite(v) or lo is None:
            continue
        if hi is not None:
            if lo < hi:
                out[name] = Tunable(lo, hi, "linear")
        elif lo >= 0 and v > 0 and v * span > lo:
            out[name] = Tunable(max(lo, v / span), v * span, "log")
    return out


class LawParams(BaseModel):
    """Base of every dynamic-law parameter set (the type of ``Setup.controller``): frozen,
    unknown keys rejected.

    Each law sets ``kind`` (its key in ``CONTROLLERS``, a literal tag) and ``as_array()`` (the
    gain vector its kernel reads).

    Examples:
        >>> import smctrack as st
        >>> law = st.TNTSMParams()
        >>> isinstance(law, st.LawParams), law.kind, st.CONTROLLERS[law.kind].params is type(law)
        (True, 'tntsm', True)
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    if TYPE_CHECKING:
        # declared for the type checker only: as a pydantic field here it would move ``kind``
        # to the front of every law's fields (and of its dumped table)
        kind: str

    #: the gains ``smctrack tune`` searches, with default ranges (none: not tunable)
    TUNABLE: ClassVar[dict[str, Tunable]] = {}

    def as_array(self) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError


@dataclass(frozen=True)
class ControllerSpec:
    """Registry entry: a dynamic controller selectable by name (its params' ``kind`` tag).

    ``params``: the frozen :class:`~smctrack.control.smc.LawParams` subclass; ``title`` its
    display name; ``equations`` the paper's equation numbers or the literature source;
    ``color`` its fixed plot colour (None: a free one of the palette); ``ideal_bound``: not a
    realisable controller (compare shows it unranked).  A registered law gives ``channel`` (and
    optionally ``offset``), see the module docstring; ``switch_index`` is the position of a
    switching-function code (0 sign, 1 sat, 2 tanh) in its gain vector, if it has one (the
    batch kernel compiles one specialisation per code).  ``code`` is the kernel's number for
    the law: fixed for built-in laws, assigned by :meth:`LawRegistry.register` otherwise.
    What the engines need of a law is read from here: :attr:`n_gains`, :attr:`tunable` and
    :meth:`kernel`.
    """

    name: str
    params: type[LawParams]
    title: str
    equations: str
    code: int = -1
    color: str | None = None
    ideal_bound: bool = False
    channel: Callable | None = None
    offset: Callable | None = None
    switch_index: int | None = None

    @property
    def builtin(self) -> bool:
        """Compiled into the kernels (no ``channel`` of its own)."""
        return self.channel is None

    @cached_property
    def n_gains(self) -> int:
        """The length of the law's gain vector, ``as_array()`` of its default parameters (the
        built-in laws' ``N_GAINS``-long shared vector; a registered law's own length, the same
        for every value of its parameters)."""
        return len(self.params.model_validate({}).as_array())

    @property
    def tunable(self) -> dict[str, Tunable]:
        """The gains ``smctrack tune`` searches by default: the ``TUNABLE`` its params class
        declares (``{}``: none), else the ranges :func:`tunable_from_fields` derives from the
        fields' bounds."""
        declared = self.params.TUNABLE
        if declared is LawParams.TUNABLE:  # not declared by the law
            return tunable_from_fields(self.params)
        return dict(declared)

    def kernel(self, base: Any, compiled: bool = True) -> Any:
        """The kernel to run this law: ``base`` itself (a compiled kernel) for a built-in law,
        else ``base`` relinked to the law's channel (:meth:`LawRegistry.kernel`, built once per
        process), compiled or plain Python."""
        if self.builtin:  # (a built-in law's plain Python path is the caller's: purepy)
            return base
        return LAWS.kernel(self.name, base, self.n_gains, compiled)

    def digest(self) -> str:
        """sha256 (16 hex) of what a registered law's results depend on besides its gains: the
        code and source of ``channel`` and ``offset`` and the schema of its parameters ("" for
        a built-in law, whose code is in :func:`smctrack.kernel.jitcache.code_hash`).  Functions the
        law calls are not followed: change the law's own code, or re-register it under a new
        name, when they change."""
        if self.builtin:
            return ""
        h = hashlib.sha256(f"{self.name}|{self.switch_index}".encode())
        for fn in (self.channel, self.offset):
            f = getattr(fn, "py_func", fn)  # a numba dispatcher: its Python function
            code = getattr(f, "__code__", None)
            if code is None:
                h.update(b"|")
                continue
            h.update(marshal.dumps(code))
            try:
                h.update(inspect.getsource(code).encode())
            except (OSError, TypeError):  # no source (an interactive session): the code alone
                pass
        schema = self.params.model_json_schema()
        h.update(json.dumps(schema, sort_keys=True, default=str).encode())
        return h.hexdigest()[:16]


@dataclass
class _Entry:
    spec: ControllerSpec
    kernels: dict = field(default_factory=dict)  # (kernel name, n_gains, compiled) -> function


class LawRegistry(Mapping[str, ControllerSpec]):
    """Law name -> :class:`ControllerSpec`, in registration order; :meth:`register`,
    :meth:`unregister` and :meth:`registered` (a context manager) change it, and whoever
    derives from it (the scenario schema) is told through :meth:`on_change`.

    Examples:
        >>> import smctrack as st
        >>> list(st.CONTROLLERS)[:3], st.CONTROLLERS["tntsm"].title
        (['ntsm', 'nftsm', 'tntsm'], 'T-NTSM')
    """

    def __init__(self) -> None:
        self._entries: dict[str, _Entry] = {}
        self._listeners: list[Callable[[], None]] = []
        self._codes = itertools.count(FIRST_REGISTERED_CODE)

    # -- Mapping
    def __getitem__(self, name: str) -> ControllerSpec:
        return self._entries[name].spec

    def __iter__(self) -> Iterator[str]:
        return iter(self._entries)

    def __len__(self) -> int:
        return len(self._entries)

    def __repr__(self) -> str:
        return f"LawRegistry({list(self._entries)})"

    # -- changes
    def register(self, spec: ControllerSpec, *, builtin: bool = False) -> ControllerSpec:
        """Add a law; returns its entry (with its kernel ``code``).  ``ValueError`` when the
        name is taken, the params class does not carry ``kind = name``, a law has no
        ``channel`` (only the built-in laws, compiled into the kernels under their codes, come
        without one: :meth:`register_builtin`), or a registered law's params do not build with
        their defaults (its :attr:`~ControllerSpec.n_gains` is read from them)."""
        if spec.name in self._entries:
            raise ValueError(f"register: a law named {spec.name!r} is registered already")
        if not (isinstance(spec.params, type) and issubclass(spec.params, LawParams)):
            raise ValueError(f"register: params of {spec.name!r} must subclass LawParams")
        kind = spec.params.model_fields.get("kind")
        if kind is None or kind.default != spec.name:
            raise ValueError(
                f"register: {spec.params.__name__} needs the field "
                f'kind: Literal["{spec.name}"] = "{spec.name}"'
            )
        if spec.channel is None:
            if not builtin or any(e.spec.code == spec.code for e in self._entries.values()):
                raise ValueError(f"register: {spec.name!r} needs a channel function")
        else:
            if not callable(spec.channel) or (
                spec.offset is not None and not callable(spec.offset)
            ):
                raise ValueError(f"register: channel and offset of {spec.name!r} must be callable")
            if spec.ideal_bound:
                raise ValueError("register: only the built-in kinematic law is an ideal bound")
            try:
                spec.n_gains  # noqa: B018 - read once: the defaults must give the gain vector
            except Exception as exc:
                raise ValueError(
                    f"register: {spec.params.__name__}() must build with its defaults and give "
                    f"as_array() (its gain count): {exc}"
                ) from None
            spec = replace(spec, code=next(self._codes))
        self._entries[spec.name] = _Entry(spec)
        self._changed()
        return spec

    def register_builtin(self, spec: ControllerSpec) -> ControllerSpec:
        """Add a law compiled into the kernels under ``spec.code`` (``smctrack.control.smc``
        registers its own laws so); its code must be free."""
        return self.register(spec, builtin=True)

    def unregister(self, name: str) -> None:
        """Remove a law registered at run time (built-in laws stay)."""
        entry = self._entries.get(name)
        if entry is None:
            raise KeyError(f"unregister: no law named {name!r}")
        if entry.spec.builtin:
            raise ValueError(f"unregister: {name!r} is a built-in law")
        del self._entries[name]
        self._changed()

    @contextmanager
    def registered(self, spec: ControllerSpec) -> Iterator[ControllerSpec]:
        """``with LAWS.registered(spec) as entry:`` the law exists inside the block only."""
        entry = self.register(spec)
        try:
            yield entry
        finally:
            self.unregister(entry.name)

    def on_change(self, listener: Callable[[], None]) -> None:
        """Call ``listener()`` after every later change."""
        self._listeners.append(listener)

    def _changed(self) -> None:
        for listener in self._listeners:
            listener()

    # -- queries
    def of_code(self, code: int) -> ControllerSpec:
        """The law of kernel code ``code`` (``KeyError`` if none)."""
        for e in self._entries.values():
            if e.spec.code == code:
                return e.spec
        raise KeyError(f"no law has kernel code {code}")

    def params_classes(self) -> tuple[type[LawParams], ...]:
        """The registered parameter classes, in registration order."""
        return tuple(e.spec.params for e in self._entries.values())

    def markdown_table(self) -> str:
        """The docs' table of the laws (docs/scenario-format.md, docs/api/parameters.md; a test
        checks that they hold exactly this)."""
        lines = [
            "| kind | parameters | title | equations / source |",
            "|---|---|---|---|",
        ]
        for e in self._entries.values():
            s = e.spec
            lines.append(f"| `{s.name}` | `{s.params.__name__}` | {s.title} | {s.equations} |")
        return "\n".join(lines) + "\n"

    def kernel(self, name: str, base: Any, n_gains: int, compiled: bool = True) -> Any:
        """``base`` (a compiled kernel) relinked to the registered law ``name`` with a gain
        vector of ``n_gains``: compiled (numba, in memory) or plain Python; built once per
        process."""
        entry = self._entries[name]
        key = (base.py_func.__qualname__, n_gains, compiled)
        if key not in entry.kernels:
            from ..kernel.relink import law_kernel

            entry.kernels[key] = law_kernel(base, entry.spec, n_gains, compiled)
        return entry.kernels[key]


#: the registry of every dynamic law (``smctrack.CONTROLLERS``)
LAWS = LawRegistry()


def register_law(
    params: type[LawParams],
    channel: Callable,
    *,
    title: str | None = None,
    equations: str = "",
    offset: Callable | None = None,
    color: str | None = None,
    switch_index: int | None = None,
) -> ControllerSpec:
    """Register a new dynamic law under its params' ``kind`` (see :class:`ControllerSpec` for
    the arguments and the module docstring for ``channel`` / ``offset``); returns its entry.
    Undo with :func:`unregister_law`."""
    name = params.model_fields["kind"].default if "kind" in params.model_fields else None
    if not isinstance(name, str):
        raise ValueError(f"register_law: {params.__name__} has no kind tag with a default")
    spec = ControllerSpec(
        name,
        params,
        title or name,
        equations,
        color=color,
        channel=channel,
        offset=offset,
        switch_index=switch_index,
    )
    return LAWS.register(spec)


def unregister_law(name: str) -> None:
    """Remove a law added by :func:`register_law` (a built-in law stays: ``ValueError``).

    Scenarios naming it no longer load; tests call it to leave no trace
    (or use ``LAWS.registered(spec)``, a context manager)."""
    LAWS.unregister(name)


def laws_digest(kinds) -> str:
    """The digests (:meth:`ControllerSpec.digest`) of the registered laws among ``kinds`` (law
    names), as ``name=digest`` joined by commas; "" when every law is built in.  Fingerprints of
    outputs (sweeps, tuning studies, output folders) include it, so that results of a law whose
    code changed are not resumed into or mixed with the old ones."""
    specs = sorted({LAWS[k].name: LAWS[k] for k in kinds if k in LAWS}.items())
    return ",".join(f"{n}={d}" for n, spec in specs if (d := spec.digest()))

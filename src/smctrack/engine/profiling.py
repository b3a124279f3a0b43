"""Where a command's seconds go (``--profile``): named phases and numba's compilations.

A :class:`Profile` is made current for a block with :func:`profiling`; library code marks its
phases with :func:`phase` (a no-op when no profile is current).  Phases nest and are exclusive:
the seconds of an inner phase are not counted in the outer one, and numba's compilation (and
loading from the kernel cache) is a phase of its own, ``compile``, wherever it happens, with the
seconds of each top-level specialisation listed apart.  The current profile is a
``contextvars.ContextVar``: per thread and per task, nothing shared between two commands; the
phases and compilations of other threads (``tune --workers``) are not counted.
"""

from __future__ import annotations

import contextlib
import contextvars
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

from numba.core import event, types

__all__ = ["Profile", "profiling", "phase", "COMPILE", "PHASES"]

#: the phase of numba's compilations (and cache loads), timed by numba's own events
COMPILE = "compile"
#: the phases every profile table lists (the commands mark these and a few more)
PHASES = (COMPILE, "reference", "kernel", "figures", "writing")

_CURRENT: contextvars.ContextVar[Profile | None] = contextvars.ContextVar(
    "smctrack_profile", default=None
)


@dataclass
class Profile:
    """Exclusive seconds per phase (in order of first use) and seconds per compiled
    specialisation (``name[literal, ...]``), of one command."""

    phases: dict[str, float] = field(default_factory=dict)
    compiles: dict[str, float] = field(default_factory=dict)
    wall: float = 0.0
    _stack: list[list] = field(default_factory=list, repr=False)  # [name, start, inner]
    _depth: int = field(default=0, repr=False)  # nesting of numba's compile events
    _names: list[str] = field(default_factory=list, repr=False)  # those of the open one

    def enter(self, name: str) -> None:
        self._stack.append([name, time.perf_counter(), 0.0])

    def leave(self) -> float:
        """Close the innermost phase; its exclusive seconds are added to it."""
        name, t0, inner = self._stack.pop()
        total = time.perf_counter() - t0
        self.phases[name] = self.phases.get(name, 0.0) + total - inner
        if self._stack:
            self._stack[-1][2] += total
        return total

    def compile_started(self) -> None:
        if self._depth == 0:
            self.enter(COMPILE)
        self._depth += 1

    def compile_ended(self, what: str) -> None:
        """End of a compile event named ``what``.  A top-level event is filed under the name
        with the most literal arguments among it and its nested events of the same function
        (numba compiles a ``literally`` kernel again, nested in its first compile event)."""
        self._depth -= 1
        self._names.append(what)
        if self._depth == 0:
            base = what.split("[", 1)[0]
            name = max((n for n in self._names if n.split("[", 1)[0] == base), key=len)
            self._names.clear()
            self.compiles[name] = self.compiles.get(name, 0.0) + self.leave()

    @property
    def compile_seconds(self) -> float:
        return self.phases.get(COMPILE, 0.0)

    def rows(self) -> list[tuple[str, float]]:
        """(phase, seconds): the phases of :data:`PHASES` (0 when they did not happen), the
        others in order of first use, then ``other`` (the rest of the wall time: imports,
        parsing, validation, Python between the phases) and ``total``."""
        rest = self.wall - sum(self.phases.values())
        named = {p: self.phases.get(p, 0.0) for p in PHASES} | self.phases
        return [*named.items(), ("other", max(rest, 0.0)), ("total", self.wall)]

    def table(self):
        """A rich table: the phases, then each compiled specialisation."""
        from rich.markup import escape
        from rich.table import Table

        t = Table(title="profile (seconds; phases exclusive of the phases inside them)")
        t.add_column("phase")
        t.add_column("s", justify="right")
        t.add_column("share", justify="right")
        for name, s in self.rows():
            share = f"{100 * s / self.wall:.0f} %" if self.wall > 0 else "-"
            t.add_row(name, f"{s:.3f}", share)
        for what, s in sorted(self.compiles.items(), key=lambda kv: -kv[1]):
            t.add_row(f"  {COMPILE}: {escape(what)}", f"{s:.3f}", "")  # [...] is not markup
        return t


class _CompileListener(event.Listener):
    """numba ``numba:compile`` events -> a profile (top-level events only: a kernel's
    compilation includes the helpers it calls)."""

    def __init__(self, profile: Profile):
        self.profile = profile
        self.thread = threading.get_ident()  # the profile's phases are this thread's

    def on_start(self, ev) -> None:
        if threading.get_ident() == self.thread:
            self.profile.compile_started()

    def on_end(self, ev) -> None:
        if threading.get_ident() == self.thread:
            self.profile.compile_ended(_specialisation(ev.data))


def _specialisation(data: dict) -> str:
    """``_soa_block[kind=2, frame=0, ...]``: the function and its literal arguments."""
    fn = getattr(data.get("dispatcher"), "py_func", None)
    if fn is None:
        return "?"
    names = fn.__code__.co_varnames[: fn.__code__.co_argcount]
    lits = [
        f"{n}={a.literal_value}"
        for n, a in zip(names, data.get("args", ()), strict=False)
        if isinstance(a, types.Literal)
    ]
    return f"{fn.__qualname__}[{', '.join(lits)}]" if lits else fn.__qualname__


@contextlib.contextmanager
def profiling() -> Iterator[Profile]:
    """Make a fresh :class:`Profile` current for the block (its ``wall`` is the block's time)."""
    prof = Profile()
    listener = _CompileListener(prof)
    token = _CURRENT.set(prof)
    event.register("numba:compile", listener)
    t0 = time.perf_counter()
    try:
        yield prof
    finally:
        prof.wall = time.perf_counter() - t0
        event.unregister("numba:compile", listener)
        _CURRENT.reset(token)


@contextlib.contextmanager
def phase(name: str) -> Iterator[None]:
    """Time the block as phase ``name`` of the current profile (nothing without one)."""
    prof = _CURRENT.get()
    if prof is None:
        yield
        return
    prof.enter(name)
    try:
        yield
    finally:
        prof.leave()

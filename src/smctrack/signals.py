"""SIGINT and SIGTERM of the ``smctrack`` command: one line and status 130 / 143, never a
traceback, from the entry point's first statement to the process's exit (only Python's own
start-up, some tens of milliseconds, comes before it).

:func:`smctrack.__main__.main` (the command's entry point) installs a :class:`SignalLatch`
before it imports anything else; while a command runs (:meth:`SignalLatch.raising`) a signal
raises in the main thread as Python's own SIGINT handler does, so that every job cleans up as on
Ctrl-C; before the command starts and after it has ended the latch only remembers the signal,
and the entry point ends the process with the line that says what the signal left.  This module
imports nothing beyond the standard library.
"""

from __future__ import annotations

import signal
import sys

TYPE_CHECKING = False  # (typing's, without importing typing: this module runs first)
if TYPE_CHECKING:
    from collections.abc import Callable
    from pathlib import Path

__all__ = ["Terminated", "SignalLatch", "HANDLED", "exit_code", "installed", "what_was_left", "run"]

#: the signals the command handles
HANDLED = (signal.SIGINT, signal.SIGTERM)


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so that every job cleans up as on Ctrl-C."""


def exit_code(signum: int | None) -> tuple[int, str]:
    """(exit status, word) of a command ended by ``signum``: (143, "terminated") for SIGTERM,
    else (130, "interrupted")."""
    return (143, "terminated") if signum == signal.SIGTERM else (130, "interrupted")


class SignalLatch:
    """The SIGINT / SIGTERM handler of a command, which remembers the signal.

    Inside :meth:`raising` it raises its exception in the main thread as Python's own handler
    does; a long job also calls :meth:`check` between its steps (a sweep after every chunk),
    which raises it again if it was lost -- Python drops an exception raised inside a
    ``__del__`` method or a weakref callback ("Exception ignored in ..."), and a Ctrl-C landing
    there let a sweep run to its end with exit status 0.  Outside :meth:`raising` (while the
    command's modules import, after it has written its outputs) it only remembers the signal.
    """

    def __init__(self) -> None:
        self.signum: int | None = None
        self._raising = 0
        #: the output folders the command completed (filled by the command group)
        self.completed: list[Path] = []
        #: set once the command printed the signal's line itself (the entry point prints none)
        self.reported = False
        self._previous: dict[int, Callable | int | None] = {}

    def handler(self, signum, frame):
        self.signum = signum
        if self._raising:
            self.check()

    def install(self) -> SignalLatch:
        """Handles SIGINT and SIGTERM with :meth:`handler`; a signal ignored when the process
        started (``cmd &`` in a script ignores SIGINT) stays ignored."""
        for s in HANDLED:
            if signal.getsignal(s) is not signal.SIG_IGN:
                self._previous[s] = signal.signal(s, self.handler)
        return self

    def restore(self) -> None:
        """The handlers :meth:`install` replaced."""
        for s, h in self._previous.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)
        self._previous.clear()

    def raising(self) -> _Raising:
        """A context: while the command runs in it, a signal raises at once (one that arrived
        before raises on entry)."""
        return _Raising(self)

    def unraisable(self, hook):
        """A ``sys.unraisablehook`` that keeps quiet about the signal's own exception when
        Python drops it (numba's compile callbacks are ctypes callbacks: a Ctrl-C landing in
        one printed a traceback before the one line); :meth:`check` raises it again."""

        def quiet(unraisable):
            if not (
                self.signum is not None and isinstance(unraisable.exc_value, KeyboardInterrupt)
            ):
                hook(unraisable)

        return quiet

    def check(self) -> None:
        if self.signum is not None:
            raise Terminated() if self.signum == signal.SIGTERM else KeyboardInterrupt()

    def fired(self) -> bool:
        """Whether a signal arrived: an exception raised after it is taken as the signal's (a
        Ctrl-C landing in numba's compile callbacks is swallowed there, and the compile then
        fails with ``RuntimeError: no compiled object yet``)."""
        return self.signum is not None


class _Raising:
    """:meth:`SignalLatch.raising` (a class: ``contextlib`` costs start-up time)."""

    def __init__(self, latch: SignalLatch) -> None:
        self.latch = latch

    def __enter__(self) -> SignalLatch:
        self.latch._raising += 1
        try:
            self.latch.check()
        except BaseException:
            self.latch._raising -= 1
            raise
        return self.latch

    def __exit__(self, *exc) -> None:
        self.latch._raising -= 1


_INSTALLED: list[SignalLatch] = []  # the entry point's latch, while the process runs


def installed() -> SignalLatch | None:
    """The latch :func:`smctrack.__main__.main` installed for this process, if any."""
    return _INSTALLED[-1] if _INSTALLED else None


def what_was_left(completed) -> str:
    """What a signal left where no folder was left incomplete: the last of the folders
    ``completed`` (after the job had finished), else nothing."""
    if completed:
        return f"after the job had finished: {completed[-1]} is complete"
    return "nothing was written to the output folder; rerun the command"


def run(main: Callable[[], object]) -> None:
    """Runs the command ``main`` (it imports the CLI and calls it) under a :class:`SignalLatch`
    installed first, and exits: with the command's status, or 130 / 143 and one line when a
    signal arrived at any time."""
    latch = SignalLatch().install()
    _INSTALLED.append(latch)
    code: str | int | None = 0
    try:
        try:
            main()
        except SystemExit as exc:
            code = exc.code
        except KeyboardInterrupt:  # raised by Python's handler before install(): not ours
            latch.signum = latch.signum or signal.SIGINT
    except KeyboardInterrupt:  # (a second signal while the first one's exception unwound)
        latch.signum = latch.signum or signal.SIGINT
    # the exit status is decided now: from here on a signal is ignored, in every thread (the
    # disposition is the process's) and through Python's finalisation, which keeps an ignored
    # signal ignored but puts back the default action of a handled one (a Ctrl-C during the
    # shutdown killed the process with no line); signal.signal runs a pending handler first
    for s in latch._previous:
        signal.signal(s, signal.SIG_IGN)
    if latch.signum is not None:
        status, word = exit_code(latch.signum)
        if not latch.reported:
            try:
                print(f"{word}: {what_was_left(latch.completed)}", file=sys.stderr, flush=True)
            except Exception:  # (stderr closed: the status still says it)
                pass
        code = status
    sys.exit(code)

"""Ctrl-C and SIGTERM while a tune's study runs: deferred until the trial in flight is stored."""

from __future__ import annotations

import contextlib
import signal
import threading
from typing import Any


@contextlib.contextmanager
def _deferred_signals(got: list[int]):
    """Ctrl-C / SIGTERM while the study runs: the trial in flight finishes and is stored, the
    study stops, then the signal's own handler runs (raises).  A second signal acts at once.
    (A signal inside Optuna's bookkeeping of a trial would leave the trial RUNNING.)"""
    if threading.current_thread() is not threading.main_thread():
        yield got
        return
    previous: dict[int, Any] = {}

    def raise_signal(signum, frame=None):
        """The signal's own handler (it raises), else KeyboardInterrupt."""
        handler = previous[signum]
        if callable(handler):
            handler(signum, frame)
        raise KeyboardInterrupt

    def on_signal(signum, frame):
        if got:  # the second one: do not wait
            raise_signal(signum, frame)
        got.append(signum)

    for sig in (signal.SIGINT, signal.SIGTERM):
        if signal.getsignal(sig) is not signal.SIG_IGN:
            previous[sig] = signal.signal(sig, on_signal)
    try:
        yield got
    except Exception:
        if got:  # an error after the deferred signal ends the study as that signal
            raise_signal(got[0])
        raise
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    if got:
        raise_signal(got[0])

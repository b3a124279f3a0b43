"""The memory budget: a job estimates what it will allocate before it allocates it, and refuses
above the budget with one line naming the estimate and the budget (docs/outputs.md).

The budget is ``SMCTRACK_MEMORY_BUDGET`` (bytes, or with a suffix: ``8G``, ``512M``;
``unlimited`` turns the check off), else :data:`DEFAULT_FRACTION` of the memory available when
the job starts (``MemAvailable`` of ``/proc/meminfo``, else ``os.sysconf``; no check where
neither tells).  The estimates are the arrays a job keeps, from measured peaks
(docs/outputs.md, "Memory budget").
"""

from __future__ import annotations

import math
import os
import re

from ..kernel.layouts import REFERENCE, SIGNALS

__all__ = [
    "ENV_VAR",
    "DEFAULT_FRACTION",
    "MemoryBudgetError",
    "available_bytes",
    "memory_budget",
    "check_memory",
    "format_bytes",
    "runs_bytes",
    "samples_of",
    "check_runs_memory",
]

#: the environment variable that sets the budget
ENV_VAR = "SMCTRACK_MEMORY_BUDGET"
#: the default budget: this fraction of the memory available when the job starts
DEFAULT_FRACTION = 0.5

_SUFFIX = {"": 1, "k": 1e3, "m": 1e6, "g": 1e9, "t": 1e12, "ki": 2**10, "mi": 2**20, "gi": 2**30}
_SIZE = re.compile(r"\s*([0-9.eE+_]+)\s*([kKmMgGtT]i?)?[bB]?\s*")


class MemoryBudgetError(ValueError):
    """A job whose estimated memory exceeds the budget (a ValueError: bad input, status 2)."""


def available_bytes() -> float | None:
    """The memory available to new allocations [bytes], or None when the system does not say."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return float(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def _parse(text: str) -> float:
    if text.strip().lower() in ("unlimited", "inf", "none"):
        return math.inf
    m = _SIZE.fullmatch(text)
    try:
        value = float(m.group(1)) * _SUFFIX[(m.group(2) or "").lower()] if m else math.nan
    except ValueError:
        value = math.nan
    if not value > 0:
        raise MemoryBudgetError(
            f"{ENV_VAR}: expected a number of bytes > 0 (e.g. 8e9, 8G, 512M) or 'unlimited', "
            f"got {text[:40]!r}"
        )
    return value


def memory_budget() -> tuple[float, str]:
    """(the budget [bytes], where it comes from, as the error line says it)."""
    text = os.environ.get(ENV_VAR)
    if text is not None and text.strip():
        return _parse(text), f"{ENV_VAR}={text.strip()}"
    avail = available_bytes()
    if avail is None:
        return math.inf, "the available memory is unknown"
    return (
        DEFAULT_FRACTION * avail,
        f"{DEFAULT_FRACTION:g} of the {format_bytes(avail)} available; {ENV_VAR} sets it",
    )


def format_bytes(n: float) -> str:
    """``n`` bytes as '3.1 GB' / '420 MB'."""
    if n >= 1e9:
        return f"{n / 1e9:.3g} GB"
    return f"{n / 1e6:.3g} MB"


def check_memory(need: float, what: str, hint: str, verb: str = "needs") -> None:
    """:class:`MemoryBudgetError` when ``need`` bytes exceed :func:`memory_budget`:
    ``WHAT needs about N GB of memory, more than the budget of M GB (...); HINT``."""
    budget, source = memory_budget()
    if need > budget:
        raise MemoryBudgetError(
            f"{what} {verb} about {format_bytes(need)} of memory, more than the memory budget "
            f"of {format_bytes(budget)} ({source}); {hint}"
        )


# --------------------------------------------------------------------------------------------
# estimates (constants measured with /usr/bin/time's peak RSS, docs/outputs.md)

#: the interpreter and its libraries (numpy, numba, scipy, the kernels): 250 MB measured
PROCESS_BYTES = 250e6
#: doubles per sample a kept run holds: its signals, its time and the metrics' temporaries
RUN_DOUBLES = SIGNALS.size + 3
#: doubles per sample of a reference robot's samples (and its time)
REFERENCE_DOUBLES = REFERENCE.size + 1
#: doubles per sample while a run's signals are saved (.npz): a copy and the compressed buffer
SAVE_DOUBLES = SIGNALS.size + 10
#: doubles per sample beyond a saved result's arrays while it is loaded and drawn (animate)
LOAD_DOUBLES = 10
#: bytes per run x controller of a sweep's aggregation (the columns of every metric, the
#: summary's sorted copies, runs.csv / runs.parquet streamed): 0.76 GiB at 1e6 runs x 3
SWEEP_CELL_BYTES = 190
#: bytes per run of the chunk a sweep computes (its drawn scenarios and setups): 724 MB peak
#: measured for chunks of 4096 runs
SWEEP_RUN_BYTES = 100e3
#: bytes per robot of a vector env besides its samples (work buffers, parameters, its
#: generator): num_envs 1e4 / 4e4 / 1.5e5 peaked at 284 / 375 / 797 MB (3.0-3.8 kB a robot)
VECTOR_ROBOT_BYTES = 4000
#: bytes per sample, and once, of the figures of the runs (matplotlib's paths)
FIGURE_BYTES_PER_SAMPLE, FIGURE_BYTES = 100, 50e6


def runs_bytes(
    samples: int,
    runs: int,
    references: int = 1,
    signals: bool = False,
    figures: bool = False,
) -> float:
    """The peak of ``runs`` runs of ``samples`` samples kept at once (with ``references``
    reference robots), their signals saved (``signals``) and figures drawn (``figures``)."""
    per_sample = 8 * (runs * RUN_DOUBLES + references * REFERENCE_DOUBLES)
    per_sample += 8 * SAVE_DOUBLES if signals else 0
    per_sample += FIGURE_BYTES_PER_SAMPLE if figures else 0
    return PROCESS_BYTES + samples * per_sample + (FIGURE_BYTES if figures else 0)


def samples_of(scenario) -> int:
    """The samples of one run of ``scenario`` (a :class:`~smctrack.Scenario`)."""
    return round(scenario.final_time / scenario.control.period) + 1


def check_runs_memory(
    scenario,
    runs: int | None = None,
    references: int = 1,
    signals: bool = False,
    figures: bool = False,
    samples: int | None = None,
) -> None:
    """:func:`check_memory` of :func:`runs_bytes` for ``runs`` runs (default: one per
    controller) of ``scenario`` kept at once, naming ``final_time`` (the field to change)."""
    n = samples_of(scenario) if samples is None else samples
    k = len(scenario.controllers) if runs is None else runs
    check_memory(
        runs_bytes(n, k, references, signals, figures),
        f"final_time: {k} run{'s' if k != 1 else ''} of {n} samples",
        f"use a shorter final_time or a longer control.period, or raise {ENV_VAR}",
        "needs" if k == 1 else "need",
    )

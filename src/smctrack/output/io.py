"""Atomic file output: write to a temporary name in the same folder, then rename.

A reader (or a rerun after an interruption) sees either the old file or the whole new one, never a
half-written file, and no temporary file is left behind when the write fails.  While a command's
output folder is open (:func:`smctrack.output.outdir.output_folder`), every write must land inside
it.
"""

from __future__ import annotations

import contextlib
import contextvars
import json
import math
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .outdir import OutputFolder

__all__ = [
    "atomic_path",
    "atomic_open",
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_write_json",
    "json_safe",
]


#: the output folder open in this context (set by :func:`smctrack.output.outdir.output_folder`):
#: the checked writes below must land inside it
ACTIVE_FOLDER: contextvars.ContextVar[OutputFolder | None] = contextvars.ContextVar(
    "smctrack_output_folder", default=None
)


def _new_file_mode(path: Path) -> int:
    """The mode a plain ``open(path, "w")`` would give: the old file's, else 0o666 & ~umask."""
    try:
        return path.stat().st_mode & 0o7777
    except OSError:
        mask = os.umask(0)
        os.umask(mask)
        return 0o666 & ~mask


@contextlib.contextmanager
def atomic_path(path, _checked: bool = True) -> Iterator[Path]:
    """A temporary file name beside ``path`` for a writer that needs a path (e.g. pyarrow);
    when the block succeeds the file is synced and renamed onto ``path``, when it fails it is
    removed and ``path`` is left as it was.

    Inside an open output folder, a path outside it raises
    :class:`smctrack.output.outdir.UnsafePath`
    and the file is recorded as the job's before it is written.
    """
    target = Path(path)
    out = ACTIVE_FOLDER.get() if _checked else None
    if out is not None:
        target = out.check(path)
        out.intend(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    mode = _new_file_mode(target)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    os.close(fd)
    try:
        yield Path(tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.chmod(tmp, mode)  # mkstemp creates 0o600
        os.replace(tmp, target)
    except BaseException as exc:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, OSError) and exc.errno is not None and exc.filename is None:
            exc.filename = str(target)  # e.g. ENOSPC on a write: say which file
        raise


@contextlib.contextmanager
def atomic_open(path, _checked: bool = True) -> Iterator:
    """A binary file handle for streaming a file into ``path`` atomically (see
    :func:`atomic_path`): written to a temporary name and renamed when the block ends; removed,
    ``path`` untouched, on any error."""
    with atomic_path(path, _checked) as tmp, os.fdopen(os.open(tmp, os.O_WRONLY), "wb") as fh:
        yield fh
        fh.flush()


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` so that readers see either the old file or the whole new one
    (checked and recorded as :func:`atomic_path` describes)."""
    with atomic_open(path) as fh:
        fh.write(data)
    return Path(path)


def _atomic_write_unchecked(path, data: bytes) -> Path:
    """:func:`atomic_write_bytes` for smctrack's own bookkeeping files of an output folder."""
    with atomic_open(path, _checked=False) as fh:
        fh.write(data)
    return Path(path)


def atomic_write_text(path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def json_safe(obj):
    """``obj`` with every non-finite float replaced by None (JSON has no NaN or infinity)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    return obj


def atomic_write_json(path, obj) -> Path:
    """Atomic JSON: non-finite floats are written as null, never as NaN or Infinity."""
    return atomic_write_text(path, json.dumps(json_safe(obj), indent=2, allow_nan=False) + "\n")

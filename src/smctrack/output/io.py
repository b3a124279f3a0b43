"""Atomic file output: write to a temporary name in the same folder, then rename.

A reader (or a rerun after an interruption) sees either the old file or the whole new one, never a
half-written file, and no temporary file is left behind when the write fails.  While a command's
output folder is open (:func:`smctrack.output.outdir.output_folder`), every write must land inside
it, and lands there through the folder's directory descriptor: each component below the folder is
opened with ``O_NOFOLLOW`` relative to its parent, the temporary file is created with
``O_CREAT | O_EXCL | O_NOFOLLOW`` and renamed with ``renameat``, so that a component swapped for a
symbolic link while the job runs cannot redirect a write, and no write goes through a hard link
(the rename replaces the name, never the file another name shares).  Reads of the folder's own
files (:func:`open_regular`) open nothing that is not a regular file (a FIFO would block).
"""

from __future__ import annotations

import contextlib
import contextvars
import errno
import json
import math
import os
import secrets
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO

if TYPE_CHECKING:
    from .outdir import OutputFolder

__all__ = [
    "atomic_path",
    "atomic_open",
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_write_json",
    "json_safe",
    "makedirs",
    "open_regular",
    "read_regular",
    "NotRegularFile",
]


#: the output folder open in this context (set by :func:`smctrack.output.outdir.output_folder`):
#: the checked writes below must land inside it
ACTIVE_FOLDER: contextvars.ContextVar[OutputFolder | None] = contextvars.ContextVar(
    "smctrack_output_folder", default=None
)

_CLOEXEC = getattr(os, "O_CLOEXEC", 0)
#: a folder below an output folder: never a symbolic link
DIR_FLAGS = os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | _CLOEXEC
#: a file smctrack reads: never blocks (a FIFO), never follows a final symbolic link
READ_FLAGS = os.O_RDONLY | os.O_NONBLOCK | os.O_NOFOLLOW | _CLOEXEC
_TMP_CHARS = "abcdefghijklmnopqrstuvwxyz0123456789_"  # (the alphabet of tempfile's names)


class NotRegularFile(OSError):
    """A file smctrack was to read is a FIFO, a device, a socket or a folder."""


class OutputError(ValueError):
    """The output folder cannot be used as asked (one line, naming the folder)."""


class UnsafePath(OutputError):
    """A write would land outside the output folder (or on one of its bookkeeping files)."""


def walk(dir_fd: int, parts, create: bool, where: Path) -> int:
    """A new descriptor of the folder ``parts`` below ``dir_fd``, each component opened with
    ``O_NOFOLLOW`` relative to its parent (and made when missing with ``create``);
    :class:`~smctrack.output.outdir.UnsafePath` for a component that is a symbolic link or not a
    folder (``where``: the folder ``dir_fd`` is, for the message)."""
    fd = os.dup(dir_fd)
    try:
        for i, part in enumerate(parts):
            try:
                nxt = os.open(part, DIR_FLAGS, dir_fd=fd)
            except FileNotFoundError:
                if not create:
                    raise
                with contextlib.suppress(FileExistsError):
                    os.mkdir(part, 0o777, dir_fd=fd)
                nxt = os.open(part, DIR_FLAGS, dir_fd=fd)
            except OSError as exc:
                if exc.errno not in (errno.ELOOP, errno.ENOTDIR):
                    raise
                sub = Path(where, *parts[: i + 1])
                raise UnsafePath(
                    f"{sub}: is a symbolic link or not a folder; refusing to write through it "
                    f"(only real folders below {where} are written)"
                ) from None
            os.close(fd)
            fd = nxt
    except BaseException:
        os.close(fd)
        raise
    return fd


@contextlib.contextmanager
def _folder_of(path, checked: bool) -> Iterator[tuple[int, str, Path]]:
    """(descriptor of the folder ``path`` goes in, its name there, the path for messages): in the
    open output folder (checked and journalled first), walked down from its descriptor; else the
    parent folder of ``path`` as the caller named it (made if missing)."""
    out = ACTIVE_FOLDER.get() if checked else None
    if out is not None:
        target = out.check(path)
        out.intend(target)
        parts = out.parts(target)
        fd = walk(out.dir_fd, parts[:-1], True, out.root)
        name = parts[-1]
    else:
        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(target.parent, os.O_RDONLY | os.O_DIRECTORY | _CLOEXEC)
        name = target.name
    try:
        yield fd, name, target
    finally:
        os.close(fd)


def _new_file_mode(dir_fd: int, name: str) -> int:
    """The mode a plain ``open(path, "w")`` would give: the old file's, else 0o666 & ~umask."""
    try:
        st = os.stat(name, dir_fd=dir_fd, follow_symlinks=False)
        if stat.S_ISREG(st.st_mode):
            return st.st_mode & 0o7777
    except OSError:
        pass
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


@contextlib.contextmanager
def atomic_fd(dir_fd: int, name: str, where: Path) -> Iterator[tuple[int, str]]:
    """(descriptor, name) of a new temporary file ``.NAME.RANDOM.tmp`` in the folder ``dir_fd``
    (created ``O_EXCL | O_NOFOLLOW``: a file nobody else has); when the block succeeds it is
    synced and renamed onto ``name`` (replacing the name, never writing into the file it named),
    when it fails it is removed.  ``where``: the target's path, for messages."""
    mode = _new_file_mode(dir_fd, name)
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | _CLOEXEC
    for _ in range(100):
        tmp = f".{name}.{''.join(secrets.choice(_TMP_CHARS) for _ in range(8))}.tmp"
        try:
            fd = os.open(tmp, flags, 0o600, dir_fd=dir_fd)
            break
        except FileExistsError:
            continue
    else:
        raise FileExistsError(errno.EEXIST, "no free temporary name", str(where))
    try:
        try:
            yield fd, tmp
            os.fsync(fd)
            os.fchmod(fd, mode)
        finally:
            os.close(fd)
        os.replace(tmp, name, src_dir_fd=dir_fd, dst_dir_fd=dir_fd)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp, dir_fd=dir_fd)
        if isinstance(exc, OSError) and exc.errno is not None:
            exc.filename = str(where)  # e.g. ENOSPC on a write: say which file (not the tmp)
            exc.filename2 = None
        raise


@contextlib.contextmanager
def atomic_open(path, _checked: bool = True) -> Iterator[BinaryIO]:
    """A binary file handle for streaming a file into ``path`` atomically: written to a new
    temporary file beside it and renamed when the block ends; removed, ``path`` untouched, on
    any error.  Third-party writers (pyarrow, numpy, matplotlib) write to this handle.

    Inside an open output folder, a path outside it raises
    :class:`smctrack.output.outdir.UnsafePath`, the file is recorded as the job's before it is
    written, and the write goes through the folder's descriptor (see the module docstring)."""
    with (
        _folder_of(path, _checked) as (dir_fd, name, target),
        atomic_fd(dir_fd, name, target) as (fd, _),
        os.fdopen(fd, "wb", closefd=False) as fh,
    ):
        yield fh
        fh.flush()


@contextlib.contextmanager
def atomic_path(path, _checked: bool = True) -> Iterator[Path]:
    """A temporary file's name beside ``path`` for a writer that can only take a path; renamed
    onto ``path`` when the block succeeds, removed when it fails.  The writer opens that name by
    path, which a folder swapped for a symbolic link can redirect: smctrack's own writers use
    :func:`atomic_open` (a file handle) instead."""
    with (
        _folder_of(path, _checked) as (dir_fd, name, target),
        atomic_fd(dir_fd, name, target) as (_, tmp),
    ):
        yield target.parent / tmp


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` so that readers see either the old file or the whole new one
    (checked and recorded as :func:`atomic_open` describes)."""
    with atomic_open(path) as fh:
        fh.write(data)
    return Path(path)


def write_in(dir_fd: int, name: str, data: bytes, where: Path) -> None:
    """Write ``data`` atomically to ``name`` in the folder ``dir_fd`` (smctrack's own
    bookkeeping files of an output folder)."""
    with atomic_fd(dir_fd, name, where) as (fd, _):
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view) :]


def atomic_write_text(path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def makedirs(path) -> Path:
    """``mkdir -p path``: inside the open output folder through its descriptor (each component a
    real folder, never a symbolic link), else as ``Path.mkdir(parents=True)``."""
    path = Path(path)
    out = ACTIVE_FOLDER.get()
    if out is None:
        path.mkdir(parents=True, exist_ok=True)
        return path
    full = Path(os.path.realpath(path if path.is_absolute() else Path.cwd() / path))
    root = Path(os.path.realpath(out.root))
    if full != root:
        if not full.is_relative_to(root):
            raise UnsafePath(
                f"{path}: refusing to make a folder outside the output folder {out.root}"
            )
        os.close(walk(out.dir_fd, full.relative_to(root).parts, True, out.root))
    return path


def open_regular(path, follow: bool = False) -> BinaryIO:
    """``path`` opened for reading, binary, when it is a regular file: opened with
    ``O_NONBLOCK`` (a FIFO does not block) and, unless ``follow``, ``O_NOFOLLOW`` (inside the open
    output folder: every component below it), then checked with ``fstat``;
    :class:`NotRegularFile` (an ``OSError``) for anything else."""
    path = Path(path)
    out = ACTIVE_FOLDER.get()
    parts = out.parts_of(path) if out is not None else None
    if parts:
        dfd = walk(out.dir_fd, parts[:-1], False, out.root)  # type: ignore[union-attr]
        try:
            fd = os.open(parts[-1], READ_FLAGS, dir_fd=dfd)
        finally:
            os.close(dfd)
    else:
        fd = os.open(path, READ_FLAGS & ~(os.O_NOFOLLOW if follow else 0))
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise NotRegularFile(errno.EINVAL, "not a regular file", str(path))
        os.set_blocking(fd, True)
        return open(fd, "rb")  # (the caller closes it)
    except BaseException:
        os.close(fd)
        raise


def read_regular(path, follow: bool = False) -> bytes:
    """The bytes of ``path``, opened as :func:`open_regular` describes."""
    with open_regular(path, follow) as fh:
        return fh.read()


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

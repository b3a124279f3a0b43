"""Output folders: one writer at a time, only its own files, complete or marked incomplete.

Every command that writes a folder (``simulate``, ``reproduce``, ``compare``, ``sweep``) does so
inside :func:`output_folder`:

- **Lock.** An exclusive ``flock`` on ``OUT/.smctrack.lock`` for the whole job; a second writer
  gets :class:`OutputBusy` naming the holder's pid and command.
- **Ownership.** ``OUT/.smctrack.json`` records the command, the job's fingerprint (its inputs and
  options) and every file the job wrote; while the job runs, each file is appended to
  ``OUT/.smctrack.files`` before it is written, so even a killed job's files stay known.  A
  folder holding anything else (the outputs of another job, or files smctrack did not write) is
  refused unless ``overwrite=True``, which first removes the files the manifest lists, and
  nothing else.  A rerun of the same job replaces its files one by one (atomically) and removes,
  at its end, those it did not write again; ``resume=True`` (the sweep) keeps them as results.
- **Completeness.** ``OUT/INCOMPLETE`` exists from the start of the job until it has finished; an
  interrupted or failed job leaves it (and a manifest with ``"complete": false``) behind.
- **Confinement.** While the job runs, :mod:`smctrack.output.io`'s writers refuse any path that
  resolves outside ``OUT`` (:class:`UnsafePath`), whatever name a caller built, and write through
  the descriptor of ``OUT`` opened once (``O_NOFOLLOW`` on every component below it), so that a
  component swapped for a symbolic link during the job cannot redirect a write.
- **Links.** ``OUT`` itself must not be a symbolic link (its parents may be).  No file is ever
  written in place through a hard link: outputs and the manifest are replaced by a rename, the
  journal is created afresh (``O_EXCL``) by each job, and a lock file that has other hard links
  (or is not a regular file) is refused.
"""

from __future__ import annotations

import contextlib
import contextvars
import datetime
import errno
import fcntl
import hashlib
import json
import os
import re
import stat
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from .io import ACTIVE_FOLDER, DIR_FLAGS, READ_FLAGS, OutputError, UnsafePath, walk, write_in

__all__ = [
    "OutputError",
    "OutputBusy",
    "OutputNotEmpty",
    "UnsafePath",
    "OutputFolder",
    "output_folder",
    "claim",
    "completion_check",
    "recording_completions",
    "job_fingerprint",
    "without_fields",
    "LOCK_NAME",
    "MANIFEST_NAME",
    "MARKER_NAME",
]

LOCK_NAME = ".smctrack.lock"
MANIFEST_NAME = ".smctrack.json"
JOURNAL_NAME = ".smctrack.files"
MARKER_NAME = "INCOMPLETE"
_RESERVED = frozenset({LOCK_NAME, MANIFEST_NAME, JOURNAL_NAME, MARKER_NAME})
#: the temporary files of smctrack.output.io's atomic writes: ".NAME.RANDOM.tmp" beside NAME
_TMP = re.compile(r"(?:(.*)/)?\.(.+)\.[A-Za-z0-9_]{8}\.tmp")

_ACTIVE = ACTIVE_FOLDER  # what smctrack.output.io checks its writes against
#: what every output folder calls before it marks itself complete (:func:`completion_check`)
_CHECKS: contextvars.ContextVar[tuple[Callable[[], None], ...]] = contextvars.ContextVar(
    "smctrack_completion_checks", default=()
)
#: where output folders record that they completed (:func:`recording_completions`)
_COMPLETED: contextvars.ContextVar[list[Path] | None] = contextvars.ContextVar(
    "smctrack_completed_folders", default=None
)


class OutputBusy(OutputError):
    """Another smctrack process holds the folder's lock."""


class OutputNotEmpty(OutputError):
    """The folder holds files that are not this job's (use ``overwrite``)."""


def job_fingerprint(command: str, scenario=None, *, unread: Iterable[str] = (), **options) -> str:
    """sha256 of what a job's outputs depend on: the command, the scenario (its canonical TOML, the
    contents of every data file it read, the code of the registered laws it runs) and the
    options.  ``unread``: dotted scenario fields the job provably never reads (e.g.
    :data:`smctrack.studies.tune.RESUME_IGNORES`), left out (:func:`without_fields`) so that
    editing them does not make it another job."""
    h = hashlib.sha256(command.encode())
    if scenario is not None:  # a smctrack.Scenario
        unread = tuple(unread)
        if unread:
            data = without_fields(scenario.model_dump(mode="json", exclude_none=True), unread)
            h.update(json.dumps(data, sort_keys=True).encode())
        else:
            h.update(scenario.dumps().encode())
        for blob in _data_of(scenario):
            h.update(hashlib.sha256(blob).digest())
        from ..control.registry import laws_digest

        laws = laws_digest(c.kind for c in scenario.controllers.values())
        if laws:  # the code of the registered laws it runs (unchanged fingerprints without)
            h.update(laws.encode())
    h.update(json.dumps(options, sort_keys=True, default=str).encode())
    return h.hexdigest()[:20]


def without_fields(data: dict, paths: Iterable[str]) -> dict:
    """A copy of plain scenario data without the dotted fields ``paths`` (``"sweep.seed"``);
    those absent are skipped."""
    out = json.loads(json.dumps(data))
    for path in paths:
        *head, last = path.split(".")
        node = out
        for k in head:
            node = node.get(k) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node.pop(last, None)
    return out


def _data_of(scenario) -> Iterator[bytes]:
    """The parsed contents of the data files a scenario read (CSV paths), in a fixed order."""
    trajectories = scenario.trajectories
    curves = [scenario.reference, *(trajectories[k] for k in sorted(trajectories))]
    for c in curves:
        rows = getattr(c, "_rows", None)
        if rows:
            yield rows


@dataclass
class OutputFolder:
    """A locked output folder during one job (see the module docstring)."""

    root: Path
    command: str
    job: str
    kept: list[str] = field(default_factory=list)
    refresh: bool = False  # remove the kept files this job does not write again, at its end
    accepted: list[str] = field(default_factory=list)  # files not smctrack's, there at the start
    written: set[str] = field(default_factory=set)
    #: the folder's descriptor (every write and read of the job goes through it)
    dir_fd: int = -1
    _present: set[str] = field(default_factory=set, repr=False)
    _real: Path | None = field(default=None, repr=False)
    _journal: int | None = field(default=None, repr=False)

    @property
    def real_root(self) -> Path:
        if self._real is None:
            self._real = Path(os.path.realpath(self.root))
        return self._real

    # -- used by the writers ---------------------------------------------------------------
    def check(self, path) -> Path:
        """``path`` made absolute; :class:`UnsafePath` unless it lies inside the folder."""
        p = Path(path)
        full = p if p.is_absolute() else Path.cwd() / p
        try:
            resolved = Path(os.path.realpath(full))
        except OSError:  # (a component changed while it was resolved: a link swapped in)
            raise UnsafePath(f"{path}: changed while it was checked; refusing to write") from None
        root = self.real_root
        if resolved == root or not resolved.is_relative_to(root):
            raise UnsafePath(f"{path}: refusing to write outside the output folder {self.root}")
        rel = resolved.relative_to(root).as_posix()
        if rel in _RESERVED:
            raise UnsafePath(f"{path}: reserved for smctrack's bookkeeping of {self.root}")
        return resolved

    def parts(self, target: Path) -> tuple[str, ...]:
        """The components of ``target`` (as :meth:`check` returns it) below the folder."""
        return target.relative_to(self.real_root).parts

    def parts_of(self, path) -> tuple[str, ...] | None:
        """The components of ``path`` below the folder, as named (symbolic links not resolved;
        the parent resolved when the name does not start with the folder's); None outside."""
        p = Path(os.path.abspath(path))
        root = Path(os.path.abspath(self.root))
        if not p.is_relative_to(root):
            p = Path(os.path.realpath(p.parent), p.name)
            root = self.real_root
        if p == root or not p.is_relative_to(root):
            return None
        return p.relative_to(root).parts

    def intend(self, target: Path) -> None:
        """Journal ``target`` (checked, absolute) as this job's before it is written."""
        rel = target.relative_to(self.real_root).as_posix()
        if rel not in self.written:
            self.written.add(rel)
            if self._journal is None:
                self._open_journal()
            assert self._journal is not None
            os.write(self._journal, (rel + "\n").encode())

    def _open_journal(self) -> None:
        """A new journal (``O_EXCL``: never a file that was there, such as a hard link to one
        outside), held open for the job: its forked workers append through the same
        descriptor."""
        with contextlib.suppress(FileNotFoundError):
            os.unlink(JOURNAL_NAME, dir_fd=self.dir_fd)
        flags = os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC
        try:
            self._journal = os.open(JOURNAL_NAME, flags, 0o644, dir_fd=self.dir_fd)
        except FileExistsError:  # made by another process between the unlink and the open
            raise OutputError(
                f"{self.root / JOURNAL_NAME}: appeared while the job opened its folder; "
                "smctrack's journal must be its own (remove it and rerun)"
            ) from None

    def in_place(self, name: str) -> Path:
        """``root / name`` (checked) for a writer that opens it by path and writes into it
        (SQLite's ``study.db`` and side files): :class:`OutputError` when it exists and is not
        a regular file, or shares its contents with another hard link (maybe outside)."""
        path = self.path(name)
        parts = self.parts_of(self.root / name) or self.parts(path)
        try:
            fd = walk(self.dir_fd, parts[:-1], False, self.root)
        except FileNotFoundError:
            return path
        try:
            st = os.stat(parts[-1], dir_fd=fd, follow_symlinks=False)
        except FileNotFoundError:
            return path
        finally:
            os.close(fd)
        _check_own(self.root / name, st)
        return path

    def record(self, paths: Iterable) -> None:
        """Note files as written by this job (for writers outside this process, e.g. forked
        figure workers; writers in this process journal their files themselves)."""
        root = self.real_root
        for p in paths:
            rp = Path(os.path.realpath(p))
            if rp.is_relative_to(root):
                self.intend(rp)

    def path(self, name: str) -> Path:
        """``root / name`` after checking that it stays inside the folder."""
        return self.check(self.root / name)

    # -- bookkeeping ---------------------------------------------------------------------------
    def _files_now(self) -> set[str]:
        """Everything in the folder but folders (symbolic links, FIFOs too) and bookkeeping."""
        return {f for f in _entries(self.dir_fd) if f not in _RESERVED}

    def owned(self) -> list[str]:
        """Every file of this job: kept from before (resume), written, or new in the folder."""
        now = self._files_now()
        return sorted((set(self.kept) | self.written | (now - self._present)) & now)

    def _write_manifest(self, complete: bool) -> None:
        doc = {
            "smctrack": _version(),
            "command": self.command,
            "job": self.job,
            "complete": complete,
            "files": self.owned(),
            "accepted": self.accepted,
        }
        write_in(
            self.dir_fd,
            MANIFEST_NAME,
            (json.dumps(doc, indent=2) + "\n").encode(),
            self.root / MANIFEST_NAME,
        )


def _entries(dir_fd: int, prefix: str = "") -> Iterator[str]:
    """The names below the folder ``dir_fd`` of everything but folders, walked through
    descriptors (a symbolic link is a name, never followed)."""
    with os.scandir(dir_fd) as it:
        entries = [(e.name, e.is_dir(follow_symlinks=False)) for e in it]
    for name, is_dir in entries:
        if not is_dir:
            yield prefix + name
            continue
        try:
            sub = os.open(name, DIR_FLAGS, dir_fd=dir_fd)
        except OSError:  # swapped for something else meanwhile
            yield prefix + name
            continue
        try:
            yield from _entries(sub, f"{prefix}{name}/")
        finally:
            os.close(sub)


def _check_own(path: Path, st: os.stat_result) -> None:
    """:class:`OutputError` unless ``st`` is a regular file that no other name shares."""
    if stat.S_ISLNK(st.st_mode):
        raise OutputError(f"{path}: is a symbolic link; smctrack never writes through one")
    if not stat.S_ISREG(st.st_mode):
        raise OutputError(f"{path}: is not a regular file (remove it)")
    if st.st_nlink > 1:
        raise OutputError(
            f"{path}: has {st.st_nlink} hard links (another name, maybe outside the folder, "
            "shares its contents); smctrack writes into this file, so it must be its own: "
            "remove it"
        )


def _read_own(dir_fd: int, name: str) -> bytes | None:
    """The bytes of the bookkeeping file ``name``; None when it is missing, a symbolic link
    (smctrack writes its files itself, atomically), not a regular file, or unreadable."""
    try:
        fd = os.open(name, READ_FLAGS, dir_fd=dir_fd)
    except OSError:
        return None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            return None
        os.set_blocking(fd, True)
        with open(fd, "rb", closefd=False) as fh:
            return fh.read()
    except OSError:
        return None
    finally:
        os.close(fd)


def _version() -> str:
    from .._version import version

    return version()


def _read_manifest(dir_fd: int) -> dict | None:
    data = _read_own(dir_fd, MANIFEST_NAME)
    if data is None:
        return None
    try:
        doc = json.loads(data)
    except (ValueError, RecursionError):
        return None
    if not isinstance(doc, dict) or not isinstance(doc.get("files"), list):
        return None
    doc["files"] = [f for f in doc["files"] if isinstance(f, str)]
    return doc


def read_manifest(folder) -> dict | None:
    """The manifest of the output folder ``folder`` (its files, command, job), read through
    the folder's descriptor; None when it has none (or it is damaged, or ``folder`` is not a
    folder, or a symbolic link)."""
    try:
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC)
    except OSError:
        return None
    try:
        return _read_manifest(fd)
    finally:
        os.close(fd)


def _read_journal(dir_fd: int) -> set[str]:
    data = _read_own(dir_fd, JOURNAL_NAME)
    if data is None:
        return set()
    lines = data.decode("utf-8", errors="replace").split("\n")
    return {ln for ln in lines[:-1] if ln}  # the last line is complete only if "\n"-terminated


def _leftover_tmp(files: set[str], owned: set[str]) -> set[str]:
    """Temporary files of interrupted atomic writes of ``owned`` files."""
    out = set()
    for f in files:
        m = _TMP.fullmatch(f)
        if m and (f"{m[1]}/{m[2]}" if m[1] else m[2]) in owned:
            out.add(f)
    return out


def _remove_owned(dir_fd: int, root: Path, files: Iterable[str]) -> None:
    """Delete the listed files (only regular files below the folder ``dir_fd``, reached through
    real folders) and folders left empty."""
    parents: set[tuple[str, ...]] = set()
    for f in files:
        parts = Path(f).parts
        if not parts or any(p in ("..", ".", "/") for p in parts):
            continue
        try:
            fd = walk(dir_fd, parts[:-1], False, root)
        except (OSError, OutputError):
            continue
        try:
            if not stat.S_ISREG(os.stat(parts[-1], dir_fd=fd, follow_symlinks=False).st_mode):
                continue
            os.unlink(parts[-1], dir_fd=fd)
        except OSError:
            continue
        finally:
            os.close(fd)
        parents.update(parts[:i] for i in range(1, len(parts)))
    for d in sorted(parents, key=len, reverse=True):
        with contextlib.suppress(OSError, OutputError):
            fd = walk(dir_fd, d[:-1], False, root)
            try:
                os.rmdir(d[-1], dir_fd=fd)  # only when empty
            finally:
                os.close(fd)


#: the lock files this process holds open: a forked child closes its copies (it must not keep
#: a folder locked after its parent has gone, e.g. a figure worker of a killed reproduce)
_HELD: set[int] = set()


def _close_inherited_locks() -> None:
    for fd in _HELD:
        with contextlib.suppress(OSError):
            os.close(fd)  # the parent's descriptor (and lock) is not affected
    _HELD.clear()


os.register_at_fork(after_in_child=_close_inherited_locks)


def _lock(dir_fd: int, root: Path, command: str):
    """Open and lock ``root/.smctrack.lock`` (``dir_fd``: the folder's descriptor);
    :class:`OutputBusy` when another process holds it.  The lock file is never followed through
    a symbolic link, must be a regular file and must have no other hard link (the holder's pid
    is written into it: never into a file another name, maybe outside, shares)."""
    flags = os.O_RDWR | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
    try:
        try:
            fd = os.open(LOCK_NAME, flags | os.O_CREAT | os.O_EXCL, 0o644, dir_fd=dir_fd)
        except FileExistsError:
            fd = os.open(LOCK_NAME, flags, dir_fd=dir_fd)
    except OSError as exc:
        if exc.errno == errno.EISDIR:
            raise OutputError(f"{root / LOCK_NAME}: is not a regular file (remove it)") from None
        if exc.errno != errno.ELOOP:
            exc.filename = str(root / LOCK_NAME)
            raise
        raise OutputError(
            f"{root / LOCK_NAME}: is a symbolic link; smctrack's lock file must be "
            "a regular file (remove it)"
        ) from None
    try:
        _check_own(root / LOCK_NAME, os.fstat(fd))
    except OutputError:
        os.close(fd)
        raise
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        holder = os.pread(fd, 200, 0).decode("utf-8", "replace").split()
        os.close(fd)
        if exc.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
            raise
        who = f"pid {holder[0]}, smctrack {holder[1]}" if len(holder) >= 2 else "another process"
        raise OutputBusy(
            f"{root}: in use by another smctrack command ({who}); wait for it to "
            "finish or choose another --out"
        ) from None
    os.ftruncate(fd, 0)  # (its inode had one name when opened: a link made since names ours)
    os.pwrite(fd, f"{os.getpid()} {command}\n".encode(), 0)
    _HELD.add(fd)
    return fd


def _describe(root: Path, old: dict | None, foreign: set[str]) -> str:
    if old is not None:
        what = f"the outputs of another `smctrack {old.get('command', '?')}` job"
        if old.get("command") == "sweep":
            what += " (other scenario, data files, runs, seed, chunk size or smctrack code)"
        if foreign:
            what += f" and {len(foreign)} file(s) smctrack did not write"
        return what
    return f"{len(foreign)} file(s) smctrack did not write (e.g. {sorted(foreign)[0]})"


@contextlib.contextmanager
def output_folder(
    path, command: str, job: str, overwrite: bool = False, resume: bool = False
) -> Iterator[OutputFolder]:
    """Lock ``path`` (created if missing) for one job of ``command`` with fingerprint ``job``.

    Raises :class:`OutputBusy`, or :class:`OutputNotEmpty` when the folder holds files that are
    not this job's and ``overwrite`` is false.  The files of an earlier run of the same job are
    ``OutputFolder.kept``: as results with ``resume``, else until this run has written its own
    (the ones it did not write again are removed when it finishes).
    """
    root = Path(path)
    if root.is_symlink():
        raise _symlinked(root)
    if root.exists() and not root.is_dir():
        raise OutputError(f"{root}: exists and is not a folder")
    created = not root.exists()
    root.mkdir(parents=True, exist_ok=True)
    try:
        dir_fd = os.open(root, DIR_FLAGS)
    except OSError as exc:
        if exc.errno in (errno.ELOOP, errno.ENOTDIR):  # swapped meanwhile
            raise (
                _symlinked(root)
                if root.is_symlink()
                else OutputError(f"{root}: exists and is not a folder")
            ) from None
        raise
    try:
        fd = _lock(dir_fd, root, command)
    except BaseException:
        os.close(dir_fd)
        raise
    token, out = None, None
    started = False  # the folder's bookkeeping is this job's
    try:
        out = OutputFolder(root, command, job, dir_fd=dir_fd)
        for name in (MANIFEST_NAME, JOURNAL_NAME, MARKER_NAME):  # (replaced, never written into)
            with contextlib.suppress(FileNotFoundError):
                if stat.S_ISDIR(os.stat(name, dir_fd=dir_fd, follow_symlinks=False).st_mode):
                    raise OutputError(
                        f"{root / name}: is a folder; smctrack's bookkeeping file must be a "
                        "file (remove it)"
                    )
        old, owned_before, same_job = _admit(out, overwrite, resume)
        if same_job:  # kept as results (resume), or replaced as the job rewrites them
            out.kept = sorted(owned_before)
            out.refresh = not resume
        else:
            _remove_owned(dir_fd, root, owned_before)
        out._present = out._files_now()
        out.accepted = sorted(out._present - set(out.kept))
        started = True
        out._write_manifest(complete=False)
        out._open_journal()
        _write_marker(dir_fd, root, command)
        token = _ACTIVE.set(out)
        yield out
        for check in _CHECKS.get():  # (e.g. a Ctrl-C that Python dropped: marked incomplete)
            check()
        if out.refresh:  # the earlier run's files this run did not write again are stale
            _remove_owned(dir_fd, root, set(out.kept) - out.written)
            out.kept = []
        out._write_manifest(complete=True)
        _unlink(dir_fd, JOURNAL_NAME)
        _unlink(dir_fd, MARKER_NAME)
        completed = _COMPLETED.get()
        if completed is not None:
            completed.append(root)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            wrote = out is not None and started and bool(out.owned())
            if out is not None and wrote:  # record what the job left, marked incomplete
                out._write_manifest(complete=False)
            elif started:  # nothing written: leave no bookkeeping of this job
                for name in (MANIFEST_NAME, JOURNAL_NAME, MARKER_NAME):
                    _unlink(dir_fd, name)
            if created and not wrote:  # a folder this call made and nothing went into
                _unlink(dir_fd, LOCK_NAME)
                root.rmdir()
            # what the folder was left as, for the CLI's interrupt line
            if wrote:
                exc.left_incomplete = True  # type: ignore[attr-defined]
            else:
                exc.nothing_written = True  # type: ignore[attr-defined]
        raise
    finally:
        if token is not None:
            _ACTIVE.reset(token)
        if out is not None and out._journal is not None:
            os.close(out._journal)
        _HELD.discard(fd)
        os.close(fd)  # releases the lock
        os.close(dir_fd)


def _symlinked(root: Path) -> OutputError:
    """The refusal of an output folder that is a symbolic link (its parents may be)."""
    real = os.path.realpath(root)
    return OutputError(
        f"{root}: is a symbolic link (to {os.readlink(root)}); smctrack writes only into a real "
        f"folder, never through a link: pass the folder's real path ({real}) instead"
    )


def _unlink(dir_fd: int, name: str) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.unlink(name, dir_fd=dir_fd)


def _admit(out: OutputFolder, overwrite: bool, resume: bool) -> tuple[dict | None, set, bool]:
    """Whether the job may write into its (locked) folder: ``OutputNotEmpty`` unless the files
    there are its own or ``overwrite`` allows them.  Removes the temporary files a killed job
    left; returns (the earlier manifest, the files an earlier job wrote, whether it was this
    job)."""
    root, command, job = out.root, out.command, out.job
    old = _read_manifest(out.dir_fd)
    present = out._files_now()
    listed = (set(old["files"]) if old else set()) | _read_journal(out.dir_fd)
    if listed and old is None:  # a journal without a manifest: not a job we can name
        old = {"command": "?", "job": None, "files": []}
    _remove_owned(out.dir_fd, root, _leftover_tmp(present, listed))  # debris of a killed job
    present = out._files_now()
    owned_before = listed & present
    same_job = old is not None and old.get("command") == command and old.get("job") == job
    # files smctrack did not write; those an earlier run of this job was allowed to write
    # beside (--overwrite) stay allowed for its reruns and resumes
    accepted = {f for f in (old or {}).get("accepted", []) if isinstance(f, str)}
    foreign = present - owned_before - (accepted if same_job else set())
    if resume and present and not same_job:
        raise OutputNotEmpty(
            f"{root}: --resume: the folder holds "
            f"{_describe(root, old, foreign)}, not an earlier run of this "
            "job; use a new --out, or --overwrite without --resume to "
            "replace it"
        )
    if foreign and not overwrite:
        raise OutputNotEmpty(
            f"{root}: holds {_describe(root, None, foreign)}; use --overwrite "
            "to write into it anyway or choose another --out"
        )
    if owned_before and not same_job and not overwrite:
        raise OutputNotEmpty(
            f"{root}: holds {_describe(root, old, set())}; use --overwrite "
            "to replace them or choose another --out"
        )
    return old, owned_before, same_job


def _write_marker(dir_fd: int, root: Path, command: str) -> None:
    """The INCOMPLETE marker: who started writing the folder, and how to complete it."""
    stamp = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    write_in(
        dir_fd,
        MARKER_NAME,
        (
            f"smctrack {command} (pid {os.getpid()}) started writing this folder at {stamp} "
            "and has not finished: the files here are incomplete. Rerun the command"
            + (" with --resume" if command in ("sweep", "tune") else "")
            + " to complete them.\n"
        ).encode(),
        root / MARKER_NAME,
    )


@contextlib.contextmanager
def completion_check(check: Callable[[], None]) -> Iterator[None]:
    """Within this block every output folder calls ``check()`` once its job is done, before it
    marks itself complete: an exception ``check`` raises fails the job there, and the folder is
    left as for any other failure.  The CLI's check raises a SIGINT / SIGTERM that Python
    dropped (inside numba's compile callbacks), which had let the job finish with status 0."""
    token = _CHECKS.set((*_CHECKS.get(), check))
    try:
        yield
    finally:
        _CHECKS.reset(token)


@contextlib.contextmanager
def recording_completions() -> Iterator[list[Path]]:
    """Within this block every output folder that completes appends its path to the yielded
    list (the CLI tells an interrupt after its job finished from one before it began)."""
    done: list[Path] = []
    token = _COMPLETED.set(done)
    try:
        yield done
    finally:
        _COMPLETED.reset(token)


def active() -> OutputFolder | None:
    """The output folder of the job running in this context, if any."""
    return _ACTIVE.get()


@contextlib.contextmanager
def claim(
    path, command: str, job: str, overwrite: bool = False, resume: bool = False
) -> Iterator[OutputFolder]:
    """The active output folder when it is ``path`` (the CLI opened it), else a new one."""
    cur = _ACTIVE.get()
    if cur is not None and os.path.realpath(cur.root) == os.path.realpath(path):
        yield cur
        return
    with output_folder(path, command, job, overwrite=overwrite, resume=resume) as out:
        yield out

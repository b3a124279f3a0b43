"""The storage of a tune's studies: what a study's trials depend on (its identity, compared on
``--resume`` and on a shared ``--storage``), the checks of ``OUT/study.db`` and SQLite's side
files before anything opens them, and Optuna's RDB storage opened with the pragmas and errors
of smctrack.  The trials of the own study are written by :mod:`.tune_writethrough`."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sqlite3
import stat
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

from .tune_sampling import _optuna
from .tunespec import TuneSpec, _default_spec

if TYPE_CHECKING:
    from .scenario import Scenario


#: scenario fields that no trial of a tune reads (its draws are a sweep plan of ``draws`` runs
#: with the tuning seed, DrawSet.build) and that every output of a run is written from again:
#: a study's identity and the tune folder's job leave them out, so editing them does not refuse
#: --resume (as :data:`smctrack.studies.sweep.RESUME_IGNORES`; docs/tuning.md)
RESUME_IGNORES = ("description", "assumptions", "sweep.runs", "sweep.seed")


def study_identity(
    scenario: Scenario, label: str, draws: int, seed: int, sampler: str = "tpe"
) -> dict:
    """What a study's trials depend on; a resumed or joined study must carry the same.  The
    scenario's hash leaves out ``[tune] draws`` and ``seed`` (compared on their own)."""
    from ..control.registry import laws_digest
    from ..kernel.jitcache import code_hash
    from ..output.outdir import without_fields

    law_kind = scenario.controllers[label].kind if label in scenario.controllers else label
    spec = scenario.tune or _default_spec()
    plain = spec.model_copy(update={"draws": TuneSpec().draws, "seed": TuneSpec().seed})
    unseeded = scenario.model_copy(update={"tune": plain})
    tables = without_fields(unseeded.model_dump(mode="json", exclude_none=True), RESUME_IGNORES)
    text = json.dumps(tables, sort_keys=True)
    # [tune] kinematic, named on its own (only when not "fixed": a fixed study's identity is
    # that of an earlier smctrack)
    mode = {} if spec.kinematic_mode == "fixed" else {"kinematic": spec.kinematic_mode}
    return {
        "scenario": scenario.name,
        "scenario_sha": hashlib.sha256(text.encode()).hexdigest()[:16],
        # the fields left out of both (a study of an earlier smctrack hashed them all)
        "unread": list(RESUME_IGNORES),
        # a digest per top-level field, so that a refused resume names the one that changed
        "scenario_fields": {
            k: hashlib.sha256(json.dumps(v, sort_keys=True).encode()).hexdigest()[:12]
            for k, v in tables.items()
        },
        "controller": label,
        "draws": draws,
        "seed": seed,
        "sampler": sampler,
        "precision": spec.kernel_precision,
        **mode,
        "code": code_hash() + (f"|{laws}" if (laws := laws_digest([law_kind])) else ""),
    }


#: identity keys that a study of an earlier smctrack may lack (then not compared on their own)
_NEWER_KEYS = ("sampler", "precision")


def _mismatch(where: str, stored: dict, want: dict) -> str | None:
    """The one line that says how ``stored`` (a study's identity) differs from ``want``."""
    old_mode, new_mode = stored.get("kinematic", "fixed"), want.get("kinematic", "fixed")
    if old_mode != new_mode and stored.get("controller") == want.get("controller"):
        return (
            f'{where}: [tune] kinematic: the study was run with "{old_mode}", this run asks '
            f'for "{new_mode}" (or --kinematic); use a new --out'
        )
    for key, what in (
        ("scenario", "scenario"),
        ("controller", "controller"),
        ("draws", "--draws"),
        ("seed", "--seed"),
        ("sampler", "--sampler"),
        ("precision", "precision"),
        ("scenario_sha", "scenario contents"),
        ("code", "smctrack code"),
    ):
        if key in _NEWER_KEYS and key not in stored:  # a study of an earlier smctrack
            continue
        if stored.get(key) == want.get(key):
            continue
        if key == "precision":  # ([tune] precision or --precision)
            return (
                f'{where}: [tune] precision: the study was run with "{stored[key]}", this run '
                f'asks for "{want.get(key)}" (or --precision); use a new --out'
            )
        if (
            key == "scenario_sha"
            and isinstance(stored.get("scenario_fields"), dict)
            and stored.get("unread") == want.get("unread")  # (digests of the same data)
        ):
            old, new = stored["scenario_fields"], want.get("scenario_fields", {})
            field = next(
                (k for k in dict.fromkeys([*new, *old]) if old.get(k) != new.get(k)),
                None,
            )
            if field is not None:
                return (
                    f"{where}: {field}: the study was made with another {field} (scenario "
                    f"{stored.get('scenario')!r}, controller {stored.get('controller')!r}); "
                    "use a new --out"
                )
        return (
            f"{where}: the study was made for scenario {stored.get('scenario')!r}, "
            f"controller {stored.get('controller')!r} with another {what} "
            f"({stored.get(key)!r}, this run: {want.get(key)!r}); use a new --out"
        )
    return None


#: the way out of a study database that cannot be continued (a refused --resume)
_UNREADABLE_WAY_OUT = (
    "restore it from a copy, or use --overwrite without --resume to start a new study"
)


def _kind(mode: int) -> str:
    for test, what in (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISLNK, "a symbolic link"),
        (stat.S_ISSOCK, "a socket"),
    ):
        if test(mode):
            return what
    return "not a regular file"


def check_db_files(out: Path) -> None:
    """ValueError when ``OUT/study.db`` or one of SQLite's side files (``-journal``, ``-wal``,
    ``-shm``) exists and is not a regular file: SQLite would open a FIFO and block, follow a
    link out of the folder, or fail on a directory with a traceback (checked before SQLite,
    or smctrack, opens any of them; a folder that is not one yet holds none)."""
    if not out.is_dir():
        return
    for name in DB_FILES:
        p = out / name
        try:
            mode = os.lstat(p).st_mode
        except FileNotFoundError:
            continue
        except OSError as exc:
            raise ValueError(f"{p}: cannot read it: {exc.strerror}") from None
        if not stat.S_ISREG(mode):
            raise ValueError(_not_regular(p, mode))


def _not_regular(p: Path, mode: int) -> str:
    return (
        f"{p}: is {_kind(mode)}; the study database and SQLite's side files must be "
        "regular files (move it away, or choose another --out)"
    )


def _open_db_file(p: Path):
    """``p`` (the study database or a side file) opened for reading when it is a regular file
    (:func:`~smctrack.output.io.open_regular`: no FIFO can block the open, no link is
    followed), None when it does not exist; ValueError naming it otherwise (a FIFO or a link
    swapped in after :func:`check_db_files` looked)."""
    from ..output.io import open_regular

    try:
        return open_regular(p)
    except FileNotFoundError:
        return None
    except OSError as exc:
        try:
            mode = os.lstat(p).st_mode
        except OSError:
            raise ValueError(f"{p}: cannot read it: {exc.strerror or exc}") from None
        if stat.S_ISREG(mode):
            raise ValueError(f"{p}: cannot read it: {exc.strerror or exc}") from None
        raise ValueError(_not_regular(p, mode)) from None


def check_study_folder(out: Path, resume: bool, overwrite: bool) -> None:
    """The default storage's refusals before the folder is touched: a study database or side
    file that is not a regular file; an earlier study without ``resume`` or ``overwrite`` (its
    trials are accumulated compute); ``resume`` of a folder whose manifest lists a study
    database that is gone (it would start a new study silently)."""
    from ..output.outdir import MANIFEST_NAME, read_manifest

    check_db_files(out)
    db = out / "study.db"
    if db.exists():
        if not resume and not overwrite:
            raise ValueError(
                f"{db}: holds the study of an earlier tune; use --resume to continue it (a "
                "larger --trials adds trials), --overwrite to replace it, or another --out"
            )
        return
    manifest = read_manifest(out)
    if resume and manifest is not None and "study.db" in manifest["files"]:
        raise ValueError(
            f"{db}: --resume: missing, though {out / MANIFEST_NAME} lists it (the study of an "
            "earlier run); restore it, or use --overwrite without --resume to start a new study"
        )


def check_sqlite_study(
    db: Path, study_name: str, want: dict, objectives: int = 1, params: set[str] | None = None
) -> None:
    """Read ``db`` (a copy of it) and raise ValueError, one line naming ``db``, when its study
    ``study_name`` was made for other inputs or cannot be continued: not an SQLite database,
    damaged pages, not Optuna's schema (or another version's), a trial value that is not a
    number, a finished trial without its values, anything Optuna cannot read back (before
    anything is written)."""
    import shutil
    import tempfile

    check_db_files(db.parent)
    # read a copy: SQLite would create -shm / -wal files beside a WAL database even read-only,
    # and roll a hot journal back into the original.  Each file is opened as a regular file
    # only (a FIFO or a link swapped in since the check is refused, never waited on)
    with tempfile.TemporaryDirectory(prefix="smctrack-study-") as tmp:
        copy = Path(tmp) / "study.db"
        for suffix in ("", "-journal", "-wal"):
            src = _open_db_file(Path(f"{db}{suffix}"))
            if src is None:
                if not suffix:
                    return  # no study yet
                continue
            with src, open(Path(tmp) / f"study.db{suffix}", "wb") as dst:
                shutil.copyfileobj(src, dst)
        rows, names = _study_attrs(copy, db, study_name)
        try:
            attrs = {k: json.loads(v) for k, v in rows}
        except ValueError as exc:
            raise ValueError(
                f"{db}: --resume: study {study_name!r}: an attribute is not JSON ({exc}); "
                + _UNREADABLE_WAY_OUT
            ) from None
        if "smctrack" not in attrs:
            if names:
                raise ValueError(
                    f"{db}: --resume: holds no study {study_name!r} (it holds "
                    f"{', '.join(map(repr, names))}): another controller; use a new --out"
                )
            return
        msg = _mismatch(f"{db}: --resume", attrs["smctrack"], want)
        if msg:
            raise ValueError(msg)
        _check_trials(copy, db, study_name, objectives, params)


def _study_attrs(copy: Path, db: Path, study_name: str) -> tuple[list, list]:
    try:
        con = sqlite3.connect(copy)
        try:
            bad = [r[0] for r in con.execute("PRAGMA quick_check")]
            if bad != ["ok"]:
                raise sqlite3.DatabaseError(f"damaged: {bad[0]}")
            rows = con.execute(
                "SELECT a.key, a.value_json FROM study_user_attributes a JOIN studies s "
                "ON a.study_id = s.study_id WHERE s.study_name = ?",
                (study_name,),
            ).fetchall()
            names = [r[0] for r in con.execute("SELECT study_name FROM studies")]
        finally:
            con.close()
    except sqlite3.Error as exc:
        raise ValueError(
            f"{db}: --resume: not a readable Optuna study database ({exc}); " + _UNREADABLE_WAY_OUT
        ) from None
    return rows, names


def _check_trials(
    copy: Path, db: Path, study_name: str, objectives: int, params: set[str] | None = None
) -> None:
    """ValueError naming ``db`` when a trial of ``study_name`` in ``copy`` cannot be read back:
    first by SQL (a value that is not a number, a finished trial without its values), then
    through Optuna itself (every trial loaded, as the resumed study loads them; a finished
    trial without one of the ``params`` its gains are made of)."""

    def refuse(what: str) -> NoReturn:
        raise ValueError(f"{db}: --resume: study {study_name!r}: {what}; {_UNREADABLE_WAY_OUT}")

    try:
        con = sqlite3.connect(copy)
        try:
            sid = "(SELECT study_id FROM studies WHERE study_name = ?)"
            bad = con.execute(
                "SELECT t.number, v.objective, quote(v.value) FROM trial_values v JOIN trials t "
                f"ON v.trial_id = t.trial_id WHERE t.study_id = {sid} AND v.value_type = "
                "'FINITE' AND typeof(v.value) NOT IN ('real', 'integer') ORDER BY t.number",
                (study_name,),
            ).fetchone()
            if bad is not None:
                refuse(f"trial {bad[0]}: objective {bad[1]} is {bad[2]}, not a number")
            short = con.execute(
                "SELECT t.number, count(v.trial_value_id) FROM trials t LEFT JOIN trial_values "
                f"v ON v.trial_id = t.trial_id WHERE t.study_id = {sid} AND t.state = "
                "'COMPLETE' GROUP BY t.trial_id HAVING count(v.trial_value_id) != ? "
                "ORDER BY t.number",
                (study_name, objectives),
            ).fetchone()
            if short is not None:
                refuse(f"trial {short[0]} is COMPLETE with {short[1]} value(s), not {objectives}")
        finally:
            con.close()
    except sqlite3.Error as exc:
        refuse(f"not Optuna's tables ({exc})")
    optuna = _optuna()
    try:
        rdb = optuna.storages.RDBStorage(f"sqlite:///{copy}")
        try:
            study = optuna.load_study(study_name=study_name, storage=rdb)
            trials = study.get_trials(deepcopy=False)
        finally:
            rdb.engine.dispose()
    except Exception as exc:  # Optuna's and SQLAlchemy's errors, of any class
        refuse(f"Optuna cannot read it back ({_first_line(exc)})")
    for t in trials if params else ():
        missing = sorted(params - set(t.params)) if params else []
        if t.state == optuna.trial.TrialState.COMPLETE and missing:
            refuse(f"trial {t.number} is COMPLETE without its parameter(s) {', '.join(missing)}")


def _storage_url(out: Path, storage: str | None) -> str:
    return storage if storage else f"sqlite:///{(out / 'study.db').resolve()}"


def _rdb(optuna, url: str, own: bool):
    kwargs: dict[str, Any] = {}
    if url.startswith("sqlite"):
        kwargs["engine_kwargs"] = {"connect_args": {"timeout": 120}}
    if not own:  # other processes may share it: a trial whose process died fails after 60 s
        kwargs.update(heartbeat_interval=10, grace_period=60)
    from sqlalchemy.exc import IntegrityError, OperationalError

    for attempt in range(10):
        try:
            rdb = optuna.storages.RDBStorage(url, **kwargs)
            break
        except (IntegrityError, OperationalError):
            # two processes creating one new database race for its schema: the loser retries
            if attempt == 9:
                raise
            time.sleep(0.2 * (attempt + 1))
    if url.startswith("sqlite"):
        from sqlalchemy import event

        def pragmas(dbapi_conn, _record):
            # write-ahead log, synced at checkpoints: a trial's writes cost no fsync each, and a
            # killed process loses at most the trial in flight (the database stays consistent)
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA synchronous=NORMAL")
            cur.close()

        event.listen(rdb.engine, "connect", pragmas)
        rdb.engine.dispose()  # connections made so far lack the pragmas
    return rdb


class StudyConflict(RuntimeError):
    """The study's database holds a trial this process did not expect (another process writes
    the study it owns): nothing is written over it."""


@contextlib.contextmanager
def _storage_errors(where):
    """Optuna's, SQLAlchemy's and SQLite's errors inside the block as one line naming
    ``where`` (the study's file, or the --storage URL), a ValueError."""
    from sqlalchemy.exc import SQLAlchemyError

    optuna = _optuna()
    try:
        yield
    except (optuna.exceptions.OptunaError, SQLAlchemyError, sqlite3.Error, StudyConflict) as exc:
        name = f"--storage {where!r}" if isinstance(where, str) else str(where)
        raise ValueError(f"{name}: {_first_line(exc)}") from None


def check_storage_target(storage: str, out: Path) -> None:
    """ValueError when the SQLite file of ``storage`` lies inside an smctrack output folder
    other than ``out`` (a folder with smctrack's lock or manifest file, e.g. another tune's
    ``study.db``): that folder is its job's alone, and its lock is not this process's to take;
    also when the file has another hard link (which may lie in such a folder).  Other URLs (a
    server database, SQLite in memory) are not files and pass."""
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError

    from ..output.outdir import LOCK_NAME, MANIFEST_NAME

    try:
        url = make_url(storage)
    except (ArgumentError, ValueError):
        return  # not a URL: opening it says so
    name = url.database or ""
    if not url.drivername.startswith("sqlite") or name in ("", ":memory:"):
        return
    if name.startswith("file:"):  # an SQLite URI filename (uri=true)
        name = name[len("file:") :].split("?", 1)[0]
        if name.startswith("//"):
            name = name[2:]
        if not name or name == ":memory:" or url.query.get("mode") == "memory":
            return
    path = Path(os.path.realpath(name))
    mine = Path(os.path.realpath(out))
    try:
        links = os.stat(path).st_nlink
    except OSError:
        links = 1  # (not there yet: SQLite creates it)
    if links > 1:  # another name of the file may lie in another job's folder
        raise ValueError(
            f"--storage: {path} has {links} hard links: one may be another smctrack job's "
            "study (a folder's files are that job's alone); use a copy of the file"
        )
    for folder in path.parents:
        if folder == mine:
            return  # this job's own folder: its lock is this job's
        if (folder / LOCK_NAME).exists() or (folder / MANIFEST_NAME).exists():
            raise ValueError(
                f"--storage: {storage!r} lies in {folder}, the output folder of another "
                "smctrack job (its files are that job's alone); use a database outside "
                "smctrack's output folders, or that folder as --out with --resume"
            )


def _first_line(exc: BaseException) -> str:
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0]


DB_FILES = ("study.db", "study.db-journal", "study.db-wal", "study.db-shm")


def _close_wal(db: Path) -> None:
    """Fold ``db``'s write-ahead log back in and leave it in rollback-journal mode, so that no
    -wal / -shm file outlives the job (a resume turns WAL on again).  Best effort: a connection
    still open elsewhere keeps them, and they are accepted as the job's files anyway.
    ValueError (:func:`check_db_files`) when the database or a side file is not a regular file
    (SQLite would block on a FIFO there)."""
    check_db_files(db.parent)
    if not db.is_file():
        return
    try:
        con = sqlite3.connect(db, timeout=5)
        try:
            con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
            con.execute("PRAGMA journal_mode=DELETE")
        finally:
            con.close()
    except sqlite3.Error:
        pass

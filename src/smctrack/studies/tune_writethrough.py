"""The trials of a tune's own study written through Optuna's RDB table models (private:
``optuna.storages._rdb.models``), version-gated by :func:`write_through_supported` with
``study.optimize`` as the fallback; and the bookkeeping of a trial's failure or interrupt."""

from __future__ import annotations

import contextlib
import json
import threading
import warnings

from .tune_objective import TrialFailed
from .tune_storage import StudyConflict


def _counted(t) -> bool:
    """A finished trial that counts towards --trials (not one cut off by a kill or Ctrl-C)."""
    import optuna

    done = (
        optuna.trial.TrialState.COMPLETE,
        optuna.trial.TrialState.FAIL,
        optuna.trial.TrialState.PRUNED,
    )
    return t.state in done and not t.user_attrs.get("interrupted")


def _attributed(trial, fn, *args):
    """``fn(*args)``; a failure's reason (or a Ctrl-C) recorded as user attributes of
    ``trial`` before it propagates."""
    try:
        return fn(*args)
    except TrialFailed as exc:
        trial.set_user_attr("fail_reason", str(exc))
        raise
    except KeyboardInterrupt:
        _mark_interrupted(trial)
        raise


def _mark_interrupted(trial) -> None:
    """Mark ``trial`` as cut off by Ctrl-C: failed, and not counted towards --trials."""
    trial.set_user_attr("interrupted", True)
    trial.set_user_attr("fail_reason", "interrupted")


@contextlib.contextmanager
def _transaction(rdb):
    """A session of the RDB storage ``rdb``, committed at the end, rolled back on any exception
    (a Ctrl-C included: the trial written next must not land in a half-made one)."""
    session = rdb.scoped_session()
    try:
        yield session
        session.commit()
    except BaseException:
        session.rollback()
        raise


def _renumber_duplicates(rdb, study_id: int) -> int:
    """Give each trial whose number an earlier row of study ``study_id`` already has (written
    by another process beside this study's own, e.g. a --storage of an earlier smctrack) a new
    number above the others, keeping the finished row's number; how many were renumbered.
    Optuna reads one trial per number (the last row), so a RUNNING duplicate hid the finished
    trial from --resume and trials.csv; renumbered, every row is read back and a stale RUNNING
    one is then failed as interrupted.  Nothing else of the rows changes."""
    from optuna.storages._rdb import models
    from sqlalchemy import select, update

    m = models.TrialModel
    with _transaction(rdb) as session:
        rows = session.execute(
            select(m.trial_id, m.number, m.state).where(m.study_id == study_id)
        ).all()
        groups: dict[int, list] = {}
        for r in rows:
            if r.number is not None:
                groups.setdefault(r.number, []).append(r)
        top = max(groups, default=-1) + 1
        moved = 0
        for _, group in sorted(groups.items()):
            # the finished row keeps the number (the first such), the others move
            keep_first = sorted(group, key=lambda r: (r.state.name == "RUNNING", r.trial_id))
            for r in keep_first[1:]:
                session.execute(update(m).where(m.trial_id == r.trial_id).values(number=top))
                top += 1
                moved += 1
    return moved


def _insert_trial(rdb, study_id: int, t) -> int:
    """Write the FrozenTrial ``t`` as a new trial of study ``study_id`` of the RDB storage
    ``rdb`` in one transaction (the trial, then its parameters, attributes and values, each an
    executemany); its trial id.  What ``RDBStorage.create_new_trial(study_id, template_trial=t)``
    stores, without its three statements per parameter (the distributions' compatibility is
    checked by the in-memory copy, which holds every trial); the number is ``t``'s."""
    from optuna.distributions import distribution_to_json
    from optuna.storages._rdb import models
    from sqlalchemy import func, insert, literal, select

    m = models.TrialModel
    with _transaction(rdb) as session:
        # the row only where its number is the one Optuna gives a new trial, the count of the
        # study's trials (one statement; a number already there means another process writes
        # the study: no second row for it)
        count = select(func.count()).select_from(m).where(m.study_id == study_id)
        cols = {
            "study_id": study_id,
            "number": t.number,
            "state": t.state,
            "datetime_start": t.datetime_start,  # the model stores them as naive UTC
            "datetime_complete": t.datetime_complete,
        }
        row = select(*(literal(v, type_=m.__table__.c[k].type) for k, v in cols.items()))
        res = session.execute(
            insert(m).from_select(list(cols), row.where(count.scalar_subquery() == t.number))
        )
        if res.rowcount != 1:
            there = session.execute(count).scalar()
            raise StudyConflict(
                f"trial {t.number}: the study holds {there} trials, not {t.number}: another "
                "process writes it; nothing was written for this trial"
            )
        tid = res.lastrowid
        params = [
            {
                "trial_id": tid,
                "param_name": name,
                "param_value": t.distributions[name].to_internal_repr(value),
                "distribution_json": distribution_to_json(t.distributions[name]),
            }
            for name, value in t.params.items()
        ]
        _insert_rows(session, models.TrialParamModel, params)
        _insert_attrs(session, models.TrialSystemAttributeModel, tid, t.system_attrs)
        _insert_attrs(session, models.TrialUserAttributeModel, tid, t.user_attrs)
        _insert_values(session, tid, t.values)
    return tid


def _finish_trial(rdb, tid: int, t, written) -> None:
    """Store the end of the running trial ``tid`` as the finished FrozenTrial ``t`` has it
    (state, completion time, values, the user attributes not in ``written``, those stored
    when it started) in one transaction, as ``set_trial_user_attr`` and
    ``set_trial_state_values`` do in several."""
    from optuna.storages._rdb import models

    with _transaction(rdb) as session:
        trial = models.TrialModel.find_or_raise_by_id(tid, session, for_update=True)
        rdb.check_trial_is_updatable(tid, trial.state)
        new = {k: v for k, v in t.user_attrs.items() if k not in written}
        _insert_attrs(session, models.TrialUserAttributeModel, tid, new)
        _insert_values(session, tid, t.values)
        trial.state = t.state
        trial.datetime_complete = t.datetime_complete


def _insert_rows(session, model, rows: list[dict]) -> None:
    if rows:
        from sqlalchemy import insert

        session.execute(insert(model), rows)


def _insert_attrs(session, model, tid: int, attrs: dict) -> None:
    rows = [{"trial_id": tid, "key": k, "value_json": json.dumps(v)} for k, v in attrs.items()]
    _insert_rows(session, model, rows)


def _insert_values(session, tid: int, values) -> None:
    from optuna.storages._rdb import models

    rows = []
    for objective, v in enumerate(values or ()):
        stored, kind = models.TrialValueModel.value_to_stored_repr(v)
        rows.append({"trial_id": tid, "objective": objective, "value": stored, "value_type": kind})
    _insert_rows(session, models.TrialValueModel, rows)


#: the Optuna versions (lowest, first one above) whose RDB table models :class:`WriteThrough`
#: writes (private: ``optuna.storages._rdb.models``; checked against ``study.optimize`` by
#: tests/test_tune.py on 5.1); with any other version the own study runs ``study.optimize``
WRITE_THROUGH_OPTUNA = ((5, 0), (6, 0))


def write_through_supported(optuna) -> bool:
    """Whether the installed Optuna is one :class:`WriteThrough` was checked on."""
    try:
        version = tuple(int(v) for v in optuna.__version__.split(".")[:2])
    except ValueError:  # a development version
        return False
    low, high = WRITE_THROUGH_OPTUNA
    return low <= version < high


class WriteThrough:
    """A study in this process's own RDB storage, sampled from an in-memory copy.

    Through :meth:`optuna.Study.optimize`, the RDB storage costs ~54 SQL statements per trial
    (each suggestion, attribute and state its own transaction of ORM queries; the trials read
    back for sampling and for tell): about 20 ms of Python per trial, eight times TPE's own
    sampling.  Here the sampler works on an :class:`optuna.storages.InMemoryStorage` study
    holding the same trials (the stored ones copied in, then each new one), so it draws what
    it would draw from the database, and each trial is written through in two transactions,
    6 statements, no reads (:func:`_insert_trial`, :func:`_finish_trial`): created RUNNING
    with its parameters and the sampler's attributes before the kernel runs, then finished
    with its user attributes, state and values.  The database holds what ``optimize`` would
    have stored, and a kill finds the same there (a trial killed in the kernel is RUNNING with
    its parameters; every finished trial is committed).  Only for a storage no other process
    writes (the folder's lock): the copy and the database number the trials alike because
    each trial's ask and its row are made under one lock."""

    def __init__(self, optuna, study, storage, notify=None):
        self.optuna = optuna
        #: ``notify(frozen_trial, study)`` after each trial is written (the in-memory copy)
        self.notify = notify
        self.rdb = storage
        self.study_id = storage.get_study_id_from_name(study.study_name)
        self.mem = optuna.create_study(
            storage=optuna.storages.InMemoryStorage(),
            sampler=study.sampler,
            directions=study.directions,
            study_name=study.study_name,
        )
        self.mem.add_trials(study.get_trials(deepcopy=False))
        #: held from a trial's ask to its row in the database, so that both number alike
        self.lock = threading.Lock()
        #: the user attributes stored with each running trial's row
        self.written: dict[int, set[str]] = {}

    def _running(self, trial):
        """The copy's frozen trial of ``trial`` (running: its parameters and the sampler's
        attributes so far)."""
        running = (self.optuna.trial.TrialState.RUNNING,)
        return next(t for t in self.mem.get_trials(False, running) if t.number == trial.number)

    def _finish(self, trial, row: int | None, values) -> None:
        """Tell the copy (values None: failed; a value that is not finite fails the trial as
        ``optimize`` does) and write the finished trial through."""
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if values is None:
                done = self.mem.tell(trial, state=self.optuna.trial.TrialState.FAIL)
            else:
                done = self.mem.tell(trial, values)
        if row is None:  # failed before its row was written: the whole trial at once
            _insert_trial(self.rdb, self.study_id, done)
        else:
            _finish_trial(self.rdb, row, done, self.written.pop(row))
        if self.notify is not None:
            self.notify(done, self.mem)

    def one(self, pick, measure) -> None:
        """Run one trial.  A TrialFailed fails the trial and is swallowed; any other exception
        (a Ctrl-C included) fails it and propagates."""
        row = None
        with self.lock:
            trial = self.mem.ask()
            try:
                law = _attributed(trial, pick, trial)
                running = self._running(trial)
                row = _insert_trial(self.rdb, self.study_id, running)
                self.written[row] = set(running.user_attrs)
            except StudyConflict:
                raise  # (no row of this trial may be written)
            except BaseException as exc:
                self._failed(trial, row, exc)
                if isinstance(exc, TrialFailed):
                    return
                raise
        try:
            values = _attributed(trial, measure, trial, law)
        except BaseException as exc:
            self._failed(trial, row, exc)
            if isinstance(exc, TrialFailed):
                return
            raise
        self._finish(trial, row, values)

    def _failed(self, trial, row: int | None, exc: BaseException) -> None:
        """Finish ``trial`` as failed by ``exc``; a Ctrl-C in this class's own writes (outside
        the objective) marks it interrupted too."""
        if isinstance(exc, KeyboardInterrupt) and "interrupted" not in trial.user_attrs:
            _mark_interrupted(trial)
        self._finish(trial, row, None)

    def run(self, n: int, workers: int, pick, measure, stop: list, count=None) -> None:
        """``n`` trials, ``workers`` at a time (threads), until ``stop`` holds a signal;
        ``count(k)`` once k of them have finished."""
        left, finished = [n], [0]
        failed: list[BaseException] = []
        claim = threading.Lock()

        def worker() -> None:
            while True:
                with claim:
                    if stop or failed or left[0] <= 0:
                        return
                    left[0] -= 1
                try:
                    self.one(pick, measure)
                except BaseException as exc:
                    failed.append(exc)  # the other workers finish their trial, then stop
                    raise
                with claim:
                    finished[0] += 1
                    k = finished[0]
                if count is not None:
                    count(k)

        if workers == 1:
            worker()
            return
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(workers) as pool:
            for f in [pool.submit(worker) for _ in range(workers)]:
                f.result()

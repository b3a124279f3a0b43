"""Robust gain tuning (``smctrack tune``): Optuna over a law's gains, scored on Monte-Carlo draws.

Each trial evaluates one gain set on the same K draws of the scenario's ``[sweep.vary]`` table
(run i of a sweep with the tuning seed: common random numbers) in one call of the compiled batch
kernel; only the gain matrix changes between trials.  Per draw d the cost is::

    J_d = sum_m w_m m_d / s_m + saturated_penalty * f_d          (a draw that did not diverge)
    J_d = max(diverged_penalty, max of J over the trial's finished draws)   (a diverged draw)

with the metrics m of ``[tune.objective] weights``, their scales s_m (the mean of m over the
tuning draws with the scenario's own gains, so that the untuned gains score about sum w_m) and
f_d the fraction of samples at the torque (or voltage) limit.  The trial's score is a risk
measure over the K costs: ``mean``, ``quantile`` (the ``level`` quantile) or ``cvar`` (the mean
of the worst 1 - level fraction).  With ``pareto = [m1, m2(, m3)]`` each named metric gets its
own risk value (J_d of that metric alone) and the study is multi-objective.

The study lives in Optuna's RDB storage (``OUT/study.db``, SQLite, by default), so a killed
tune continues with ``resume=True``; trials whose process died are marked failed (reason
``interrupted``) and not counted.  See docs/tuning.md.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import math
import os
import signal
import sqlite3
import stat
import textwrap
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

import numpy as np

from ..control.smc import CONTROLLERS, N_GAINS, LawParams, Tunable
from . import robustness  # the robustness checks of validation and the robust objective
from .assumptions import rewrite_tuned  # [assumptions] that name a tuned field of several laws
from .tunespec import (  # noqa: F401  (re-exported: the schema side of tune)
    OBJECTIVE_METRICS,
    RISKS,
    SAMPLERS,
    GainRange,
    TuneObjective,
    TuneSpec,
    _space_of,
    odd_pairs,
    search_space,
    tunable_labels,
    tune_problems,
)

if TYPE_CHECKING:
    from .scenario import Scenario

__all__ = [
    "OBJECTIVE_METRICS",
    "GainRange",
    "TuneObjective",
    "TuneSpec",
    "TrialFailed",
    "NoScoredTrial",
    "search_space",
    "odd_pairs",
    "DrawSet",
    "Objective",
    "run_tune",
    "tune_problems",
    "tunable_labels",
    "OPTUNA_MISSING",
    "RESUME_IGNORES",
]

OPTUNA_MISSING = "smctrack tune needs Optuna: pip install 'smctrack[tune]'"
CMAES_MISSING = "--sampler: cmaes needs the cmaes package: pip install 'smctrack[tune]'"
#: --all with --controller (or ``all=True`` with ``controller``), refused by the CLI and the API
ALL_AND_CONTROLLER = "--all: give either --all or --controller, not both"
#: scenario fields that no trial of a tune reads (its draws are a sweep plan of ``draws`` runs
#: with the tuning seed, DrawSet.build) and that every output of a run is written from again:
#: a study's identity and the tune folder's job leave them out, so editing them does not refuse
#: --resume (as :data:`smctrack.studies.sweep.RESUME_IGNORES`; docs/tuning.md)
RESUME_IGNORES = ("description", "assumptions", "sweep.runs", "sweep.seed")


# --------------------------------------------------------------------------------------------
# evaluation


class TrialFailed(RuntimeError):
    """A trial that cannot be scored (every draw diverged, or invalid gains); Optuna records
    it as failed with this reason and the study goes on."""


class NoScoredTrial(ValueError):
    """Every trial of a controller failed (every draw diverged in every trial): the study ran,
    but there are no tuned gains (``smctrack tune`` exits with status 3)."""


def metric_columns(rows: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """(metric -> per-draw values, diverged mask, saturated fraction) of batch rows."""
    from ..simulate import BATCH_COLUMNS

    c = {k: rows[:, i] for i, k in enumerate(BATCH_COLUMNS)}
    m = {
        "iae": c["iae_u"] + c["iae_w"],
        "isv": c["isv_r"] + c["isv_l"],
        "chattering": c["chattering"],
        "peak_torque": c["peak_abs_torque"],
        "rms_position_error": c["rms_position_error"],
        "final_position_error": c["final_position_error"],
    }
    bad = c["status"] != 0
    for v in m.values():
        bad |= ~np.isfinite(v)
    return m, bad, np.where(bad, 0.0, c["saturated_fraction"])


def risk(values: np.ndarray, measure: str, level: float) -> float:
    """Risk of per-draw costs: mean, the ``level`` quantile, or CVaR (mean of the worst
    ceil((1 - level) K) draws)."""
    if measure == "mean":
        return float(np.mean(values))
    if measure == "quantile":
        return float(np.quantile(values, level))
    k = max(1, math.ceil((1.0 - level) * values.size - 1e-9))
    return float(np.mean(np.sort(values)[-k:]))


def check_vary(plan, label: str) -> None:
    """ValueError when the [sweep.vary] table of ``plan`` (a SweepPlan) varies a gain of
    controller ``label``, which tune sets itself."""
    from .distributions import field_paths

    for path in plan.spec.vary:
        if any(k[:2] == ("controllers", label) for k in field_paths(plan.base_data, path)):
            raise ValueError(
                f"sweep.vary.{path}: varies a gain of controller {label!r}, which tune "
                "sets; remove it from [sweep.vary] to tune this controller"
            )


@dataclass
class DrawSet:
    """The batch arrays of K draws of a scenario for one controller (built once per study);
    :meth:`run` evaluates a gain set on all of them in one compiled call."""

    label: str
    base: LawParams
    arrays: dict
    seed: int
    draws: int
    threads: int | None = None
    precision: str = "exact"  # the [tune] table's: the batch kernel's

    @classmethod
    def build(cls, scenario: Scenario, label: str, draws: int, seed: int) -> DrawSet:
        from ..engine.batch import batch_arrays
        from .sweep import SweepPlan

        plan = SweepPlan.from_scenario(scenario, runs=draws, seed=seed)
        check_vary(plan, label)
        scenarios = [plan.run_scenario(i)[0] for i in range(draws)]
        sc0 = plan.scenario
        same = (sc0.reference, sc0.robot.d, sc0.final_time, sc0.control.period)
        shared = all(
            (s.reference, s.robot.d, s.final_time, s.control.period) == same for s in scenarios
        )
        setups = [s.setups([label])[0] for s in scenarios]
        arrays = batch_arrays(setups, plan.base_reference if shared else None)
        precision = (scenario.tune or _default_spec()).kernel_precision
        return cls(label, scenario.controllers[label], arrays, seed, draws, precision=precision)

    def run(self, law: LawParams) -> np.ndarray:
        """Batch rows (K, len(BATCH_COLUMNS)) of ``law`` on every draw."""
        from ..engine.batch import run_batch_arrays

        if CONTROLLERS[law.kind].code != self.arrays["kind"]:
            raise ValueError(f"{law.kind}: not the kind of controller {self.label!r}")
        a = dict(self.arrays)
        a["g"] = np.ascontiguousarray(np.broadcast_to(law.as_array(), (self.draws, N_GAINS)))
        return run_batch_arrays(a, threads=self.threads, precision=self.precision)


@dataclass(frozen=True)
class Score:
    """A gain set's evaluation: objective values, risk of each metric, draw counts."""

    values: tuple[float, ...]
    metric_risk: dict[str, float]
    metric_mean: dict[str, float | None]
    diverged: int
    saturated: int
    draws: int


@dataclass(frozen=True)
class Objective:
    """Turns batch rows into the study's objective values (see the module docstring)."""

    spec: TuneObjective
    scales: dict[str, float]
    #: the metrics whose scale fell back to 1.0 (every untuned draw diverged, or a mean <= 0)
    unscaled: tuple[str, ...] = ()

    @classmethod
    def from_baseline(cls, spec: TuneObjective, rows: np.ndarray) -> Objective:
        m, bad, _ = metric_columns(rows)
        scales, unscaled = {}, []
        for k, v in m.items():
            ok = v[~bad]
            s = float(np.mean(ok)) if ok.size else math.nan
            if not (math.isfinite(s) and s > 0):
                s = 1.0
                unscaled.append(k)
            scales[k] = s
        return cls(spec, scales, tuple(unscaled))

    def _cost(self, m, bad, sat, weights: dict[str, float]) -> np.ndarray:
        with np.errstate(all="ignore"):
            j = sum(w * m[k] / self.scales[k] for k, w in weights.items() if w > 0)
            j = np.asarray(j, dtype=float) + self.spec.saturated_penalty * sat
        bad = bad | ~np.isfinite(j)
        worst = float(np.max(j[~bad])) if (~bad).any() else 0.0
        return np.where(bad, max(self.spec.diverged_penalty, worst), j)

    def score(self, rows: np.ndarray) -> Score:
        m, bad, sat = metric_columns(rows)
        o = self.spec
        if o.pareto is None:
            values: tuple[float, ...] = (risk(self._cost(m, bad, sat, o.weights), o.risk, o.level),)
        else:
            values = tuple(
                risk(self._cost(m, bad, sat, {k: 1.0}), o.risk, o.level) for k in o.pareto
            )
        metric_risk = {
            k: risk(self._cost(m, bad, sat, {k: 1.0}), o.risk, o.level) for k in OBJECTIVE_METRICS
        }
        ok = ~bad
        metric_mean = {k: (float(np.mean(v[ok])) if ok.any() else None) for k, v in m.items()}
        return Score(
            values, metric_risk, metric_mean, int(bad.sum()), int((sat > 0).sum()), rows.shape[0]
        )


# --------------------------------------------------------------------------------------------
# sampling


def _pair_label(p: int, q: int) -> str:
    return f"{p}/{q}"


def suggest(trial, space: dict[str, Tunable], base: LawParams, max_q: int) -> LawParams:
    """The trial's gain set: every tunable of ``space`` drawn by ``trial``, the rest from
    ``base``; (p, q) as one choice, offsets above p/q added."""
    vals: dict[str, Any] = {}
    for name, t in space.items():
        if t.scale == "odd-ratio":
            pick = trial.suggest_categorical(
                name, [_pair_label(*pq) for pq in odd_pairs(t.low, t.high, max_q)]
            )
            p, q = map(int, pick.split("/"))
            vals.update(p=p, q=q)
        elif t.above is None:
            vals[name] = trial.suggest_float(name, t.low, t.high, log=t.scale == "log")
    for name, t in space.items():
        if t.above is not None:
            off = trial.suggest_float(
                f"{name}_minus_{t.above}", t.low, t.high, log=t.scale == "log"
            )
            alpha = vals.get("p", getattr(base, "p", 1)) / vals.get("q", getattr(base, "q", 1))
            vals[name] = alpha + off
    return law_with(base, vals)


def law_with(base: LawParams, vals: dict[str, Any]) -> LawParams:
    """``base`` with the values ``vals``, validated (TrialFailed when the law rejects them)."""
    try:
        return type(base).model_validate({**base.model_dump(), **vals})
    except ValueError as exc:
        raise TrialFailed(f"invalid gains {vals}: {exc}") from None


#: significant digits of the tuned gains in best.toml and tune.json: the held-out validation
#: scores these rounded gains (a trial's own score, in trials.csv, is of its unrounded ones)
GAIN_DIGITS = 6


def rounded_gains(law: LawParams, space: dict[str, Tunable]) -> tuple[LawParams, bool]:
    """(``law`` with its tuned real gains rounded to :data:`GAIN_DIGITS` significant digits,
    True), or (``law``, False) where the rounded gains break a constraint of the law (e.g.
    gamma > p/q by less than the rounding)."""
    vals = {
        k: float(f"{v:.{GAIN_DIGITS}g}")
        for k in space
        if isinstance(v := getattr(law, k, None), float) and math.isfinite(v)
    }
    try:
        return type(law).model_validate({**law.model_dump(), **vals}), True
    except ValueError:
        return law, False


def param_names(space: dict[str, Tunable]) -> set[str]:
    """The names of the Optuna parameters a trial of ``space`` draws (:func:`suggest`)."""
    return {name if t.above is None else f"{name}_minus_{t.above}" for name, t in space.items()}


def params_to_law(base: LawParams, space: dict[str, Tunable], params: dict) -> LawParams:
    """The law of a finished trial's ``params`` (as :func:`suggest` drew them)."""
    vals: dict[str, Any] = {}
    for name, t in space.items():
        if t.scale == "odd-ratio":
            p, q = map(int, str(params[name]).split("/"))
            vals.update(p=p, q=q)
        elif t.above is None:
            vals[name] = params[name]
    for name, t in space.items():
        if t.above is not None:
            alpha = vals.get("p", getattr(base, "p", 1)) / vals.get("q", getattr(base, "q", 1))
            vals[name] = alpha + params[f"{name}_minus_{t.above}"]
    return law_with(base, vals)


# --------------------------------------------------------------------------------------------
# the study


def _optuna():
    try:
        import optuna
    except ImportError:
        raise ValueError(OPTUNA_MISSING) from None
    optuna.logging.set_verbosity(optuna.logging.ERROR)  # failed trials: trials.csv says why
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
    return optuna


def _sampler(optuna, name: str, seed: int, multi: bool):
    if name == "tpe":
        return optuna.samplers.TPESampler(seed=seed)
    if name == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    if multi:
        raise ValueError(
            "--sampler: cmaes is single-objective; use tpe or random with tune.objective.pareto"
        )
    try:
        import cmaes  # noqa: F401  (Optuna imports it only at the first CMA-ES trial)
    except ImportError:
        raise ValueError(CMAES_MISSING) from None
    return optuna.samplers.CmaEsSampler(seed=seed, warn_independent_sampling=False)


def study_identity(
    scenario: Scenario, label: str, draws: int, seed: int, sampler: str = "tpe"
) -> dict:
    """What a study's trials depend on; a resumed or joined study must carry the same.  The
    scenario's hash leaves out ``[tune] draws`` and ``seed`` (compared on their own)."""
    from ..control.registry import laws_digest
    from ..jitcache import code_hash
    from ..output.outdir import without_fields

    law_kind = scenario.controllers[label].kind if label in scenario.controllers else label
    spec = scenario.tune or _default_spec()
    plain = spec.model_copy(update={"draws": TuneSpec().draws, "seed": TuneSpec().seed})
    unseeded = scenario.model_copy(update={"tune": plain})
    tables = without_fields(unseeded.model_dump(mode="json", exclude_none=True), RESUME_IGNORES)
    text = json.dumps(tables, sort_keys=True)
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
        "code": code_hash() + (f"|{laws}" if (laws := laws_digest([law_kind])) else ""),
    }


#: identity keys that a study of an earlier smctrack may lack (then not compared on their own)
_NEWER_KEYS = ("sampler", "precision")


def _mismatch(where: str, stored: dict, want: dict) -> str | None:
    """The one line that says how ``stored`` (a study's identity) differs from ``want``."""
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


@dataclass
class TuneRun:
    """One controller's tuning, as :func:`run_tune` returns it."""

    label: str
    study: Any
    space: dict[str, Tunable]
    objective: Objective
    best: list[LawParams]
    best_numbers: list[int]
    validation: list[dict]
    untuned_validation: dict
    seconds: float
    optimize_seconds: float  # the trials' wall time (sampling and storage included)
    kernel_seconds: float  # of it, in the batch kernel
    trials_run: int
    files: list[Path] = field(default_factory=list)
    #: per best trial: whether ``best`` holds its gains rounded to :data:`GAIN_DIGITS` (False:
    #: rounding broke a constraint of the law, the gains are the trial's own)
    rounded: list[bool] = field(default_factory=list)


@dataclass(frozen=True)
class TrialNote:
    """One finished trial, as the progress of a tune reports it (``on_trial`` of
    :func:`optimize` and :func:`run_tune`)."""

    number: int
    #: the trials counted towards --trials so far (this one included), of ``total``
    done: int
    total: int
    #: its objective values; None when it failed
    values: tuple[float, ...] | None
    #: why it failed ("all 4 draws diverged"); "" when it did not
    fail_reason: str
    #: the best trial so far and its values (one objective); None before one completes, and
    #: with several objectives
    best_number: int | None
    best_values: tuple[float, ...] | None
    #: the number of trials on the Pareto front so far (several objectives; else 0)
    front: int = 0


def score_words(objective: TuneObjective, draws: int, fresh: bool = False) -> str:
    """What a trial's score (each of the Pareto scores) is, in words: the risk measure over
    ``draws`` (``fresh``: held-out) draws of the per-draw cost, the cost's scale, and that
    lower is better."""
    o = objective
    if o.risk == "mean":
        what = "the mean"
    elif o.risk == "quantile":
        what = f"the {o.level:g} quantile"
    else:
        what = f"the mean of the worst {100 * (1 - o.level):g} %"
    over = f"over {draws}{' fresh' if fresh else ''} draws"
    if o.pareto is None:
        cost = "the weighted metrics, each divided by its mean with the untuned gains"
        return f"{what} {over} of the cost ({cost}); lower is better"
    return (
        f"{what} {over} of each metric divided by its mean with the untuned gains; lower is better"
    )


def optimize(
    scenario: Scenario,
    label: str,
    trials: int,
    storage,
    study_name: str,
    draws: int,
    seed: int,
    sampler: str = "tpe",
    workers: int = 1,
    own_storage: bool = False,
    progress: Callable[[int, int], None] | None = None,
    on_trial: Callable[[TrialNote], None] | None = None,
) -> TuneRun:
    """Run (or continue) the study of ``label`` until it holds ``trials`` counted trials;
    ``progress(done, trials)`` at the start and as trials finish, ``on_trial(note)`` after each
    finished trial of this process (:class:`TrialNote`: its score or why it failed, the best
    so far)."""
    optuna = _optuna()
    spec = scenario.tune or _default_spec()
    space = search_space(scenario, label)
    ident = study_identity(scenario, label, draws, seed, sampler)
    t_start = time.perf_counter()
    drawset = robustness.tuning_draws(scenario, label, draws, seed)  # [tune] robust: expanded
    cores = os.cpu_count() or 1
    drawset.threads = max(1, cores // max(1, workers))
    objective = Objective.from_baseline(spec.objective, drawset.run(drawset.base))
    multi = spec.objective.pareto is not None
    directions = ["minimize"] * len(spec.objective.names)
    study = optuna.create_study(
        study_name=study_name,
        storage=storage,
        sampler=_sampler(optuna, sampler, seed, multi),
        directions=directions,
        load_if_exists=True,
    )
    stored = study.user_attrs.get("smctrack")
    if stored is None:
        study.set_user_attr("smctrack", ident)
        study.set_user_attr("objective", spec.objective.model_dump(mode="json"))
        study.set_metric_names(list(spec.objective.names))
        for key, value in scale_attrs(objective).items():
            study.set_user_attr(key, value)
    else:
        msg = _mismatch(f"study {study_name!r}", stored, ident)
        if msg is None and study.user_attrs.get("objective") != spec.objective.model_dump(
            mode="json"
        ):
            msg = f"study {study_name!r}: was made with another [tune.objective]; use a new --out"
        if msg:
            raise ValueError(msg)
        attrs = study.user_attrs
        for key, value in scale_attrs(objective).items():  # (a study of an earlier version)
            if key not in attrs:
                study.set_user_attr(key, value)
    if own_storage:  # the folder's lock says no other tune uses this study: a RUNNING trial died
        _renumber_duplicates(storage, study._study_id)
        for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
            study._storage.set_trial_user_attr(t._trial_id, "interrupted", True)
            study._storage.set_trial_user_attr(t._trial_id, "fail_reason", "interrupted")
            study._storage.set_trial_state_values(t._trial_id, optuna.trial.TrialState.FAIL)
    # a resumed (or joined) study continues the sampler's stream rather than restarting it
    study.sampler = _sampler(
        optuna, sampler, stream_seed(seed, len(study.get_trials(deepcopy=False))), multi
    )
    kernel = [0.0]
    ran = [0]

    def pick(trial) -> LawParams:
        ran[0] += 1
        return suggest(trial, space, drawset.base, spec.max_q)

    def measure(trial, law: LawParams):
        t0 = time.perf_counter()
        rows = drawset.run(law)
        kernel[0] += time.perf_counter() - t0
        sc = objective.score(rows)
        for key, value in score_attrs(sc).items():
            trial.set_user_attr(key, value)
        if sc.diverged == sc.draws:
            raise TrialFailed(f"all {sc.draws} draws diverged")
        return sc.values if multi else sc.values[0]

    def evaluate(trial):  # the shared storage's objective, for study.optimize
        law = _attributed(trial, pick, trial)
        return _attributed(trial, measure, trial, law)

    done = sum(map(_counted, study.get_trials(deepcopy=False)))
    remaining = max(0, trials - done)
    noted = [done]
    note_lock = threading.Lock()

    def note(trial, study_) -> None:
        """``on_trial`` of a finished trial (``study_`` holds it)."""
        if on_trial is None or not _counted(trial):
            return
        with note_lock:
            noted[0] += 1
            n = noted[0]
        complete = trial.state == optuna.trial.TrialState.COMPLETE
        best_number = best_values = None
        front = 0
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if multi:
                front = len(study_.best_trials)
            else:
                with contextlib.suppress(ValueError):  # (no trial completed yet)
                    best = study_.best_trial
                    best_number, best_values = best.number, tuple(best.values)
        values = tuple(trial.values) if complete and trial.values is not None else None
        on_trial(
            TrialNote(
                trial.number,
                min(n, trials),
                trials,
                values,
                "" if complete else _fail_reason(trial),
                best_number,
                best_values,
                front,
            )
        )

    stop: list[int] = []

    def on_trial_done(study_, trial):
        if stop:
            study_.stop()
        note(trial, study_)
        if progress is not None:
            progress(sum(map(_counted, study_.get_trials(deepcopy=False))), trials)

    if progress is not None:
        progress(done, trials)
    t_opt = time.perf_counter()

    def run(n: int) -> None:
        study.optimize(
            evaluate,
            n_trials=n,
            n_jobs=workers,
            catch=(TrialFailed,),
            callbacks=[on_trial_done],
            gc_after_trial=False,
        )

    with _deferred_signals(stop):
        if own_storage and not write_through_supported(optuna):  # Optuna's own way, slower
            if remaining:
                run(remaining)
        elif own_storage:  # this process alone: exactly the remaining trials, sampled in memory
            if remaining:
                mirror = WriteThrough(optuna, study, storage, note)
                count = (lambda n: progress(done + n, trials)) if progress is not None else None
                mirror.run(remaining, workers, pick, measure, stop, count)
        else:  # other processes may run trials of the study: count theirs before each batch
            while not stop:
                # a trial whose process died fails once its heartbeat is older than the grace
                # period; until then it is waited for, so that the study ends with N finished
                optuna.storages.fail_stale_trials(study)
                now = study.get_trials(deepcopy=False)
                done = sum(map(_counted, now))
                busy = done + sum(t.state == optuna.trial.TrialState.RUNNING for t in now)
                if done >= trials:
                    break
                if busy >= trials:  # the others' trials in flight finish (or go stale) first
                    time.sleep(SHARED_POLL_S)
                    continue
                run(min(workers, trials - busy))
    t_opt = time.perf_counter() - t_opt
    complete = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
    if not complete:
        raise NoScoredTrial(
            f"{label}: no trial finished with a score (every draw diverged in every trial); "
            "narrow the ranges in [tune.gains], then rerun with --overwrite (--resume would "
            "only add trials to these failed ones)"
        )
    bests = study.best_trials if multi else [study.best_trial]
    # the Pareto points by the sum of their (normalised) objectives: best.toml holds the first
    bests = sorted(bests, key=lambda t: (sum(t.values), t.number))[:10]
    # the gains as best.toml writes them (rounded), so that the held-out scores are theirs
    written = [rounded_gains(params_to_law(drawset.base, space, t.params), space) for t in bests]
    laws = [law for law, _ in written]
    # held-out validation: M fresh draws, tuned beside untuned, scored with the tuning scales
    held = DrawSet.build(scenario, label, spec.validation_draws, spec.held_out_seed)
    held.threads = cores
    untuned = objective.score(held.run(held.base))
    validation = [_score_doc(objective.score(held.run(law))) for law in laws]
    return TuneRun(
        label,
        study,
        space,
        objective,
        laws,
        [t.number for t in bests],
        validation,
        _score_doc(untuned),
        time.perf_counter() - t_start,
        t_opt,
        kernel[0],
        ran[0],
        rounded=[r for _, r in written],
    )


def score_attrs(s: Score) -> dict[str, Any]:
    """A trial's user attributes in the study: one scalar each, so that optuna-dashboard
    lists and sorts them: ``diverged`` and ``saturated`` (draws), ``risk_METRIC`` (the risk
    measure of that metric's cost alone, as ``trials.csv``) and ``mean_METRIC`` (its mean over
    the finished draws, in the metric's unit; absent when every draw diverged)."""
    attrs: dict[str, Any] = {"diverged": s.diverged, "saturated": s.saturated}
    attrs |= {f"risk_{k}": v for k, v in s.metric_risk.items()}
    attrs |= {f"mean_{k}": v for k, v in s.metric_mean.items() if v is not None}
    return attrs


def scale_attrs(objective: Objective) -> dict[str, float]:
    """The study's user attributes ``scale_METRIC``: the tuning scales (each metric's mean
    over the tuning draws with the untuned gains, that the costs divide by)."""
    return {f"scale_{k}": v for k, v in objective.scales.items()}


def trial_draws(t) -> tuple[int | None, int | None, dict[str, float]]:
    """(diverged, saturated, risk per metric) of a stored trial: its scalar attributes
    (:func:`score_attrs`), or the one ``draws`` attribute of studies written before them."""
    old = t.user_attrs.get("draws")
    if isinstance(old, dict):
        return old.get("diverged"), old.get("saturated"), dict(old.get("risk", {}))
    a = t.user_attrs
    risk = {k: a[f"risk_{k}"] for k in OBJECTIVE_METRICS if f"risk_{k}" in a}
    return a.get("diverged"), a.get("saturated"), risk


def _score_doc(s: Score) -> dict:
    return {
        "values": list(s.values),
        "risk": s.metric_risk,
        "mean": s.metric_mean,
        "diverged": s.diverged,
        "saturated": s.saturated,
        "draws": s.draws,
    }


def _default_spec() -> TuneSpec:
    return TuneSpec()


# --------------------------------------------------------------------------------------------
# outputs


def finished_trials(study) -> list:
    """The study's trials that finished (not those another process is still running)."""
    return [t for t in study.get_trials(deepcopy=False) if t.state.is_finished()]


#: the reason of a failed trial that did not record one: Optuna failed it when its process
#: stopped sending heartbeats (a shared --storage)
STALE_REASON = "no heartbeat (its process died)"


def _fail_reason(t) -> str:
    reason = t.user_attrs.get("fail_reason", "")
    return reason or (STALE_REASON if t.state.name == "FAIL" else "")


def trials_csv(run: TuneRun, names: tuple[str, ...]) -> str:
    """Every finished trial: number, state, objective values, risk per metric, draws, gains,
    reason."""
    trials = finished_trials(run.study)
    params = sorted({k for t in trials for k in t.params})
    cols = [
        "number",
        "state",
        *names,
        *(f"risk_{k}" for k in OBJECTIVE_METRICS),
        "diverged",
        "saturated",
        *params,
        "seconds",
        "fail_reason",
    ]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for t in trials:
        vals = t.values or [None] * len(names)
        diverged, saturated, r = trial_draws(t)
        dur = t.duration.total_seconds() if t.duration is not None else None
        w.writerow(
            [
                t.number,
                t.state.name,
                *vals,
                *(r.get(k) for k in OBJECTIVE_METRICS),
                diverged,
                saturated,
                *(t.params.get(k) for k in params),
                dur,
                _fail_reason(t),
            ]
        )
    return buf.getvalue()


#: the integer columns of trials.csv (int64 in trials.parquet; empty where a trial failed
#: before its draws ran)
TRIALS_INTEGERS = ("number", "diverged", "saturated")


def trials_units(run: TuneRun, names: tuple[str, ...]) -> dict[str, str]:
    """The units of trials.csv's columns: ``seconds`` in s; the objective values and the
    ``risk_*`` columns ``1`` (costs divided by the untuned gains' means, the scales); the gains
    whose field documents a unit (``[1/s]`` in its description)."""
    from .sweep import _UNIT

    units = {"seconds": "s", **{n: "1" for n in names}}
    units |= {f"risk_{k}": "1" for k in OBJECTIVE_METRICS}
    fields = type(run.best[0]).model_fields if run.best else {}
    for k in run.space:
        found = _UNIT.search(fields[k].description or "") if k in fields else None
        if found:
            units[k] = found.group(1)
    return units


def validation_markdown(run: TuneRun, spec: TuneSpec, names: tuple[str, ...]) -> str:
    o = spec.objective
    what = f"{o.risk}" + ("" if o.risk == "mean" else f" at level {o.level:g}")
    lines = [
        f"# Held-out validation: {run.label}",
        "",
        f"{spec.validation_draws} fresh draws of [sweep.vary] (seed {spec.held_out_seed}; the "
        f"tuning used seed {spec.seed}); risk measure: {what}; lower is better.",
        "",
        "| gains | "
        + " | ".join(names)
        + " | diverged | saturated | "
        + " | ".join(f"mean {k}" for k in ("rms_position_error", "isv", "chattering"))
        + " |",
        "|---|" + "---|" * (len(names) + 5),
    ]

    def row(title, d):
        means = [d["mean"].get(k) for k in ("rms_position_error", "isv", "chattering")]
        return (
            f"| {title} | "
            + " | ".join(f"{v:.4g}" for v in d["values"])
            + f" | {d['diverged']}/{d['draws']} | {d['saturated']}/{d['draws']} | "
            + " | ".join("-" if v is None else f"{v:.4g}" for v in means)
            + " |"
        )

    lines.append(row("untuned (the scenario's)", run.untuned_validation))
    for n, d in zip(run.best_numbers, run.validation, strict=True):
        lines.append(row(f"tuned (trial {n})", d))
    used = set(o.pareto or ()) | {k for k, w in o.weights.items() if w > 0}
    flat = [k for k in run.objective.unscaled if k in used]
    if flat:
        lines += [
            "",
            f"Note: the scale of {', '.join(flat)} is 1.0 (unnormalised): every tuning draw "
            "diverged with the untuned gains, or the metric's mean was 0.",
        ]
    return "\n".join(lines) + "\n"


def _history_png(run: TuneRun, path: Path, names) -> Path:
    """Score per trial and the running best; trials without a score (failed: every draw
    diverged, invalid gains, interrupted) are marked at the top of each panel."""
    from matplotlib.ticker import MaxNLocator

    from ..output import style
    from ..output.plots import _legend_below, _plt, _save

    plt = _plt()
    every = run.study.get_trials(deepcopy=False)
    trials = [t for t in every if t.values is not None]
    failed = np.array([t.number for t in every if t.values is None and t.state.name != "RUNNING"])
    with style.context():
        fig, axes = plt.subplots(
            len(names),
            1,
            figsize=(style.SINGLE_COLUMN, 1.7 * len(names) + 0.7),
            squeeze=False,
            sharex=True,
        )
        for j, (ax, name) in enumerate(zip(axes[:, 0], names, strict=True)):
            x = np.array([t.number for t in trials])
            y = np.array([t.values[j] for t in trials])
            ax.plot(x, y, ls="", marker="o", ms=3, alpha=0.7, color="#1f77b4", label="trial")
            if y.size:
                best = np.minimum.accumulate(y)
                ax.step(x, best, where="post", color="#d62728", label="running best")
                pos = y[np.isfinite(y) & (y > 0)]
                if pos.size and pos.max() > 20 * pos.min():  # decades: log, plain tick labels
                    ax.set_yscale("log")
                    ax.yaxis.set_minor_formatter(style.eng_formatter())
                ax.yaxis.set_major_formatter(style.eng_formatter())
            if failed.size:
                ax.plot(
                    failed,
                    np.full(failed.size, 0.97),
                    ls="",
                    marker="x",
                    ms=5,
                    mew=1.3,
                    color="#c00000",
                    transform=ax.get_xaxis_transform(),
                    clip_on=False,
                    label=f"failed, no score ({failed.size})",
                )
            ax.set_ylabel(f"{name} (lower is better)")
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        axes[-1, 0].set_xlabel("trial")
        _legend_below(fig, ncol=3)
        return _save(fig, path)


def _pareto_png(run: TuneRun, path: Path, names) -> Path:
    from ..output import style
    from ..output.plots import _plt, _save

    plt = _plt()
    trials = [t for t in run.study.get_trials(deepcopy=False) if t.values is not None]
    front = {t.number for t in run.study.best_trials}
    fig, ax = plt.subplots(figsize=(style.SINGLE_COLUMN, 3.0))
    v = np.array([t.values for t in trials])
    on = np.array([t.number in front for t in trials])
    c = v[:, 2] if v.shape[1] > 2 else None
    ax.scatter(
        v[~on, 0], v[~on, 1], s=10, alpha=0.4, c=None if c is None else c[~on], label="trial"
    )
    ax.scatter(v[on, 0], v[on, 1], s=30, color="C3", label="Pareto front")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    ax.legend()
    ax.set_title(f"tune {run.label}: Pareto front")
    return _save(fig, path)


def _importance_png(run: TuneRun, path: Path) -> Path:
    import optuna

    from ..output import style
    from ..output.plots import _plt, _save

    plt = _plt()
    fig, ax = plt.subplots(figsize=(style.SINGLE_COLUMN, 2.6))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # PED-ANOVA's note on "low targets"
            imp = optuna.importance.get_param_importances(
                run.study,
                evaluator=optuna.importance.PedAnovaImportanceEvaluator(),
                target=(lambda t: t.values[0]) if len(run.study.directions) > 1 else None,
            )
    except (ValueError, RuntimeError, ZeroDivisionError) as exc:
        imp = {}
        ax.text(0.5, 0.5, f"no importance: {exc}"[:80], ha="center", wrap=True)
    names = list(imp)[::-1]
    ax.barh(names, [imp[k] for k in names])
    ax.set_xlabel("importance (PED-ANOVA)")
    ax.set_title(f"tune {run.label}: parameter importance")
    return _save(fig, path)


def write_outputs(run: TuneRun, scenario: Scenario, folder: Path, figures: bool = True) -> dict:
    """trials.csv (.parquet), validation.md, figures and the run's summary (returned)."""
    from ..output import tables
    from ..output.io import atomic_write_text, makedirs

    spec = scenario.tune or _default_spec()
    names = spec.objective.names
    makedirs(folder)
    files = [
        atomic_write_text(folder / "trials.csv", trials_csv(run, names)),
        atomic_write_text(folder / "validation.md", validation_markdown(run, spec, names)),
    ]
    pq = tables.csv_to_parquet(
        folder / "trials.csv",
        folder / "trials.parquet",
        units=trials_units(run, names),
        integers=TRIALS_INTEGERS,
    )
    if pq:
        files.append(pq)
    if figures:
        files.append(_history_png(run, folder / "history.png", names))
        files.append(_importance_png(run, folder / "importance.png"))
        if len(names) > 1:
            files.append(_pareto_png(run, folder / "pareto.png", names))
    run.files = files
    states: dict[str, int] = {}
    for t in finished_trials(run.study):
        states[t.state.name] = states.get(t.state.name, 0) + 1
    return {
        "controller": run.label,
        "objectives": list(names),
        "best_trials": run.best_numbers,
        "best_gains": [law.model_dump(mode="json") for law in run.best],
        # (True: rounded to GAIN_DIGITS significant digits, and validated so)
        "best_gains_rounded": run.rounded,
        "best_values": [list(run.study.trials[n].values) for n in run.best_numbers],
        "validation": {"untuned": run.untuned_validation, "tuned": run.validation},
        "trial_states": states,
        "trials_run": run.trials_run,
        "seconds": run.seconds,
        "optimize_seconds": run.optimize_seconds,
        "kernel_seconds": run.kernel_seconds,
        "scales": run.objective.scales,
    }


def _gain_fields(space: dict[str, Tunable]) -> list[str]:
    """The law's fields that ``space`` tunes (an odd-ratio pair: p and q)."""
    out = []
    for name, t in space.items():
        out += ["p", "q"] if t.scale == "odd-ratio" else [name]
    return out


def tuned_scenario(tuned: Scenario, doc: dict, spaces: dict[str, dict[str, Tunable]]) -> Scenario:
    """``tuned`` (the scenario with the best gains) with its description and ``[assumptions]``
    saying so: the assumptions about a tuned gain (``controllers.LABEL.FIELD``) replaced by one
    naming the study and trial (they described the scenario's own values)."""
    assumptions = dict(tuned.assumptions)
    for lab, space in spaces.items():
        d = doc["controllers"][lab]
        fields = _gain_fields(space)
        for f in fields:
            assumptions.pop(f"controllers.{lab}.{f}", None)
        old = assumptions.pop(f"controllers.{lab}", None)
        assumptions[f"controllers.{lab}"] = (
            f"{', '.join(fields)} tuned by smctrack tune (study tune-{lab}, trial "
            f"{d['best_trials'][0]}), replacing the values of scenario {doc['scenario']!r}."
            + (f" {old}" if old else "")
        )
    labels = ", ".join(spaces)
    description = f"{tuned.description} (gains of {labels} tuned by smctrack tune)".strip()
    return type(tuned).model_validate(
        {**tuned.model_dump(mode="python"), "assumptions": assumptions, "description": description}
    )


def best_toml(tuned: Scenario, doc: dict, spec: TuneSpec, where: str) -> str:
    """best.toml: a header naming the study, each controller's trial and scores (and what the
    score is), then the tuned scenario (:func:`~smctrack.studies.scenario.dump_scenario`)."""
    from .scenario import dump_scenario

    names = ", ".join(spec.objective.names)

    def fmt(values) -> str:
        return ", ".join(f"{x:.4g}" for x in values)

    lines = [
        f"# The scenario {doc['scenario']!r} with the gains tuned by smctrack tune: "
        f"{doc['trials']} trials per controller, sampler {doc['sampler']} (seed {doc['seed']}), "
        f"each trial on the same {doc['draws']} draws of [sweep.vary]; studies in {where}.",
    ]
    rounded = True
    for lab, d in doc["controllers"].items():
        v = d["validation"]
        rounded &= bool(d.get("best_gains_rounded", [False])[0])
        lines.append(
            f"# {lab}: study tune-{lab}, trial {d['best_trials'][0]}: {names} "
            f"{fmt(d['best_values'][0])} on the tuning draws; held-out {names} "
            f"{fmt(v['tuned'][0]['values'])} (untuned {fmt(v['untuned']['values'])}) on "
            f"{v['untuned']['draws']} fresh draws (seed {spec.held_out_seed})."
        )
    lines.append(f"# {names}: {score_words(spec.objective, doc['draws'])}.")
    if rounded:
        lines.append(
            f"# Gains rounded to {GAIN_DIGITS} significant digits; the held-out scores are "
            "those of these rounded gains (the trial's own score is of its unrounded gains, "
            "as in trials.csv and the study)."
        )
    else:
        lines.append(
            "# Gains in full precision (rounding them broke a constraint of a law); the "
            "held-out scores are those of these gains."
        )
    wrapped = [textwrap.fill(ln, 99, subsequent_indent="#   ") for ln in lines]
    return "\n".join(wrapped) + "\n\n" + dump_scenario(tuned)


def tune_html(doc: dict, scenario: Scenario, folders: dict[str, Path]) -> str:
    """report.html of ``tune``: per controller the held-out table, the tuned gains beside the
    scenario's, and the figures (embedded), in the style of the other reports."""
    from ..output.report import _e, _figure, _html_table, _page

    spec = scenario.tune or _default_spec()
    o = spec.objective
    what = o.risk + ("" if o.risk == "mean" else f" at level {o.level:g}")
    terms = " + ".join(f"{w:g} {k}/s_{k}" for k, w in o.weights.items() if w > 0)
    body = [
        f"<h1>Gain tuning: {_e(doc['scenario'])}</h1>",
        f"<p>{doc['trials']} trials per controller ({_e(doc['sampler'])} sampler, seed "
        f"{doc['seed']}), each on the same {doc['draws']} draws of [sweep.vary]; held-out: "
        f"{spec.validation_draws} draws with seed {spec.held_out_seed}.</p>",
        "<p class=note>Objective: "
        + (
            f"risk ({_e(what)}) of J = {_e(terms)}"
            if o.pareto is None
            else f"Pareto front of {_e(', '.join(o.pareto))}, each by its risk ({_e(what)})"
        )
        + f"; a diverged draw costs {o.diverged_penalty:g}, saturation "
        f"{o.saturated_penalty:g} x the fraction of samples at the limit; lower is better "
        "(docs/tuning.md).</p>",
    ]
    if "compare" in doc:
        body.append(
            '<p>Comparison on the tuned gains: <a href="compare/report.html">'
            "compare/report.html</a>.</p>"
        )
    for lab, d in doc["controllers"].items():
        v = d["validation"]
        head = [
            "gains",
            *d["objectives"],
            "diverged",
            "saturated",
            "mean rms_position_error",
            "mean isv",
            "mean chattering",
        ]

        def row(title, x):
            means = [x["mean"].get(k) for k in ("rms_position_error", "isv", "chattering")]
            return [
                title,
                *(f"{y:.4g}" for y in x["values"]),
                f"{x['diverged']}/{x['draws']}",
                f"{x['saturated']}/{x['draws']}",
                *("-" if y is None else f"{y:.4g}" for y in means),
            ]

        rows = [row("untuned (the scenario's)", v["untuned"])]
        rows += [
            row(f"tuned (trial {n})", x) for n, x in zip(d["best_trials"], v["tuned"], strict=True)
        ]
        old = scenario.controllers[lab].model_dump(mode="json")
        new = d["best_gains"][0]
        gains = [[k, str(old[k]), str(new[k])] for k in new if k != "kind" and old[k] != new[k]]
        states = ", ".join(f"{n} {k.lower()}" for k, n in d["trial_states"].items())
        in_kernel = 100 * d["kernel_seconds"] / max(d["optimize_seconds"], 1e-9)
        body += [
            f"<h2>{_e(lab)} ({_e(old['kind'])})</h2>",
            f"<p>Trials: {_e(states)}; {d['optimize_seconds']:.1f} s for the trials run now "
            f"({d['trials_run']}), {in_kernel:.0f} % of it in the batch kernel.</p>",
            "<h3>Held-out validation</h3>",
            _html_table(head, rows),
            "<h3>Gains</h3>",
            _html_table(["gain", "scenario", "tuned"], gains),
        ]
        for name, cap in (
            ("history.png", "score per trial, running best; failed trials (no score) marked x"),
            ("pareto.png", "Pareto front"),
            ("importance.png", "parameter importance"),
        ):
            body.append(_figure(folders[lab] / name, f"{lab}: {cap}"))
    return _page(f"smctrack tune: {doc['scenario']}", body)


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


def stream_seed(seed: int, trials_so_far: int) -> int:
    """The sampler's seed for a study that holds ``trials_so_far`` trials: ``seed`` for a new
    study, else one derived from both, so that a resumed study continues with new draws (the
    sampler restarted from ``seed`` drew the earlier trials' gains again) and the same seed
    with the same interruptions gives the same trials."""
    if trials_so_far == 0:
        return seed
    return int(np.random.SeedSequence([seed, trials_so_far]).generate_state(1)[0])


#: the allowed ranges of run_tune's counts (the CLI's click ranges): (low, high or None)
COUNT_RANGES: dict[str, tuple[int, int | None]] = {
    "trials": (1, 1_000_000),
    "draws": (1, 100_000),
    "seed": (0, None),
    "workers": (1, 256),
}


def check_counts(**values: int | None) -> None:
    """ValueError ``NAME: must be an integer >= LOW ...`` for a count out of its range
    (``None``: the [tune] table's default)."""
    for name, v in values.items():
        lo, hi = COUNT_RANGES[name]
        if v is None and name in ("draws", "seed"):
            continue
        if isinstance(v, int) and not isinstance(v, bool) and lo <= v and (hi is None or v <= hi):
            continue
        allowed = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
        raise ValueError(f"{name}: must be an integer {allowed}, got {v!r}")


#: seconds between two looks at the trials other processes run on a shared --storage
SHARED_POLL_S = 1.0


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


def run_tune(
    scenario: Scenario,
    out,
    controllers: list[str],
    trials: int,
    draws: int | None = None,
    seed: int | None = None,
    sampler: str = "tpe",
    storage: str | None = None,
    resume: bool = False,
    workers: int = 1,
    overwrite: bool = False,
    figures: bool = True,
    compare: bool = False,
    progress: Callable[[str, int, int], None] | None = None,
    on_start: Callable[[], None] | None = None,
    on_trial: Callable[[str, TrialNote], None] | None = None,
) -> dict:
    """Tune each of ``controllers`` with the same budget into ``out`` (one controller: its files
    at the top; several: one subfolder each), write ``best.toml`` and ``tune.json``, and with
    ``compare`` run ``compare`` on the tuned gains into ``out/compare``.  Returns tune.json's
    document.  ``on_start()`` is called once the inputs are checked, before any work;
    ``progress(label, done, trials)`` and ``on_trial(label, note)`` as in :func:`optimize`."""
    from ..output.io import atomic_write_json, atomic_write_text, makedirs
    from ..output.outdir import job_fingerprint, output_folder

    _optuna()
    out = Path(out)
    check_counts(trials=trials, draws=draws, seed=seed, workers=workers)
    if sampler not in SAMPLERS:
        raise ValueError(f"--sampler: must be one of {', '.join(SAMPLERS)}, got {sampler!r}")
    spec = scenario.tune or _default_spec()
    if scenario.sweep is None:
        raise ValueError(
            f"{scenario.name}: sweep: tune draws from [sweep.vary]; the scenario has none"
        )
    if scenario.plant.kind != "reduced":  # (it ran the reduced plant without saying so)
        raise ValueError(
            f"{scenario.name}: plant.kind: tune evaluates trials with the reduced plant's batch "
            f'kernel; the {scenario.plant.kind} plant has none (set [plant] kind = "reduced" to '
            "tune on the reduced model, then check best.toml on the engine with compare)"
        )
    draws = spec.draws if draws is None else draws
    seed = spec.seed if seed is None else seed
    if seed == spec.validation_seed:
        raise ValueError(f"--seed: {seed} is the held-out validation seed (tune.validation_seed)")
    from .sweep import SweepPlan

    plan = SweepPlan.from_scenario(scenario)
    for lab in controllers:  # bad input first
        search_space(scenario, lab)
        check_vary(plan, lab)
    optuna = _optuna()
    _sampler(optuna, sampler, seed, spec.objective.pareto is not None)
    tuned_spec = spec.model_copy(update={"draws": draws, "seed": seed})
    scenario = scenario.with_changes(tune=tuned_spec.model_dump(mode="python"))
    own = storage is None
    rdb = None
    if own:
        check_study_folder(out, resume, overwrite)
    if own and resume:
        for lab in controllers:
            check_sqlite_study(
                out / "study.db",
                f"tune-{lab}",
                study_identity(scenario, lab, draws, seed, sampler),
                len(spec.objective.names),
                param_names(search_space(scenario, lab)),
            )
    elif not own:  # another database: opened and checked before anything is written
        assert storage is not None
        check_storage_target(storage, out)
        try:
            rdb = _rdb(optuna, storage, own=False)
            summaries = {x.study_name: x.user_attrs for x in optuna.get_all_study_summaries(rdb)}
        except Exception as exc:  # SQLAlchemy's errors are not ValueErrors
            raise ValueError(f"--storage: cannot open {storage!r}: {_first_line(exc)}") from None
        for lab in controllers:
            stored = summaries.get(f"tune-{lab}", {}).get("smctrack")
            msg = stored and _mismatch(
                f"--storage: study 'tune-{lab}'",
                stored,
                study_identity(scenario, lab, draws, seed, sampler),
            )
            if msg:
                raise ValueError(msg)
    job = job_fingerprint(
        "tune",
        scenario,
        unread=RESUME_IGNORES,
        controllers=controllers,
        sampler=sampler,
        storage=storage,
        figures=figures,
        compare=compare,
    )
    if on_start is not None:  # the inputs are checked: the work starts
        on_start()
    doc: dict[str, Any] = {
        "scenario": scenario.name,
        "draws": draws,
        "seed": seed,
        "sampler": sampler,
        "trials": trials,
        "workers": workers,
        "precision": spec.kernel_precision,
        "controllers": {},
    }
    with output_folder(out, "tune", job, overwrite=overwrite, resume=resume) as folder:
        url = _storage_url(out, storage)
        if own:
            for name in DB_FILES:  # the database and SQLite's side files are this job's
                folder.intend(folder.path(name))
            # and stay so whenever SQLite (re)creates or leaves them: accepted for this job's
            # reruns and resumes even where they appear after the manifest was written
            folder.accepted = sorted({*folder.accepted, *DB_FILES[1:]})
            check_db_files(out)  # (again, under the lock: nothing swapped in since)
            if not resume:
                for name in DB_FILES:
                    (out / name).unlink(missing_ok=True)
            for name in DB_FILES:  # SQLite writes them in place: never through a link
                folder.in_place(name)
        if rdb is None:
            with _storage_errors(out / "study.db" if own else storage):
                rdb = _rdb(optuna, url, own)
        tuned = scenario
        for lab in controllers:
            cb = None if progress is None else (lambda d, n, lab=lab: progress(lab, d, n))
            tcb = None if on_trial is None else (lambda t, lab=lab: on_trial(lab, t))
            with _storage_errors(out / "study.db" if own else storage):
                run = optimize(
                    scenario,
                    lab,
                    trials,
                    rdb,
                    f"tune-{lab}",
                    draws,
                    seed,
                    sampler,
                    workers,
                    own_storage=own,
                    progress=cb,
                    on_trial=tcb,
                )
            sub = out if len(controllers) == 1 else out / lab
            doc["controllers"][lab] = write_outputs(run, scenario, sub, figures)
            robustness.after_tune(doc["controllers"][lab], run, scenario, sub)  # fragile flags
            tuned = tuned.with_changes(controllers={lab: run.best[0].model_dump(mode="python")})
        spaces = {lab: search_space(scenario, lab) for lab in controllers}
        tuned = tuned_scenario(tuned, doc, spaces)
        tuned = rewrite_tuned(tuned, {k: _gain_fields(v) for k, v in spaces.items()})
        where = "study.db" if own else "the --storage database"
        atomic_write_text(out / "best.toml", best_toml(tuned, doc, spec, where))
        if len(controllers) > 1:  # every controller's held-out table in one place
            atomic_write_text(
                out / "validation.md",
                "\n".join((out / lab / "validation.md").read_text() for lab in controllers),
            )
        if compare:
            from .compare import _compare_into

            makedirs(out / "compare")
            res = _compare_into(tuned, out / "compare", None, figures, True)
            doc["compare"] = res["ranking"]
        atomic_write_json(out / "tune.json", doc)
        folders = {lab: out if len(controllers) == 1 else out / lab for lab in controllers}
        atomic_write_text(out / "report.html", tune_html(doc, scenario, folders))
        rdb.engine.dispose()  # the last connection closed: SQLite folds its -wal file back in
        if own:
            _close_wal(out / "study.db")
            folder.record(out / n for n in DB_FILES if (out / n).exists())
    return doc

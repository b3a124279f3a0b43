"""Robust gain tuning (``smctrack tune``): Optuna over a law's gains, scored on Monte-Carlo draws.

Each trial evaluates one gain set on the same K draws of the scenario's ``[sweep.vary]`` table
(run i of a sweep with the tuning seed: common random numbers) in one call of the compiled batch
kernel; only the gain matrix changes between trials.  On the MuJoCo plant (``[plant] kind =
"mujoco"``) the draws run one engine run after the other (:class:`EngineDrawSet`), the CLI
prints the estimated wall time first (:func:`estimate_line`), and the held-out draws are
scored on the reduced plant too.  Per draw d the cost is::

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

This module runs a tune (:func:`run_tune`, :func:`optimize`, the draws of :class:`DrawSet`); the
objective is :mod:`.tune_objective`, the sampler and the trials' gains :mod:`.tune_sampling`, the
study's identity, database checks and RDB storage :mod:`.tune_storage`, the own study's
write-through :mod:`.tune_writethrough`, the deferred signals :mod:`.tune_signals`, and the
result files :mod:`smctrack.output.tune_files` (their names are importable from here too).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import textwrap
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import KW_ONLY, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..control.kinematic import KinematicGains
from ..control.smc import LawParams, Tunable
from ..output.tune_files import _fail_reason, finished_trials, tune_html, write_tune_files
from . import robustness  # the robustness checks of validation and the robust objective
from .assumptions import rewrite_tuned  # [assumptions] that name a tuned field of several laws
from .tune_draws import (  # noqa: F401  (re-exported: the trials' draws)
    DrawSet,
    EngineDrawSet,
    build_draws,
    check_vary,
    check_vary_kinematic,
)
from .tune_kinematic import LOOP_LABEL
from .tune_objective import (  # noqa: F401  (re-exported: the objective)
    NoScoredTrial,
    Objective,
    Score,
    TrialFailed,
    _score_doc,
    metric_columns,
    risk,
    scale_attrs,
    score_attrs,
    score_words,
)
from .tune_sampling import (  # noqa: F401  (re-exported: the sampler and the trials' gains)
    CMAES_MISSING,
    GAIN_DIGITS,
    OPTUNA_MISSING,
    _optuna,
    _sampler,
    kin_param_names,
    law_with,
    param_names,
    params_to_kin,
    params_to_law,
    rounded_gains,
    stream_seed,
    suggest,
    suggest_kinematic,
)
from .tune_signals import _deferred_signals
from .tune_storage import (  # noqa: F401  (re-exported: the study's storage)
    DB_FILES,
    RESUME_IGNORES,
    StudyConflict,
    _close_wal,
    _first_line,
    _mismatch,
    _rdb,
    _storage_errors,
    _storage_url,
    check_db_files,
    check_sqlite_study,
    check_storage_target,
    check_study_folder,
    study_identity,
)
from .tune_writethrough import (  # noqa: F401  (re-exported: the own study's writes)
    WRITE_THROUGH_OPTUNA,
    WriteThrough,
    _attributed,
    _counted,
    _renumber_duplicates,
    write_through_supported,
)
from .tunespec import (  # noqa: F401  (re-exported: the schema side of tune)
    OBJECTIVE_METRICS,
    RISKS,
    SAMPLERS,
    GainRange,
    TuneObjective,
    TuneSpec,
    _default_spec,
    _space_of,
    kinematic_space,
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
    "TuneOptions",
    "tune_problems",
    "tunable_labels",
    "OPTUNA_MISSING",
    "RESUME_IGNORES",
]

#: --all with --controller (or ``all=True`` with ``controller``), refused by the CLI and the API
ALL_AND_CONTROLLER = "--all: give either --all or --controller, not both"


# --------------------------------------------------------------------------------------------
# the study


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
    #: per best trial, the kinematic loop tuned with it (``[tune] kinematic = "joint"``); None
    #: when the study keeps the scenario's
    kinematic: list[KinematicGains] | None = None
    #: a tune on the MuJoCo plant: the held-out validation on the reduced plant too,
    #: ``{"untuned": score, "tuned": [score per best trial], "scales": ...}``, scored with the
    #: scales of the reduced plant's own untuned run on those draws (None on the reduced plant)
    validation_reduced: dict | None = None
    #: the objective of :attr:`validation_reduced` (its scales)
    reduced_objective: Objective | None = None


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


def optimize(
    scenario: Scenario,
    label: str,
    *,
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
    loop: Sequence[str] = (),
    on_estimate: Callable[[str], None] | None = None,
) -> TuneRun:
    """Run (or continue) the study of ``label`` until it holds ``trials`` counted trials;
    ``progress(done, trials)`` at the start and as trials finish, ``on_trial(note)`` after each
    finished trial of this process (:class:`TrialNote`: its score or why it failed, the best
    so far); on the MuJoCo plant ``on_estimate(line)`` once before the trials, with the
    estimated wall time (:func:`estimate_line`).  With ``loop`` (the laws' labels; ``label`` is
    then :data:`~.tune_kinematic.LOOP_LABEL`) the study tunes the shared kinematic loop alone,
    each trial scored by the mean of those laws' scores at their scenario gains
    (:mod:`.tune_kinematic`)."""
    from .tune_kinematic import LoopDraws

    optuna = _optuna()
    spec = scenario.tune or _default_spec()
    space = kinematic_space(spec) if loop else search_space(scenario, label)
    ident = study_identity(scenario, label, draws, seed, sampler)
    t_start = time.perf_counter()
    cores = os.cpu_count() or 1
    threads = max(1, cores // max(1, workers))
    t_base = time.perf_counter()  # (the baseline's wall time: the MuJoCo plant's estimate)
    if loop:
        lds = LoopDraws.build(scenario, loop, draws, seed, threads)
        objective = lds.objective
    else:
        drawset = robustness.tuning_draws(scenario, label, draws, seed)  # [tune] robust: more
        drawset.threads = threads
        objective = Objective.from_baseline(spec.objective, drawset.run(drawset.base))
    t_base = time.perf_counter() - t_base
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
    # [tune] kinematic = "joint": each trial draws the kinematic loop with the law's gains
    kspace = kinematic_space(spec) if spec.kinematic_mode == "joint" and not loop else {}
    kin_base = scenario.kinematic if loop else scenario.kinematic_of(label)

    def pick(trial):
        ran[0] += 1
        if loop:
            return suggest_kinematic(trial, space, kin_base)
        law = suggest(trial, space, drawset.base, spec.max_q)
        return (law, suggest_kinematic(trial, kspace, kin_base)) if kspace else law

    def measure(trial, gains):
        t0 = time.perf_counter()
        if loop:
            sc = lds.score(gains)
            kernel[0] += time.perf_counter() - t0
        else:
            law, kin = gains if kspace else (gains, None)
            rows = drawset.run(law) if kin is None else drawset.run(law, kin)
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
    if on_estimate is not None and scenario.plant.kind != "reduced":
        first, n_loop = (lds.sets[0], len(loop)) if loop else (drawset, 0)
        on_estimate(estimate_line(scenario, label, first, t_base, remaining, multi, n_loop))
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
    if loop:  # the shared kinematic loop: no law's gains
        written: list[tuple[LawParams, bool]] = []
        kins: list[KinematicGains] | None = [
            params_to_kin(kin_base, space, t.params) for t in bests
        ]
        lds.threads = cores
        m, hs = spec.validation_draws, spec.held_out_seed
        untuned = lds.held_out(None, m, hs)
        assert kins is not None
        validation = [_score_doc(lds.held_out(k, m, hs)) for k in kins]
    else:
        written = [
            rounded_gains(params_to_law(drawset.base, space, t.params), space) for t in bests
        ]
        kins = [params_to_kin(kin_base, kspace, t.params) for t in bests] if kspace else None
        # held-out validation: M fresh draws, tuned beside untuned, scored with the tuning scales
        held = build_draws(scenario, label, spec.validation_draws, spec.held_out_seed)
        held.threads = cores
        untuned = objective.score(held.run(held.base))
        validation = [
            _score_doc(objective.score(held.run(law, kins[i]) if kins else held.run(law)))
            for i, (law, _) in enumerate(written)
        ]
    laws = [law for law, _ in written]
    on_reduced: dict | None = None
    reduced_objective: Objective | None = None
    if scenario.plant.kind != "reduced":  # and on the reduced plant: the same fresh draws
        pairs: list[tuple] = [(None, k) for k in kins or []] if loop else []
        if not loop:
            pairs = [(law, kins[i] if kins else None) for i, law in enumerate(laws)]
        on_reduced, reduced_objective = reduced_validation(
            scenario, list(loop) or [label], pairs, bool(loop), cores
        )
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
        kinematic=kins,
        validation_reduced=on_reduced,
        reduced_objective=reduced_objective,
    )


def reduced_validation(
    scenario: Scenario, labels: list[str], gains: list[tuple], loop: bool, threads: int
) -> tuple[dict, Objective]:
    """The held-out validation of a MuJoCo tune on the reduced plant: the same fresh draws
    (``[tune] validation_draws``, ``held_out_seed``) run by the reduced plant's batch kernel,
    each of ``gains`` ((law or None: the scenario's, kinematic loop or None: the scenario's)
    per best trial) scored with the scales of the reduced plant's own untuned run on those
    draws (the untuned gains are its own baseline: the MuJoCo draws' scales would make every
    score tiny).  With ``loop`` (the shared kinematic loop's study) the mean over the laws
    ``labels``, each scaled by its own, as in the study.  Returns tune.json's
    ``validation_reduced`` (``untuned``, ``tuned``, ``scales``) and its objective."""
    from .tune_kinematic import LoopDraws, mean_score

    spec = scenario.tune or _default_spec()
    reduced = scenario.with_changes(f"{scenario.name} (reduced plant)", plant={"kind": "reduced"})
    objectives, untuned, tuned = [], [], []
    for lab in labels:
        ds = DrawSet.build(reduced, lab, spec.validation_draws, spec.held_out_seed)
        ds.threads = threads
        base = ds.run(ds.base)
        ob = Objective.from_baseline(spec.objective, base)
        objectives.append(ob)
        untuned.append(ob.score(base))
        tuned.append([ob.score(ds.run(ds.base if law is None else law, kin)) for law, kin in gains])
    objective = LoopDraws(reduced, labels, [], objectives).objective if loop else objectives[0]
    doc = {
        "untuned": _score_doc(mean_score(untuned)),
        "tuned": [_score_doc(mean_score(list(t))) for t in zip(*tuned, strict=True)],
        "scales": objective.scales,
    }
    return doc, objective


def estimate_line(
    scenario: Scenario,
    label: str,
    drawset,
    seconds: float,
    trials: int,
    multi: bool,
    loop_laws: int = 0,
) -> str:
    """One line with the estimated wall time of a tune on the MuJoCo plant: ``trials`` trials
    on the draws of ``drawset`` (its baseline took ``seconds``; a run's time is the median of
    its draws'), the held-out validation (untuned and tuned; up to 10 Pareto points with
    several objectives) and the robustness checks' engine runs, one engine run at a time.
    ``loop_laws``: the shared kinematic loop's study, whose trial runs that many laws on those
    draws each, without robustness checks."""
    spec = scenario.tune or _default_spec()
    parts = getattr(drawset, "parts", [drawset])
    timed = [t for p in parts for t in getattr(p, "run_seconds", [])]
    per_run = (
        float(sorted(timed)[(len(timed) - 1) // 2]) if timed else seconds / max(1, drawset.draws)
    )
    m = spec.validation_draws
    laws = max(1, loop_laws)
    held = m * (1 + (10 if multi else 1)) * laws
    perts, _ = robustness.perturbations(scenario, engine=False)
    n_checks = 0 if loop_laws else 2 * min(m, robustness.ENGINE_DRAWS) * (1 + len(perts))
    runs = trials * drawset.draws * laws + held + n_checks
    total = per_run * runs
    when = f"{total / 60:.0f} min" if total >= 120 else f"{total:.0f} s"
    load = ""
    with contextlib.suppress(OSError):
        load = f"; host load {os.getloadavg()[0]:.1f} on {os.cpu_count() or 1} cores"
    return (
        f"{label}: estimated wall time about {when} on the MuJoCo plant: {trials} trials x "
        f"{drawset.draws} draws"
        + (
            f" x {laws} laws, {held} held-out runs"
            if loop_laws
            else f", {held} held-out and at most {n_checks} robustness runs"
        )
        + f", {per_run:.2g} s a run (the untuned gains' median), one engine run at a time{load}"
    )


# --------------------------------------------------------------------------------------------
# outputs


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


def write_outputs(run: TuneRun, scenario: Scenario, folder: Path, figures: bool = True) -> dict:
    """trials.csv (.parquet), validation.md, figures
    (:func:`smctrack.output.tune_files.write_tune_files`) and the run's summary (returned)."""
    spec = scenario.tune or _default_spec()
    names = spec.objective.names
    run.files = write_tune_files(
        run,
        spec,
        folder,
        metrics=OBJECTIVE_METRICS,
        units=trials_units(run, names),
        figures=figures,
    )
    if run.validation_reduced is not None:  # a MuJoCo tune: held out on both plants
        from ..output.io import atomic_write_text
        from ..output.tune_files import validation_markdown

        assert run.reduced_objective is not None
        other = dataclasses.replace(
            run,
            objective=run.reduced_objective,
            validation=run.validation_reduced["tuned"],
            untuned_validation=run.validation_reduced["untuned"],
        )
        atomic_write_text(
            folder / "validation.md",
            validation_markdown(run, spec, names, scenario.plant.kind)
            + "\n"
            + validation_markdown(
                other, spec, names, "reduced", "scaled by its own untuned run on these draws"
            )
            + "\nThe reduced plant's scores are scaled by the means of its own untuned run on "
            "the same held-out draws (tune.json: validation_reduced.scales), not by the "
            "tuning scales of the MuJoCo plant's draws: its untuned row is its own baseline. "
            "The engine's fields of [sweep.vary] (friction, payload, caster, slope) do "
            "nothing there.\n",
        )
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
        # the kinematic loop tuned with the gains ([tune] kinematic = "joint" or "shared")
        **(
            {"best_kinematic": [k.model_dump(mode="json") for k in run.kinematic]}
            if run.kinematic
            else {}
        ),
        "best_values": [list(run.study.trials[n].values) for n in run.best_numbers],
        "validation": {"untuned": run.untuned_validation, "tuned": run.validation},
        # (the scenario's plant; a MuJoCo tune: "validation_reduced", the reduced plant's too)
        "plant": scenario.plant.kind,
        **(
            {} if run.validation_reduced is None else {"validation_reduced": run.validation_reduced}
        ),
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
    mode = doc.get("kinematic", "fixed")
    kin = ", ".join(KinematicGains.TUNABLE)  # (the tuned fields)

    def values(entry: dict) -> str:  # the written values of a tuned loop
        k = entry["best_kinematic"][0]
        return ", ".join(f"{f} = {k[f]:g}" for f in KinematicGains.TUNABLE)

    if mode == "shared":  # one loop for every law: [kinematic]
        loop = doc["kinematic_loop"]
        for f in KinematicGains.TUNABLE:
            assumptions.pop(f"kinematic.{f}", None)
        old = assumptions.pop("kinematic", None)
        assumptions["kinematic"] = (
            f"{values(loop)}: {kin} tuned once by smctrack tune for {', '.join(spaces)} (study "
            f"tune-{LOOP_LABEL}, trial {loop['best_trials'][0]}: the mean of their scores at "
            f"their own gains), replacing the values of scenario {doc['scenario']!r}; each "
            "law's gains were then tuned with this loop." + (f" {old}" if old else "")
        )
    elif mode == "joint":  # a loop per law: [kinematics.LABEL]
        for lab in spaces:
            d = doc["controllers"][lab]
            assumptions[f"kinematics.{lab}"] = (
                f"{values(d)}: {lab}'s kinematic loop ({kin}), tuned with its gains by "
                f"smctrack tune (study tune-{lab}, trial {d['best_trials'][0]})."
            )
        for f in KinematicGains.TUNABLE:  # (about [kinematic]: not the tuned laws' loops)
            if (text := assumptions.get(f"kinematic.{f}")) is not None:
                assumptions[f"kinematic.{f}"] = (
                    f"{text.rstrip()} (Not for {', '.join(spaces)}: smctrack tune set their "
                    f"{f}; see kinematics.LABEL.)"
                )
        old = assumptions.pop("kinematic", None)
        assumptions["kinematic"] = (
            f"The values of scenario {doc['scenario']!r} (not tuned), run by the controllers "
            f"without a [kinematics.LABEL] table (the tuned ones, {', '.join(spaces)}, have "
            "one)." + (f" {old}" if old else "")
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
    if doc.get("kinematic") == "joint":
        lines.append(
            "# The kinematic loop (k1, k2, adaptation_gain) tuned with each law's gains, same "
            "budget: [kinematics.LABEL]."
        )
    elif doc.get("kinematic") == "shared":
        loop = doc["kinematic_loop"]
        lines.append(
            f"# The kinematic loop (k1, k2, adaptation_gain) tuned once for every law (study "
            f"tune-{LOOP_LABEL}, trial {loop['best_trials'][0]}, {fmt(loop['best_values'][0])}: "
            "the mean of the laws' scores at their own gains), then each law with it: "
            "[kinematic]."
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


@dataclass(frozen=True)
class TuneOptions:
    """The options of one tune: what ``smctrack tune`` (its click options), :func:`smctrack.tune`
    and :func:`run_tune` share.  ``controllers``: the labels to tune (one label or several);
    ``trials``: each controller's budget; ``draws`` and ``seed`` None: the ``[tune]`` table's;
    ``storage`` None: ``OUT/study.db``; ``compare``: run ``compare`` on the tuned gains (``--all``).
    The ranges are checked by :func:`run_tune` (:data:`COUNT_RANGES`)."""

    controllers: Sequence[str]
    _: KW_ONLY
    trials: int
    draws: int | None = None
    seed: int | None = None
    sampler: str = "tpe"
    storage: str | None = None
    resume: bool = False
    workers: int = 1
    overwrite: bool = False
    figures: bool = True
    compare: bool = False

    def __post_init__(self) -> None:
        labels = self.controllers
        object.__setattr__(
            self, "controllers", (labels,) if isinstance(labels, str) else tuple(labels)
        )


def run_tune(
    scenario: Scenario,
    out,
    options: TuneOptions,
    *,
    progress: Callable[[str, int, int], None] | None = None,
    on_start: Callable[[], None] | None = None,
    on_trial: Callable[[str, TrialNote], None] | None = None,
    on_estimate: Callable[[str], None] | None = None,
) -> dict:
    """Tune each of ``options.controllers`` with the same budget into ``out`` (one controller:
    its files at the top; several: one subfolder each), write ``best.toml`` and ``tune.json``,
    and with ``options.compare`` run ``compare`` on the tuned gains into ``out/compare``.
    Returns tune.json's document.  ``on_start()`` is called once the inputs are checked, before
    any work; ``progress(label, done, trials)``, ``on_trial(label, note)`` and
    ``on_estimate(line)`` as in :func:`optimize`."""
    from ..output.io import atomic_write_json, atomic_write_text, makedirs
    from ..output.outdir import job_fingerprint, output_folder

    o = options
    controllers, trials, draws, seed = list(o.controllers), o.trials, o.draws, o.seed
    sampler, storage, resume, workers = o.sampler, o.storage, o.resume, o.workers
    overwrite, figures, compare = o.overwrite, o.figures, o.compare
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
    draws = spec.draws if draws is None else draws
    seed = spec.seed if seed is None else seed
    if seed == spec.validation_seed:
        raise ValueError(f"--seed: {seed} is the held-out validation seed (tune.validation_seed)")
    from .sweep import SweepPlan

    plan = SweepPlan.from_scenario(scenario)
    mode = spec.kinematic_mode
    kspace = kinematic_space(spec)
    for lab in controllers:  # bad input first
        search_space(scenario, lab)
        check_vary(plan, lab)
        if mode != "fixed":
            check_vary_kinematic(plan, lab)
    if mode == "shared" and scenario.kinematics:
        raise ValueError(
            f'{scenario.name}: kinematics: [tune] kinematic = "shared" tunes the one '
            "[kinematic] loop of every law; remove the [kinematics.LABEL] tables (or tune with "
            'kinematic = "joint")'
        )
    optuna = _optuna()
    _sampler(optuna, sampler, seed, spec.objective.pareto is not None)
    tuned_spec = spec.model_copy(update={"draws": draws, "seed": seed})
    scenario = scenario.with_changes(tune=tuned_spec.model_dump(mode="python"))
    own = storage is None
    rdb = None
    if own:
        check_study_folder(out, resume, overwrite)
    if own and resume:
        # (shared: the laws' studies were made with the tuned loop; optimize checks them)
        for lab in [LOOP_LABEL] if mode == "shared" else controllers:
            check_sqlite_study(
                out / "study.db",
                f"tune-{lab}",
                study_identity(scenario, lab, draws, seed, sampler),
                len(spec.objective.names),
                kin_param_names(kspace)
                if lab == LOOP_LABEL
                else param_names(search_space(scenario, lab))
                | (kin_param_names(kspace) if mode == "joint" else set()),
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
        **({} if mode == "fixed" else {"kinematic": mode}),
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
        law_scenario = scenario  # (shared: with the tuned loop)

        def study(lab, cb, tcb) -> dict:  # optimize's arguments shared by every study
            return dict(
                trials=trials,
                storage=rdb,
                study_name=f"tune-{lab}",
                draws=draws,
                seed=seed,
                sampler=sampler,
                workers=workers,
                own_storage=own,
                progress=cb,
                on_trial=tcb,
                on_estimate=on_estimate,
            )

        for lab in [LOOP_LABEL, *controllers] if mode == "shared" else controllers:
            cb = None if progress is None else (lambda d, n, lab=lab: progress(lab, d, n))
            tcb = None if on_trial is None else (lambda t, lab=lab: on_trial(lab, t))
            if lab == LOOP_LABEL:  # the shared loop first, every law at its scenario gains
                with _storage_errors(out / "study.db" if own else storage):
                    run = optimize(scenario, lab, **study(lab, cb, tcb), loop=controllers)
                doc["kinematic_loop"] = write_outputs(run, scenario, out / LOOP_LABEL, figures)
                assert run.kinematic is not None
                kin = run.kinematic[0].model_dump(mode="python")
                law_scenario = tuned = scenario.with_changes(kinematic=kin)
                continue
            with _storage_errors(out / "study.db" if own else storage):
                run = optimize(law_scenario, lab, **study(lab, cb, tcb))
            sub = out if len(controllers) == 1 else out / lab
            doc["controllers"][lab] = write_outputs(run, law_scenario, sub, figures)
            robustness.after_tune(doc["controllers"][lab], run, law_scenario, sub)  # fragile
            changes: dict[str, Any] = {"controllers": {lab: run.best[0].model_dump(mode="python")}}
            if run.kinematic:  # joint: the law's own loop
                changes["kinematics"] = {lab: run.kinematic[0].model_dump(mode="python")}
            tuned = tuned.with_changes(**changes)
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
        untuned = {lab: scenario.controllers[lab].model_dump(mode="json") for lab in controllers}
        spec_run = scenario.tune or _default_spec()  # (with this run's draws and seed)
        atomic_write_text(out / "report.html", tune_html(doc, spec_run, untuned, folders))
        rdb.engine.dispose()  # the last connection closed: SQLite folds its -wal file back in
        if own:
            _close_wal(out / "study.db")
            folder.record(out / n for n in DB_FILES if (out / n).exists())
    return doc

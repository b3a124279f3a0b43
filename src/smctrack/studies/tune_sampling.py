"""The sampler of ``smctrack tune`` and the gains of its trials: Optuna (imported on first use),
the seeded sampler, a trial's gain set drawn from the search space and read back from its
parameters, the rounding of the tuned gains."""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np

from ..control.kinematic import KinematicGains
from ..control.smc import LawParams, Tunable
from .tune_objective import TrialFailed
from .tunespec import odd_pairs

OPTUNA_MISSING = "smctrack tune needs Optuna: pip install 'smctrack[tune]'"
CMAES_MISSING = "--sampler: cmaes needs the cmaes package: pip install 'smctrack[tune]'"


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


def stream_seed(seed: int, trials_so_far: int) -> int:
    """The sampler's seed for a study that holds ``trials_so_far`` trials: ``seed`` for a new
    study, else one derived from both, so that a resumed study continues with new draws (the
    sampler restarted from ``seed`` drew the earlier trials' gains again) and the same seed
    with the same interruptions gives the same trials."""
    if trials_so_far == 0:
        return seed
    return int(np.random.SeedSequence([seed, trials_so_far]).generate_state(1)[0])


#: the prefix of the kinematic loop's Optuna parameters (``kinematic.k1``): super-twisting's own
#: gains are named k1 and k2 too
KIN_PREFIX = "kinematic."


def suggest_kinematic(trial, space: dict[str, Tunable], base: KinematicGains) -> KinematicGains:
    """The trial's kinematic loop: every gain of ``space`` (:func:`~.tunespec.kinematic_space`)
    drawn by ``trial`` as ``kinematic.NAME``, the rest from ``base``."""
    vals = {
        name: trial.suggest_float(KIN_PREFIX + name, t.low, t.high, log=t.scale == "log")
        for name, t in space.items()
    }
    return kin_with(base, vals)


def kin_with(base: KinematicGains, vals: dict[str, Any]) -> KinematicGains:
    """``base`` with the values ``vals``, validated (TrialFailed when they are rejected)."""
    try:
        return KinematicGains.model_validate({**base.model_dump(), **vals})
    except ValueError as exc:
        raise TrialFailed(f"invalid kinematic gains {vals}: {exc}") from None


def params_to_kin(base: KinematicGains, space: dict[str, Tunable], params: dict) -> KinematicGains:
    """The kinematic loop of a finished trial's ``params``, rounded to :data:`GAIN_DIGITS`
    significant digits (as best.toml writes it)."""
    return kin_with(
        base, {name: float(f"{params[KIN_PREFIX + name]:.{GAIN_DIGITS}g}") for name in space}
    )


def kin_param_names(space: dict[str, Tunable]) -> set[str]:
    """The names of the Optuna parameters of the kinematic loop (:func:`suggest_kinematic`)."""
    return {KIN_PREFIX + name for name in space}

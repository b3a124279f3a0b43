"""The shared kinematic loop of ``smctrack tune`` with ``[tune] kinematic = "shared"``: one
study (``tune-kinematic-loop``) over the kinematic loop's gains alone, each trial scored by
every tuned law at its scenario gains on the same K draws; the trial's score is the mean of the
laws' scores, each law's cost scaled by its own means with the scenario's gains and kinematic
loop (docs/tuning.md).  The laws are then tuned one by one with the tuned loop fixed."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ..control.kinematic import KinematicGains
from .tune_objective import Objective, Score

if TYPE_CHECKING:
    from .scenario import Scenario

__all__ = ["LOOP_LABEL", "LoopDraws", "mean_score"]

#: the shared loop's study (``tune-kinematic-loop``) and subfolder (a name no controller of the
#: built-in scenarios has: ``realistic`` has a controller labelled ``kinematic``)
LOOP_LABEL = "kinematic-loop"


def mean_score(scores: list[Score]) -> Score:
    """The laws' scores of one kinematic loop as one: every value, risk and mean averaged over
    the laws (a mean over the laws that finished a draw), the draw counts summed."""
    n = len(scores)
    values = tuple(float(np.mean(v)) for v in zip(*(s.values for s in scores), strict=True))
    risk = {k: float(np.mean([s.metric_risk[k] for s in scores])) for k in scores[0].metric_risk}
    mean: dict[str, float | None] = {}
    for k in scores[0].metric_mean:
        got = [v for s in scores if (v := s.metric_mean[k]) is not None]
        mean[k] = float(np.mean(got)) if got else None
    return Score(
        values,
        risk,
        mean,
        sum(s.diverged for s in scores),
        sum(s.saturated for s in scores),
        sum(s.draws for s in scores) if n else 0,
    )


@dataclass
class LoopDraws:
    """Each tuned law's draws (:func:`~smctrack.studies.robustness.tuning_draws`) and objective
    (scaled by the law's own gains with the scenario's kinematic loop)."""

    scenario: Scenario
    labels: list[str]
    sets: list
    objectives: list[Objective]
    threads: int | None = None
    _held: list = field(default_factory=list)

    @classmethod
    def build(cls, scenario: Scenario, labels, draws: int, seed: int, threads=None) -> LoopDraws:
        from . import robustness
        from .tunespec import _default_spec

        spec = scenario.tune or _default_spec()
        sets, objectives = [], []
        for lab in labels:
            ds = robustness.tuning_draws(scenario, lab, draws, seed)
            ds.threads = threads
            sets.append(ds)
            objectives.append(Objective.from_baseline(spec.objective, ds.run(ds.base)))
        return cls(scenario, list(labels), sets, objectives, threads)

    @property
    def objective(self) -> Objective:
        """One Objective holding every law's scales as ``LABEL.METRIC`` (for the study's
        ``scale_*`` attributes and tune.json; the scores use each law's own)."""
        o = self.objectives[0]
        scales = {
            f"{lab}.{k}": v
            for lab, ob in zip(self.labels, self.objectives, strict=True)
            for k, v in ob.scales.items()
        }
        unscaled = tuple(dict.fromkeys(k for ob in self.objectives for k in ob.unscaled))
        return Objective(o.spec, scales, unscaled)

    def score(self, kin: KinematicGains | None) -> Score:
        """The mean over the laws of their scores with the kinematic loop ``kin``."""
        return mean_score(
            [
                ob.score(ds.run(ds.base, kin))
                for ds, ob in zip(self.sets, self.objectives, strict=True)
            ]
        )

    def held_out(self, kin: KinematicGains | None, draws: int, seed: int) -> Score:
        """:meth:`score` on ``draws`` fresh draws with ``seed`` (the held-out validation)."""
        from .tune_draws import build_draws

        if not self._held:
            for lab in self.labels:
                ds = build_draws(self.scenario, lab, draws, seed)
                ds.threads = self.threads
                self._held.append(ds)
        return mean_score(
            [
                ob.score(ds.run(ds.base, kin))
                for ds, ob in zip(self._held, self.objectives, strict=True)
            ]
        )

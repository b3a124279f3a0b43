"""The draws a tune evaluates every trial on: K draws of the scenario's ``[sweep.vary]`` for one
controller, built once per study as batch arrays (:class:`DrawSet`); a gain set runs on all of
them in one compiled call.  The robustness checks (:mod:`.robustness`) reuse it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..control.smc import CONTROLLERS, LawParams
from .tunespec import _default_spec

if TYPE_CHECKING:
    from .scenario import Scenario

__all__ = ["DrawSet", "check_vary"]


def check_vary(plan, label: str) -> None:
    """ValueError when the [sweep.vary] table of ``plan`` (a SweepPlan) varies a gain of
    controller ``label``, which tune sets itself."""
    for path in plan.spec.vary:
        if any(k[:2] == ("controllers", label) for k in plan.key_paths[path]):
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
        n_gains = CONTROLLERS[law.kind].n_gains  # the law's own gain vector
        a["g"] = np.ascontiguousarray(np.broadcast_to(law.as_array(), (self.draws, n_gains)))
        return run_batch_arrays(a, threads=self.threads, precision=self.precision)

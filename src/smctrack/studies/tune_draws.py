"""The draws a tune evaluates every trial on: K draws of the scenario's ``[sweep.vary]`` for one
controller, built once per study as batch arrays (:class:`DrawSet`); a gain set runs on all of
them in one compiled call.  On the MuJoCo plant (:class:`EngineDrawSet`) the draws run one
engine run after the other; :func:`build_draws` picks by ``[plant] kind``.  The robustness
checks (:mod:`.robustness`) reuse them."""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from ..control.kinematic import KinematicGains
from ..control.smc import CONTROLLERS, LawParams
from .tunespec import _default_spec

if TYPE_CHECKING:
    from ..model.reference import ReferenceSamples
    from .scenario import Scenario

__all__ = ["DrawSet", "EngineDrawSet", "build_draws", "check_vary", "check_vary_kinematic"]


def check_vary(plan, label: str) -> None:
    """ValueError when the [sweep.vary] table of ``plan`` (a SweepPlan) varies a gain of
    controller ``label``, which tune sets itself."""
    for path in plan.spec.vary:
        if any(k[:2] == ("controllers", label) for k in plan.key_paths[path]):
            raise ValueError(
                f"sweep.vary.{path}: varies a gain of controller {label!r}, which tune "
                "sets; remove it from [sweep.vary] to tune this controller"
            )


def check_vary_kinematic(plan, label: str) -> None:
    """ValueError when the [sweep.vary] table of ``plan`` varies a gain of the kinematic loop
    of controller ``label`` (``[kinematic]``, ``[kinematics.LABEL]``), which tune sets itself
    with ``[tune] kinematic = "joint"`` or ``"shared"``."""
    from .distributions import field_paths

    for path in plan.spec.vary:
        for k in field_paths(plan.base_data, path):
            if k[:1] == ("kinematic",) or k[:2] == ("kinematics", label):
                raise ValueError(
                    f"sweep.vary.{path}: varies the kinematic loop, which tune sets with [tune] "
                    'kinematic = "joint" or "shared"; remove it from [sweep.vary] or tune with '
                    'kinematic = "fixed"'
                )


def _draw_setups(
    scenario: Scenario, label: str, draws: int, seed: int
) -> tuple[list, ReferenceSamples | None]:
    """The setups of ``label`` on the first ``draws`` runs of the scenario's sweep with
    ``seed``, and the reference samples they share (None when a draw changes the path)."""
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
    return setups, plan.base_reference if shared else None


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

        setups, reference = _draw_setups(scenario, label, draws, seed)
        arrays = batch_arrays(setups, reference)
        precision = (scenario.tune or _default_spec()).kernel_precision
        return cls(label, scenario.controllers[label], arrays, seed, draws, precision=precision)

    def run(self, law: LawParams, kin: KinematicGains | None = None) -> np.ndarray:
        """Batch rows (K, len(BATCH_COLUMNS)) of ``law`` on every draw, with the kinematic loop
        ``kin`` (None: the scenario's)."""
        from ..engine.batch import run_batch_arrays

        if CONTROLLERS[law.kind].code != self.arrays["kind"]:
            raise ValueError(f"{law.kind}: not the kind of controller {self.label!r}")
        a = dict(self.arrays)
        n_gains = CONTROLLERS[law.kind].n_gains  # the law's own gain vector
        a["g"] = np.ascontiguousarray(np.broadcast_to(law.as_array(), (self.draws, n_gains)))
        if kin is not None:
            a["kin"] = np.ascontiguousarray(np.broadcast_to(kin.as_array(), a["kin"].shape))
        return run_batch_arrays(a, threads=self.threads, precision=self.precision)


@dataclass
class EngineDrawSet:
    """The K draws of a scenario on the MuJoCo plant (``[plant] kind = "mujoco"``) for one
    controller, with :class:`DrawSet`'s interface: :meth:`run` gives the batch rows of a gain
    set.  The engine has no batch kernel: the draws run one after the other through
    :func:`smctrack.simulate` (its compiled MuJoCo loop), as ``sweep`` and ``compare`` run them;
    ``threads`` is not used.  :attr:`run_seconds` holds each draw's wall time of the last
    :meth:`run` (what tune's wall-time estimate reads)."""

    label: str
    base: LawParams
    setups: list
    seed: int
    draws: int
    reference: ReferenceSamples | None = None  # the draws' shared samples (None: each its own)
    threads: int | None = None
    precision: str = "exact"
    run_seconds: list[float] = field(default_factory=list)

    @classmethod
    def build(cls, scenario: Scenario, label: str, draws: int, seed: int) -> EngineDrawSet:
        setups, reference = _draw_setups(scenario, label, draws, seed)
        precision = (scenario.tune or _default_spec()).kernel_precision
        return cls(
            label,
            scenario.controllers[label],
            setups,
            seed,
            draws,
            reference,
            precision=precision,
        )

    def run(self, law: LawParams, kin: KinematicGains | None = None) -> np.ndarray:
        """Batch rows (K, len(BATCH_COLUMNS)) of ``law`` on every draw with the kinematic loop
        ``kin`` (None: the scenario's), as the batch kernel gives them (``status`` 1 for a
        diverged run, ``saturated_fraction`` of the run)."""
        from ..engine.metrics import REALISM_METRIC_KEYS, compute_metrics
        from ..engine.simulate import BATCH_COLUMNS, simulate

        if law.kind != self.base.kind:
            raise ValueError(f"{law.kind}: not the kind of controller {self.label!r}")
        rows = np.zeros((self.draws, len(BATCH_COLUMNS)))
        seconds = []
        for i, s in enumerate(self.setups):
            t0 = time.perf_counter()
            setup = dataclasses.replace(
                s, controller=law, kinematic=s.kinematic if kin is None else kin
            )
            result = simulate(setup, reference=self.reference)
            m = compute_metrics(result)
            seconds.append(time.perf_counter() - t0)
            for j, k in enumerate(BATCH_COLUMNS):
                if k == "status":
                    rows[i, j] = float(m["status"] == "diverged")
                elif k == "t_stop":
                    rows[i, j] = m.get("t_stop") or 0.0
                elif k == "saturated_fraction":
                    rows[i, j] = result.meta.get("saturated_fraction", 0.0)
                elif k not in m and k in REALISM_METRIC_KEYS:  # as the batch kernel: 0 without
                    rows[i, j] = 0.0  # the realism pack
                else:
                    v = m.get(k)
                    rows[i, j] = math.nan if v is None else v
        self.run_seconds = seconds
        return rows


def build_draws(scenario: Scenario, label: str, draws: int, seed: int) -> DrawSet | EngineDrawSet:
    """The draws a tune runs a gain set on: a :class:`DrawSet` (the reduced plant's batch
    kernel) or, on the MuJoCo plant, an :class:`EngineDrawSet`."""
    if scenario.plant.kind == "reduced":
        return DrawSet.build(scenario, label, draws, seed)
    return EngineDrawSet.build(scenario, label, draws, seed)

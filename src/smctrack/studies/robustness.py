"""Robustness checks: gain sets re-run under perturbations of the *evaluation*, not the controller.

A gain set that is good only at one discretisation is not a property of the controller.  Each
check runs the gain sets (e.g. the tuned and the scenario's own) on the same draws of the
scenario's ``[sweep.vary]`` table, once as the scenario stands (*nominal*) and once under each
perturbation of :func:`perturbations`:

* ``period -20 %`` / ``period +20 %``: the control period h scaled by 0.8 / 1.2 (rounded to the
  nearest period that divides ``final_time``), a loop-timing tolerance every real controller
  needs;
* ``substeps x10``: ten times the plant's RK4 substeps per period (finer plant integration);
* ``noise``: measurement noise, :data:`DEFAULT_NOISE` when the scenario has no ``[noise]`` table
  (the realistic scenario's level: 1 mm, 1 mm, 2 mrad on the pose, 5 mm/s and 10 mrad/s on the
  velocities), twice the scenario's standard deviations when it has one;
* ``mujoco plant``: the MuJoCo plant (``[plant] kind = "mujoco"``) when ``import mujoco``
  works, on the first :data:`ENGINE_DRAWS` draws (one engine run after the other); on a
  scenario that already runs MuJoCo, the reduced plant.

Per gain set, perturbation and metric of :data:`METRICS` the relative change of the metric's
mean over the draws that finished in both is reported; a change beyond ``threshold``
(:data:`FRAGILE_THRESHOLD`, 20 %) in either direction of a metric of :data:`FLAGGED`, or a
draw that diverges only under the perturbation, flags the metric as *fragile* under that
perturbation.  The reduced plant runs in
the compiled batch kernel (all draws of one gain set in one call).

:func:`tuning_draws` expands a tune's draws by the same perturbations (``[tune] robust = true``,
``smctrack tune --robust``): the objective's risk is then taken over the draws under every
perturbation of the reduced plant together.  See docs/tuning.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..control.smc import LawParams

if TYPE_CHECKING:
    from .scenario import Scenario

__all__ = [
    "FRAGILE_THRESHOLD",
    "ENGINE_DRAWS",
    "DEFAULT_NOISE",
    "METRICS",
    "FLAGGED",
    "Perturbation",
    "perturbations",
    "mujoco_available",
    "check_gains",
    "fragile_line",
    "robustness_markdown",
    "tuning_draws",
    "RobustDrawSet",
    "validate",
    "after_tune",
]

#: relative change of a metric's mean beyond which it is flagged fragile (either direction)
FRAGILE_THRESHOLD = 0.20
#: draws run on the MuJoCo plant (one engine run after the other): the first ones of the set
ENGINE_DRAWS = 16
#: the measurement noise of the ``noise`` perturbation on a scenario without ``[noise]``
DEFAULT_NOISE = {"pose_std": (0.001, 0.001, 0.002), "velocity_std": (0.005, 0.01), "seed": 0}
#: the metrics checked: tune's objective metrics and the per-wheel torque integrals
METRICS = (
    "rms_position_error",
    "final_position_error",
    "iae",
    "isv",
    "isv_r",
    "isv_l",
    "peak_torque",
    "chattering",
)
#: the metrics that can be flagged: tune's objective metrics (the per-wheel split of isv is
#: reported beside them, not flagged: the objective reads the sum)
FLAGGED = tuple(k for k in METRICS if k not in ("isv_r", "isv_l"))
PERIOD_FACTORS = (0.8, 1.2)
SUBSTEP_FACTOR = 10


@dataclass(frozen=True)
class Perturbation:
    """One perturbation of the evaluation: a name, the scenario changes, what it is in words."""

    name: str
    changes: dict
    what: str
    #: runs on the MuJoCo plant (one engine run after the other; :data:`ENGINE_DRAWS` draws)
    engine: bool = False


def mujoco_available() -> bool:
    """Whether ``import mujoco`` works (the extra ``smctrack[mujoco]``)."""
    try:
        import mujoco  # noqa: F401
    except ImportError:
        return False
    return True


def _period_of(T: float, h: float, factor: float) -> float:
    """The period nearest ``factor * h`` that divides ``T`` a whole number of times."""
    return T / max(1, round(T / (factor * h)))


def perturbations(
    scenario: Scenario, mujoco: bool | None = None, engine: bool = True
) -> tuple[list[Perturbation], list[dict]]:
    """(the perturbations of ``scenario``, the skipped ones with why) as the module docstring
    lists them; ``mujoco``: include the plant swap (default: when ``import mujoco`` works);
    ``engine=False`` leaves it out (the batch kernel's perturbations only)."""
    from .scenario import MAX_RK4_STEPS

    out: list[Perturbation] = []
    skipped: list[dict] = []
    T, h, n_sub = scenario.final_time, scenario.control.period, scenario.control.substeps
    for f in PERIOD_FACTORS:
        hp = _period_of(T, h, f)
        name = f"period {100 * (f - 1):+.0f} %"
        out.append(
            Perturbation(name, {"control": {"period": hp}}, f"h = {hp:.6g} s (x{hp / h:.4g})")
        )
    steps = round(T / h)
    sub = min(SUBSTEP_FACTOR * n_sub, 1000, MAX_RK4_STEPS // max(1, steps))
    if sub > n_sub:
        out.append(
            Perturbation(
                f"substeps x{SUBSTEP_FACTOR}",
                {"control": {"substeps": sub}},
                f"{sub} RK4 substeps per period (scenario: {n_sub})",
            )
        )
    else:
        skipped.append({"name": f"substeps x{SUBSTEP_FACTOR}", "why": "the RK4 step budget"})
    if scenario.noise is None:
        out.append(
            Perturbation(
                "noise",
                {"noise": dict(DEFAULT_NOISE)},
                "pose std (1 mm, 1 mm, 2 mrad), velocity std (5 mm/s, 10 mrad/s)",
            )
        )
    else:
        nz = scenario.noise
        twice = {
            "pose_std": tuple(2 * v for v in nz.pose_std),
            "velocity_std": tuple(2 * v for v in nz.velocity_std),
        }
        out.append(Perturbation("noise x2", {"noise": twice}, "twice the scenario's noise std"))
    if engine:
        on_engine = scenario.plant.kind != "reduced"
        if mujoco is None:
            mujoco = mujoco_available()
        if on_engine:
            out.append(
                Perturbation("reduced plant", {"plant": {"kind": "reduced"}}, "the reduced model")
            )
        elif mujoco:
            out.append(
                Perturbation(
                    "mujoco plant",
                    {"plant": {"kind": "mujoco"}},
                    f"the MuJoCo plant (at most the first {ENGINE_DRAWS} draws)",
                    engine=True,
                )
            )
        else:
            skipped.append(
                {"name": "mujoco plant", "why": "mujoco is not installed (smctrack[mujoco])"}
            )
    return out, skipped


# --------------------------------------------------------------------------------------------
# running


def _with_law(scenario: Scenario, label: str, law: LawParams, kin=None) -> Scenario:
    """``scenario`` with controller ``label``'s gains ``law`` (and its kinematic loop ``kin``)."""
    changes: dict[str, Any] = {"controllers": {label: law.model_dump(mode="python")}}
    if kin is not None:
        changes["kinematics"] = {label: kin.model_dump(mode="python")}
    return scenario.with_changes(**changes)


def _pair(gains) -> tuple[LawParams, Any]:
    """(law, kinematic loop or None) of a gain set of :func:`check_gains`."""
    return (gains, None) if isinstance(gains, LawParams) else (gains[0], gains[1])


def _drawset(scenario: Scenario, label: str, draws: int, seed: int):
    """The batch arrays of ``draws`` draws of ``scenario`` (a tune's :class:`DrawSet`); a
    scenario without ``[sweep.vary]`` is its own single draw."""
    from ..engine.batch import batch_arrays
    from .tune_draws import DrawSet

    if scenario.sweep is not None:
        return DrawSet.build(scenario, label, draws, seed)
    arrays = batch_arrays(scenario.setups([label]))
    precision = scenario.tune.kernel_precision if scenario.tune else "exact"
    return DrawSet(label, scenario.controllers[label], arrays, seed, 1, precision=precision)


def _draw_scenarios(scenario: Scenario, draws: int, seed: int) -> list[Scenario]:
    from .sweep import SweepPlan

    if scenario.sweep is None:
        return [scenario]
    plan = SweepPlan.from_scenario(scenario, runs=draws, seed=seed)
    return [plan.run_scenario(i)[0] for i in range(draws)]


def _engine_rows(scenario: Scenario, label: str, law: LawParams, kin, draws: int, seed: int):
    """Batch rows of ``law`` (with the kinematic loop ``kin``, None: the scenario's) on the
    first ``draws`` draws, on the scenario's (MuJoCo) plant."""
    from ..engine.batch import mujoco_metrics as run_metrics
    from ..engine.simulate import BATCH_COLUMNS

    setups = [
        s.setups([label])[0]
        for s in _draw_scenarios(_with_law(scenario, label, law, kin), draws, seed)
    ]
    rows = np.zeros((len(setups), len(BATCH_COLUMNS)))
    for i, m in enumerate(run_metrics(setups)):
        for j, k in enumerate(BATCH_COLUMNS):
            if k == "status":
                rows[i, j] = float(m["status"] == "diverged")
            elif k == "t_stop":
                rows[i, j] = m.get("t_stop") or 0.0
            elif k == "saturated_fraction":  # (not reported per engine run; unused here)
                rows[i, j] = 0.0
            else:
                v = m.get(k)
                rows[i, j] = math.nan if v is None else v
    return rows


def _rows(
    scenario: Scenario, label: str, laws: Sequence[tuple], draws: int, seed: int, threads
) -> list[np.ndarray]:
    """Batch rows (one array per gain set) of ``laws``, (law, kinematic loop or None) pairs, on
    the draws of ``scenario``."""
    if scenario.plant.kind == "reduced":
        ds = _drawset(scenario, label, draws, seed)
        ds.threads = threads
        return [ds.run(law) if kin is None else ds.run(law, kin) for law, kin in laws]
    n = min(draws, ENGINE_DRAWS)
    return [_engine_rows(scenario, label, law, kin, n, seed) for law, kin in laws]


def _metrics(rows: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray]:
    from ..engine.simulate import BATCH_COLUMNS
    from .tune_objective import metric_columns

    m, bad, _ = metric_columns(rows)
    col = {k: rows[:, i] for i, k in enumerate(BATCH_COLUMNS)}
    m = {**m, "isv_r": col["isv_r"], "isv_l": col["isv_l"]}
    for k in ("isv_r", "isv_l"):
        bad = bad | ~np.isfinite(m[k])
    return {k: m[k] for k in METRICS}, bad


def _mean(v: np.ndarray) -> float | None:
    return float(np.mean(v)) if v.size else None


def _relative(new: float | None, old: float | None) -> float | None:
    """(new - old) / |old|; None when either is missing or ``old`` is 0 (undefined)."""
    if new is None or old is None or old == 0:
        return 0.0 if new is not None and new == old else None
    return (new - old) / abs(old)


def check_gains(
    scenario: Scenario,
    label: str,
    gains: dict[str, LawParams | tuple[LawParams, Any]],
    draws: int | None = None,
    seed: int | None = None,
    threshold: float = FRAGILE_THRESHOLD,
    mujoco: bool | None = None,
    threads: int | None = None,
) -> dict:
    """The robustness check of controller ``label``'s gain sets ``gains`` (name -> law, e.g.
    ``{"untuned": ..., "tuned": ...}``; a gain set may be a (law, KinematicGains) pair, the law
    with its own kinematic loop) on ``draws`` draws (default ``[sweep] runs``, at most
    64) of ``[sweep.vary]`` with ``seed`` (default ``[sweep] seed``): the document that
    validation.json / tune.json hold (module docstring)."""
    if not 0 < threshold < 10 or not math.isfinite(threshold):
        raise ValueError(f"--threshold: must be in (0, 10), got {threshold:g}")
    if scenario.sweep is None:
        draws, seed = 1, 0
    else:
        draws = min(scenario.sweep.runs, 64) if draws is None else draws
        seed = scenario.sweep.seed if seed is None else seed
    names, laws = list(gains), [_pair(g) for g in gains.values()]
    kins = dict(zip(names, laws, strict=True))
    perts, skipped = perturbations(scenario, mujoco)
    nominal = _rows(scenario, label, laws, draws, seed, threads)
    nom = [_metrics(r) for r in nominal]
    doc: dict[str, Any] = {
        "scenario": scenario.name,
        "controller": label,
        "draws": draws,
        "seed": seed,
        "threshold": threshold,
        "metrics": list(METRICS),
        "gains": {g: law.model_dump(mode="json") for g, (law, _) in zip(names, laws, strict=True)},
        "nominal": {
            g: {
                "mean": {k: _mean(v[~bad]) for k, v in m.items()},
                "diverged": int(bad.sum()),
                "draws": int(bad.size),
            }
            for g, (m, bad) in zip(names, nom, strict=True)
        },
        **(
            {"kinematic": {g: k.model_dump(mode="json") for g, (_, k) in kins.items() if k}}
            if any(k is not None for _, k in laws)
            else {}
        ),
        "perturbations": [],
        "skipped": skipped,
        "results": {},
        "fragile": [],
    }
    for p in perts:
        try:
            sp = scenario.with_changes(f"{scenario.name} ({p.name})", **p.changes)
            rows = _rows(sp, label, laws, draws, seed, threads)
        except ValueError as exc:  # (e.g. a plant the scenario's settings do not fit)
            doc["skipped"].append({"name": p.name, "why": str(exc).splitlines()[0]})
            continue
        # the draws both runs have (the reduced plant of a MuJoCo scenario runs them all, its
        # nominal the first ENGINE_DRAWS)
        n = min(rows[0].shape[0], nominal[0].shape[0])
        doc["perturbations"].append({"name": p.name, "what": p.what, "draws": int(n)})
        res: dict[str, dict] = {}
        for g, r, (m0, bad0) in zip(names, rows, nom, strict=True):
            m1, bad1 = _metrics(r[:n])
            ok = ~bad0[:n] & ~bad1
            before = {k: _mean(v[:n][ok]) for k, v in m0.items()}
            after = {k: _mean(v[ok]) for k, v in m1.items()}
            change = {k: _relative(after[k], before[k]) for k in METRICS}
            new_div = int((bad1 & ~bad0[:n]).sum())
            res[g] = {"mean": after, "change": change, "diverged": int(bad1.sum()), "draws": n}
            if new_div:
                doc["fragile"].append(
                    {
                        "gains": g,
                        "metric": "diverged",
                        "perturbation": p.name,
                        "change": None,
                        "diverged": new_div,
                        "draws": n,
                    }
                )
            for k in FLAGGED:
                c = change[k]
                if c is not None and abs(c) > threshold:
                    doc["fragile"].append(
                        {
                            "gains": g,
                            "metric": k,
                            "perturbation": p.name,
                            "change": c,
                            "nominal": before[k],
                            "perturbed": after[k],
                        }
                    )
        doc["results"][p.name] = res
    return doc


# --------------------------------------------------------------------------------------------
# reporting


def _pct(c: float | None) -> str:
    return "n/a" if c is None else f"{100 * c:+.0f} %"


def fragile_line(doc: dict, gains: str | None = None) -> str:
    """One line naming the fragile metrics of ``doc`` (of gain set ``gains``; default all) and
    the perturbation that moved each most, e.g. ``tntsm: fragile (tuned): isv +67 % under
    period +20 %, peak_torque +59 % under period +20 %``; "" when none is."""
    worst: dict[tuple[str, str], dict] = {}
    for f in doc["fragile"]:
        if gains is not None and f["gains"] != gains:
            continue
        key = (f["gains"], f["metric"])
        size = math.inf if f["change"] is None else abs(f["change"])
        old = worst.get(key)
        if old is None or size > (math.inf if old["change"] is None else abs(old["change"])):
            worst[key] = f
    if not worst:
        return ""
    parts: dict[str, list[str]] = {}
    for (g, k), f in worst.items():
        what = (
            f"{f['diverged']}/{f['draws']} draws diverged"
            if k == "diverged"
            else f"{k} {_pct(f['change'])}"
        )
        parts.setdefault(g, []).append(f"{what} under {f['perturbation']}")
    body = "; ".join(f"({g}): {', '.join(v)}" for g, v in parts.items())
    return f"{doc['controller']}: fragile {body} (threshold {100 * doc['threshold']:g} %)"


def robustness_markdown(doc: dict, level: int = 2) -> str:
    """The robustness section of validation.md: per gain set, the nominal means and the relative
    change of each metric under each perturbation, fragile ones in bold with a "fragile" mark."""
    h = "#" * level
    names = list(doc["gains"])
    thr = 100 * doc["threshold"]
    lines = [
        f"{h} Robustness: {doc['controller']}",
        "",
        f"The gain sets re-run on {doc['draws']} draws of [sweep.vary] (seed {doc['seed']}) "
        "under perturbations of the evaluation (not of the controller); each cell is the "
        "relative change of the metric's mean over the draws that finished in both runs. A "
        f"change beyond {thr:g} % (or a draw that diverges only under the perturbation) is "
        "**fragile**.",
        "",
    ]
    for p in doc["perturbations"]:
        lines.append(f"- {p['name']}: {p['what']}, {p['draws']} draws")
    for s in doc["skipped"]:
        lines.append(f"- {s['name']}: not run ({s['why']})")
    flagged = {(f["gains"], f["metric"], f["perturbation"]) for f in doc["fragile"]}
    for g in names:
        nom = doc["nominal"][g]
        lines += [
            "",
            f"{h}# {g} gains",
            "",
            "| perturbation | " + " | ".join(METRICS) + " | diverged |",
            "|---|" + "---|" * (len(METRICS) + 1),
            "| nominal (mean) | "
            + " | ".join(
                "-" if nom["mean"][k] is None else f"{nom['mean'][k]:.4g}" for k in METRICS
            )
            + f" | {nom['diverged']}/{nom['draws']} |",
        ]
        for p in doc["perturbations"]:
            r = doc["results"][p["name"]][g]
            cells = []
            for k in METRICS:
                cell = _pct(r["change"][k])
                if (g, k, p["name"]) in flagged:
                    cell = f"**{cell} fragile**"
                cells.append(cell)
            div = f"{r['diverged']}/{r['draws']}"
            if (g, "diverged", p["name"]) in flagged:
                div = f"**{div} fragile**"
            lines.append(f"| {p['name']} | " + " | ".join(cells) + f" | {div} |")
    line = fragile_line(doc)
    lines += ["", line + "." if line else f"No metric moves by more than {thr:g} %."]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------
# tune: the robust objective and the checks of validation


@dataclass
class RobustDrawSet:
    """A tune's draws expanded by the batch kernel's perturbations (:func:`tuning_draws`):
    :meth:`run` gives the rows of every part, stacked, so that the objective's risk is over the
    draws under every perturbation together."""

    label: str
    base: LawParams
    parts: list = field(default_factory=list)
    names: list[str] = field(default_factory=list)
    threads: int | None = None

    @property
    def draws(self) -> int:
        return sum(p.draws for p in self.parts)

    def run(self, law: LawParams, kin=None) -> np.ndarray:
        for p in self.parts:
            p.threads = self.threads
        return np.vstack([p.run(law) if kin is None else p.run(law, kin) for p in self.parts])


def tuning_draws(scenario: Scenario, label: str, draws: int, seed: int):
    """The draws a tune scores its trials on: a :class:`~smctrack.studies.tune.DrawSet` of
    ``draws`` draws, or with ``[tune] robust = true`` a :class:`RobustDrawSet` of the same
    draws nominal and under each perturbation of the reduced plant (the engine has no batch
    kernel: its check stays in validation; on a MuJoCo scenario the draws run on the engine,
    and a perturbation the scenario's settings do not allow is left out, as in
    :func:`check_gains`)."""
    from .tune_draws import build_draws

    nominal = build_draws(scenario, label, draws, seed)  # (on a MuJoCo scenario: engine runs)
    if not (scenario.tune and scenario.tune.robust):
        return nominal
    perts, _ = perturbations(scenario, engine=False)
    parts, names = [nominal], ["nominal"]
    for p in perts:
        try:
            sp = scenario.with_changes(f"{scenario.name} ({p.name})", **p.changes)
        except ValueError:  # (as in check_gains: e.g. a period the engine's timestep misses)
            continue
        parts.append(build_draws(sp, label, draws, seed))
        names.append(p.name)
    return RobustDrawSet(label, nominal.base, parts, names)


def after_tune(entry: dict, run, scenario: Scenario, folder: Path, threads=None) -> str:
    """The robustness check of a finished tune of one controller: the tuned and the untuned
    gains on the held-out draws; adds ``entry["robustness"]`` (tune.json), appends the section
    to ``folder/validation.md`` and returns :func:`fragile_line` of the tuned gains."""
    from ..output.io import atomic_write_text

    spec = scenario.tune
    assert spec is not None
    label = run.label
    doc = check_gains(
        scenario,
        label,
        {
            "untuned": scenario.controllers[label],
            # (with the kinematic loop tuned with it: [tune] kinematic = "joint")
            "tuned": run.best[0] if not run.kinematic else (run.best[0], run.kinematic[0]),
        },
        spec.validation_draws,
        spec.held_out_seed,
        threads=threads,
    )
    entry["robustness"] = doc
    entry["fragile"] = fragile_line(doc, "tuned")
    md = folder / "validation.md"
    atomic_write_text(md, md.read_text() + "\n" + robustness_markdown(doc))
    return entry["fragile"]


# --------------------------------------------------------------------------------------------
# smctrack validate


def validate(
    scenario: Scenario,
    out=None,
    controllers: Sequence[str] | None = None,
    draws: int | None = None,
    seed: int | None = None,
    threshold: float = FRAGILE_THRESHOLD,
    mujoco: bool | None = None,
    overwrite: bool = False,
) -> dict:
    """``smctrack validate``: the robustness check of each of ``controllers`` (default all,
    ideal bounds left out) with the scenario's own gains; with ``out`` writes validation.md and
    validation.json there (an output folder: lock, manifest, ``INCOMPLETE``).  Returns
    validation.json's document, ``{"scenario", "controllers": {label: check}}``."""
    from ..control.smc import CONTROLLERS
    from ..output.io import atomic_write_json, atomic_write_text
    from ..output.outdir import claim, job_fingerprint

    labels = list(controllers or scenario.controllers)
    labels = [lab for lab in labels if not CONTROLLERS[scenario.controllers[lab].kind].ideal_bound]
    if not labels:
        raise ValueError("--controller: no controller to check (ideal bounds are not checked)")
    if not 0 < threshold < 10 or not math.isfinite(threshold):
        raise ValueError(f"--threshold: must be in (0, 10), got {threshold:g}")

    def run_all() -> dict:
        return {
            "scenario": scenario.name,
            "controllers": {
                lab: check_gains(
                    scenario,
                    lab,
                    {"scenario's": scenario.controllers[lab]},
                    draws,
                    seed,
                    threshold,
                    mujoco,
                )
                for lab in labels
            },
        }

    if out is None:
        return run_all()
    job = job_fingerprint(
        "validate",
        scenario,
        controllers=labels,
        draws=draws,
        seed=seed,
        threshold=threshold,
        mujoco=mujoco,
    )
    with claim(out, "validate", job, overwrite=overwrite):
        doc = run_all()
        md = [f"# Robustness checks: {scenario.name}", ""]
        md += [robustness_markdown(d) for d in doc["controllers"].values()]
        atomic_write_text(Path(out) / "validation.md", "\n".join(md))
        atomic_write_json(Path(out) / "validation.json", doc)
    return doc

"""The identification chain without a robot (docs/identify.md, "Worked example"):

excite -> log (the MuJoCo plant) -> identify -> tune on the identified model -> validate on MuJoCo.

    PYTHONPATH=src python examples/identify_mujoco.py [--out out/identify-example]
        [--final-time 20] [--trials 8] [--draws 4]                       # a few minutes

1. ``smctrack excite mujoco --simulate --torque-limit 10``: the profile designed on the
   scenario's nominal robot, played open loop on MuJoCo's true robot (1.2 x nominal), log.csv.
2. ``smctrack identify log.csv --robot mujoco``: robot.toml.
3. A scenario on the *reduced* plant that includes robot.toml (``[robot] include``; its
   [uncertainty] at 1: the identified model is the plant), its [sweep.vary] drawing the
   inertial factors within +-5 %: ``tune`` T-NTSM on it with a tiny budget.
4. ``compare`` on MuJoCo (the true robot) with three controller models: the nominal robot (the
   paper's 1.2 mismatch), the identified one, the true one; each runs T-NTSM with its own
   gains, T-NTSM with the tuned gains and CTC.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import tomli_w

import smctrack as st

LABELS = ("tntsm", "tntsm_tuned", "ctc")
METRICS = ("rms_position_error", "final_position_error", "iae_u", "isv_r", "peak_abs_torque")


def ratios(true: st.RobotParams, model: st.RobotParams) -> dict:
    """The [uncertainty] factors that make ``model`` x factors = ``true``."""
    return {f: getattr(true, f) / getattr(model, f) for f in ("m_c", "m_w", "I_c", "I_w", "I_m")}


def run(out: Path, final_time: float = 20.0, trials: int = 8, draws: int = 4) -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sc = st.builtin_scenario("mujoco")
    true = sc.robot.perturbed(sc.uncertainty)
    # 1-2: excite on MuJoCo, identify
    _, ex_doc = st.excite(sc, out=out / "excite", simulate=True, torque_limit=10.0, overwrite=True)
    ident = st.identify(
        out / "excite" / "log.csv", out=out / "identify", robot=sc.robot, overwrite=True
    )
    # 3: tune on the identified model (reduced plant), the scenario including robot.toml
    base = sc.with_controllers(["tntsm", "ctc"]).with_changes(
        final_time=final_time, compare={"trajectories": ["reference"], "conditions": None}
    )
    data = base.model_dump(mode="json", exclude_none=True)
    data.pop("uncertainty")  # (robot.toml's [uncertainty]: 1)
    data["robot"] = {"include": "identify/robot.toml"}
    data["name"] = "identified-reduced"
    data["plant"] = {"kind": "reduced"}
    data["controllers"] = {"tntsm": data["controllers"]["tntsm"]}
    data["sweep"] = {
        "runs": 16,
        "seed": 0,
        "vary": {
            f"uncertainty.{f}": {"dist": "uniform", "low": 0.95, "high": 1.05}
            for f in ("m_c", "I_c")
        },
    }
    data.pop("compare")
    (out / "tune.toml").write_text(tomli_w.dumps(data))
    tuned = st.tune(
        st.load_scenario(out / "tune.toml"),
        "tntsm",
        trials=trials,
        draws=draws,
        out=out / "tune",
        overwrite=True,
    )
    gains = tuned.scenario.controllers["tntsm"].model_dump()
    # 4: validate on MuJoCo (the true robot) with three controller models
    rows = {}
    for name, robot in (("nominal", sc.robot), ("identified", ident.robot), ("true", true)):
        s = base.with_changes(
            name=f"validate-{name}",
            robot=robot.model_dump(),
            uncertainty=ratios(true, robot),
            controllers={
                "tntsm": base.controllers["tntsm"].model_dump(),
                "tntsm_tuned": gains,
                "ctc": base.controllers["ctc"].model_dump(),
            },
        )
        res = st.compare(s, out=out / f"compare-{name}")
        f = res.frame.set_index("controller")
        rows[name] = {lab: {m: float(f.loc[lab, m]) for m in METRICS} for lab in LABELS}
    doc = {
        "true": dict(
            zip(
                ("mbar", "Ibar", "mcd"), ex_doc["log"]["true_base_parameters"].values(), strict=True
            )
        ),
        "identified": ident.document()["parameters"],
        "holdout": ident.holdout,
        "tuned_gains": gains,
        "validation": rows,
    }
    (out / "example.json").write_text(json.dumps(doc, indent=2) + "\n")
    return doc


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/identify-example"))
    ap.add_argument("--final-time", type=float, default=20.0)
    ap.add_argument("--trials", type=int, default=8)
    ap.add_argument("--draws", type=int, default=4)
    a = ap.parse_args(argv)
    doc = run(a.out, a.final_time, a.trials, a.draws)
    for key, p in doc["identified"].items():
        print(
            f"{p['name']:>6}: identified {p['value']:.5g} +- {p['se']:.2g} {p['unit']}, "
            f"true {doc['true'][key]:.5g}, prior {p['prior']:.5g}"
        )
    print(
        f"held-out RMS: u {doc['holdout']['identified']['rms_u']:.3g} m/s, "
        f"w {doc['holdout']['identified']['rms_w']:.3g} rad/s"
    )
    print("| controller model | controller | " + " | ".join(METRICS) + " |")
    print("|---|---|" + "---|" * len(METRICS))
    for name, row in doc["validation"].items():
        for lab, m in row.items():
            print(f"| {name} | {lab} | " + " | ".join(f"{m[k]:.4g}" for k in METRICS) + " |")


if __name__ == "__main__":
    main()

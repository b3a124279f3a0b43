"""At what command delay does each law lose the path? (issue 26's latency sweep, docs/results.md)

``robot-realistic`` (the realistic drive behind a small research robot's sensing and actuation
chain) with its ``[actuation] delay`` swept over 0 ... 300 samples (1 ms each), every dynamic
law, on the reduced plant and on the MuJoCo plant; on MuJoCo also with the encoders replaced by
the true wheel speeds (``encoder_cpr`` unset), since their speed estimate alone spins the
terminal laws' wheels there.  A run *loses the path* when it diverges or its position error
exceeds ``LOST`` = 5 cm anywhere in the last 5 s (well after the disturbance pulses, 9-11 s
and 16-18 s, whose recovery still shows at 20 s; the path's own amplitude is 25 cm).  Prints a
markdown table per plant (the largest position error of the last 5 s [cm] per delay, and the
first delay that loses the path) and writes the figure ``latency_sweep.png`` into ``--out``.

    PYTHONPATH=src python benchmarks/latency_sweep.py --out /tmp/latency   # ~3-5 min, 2 cores
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np

import smctrack as st

LAWS = ("ntsm", "nftsm", "tntsm", "ctc", "lsmc", "sta")
DELAYS = (0, 1, 2, 5, 10, 20, 30, 50, 80, 100, 120, 140, 160, 200, 250, 300)
#: a run whose position error exceeds this in the last WINDOW seconds has lost the path [m]
LOST = 0.05
WINDOW = 5.0
VARIANTS = {
    "reduced": ("reduced", True),
    "mujoco": ("mujoco", True),
    "mujoco, true wheel speeds": ("mujoco", False),
}


def late_error(r: st.Result) -> float:
    """The largest position error of the last WINDOW seconds [m] (inf for a diverged run)."""
    if not r.ok:
        return float("inf")
    late = r.t >= r.t[-1] - WINDOW
    return float(np.max(r.position_error[late]))


def sweep(plant: str, encoders: bool) -> dict[str, list[float]]:
    sc = st.builtin_scenario("robot-realistic")
    out: dict[str, list[float]] = {}
    for law in LAWS:
        base = sc.setups([law])[0]
        sen = base.sensing if encoders else base.sensing.model_copy(update={"encoder_cpr": None})
        errs = []
        for n in DELAYS:
            s = dataclasses.replace(
                base,
                plant=st.PlantParams(kind=plant),
                sensing=sen,
                actuation=base.actuation.model_copy(update={"delay": n}),
            )
            errs.append(late_error(st.simulate(s)))
        out[law] = errs
    return out


def table(name: str, res: dict[str, list[float]]) -> list[str]:
    head = "| law | " + " | ".join(f"{n}" for n in DELAYS) + " | loses the path at |"
    lines = [
        f"**{name}**: largest position error of the last {WINDOW:g} s [cm] by command "
        "delay [samples of 1 ms]\n",
        head,
        "|---|" + "---|" * (len(DELAYS) + 1),
    ]
    for law, errs in res.items():
        lost = next((n for n, e in zip(DELAYS, errs, strict=True) if e > LOST), None)
        cells = ["div." if not np.isfinite(e) else f"{100 * e:.3g}" for e in errs]
        at = "beyond 300 ms" if lost is None else f"{lost} ms"
        lines.append(f"| {law} | " + " | ".join(cells) + f" | {at} |")
    return lines


def figure(results: dict[str, dict[str, list[float]]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(4.2 * len(results), 3.6), sharey=True)
    x = np.array(DELAYS, dtype=float)
    xs = np.where(x == 0, 0.5, x)  # the log axis: delay 0 drawn at 0.5 ms
    for ax, (name, res) in zip(np.atleast_1d(axes), results.items(), strict=True):
        for law, errs in res.items():
            e = np.array(errs)
            e = np.where(np.isfinite(e), e, 10.0)  # diverged: drawn at the top
            ax.loglog(xs, 100 * e, marker="o", ms=3, label=law)
        ax.axhline(100 * LOST, color="k", lw=0.8, ls="--")
        ax.set_title(f"robot-realistic, {name}", fontsize=9)
        ax.set_xlabel("command delay [ms] (0 drawn at 0.5)")
        ax.grid(True, which="both", lw=0.3)
    np.atleast_1d(axes)[0].set_ylabel(f"largest position error, last {WINDOW:g} s [cm]")
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="folder for latency_sweep.png")
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results = {name: sweep(plant, enc) for name, (plant, enc) in VARIANTS.items()}
    for name, res in results.items():
        print("\n".join(table(name, res)) + "\n")
    figure(results, a.out / "latency_sweep.png")
    print(f"({time.perf_counter() - t0:.0f} s; figure {a.out / 'latency_sweep.png'})")


if __name__ == "__main__":
    main()

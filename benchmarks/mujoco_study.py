"""The MuJoCo plant against the reduced model, and what only the engine shows (docs/results.md).

Prints the tables of docs/results.md, "The MuJoCo plant", as markdown:

1. open loop: the same smooth torque profile on both plants, 5 s, by wheel-floor friction;
2. closed loop: every controller of ``paper`` (sat switching) and ``realistic`` on both plants,
   metric by metric with the gap;
3. the environment on the ``mujoco`` scenario's own path: low friction, a payload off the centre
   line, a dragging caster, a slope.

    PYTHONPATH=src python benchmarks/mujoco_study.py > /tmp/mujoco_study.md   # ~2-4 min
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

import smctrack as st
from smctrack.engine import simulate_mujoco as pm

KEYS = (
    "rms_position_error",
    "final_position_error",
    "iae_u",
    "iae_w",
    "isv_r",
    "peak_abs_torque",
    "chattering",
)


def _g(v) -> str:
    return "-" if v is None else f"{v:.4g}"


def _mm(m: dict) -> str:
    return f"{1e3 * m['rms_position_error']:.1f} / {1e3 * m['final_position_error']:.2f}"


def open_loop() -> list[str]:
    robot = st.RobotParams()
    t = np.arange(5001) * 1e-3
    tau = np.c_[2 + 1.5 * np.sin(1.3 * t[:-1]), 1.5 + 1.5 * np.cos(0.9 * t[:-1])]
    x0 = (0.0, 0.0, 0.3, 0.0, 0.0)
    red = st.rk4_plant(x0, tau, t, robot, substeps=2)
    out = [
        "| friction | max position difference [cm] | max heading difference [rad] "
        "| max wheel slip [m/s] |",
        "|---|---|---|---|",
    ]
    for mu in (1.5, 1.0, 0.3, 0.1):
        mj, slip = pm.open_loop(robot, st.PlantParams(kind="mujoco", friction=mu), x0, tau, t)
        dp = np.hypot(*(mj[:, :2] - red[:, :2]).T).max()
        out.append(
            f"| {mu:g} | {100 * dp:.3g} | {np.abs(mj[:, 2] - red[:, 2]).max():.2g} "
            f"| {np.abs(slip).max():.2g} |"
        )
    out.append(f"\n(travelled {np.hypot(*red[-1, :2]):.1f} m; RK4 of the reduced model at 0.5 ms)")
    return out


def _pair(s: st.Setup) -> tuple[dict, dict, st.Result]:
    red = st.simulate(s)
    mj = st.simulate(dataclasses.replace(s, plant=st.PlantParams(kind="mujoco")))
    return st.compute_metrics(red), st.compute_metrics(mj), mj


def closed_loop(name: str, sc: st.Scenario) -> list[str]:
    out = [
        f"**{name}** (reduced / MuJoCo / gap)\n",
        "| controller | status | " + " | ".join(KEYS) + " | max slip [m/s] |",
        "|---|---|" + "---|" * len(KEYS) + "---|",
    ]
    for s in sc.setups():
        if s.controller.kind == "kinematic":
            continue
        a, b, mj = _pair(s)
        cells = []
        for k in KEYS:
            x, y = a[k], b[k]
            gap = "" if x is None or y is None or x == 0 else f" ({100 * (y - x) / abs(x):+.1f} %)"
            cells.append(f"{_g(x)} / {_g(y)}{gap}")
        why = mj.meta.get("diverged_reason")
        status = f"{a['status']} / {b['status']}" + (f" at {mj.t_stop:g} s: {why}" if why else "")
        out.append(
            f"| {s.label} | {status} | " + " | ".join(cells) + f" | {mj.meta['slip_max']:.2g} |"
        )
    return out


VARIANTS = {
    "as shipped (friction 1)": {},
    "friction 0.3": {"friction": 0.3},
    "friction 0.1": {"friction": 0.1},
    "payload 15 kg at (0.3, 0.3) m": {"payload_mass": 15.0, "payload_x": 0.3, "payload_y": 0.3},
    "caster friction 0.3": {"caster_friction": 0.3},
    "slope 0.1 rad uphill along +x": {"slope": 0.1},
}


def environment() -> list[str]:
    base = st.builtin_scenario("mujoco")
    labels = list(base.controllers)
    out = [
        "RMS position error / final position error [mm] (max wheel slip [m/s]) on the "
        "`mujoco` scenario's sinusoid; the reduced plant in the first row\n",
        "| plant | " + " | ".join(labels) + " |",
        "|---|" + "---|" * len(labels),
    ]
    red = [
        st.compute_metrics(st.simulate(s))
        for s in base.with_changes(plant={"kind": "reduced"}).setups()
    ]
    out.append("| reduced model | " + " | ".join(_mm(m) for m in red) + " |")
    for title, change in VARIANTS.items():
        sc = base.with_changes(plant=change)
        cells = []
        for s in sc.setups():
            r = st.simulate(s)
            m = st.compute_metrics(r)
            if r.status == "diverged":
                cells.append(f"diverged at {r.t_stop:g} s ({r.meta['diverged_reason']})")
            else:
                cells.append(f"{_mm(m)} ({r.meta['slip_max']:.2g})")
        out.append(f"| {title} | " + " | ".join(cells) + " |")
    return out


def main() -> None:
    t0 = time.perf_counter()
    print("### Open loop\n")
    print("\n".join(open_loop()))
    print("\n### Closed loop\n")
    paper = st.builtin_scenario("paper")
    paper = paper.with_changes(controllers={k: {"switching": "sat"} for k in paper.controllers})
    print("\n".join(closed_loop("paper, sat switching (boundary layer 0.05)", paper)))
    print()
    print("\n".join(closed_loop("realistic", st.builtin_scenario("realistic"))))
    print("\n### The environment\n")
    print("\n".join(environment()))
    print(f"\n({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()

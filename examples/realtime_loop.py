"""A tracking controller in a fixed-rate loop against an external plant, with the step API.

    python examples/realtime_loop.py [--final-time 5] [--no-wait]

The loop is what a robot's control computer runs: at every tick of a 1 kHz clock it reads the
sensors, computes the wheel torques with ``TrackingController.step_into`` (no allocation, state
advanced in place) and sends them to the actuators. Here the "robot" is the true plant of the
paper scenario integrated by RK4 over each period (``smctrack.rk4_plant``), standing in for real
hardware or another simulator (MuJoCo, Gazebo). It prints the controller's compute time, the
loop's timing (deadline misses) and the tracking error, and checks that the loop reproduces
``smctrack.simulate`` of the same scenario.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

import smctrack as st


def run(final_time: float = 5.0, wait: bool = True, controller: str = "tntsm") -> dict:
    sc = st.builtin_scenario("paper").with_changes(final_time=final_time)
    setup = sc.setups([controller])[0]
    ref = setup.reference_samples()  # the reference robot on the grid
    h, n = setup.period, ref.t.size
    true = setup.true_robot  # the "hardware"
    ctrl = st.TrackingController(
        setup.controller, setup.kinematic, setup.robot, h, torque_limit=setup.torque_limit
    )
    bufs = ctrl.buffers()  # state + outputs, allocated once
    rows = np.ascontiguousarray(ref.data)
    X = np.array(setup.initial, dtype=float)  # plant state x, y, phi, u, w
    pose = np.empty((n, 5))
    compute_ns = np.empty(n)
    late = 0
    t_start = time.perf_counter()
    for k in range(n):
        if wait:  # sleep to the tick, then spin the last 0.2 ms
            deadline = t_start + k * h
            while (rest := deadline - time.perf_counter()) > 2e-4:
                time.sleep(rest - 2e-4)
            while time.perf_counter() < deadline:
                pass
            late += time.perf_counter() - deadline > 0.5 * h
        pose[k] = X  # "read the sensors"
        c, s = math.cos(X[2]), math.sin(X[2])
        xdot = X[3] * c - true.d * X[4] * s
        ydot = X[3] * s + true.d * X[4] * c
        t0 = time.perf_counter_ns()
        ctrl.step_into(float(ref.t[k] - ref.t[0]), rows[k], X, xdot, ydot, bufs)
        compute_ns[k] = time.perf_counter_ns() - t0
        if k + 1 < n:  # "send the torques", the robot moves
            X = st.rk4_plant(
                X,
                bufs.tau.reshape(1, 2),
                ref.t[k : k + 2],
                true,
                substeps=setup.substeps,
                disturbance=setup.disturbance,
            )[-1]
    err = np.hypot(*(pose[:, :2] - rows[:, :2]).T)
    return {
        "pose": pose,
        "compute_us": np.percentile(compute_ns, [50, 99, 99.9]) / 1e3,
        "late": late,
        "samples": n,
        "final_error": float(err[-1]),
        "wall_s": time.perf_counter() - t_start,
        "setup": setup,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--final-time", type=float, default=5.0, help="seconds of robot time")
    ap.add_argument("--no-wait", action="store_true", help="run as fast as possible")
    args = ap.parse_args()
    res = run(args.final_time, wait=not args.no_wait)
    p50, p99, p999 = res["compute_us"]
    print(
        f"{res['samples']} ticks in {res['wall_s']:.2f} s; step_into p50 {p50:.2f} us, "
        f"p99 {p99:.2f} us, p99.9 {p999:.2f} us; ticks late by > h/2: {res['late']}"
    )
    ref_run = st.simulate(res["setup"])
    gap = np.max(np.abs(ref_run.data[:, :5] - res["pose"]))
    print(
        f"final position error {res['final_error'] * 1e3:.2f} mm; largest difference to "
        f"smctrack.simulate of the same scenario: {gap:.1e}"
    )


if __name__ == "__main__":
    main()

"""Bit-for-bit check of a kernel refactoring: dump, then compare, the full signals and metrics of
the built-in ``paper`` and ``realistic`` scenarios (every controller), single runs (compiled, and
the plain Python path on a short run) and batches (both layouts), the controller outside the
simulator, a law registered at run time (the relinked kernels: single run, SoA batch,
controller step, MuJoCo loop) and the MuJoCo plant (with the ``mujoco`` extra: the compiled loop
and the Python loop of every law with motors, noise and a disturbance; held torques; a run that
stops).

    PYTHONPATH=OLD/src python benchmarks/layouts_equal.py dump old.npz
    PYTHONPATH=NEW/src python benchmarks/layouts_equal.py dump new.npz
    python benchmarks/layouts_equal.py compare old.npz new.npz     # exit 1 on any difference
"""

from __future__ import annotations

import dataclasses
import sys

import numpy as np


def dump(path: str) -> None:
    import smctrack as st
    from smctrack.engine.batch import batch_arrays, run_batch_arrays

    arrays: dict[str, np.ndarray] = {}
    for name in ("paper", "realistic"):
        sc = st.builtin_scenario(name)
        for setup in sc.setups():
            key = f"{name}/{setup.label}"
            res = st.simulate(setup)
            arrays[f"{key}/single"] = res.data
            m = st.compute_metrics(res)
            arrays[f"{key}/metrics"] = np.array(
                [np.nan if m[k] is None else m[k] for k in st.METRIC_KEYS]
            )
            short = dataclasses.replace(setup, final_time=0.05)
            arrays[f"{key}/python"] = st.simulate(short, backend="python").data
            runs = [
                dataclasses.replace(
                    setup,
                    final_time=3.0,
                    uncertainty=st.Uncertainty(m_c=f, I_c=2.2 - f),
                    initial=(0.01 * i, -0.02 * i, 1.0 + 0.05 * i, 0.0, 0.0),
                )
                for i, f in enumerate(np.linspace(0.8, 1.4, 19))
            ]
            a = batch_arrays(runs)
            arrays[f"{key}/soa"] = run_batch_arrays(a, "soa")
            arrays[f"{key}/per-run"] = run_batch_arrays(a, "per-run")
    # the controller outside the simulator (TrackingController.step and step_into)
    setup = st.builtin_scenario("paper").setups(["tntsm"])[0]
    ref = st.reference_robot(setup.reference, np.arange(50) * 1e-3, d=0.3)
    ctrl = st.TrackingController(setup.controller, setup.kinematic, setup.robot, 1e-3, 30.0)
    state, bufs, rows = ctrl.init(), ctrl.buffers(), []
    for k in range(50):
        meas = np.array([0.01 * k, 0.0, 1.0, 0.1, 0.02 * k])
        out, state = ctrl.step(k * 1e-3, ref.data[k], meas, [0.1, 0.01], state)
        ctrl.step_into(k * 1e-3, ref.data[k], meas, 0.1, 0.01, bufs)
        rows.append(np.concatenate([*(np.atleast_1d(out[f]) for f in out), state, bufs.array]))
    arrays["controller/steps"] = np.array(rows)
    arrays.update(_mujoco(st))
    arrays.update(_registered_law(st, batch_arrays, run_batch_arrays))
    np.savez(path, **arrays)
    print(f"{path}: {len(arrays)} arrays")


def _mujoco(st) -> dict[str, np.ndarray]:
    """The MuJoCo plant's runs (none without the mujoco package): the compiled loop and the
    Python loop (``compiled=False``), each with its ``meta`` digits."""
    try:
        import mujoco  # noqa: F401
    except ImportError:
        return {}
    try:
        from smctrack.engine import simulate_mujoco as pm
    except ImportError:  # a tree from before the engine/ layout (the A side of a check)
        from smctrack import simulate_mujoco as pm  # type: ignore[no-redef]

    def both(key, s):
        ref = s.reference_samples()
        for name, compiled in (("compiled", True), ("python", False)):
            r = pm.simulate_mujoco(s, ref, compiled=compiled)
            out[f"{key}/{name}"] = r.data
            out[f"{key}/{name}/meta"] = np.array(
                [r.meta["slip_max"], r.meta["slip_rms"], r.t_stop or -1.0, len(r.data)]
            )

    out: dict[str, np.ndarray] = {}
    sc = st.builtin_scenario("realistic").with_changes(final_time=1.0)
    pulse = st.Pulse(start=0.2, width=0.2, channel="w", amplitude=5.0)
    for s in sc.setups():
        if s.label == "kinematic":
            continue
        s = dataclasses.replace(
            s, plant=st.PlantParams(kind="mujoco"), disturbance=st.Disturbance(pulses=(pulse,))
        )
        both(f"mujoco/{s.label}", s)
        if s.label == "ctc":  # torques held over the period: no motor, no disturbance
            held = dataclasses.replace(s, motor=None, noise=None, disturbance=st.Disturbance())
            both("mujoco/held", held)
    stops = st.builtin_scenario("paper").with_changes(final_time=0.5, plant={"kind": "mujoco"})
    both("mujoco/stops", stops.setups(["ntsm"])[0])
    for s in st.builtin_scenario("mujoco").with_changes(final_time=2.0).setups(["tntsm"]):
        both("mujoco/scenario", s)
    return out


def _registered_law(st, batch_arrays, run_batch_arrays) -> dict[str, np.ndarray]:
    """A PD law of 17 gains (one more than the built-in laws'), registered at run time."""
    from typing import Literal

    from numba import njit

    n_pd = 17

    class PDParams(st.LawParams):
        kind: Literal["pd"] = "pd"
        kp: float = 100.0
        kd: float = 20.0

        def as_array(self) -> np.ndarray:
            g = np.zeros(n_pd)
            g[0], g[n_pd - 1] = self.kp, self.kd
            return g

    @njit
    def pd_channel(g, t, h, eps1, eps2, s0, z):
        kp, kd = g[0], g[n_pd - 1]
        return eps2 + (kp / kd) * eps1, kd * eps2 + kp * eps1, z

    st.register_law(PDParams, pd_channel, title="PD", equations="test law", color="#000")
    try:
        base = st.builtin_scenario("paper").setups()[0]
        setup = dataclasses.replace(base, controller=PDParams(), final_time=1.0)
        out = {"registered/single": st.simulate(setup).data}
        runs = [
            dataclasses.replace(setup, controller=PDParams(kp=k), final_time=0.5)
            for k in np.linspace(50.0, 150.0, 19)
        ]
        out["registered/soa"] = run_batch_arrays(batch_arrays(runs), "soa")
        ref = st.reference_robot(setup.reference, np.arange(20) * 1e-3, d=0.3)
        ctrl = st.TrackingController(PDParams(), setup.kinematic, setup.robot, 1e-3, 30.0)
        state, rows = ctrl.init(), []
        for k in range(20):
            meas = np.array([0.01 * k, 0.0, 1.0, 0.1, 0.02 * k])
            step, state = ctrl.step(k * 1e-3, ref.data[k], meas, [0.1, 0.01], state)
            rows.append(np.concatenate([*(np.atleast_1d(step[f]) for f in step), state]))
        out["registered/steps"] = np.array(rows)
        try:
            import mujoco  # noqa: F401
        except ImportError:
            return out
        mj = dataclasses.replace(
            setup, plant=st.PlantParams(kind="mujoco"), torque_limit=30.0, final_time=0.5
        )
        out["registered/mujoco"] = st.simulate(mj).data
        return out
    finally:
        st.unregister_law("pd")


def compare(old: str, new: str) -> int:
    a, b = np.load(old), np.load(new)
    bad = sorted(set(a.files) ^ set(b.files))
    for k in sorted(set(a.files) & set(b.files)):
        x, y = a[k], b[k]
        if x.shape != y.shape or x.tobytes() != y.tobytes():
            bad.append(k)
    print(f"{len(a.files)} arrays compared; {len(bad)} differ" + (f": {bad}" if bad else ""))
    return 1 if bad else 0


if __name__ == "__main__":
    if sys.argv[1] == "dump":
        dump(sys.argv[2])
    else:
        sys.exit(compare(sys.argv[2], sys.argv[3]))

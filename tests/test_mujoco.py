"""The MuJoCo plant (smctrack.engine.simulate_mujoco): the engine's model against the reduced
one, the closed loop behind simulate / compare / sweep, bad input."""

import builtins
import dataclasses
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from click.testing import CliRunner

import smctrack as st
from smctrack.cli import main
from smctrack.engine import simulate_mujoco as pm
from smctrack.engine.result import LEGACY_COLUMNS, SIGNAL_COLUMNS
from smctrack.kernel.layouts import MJ_QPOS, MOTOR

mujoco = pytest.importorskip("mujoco")

TRUE = st.RobotParams().perturbed(st.Uncertainty(m_c=1.2, m_w=1.3, I_c=1.1, I_w=1.2, I_m=1.4))
MJ = st.PlantParams(kind="mujoco")


def _reduced_map(phi, robot):
    """S(phi): (u, w) -> the engine's generalized velocities (free joint, two hinges) of a level
    chassis rolling without slip."""
    S = np.zeros((8, 2))
    S[0, 0], S[1, 0], S[5, 1] = math.cos(phi), math.sin(phi), 1.0
    S[6] = (1 / robot.r, robot.b / robot.r)
    S[7] = (1 / robot.r, -robot.b / robot.r)
    return S


@pytest.mark.parametrize("robot", [st.RobotParams(), TRUE], ids=["nominal", "perturbed"])
def test_engine_mass_matrix_and_coriolis_are_the_reduced_models(robot):
    model = pm.build_model(robot, MJ)
    model.opt.gravity[:] = 0.0
    data = mujoco.MjData(model)
    phi, u, w = 0.7, 1.3, -0.8
    pm._set_start(data, (0.0, 0.0, phi, u, w), robot)
    mujoco.mj_forward(model, data)
    M = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, M)
    S = _reduced_map(phi, robot)
    Mbar = S.T @ M @ S
    np.testing.assert_allclose(np.diag(Mbar), [robot.mbar, robot.Ibar], rtol=5e-3)
    assert abs(Mbar[0, 1]) < 1e-9 * robot.mbar
    # Cbar V = S^T (M S' V + c(q, q')): S' V is the turning of the heading at fixed (u, w)
    Sdot_V = np.zeros(8)
    Sdot_V[0], Sdot_V[1] = -u * math.sin(phi) * w, u * math.cos(phi) * w
    coriolis = S.T @ (M @ Sdot_V + data.qfrc_bias)
    mcd = robot.m_c * robot.d
    np.testing.assert_allclose(coriolis, [-mcd * w * w, mcd * w * u], rtol=5e-3, atol=1e-9)


def _torques(t):
    return np.c_[2 + 1.5 * np.sin(1.3 * t[:-1]), 1.5 + 1.5 * np.cos(0.9 * t[:-1])]


def test_open_loop_agrees_with_the_reduced_model_at_high_friction():
    t = np.arange(5001) * 1e-3
    x0 = (0.0, 0.0, 0.3, 0.0, 0.0)
    mj, slip = pm.open_loop(TRUE, MJ.model_copy(update={"friction": 1.5}), x0, _torques(t), t)
    red = st.rk4_plant(x0, _torques(t), t, TRUE, substeps=2)
    assert np.hypot(*(mj[:, :2] - red[:, :2]).T).max() < 0.01  # m
    assert np.abs(mj[:, 2] - red[:, 2]).max() < 0.01  # rad
    assert np.hypot(*red[-1, :2]) > 5.0  # it went somewhere
    assert np.abs(slip).max() < 0.01  # m/s: rolls


def test_wheels_slip_at_low_friction():
    t = np.arange(3001) * 1e-3
    x0 = (0.0, 0.0, 0.3, 0.0, 0.0)
    tau = 4.0 * _torques(t)  # needs more traction than 0.1 x the weight gives
    mj, slip = pm.open_loop(TRUE, MJ.model_copy(update={"friction": 0.1}), x0, tau, t)
    red = st.rk4_plant(x0, tau, t, TRUE, substeps=2)
    assert np.abs(slip).max() > 1.0
    assert np.hypot(*(mj[-1, :2] - red[-1, :2])) > 0.5


def _setup(label="ctc", final_time=4.0, **plant):
    sc = st.builtin_scenario("realistic").with_changes(final_time=final_time)
    s = sc.setups([label])[0]
    return dataclasses.replace(s, plant=MJ.model_copy(update=plant))


def test_closed_loop_gives_the_same_result_as_the_reduced_plant():
    s = _setup()
    mj = st.simulate(s)
    red = st.simulate(dataclasses.replace(s, plant=st.PlantParams()))
    assert mj.status == "ok" and mj.data.shape == (4001, len(SIGNAL_COLUMNS))
    assert mj.meta["plant"]["kind"] == "mujoco" and mj.meta["slip_max"] < 0.5
    # the slip signal: measured on the engine (it creeps a little), none on the reduced plant
    assert np.abs(mj.slip).max() == pytest.approx(mj.meta["slip_max"]) and mj.slip.any()
    assert not red.slip.any()
    np.testing.assert_array_equal(mj.t, red.t)
    np.testing.assert_array_equal(mj.ref, red.ref)
    assert np.abs(mj.pose - red.pose).max() < 0.01
    m_mj, m_red = st.compute_metrics(mj), st.compute_metrics(red)
    for k in ("rms_position_error", "final_position_error", "isv_r", "isv_l"):
        assert m_mj[k] == pytest.approx(m_red[k], rel=0.1), k
    # the motor's current loop ran: currents and voltages recorded
    assert np.abs(mj["i_r"]).max() > 0 and np.abs(mj["v_r"]).max() > 0
    # the disturbance pulses (9 s and 16 s) are outside this run: none recorded
    assert not np.any(mj["dist_f"])


def test_a_disturbance_pulse_pushes_the_engine_as_the_reduced_plant():
    s = _setup(final_time=2.0)
    s = dataclasses.replace(
        s,
        motor=None,
        noise=None,
        disturbance=st.Disturbance(
            pulses=(st.Pulse(start=0.5, width=1.0, channel="w", amplitude=10.0),)
        ),
    )
    mj, red = st.simulate(s), st.simulate(dataclasses.replace(s, plant=st.PlantParams()))
    np.testing.assert_array_equal(mj["dist_t"], red["dist_t"])
    assert np.abs(mj["tau_r"] - red["tau_r"]).max() < 0.1 * np.abs(red["tau_r"]).max()


def test_paper_torques_spin_the_wheels_and_the_run_stops_saying_why():
    # 849 N m at t = 0 on a wheel that carries ~190 N: the wheels lose traction and spin up
    sc = st.builtin_scenario("paper").with_changes(final_time=2.0, plant={"kind": "mujoco"})
    r = st.simulate(sc.setups(["ntsm"])[0])
    assert r.status == "diverged" and r.t_stop is not None and r.t_stop < 0.5
    assert r.meta["diverged_reason"].startswith("a wheel spins at")
    assert r.meta["slip_max"] > 1.0


def test_a_robot_lifted_off_the_floor_stops_as_diverged():
    robot = st.RobotParams()
    model = pm.build_model(robot, MJ)
    data = pm.settled(model, robot, MJ, (0.0, 0.0, 0.0, 0.0, 0.0))
    z_at = MJ_QPOS["z"]
    z0 = float(data.qpos[z_at])
    data.qpos[z_at] += 0.6 * robot.r
    m = pm._measure(data.qpos, data.qvel, robot.layout())
    assert "left the floor" in pm._diverged_reason(m, data.qvel, robot, MJ, 1e4, z0)
    data.qpos[z_at] = z0
    data.qpos[MJ_QPOS.span("qw", "qz")] = (math.cos(0.6), math.sin(0.6), 0.0, 0.0)  # 69 deg
    m = pm._measure(data.qpos, data.qvel, robot.layout())
    assert "tipped over" in pm._diverged_reason(m, data.qvel, robot, MJ, 1e4, z0)


def test_the_kinematic_baseline_runs_unchanged_on_either_plant():
    s = _setup("kinematic", final_time=1.0)
    a, b = st.simulate(s), st.simulate(dataclasses.replace(s, plant=st.PlantParams()))
    np.testing.assert_array_equal(a.data, b.data)


def test_current_step_is_exact_for_a_held_wheel_speed():
    motor = MOTOR.of(st.MotorParams().as_array())
    i, v, om, dt = 2.0, 12.0, 30.0, 5e-4
    ra, la, kb, n = motor.ra, motor.la, motor.kb, motor.gear
    fine = i
    for _ in range(20000):  # the ODE La i' = v - Ra i - Kb N om, tiny Euler steps
        fine += dt / 20000 * (v - ra * fine - kb * n * om) / la
    assert pm._current_step(i, v, om, dt, motor) == pytest.approx(fine, rel=1e-4)


# ------------------------------------------------------------------------------------------
# scenario and CLI


@pytest.fixture
def mj_file(tmp_path):
    def write(**changes):
        sc = st.builtin_scenario("realistic").with_changes(final_time=1.0)
        data = sc.model_dump(mode="python", exclude_none=True)
        data["controllers"] = {"ctc": data["controllers"]["ctc"]}
        data["plant"] = {"kind": "mujoco", **changes}
        import tomli_w

        f = tmp_path / "mj.toml"
        f.write_text(tomli_w.dumps(data))
        return f

    return write


@pytest.mark.parametrize(
    ("changes", "field", "says"),
    [
        ({"friction": 0.0}, "plant.friction", "(0, 100]"),
        ({"friction": -0.5}, "plant.friction", "(0, 100]"),
        ({"timestep": 3e-4}, "plant.timestep", "whole number of engine steps"),
        ({"caster_radius": 0.08}, "plant.caster_radius", "<= plant.caster_height"),
        ({"contact_timeconst": 5e-4}, "plant.contact_timeconst", ">= 2 x plant.timestep"),
        ({"integrator": "rk5"}, "plant.integrator", "'RK4'"),
    ],
)
def test_bad_plant_gives_one_error_line_and_writes_nothing(mj_file, tmp_path, changes, field, says):
    out = tmp_path / "out"
    res = CliRunner().invoke(main, ["simulate", str(mj_file(**changes)), "--out", str(out)])
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "mj.toml: " in lines[0]
    assert f"{field}: " in lines[0] and says in lines[0], lines[0]
    assert not out.exists()


def test_a_model_mujoco_rejects_is_one_error_line(tmp_path):
    out = tmp_path / "out"
    # I_w x 3 breaks the wheel's triangle inequality (I_w <= 2 I_m)
    sc = st.builtin_scenario("realistic").with_changes(uncertainty={"I_w": 3.0}, final_time=1.0)
    f = tmp_path / "rej.toml"
    f.write_text(st.dump_scenario(sc))
    res = CliRunner().invoke(main, ["simulate", str(f), "--plant", "mujoco", "--out", str(out)])
    assert res.exit_code == 2
    (line,) = res.output.strip().splitlines()
    assert line.startswith("error: ") and "robot: MuJoCo rejects the generated model" in line
    assert "A + B >= C" in line and not out.exists()


def test_without_mujoco_the_plant_names_the_extra(monkeypatch, tmp_path):
    real = builtins.__import__

    def no_mujoco(name, *a, **kw):
        if name == "mujoco" or name.startswith("mujoco."):
            raise ImportError("no mujoco")
        return real(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_mujoco)
    out = tmp_path / "out"
    res = CliRunner().invoke(main, ["simulate", "paper", "--plant", "mujoco", "--out", str(out)])
    assert res.exit_code == 2
    (line,) = res.output.strip().splitlines()
    assert line.startswith("error: ") and "plant.kind: " in line and "smctrack[mujoco]" in line
    assert not out.exists()


def test_cli_simulate_with_plant_option(mj_file, tmp_path):
    out = tmp_path / "out"
    f = mj_file()
    res = CliRunner().invoke(main, ["simulate", str(f), "--out", str(out), "--no-figures"])
    assert res.exit_code == 0, res.output
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["controllers"]["ctc"]["status"] == "ok"


def test_sweep_runs_on_the_mujoco_plant():
    sc = st.builtin_scenario("realistic").with_changes(
        final_time=1.0,
        plant={"kind": "mujoco"},
        sweep={"runs": 2, "vary": {"plant.friction": {"dist": "uniform", "low": 0.5, "high": 1}}},
    )
    from smctrack.studies.sweep import SweepPlan, compute_chunk

    plan = SweepPlan(st.dump_scenario(sc), 2, 0, 2)
    rows = compute_chunk(plan, range(2))
    ctc = [r for r in rows if r["controller"] == "ctc"]
    assert len(ctc) == 2 and all(r["status"] == "ok" for r in ctc)
    assert ctc[0]["plant.friction"] != ctc[1]["plant.friction"]
    assert ctc[0]["rms_position_error"] != ctc[1]["rms_position_error"]


def test_compare_and_animate_take_the_plant_option(tmp_path):
    sc = st.builtin_scenario("mujoco").with_changes(
        final_time=1.0, compare={"trajectories": ["reference", "circle"]}
    )
    f = tmp_path / "mj.toml"
    f.write_text(st.dump_scenario(sc))
    out = tmp_path / "cmp"
    res = CliRunner().invoke(main, ["compare", str(f), "--out", str(out), "--no-figures"])
    assert res.exit_code == 0, res.output
    doc = json.loads((out / "compare.json").read_text())
    assert set(doc["trajectories"]) == {"reference", "circle"}
    assert '"status": "diverged"' not in json.dumps(doc)
    png = tmp_path / "still.png"  # [plant] kind = "mujoco", no --plant: the 2-D drawing
    res = CliRunner().invoke(
        main,
        ["animate", str(f), "--controller", "sta", "--out", str(png), "--still", "0.5"]
        + ["--dpi", "30"],
    )
    assert res.exit_code == 0, res.output
    assert png.stat().st_size > 0


def test_animate_with_plant_mujoco_renders_the_engines_view(tmp_path):
    sc = st.builtin_scenario("mujoco").with_changes(final_time=1.0)
    f = tmp_path / "mj.toml"
    f.write_text(st.dump_scenario(sc))
    gif = tmp_path / "engine.gif"
    cmd = [sys.executable, "-m", "smctrack.cli", "animate", str(f), "--plant", "mujoco"]
    cmd += ["--controller", "ctc", "--frames", "4", "--dpi", "20", "--out", str(gif)]
    env = {**os.environ, "MUJOCO_GL": "egl"}
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    if res.returncode == 2 and "needs an OpenGL context" in res.stderr:
        pytest.skip("no headless OpenGL (EGL) here")
    assert res.returncode == 0, res.stderr
    from PIL import Image

    with Image.open(gif) as im:
        assert im.n_frames == 4 and im.size == (128, 96)


def test_simulate_warns_with_the_engines_reason_for_a_stop(tmp_path):
    sc = st.builtin_scenario("paper").with_changes(final_time=0.2, name="spin")
    f = tmp_path / "spin.toml"
    f.write_text(st.dump_scenario(sc))
    out = tmp_path / "out"
    res = CliRunner().invoke(
        main, ["simulate", str(f), "--plant", "mujoco", "--out", str(out), "--no-figures"]
    )
    assert res.exit_code == 3, res.output  # finished, with a diverged run
    warn = [ln for ln in res.output.splitlines() if ln.startswith("warning: ntsm: diverged")]
    assert len(warn) == 1 and "a wheel spins at" in warn[0], res.output
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["controllers"]["ntsm"]["status"] == "diverged"


def test_a_result_saved_before_the_slip_columns_loads_with_zero_slip(tmp_path):
    r = st.simulate(st.Setup(final_time=0.01))
    f = tmp_path / "old.npz"
    header = {"controller": r.controller, "label": r.label, "status": r.status, "meta": {}}
    cut = LEGACY_COLUMNS  # the columns before slip_r
    np.savez(f, t=r.t, data=r.data[:, :cut], ref=r.ref, header=np.array(json.dumps(header)))
    old = st.Result.load(f)
    assert old.data.shape == r.data.shape and not old.slip.any()
    np.testing.assert_array_equal(old.data[:, :cut], r.data[:, :cut])
    np.testing.assert_array_equal(old.velocity_estimate, r.velocity)  # estimates: the state


def test_an_unstable_engine_state_stops_the_run_and_writes_no_log(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo's default handler would write MUJOCO_LOG.TXT here
    s = _setup(final_time=0.5)
    # a huge torque pulse in the wheel frame: the engine's accelerations blow up
    s = dataclasses.replace(
        s,
        motor=None,
        plant=s.plant.model_copy(update={"timestep": 0.01, "contact_timeconst": 0.02}),
        period=0.01,
        disturbance=st.Disturbance(
            frame="wheel",
            pulses=(st.Pulse(start=0.1, width=0.1, channel="right", amplitude=1e12),),
        ),
    )
    with pytest.warns(RuntimeWarning, match="MuJoCo: "):
        r = st.simulate(s)
    assert r.status == "diverged" and r.t_stop == pytest.approx(0.1)
    assert r.meta["diverged_reason"].startswith("the engine found its state unstable")
    assert list(tmp_path.iterdir()) == []

"""Property-based tests (hypothesis): finite bounded torques, energy, determinism, round trip.

Each property runs 200 examples over random valid robots, gains, initial poses and references;
runs are kept to 20-50 control steps so the whole file takes seconds (the kernels are compiled
once per process).
"""

import math

import numpy as np
from hypothesis import assume, event, given, settings
from hypothesis import strategies as st

from smctrack import (
    CONTROLLERS,
    KinematicGains,
    RobotParams,
    Setup,
    Sinusoid,
    TrackingController,
    Uncertainty,
    dump_scenario,
    kinetic_energy,
    loads_scenario,
    reference_robot,
    rk4_plant,
    simulate,
)
from smctrack.studies.scenario import Scenario

PROPERTY = settings(max_examples=200, deadline=None)

#: positive odd (p, q) with 1 < p/q < 2
ODD_PAIRS = [(p, q) for q in range(1, 16, 2) for p in range(q + 2, 2 * q, 2)]


def fl(lo, hi):
    return st.floats(min_value=lo, max_value=hi, allow_nan=False, allow_infinity=False)


robots = st.builds(
    RobotParams,
    b=fl(0.1, 2.0),
    d=fl(0.05, 1.0),
    r=fl(0.05, 0.5),
    m_c=fl(1.0, 100.0),
    m_w=fl(0.0, 5.0),
    I_c=fl(0.1, 50.0),
    I_w=fl(0.0, 0.1),
    I_m=fl(0.0, 0.05),
)
uncertainties = st.builds(
    Uncertainty,
    m_c=fl(0.5, 2.0),
    m_w=fl(0.5, 2.0),
    I_c=fl(0.5, 2.0),
    I_w=fl(0.5, 2.0),
    I_m=fl(0.5, 2.0),
)
references = st.builds(
    Sinusoid,
    a=fl(0.05, 1.0),
    x0=fl(-2.0, 2.0),
    y0=fl(-2.0, 2.0),
    amplitude=fl(0.0, 1.0),
    omega=fl(0.0, 2.0),
)
kinematics = st.builds(
    KinematicGains,
    k1=fl(0.01, 5.0),
    k2=fl(0.01, 5.0),
    adaptation_gain=fl(0.0, 5.0),
    dhat0=fl(-1.0, 1.0),
)
poses = st.tuples(fl(-3.0, 3.0), fl(-3.0, 3.0), fl(-math.pi, math.pi), fl(-1.0, 1.0), fl(-1.0, 1.0))
limits = st.one_of(st.none(), fl(0.5, 200.0))


def _forward_reference(ref, t, d):
    """The reference robot, or skip the example when the path would need it to reverse."""
    try:
        return reference_robot(ref, t, d=d)
    except ValueError as exc:
        assume("reverse" not in str(exc))
        raise


@st.composite
def gains(draw):
    """Gains shared by every law, plus the extra ones of NFTSM and T-NTSM."""
    p, q = draw(st.sampled_from(ODD_PAIRS))
    common = dict(
        eta=draw(fl(0.1, 100.0)),
        kappa=draw(fl(0.0, 100.0)),
        lam=draw(fl(0.1, 50.0)),
        p=p,
        q=q,
        switching=draw(st.sampled_from(["sign", "sat", "tanh"])),
        boundary_layer=draw(fl(0.01, 5.0)),
    )
    extra = {
        "nftsm": dict(mu=draw(fl(0.0, 50.0)), gamma=p / q + draw(fl(0.05, 2.0))),
        "tntsm": dict(theta=draw(fl(0.1, 50.0)), singular_floor=draw(fl(1e-6, 1e-1))),
    }
    baseline = {
        "ctc": dict(kp=draw(fl(0.1, 400.0)), kd=draw(fl(0.1, 50.0))),
        "lsmc": dict(
            c=draw(fl(0.1, 20.0)),
            eta=common["eta"],
            kappa=common["kappa"],
            switching=common["switching"],
            boundary_layer=common["boundary_layer"],
        ),
        "sta": dict(c=draw(fl(0.1, 20.0)), k1=draw(fl(0.1, 20.0)), k2=draw(fl(0.1, 50.0))),
        "kinematic": {},
    }
    return {
        name: spec.params(**baseline[name])
        if name in baseline
        else spec.params(**common, **extra.get(name, {}))
        for name, spec in CONTROLLERS.items()
    }


# --------------------------------------------------------------------------------------------
# one control step, any state


@PROPERTY
@given(
    robot=robots,
    kin=kinematics,
    ctrl=gains(),
    ref=references,
    pose=poses,
    eps1=st.tuples(fl(-5.0, 5.0), fl(-5.0, 5.0)),
    t=fl(0.0, 3.0),
    limit=limits,
    first=st.booleans(),
    exact=st.booleans(),
)
def test_every_controller_step_gives_finite_torques_within_limits(
    robot, kin, ctrl, ref, pose, eps1, t, limit, first, exact
):
    """TrackingController.step: finite torques for any valid input; |tau| <= limit when set.

    ``exact`` puts the plant on the reference velocity's command so that eps2 = 0 exactly in the
    first channel computations' fractional powers (the singular points of the laws)."""
    tt = np.array([0.0, max(t, 1e-3)])
    row = _forward_reference(ref, tt, robot.d).data[1]
    x, y, phi, u, w = pose
    for name, params in ctrl.items():
        c = TrackingController(params, kin, robot, period=1e-3, torque_limit=limit)
        state = c.init()
        state[0], state[1] = eps1
        state[7] = 1.0 if first else 0.0
        meas = np.array([x, y, phi, u, w])
        if exact:  # measured velocity = commanded velocity -> eps2 = (0, 0) exactly
            out0, _ = c.step(t, row, meas, (0.0, 0.0), state)
            meas[3:5] = out0["vd"]
        cs, sn = math.cos(meas[2]), math.sin(meas[2])
        xy_dot = (meas[3] * cs - robot.d * meas[4] * sn, meas[3] * sn + robot.d * meas[4] * cs)
        out, nxt = c.step(t, row, meas, xy_dot, state)
        assert np.all(np.isfinite(out["tau"])), (name, out)
        assert np.all(np.isfinite(nxt)), name
        if limit is not None:
            assert np.all(np.abs(out["tau"]) <= limit), (name, out["tau"], limit)


# --------------------------------------------------------------------------------------------
# short closed-loop runs


@PROPERTY
@given(
    robot=robots,
    unc=uncertainties,
    kin=kinematics,
    ctrl=gains(),
    ref=references,
    pose=poses,
    limit=limits,
    steps=st.integers(20, 50),
)
def test_every_controller_short_run_is_finite_and_within_limits(
    robot, unc, kin, ctrl, ref, pose, limit, steps
):
    h = 1e-3
    t = np.arange(steps + 1) * h
    samples = _forward_reference(ref, t, robot.d)
    for name, params in ctrl.items():
        setup = Setup(
            controller=params,
            robot=robot,
            uncertainty=unc,
            reference=samples,
            kinematic=kin,
            initial=pose,
            period=h,
            final_time=steps * h,
            torque_limit=limit,
        )
        r = simulate(setup, reference=samples)
        event(r.status)
        # applied torques never exceed the limit, whatever happens (the kinematic-only baseline
        # has no actuator: it reports the ideal torque its imposed velocity would need)
        if limit is not None and name != "kinematic":
            assert np.all(np.abs(r.torque) <= limit), (name, r.torque)
            sat = r.meta["saturated_fraction"]
            assert (sat > 0) == bool(np.any(np.abs(r.torque_cmd) > limit))
        if r.status == "diverged":
            # allowed: random gains include sampled loops that are unstable at h (e.g. with the
            # true mass half the nominal one, or T-NTSM's singular term near its floor); the run
            # stops with its time, and every sample before the stop is finite
            assert r.t_stop is not None and r.t_stop == r.t[-1] < steps * h
            assert np.all(np.isfinite(r.data[:-1]))
            continue
        assert r.status in ("ok", "saturated") and r.t_stop is None and r.n == steps + 1
        assert np.all(np.isfinite(r.torque)), name
        assert np.all(np.isfinite(r.data)), name


@PROPERTY
@given(
    robot=robots,
    unc=uncertainties,
    kin=kinematics,
    ctrl=gains(),
    ref=references,
    pose=poses,
    limit=limits,
    steps=st.integers(20, 50),
)
def test_same_inputs_give_bit_identical_runs(robot, unc, kin, ctrl, ref, pose, limit, steps):
    name = sorted(ctrl)[steps % len(ctrl)]
    setup = Setup(
        controller=ctrl[name],
        robot=robot,
        uncertainty=unc,
        reference=ref,
        kinematic=kin,
        initial=pose,
        period=1e-3,
        final_time=steps * 1e-3,
        torque_limit=limit,
    )
    a, b = simulate(setup), simulate(setup)
    assert a.status == b.status and a.t_stop == b.t_stop
    assert np.array_equal(a.data, b.data, equal_nan=True)
    assert np.array_equal(a.ref, b.ref)
    assert a.data.tobytes() == b.data.tobytes()


# --------------------------------------------------------------------------------------------
# plant


@PROPERTY
@given(
    robot=robots,
    pose=poses,
    v=st.tuples(fl(-2.0, 2.0), fl(-3.0, 3.0)),
    steps=st.integers(20, 50),
    substeps=st.integers(1, 4),
)
def test_energy_is_conserved_with_zero_input(robot, pose, v, steps, substeps):
    X0 = np.array([*pose[:3], *v])
    e0 = float(kinetic_energy(X0, robot))
    assume(e0 > 1e-6)
    t = np.arange(steps + 1) * 1e-3
    X = rk4_plant(X0, np.zeros((steps, 2)), t, robot, substeps=substeps)
    e = kinetic_energy(X, robot)
    assert np.all(np.isfinite(X))
    assert np.max(np.abs(e / e0 - 1.0)) < 1e-10
    # the check can fail: a torque pair that pushes forward changes the energy
    Xf = rk4_plant(X0, np.full((steps, 2), 5.0), t, robot, substeps=substeps)
    assert abs(kinetic_energy(Xf[-1], robot) - e0) > 1e-6 * e0


# --------------------------------------------------------------------------------------------
# scenario files

labels = st.text(min_size=1, max_size=12)
#: controller labels and scenario names become file names (scenario.check_name); lower case, so
#: that two labels never differ only in case
names = st.from_regex(r"[a-z0-9][a-z0-9_-]{0,11}", fullmatch=True)
free_text = st.text(max_size=40)


@st.composite
def scenario_dicts(draw):
    """Random valid scenario data (every table drawn, wide float ranges)."""
    period = draw(st.sampled_from([1e-4, 5e-4, 1e-3, 2e-3, 0.01, 0.05])) * draw(
        st.sampled_from([1.0, 1.5, 3.0])
    )
    n = draw(st.integers(1, 10_000))
    frame = draw(st.sampled_from(["reduced", "wheel"]))
    chans = ("u", "w") if frame == "reduced" else ("right", "left")
    pulse = st.fixed_dictionaries(
        {
            "start": fl(-1e6, 1e6),
            "width": fl(0.0, 1e6),
            "channel": st.sampled_from(chans),
            "amplitude": fl(-1e6, 1e6),
        }
    )
    kinds = st.sampled_from(sorted(CONTROLLERS))
    ctrls = draw(st.dictionaries(names, st.tuples(kinds, gains()), min_size=1, max_size=3))
    lo = draw(st.one_of(st.none(), fl(-10.0, 0.0)))
    hi = draw(st.one_of(st.none(), fl(0.0, 10.0)))
    return {
        "name": draw(names),
        "description": draw(free_text),
        "final_time": n * period,
        "robot": draw(robots).model_dump(),
        "uncertainty": draw(uncertainties).model_dump(),
        "initial": dict(
            zip("x y phi u w".split(), draw(st.tuples(*[fl(-1e3, 1e3)] * 5)), strict=True)
        ),
        "reference": {**draw(references).model_dump(), "a": draw(fl(1e-3, 0.05))},
        "kinematic": {
            **draw(kinematics).model_dump(),
            "dhat0": 0.0,
            "dhat_min": lo,
            "dhat_max": hi,
        },
        "disturbance": {"frame": frame, "pulses": draw(st.lists(pulse, max_size=3))},
        "control": {
            "period": period,
            "substeps": draw(st.integers(1, 10)),
            "torque_limit": draw(st.one_of(st.none(), fl(1e-3, 1e6))),
            "state_bound": draw(fl(1e4, 1e12)),
        },
        "controllers": {lab: g[kind].model_dump() for lab, (kind, g) in ctrls.items()},
        "assumptions": draw(st.dictionaries(labels, free_text, max_size=3)),
    }


@PROPERTY
@given(data=scenario_dicts())
def test_scenario_write_then_read_is_identity(data):
    data = {
        k: (
            {kk: vv for kk, vv in v.items() if vv is not None}
            if k in ("kinematic", "control")
            else v
        )
        for k, v in data.items()
    }
    sc = Scenario.model_validate(data)
    text = dump_scenario(sc)
    again = loads_scenario(text)
    assert again == sc
    assert dump_scenario(again) == text

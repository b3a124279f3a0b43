"""Dynamic laws: contract over the registry, surfaces, errata forms, switching."""

import dataclasses
import math

import numpy as np
import pytest
from _helpers import PAPER_UNCERTAINTY

from smctrack import CONTROLLERS, NFTSMParams, NTSMParams, TNTSMParams, simulate
from smctrack.control.smc import surface_and_term


def _sig(x, a):
    """sig^a(x) = |x|^a sign(x)."""
    return math.copysign(abs(x) ** a, x) if x != 0.0 else 0.0


@pytest.fixture(params=sorted(CONTROLLERS))
def spec(request):
    return CONTROLLERS[request.param]


def _with_controller(setup, params):
    return setup.__class__(**{**setup.__dict__, "controller": params, "label": params.kind})


def test_contract_every_registered_controller(spec, paper):
    """Defaults validate, cite a source, run the paper task briefly with finite torques, and
    are selectable by name in a scenario file."""
    p = spec.params()
    assert p.kind == spec.name and spec.equations and spec.title
    setup = _with_controller(paper.with_changes(final_time=2.0).setups(["ntsm"])[0], p)
    r = simulate(setup)
    assert r.ok and np.all(np.isfinite(r.torque))
    assert r.controller == spec.name
    from smctrack import loads_scenario

    sc = loads_scenario(f'name = "x"\n[controllers.{spec.name}]\n')
    assert sc.controllers[spec.name] == p


def test_each_law_drives_s_to_zero_on_nominal_plant(spec, paper):
    """Nominal plant, no disturbance, boundary layer: |s| collapses from its initial value."""
    sc = paper.with_changes(
        final_time=3.0,
        uncertainty={k: 1.0 for k in ("m_c", "m_w", "I_c", "I_w", "I_m")},
        disturbance={"pulses": []},
    )
    fields = spec.params.model_fields
    kw = {"switching": "sat", "boundary_layer": 1.0} if "switching" in fields else {}
    r = simulate(_with_controller(sc.setups(["ntsm"])[0], spec.params(**kw)))
    s = np.abs(r.surface)
    tail = s[r.t > 2.0]
    assert np.max(tail) < 1e-4
    # and the run had something to converge from (T-NTSM starts on its surface; the
    # kinematic-only baseline has no surface)
    if spec.name not in ("tntsm", "kinematic"):
        assert np.max(s[0]) > 0.2


def test_tntsm_starts_on_its_surface(paper):
    r = simulate(paper.with_changes(final_time=0.1).setups(["tntsm"])[0])
    assert np.max(np.abs(r.surface[0])) == 0.0
    r_n = simulate(paper.with_changes(final_time=0.1).setups(["ntsm"])[0])
    assert np.max(np.abs(r_n.surface[0])) > 1.0


def test_ntsm_term_is_consistent_form():
    """accel = sig^(2-a)(eps2)/(lam a) + eta s + kappa sign(s), s = eps1 + lam sig^a(eps2)."""
    p = NTSMParams()
    a = p.alpha
    for eps1, eps2 in [(0.01, 0.2), (-0.3, 0.05), (0.02, -0.1)]:
        s, acc = surface_and_term(p, 0.0, eps1, eps2)
        s_ref = eps1 + p.lam * abs(eps2) ** a * math.copysign(1, eps2)
        acc_ref = (
            abs(eps2) ** (2 - a) * math.copysign(1, eps2) / (p.lam * a)
            + p.eta * s_ref
            + p.kappa * math.copysign(1, s_ref)
        )
        assert s == pytest.approx(s_ref) and acc == pytest.approx(acc_ref)


def test_nominal_closed_loop_surface_derivative_matches_design():
    """On the nominal plant, s' = lam a |eps2|^(a-1) (-eta s - kappa sw(s)) (continuous time).

    Checked on the NFTSM law by differentiating the surface along the ideal error dynamics
    eps2' = -accel, eps1' = eps2."""
    p = NFTSMParams(switching="tanh", boundary_layer=0.5)
    a = p.alpha
    for eps1, eps2 in [(0.01, 0.2), (-0.03, 0.05), (0.02, -0.1)]:
        s, acc = surface_and_term(p, 0.0, eps1, eps2)
        h = 1e-7
        s_next, _ = surface_and_term(p, 0.0, eps1 + h * eps2, eps2 - h * acc)
        ds = (s_next - s) / h
        pred = p.lam * a * abs(eps2) ** (a - 1) * (-p.eta * s - p.kappa * math.tanh(s / 0.5))
        assert ds == pytest.approx(pred, rel=1e-4)


def test_tntsm_surface_derivative_matches_design():
    p = TNTSMParams(switching="sat", boundary_layer=0.5)
    a, th = p.alpha, p.theta
    s0 = 0.7
    for t, eps1, eps2 in [(0.05, 0.01, 0.2), (0.1, -0.03, 0.05)]:
        s, acc = surface_and_term(p, t, eps1, eps2, s0)
        h = 1e-7
        s_next, _ = surface_and_term(p, t + h, eps1 + h * eps2, eps2 - h * acc, s0)
        ds = (s_next - s) / h
        pred = p.lam * a * abs(eps2) ** (a - 1) * (-p.eta * s - p.kappa * max(-1, min(1, s / 0.5)))
        assert ds == pytest.approx(pred, rel=1e-4)
        assert s == pytest.approx(eps1 + p.lam * eps2**a - math.exp(-th * t) * s0)
    # without s0 (default 0) the surface is the time-invariant NTSM one
    s, _ = surface_and_term(p, 0.1, 0.02, -0.1)
    assert s == pytest.approx(0.02 + p.lam * _sig(-0.1, a), rel=1e-12)


@pytest.mark.parametrize("params", [NTSMParams(), NFTSMParams(), TNTSMParams()])
def test_laws_are_finite_at_zero_error(params):
    for t in (0.0, 0.05, 5.0):
        s, acc = surface_and_term(params, t, 0.0, 0.0, 0.5)
        assert math.isfinite(s) and math.isfinite(acc)


def test_tntsm_singular_term_is_floored():
    p = TNTSMParams(singular_floor=1e-3)
    _, a0 = surface_and_term(p, 0.0, 0.0, 0.0, 1.0)
    _, a_tiny = surface_and_term(p, 0.0, 0.0, 1e-12, 1.0)
    bound = p.theta * 1.0 * (1e-3) ** (1 - p.alpha) / (p.lam * p.alpha)
    assert a0 - p.eta * (-1.0) - p.kappa * (-1.0) == pytest.approx(bound)
    assert abs(a_tiny) < 1e4


def test_switching_functions():
    p_sign, p_sat = (
        NTSMParams(eta=1e-9, kappa=1.0),
        NTSMParams(eta=1e-9, kappa=1.0, switching="sat", boundary_layer=2.0),
    )
    p_tanh = NTSMParams(eta=1e-9, kappa=1.0, switching="tanh", boundary_layer=2.0)
    # eps2 = 0 -> accel is eta s + kappa sw(s) with s = eps1
    assert surface_and_term(p_sign, 0, 0.5, 0.0)[1] == pytest.approx(1.0)
    assert surface_and_term(p_sat, 0, 0.5, 0.0)[1] == pytest.approx(0.25)
    assert surface_and_term(p_sat, 0, 5.0, 0.0)[1] == pytest.approx(1.0)
    assert surface_and_term(p_tanh, 0, 0.5, 0.0)[1] == pytest.approx(math.tanh(0.25))
    assert surface_and_term(p_sign, 0, 0.0, 0.0)[1] == 0.0
    # sign is +-1 inside the (unused) boundary layer too; sat there is linear
    assert surface_and_term(p_sign, 0, 0.01, 0.0)[1] == pytest.approx(1.0)
    assert surface_and_term(p_sign, 0, -0.01, 0.0)[1] == pytest.approx(-1.0)


@pytest.mark.parametrize(
    "kw,msg",
    [
        ({"p": 6}, "odd"),
        ({"p": 8}, "odd"),
        ({"p": 7, "q": 4}, "odd"),
        ({"p": 11, "q": 5}, "1 < p/q < 2"),
        ({"p": 5, "q": 5}, "1 < p/q < 2"),
        ({"eta": 0}, "greater"),
    ],
)
def test_gain_validation(kw, msg):
    with pytest.raises(ValueError, match=msg):
        NTSMParams(**kw)


@pytest.mark.parametrize("p,q", [(9, 5), (5, 3), (11, 7), (13, 9), (15, 13)])
def test_every_odd_ratio_in_1_2_is_accepted(p, q):
    assert NTSMParams(p=p, q=q).alpha == p / q


@pytest.mark.parametrize("gamma", [1.2, 1.4])
def test_nftsm_gamma_must_exceed_p_over_q(gamma):
    """gamma > p/q strictly (p/q = 7/5 = 1.4 by default); just above it is accepted."""
    with pytest.raises(ValueError, match="gamma"):
        NFTSMParams(gamma=gamma)
    assert NFTSMParams(gamma=1.4 + 1e-9).gamma > 1.4


def test_paper_uncertainty_changes_the_plant(paper):
    """The paper's +20 % on every mass and inertia scales the true plant's Mbar by exactly 1.2
    (Mbar and Ibar are linear in them), and the closed loop then differs from the nominal one."""
    from smctrack import Uncertainty

    assert paper.uncertainty == PAPER_UNCERTAINTY
    setup = paper.with_changes(final_time=0.5).setups(["ntsm"])[0]
    nom, true = setup.robot, setup.true_robot
    for k in ("m_c", "m_w", "I_c", "I_w", "I_m"):
        assert getattr(true, k) == pytest.approx(1.2 * getattr(nom, k), rel=1e-15)
    np.testing.assert_allclose(true.M, 1.2 * nom.M, rtol=1e-14)
    assert (true.d, true.r, true.b) == (nom.d, nom.r, nom.b)
    perturbed = simulate(setup)
    nominal = simulate(dataclasses.replace(setup, uncertainty=Uncertainty()))
    assert np.max(np.abs(perturbed.torque - nominal.torque)) > 1.0  # N m
    assert not np.array_equal(perturbed.pose, nominal.pose)


def test_nftsm_surface_and_term_are_equations_24_25():
    """NFTSM: s = eps1 + mu sig^gamma(eps1) + lam sig^a(eps2) (24) and
    accel = (1 + mu gamma |eps1|^(gamma-1)) sig^(2-a)(eps2) / (lam a) + eta s + kappa sw(s) (25),
    in closed form; the fast term makes it differ from NTSM at the same gains."""
    p = NFTSMParams(mu=3.0, gamma=2.1, switching="tanh", boundary_layer=0.5)
    a, g = p.alpha, p.gamma
    for eps1, eps2 in [(0.4, 0.2), (-0.3, 0.05), (0.7, -0.1), (-0.2, 0.0)]:
        s, acc = surface_and_term(p, 0.0, eps1, eps2)
        s_ref = eps1 + p.mu * _sig(eps1, g) + p.lam * _sig(eps2, a)
        acc_ref = (
            (1 + p.mu * g * abs(eps1) ** (g - 1)) * _sig(eps2, 2 - a) / (p.lam * a)
            + p.eta * s_ref
            + p.kappa * math.tanh(s_ref / 0.5)
        )
        assert s == pytest.approx(s_ref, rel=1e-12) and acc == pytest.approx(acc_ref, rel=1e-12)
        ntsm = NTSMParams(**p.model_dump(exclude={"kind", "mu", "gamma"}))
        assert abs(surface_and_term(ntsm, 0.0, eps1, eps2)[0] - s) > 1e-3


def _law_accel(params, t, eps1, eps2, s0, z, h):
    """(s, accel, z_next) of one channel from the laws' formulas (smc.py docstrings)."""
    sgn = float(np.sign(eps2 + getattr(params, "c", 0.0) * eps1))
    if params.kind in ("ntsm", "nftsm", "tntsm"):
        s, acc = surface_and_term(params, t, eps1, eps2, s0)
        return s, acc, z
    if params.kind == "ctc":
        return (eps2 + params.kp / params.kd * eps1, params.kd * eps2 + params.kp * eps1, z)
    if params.kind == "lsmc":
        s = eps2 + params.c * eps1
        sat = min(1.0, max(-1.0, s / params.boundary_layer))
        return s, params.c * eps2 + params.eta * s + params.kappa * sat, z
    if params.kind == "sta":
        s = eps2 + params.c * eps1
        return (
            s,
            params.c * eps2 + params.k1 * math.sqrt(abs(s)) * sgn + z,
            z + h * params.k2 * sgn,
        )
    return 0.0, 0.0, z  # kinematic only: no dynamic law


@pytest.mark.parametrize("exact", [False, True], ids=["V_off_V_d", "V_eq_V_d"])
def test_controller_step_applies_the_law(spec, exact):
    """One TrackingController step against the closed form of the loop: eps2 = V_d - V,
    taubar = Mbar0 (V_d' + accel) + Cbar0(w) V, tau = Bbar0^-1 taubar, and the next controller
    state eps1 + h eps2, dhat + h dhat', s0 kept, z advanced.  ``V_eq_V_d`` puts the robot at
    V = V_d exactly (eps2 = 0: T-NTSM's floored singular factor, super-twisting at s = 0)."""
    from smctrack import KinematicGains, RobotParams, Sinusoid, TrackingController
    from smctrack.control.kinematic import kinematic_law
    from smctrack.model.reference import reference_robot

    params = spec.params()
    gains = KinematicGains(k1=0.7, k2=1.1, adaptation_gain=2.0, dhat0=0.1)
    nominal, h = RobotParams(m_c=25.0, I_c=12.0), 2e-3
    ref = reference_robot(Sinusoid(), np.linspace(0.0, 1.0, 201), nominal.d).data[150]
    X = np.array([0.2, 0.5, 0.4, 0.3, -0.2])
    xy_dot = (0.25, 0.1)
    eps1 = (0.0, 0.0) if exact else (0.03, -0.02)
    cstate = np.array([*eps1, 0.15, 0.4, -0.3, 0.5, -0.25, 0.0])  # not the first step
    kin = kinematic_law(ref, X, *xy_dot, cstate[2], gains)
    if exact:
        X[3:] = kin["vd"]
        kin = kinematic_law(ref, X, *xy_dot, cstate[2], gains)
    eps2 = kin["vd"] - X[3:]
    t = 0.05
    law = [
        _law_accel(params, t, eps1[i], eps2[i], cstate[3 + i], cstate[5 + i], h) for i in range(2)
    ]
    accel = np.array([law[0][1], law[1][1]])
    V = X[3:]
    taubar = nominal.M @ (kin["vd_dot"] + accel) + nominal.C(V[1]) @ V
    ctrl = TrackingController(params, gains, nominal, h)
    out, nxt = ctrl.step(t, ref, X, xy_dot, cstate)
    np.testing.assert_allclose(
        out["tau"], np.linalg.solve(nominal.B, taubar), rtol=1e-10, atol=1e-9
    )
    np.testing.assert_allclose(out["s"], [law[0][0], law[1][0]], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(nxt[:2], np.array(eps1) + h * eps2, rtol=1e-14, atol=1e-15)
    assert nxt[2] == pytest.approx(cstate[2] + h * kin["dhat_dot"], rel=1e-14)
    np.testing.assert_array_equal(nxt[3:5], cstate[3:5])
    np.testing.assert_allclose(nxt[5:7], [law[0][2], law[1][2]], rtol=1e-14)
    if exact and spec.name == "tntsm":  # eps2 = 0 < delta: the floor is what acts
        assert abs(accel[0] - params.eta * law[0][0] - params.kappa * np.sign(law[0][0])) > 1.0
    # the first step sets s0 by eq. (33) (T-NTSM starts on its surface) and applies the law
    first = cstate.copy()
    first[7] = 1.0
    out, nxt = ctrl.step(0.0, ref, X, xy_dot, first)
    if spec.name == "tntsm":
        s0 = [eps1[i] + params.lam * _sig(eps2[i], params.alpha) for i in range(2)]
        np.testing.assert_allclose(nxt[3:5], s0, rtol=1e-13)
    s0 = nxt[3:5]  # the stored s0 (to the bit: the switching function sees s = 0 exactly)
    law = [_law_accel(params, 0.0, eps1[i], eps2[i], s0[i], first[5 + i], h) for i in range(2)]
    taubar = nominal.M @ (kin["vd_dot"] + [law[0][1], law[1][1]]) + nominal.C(V[1]) @ V
    np.testing.assert_allclose(
        out["tau"], np.linalg.solve(nominal.B, taubar), rtol=1e-10, atol=1e-9
    )
    np.testing.assert_allclose(out["s"], [law[0][0], law[1][0]], rtol=1e-12, atol=1e-15)
    if spec.name == "tntsm":
        np.testing.assert_array_equal(out["s"], 0.0)

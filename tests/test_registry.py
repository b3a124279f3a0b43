"""Adding a control law touches one place: a law defined in this file only, registered through
the public API, runs through a scenario file, ``simulate`` (compiled and plain),
``simulate_batch`` (both layouts), ``compare``, ``sweep``, ``tune``, the Gym environment, the
``TrackingController`` and the MuJoCo plant.

The law is CONTRIBUTING.md's example: PD on the integrated velocity error, accel = kp eps1 +
kd eps2, reported surface s = eps2 + (kp / kd) eps1 -- the computed-torque law (``ctc``) written
anew, so every result must equal CTC's with the same kp, kd, and another gain must change them
(the law's own channel ran, not the built-in dispatch).  Its gain vector has 2 entries, shorter
than the built-in laws' 16, and it declares no ``TUNABLE``: tune searches its fields' bounds.  A
second law with 17 gains (longer than the built-in vector) checks that no packer assumes 16.
"""

from __future__ import annotations

import dataclasses
import math
import re
from typing import Literal

import numpy as np
import pytest
from numba import njit
from pydantic import BaseModel, ConfigDict, Field

import smctrack as st
from smctrack.control.registry import LAWS, ControllerSpec, Tunable
from smctrack.control.smc import N_GAINS
from smctrack.engine.batch import batch_arrays
from smctrack.engine.simulate import _closed_loop
from smctrack.engine.soa import _soa_block
from smctrack.kernel.jitcache import needs_compile
from smctrack.model.reference import Curve
from smctrack.studies.precompile import COMPILE_SECONDS, compile_estimate


class PDParams(st.LawParams):  # CONTRIBUTING.md's example law, as written there
    """PD on the integrated velocity error: accel = kp eps1 + kd eps2."""

    kind: Literal["pd"] = "pd"
    kp: float = Field(100.0, gt=0, allow_inf_nan=False)
    kd: float = Field(20.0, gt=0, allow_inf_nan=False)

    def as_array(self) -> np.ndarray:
        return np.array([self.kp, self.kd])


@njit
def pd_channel(g, t, h, eps1, eps2, s0, z):
    """One channel (u or w): returns (surface s, accel, next per-channel state z)."""
    return eps2 + (g[0] / g[1]) * eps1, g[0] * eps1 + g[1] * eps2, z


N_LONG = 17  # one more than the built-in laws' gain vector


class LongPDParams(st.LawParams):
    """The same PD law with a 17-entry gain vector (kd last)."""

    kind: Literal["pd17"] = "pd17"
    kp: float = Field(100.0, gt=0, allow_inf_nan=False)
    kd: float = Field(20.0, gt=0, allow_inf_nan=False)

    def as_array(self) -> np.ndarray:
        g = np.zeros(N_LONG)
        g[0], g[N_LONG - 1] = self.kp, self.kd
        return g


@njit
def long_pd_channel(g, t, h, eps1, eps2, s0, z):
    kp, kd = g[0], g[N_LONG - 1]
    return eps2 + (kp / kd) * eps1, kd * eps2 + kp * eps1, z


SCENARIO = """
name = "pd_vs_ctc"
final_time = 3.0

[controllers.pd]
kp = 100.0
kd = 20.0

[controllers.ctc]
kp = 100.0
kd = 20.0

[controllers.pd_soft]
kind = "pd"
kp = 40.0
kd = 20.0

[trajectories.circle]
radius = 1.0

[compare]
trajectories = ["reference", "circle"]
"""


@pytest.fixture(scope="module")
def pd_law():
    spec = st.register_law(PDParams, pd_channel, title="PD", equations="test law", color="#000")
    try:
        yield spec
    finally:
        st.unregister_law("pd")


@pytest.fixture(scope="module")
def scenario_file(tmp_path_factory, pd_law):
    path = tmp_path_factory.mktemp("pd") / "pd.toml"
    path.write_text(SCENARIO, encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def setups(scenario_file):
    return {s.label: s for s in st.load_scenario(scenario_file).setups()}


def test_the_registry_derives_schema_titles_and_colours(pd_law, scenario_file):
    from smctrack.output.plots import palette, title_of

    assert pd_law.code not in {s.code for s in st.CONTROLLERS.values() if s.builtin}
    assert st.CONTROLLERS["pd"] is pd_law and not pd_law.builtin
    sc = st.load_scenario(scenario_file)
    assert isinstance(sc.controllers["pd"], PDParams)
    assert sc.controllers["pd_soft"] == PDParams(kp=40.0)
    assert title_of("pd") == "PD" and palette(["ctc", "pd"])["pd"] == "#000"
    assert "| `pd` | `PDParams` | PD | test law |" in st.CONTROLLERS.markdown_table()
    with pytest.raises(st.ScenarioError, match=r"kp: must be a finite number > 0"):
        st.loads_scenario(SCENARIO.replace("kp = 40.0", "kp = -1.0"))


def test_simulate_compiled_and_plain_equal_the_same_law_built_in(setups):
    pd, ctc, soft = setups["pd"], setups["ctc"], setups["pd_soft"]
    r_pd, r_ctc = st.simulate(pd), st.simulate(ctc)
    assert r_pd.ok and r_pd.controller == "pd"
    np.testing.assert_allclose(r_pd.data, r_ctc.data, rtol=0, atol=1e-12)
    r_soft = st.simulate(soft)
    assert np.max(np.abs(r_soft["e2"] - r_pd["e2"])) > 1e-3  # another gain, another run
    short = {k: dataclasses.replace(v, final_time=0.05) for k, v in setups.items()}
    p_pd = st.simulate(short["pd"], backend="python")
    p_ctc = st.simulate(short["ctc"], backend="python")
    np.testing.assert_allclose(p_pd.data, p_ctc.data, rtol=0, atol=1e-12)
    np.testing.assert_allclose(p_pd.data, st.simulate(short["pd"]).data, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="own channel"):
        st.simulate(short["pd"], backend="python", channel_law=lambda *a: (0.0, 0.0, 0.0))


@pytest.mark.parametrize("layout", ["soa", "per-run"])
def test_simulate_batch_equals_the_same_law_built_in(setups, layout):
    pd, ctc = setups["pd"], setups["ctc"]
    gains = (40.0, 100.0, 250.0)
    runs_pd = [dataclasses.replace(pd, controller=PDParams(kp=k)) for k in gains]
    runs_ctc = [dataclasses.replace(ctc, controller=st.CTCParams(kp=k)) for k in gains]
    m_pd, m_ctc = (
        st.simulate_batch(runs_pd, layout=layout),
        st.simulate_batch(runs_ctc, layout=layout),
    )
    for a, b in zip(m_pd, m_ctc, strict=True):
        assert a.keys() == b.keys()
        for k in a:
            if isinstance(a[k], str):
                assert a[k] == b[k]
            else:
                assert a[k] == pytest.approx(b[k], rel=1e-12, abs=1e-12), k
    assert m_pd[0]["iae_u"] != m_pd[2]["iae_u"]
    single = st.compute_metrics(st.simulate(runs_pd[1]))
    assert m_pd[1]["iae_u"] == pytest.approx(single["iae_u"], rel=1e-9)


def test_compare_ranks_the_registered_law_with_the_others(scenario_file):
    res = st.compare(scenario_file)
    frame = res.frame.set_index(["trajectory", "controller"])
    assert set(res.ranking.index) == {"pd", "ctc", "pd_soft"}
    for traj in ("reference", "circle"):
        for metric in st.METRIC_KEYS:
            a, b = frame.loc[(traj, "pd"), metric], frame.loc[(traj, "ctc"), metric]
            assert a == pytest.approx(b, rel=1e-12, abs=1e-12), (traj, metric)
    assert res.ranking.loc["pd", "score"] == res.ranking.loc["ctc", "score"]
    assert frame.loc[("reference", "pd_soft"), "iae_u"] != frame.loc[("reference", "pd"), "iae_u"]


def test_the_tracking_controller_runs_a_registered_law(pd_law):
    args = (st.KinematicGains(), st.RobotParams())
    ref = st.reference_robot(st.Sinusoid(), np.array([0.0, 1e-3]), d=0.3)
    outs = []
    for law in (PDParams(kp=70.0), st.CTCParams(kp=70.0)):
        ctrl = st.TrackingController(law, *args, period=1e-3)
        out, _ = ctrl.step(0.0, ref.data[0], [0.1, 0.0, 1.0, 0.05, 0.0], [0.0, 0.0], ctrl.init())
        outs.append(out["tau"].copy())
    np.testing.assert_array_equal(outs[0], outs[1])


def test_the_relinked_kernels_compile_in_memory_and_the_built_in_ones_stay_cached(setups, pd_law):
    """compile_estimate knows that a registered law's kernels are compiled in each process
    (numba cannot cache them on disk) and once only; the built-in ones keep loading."""
    sc = st.loads_scenario(SCENARIO.replace("final_time = 3.0", "final_time = 0.5"))
    st.simulate(setups["ctc"])
    assert not needs_compile(_closed_loop)
    st.simulate(setups["pd"])
    assert compile_estimate(sc) == 0.0
    fresh = ControllerSpec(
        "pd",
        PDParams,
        "PD",
        "",
        channel=pd_channel.py_func,  # same law, new kernels
    )
    LAWS.unregister("pd")
    try:
        LAWS.register(fresh)
        assert compile_estimate(sc) == COMPILE_SECONDS["closed_loop"]
    finally:
        LAWS.unregister("pd")
        LAWS.register(pd_law)


@pytest.mark.simd
def test_the_lane_loops_of_a_registered_law_are_vectorised(setups, pd_law):
    a = batch_arrays([setups["pd"]])
    st.simulate_batch([setups["pd"]])
    soa = st.CONTROLLERS["pd"].kernel(_soa_block)
    ir = soa.inspect_llvm(soa.signatures[0])
    assert len(re.findall(r"fmul <(\d+) x double>", ir)) > 100, "not vectorised"
    assert a["g"].shape == (1, 2)


def test_registration_is_checked_and_leaves_no_trace():
    class Bad(st.LawParams):
        kind: Literal["bad"] = "bad"

        def as_array(self):
            return np.zeros(1)

    with pytest.raises(ValueError, match="registered already"):
        st.register_law(st.CTCParams, pd_channel)
    with pytest.raises(ValueError, match='kind: Literal\\["other"\\]'):
        LAWS.register(ControllerSpec("other", Bad, "x", "", channel=pd_channel))
    with pytest.raises(ValueError, match="needs a channel"):
        LAWS.register(ControllerSpec("bad", Bad, "x", ""))
    with pytest.raises(ValueError, match="built-in"):
        st.unregister_law("ctc")

    class NoDefault(st.LawParams):
        kind: Literal["nodef"] = "nodef"
        k: float

        def as_array(self):
            return np.array([self.k])

    with pytest.raises(ValueError, match=r"NoDefault\(\) must build with its defaults"):
        st.register_law(NoDefault, pd_channel)  # its gain count is unknown
    assert "nodef" not in st.CONTROLLERS
    before = list(st.CONTROLLERS)
    with LAWS.registered(ControllerSpec("bad", Bad, "x", "", channel=pd_channel)):
        assert isinstance(st.loads_scenario(SCENARIO_BAD).controllers["b"], Bad)
    assert list(st.CONTROLLERS) == before
    with pytest.raises(st.ScenarioError, match="kind: must be one of"):
        st.loads_scenario(SCENARIO_BAD)


def test_the_spec_owns_its_gain_count_tunable_space_and_kernel(pd_law):
    ctc = st.CONTROLLERS["ctc"]
    assert pd_law.n_gains == 2 and ctc.n_gains == N_GAINS
    assert ctc.tunable == st.CTCParams.TUNABLE  # declared: as declared
    # declared nowhere: two decades either side of the default, above the bound gt=0
    assert pd_law.tunable == {"kp": Tunable(1.0, 1e4, "log"), "kd": Tunable(0.2, 2000.0, "log")}
    assert st.CONTROLLERS["kinematic"].tunable == {}
    assert ctc.kernel(_closed_loop) is _closed_loop
    relinked = pd_law.kernel(_closed_loop)
    assert relinked is not _closed_loop and pd_law.kernel(_closed_loop) is relinked


def test_a_search_space_from_field_bounds():
    from smctrack.control.registry import tunable_from_fields

    class P(st.LawParams):
        kind: Literal["p"] = "p"
        a: float = Field(0.5, gt=0, lt=1)  # both bounds: linear between them
        b: float = Field(3.0, ge=1.0)  # a floor only: log, 2 decades, not below the floor
        c: float = 2.0  # unbounded: not tuned
        n: int = Field(3, gt=0)  # not a float: not tuned
        off: float = Field(0.0, ge=0)  # default 0: no decades around it

        def as_array(self):
            return np.array([self.a])

    assert tunable_from_fields(P) == {
        "a": Tunable(0.0, 1.0, "linear"),
        "b": Tunable(1.0, 300.0, "log"),
    }


@pytest.fixture(scope="module")
def study(pd_law):
    """The test scenario over 0.5 s with a [sweep.vary] table and a tiny [tune] table."""
    return st.loads_scenario(SCENARIO).with_changes(
        final_time=0.5,
        sweep={"vary": {"uncertainty.m_c": {"dist": "uniform", "low": 0.8, "high": 1.4}}},
        tune={"draws": 2, "validation_draws": 1},
    )


def test_sweep_runs_the_registered_law_s_own_channel(study):
    pytest.importorskip("pandas")
    frame = st.sweep(study, runs=2, seed=3).frame
    rows = {c: frame[frame["controller"] == c].reset_index(drop=True) for c in frame["controller"]}
    assert len(rows["pd"]) == 2 and set(rows["pd"]["status"]) == {"ok"}
    for metric in st.METRIC_KEYS:
        a, b = rows["pd"][metric].to_numpy(), rows["ctc"][metric].to_numpy()
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12, err_msg=metric)
    assert np.all(rows["pd_soft"]["iae_u"].to_numpy() != rows["pd"]["iae_u"].to_numpy())
    assert rows["pd"]["iae_u"][0] != rows["pd"]["iae_u"][1]  # the draws differ


def test_tune_searches_a_law_without_tunable_over_its_field_bounds(study, monkeypatch, tmp_path):
    pytest.importorskip("optuna")
    pytest.importorskip("pandas")
    from smctrack.studies.tune import DrawSet, search_space

    monkeypatch.chdir(tmp_path)
    assert search_space(study, "pd") == st.CONTROLLERS["pd"].tunable
    res = st.tune(study, "pd", trials=2, draws=1)
    assert len(res.trials) == 2 and res.trials["score"].nunique() == 2  # the gains mattered
    best = res.scenario.controllers["pd"]
    assert isinstance(best, PDParams) and 1.0 <= best.kp <= 1e4 and 0.2 <= best.kd <= 2000.0
    # a tuning trial runs the law's own channel: CTC's rows with the same gains
    pd_draws, ctc_draws = DrawSet.build(study, "pd", 2, 0), DrawSet.build(study, "ctc", 2, 0)
    a = pd_draws.run(PDParams(kp=best.kp, kd=best.kd))
    np.testing.assert_allclose(a, ctc_draws.run(st.CTCParams(kp=best.kp, kd=best.kd)), 0, 1e-12)
    assert not np.array_equal(a, pd_draws.run(PDParams(kp=40.0)))


def _zero_residual_episode(env, seed=1):
    env.reset(seed=seed)
    while True:
        *_, terminated, truncated, _ = env.step(np.zeros(2, dtype=np.float32))
        if terminated or truncated:
            return env.episode_result()


def test_the_gym_env_runs_the_registered_law(study):
    pytest.importorskip("gymnasium")
    from smctrack.envs import PathTrackingEnv

    sc = study.with_changes(final_time=0.2)
    envs = {k: PathTrackingEnv(scenario=sc, action="residual", controller=k) for k in ("pd", "ctc")}
    got = {k: _zero_residual_episode(env) for k, env in envs.items()}
    np.testing.assert_allclose(got["pd"].data, got["ctc"].data, rtol=0, atol=1e-12)
    ref = st.simulate(envs["pd"].unwrapped.episode_setup)
    np.testing.assert_array_equal(got["pd"].data, ref.data)


def test_the_mujoco_plant_runs_the_registered_law(study):
    mujoco = pytest.importorskip("mujoco")
    from smctrack.engine.simulate_mujoco import _engine_library

    sc = study.with_changes(final_time=0.3, plant={"kind": "mujoco"})
    runs = {s.label: st.simulate(s) for s in sc.setups()}
    assert runs["pd"].meta["plant"]["kind"] == "mujoco" and runs["pd"].ok
    np.testing.assert_allclose(runs["pd"].data, runs["ctc"].data, rtol=0, atol=1e-12)
    assert np.max(np.abs(runs["pd_soft"]["e2"] - runs["pd"]["e2"])) > 1e-6
    if _engine_library(mujoco) is not None:  # the compiled loop, relinked to the law
        assert any(k[0] == "_mj_loop" for k in LAWS._entries["pd"].kernels)


def test_a_law_with_a_longer_gain_vector_than_the_built_in_one(setups):
    ctc = dataclasses.replace(setups["ctc"], final_time=0.5)
    with LAWS.registered(ControllerSpec("pd17", LongPDParams, "PD", "", channel=long_pd_channel)):
        assert st.CONTROLLERS["pd17"].n_gains == N_LONG
        long = dataclasses.replace(ctc, controller=LongPDParams(), label="pd17")
        np.testing.assert_allclose(st.simulate(long).data, st.simulate(ctc).data, 0, 1e-12)
        soft = (dataclasses.replace(long, controller=LongPDParams(kp=40.0)),)
        m_long = st.simulate_batch([long, *soft])
        m_ctc = st.simulate_batch([ctc, dataclasses.replace(ctc, controller=st.CTCParams(kp=40.0))])
        for a, b in zip(m_long, m_ctc, strict=True):
            assert a["iae_u"] == pytest.approx(b["iae_u"], rel=1e-12, abs=1e-12)
        assert m_long[0]["iae_u"] != m_long[1]["iae_u"]


SCENARIO_BAD = 'name = "b"\nfinal_time = 1.0\n[controllers.b]\nkind = "bad"\n'


class Ellipse(BaseModel, Curve):
    """Test trajectory: p = c + (a cos th, b sin th), th = phase + omega t (a = b: a circle)."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    kind: Literal["ellipse"] = "ellipse"
    cx: float = 0.3
    cy: float = 1.5
    a: float = Field(1.0, gt=0)
    b: float = Field(1.0, gt=0)
    omega: float = Field(0.2, gt=0)
    phase: float = -0.5 * math.pi

    def _th(self, t):
        return self.phase + self.omega * np.asarray(t, dtype=float)

    def position(self, t):
        th = self._th(t)
        return np.stack([self.cx + self.a * np.cos(th), self.cy + self.b * np.sin(th)], -1)

    def velocity(self, t):
        th = self._th(t)
        return np.stack(
            [-(self.a * self.omega) * np.sin(th), (self.b * self.omega) * np.cos(th)], -1
        )

    def acceleration(self, t):
        th = self._th(t)
        k = self.omega**2
        return np.stack([-(self.a * k) * np.cos(th), -(self.b * k) * np.sin(th)], -1)


TRAJ = """
name = "ellipse"
final_time = 2.0
[reference]
kind = "ellipse"
[trajectories.circle]
radius = 1.0
[trajectories.flat]
kind = "ellipse"
b = 0.6
[controllers.ntsm]
"""


def test_a_registered_trajectory_runs_through_a_scenario_and_compare():
    st.register_trajectory(Ellipse)
    try:
        sc = st.loads_scenario(TRAJ)
        assert isinstance(sc.reference, Ellipse) and sc.trajectories["flat"] == Ellipse(b=0.6)
        r_e = st.simulate(sc.setups()[0])
        r_c = st.simulate(dataclasses.replace(sc.setups()[0], reference=sc.trajectories["circle"]))
        np.testing.assert_allclose(r_e.data, r_c.data, rtol=0, atol=1e-12)  # a = b: the circle
        res = st.compare(sc).frame.set_index(["trajectory", "controller"])
        assert res.loc[("reference", "ntsm"), "iae_u"] == pytest.approx(
            res.loc[("circle", "ntsm"), "iae_u"], rel=1e-12
        )
        assert res.loc[("flat", "ntsm"), "iae_u"] != res.loc[("circle", "ntsm"), "iae_u"]
        with pytest.raises(ValueError, match="exists already"):
            st.register_trajectory(Ellipse)
    finally:
        st.unregister_trajectory("ellipse")
    with pytest.raises(st.ScenarioError, match="reference.kind: must be one of"):
        st.loads_scenario(TRAJ)
    with pytest.raises(ValueError, match="library"):
        st.unregister_trajectory("circle")


def test_fingerprints_carry_the_code_of_the_registered_laws(pd_law, scenario_file):
    # a sweep, a tuning study or an output folder of a registered law must not be resumed into
    # (or mixed with) results of the law's older code: their fingerprints hold its digest
    from smctrack.control.registry import laws_digest
    from smctrack.output.outdir import job_fingerprint
    from smctrack.studies.sweep import SweepPlan
    from smctrack.studies.tune import study_identity

    sc = st.load_scenario(scenario_file)

    def prints():
        return (
            SweepPlan(sc, runs=8, seed=0, chunk_size=4).fingerprint,
            job_fingerprint("compare", sc),
            study_identity(sc, "pd", 4, 0)["code"],
        )

    before = prints()
    assert laws_digest(["ctc", "ntsm"]) == "" and laws_digest(["pd", "ctc"]).startswith("pd=")
    assert prints() == before  # the same code: the same fingerprints

    @njit
    def pd_channel_v2(g, t, h, eps1, eps2, s0, z):  # another law under the same name
        return eps2 + (g[0] / g[1]) * eps1, g[0] * eps1 + 2.0 * g[1] * eps2, z

    st.unregister_law("pd")
    try:
        st.register_law(PDParams, pd_channel_v2, title="PD", equations="test law", color="#000")
        after = prints()
    finally:
        st.unregister_law("pd")
        LAWS.register(pd_law)
    assert all(a != b for a, b in zip(after, before, strict=True)), (before, after)
    assert prints() == before

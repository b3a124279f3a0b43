"""The Gymnasium environments (smctrack.envs): Gymnasium's checks, the zero residual reproducing
``simulate``, the vector env's robots equal to the single env, seeding, domain randomisation,
autoreset, bad arguments and the missing extra."""

import os
import subprocess
import sys
import warnings
from pathlib import Path
from typing import Literal

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")
from gymnasium.utils.env_checker import check_env  # noqa: E402

import smctrack as st  # noqa: E402
from smctrack.engine.result import SIGNAL_COLUMNS  # noqa: E402
from smctrack.envs import (  # noqa: E402
    ENV_ID,
    MAX_SAMPLE_BYTES,
    OBS_NAMES,
    PathTrackingEnv,
    PathTrackingVectorEnv,
)
from smctrack.studies.sweep import draw_values  # noqa: E402

SRC = str(Path(st.__file__).resolve().parent.parent)


def _paper(T=0.3, **changes):
    return st.builtin_scenario("paper").with_changes(final_time=T, **changes)


def _realistic(T=0.3):
    return st.builtin_scenario("realistic").with_changes(final_time=T)


def _run_zero(env, seed):
    obs, info = env.reset(seed=seed)
    obs_all, rewards = [obs], []
    while True:
        obs, r, terminated, truncated, info = env.step(np.zeros(2, dtype=np.float32))
        obs_all.append(obs)
        rewards.append(r)
        if terminated or truncated:
            return np.array(obs_all), np.array(rewards), terminated, truncated, info


@pytest.mark.parametrize("action", ["torque", "residual"])
def test_check_env_passes(action):
    env = PathTrackingEnv(scenario=_paper(0.05), action=action, render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # advice on unbounded / unnormalised boxes
        check_env(env, skip_render_check=False)


@pytest.mark.parametrize("make", [_paper, _realistic], ids=["paper", "realistic"])
def test_zero_residual_reproduces_simulate_bit_for_bit(make):
    """Uncertainty, pulses, drawn values (paper) and motor, torque limit, noise (realistic)."""
    env = PathTrackingEnv(scenario=make(), action="residual", controller="tntsm")
    _, _, terminated, truncated, info = _run_zero(env, seed=5)
    assert truncated and not terminated
    ref = st.simulate(env.unwrapped.episode_setup)
    got = env.episode_result()
    np.testing.assert_array_equal(got.t, ref.t)
    np.testing.assert_array_equal(got.data, ref.data)
    np.testing.assert_array_equal(got.ref, ref.ref)
    assert info["metrics"] == st.compute_metrics(ref)
    assert got.meta["saturated_fraction"] == ref.meta["saturated_fraction"]


def test_zero_residual_reproduces_a_diverging_simulate():
    sc = _paper(1.0, control={"period": 0.01})  # too slow a sample for the gains: diverges
    env = PathTrackingEnv(scenario=sc, action="residual")
    obs, rewards, terminated, truncated, info = _run_zero(env, seed=1)
    ref = st.simulate(env.episode_setup)
    assert ref.status == "diverged" and terminated and not truncated
    assert rewards[-1] == -100.0
    np.testing.assert_array_equal(env.episode_result().data, ref.data)
    assert info["metrics"] == st.compute_metrics(ref)
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(np.zeros(2))


def test_torque_action_is_the_applied_torque_clipped_to_the_box():
    env = PathTrackingEnv(scenario=_paper(0.01), action="torque", torque_bound=20.0)
    env.reset(seed=0)
    assert env.action_space.high.tolist() == [20.0, 20.0]
    env.step(np.array([5.0, -30.0]))
    env.step(np.array([1.0, 2.0]))
    assert env.episode_result().torque[:2].tolist() == [[5.0, -20.0], [1.0, 2.0]]


def test_observation_and_reward_follow_the_documented_definitions():
    env = PathTrackingEnv(scenario=_paper(0.01), reward_weights=(2.0, 0.5, 1e-3))
    obs0, _ = env.reset(seed=2)
    obs1, r, *_ = env.step(np.zeros(2))
    res = env.episode_result()
    row = dict(zip(SIGNAL_COLUMNS, res.data[1], strict=True))
    want = [row["e1"], row["e2"], row["e3"], row["u_d"] - row["u"], row["w_d"] - row["w"],
            row["u"], row["w"], res.ref[1, 3], res.ref[1, 4], 1 / 10]  # fmt: skip
    assert len(OBS_NAMES) == obs1.size and obs1.dtype == np.float32
    np.testing.assert_allclose(obs1, np.float32(want), rtol=1e-6, atol=1e-12)
    tau = res.data[0, SIGNAL_COLUMNS.index("tau_r") :][:2]
    pe2 = row["e1"] ** 2 + row["e2"] ** 2
    ve2 = (row["u_d"] - row["u"]) ** 2 + (row["w_d"] - row["w"]) ** 2
    expect = -1e-3 * (2.0 * pe2 + 0.5 * ve2 + 1e-3 * (tau[0] ** 2 + tau[1] ** 2))
    assert r == pytest.approx(expect, rel=1e-12)
    assert obs0[-1] == 0.0


def test_reset_draws_the_sweep_values_and_same_seed_same_episode():
    env = PathTrackingEnv(scenario=_paper(0.02), action="torque")
    _, info = env.reset(seed=11)
    sc = st.builtin_scenario("paper")
    assert info["drawn"] == draw_values(sc.sweep, info["episode_seed"], 0)
    assert env.episode_scenario.uncertainty.m_c == info["drawn"]["uncertainty.m_c"]
    a = _run_zero(env, seed=11)
    b = _run_zero(env, seed=11)
    c = _run_zero(env, seed=12)
    np.testing.assert_array_equal(a[0], b[0])
    assert not np.array_equal(a[0], c[0])


def _vector_equals_single_envs(sc, action, acts, seed):
    """Step a vector env of ``acts.shape[1]`` robots with ``acts`` and each robot's single env
    (seed ``seed + i``) alike: the same observations, rewards, ends and metrics (through
    next-step autoresets).  Returns the (step, robots) of the episodes' ends."""
    steps, N = acts.shape[:2]
    venv = PathTrackingVectorEnv(num_envs=N, scenario=sc, action=action)
    obs, info = venv.reset(seed=seed)
    V = {"obs": [obs], "r": [], "te": [], "tr": []}
    metrics = []
    for k in range(steps):
        obs, r, te, tr, info = venv.step(acts[k])
        for key, v in zip(("obs", "r", "te", "tr"), (obs, r, te, tr), strict=True):
            V[key].append(v)
        if "metrics" in info:
            metrics.append((k, info["metrics"], info["_metrics"]))
    for i in range(N):
        env = PathTrackingEnv(scenario=sc, action=action)
        o, _ = env.reset(seed=seed + i)
        obs_i, r_i, te_i, tr_i, ended = [o], [], [], [], []
        restart = False
        for k in range(steps):
            if restart:  # next-step autoreset: reward 0, not done
                o, _ = env.reset()
                r, te, tr = 0.0, False, False
            else:
                o, r, te, tr, inf = env.step(acts[k, i])
                if te or tr:
                    ended.append(inf["metrics"])
            restart = te or tr
            obs_i.append(o)
            r_i.append(r)
            te_i.append(te)
            tr_i.append(tr)
        np.testing.assert_array_equal(np.array(obs_i), np.array(V["obs"])[:, i])
        np.testing.assert_array_equal(np.array(r_i), np.array(V["r"])[:, i])
        np.testing.assert_array_equal(np.array(te_i), np.array(V["te"])[:, i])
        np.testing.assert_array_equal(np.array(tr_i), np.array(V["tr"])[:, i])
        mine = [(m[i], k) for k, m, mask in metrics if mask[i]]
        assert len(mine) == len(ended)
        for (m, _), single in zip(mine, ended, strict=True):
            assert m["status"] == single["status"]
            for key in st.METRIC_KEYS:
                if single[key] is None:  # not defined for a diverged run
                    assert m[key] is None, (key, m[key])
                else:
                    assert m[key] == pytest.approx(single[key], rel=1e-12, abs=1e-14)
    return [(k, np.flatnonzero(mask)) for k, _, mask in metrics]


def test_vector_robot_i_equals_the_single_env_with_seed_plus_i_through_autoreset():
    sc, N, steps = _paper(0.05), 4, 120  # episodes of 50 steps: two autoresets
    acts = np.random.default_rng(0).uniform(-20, 20, (steps, N, 2))
    ends = _vector_equals_single_envs(sc, "torque", acts, seed=100)
    assert [k for k, _ in ends] == [49, 100]


def test_vector_robots_each_at_their_own_sample_equal_the_single_env():
    """Robots that diverge at different steps restart apart: the lanes of one block are at
    different samples (and one block is padded), each still its single env bit for bit."""
    sc = _paper(0.5, control={"period": 0.01})  # too slow a sample: diverges, when varies
    N, steps = 20, 150
    acts = np.random.default_rng(0).uniform(-1, 1, (steps, N, 2)) * np.linspace(0, 20, N)[:, None]
    ends = _vector_equals_single_envs(sc, "residual", acts, seed=3)
    assert len({tuple(robots) for _, robots in ends}) > 5  # not in step


def test_vector_env_on_threads_equals_one_thread():
    """200 robots (13 blocks) in three contiguous ranges on three threads (the pool) give the
    same bits as one thread."""
    sc = _paper(0.02)
    envs = [PathTrackingVectorEnv(num_envs=200, scenario=sc, threads=t) for t in (1, 3)]
    outs = [[e.reset(seed=4)[0]] for e in envs]
    acts = np.random.default_rng(1).uniform(-5, 5, (25, 200, 2))
    for a in acts:
        for e, out in zip(envs, outs, strict=True):
            out.append(np.column_stack([e.step(a)[0], e.unwrapped._batch.reward]))
    for x, y in zip(*outs, strict=True):
        np.testing.assert_array_equal(x, y)
    for e in envs:
        e.close()


def test_vector_env_threads_one_per_1024_robots_by_default(monkeypatch):
    """Default ``threads``: one thread per 1,024 robots (ROBOTS_PER_THREAD), up to the cores;
    at 1,024 robots a step stays on the calling thread (no pool), where it used to spread
    over every core.  An explicit ``threads`` is used as given (at most one per block)."""
    from smctrack.envs import _kernel

    monkeypatch.setattr(_kernel.os, "sched_getaffinity", lambda pid: set(range(8)))
    sc = _paper(0.01)
    venv = PathTrackingVectorEnv(num_envs=1024, scenario=sc)
    venv.reset(seed=0)
    venv.step(np.zeros((1024, 2)))
    assert venv._batch._pool is None
    got = {
        (N, t): PathTrackingVectorEnv(num_envs=N, scenario=sc, threads=t)._batch.n_threads()
        for N, t in [(64, None), (1024, None), (2047, None), (2048, None), (4096, None),
                     (20000, None), (200, 3), (20, 5), (4096, 1)]
    }  # fmt: skip
    assert got == {
        (64, None): 1, (1024, None): 1, (2047, None): 1, (2048, None): 2, (4096, None): 4,
        (20000, None): 8, (200, 3): 3, (20, 5): 2, (4096, 1): 1,
    }  # fmt: skip


def test_vector_env_spaces_autoreset_and_seeding():
    venv = gym.make_vec(
        ENV_ID, num_envs=3, vectorization_mode="vector_entry_point", scenario=_paper(0.01)
    )
    assert isinstance(venv.unwrapped, PathTrackingVectorEnv)
    assert venv.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
    assert venv.single_observation_space.shape == (len(OBS_NAMES),)
    assert venv.action_space.shape == (3, 2)
    obs, info = venv.reset(seed=[7, 8, 9])
    assert venv.observation_space.contains(obs)
    obs2, _ = venv.reset(seed=7)
    np.testing.assert_array_equal(obs, obs2)
    for _ in range(10):
        obs, r, te, tr, info = venv.step(venv.action_space.sample())
        assert venv.observation_space.contains(obs) and r.shape == (3,)
    assert tr.all() and not te.any() and info["_metrics"].all()
    assert [m["status"] for m in info["metrics"]] == ["ok"] * 3
    obs, r, te, tr, info = venv.step(venv.action_space.sample())  # the autoreset step
    assert (r == 0).all() and not te.any() and not tr.any()
    assert info["_episode_seed"].all() and (obs[:, -1] == 0).all()


def test_render_draws_an_rgb_frame():
    env = PathTrackingEnv(scenario=_paper(0.01), render_mode="rgb_array")
    env.reset(seed=0)
    env.step(np.zeros(2))
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3


@pytest.mark.parametrize(
    "kwargs,message",
    [
        ({"scenario": "nosuch"}, "scenario: no built-in scenario 'nosuch' (known: "),
        ({"scenario": "nosuch.toml"}, "scenario: nosuch.toml: no such file"),
        ({"scenario": 3}, "scenario: expected a built-in name, a TOML file or a Scenario"),
        ({"reward_weights": "abc"}, "reward_weights: expected 3 finite numbers >= 0"),
        ({"reward_weights": (1.0, "x", 2.0)}, "reward_weights: expected 3 finite numbers >= 0"),
        ({"reward_weights": (1.0, float("nan"), 2.0)}, "reward_weights: expected 3 finite"),
        ({"torque_bound": "big"}, "torque_bound: expected a number, got 'big'"),
        ({"divergence_penalty": None}, "divergence_penalty: expected a number, got None"),
        ({"action": "force"}, "action: must be one of ('torque', 'residual'), got 'force'"),
        ({"controller": "pid"}, "controller: unknown 'pid' (known: "),
        ({"controller": "kinematic"}, "controller: the kinematic-only bound takes no torques"),
        ({"reward_weights": (1.0, 2.0)}, "reward_weights: expected 3 finite numbers >= 0"),
        ({"torque_bound": -1.0}, "torque_bound: must be a finite number > 0, got -1.0"),
        ({"render_mode": "human"}, "render_mode: must be None or 'rgb_array', got 'human'"),
        ({"precision": "quick"}, "precision: must be one of ('exact', 'fast'), got 'quick'"),
        ({"precision": None}, "precision: must be one of ('exact', 'fast'), got None"),
        ({"scenario": "mujoco"}, "scenario: plant.kind: the environments step the reduced plant"),
    ],
)
def test_bad_arguments_name_the_argument(kwargs, message):
    with pytest.raises(ValueError) as err:
        PathTrackingEnv(**kwargs)
    assert str(err.value).startswith(message)
    assert "scenario: scenario:" not in str(err.value)


def test_a_nan_action_is_refused_not_turned_into_reverse_torque():
    """A NaN once clipped to -bound (full reverse torque) and, in residual mode, overrode the
    law; now the step refuses it and the episode is left as it was."""
    for action in ("torque", "residual"):
        env = PathTrackingEnv(scenario=_paper(0.01), action=action)
        env.reset(seed=0)
        env.step(np.zeros(2))
        for bad in ([np.nan, np.nan], [0.0, np.nan], [np.inf, 0.0], [-np.inf, -np.inf]):
            with pytest.raises(ValueError, match=r"^action: must be finite \(shape \(2,\)"):
                env.step(np.array(bad, dtype=np.float32))
        obs, r, *_ = env.step(np.zeros(2))  # the episode goes on from where it was
        assert np.isfinite(obs).all() and np.isfinite(r)
        assert env.episode_result().n == 3


def test_a_nan_action_in_the_vector_env_names_the_env():
    venv = PathTrackingVectorEnv(num_envs=5, scenario=_paper(0.01))
    venv.reset(seed=0)
    a = np.zeros((5, 2))
    a[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"^action: must be finite .*got \[0.0, nan\] for env 3$"):
        venv.step(a)
    a[4, 0] = np.inf
    with pytest.raises(ValueError, match=r"for env 3 \(and 1 more envs\)$"):
        venv.step(a)
    obs, r, *_ = venv.step(np.zeros((5, 2)))
    assert np.isfinite(r).all() and (venv.unwrapped._batch.k == 1).all()


@pytest.mark.parametrize(
    "action,shape",
    [
        (np.zeros(3), "(3,)"),
        (0.0, "()"),
        (np.zeros((1, 2)), "(1, 2)"),
        (np.zeros((2, 1)), "(2, 1)"),
    ],
)
def test_a_wrong_shape_action_names_the_argument_and_the_shape(action, shape):
    env = PathTrackingEnv(scenario=_paper(0.01))
    env.reset(seed=0)
    with pytest.raises(ValueError) as err:
        env.step(action)
    assert str(err.value) == (
        "action: expected shape (2,) (tau_r, tau_l per robot) [N m], each finite, clipped to "
        f"+-50, got shape {shape}"
    )


@pytest.mark.parametrize("action", [np.zeros((2, 2)), np.zeros(6), np.zeros((3, 3)), 1.0])
def test_a_wrong_shape_vector_action_names_num_envs_shape(action):
    venv = PathTrackingVectorEnv(num_envs=3, scenario=_paper(0.01))
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=r"^action: expected shape \(3, 2\) .* got shape"):
        venv.step(action)


def test_a_non_numeric_action_names_the_argument():
    env = PathTrackingEnv(scenario=_paper(0.01))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"^action: expected numbers of shape \(2,\)"):
        env.step(["a", "b"])


def _rel(fast, exact):
    """Largest relative difference (0 where both are equal)."""
    fast, exact = np.asarray(fast, dtype=float), np.asarray(exact, dtype=float)
    d = np.abs(fast - exact) / np.maximum(np.abs(exact), np.finfo(float).tiny)
    return float(np.where(fast == exact, 0.0, d).max())


def _metrics_rel(fast: dict, exact: dict) -> float:
    assert fast["status"] == exact["status"]
    rel = 0.0
    for key in st.METRIC_KEYS:
        if exact[key] is None:
            assert fast[key] is None, key
        else:
            rel = max(rel, _rel(fast[key], exact[key]))
    return rel


@pytest.mark.recompiles
def test_vector_env_precision_fast_is_within_1e10_of_exact():
    """``precision="fast"`` (through ``make_vec``): the fast-math step kernel, not the exact
    one (the bits differ), with every episode metric and reward within 1e-10 relative of
    exact and the float32 observations within their rounding; 20 robots (two blocks, drawn
    episodes), random residuals, through an autoreset."""
    sc, N, steps = _paper(0.1), 20, 105  # episodes of 100 steps
    acts = np.random.default_rng(3).uniform(-2, 2, (steps, N, 2))
    out = {}
    for precision in ("exact", "fast"):
        venv = gym.make_vec(
            ENV_ID, num_envs=N, vectorization_mode="vector_entry_point", scenario=sc,
            precision=precision,
        )  # fmt: skip
        obs, _ = venv.reset(seed=21)
        rec: dict = {"obs": [obs], "r": [], "metrics": []}
        for a in acts:
            obs, r, te, tr, info = venv.step(a)
            rec["obs"].append(obs)
            rec["r"].append(r)
            if "metrics" in info:
                rec["metrics"].append(info["metrics"][info["_metrics"]])
        rec["kernel"] = venv.unwrapped._batch._compiled()
        out[precision] = rec
        venv.close()
    exact, fast = out["exact"], out["fast"]
    assert fast["kernel"] is not exact["kernel"]
    assert not np.array_equal(np.array(fast["r"]), np.array(exact["r"]))
    assert _rel(fast["r"], exact["r"]) <= 1e-10
    np.testing.assert_allclose(np.array(fast["obs"]), np.array(exact["obs"]), rtol=2**-22, atol=0)
    assert [m.size for m in exact["metrics"]] == [N]  # every robot's episode ended once
    assert len(fast["metrics"]) == 1
    rel = [_metrics_rel(f, e) for f, e in zip(fast["metrics"][0], exact["metrics"][0], strict=True)]
    assert max(rel) <= 1e-10 and max(rel) > 0.0


@pytest.mark.recompiles
def test_single_env_precision_fast_is_within_1e10_of_exact():
    """The single env shares the step kernel: ``gymnasium.make(..., precision="fast")``."""
    metrics, kernels = {}, {}
    for precision in ("exact", "fast"):
        env = gym.make(ENV_ID, scenario=_paper(0.05), precision=precision)
        metrics[precision] = _run_zero(env, seed=4)[-1]["metrics"]
        kernels[precision] = env.unwrapped._batch._compiled()
    assert kernels["fast"] is not kernels["exact"]
    assert _metrics_rel(metrics["fast"], metrics["exact"]) <= 1e-10


@pytest.mark.parametrize("bad", ["Fast", 1, None])
def test_vector_env_bad_precision_names_the_argument(bad):
    with pytest.raises(ValueError, match=r"^precision: must be one of \('exact', 'fast'\), got"):
        PathTrackingVectorEnv(num_envs=2, scenario=_paper(0.01), precision=bad)


@pytest.mark.parametrize("num_envs", [0, -3, 2.5, True])
def test_bad_num_envs(num_envs):
    with pytest.raises(ValueError, match=r"^num_envs: must be an integer >= 1, got"):
        PathTrackingVectorEnv(num_envs=num_envs, scenario=_paper(0.01))


@pytest.mark.parametrize("threads", [0, 1.5])
def test_bad_threads(threads):
    with pytest.raises(ValueError, match=r"^threads: must be an integer >= 1 or None, got"):
        PathTrackingVectorEnv(num_envs=2, threads=threads, scenario=_paper(0.01))


def test_a_vector_env_needing_more_than_the_sample_bound_is_refused_before_allocating():
    """Realistic (noise) at N = 4,096 and 30 s would keep (N, 30001, 5) noise doubles, 4.9 GB:
    refused with the bytes needed, naming num_envs; the check precedes any allocation."""
    sc = st.builtin_scenario("realistic")
    assert MAX_SAMPLE_BYTES == 2e9
    with pytest.raises(ValueError) as err:
        PathTrackingVectorEnv(num_envs=4096, scenario=sc)
    assert str(err.value) == (
        "num_envs: 4096 robots of this scenario keep 4.92 GB of noise and reference samples "
        "(30001 samples each), more than max_sample_bytes = 2 GB: use fewer robots or a shorter "
        "final_time, or raise max_sample_bytes"
    )


def test_max_sample_bytes_bounds_noise_and_per_robot_references():
    real = _realistic(0.3)  # 301 samples; noise per robot, one shared reference
    need = 8 * 301 * (11 + 10 * 5)
    with pytest.raises(ValueError, match=r"^num_envs: 10 robots of this scenario keep"):
        PathTrackingVectorEnv(num_envs=10, scenario=real, max_sample_bytes=need - 1)
    venv = PathTrackingVectorEnv(num_envs=10, scenario=real, max_sample_bytes=need)
    bt = venv.unwrapped._batch
    assert bt.params["noise"].nbytes + bt.ref.nbytes == need and bt.ref.shape[0] == 1
    # a drawn robot.d changes the path: one reference per robot, counted
    sc = _paper(0.3)
    vary = {
        **sc.model_dump()["sweep"]["vary"],
        "robot.d": {"dist": "uniform", "low": 0.1, "high": 0.2},
    }
    drawn_d = sc.with_changes(sweep={"vary": vary})
    with pytest.raises(ValueError, match=r"^num_envs: 10 robots"):
        PathTrackingVectorEnv(num_envs=10, scenario=drawn_d, max_sample_bytes=8 * 301 * 11 * 9)
    venv = PathTrackingVectorEnv(num_envs=10, scenario=drawn_d, max_sample_bytes=8 * 301 * 11 * 10)
    assert venv.unwrapped._batch.ref.shape == (10, 301, 11)
    # without such a draw all robots share one reference
    assert PathTrackingVectorEnv(num_envs=10, scenario=sc).unwrapped._batch.ref.shape[0] == 1


def test_a_huge_num_envs_is_refused_before_allocating():
    # (numpy raised a bare MemoryError for the work buffers; found by the review)
    from smctrack.envs._kernel import N_ROWS

    with pytest.raises(ValueError) as err:
        PathTrackingVectorEnv(num_envs=10**9, scenario=_paper(0.01))
    assert str(err.value) == (
        f"num_envs: 1000000000 robots keep {8 * N_ROWS * 1e9 / 1e9:.3g} GB of state "
        f"({8 * N_ROWS} bytes each), more than max_sample_bytes = 2 GB: use fewer robots, or "
        "raise max_sample_bytes"
    )


@pytest.mark.parametrize("bad", [0, -1.0, float("nan"), "2e9", True])
def test_bad_max_sample_bytes(bad):
    with pytest.raises(ValueError, match=r"^max_sample_bytes: must be a number > 0, got"):
        PathTrackingVectorEnv(num_envs=2, scenario=_paper(0.01), max_sample_bytes=bad)


def test_a_drawn_time_grid_is_refused():
    sc = st.builtin_scenario("paper")
    vary = {**sc.model_dump()["sweep"]["vary"], "final_time": {"dist": "choice", "values": [1.0]}}
    bad = sc.with_changes(sweep={"vary": vary})
    with pytest.raises(ValueError, match=r"^scenario: sweep.vary.final_time: the episodes"):
        PathTrackingEnv(scenario=bad)


def _python(code: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": SRC, "MPLBACKEND": "Agg"}
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300
    )


def test_make_by_module_id_without_importing_smctrack_first():
    out = _python(
        "import gymnasium, sys\n"
        "assert 'smctrack' not in sys.modules\n"
        "env = gymnasium.make('smctrack.envs:smctrack/PathTracking-v0')\n"
        "print(type(env.unwrapped).__name__)\n"
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "PathTrackingEnv"


def test_without_the_extra_one_line_names_smctrack_gym():
    out = _python("import sys; sys.modules['gymnasium'] = None\nimport smctrack.envs\n")
    assert out.returncode != 0
    last = out.stderr.strip().splitlines()[-1]
    assert last == "ImportError: smctrack.envs needs gymnasium: pip install 'smctrack[gym]'"


class _PDParams(st.LawParams):
    """A PD law registered at run time (test only), with a gain vector longer than the
    built-in laws'."""

    kind: Literal["pdgym"] = "pdgym"
    kp: float = 100.0
    kd: float = 20.0

    def as_array(self) -> np.ndarray:
        g = np.zeros(17)
        g[0], g[16] = self.kp, self.kd
        return g


def _pd_channel(g, t, h, eps1, eps2, s0, z):
    return eps2 + (g[0] / g[16]) * eps1, g[16] * eps2 + g[0] * eps1, z


def test_a_registered_law_runs_in_the_step_relinked_to_it():
    """The step kernel is relinked to a law registered at run time, as simulate_batch's is:
    the zero residual reproduces simulate of that law bit for bit, in the single env and in a
    vector env of two blocks."""
    st.register_law(_PDParams, _pd_channel)
    try:
        sc = _paper(0.05).with_changes(controllers={"pd": {"kind": "pdgym", "kp": 60.0}})
        env = PathTrackingEnv(scenario=sc, action="residual", controller="pd")
        _, _, terminated, truncated, _ = _run_zero(env, seed=2)
        assert truncated and not terminated
        ref = st.simulate(env.episode_setup)
        np.testing.assert_array_equal(env.episode_result().data, ref.data)
        venv = PathTrackingVectorEnv(num_envs=20, scenario=sc, action="residual", controller="pd")
        obs, _ = venv.reset(seed=2)
        o1, _ = env.reset(seed=2 + 17)
        np.testing.assert_array_equal(obs[17], o1)
        for _ in range(10):
            obs, *_ = venv.step(np.zeros((20, 2)))
            o1, *_ = env.step(np.zeros(2))
        np.testing.assert_array_equal(obs[17], o1)
    finally:
        st.unregister_law("pdgym")


def test_robots_of_one_vector_env_with_different_switching_are_refused():
    """The switching function is a compile-time constant of the step, shared by the robots."""
    from smctrack.control.smc import G_SWITCH

    venv = PathTrackingVectorEnv(num_envs=2, scenario=_paper(0.01))
    venv.reset(seed=0)
    bt = venv.unwrapped._batch
    bt.params["g"][1, G_SWITCH] += 1.0  # as an episode drawing another switching would load
    bt.reloaded()
    with pytest.raises(ValueError, match="^switching: must be the same for every robot"):
        venv.step(np.zeros((2, 2)))


@pytest.mark.parametrize(
    "kwargs,message",
    [
        (
            {"reward_weights": (1e308,) * 3},
            "reward_weights: (1e+308, 1e+308, 1e+308) let the reward of a step reach -inf (at "
            "most 1e+300 in magnitude allowed",
        ),
        ({"reward_weights": (0.0, 0.0, 1e300), "torque_bound": 1e38}, "reward_weights: "),
        (
            {"torque_bound": 1e300},
            "torque_bound: at most 3.403e+38 N m (the action box is float32)",
        ),
        (
            {"scenario": _paper(0.01, control={"torque_limit": 1e300})},
            "torque_bound: the scenario's control.torque_limit = 1e+300 N m is beyond the float32",
        ),
    ],
)
def test_weights_and_bounds_that_overflow_are_refused(kwargs, message):
    """(1e308,)*3 was accepted and gave reward -inf; torque_bound = 1e300 gave Gymnasium's
    'Box low is out of bounds'."""
    with pytest.raises(ValueError) as err:
        PathTrackingEnv(**kwargs)
    assert str(err.value).startswith(message), str(err.value)


def test_the_largest_weights_allowed_keep_the_reward_finite():
    from smctrack.envs.tracking import MAX_STEP_REWARD, EnvConfig

    cfg = EnvConfig(scenario=_paper(0.01), reward_weights=(1e200, 0.0, 1e250))
    assert 0 < cfg.worst_reward() <= MAX_STEP_REWARD
    env = PathTrackingEnv(scenario=_paper(0.01), reward_weights=(1e290, 1e290, 1e290))
    env.reset(seed=0)
    _, r, *_ = env.step(np.full(2, 50.0))
    assert np.isfinite(r)


@pytest.mark.parametrize(
    "action,message",
    [
        ([10**400, 0], "got a number beyond the float range (+-1.8e308)"),
        (np.array([1 + 2j, 0]), "got dtype complex128 (real numbers only)"),
        ([1j, 0], "got dtype complex128 (real numbers only)"),
        (np.array(["1", "2"]), "got dtype <U1 (real numbers only)"),
    ],
)
def test_overflowing_and_complex_actions_are_a_value_error(action, message):
    """[10**400, 0] raised OverflowError; complex actions were taken with a ComplexWarning
    (their imaginary part dropped)."""
    env = PathTrackingEnv(scenario=_paper(0.01))
    env.reset(seed=0)
    venv = PathTrackingVectorEnv(num_envs=2, scenario=_paper(0.01))
    venv.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError, match=r"^action: ") as err:
            env.step(action)
        assert str(err.value).endswith(message)
        with pytest.raises(ValueError, match=r"^action: ") as err:
            venv.step([action, action] if isinstance(action, list) else np.stack([action] * 2))
        assert str(err.value).endswith(message)
    assert env.episode_result().n == 1 and (venv.unwrapped._batch.k == 0).all()


def test_reset_refuses_unknown_options():
    """reset(options=...) ignored every option silently; the vector env takes reset_mask
    (tests/test_gym_rl.py), the single env none."""
    env = PathTrackingEnv(scenario=_paper(0.01))
    venv = PathTrackingVectorEnv(num_envs=2, scenario=_paper(0.01))
    for e, allowed in ((env, "none"), (venv, "reset_mask")):
        bad = [{"foo": 1}, "x"] + ([{"reset_mask": np.ones(2, bool)}] if e is env else [])
        for options in bad:
            with pytest.raises(
                ValueError, match=rf"^options: unknown reset option .*allowed: {allowed}"
            ):
                e.reset(seed=0, options=options)
        e.reset(seed=0, options=None)
        e.reset(seed=0, options={})

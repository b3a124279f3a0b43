"""What reinforcement-learning code relies on: the vector env seeds, resets and autoresets as
Gymnasium's SyncVectorEnv of single envs does (next-step and same-step modes, reset_mask,
unseeded resets going on with the seeded streams), unknown keywords are one ValueError, the
agent period, normalised actions and observations, the registered tasks, and the
Stable-Baselines3 adapter (its SB3 part skipped without the ``rl`` extra) (docs/gym.md)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from gymnasium.vector import AutoresetMode, SyncVectorEnv  # noqa: E402

import smctrack as st  # noqa: E402
from smctrack.envs import (  # noqa: E402
    OBS_CLIP,
    OBS_NAMES,
    OBS_SCALES,
    TASKS,
    PathTrackingEnv,
    PathTrackingVectorEnv,
)

SAME = AutoresetMode.SAME_STEP


def _paper(final_time, **kw):
    return st.builtin_scenario("paper").with_changes(final_time=final_time, **kw)


def _diverging():
    """Robots that diverge at different steps (a too slow sample; the residuals push some
    over), so that episodes end apart and lanes of a block are at different samples."""
    return _paper(0.3, control={"period": 0.01})


def _sync(N, mode, **kw):
    return SyncVectorEnv([lambda: PathTrackingEnv(**kw) for _ in range(N)], autoreset_mode=mode)


def _same(a, b, what):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=what)


def _run_both(venv, sync, acts, resets=()):
    """Step both with ``acts``; at the steps of ``resets`` (step -> (seed, mask)) reset them
    alike.  Asserts the same observations, rewards, ends and final observations, bit for
    bit; returns the steps at which episodes ended."""
    ends = []
    for k, a in enumerate(acts):
        if k in resets:
            seed, mask = resets[k]
            options = None if mask is None else {"reset_mask": mask}
            o1, i1 = venv.reset(seed=seed, options=options)
            o2, i2 = sync.reset(seed=seed, options=None if mask is None else dict(options))
            _same(o1, o2, f"reset obs at {k}")
            m = np.ones(venv.num_envs, bool) if mask is None else mask
            _same(i1["episode_seed"][m], i2["episode_seed"][m], f"episode seeds at {k}")
            _same(i1["_episode_seed"], i2["_episode_seed"], f"seed mask at {k}")
        o1, r1, te1, tr1, i1 = venv.step(a)
        o2, r2, te2, tr2, i2 = sync.step(a)
        for x, y, what in ((o1, o2, "obs"), (r1, r2, "reward"), (te1, te2, "terminated"),
                           (tr1, tr2, "truncated")):  # fmt: skip
            _same(x, y, f"{what} at step {k}")
        assert i1["_t"].all() and i1["t"].shape == (venv.num_envs,)
        if "final_obs" in i2:
            ended = i2["_final_obs"]
            _same(i1["_final_obs"], ended, f"final obs mask at {k}")
            for i in np.flatnonzero(ended):
                _same(i1["final_obs"][i], i2["final_obs"][i], f"final obs {i} at {k}")
            _same(i1["episode_seed"][ended], i2["episode_seed"][ended], f"new seeds at {k}")
        if (te1 | tr1).any():
            ends.append(k)
    return ends


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, SAME])
@pytest.mark.parametrize("agent_period", [1, 3])
def test_the_vector_env_is_sync_vector_env_of_single_envs_through_autoresets(mode, agent_period):
    """Both autoreset modes, episodes ending apart (divergences) and at the grid's end, and
    resets without a seed that go on with the seeded streams: the SyncVectorEnv of the single
    envs, bit for bit (same-step mode: the final observations too)."""
    N, steps = 20, 90
    kw = {"scenario": _diverging(), "action": "residual", "agent_period": agent_period}
    venv = PathTrackingVectorEnv(num_envs=N, autoreset_mode=mode, **kw)
    sync = _sync(N, mode, **kw)
    scale = np.linspace(0, 25, N)[:, None]
    acts = np.random.default_rng(0).uniform(-1, 1, (steps, N, 2)) * scale
    ends = _run_both(venv, sync, acts, resets={0: (11, None), 40: (None, None)})
    assert len(ends) > 3
    assert venv.metadata["autoreset_mode"] == mode


def test_reset_without_a_seed_goes_on_with_the_seeded_stream():
    """reset() after reset(seed=0) drew every robot's next episode from the OS (not
    reproducible); SyncVectorEnv goes on with each env's generator."""
    kw = {"scenario": _paper(0.01)}
    venv = PathTrackingVectorEnv(num_envs=3, **kw)
    seeds = []
    for _ in range(2):
        venv.reset(seed=0)
        seeds.append([venv.reset()[1]["episode_seed"] for _ in range(2)])
    _same(seeds[0], seeds[1], "two runs of reset(seed=0), reset(), reset()")
    sync = _sync(3, AutoresetMode.NEXT_STEP, **kw)
    sync.reset(seed=0)
    assert [list(sync.reset()[1]["episode_seed"]) for _ in range(2)] == [list(s) for s in seeds[0]]


@pytest.mark.parametrize(
    "extra", [{}, {"agent_period": 3, "action_scale": 20.0, "normalize_obs": True}]
)
def test_reset_mask_resets_those_robots_only(extra):
    """reset(options={"reset_mask": m}) reset every robot; now the others keep their
    episodes (state, sample, pending autoreset) bit for bit, as in SyncVectorEnv."""
    N = 19  # two blocks, the second padded
    kw = {"scenario": _diverging(), "action": "residual", **extra}
    acts = np.random.default_rng(3).uniform(-1, 1, (70, N, 2)) * np.linspace(0, 25, N)[:, None]
    if "action_scale" in extra:
        acts = np.clip(acts / 20.0, -1, 1)
    m1 = np.zeros(N, bool)
    m1[[0, 5, 17]] = True
    m2 = ~m1
    for mode in (AutoresetMode.NEXT_STEP, SAME):
        venv = PathTrackingVectorEnv(num_envs=N, autoreset_mode=mode, **kw)
        sync = _sync(N, mode, **kw)
        _run_both(venv, sync, acts, resets={0: (5, None), 12: (None, m1), 30: (99, m2)})


@pytest.mark.parametrize(
    ("mask", "message"),
    [
        (np.zeros(3, bool), "must have one True value at least"),
        (np.ones(2, bool), r"expected a numpy bool array of shape \(3,\), got ndarray bool \(2,\)"),
        ([True, False, True], "expected a numpy bool array of shape"),
        (np.ones(3), r"expected .*, got ndarray float64 \(3,\)"),
    ],
)
def test_a_bad_reset_mask_is_one_line(mask, message):
    venv = PathTrackingVectorEnv(num_envs=3, scenario=_paper(0.01))
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=rf"^options: reset_mask: {message}"):
        venv.reset(options={"reset_mask": mask})


def test_the_first_reset_takes_no_reset_mask():
    venv = PathTrackingVectorEnv(num_envs=3, scenario=_paper(0.01))
    with pytest.raises(ValueError, match=r"^options: reset_mask: the first reset\(\) starts"):
        venv.reset(options={"reset_mask": np.ones(3, bool)})


@pytest.mark.parametrize("make", ["single", "vector", "gym.make", "gym.make_vec"])
def test_an_unknown_keyword_is_a_value_error_naming_it_and_the_allowed_ones(make):
    """A bare TypeError from EnvConfig.__init__ before."""
    kw = {"scenario": _paper(0.01), "colour": "red"}
    with pytest.raises(ValueError) as err:
        if make == "single":
            PathTrackingEnv(**kw)
        elif make == "vector":
            PathTrackingVectorEnv(num_envs=2, **kw)
        elif make == "gym.make":
            gym.make("smctrack/PathTracking-v0", **kw)
        else:
            gym.make_vec(
                "smctrack/PathTracking-v0", 2, vectorization_mode="vector_entry_point", **kw
            )
    msg = str(err.value)
    assert msg.startswith("colour: unknown argument of the environment (allowed: ")
    assert "\n" not in msg and "scenario" in msg and "agent_period" in msg
    assert ("autoreset_mode" in msg) == make.endswith(("vector", "make_vec"))


def test_a_bad_autoreset_mode_names_the_allowed_ones():
    with pytest.raises(ValueError, match=r"^autoreset_mode: must be one of AutoresetMode.NEXT"):
        PathTrackingVectorEnv(num_envs=2, scenario=_paper(0.01), autoreset_mode="Disabled")
    venv = PathTrackingVectorEnv(num_envs=2, scenario=_paper(0.01), autoreset_mode="SameStep")
    assert venv.autoreset_mode == SAME


def test_the_agent_period_holds_the_action_over_k_control_periods():
    """agent_period=k: one step is k control periods with the action held, its reward their
    sum; the episode ends within a step when the grid ends (or the run diverges)."""
    sc = _paper(0.02)  # 20 periods: 7 steps of 3, the last one of 2
    acts = np.random.default_rng(5).uniform(-3, 3, (7, 2))
    fine = PathTrackingEnv(scenario=sc, action="residual")
    coarse = PathTrackingEnv(scenario=sc, action="residual", agent_period=3)
    assert coarse.config.max_episode_steps == 7
    fine.reset(seed=2)
    coarse.reset(seed=2)
    for j, a in enumerate(acts):
        o, r, te, tr, _ = coarse.step(a)
        want = 0.0
        for i in range(3):
            of, rf, tef, trf, _ = fine.step(a)
            want = rf if i == 0 else want + rf
            if tef or trf:
                break
        _same(o, of, f"obs at step {j}")
        assert r == want and te == tef and tr == trf
    assert tr


def test_a_normalised_action_is_scaled_and_a_normalised_observation_bounded():
    sc = _paper(0.05)
    raw = PathTrackingEnv(scenario=sc, action="residual")
    norm = PathTrackingEnv(scenario=sc, action="residual", action_scale=4.0, normalize_obs=True)
    assert norm.action_space.low.tolist() == [-1, -1] and norm.action_space.high.tolist() == [1, 1]
    assert (norm.observation_space.high[:-1] == OBS_CLIP).all()
    o1, _ = raw.reset(seed=1)
    o2, _ = norm.reset(seed=1)
    scale = np.array([OBS_SCALES[n] for n in OBS_NAMES])
    rng = np.random.default_rng(0)
    for _ in range(40):
        a = rng.uniform(-1.5, 1.5, 2)
        want = np.clip(o1.astype(float) / scale, -OBS_CLIP, OBS_CLIP)
        np.testing.assert_allclose(o2, want, rtol=1e-6, atol=1e-6)
        o1, r1, *_ = raw.step(np.clip(a, -1, 1) * 4.0)  # the box clips, then the scale
        o2, r2, *_ = norm.step(a)
        assert r1 == r2
    with pytest.raises(ValueError, match=r"^action_scale: give torque_bound .* not both"):
        PathTrackingEnv(scenario=sc, action_scale=4.0, torque_bound=10.0)
    for kw, msg in (
        ({"agent_period": 0}, "^agent_period: must be an integer >= 1"),
        ({"action_scale": -1.0}, "^action_scale: must be a finite number > 0"),
        ({"normalize_obs": "yes"}, "^normalize_obs: must be True or False"),
    ):
        with pytest.raises(ValueError, match=msg):
            PathTrackingEnv(scenario=sc, **kw)


@pytest.mark.parametrize("task", list(TASKS))
def test_the_registered_tasks_pass_check_env_without_warnings(task):
    from gymnasium.utils.env_checker import check_env

    env = gym.make(task)
    assert env.spec.max_episode_steps == env.unwrapped.config.max_episode_steps == 600
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)
    venv = gym.make_vec(task, num_envs=3, vectorization_mode="vector_entry_point")
    obs, _ = venv.reset(seed=0)
    assert venv.observation_space.contains(obs)


# --- Stable-Baselines3 (the rl extra) ---


def test_without_sb3_the_adapter_names_the_rl_extra(monkeypatch):
    import builtins

    from smctrack.envs import sb3

    real = builtins.__import__

    def no_sb3(name, *args, **kwargs):
        if name.startswith("stable_baselines3"):
            raise ImportError(name)
        return real(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_sb3)
    with pytest.raises(ImportError, match=r"^smctrack.envs.sb3 needs stable-baselines3: pip "):
        sb3.make_sb3_vec_env(2, scenario=_paper(0.01))


def test_the_sb3_adapter_gives_dummy_vec_env_transitions():
    """The adapter over the compiled vector env and SB3's DummyVecEnv over the single envs,
    seeded alike: the same observations, rewards, dones, terminal observations and
    TimeLimit.truncated over several autoresets (divergences and time limits)."""
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.env_checker import check_env as sb3_check_env
    from stable_baselines3.common.vec_env import DummyVecEnv

    from smctrack.envs.sb3 import make_sb3_vec_env

    N, steps = 12, 80
    kw = {"scenario": _diverging(), "action": "residual", "agent_period": 2}
    ours = make_sb3_vec_env(N, **kw)
    dummy = DummyVecEnv([lambda: PathTrackingEnv(**kw) for _ in range(N)])
    assert ours.seed(7) == dummy.seed(7)
    _same(ours.reset(), dummy.reset(), "reset")
    acts = np.random.default_rng(1).uniform(-1, 1, (steps, N, 2)) * np.linspace(0, 25, N)[:, None]
    n_done = 0
    for k, a in enumerate(acts):
        ours.step_async(a)
        dummy.step_async(a)
        o1, r1, d1, i1 = ours.step_wait()
        o2, r2, d2, i2 = dummy.step_wait()
        _same(o1, o2, f"obs {k}")
        _same(r1, r2, f"reward {k}")
        _same(d1, d2, f"done {k}")
        for i in range(N):
            assert i1[i]["TimeLimit.truncated"] == i2[i]["TimeLimit.truncated"]
            assert ("terminal_observation" in i1[i]) == ("terminal_observation" in i2[i])
            if "terminal_observation" in i2[i]:
                _same(i1[i]["terminal_observation"], i2[i]["terminal_observation"], f"{k} {i}")
        n_done += int(d1.sum())
    assert n_done > N
    assert ours.get_attr("num_envs", [0, 1]) == [N, N]
    assert ours.env_method("_checked", np.zeros((N, 2)), indices=[3])[0].shape == (N, 2)
    assert ours.env_is_wrapped(gym.Wrapper) == [False] * N
    with pytest.raises(ValueError, match="^indices: the 12 robots are one environment"):
        ours.set_attr("foo", 1, indices=[0])
    ours.set_attr("foo", 1)
    assert ours.get_attr("foo") == [1] * N
    sb3_check_env(PathTrackingEnv(**kw))
    ours.close()

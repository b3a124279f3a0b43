"""The vector env's reset scales: the scenario is validated and what the robots share is built
once (no [sweep.vary]: no scenario per robot at all; with it, one batch_arrays call per chunk
of robots), and every robot's rows, state, observations and rewards are those of the
per-robot path it replaced, bit for bit (docs/gym.md, "Cost and limits")."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("gymnasium")

from gymnasium.utils import seeding  # noqa: E402

import smctrack as st  # noqa: E402
from smctrack.envs import PathTrackingVectorEnv  # noqa: E402
from smctrack.studies.distributions import draw_values, field_paths, run_rng, set_field  # noqa: E402
from smctrack.studies.scenario import Scenario  # noqa: E402
from smctrack.studies.sweep import SweepPlan, run_scenario_of  # noqa: E402


def _old_run_scenario(plan: SweepPlan, seed: int, index: int = 0):
    """run_scenario_of as it was (a deep copy of the plain data per run, the paths looked up
    per run): the slow reference."""
    values = draw_values(plan.spec, seed, index)
    data = json.loads(json.dumps(plan.base_data))
    touched = set()
    for path, v in values.items():
        for keys in field_paths(data, path):
            values[path] = set_field(data, keys, v)
            touched.add(keys[:2] if keys[0] == "trajectories" else keys[:1])
    for keys, curve in plan.curves.items():
        if keys not in touched:
            node = data
            for p in keys[:-1]:
                node = node[p]
            node[keys[-1]] = curve
    if data.get("noise") is not None:
        data["noise"]["seed"] = int(run_rng(seed, index, 1).integers(2**62))
    return Scenario.model_validate(data), values


def _old_reset(env: PathTrackingVectorEnv, seed: int) -> np.ndarray:
    """The reset as it was: per robot a generator, a drawn and validated scenario, a setup and
    its rows loaded one robot at a time (EnvConfig.load)."""
    cfg, N = env.config, env.num_envs
    env._rngs = [seeding.np_random(seed + i)[0] for i in range(N)]
    for i in range(N):
        env._seeds[i] = int(env._rngs[i].integers(2**62))
        s = int(env._seeds[i])
        if cfg.plan is not None:
            sc, _ = _old_run_scenario(cfg.plan, s)
        else:
            sc = cfg.sc
            if sc.noise is not None:
                ns = int(run_rng(s, 0, 1).integers(2**62))
                sc = sc.model_copy(update={"noise": sc.noise.model_copy(update={"seed": ns})})
        cfg.load(env._batch, i, cfg.setup_of(sc))
    env._batch.step(np.zeros((N, 2)), np.ones(N, dtype=bool))
    env._restart, env._n_restart = env._none, 0
    env._was_reset = True
    return env._batch.obs.copy()


def _with_vary(sc, **vary):
    data = sc.model_dump(mode="json", exclude_none=True)
    data["sweep"]["vary"].update(vary)
    return Scenario.model_validate(data)


T = 0.05  # 50 steps


SCENARIOS = {
    "paper (sweep)": lambda: st.builtin_scenario("paper").with_changes(final_time=T),
    "paper, no sweep": lambda: st.builtin_scenario("paper").with_changes(final_time=T, sweep=None),
    "realistic (noise, sweep)": lambda: st.builtin_scenario("realistic").with_changes(final_time=T),
    "realistic, no sweep (noise)": lambda: st.builtin_scenario("realistic").with_changes(
        final_time=T, sweep=None
    ),
    "drawn path": lambda: _with_vary(
        st.builtin_scenario("paper").with_changes(final_time=T),
        **{
            "robot.d": {"dist": "uniform", "low": 0.2, "high": 0.4},
            "reference.amplitude": {"dist": "normal", "mean": 0.25, "std": 0.05},
        },
    ),
}


def _arrays(env) -> dict:
    b = env._batch
    out = {f"params.{k}": v for k, v in b.params.items()}
    out.update(ref=b.ref, W=b.W, WG=b.WG, PL=b.PL, k=b.k, status=b.status, seeds=env._seeds)
    return {k: np.array(v, copy=True) for k, v in out.items()}


@pytest.mark.parametrize("name", list(SCENARIOS))
@pytest.mark.parametrize(("N", "seed"), [(1, 0), (17, 5), (40, 12345)])
def test_the_reset_loads_every_robot_as_the_per_robot_path_did(name, N, seed):
    sc = SCENARIOS[name]()
    new = PathTrackingVectorEnv(num_envs=N, scenario=sc)
    old = PathTrackingVectorEnv(num_envs=N, scenario=sc)
    obs_new, info = new.reset(seed=seed)
    obs_old = _old_reset(old, seed)
    assert obs_new.tobytes() == obs_old.tobytes()
    assert (info["episode_seed"] == old._seeds).all()
    a_new, a_old = _arrays(new), _arrays(old)
    for k in a_old:
        assert a_new[k].tobytes() == a_old[k].tobytes(), k
    rng = np.random.default_rng(seed)
    for _ in range(4):  # a few steps with random residuals: the same bits
        act = rng.normal(0.0, 2.0, (N, 2))
        o1, r1, te1, tr1, _ = new.step(act)
        o2, r2, te2, tr2, _ = old.step(act)
        assert o1.tobytes() == o2.tobytes() and r1.tobytes() == r2.tobytes()
        assert (te1 == te2).all() and (tr1 == tr2).all()
    assert new._batch.W.tobytes() == old._batch.W.tobytes()
    new.close()
    old.close()


def test_an_autoreset_of_some_robots_loads_them_as_the_per_robot_path_did():
    """Robots whose episodes ended (some of them: an autoreset's reload) get their next
    episodes' rows as the per-robot path loaded them; the others keep theirs."""
    sc = SCENARIOS["paper (sweep)"]()
    env = PathTrackingVectorEnv(num_envs=6, scenario=sc)
    env.reset(seed=3)
    robots = np.array([1, 4, 5])
    before = {k: v.copy() for k, v in env._batch.params.items()}
    seeds = [int(env._rngs[i].integers(2**62)) for i in robots]
    ref_rngs = [seeding.np_random(3 + int(i))[0] for i in robots]
    for g in ref_rngs:
        g.integers(2**62)  # the first episode's draw
    assert seeds == [int(g.integers(2**62)) for g in ref_rngs]
    env.config.load_episodes(env._batch, robots, seeds)
    other = PathTrackingVectorEnv(num_envs=6, scenario=sc)
    for k, v in before.items():
        other._batch.params[k][...] = v
    for i, s in zip(robots, seeds, strict=True):
        plan = other.config.plan
        assert plan is not None
        other.config.load(
            other._batch, int(i), other.config.setup_of(_old_run_scenario(plan, s)[0])
        )
    for k in before:
        assert env._batch.params[k].tobytes() == other._batch.params[k].tobytes(), k
    for k in set(before) - {"noise"}:  # the robots not reloaded kept their rows
        keep = np.setdiff1d(np.arange(6), robots)
        assert (env._batch.params[k][keep] == before[k][keep]).all()


@pytest.mark.parametrize("name", ["paper (sweep)", "realistic (noise, sweep)", "drawn path"])
def test_a_run_scenario_copied_along_its_paths_is_the_deep_copied_one(name):
    """run_scenario_of copies the plain data only along the paths a run changes (shared by
    sweeps and the envs): the same validated scenario and values as the deep copy, and the
    plan's data untouched."""
    plan = SweepPlan.from_scenario(SCENARIOS[name]())
    base = json.dumps(plan.base_data, sort_keys=True)
    for i in range(12):
        sc, values = run_scenario_of(plan.base_data, plan.spec, 7, i, plan.curves, plan.key_paths)
        old_sc, old_values = _old_run_scenario(plan, 7, i)
        assert values == old_values
        assert sc == old_sc
        assert json.dumps(sc.model_dump(mode="json"), sort_keys=True) == json.dumps(
            old_sc.model_dump(mode="json"), sort_keys=True
        )
    assert json.dumps(plan.base_data, sort_keys=True) == base


@pytest.mark.parametrize("name", ["paper (sweep)", "paper, no sweep"])
def test_the_rows_of_a_reset_are_built_once_not_once_per_robot(monkeypatch, name):
    """(A reset built every robot's rows on its own: about 1 ms a robot, minutes for 1e6.)
    One batch_arrays call for the robots of a drawn scenario, none (the undrawn rows, built
    once) without [sweep.vary]."""
    import smctrack.envs.tracking as tracking

    real, calls = tracking.batch_arrays, []

    def counted(setups, reference=None):
        calls.append(len(setups))
        return real(setups, reference)

    monkeypatch.setattr(tracking, "batch_arrays", counted)
    env = PathTrackingVectorEnv(num_envs=300, scenario=SCENARIOS[name]())
    calls.clear()
    env.reset(seed=0)
    assert calls == ([300] if "no sweep" not in name else [1])
    calls.clear()
    env.reset(seed=1)
    assert calls == ([300] if "no sweep" not in name else [])


def test_a_reset_estimated_beyond_max_reset_s_is_refused_with_one_line(monkeypatch):
    """A million robots of a drawn scenario would take minutes to reset (each draw is a
    scenario validated on its own): refused before allocating, naming num_envs and the
    estimate; max_reset_s raises the bound."""
    from smctrack.envs import MAX_RESET_S
    from smctrack.envs.tracking import RESET_S_DRAWN_ROBOT, RESET_S_ROBOT

    monkeypatch.setenv("SMCTRACK_MEMORY_BUDGET", "unlimited")
    assert MAX_RESET_S == 60.0
    sc = SCENARIOS["paper (sweep)"]()
    per = RESET_S_ROBOT + RESET_S_DRAWN_ROBOT
    with pytest.raises(ValueError) as err:
        PathTrackingVectorEnv(num_envs=1_000_000, scenario=sc)
    assert str(err.value) == (
        f"num_envs: 1000000 robots of this scenario take about {1e6 * per:.0f} s to reset "
        f"({per * 1e3:.2g} ms a robot: its [sweep.vary] draw validated as a scenario of its "
        "own; as long when all their episodes end together), more than max_reset_s = 60 s: "
        "use fewer robots (or a scenario without [sweep.vary]), or raise max_reset_s"
    )
    with pytest.raises(ValueError, match=r"^num_envs: 100 robots of this scenario take about"):
        PathTrackingVectorEnv(num_envs=100, scenario=sc, max_reset_s=100 * per / 2)
    PathTrackingVectorEnv(num_envs=100, scenario=sc, max_reset_s=100 * per * 2)
    # without [sweep.vary] a million robots are within the default bound
    per, _ = PathTrackingVectorEnv(scenario=SCENARIOS["paper, no sweep"]()).config.reset_seconds()
    assert 1e6 * per <= MAX_RESET_S


@pytest.mark.parametrize("bad", [0, -1.0, float("nan"), "60", True])
def test_bad_max_reset_s(bad):
    with pytest.raises(ValueError, match=r"^max_reset_s: must be a number > 0, got"):
        PathTrackingVectorEnv(num_envs=2, scenario=SCENARIOS["paper, no sweep"](), max_reset_s=bad)

"""Stable-Baselines3 PPO on smctrack/PaperResidual-v0 (the ``rl`` extra; docs/gym.md, "Training
with Stable-Baselines3").

Trains PPO (SB3 defaults but ``n_steps`` and the batch) over ``--seeds`` training seeds on the
compiled vector env through :mod:`smctrack.envs.sb3`, then evaluates each policy
(deterministic) and the zero residual on ``--eval`` held-out episode seeds (10,000 + j, never
used in training) and reports the paired return difference with a 95 % confidence interval
(t over the held-out seeds, per training seed and pooled).  Writes ``rl_ppo.json`` and the
learning curve ``rl_ppo.png`` into ``--out``.

    python benchmarks/rl_ppo.py --steps 200000 --out /tmp/rl   # about 10 min on 2 cores
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

TASK = "smctrack/PaperResidual-v0"


def _returns(policy, kwargs: dict, seeds: list[int]) -> np.ndarray:
    """The first episode's return of each held-out seed (``policy(obs) -> actions``)."""
    from gymnasium.vector import AutoresetMode

    from smctrack.envs import PathTrackingVectorEnv

    venv = PathTrackingVectorEnv(
        num_envs=len(seeds), autoreset_mode=AutoresetMode.SAME_STEP, **kwargs
    )
    obs, _ = venv.reset(seed=seeds)
    total = np.zeros(len(seeds))
    live = np.ones(len(seeds), dtype=bool)
    while live.any():
        obs, r, te, tr, _ = venv.step(policy(obs))
        total[live] += r[live]
        live &= ~(te | tr)
    venv.close()
    return total


def _ci(d: np.ndarray) -> tuple[float, float, float]:
    from scipy import stats

    m = float(d.mean())
    half = float(stats.t.ppf(0.975, d.size - 1) * d.std(ddof=1) / np.sqrt(d.size))
    return m, m - half, m + half


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200_000, help="agent steps per training seed")
    ap.add_argument("--seeds", type=int, default=3, help="training seeds")
    ap.add_argument("--eval", type=int, default=20, help="held-out evaluation seeds")
    ap.add_argument("--envs", type=int, default=16, help="robots of the training vector env")
    ap.add_argument(
        "--log-std-init",
        type=float,
        default=-1.0,
        help="initial log std of the policy (0: SB3's default, a std of 1 = +-5 N m)",
    )
    ap.add_argument(
        "--no-norm-reward",
        action="store_true",
        help="train on the raw rewards (default: VecNormalize's running scale)",
    )
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()

    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    from smctrack.envs import TASKS
    from smctrack.envs.sb3 import make_sb3_vec_env

    torch.set_num_threads(1)
    a.out.mkdir(parents=True, exist_ok=True)
    kwargs = TASKS[TASK].env_kwargs()
    held_out = [10_000 + j for j in range(a.eval)]
    zero = _returns(lambda o: np.zeros((o.shape[0], 2)), kwargs, held_out)

    class Curve(BaseCallback):
        def __init__(self):
            super().__init__()
            self.points: list[tuple[int, float]] = []

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode" in info:
                    self.points.append((self.num_timesteps, float(info["episode"]["r"])))
            return True

    runs = []
    for seed in range(a.seeds):
        env = VecMonitor(make_sb3_vec_env(a.envs, **kwargs))  # (raw returns in the curve)
        if not a.no_norm_reward:
            env = VecNormalize(env, norm_obs=False, norm_reward=True)
        model = PPO(
            "MlpPolicy",
            env,
            n_steps=256,
            batch_size=512,
            seed=seed,
            device="cpu",
            policy_kwargs={"log_std_init": a.log_std_init},
        )
        curve = Curve()
        t0 = time.perf_counter()
        model.learn(total_timesteps=a.steps, callback=curve)
        wall = time.perf_counter() - t0
        env.close()
        learned = _returns(lambda o, m=model: m.predict(o, deterministic=True)[0], kwargs, held_out)
        d = learned - zero
        runs.append(
            {
                "seed": seed,
                "train_s": wall,
                "learned_mean": float(learned.mean()),
                "diff_mean_ci95": _ci(d),
                "curve": curve.points,
                "learned": learned.tolist(),
            }
        )
        print(f"seed {seed}: {wall:.0f} s, learned {learned.mean():.4f} vs zero "
              f"{zero.mean():.4f}, diff {_ci(d)}", flush=True)  # fmt: skip
    pooled = np.concatenate([np.array(r["learned"]) - zero for r in runs])
    out = {
        "task": TASK,
        "steps_per_seed": a.steps,
        "envs": a.envs,
        "log_std_init": a.log_std_init,
        "norm_reward": not a.no_norm_reward,
        "eval_seeds": held_out,
        "zero_mean": float(zero.mean()),
        "zero": zero.tolist(),
        "runs": runs,
        "pooled_diff_mean_ci95": _ci(pooled),
    }
    (a.out / "rl_ppo.json").write_text(json.dumps(out, indent=1))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
    for r in runs:
        pts = np.array(r["curve"])
        if pts.size:  # the mean return of the episodes that ended at the same step
            x = np.unique(pts[:, 0])
            y = np.array([pts[pts[:, 0] == v, 1].mean() for v in x])
            ax.plot(x, y, marker=".", label=f"PPO, seed {r['seed']}")
    ax.axhline(zero.mean(), color="k", ls="--", label="zero residual (held-out mean)")
    ax.set_xlabel("agent steps")
    ax.set_ylabel(f"episode return (mean of the {a.envs} robots)")
    ax.set_title(f"{TASK}: training episodes")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(a.out / "rl_ppo.png")
    print(json.dumps({k: out[k] for k in ("zero_mean", "pooled_diff_mean_ci95")}))


if __name__ == "__main__":
    main()

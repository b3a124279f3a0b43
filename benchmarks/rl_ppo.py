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
        "--eval-every",
        type=int,
        default=15_000,
        help="agent steps between the held-out evaluations of the learning curve",
    )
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
        """The training episodes' returns, and every ``--eval-every`` steps the held-out
        seeds' mean return difference to the zero residual (deterministic policy)."""

        def __init__(self):
            super().__init__()
            self.points: list[tuple[int, float]] = []
            self.held: list[tuple[int, float]] = []
            self._next = 0

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode" in info:
                    self.points.append((self.num_timesteps, float(info["episode"]["r"])))
            if self.num_timesteps >= self._next:
                self._next += a.eval_every
                m = self.model
                got = _returns(lambda o: m.predict(o, deterministic=True)[0], kwargs, held_out)
                self.held.append((self.num_timesteps, float((got - zero).mean())))
            return True

    runs = []
    for seed in range(0, 100 * a.seeds, 100):  # robots seed..seed+envs-1: disjoint streams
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
                "timesteps": model.num_timesteps,
                "learned_mean": float(learned.mean()),
                "diff_mean_ci95": _ci(d),
                "curve": curve.points,
                "held_out_curve": curve.held + [(model.num_timesteps, float(d.mean()))],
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

    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=120)
    for r in runs:
        pts = np.array(r["held_out_curve"])
        ax.plot(pts[:, 0], pts[:, 1], marker=".", label=f"PPO, training seed {r['seed']}")
    m, lo, hi = out["pooled_diff_mean_ci95"]
    end = runs[-1]["held_out_curve"][-1][0]
    ax.errorbar(
        [end], [m], yerr=[[m - lo], [hi - m]], color="k", capsize=4, label="pooled, 95 % CI"
    )
    ax.axhline(0.0, color="k", ls="--", lw=0.8, label="zero residual (the law alone)")
    ax.set_xlabel("agent steps (10 ms each)")
    ax.set_ylabel("return - zero residual's")
    ax.set_title(f"{TASK}: {a.eval} held-out episodes")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(a.out / "rl_ppo.png")
    print(json.dumps({k: out[k] for k in ("zero_mean", "pooled_diff_mean_ci95")}))


if __name__ == "__main__":
    main()

"""``PathTrackingVectorEnv``: N robots stepped by one compiled call (docs/gym.md).

Robot i is the single :class:`~smctrack.envs.PathTrackingEnv` reset with robot i's seed
(``seed + i`` for ``reset(seed=seed)``): the same draws, the same kernel, the same bits.
Autoreset follows Gymnasium's ``next-step`` mode: the step after a robot's episode ends starts
its next episode (the action is ignored, reward 0, neither terminated nor truncated).
"""

from __future__ import annotations

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from ..engine.batch import rows_to_metrics
from ..kernel.layouts import LANES
from ._kernel import N_ROWS, first_bad_action
from .tracking import EnvConfig, check_actions, check_reset_options

__all__ = ["PathTrackingVectorEnv", "MAX_SAMPLE_BYTES", "MAX_RESET_S"]

#: default bound [bytes] of the per-robot noise and reference samples a vector env keeps
#: (``max_sample_bytes``, docs/gym.md)
MAX_SAMPLE_BYTES = 2e9
#: default bound [s] of the estimated time of a reset (``max_reset_s``, docs/gym.md)
MAX_RESET_S = 60.0


def _seconds(x: float) -> str:
    return f"{x:.0f}" if x >= 10 else f"{x:.2g}"


class PathTrackingVectorEnv(VectorEnv):
    """``num_envs`` robots of a scenario (arguments of :class:`~smctrack.envs.EnvConfig`);
    ``threads``: threads a step uses (default None: one per
    :data:`~smctrack.envs._kernel.ROBOTS_PER_THREAD` robots, up to the cores; docs/gym.md);
    ``max_sample_bytes``: the bound of :meth:`EnvConfig.sample_bytes` (``ValueError`` naming
    ``num_envs`` above it); ``max_reset_s``: the bound of the estimated time of a reset
    (:meth:`EnvConfig.reset_seconds` per robot; ``ValueError`` naming ``num_envs`` above it).

    ``info`` of a step: ``t`` (N,) [s]; where an episode ended, ``metrics`` (an object array:
    the dict of :func:`smctrack.simulate_batch` for that robot, None elsewhere) with its mask
    ``_metrics``; after a reset, ``episode_seed`` (N,).
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int = 1,
        render_mode: str | None = None,
        threads: int | None = None,
        max_sample_bytes: float = MAX_SAMPLE_BYTES,
        max_reset_s: float = MAX_RESET_S,
        **kwargs,
    ):
        if isinstance(num_envs, bool) or not isinstance(num_envs, int | np.integer) or num_envs < 1:
            raise ValueError(f"num_envs: must be an integer >= 1, got {num_envs!r}")
        if threads is not None and (
            isinstance(threads, bool) or not isinstance(threads, int | np.integer) or threads < 1
        ):
            raise ValueError(f"threads: must be an integer >= 1 or None, got {threads!r}")
        if render_mode is not None:
            raise ValueError(f"render_mode: the vector env does not render, got {render_mode!r}")
        if isinstance(max_sample_bytes, bool) or not (
            isinstance(max_sample_bytes, int | float | np.integer | np.floating)
            and max_sample_bytes > 0
        ):
            raise ValueError(f"max_sample_bytes: must be a number > 0, got {max_sample_bytes!r}")
        if isinstance(max_reset_s, bool) or not (
            isinstance(max_reset_s, int | float | np.integer | np.floating) and max_reset_s > 0
        ):
            raise ValueError(f"max_reset_s: must be a number > 0, got {max_reset_s!r}")
        state = 8 * N_ROWS * LANES * -(-int(num_envs) // LANES)  # the blocks' work buffers
        if state > max_sample_bytes:  # (a bare MemoryError from numpy before)
            raise ValueError(
                f"num_envs: {num_envs} robots keep {state / 1e9:.3g} GB of state "
                f"({8 * N_ROWS} bytes each), more than max_sample_bytes = "
                f"{max_sample_bytes / 1e9:.3g} GB: use fewer robots, or raise max_sample_bytes"
            )
        self.config = EnvConfig(**kwargs)
        need = self.config.sample_bytes(int(num_envs))
        if need > max_sample_bytes:
            raise ValueError(
                f"num_envs: {num_envs} robots of this scenario keep {need / 1e9:.3g} GB of "
                f"noise and reference samples ({self.config.base_reference.t.size} samples "
                f"each), more than max_sample_bytes = {max_sample_bytes / 1e9:.3g} GB: use "
                "fewer robots or a shorter final_time, or raise max_sample_bytes"
            )
        from ..engine.memory import ENV_VAR, PROCESS_BYTES, VECTOR_ROBOT_BYTES, check_memory

        check_memory(  # (1e6 robots reset for minutes, then kept 4 GB)
            PROCESS_BYTES + int(num_envs) * VECTOR_ROBOT_BYTES + need,
            f"num_envs: {num_envs} robots",
            f"use fewer robots, or raise {ENV_VAR}",
            verb="need",
        )
        per, what = self.config.reset_seconds()
        if num_envs * per > max_reset_s:  # (1e6 robots of a drawn scenario reset for minutes)
            hint = " (or a scenario without [sweep.vary])" if self.config.plan else ""
            raise ValueError(
                f"num_envs: {num_envs} robots of this scenario take about "
                f"{_seconds(num_envs * per)} s to reset ({per * 1e3:.2g} ms a robot: {what}; "
                f"as long when all their episodes end together), more than max_reset_s = "
                f"{max_reset_s:g} s: use fewer robots{hint}, or raise max_reset_s"
            )
        self.num_envs = int(num_envs)
        self.render_mode = None
        self.single_observation_space, self.single_action_space = self.config.spaces()
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._batch = self.config.batch(self.num_envs, record=False)
        if threads is not None:
            self._batch.threads = int(threads)
        self._t = self._batch.shared["t"]
        self._rngs: list[np.random.Generator] = []
        self._none = np.zeros(self.num_envs, dtype=bool)  # no robot restarts (never written)
        self._restart, self._n_restart = self._none, 0
        self._seeds = np.zeros(self.num_envs, dtype=np.int64)

    def _new_episodes(self, robots) -> None:
        """Draw and load the next episode of each robot in ``robots`` from its generator."""
        robots = np.asarray(robots, dtype=np.int64).reshape(-1)
        rngs = self._rngs
        seeds = [int(rngs[i].integers(2**62)) for i in robots.tolist()]
        self._seeds[robots] = seeds
        self.config.load_episodes(self._batch, robots, seeds)

    def reset(self, *, seed=None, options=None):
        """``seed``: None, an int (robot i gets ``seed + i``) or one seed per robot."""
        check_reset_options(options)
        super().reset(seed=int(seed) if isinstance(seed, int | np.integer) else None)
        N = self.num_envs
        seeds: list[int | None]
        if seed is None:
            seeds = [None] * N
        elif isinstance(seed, int | np.integer):
            seeds = [int(seed) + i for i in range(N)]
        else:
            seeds = list(seed)
            if len(seeds) != N:
                raise ValueError(f"seed: expected {N} seeds, got {len(seeds)}")
        self._rngs = [seeding.np_random(s)[0] for s in seeds]
        self._new_episodes(range(N))
        self._batch.step(np.zeros((N, 2)), np.ones(N, dtype=bool))
        self._restart, self._n_restart = self._none, 0
        info = {"t": np.full(N, self._t[0]), "episode_seed": self._seeds.copy()}
        return self._batch.obs.copy(), info

    def close_extras(self, **kwargs):
        self._batch.close()

    def _checked(self, actions) -> np.ndarray:
        """The actions as a (N, 2) float array, or the ``ValueError`` of :func:`check_actions`
        (the kernel clips them to the box).  A real array of the right shape takes the fast
        path; anything else (lists, complex or object arrays) goes through
        :func:`check_actions`."""
        if isinstance(actions, np.ndarray) and actions.dtype.kind == "f":
            a = np.ascontiguousarray(actions, dtype=np.float64)
            if a.shape == (self.num_envs, 2) and first_bad_action(a) < 0:
                return a
        return check_actions(actions, self.num_envs, self.config.bound)  # converts or raises

    def step(self, actions):
        if not self._rngs:
            raise RuntimeError("step: call reset() first")
        a = self._checked(actions)
        restart, n_restart = self._restart, self._n_restart
        if n_restart:
            self._new_episodes(np.flatnonzero(restart))
        bt = self._batch
        n_ended = bt.step(a, restart)
        info: dict = {"t": bt.t_now.copy()}
        if n_restart:
            info["episode_seed"] = self._seeds.copy()
            info["_episode_seed"] = restart.copy()
        self._n_restart = n_ended
        if n_ended:
            self._restart = bt.terminated | bt.truncated
            ended = np.flatnonzero(self._restart)
            metrics = np.full(self.num_envs, None, dtype=object)
            for i, m in zip(ended, rows_to_metrics(bt.res[ended]), strict=True):
                metrics[i] = m
            info["metrics"] = metrics
            info["_metrics"] = self._restart.copy()
        else:
            self._restart = self._none
        return bt.obs.copy(), bt.reward.copy(), bt.terminated.copy(), bt.truncated.copy(), info

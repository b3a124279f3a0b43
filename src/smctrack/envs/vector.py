"""``PathTrackingVectorEnv``: N robots stepped by one compiled call (docs/gym.md).

Robot i is the single :class:`~smctrack.envs.PathTrackingEnv` reset with robot i's seed
(``seed + i`` for ``reset(seed=seed)``), and reset without a seed after that continues its
generator, as Gymnasium's ``SyncVectorEnv`` of single envs does: the same draws, the same
kernel, the same bits.  Autoreset follows Gymnasium's ``next-step`` mode by default (the step
after a robot's episode ends starts its next episode: the action is ignored, reward 0, neither
terminated nor truncated) or its ``same-step`` mode (``autoreset_mode=AutoresetMode.SAME_STEP``:
the step that ends an episode returns the next episode's first observation, the last one in
``info["final_obs"]``); ``reset(options={"reset_mask": m})`` resets the robots of ``m`` only.
"""

from __future__ import annotations

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from ..engine.batch import rows_to_metrics
from ..kernel.layouts import LANES
from ._kernel import N_ROWS, first_bad_action
from .tracking import EnvConfig, check_actions, check_keywords, check_reset_options

__all__ = ["PathTrackingVectorEnv", "MAX_SAMPLE_BYTES", "MAX_RESET_S", "VECTOR_RESET_OPTIONS"]

#: the options the vector env's ``reset`` takes (Gymnasium's vector API)
VECTOR_RESET_OPTIONS = ("reset_mask",)
#: the autoreset modes of the vector env (Gymnasium's ``AutoresetMode``)
AUTORESET_MODES = (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP)
#: the vector env's own keyword arguments (besides :class:`EnvConfig`'s)
_OWN_KEYWORDS = (
    "num_envs", "render_mode", "threads", "max_sample_bytes", "max_reset_s", "autoreset_mode"
)  # fmt: skip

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

    ``autoreset_mode``: ``AutoresetMode.NEXT_STEP`` (default) or ``SAME_STEP`` (or their
    values, ``"NextStep"``, ``"SameStep"``).

    ``info`` of a step: ``t`` (N,) [s] with its mask ``_t``; where an episode ended,
    ``metrics`` (an object array: the dict of :func:`smctrack.simulate_batch` for that robot,
    None elsewhere) with its mask ``_metrics``; after a reset, ``episode_seed`` (N,) with
    ``_episode_seed``.  In same-step mode the ended robots' last observations are in
    ``final_obs`` (an object array) and their ``t`` and ``metrics`` in ``final_info``, each with
    its mask; ``t`` and ``episode_seed`` are then those of the new episodes.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int = 1,
        render_mode: str | None = None,
        threads: int | None = None,
        max_sample_bytes: float = MAX_SAMPLE_BYTES,
        max_reset_s: float = MAX_RESET_S,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        **kwargs,
    ):
        check_keywords(kwargs, _OWN_KEYWORDS)
        try:
            mode = AutoresetMode(autoreset_mode)
        except ValueError:
            mode = None
        if mode not in AUTORESET_MODES:
            allowed = ", ".join(f"AutoresetMode.{m.name} ({m.value!r})" for m in AUTORESET_MODES)
            raise ValueError(f"autoreset_mode: must be one of {allowed}, got {autoreset_mode!r}")
        self.autoreset_mode = mode
        self.metadata = {**type(self).metadata, "autoreset_mode": mode}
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
        self._rngs: list[np.random.Generator | None] = [None] * self.num_envs
        self._was_reset = False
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

    def _reset_mask(self, options) -> np.ndarray | None:
        """The robots ``options["reset_mask"]`` names (a bool array of shape (num_envs,) with
        one True at least, as Gymnasium's vector envs take it), None for all."""
        check_reset_options(options, VECTOR_RESET_OPTIONS)
        if not options or "reset_mask" not in options:
            return None
        m = options["reset_mask"]
        N = self.num_envs
        if not (isinstance(m, np.ndarray) and m.dtype == np.bool_ and m.shape == (N,)):
            got = f"{type(m).__name__} {getattr(m, 'dtype', '')} {getattr(m, 'shape', '')}"
            raise ValueError(
                f"options: reset_mask: expected a numpy bool array of shape ({N},), "
                f"got {' '.join(got.split())}"
            )
        if not m.any():
            raise ValueError("options: reset_mask: must have one True value at least")
        return m.copy()

    def reset(self, *, seed=None, options=None):
        """``seed``: None (each robot's generator goes on; the first reset seeds them from the
        OS), an int (robot i gets ``seed + i``) or one seed (or None) per robot;
        ``options={"reset_mask": m}``: reset the robots where ``m`` (bool (N,)) is set only,
        the others keep their episodes."""
        mask = self._reset_mask(options)
        if mask is not None and not self._was_reset:
            raise ValueError(
                "options: reset_mask: the first reset() starts every robot (call it without "
                "reset_mask)"
            )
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
        robots = np.arange(N) if mask is None else np.flatnonzero(mask)
        for i in robots.tolist():
            if seeds[i] is not None or self._rngs[i] is None:  # (None: the stream goes on)
                self._rngs[i] = seeding.np_random(seeds[i])[0]
        self._new_episodes(robots)
        if mask is None:
            self._batch.step(np.zeros((N, 2)), np.ones(N, dtype=bool))
            self._restart, self._n_restart = self._none, 0
            mask = np.ones(N, dtype=bool)
        else:
            self._batch.start_only(mask)
            restart = self._restart & ~mask
            self._n_restart = int(restart.sum())
            self._restart = restart if self._n_restart else self._none
        self._was_reset = True
        info = {
            "t": self._batch.t_now.copy(),
            "_t": mask.copy(),
            "episode_seed": self._seeds.copy(),
            "_episode_seed": mask.copy(),
        }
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
        return check_actions(actions, self.num_envs, self.config.action_limit)

    def _advance(self, a: np.ndarray, restart: np.ndarray) -> int:
        """One agent step: the robots of ``restart`` start (their episodes loaded), the others
        hold ``a`` over ``agent_period`` control periods in the kernel (a robot whose episode
        ends within them is left there); the batch's ``reward`` is the sum over the periods.
        Returns the number of robots whose episode ended."""
        return self._batch.step(a, restart)

    def _metrics(self, ended: np.ndarray) -> np.ndarray:
        metrics = np.full(self.num_envs, None, dtype=object)
        idx = np.flatnonzero(ended)
        for i, m in zip(idx, rows_to_metrics(self._batch.res[idx]), strict=True):
            metrics[i] = m
        return metrics

    def step(self, actions):
        if not self._was_reset:
            raise RuntimeError("step: call reset() first")
        a = self._checked(actions)
        if self.autoreset_mode == AutoresetMode.SAME_STEP:
            return self._step_same(a)
        restart, n_restart = self._restart, self._n_restart
        if n_restart:
            self._new_episodes(np.flatnonzero(restart))
        bt = self._batch
        n_ended = self._advance(a, restart)
        info: dict = {"t": bt.t_now.copy(), "_t": np.ones(self.num_envs, dtype=bool)}
        if n_restart:
            info["episode_seed"] = self._seeds.copy()
            info["_episode_seed"] = restart.copy()
        self._n_restart = n_ended
        if n_ended:
            self._restart = bt.terminated | bt.truncated
            info["metrics"] = self._metrics(self._restart)
            info["_metrics"] = self._restart.copy()
        else:
            self._restart = self._none
        return bt.obs.copy(), bt.reward.copy(), bt.terminated.copy(), bt.truncated.copy(), info

    def _step_same(self, a: np.ndarray):
        """A step in same-step mode: the robots whose episode ends start the next one at once
        (their last observation and info in ``final_obs``, ``final_info``)."""
        bt = self._batch
        n_ended = self._advance(a, self._none)
        obs, reward = bt.obs.copy(), bt.reward.copy()
        terminated, truncated = bt.terminated.copy(), bt.truncated.copy()
        ones = np.ones(self.num_envs, dtype=bool)
        info: dict = {"t": bt.t_now.copy(), "_t": ones}
        if n_ended:
            ended = terminated | truncated
            final_obs = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(ended).tolist():
                final_obs[i] = obs[i].copy()
            final_info = {
                "t": info["t"],
                "_t": ended.copy(),
                "metrics": self._metrics(ended),
                "_metrics": ended.copy(),
            }
            self._new_episodes(np.flatnonzero(ended))
            bt.start_only(ended)
            obs[ended] = bt.obs[ended]
            info = {
                "t": bt.t_now.copy(),
                "_t": ones,
                "final_obs": final_obs,
                "_final_obs": ended.copy(),
                "final_info": final_info,
                "_final_info": ended.copy(),
                "episode_seed": self._seeds.copy(),
                "_episode_seed": ended.copy(),
            }
        return obs, reward, terminated, truncated, info

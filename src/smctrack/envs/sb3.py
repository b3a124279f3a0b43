"""A Stable-Baselines3 ``VecEnv`` over the compiled vector env (the ``rl`` extra:
``pip install 'smctrack[rl]'``; docs/gym.md, "Stable-Baselines3").

``make_sb3_vec_env(num_envs, **kwargs)`` (or :func:`sb3_vec_env` of a
:class:`~smctrack.envs.PathTrackingVectorEnv`) steps all robots in one compiled call and gives
what SB3's ``DummyVecEnv`` over single envs gives, transition for transition: the vector env
runs in Gymnasium's same-step autoreset mode, so the step that ends an episode returns the next
episode's first observation, with the exact last one in ``info["terminal_observation"]`` and
``info["TimeLimit.truncated"]`` where the episode was truncated, not terminated; ``seed(s)``
seeds the next reset as ``DummyVecEnv`` does (robot i: ``s + i``; reset without a seed goes on
with each robot's generator).

The robots are one environment object: ``get_attr``, ``set_attr`` and ``env_method`` reach
the :class:`~smctrack.envs.PathTrackingVectorEnv` (once) and give its value for each index;
``set_attr`` sets it for every robot or refuses a subset; ``env_is_wrapped`` is False (no
Gymnasium wrapper sits between; wrap the adapter in ``VecMonitor`` for episode statistics).
SB3 is imported when the adapter is made, with one line naming the extra when it is missing.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode

from .vector import PathTrackingVectorEnv

__all__ = ["make_sb3_vec_env", "sb3_vec_env", "SB3_MISSING"]

#: the message of the ``ImportError`` without Stable-Baselines3
SB3_MISSING = "smctrack.envs.sb3 needs stable-baselines3: pip install 'smctrack[rl]'"


def _vec_env_base() -> type:
    try:
        from stable_baselines3.common.vec_env import VecEnv
    except ImportError:
        raise ImportError(SB3_MISSING) from None
    return VecEnv


def _adapter_class() -> type:
    VecEnv = _vec_env_base()

    class SB3VecEnv(VecEnv):  # type: ignore[valid-type, misc]  # SB3 has no stubs here
        """SB3's ``VecEnv`` over a :class:`PathTrackingVectorEnv` in same-step mode."""

        def __init__(self, venv: PathTrackingVectorEnv):
            if venv.autoreset_mode != AutoresetMode.SAME_STEP:
                raise ValueError(
                    "venv: the SB3 adapter needs autoreset_mode=AutoresetMode.SAME_STEP "
                    f"(exact terminal observations), got {venv.autoreset_mode}"
                )
            self.venv = venv
            self._actions: np.ndarray | None = None
            super().__init__(venv.num_envs, venv.single_observation_space,
                             venv.single_action_space)  # fmt: skip

        def reset(self):
            seeds = list(self._seeds)
            seed: Any = None if all(s is None for s in seeds) else seeds
            options = [o for o in self._options if o]
            if options:
                raise ValueError(
                    "options: the vector env's reset takes no per-robot options, got "
                    f"{options[0]!r}"
                )
            obs, info = self.venv.reset(seed=seed)
            self.reset_infos = [{"episode_seed": int(s)} for s in info["episode_seed"]]
            self._reset_seeds()
            self._reset_options()
            return obs

        def step_async(self, actions: np.ndarray) -> None:
            self._actions = actions

        def step_wait(self):
            if self._actions is None:
                raise RuntimeError("step_wait: call step_async() first")
            obs, reward, terminated, truncated, info = self.venv.step(self._actions)
            self._actions = None
            dones = terminated | truncated
            infos: list[dict[str, Any]] = [{"TimeLimit.truncated": False} for _ in dones]
            if dones.any():
                final_obs, final = info["final_obs"], info["final_info"]
                seeds = info["episode_seed"]
                for i in np.flatnonzero(dones).tolist():
                    d = infos[i]
                    d["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
                    d["terminal_observation"] = final_obs[i]
                    d["t"] = float(final["t"][i])
                    d["metrics"] = final["metrics"][i]
                    self.reset_infos[i] = {"episode_seed": int(seeds[i])}
            return obs, reward.astype(np.float32), dones, infos

        def close(self) -> None:
            self.venv.close()

        def _n(self, indices) -> int:
            return len(list(self._get_indices(indices)))

        def get_attr(self, attr_name: str, indices=None) -> list[Any]:
            return [getattr(self.venv, attr_name)] * self._n(indices)

        def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
            if self._n(indices) != self.num_envs:
                raise ValueError(
                    f"indices: the {self.num_envs} robots are one environment; set_attr "
                    f"{attr_name!r} for all of them (indices=None)"
                )
            setattr(self.venv, attr_name, value)

        def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs):
            out = getattr(self.venv, method_name)(*method_args, **method_kwargs)
            return [out] * self._n(indices)

        def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
            return [isinstance(self.venv, wrapper_class)] * self._n(indices)

        def get_images(self):
            return [None] * self.num_envs

    return SB3VecEnv


def sb3_vec_env(venv: PathTrackingVectorEnv):
    """SB3's ``VecEnv`` over ``venv`` (made with ``autoreset_mode=AutoresetMode.SAME_STEP``)."""
    return _adapter_class()(venv)


def make_sb3_vec_env(num_envs: int = 1, **kwargs):
    """A :class:`PathTrackingVectorEnv` of ``num_envs`` robots (its arguments, ``kwargs``) in
    same-step mode, as SB3's ``VecEnv``."""
    _vec_env_base()  # (the missing extra named before the env is built)
    kwargs.setdefault("autoreset_mode", AutoresetMode.SAME_STEP)
    return sb3_vec_env(PathTrackingVectorEnv(num_envs=num_envs, **kwargs))

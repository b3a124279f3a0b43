"""``PathTrackingEnv``: one robot of a scenario as a Gymnasium environment (docs/gym.md).

The episode is the closed loop of :func:`smctrack.simulate` cut open at the control samples:
each step holds the torques of one control period.  The plant, the disturbances, the motor,
the noise and the metrics are the project's own (:mod:`smctrack.envs._kernel`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import cached_property

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..control.smc import CONTROLLERS, KINEMATIC, LawParams
from ..engine.batch import batch_arrays
from ..engine.fastmath import check_precision
from ..engine.metrics import compute_metrics
from ..engine.records import run_result
from ..engine.result import Result
from ..engine.simulate import N_SIGNALS, Setup
from ..studies.scenario import Scenario
from ..studies.sweep import SweepPlan, run_rng, run_scenario_of
from ._kernel import (
    ACTION_MODES,
    DIVERGED,
    FINISHED,
    N_OBS,
    OBS_NAMES,
    RobotBatch,
    StepParams,
)

__all__ = [
    "EnvConfig",
    "PathTrackingEnv",
    "DEFAULT_TORQUE_BOUND",
    "MAX_TORQUE_BOUND",
    "MAX_STEP_REWARD",
    "check_actions",
    "check_reset_options",
    "check_keywords",
    "OBS_SCALES",
    "OBS_CLIP",
]

#: the action bound [N m] when the scenario has no torque limit and none is given
DEFAULT_TORQUE_BOUND = 50.0
#: the largest action bound [N m]: the action box is float32
MAX_TORQUE_BOUND = float(np.finfo(np.float32).max)
#: the largest |reward| of a step that the weights may allow (:meth:`EnvConfig.worst_reward`)
MAX_STEP_REWARD = 1e300
#: the options ``reset`` takes (the single env: none; ``reset(options=...)`` refuses any other
#: key; the vector env takes ``reset_mask``, :data:`smctrack.envs.vector.VECTOR_RESET_OPTIONS`)
RESET_OPTIONS: tuple[str, ...] = ()
#: the scale of each observation column with ``normalize_obs=True`` (docs/gym.md): the
#: observation is x / scale, clipped to +-:data:`OBS_CLIP` (the phase is in [0, 1] already)
OBS_SCALES = {
    "e1": 0.1,  # m
    "e2": 0.1,  # m
    "e3": 0.5,  # rad
    "e_u": 0.5,  # m/s
    "e_w": 1.0,  # rad/s
    "u": 0.5,  # m/s
    "w": 1.0,  # rad/s
    "u_r": 0.5,  # m/s
    "w_r": 1.0,  # rad/s
    "phase": 1.0,
}
#: the bound of a normalised observation (``normalize_obs=True``)
OBS_CLIP = 10.0
#: [sweep.vary] paths that would change the time grid shared by all episodes
_GRID_FIELDS = ("final_time", "control.period", "control.substeps", "control.state_bound")
#: [sweep.vary] paths after which each episode needs its own reference samples
_REF_FIELDS = ("reference", "robot.d", "trajectories")
#: robots whose drawn setups one batch_arrays call turns into rows (EnvConfig.load_episodes)
LOAD_CHUNK = 4096
#: seconds of a reset (or an autoreset) per robot, measured on the 2-core test host, busy
#: (docs/gym.md, "Cost and limits"): its generator and episode seed, its rows
#: (:meth:`EnvConfig.reset_seconds`)
RESET_S_ROBOT = 3e-5
#: ... and with [sweep.vary]: the robot's drawn scenario, validated, and its setup
RESET_S_DRAWN_ROBOT = 2.5e-4
#: ... per sample of a robot's noise samples, and of its reference samples (a drawn path)
RESET_S_NOISE_SAMPLE, RESET_S_REFERENCE_SAMPLE = 1e-7, 1.7e-6


def _resolve(scenario) -> Scenario:
    if isinstance(scenario, Scenario):
        return scenario
    if not isinstance(scenario, str):
        raise ValueError(
            f"scenario: expected a built-in name, a TOML file or a Scenario, "
            f"got {type(scenario).__name__}"
        )
    from ..studies.reproduce import resolve_scenario

    try:
        return resolve_scenario(scenario)
    except (ValueError, OSError) as exc:
        msg = str(exc)  # the loader's message may already start with "scenario: "
        raise ValueError(msg if msg.startswith("scenario: ") else f"scenario: {msg}") from None


def _number(name: str, value) -> float:
    """``value`` as a float, or ``ValueError`` naming ``name``."""
    if isinstance(value, bool):
        raise ValueError(f"{name}: expected a number, got {value!r}")
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number, got {value!r}") from None


def check_actions(action, num_envs: int | None, bound: float) -> np.ndarray:
    """The action(s) as a (N, 2) float array clipped to ``[-bound, bound]`` [N m]:
    ``num_envs`` None for the single env (shape (2,)), else the vector env's (num_envs, 2).
    ``ValueError`` starting ``action:`` for a wrong shape, non-numbers or a non-finite value
    (naming the env index in the vector env)."""
    shape = (2,) if num_envs is None else (num_envs, 2)
    want = f"shape {shape} (tau_r, tau_l per robot) [N m], each finite, clipped to +-{bound:g}"
    try:
        raw = action if isinstance(action, np.ndarray) else np.asarray(action)
    except (TypeError, ValueError, OverflowError):  # ragged lists, ...
        raw = None
    # complex values (converted with a ComplexWarning, their imaginary part dropped) and text
    if raw is not None and raw.dtype.kind not in "biufO":
        raise ValueError(
            f"action: expected numbers of {want}, got dtype {raw.dtype} (real numbers only)"
        )
    try:
        a = np.asarray(raw if raw is not None else action, dtype=float)
    except OverflowError:  # (10**400)
        raise ValueError(
            f"action: expected {want}, got a number beyond the float range (+-1.8e308)"
        ) from None
    except (TypeError, ValueError):
        got = " ".join(repr(action).split())
        raise ValueError(f"action: expected numbers of {want}, got {got:.80}") from None
    if a.shape != shape:
        raise ValueError(f"action: expected {want}, got shape {a.shape}")
    bad = ~np.isfinite(a)
    if bad.any():
        if num_envs is None:
            raise ValueError(f"action: must be finite ({want}), got {a.tolist()}")
        envs = np.flatnonzero(bad.any(axis=1))
        more = f" (and {envs.size - 1} more envs)" if envs.size > 1 else ""
        raise ValueError(
            f"action: must be finite ({want}), got {a[envs[0]].tolist()} for env "
            f"{int(envs[0])}{more}"
        )
    return np.clip(a.reshape(-1, 2), -bound, bound)


def check_keywords(kwargs: dict, extra: tuple[str, ...] = ()) -> None:
    """``ValueError`` naming an unknown keyword argument of the environments and the allowed
    ones (:class:`EnvConfig`'s fields and ``extra``, the env's own) instead of a bare
    ``TypeError`` from the config."""
    known = [f.name for f in dataclasses.fields(EnvConfig)]
    unknown = sorted(set(kwargs) - set(known))
    if unknown:
        allowed = ", ".join(sorted([*known, *extra]))
        raise ValueError(f"{unknown[0]}: unknown argument of the environment (allowed: {allowed})")


def check_reset_options(options, allowed_keys: tuple[str, ...] = RESET_OPTIONS) -> None:
    """``ValueError`` naming the allowed options (``allowed_keys``; the single env's
    :data:`RESET_OPTIONS`: none) for any ``reset(options=...)`` other than None, an empty
    dict or a dict of allowed keys (they were ignored silently)."""
    if options is None or (isinstance(options, dict) and not (set(options) - set(allowed_keys))):
        return
    allowed = ", ".join(allowed_keys) or "none"
    bad = (set(options) - set(allowed_keys)) if isinstance(options, dict) else None
    got = sorted(map(repr, bad)) if bad is not None else [repr(options)]
    raise ValueError(
        f"options: unknown reset option {', '.join(got)[:120]} (allowed: {allowed}; "
        "an episode's draw is set by seed=)"
    )


@dataclass(frozen=True)
class EnvConfig:
    """The validated arguments of the environments (docs/gym.md): ``scenario`` (a built-in
    name, a TOML file or a Scenario), ``action`` (``"torque"`` or ``"residual"``),
    ``controller`` (a label of the scenario's [controllers] or a registry name; its kinematic
    loop gives the observation in both modes and its torques the base of ``residual``),
    ``reward_weights`` (w_pos, w_vel, w_tau >= 0), ``torque_bound`` [N m] of the action box
    (default: the scenario's torque limit, else :data:`DEFAULT_TORQUE_BOUND`) and
    ``divergence_penalty`` (the reward of the step that diverges is minus it), ``precision``
    (``"exact"``, the default: bit for bit ``simulate``; ``"fast"``: the step kernel's
    fast-math variant, :func:`smctrack.engine.fastmath.fast_variant`).
    ``ValueError`` naming the argument for any bad one."""

    scenario: Scenario | str = "paper"
    action: str = "residual"
    controller: str = "tntsm"
    reward_weights: tuple[float, ...] = (1.0, 0.1, 1e-6)
    torque_bound: float | None = None
    divergence_penalty: float = 100.0
    precision: str = "exact"
    agent_period: int = 1
    action_scale: float | None = None
    normalize_obs: bool = False

    def __post_init__(self):
        check_precision(self.precision)
        k = self.agent_period
        if isinstance(k, bool) or not isinstance(k, int | np.integer) or not 1 <= k <= 10**6:
            raise ValueError(f"agent_period: must be an integer >= 1 (control periods), got {k!r}")
        object.__setattr__(self, "agent_period", int(k))
        if self.action_scale is not None:
            a = _number("action_scale", self.action_scale)
            if not (math.isfinite(a) and 0 < a <= MAX_TORQUE_BOUND):
                raise ValueError(f"action_scale: must be a finite number > 0 [N m], got {a}")
            if self.torque_bound is not None:
                raise ValueError(
                    "action_scale: give torque_bound (an action in N m) or action_scale (an "
                    "action in [-1, 1] times action_scale N m), not both"
                )
            object.__setattr__(self, "action_scale", a)
        if not isinstance(self.normalize_obs, bool | np.bool_):
            raise ValueError(f"normalize_obs: must be True or False, got {self.normalize_obs!r}")
        sc = _resolve(self.scenario)
        object.__setattr__(self, "scenario", sc)
        if sc.plant.kind != "reduced":  # (the env stepped the reduced plant without saying so)
            raise ValueError(
                f"scenario: plant.kind: the environments step the reduced plant's compiled "
                f"kernel; the {sc.plant.kind} plant has none (use a scenario with [plant] kind = "
                '"reduced")'
            )
        vary = sc.sweep.vary if sc.sweep else {}
        pack = [t for t in ("sensing", "actuation") if getattr(sc, t) is not None]
        pack += [f"sweep.vary.{p}" for p in vary if p.startswith(("sensing.", "actuation."))]
        if pack:  # (the step kernel would run without the chain, silently)
            raise ValueError(
                f"scenario: {pack[0]}: the environments do not run the realism pack "
                "([sensing], [actuation]) yet; use a scenario without those tables (simulate, "
                "simulate_batch, sweep and compare run it)"
            )
        if self.action not in ACTION_MODES:
            raise ValueError(f"action: must be one of {ACTION_MODES}, got {self.action!r}")
        known = sorted(set(sc.controllers) | set(CONTROLLERS))
        if not isinstance(self.controller, str) or self.controller not in known:
            raise ValueError(f"controller: unknown {self.controller!r} (known: {', '.join(known)})")
        if CONTROLLERS[self.law.kind].code == KINEMATIC:
            raise ValueError("controller: the kinematic-only bound takes no torques")
        try:
            w = np.asarray(self.reward_weights, dtype=float)
        except (TypeError, ValueError):
            w = np.zeros(0)  # not numbers: the message below
        if w.shape != (3,) or not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ValueError(
                "reward_weights: expected 3 finite numbers >= 0 (w_pos, w_vel, w_tau), "
                f"got {self.reward_weights!r}"
            )
        object.__setattr__(self, "reward_weights", tuple(float(v) for v in w))
        if self.torque_bound is not None:
            tb = _number("torque_bound", self.torque_bound)
            if not (math.isfinite(tb) and tb > 0):
                raise ValueError(f"torque_bound: must be a finite number > 0, got {tb}")
            if tb > MAX_TORQUE_BOUND:  # (Gymnasium: "Box low is out of bounds")
                raise ValueError(
                    f"torque_bound: at most {MAX_TORQUE_BOUND:.4g} N m (the action box is "
                    f"float32), got {tb:g}"
                )
            object.__setattr__(self, "torque_bound", tb)
        elif self.bound > MAX_TORQUE_BOUND:
            raise ValueError(
                f"torque_bound: the scenario's control.torque_limit = {self.bound:g} N m is "
                f"beyond the float32 action box (at most {MAX_TORQUE_BOUND:.4g}); give "
                "torque_bound"
            )
        worst = self.worst_reward()
        if not worst <= MAX_STEP_REWARD:
            scale = self._reward_scale()
            most = ", ".join(f"{MAX_STEP_REWARD / (3 * v):.3g}" for v in scale)
            raise ValueError(
                f"reward_weights: {self.reward_weights!r} let the reward of a step reach "
                f"{-worst:.3g} (at most {MAX_STEP_REWARD:.0e} in magnitude allowed, for errors "
                f"up to 2 x control.state_bound and torques up to the bound); each weight at "
                f"most ({most})"
            )
        pen = _number("divergence_penalty", self.divergence_penalty)
        if not (math.isfinite(pen) and pen >= 0):
            raise ValueError(f"divergence_penalty: must be a finite number >= 0, got {pen}")
        object.__setattr__(self, "divergence_penalty", pen)
        for path in sc.sweep.vary if sc.sweep else ():
            if path.startswith(_GRID_FIELDS):
                raise ValueError(
                    f"scenario: sweep.vary.{path}: the episodes of an environment share one "
                    "time grid (final_time and [control] cannot be drawn)"
                )

    def _reward_scale(self) -> tuple[float, float, float]:
        """What each weight multiplies in the largest |reward| of a step: the period times
        the squared errors (position, velocity) at 2 x ``control.state_bound`` (the run
        diverges beyond the bound) and the squared torques at the action bound (2 wheels)."""
        h = self.sc.control.period * self.agent_period
        e, b = 2.0 * self.sc.control.state_bound, max(self.bound, self.action_scale or 0.0)
        return h * 2.0 * (e * e), h * 2.0 * (e * e), h * 2.0 * (b * b)  # (inf, not an error)

    def worst_reward(self) -> float:
        """The largest |reward| of a step (not of the diverging step: ``divergence_penalty``)
        that :attr:`reward_weights` allow (at most :data:`MAX_STEP_REWARD`)."""
        scale = self._reward_scale()
        return sum(w * v for w, v in zip(self.reward_weights, scale, strict=True) if w > 0)

    @property
    def sc(self) -> Scenario:
        assert isinstance(self.scenario, Scenario)  # __post_init__ resolved it
        return self.scenario

    @property
    def law(self) -> LawParams:
        """The controller of the undrawn scenario."""
        if self.controller in self.sc.controllers:
            return self.sc.controllers[self.controller]
        return self._registry_law()

    def _registry_law(self) -> LawParams:
        """Default parameters of a registered controller that the scenario does not list."""
        return CONTROLLERS[self.controller].params()  # type: ignore[call-arg]  # kind defaults

    @property
    def bound(self) -> float:
        """The action bound [N m]."""
        if self.torque_bound is not None:
            return float(self.torque_bound)
        limit = self.sc.control.torque_limit
        return float(limit) if limit is not None else DEFAULT_TORQUE_BOUND

    @property
    def action_limit(self) -> float:
        """The action box's bound: :attr:`bound` [N m], or 1 with ``action_scale``."""
        return 1.0 if self.action_scale is not None else self.bound

    @property
    def max_episode_steps(self) -> int:
        """Agent steps of an episode that runs to the scenario's final time."""
        n = self.base_reference.t.size - 1  # control periods
        return -(-n // self.agent_period)

    def step_params(self) -> StepParams:
        """The numbers of the kernel's step (``n_sub`` and ``state_bound`` are the batch's)."""
        scale = np.ones(N_OBS)
        if self.normalize_obs:
            scale = np.array([1.0 / OBS_SCALES[name] for name in OBS_NAMES])
        w_pos, w_vel, w_tau = self.reward_weights
        return StepParams(
            n_sub=1,
            state_bound=0.0,
            agent_period=self.agent_period,
            w_pos=w_pos,
            w_vel=w_vel,
            w_tau=w_tau,
            penalty=float(self.divergence_penalty),
            act_lim=self.action_limit,
            act_scale=1.0 if self.action_scale is None else float(self.action_scale),
            obs_clip=OBS_CLIP if self.normalize_obs else math.inf,
            obs_scale=scale,
        )

    @property
    def per_episode_reference(self) -> bool:
        """Whether a draw can change the reference samples."""
        return any(p.startswith(_REF_FIELDS) for p in (self.sc.sweep.vary if self.sc.sweep else ()))

    @cached_property
    def plan(self) -> SweepPlan | None:
        """The scenario's sweep, whose draws randomise the episodes (None: no [sweep.vary])."""
        return SweepPlan.from_scenario(self.sc) if self.sc.sweep else None

    @cached_property
    def base_setup(self) -> Setup:
        return self.setup_of(self.sc)

    @cached_property
    def base_reference(self):
        return self.base_setup.reference_samples()

    def setup_of(self, sc: Scenario) -> Setup:
        first = sc.setups([next(iter(sc.controllers))])[0]
        law = sc.controllers.get(self.controller) or self._registry_law()
        return dataclasses.replace(first, controller=law, label=self.controller)

    def episode(self, episode_seed: int) -> tuple[Scenario, dict, Setup]:
        """The scenario of an episode, its drawn values and its setup: the draw of
        ``smctrack sweep`` run 0 with seed ``episode_seed`` (the same code); without a sweep
        table the scenario itself, with its noise (if any) seeded from ``episode_seed``."""
        if self.plan is not None:
            p = self.plan
            sc, values = run_scenario_of(
                p.base_data, p.spec, episode_seed, 0, p.curves, p.key_paths
            )
        else:
            sc, values = self.sc, {}
            if sc.noise is not None:
                seed = int(run_rng(episode_seed, 0, 1).integers(2**62))
                sc = sc.model_copy(update={"noise": sc.noise.model_copy(update={"seed": seed})})
        return sc, values, self.setup_of(sc)

    def sample_bytes(self, num: int) -> int:
        """Bytes of the per-robot samples ``num`` robots keep: noise (num, n, 5) doubles if the
        scenario has noise, references (num, n, 11) if a draw can change the path, else one
        shared (1, n, 11)."""
        n = self.base_reference.t.size
        refs = num if self.per_episode_reference else 1
        return 8 * n * (11 * refs + (5 * num if self.sc.noise is not None else 0))

    def reset_seconds(self) -> tuple[float, str]:
        """(the estimated seconds a reset takes per robot, what they are spent on): the
        constants :data:`RESET_S_ROBOT` ... measured on the test host."""
        n = self.base_reference.t.size
        per, what = RESET_S_ROBOT, ["its generator"]
        if self.plan is not None:
            per += RESET_S_DRAWN_ROBOT
            what = ["its [sweep.vary] draw validated as a scenario of its own"]
        if self.sc.noise is not None:
            per += n * RESET_S_NOISE_SAMPLE
            what.append(f"{n} noise samples")
        if self.per_episode_reference:
            per += n * RESET_S_REFERENCE_SAMPLE
            what.append(f"{n} reference samples")
        return per, ", ".join(what)

    def batch(self, num: int, record: bool) -> RobotBatch:
        """Kernel arrays for ``num`` robots of the base scenario (rows are reloaded per episode
        by :meth:`load`)."""
        a = batch_arrays([self.base_setup], self.base_reference)  # one row, repeated
        n = a["t"].size
        ref = a["ref"]
        if self.per_episode_reference:
            ref = np.repeat(ref, num, axis=0)
        shared = {k: a[k] for k in ("t", "kind", "frame", "n_sub", "state_bound")}
        rows = ("x0", "truep", "nomp", "kin", "g", "pulses", "tau_max", "motor")
        params = {k: np.repeat(a[k], num, axis=0) for k in rows}
        params["noise"] = (
            np.zeros((num, n, 5)) if self.sc.noise is not None else np.zeros((1, 0, 5))
        )
        return RobotBatch(
            shared=shared,
            params=params,
            ref=ref,
            residual=self.action == "residual",
            precision=self.precision,
            step_params=self.step_params(),
            record=np.zeros((n if record else 0, N_SIGNALS)),
        )

    def load(self, batch: RobotBatch, i: int, setup: Setup):
        """Write the parameters of ``setup`` into robot ``i``'s rows; returns its reference."""
        ref = setup.reference_samples() if self.per_episode_reference else self.base_reference
        a = batch_arrays([setup], ref)
        for k in batch.params:
            if k == "noise":
                if a["noise"].shape[1]:
                    batch.params["noise"][i] = a["noise"][0]
            else:
                batch.params[k][i] = a[k][0]
        if self.per_episode_reference:
            batch.ref[i] = a["ref"][0]
        batch.reloaded()
        return ref

    @cached_property
    def base_rows(self) -> dict:
        """The kernel rows of the undrawn scenario (:func:`batch_arrays` of its setup): every
        episode's rows when the scenario has no [sweep.vary] (but the noise)."""
        return batch_arrays([self.base_setup], self.base_reference)

    def load_episodes(self, batch: RobotBatch, robots, episode_seeds) -> None:
        """Write the episodes of ``episode_seeds`` into the rows of ``robots`` (sequences of
        the same length): for each, the rows :meth:`load` writes for :meth:`episode` of its
        seed, bit for bit, with what the robots share built once.  Without [sweep.vary] no
        scenario is validated per robot: every row is :attr:`base_rows`, only the noise
        samples (if any) are drawn per robot.  With it each robot's scenario is drawn and
        validated as ``smctrack sweep`` does a run (:meth:`episode`), and its rows are built
        by one :func:`batch_arrays` call per :data:`LOAD_CHUNK` robots (one time grid, no
        reference samples unless a draw changes the path)."""
        robots = np.asarray(robots, dtype=np.int64).reshape(-1)
        seeds = [int(s) for s in episode_seeds]
        if len(seeds) != robots.size:
            raise ValueError(f"episode_seeds: expected {robots.size} seeds, got {len(seeds)}")
        P = batch.params
        n = batch.shared["t"].size
        noisy = P["noise"].shape[1] > 0
        if self.plan is None:
            base = self.base_rows
            for k in P:
                if k != "noise":
                    P[k][robots] = base[k][0]
            noise = self.sc.noise
            if noisy and noise is not None:
                for i, s in zip(robots, seeds, strict=True):  # the seed episode() gives it
                    P["noise"][i] = noise.sample(n, int(run_rng(s, 0, 1).integers(2**62)))
            batch.reloaded()
            return
        for lo in range(0, robots.size, LOAD_CHUNK):
            idx = robots[lo : lo + LOAD_CHUNK]
            setups = [self.episode(s)[2] for s in seeds[lo : lo + LOAD_CHUNK]]
            # the rows but the noise and the reference (which no other row depends on)
            # (without the noise, drawn into the robots' rows below, not for the whole chunk)
            a = batch_arrays(
                [dataclasses.replace(s, noise=None) for s in setups] if noisy else setups,
                self.base_reference,
            )
            for k in P:
                if k != "noise":
                    P[k][idx] = a[k]
            for i, setup in zip(idx, setups, strict=True):
                if noisy and setup.noise is not None:
                    P["noise"][i] = setup.noise.sample(n)
                if self.per_episode_reference:
                    batch.ref[i] = setup.reference_samples().kernel_rows
        batch.reloaded()

    def spaces(self) -> tuple[spaces.Box, spaces.Box]:
        """(observation space, action space) of one robot."""
        c = OBS_CLIP if self.normalize_obs else np.inf
        lo = np.full(N_OBS, -c, dtype=np.float32)
        hi = np.full(N_OBS, c, dtype=np.float32)
        lo[-1], hi[-1] = 0.0, 1.0  # phase
        b = self.action_limit
        return (
            spaces.Box(lo, hi, dtype=np.float32),
            spaces.Box(-b, b, shape=(2,), dtype=np.float32),
        )


class PathTrackingEnv(gym.Env):
    """One robot of a scenario tracking its reference (``gymnasium.make(
    "smctrack/PathTracking-v0", scenario="paper", action="residual", controller="tntsm")``).

    Arguments: those of :class:`EnvConfig`, and ``render_mode`` (None or ``"rgb_array"``).
    Observation: float32 (:data:`~smctrack.envs._kernel.OBS_NAMES`); action: the wheel
    torques (tau_r, tau_l) [N m] or the residual added to the law's command; reward and
    metrics: docs/gym.md.  ``reset(seed=...)`` draws the scenario's ``[sweep.vary]`` fields.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, render_mode: str | None = None, **kwargs):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode: must be None or 'rgb_array', got {render_mode!r}")
        check_keywords(kwargs, ("render_mode",))
        self.config = EnvConfig(**kwargs)
        self.render_mode = render_mode
        self.observation_space, self.action_space = self.config.spaces()
        self._batch = self.config.batch(1, record=True)
        self._t = self._batch.shared["t"]
        self._done = True
        self.episode_scenario: Scenario | None = None
        self.episode_setup: Setup | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        check_reset_options(options)
        super().reset(seed=seed)
        episode_seed = int(self.np_random.integers(2**62))
        sc, values, setup = self.config.episode(episode_seed)
        self.episode_scenario, self.episode_setup = sc, setup
        self._ref = self.config.load(self._batch, 0, setup)
        self._batch.step(np.zeros((1, 2)), np.ones(1, dtype=bool))
        self._done = False
        info = {
            "t": float(self._t[0]),
            "state": self._batch.state(0)[:5],
            "episode_seed": episode_seed,
            "drawn": values,
        }
        return self._batch.obs[0].copy(), info

    def step(self, action):
        if self._done:
            raise RuntimeError("step: the episode is over; call reset() first")
        a = check_actions(action, None, self.config.action_limit)
        self._batch.step(a, np.zeros(1, dtype=bool))  # (agent_period control periods)
        reward = float(self._batch.reward[0])
        st = int(self._batch.status[0])
        terminated, truncated = st == DIVERGED, st == FINISHED
        k = int(self._batch.k[0])
        info = {"t": float(self._t[k]), "state": self._batch.state(0)[:5]}
        if terminated or truncated:
            self._done = True
            info["metrics"] = compute_metrics(self.episode_result())
        return self._batch.obs[0].copy(), reward, terminated, truncated, info

    def episode_result(self) -> Result:
        """The episode so far as a :class:`~smctrack.Result` (the signals of the applied
        samples; after the end, the same rows ``simulate`` gives)."""
        if self.episode_setup is None:
            raise RuntimeError("episode_result: call reset() first")
        bt = self._batch
        st, k = int(bt.status[0]), int(bt.k[0])
        n = k + 1
        data = bt.record[:n].copy()
        if not self._done:
            data[k] = bt.pending(0)  # the pending sample, before the action
        diverged = st == DIVERGED
        sat = float(bt.res[0, 10]) if self._done else float("nan")
        return run_result(
            self.episode_setup,
            self._t[:n].copy(),
            data,
            self._ref.data,
            n,
            diverged,
            sat,
            fallback_label=self.config.controller,
        )

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        from ..output.animate import _Scene, geometry_of

        r = self.episode_result()
        assert self.episode_setup is not None
        scene = _Scene(r, geometry_of(r, self.episode_setup.true_robot), dpi=60.0)
        try:
            frame = next(scene.frames([r.n - 1]))
        finally:
            scene.close()
        return np.ascontiguousarray(frame[..., :3])


assert len(OBS_NAMES) == N_OBS

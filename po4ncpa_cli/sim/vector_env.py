"""Batched Gymnasium environment: ``B`` copies of the system in one :class:`~po4ncpa_cli.sim.simulator.Simulator`.

``make_env(*overrides, num_envs=B)`` returns a :class:`NcpaVectorEnv` (``gymnasium.vector.VectorEnv``).
Use ``sim.engine=torch`` to propagate the ``B`` wavefronts at once (the HCIPy reference engine
works too, one wavefront after the other).

Episodes
--------
Each sub-environment has its own NCPA screen and photon-noise stream. Sub-environment ``b`` plays
episodes ``b, b + B, b + 2B, ...`` of the base seed: its ``j``-th episode since
``reset(seed=s)`` is episode ``k = b + B j``, seeded by ``episode_seed(s, k, ...)`` exactly as
the ``k``-th episode of a :class:`~po4ncpa_cli.sim.env.NcpaEnv` reset with ``seed=s``. So the ``B``
sub-environments never repeat each other's screens, and ``B`` vector episodes cover the same
screens as ``B`` single-environment episodes (``NcpaEnv.reset(options={"episode": k})``
reproduces any of them). Episodes are ``sim.episode_steps`` steps long (truncation; nothing
terminates), so all sub-environments stay in step.

Autoreset follows Gymnasium's ``metadata["autoreset_mode"]`` (constructor ``autoreset_mode``):
``NEXT_STEP`` (default, Gymnasium's own default: the step after a truncation resets that
sub-environment, ignores its action and returns reward 0), ``SAME_STEP`` (the truncating step
returns the new episode's first observation; the last one and its info are in
``infos["final_obs"]`` / ``infos["final_info"]``), or ``DISABLED`` (call
``reset(options={"reset_mask": mask})``).

``reset`` options: ``reset_mask`` ``(B,)`` bool (reset only those), ``episodes`` ``(B,)`` ints
(jump to these episode indices), ``ncpa_coeffs`` ``(B, n_modes)`` metres (a static modal NCPA
for the episode, as ``NcpaEnv``).

Spaces: observations ``(B, ny, nx)`` float32 photons (33 x 33 by default), actions
``(B, n_modes)`` metres per orthonormal mode; ``infos`` hold the simulator's batch arrays
(``ncpa_coeffs``, ``dm_coeffs``, ``residual_rms``, ``strehl``, ``time``, ``episode``, ``frame``, ...)
with Gymnasium's ``_key`` masks.
"""

from __future__ import annotations

from typing import Any, Optional

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space
from omegaconf import DictConfig

from .simulator import Simulator


def _with_masks(info: dict, mask: np.ndarray) -> dict:
    out = dict(info)
    for key in info:
        out["_" + key] = mask.copy()
    return out


class NcpaVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` sub-environments of the NCPA-correction task (see the module docstring)."""

    def __init__(self, cfg: DictConfig, num_envs: int, simulator: Optional[Simulator] = None,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP):
        self.cfg = cfg
        self.sim = simulator if simulator is not None else Simulator(cfg, num_envs=num_envs)
        if self.sim.num_envs != num_envs:
            raise ValueError(f"simulator has {self.sim.num_envs} sub-environments; expected {num_envs}")
        self.num_envs = int(num_envs)
        self.optics = self.sim.optics
        self.episode_steps = int(cfg.sim.episode_steps)
        self.autoreset_mode = AutoresetMode(autoreset_mode)
        self.metadata = {"render_modes": [], "autoreset_mode": self.autoreset_mode}
        self.render_mode = None
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, self.optics.image_shape, np.float32)
        lim = np.float32(self.sim.max_command_m)
        self.single_action_space = gym.spaces.Box(-lim, lim, (self.optics.n_modes,), np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._seed = int(cfg.seed)
        self._count = np.zeros(self.num_envs, dtype=np.int64)     # episodes started per sub-environment
        self._steps = np.zeros(self.num_envs, dtype=np.int64)
        self._needs_reset = np.zeros(self.num_envs, dtype=bool)  # NEXT_STEP: reset on the next step
        self._obs = np.zeros((self.num_envs,) + self.optics.image_shape, np.float32)

    @property
    def reference_obs(self) -> np.ndarray:
        """The unaberrated noise-free frame ``(ny, nx)`` photons."""
        return self.sim.reference_obs

    def _start(self, envs: np.ndarray, episodes: Optional[np.ndarray] = None, ncpa_coeffs=None) -> None:
        for i, b in enumerate(envs):
            k = int(episodes[i]) if episodes is not None else int(b + self.num_envs * self._count[b])
            coeffs = None if ncpa_coeffs is None else np.asarray(ncpa_coeffs)[b]
            self.sim.reset_one(int(b), self._seed, k, coeffs)
            self._count[b] += 1
        self._steps[envs] = 0
        self._needs_reset[envs] = False

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict[str, Any]] = None):
        """Start new episodes (all sub-environments, or ``options["reset_mask"]``)."""
        options = options or {}
        if seed is not None:
            self._seed = int(seed)
            self._count[:] = 0
            self._np_random, self._np_random_seed = np.random.default_rng(self._seed), self._seed
        mask = np.ones(self.num_envs, dtype=bool) if options.get("reset_mask") is None \
            else np.asarray(options["reset_mask"], dtype=bool).reshape(self.num_envs)
        envs = np.flatnonzero(mask)
        episodes = options.get("episodes")
        episodes = None if episodes is None else np.asarray(episodes, dtype=np.int64).reshape(self.num_envs)[envs]
        self._start(envs, episodes, options.get("ncpa_coeffs"))
        obs, _, info = self.sim.observe(envs=envs)
        self._obs[envs] = obs
        full = self._full_info(info, envs)
        return self._obs.copy(), _with_masks(full, mask)

    def _full_info(self, info: dict, envs: np.ndarray) -> dict:
        """Batch-``B`` info arrays from those of the sub-environments ``envs`` (others zero)."""
        if len(envs) == self.num_envs:
            return info
        out = {}
        for key, val in info.items():
            val = np.asarray(val)
            arr = np.zeros((self.num_envs,) + val.shape[1:], dtype=val.dtype)
            arr[envs] = val
            out[key] = arr
        return out

    def step(self, actions):
        actions = np.asarray(actions, dtype=float).reshape(self.num_envs, self.optics.n_modes)
        restart = np.flatnonzero(self._needs_reset) if self.autoreset_mode == AutoresetMode.NEXT_STEP else np.array([], int)
        self.sim.step_dm(actions)
        self._steps += 1
        if restart.size:
            self._start(restart)
        obs, reward, info = self.sim.observe()
        reward = np.asarray(reward, dtype=np.float64).copy()
        truncated = self._steps >= self.episode_steps
        truncated[restart] = False
        reward[restart] = 0.0
        terminated = np.zeros(self.num_envs, dtype=bool)
        mask = np.ones(self.num_envs, dtype=bool)
        info = _with_masks(info, mask)
        self._obs[:] = obs
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            self._needs_reset = truncated.copy()
        elif self.autoreset_mode == AutoresetMode.SAME_STEP and truncated.any():
            done = np.flatnonzero(truncated)
            info["final_obs"] = np.array([obs[b] if truncated[b] else None for b in range(self.num_envs)], dtype=object)
            info["final_info"] = {k: v for k, v in info.items() if k not in ("final_obs",)}
            info["_final_obs"] = truncated.copy()
            info["_final_info"] = truncated.copy()
            self._start(done)
            new_obs, _, new_info = self.sim.observe(envs=done)
            self._obs[done] = new_obs
            for key, val in new_info.items():
                info[key] = np.asarray(info[key]).copy()
                info[key][done] = val
        return self._obs.copy(), reward, terminated, truncated, info

    def close_extras(self, **kwargs) -> None:
        pass

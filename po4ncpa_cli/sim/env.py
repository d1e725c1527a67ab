"""Gymnasium environments: NCPA correction from focal-plane images.

* :class:`NcpaEnv` (``gymnasium.Env``): one system.
* ``make_env(*overrides)`` composes the same config as the CLI and returns one.

Episode ``k`` after ``reset(seed=s)`` uses NCPA screen and photon noise seeded by ``(s, k)``
(see :mod:`po4ncpa_cli.ncpa.screens`); each further ``reset()`` moves to the next episode, so every
episode draws a new static screen. ``reset(options={"episode": k})`` jumps to episode ``k``;
``reset(options={"ncpa_coeffs": c})`` makes the NCPA exactly the modal sum ``c`` (shape
``(n_modes,)``, metres), static, for that episode.

Spaces: observation ``(ny, nx)`` float32 photons per pixel (33 x 33 by default; background
subtracted if ``camera.subtract_background``); action ``(n_modes,)`` float32, metres of RMS OPD
per orthonormal mode, within ``+-dm.max_command_m``.

Reward: ``-sum(((obs - reference) / peak)**2)``, where ``reference`` is the unaberrated
noise-free frame and ``peak`` the off-axis PSF peak (photons): the paper's ``-||o||^2``.
"""

from __future__ import annotations

from typing import Any, Optional

import gymnasium as gym
import numpy as np
from omegaconf import DictConfig

from ..config import compose
from .simulator import Simulator


def _unbatch(info: dict, b: int = 0) -> dict:
    return {k: (v[b].item() if np.ndim(v[b]) == 0 else v[b]) for k, v in info.items()}


class NcpaEnv(gym.Env):
    """One copy of the system as a Gymnasium environment (see the module docstring)."""

    metadata = {"render_modes": []}

    def __init__(self, cfg: DictConfig, simulator: Optional[Simulator] = None):
        self.cfg = cfg
        self.sim = simulator if simulator is not None else Simulator(cfg, num_envs=1)
        self.optics = self.sim.optics
        self.episode_steps = int(cfg.sim.episode_steps)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, self.optics.image_shape, np.float32)
        lim = np.float32(self.sim.max_command_m)
        self.action_space = gym.spaces.Box(-lim, lim, (self.optics.n_modes,), np.float32)
        self._seed = int(cfg.seed)
        self._next_episode = 0
        self._steps = 0

    @property
    def reference_obs(self) -> np.ndarray:
        """The unaberrated noise-free frame, ``(ny, nx)`` photons (what a perfect DM would show)."""
        return self.sim.reference_obs

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict[str, Any]] = None):
        super().reset(seed=seed)
        options = options or {}
        if seed is not None:
            self._seed = int(seed)
            self._next_episode = 0
        episode = int(options.get("episode", self._next_episode))
        self.sim.reset_one(0, self._seed, episode, options.get("ncpa_coeffs"))
        self._next_episode = episode + 1
        self._steps = 0
        obs, _, info = self.sim.observe()
        return obs[0], _unbatch(info)

    def step(self, action):
        action = np.asarray(action)
        if action.shape != self.action_space.shape:
            raise ValueError(f"action has shape {action.shape}; expected {self.action_space.shape} metres, one command "
                             "per mode")
        if not self.sim.has_episode(0):
            raise gym.error.ResetNeeded("call reset() before step()")
        self.sim.step_dm(action[None])
        self._steps += 1
        obs, reward, info = self.sim.observe()
        truncated = self._steps >= self.episode_steps
        return obs[0], float(reward[0]), False, truncated, _unbatch(info)


def make_env(*overrides: str, num_envs: int = 1, cfg: Optional[DictConfig] = None):
    """Environment for the config composed from ``overrides`` (same as the CLI's).

    ``num_envs=1`` returns a :class:`NcpaEnv`; larger values a batched vector environment
    (observations ``(B, ny, nx)``), each sub-environment with its own screen and noise stream.
    """
    cfg = cfg if cfg is not None else compose("train", overrides)
    if num_envs == 1:
        return NcpaEnv(cfg)
    from .vector_env import NcpaVectorEnv

    return NcpaVectorEnv(cfg, num_envs=num_envs)

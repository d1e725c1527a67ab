"""Batched Gymnasium environment: ``B`` copies of the system in one :class:`~po4ncpa_cli.sim.simulator.Simulator`.

``make_env(*overrides, num_envs=B)`` returns a :class:`NcpaVectorEnv` (``gymnasium.vector.VectorEnv``).
Use ``sim.engine=torch`` to propagate the ``B`` wavefronts at once (the HCIPy reference engine
works too, one wavefront after the other).

Episodes and seeds
------------------
Each sub-environment has its own NCPA screen and photon-noise stream. After ``reset(seed=s)``
(an int), sub-environment ``b`` plays episodes ``b, b + B, b + 2B, ...`` of the base seed ``s``:
its ``j``-th episode is episode ``k = b + B j``, seeded by ``episode_seed(s, k, ...)`` exactly as
the ``k``-th episode of a :class:`~po4ncpa_cli.sim.env.NcpaEnv` reset with ``seed=s``. So the
``B`` sub-environments never repeat each other's screens, and ``B`` vector episodes cover the same
screens as ``B`` single-environment episodes (``NcpaEnv.reset(options={"episode": k})``
reproduces any of them). ``reset(seed=[s_0, ..., s_(B-1)])`` (Gymnasium's per-sub-environment
seeds; ``None`` entries draw fresh entropy) gives sub-environment ``b`` its own base seed ``s_b``,
whose episodes ``0, 1, 2, ...`` it plays, as a ``NcpaEnv`` reset with ``seed=s_b`` would. A first
``reset()`` without a seed draws the base seed from fresh entropy. Episodes are
``sim.episode_steps`` steps long (truncation; nothing terminates), so all sub-environments stay
in step; ``gymnasium.make_vec(id, max_episode_steps=N)`` sets it to N, and the ``spec`` it gives
the environment states that length (:func:`po4ncpa_cli.sim.env.make_vector_from_kwargs`).

Autoreset follows Gymnasium's ``metadata["autoreset_mode"]`` (constructor ``autoreset_mode``):
``NEXT_STEP`` (default, Gymnasium's own default: the step after a truncation resets that
sub-environment, ignores its action and returns reward 0), ``SAME_STEP`` (the truncating step
returns the new episode's first observation; the last one and its info are in
``infos["final_obs"]`` / ``infos["final_info"]``), or ``DISABLED`` (call
``reset(options={"reset_mask": mask})``; a step while any sub-environment's episode has ended
raises ``gymnasium.error.ResetNeeded``).

``reset`` options: ``reset_mask`` ``(B,)`` bool (reset only those), ``episodes`` ``(B,)`` ints
(jump to these episode indices), ``ncpa_coeffs`` ``(B, n_modes)`` metres (a static modal NCPA
for the episode, as ``NcpaEnv``).

Spaces: those of :class:`~po4ncpa_cli.sim.env.NcpaEnv` with a leading batch axis (physical:
observations ``(B, ny, nx)`` float32 photons, actions ``(B, n_modes)`` metres per orthonormal
mode; normalised by ``env.spaces``, :mod:`po4ncpa_cli.sim.spaces`). ``infos`` hold the
simulator's batch arrays (``ncpa_coeffs``, ``dm_coeffs``, ``residual_rms``, ``strehl``, ``time``,
``episode_index``, ``frame_index``, ...) with Gymnasium's ``_key`` masks. ``render()``
(``render_mode="rgb_array"``) returns one RGB image per sub-environment (a tuple).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Optional

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space
from omegaconf import DictConfig

from .common import check_render_mode, fresh_seed, render_frame
from .simulator import Simulator
from .spaces import SpaceMap, env_spec, take


def _with_masks(info: dict, mask: np.ndarray) -> dict:
    out = dict(info)
    for key in info:
        out["_" + key] = mask.copy()
    return out


class NcpaVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` sub-environments of the NCPA-correction task (see the module docstring)."""

    def __init__(self, cfg: DictConfig, num_envs: int, simulator: Optional[Simulator] = None,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP, render_mode: Optional[str] = None):
        check_render_mode(render_mode)
        self.cfg = cfg
        self.sim = simulator if simulator is not None else Simulator(cfg, num_envs=num_envs)
        if self.sim.num_envs != num_envs:
            raise ValueError(f"simulator has {self.sim.num_envs} sub-environments; expected {num_envs}")
        self.num_envs = int(num_envs)
        self.optics = self.sim.optics
        self.episode_steps = int(cfg.sim.episode_steps)
        self.autoreset_mode = AutoresetMode(autoreset_mode)
        self.metadata = {"render_modes": ["rgb_array"], "render_fps": float(cfg.camera.frame_rate_hz),
                         "autoreset_mode": self.autoreset_mode}
        self.render_mode = render_mode
        self.spaces = SpaceMap(env_spec(cfg), self.sim, int(cfg.seed))
        self.single_observation_space = self.spaces.observation_space
        self.single_action_space = self.spaces.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        # Episode k of sub-environment b: offset[b] + stride * count[b] of base seed seeds[b].
        self._seeds: Optional[np.ndarray] = None
        self._offset = np.arange(self.num_envs, dtype=np.int64)
        self._stride = self.num_envs
        self._count = np.zeros(self.num_envs, dtype=np.int64)     # episodes started per sub-environment
        self._steps = np.zeros(self.num_envs, dtype=np.int64)
        self._needs_reset = np.zeros(self.num_envs, dtype=bool)  # NEXT_STEP: reset on the next step
        self._frames = np.zeros((self.num_envs,) + self.optics.image_shape, np.float32)

    _spec = None

    @property
    def spec(self):
        """Gymnasium's ``EnvSpec`` (``gymnasium.make_vec`` sets it; None otherwise), its
        ``max_episode_steps`` the episode length these sub-environments truncate at."""
        return self._spec

    @spec.setter
    def spec(self, value) -> None:
        self._spec = None if value is None else dataclasses.replace(value, max_episode_steps=self.episode_steps)

    @property
    def reference_obs(self) -> np.ndarray:
        """The unaberrated noise-free frame ``(ny, nx)`` photons."""
        return self.sim.reference_obs

    def _seed_all(self, seed) -> None:
        """Base seeds of a ``reset(seed=...)``: one int for all (episodes b + B j), a list for one each."""
        if seed is None or isinstance(seed, (int, np.integer)):
            base = fresh_seed(self.np_random) if seed is None else int(seed)
            self._seeds = np.full(self.num_envs, base, dtype=np.int64)
            self._offset, self._stride = np.arange(self.num_envs, dtype=np.int64), self.num_envs
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"reset(seed=...) got {len(seeds)} seeds; expected one int, or a list of "
                                 f"{self.num_envs} (one per sub-environment)")
            self._seeds = np.array([fresh_seed(self.np_random) if s is None else int(s) for s in seeds], dtype=np.int64)
            self._offset, self._stride = np.zeros(self.num_envs, dtype=np.int64), 1
        self._count[:] = 0

    def _start(self, envs: np.ndarray, episodes: Optional[np.ndarray] = None, ncpa_coeffs=None) -> None:
        for i, b in enumerate(envs):
            k = int(episodes[i]) if episodes is not None else int(self._offset[b] + self._stride * self._count[b])
            coeffs = None if ncpa_coeffs is None else np.asarray(ncpa_coeffs)[b]
            self.sim.reset_one(int(b), int(self._seeds[b]), k, coeffs)
            self._count[b] += 1
        self._steps[envs] = 0
        self._needs_reset[envs] = False

    def _observe_new(self, envs: np.ndarray):
        """Take the first frames of episodes just started in ``envs``: ``(frames, info)``."""
        frames, _, info = self.sim.observe(envs=envs)
        self._frames[envs] = frames
        self.spaces.start(envs, frames)
        return frames, info

    def reset(self, *, seed=None, options: Optional[dict[str, Any]] = None):
        """Start new episodes (all sub-environments, or ``options["reset_mask"]``)."""
        options = options or {}
        if seed is not None:
            first = seed if isinstance(seed, (int, np.integer)) else next((s for s in seed if s is not None), None)
            super().reset(seed=None if first is None else int(first))
        if seed is not None or self._seeds is None:
            self._seed_all(seed)
        mask = np.ones(self.num_envs, dtype=bool) if options.get("reset_mask") is None \
            else np.asarray(options["reset_mask"], dtype=bool).reshape(self.num_envs)
        envs = np.flatnonzero(mask)
        episodes = options.get("episodes")
        episodes = None if episodes is None else np.asarray(episodes, dtype=np.int64).reshape(self.num_envs)[envs]
        self._start(envs, episodes, options.get("ncpa_coeffs"))
        _, info = self._observe_new(envs)
        full = self._full_info(info, envs)
        return self.spaces.observation(self._frames), _with_masks(full, mask)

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
        if self._seeds is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        if self.autoreset_mode == AutoresetMode.DISABLED and (self._steps >= self.episode_steps).any():
            ended = np.flatnonzero(self._steps >= self.episode_steps)
            raise gym.error.ResetNeeded(f"sub-environment {int(ended[0])}'s episode ended (truncated after "
                                        f"sim.episode_steps={self.episode_steps} steps): autoreset_mode=DISABLED, so "
                                        "call reset(options={'reset_mask': ...}) before step()")
        actions = np.asarray(actions, dtype=float).reshape(self.num_envs, self.optics.n_modes)
        restart = np.flatnonzero(self._needs_reset) if self.autoreset_mode == AutoresetMode.NEXT_STEP else np.array([], int)
        self.sim.step_dm(self.spaces.command_m(actions))
        self._steps += 1
        if restart.size:
            self._start(restart)
        frames, reward, info = self.sim.observe()
        reward = np.asarray(reward, dtype=np.float64).copy()
        truncated = self._steps >= self.episode_steps
        truncated[restart] = False
        reward[restart] = 0.0
        terminated = np.zeros(self.num_envs, dtype=bool)
        info = _with_masks(info, np.ones(self.num_envs, dtype=bool))
        self._frames[:] = frames
        cont = np.setdiff1d(np.arange(self.num_envs), restart)
        self.spaces.push(cont, frames[cont], self.sim.dm[cont])
        self.spaces.start(restart, frames[restart])
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            self._needs_reset = truncated.copy()
        elif self.autoreset_mode == AutoresetMode.SAME_STEP and truncated.any():
            done = np.flatnonzero(truncated)
            last = self.spaces.observation(self._frames)
            info["final_obs"] = np.array([take(last, b) if truncated[b] else None for b in range(self.num_envs)],
                                         dtype=object)
            info["final_info"] = {k: v for k, v in info.items() if k not in ("final_obs",)}
            info["_final_obs"] = truncated.copy()
            info["_final_info"] = truncated.copy()
            self._start(done)
            _, new_info = self._observe_new(done)
            for key, val in new_info.items():
                info[key] = np.asarray(info[key]).copy()
                info[key][done] = val
        return self.spaces.observation(self._frames), reward, terminated, truncated, info

    def render(self):
        """One RGB image per sub-environment (``render_mode="rgb_array"``; ``None`` otherwise)."""
        if self.render_mode is None or self._seeds is None:
            return None
        return tuple(render_frame(f, self.optics.offaxis_peak_photons) for f in self._frames)

    def close_extras(self, **kwargs) -> None:
        pass

"""The Gymnasium environments' spaces, in physical units or normalised (config section ``env``).

``env.spaces=physical`` (the default): actions are metres of RMS OPD per orthonormal mode,
``(n_modes,)`` within ``+-dm.max_command_m``; observations are the frames in photons per pixel,
``(ny, nx)`` float32.

``env.spaces=normalised``, for off-the-shelf RL agents:

* action ``a`` in ``[-1, 1]`` per mode: the DM command is ``a_i * s_i`` metres, clipped to
  ``+-dm.max_command_m``, with ``s_i = env.action_range_std x`` the RMS of mode ``i``'s NCPA
  coefficient (:func:`po4ncpa_cli.ncpa.statistics.estimate_mode_std`; 9-370 nm per mode for the
  ELT's default NCPA). An action outside ``[-1, 1]`` is clipped to it.
* observation: ``env.frames`` images as channels, ``(frames, ny, nx)`` float32, each
  ``env.obs_scale * (frame - reference) / peak`` within ``+-2 env.obs_scale`` (``reference`` the unaberrated noise-free frame,
  ``peak`` the off-axis PSF peak in photons), oldest first; the first frame of an episode is
  repeated before it (as Gymnasium's ``FrameStackObservation``). With ``env.commands = K > 0`` the
  observation is a ``Dict`` ``{"image": (frames, ny, nx), "commands": (K * n_modes,)}``: the last
  ``K`` DM commands in action units (``dm / s``, in ``[-1, 1]``), flat, oldest first:
  ``commands[k * n_modes:(k + 1) * n_modes]`` is the ``k``-th oldest, the last ``n_modes`` entries the
  command on the DM during the newest frame (``commands.reshape(K, n_modes)`` gives one row per
  command); zero before the episode's first command (the DM starts flat). Flat, as vector
  observations are for RL libraries (SB3's ``check_env`` warns about a 2-D non-image Box).

:class:`SpaceMap` holds the spaces and, for ``B`` sub-environments, the history buffers.
"""

from __future__ import annotations

from typing import Optional, Union

import gymnasium as gym
import numpy as np

from ..config.sections import EnvSpec, section
from ..ncpa.statistics import estimate_mode_std

Observation = Union[np.ndarray, dict]
#: Normalised images lie in ``+-IMAGE_BOUND * obs_scale``: ``(frame - reference) / peak`` is within
#: ``[-1, 1]`` up to photon noise (no pixel of an image exceeds the unaberrated off-axis peak, by
#: Strehl <= 1), so the clip to ``+-2`` never binds in practice; it makes the space's bounds true.
IMAGE_BOUND = 2.0


def env_spec(cfg) -> EnvSpec:
    """The config's ``env`` section; for a config recorded before that section existed, the
    defaults of ``conf/system.yaml`` (physical spaces)."""
    if "env" in cfg:
        return section(cfg, "env")
    from ..config import compose

    return section(compose("system"), "env")


class SpaceMap:
    """Spaces of one sub-environment and the map between them and the simulator's arrays.

    ``sim``: the :class:`~po4ncpa_cli.sim.simulator.Simulator` (its ``num_envs`` = ``B``);
    ``seed``: the seed of the action scale's statistics screens (normalised spaces only).
    """

    def __init__(self, spec: EnvSpec, sim, seed: int):
        self.spec = spec
        self.normalised = spec.spaces == "normalised"
        self.num_envs = sim.num_envs
        n, (ny, nx) = sim.optics.n_modes, sim.optics.image_shape
        self.reference = sim.reference_obs.astype(np.float64)
        self.peak = float(sim.optics.offaxis_peak_photons)
        self.max_command_m = float(sim.max_command_m)
        if not self.normalised:
            self.action_scale_m = None
            self.action_space = gym.spaces.Box(-np.float32(self.max_command_m), np.float32(self.max_command_m), (n,),
                                               np.float32)
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, (ny, nx), np.float32)
            return
        #: Metres per action unit, ``(n_modes,)``.
        self.action_scale_m = spec.action_range_std * estimate_mode_std(sim.optics, sim.ncpa_spec,
                                                                        spec.action_scale_screens, seed)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (n,), np.float32)
        bound = np.float32(IMAGE_BOUND * spec.obs_scale)
        image = gym.spaces.Box(-bound, bound, (spec.frames, ny, nx), np.float32)
        if spec.commands:
            self.observation_space = gym.spaces.Dict({
                "image": image,
                "commands": gym.spaces.Box(-1.0, 1.0, (spec.commands * n,), np.float32)})
        else:
            self.observation_space = image
        self._frames = np.zeros((self.num_envs, spec.frames, ny, nx), np.float32)
        #: The last ``K`` commands ``(B, K, n_modes)`` in action units, oldest first (flattened in :meth:`observation`).
        self._commands = np.zeros((self.num_envs, spec.commands, n), np.float32)

    def command_m(self, actions: np.ndarray) -> np.ndarray:
        """DM commands ``(B, n_modes)`` metres for actions ``(B, n_modes)`` in the action space's units."""
        actions = np.asarray(actions, dtype=float)
        if not self.normalised:
            return actions
        if not np.all(np.isfinite(actions)):
            raise ValueError("action contains NaN or inf")
        return np.clip(actions, -1.0, 1.0) * self.action_scale_m

    def _image(self, frames: np.ndarray) -> np.ndarray:
        x = (np.asarray(frames, dtype=np.float64) - self.reference) / self.peak
        return (self.spec.obs_scale * np.clip(x, -IMAGE_BOUND, IMAGE_BOUND)).astype(np.float32)

    def start(self, envs: np.ndarray, frames: np.ndarray) -> None:
        """Sub-environments ``envs`` begin an episode with ``frames`` ``(len(envs), ny, nx)`` photons (DM flat)."""
        if not self.normalised:
            return
        envs = np.asarray(envs, dtype=np.int64)
        self._frames[envs] = self._image(frames)[:, None]
        self._commands[envs] = 0.0

    def push(self, envs: np.ndarray, frames: np.ndarray, dm_m: np.ndarray) -> None:
        """Sub-environments ``envs`` took ``frames`` ``(len(envs), ny, nx)`` with ``dm_m`` ``(len(envs), n_modes)`` on the DM."""
        if not self.normalised:
            return
        envs = np.asarray(envs, dtype=np.int64)
        self._frames[envs] = np.concatenate([self._frames[envs][:, 1:], self._image(frames)[:, None]], axis=1)
        if self.spec.commands:
            now = (np.asarray(dm_m, dtype=np.float64) / self.action_scale_m).astype(np.float32)
            self._commands[envs] = np.concatenate([self._commands[envs][:, 1:], now[:, None]], axis=1)

    def observation(self, frames: np.ndarray, envs: Optional[np.ndarray] = None) -> Observation:
        """The observations of ``envs`` (default all), batch-first: ``frames`` ``(b, ny, nx)``
        photons as they are (physical spaces), else the history buffers."""
        if not self.normalised:
            return np.array(frames, dtype=np.float32)  # a copy: callers keep what they were given
        envs = np.arange(self.num_envs) if envs is None else np.asarray(envs, dtype=np.int64)
        image = self._frames[envs].copy()
        if not self.spec.commands:
            return image
        return {"image": image, "commands": self._commands[envs].reshape(len(envs), -1)}  # (b, K * n_modes), a copy


def take(obs: Observation, b: int) -> Observation:
    """Sub-environment ``b``'s entry of a batch of observations (an array or a dict of arrays)."""
    if isinstance(obs, dict):
        return {k: v[b] for k, v in obs.items()}
    return obs[b]

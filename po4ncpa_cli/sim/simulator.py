"""The closed-loop simulation of B independent copies of the system (batch-first).

One step of sub-environment ``b``: the DM command is applied, the NCPA advances one frame, then
the image is taken. So a command computed from frame t acts on frame t+1 (the paper's one-frame
delay). Residual OPD = NCPA (+ the low-wind effect, if on) - DM (metres). With
``aberrations.*`` on (:mod:`po4ncpa_cli.ncpa.aberrations`), the pupil field carries the episode's
amplitude map and each frame is the mean of its AO sub-frame images.

The Gymnasium environments in :mod:`po4ncpa_cli.sim.env` are thin wrappers around this class.

One path for both engines: the engine (:func:`po4ncpa_cli.optics.engines.make_engine`) and its
batched NCPA (:func:`po4ncpa_cli.sim.ncpa_batch.make_ncpa`) share one interface. With
``sim.engine=hcipy`` (the reference) every sub-environment has its own
:class:`~po4ncpa_cli.ncpa.screens.NcpaScreen` and NumPy arithmetic. With ``sim.engine=torch`` the whole
frame is batched on the engine's device: the NCPA (:class:`~po4ncpa_cli.ncpa.torch_screens.TorchNcpa`,
the same screens for the same seeds in static mode), DM, residual, projections, Strehl and
images; the photon noise still uses each sub-environment's own NumPy generator (the same streams
as the reference). Its ``info`` arrays are computed in the engine's real dtype (float32 by
default: about 1e-7 relative precision) and returned as float64 NumPy arrays.
"""

from __future__ import annotations

import numbers
from typing import Optional

import numpy as np
from omegaconf import DictConfig, OmegaConf

from ..config.limits import MAX_BATCH
from ..config.sections import section
from ..errors import ConfigError
from ..metrics import dark_hole_region
from ..ncpa.aberrations import AberrationDraws
from ..ncpa.screens import STREAM_NCPA, STREAM_NOISE, episode_seed
from ..optics.camera import Camera, frame_time_s
from ..optics.engines import make_engine
from ..optics.system import OpticalSystem
from .ncpa_batch import make_ncpa


class Simulator:
    """B sub-environments sharing one optical system, each with its own NCPA and noise stream.

    The one place where a composed config becomes physics: the optics, camera and NCPA screens
    are built from the config's section records (:func:`po4ncpa_cli.config.sections.section`);
    they never see the config itself.

    Arrays are batch-first: observations ``(B, ny, nx)`` float32 photons, commands and modal
    coefficients ``(B, n_modes)`` metres.
    """

    def __init__(self, cfg: DictConfig, num_envs: int = 1, optics: Optional[OpticalSystem] = None):
        if not isinstance(num_envs, numbers.Integral) or isinstance(num_envs, bool) or not 1 <= num_envs <= MAX_BATCH:
            raise ConfigError(f"num_envs={num_envs!r} is not allowed: must be an integer in [1, {MAX_BATCH}]")
        self.cfg = cfg
        self.num_envs = int(num_envs)
        self.optics = optics if optics is not None else OpticalSystem.from_config(cfg)
        #: The ``sim`` section's record (:class:`~po4ncpa_cli.config.sections.SimSpec`).
        self.sim_spec = section(cfg, "sim")
        #: Steps per episode (``sim.episode_steps``).
        self.episode_steps = self.sim_spec.episode_steps
        #: The propagation engine, HCIPy or torch behind one interface (:mod:`po4ncpa_cli.optics.engines`).
        self.engine = make_engine(self.sim_spec, self.optics, OmegaConf.select(cfg, "device", default="auto"))
        self.camera = Camera(self.optics.camera)
        self.frame_time_s = frame_time_s(self.optics.camera)
        #: The NCPA's record (:class:`~po4ncpa_cli.config.sections.NcpaSpec`).
        self.ncpa_spec = section(cfg, "ncpa")
        aberrations = section(cfg, "aberrations")
        #: The LWE, amplitude maps and AO screens, or None when all are off (nothing else changes then).
        self.draws = AberrationDraws(self.optics, aberrations, self.frame_time_s, self.num_envs) if aberrations.any else None
        self._lwe_t = None
        self._last_ao: Optional[np.ndarray] = None
        self.max_command_m = float(cfg.dm.max_command_m)
        gains = self.optics.dm_gains
        #: Gain of each DM mode ``(n_modes,)``, or None when all are 1 (the paper's perfect DM).
        self.dm_gains = None if np.all(gains == 1.0) else gains
        #: The batched NCPA (:mod:`po4ncpa_cli.sim.ncpa_batch`) and ``screens[b]``, sub-environment
        #: ``b``'s screen (``opd``, ``next_opd`` NumPy ``(npix,)`` metres, ``frame``, ``dynamic``).
        self.ncpa, self.screens = make_ncpa(self.engine, self.ncpa_spec, self.frame_time_s, self.num_envs,
                                            planned_frames(cfg))
        self._coeffs_cache = None
        self.noise_rngs: list[Optional[np.random.Generator]] = [None] * self.num_envs
        self.dm = np.zeros((self.num_envs, self.optics.n_modes))
        self.episode = np.zeros(self.num_envs, dtype=np.int64)
        # Expected noise-free frame without aberration: the observation's reference.
        self.reference_obs = (self.optics.reference_image + self.camera.offset).astype(np.float32)
        self.reward_scale = 1.0 / self.optics.offaxis_peak_photons
        #: The reward (:class:`~po4ncpa_cli.config.sections.RewardSpec`) and, for a dark hole, its
        #: region ``(ny, nx)`` bool (None: sharpening, the whole image).
        self.reward_spec = section(cfg, "reward")
        self.reward_mask = None
        if self.reward_spec.type == "dark_hole":
            self.reward_mask = dark_hole_region(self.optics, self.reward_spec)
        # The last observe()'s residual OPD (B, npix) metres (engine array) and noise-free science
        # images (B, ny, nx) photons, without background: what an evaluation averages.
        self.last_residual = None
        self.last_noiseless: Optional[np.ndarray] = None
        self._last_envs = np.arange(self.num_envs)

    # ---- episodes ------------------------------------------------------------------------
    def reset_one(self, b: int, seed: int, episode: int, ncpa_coeffs: Optional[np.ndarray] = None) -> None:
        """Start episode ``episode`` of base seed ``seed`` in sub-environment ``b`` (DM flat).

        ``ncpa_coeffs`` ``(n_modes,)`` metres, finite, checked before anything changes: a refused
        reset leaves the sub-environment as it was."""
        coeffs = None
        if ncpa_coeffs is not None:
            coeffs = np.asarray(ncpa_coeffs, dtype=float)
            if coeffs.shape != (self.optics.n_modes,):
                raise ValueError(f"ncpa_coeffs has shape {coeffs.shape}; expected ({self.optics.n_modes},) metres")
            if not np.all(np.isfinite(coeffs)):
                raise ValueError("ncpa_coeffs contains NaN or inf; expected finite metres")
        self.episode[b] = episode
        self.ncpa.reset(b, episode_seed(seed, episode, STREAM_NCPA))
        if coeffs is not None:
            self.ncpa.set_static(b, self.engine.opd_from_coeffs(coeffs[None])[0])
        self.noise_rngs[b] = np.random.default_rng(episode_seed(seed, episode, STREAM_NOISE))
        self.dm[b] = 0.0
        if self.draws is not None:
            self.draws.reset(b, seed, episode)
            self._lwe_t = None

    def has_episode(self, b: int) -> bool:
        """Sub-environment ``b`` has been reset at least once (it has an episode to step)."""
        return self.noise_rngs[b] is not None

    def _check_started(self, envs=None) -> None:
        """``RuntimeError`` for a sub-environment that has never been reset (no episode to step)."""
        idle = [int(b) for b in (range(self.num_envs) if envs is None else envs) if not self.has_episode(b)]
        if idle:
            raise RuntimeError(f"sub-environment {idle[0]} has no episode yet: call reset() (or reset_one) before "
                               "step() or observe()")

    def step_dm(self, actions: np.ndarray) -> None:
        """Apply DM commands ``(B, n_modes)`` metres (clipped to +-dm.max_command_m), advance the NCPA."""
        actions = np.asarray(actions, dtype=float)
        if actions.shape != (self.num_envs, self.optics.n_modes):
            raise ValueError(f"DM commands have shape {actions.shape}; expected ({self.num_envs}, {self.optics.n_modes}) "
                             "metres, one row per sub-environment")
        self._check_started()
        if not np.all(np.isfinite(actions)):
            raise ValueError("DM command contains NaN or inf")
        self.dm[:] = np.clip(actions, -self.max_command_m, self.max_command_m)
        if self.draws is not None:
            self.draws.advance()
            self._lwe_t = None
        self.ncpa.advance()

    # ---- the DM -------------------------------------------------------------------------------
    def dm_shape(self, envs=None) -> np.ndarray:
        """The DM's shape ``(b, n_modes)`` metres per mode: the commands times ``dm.gain`` per mode
        (:attr:`~po4ncpa_cli.optics.system.OpticalSystem.dm_gains`; the commands when all are 1)."""
        dm = self.dm if envs is None else self.dm[envs]
        return dm if self.dm_gains is None else dm * self.dm_gains

    def _shape_info(self, envs) -> dict:
        """``dm_shape_coeffs`` for ``info`` when the DM has a gain error (what the episode files record)."""
        return {} if self.dm_gains is None else {"dm_shape_coeffs": self.dm_shape(envs)}

    # ---- the aberrations besides the NCPA --------------------------------------------------
    def _with_lwe(self, ncpa, envs):
        """NCPA ``(b, n_support)`` (engine array) plus the low-wind effect."""
        lwe = None if self.draws is None else self.draws.lwe_opd
        if lwe is None:
            return ncpa
        if self._lwe_t is None:
            self._lwe_t = self.engine.support_opd(lwe)
        return ncpa + self.engine.select(self._lwe_t, envs)

    def _images(self, fn, residual, envs, new_subframes: bool = False):
        """``fn`` (an engine's ``science_images`` or ``psf_images``) of the residuals of ``envs``,
        with their amplitude maps and the mean over the frame's AO sub-frames. ``new_subframes``
        draws the frame's sub-frame screens (``observe``); otherwise the last ones are reused."""
        if self.draws is None:
            return fn(residual)
        amp = None if self.draws.amplitude is None else self.draws.amplitude[envs]
        if new_subframes:
            self._last_ao = self.draws.ao_screens(envs)
        ao = self._last_ao
        if ao is None:
            return fn(residual, amp)
        b, k = ao.shape[:2]
        total = self.engine.repeat(residual, k) + self.engine.support_opd(ao.reshape(b * k, -1))
        images = fn(total, None if amp is None else np.repeat(amp, k, axis=0))
        return images.reshape((b, k) + tuple(images.shape[1:])).mean(1)

    def last_psf_images(self) -> np.ndarray:
        """Non-coronagraphic images ``(b, ny, nx)`` photons of the last observed frame (its
        residual, amplitude maps and AO sub-frames): what the evaluation's Strehl is measured on."""
        envs = self._last_envs
        return self.engine.numpy(self._images(self.engine.psf_images, self.last_residual, envs))

    # ---- measurement ---------------------------------------------------------------------
    def reward(self, obs: np.ndarray) -> np.ndarray:
        """Reward ``(B,)`` of observed frames ``(B, ny, nx)``: sharpening, minus the energy of the
        normalised image ``sum ((obs - reference) / P)^2``; dark hole, minus the mean raw contrast
        ``obs / P`` over the region (``P`` the off-axis PSF peak)."""
        if self.reward_mask is None:
            return -np.sum(((obs - self.reference_obs) * self.reward_scale) ** 2, axis=(-2, -1))
        return -np.mean(obs[:, self.reward_mask], axis=-1) * self.reward_scale

    def residual_opd(self) -> np.ndarray:
        """NCPA (+ LWE) - DM, ``(B, npix)`` metres (zero outside the aperture with ``sim.engine=torch``)."""
        eng = self.engine
        ncpa = self._with_lwe(self.ncpa.opd, np.arange(self.num_envs))
        return eng.numpy(eng.full_opd(ncpa - eng.opd_from_coeffs(self.dm_shape())))

    def observe(self, envs: Optional[np.ndarray] = None) -> tuple[np.ndarray, np.ndarray, dict]:
        """Take the images of the current frame: ``(obs (B, ny, nx), reward (B,), info)``.

        ``info`` holds arrays with a leading batch axis: ``ncpa_coeffs`` (projection of the
        current NCPA, plus the low-wind effect if on, metres), ``next_ncpa_coeffs`` (the next
        frame's, with the current frame's low-wind effect; privileged, for oracle baselines
        only), ``dm_coeffs``, ``residual_rms`` (metres, whole residual, piston removed),
        ``strehl`` (exact, of that residual's phase: without AO residuals and amplitude errors,
        which the evaluation's PSF Strehl includes), ``time`` (s), ``episode_index``, ``frame_index`` (not
        ``episode``: Gymnasium's and SB3's episode-statistics wrappers reserve that key).

        ``envs``: indices of the sub-environments to observe (default all); the batch axis then
        has ``len(envs)`` entries, and only their noise streams advance.
        """
        envs = np.arange(self.num_envs) if envs is None else np.asarray(envs, dtype=np.int64).reshape(-1)
        self._check_started(envs)
        eng = self.engine
        every = len(envs) == self.num_envs and np.array_equal(envs, np.arange(self.num_envs))
        ncpa = self.ncpa.opd if every else eng.select(self.ncpa.opd, envs)   # (b, n_support) metres
        ncpa = self._with_lwe(ncpa, envs)
        residual = eng.residual(ncpa, self.dm_shape(envs))
        images = eng.numpy(self._images(eng.science_images, residual, envs, new_subframes=True))
        self.last_residual, self.last_noiseless, self._last_envs = residual, images, envs
        obs = self.camera.expose_batch(images, [self.noise_rngs[b] for b in envs])
        reward = self.reward(obs)
        coeffs, next_coeffs = self._ncpa_coeffs(ncpa, envs, every)
        frames = self.ncpa.frame[envs].copy()
        info = {
            "ncpa_coeffs": eng.numpy(coeffs),
            "next_ncpa_coeffs": eng.numpy(next_coeffs),
            "dm_coeffs": self.dm[envs].copy(),
            **self._shape_info(envs),
            "residual_rms": eng.numpy(eng.rms(residual)),
            "strehl": eng.numpy(eng.strehl(residual)),
            "time": frames * self.frame_time_s,
            "episode_index": self.episode[envs].copy(),
            "frame_index": frames,
        }
        return obs, reward.astype(np.float64), info

    def _ncpa_coeffs(self, ncpa, envs: np.ndarray, every: bool):
        """Modal projections (engine arrays) of the NCPA ``ncpa`` of ``envs`` and of their next frame's."""
        eng = self.engine
        if every and self.draws is None:  # the projection changes only with the screens (static: once per episode)
            if self._coeffs_cache is None or self._coeffs_cache[0] != self.ncpa.version:
                self._coeffs_cache = (self.ncpa.version, eng.project(ncpa))
            coeffs = self._coeffs_cache[1]
        else:
            coeffs = eng.project(ncpa)
        if not self.ncpa.dynamic[envs].any():
            return coeffs, coeffs
        nxt = self.ncpa.next_opd if every else eng.select(self.ncpa.next_opd, envs)
        return coeffs, eng.project(self._with_lwe(nxt, envs))


def planned_frames(cfg: DictConfig) -> int:
    """Frames a frozen-flow screen is drawn for at reset: the longest episode the config asks for.

    ``sim.episode_steps`` and, where the config has them (``po4ncpa evaluate``), ``eval.static.steps``
    and ``eval.dynamic.steps``; plus one for the next frame the oracle reads and one for the step
    on which a vector environment autoresets (the finished episode's screen advances once more).
    """
    steps = [int(cfg.sim.episode_steps)]
    for key in ("eval.static.steps", "eval.dynamic.steps"):
        value = OmegaConf.select(cfg, key, default=None)
        if isinstance(value, int):
            steps.append(value)
    return max(steps) + 2

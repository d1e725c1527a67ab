"""Gymnasium environments: NCPA correction from focal-plane images.

* :class:`NcpaEnv` (``gymnasium.Env``): one system.
* ``make_env(*overrides)`` composes the same config as the CLI and returns one (or, with
  ``num_envs=B``, a :class:`~po4ncpa_cli.sim.vector_env.NcpaVectorEnv`).
* ``gymnasium.make("po4ncpa/<Id>-v0", ...)`` and ``gymnasium.make_vec(...)`` after
  ``import po4ncpa_cli``: the ids of :data:`po4ncpa_cli.ENV_IDS`, the config overrides as keyword arguments
  (:func:`make_from_kwargs`).

Seeding (Gymnasium's convention): ``reset(seed=s)`` starts episode 0 of base seed ``s``; each
further ``reset()`` moves to the next episode, so every episode draws a new screen. Episode ``k``
of base seed ``s`` has its NCPA screen and photon noise seeded by ``(s, k)`` (see
:mod:`po4ncpa_cli.ncpa.screens`). A first ``reset()`` without a seed draws the base seed from
fresh entropy (so ``SyncVectorEnv([make_env] * N)`` runs N different streams); the config's
``seed`` does not seed the environment. ``reset(options={"episode": k})`` jumps to episode ``k``;
``reset(options={"ncpa_coeffs": c})`` makes the NCPA exactly the modal sum ``c`` (shape
``(n_modes,)``, metres), static, for that episode.

Episode length. ``make_env`` and :class:`NcpaEnv`: ``sim.episode_steps`` steps; the last returns
``truncated=True`` (nothing terminates), and a step after it raises ``gymnasium.error.ResetNeeded``.
Through Gymnasium's registry the length has one name, ``max_episode_steps``, in both makers: the
registered specs carry :data:`po4ncpa_cli.ENV_EPISODE_STEPS` (``sim.episode_steps`` of
``conf/system.yaml``); ``gymnasium.make(id, max_episode_steps=N)`` runs N steps (Gymnasium's
``TimeLimit`` ends the episode, the environment does not end it itself; ``-1``: no limit) and
``gymnasium.make_vec(id, max_episode_steps=N)`` builds sub-environments of ``sim.episode_steps=N``.
Setting ``sim.episode_steps`` through either's keyword arguments, ``overrides`` or a site config
is refused in one line naming ``max_episode_steps`` (the ``TimeLimit`` would silently cut it).

Spaces: physical (default) or normalised, by ``env.spaces`` (:mod:`po4ncpa_cli.sim.spaces`).

``info`` (scalars or per-mode arrays, physical units whatever the spaces): ``ncpa_coeffs``,
``next_ncpa_coeffs`` (privileged: the next frame's NCPA), ``dm_coeffs`` (metres, the command on
the DM), ``residual_rms`` (metres), ``strehl``, ``time`` (s), ``episode_index``, ``frame_index``.
None of these names is one a Gymnasium or SB3 wrapper reserves (``episode``, ``TimeLimit.truncated``).

Reward: ``-sum(((obs - reference) / peak)**2)`` on the photon frame, where ``reference`` is the
unaberrated noise-free frame and ``peak`` the off-axis PSF peak (photons): the paper's ``-||o||^2``.

``render_mode="rgb_array"``: the newest frame as a ``(8 ny, 8 nx, 3)`` uint8 image, raw contrast
(frame / off-axis peak) on a log scale from 1e-5 to 1 (:func:`render_frame`).
"""

from __future__ import annotations

from typing import Any, Optional

import gymnasium as gym
import numpy as np
from omegaconf import DictConfig

from ..config import compose
from ..config.limits import MAX_STEPS
from ..errors import ConfigError
from .common import (ENV_EPISODE_STEPS, RENDER_LOG10_RANGE, RENDER_UPSAMPLE, check_render_mode,  # noqa: F401
                     fresh_seed, render_frame)
from .simulator import Simulator
from .spaces import SpaceMap, env_spec, take

def _unbatch(info: dict, b: int = 0) -> dict:
    return {k: (v[b].item() if np.ndim(v[b]) == 0 else v[b]) for k, v in info.items()}


class NcpaEnv(gym.Env):
    """One copy of the system as a Gymnasium environment (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, cfg: DictConfig, simulator: Optional[Simulator] = None, render_mode: Optional[str] = None,
                 time_limit: bool = True):
        check_render_mode(render_mode)
        self.cfg = cfg
        self.render_mode = render_mode
        self.sim = simulator if simulator is not None else Simulator(cfg, num_envs=1)
        self.optics = self.sim.optics
        #: Steps after which the environment truncates the episode itself (``sim.episode_steps``), or
        #: None (``time_limit=False``, ``gymnasium.make``'s environments) when Gymnasium's ``TimeLimit`` does.
        self.episode_steps: Optional[int] = int(cfg.sim.episode_steps) if time_limit else None
        #: Steps the torch engine's frozen-flow screen was drawn for, where a longer episode would
        #: jump to a new screen (``sim.engine=torch``: a planned screen length; dynamic NCPA, no limit
        #: of its own); else None.
        planned = self.sim.ncpa.plan_frames is not None
        self._screen_steps = int(cfg.sim.episode_steps) \
            if not time_limit and planned and self.sim.ncpa_spec.mode == "dynamic" else None
        self.metadata = {**self.metadata, "render_fps": float(cfg.camera.frame_rate_hz)}
        self.spaces = SpaceMap(env_spec(cfg), self.sim, int(cfg.seed))
        self.observation_space = self.spaces.observation_space
        self.action_space = self.spaces.action_space
        self._seed: Optional[int] = None
        self._next_episode = 0
        self._steps = 0
        self._last_frame: Optional[np.ndarray] = None

    @property
    def reference_obs(self) -> np.ndarray:
        """The unaberrated noise-free frame, ``(ny, nx)`` photons (what a perfect DM would show)."""
        return self.sim.reference_obs

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict[str, Any]] = None):
        super().reset(seed=seed)
        options = options or {}
        if seed is not None or self._seed is None:
            self._seed = int(seed) if seed is not None else fresh_seed(self.np_random)
            self._next_episode = 0
        episode = int(options.get("episode", self._next_episode))
        self.sim.reset_one(0, self._seed, episode, options.get("ncpa_coeffs"))
        self._next_episode = episode + 1
        self._steps = 0
        frames, _, info = self.sim.observe()
        self._last_frame = frames[0]
        self.spaces.start(np.array([0]), frames[:1])
        return take(self.spaces.observation(frames), 0), _unbatch(info)

    def step(self, action):
        action = np.asarray(action)
        if action.shape != self.action_space.shape:
            unit = "in [-1, 1]" if self.spaces.normalised else "metres"
            raise ValueError(f"action has shape {action.shape}; expected {self.action_space.shape} {unit}, one command "
                             "per mode")
        if not self.sim.has_episode(0):
            raise gym.error.ResetNeeded("call reset() before step()")
        if self.episode_steps is not None and self._steps >= self.episode_steps:
            raise gym.error.ResetNeeded(f"the episode ended (truncated after sim.episode_steps={self.episode_steps} "
                                        "steps): call reset() before step()")
        if self._screen_steps is not None and self._steps >= self._screen_steps:
            raise gym.error.Error(f"step {self._steps + 1}: with sim.engine=torch the frozen-flow NCPA screen is drawn "
                                  f"for {self._screen_steps} steps; for longer episodes use gymnasium.make_vec(id, "
                                  "num_envs=1, max_episode_steps=N) or sim.engine=hcipy")
        self.sim.step_dm(self.spaces.command_m(action[None]))
        self._steps += 1
        frames, reward, info = self.sim.observe()
        self._last_frame = frames[0]
        self.spaces.push(np.array([0]), frames[:1], self.sim.dm[:1])
        truncated = self.episode_steps is not None and self._steps >= self.episode_steps
        return take(self.spaces.observation(frames), 0), float(reward[0]), False, truncated, _unbatch(info)

    def render(self):
        """The newest frame as an RGB image (``render_mode="rgb_array"``; ``None`` otherwise)."""
        if self.render_mode is None or self._last_frame is None:
            return None
        return render_frame(self._last_frame, self.optics.offaxis_peak_photons)


def make_env(*overrides: str, num_envs: int = 1, cfg: Optional[DictConfig] = None, render_mode: Optional[str] = None):
    """Environment for the system config (``conf/system.yaml``, the CLI's groups and keys, the
    reference HCIPy engine by default) composed from ``overrides``.

    ``num_envs=1`` returns a :class:`NcpaEnv`; larger values a batched vector environment
    (observations ``(B, ...)``), each sub-environment with its own screen and noise stream.
    """
    cfg = cfg if cfg is not None else compose("system", overrides)
    if num_envs == 1:
        return NcpaEnv(cfg, render_mode=render_mode)
    from .vector_env import NcpaVectorEnv

    return NcpaVectorEnv(cfg, num_envs=num_envs, render_mode=render_mode)


def kwargs_overrides(preset: tuple[str, ...], overrides=(), **kwargs) -> list[str]:
    """Hydra overrides for ``gymnasium.make``'s keyword arguments: the id's ``preset``, then
    ``overrides`` (a list of ``key=value`` strings), then each ``key=value`` keyword
    (``coronagraph="vvc"``, ``**{"camera.noise": False}``; booleans as true/false, None as null)."""
    if isinstance(overrides, str):
        overrides = [overrides]
    out = list(preset) + [str(o) for o in overrides]
    for key, value in kwargs.items():
        text = "null" if value is None else str(value).lower() if isinstance(value, bool) else str(value)
        out.append(f"{key}={text}")
    return out


def _refuse_episode_steps(cfg: DictConfig, maker: str) -> None:
    """One-line :class:`ConfigError` if ``cfg`` (composed from a ``maker``'s keyword arguments, its
    ``overrides`` and any site config) changes ``sim.episode_steps``: through Gymnasium's registry the
    episode length is ``max_episode_steps`` alone."""
    registered = ENV_EPISODE_STEPS
    steps = int(cfg.sim.episode_steps)
    if steps != registered:
        raise ConfigError(f"sim.episode_steps={steps} is refused by {maker}, whose episode length is "
                          f"max_episode_steps (registered: {registered}): pass max_episode_steps={steps} instead")


def make_from_kwargs(preset: tuple[str, ...] = (), overrides=(), render_mode: Optional[str] = None, **kwargs) -> NcpaEnv:
    """``gymnasium.make``'s entry point (see :func:`kwargs_overrides`): an :class:`NcpaEnv` that does not
    end its episodes itself; ``gymnasium.make``'s ``TimeLimit`` does, after ``max_episode_steps``
    steps (the registered :data:`po4ncpa_cli.ENV_EPISODE_STEPS` unless given). ``sim.episode_steps``
    is refused (:func:`_refuse_episode_steps`)."""
    cfg = compose("system", kwargs_overrides(preset, overrides, **kwargs))
    _refuse_episode_steps(cfg, "gymnasium.make")
    return NcpaEnv(cfg, render_mode=render_mode, time_limit=False)


#: The id of the specs that rebuild a recorded system (:func:`recorded_spec`; not registered).
RECORDED_ID = "po4ncpa/Recorded-v0"


def make_recorded(config_yaml: str, render_mode: Optional[str] = None) -> NcpaEnv:
    """``gymnasium.make``'s entry point of :func:`recorded_spec`: the :class:`NcpaEnv` of a recorded
    config (YAML text, e.g. an episode file's ``config_yaml``), its episodes ended by the spec's
    ``TimeLimit``."""
    from ..config import recorded_config, validate

    cfg = recorded_config(config_yaml)
    validate(cfg)
    return NcpaEnv(cfg, render_mode=render_mode, time_limit=False)


make_recorded.metadata = NcpaEnv.metadata


def recorded_spec(config_yaml: str, episode_steps: int, spaces: str = "physical") -> gym.envs.registration.EnvSpec:
    """A ``gymnasium.EnvSpec`` (JSON-serialisable, as Minari stores it) that ``gymnasium.make``
    turns into the system of the recorded config ``config_yaml`` with episodes of ``episode_steps``
    steps (``max_episode_steps``; ``sim.episode_steps`` set to it too, the torch engine's frozen-flow
    horizon) and ``env.spaces=spaces``."""
    from omegaconf import OmegaConf

    from ..config import recorded_config, to_yaml

    cfg = recorded_config(config_yaml)
    OmegaConf.update(cfg, "sim.episode_steps", int(episode_steps), force_add=True)
    if "env" in cfg:  # a config recorded before the env section existed has physical spaces
        OmegaConf.update(cfg, "env.spaces", spaces)
    return gym.envs.registration.EnvSpec(id=RECORDED_ID, entry_point="po4ncpa_cli.sim.env:make_recorded",
                                         max_episode_steps=int(episode_steps), kwargs={"config_yaml": to_yaml(cfg)})


def episode_steps_override(max_episode_steps) -> str:
    """``sim.episode_steps=N`` for ``gymnasium.make_vec``'s ``max_episode_steps`` N (an integer in
    ``[1, MAX_STEPS]``; a vector environment's episodes have a length: no ``-1``)."""
    ok = isinstance(max_episode_steps, (int, np.integer)) and not isinstance(max_episode_steps, bool) \
        and 1 <= max_episode_steps <= MAX_STEPS
    if not ok:
        raise ConfigError(f"max_episode_steps={max_episode_steps!r} is not allowed: must be an integer in "
                          f"[1, {MAX_STEPS}] (the episode length of each sub-environment)")
    return f"sim.episode_steps={int(max_episode_steps)}"


def make_vector_from_kwargs(num_envs: int = 1, preset: tuple[str, ...] = (), overrides=(),
                            render_mode: Optional[str] = None, max_episode_steps: Optional[int] = None, **kwargs):
    """``gymnasium.make_vec``'s vector entry point: one :class:`~po4ncpa_cli.sim.vector_env.NcpaVectorEnv`
    of ``num_envs`` sub-environments (``sim.engine=torch`` batches them); ``autoreset_mode`` is
    the vector env's; ``max_episode_steps`` (Gymnasium passes the registered one when the caller
    gives none) is ``sim.episode_steps``, which is refused as an override (:func:`_refuse_episode_steps`)."""
    from gymnasium.vector import AutoresetMode

    from .vector_env import NcpaVectorEnv

    autoreset_mode = kwargs.pop("autoreset_mode", AutoresetMode.NEXT_STEP)
    overrides = kwargs_overrides(preset, overrides, **kwargs)
    cfg = compose("system", overrides)
    _refuse_episode_steps(cfg, "gymnasium.make_vec")
    if max_episode_steps is not None and int(cfg.sim.episode_steps) != max_episode_steps:
        cfg = compose("system", overrides + [episode_steps_override(max_episode_steps)])
    return NcpaVectorEnv(cfg, num_envs=int(num_envs), render_mode=render_mode, autoreset_mode=autoreset_mode)


make_from_kwargs.metadata = NcpaEnv.metadata  # gymnasium.make checks render_mode against it

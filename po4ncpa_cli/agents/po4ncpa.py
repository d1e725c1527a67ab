"""PO4NCPA: model-based RL (policy optimisation through a learned dynamics ensemble).

The loop (paper Sec. 2.3, Table 1; PO4AO, Nousiainen et al. 2022):

1. The policy runs the control loop for one episode; its frames and commands go into a replay
   buffer of whole episodes (:mod:`.replay`).
2. ``dynamics_iters`` Adam steps train an ensemble of ``ensemble_size`` CNN models of
   ``o_{t+1}`` given ``(o_t, o_{t-1}, a_t, a_{t-1})``, each member on its own minibatch.
3. ``policy_iters`` Adam steps train the CNN policy ``pi(o_t, o_{t-1}, a_{t-1}) -> a_t`` by
   backpropagation through the frozen ensemble over an imagined rollout of ``H`` steps, ``H``
   drawn uniformly in ``[h_min, h_max]``, from real start states; loss
   ``sum_h ||o_hat_{t+h}||^2 + action_penalty * sum_h ||delta_a||^2`` (reward ``-||o||^2``).
   The loss is taken on exactly the predictions the rollout feeds forward (:func:`imagine`).

Observation
-----------
``o = obs_scale * T((I - I_ref) / P) * M`` with ``I`` the observed frame (photons per pixel,
background subtracted by the camera), ``I_ref`` = ``spec.reference_obs`` the unaberrated
noise-free frame, ``P`` = ``spec.offaxis_peak_photons`` the off-axis PSF peak, ``T`` the identity
(``obs_transform: linear``) or the signed cube root ``sign(x) |x|^(1/3)`` (``cbrt``), and ``M``
the focal-plane mask (1 for pixel centres within ``obs_mask_radius`` times the half width of
the image, else 0; ``null``: no mask). Float32, ``(ny, nx)``.

Actions
-------
Commands are handled in units of a per-mode scale ``s`` (metres, ``(n_modes,)``): the RMS of
each mode's NCPA coefficient over ``action_scale_screens`` seeded screens
(:func:`po4ncpa_cli.ncpa.statistics.estimate_mode_std`, set by the trainer). The policy outputs an *increment*:
``a_t = leak * a_{t-1} + s * delta``, ``|delta_i| <= max_increment`` (tanh). Why increments:
the image depends on the residual ``NCPA - a_{t-1}`` only, so the best increment is a function
of the images alone, whatever the absolute command is (an absolute-command policy must also learn
to copy ``a_{t-1}`` through, exactly); PO4AO uses the same form.

``agent.dynamics=optical`` replaces the CNN ensemble and policy by the calibrated optical model
and a modal linear policy on an observer's estimates (:mod:`.po4ncpa_optical`); the action
scale, exploration schedule and checkpoint header below are shared (:class:`ScaledAgent`).

Exploration: the first ``warmup_episodes`` training episodes use random absolute commands
``s * N(0, warmup_std^2)``; afterwards the policy plus ``s * N(0, sigma_k^2)`` noise on the
increment, ``sigma_k`` decaying linearly from ``explore_std`` to 0 over ``explore_decay_episodes``.
Evaluation (``explore = False``) uses the policy alone.
"""

from __future__ import annotations

import time
from typing import Any, Optional

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from ..config.checks import MAX_EPISODES, MAX_STEPS, is_int
from .base import Agent, AgentSpec
from .imagination import POLICY_OBJECTIVES, Rollout, dynamics_inputs, imagine, policy_inputs, rollout_loss
from .models import CONDITIONINGS, DynamicsEnsemble, Policy, per_member_clip_
from .phase_diversity import settings_checks
from .replay import EpisodeReplay

# The agent's random stream, derived from the one user seed (the others: po4ncpa_cli.ncpa.screens).
STREAM_AGENT = 102

#: Dynamics models (``agent.dynamics``): the CNN ensemble of this module, or the calibrated optical
#: model of :mod:`.po4ncpa_optical`.
DYNAMICS = ("cnn", "optical")

CHECKPOINT_AGENT_VERSION = 1

_pos_int = lambda v, c: is_int(v) and v >= 1  # noqa: E731


def _int_in(lo: int, hi: int) -> tuple:
    """``(test, allowed)`` of a check row for an integer in ``[lo, hi]`` (every count has a bound)."""
    return (lambda v, c: is_int(v) and lo <= v <= hi), f"an integer in [{lo}, {hi}]"


_po4 = lambda test: (lambda v, c: c.agent.name != "po4ncpa" or test(v, c))  # noqa: E731

#: Range checks of ``conf/agent/po4ncpa.yaml`` for :func:`po4ncpa_cli.config.checks.validate`.
AGENT_CHECKS = [(f"agent.{key}", _po4(test), allowed) for key, test, allowed in [
    ("ensemble_size", *_int_in(1, 64)),
    ("h_min", *_int_in(1, MAX_STEPS)),
    ("h_max", lambda v, c: _pos_int(v, c) and c.agent.h_min <= v <= MAX_STEPS, f"an integer in [agent.h_min, {MAX_STEPS}]"),
    ("dynamics_iters", *_int_in(0, MAX_EPISODES)),
    ("policy_iters", *_int_in(0, MAX_EPISODES)),
    ("minibatch", *_int_in(1, 65536)),
    ("obs_transform", lambda v, c: v in ("linear", "cbrt") and (v == "linear" or OmegaConf.select(c, "reward.type") != "dark_hole"),
     "one of linear, cbrt, and linear under reward=dark_hole (its loss is linear in the intensity)"),
    ("obs_scale", lambda v, c: v > 0, "> 0"),
    ("obs_mask_radius", lambda v, c: v is None or v > 0, "null or > 0 (units of the image half width)"),
    ("action_scale", lambda v, c: v in ("per_mode", "uniform"), "one of per_mode, uniform"),
    ("action_scale_screens", *_int_in(2, 100_000)),
    ("max_increment", lambda v, c: v > 0, "> 0 (action-scale units)"),
    ("max_command", lambda v, c: v > 0, "> 0 (action-scale units)"),
    ("leak", lambda v, c: 0 < v <= 1, "in (0, 1]"),
    ("action_history", lambda v, c: is_int(v) and v in (1, 2), "1 or 2"),
    ("command_inputs", lambda v, c: v in ("relative", "absolute"), "one of relative, absolute"),
    ("network.decoder", lambda v, c: v in ("quadratic", "mlp"), "one of quadratic, mlp"),
    ("network.fields", *_int_in(1, 1024)),
    ("network.conditioning", lambda v, c: v in CONDITIONINGS, "one of " + ", ".join(CONDITIONINGS)),
    ("warmup_episodes", *_int_in(0, MAX_EPISODES)),
    ("warmup_std", lambda v, c: v >= 0, ">= 0"),
    ("explore_std", lambda v, c: v >= 0, ">= 0"),
    ("explore_decay_episodes", *_int_in(0, MAX_EPISODES)),
    ("dynamics_loss", lambda v, c: v in ("mse", "relative"), "one of mse, relative"),
    ("relative_loss_eps", lambda v, c: v > 0, "> 0"),
    ("dynamics_lr", lambda v, c: v > 0, "> 0"),
    ("dynamics_weight_decay", lambda v, c: v >= 0, ">= 0"),
    ("policy_lr", lambda v, c: v > 0, "> 0"),
    ("grad_clip", lambda v, c: v is None or v >= 0, "null or >= 0"),
    ("rollout_model", lambda v, c: v in ("mean", "random_member"), "one of mean, random_member"),
    ("action_penalty", lambda v, c: v >= 0, ">= 0"),
    ("policy_objective", lambda v, c: v in POLICY_OBJECTIVES, "one of " + ", ".join(POLICY_OBJECTIVES)),
    ("command_penalty", lambda v, c: v >= 0, ">= 0"),
    ("disagreement_penalty", lambda v, c: v >= 0, ">= 0"),
    ("clip_gradient", lambda v, c: v in ("zero", "straight_through"), "one of zero, straight_through"),
    ("dither_std", lambda v, c: v >= 0, ">= 0 (action-scale units)"),
    ("replay_capacity", *_int_in(1, MAX_EPISODES)),
    ("network.channels", lambda v, c: 1 <= len(v) <= 64 and all(_pos_int(x, c) and x <= 4096 for x in v),
     "a list of 1 to 64 integers in [1, 4096]"),
    ("network.strides", lambda v, c: len(v) == len(c.agent.network.channels) and all(x in (1, 2, 3) for x in v),
     "a list of strides in {1, 2, 3}, as long as agent.network.channels"),
    ("network.hidden", *_int_in(1, 65536)),
    ("network.hidden_layers", *_int_in(0, 64)),
    ("network.masked_output", lambda v, c: isinstance(v, bool), "true or false"),
    ("residual_dynamics", lambda v, c: isinstance(v, bool), "true or false"),
    ("dynamics", lambda v, c: v in DYNAMICS, "one of " + ", ".join(DYNAMICS)),
    ("model_system", lambda v, c: isinstance(v, (dict, DictConfig)), "a mapping of system keys (as agent=phase_diversity's)"),
]]

_optical = lambda test: (lambda v, c: c.agent.name != "po4ncpa" or c.agent.get("dynamics") != "optical" or test(v, c))  # noqa: E731
#: Range checks of ``agent.optical`` (:mod:`.po4ncpa_optical`), under ``agent.dynamics=optical``.
AGENT_CHECKS += [(f"agent.optical.{key}", _optical(test), allowed) for key, test, allowed in [
    ("policy_estimates", *_int_in(1, 16)),
    ("calibration_episodes", *_int_in(1, 256)),
    ("calibrate_every", *_int_in(0, MAX_EPISODES)),
    ("calibration_iterations", *_int_in(1, 10_000)),
    ("frames_per_aberration", lambda v, c: v is None or (is_int(v) and 2 <= v <= MAX_STEPS),
     f"null (the episode for static NCPA, 4 frames for dynamic) or an integer in [2, {MAX_STEPS}] (one "
     "aberration per frame absorbs any DM gain: the gains would not be fitted)"),
    ("warmup_floor_nm", lambda v, c: 0 <= v <= 1e4, "in [0, 1e4] nm"),
    ("registration", lambda v, c: isinstance(v, bool), "true or false"),
]]
AGENT_CHECKS += settings_checks("agent.optical.observer", lambda c: c.agent.name == "po4ncpa" and c.agent.get("dynamics") == "optical")


# ------------------------------------------------------------------------------------------------
# Observation and action scaling
# ------------------------------------------------------------------------------------------------
def focal_mask(image_shape: tuple[int, int], radius: Optional[float]) -> np.ndarray:
    """Boolean ``(ny, nx)`` mask: pixel centres within ``radius`` times the image half width
    (``radius = 1``: the disc inscribed in the image; ``None``: all pixels)."""
    ny, nx = image_shape
    if radius is None:
        return np.ones((ny, nx), dtype=bool)
    y = np.arange(ny) - (ny - 1) / 2
    x = np.arange(nx) - (nx - 1) / 2
    r = np.hypot(*np.meshgrid(x, y))
    return r <= float(radius) * min(nx, ny) / 2


def reward_region(spec: AgentSpec, device) -> Optional[torch.Tensor]:
    """The dark-hole reward's region as loss weights ``(ny, nx)`` (mask / sqrt(pixels)), or None
    under the sharpening reward."""
    if spec.reward_mask is None:
        return None
    region = np.asarray(spec.reward_mask, dtype=np.float32)
    return torch.as_tensor(region / np.sqrt(region.sum()), device=device)


class ObsTransform:
    """The agent's observation (module docstring): photons ``(..., ny, nx)`` -> float32."""

    def __init__(self, spec: AgentSpec, transform: str, scale: float, mask: np.ndarray):
        if transform not in ("linear", "cbrt"):
            raise ValueError(f"obs_transform={transform!r}: must be linear or cbrt")
        self.reference = np.asarray(spec.reference_obs, dtype=np.float64)
        self.peak = float(spec.offaxis_peak_photons)
        self.transform, self.scale = transform, float(scale)
        self.mask = np.asarray(mask, dtype=bool)

    def __call__(self, images: np.ndarray) -> np.ndarray:
        x = (np.asarray(images, dtype=np.float64) - self.reference) / self.peak
        if self.transform == "cbrt":
            x = np.cbrt(x)
        return (self.scale * x * self.mask).astype(np.float32)


# ------------------------------------------------------------------------------------------------
# The agent
# ------------------------------------------------------------------------------------------------
class ScaledAgent(Agent):
    """What both PO4NCPA agents share (:class:`Po4ncpaAgent`, the CNN models;
    :class:`~.po4ncpa_optical.OpticalPo4ncpa`, the optical model): commands in action-scale
    units and the exploration schedule of the module docstring. Subclasses set ``n_modes``,
    ``rng``, ``explore``, ``episodes_seen``, ``action_scale`` and ``scale_set``."""

    # ---- scaling -------------------------------------------------------------------------------
    def set_action_scale(self, mode_std_m: np.ndarray) -> None:
        """Per-mode NCPA RMS (metres, ``(n_modes,)``). ``action_scale: uniform`` replaces it by
        its RMS over the modes (one scale for all, the ablation reported to collapse)."""
        s = np.asarray(mode_std_m, dtype=float).reshape(self.n_modes)
        if not np.all(np.isfinite(s)) or np.any(s <= 0):
            raise ValueError("per-mode action scale must be finite and > 0")
        if self.cfg.action_scale == "uniform":
            s = np.full_like(s, np.sqrt(np.mean(s ** 2)))
        self.action_scale = s
        self.scale_set = True

    def _to_norm(self, dm_m: np.ndarray) -> np.ndarray:
        return (np.asarray(dm_m, dtype=np.float64) / self.action_scale).astype(np.float32)

    def _tensor(self, x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.ascontiguousarray(x), dtype=torch.float32, device=self.device)

    # ---- checkpointing ---------------------------------------------------------------------------
    def _common_state(self) -> dict[str, Any]:
        """The state both agents checkpoint alike: version, config, shapes, scale, random state, counts."""
        return {
            "version": CHECKPOINT_AGENT_VERSION,
            "agent_config_yaml": OmegaConf.to_yaml(self.cfg, resolve=True),
            "n_modes": self.n_modes,
            "image_shape": list(self.spec.image_shape),
            "action_scale": torch.from_numpy(np.asarray(self.action_scale, dtype=np.float64)),
            "scale_set": bool(self.scale_set),
            "rng": self.rng.bit_generator.state,
            "episodes_seen": int(self.episodes_seen),
            "counters": dict(self.counters),
            "n_frames": -1 if self.n_frames is None else int(self.n_frames),
        }

    def _check_state(self, state: dict[str, Any]) -> None:
        """ValueError for a state of another version, mode count or image size."""
        if int(state.get("version", -1)) != CHECKPOINT_AGENT_VERSION:
            raise ValueError(f"agent state version {state.get('version')!r}; this po4ncpa reads {CHECKPOINT_AGENT_VERSION}")
        if int(state["n_modes"]) != self.n_modes or tuple(state["image_shape"]) != tuple(self.spec.image_shape):
            raise ValueError(f"checkpoint is for {state['n_modes']} modes and {tuple(state['image_shape'])} images, "
                             f"not {self.n_modes} and {tuple(self.spec.image_shape)}")

    def _load_common(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`_common_state` saved (after :meth:`_check_state`)."""
        self.action_scale = state["action_scale"].numpy().astype(np.float64)
        self.scale_set = bool(state["scale_set"])
        self.rng.bit_generator.state = state["rng"]
        self.episodes_seen = int(state["episodes_seen"])
        self.counters = {k: int(v) for k, v in state["counters"].items()}
        self.n_frames = None if int(state["n_frames"]) < 0 else int(state["n_frames"])

    # ---- exploration --------------------------------------------------------------------------------
    @property
    def in_warmup(self) -> bool:
        return self.explore and self.episodes_seen < int(self.cfg.warmup_episodes)

    def exploration_std(self) -> float:
        """Std of the increment noise (action-scale units) for the next training episode."""
        if not self.explore:
            return 0.0
        k = self.episodes_seen - int(self.cfg.warmup_episodes)
        decay = int(self.cfg.explore_decay_episodes)
        frac = 0.0 if decay <= 0 else max(0.0, 1.0 - k / decay)
        return float(self.cfg.explore_std) * frac


class Po4ncpaAgent(ScaledAgent):
    """PO4NCPA behind the common :class:`~.base.Agent` interface (see the module docstring).

    ``cfg`` is the ``agent`` config group (``conf/agent/po4ncpa.yaml``). Networks are initialised
    from ``seed`` (``torch.manual_seed`` inside a forked RNG, so the global torch state is left
    alone); replay sampling, horizons and exploration use a NumPy Generator seeded from ``seed``.
    Call :meth:`set_action_scale` (training) or :meth:`load_state_dict` (evaluation) before use.
    """

    name = "po4ncpa"

    def __init__(self, spec: AgentSpec, cfg, device=None, seed: int = 0, n_frames: Optional[int] = None):
        super().__init__(spec, cfg)
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.seed = int(seed)
        self.n_modes = int(spec.n_modes)
        self.history = int(cfg.action_history)
        if self.history not in (1, 2):
            raise ValueError("agent.action_history must be 1 or 2")
        self.leak = float(cfg.leak)
        self.relative = cfg.command_inputs == "relative"
        # Policy-loss options (absent from the config of a run recorded before they existed:
        # that run's behaviour, the paper's loss).
        self.objective = str(cfg.get("policy_objective", "squared"))
        self.command_penalty = float(cfg.get("command_penalty", 0.0))
        self.disagreement_penalty = float(cfg.get("disagreement_penalty", 0.0))
        self.straight_through = cfg.get("clip_gradient", "zero") == "straight_through"
        self.dither_std = float(cfg.get("dither_std", 0.0))
        self.mask = focal_mask(tuple(spec.image_shape), None if cfg.obs_mask_radius is None else float(cfg.obs_mask_radius))
        self.transform = ObsTransform(spec, str(cfg.obs_transform), float(cfg.obs_scale), self.mask)
        if spec.reward_mask is not None and str(cfg.obs_transform) != "linear":
            raise ValueError(f"reward=dark_hole needs agent.obs_transform=linear (not {cfg.obs_transform}): its "
                             "loss is linear in the predicted intensity")
        self.region = reward_region(spec, self.device)
        net = cfg.network
        conditioning = str(net.get("conditioning", "additive"))  # absent from runs recorded before FiLM
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            self.dynamics = DynamicsEnsemble(int(cfg.ensemble_size), tuple(spec.image_shape), self.history * self.n_modes,
                                             self.n_modes, torch.from_numpy(self.mask), list(net.channels),
                                             list(net.strides), int(net.hidden), int(net.hidden_layers),
                                             decoder=str(net.decoder), fields=int(net.fields),
                                             residual=bool(cfg.residual_dynamics),
                                             masked_output=bool(net.get("masked_output", False)),
                                             conditioning=conditioning).to(self.device)
            self.policy = Policy(tuple(spec.image_shape), self.n_modes, self.history * self.n_modes, list(net.channels),
                                 list(net.strides), int(net.hidden), int(net.hidden_layers),
                                 float(cfg.max_increment), conditioning=conditioning).to(self.device)
        fused = self.device.type in ("cpu", "cuda")
        self.dyn_opt = torch.optim.Adam(self.dynamics.parameters(), lr=float(cfg.dynamics_lr),
                                        weight_decay=float(cfg.dynamics_weight_decay), fused=fused)
        self.pol_opt = torch.optim.Adam(self.policy.parameters(), lr=float(cfg.policy_lr), fused=fused)
        self.rng = np.random.default_rng(np.random.SeedSequence([self.seed, STREAM_AGENT]))
        self.n_frames = n_frames
        self.replay: Optional[EpisodeReplay] = None
        self.action_scale = np.ones(self.n_modes) * float(spec.max_command_m) / 10.0
        self.scale_set = False
        self.explore = False
        self.episodes_seen = 0  # training episodes added to the replay buffer
        self.counters = {"dynamics_steps": 0, "policy_steps": 0}
        self.last_update_s = {"dynamics_s": 0.0, "policy_s": 0.0}  # wall time of the last update()
        self._prev_obs: Optional[np.ndarray] = None
        self._prev_dm: Optional[np.ndarray] = None
        # With a dither: the command without it (B, n_modes), action-scale units; the increments
        # build on it, so the dither is never integrated.
        self._undithered: Optional[np.ndarray] = None

    # ---- acting --------------------------------------------------------------------------------
    def begin_episode(self, obs: np.ndarray, info: dict) -> None:
        self._prev_obs = self.transform(obs)
        self._prev_dm = np.array(info["dm_coeffs"], dtype=float)
        self._undithered = self._to_norm(self._prev_dm).astype(np.float64)

    def act(self, obs: np.ndarray, info: dict) -> np.ndarray:
        o_t = self.transform(obs)
        dm = np.asarray(info["dm_coeffs"], dtype=float)
        b = len(o_t)
        if self.in_warmup:
            a_norm = self.rng.normal(0.0, float(self.cfg.warmup_std), (b, self.n_modes))
        else:
            a_tm1 = self._to_norm(dm)
            with torch.no_grad():
                past = policy_inputs(self._tensor(a_tm1), self._tensor(self._to_norm(self._prev_dm)), self.history,
                                     self.relative)
                delta = self.policy(self._tensor(o_t), self._tensor(self._prev_obs), past)
            delta = delta.cpu().numpy().astype(np.float64)
            sigma = self.exploration_std()
            if sigma > 0:
                delta = delta + self.rng.normal(0.0, sigma, delta.shape)
            previous = a_tm1 if self.dither_std == 0 else self._undithered
            a_norm = self.leak * previous + delta
        a_norm = np.clip(a_norm, -float(self.cfg.max_command), float(self.cfg.max_command))
        if self.dither_std > 0:
            # A known probe on top of the command, not carried into the next one: the networks
            # read the dithered command, so two images always differ by a known command change.
            self._undithered = a_norm
            if not self.in_warmup:
                a_norm = np.clip(a_norm + self.rng.normal(0.0, self.dither_std, a_norm.shape),
                                 -float(self.cfg.max_command), float(self.cfg.max_command))
        self._prev_obs, self._prev_dm = o_t, dm
        return np.clip(a_norm * self.action_scale, -self.spec.max_command_m, self.spec.max_command_m)

    # ---- learning ------------------------------------------------------------------------------
    def add_episodes(self, images: np.ndarray, dm_coeffs: np.ndarray) -> None:
        """Store episodes: ``images`` ``(N, T + 1, ny, nx)`` photons as observed, ``dm_coeffs``
        ``(N, T + 1, n_modes)`` metres, the command on the DM during each frame (frame 0 flat)."""
        images, dm_coeffs = np.asarray(images), np.asarray(dm_coeffs)
        if self.replay is None:
            self.n_frames = images.shape[1]
            self.replay = EpisodeReplay(int(self.cfg.replay_capacity), self.n_frames, tuple(self.spec.image_shape), self.n_modes)
        for img, dm in zip(images, dm_coeffs):
            self.replay.add(self.transform(img), self._to_norm(dm))
            self.episodes_seen += 1

    def _batch(self, arrays: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        return {k: self._tensor(v) for k, v in arrays.items()}

    def dynamics_step(self) -> float:
        """One Adam step of every ensemble member on its own minibatch. Returns the mean loss."""
        e, m = self.dynamics.n_members, int(self.cfg.minibatch)
        b = self._batch(self.replay.sample_transitions(self.rng, (e, m)))
        context, command = dynamics_inputs(b["a_t"], b["a_tm1"], b["a_tm2"], self.history, self.relative)
        pred = self.dynamics(b["o_t"], b["o_tm1"], context, command)
        err = ((pred - b["o_tp1"]) ** 2).sum(dim=(-2, -1))  # (E, M); masked pixels are 0 in both
        if self.cfg.dynamics_loss == "relative":
            err = err / ((b["o_tp1"] ** 2).sum(dim=(-2, -1)) + float(self.cfg.relative_loss_eps))
        elif self.cfg.dynamics_loss != "mse":
            raise ValueError("agent.dynamics_loss must be mse or relative")
        loss = err.mean(1).sum()  # members are independent: sum of per-member means
        self.dyn_opt.zero_grad(set_to_none=True)
        loss.backward()
        if self.cfg.grad_clip:
            per_member_clip_(self.dynamics, e, float(self.cfg.grad_clip))
        self.dyn_opt.step()
        self.counters["dynamics_steps"] += 1
        return float(loss.detach()) / e

    def policy_step(self) -> tuple[float, Rollout]:
        """One Adam step of the policy through the frozen ensemble. Returns the loss per imagined
        step (batch mean of ``||o_hat||^2`` + penalty) and the rollout it was computed on."""
        horizon = int(self.rng.integers(int(self.cfg.h_min), int(self.cfg.h_max) + 1))
        state = self._batch(self.replay.sample_states(self.rng, int(self.cfg.minibatch)))
        self.dynamics.requires_grad_(False)
        try:
            rollout = imagine(self.policy, self.dynamics, state, horizon, self.history, self.relative, self.leak,
                              str(self.cfg.rollout_model), self.rng, float(self.cfg.max_command),
                              straight_through=self.straight_through, disagreement=self.disagreement_penalty > 0)
            loss = rollout_loss(rollout, float(self.cfg.action_penalty), self.objective, self.command_penalty,
                                self.disagreement_penalty, region=self.region)
            self.pol_opt.zero_grad(set_to_none=True)
            loss.backward()
        finally:
            self.dynamics.requires_grad_(True)
        if self.cfg.grad_clip:
            torch.nn.utils.clip_grad_norm_(self.policy.parameters(), float(self.cfg.grad_clip))
        self.pol_opt.step()
        self.counters["policy_steps"] += 1
        return float(loss.detach()) / horizon, rollout

    def update(self, n_episodes: int = 1) -> dict[str, float]:
        """Training after ``n_episodes`` new episodes: ``dynamics_iters`` then ``policy_iters``
        steps per episode. Returns mean ``dynamics_loss`` and ``policy_loss`` (NaN if none ran)."""
        if self.replay is None or len(self.replay) == 0:
            raise RuntimeError("update() before any episode was added")
        self.dynamics.train()
        self.policy.train()
        t0 = time.perf_counter()
        dyn = [self.dynamics_step() for _ in range(int(self.cfg.dynamics_iters) * n_episodes)]
        t1 = time.perf_counter()
        pol = [self.policy_step()[0] for _ in range(int(self.cfg.policy_iters) * n_episodes)]
        self.last_update_s = {"dynamics_s": t1 - t0, "policy_s": time.perf_counter() - t1}
        return {"dynamics_loss": float(np.mean(dyn)) if dyn else float("nan"),
                "policy_loss": float(np.mean(pol)) if pol else float("nan")}

    # ---- checkpointing -------------------------------------------------------------------------
    def state_dict(self, include_replay: bool = True, include_optimizers: bool = True) -> dict[str, Any]:
        """Everything needed to continue training bit-for-bit: tensors, numbers, strings only.
        Without replay buffer and optimisers it is what evaluation needs (a few MB)."""
        state = self._common_state() | {"dynamics": self.dynamics.state_dict(), "policy": self.policy.state_dict()}
        if include_optimizers:
            state["dynamics_optimizer"] = self.dyn_opt.state_dict()
            state["policy_optimizer"] = self.pol_opt.state_dict()
        if include_replay and self.replay is not None:
            state["replay"] = self.replay.state_dict()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._check_state(state)
        self.dynamics.load_state_dict(state["dynamics"])
        self.policy.load_state_dict(state["policy"])
        if "dynamics_optimizer" in state:
            self.dyn_opt.load_state_dict(state["dynamics_optimizer"])
            self.pol_opt.load_state_dict(state["policy_optimizer"])
        self._load_common(state)
        if "replay" in state:
            r = state["replay"]
            self.replay = EpisodeReplay(int(self.cfg.replay_capacity), int(r["n_frames"]), tuple(self.spec.image_shape), self.n_modes)
            self.replay.load_state_dict(r)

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
from omegaconf import OmegaConf

from .base import Agent, AgentSpec
from .imagination import Rollout, dynamics_inputs, imagine, policy_inputs, rollout_loss
from .models import DynamicsEnsemble, Policy, per_member_clip_
from .replay import EpisodeReplay
from .settings import Po4ncpaSettings

# The agent's random stream, derived from the one user seed (the others: po4ncpa_cli.ncpa.screens).
STREAM_AGENT = 102

CHECKPOINT_AGENT_VERSION = 1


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
        self.reference = np.asarray(spec.reference_obs, dtype=np.float64)
        self.peak = float(spec.offaxis_peak_photons)
        self.transform, self.scale = transform, scale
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
    units and the exploration schedule of the module docstring. Subclasses set ``settings``
    (their :class:`~.settings.Po4ncpaSettings`), ``n_modes``, ``rng``, ``explore``,
    ``episodes_seen``, ``action_scale``, ``scale_set``, ``policy``, ``pol_opt`` and ``counters``."""

    settings: Po4ncpaSettings

    # ---- scaling -------------------------------------------------------------------------------
    def set_action_scale(self, mode_std_m: np.ndarray) -> None:
        """Per-mode NCPA RMS (metres, ``(n_modes,)``). ``action_scale: uniform`` replaces it by
        its RMS over the modes (one scale for all, the ablation reported to collapse)."""
        s = np.asarray(mode_std_m, dtype=float).reshape(self.n_modes)
        if not np.all(np.isfinite(s)) or np.any(s <= 0):
            raise ValueError("per-mode action scale must be finite and > 0")
        if self.settings.action_scale == "uniform":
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

    # ---- learning ------------------------------------------------------------------------------
    def _step_policy(self) -> None:
        """The policy's Adam step on its gradient (clipped to ``grad_clip`` if set), counted."""
        if self.settings.grad_clip:
            torch.nn.utils.clip_grad_norm_(self.policy.parameters(), self.settings.grad_clip)
        self.pol_opt.step()
        self.counters["policy_steps"] += 1

    # ---- exploration --------------------------------------------------------------------------------
    @property
    def in_warmup(self) -> bool:
        return self.explore and self.episodes_seen < self.settings.warmup_episodes

    def exploration_std(self) -> float:
        """Std of the increment noise (action-scale units) for the next training episode."""
        if not self.explore:
            return 0.0
        k = self.episodes_seen - self.settings.warmup_episodes
        decay = self.settings.explore_decay_episodes
        frac = 0.0 if decay <= 0 else max(0.0, 1.0 - k / decay)
        return self.settings.explore_std * frac


class Po4ncpaAgent(ScaledAgent):
    """PO4NCPA behind the common :class:`~.base.Agent` interface (see the module docstring).

    ``cfg`` is the ``agent`` config group (``conf/agent/po4ncpa.yaml``), read once into
    :attr:`settings` (:class:`~.settings.Po4ncpaSettings`). Networks are initialised
    from ``seed`` (``torch.manual_seed`` inside a forked RNG, so the global torch state is left
    alone); replay sampling, horizons and exploration use a NumPy Generator seeded from ``seed``.
    Call :meth:`set_action_scale` (training) or :meth:`load_state_dict` (evaluation) before use.
    """

    name = "po4ncpa"

    def __init__(self, spec: AgentSpec, cfg, device=None, seed: int = 0, n_frames: Optional[int] = None):
        super().__init__(spec, cfg)
        self.settings = st = Po4ncpaSettings.from_config(cfg, "agent")
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.seed = int(seed)
        self.n_modes = int(spec.n_modes)
        self.history = st.action_history
        self.leak = st.leak
        self.relative = st.command_inputs == "relative"
        self.straight_through = st.clip_gradient == "straight_through"
        self.mask = focal_mask(tuple(spec.image_shape), st.obs_mask_radius)
        self.transform = ObsTransform(spec, st.obs_transform, st.obs_scale, self.mask)
        if spec.reward_mask is not None and st.obs_transform != "linear":
            # not a range check: an evaluation may score a run on a dark hole it was not trained for
            raise ValueError(f"reward=dark_hole needs agent.obs_transform=linear (not {st.obs_transform}): its "
                             "loss is linear in the predicted intensity")
        self.region = reward_region(spec, self.device)
        net = st.network
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed)
            self.dynamics = DynamicsEnsemble(st.ensemble_size, tuple(spec.image_shape), self.history * self.n_modes,
                                             self.n_modes, torch.from_numpy(self.mask), list(net.channels),
                                             list(net.strides), net.hidden, net.hidden_layers,
                                             decoder=net.decoder, fields=net.fields, residual=st.residual_dynamics,
                                             masked_output=net.masked_output,
                                             conditioning=net.conditioning).to(self.device)
            self.policy = Policy(tuple(spec.image_shape), self.n_modes, self.history * self.n_modes, list(net.channels),
                                 list(net.strides), net.hidden, net.hidden_layers,
                                 st.max_increment, conditioning=net.conditioning).to(self.device)
        fused = self.device.type in ("cpu", "cuda")
        self.dyn_opt = torch.optim.Adam(self.dynamics.parameters(), lr=st.dynamics_lr,
                                        weight_decay=st.dynamics_weight_decay, fused=fused)
        self.pol_opt = torch.optim.Adam(self.policy.parameters(), lr=st.policy_lr, fused=fused)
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
        dither, max_command = self.settings.dither_std, self.settings.max_command
        if self.in_warmup:
            a_norm = self.rng.normal(0.0, self.settings.warmup_std, (b, self.n_modes))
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
            previous = a_tm1 if dither == 0 else self._undithered
            a_norm = self.leak * previous + delta
        a_norm = np.clip(a_norm, -max_command, max_command)
        if dither > 0:
            # A known probe on top of the command, not carried into the next one: the networks
            # read the dithered command, so two images always differ by a known command change.
            self._undithered = a_norm
            if not self.in_warmup:
                a_norm = np.clip(a_norm + self.rng.normal(0.0, dither, a_norm.shape), -max_command, max_command)
        self._prev_obs, self._prev_dm = o_t, dm
        return np.clip(a_norm * self.action_scale, -self.spec.max_command_m, self.spec.max_command_m)

    # ---- learning ------------------------------------------------------------------------------
    def add_episodes(self, images: np.ndarray, dm_coeffs: np.ndarray) -> None:
        """Store episodes: ``images`` ``(N, T + 1, ny, nx)`` photons as observed, ``dm_coeffs``
        ``(N, T + 1, n_modes)`` metres, the command on the DM during each frame (frame 0 flat)."""
        images, dm_coeffs = np.asarray(images), np.asarray(dm_coeffs)
        if self.replay is None:
            self.n_frames = images.shape[1]
            self.replay = EpisodeReplay(self.settings.replay_capacity, self.n_frames, tuple(self.spec.image_shape), self.n_modes)
        for img, dm in zip(images, dm_coeffs):
            self.replay.add(self.transform(img), self._to_norm(dm))
            self.episodes_seen += 1

    def _batch(self, arrays: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        return {k: self._tensor(v) for k, v in arrays.items()}

    def dynamics_step(self) -> float:
        """One Adam step of every ensemble member on its own minibatch. Returns the mean loss."""
        st = self.settings
        e, m = self.dynamics.n_members, st.minibatch
        b = self._batch(self.replay.sample_transitions(self.rng, (e, m)))
        context, command = dynamics_inputs(b["a_t"], b["a_tm1"], b["a_tm2"], self.history, self.relative)
        pred = self.dynamics(b["o_t"], b["o_tm1"], context, command)
        err = ((pred - b["o_tp1"]) ** 2).sum(dim=(-2, -1))  # (E, M); masked pixels are 0 in both
        if st.dynamics_loss == "relative":
            err = err / ((b["o_tp1"] ** 2).sum(dim=(-2, -1)) + st.relative_loss_eps)
        loss = err.mean(1).sum()  # members are independent: sum of per-member means
        self.dyn_opt.zero_grad(set_to_none=True)
        loss.backward()
        if st.grad_clip:
            per_member_clip_(self.dynamics, e, st.grad_clip)
        self.dyn_opt.step()
        self.counters["dynamics_steps"] += 1
        return float(loss.detach()) / e

    def policy_step(self) -> tuple[float, Rollout]:
        """One Adam step of the policy through the frozen ensemble. Returns the loss per imagined
        step (batch mean of ``||o_hat||^2`` + penalty) and the rollout it was computed on."""
        st = self.settings
        horizon = int(self.rng.integers(st.h_min, st.h_max + 1))
        state = self._batch(self.replay.sample_states(self.rng, st.minibatch))
        self.dynamics.requires_grad_(False)
        try:
            rollout = imagine(self.policy, self.dynamics, state, horizon, self.history, self.relative, self.leak,
                              st.rollout_model, self.rng, st.max_command,
                              straight_through=self.straight_through, disagreement=st.disagreement_penalty > 0)
            loss = rollout_loss(rollout, st.action_penalty, st.policy_objective, st.command_penalty,
                                st.disagreement_penalty, region=self.region)
            self.pol_opt.zero_grad(set_to_none=True)
            loss.backward()
        finally:
            self.dynamics.requires_grad_(True)
        self._step_policy()
        return float(loss.detach()) / horizon, rollout

    def update(self, n_episodes: int = 1) -> dict[str, float]:
        """Training after ``n_episodes`` new episodes: ``dynamics_iters`` then ``policy_iters``
        steps per episode. Returns mean ``dynamics_loss`` and ``policy_loss`` (NaN if none ran)."""
        if self.replay is None or len(self.replay) == 0:
            raise RuntimeError("update() before any episode was added")
        self.dynamics.train()
        self.policy.train()
        t0 = time.perf_counter()
        dyn = [self.dynamics_step() for _ in range(self.settings.dynamics_iters * n_episodes)]
        t1 = time.perf_counter()
        pol = [self.policy_step()[0] for _ in range(self.settings.policy_iters * n_episodes)]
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
            self.replay = EpisodeReplay(self.settings.replay_capacity, int(r["n_frames"]), tuple(self.spec.image_shape), self.n_modes)
            self.replay.load_state_dict(r)

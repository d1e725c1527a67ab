"""PO4NCPA whose dynamics model is the optics, calibrated from its own episodes (``agent.dynamics: optical``).

The same three steps as the CNN agent (:mod:`.po4ncpa`): run episodes, fit the dynamics model
on the replay buffer, optimise the policy by backpropagation through imagined rollouts of that
model. What differs is the model and the state:

* **Model**: the differentiable optical model of the phase-diversity controller
  (:class:`~po4ncpa_cli.optics.model.OpticalModel`), built from the *model system* (the
  simulated system's config with ``agent.model_system`` replaced: what the user believes the
  instrument to be), with learnt calibration parameters: the DM's gain per mode and the flux
  (:func:`~.calibration.fit_calibration`, maximum likelihood under photon + background noise,
  jointly with each episode's aberrations, started from the observer's estimates of them: one
  expectation-maximisation step per calibration), and with ``optical.registration`` the Lyot
  stop's rotation and shift (:func:`~.calibration.fit_registration`, once, at the first
  calibration). The ensemble is ``ensemble_size`` calibrations, each on a bootstrap resample of
  the last ``optical.calibration_episodes`` episodes; every ``optical.calibrate_every`` episodes
  after the warm-up they are fitted again (warm-started). Every fitted value is in
  :attr:`OpticalPo4ncpa.calibrations` (the trainer writes it to ``<run>/calibration.json``).
* **State**: the observer, the phase-diversity controller's estimator
  (:class:`~po4ncpa_cli.estimation.map_fit.MapEstimator`, of the ``optical.observer`` settings,
  on the calibrated model: the members' mean gains and flux)
  turns each frame and the DM's recent commands into an estimate ``e_t`` of the NCPA's modal
  coefficients; for dynamic NCPA with its motion model (``prediction: motion``, the default) a
  Kalman filter's estimate of the newest frame's NCPA, moved one frame ahead by that model
  (``F e_t``: the NCPA the command will meet), else ``e_t`` itself.
* **Policy** (:class:`EstimatePolicy`): ``a_t = leak a_{t-1} + delta``, ``delta = r_t + W x_t``
  with ``r_t = u_t - a_{t-1}`` the residual estimate in action-scale units, ``u = e / (g s)``
  (``e`` moved ahead as above, ``g`` the calibrated gain, ``s`` the action scale) and
  ``x_t = [r_t, u_t - u_{t-1}, ..., u_{t-k+2} - u_{t-k+1}]`` (``k = optical.policy_estimates``).
  ``W = 0`` is the phase-diversity controller's own command; what the policy learns is the
  correction (e.g. the prediction that a one-frame delay asks for, where no motion model gives it).
* **Imagination** (:meth:`OpticalPo4ncpa.policy_step`): from real states (episode ``e``, frame ``t``
  of the replay, the command then on the DM), ``H`` steps of the policy; the image of step ``h`` is
  the calibrated model's image of ``phi(t + h + 1) - g_m a_{t+h+1}`` through member ``m`` (one drawn
  per step; a second one for the disagreement penalty), ``phi(s)`` the NCPA as the observer
  estimated it afterwards: for static NCPA the mean of the episode's last five estimates, for
  dynamic NCPA the estimate of frame ``s`` (``e_{s + lag}``, ``lag`` 0 with the motion model, else
  the window's mean age). The loss is :func:`~.imagination.rollout_loss` of those images in the CNN
  agent's observation units (``obs_scale (I - I_ref) / P``, masked), with its penalties.

Warm-up (``warmup_episodes``) and exploration noise on the increment are the CNN agent's.
"""

from __future__ import annotations

import copy
import json
import time
from typing import Any, Optional

import numpy as np
import torch
from omegaconf import OmegaConf

from ..config.compose import agent_config
from ..config.sections import section
from ..metrics import FIRST_KEPT_FRAME
from .base import AgentSpec
from .calibration import fit_calibration, fit_registration
from .imagination import Rollout, clip_command, member_disagreement, other_member, rollout_loss
from .phase_diversity import build_estimator
from .po4ncpa import STREAM_AGENT, ScaledAgent, focal_mask, reward_region
from .settings import PhaseDiversitySettings, Po4ncpaSettings

#: Static NCPA: the mean of an episode's last this many estimates is taken as its NCPA.
LATE_ESTIMATES = 5

#: Observer settings fixed by the agent: no guard (the policy commands; the observer only
#: estimates, and the phase-diversity controller's command keys have no effect on it).
OBSERVER_FIXED = {"gain": 1.0, "probe_nm": 0.0, "guard_frames": 0}



def block_maps(backward: np.ndarray, forward: np.ndarray, size: int) -> np.ndarray:
    """The motion model's maps ``(size, n, n)`` from the NCPA of a block's last frame to each of its
    ``size`` frames, oldest first (the last the identity), as
    :func:`~po4ncpa_cli.agents.calibration.fit_calibration` takes them: ``backward`` ``(K, n, n)``
    the observer's backward maps of its window, oldest first (``B_{K-1}, ..., B_1, B_0 = I``),
    ``forward`` ``(n, n)`` its one-frame prediction ``F``. A frame ``j`` frames older gets ``B_j``,
    and beyond the window ``B_{K-1} B_1^{j-K+1}`` (``B_1 = F^-1`` for a window of one)."""
    newest_first = np.asarray(backward)[::-1]
    K = len(newest_first)
    one = newest_first[1] if K > 1 else np.linalg.inv(forward)
    lag = [newest_first[j] if j < K else newest_first[K - 1] @ np.linalg.matrix_power(one, j - K + 1)
           for j in range(size)]
    return np.stack(lag[::-1])

class EstimatePolicy(torch.nn.Module):
    """``delta_i = r_i + w_i0 r_i + sum_j w_ij d_ij`` per mode ``i`` (module docstring): ``r`` ``(B, n)``
    the residual estimate and ``d`` ``(B, (k - 1) n)`` the mode's last changes of the estimate
    (``d_ij``: the ``j``-th, newest first), action-scale units. Per mode and without a bias, a
    modal linear predictor: ``n k`` weights, starting at zero (the phase-diversity controller's
    command). (A full ``n k x n`` matrix with a bias learnt to fit the replay's estimation errors
    and lost 0.7 pp behind the VVC, docs/learning.md.)"""

    def __init__(self, n_modes: int, k: int):
        super().__init__()
        self.k = int(k)
        self.weight = torch.nn.Parameter(torch.zeros(n_modes, self.k))

    def forward(self, residual: torch.Tensor, changes: torch.Tensor) -> torch.Tensor:
        x = torch.cat([residual[:, None, :], changes.reshape(len(residual), self.k - 1, -1)], dim=1)  # (B, k, n)
        return residual + torch.einsum("bjn,nj->bn", x, self.weight)


def estimate_changes(u: torch.Tensor, k: int) -> torch.Tensor:
    """``(B, (k - 1) n)``: ``u_t - u_{t-1}, ..., u_{t-k+2} - u_{t-k+1}`` of the last ``k`` estimates
    ``u`` ``(B, m, n)`` (oldest first; fewer than ``k`` are padded with the oldest, changes 0)."""
    if k <= 1:
        return u.new_zeros((u.shape[0], 0))
    if u.shape[1] < k:
        u = torch.cat([u[:, :1].expand(-1, k - u.shape[1], -1), u], dim=1)
    u = u[:, -k:]
    return (u[:, 1:] - u[:, :-1]).flip(1).reshape(u.shape[0], -1)


class OpticalPo4ncpa(ScaledAgent):
    """PO4NCPA on the calibrated optical model; see the module docstring. ``cfg``: the ``agent``
    config (``conf/agent/po4ncpa.yaml`` with ``dynamics: optical``), read once into :attr:`settings`
    (:class:`~.settings.Po4ncpaSettings`, its ``optical`` section); ``spec.system`` is needed."""

    name = "po4ncpa"

    def __init__(self, spec: AgentSpec, cfg, device=None, seed: int = 0, n_frames: Optional[int] = None):
        super().__init__(spec, cfg)
        if spec.system is None:
            raise ValueError("agent.dynamics=optical needs the system's config (AgentSpec.system)")
        self.settings = st = Po4ncpaSettings.from_config(cfg, "agent")
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.seed = int(seed)
        self.n_modes = int(spec.n_modes)
        self.k = st.optical.policy_estimates
        self.leak = st.leak
        self.mask = focal_mask(tuple(spec.image_shape), st.obs_mask_radius)
        self.region = reward_region(spec, self.device)
        self.registration = None  # (rotation_deg, (shift_x, shift_y)) once fitted
        self._build_observer()
        members = st.ensemble_size
        #: Calibrated DM gain per member and mode ``(members, n_modes)`` and flux ``(members,)``.
        self.gains = np.tile(self.nominal_gains, (members, 1))
        self.flux = np.ones(members)
        self.policy = EstimatePolicy(self.n_modes, self.k).to(self.device)
        self.pol_opt = torch.optim.Adam(self.policy.parameters(), lr=st.policy_lr)
        self.rng = np.random.default_rng(np.random.SeedSequence([self.seed, STREAM_AGENT]))
        self.n_frames = n_frames
        self.action_scale = np.ones(self.n_modes) * float(spec.max_command_m) / 10.0
        self.scale_set = False
        self.explore = False
        self.episodes_seen = 0
        self.counters = {"dynamics_steps": 0, "policy_steps": 0}
        self.last_update_s = {"dynamics_s": 0.0, "policy_s": 0.0}
        #: One record per calibration: episode, reduced chi-square, gains, flux, registration.
        self.calibrations: list[dict[str, Any]] = []
        #: Replay: frames ``(N, T + 1, n_det)`` photons, commands ``(N, T + 1, n)`` metres,
        #: the observer's estimates ``(N, T, n_total)`` radians (frame ``t``'s, for ``t < T``).
        self.replay: dict[str, np.ndarray] = {}
        #: The observer's estimate ``(B, n_total)`` of each frame of the episodes being run.
        self._estimates: list[torch.Tensor] = []

    # ---- the model and its observer ------------------------------------------------------------
    def _build_observer(self) -> None:
        pd_cfg = OmegaConf.merge(agent_config("phase_diversity"), self.settings.optical.observer, OBSERVER_FIXED)
        model_system = copy.deepcopy(self.settings.model_system)
        if self.registration is not None:
            rotation, shift = self.registration
            model_system.setdefault("coronagraph", {}).setdefault("lyot", {}).update(
                rotation_deg=float(rotation), shift=[float(v) for v in shift])
        pd_cfg.model_system = model_system
        self.observer = build_estimator(self.spec, PhaseDiversitySettings.from_config(pd_cfg, "agent"),
                                        device=self.device, seed=self.seed)
        self.model = self.observer.model
        self.nominal_gains = np.asarray(self.observer.dm_gains, dtype=float).copy()
        window = self.observer.window
        #: The observer's motion model (``prediction: motion``, dynamic NCPA) or None.
        self.forward = None if self.observer.forward is None else self.observer.forward.float()
        # Frames between the newest frame and the NCPA an estimate is of: 0 with the motion model
        # (the estimate is of the newest frame's), else the window's mean age.
        self.lag = 0 if self.forward is not None or not window else (window - 1) // 2
        self.static = section(self.spec.system, "ncpa").mode == "static"
        with torch.no_grad():
            self.reference = self.model.images(torch.zeros((1, self.model.n_total), device=self.model.device)).float()
        self.mask_t = torch.as_tensor(self.mask.reshape(-1), dtype=torch.float32, device=self.model.device)

    def _apply_calibration(self) -> None:
        """The observer sees through the members' mean calibration."""
        self.observer.set_calibration(self.gains.mean(0), float(self.flux.mean()))

    # ---- acting --------------------------------------------------------------------------------
    def begin_episode(self, obs: np.ndarray, info: dict) -> None:
        self.observer.reset(None if info is None else info.get("episode_index"))
        self._estimates = []

    def _units(self) -> torch.Tensor:
        """Radians of estimate per action-scale unit of command ``(n_modes,)`` (mean calibration)."""
        return torch.as_tensor(self.gains.mean(0) * self.action_scale * self.model.phase_per_m, dtype=torch.float32,
                               device=self.model.device)

    def _delta(self, estimates: torch.Tensor, a_prev: torch.Tensor) -> torch.Tensor:
        """The policy's increment ``(B, n)`` from the last estimates ``(B, m, n_total)`` radians and
        the command on the DM ``a_prev`` ``(B, n)`` action-scale units."""
        ahead = estimates.float() if self.forward is None else estimates.float() @ self.forward.T
        u = ahead[..., :self.n_modes] / self._units()
        return self.policy(u[:, -1] - a_prev, estimate_changes(u, self.k))

    def command_clip(self) -> torch.Tensor:
        """The command's clip per mode ``(n_modes,)`` in action-scale units: ``agent.max_command``,
        or the DM's stroke alone (``dm.max_command_m`` over each mode's action scale) with ``null``
        or, in dynamic NCPA, with ``optical.stroke_clip_dynamic`` (a dynamic NCPA's modes drift
        beyond a few of their frame-0 standard deviations within one episode)."""
        stroke = self.spec.max_command_m / self.action_scale
        clip = stroke if self.settings.clips_by_stroke_alone(self.static) else np.full(self.n_modes, self.settings.max_command)
        return torch.as_tensor(clip, dtype=torch.float32)

    def act(self, obs: np.ndarray, info: dict) -> np.ndarray:
        self._estimates.append(self.observer.update(obs, info["dm_coeffs"]).detach())
        dm = np.asarray(info["dm_coeffs"], dtype=float)
        b = len(dm)
        st = self.settings
        if self.in_warmup:
            # Probes for the calibration: warmup_std action-scale units per mode, at least
            # optical.warmup_floor_nm (a weak mode's gain is identifiable only from commands well
            # above the noise), not clipped to max_command (the DM's stroke still holds).
            floor = st.optical.warmup_floor_nm * 1e-9 / self.action_scale
            a_norm = self.rng.normal(0.0, 1.0, (b, self.n_modes)) * np.maximum(st.warmup_std, floor)
            return np.clip(a_norm * self.action_scale, -self.spec.max_command_m, self.spec.max_command_m)
        a_prev = self._to_norm(dm).astype(np.float64)
        recent = torch.stack(self._estimates[-self.k:], 1)
        with torch.no_grad():
            delta = self._delta(recent, torch.as_tensor(a_prev, dtype=torch.float32, device=self.model.device))
        delta = delta.cpu().numpy().astype(np.float64)
        sigma = self.exploration_std()
        if sigma > 0:
            delta = delta + self.rng.normal(0.0, sigma, delta.shape)
        a_norm = self.leak * a_prev + delta
        clip = self.command_clip().numpy()
        a_norm = np.clip(a_norm, -clip, clip)
        return np.clip(a_norm * self.action_scale, -self.spec.max_command_m, self.spec.max_command_m)

    # ---- learning ------------------------------------------------------------------------------
    def add_episodes(self, images: np.ndarray, dm_coeffs: np.ndarray) -> None:
        """Store episodes (``images`` ``(N, T + 1, ny, nx)`` photons as observed, ``dm_coeffs``
        ``(N, T + 1, n_modes)`` metres, the commands) with the observer's estimates of the episodes
        just run (:meth:`act` recorded them)."""
        images, commands = np.asarray(images, dtype=np.float32), np.asarray(dm_coeffs, dtype=float)
        n, frames = images.shape[:2]
        if len(self._estimates) != frames - 1 or self._estimates[0].shape[0] < n:
            raise ValueError(f"add_episodes: {n} episodes of {frames} frames, but the observer estimated "
                             f"{len(self._estimates)} frames of {self._estimates[0].shape[0] if self._estimates else 0} "
                             "episodes: add the episodes this agent has just run")
        new = {"frames": images.reshape(n, frames, -1), "commands": commands,
               "estimates": torch.stack(self._estimates, 1)[:n].cpu().numpy().astype(np.float32)}
        if self.n_frames is None:
            self.n_frames = frames
        cap = self.settings.replay_capacity
        for key, value in new.items():
            held = self.replay.get(key)
            self.replay[key] = (value if held is None else np.concatenate([held, value]))[-cap:]
        self.episodes_seen += n

    def calibrate(self) -> float:
        """Fit the ensemble's calibrations (and, the first time with ``optical.registration``, the
        Lyot stop's registration) on the last ``optical.calibration_episodes`` episodes; returns the
        members' mean reduced chi-square."""
        oc = self.settings.optical
        L = oc.calibration_episodes
        frames, commands = self.replay["frames"][-L:], self.replay["commands"][-L:]
        estimates = self.replay["estimates"][-L:]
        background, offset = self.observer.likelihood.background, self.observer.likelihood.offset
        iterations = oc.calibration_iterations
        if oc.registration and self.registration is None:
            reg = fit_registration(self.model.optics, frames, commands, background, offset, n_extra=self.model.n_extra,
                                   iterations=iterations, device=self.model.device)
            self.registration = (reg.rotation_deg, reg.shift)
            self._build_observer()
        block = oc.frames_per_aberration
        if block is None and not self.static:
            # a moving NCPA: one unknown per 4 frames (not one per frame: an aberration per frame
            # absorbs any DM gain, a - g c = (a + d c) - (g + d) c)
            block = 4
        T1 = frames.shape[1]
        size = T1 if block is None else block
        n_blocks = -(-T1 // size)
        # With the motion model each frame of a block sees the block's last frame's aberration moved
        # back by the model, which starts at the observer's estimate of that frame; without it the
        # block's one aberration starts at the estimate nearest its centre (frame t's estimate exists
        # for t < T); one block per episode starts at the mean of the late estimates.
        maps = None if self.forward is None or n_blocks == 1 else self._block_maps(size)
        if n_blocks == 1:
            start = estimates[:, -LATE_ESTIMATES:].mean(1, keepdims=True)
        else:
            first = np.arange(n_blocks) * size
            last = np.minimum(first + size, T1) - 1                                              # a short last block
            at = last if maps is not None else first + (last - first + 1) // 2 + self.lag
            start = estimates[:, np.minimum(at, estimates.shape[1] - 1)]
        start_m = start / self.model.phase_per_m
        chi2 = []
        for m in range(len(self.gains)):
            pick = np.arange(len(frames)) if len(self.gains) == 1 else self.rng.integers(0, len(frames), len(frames))
            cal = fit_calibration(self.model, frames[pick], commands[pick], background, offset, iterations,
                                  dm_gain0=self.gains[m], flux_scale0=float(self.flux[m]), aberration0_m=start_m[pick],
                                  frames_per_aberration=block, frame_maps=maps)
            self.gains[m], self.flux[m] = cal.dm_gain, cal.flux_scale
            chi2.append(cal.reduced_chi2)
        self._apply_calibration()
        record = {"episode": int(self.episodes_seen), "reduced_chi2": [float(x) for x in chi2],
                  "flux_scale": [float(x) for x in self.flux], "dm_gain_mean": [float(x) for x in self.gains.mean(1)],
                  "dm_gain": self.gains.mean(0).tolist(), "dm_gain_member_std": self.gains.std(0).tolist()}
        if self.registration is not None:
            record |= {"lyot_rotation_deg": float(self.registration[0]),
                       "lyot_shift": [float(v) for v in self.registration[1]]}
        self.calibrations.append(record)
        self.counters["dynamics_steps"] += 1
        return float(np.mean(chi2))

    def _block_maps(self, size: int) -> np.ndarray:
        """The motion model's maps for the calibration's blocks of ``size`` frames (:func:`block_maps`)."""
        return block_maps(self.observer.backward.cpu().numpy(), self.observer.forward.cpu().numpy(), size)

    def _images(self, residual: torch.Tensor, member: int) -> torch.Tensor:
        """Member ``member``'s observation ``(B, ny, nx)`` of residuals ``(B, n_total)`` radians."""
        flux = float(self.flux[member])
        img = flux * (self.model.images(residual).float() - self.reference)
        o = self.settings.obs_scale * img * self.mask_t
        return o.reshape((-1,) + tuple(self.spec.image_shape))

    def _truth(self, est: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """The NCPA at frames ``s`` ``(B,)`` of episodes whose estimates are ``est`` ``(B, T, n_total)``
        (module docstring: the late mean for static NCPA, ``e_{s + lag}`` for dynamic)."""
        if self.static:
            return est[:, -LATE_ESTIMATES:].mean(1)
        idx = torch.clamp(s + self.lag, max=est.shape[1] - 1)
        return est[torch.arange(len(est)), idx]

    def policy_step(self) -> tuple[float, Rollout]:
        """One Adam step of the policy through imagined rollouts of the calibrated model."""
        st = self.settings
        horizon = int(self.rng.integers(st.h_min, st.h_max + 1))
        est_all, cmd_all = self.replay["estimates"], self.replay["commands"]
        T = est_all.shape[1]
        B = st.minibatch
        ep = self.rng.integers(0, len(est_all), B)
        # Starts after the first frames' transient (the frames the metrics leave out, and the
        # policy's history of estimates inside them), early enough for the rollout's truth.
        first = min(FIRST_KEPT_FRAME + self.k - 1, max(T - horizon - self.lag - 1, 0))
        t0 = self.rng.integers(first, max(T - horizon - self.lag, first + 1), B)
        dev = self.model.device
        est = torch.as_tensor(est_all[ep], device=dev)                                    # (B, T, n_total)
        a = torch.as_tensor(self._to_norm(cmd_all[ep, t0]), device=dev)                    # command during frame t
        steps = torch.as_tensor(t0, device=dev)
        members = len(self.gains)
        gains = torch.as_tensor(self.gains * self.action_scale * self.model.phase_per_m, dtype=torch.float32, device=dev)
        out = Rollout()
        straight = st.clip_gradient == "straight_through"
        clip = self.command_clip().to(dev)
        for h in range(horizon):
            now = steps + h
            window = torch.stack([est[torch.arange(B), torch.clamp(now - j, min=0)] for j in range(self.k - 1, -1, -1)], 1)
            delta = self._delta(window, a)
            a = clip_command(self.leak * a + delta, clip, straight)
            phi = self._truth(est, now + 1)
            member = int(self.rng.integers(members))
            extra = torch.zeros((B, self.model.n_extra), device=dev)
            shape = lambda g: torch.cat([a * g, extra], dim=1)  # noqa: E731
            o = self._images(phi - shape(gains[member]), member)
            if st.disagreement_penalty > 0 and members > 1:
                other = other_member(self.rng, members, member)
                out.disagreements.append(member_disagreement(o, self._images(phi - shape(gains[other]), other)))
            out.predictions.append(o)
            out.increments.append(delta)
            out.commands.append(a)
            out.members.append(member)
        loss = rollout_loss(out, st.action_penalty, st.policy_objective, st.command_penalty,
                            st.disagreement_penalty if out.disagreements else 0.0, region=self.region)
        self.pol_opt.zero_grad(set_to_none=True)
        loss.backward()
        self._step_policy()
        return float(loss.detach()) / horizon, out

    def update(self, n_episodes: int = 1) -> dict[str, float]:
        """After ``n_episodes`` new episodes: the calibration (at the end of the warm-up, then every
        ``optical.calibrate_every`` episodes), then ``policy_iters`` policy steps per episode.
        ``dynamics_loss``: the last calibration's mean reduced chi-square (NaN before the first)."""
        if not self.replay:
            raise RuntimeError("update() before any episode was added")
        warm = self.settings.warmup_episodes
        every = self.settings.optical.calibrate_every
        t0 = time.perf_counter()
        seen, before = self.episodes_seen, self.episodes_seen - n_episodes
        due = seen >= warm and (not self.calibrations or (every > 0 and seen // every > before // every))
        if due:
            self.calibrate()
        t1 = time.perf_counter()
        pol = [self.policy_step()[0] for _ in range(self.settings.policy_iters * n_episodes)]
        self.last_update_s = {"dynamics_s": t1 - t0, "policy_s": time.perf_counter() - t1}
        chi2 = float(np.mean(self.calibrations[-1]["reduced_chi2"])) if self.calibrations else float("nan")
        return {"dynamics_loss": chi2, "policy_loss": float(np.mean(pol)) if pol else float("nan")}

    # ---- checkpointing -------------------------------------------------------------------------
    def state_dict(self, include_replay: bool = True, include_optimizers: bool = True) -> dict[str, Any]:
        dynamics = {"gains": torch.from_numpy(self.gains.copy()), "flux": torch.from_numpy(self.flux.copy()),
                    "registration": torch.tensor([] if self.registration is None else
                                                 [self.registration[0], *self.registration[1]], dtype=torch.float64)}
        state = self._common_state() | {"dynamics": dynamics, "policy": self.policy.state_dict(),
                                        "calibrations_json": json.dumps(self.calibrations)}
        if include_optimizers:
            state["policy_optimizer"] = self.pol_opt.state_dict()
        if include_replay and self.replay:
            state["replay"] = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in self.replay.items()}
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._check_state(state)
        dyn = state["dynamics"]
        gains, flux = dyn["gains"].numpy().astype(float), dyn["flux"].numpy().astype(float)
        if gains.shape != self.gains.shape or flux.shape != self.flux.shape:
            raise ValueError(f"checkpoint has {len(gains)} calibrations of {gains.shape[1:]} gains, this agent "
                             f"{len(self.gains)} of {self.gains.shape[1:]} (agent.ensemble_size must match)")
        reg = dyn["registration"].numpy().astype(float)
        registration = None if reg.size == 0 else (float(reg[0]), (float(reg[1]), float(reg[2])))
        if registration != self.registration:
            self.registration = registration
            self._build_observer()
        self.gains, self.flux = gains, flux
        self.policy.load_state_dict(state["policy"])
        if "policy_optimizer" in state:
            self.pol_opt.load_state_dict(state["policy_optimizer"])
        self._load_common(state)
        self.calibrations = json.loads(state.get("calibrations_json", "[]"))
        if "replay" in state:
            self.replay = {k: v.numpy() for k, v in state["replay"].items()}
        self._apply_calibration()


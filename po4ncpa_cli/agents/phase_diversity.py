"""Sequential phase diversity: a model-based focal-plane controller with no training (``agent=phase_diversity``).

The yardstick every agent is measured against: what a model of the optics extracts from the
images and the DM's own command changes. At frame ``t`` of an episode the NCPA's modal
coefficients ``phi`` (radians, the DM's modes and ``extra_modes`` nuisance modes after them) are
the maximum a-posteriori fit of the last ``K = window`` frames ``s``:

    phi_t = argmin_phi  sum_s sum_p w_sp (y_sp - I_p(phi - D_s))^2  +  sum_k (phi_k / sigma_k)^2

with ``y_s`` the observed frame in raw contrast, ``I`` the images of
:class:`po4ncpa_cli.optics.model.OpticalModel` (the controller's model system), ``D_s`` the DM's
shape during frame ``s`` (the known command times the model's DM gains: the diversity),
``w_sp = P^2 / (b + P max(y_sp, 0))`` the inverse photon + background variance (``P`` the off-axis
peak, ``b`` the background, photons) and ``sigma_k`` the RMS of mode ``k`` over NCPA screens of the
model system drawn from a stream of their own (never a training or evaluation screen).

One image behind a vortex barely tells the sign of an even radial-order mode (defocus,
astigmatism, ...): ``I(phi) ~ I(-phi)`` for the even part. Two frames with different, known DM
shapes break the symmetry, so ``window >= 2`` recovers it and ``window = 1`` cannot.

Solver: Levenberg-Marquardt on the Gauss-Newton normal equations (the frozen-response Jacobian,
:meth:`~po4ncpa_cli.optics.model.OpticalModel.jacobian_frozen`), batched over episodes and starts:
at frame 0 ``first_starts`` starts (zero and draws of the even part from the prior); later the
previous estimate and, with ``flip_restart``, the same with its even part flipped; the start of
lowest cost wins. Command: the estimate of the commanded modes (divided by the model's DM gain)
for static NCPA; with ``prediction: linear`` (dynamic NCPA) the estimate plus one frame of the
least-squares slope of the last ``prediction_frames`` estimates, the same slope shifting the
earlier frames of the window to the current one.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from ..config.sections import section
from ..errors import ConfigError
from ..metrics import mode_classes
from .base import Agent, AgentSpec

PREDICTIONS = ("auto", "none", "linear")


#: The sections of the system a controller's model may change (``agent.model_system``).
MODEL_SECTIONS = ("telescope", "coronagraph", "dm", "camera", "ncpa")


def _leaves(tree: dict, prefix: str = "") -> list[str]:
    """Dotted paths of the leaves of a nested mapping (lists are leaves)."""
    out = []
    for key, value in tree.items():
        path = f"{prefix}{key}"
        out += _leaves(value, path + ".") if isinstance(value, dict) and value else [path]
    return out


def model_system_config(system: DictConfig, overrides) -> DictConfig:
    """The controller's model system: the simulated system's config ``system`` with the keys of
    ``overrides`` (a mapping, ``agent.model_system``) replaced, e.g. ``{dm: {gain: 1.0}}``."""
    cfg = OmegaConf.create(OmegaConf.to_container(system, resolve=True))
    if overrides:
        extra = OmegaConf.create(OmegaConf.to_container(overrides, resolve=True) if isinstance(overrides, DictConfig)
                                 else dict(overrides))
        for key in extra:
            if key not in MODEL_SECTIONS:
                raise ConfigError(f"agent.model_system.{key} is not allowed: the model system's sections are "
                                  f"{', '.join(MODEL_SECTIONS)}")
        for path in _leaves(OmegaConf.to_container(extra)):
            if OmegaConf.select(cfg, path, default="__absent__") == "__absent__":
                raise ConfigError(f"agent.model_system.{path} is not a key of the system (check its spelling)")
        cfg = OmegaConf.merge(cfg, extra)
    return cfg


class PhaseDiversity(Agent):
    """Sequential phase-diversity controller; see the module docstring. ``cfg``: ``conf/agent/phase_diversity.yaml``."""

    name = "phase_diversity"
    #: Uses a model of the optics (as fitting uses the truth): reported as such.
    model_based = True

    def __init__(self, spec: AgentSpec, cfg, device=None, seed: int = 0):
        super().__init__(spec, cfg)
        from ..ncpa.screens import STREAM_PRIOR
        from ..ncpa.statistics import estimate_mode_std
        from ..optics.model import OpticalModel
        from ..optics.system import OpticalSystem

        if spec.system is None:
            raise ConfigError("agent=phase_diversity needs the system's config (AgentSpec.system)")
        self.window = int(cfg.window)
        self.outer_iterations, self.iterations = int(cfg.outer_iterations), int(cfg.iterations)
        self.first_outer_iterations, self.first_iterations = int(cfg.first_outer_iterations), int(cfg.first_iterations)
        self.first_starts = int(cfg.first_starts)
        self.flip_restart = bool(cfg.flip_restart)
        self.gain = float(cfg.gain)
        model_cfg = model_system_config(spec.system, cfg.get("model_system"))
        optics = OpticalSystem.from_config(model_cfg)
        if optics.n_modes != spec.n_modes or optics.image_shape != tuple(spec.image_shape):
            raise ConfigError(f"agent.model_system: the model has {optics.n_modes} modes and images "
                              f"{optics.image_shape}; the system {spec.n_modes} and {tuple(spec.image_shape)}")
        self.model = OpticalModel(optics, n_extra=int(cfg.extra_modes), field=str(cfg.field_model),
                                  device="cpu" if device is None else device)
        m = self.model
        ncpa = section(model_cfg, "ncpa")
        prediction = str(cfg.prediction)
        self.prediction = ("linear" if ncpa.mode == "dynamic" else "none") if prediction == "auto" else prediction
        self.prediction_frames = int(cfg.prediction_frames)
        self.frame_decay = float(cfg.frame_decay)
        self.restart_chi2 = float(cfg.restart_chi2)
        camera = optics.camera
        self.background = float(camera.background_photons)
        self.offset = 0.0 if bool(camera.subtract_background) else self.background
        self.peak = m.peak_photons
        std = estimate_mode_std(optics, ncpa, int(cfg.prior_screens), int(seed), modes=m.modes, stream=STREAM_PRIOR)
        #: Prior RMS per modelled mode ``(n_total,)`` radians.
        self.prior_std = torch.as_tensor(std * m.phase_per_m * float(cfg.prior_scale), dtype=torch.float64,
                                         device=m.device).clamp(min=1e-12)
        even = mode_classes(m.noll_indices) == "even"
        self.even = torch.as_tensor(even, device=m.device)
        self.dm_gains = np.asarray(optics.dm_gains, dtype=float)
        self.seed = int(seed)
        self.begin_episode(None, None)

    # ---- episode state -----------------------------------------------------------------------
    def begin_episode(self, obs, info):
        self.frames: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []  # (y, w, D) per frame
        self.estimates: list[torch.Tensor] = []
        self.c_hat: Optional[torch.Tensor] = None
        #: Lost estimates replaced by a restart (since the controller was built).
        self.restarts = getattr(self, "restarts", 0)

    def _first_starts(self, episodes: np.ndarray) -> list[torch.Tensor]:
        """Starts at an episode's first frame (and after a lost estimate): zero and
        ``first_starts - 1`` draws of the even part from 0.7 times the prior, seeded by
        ``(seed, episode)`` (so each episode's fit depends on that episode only)."""
        from ..ncpa.screens import STREAM_PRIOR

        m = self.model
        B = len(episodes)
        draws = np.stack([np.random.default_rng(np.random.SeedSequence([self.seed, STREAM_PRIOR, int(k)]))
                          .standard_normal((max(self.first_starts - 1, 0), m.n_total)) for k in episodes], axis=1)
        starts = [torch.zeros((B, m.n_total), dtype=torch.float64, device=m.device)]
        for z in torch.as_tensor(draws, device=m.device):
            starts.append(torch.where(self.even[None], z * self.prior_std * 0.7, torch.zeros_like(z)))
        return starts

    # ---- the fit -----------------------------------------------------------------------------
    def _fit(self, c, y, w, D, outer: int, inner: int):
        """Gauss-Newton from starts ``c`` ``(M, n)`` float64 radians for frames ``y``, weights ``w``
        ``(M, K, n_det)`` and DM shapes ``D`` ``(M, K, n)``: ``(estimate, cost)``.

        ``outer`` times: the model's fields at the current estimate (the expensive part, ``K``
        propagations per start), the frozen-response Jacobian and the Gauss-Newton matrix there;
        then ``inner`` Levenberg-Marquardt steps on the local model, whose fields are those plus
        the field response times the change (exact to first order in the change, and cheap)."""
        M, K, P = y.shape
        n = c.shape[1]
        m = self.model
        inv2 = (1.0 / self.prior_std) ** 2
        wf = w.reshape(M * K, 1, P)
        cost = None
        lam = torch.full((M,), 1e-3, dtype=torch.float64, device=c.device)  # carried across outer iterations
        for _ in range(outer):
            c0 = c
            f0 = m.fields((c0[:, None, :] - D).reshape(M * K, n))                       # (M K, n_c, P)
            J = m.jacobian_frozen(f0)                                                    # (M K, n, P)
            H = torch.bmm(J * wf, J.transpose(1, 2)).reshape(M, K, n, n).sum(1).double() + torch.diag(inv2)
            # Levenberg damping in prior-whitened coordinates x = c / sigma: H_x = S H S, and
            # (H_x + lam I)^-1 from one eigendecomposition per outer iteration.
            s = self.prior_std
            evals, V = torch.linalg.eigh(H * s[:, None] * s[None, :])

            def local(c):
                """Cost ``(M,)`` and gradient ``(M, n)`` of the local model at ``c``."""
                delta = (c - c0).to(m.dtype).repeat_interleave(K, dim=0)                # (M K, n)
                f = f0 + torch.einsum("bk,kcp->bcp", delta, m.G)
                res = y - m.images(None, fields=f).reshape(M, K, P)
                wr = (w * res).reshape(M * K, 1, P)
                # d cost / dc = -2 J^T W res, with J^T v = 2 mean_l Re(G_l conj(f_l) v): no Jacobian needed
                jt = torch.einsum("kcp,bcp->bk", m.G, f.conj() * wr).real * (2.0 / f.shape[1])
                g = -2 * jt.reshape(M, K, n).sum(1).double() + 2 * c * inv2
                return (w * res * res).sum(dim=(1, 2)).double() + (c * c * inv2).sum(dim=1), g

            cost, g = local(c)
            for _ in range(inner):
                gx = torch.einsum("mnk,mn->mk", V, g * s) / (2 * (evals + lam[:, None]))
                new = c - s * torch.einsum("mnk,mk->mn", V, gx)
                cost_new, g_new = local(new)
                ok = cost_new < cost
                c = torch.where(ok[:, None], new, c)
                cost = torch.where(ok, cost_new, cost)
                g = torch.where(ok[:, None], g_new, g)
                lam = torch.where(ok, lam / 3, lam * 4).clamp(1e-6, 1e6)
        return c, cost

    def _best(self, starts: list, Y, W, Ds, outer: int, inner: int):
        """The fit from each start (a list of ``(b, n)``) on frames ``Y``, ``W``, ``Ds`` ``(b, K, ...)``:
        per episode, the estimate ``(b, n)`` and cost ``(b,)`` of the start that ends lowest."""
        S, b = len(starts), len(starts[0])
        c, cost = self._fit(torch.cat(starts), Y.repeat(S, 1, 1), W.repeat(S, 1, 1), Ds.repeat(S, 1, 1), outer, inner)
        best = cost.reshape(S, b).argmin(0)
        pick = torch.arange(b, device=c.device)
        return c.reshape(S, b, -1)[best, pick], cost.reshape(S, b)[best, pick]

    def _slope(self) -> Optional[torch.Tensor]:
        """Least-squares slope ``(B, n)`` radians per frame of the last ``prediction_frames`` estimates."""
        if self.prediction != "linear" or len(self.estimates) < 2:
            return None
        e = torch.stack(self.estimates[-self.prediction_frames:])                 # (m, B, n)
        t = torch.arange(len(e), dtype=torch.float64, device=e.device)
        t = t - t.mean()
        return torch.einsum("m,mbn->bn", t, e - e.mean(0)) / (t * t).sum()

    def act(self, obs, info):
        m = self.model
        B = len(obs)
        obs_t = torch.as_tensor(np.asarray(obs, dtype=np.float64).reshape(B, -1), device=m.device)
        y = ((obs_t - self.offset) / self.peak).float()
        w = (self.peak ** 2 / (self.background + self.peak * y.clamp(min=0).double())).float()
        shape = np.asarray(info["dm_coeffs"], dtype=float) * self.dm_gains                 # the DM's shape, metres
        D = torch.zeros((B, m.n_total), dtype=torch.float64, device=m.device)
        D[:, :m.n_commanded] = m.radians(shape)
        self.frames.append((y, w, D))
        if self.window:
            del self.frames[:-self.window]
        K = len(self.frames)
        recent = self.frames[-K:]
        Y = torch.stack([f[0] for f in recent], 1)
        W = torch.stack([f[1] for f in recent], 1)
        Ds = torch.stack([f[2] for f in recent], 1)                                  # (B, K, n)
        age = torch.arange(K - 1, -1, -1, dtype=torch.float64, device=m.device)      # t - s of each frame
        decay = self.frame_decay ** age                                              # (K,)
        if self.frame_decay != 1.0:  # older frames count less (the NCPA has moved since)
            W = W * decay.to(W.dtype)[None, :, None]
        episodes = np.asarray(info.get("episode_index", np.zeros(B)), dtype=np.int64).reshape(-1)
        if self.c_hat is None:
            c_hat, cost = self._best(self._first_starts(episodes), Y, W, Ds, self.first_outer_iterations,
                                     self.first_iterations)
        else:
            starts = [self.c_hat]
            if self.flip_restart:
                starts.append(torch.where(self.even[None], -self.c_hat, self.c_hat))
            c_hat, cost = self._best(starts, Y, W, Ds, self.outer_iterations, self.iterations)
            # A lost estimate (reduced chi-square of the fit above restart_chi2): the first frame's
            # starts again, on the same frames, for those episodes.
            chi2 = (cost - (c_hat * c_hat / self.prior_std ** 2).sum(1)) / float(Y.shape[1] * Y.shape[2])
            self.last_chi2 = chi2
            lost = torch.nonzero(chi2 > self.restart_chi2)[:, 0] if self.restart_chi2 > 0 else []
            if len(lost):
                again, cost_again = self._best(self._first_starts(episodes[lost.cpu().numpy()]), Y[lost], W[lost],
                                               Ds[lost], self.first_outer_iterations, self.first_iterations)
                better = cost_again < cost[lost]
                c_hat[lost[better]] = again[better]
                self.restarts += int(better.sum())
        self.c_hat = c_hat
        self.estimates.append(self.c_hat)
        del self.estimates[:-max(self.prediction_frames, 1)]
        target = self.c_hat[:, :m.n_commanded]
        slope = self._slope()
        if slope is not None:
            # The estimate is of the NCPA about `age` frames ago (the window's weighted mean age);
            # the command acts one frame from now.
            lead = 1.0 + float((age * decay).sum() / decay.sum())
            target = target + lead * slope[:, :m.n_commanded]
        command = (target / m.phase_per_m).cpu().numpy() / self.dm_gains
        if self.gain != 1.0:
            command = self.gain * command + (1 - self.gain) * np.asarray(info["dm_coeffs"], dtype=float)
        return np.clip(command, -self.spec.max_command_m, self.spec.max_command_m)

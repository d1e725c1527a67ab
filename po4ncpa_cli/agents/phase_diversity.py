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
shapes break the symmetry, so ``window >= 2`` recovers it and ``window = 1`` cannot (unless
``history`` keeps the earlier frames' information, below).

Solver (:meth:`PhaseDiversity._fit`), batched over episodes and starts: ``outer_iterations``
Gauss-Newton linearisations (the model's fields, the frozen-response Jacobian
:meth:`~po4ncpa_cli.optics.model.OpticalModel.jacobian_frozen` and the Gauss-Newton matrix), each
followed by ``iterations`` Levenberg steps in prior-whitened coordinates on the local model. At
an episode's first frame ``first_starts`` starts (zero and draws of the even part from the
prior); later the previous estimate and, with ``flip_restart``, the same with its even part
flipped; the start of lowest cost wins. A fit whose reduced chi-square exceeds ``restart_chi2``
gets the first frame's starts again. With ``history``, the frames that left the window stay as
their linearised information (a Gaussian prior) instead of the NCPA's own statistics. Command:
the estimate of the commanded modes (divided by the model's DM gain); plus ``probe_nm`` of a
known alternating probe on the even modes, if set.

With ``estimator`` (a file of :mod:`po4ncpa_cli.estimation.learned`: a CNN trained in simulation
on the optical model), every frame's fit also starts from the network's estimate of the frame's
NCPA and from its twin (the estimated residual's even modes flipped: the network gives them up to
their common sign), and so does a lost fit's restart (``estimator_use: start``); with
``estimator_use: alone`` the nearer of the two (the model's images of the last two frames) is the
estimate, with no fit; with ``lead`` that estimate wherever the network's residual exceeds
``lead_rad`` radians RMS (beyond the fit's basin, which the closed loop then enters), the fit elsewhere.

Dynamic NCPA, ``prediction: motion`` (the default; :func:`~po4ncpa_cli.ncpa.statistics.estimate_motion`):
frozen flow moves the screen by a known shift per frame, so its modal coefficients follow linear
maps, fitted on the model system's own sequences: ``phi_{t+1} ~ F phi_t`` (error covariance
``Q``) and ``phi_{t-j} ~ B_j phi_t``. Frame ``s`` of the window is fitted as ``B_{t-s} phi_t`` (the
unknown is the newest frame's NCPA), ``history`` (``auto``: on) moves the old frames' prior by
``F`` and ``Q`` (a Kalman filter), the next fit starts from ``F phi_t`` and the command is
``F phi_t``: the next frame's NCPA, predicted. ``prediction: linear`` instead adds the
least-squares slope of the last ``prediction_frames`` estimates times the lead (one frame plus
the window's mean age), with ``history`` an AR(1) per mode.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from ..config.compose import leaf_paths
from ..config.sections import section
from ..errors import ConfigError
from ..metrics import mode_classes
from .base import Agent, AgentSpec
from .settings import PhaseDiversitySettings


#: The sections of the system a controller's model may change (``agent.model_system``).
MODEL_SECTIONS = ("telescope", "coronagraph", "dm", "camera", "ncpa")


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
        for path in leaf_paths(OmegaConf.to_container(extra)):
            if OmegaConf.select(cfg, path, default="__absent__") == "__absent__":
                raise ConfigError(f"agent.model_system.{path} is not a key of the system (check its spelling)")
        cfg = OmegaConf.merge(cfg, extra)
    return cfg


class PhaseDiversity(Agent):
    """Sequential phase-diversity controller; see the module docstring. ``cfg``: ``conf/agent/phase_diversity.yaml``,
    read once into :attr:`settings` (:class:`~.settings.PhaseDiversitySettings`)."""

    name = "phase_diversity"

    def __init__(self, spec: AgentSpec, cfg, device=None, seed: int = 0):
        super().__init__(spec, cfg)
        from ..ncpa.screens import STREAM_PRIOR
        from ..ncpa.statistics import estimate_mode_std
        from ..optics.model import OpticalModel
        from ..optics.system import OpticalSystem

        if spec.system is None:
            raise ConfigError("agent=phase_diversity needs the system's config (AgentSpec.system)")
        self.settings = st = PhaseDiversitySettings.from_config(cfg, "agent")
        self.window = st.window
        self.outer_iterations, self.iterations = st.outer_iterations, st.iterations
        self.first_outer_iterations, self.first_iterations = st.first_outer_iterations, st.first_iterations
        self.first_starts = st.first_starts
        self.flip_restart = st.flip_restart
        self.gain = st.gain
        model_cfg = model_system_config(spec.system, st.model_system)
        optics = OpticalSystem.from_config(model_cfg)
        if optics.n_modes != spec.n_modes or optics.image_shape != tuple(spec.image_shape):
            raise ConfigError(f"agent.model_system: the model has {optics.n_modes} modes and images "
                              f"{optics.image_shape}; the system {spec.n_modes} and {tuple(spec.image_shape)}")
        self.model = OpticalModel(optics, n_extra=st.extra_modes, field=st.field_model,
                                  device="cpu" if device is None else device)
        m = self.model
        ncpa = section(model_cfg, "ncpa")
        # auto: the motion model for dynamic NCPA (it needs a window), else the linear extrapolation
        auto = ("motion" if self.window >= 1 else "linear") if ncpa.mode == "dynamic" else "none"
        self.prediction = auto if st.prediction == "auto" else st.prediction
        self.prediction_frames = st.prediction_frames
        #: ``prediction: motion``: the NCPA's motion model (forward ``(n, n)``, backward ``(window, n, n)``).
        self.forward = self.backward = None
        if self.prediction == "motion":
            self._build_motion(optics, ncpa, seed)
        self.frame_decay = st.frame_decay
        self.restart_chi2 = st.restart_chi2
        camera = optics.camera
        self.background = float(camera.background_photons)
        self.offset = 0.0 if bool(camera.subtract_background) else self.background
        self.peak = m.peak_photons
        std = estimate_mode_std(optics, ncpa, st.prior_screens, int(seed), modes=m.modes, stream=STREAM_PRIOR)
        #: Prior RMS per modelled mode ``(n_total,)`` radians.
        self.prior_std = torch.as_tensor(std * m.phase_per_m * st.prior_scale, dtype=torch.float64,
                                         device=m.device).clamp(min=1e-12)
        #: ``history``: frames that left the window are kept as linearised information (else forgotten).
        self.history = self.prediction == "motion" if st.history == "auto" else bool(st.history)
        self.change_var = self.rho = None
        if self.history and ncpa.mode == "dynamic" and self.forward is None:  # else the motion model moves it
            change = estimate_mode_std(optics, ncpa, st.prior_screens, int(seed), modes=m.modes,
                                       stream=STREAM_PRIOR, one_frame_change=True)
            delta2 = torch.as_tensor((change * m.phase_per_m) ** 2 * st.process_noise_scale,
                                     dtype=torch.float64, device=m.device)
            self.change_var = delta2.clamp(min=1e-12)
            self.rho = (1 - delta2 / (2 * self.prior_std ** 2)).clamp(0.0, 1.0)
        even = mode_classes(m.noll_indices) == "even"
        self.even = torch.as_tensor(even, device=m.device)
        #: A known probe ``(n_modes,)`` metres on the commanded even modes (random signs, RMS
        #: ``probe_nm`` over them), added with alternating sign: diversity when the DM barely moves.
        self.probe = None
        if st.probe_nm > 0:
            even_cmd = even[:m.n_commanded]
            signs = np.random.default_rng(np.random.SeedSequence([int(seed), STREAM_PRIOR, 2])).choice([-1.0, 1.0],
                                                                                                          m.n_commanded)
            self.probe = np.where(even_cmd, signs, 0.0) * st.probe_nm * 1e-9 / np.sqrt(even_cmd.sum())
        self.dm_gains = np.asarray(optics.dm_gains, dtype=float)
        self.learned = self._load_estimator(st)
        self.estimator_use, self.lead_rad = st.estimator_use, st.lead_rad
        self.seed = int(seed)
        #: Lost estimates replaced by a restart (since the controller was built).
        self.restarts = 0
        #: ``guard_frames``: frames brighter than the episode's first (flat DM) in a row that end a fit.
        self.guard_frames = st.guard_frames
        #: Fits ended by the guard, the DM sent flat (since the controller was built).
        self.guards = 0
        self.begin_episode(None, None)

    def _load_estimator(self, st: PhaseDiversitySettings):
        """The learned estimator (:mod:`po4ncpa_cli.estimation.learned`) of ``agent.estimator``,
        checked against the model, or None."""
        if st.estimator is None:
            if st.estimator_use == "alone":
                raise ConfigError("agent.estimator_use=alone needs agent.estimator=<an estimator file>")
            return None
        from ..estimation.learned import LearnedEstimator

        learned = LearnedEstimator.load(st.estimator, device=self.model.device)
        learned.check_model(self.model)
        return learned

    def _build_motion(self, optics, ncpa, seed: int) -> None:
        """The NCPA's motion as modal linear maps fitted on the model system's own frozen-flow
        sequences (:func:`~po4ncpa_cli.ncpa.statistics.estimate_motion`, a stream of their own)."""
        from ..ncpa.screens import STREAM_MOTION
        from ..ncpa.statistics import estimate_motion

        if ncpa.mode != "dynamic":
            raise ConfigError("agent.prediction=motion needs dynamic NCPA (ncpa=dynamic); static NCPA does not move")
        if self.window < 1:
            raise ConfigError(f"agent.prediction=motion needs agent.window >= 1 (got {self.window}): the motion "
                              "model maps each frame of the window to the newest")
        st = self.settings
        if st.motion_frames <= self.window:  # (motion_sequences >= 1: the range table checks it)
            raise ConfigError(f"agent.motion_sequences={st.motion_sequences}, agent.motion_frames={st.motion_frames} "
                              f"are not allowed: at least 1 sequence of more than agent.window={self.window} frames")
        m = self.model
        # The maps act on radians: the same linear maps (the coefficients' units cancel).
        forward, backward, process = estimate_motion(optics, ncpa, m.modes, int(seed), STREAM_MOTION,
                                                     st.motion_sequences, st.motion_frames, self.window - 1)
        self.forward = torch.as_tensor(forward, dtype=torch.float64, device=m.device)
        #: Covariance ``(n, n)`` radians^2 of the motion model's one-frame error (``history``'s process noise).
        self.process = torch.as_tensor(process * m.phase_per_m ** 2 * st.process_noise_scale,
                                       dtype=torch.float64, device=m.device)
        #: Oldest first, as the window's frames: ``phi_s = backward_[k] phi_t`` for frame ``k`` of ``K``.
        self.backward = torch.as_tensor(backward[::-1].copy(), dtype=torch.float64, device=m.device)

    # ---- episode state -----------------------------------------------------------------------
    def begin_episode(self, obs, info):
        self.frames: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []  # (y, w, D) per frame
        self.estimates: list[torch.Tensor] = []
        self.c_hat: Optional[torch.Tensor] = None
        #: Frames seen in this episode.
        self.frame = 0
        #: Prior (mean ``(B, n)``, precision ``(B, n, n)``) of the frames before the window.
        self.old: Optional[tuple[torch.Tensor, torch.Tensor]] = None
        #: The guard's reference: each episode's first frame's flux ``(B,)`` (raw contrast, DM flat),
        #: and how many frames in a row were brighter than it ``(B,)``.
        self.open_flux: Optional[torch.Tensor] = None
        self.brighter: Optional[torch.Tensor] = None
        if getattr(self, "learned", None) is not None:
            self.learned.reset()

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
    def _fit(self, c, y, w, D, mu, Lam, outer: int, inner: int):
        """Gauss-Newton from starts ``c`` ``(M, n)`` float64 radians for frames ``y``, weights ``w``
        ``(M, K, n_det)`` and DM shapes ``D`` ``(M, K, n)``, with the Gaussian prior of mean ``mu``
        ``(M, n)`` and precision ``Lam`` ``(M, n, n)``: ``(estimate, cost, H_0, g_0)``, the last two
        the Gauss-Newton matrix and the data gradient of the window's oldest frame at the estimate
        (what :meth:`_fold` keeps of it once it leaves the window). With the motion model ``c`` is
        the newest frame's NCPA (frame ``k``'s is ``Bk[k] c``) and ``H_0``, ``g_0`` are with respect
        to it; otherwise the one NCPA of all the window's frames.

        ``outer`` times: the model's fields at the current estimate (the expensive part, ``K``
        propagations per start), the frozen-response Jacobian and the Gauss-Newton matrix there;
        then ``inner`` Levenberg steps on the local model, whose fields are those plus the field
        response times the change (exact to first order in the change, and cheap)."""
        M, K, P = y.shape
        n = c.shape[1]
        m = self.model
        # prediction: motion: frame k's NCPA is Bk[k] c (c: the newest frame's); else all are c.
        Bk = None if self.backward is None else self.backward[-K:]                    # (K, n, n)

        def per_frame(x):
            """``(M, K, n)``: each frame's NCPA (or change of it) for ``x`` ``(M, n)`` of the newest frame's."""
            return x[:, None, :].expand(M, K, n) if Bk is None else torch.einsum("kij,mj->mki", Bk, x)

        wf = w.reshape(M * K, 1, P)
        s = self.prior_std
        cost = H_frames = g_frames = None
        lam = torch.full((M,), 1e-3, dtype=torch.float64, device=c.device)  # carried across outer iterations
        for _ in range(outer):
            c0 = c
            f0 = m.fields((per_frame(c0) - D).reshape(M * K, n))                        # (M K, n_c, P)
            J = m.jacobian_frozen(f0)                                                    # (M K, n, P)
            if Bk is not None:  # d image_k / d c = Bk[k]^T d image_k / d phi_k
                J = torch.einsum("kji,mkjp->mkip", Bk.to(J.dtype), J.reshape(M, K, n, P)).reshape(M * K, n, P)
            H_frames = torch.bmm(J * wf, J.transpose(1, 2)).reshape(M, K, n, n)
            H = H_frames.sum(1).double() + Lam
            # Levenberg damping in prior-whitened coordinates x = c / sigma: H_x = S H S, and
            # (H_x + lam I)^-1 from one eigendecomposition per outer iteration.
            evals, V = torch.linalg.eigh(H * s[:, None] * s[None, :])

            def local(c):
                """Cost ``(M,)``, gradient ``(M, n)`` and per-frame data gradients ``(M, K, n)`` of the
                local model at ``c``."""
                delta = per_frame(c - c0).reshape(M * K, n).to(m.dtype)                 # (M K, n)
                f = f0 + torch.einsum("bk,kcp->bcp", delta, m.G)
                res = y - m.images(None, fields=f).reshape(M, K, P)
                wr = (w * res).reshape(M * K, 1, P)
                # d cost / dc = -2 J^T W res, with J^T v = 2 mean_l Re(G_l conj(f_l) v): no Jacobian needed
                jt = torch.einsum("kcp,bcp->bk", m.G, f.conj() * wr).real * (2.0 / f.shape[1])
                gk = -2 * jt.reshape(M, K, n).double()
                if Bk is not None:
                    gk = torch.einsum("kji,mkj->mki", Bk, gk)
                dev = (c - mu)[..., None]
                prior = torch.bmm(Lam, dev)[..., 0]
                cost = (w * res * res).sum(dim=(1, 2)).double() + (dev[..., 0] * prior).sum(dim=1)
                return cost, gk.sum(1) + 2 * prior, gk

            cost, g, g_frames = local(c)
            for _ in range(inner):
                gx = torch.einsum("mnk,mn->mk", V, g * s) / (2 * (evals + lam[:, None]))
                new = c - s * torch.einsum("mnk,mk->mn", V, gx)
                cost_new, g_new, gk_new = local(new)
                ok = cost_new < cost
                c = torch.where(ok[:, None], new, c)
                cost = torch.where(ok, cost_new, cost)
                g = torch.where(ok[:, None], g_new, g)
                g_frames = torch.where(ok[:, None, None], gk_new, g_frames)
                lam = torch.where(ok, lam / 3, lam * 4).clamp(1e-6, 1e6)
        return c, cost, H_frames[:, 0].double(), g_frames[:, 0]

    def _best(self, starts: list, Y, W, Ds, mu, Lam, outer: int, inner: int):
        """The fit from each start (a list of ``(b, n)``) on frames ``Y``, ``W``, ``Ds`` ``(b, K, ...)``
        with the prior ``mu``, ``Lam``: per episode, what :meth:`_fit` returns for the start that ends lowest."""
        S, b = len(starts), len(starts[0])
        rep = lambda x: x.repeat((S,) + (1,) * (x.ndim - 1))  # noqa: E731
        out = self._fit(torch.cat(starts), rep(Y), rep(W), rep(Ds), rep(mu), rep(Lam), outer, inner)
        best = out[1].reshape(S, b).argmin(0)
        pick = torch.arange(b, device=best.device)
        return tuple(x.reshape((S, b) + x.shape[1:])[best, pick] for x in out)

    # ---- what the frames that left the window leave behind (agent.history) --------------------
    def _stationary(self, b: int):
        """The NCPA's own prior for ``b`` episodes: mean 0, precision ``diag(1 / sigma^2)``."""
        n = self.model.n_total
        return (torch.zeros((b, n), dtype=torch.float64, device=self.model.device),
                torch.diag(1.0 / self.prior_std ** 2).expand(b, n, n).clone())

    def _fold(self, c, H0, g0) -> None:
        """Add the linearised information of the frame leaving the window (``H0``, ``g0`` at the
        estimate ``c``, ``(B, n, n)``, ``(B, n)``) to the prior of the frames before the window."""
        mu, Lam = self.old
        new = Lam + H0
        rhs = torch.bmm(Lam, mu[..., None])[..., 0] + torch.bmm(H0, c[..., None])[..., 0] - g0 / 2
        self.old = (torch.linalg.solve(new, rhs[..., None])[..., 0], new)

    def _propagate(self) -> None:
        """One frame of the NCPA's motion on the prior of the frames before the window: with the
        motion model ``phi' = F phi + w``, ``cov w = Q`` (a Kalman filter's prediction step); else an
        AR(1) per mode, ``phi' = rho phi + w``, ``rho = 1 - delta^2 / (2 sigma^2)``, ``var w = delta^2``
        (``delta``: the RMS one-frame change); none for static NCPA."""
        if self.forward is not None:  # the motion model: phi' = F phi + w, cov w = Q
            mu, Lam = self.old
            F = self.forward
            cov = F @ torch.linalg.inv(Lam) @ F.T + self.process
            self.old = (mu @ F.T, torch.linalg.inv(cov))
            return
        if self.change_var is None:
            return
        mu, Lam = self.old
        rho = self.rho
        cov = torch.linalg.inv(Lam) * rho[None, :, None] * rho[None, None, :] + torch.diag(self.change_var)
        self.old = (mu * rho, torch.linalg.inv(cov))

    def _slope(self) -> Optional[torch.Tensor]:
        """Least-squares slope ``(B, n)`` radians per frame of the last ``prediction_frames`` estimates."""
        if self.prediction != "linear" or len(self.estimates) < 2:
            return None
        e = torch.stack(self.estimates[-self.prediction_frames:])                 # (m, B, n)
        t = torch.arange(len(e), dtype=torch.float64, device=e.device)
        t = t - t.mean()
        return torch.einsum("m,mbn->bn", t, e - e.mean(0)) / (t * t).sum()

    def _guard(self, y: torch.Tensor, c_hat: torch.Tensor) -> None:
        """The guard (``guard_frames`` > 0): an episode whose frames ``y`` ``(B, n_det)`` have been
        brighter (total raw contrast: a coronagraph's leak grows with the residual) than its first
        frame, taken with the DM flat, for ``guard_frames`` frames in a row has a lost fit that its
        restarts did not mend. Its estimate ``c_hat`` ``(B, n)`` becomes zero (the DM goes flat: open
        loop), the frames of its window and its history are forgotten, and the fits start again
        from the next frame (the lost-fit restart then runs from the first frame's starts)."""
        if not self.guard_frames:
            return
        flux = y.double().sum(1)
        if self.open_flux is None:
            self.open_flux, self.brighter = flux, torch.zeros(len(y), dtype=torch.long, device=y.device)
            return
        self.brighter = torch.where(flux > self.open_flux, self.brighter + 1, torch.zeros_like(self.brighter))
        lost = self.brighter >= self.guard_frames
        if not lost.any():
            return
        c_hat[lost] = 0.0
        for _, w, _ in self.frames:
            w[lost] = 0.0
        for e in self.estimates:
            e[lost] = 0.0
        if self.history and self.old is not None:
            mu0, Lam0 = self._stationary(int(lost.sum()))
            self.old[0][lost], self.old[1][lost] = mu0, Lam0
        self.brighter[lost] = 0
        self.guards += int(lost.sum())

    def _nearer(self, candidates: list, Y, W, Ds) -> torch.Tensor:
        """Per episode, the candidate NCPA ``(B, n)`` (of a list) whose model images of the frames
        ``Y`` ``(B, K, n_det)`` (weights ``W``, DM shapes ``Ds`` ``(B, K, n)``) fit them best: ``K``
        propagations a candidate, no fit (``estimator_use: alone``)."""
        m = self.model
        B, K, P = Y.shape
        costs = []
        for c in candidates:
            images = m.images((c[:, None, :] - Ds).reshape(B * K, -1)).reshape(B, K, P)
            costs.append((W * (Y - images) ** 2).sum(dim=(1, 2)))
        best = torch.stack(costs).argmin(0)
        return torch.stack(candidates)[best, torch.arange(B, device=best.device)]

    def _estimate(self, Y, W, Ds, episodes: np.ndarray, extra: list):
        """The fit of this frame's window (``Y``, ``W``, ``Ds`` ``(B, K, ...)``) of episodes
        ``episodes``: ``(estimate (B, n), H_0, g_0)`` (:meth:`_fit`). Starts: at an episode's first
        frame the first frame's (:meth:`_first_starts`), later the previous estimate (moved by the
        motion model) and, with ``flip_restart``, its even part flipped; ``extra`` (a list of ``(B,
        n)``: the learned estimate and its twin) beside them, and beside a lost fit's restart."""
        mu, Lam = self.old
        if self.c_hat is None:
            c_hat, _, H0, g0 = self._best(self._first_starts(episodes) + extra, Y, W, Ds, mu, Lam,
                                          self.first_outer_iterations, self.first_iterations)
            return c_hat, H0, g0
        # the previous estimate, moved one frame by the motion model if there is one
        start = self.c_hat if self.forward is None else self.c_hat @ self.forward.T
        starts = [start]
        if self.flip_restart:
            starts.append(torch.where(self.even[None], -start, start))
        c_hat, cost, H0, g0 = self._best(starts + extra, Y, W, Ds, mu, Lam, self.outer_iterations, self.iterations)
        # A lost estimate (reduced chi-square of the fit above restart_chi2): the first frame's
        # starts again, on the same frames and the NCPA's own prior, for those episodes.
        dev = (c_hat - mu)[..., None]
        chi2 = (cost - (dev * torch.bmm(Lam, dev)).sum(dim=(1, 2))) / float(Y.shape[1] * Y.shape[2])
        lost = torch.nonzero(chi2 > self.restart_chi2)[:, 0] if self.restart_chi2 > 0 else []
        if len(lost):
            mu0, Lam0 = self._stationary(len(lost))
            starts = self._first_starts(episodes[lost.cpu().numpy()]) + [x[lost] for x in extra]
            again = self._best(starts, Y[lost], W[lost], Ds[lost], mu0, Lam0, self.first_outer_iterations,
                               self.first_iterations)
            keep = again[1] < cost[lost]
            better = lost[keep]
            for x, y_ in zip((c_hat, cost, H0, g0), again):
                x[better] = y_[keep]
            if self.history:  # the old frames' information went with the lost estimate
                self.old[0][better], self.old[1][better] = mu0[keep], Lam0[keep]
            self.restarts += int(keep.sum())
        return c_hat, H0, g0

    def act(self, obs, info):
        m = self.model
        B = len(obs)
        obs_t = torch.as_tensor(np.asarray(obs, dtype=np.float64).reshape(B, -1), device=m.device)
        y = ((obs_t - self.offset) / self.peak).float()
        # photons of variance per pixel, at least one (a background of zero: no infinite weight)
        w = (self.peak ** 2 / (self.background + self.peak * y.clamp(min=0).double()).clamp(min=1.0)).float()
        shape = np.asarray(info["dm_coeffs"], dtype=float) * self.dm_gains                 # the DM's shape, metres
        D = torch.zeros((B, m.n_total), dtype=torch.float64, device=m.device)
        D[:, :m.n_commanded] = m.radians(shape)
        self.frame += 1
        self.frames.append((y, w, D))
        if self.window:
            del self.frames[:-self.window]
        K = len(self.frames)
        Y = torch.stack([f[0] for f in self.frames], 1)
        W = torch.stack([f[1] for f in self.frames], 1)
        Ds = torch.stack([f[2] for f in self.frames], 1)                             # (B, K, n)
        age = torch.arange(K - 1, -1, -1, dtype=torch.float64, device=m.device)      # t - s of each frame
        decay = self.frame_decay ** age                                              # (K,)
        if self.frame_decay != 1.0:  # older frames count less (the NCPA has moved since)
            W = W * decay.to(W.dtype)[None, :, None]
        episodes = np.asarray(info.get("episode_index", np.zeros(B)), dtype=np.int64).reshape(-1)
        if self.old is None:
            self.old = self._stationary(B)
        # The learned estimates of this frame's NCPA (from it, the frame before and the DM's change):
        # the network's and its twin (the even modes' common sign flipped in its residual)
        learned = [] if self.learned is None else [self.learned.update(y, D), self.learned.twin]
        if learned and self.estimator_use == "alone":
            c_hat, H0, g0 = self._nearer(learned, Y[:, -2:], W[:, -2:], Ds[:, -2:]), None, None
        else:
            c_hat, H0, g0 = self._estimate(Y, W, Ds, episodes, learned)
            if learned and self.estimator_use == "lead":
                # far from the basin (the network's residual above lead_rad RMS): the network's estimate
                lead = torch.linalg.vector_norm(learned[0] - D, dim=1) > self.lead_rad
                if lead.any():
                    c_hat = c_hat.clone()
                    c_hat[lead] = self._nearer([x[lead] for x in learned], Y[lead, -2:], W[lead, -2:], Ds[lead, -2:])
        self._guard(y, c_hat)
        self.c_hat = c_hat
        if self.history and H0 is not None:
            if self.window and len(self.frames) == self.window:  # the oldest frame leaves the window next frame
                self._fold(c_hat, H0, g0)
            self._propagate()
        self.estimates.append(self.c_hat)
        del self.estimates[:-max(self.prediction_frames, 1)]
        target = self.c_hat[:, :m.n_commanded]
        if self.forward is not None:  # the estimate is of this frame's NCPA; the command meets the next
            target = (self.c_hat @ self.forward.T)[:, :m.n_commanded]
        slope = self._slope()
        if slope is not None:
            # The estimate is of the NCPA about `age` frames ago (the window's weighted mean age);
            # the command acts one frame from now.
            lead = 1.0 + float((age * decay).sum() / decay.sum())
            target = target + lead * slope[:, :m.n_commanded]
        command = (target / m.phase_per_m).cpu().numpy() / self.dm_gains
        if self.probe is not None:  # the known probe on the even modes, its sign alternating every frame
            command = command + (1.0 if self.frame % 2 else -1.0) * self.probe[None]
        if self.gain != 1.0:
            command = self.gain * command + (1 - self.gain) * np.asarray(info["dm_coeffs"], dtype=float)
        return np.clip(command, -self.spec.max_command_m, self.spec.max_command_m)

"""The maximum a-posteriori phase-diversity fit: an NCPA estimator on an optical model, with no training.

At frame ``t`` of an episode the NCPA's modal coefficients ``phi`` (radians, the DM's modes and
``extra_modes`` nuisance modes after them) are the maximum a-posteriori fit of the last ``K =
window`` frames ``s``:

    phi_t = argmin_phi  sum_s sum_p w_sp (y_sp - I_p(phi - D_s))^2  +  sum_k (phi_k / sigma_k)^2

with ``y_s`` the observed frame in raw contrast and ``w_sp`` its photon + background weights
(:class:`~.likelihood.FrameLikelihood`), ``I`` the images of
:class:`po4ncpa_cli.optics.model.OpticalModel` (the controller's model system), ``D_s`` the DM's
shape during frame ``s`` (the known command times the model's DM gains: the diversity) and
``sigma_k`` the RMS of mode ``k`` over NCPA screens of the model system drawn from a stream of
their own (never a training or evaluation screen).

One image behind a vortex barely tells the sign of an even radial-order mode (defocus,
astigmatism, ...): ``I(phi) ~ I(-phi)`` for the even part. Two frames with different, known DM
shapes break the symmetry, so ``window >= 2`` recovers it and ``window = 1`` cannot (unless
``history`` keeps the earlier frames' information, below).

Solver (:meth:`MapEstimator._fit`), batched over episodes and starts: ``outer_iterations``
Gauss-Newton linearisations (the model's fields, the frozen-response Jacobian
:meth:`~po4ncpa_cli.optics.model.OpticalModel.jacobian_frozen` and the Gauss-Newton matrix), each
followed by ``iterations`` Levenberg steps in prior-whitened coordinates on the local model. At
an episode's first frame ``first_starts`` starts (zero and draws of the even part from the
prior); later the previous estimate and, with ``flip_restart``, the same with its even part
flipped; the start of lowest cost wins. A fit whose reduced chi-square exceeds ``restart_chi2``
gets the first frame's starts again. With ``history``, the frames that left the window stay as
their linearised information (a Gaussian prior) instead of the NCPA's own statistics.

With a learned estimator (:class:`~.learned.LearnedEstimator`, a CNN trained in simulation on the
optical model), every frame's fit also starts from the network's estimate of the frame's NCPA and
from its twin (the estimated residual's even modes flipped: the network gives them up to their
common sign), and so does a lost fit's restart (``estimator_use: start``); with ``estimator_use:
alone`` the nearer of the two (the model's images of the last two frames) is the estimate, with no
fit; with ``lead`` that estimate wherever the network's residual exceeds ``lead_rad`` radians RMS
(beyond the fit's basin, which the closed loop then enters), the fit elsewhere.

The guard (``guard_frames`` > 0) forgets a fit lost for good: after that many frames in a row
brighter than the episode's first (DM flat), the estimate is zero and the fits start again.

Dynamic NCPA, ``prediction: motion`` (:func:`~po4ncpa_cli.ncpa.statistics.estimate_motion`):
frozen flow moves the screen by a known shift per frame, so its modal coefficients follow linear
maps, fitted on the model system's own sequences: ``phi_{t+1} ~ F phi_t`` (error covariance
``Q``, :attr:`MapEstimator.forward`) and ``phi_{t-j} ~ B_j phi_t``. Frame ``s`` of the window is
fitted as ``B_{t-s} phi_t`` (the unknown is the newest frame's NCPA), ``history`` moves the old
frames' prior by ``F`` and ``Q`` (a Kalman filter) and the next fit starts from ``F phi_t``.
``prediction: linear`` keeps the last ``prediction_frames`` estimates for their least-squares
slope (:meth:`MapEstimator.rate`), with ``history`` an AR(1) per mode.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch

from ..errors import ConfigError
from ..metrics import mode_classes
from .likelihood import FrameLikelihood


class MapEstimator:
    """The phase-diversity fit of the module docstring, batch first over ``B`` episodes.

    ``model``: the :class:`~po4ncpa_cli.optics.model.OpticalModel` it fits with (its ``optics``
    the model system); ``ncpa``: the model system's NCPA section (its statistics make the prior
    and the motion model); ``settings``: the record of ``agent=phase_diversity``'s keys
    (:class:`~po4ncpa_cli.agents.settings.PhaseDiversitySettings`; the fit's keys are read, the
    command's are the controller's); ``seed`` fixes the starts and the prior's and the motion
    model's screens; ``learned``: a :class:`~.learned.LearnedEstimator` checked against ``model``,
    or None.

    The interface of an estimator (:mod:`po4ncpa_cli.estimation`): :meth:`reset`, :meth:`update`,
    :meth:`set_calibration`."""

    def __init__(self, model, ncpa, settings, seed: int = 0, learned=None):
        from ..ncpa.screens import STREAM_PRIOR
        from ..ncpa.statistics import estimate_mode_std

        st = settings
        self.model = m = model
        optics = model.optics
        self.window = st.window
        self.outer_iterations, self.iterations = st.outer_iterations, st.iterations
        self.first_outer_iterations, self.first_iterations = st.first_outer_iterations, st.first_iterations
        self.first_starts = st.first_starts
        self.flip_restart = st.flip_restart
        # auto: the motion model for dynamic NCPA (it needs a window), else the linear extrapolation
        auto = ("motion" if self.window >= 1 else "linear") if ncpa.mode == "dynamic" else "none"
        #: ``none``, ``linear`` or ``motion`` (``auto`` resolved).
        self.prediction = auto if st.prediction == "auto" else st.prediction
        self.prediction_frames = st.prediction_frames
        #: ``prediction: motion``: the NCPA's motion model (forward ``(n, n)``, backward ``(window, n, n)``).
        self.forward = self.backward = None
        if self.prediction == "motion":
            self._build_motion(optics, ncpa, st, seed)
        self.frame_decay = st.frame_decay
        self.restart_chi2 = st.restart_chi2
        #: The frames' likelihood; :meth:`set_calibration` scales its peak.
        self.likelihood = FrameLikelihood.of_model(m)
        #: The DM's gain per commanded mode ``(n_modes,)``: the shape is the command times it.
        self.dm_gains = np.asarray(optics.dm_gains, dtype=float)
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
        self.even = torch.as_tensor(mode_classes(m.noll_indices) == "even", device=m.device)
        if learned is None and st.estimator_use == "alone":
            raise ConfigError("agent.estimator_use=alone needs agent.estimator=<an estimator file>")
        #: The learned estimator (:class:`~.learned.LearnedEstimator`) or None.
        self.learned = learned
        self.estimator_use, self.lead_rad = st.estimator_use, st.lead_rad
        self.seed = int(seed)
        #: Lost estimates replaced by a restart (since the estimator was built).
        self.restarts = 0
        #: ``guard_frames``: frames brighter than the episode's first (flat DM) in a row that end a fit.
        self.guard_frames = st.guard_frames
        #: Fits ended by the guard, the estimate set to zero (since the estimator was built).
        self.guards = 0
        self.reset()

    def set_calibration(self, dm_gains: np.ndarray, flux_scale: float = 1.0) -> None:
        """Fit through a calibration: the DM's gain per commanded mode ``(n_modes,)`` and the
        star's flux times ``flux_scale`` (over the model's own)."""
        self.dm_gains = np.asarray(dm_gains, dtype=float)
        self.likelihood.peak = self.model.peak_photons * float(flux_scale)

    def _build_motion(self, optics, ncpa, st, seed: int) -> None:
        """The NCPA's motion as modal linear maps fitted on the model system's own frozen-flow
        sequences (:func:`~po4ncpa_cli.ncpa.statistics.estimate_motion`, a stream of their own)."""
        from ..ncpa.screens import STREAM_MOTION
        from ..ncpa.statistics import estimate_motion

        if ncpa.mode != "dynamic":
            raise ConfigError("agent.prediction=motion needs dynamic NCPA (ncpa=dynamic); static NCPA does not move")
        if self.window < 1:
            raise ConfigError(f"agent.prediction=motion needs agent.window >= 1 (got {self.window}): the motion "
                              "model maps each frame of the window to the newest")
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
    def reset(self, episodes: Optional[np.ndarray] = None) -> None:
        """New episodes start (DM flat, no frame seen): ``episodes`` ``(B,)`` their indices (the
        first frame's starts are drawn per episode), or None (all 0)."""
        self.episodes = None if episodes is None else np.asarray(episodes, dtype=np.int64).reshape(-1)
        self.frames: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []  # (y, w, D) per frame
        self.estimates: list[torch.Tensor] = []
        #: The last estimate ``(B, n_total)`` radians, or None before the first frame.
        self.c_hat: Optional[torch.Tensor] = None
        #: Prior (mean ``(B, n)``, precision ``(B, n, n)``) of the frames before the window.
        self.old: Optional[tuple[torch.Tensor, torch.Tensor]] = None
        #: The guard's reference: each episode's first frame's flux ``(B,)`` (raw contrast, DM flat),
        #: and how many frames in a row were brighter than it ``(B,)``.
        self.open_flux: Optional[torch.Tensor] = None
        self.brighter: Optional[torch.Tensor] = None
        #: Frame weights ``(K,)`` by age of the window's frames, newest last (:meth:`mean_age`).
        self.decay: Optional[torch.Tensor] = None
        if self.learned is not None:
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

    def rate(self) -> Optional[torch.Tensor]:
        """``prediction: linear``: the least-squares slope ``(B, n)`` radians per frame of the last
        ``prediction_frames`` estimates; else (or before two estimates) None."""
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


    def mean_age(self) -> float:
        """The window's weighted mean age (frames between the newest frame and the frames fitted)."""
        age = torch.arange(len(self.decay) - 1, -1, -1, dtype=torch.float64, device=self.decay.device)
        return float((age * self.decay).sum() / self.decay.sum())

    def update(self, frame_photons: np.ndarray, dm_command_m: np.ndarray) -> torch.Tensor:
        """The estimate ``(B, n_total)`` float64 radians of the NCPA during the frame
        ``frame_photons`` ``(B, ny, nx)`` or ``(B, n_det)`` (photons as observed) of each episode,
        the DM's command during it ``dm_command_m`` ``(B, n_modes)`` metres (its shape is the
        command times :attr:`dm_gains`). With the motion model the estimate is of this frame's
        NCPA; otherwise of the window's frames' one NCPA."""
        m = self.model
        B = len(frame_photons)
        obs_t = torch.as_tensor(np.asarray(frame_photons, dtype=np.float64).reshape(B, -1), device=m.device)
        y, w = self.likelihood.observe(obs_t)
        shape = np.asarray(dm_command_m, dtype=float) * self.dm_gains                 # the DM's shape, metres
        D = torch.zeros((B, m.n_total), dtype=torch.float64, device=m.device)
        D[:, :m.n_commanded] = m.radians(shape)
        self.frames.append((y, w, D))
        if self.window:
            del self.frames[:-self.window]
        K = len(self.frames)
        Y = torch.stack([f[0] for f in self.frames], 1)
        W = torch.stack([f[1] for f in self.frames], 1)
        Ds = torch.stack([f[2] for f in self.frames], 1)                             # (B, K, n)
        age = torch.arange(K - 1, -1, -1, dtype=torch.float64, device=m.device)      # t - s of each frame
        self.decay = decay = self.frame_decay ** age                                 # (K,)
        if self.frame_decay != 1.0:  # older frames count less (the NCPA has moved since)
            W = W * decay.to(W.dtype)[None, :, None]
        episodes = np.zeros(B, dtype=np.int64) if self.episodes is None else self.episodes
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
        return self.c_hat

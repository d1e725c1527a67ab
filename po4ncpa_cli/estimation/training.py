"""Training of the learned estimator (:mod:`.learned`) in simulation: :func:`train_estimator`, on
samples of the optical model itself (never a simulator's screens), from a seed stream of its own
(:data:`STREAM_ESTIMATOR`):

* ``r ~ N(0, diag((s sigma)^2))``, ``sigma`` the model system's per-mode NCPA RMS over
  ``prior_screens`` screens, ``s = (r0_model / r0)^(5/6)`` with ``r0`` log-uniform in
  ``r0_range_m`` (Kolmogorov: the phase variance scales as ``(D / r0)^(5/3)``), or for a share
  ``converged_share`` of samples ``s`` log-uniform in ``converged_scale`` (a converged loop's
  residual). A diagonal Gaussian: the modes' correlations are left out (the fit that refines the
  estimate holds the optics; the network only has to land in its basin).
* the frame before: ``r + d``, ``d`` on the commanded modes of scale ``s v sigma``, ``v`` log-uniform
  in ``change_scale`` (a converging loop's command changes), absent for a share ``no_previous_share``;
* photon + background noise, Gaussian of variance ``(P_s I + b) / P_s^2`` in raw contrast, the
  star ``P_s = P 10^(-0.4 m)`` with ``m`` uniform in ``magnitude_offset`` (drawn afresh each epoch);
* loss: the squared error of each mode in units of its own RMS in the sample,
  ``mean_k ((r_hat_k - r_k) / sigma_k)^2 / (s^2 + 0.05^2)``, the smaller of those to ``r`` and to its
  twin (the even modes' signs flipped together, :func:`~.learned.even_flip`): the network estimates the even
  modes up to their common sign, which the fit it starts tells (it starts from both). Every mode
  counts alike (a loss in radians is tip-tilt's alone). Adam with a cosine decay. Measured on the
  VVC: trained to the sign itself, the even modes' estimate stayed at zero (relative error 1.00)
  even with the frame before; up to the common sign it learns them (docs/estimator.md).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict
from typing import Any, Callable, Optional

import numpy as np
import torch

from ..metrics import mode_classes
from .learned import EstimatorNet, EstimatorSettings, LearnedEstimator, even_flip

#: The seed stream of the estimator's training samples and initialisation (never a screen's).
STREAM_ESTIMATOR = 104
#: The validation error is reported per bin of the sample's scale ``s`` (times the model's NCPA RMS).
SCALE_BINS = (0.0, 0.1, 0.5, 1.0, 2.0, 4.0, math.inf)
#: The loss's floor of the sample's scale (a converged residual below it is mostly photon noise).
SCALE_FLOOR = 0.05


def _draw(rng: np.random.Generator, st: EstimatorSettings, n: int, r0_model_m: float):
    """Sample laws of the module docstring: ``(scale (n,), whitened residual (n, n_total) before
    scaling: z, previous-frame flag (n,), change scale (n,))``."""
    lo, hi = np.log(st.r0_range_m[0]), np.log(st.r0_range_m[1])
    scale = (r0_model_m / np.exp(rng.uniform(lo, hi, n))) ** (5 / 6)
    converged = rng.random(n) < st.converged_share
    c_lo, c_hi = np.log(st.converged_scale[0]), np.log(st.converged_scale[1])
    scale = np.where(converged, np.exp(rng.uniform(c_lo, c_hi, n)), scale)
    present = (rng.random(n) >= st.no_previous_share).astype(float)
    v = np.exp(rng.uniform(np.log(st.change_scale[0]), np.log(st.change_scale[1]), n))
    return scale, present, v


def training_set(model, sigma: np.ndarray, st: EstimatorSettings, n: int, r0_model_m: float,
                 rng: np.random.Generator, batch: int = 256) -> dict[str, torch.Tensor]:
    """``n`` noise-free samples of the model ``model`` (:class:`~po4ncpa_cli.optics.model.OpticalModel`):
    ``residual`` ``(n, n_total)`` radians, ``change`` ``(n, n_commanded)`` radians, ``present``
    ``(n,)``, ``scale`` ``(n,)``, the images ``image`` and ``previous`` ``(n, n_det)`` raw contrast."""
    scale, present, v = _draw(rng, st, n, r0_model_m)
    r = rng.standard_normal((n, model.n_total)) * sigma * scale[:, None]
    d = rng.standard_normal((n, model.n_commanded)) * sigma[:model.n_commanded] * (scale * v * present)[:, None]
    prev = r.copy()
    prev[:, :model.n_commanded] += d
    images, previous = [], []
    with torch.no_grad():
        for k in range(0, n, batch):
            images.append(model.images(torch.as_tensor(r[k:k + batch])).float())
            previous.append(model.images(torch.as_tensor(prev[k:k + batch])).float())
    f32 = lambda x: torch.as_tensor(x, dtype=torch.float32)  # noqa: E731
    return {"residual": f32(r), "change": f32(d), "present": f32(present), "scale": f32(scale),
            "image": torch.cat(images).cpu(), "previous": torch.cat(previous).cpu()}


def _noisy(y: torch.Tensor, peak: float, background: float, offsets: torch.Tensor,
           gen: torch.Generator) -> torch.Tensor:
    """Frames ``y`` ``(B, n_det)`` raw contrast with photon + background noise of a star of
    ``peak * 10^(-0.4 offsets)`` photons (Gaussian approximation of Poisson counts)."""
    p = peak * 10.0 ** (-0.4 * offsets)[:, None]
    std = torch.sqrt((p * y).clamp(min=0) + background) / p
    return y + std * torch.randn(y.shape, generator=gen)


def validation_error(est: LearnedEstimator, data: dict[str, torch.Tensor], peak: float, background: float,
                     st: EstimatorSettings, gen: torch.Generator) -> dict[str, Any]:
    """Relative RMS error ``||r_hat - r|| / ||r||`` of the estimator on ``data`` (noisy frames), over
    all samples, per bin of :data:`SCALE_BINS` and for the samples with / without a frame before."""
    n = len(data["residual"])
    lo, hi = st.magnitude_offset
    offsets = lo + (hi - lo) * torch.rand(n, generator=gen)
    y = _noisy(data["image"], peak, background, offsets, gen)
    yp = _noisy(data["previous"], peak, background, offsets, gen)
    with torch.no_grad():
        chunks = [slice(k, k + 512) for k in range(0, n, 512)]
        pred = torch.cat([est.forward(y[c], yp[c], data["change"][c], data["present"][c]) for c in chunks])
    flip = even_flip(est.meta["noll_indices"])
    # up to the even modes' common sign (the loss's): the nearer of the truth and its twin
    twin = data["residual"] * flip
    nearer = ((pred - twin) ** 2).sum(1) < ((pred - data["residual"]) ** 2).sum(1)
    data = dict(data, residual=torch.where(nearer[:, None], twin, data["residual"]))
    err2 = ((pred - data["residual"]) ** 2).sum(1)
    ref2 = (data["residual"] ** 2).sum(1)

    def rel(mask) -> Optional[float]:
        return float(torch.sqrt(err2[mask].sum() / ref2[mask].sum())) if mask.any() else None

    s = data["scale"]
    bins = {f"{a:g}-{b:g}": rel((s >= a) & (s < b)) for a, b in zip(SCALE_BINS[:-1], SCALE_BINS[1:])}
    with_previous = data["present"] > 0
    classes = mode_classes(np.asarray(est.meta["noll_indices"]))
    by_class = {}
    for name in ("tip_tilt", "odd", "even"):
        k = torch.as_tensor(classes == name)
        if k.any() and with_previous.any():
            e, r = (pred - data["residual"])[with_previous][:, k], data["residual"][with_previous][:, k]
            by_class[name] = float(torch.sqrt((e ** 2).sum() / (r ** 2).sum()))
    return {"all": rel(torch.ones(n, dtype=torch.bool)), "with_previous": rel(with_previous),
            "first_frame": rel(data["present"] == 0), "by_scale": bins, "by_class_with_previous": by_class}


def loss_per_sample(error: torch.Tensor, scale: torch.Tensor, sigma: torch.Tensor, kind: str) -> torch.Tensor:
    """Per sample ``(B,)``: the loss of the error ``(B, n)`` in units of ``sigma``, for samples of
    scale ``scale`` ``(B,)``: ``whitened``, each mode in units of its own RMS in the sample; ``radians``,
    the relative squared error of the phase (tip-tilt's, mostly)."""
    if kind == "whitened":
        return (error ** 2).mean(1) / (scale ** 2 + SCALE_FLOOR ** 2)
    return (error ** 2 * sigma ** 2).sum(1) / ((scale ** 2 + SCALE_FLOOR ** 2) * (sigma ** 2).sum())


def train_estimator(model, sigma_rad: np.ndarray, r0_model_m: float, st: EstimatorSettings, seed: int,
                    system: Optional[dict] = None, log: Callable[[str], None] = print) -> LearnedEstimator:
    """Train an estimator on the optical model ``model`` (its ``n_extra`` nuisance modes those of
    ``st.extra_modes``) whose per-mode NCPA RMS is ``sigma_rad`` ``(n_total,)`` radians at
    ``r0_model_m``; ``seed`` the user's seed (the samples come from its stream
    :data:`STREAM_ESTIMATOR`); ``system`` the model system's config (recorded in the file).
    ``log`` gets one line per epoch."""
    t_start = time.perf_counter()
    ss = np.random.SeedSequence([int(seed), STREAM_ESTIMATOR])
    data_seed, val_seed, torch_seed = ss.spawn(3)
    gen = torch.Generator().manual_seed(int(torch_seed.generate_state(1)[0]))
    torch.manual_seed(int(torch_seed.generate_state(2)[1]))
    camera = model.optics.camera
    peak, background = float(model.peak_photons), float(camera.background_photons)
    meta = {"sigma": [float(v) for v in sigma_rad], "noise_floor": math.sqrt(max(background, 1.0)) / peak,
            "n_commanded": int(model.n_commanded), "n_total": int(model.n_total),
            "image_shape": [int(v) for v in model.image_shape], "n_charges": int(model.n_charges),
            "noll_indices": [int(v) for v in model.noll_indices], "r0_model_m": float(r0_model_m), "seed": int(seed),
            "settings": asdict(st), "system": system or {}}
    net = EstimatorNet(tuple(model.image_shape), model.n_commanded, model.n_total, st.channels, st.strides, st.hidden)
    est = LearnedEstimator(net, meta, device="cpu")
    est.net.train()
    t0 = time.perf_counter()
    data = training_set(model, sigma_rad, st, st.samples, r0_model_m, np.random.default_rng(data_seed))
    val = training_set(model, sigma_rad, st, st.validation_samples, r0_model_m, np.random.default_rng(val_seed))
    log(f"estimator: {st.samples} + {st.validation_samples} samples simulated in {time.perf_counter() - t0:.0f} s")
    opt = torch.optim.Adam(est.net.parameters(), lr=st.lr)
    steps = st.epochs * max(st.samples // st.minibatch, 1)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    lo, hi = st.magnitude_offset
    flip = even_flip(model.noll_indices)
    curves = []
    for epoch in range(st.epochs):
        est.net.train()
        order = torch.randperm(st.samples, generator=gen)
        total = 0.0
        batches = max(st.samples // st.minibatch, 1)
        for k in range(batches):
            idx = order[k * st.minibatch:(k + 1) * st.minibatch]
            offsets = lo + (hi - lo) * torch.rand(len(idx), generator=gen)
            y = _noisy(data["image"][idx], peak, background, offsets, gen)
            yp = _noisy(data["previous"][idx], peak, background, offsets, gen)
            r = data["residual"][idx]
            z = est.whitened(y, yp, data["change"][idx], data["present"][idx])
            target = r / est.sigma
            loss = torch.minimum(*(loss_per_sample(z - t, data["scale"][idx], est.sigma, st.loss)
                                   for t in (target, target * flip))).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach())
        est.net.eval()
        err = validation_error(est, val, peak, background, st, gen)
        curves.append({"epoch": epoch + 1, "train_loss": total / batches, "validation": err,
                       "wall_s": time.perf_counter() - t_start})
        classes = ", ".join(f"{k} {v:.3f}" for k, v in err["by_class_with_previous"].items())
        log(f"estimator: epoch {epoch + 1}/{st.epochs}, training loss {total / batches:.4f}, validation relative "
            f"error {err['all']:.3f} (with a frame before: {classes}), {time.perf_counter() - t_start:.0f} s")
    est.meta["curves"] = curves
    est.net.eval()
    return est

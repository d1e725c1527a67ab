"""The likelihood of one focal-plane frame given a model image: what the phase-diversity fit
(:mod:`.map_fit`) and the optical agent's calibration (:mod:`po4ncpa_cli.agents.calibration`)
both minimise.

A frame ``N`` (photons per pixel, ``n_det`` pixels, the camera's background ``b`` subtracted or
left in as the offset ``o``) of a star whose off-axis peak is ``P`` photons is, in raw contrast,
``y = (N - o) / P``; the model's image ``I`` is raw contrast too. Photon and background noise
give each pixel the variance ``b + P max(y, 0)`` photons^2 (the star's photons and the
background's; at least one photon, so a background of zero gives no infinite weight), hence the
weight ``w = P^2 / (b + P max(y, 0))`` in raw contrast and the negative log-likelihood, up to a
constant, ``sum_p w_p (y_p - I_p)^2``.
"""

from __future__ import annotations

import torch


class FrameLikelihood:
    """Photon + background weighted least squares of frames against model images (module docstring).

    ``peak_photons``: the star's off-axis peak ``P`` (a calibrated flux scale multiplies it);
    ``background_photons``: ``b`` per pixel per frame; ``offset_photons``: what the frames carry
    of it (0 when the camera subtracts it, else ``b``)."""

    def __init__(self, peak_photons: float, background_photons: float, offset_photons: float):
        self.peak = float(peak_photons)
        self.background = float(background_photons)
        self.offset = float(offset_photons)

    @classmethod
    def of_model(cls, model) -> "FrameLikelihood":
        """The likelihood of an :class:`~po4ncpa_cli.optics.model.OpticalModel`'s camera and star."""
        camera = model.optics.camera
        background = float(camera.background_photons)
        return cls(model.peak_photons, background, 0.0 if bool(camera.subtract_background) else background)

    def observe(self, frames_photons: torch.Tensor, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
        """``(y, w)``: frames ``(..., n_det)`` photons (float64) in raw contrast and their weights,
        both ``dtype``."""
        y = ((frames_photons - self.offset) / self.peak).to(dtype)
        w = (self.peak ** 2 / (self.background + self.peak * y.clamp(min=0).double()).clamp(min=1.0)).to(dtype)
        return y, w

    @staticmethod
    def cost(y: torch.Tensor, w: torch.Tensor, images: torch.Tensor) -> torch.Tensor:
        """``sum_p w_p (y_p - I_p)^2`` over the last axis: frames ``y``, weights ``w`` and model
        images ``images`` ``(..., n_det)`` raw contrast; ``(...)``."""
        res = y - images
        return (w * res * res).sum(-1)

"""The science camera: photon and background noise on noise-free images (photons per pixel)."""

from __future__ import annotations

import numpy as np

from ..config.sections import CameraSpec


def frame_time_s(camera: CameraSpec) -> float:
    """Seconds between two frames (and between two DM commands): ``1 / camera.frame_rate_hz``."""
    return 1.0 / float(camera.frame_rate_hz)


class Camera:
    """Turns noise-free star images into detector frames.

    ``expose(images, rng)``: ``images`` ``(..., ny, nx)`` photons per pixel per frame from the
    star; adds the uniform background ``camera.background_photons`` and, if ``camera.noise``,
    draws Poisson counts with ``rng`` (a ``numpy.random.Generator``, never NumPy's global state).
    If ``camera.subtract_background``, the known mean background is subtracted (its shot noise,
    sigma = sqrt(background) photons, stays). Returns float32 photons.
    """

    def __init__(self, camera: CameraSpec):
        self.background = float(camera.background_photons)
        self.noise = bool(camera.noise)
        self.subtract_background = bool(camera.subtract_background)

    @property
    def offset(self) -> float:
        """Mean level a noise-free frame carries on top of the star image (photons)."""
        return 0.0 if self.subtract_background else self.background

    def expose_batch(self, images: np.ndarray, rngs) -> np.ndarray:
        """:meth:`expose` of a batch ``(B, ny, nx)``, frame ``b`` with its own generator ``rngs[b]``.

        The same numbers as ``np.stack([expose(images[b], rngs[b]) for b ...])``.
        """
        flux = np.asarray(images, dtype=float) + self.background
        if self.noise:
            flux = np.maximum(flux, 0.0)
            flux = np.stack([rng.poisson(f) for f, rng in zip(flux, rngs)]).astype(float)
        if self.subtract_background:
            flux = flux - self.background
        return flux.astype(np.float32)

    def expose(self, images: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        flux = np.asarray(images, dtype=float) + self.background
        if self.noise:
            flux = rng.poisson(np.maximum(flux, 0.0)).astype(float)
        if self.subtract_background:
            flux = flux - self.background
        return flux.astype(np.float32)

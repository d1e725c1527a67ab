"""Evaluation metrics of the paper (Sec. 2.4, Eq. 3-6; Sec. 3), on plain arrays.

Conventions
-----------
* Modal coefficients are metres of RMS OPD per orthonormal mode (see :mod:`po4ncpa_cli.optics.system`),
  so the Euclidean norm of a coefficient vector is the RMS OPD of that modal wavefront.
* ``err`` has shape ``(X, T, n_modes)``: X episodes, T frames, n modes; frame ``t`` pairs the
  NCPA of frame ``t`` with the DM command acting on frame ``t`` (Eq. 3:
  ``err = A_WV - A_DM``).
* "Retained" frames are ``t >= discard`` of every episode (the paper drops the first 3 of 20
  in static runs and the first 500 of 5000 in dynamic runs).
* Images are ``(ny, nx)`` photons per pixel on the detector grid of
  :attr:`OpticalSystem.focal_grid`.

Definitions (where the paper is silent, the choice is stated here)
-----------------------------------------------------------------
* Per-mode mean, standard deviation and RMS over all retained (episode, frame) pairs: Eq. 4, 6,
  and Eq. 5 read as the ordinary (population) standard deviation (the paper's Eq. 5 lacks the
  square inside the sum).
* Residual RMSE of a frame: ``||err(x, t, :)||_2``, the RMS OPD of the modal residual over the
  controlled modes (the fitting error outside them is not included). Median and (population)
  standard deviation over the retained frames.
* Strehl of the time-averaged PSF: the mean noise-free non-coronagraphic PSF at the pixel of the
  unaberrated PSF's peak, over that peak (:func:`hcipy.get_strehl_from_focal`), on the
  detector grid (odd-sized, so the peak pixel is the optical axis). Tip/tilt therefore lowers
  it, as it lowers the exact instantaneous Strehl ``|sum A e^{i phi}|^2 / |sum A|^2``, whose
  mean over the frames it equals (up to the engine's precision).
* Raw contrast: azimuthal mean (:func:`hcipy.radial_profile`, bins of one detector pixel) of the
  time-averaged coronagraphic image divided by the off-axis PSF peak (the unaberrated PSF through
  the Lyot stop without focal mask), against separation in lambda/D.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import hcipy
import numpy as np

from .errors import ConfigError

#: Frames ``t < FIRST_KEPT_FRAME`` of every episode are left out of every metric: the flat-DM
#: frame 0 and the first two closed-loop frames, while the one-frame delay fills (the paper drops
#: the first three steps). ``eval.<mode>.discard`` defaults to it for the static protocols.
FIRST_KEPT_FRAME = 3

NM = 1e9  # metres -> nanometres


# --------------------------------------------------------------------------------------------
# Modal errors (Eq. 3-6)
# --------------------------------------------------------------------------------------------
def modal_errors(ncpa_coeffs: np.ndarray, dm_coeffs: np.ndarray) -> np.ndarray:
    """Eq. 3: ``err = A_WV - A_DM``, any shape ``(..., n_modes)`` (metres)."""
    ncpa, dm = np.asarray(ncpa_coeffs, dtype=float), np.asarray(dm_coeffs, dtype=float)
    if ncpa.shape != dm.shape:
        raise ValueError(f"ncpa_coeffs {ncpa.shape} and dm_coeffs {dm.shape} differ in shape")
    return ncpa - dm


def retained(values: np.ndarray, discard: int) -> np.ndarray:
    """Frames ``t >= discard`` of ``values`` ``(X, T, ...)`` -> ``(X, T - discard, ...)``."""
    values = np.asarray(values)
    if values.ndim < 2:
        raise ValueError(f"expected (episodes, frames, ...) values, got shape {values.shape}")
    if not 0 <= discard < values.shape[1]:
        raise ValueError(f"discard={discard} must be in [0, {values.shape[1]}) frames")
    return values[:, discard:]


def modal_statistics(err: np.ndarray, discard: int = 0) -> dict[str, np.ndarray]:
    """Per-mode ``mean`` (Eq. 4), ``std`` (Eq. 5, ordinary) and ``rms`` (Eq. 6) of ``err``.

    ``err`` ``(X, T, n_modes)`` metres; statistics over the retained frames of all episodes.
    Returns arrays of shape ``(n_modes,)`` in metres. ``rms**2 = mean**2 + std**2``.
    """
    e = retained(err, discard).reshape(-1, np.shape(err)[-1])
    mean = e.mean(axis=0)
    return {"mean": mean, "std": np.sqrt(np.mean((e - mean) ** 2, axis=0)), "rms": np.sqrt(np.mean(e ** 2, axis=0))}


def rmse_per_frame(err: np.ndarray) -> np.ndarray:
    """Residual RMSE of each frame over the modes: ``||err||_2`` along the last axis (metres)."""
    return np.linalg.norm(np.asarray(err, dtype=float), axis=-1)


def rmse_statistics(err: np.ndarray, discard: int = 0) -> dict[str, float]:
    """``median``, ``std``, ``min``, ``max`` of the per-frame RMSE over the retained frames (metres)."""
    r = rmse_per_frame(retained(err, discard)).ravel()
    return {"median": float(np.median(r)), "std": float(np.std(r)), "min": float(r.min()), "max": float(r.max())}


def radial_orders(noll_indices: Sequence[int]) -> np.ndarray:
    """Zernike radial order ``n`` of each Noll index (HCIPy's ``noll_to_zernike``)."""
    return np.array([hcipy.noll_to_zernike(int(j))[0] for j in noll_indices], dtype=int)


#: Mode classes of :func:`mode_class_rms`: what the sign ambiguity of a vortex separates.
MODE_CLASSES = ("tip_tilt", "odd", "even")


def mode_classes(noll_indices: Sequence[int]) -> np.ndarray:
    """Class of each Noll index: ``tip_tilt`` (Noll 2, 3), ``odd`` (other odd radial orders:
    coma, trefoil, ...) or ``even`` (even radial orders: defocus, astigmatism, ...; the modes
    whose sign a single coronagraphic image leaves ambiguous behind a vector vortex)."""
    n = radial_orders(noll_indices)
    return np.array(["tip_tilt" if int(j) in (2, 3) else ("even" if k % 2 == 0 else "odd")
                     for j, k in zip(noll_indices, n)])


def mode_class_rms(err: np.ndarray, noll_indices: Sequence[int], discard: int = 0) -> dict[str, float]:
    """RMS OPD (metres) of the part of the residual in each mode class, over the retained frames:
    ``sqrt(mean_frames sum_{i in class} err_i^2)``; the three squared add up to the mean squared
    modal RMSE. ``err`` ``(X, T, n_modes)``."""
    e = retained(err, discard)
    cls = mode_classes(noll_indices)
    return {c: float(np.sqrt(np.mean(np.sum(e[..., cls == c] ** 2, axis=-1)))) if np.any(cls == c) else float("nan")
            for c in MODE_CLASSES}


# --------------------------------------------------------------------------------------------
# Strehl and contrast
# --------------------------------------------------------------------------------------------
def strehl_of_mean_psf(mean_psf: np.ndarray, reference_psf: np.ndarray) -> float:
    """Strehl of a time-averaged PSF (both ``(ny, nx)`` photons): its value at the unaberrated
    PSF's peak pixel over that peak (:func:`hcipy.get_strehl_from_focal`)."""
    ref = np.asarray(reference_psf, dtype=float).ravel()
    if not ref.max() > 0:
        raise ValueError("reference PSF has no positive pixel")
    return float(hcipy.get_strehl_from_focal(np.asarray(mean_psf, dtype=float).ravel(), ref))


def raw_contrast(optics, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Azimuthal mean of ``image`` ``(ny, nx)`` photons / off-axis PSF peak vs separation.

    Returns ``(separation_lambda_d, raw_contrast)``, each ``(n_bins,)``; bins one detector pixel
    wide (``1 / camera.pixels_per_lambda_d`` lambda/D), centred on the optical axis
    (:func:`hcipy.radial_profile`).
    """
    return radial_contrast(image, optics.focal_grid, optics.offaxis_peak_photons, optics.lambda_over_d_rad,
                           float(optics.camera.pixels_per_lambda_d))


def dark_hole_mask(optics, spec) -> np.ndarray:
    """The pixels of the dark-hole region of a :class:`~po4ncpa_cli.config.sections.RewardSpec`,
    ``(ny, nx)`` bool (pixel centres; distances in lambda/D from the optical axis)."""
    x = np.asarray(optics.focal_grid.x).reshape(optics.image_shape) / optics.lambda_over_d_rad
    y = np.asarray(optics.focal_grid.y).reshape(optics.image_shape) / optics.lambda_over_d_rad
    axis, sign = spec.side[1], (1.0 if spec.side[0] == "+" else -1.0)
    u, v = (sign * x, y) if axis == "x" else (sign * y, x)
    inner, outer = float(spec.inner_lambda_d), float(spec.outer_lambda_d)
    if spec.region == "box":
        return (u >= inner) & (u < outer) & (np.abs(v) < float(spec.half_height_lambda_d))
    r = np.hypot(x, y)
    ring = (r >= inner) & (r < outer)
    return ring & (u > 0) if spec.region == "half_annulus" else ring


def dark_hole_region(optics, spec) -> np.ndarray:
    """:func:`dark_hole_mask`, which must hold a pixel: :class:`ConfigError` (one line) otherwise.
    Only the detector grid is built (cheap): the CLI checks a config with it before any job."""
    mask = dark_hole_mask(optics, spec)
    if not mask.any():
        raise ConfigError(f"reward.region={spec.region} between {spec.inner_lambda_d:g} and {spec.outer_lambda_d:g} "
                          f"lambda/D holds no pixel of the +-{optics.camera.field_lambda_d:g} lambda/D image")
    return mask


def region_contrast(image: np.ndarray, mask: np.ndarray, peak_photons: float) -> float:
    """Mean of ``image`` ``(..., ny, nx)`` photons over the ``mask`` pixels, over the off-axis peak."""
    return float(np.mean(np.asarray(image)[..., mask]) / float(peak_photons))


def _rings(focal_grid, lambda_over_d_rad: float, pixels_per_lambda_d: float) -> tuple[np.ndarray, np.ndarray, float]:
    """``(r in pixels, ring edges, pixel in radians)`` of one-pixel-wide rings about the optical axis.

    Ring ``k`` holds the pixels whose centre lies at ``k <= r / pixel < k + 1``, ``r`` rounded to
    1e-9 pixel first, so that a pixel on a ring's edge (many lie exactly on one) is always in the
    outer ring, not on either side by float rounding."""
    pixel_rad = lambda_over_d_rad / float(pixels_per_lambda_d)
    r = np.round(np.asarray(focal_grid.as_("polar").r) / pixel_rad, 9)
    return r, np.arange(int(np.ceil(r.max())) + 1), pixel_rad


def radial_contrast(image: np.ndarray, focal_grid, peak_photons: float, lambda_over_d_rad: float,
                    pixels_per_lambda_d: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`raw_contrast` without an :class:`OpticalSystem` (grid in radians, peak in photons);
    rings of :func:`_rings`, each averaged by ``hcipy.binned_profile``."""
    r, edges, pixel_rad = _rings(focal_grid, lambda_over_d_rad, pixels_per_lambda_d)
    field = hcipy.Field(np.asarray(image, dtype=float).ravel() / float(peak_photons), focal_grid)
    centres, profile, _, _ = hcipy.binned_profile(field, r, edges)
    return centres * pixel_rad / lambda_over_d_rad, np.asarray(profile)


def contrast_curves(images: np.ndarray, focal_grid, peak_photons: float, lambda_over_d_rad: float,
                    pixels_per_lambda_d: float) -> dict[str, np.ndarray]:
    """Raw contrast of ``X`` episodes' images ``(X, ny, nx)`` photons, each ``(n_rings,)``:

    * ``separation_lambda_d``; ``mean``: the raw contrast of their mean image (:func:`radial_contrast`);
    * ``episode_std``: the standard deviation over the episodes of each episode's raw contrast
      (the spread from screen to screen);
    * ``five_sigma``: 5 x the azimuthal standard deviation of the mean image within each ring,
      over the peak: the usual 5-sigma speckle contrast of high-contrast imaging (no small-sample
      correction).
    """
    images = np.asarray(images, dtype=float)
    r, edges, pixel_rad = _rings(focal_grid, lambda_over_d_rad, pixels_per_lambda_d)
    per_episode = []
    for image in images:
        per_episode.append(hcipy.binned_profile(image.ravel() / float(peak_photons), r, edges)[1])
    centres, mean, std, _ = hcipy.binned_profile(images.mean(axis=0).ravel() / float(peak_photons), r, edges)
    return {"separation_lambda_d": centres * pixel_rad / lambda_over_d_rad, "mean": np.asarray(mean),
            "episode_std": np.std(per_episode, axis=0), "five_sigma": 5.0 * np.asarray(std)}


def azimuthal_orders(noll_indices: Sequence[int]) -> np.ndarray:
    """Zernike azimuthal order ``m`` of each Noll index (0: the pure-radial modes, defocus,
    spherical, ...)."""
    return np.array([hcipy.noll_to_zernike(int(j))[1] for j in noll_indices], dtype=int)


# --------------------------------------------------------------------------------------------
# One controller's summary
# --------------------------------------------------------------------------------------------
def _nm_list(x: np.ndarray) -> list[float]:
    return [float(v) for v in np.asarray(x) * NM]


def summarize_controller(episodes: Sequence[Mapping[str, Any]], discard: int, reference_psf: np.ndarray,
                         contrast_fn) -> dict[str, Any]:
    """The ``summary.json`` entry of one controller from its evaluation episodes.

    ``episodes``: dicts as written to / read from the episode files (:mod:`po4ncpa_cli.io.storage`),
    with ``ncpa_coeffs``/``dm_coeffs`` ``(T, n)`` metres, ``strehl`` ``(T,)``, ``images``
    ``(T, ny, nx)`` and the per-episode means over the retained frames ``mean_psf`` and
    ``mean_image_noiseless`` ``(ny, nx)`` photons. ``reference_psf`` ``(ny, nx)`` photons is the
    unaberrated noise-free PSF; ``contrast_fn(image) -> (separation_lambda_d, raw_contrast)``.
    All episodes must have the same length. Keys are documented in docs/files.md
    ("summary.json").
    """
    if not episodes:
        raise ValueError("no episodes to summarise")
    ncpa = np.stack([ep["ncpa_coeffs"] for ep in episodes])
    dm = np.stack([ep["dm_coeffs"] for ep in episodes])
    err = modal_errors(ncpa, dm)
    modal = modal_statistics(err, discard)
    rmse = rmse_statistics(err, discard)
    strehl = retained(np.stack([ep["strehl"] for ep in episodes]), discard)
    mean_psf = np.mean([ep["mean_psf"] for ep in episodes], axis=0)
    mean_image = np.mean([ep["mean_image_noiseless"] for ep in episodes], axis=0)
    # Observed frames are background-subtracted if the camera does so: their mean keeps the
    # averaged background shot noise (sigma / sqrt(frames) per pixel).
    mean_obs = retained(np.stack([ep["images"] for ep in episodes]), discard).mean(axis=(0, 1))
    sep, con = contrast_fn(mean_image)
    sep_n, con_n = contrast_fn(mean_obs)
    out = {
        "episodes": len(episodes),
        "frames_per_episode": int(err.shape[1]),
        "retained_frames": int(err.shape[0] * (err.shape[1] - discard)),
        "strehl_percent": 100.0 * strehl_of_mean_psf(mean_psf, reference_psf),
        "strehl_median_percent": 100.0 * float(np.median(strehl)),
        "strehl_mean_percent": 100.0 * float(np.mean(strehl)),
        "median_rmse_nm": rmse["median"] * NM,
        "rmse_std_nm": rmse["std"] * NM,
        "rmse_min_nm": rmse["min"] * NM,
        "rmse_max_nm": rmse["max"] * NM,
        "modal_rms_nm": _nm_list(modal["rms"]),
        "modal_mean_nm": _nm_list(modal["mean"]),
        "modal_std_nm": _nm_list(modal["std"]),
        "contrast": {"separation_lambda_d": [float(v) for v in sep], "raw_contrast": [float(v) for v in con]},
        "contrast_noisy": {"separation_lambda_d": [float(v) for v in sep_n], "raw_contrast": [float(v) for v in con_n]},
    }
    if "residual_rms" in episodes[0]:
        total = retained(np.stack([ep["residual_rms"] for ep in episodes]), discard)
        out["median_residual_rms_nm"] = float(np.median(total)) * NM
    return out

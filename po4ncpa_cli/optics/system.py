"""The optical system of the paper (Sec. 2.4, Table 1), built with HCIPy.

Everything physical and static lives here: the ELT pupil, the Lyot stop, the orthonormal modal
DM basis, the focal grid, the photon normalisation, and the HCIPy reference propagation engine.

Conventions
-----------
* Pupil quantities are flat arrays over the ``N x N`` pupil grid (``npix = N**2``), the grid
  spanning exactly the telescope diameter D.
* OPD is in metres; phase in radians is ``2 pi OPD / wavelength``.
* Modal coefficients are metres of RMS OPD: the modes are orthonormal under the aperture-weighted
  mean, so ``||c||_2`` is the RMS OPD over the pupil of ``sum_i c_i mode_i``.
* Images are ``(ny, nx)`` arrays of photons per pixel per frame (noise-free here; noise is added
  by :mod:`po4ncpa_cli.optics.camera`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Optional

import hcipy
import numpy as np
from omegaconf import DictConfig

from ..config.checks import CORONAGRAPHS
from ..config.sections import CameraSpec, CoronagraphSpec, DmSpec, LyotBarSpec, TelescopeSpec, section
from ..errors import ConfigError

# HCIPy's ELT segment pattern has an outer diameter of 39.14634 m; it is stretched to telescope.diameter_m.
HCIPY_ELT_OUTER_DIAMETER_M = 39.14634


def spider_angles_deg() -> list[float]:
    """Angles (degrees from +x) of the six ELT spider arms, as in HCIPy's ELT model."""
    return [60.0 * i + 30.0 for i in range(6)]


def make_bar_generator(bar: LyotBarSpec, diameter_m: float):
    """Field generator of an opaque bar (0 inside, 1 outside): ``bar`` sizes in units of D.

    A rectangle ``outer_radius - inner_radius`` long and ``width`` wide whose axis runs along
    ``bar.angle_deg`` (degrees from +x, counter-clockwise) from ``inner_radius`` to ``outer_radius``.
    """
    length = (float(bar.outer_radius) - float(bar.inner_radius)) * diameter_m
    middle = 0.5 * (float(bar.outer_radius) + float(bar.inner_radius)) * diameter_m
    rect = hcipy.make_rectangular_aperture([length, float(bar.width) * diameter_m], center=[middle, 0.0])
    return hcipy.make_inverted_aperture(hcipy.make_rotated_aperture(rect, np.radians(float(bar.angle_deg))))


def make_aperture_generator(tel: TelescopeSpec, extra_spider_width_m: float = 0.0, outer_diameter_m=None, inner_diameter_m=None):
    """Field generator of the telescope pupil (or, with the extra arguments, of a Lyot stop).

    ``tel.segmented``: ESO segment pattern with its central obscuration and six spiders, one of
    which (``tel.crane_arm_index``) is ``tel.crane_width_m`` wide if ``tel.crane_arm``. Otherwise a
    clear circular pupil. ``extra_spider_width_m`` widens every spider (for Lyot stops);
    ``outer_diameter_m`` / ``inner_diameter_m`` replace the outer edge / central obscuration.
    """
    D = float(tel.diameter_m)
    parts = []
    if outer_diameter_m is not None:
        parts.append(hcipy.make_circular_aperture(outer_diameter_m))
    if tel.segmented:
        if outer_diameter_m is None:
            segments = hcipy.make_elt_aperture(normalized=False, with_spiders=False)
            scale = HCIPY_ELT_OUTER_DIAMETER_M / D
            parts.append(lambda grid: segments(grid.scaled(scale)))
        if inner_diameter_m is not None:
            parts.append(hcipy.make_inverted_aperture(hcipy.make_circular_aperture(inner_diameter_m)))
        for i, angle in enumerate(spider_angles_deg()):
            width = tel.crane_width_m if (tel.crane_arm and i == tel.crane_arm_index) else tel.spider_width_m
            parts.append(hcipy.make_spider_infinite([0, 0], angle, width + extra_spider_width_m))
    else:
        if outer_diameter_m is None:
            parts.append(hcipy.make_circular_aperture(D))
        if inner_diameter_m:
            parts.append(hcipy.make_inverted_aperture(hcipy.make_circular_aperture(inner_diameter_m)))

    def aperture(grid):
        out = grid.ones()
        for part in parts:
            out = out * part(grid)
        return out

    return aperture


def orthonormal_zernike_modes(grid, weights: np.ndarray, diameter_m: float, first_noll: int, n_modes: int) -> np.ndarray:
    """Zernike modes Noll ``first_noll .. first_noll + n_modes - 1``, orthonormal under ``weights``.

    Gram-Schmidt (a weighted QR) in Noll order starting from piston, so every returned mode is
    orthogonal to piston and to all lower Noll modes, and has unit weighted RMS. Signs follow the
    Noll Zernikes. Returns an array of shape ``(n_modes, npix)``, dimensionless (metres of OPD per
    metre of coefficient).
    """
    last = first_noll + n_modes - 1
    z = np.asarray(hcipy.make_zernike_basis(last, diameter_m, grid, starting_mode=1).transformation_matrix)
    w = np.asarray(weights, dtype=float)
    w = w / w.sum()
    sw = np.sqrt(w)[:, None]
    _, r = np.linalg.qr(sw * z)
    signs = np.sign(np.diag(r))
    signs[signs == 0] = 1
    r = r * signs[:, None]
    modes = np.linalg.solve(r.T, z.T)  # (last, npix) = (Z R^-1)^T
    return modes[first_noll - 1:]


@dataclass
class OpticalSystem:
    """The telescope, modal DM, coronagraph and focal plane of one configuration.

    Built from plain-number records (:mod:`po4ncpa_cli.config.sections`), or from a composed
    config with :meth:`from_config`. ``camera`` gives the focal-plane sampling and the star's
    photons per frame (its noise settings are the :class:`~po4ncpa_cli.optics.camera.Camera`'s).
    Attributes are HCIPy objects or plain arrays; see the module docstring for units and shapes.
    """

    telescope: TelescopeSpec
    coronagraph: CoronagraphSpec
    dm: DmSpec
    camera: CameraSpec

    def __post_init__(self):
        # HCIPy reads ~/.hcipy/hcipy_config.yaml and ./hcipy_config.yaml, which could change FFT
        # backends and accuracy; use its packaged defaults only, so results do not depend on them.
        hcipy.Configuration().reset(enable_user_overrides=False)

    @classmethod
    def from_config(cls, cfg: DictConfig) -> "OpticalSystem":
        return cls(*(section(cfg, name) for name in ("telescope", "coronagraph", "dm", "camera")))

    # ---- geometry ------------------------------------------------------------------------
    @property
    def wavelength_m(self) -> float:
        return float(self.telescope.wavelength_m)

    @property
    def diameter_m(self) -> float:
        return float(self.telescope.diameter_m)

    @cached_property
    def pupil_grid(self):
        """``N x N`` pupil grid spanning exactly D (HCIPy's vortex takes the grid extent as D)."""
        return hcipy.make_pupil_grid(int(self.telescope.pupil_pixels), self.diameter_m)

    @cached_property
    def aperture(self) -> np.ndarray:
        """Pupil amplitude transmission in [0, 1], grey edges, shape ``(npix,)``."""
        gen = make_aperture_generator(self.telescope)
        return np.asarray(hcipy.evaluate_supersampled(gen, self.pupil_grid, int(self.telescope.supersampling)))

    @cached_property
    def pupil_weights(self) -> np.ndarray:
        """Aperture-weighted averaging weights, summing to 1, shape ``(npix,)``."""
        return self.aperture / self.aperture.sum()

    @cached_property
    def lyot_stop(self) -> np.ndarray:
        """Lyot stop transmission, shape ``(npix,)``.

        The paper gives none. METIS-like choice: outer edge ``lyot.outer_diameter`` D, central
        obscuration ``lyot.inner_diameter`` D, every spider (the crane arm too) widened by
        ``lyot.spider_oversize`` D. For a circular telescope only the outer edge and, if
        non-zero, the inner obscuration apply. Each of ``lyot.bars`` (an asymmetric stop, none by
        default) is opaque. The stop is then rotated by ``lyot.rotation_deg`` and shifted by
        ``lyot.shift`` D (a misregistered stop; 0 by default).
        """
        lyot = self.coronagraph.lyot
        D = self.diameter_m
        gen = make_aperture_generator(
            self.telescope,
            extra_spider_width_m=float(lyot.spider_oversize) * D,
            outer_diameter_m=float(lyot.outer_diameter) * D,
            inner_diameter_m=float(lyot.inner_diameter) * D,
        )
        bars = [make_bar_generator(bar, D) for bar in lyot.bars]
        if bars:
            stop = gen

            def gen(grid):
                out = stop(grid)
                for bar in bars:
                    out = out * bar(grid)
                return out
        if float(lyot.rotation_deg) != 0.0:
            gen = hcipy.make_rotated_aperture(gen, np.radians(float(lyot.rotation_deg)))
        if any(float(v) != 0.0 for v in lyot.shift):
            gen = hcipy.make_shifted_aperture(gen, [float(v) * D for v in lyot.shift])
        stop = np.asarray(hcipy.evaluate_supersampled(gen, self.pupil_grid, int(self.telescope.supersampling)))
        if self.vortex_charges and not np.any(stop * self.aperture > 0):
            raise ConfigError("coronagraph.lyot: the Lyot stop (its diameters, bars, rotation and shift) transmits none "
                              "of the pupil; open it (smaller bars, a larger outer_diameter)")
        return stop

    @property
    def lyot_throughput(self) -> float:
        """Fraction of the pupil's light the Lyot stop transmits without focal mask: ``sum (A L)^2 / sum A^2``."""
        return float(np.sum((self.aperture * self.lyot_stop) ** 2) / np.sum(self.aperture ** 2))

    @cached_property
    def modes(self) -> np.ndarray:
        """Orthonormal DM modes, shape ``(n_modes, npix)``; OPD = ``coeffs @ modes`` (metres)."""
        dm = self.dm
        return orthonormal_zernike_modes(self.pupil_grid, self.aperture, self.diameter_m, int(dm.first_noll), int(dm.n_modes))

    @property
    def vortex_charges(self) -> list[int]:
        """Topological charges of the focal mask: SVC ``[l]``; VVC ``[l, -l]`` (its two circular
        polarisations, averaged for unpolarised light); ``[]`` without coronagraph
        (:data:`po4ncpa_cli.config.checks.CORONAGRAPHS`)."""
        charge = int(self.coronagraph.charge)
        return [sign * charge for sign in CORONAGRAPHS[str(self.coronagraph.type)]]

    @cached_property
    def dm_gains(self) -> np.ndarray:
        """Gain of each DM mode ``(n_modes,)``: ``dm.gain * (1 + dm.gain_rms * N(0, 1))`` with the
        normal draws of ``dm.gain_seed`` (all 1 by default). The DM's shape is gain x command."""
        dm = self.dm
        draws = np.random.default_rng(int(dm.gain_seed)).standard_normal(self.n_modes) if dm.gain_rms else 0.0
        return float(dm.gain) * (1.0 + float(dm.gain_rms) * draws) * np.ones(self.n_modes)

    @property
    def n_modes(self) -> int:
        return int(self.dm.n_modes)

    @property
    def noll_indices(self) -> np.ndarray:
        return np.arange(self.dm.first_noll, self.dm.first_noll + self.dm.n_modes)

    @cached_property
    def focal_grid(self):
        """Detector grid in radians on sky: ``pixels_per_lambda_d`` px per lambda/D over +-field."""
        cam = self.camera
        return hcipy.make_focal_grid(float(cam.pixels_per_lambda_d), float(cam.field_lambda_d),
                                     spatial_resolution=self.wavelength_m / self.diameter_m)

    @property
    def image_shape(self) -> tuple[int, int]:
        return tuple(int(s) for s in self.focal_grid.shape)

    @property
    def lambda_over_d_rad(self) -> float:
        return self.wavelength_m / self.diameter_m

    # ---- modal algebra -------------------------------------------------------------------
    def opd_from_coeffs(self, coeffs: np.ndarray) -> np.ndarray:
        """Modal coefficients ``(..., n_modes)`` in metres -> pupil OPD ``(..., npix)`` in metres."""
        return np.asarray(coeffs) @ self.modes

    def project(self, opd: np.ndarray) -> np.ndarray:
        """Weighted least-squares fit of OPD ``(..., npix)`` onto the modes -> ``(..., n_modes)`` metres.

        The modes are orthonormal under the aperture weights and orthogonal to piston, so the fit
        is the weighted inner product.
        """
        return (np.asarray(opd) * self.pupil_weights) @ self.modes.T

    def rms(self, opd: np.ndarray) -> np.ndarray:
        """Piston-removed, aperture-weighted RMS of OPD ``(..., npix)`` (metres)."""
        opd = np.asarray(opd)
        mean = opd @ self.pupil_weights
        return np.sqrt(np.maximum(((opd - mean[..., None]) ** 2) @ self.pupil_weights, 0.0))

    def remove_piston(self, opd: np.ndarray) -> np.ndarray:
        opd = np.asarray(opd)
        return opd - (opd @ self.pupil_weights)[..., None]

    def strehl(self, residual_opd: np.ndarray) -> np.ndarray:
        """Exact Strehl of a residual OPD ``(..., npix)``: ``|sum A e^{i phi}|^2 / |sum A|^2``."""
        phase = (2 * np.pi / self.wavelength_m) * np.asarray(residual_opd)
        field = (np.exp(1j * phase) * self.aperture).sum(axis=-1)
        return np.abs(field) ** 2 / self.aperture.sum() ** 2

    # ---- photometry ----------------------------------------------------------------------
    @cached_property
    def field_amplitude(self) -> float:
        """Scale of the pupil field so that ``sum |E|^2 * pixel area`` = star photons per frame.

        HCIPy's ``Wavefront.power`` is ``|E|^2`` times the pixel area, i.e. photons per pixel, in
        the pupil and on the detector alike.
        """
        area = np.asarray(self.pupil_grid.weights)
        area = float(area if np.ndim(area) == 0 else area.mean())
        return float(np.sqrt(self.camera.photons / (np.sum(self.aperture ** 2) * area)))

    def pupil_field(self, residual_opd: np.ndarray, amplitude: Optional[np.ndarray] = None) -> np.ndarray:
        """Complex pupil field ``(..., npix)`` for a residual OPD in metres (sqrt(photons)/m).

        ``amplitude`` ``(..., npix)``: relative field amplitude (1 = nominal; pupil amplitude
        errors, :mod:`po4ncpa_cli.ncpa.aberrations`), or None."""
        phase = (2 * np.pi / self.wavelength_m) * np.asarray(residual_opd)
        field = self.field_amplitude * self.aperture * np.exp(1j * phase)
        return field if amplitude is None else field * amplitude

    @cached_property
    def engine(self) -> "HcipyEngine":
        return HcipyEngine(self)

    @cached_property
    def reference_image(self) -> np.ndarray:
        """Unaberrated science image (coronagraphic if any), photons, shape ``image_shape``."""
        return self.engine.science_images(np.zeros((1, self.pupil_grid.size)))[0]

    @cached_property
    def reference_psf(self) -> np.ndarray:
        """Unaberrated non-coronagraphic PSF (no mask, no Lyot stop), photons, ``image_shape``."""
        return self.engine.psf_images(np.zeros((1, self.pupil_grid.size)))[0]

    @cached_property
    def offaxis_peak_photons(self) -> float:
        """Peak of the unaberrated PSF through the Lyot stop without focal mask (photons).

        This is what an off-axis source far from the mask gives; raw contrast and the rejection
        are normalised by it. Without coronagraph it is the plain PSF peak.
        """
        return float(self.engine.offaxis_psf_images(np.zeros((1, self.pupil_grid.size)))[0].max())

    @property
    def peak_rejection(self) -> float:
        """Peak of the unaberrated science image over :attr:`offaxis_peak_photons`."""
        return float(self.reference_image.max() / self.offaxis_peak_photons)


class HcipyEngine:
    """Reference propagation with HCIPy, one wavefront at a time.

    ``science_images(opd)``: pupil -> (vortex + Lyot stop) -> detector, for residual OPDs of
    shape ``(B, npix)`` in metres; returns ``(B, ny, nx)`` photons. ``psf_images``: plain imaging.
    Each takes ``amplitude`` ``(B, npix)`` too: the relative pupil amplitude of each wavefront
    (None: nominal).
    """

    def __init__(self, optics: OpticalSystem):
        self.optics = optics
        cor = optics.coronagraph
        self.kind = str(cor.type)
        grid = optics.pupil_grid
        self.to_detector = hcipy.FraunhoferPropagator(grid, optics.focal_grid)
        self.lyot = hcipy.Apodizer(optics.lyot_stop)
        self.vortices = [hcipy.VortexCoronagraph(grid, c, q=int(cor.vortex_q)) for c in optics.vortex_charges]

    def _wavefronts(self, residual_opd: np.ndarray, amplitude: Optional[np.ndarray]):
        rows = np.asarray(residual_opd)
        amps = [None] * len(rows) if amplitude is None else np.asarray(amplitude)
        for row, amp in zip(rows, amps):
            yield hcipy.Wavefront(hcipy.Field(self.optics.pupil_field(row, amp), self.optics.pupil_grid),
                                  self.optics.wavelength_m)

    def _detect(self, wf) -> np.ndarray:
        # HCIPy's Wavefront.power is |E|^2 times the pixel area: photons per pixel here.
        return np.asarray(self.to_detector.forward(wf).power).reshape(self.optics.image_shape)

    def science_images(self, residual_opd: np.ndarray, amplitude: Optional[np.ndarray] = None) -> np.ndarray:
        out = np.empty((len(residual_opd),) + self.optics.image_shape)
        for b, wf in enumerate(self._wavefronts(residual_opd, amplitude)):
            if not self.vortices:
                out[b] = self._detect(wf)
                continue
            # Unpolarised VVC: mean of the two circular polarisations (charges +l and -l).
            out[b] = sum(self._detect(self.lyot.forward(v.forward(wf))) for v in self.vortices) / len(self.vortices)
        return out

    def psf_images(self, residual_opd: np.ndarray, amplitude: Optional[np.ndarray] = None) -> np.ndarray:
        return np.stack([self._detect(wf) for wf in self._wavefronts(residual_opd, amplitude)])

    def offaxis_psf_images(self, residual_opd: np.ndarray, amplitude: Optional[np.ndarray] = None) -> np.ndarray:
        if not self.vortices:
            return self.psf_images(residual_opd, amplitude)
        return np.stack([self._detect(self.lyot.forward(wf)) for wf in self._wavefronts(residual_opd, amplitude)])


#: Noll indices and amplitude (metres RMS) of the sign-asymmetry figure: defocus and the astigmatisms.
EVEN_NOLL = (4, 5, 6)
SIGN_TEST_M = 100e-9


def sign_asymmetry(optics: "OpticalSystem", amplitude_m: float = SIGN_TEST_M, even_noll=EVEN_NOLL) -> dict[int, float]:
    """``||I(+a) - I(-a)|| / ||I(+a) - I(0)||`` of the noise-free science images, per Noll index in
    :data:`EVEN_NOLL` (0: the sign of the mode cannot be told from one image; ~2: fully odd response)."""
    out = {}
    for noll in even_noll:
        if not optics.dm.first_noll <= noll < optics.dm.first_noll + optics.n_modes:
            continue
        c = np.zeros(optics.n_modes)
        c[noll - optics.dm.first_noll] = amplitude_m
        plus, minus, zero = optics.engine.science_images(np.stack([optics.opd_from_coeffs(c), optics.opd_from_coeffs(-c),
                                                                    np.zeros(optics.pupil_grid.size)]))
        out[noll] = float(np.linalg.norm(plus - minus) / np.linalg.norm(plus - zero))
    return out

"""Physics of the optical system, checked against analytic results (issue 2)."""

from __future__ import annotations

import hcipy
import numpy as np
import pytest

from .conftest import cached_optics

WAVELENGTH = 11e-6


def test_modes_orthonormal_and_piston_free():
    optics = cached_optics("coronagraph=none")
    w = optics.pupil_weights
    gram = (optics.modes * w) @ optics.modes.T
    # Orthonormal to machine precision under the aperture weights (QR in float64).
    np.testing.assert_allclose(gram, np.eye(optics.n_modes), atol=1e-10)
    # Orthogonal to piston: weighted mean of each mode is zero.
    np.testing.assert_allclose(optics.modes @ w, 0.0, atol=1e-10)
    assert list(optics.noll_indices[[0, -1]]) == [2, 55]


def test_coefficient_norm_is_rms_and_projection_inverts():
    optics = cached_optics("coronagraph=none")
    rng = np.random.default_rng(1)
    c = rng.normal(0, 50e-9, optics.n_modes)
    opd = optics.opd_from_coeffs(c)
    # The norm of the coefficient vector is the RMS OPD (orthonormal modes).
    assert optics.rms(opd) == pytest.approx(np.linalg.norm(c), rel=1e-10)
    np.testing.assert_allclose(optics.project(opd + 3e-7), c, atol=1e-15)  # piston is ignored


def test_marechal_for_small_aberration():
    """Strehl of a small aberration matches exp(-sigma^2) (extended Marechal) to O(sigma^4)."""
    optics = cached_optics("coronagraph=none")
    rng = np.random.default_rng(2)
    c = rng.normal(0, 1, optics.n_modes)
    c *= 100e-9 / np.linalg.norm(c)  # 100 nm RMS: sigma = 0.057 rad
    sigma = 2 * np.pi * 100e-9 / WAVELENGTH
    strehl = optics.strehl(optics.opd_from_coeffs(c))
    # exp(-s^2) and the exact Strehl differ by ~ s^4 / 2 times a kurtosis factor (< 1e-5 here).
    assert abs(strehl - np.exp(-sigma**2)) < 1e-4


def test_pupil_and_lyot_geometry():
    optics = cached_optics("coronagraph=svc")
    D = optics.diameter_m
    n = int(optics.telescope.pupil_pixels)
    assert optics.pupil_grid.size == n * n
    # The grid spans exactly D.
    assert np.ptp(optics.pupil_grid.x) + optics.pupil_grid.delta[0] == pytest.approx(D)
    # Grey, in [0, 1]; ELT fill factor ~0.89 of the disc (central obscuration ~9.4 m, spiders).
    assert 0.0 <= optics.aperture.min() and optics.aperture.max() <= 1.0
    fill = optics.aperture.mean() * 4 / np.pi
    assert 0.85 < fill < 0.93
    # Lyot stop inside the pupil, throughput of the METIS-like stop ~0.73.
    throughput = np.sum((optics.aperture * optics.lyot_stop) ** 2) / np.sum(optics.aperture**2)
    assert 0.65 < throughput < 0.8


def test_crane_arm_breaks_centro_symmetry():
    n = 128
    with_crane = cached_optics("coronagraph=none").aperture.reshape(n, n)
    without = cached_optics("coronagraph=none", "telescope.crane_arm=false").aperture.reshape(n, n)

    def flip(a):
        return a[::-1, ::-1]

    # An even-sized grid centred on the axis maps onto itself under (x, y) -> (-x, -y).
    assert np.abs(without - flip(without)).max() < 1e-12
    # The 386 mm arm is 184 mm wider than its opposite: about 0.6 pixel of 0.307 m, over ~15 m.
    asym = np.abs(with_crane - flip(with_crane)).sum()
    assert asym > 10.0
    assert with_crane.sum() < without.sum()


def test_photometry():
    optics = cached_optics("coronagraph=none")
    # The 33 x 33 field (+-5.5 lambda/D) holds ~95 % of the light of the ELT PSF.
    frac = optics.reference_psf.sum() / optics.camera.photons
    assert 0.9 < frac < 1.0
    # Peak of an unobstructed PSF sampled at its centre: star * A_pupil * (pixel / (lambda/D))^2 / ... ;
    # check the Strehl-1 peak against the analytic |sum E|^2 relation instead.
    pix = (optics.lambda_over_d_rad / 3) ** 2
    area = optics.pupil_grid.weights if np.ndim(optics.pupil_grid.weights) == 0 else optics.pupil_grid.weights[0]
    e_sum = optics.field_amplitude * optics.aperture.sum() * area
    analytic_peak = e_sum**2 * pix / WAVELENGTH**2
    assert optics.reference_psf.max() == pytest.approx(analytic_peak, rel=1e-6)


@pytest.mark.parametrize("coronagraph", ["svc", "vvc"])
def test_coronagraph_rejection_on_elt_pupil(coronagraph):
    """Without aberration or noise, the coronagraphic peak is far below the PSF peak."""
    optics = cached_optics(f"coronagraph={coronagraph}")
    assert optics.reference_image.max() / optics.reference_psf.max() < 1e-2
    assert optics.peak_rejection < 1e-2  # relative to the off-axis PSF through the Lyot stop


def test_vortex_on_clear_circular_pupil_is_perfect():
    """Charge-2 vortex on an unobstructed circular pupil: the Lyot plane is dark inside the pupil."""
    optics = cached_optics("coronagraph=svc", "telescope.segmented=false", "coronagraph.lyot.inner_diameter=0",
                           "coronagraph.lyot.outer_diameter=0.95")
    # HCIPy's own test bound is 1e-6 of the power; the supersampled grey edge costs a little more.
    assert optics.peak_rejection < 1e-4


def test_vvc_matches_hcipy_jones_path():
    """Our unpolarised VVC (mean of charges +2 and -2) equals HCIPy's Jones-matrix VVC."""
    optics = cached_optics("coronagraph=vvc", "telescope=tiny")
    rng = np.random.default_rng(3)
    opd = optics.opd_from_coeffs(rng.normal(0, 200e-9, optics.n_modes))
    ours = optics.engine.science_images(opd[None])[0]
    wf = hcipy.Wavefront(hcipy.Field(optics.pupil_field(opd), optics.pupil_grid), WAVELENGTH)
    wf = hcipy.Wavefront(wf.electric_field, WAVELENGTH, input_stokes_vector=[1, 0, 0, 0])
    vvc = hcipy.VectorVortexCoronagraph(2, q=int(optics.coronagraph.vortex_q))
    lyot = hcipy.Apodizer(optics.lyot_stop)
    prop = hcipy.FraunhoferPropagator(optics.pupil_grid, optics.focal_grid)
    out = prop(lyot(vvc(wf)))
    # Stokes I (.power is per Jones component here), times the pixel area: photons per pixel.
    theirs = np.asarray(out.I * optics.focal_grid.weights).reshape(optics.image_shape)
    assert np.abs(ours - theirs).max() < 1e-6 * optics.reference_psf.max()


def _image(optics, noll, amplitude_m):
    c = np.zeros(optics.n_modes)
    if noll is not None:
        c[noll - 2] = amplitude_m
    return optics.engine.science_images(optics.opd_from_coeffs(c)[None])[0]


def sign_asymmetry(optics, noll, amplitude_m=100e-9):
    """max|I(+a) - I(-a)| / max|I(+a) - I(0)|: 0 for a sign-ambiguous mode."""
    i0 = _image(optics, None, 0.0)
    ip, im = _image(optics, noll, amplitude_m), _image(optics, noll, -amplitude_m)
    return np.abs(ip - im).max() / np.abs(ip - i0).max()


@pytest.mark.parametrize("noll", [4, 5, 6])
def test_vvc_even_modes_ambiguous_on_symmetric_pupil(noll):
    optics = cached_optics("coronagraph=vvc", "telescope.crane_arm=false")
    # Exact ambiguity up to the vortex's numerical accuracy (q = 32: ~4e-8 of the PSF peak) and
    # round-off; the planning prototype measured <= 2e-4, we allow 1e-3.
    assert sign_asymmetry(optics, noll) < 1e-3


def test_svc_astigmatism_not_ambiguous():
    optics = cached_optics("coronagraph=svc", "telescope.crane_arm=false")
    # Non-radial even modes are measurable behind a scalar vortex: an O(1) asymmetry.
    assert sign_asymmetry(optics, 5) > 0.1


def test_crane_arm_lifts_vvc_ambiguity():
    optics = cached_optics("coronagraph=vvc")
    # The crane arm's extra 184 mm breaks centro-symmetry: the prototype measured 0.4-1.7.
    assert sign_asymmetry(optics, 5) > 0.1


@pytest.mark.parametrize("overrides", [("coronagraph=vvc", "telescope.crane_arm=false"), ("coronagraph=vvc",),
                                       ("coronagraph=svc", "telescope.crane_arm=false"), ("coronagraph=none", "telescope.crane_arm=false")])
def test_coma_never_ambiguous(overrides):
    assert sign_asymmetry(cached_optics(*overrides), 7) > 0.1


def test_plain_imaging_even_mode_ambiguous():
    """Without coronagraph, a centro-symmetric pupil cannot tell the sign of defocus."""
    optics = cached_optics("coronagraph=none", "telescope.crane_arm=false")
    assert sign_asymmetry(optics, 4) < 1e-3

"""The batched PyTorch engine against the HCIPy reference (issue 5).

Tolerances: the torch engine computes in complex64 (relative rounding ~6e-8 per operation, sums
of ~1e4 terms stay within ~1e-7 of the summed magnitude) and keeps the pupil-to-detector
operator to ``rank_rtol = 1e-5`` of its largest singular value. Measured at N = 128 on screens
up to six times the nominal NCPA (Strehl down to 1 %): truncation 1.4e-8 of the PSF peak,
complex64 rounding 1.4e-7; on the nominal screens used here ~1e-8 in all. The issue's bar,
1e-6 of the PSF peak, thus has a margin of 7 over the worst case measured and ~100 here.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from po4ncpa_cli.config import ConfigError, compose
from po4ncpa_cli.devices import resolve_device
from po4ncpa_cli.ncpa.screens import STREAM_NCPA, NcpaScreen, episode_seed
from po4ncpa_cli.sim.simulator import Simulator
from po4ncpa_cli.ncpa.torch_screens import TorchNcpa
from po4ncpa_cli.optics.torch_engine import MultiScaleVortex, TorchEngine

from .conftest import cached_optics, ncpa_spec

IMAGE_TOL = 1e-6   # of the unaberrated PSF peak (the bar; see the module docstring)


def random_opds(optics, n_screens=2, seed=0):
    """Aberrations: von Karman screens (HCIPy's own), a large modal one, and zero. ``(B, npix)`` m."""
    screen = NcpaScreen(optics, ncpa_spec(), 0.1)
    out = []
    for k in range(n_screens):
        screen.reset(episode_seed(seed, k, STREAM_NCPA))
        out.append(screen.opd)
    rng = np.random.default_rng(seed)
    out.append(optics.opd_from_coeffs(rng.standard_normal(optics.n_modes) * 60e-9))
    out.append(np.zeros(optics.pupil_grid.size))
    return np.stack(out)


@pytest.mark.parametrize("coronagraph", ["none", "svc", "vvc"])
def test_images_and_strehl_match_hcipy(coronagraph):
    optics = cached_optics("telescope=tiny", f"coronagraph={coronagraph}")
    opd = random_opds(optics)
    engine = TorchEngine(optics)
    peak = optics.reference_psf.max()
    for name in ("science_images", "psf_images", "offaxis_psf_images"):
        ref = getattr(optics.engine, name)(opd)
        got = getattr(engine, name)(opd)
        assert got.shape == ref.shape == (len(opd),) + optics.image_shape
        assert np.abs(got - ref).max() <= IMAGE_TOL * peak, name
    # Strehl: a complex64 sum over ~1e3-1e4 pixels, relative rounding ~1e-7.
    np.testing.assert_allclose(engine.strehl(opd).numpy(), optics.strehl(opd), atol=1e-6)


@pytest.mark.parametrize("coronagraph, n_screens", [
    ("svc", 1),
    pytest.param("vvc", 2, marks=pytest.mark.slow),
])
def test_images_match_hcipy_at_128_pixels(coronagraph, n_screens):
    optics = cached_optics(f"coronagraph={coronagraph}")
    opd = random_opds(optics, n_screens=n_screens)
    got = TorchEngine(optics).science_images(opd)
    ref = optics.engine.science_images(opd)
    assert np.abs(got - ref).max() <= IMAGE_TOL * optics.reference_psf.max()


def test_methods_agree_and_complex128_is_exact():
    optics = cached_optics("telescope=tiny", "coronagraph=vvc")
    opd = random_opds(optics, n_screens=1)
    ref = optics.engine.science_images(opd)
    peak = optics.reference_psf.max()
    # complex128 transforms are HCIPy's arithmetic in another order: rounding only (~1e-16).
    exact = TorchEngine(optics, dtype=torch.complex128, method="transforms").science_images(opd)
    assert np.abs(exact - ref).max() <= 1e-12 * peak
    # complex128 low rank: only the rank truncation remains (bounded by ~2 rank_rtol = 2e-5,
    # measured ~1e-8 of the peak).
    lowrank = TorchEngine(optics, dtype=torch.complex128).science_images(opd)
    assert np.abs(lowrank - ref).max() <= 1e-7 * peak
    got = TorchEngine(optics, method="transforms").science_images(opd)
    assert np.abs(got - ref).max() <= IMAGE_TOL * peak


@pytest.mark.slow
def test_dense_operator_matches_hcipy():
    optics = cached_optics("telescope=tiny", "coronagraph=svc")
    opd = random_opds(optics, n_screens=1)
    got = TorchEngine(optics, method="dense").science_images(opd)
    assert np.abs(got - optics.engine.science_images(opd)).max() <= IMAGE_TOL * optics.reference_psf.max()


def test_vortex_adjoint_is_exact():
    optics = cached_optics("telescope=tiny")
    import hcipy

    v = MultiScaleVortex(hcipy.VortexCoronagraph(optics.pupil_grid, 2, q=32), optics.pupil_grid, "cpu", torch.complex128)
    g = torch.Generator().manual_seed(0)
    shape = (3,) + tuple(optics.pupil_grid.shape)
    x = torch.randn(shape, dtype=torch.complex128, generator=g)
    y = torch.randn(shape, dtype=torch.complex128, generator=g)
    lhs = (v.forward(x).conj() * y).sum()
    rhs = (x.conj() * v.adjoint(y)).sum()
    assert abs(lhs - rhs) <= 1e-12 * abs(lhs)


def test_tensor_in_tensor_out_and_support_input():
    optics = cached_optics("telescope=tiny", "coronagraph=svc")
    engine = TorchEngine(optics)
    opd = random_opds(optics, n_screens=1)
    t = torch.as_tensor(opd, dtype=torch.float32)
    out = engine.science_images(t)
    assert isinstance(out, torch.Tensor) and out.shape == (len(opd),) + optics.image_shape
    # The aperture support alone carries everything (the aperture is zero elsewhere).
    np.testing.assert_allclose(engine.science_images(opd[:, engine.support]), out.numpy(), rtol=0, atol=1e-9 * out.max().item())


def test_batch_equals_single_runs():
    optics = cached_optics("telescope=tiny", "coronagraph=vvc")
    engine = TorchEngine(optics)
    opd = random_opds(optics, n_screens=3)
    batch = engine.science_images(opd)
    single = np.concatenate([engine.science_images(row[None]) for row in opd])
    # BLAS may block a batch differently from single rows: complex64 rounding, ~1e-8 of the peak.
    assert np.abs(batch - single).max() <= 1e-7 * optics.reference_psf.max()


def sims(*overrides, num_envs=3):
    return Simulator(compose("train", ("telescope=tiny", "sim.engine=torch", "device=cpu") + overrides), num_envs)


def run(sim, seed, steps=3, actions_seed=0):
    rng = np.random.default_rng(actions_seed)
    for b in range(sim.num_envs):
        sim.reset_one(b, seed, b)
    frames = [sim.observe()]
    for _ in range(steps):
        sim.step_dm(rng.standard_normal((sim.num_envs, sim.optics.n_modes)) * 20e-9)
        frames.append(sim.observe())
    return frames


@pytest.mark.parametrize("ncpa", ["static", "dynamic"])
@pytest.mark.parametrize("noise", [False, True])
def test_simulator_batch_equals_single_sub_environments(ncpa, noise):
    over = (f"ncpa={ncpa}", f"camera.noise={str(noise).lower()}")
    batch = run(sims(*over, num_envs=3), seed=5)
    actions = np.random.default_rng(0).standard_normal((3, 3, 54)) * 20e-9   # as run() draws them
    peak = None
    for b in range(3):
        sim = sims(*over, num_envs=1)
        peak = sim.optics.reference_psf.max()
        sim.reset_one(0, 5, b)
        frames = [sim.observe()]
        for t in range(3):
            sim.step_dm(actions[t, b:b + 1])
            frames.append(sim.observe())
        for t, (obs, _, info) in enumerate(frames):
            diff = np.abs(batch[t][0][b] - obs[0])
            if noise:
                # The same noise stream: BLAS rounds a batch differently from a single row
                # (~1e-3 photons on means of ~1e8), which can move a Poisson draw by a count or
                # two; the background noise is sigma = 1e4 photons.
                assert np.median(diff) == 0 and diff.max() <= 1e-3 * 1e4
            else:
                assert diff.max() <= 1e-7 * peak
            # float32 projections: ~1e-7 of the coefficient vector's size.
            c = info["ncpa_coeffs"][0]
            np.testing.assert_allclose(batch[t][2]["ncpa_coeffs"][b], c, rtol=0, atol=1e-6 * np.abs(c).max())


def test_seeded_batches_are_reproducible():
    a = run(sims("ncpa=dynamic"), seed=11)
    b = run(sims("ncpa=dynamic"), seed=11)
    c = run(sims("ncpa=dynamic"), seed=12)
    for fa, fb, fc in zip(a, b, c):
        np.testing.assert_array_equal(fa[0], fb[0])
        np.testing.assert_array_equal(fa[2]["ncpa_coeffs"], fb[2]["ncpa_coeffs"])
        assert not np.array_equal(fa[2]["ncpa_coeffs"], fc[2]["ncpa_coeffs"])
    # Sub-environments play distinct episodes.
    assert not np.allclose(a[0][2]["ncpa_coeffs"][0], a[0][2]["ncpa_coeffs"][1])


def test_simulator_matches_hcipy_reference_without_noise():
    over = ("telescope=tiny", "coronagraph=vvc", "camera.noise=false")
    ref = Simulator(compose("train", over), 2)
    got = Simulator(compose("train", over + ("sim.engine=torch", "device=cpu")), 2)
    peak = ref.optics.reference_psf.max()
    ra, ga = run(ref, seed=3, steps=2), run(got, seed=3, steps=2)
    for (ro, rr, ri), (go, gr, gi) in zip(ra, ga):
        assert np.abs(go - ro).max() <= IMAGE_TOL * peak
        # Static screens are HCIPy's, drawn from the same generator, stored in float32.
        np.testing.assert_allclose(gi["ncpa_coeffs"], ri["ncpa_coeffs"], rtol=0, atol=1e-6 * np.abs(ri["ncpa_coeffs"]).max())
        np.testing.assert_allclose(gi["residual_rms"], ri["residual_rms"], rtol=1e-5)
        np.testing.assert_allclose(gi["strehl"], ri["strehl"], atol=1e-6)
        np.testing.assert_allclose(gr, rr, rtol=1e-5)
        for key in ("dm_coeffs", "time", "episode_index", "frame_index"):
            np.testing.assert_array_equal(gi[key], ri[key])


def test_static_screens_are_hcipys_for_the_same_seed():
    optics = cached_optics("telescope=tiny")
    engine = TorchEngine(optics)
    ncpa = TorchNcpa(engine, ncpa_spec(), 0.1, 3, 5)
    ref = NcpaScreen(optics, ncpa_spec(), 0.1)
    for b in range(3):
        ncpa.reset(b, episode_seed(7, b, STREAM_NCPA))
    got = engine.full_opd(ncpa.opd).double().numpy()
    for b in range(3):
        ref.reset(episode_seed(7, b, STREAM_NCPA))
        sup = engine.support
        # complex64 FFT / MFT of the raw screen, whose piston and low orders are several times
        # the piston-removed amplitude: ~1e-6 of the screen's peak measured (complex128: 2e-15).
        np.testing.assert_allclose(got[b, sup], ref.opd[sup], rtol=0, atol=1e-5 * np.abs(ref.opd).max())


def test_target_rms_rescales_each_screen():
    optics = cached_optics("telescope=tiny", "ncpa=dynamic", "ncpa.target_rms_nm=266")
    engine = TorchEngine(optics)
    ncpa = TorchNcpa(engine, ncpa_spec("ncpa=dynamic", "ncpa.target_rms_nm=266"), 0.1, 2, 5)
    for b in range(2):
        ncpa.reset(b, episode_seed(0, b, STREAM_NCPA))
    np.testing.assert_allclose(engine.rms(ncpa.opd).numpy(), 266e-9, rtol=1e-5)


def frozen_flow(wind_m_s, direction_deg=0.0, n=4):
    optics = cached_optics("telescope=tiny", "ncpa=dynamic", f"ncpa.wind_speed_m_s={wind_m_s}",
                           f"ncpa.wind_direction_deg={direction_deg}")
    engine = TorchEngine(optics, method="transforms")
    ncpa = TorchNcpa(engine, ncpa_spec("ncpa=dynamic", f"ncpa.wind_speed_m_s={wind_m_s}",
                                         f"ncpa.wind_direction_deg={direction_deg}"), 0.1, n, 12)
    for b in range(n):
        ncpa.reset(b, episode_seed(0, b, STREAM_NCPA))
    rngs = [copy.deepcopy(r) for _, r in sorted(ncpa._pending.items())]
    ncpa.opd  # draws the strips
    return optics, ncpa, rngs


@pytest.mark.parametrize("direction_deg", [0.0, 30.0])
def test_frozen_flow_is_the_exactly_shifted_screen(direction_deg):
    # The reference: the same random draw translated exactly by Fourier phases (HCIPy's
    # SpectralNoiseMultiscale.shift); the frames interpolate the strip with Keys cubic convolution.
    optics, ncpa, rngs = frozen_flow(10.0, direction_deg)
    N, dx = ncpa.N, float(optics.pupil_grid.delta[0])
    assert ncpa.shift_px[0] % 1 != 0  # 10 m/s, 10 Hz: a fractional number of pixels per frame
    for t in (0, 1, 5, 11):
        win = ncpa._window(np.arange(len(rngs)), t).double()
        pos = ncpa._lead - ncpa.shift_px * t
        exact = ncpa._strip_box.draw([copy.deepcopy(r) for r in rngs], shift_m=-pos * dx)[:, :N, :N].double()
        err = win - exact
        err = err - err.mean(dim=(1, 2), keepdim=True)
        ref = exact - exact.mean(dim=(1, 2), keepdim=True)
        rel = (err.pow(2).mean() / ref.pow(2).mean()).sqrt().item()
        # Cubic convolution smooths only pixel-scale structure: measured 0.4-1.2 % RMS at 48 px
        # (0.3-0.5 % at 128 px along x) and a variance loss below 5e-4; at t = 0 (no shift) only
        # complex64 rounding of the two syntheses differs (~5e-7 measured).
        assert rel <= (1e-5 if t == 0 else 2e-2)


def test_frozen_flow_integer_shift_moves_the_screen_by_whole_pixels():
    optics = cached_optics("telescope=tiny")
    dx = float(optics.pupil_grid.delta[0])
    _, ncpa, _ = frozen_flow(2 * dx / 0.1)  # exactly 2 pixels per frame along +x
    w0, w1 = ncpa._window([0], 0)[0], ncpa._window([0], 1)[0]
    torch.testing.assert_close(w1[:, 2:], w0[:, :-2], rtol=0, atol=0)


def test_dynamic_screens_have_the_static_statistics():
    # Frames of the frozen-flow strips are drawn from the same spectral model as the static
    # screens (HCIPy's): compare the mean piston-removed variance over 128 screens each. The
    # variance of a von Karman screen with L0 = 500 m >> D is dominated by a few low spatial
    # frequencies, so a screen's variance scatters by ~80 % (measured); 128 screens give ~7 % on
    # the mean of each set, ~10 % on their ratio: a 35 % band is ~3.5 sigma (fixed seeds).
    optics = cached_optics("telescope=tiny", "ncpa=dynamic")
    engine = TorchEngine(optics, method="transforms")
    n = 128
    dyn = TorchNcpa(engine, ncpa_spec("ncpa=dynamic"), 0.1, n, 30)
    sta = TorchNcpa(engine, ncpa_spec("ncpa=static"), 0.1, n, 30)
    for b in range(n):
        dyn.reset(b, episode_seed(1, b, STREAM_NCPA))
        sta.reset(b, episode_seed(2, b, STREAM_NCPA))
    v_dyn = (engine.rms(dyn.opd).double() ** 2).mean().item()
    for _ in range(25):
        dyn.advance()
    v_late = (engine.rms(dyn.opd).double() ** 2).mean().item()
    v_sta = (engine.rms(sta.opd).double() ** 2).mean().item()
    assert 0.65 < v_dyn / v_sta < 1.35
    assert 0.65 < v_late / v_sta < 1.35


def test_device_selection():
    assert resolve_device("cpu").type == "cpu"
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="^device=cuda is not available") as err:
            Simulator(compose("train", ("telescope=tiny", "sim.engine=torch", "device=cuda")), 2)
        assert "\n" not in str(err.value)
    sim = Simulator(compose("train", ("telescope=tiny", "sim.engine=torch", "device=auto")), 2)
    assert isinstance(sim.engine, TorchEngine) and sim.engine.device.type == resolve_device("auto").type


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA GPU")
def test_cuda_engine_matches_hcipy():
    optics = cached_optics("telescope=tiny", "coronagraph=vvc")
    opd = random_opds(optics, n_screens=1)
    got = TorchEngine(optics, device="cuda").science_images(opd)
    assert np.abs(got - optics.engine.science_images(opd)).max() <= IMAGE_TOL * optics.reference_psf.max()


def test_operator_disk_cache_round_trip(tmp_path, monkeypatch):
    """``$PO4NCPA_OPERATOR_CACHE``: a second engine reads the operators back (tensors only,
    ``weights_only=True``) and gives the same images as the one that built them."""
    import po4ncpa_cli.optics.torch_engine as te

    optics = cached_optics("telescope=tiny", "coronagraph=vvc")
    opd = random_opds(optics, n_screens=1)
    monkeypatch.setenv("PO4NCPA_OPERATOR_CACHE", str(tmp_path))
    monkeypatch.setattr(te, "_OPERATORS", {})
    built = TorchEngine(optics).science_images(opd)
    (cached,) = tmp_path.glob("operator-*.pt")
    torch.load(cached, weights_only=True)  # nothing in it needs unpickling code
    monkeypatch.setattr(te, "_OPERATORS", {})
    monkeypatch.setattr(TorchEngine, "_build_operators", lambda self: pytest.fail("rebuilt instead of read"))
    np.testing.assert_array_equal(TorchEngine(optics).science_images(opd), built)


def test_a_bad_operator_cache_file_is_rebuilt(tmp_path, monkeypatch, capfd):
    """A truncated, corrupt or foreign cache file is reported in one line and rebuilt: the images
    are those of the first build and the file is valid again (the rebuild is the first build's
    result handed back, to keep the test short; that it is called is what is checked)."""
    import po4ncpa_cli.optics.torch_engine as te

    optics = cached_optics("telescope=tiny", "coronagraph=svc")
    opd = random_opds(optics, n_screens=1)
    monkeypatch.setenv("PO4NCPA_OPERATOR_CACHE", str(tmp_path))
    monkeypatch.setattr(te, "_OPERATORS", {})
    first = TorchEngine(optics)
    built = first.science_images(opd)
    (cached,) = tmp_path.glob("operator-*.pt")
    operators = (first.rank, first.singular_values, first._right, first._left)
    rebuilds = []
    monkeypatch.setattr(TorchEngine, "_build_operators", lambda self: rebuilds.append(1) or operators)
    for bad in (b"", b"garbage" * 100, "foreign"):
        if bad == "foreign":
            torch.save({"weights": torch.zeros(3)}, cached)
        else:
            cached.write_bytes(bad)
        monkeypatch.setattr(te, "_OPERATORS", {})
        capfd.readouterr()
        np.testing.assert_array_equal(TorchEngine(optics).science_images(opd), built)
        lines = [line for line in capfd.readouterr().err.splitlines() if line.strip()]
        assert len(lines) == 1 and "is unreadable" in lines[0] and "rebuilding it" in lines[0], (bad, lines)
        assert len(torch.load(cached, weights_only=True)) == 4
    assert len(rebuilds) == 3


def test_engine_options_come_from_the_config():
    from po4ncpa_cli.config.sections import section
    from po4ncpa_cli.optics.engines import make_engine

    cfg = compose("system", ["telescope=tiny", "sim.engine=torch", "sim.torch_method=transforms",
                             "sim.torch_rank_rtol=1e-4"])
    engine = make_engine(section(cfg, "sim"), cached_optics("telescope=tiny"), cfg.device)
    assert (engine.method, engine.rank_rtol) == ("transforms", 1e-4)


def flow_shift_px(before: np.ndarray, after: np.ndarray) -> np.ndarray:
    """The translation ``(x, y)`` in pixels that best maps ``before`` onto ``after`` (both
    ``(N, N)``, HCIPy's shaped order ``(y, x)``): ``after(x) ~ before(x - s)``, searched in
    quarter pixels by cubic interpolation on the inner half (the piston each screen had removed
    left out)."""
    from scipy.ndimage import shift as nd_shift

    N = before.shape[0]
    inner = slice(N // 4, N - N // 4)
    best = (np.inf, None)
    for sx in np.arange(-6, 6.01, 0.25):
        for sy in np.arange(-6, 6.01, 0.25):
            d = (after - nd_shift(before, (sy, sx), order=3))[inner, inner]
            rms = float(np.sqrt(np.mean((d - d.mean()) ** 2)))
            if rms < best[0]:
                best = (rms, np.array([sx, sy]))
    return best[1]


@pytest.mark.parametrize("direction_deg", [0.0, 90.0])
def test_frozen_flow_moves_towards_the_wind_direction_on_both_engines(direction_deg):
    # 10 m/s at 10 Hz on the tiny telescope's grid: v dt / dx pixels per frame towards
    # wind_direction_deg (0: +x, 90: +y). The two engines draw different screens but must move
    # them the same way: a model of the NCPA's motion learnt on one holds on the other.
    optics, ncpa, _ = frozen_flow(10.0, direction_deg, n=1)
    N, dx = ncpa.N, float(optics.pupil_grid.delta[0])
    angle = np.radians(direction_deg)
    expected = 10.0 * 0.1 / dx * np.array([np.cos(angle), np.sin(angle)])
    torch_frames = [ncpa._window(np.arange(1), t).double().numpy()[0] for t in (0, 1)]
    ref = NcpaScreen(optics, ncpa_spec("ncpa=dynamic", f"ncpa.wind_direction_deg={direction_deg}"), 0.1)
    ref.reset(episode_seed(0, 0, STREAM_NCPA))
    hcipy_frames = [ref.opd.reshape(N, N), ref.next_opd.reshape(N, N)]
    for frames in (torch_frames, hcipy_frames):
        # quarter-pixel search: within 0.25 px of the truth on each axis
        np.testing.assert_allclose(flow_shift_px(*frames), expected, atol=0.25)

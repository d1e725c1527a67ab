"""Episode files that stand alone (schema 2) and the FITS images of a report.

An episode file holds what it takes to use it without po4ncpa: the mode basis on the pupil grid,
the pupil, the Lyot stop, the detector coordinates, units astropy parses, descriptions,
dimension scales, compression and provenance. The OPD of each frame is rebuilt here from the
file with h5py and NumPy alone and compared with the simulator's.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import astropy.units as u
import h5py
import numpy as np
import pytest
from astropy.io import fits
from astropy.wcs import WCS

from po4ncpa_cli.agents import AgentSpec, make_baseline
from po4ncpa_cli.commands import evaluate as ev
from po4ncpa_cli.config import compose
from po4ncpa_cli.io.provenance import PAPER_REFERENCE, git_commit, software_version
from po4ncpa_cli.io.storage import SCHEMA_VERSION, read_episodes, run_metadata, write_episodes
from po4ncpa_cli.report.figures import read_episode_images
from po4ncpa_cli.runner import run_controllers, to_storage
from po4ncpa_cli.sim.simulator import Simulator
from tests.test_evaluate import QUICK, make_dummy_run

#: The OPD of frame t from the file alone: the residual NCPA - DM in the modal basis,
#: (ncpa_coeffs[t] - dm_coeffs[t]) @ modes, metres on the pupil grid. No po4ncpa import.
REBUILD = r"""
import sys
import h5py, numpy as np
out = {}
with h5py.File(sys.argv[1], "r") as f:
    modes = f["system/modes"][()]                                  # (n_modes, N, N), m of OPD per m
    n = modes.shape[0]
    for name, g in f["episodes"].items():
        err = g["ncpa_coeffs"][()] - g["dm_coeffs"][()]            # (T, n_modes) metres
        out[name] = (err @ modes.reshape(n, -1)).reshape((-1,) + modes.shape[1:])   # (T, N, N) metres
np.savez(sys.argv[2], **out)
assert "po4ncpa_cli" not in sys.modules
"""

STEPS = 6
EPISODES = (3, 4)


class ResidualRecorder:
    """A runner frame hook keeping the simulator's whole residual OPD (B, npix) metres of each frame."""

    def __init__(self):
        self.frames = []

    def start_batch(self, index, n_batches, episodes):
        pass

    def frame(self, t, sim):
        self.frames.append(sim.residual_opd().copy())

    def end_batch(self):
        pass


@pytest.fixture(scope="module", params=[("hcipy",), ("torch", "dm.gain=0.8")], ids=["hcipy", "torch-dm-gain"])
def written(request, tmp_path_factory):
    """Two episodes of fitting + delay (the DM moves every frame) on the tiny ELT, through the
    runner and the writer training uses: ``(path, optics, residuals (E, T, npix) metres)``."""
    engine, *extra = request.param
    cfg = compose("system", ["telescope=tiny", f"sim.engine={engine}", "sim.episode_steps=6", *extra])
    sim = Simulator(cfg, num_envs=len(EPISODES))
    agent = make_baseline("fitting_delay", AgentSpec.from_simulator(sim))
    hook = ResidualRecorder()
    result = run_controllers(sim, {"fitting_delay": agent}, 0, list(EPISODES), STEPS, hook=hook)["fitting_delay"]
    path = tmp_path_factory.mktemp("files") / "episodes.h5"
    write_episodes(path, to_storage(result, "fitting_delay", 0), run_metadata(cfg, sim.optics) | {"kind": "training"})
    return path, sim.optics, np.stack(hook.frames, axis=1)


def test_the_opd_of_every_frame_rebuilt_from_the_file_alone_is_the_simulators(written, tmp_path):
    """The file's modal OPD equals the simulator's residual projected on the modes to 1e-9 m
    inside the pupil; what is left of the simulator's residual (the fitting error) is orthogonal
    to every mode under the file's own pupil weights, and with the modal part it makes the
    file's ``residual_rms``."""
    path, optics, residuals = written
    out = tmp_path / "rebuilt.npz"
    res = subprocess.run([sys.executable, "-c", REBUILD, str(path), str(out)], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    rebuilt = np.load(out)
    with h5py.File(path, "r") as f:
        pupil = f["system/pupil"][()].ravel()
        modes = f["system/modes"][()].reshape(optics.n_modes, -1)
        rms = {name: g["residual_rms"][()] for name, g in f["episodes"].items()}
        err = {name: g["ncpa_coeffs"][()] - g["dm_coeffs"][()] for name, g in f["episodes"].items()}
    inside = pupil > 0
    weights = pupil / pupil.sum()
    for i, k in enumerate(EPISODES):
        name = f"{k:06d}"
        mine = rebuilt[name].reshape(STEPS + 1, -1)                                   # (T, npix) metres
        sim_modal = optics.opd_from_coeffs(optics.project(residuals[i]))              # (T, npix) metres
        assert np.abs(mine).max() > 1e-8                                              # a real OPD, not zeros
        np.testing.assert_allclose(mine[:, inside], sim_modal[:, inside], rtol=0, atol=1e-9)
        rest = np.where(inside, residuals[i] - mine, 0.0)                             # fitting error (and piston)
        assert np.abs((rest * weights) @ modes.T).max() < 1e-12                       # metres per mode
        piston_free = rest - (rest @ weights)[:, None]
        np.testing.assert_allclose(np.sum(err[name] ** 2, axis=1) + (piston_free ** 2) @ weights, rms[name] ** 2,
                                   rtol=1e-5)


def test_the_files_basis_is_orthonormal_and_its_coordinates_and_orientation_hold(written):
    """Modes orthonormal under the file's pupil weights; the coordinates in mas are those in
    lambda/D times the file's lambda/D; and as the ``orientation`` attribute says, a tilt of
    the OPD rising along +x (+y) moves the PSF to +x (+y) of the file's detector axes."""
    path, optics, _ = written
    with h5py.File(path, "r") as f:
        s = f["system"]
        pupil, modes = s["pupil"][()], s["modes"][()]
        w = (pupil / pupil.sum()).ravel()
        flat = modes.reshape(len(modes), -1)
        np.testing.assert_allclose((flat * w) @ flat.T, np.eye(len(modes)), atol=1e-10)
        assert modes.shape[1:] == pupil.shape == s["lyot_stop"].shape == (48, 48)
        assert np.all(modes[:, pupil == 0] == 0)
        assert 0 < s["lyot_stop"][()].sum() < pupil.sum()
        lam_d_mas = f.attrs["lambda_over_d_mas"]
        np.testing.assert_allclose(s["x_mas"][()], s["x_lambda_d"][()] * lam_d_mas, rtol=1e-12)
        np.testing.assert_allclose(np.hypot(*np.meshgrid(s["x_lambda_d"][()], s["y_lambda_d"][()])),
                                   s["separation_lambda_d"][()], atol=1e-12)
        x, y = s["x_lambda_d"][()], s["y_lambda_d"][()]
        px, py = np.meshgrid(s["pupil_x_m"][()], s["pupil_y_m"][()])                  # (N, N) metres
        lam, diameter = f.attrs["wavelength_m"], f.attrs["diameter_m"]
        assert "origin='lower'" in f.attrs["orientation"] and "+x" in f.attrs["orientation"]
    for tilt, (want_x, want_y) in ((px, (2.0, 0.0)), (py, (0.0, 2.0))):
        psf = optics.engine.psf_images((2 * lam / diameter * tilt).ravel()[None])[0]  # two waves across D
        iy, ix = np.unravel_index(np.argmax(psf), psf.shape)
        assert (x[ix], y[iy]) == pytest.approx((want_x, want_y), abs=1e-9)


def test_every_dataset_has_units_astropy_parses_a_description_and_its_scales(written):
    """Every dataset: ``units`` (version 1's form), ``units_astropy`` that astropy parses to the
    same physical unit, a ``description``; axes labelled, with the /system scales attached;
    images chunked and compressed; provenance in the root attributes."""
    path, optics, _ = written
    with h5py.File(path, "r") as f:
        assert f.attrs["schema_version"] == SCHEMA_VERSION == 2
        assert f.attrs["po4ncpa_version"] == software_version()
        assert f.attrs["git_commit"] == git_commit()
        assert "Taskin" in f.attrs["reference"] and "vortex coronagraphs" in f.attrs["reference"]
        names = []
        f.visititems(lambda name, obj: names.append(name) if isinstance(obj, h5py.Dataset) else None)
        assert len(names) == 11 + 7 * len(EPISODES)
        for name in names:
            attrs = f[name].attrs
            assert attrs["description"], name
            unit = u.Unit(attrs["units_astropy"])
            expected = {"m": u.m, "s": u.s, "1": u.dimensionless_unscaled, "photons per pixel": u.ph / u.pix,
                        "mas": u.mas, "lambda/D": f.attrs["lambda_over_d_mas"] * u.mas}[attrs["units"]]
            assert (1 * unit).to_value(expected) == pytest.approx(1.0, rel=1e-12), name
        images = f["episodes/000003/images"]
        assert [d.label for d in images.dims] == ["frame", "y", "x"]
        assert images.compression == "gzip" and images.shuffle and images.chunks[1:] == images.shape[1:]
        assert [s.name for s in images.dims[2].values()] == ["/system/x_lambda_d", "/system/x_mas"]
        np.testing.assert_array_equal(images.dims[1]["y_lambda_d"][()], f["system/y_lambda_d"][()])
        coeffs = f["episodes/000004/ncpa_coeffs"]
        assert [d.label for d in coeffs.dims] == ["frame", "mode"]
        np.testing.assert_array_equal(coeffs.dims[1][0][()], optics.noll_indices)
        assert [d.label for d in f["system/modes"].dims] == ["mode", "pupil_y", "pupil_x"]
        assert f["system/modes"].dims[2][0].name == "/system/pupil_x_m"
        ratio = (f["system/modes"].id.get_storage_size() / f["system/modes"][()].nbytes)
        assert ratio < 0.9                                                            # compressed (zeros outside)


def test_a_version_1_file_is_still_read(tmp_path):
    """A file in the version-1 layout (no /system basis or coordinates, no scales) is read by
    the readers of the report and the analysis as before."""
    path = tmp_path / "v1.h5"
    with h5py.File(path, "w") as f:
        f.attrs.update({"schema": "po4ncpa-episodes", "schema_version": 1, "config_yaml": "seed: 0\n", "seed": 0})
        f.create_dataset("system/noll_indices", data=np.arange(2, 5))
        g = f.create_group("episodes/000007")
        g.attrs.update({"episode": 7, "controller": "open_loop", "seed": 0})
        for key, value in {"images": np.ones((4, 5, 5), np.float32), "dm_coeffs": np.zeros((4, 3)),
                           "ncpa_coeffs": np.ones((4, 3)), "strehl": np.ones(4), "reward": np.zeros(4),
                           "mean_image_noiseless": np.full((5, 5), 2.0),
                           "final_image_noiseless": np.ones((5, 5))}.items():
            g.create_dataset(key, data=value).attrs["units"] = "1"
    episodes, attrs = read_episodes(path)
    assert attrs["schema_version"] == 1 and episodes[0]["episode"] == 7 and episodes[0]["images"].shape == (4, 5, 5)
    assert read_episode_images(path)["mean_image_noiseless"].shape == (1, 5, 5)


@pytest.fixture(scope="module")
def evaluation(tmp_path_factory):
    """A tiny static evaluation of open loop and fitting, its report (and FITS) included."""
    run = make_dummy_run(tmp_path_factory.mktemp("fits"))
    return ev.evaluate_run(run, [*QUICK, "evaluate.controllers=[open_loop,fitting]"], log=lambda *a: None)


def test_report_writes_fits_images_that_astropy_reads_back(evaluation):
    """Each controller's time-averaged coronagraphic image and PSF: the mean of the episode
    file's noise-free images, with standard headers and a WCS whose pixels land on the file's
    detector coordinates (arcsec from the optical axis)."""
    eval_dir, summary = evaluation
    written = sorted(p.name for p in (eval_dir / "fits").iterdir())
    assert written == ["fitting_coronagraphic.fits", "fitting_psf.fits", "open_loop_coronagraphic.fits",
                       "open_loop_psf.fits"]
    for name in ("open_loop", "fitting"):
        entry = summary["controllers"][name]
        with h5py.File(eval_dir / summary["files"][name], "r") as f:
            means = {k: np.mean([g[k][()] for g in f["episodes"].values()], axis=0)
                     for k in ("mean_image_noiseless", "mean_psf")}
            a = dict(f.attrs)
            x_arcsec, y_arcsec = f["system/x_mas"][()] / 1e3, f["system/y_mas"][()] / 1e3
        for kind, dataset in (("coronagraphic", "mean_image_noiseless"), ("psf", "mean_psf")):
            with fits.open(eval_dir / "fits" / f"{name}_{kind}.fits") as hdul:
                assert len(hdul) == 1
                h, data = hdul[0].header, hdul[0].data
                np.testing.assert_allclose(data, means[dataset], rtol=1e-12)
                assert data.shape == (33, 33) and h["BUNIT"] == "photon" and u.Unit(h["BUNIT"], format="fits") == u.ph
                assert h["CONTROL"] == name and h["IMAGETYP"] == kind
                assert h["TELESCOP"] == "ELT" and "METIS" in h["INSTRUME"]
                assert h["WAVELNTH"] == a["wavelength_m"] == 11e-6 and h["WAVEUNIT"] == "m"
                assert h["PIXSCALE"] == pytest.approx(a["pixel_scale_mas"] / 1e3, rel=1e-12)
                assert h["EXPTIME"] == a["frame_time_s"] == 0.1
                assert h["NFRAMES"] == entry["retained_frames"] == 3 * (8 - 2)
                assert h["TOTEXP"] == pytest.approx(0.1 * h["NFRAMES"])
                assert h["EPISODES"] == 3 and h["DISCARD"] == 2 and h["CORONAGR"] == summary["coronagraph"]
                assert h["STREHL"] == entry["strehl_percent"] and h["OFFAXPK"] == a["offaxis_peak_photons"]
                assert h["DATE"][:4].isdigit() and "T" in h["DATE"] and "Taskin" in h["REFERENC"]
                assert h["CREATOR"] == f"po4ncpa {software_version()}"
                wcs = WCS(h)
                world_x, _ = wcs.pixel_to_world_values(np.arange(33), np.zeros(33))
                _, world_y = wcs.pixel_to_world_values(np.zeros(33), np.arange(33))
                assert wcs.wcs.cunit[0] == "arcsec"
                np.testing.assert_allclose(world_x, x_arcsec, atol=1e-12)
                np.testing.assert_allclose(world_y, y_arcsec, atol=1e-12)
    # The raw contrast from the FITS file alone: its ring at 2 lambda/D is summary.json's.
    with fits.open(eval_dir / "fits" / "open_loop_coronagraphic.fits") as hdul:
        h, contrast = hdul[0].header, hdul[0].data / hdul[0].header["OFFAXPK"]
    yy, xx = np.indices(contrast.shape)
    r = np.round(np.hypot(xx - (h["CRPIX1"] - 1), yy - (h["CRPIX2"] - 1)), 9)    # pixels
    ring = 6                                                                    # 2 lambda/D at 3 pixels per lambda/D
    curve = summary["controllers"]["open_loop"]["contrast"]
    assert contrast[np.floor(r) == ring].mean() == pytest.approx(curve["raw_contrast"][ring], rel=1e-9)
    assert h["PIXSCLD"] == pytest.approx(1 / 3)


def test_the_recorded_reference_is_the_citation_files():
    """The paper's reference in the files (episode attributes, FITS ``REFERENC``) names the
    title and authors of CITATION.cff's preferred citation; the git commit is this checkout's."""
    import unicodedata

    import yaml

    repo = Path(__file__).resolve().parents[1]
    cited = yaml.safe_load((repo / "CITATION.cff").read_text())["preferred-citation"]
    assert cited["title"] in PAPER_REFERENCE and str(cited["year"]) in PAPER_REFERENCE
    for author in cited["authors"]:
        plain = unicodedata.normalize("NFKD", author["family-names"].replace("ı", "i")).encode("ascii", "ignore")
        assert plain.decode() in PAPER_REFERENCE
    head = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode == 0:                                   # a git checkout (not an unpacked sdist)
        assert git_commit().split("-")[0] == head.stdout.strip()


def test_reading_the_commit_writes_nothing_into_the_checkout():
    """Provenance only reads the package's checkout: with a tracked file's time changed (so a plain
    ``git status`` refreshes and rewrites ``.git/index``, taking ``.git/index.lock`` while it does)
    the index is byte-identical after :func:`git_commit` runs."""
    repo = Path(__file__).resolve().parents[1]
    index = repo / ".git" / "index"
    if not index.is_file():                                     # not a git checkout (an unpacked sdist)
        pytest.skip("not a git checkout")
    readme = repo / "README.md"
    before_stat = readme.stat()
    os.utime(readme, (before_stat.st_atime, before_stat.st_mtime + 1))
    try:
        before = index.read_bytes()
        git_commit.__wrapped__()
        assert index.read_bytes() == before
    finally:
        os.utime(readme, (before_stat.st_atime, before_stat.st_mtime))

"""Calibrating the optical model's DM gains and flux from frames (:mod:`po4ncpa_cli.agents.calibration`)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from po4ncpa_cli.agents.calibration import fit_calibration
from po4ncpa_cli.config import compose
from po4ncpa_cli.config.sections import section
from po4ncpa_cli.optics.model import OpticalModel
from po4ncpa_cli.optics.system import OpticalSystem
from po4ncpa_cli.sim.simulator import Simulator

NOMINAL = ["telescope=tiny", "dm.n_modes=5", "coronagraph=svc"]
#: The DM of the issue's "system that is not the one on paper": 10 % low, 5 % RMS per mode.
GAIN_ERROR = ["dm.gain=0.9", "dm.gain_rms=0.05"]


def frames_of(overrides, episodes=4, frames=20, command_nm=100.0, seed=1):
    """Frames of ``episodes`` static episodes (NCPA 80 nm RMS per mode, in the DM's modes) under
    random DM commands (``command_nm`` RMS per mode per frame; none in frame 0): ``(frames
    (E, T, ny, nx) photons, commands (E, T, n) metres, the simulator)``."""
    cfg = compose("system", overrides)
    sim = Simulator(cfg, num_envs=episodes)
    rng = np.random.default_rng(seed)
    n = sim.optics.n_modes
    for b in range(episodes):
        sim.reset_one(b, 0, b, ncpa_coeffs=rng.normal(0, 80e-9, n))
    commands = [np.zeros((episodes, n))] + [rng.normal(0, command_nm * 1e-9, (episodes, n)) for _ in range(frames - 1)]
    images = []
    for t, c in enumerate(commands):
        if t:
            sim.step_dm(c)
        images.append(sim.observe()[0])
    return np.stack(images, 1), np.stack(commands, 1), sim


def calibrate(overrides, **kw):
    frames, commands, sim = frames_of(overrides, **kw)
    camera = section(sim.cfg, "camera")
    model = OpticalModel(OpticalSystem.from_config(compose("system", NOMINAL)), dtype=torch.complex128)
    offset = 0.0 if camera.subtract_background else float(camera.background_photons)
    return fit_calibration(model, frames, commands, float(camera.background_photons), offset), sim


def test_recovers_the_dm_gain_per_mode_under_photon_noise():
    """Photon + background noise at the default flux, 4 episodes x 20 frames: the fitted gains are
    within 0.01 of the truth (the nominal model's error is ~0.1: 90 % of it removed), the flux
    within 1 %, and the fit reaches the noise (reduced chi-square 1 within 5 %)."""
    cal, sim = calibrate([*NOMINAL, *GAIN_ERROR])
    truth = sim.optics.dm_gains
    assert np.max(np.abs(1.0 - truth)) > 0.09  # the nominal model is this far off
    np.testing.assert_allclose(cal.dm_gain, truth, atol=0.01)
    assert abs(cal.flux_scale - 1.0) < 0.01
    assert abs(cal.reduced_chi2 - 1.0) < 0.05


def test_noise_free_frames_give_the_exact_gains_and_aberrations():
    cal, sim = calibrate([*NOMINAL, *GAIN_ERROR, "camera.noise=false"], episodes=2, frames=10)
    np.testing.assert_allclose(cal.dm_gain, sim.optics.dm_gains, rtol=1e-4)
    assert cal.reduced_chi2 < 1e-6


def test_without_diversity_the_gains_are_not_identifiable_and_stay_nominal():
    """Frames with the same (zero) command carry no information on the DM's gain: its derivative
    is zero and the fit leaves it at 1 (it does not invent one)."""
    cal, _ = calibrate([*NOMINAL, *GAIN_ERROR], episodes=2, frames=6, command_nm=0.0)
    np.testing.assert_array_equal(cal.dm_gain, np.ones(5))


def test_frames_and_commands_must_fit_the_model():
    model = OpticalModel(OpticalSystem.from_config(compose("system", NOMINAL)))
    with pytest.raises(ValueError, match="do not fit a model of 5 modes"):
        fit_calibration(model, np.zeros((1, 2, 33 * 33)), np.zeros((1, 2, 4)), 0.0)


@pytest.mark.slow  # 43 s: a registration profiled over a grid of Lyot stops
def test_recovers_a_shifted_lyot_stop_and_the_gains_behind_it():
    """A Lyot stop shifted by 0.02 D in x (and the DM's gain error) behind a nominal model: the
    profile likelihood over the shift (grids of 0, +-0.02 D in x and y, refined by a parabola)
    finds the shift within 0.005 D (a quarter of the error it removes) and the gains at it within
    0.01, where the nominal stop's fit leaves a reduced chi-square far above 1."""
    from po4ncpa_cli.agents.calibration import fit_registration

    frames, commands, sim = frames_of([*NOMINAL, *GAIN_ERROR, "coronagraph.lyot.shift=[0.02,0]"])
    camera = section(sim.cfg, "camera")
    offset = 0.0 if camera.subtract_background else float(camera.background_photons)
    reg = fit_registration(OpticalSystem.from_config(compose("system", NOMINAL)), frames, commands,
                           float(camera.background_photons), offset, rotations_deg=(0.0,), shifts=(-0.02, 0.0, 0.02), refine_deg=(),
                           dtype=torch.complex128)
    nominal_chi2 = next(c for r, x, y, c in reg.tried if x == 0.0 and y == 0.0)
    assert abs(reg.shift[0] - 0.02) < 0.005 and abs(reg.shift[1]) < 0.005, reg.tried
    np.testing.assert_allclose(reg.calibration.dm_gain, sim.optics.dm_gains, atol=0.01)
    assert nominal_chi2 > 2 * reg.calibration.reduced_chi2, reg.tried


def test_calibrate_tool_prints_the_fit_beside_the_truth(capsys):
    """``python -m po4ncpa_cli.tools.calibrate`` on a tiny system with real NCPA screens (their modes
    beyond the DM's are the model's 30 nuisance modes) under photon noise: the median gain error
    below 0.005, against the nominal model's 0.095."""
    from po4ncpa_cli.tools.calibrate import main

    assert main(["--nominal", *NOMINAL, "--truth", *GAIN_ERROR, "--extra", "30"]) == 0
    out = capsys.readouterr().out
    assert "calibrate: 4 episodes x 20 frames, 30 nuisance modes" in out
    median = float(out.split("DM gain error |fit - true|: median ")[1].split(",")[0])
    assert median < 0.005, out
    assert main(["--nominal", "telescope=nowhere"]) == 2


def test_a_moving_aberration_needs_the_motion_maps_to_give_the_gains():
    """An aberration that rotates in two pairs of modes by 0.3 rad per frame (a known linear motion
    ``phi_{t+1} = R phi_t``), frames of the model itself under photon + background noise: with the
    motion maps ``R^-j`` (each frame of a 4-frame block its block's last aberration moved back) the
    gains come within 0.01 of the truth and the fit reaches the noise (measured: median error 0.0005,
    reduced chi-square 1.02); with one constant aberration per block the motion is read as gain
    errors (0.06) and the reduced chi-square stays far above 1 (5.3)."""
    cfg = compose("system", NOMINAL)
    model = OpticalModel(OpticalSystem.from_config(cfg), dtype=torch.complex128)
    background = float(section(cfg, "camera").background_photons)
    rng = np.random.default_rng(3)
    E, T, n, theta = 2, 16, 5, 0.3
    R = np.eye(n)
    for i in (0, 2):
        R[i:i + 2, i:i + 2] = [[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]]
    gains = 0.9 + rng.normal(0.0, 0.05, n)
    phi = np.empty((E, T, n))
    phi[:, 0] = rng.normal(0.0, 80e-9, (E, n))
    for t in range(1, T):
        phi[:, t] = phi[:, t - 1] @ R.T
    commands = rng.normal(0.0, 100e-9, (E, T, n))
    commands[:, 0] = 0.0
    with torch.no_grad():
        clean = model.peak_photons * model.images(model.radians((phi - gains * commands).reshape(E * T, n)))
    frames = (rng.poisson(clean.cpu().numpy() + background) - background).reshape(E, T, -1)
    maps = np.stack([np.linalg.matrix_power(R.T, 3 - p) for p in range(4)])   # R^-j = R^T^j, oldest first
    fit = lambda **kw: fit_calibration(model, frames, commands, background, iterations=60, frames_per_aberration=4, **kw)  # noqa: E731
    moved, constant = fit(frame_maps=maps), fit()
    np.testing.assert_allclose(moved.dm_gain, gains, atol=0.01)
    assert abs(moved.reduced_chi2 - 1.0) < 0.1
    error = lambda cal: float(np.median(np.abs(cal.dm_gain - gains)))  # noqa: E731
    assert error(constant) > 3 * error(moved), (error(constant), error(moved))
    assert constant.reduced_chi2 > 3.0, constant.reduced_chi2
    with pytest.raises(ValueError, match="do not fit blocks of 4 frames"):
        fit(frame_maps=maps[:3])


@pytest.mark.parametrize("subtract", [True, False])
def test_the_frame_weights_are_the_inverse_variance_of_the_cameras_frames(subtract):
    """The frames' likelihood (estimation/likelihood.py), shared by the phase-diversity fit and
    the calibration: a pixel's weight is the inverse of the photon + background variance of the
    frames the camera makes, ``b + star``, whether it subtracts the background (offset 0) or leaves
    it in (offset ``b``: counted once, not twice). 20 000 Poisson frames of 64 pixels: the sample
    variance is within 1 % (1 sigma) of the truth, so 5 % holds; the weight from one frame's own
    counts scatters with them, so the weights of the mean frame are compared."""
    from po4ncpa_cli.config.sections import CameraSpec
    from po4ncpa_cli.estimation.likelihood import FrameLikelihood
    from po4ncpa_cli.optics.camera import Camera

    b, peak = 50.0, 1000.0
    camera = Camera(CameraSpec(pixels_per_lambda_d=2.0, field_lambda_d=4.0, star_photons=1e6, background_photons=b,
                               noise=True, subtract_background=subtract, frame_rate_hz=10.0))
    star = np.random.default_rng(0).uniform(0.0, 500.0, 64)
    rng = np.random.default_rng(1)
    frames = np.stack([camera.expose(star, rng) for _ in range(20_000)]).astype(np.float64)
    likelihood = FrameLikelihood(peak, b, camera.offset)
    _, w = likelihood.observe(torch.as_tensor(frames.mean(0)), dtype=torch.float64)
    variance_photons = peak ** 2 / w.numpy()
    np.testing.assert_allclose(variance_photons, frames.var(0), rtol=0.05)
    np.testing.assert_allclose(variance_photons, b + star, rtol=0.01)
    # With the background subtracted, the same cost as the calibration's own photon-space one
    # before the likelihood was shared: sum (N - s P I)^2 / (b + max(N, 0)).
    if subtract:
        images = star / peak * 0.97
        y, w = likelihood.observe(torch.as_tensor(frames[:3]), dtype=torch.float64)
        old = ((frames[:3] - 0.97 * star) ** 2 / np.maximum(b + np.maximum(frames[:3], 0), 1.0)).sum(-1)
        np.testing.assert_allclose(likelihood.cost(y, w, torch.as_tensor(images)).numpy(), old, rtol=1e-10)

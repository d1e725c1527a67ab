"""The Gymnasium environment: API, timing convention, seeding and the noise model (issue 2)."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from po4ncpa_cli import make_env


def test_check_env_passes():
    env = make_env("telescope=tiny", "coronagraph=vvc", "ncpa=static")
    check_env(env, skip_render_check=True)
    assert env.observation_space.shape == (33, 33)
    assert env.action_space.shape == (54,)


def test_options_ncpa_coeffs_sets_a_static_modal_ncpa():
    env = make_env("telescope=tiny", "ncpa=dynamic", "camera.noise=false")
    c = np.zeros(54)
    c[[2, 5]] = [80e-9, -40e-9]
    _, info = env.reset(seed=0, options={"ncpa_coeffs": c})
    np.testing.assert_allclose(info["ncpa_coeffs"], c, atol=1e-15)
    assert info["residual_rms"] == pytest.approx(np.linalg.norm(c), rel=1e-9)
    # Static for the episode even in dynamic mode; commanding it removes it entirely.
    _, _, _, _, info = env.step(c)
    np.testing.assert_allclose(info["ncpa_coeffs"], c, atol=1e-15)
    assert info["residual_rms"] < 1e-15 and info["strehl"] == pytest.approx(1.0)
    # The next plain reset is a dynamic screen again.
    _, info = env.reset()
    _, _, _, _, info2 = env.step(np.zeros(54))
    assert not np.allclose(info["ncpa_coeffs"], info2["ncpa_coeffs"])


def test_command_acts_on_next_frame_and_residual_is_ncpa_minus_dm():
    env = make_env("telescope=tiny", "ncpa=dynamic", "camera.noise=false")
    _, info0 = env.reset(seed=3)
    a = np.full(54, 10e-9)
    _, _, _, _, info1 = env.step(a)
    np.testing.assert_allclose(info1["dm_coeffs"], a)
    assert info1["time"] == pytest.approx(0.1)
    # The frame after the step is the NCPA's next frame, which the oracle saw as next_ncpa_coeffs.
    np.testing.assert_allclose(info1["ncpa_coeffs"], info0["next_ncpa_coeffs"], atol=1e-15)
    assert not np.allclose(info1["ncpa_coeffs"], info0["ncpa_coeffs"])
    opt = env.sim.optics
    residual = env.sim.screens[0].opd - opt.opd_from_coeffs(a)
    assert info1["residual_rms"] == pytest.approx(opt.rms(residual), rel=1e-12)


def test_same_seed_same_observations_and_new_screen_every_episode():
    def run(seed):
        env = make_env("telescope=tiny", "coronagraph=svc")
        obs = []
        o, _ = env.reset(seed=seed)
        obs.append(o)
        for _ in range(2):
            o, *_ = env.step(np.zeros(54))
            obs.append(o)
        o, info = env.reset()
        obs.append(o)
        return np.stack(obs), info

    a, info_a = run(7)
    b, _ = run(7)
    c, _ = run(8)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    # Each reset draws a new static screen: the NCPA of episode 0 and 1 differ.
    env = make_env("telescope=tiny")
    _, i0 = env.reset(seed=7)
    _, i1 = env.reset()
    assert i0["episode_index"] == 0 and i1["episode_index"] == 1
    corr = np.dot(i0["ncpa_coeffs"], i1["ncpa_coeffs"]) / np.linalg.norm(i0["ncpa_coeffs"]) / np.linalg.norm(i1["ncpa_coeffs"])
    assert abs(corr) < 0.99
    # Jumping to an episode reproduces it.
    _, i0b = env.reset(options={"episode": 0})
    np.testing.assert_array_equal(i0b["ncpa_coeffs"], i0["ncpa_coeffs"])


def test_background_subtracted_dark_frame():
    """Background-dominated camera: a dark frame has mean ~0 and sigma = sqrt(1e8) = 1e4 photons."""
    env = make_env("telescope=tiny", "coronagraph=none", "camera.star_photons=1e-6")
    frames = [env.reset(seed=0)[0]]
    frames += [env.step(np.zeros(54))[0] for _ in range(19)]
    x = np.stack(frames).astype(float)  # 20 x 1089 = 21780 Poisson(1e8) samples
    # Standard error of the mean: 1e4 / sqrt(21780) = 68 photons; of the std: 1e4 / sqrt(2 * 21780) = 48.
    assert abs(x.mean()) < 5 * 68
    assert abs(x.std() - 1e4) < 5 * 48


def test_noise_free_frame_is_the_model_image():
    env = make_env("telescope=tiny", "camera.noise=false")
    obs, info = env.reset(seed=1)
    opt = env.sim.optics
    expected = opt.engine.science_images(env.sim.residual_opd())[0]
    np.testing.assert_allclose(obs, expected, rtol=1e-6, atol=1e-3)
    # Reward is -||(obs - reference) / peak||^2 and is 0 for a perfect correction of a modal NCPA.
    ref = env.reference_obs
    assert env.step(np.zeros(54))[1] == pytest.approx(-np.sum(((obs - ref) / opt.offaxis_peak_photons) ** 2), rel=1e-5)
    c = np.zeros(54)
    c[3] = 50e-9
    env.reset(options={"ncpa_coeffs": c})
    assert env.step(c)[1] == pytest.approx(0.0, abs=1e-12)


def test_fitting_strehl_static():
    """Commanding the weighted LS projection leaves the fitting error: median Strehl 99.7 +- 0.1 %.

    Paper: 99.74 % (SVC). Over 24 screens the median's scatter is ~0.01 % (screen-to-screen
    spread of the fitting Strehl is ~0.05 %), well inside the 0.1 % band.
    """
    env = make_env("coronagraph=none", "ncpa=static", "camera.noise=false")
    strehls = []
    env.reset(seed=0)
    for _ in range(24):
        _, info = env.reset()
        _, _, _, _, info = env.step(info["ncpa_coeffs"])
        strehls.append(info["strehl"])
    assert np.median(strehls) * 100 == pytest.approx(99.7, abs=0.1)


@pytest.mark.slow
def test_fitting_delay_strehl_dynamic():
    """One-frame-late perfect projection in frozen flow: median Strehl 99.6 +- 0.1 % (paper 99.63 %)."""
    env = make_env("coronagraph=none", "ncpa=dynamic", "camera.noise=false")
    strehls = []
    env.reset(seed=0)
    for _ in range(4):
        _, info = env.reset()
        for t in range(150):
            _, _, _, _, info = env.step(info["ncpa_coeffs"])
            if t >= 3:
                strehls.append(info["strehl"])
    assert np.median(strehls) * 100 == pytest.approx(99.6, abs=0.1)


@pytest.mark.parametrize("mode", ["static", "dynamic"])
def test_environment_pickles_mid_episode_and_goes_on_identically(mode):
    """A pickled environment (HCIPy's frozen-flow layer holds a local function: a dynamic screen is
    stored as its seed and frame and replayed) steps on exactly as the original: same frames, noise included."""
    import pickle

    env = make_env("telescope=tiny", "dm.n_modes=5", f"ncpa={mode}")
    env.reset(seed=3)
    for _ in range(3):
        env.step(np.zeros(env.action_space.shape))
    copy = pickle.loads(pickle.dumps(env))
    action = np.full(env.action_space.shape, 1e-8)
    for _ in range(2):
        np.testing.assert_array_equal(env.step(action)[0], copy.step(action)[0])

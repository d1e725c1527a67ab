"""The environments as RL libraries use them (issue 12): normalised spaces, registration,
Gymnasium's seeding conventions, truncation, rendering, and SB3 PPO inside Gymnasium's wrappers."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from po4ncpa_cli import ENV_IDS, make_env

TINY = ["telescope=tiny", "sim.engine=torch", "device=cpu"]
NORMALISED = {"env.spaces": "normalised"}


@pytest.mark.parametrize("history", [{}, {"env.frames": 2, "env.commands": 1}], ids=["one-frame", "paper-state"])
def test_check_env_passes_without_warnings_on_the_normalised_spaces(history):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # Gymnasium's checker warns through warnings.warn
        env = gym.make("po4ncpa/SvcStatic-v0", overrides=TINY, render_mode="rgb_array", **NORMALISED, **history)
        check_env(env.unwrapped)
        env.reset(seed=0)
        env.step(env.action_space.sample())  # through make's PassiveEnvChecker too


def test_every_documented_id_makes_its_system():
    assert set(ENV_IDS) <= set(gym.registry)
    env = gym.make("po4ncpa/VvcDynamic-v0", overrides=TINY)
    assert env.unwrapped.cfg.coronagraph.type == "vvc" and env.unwrapped.cfg.ncpa.mode == "dynamic"
    # Keyword arguments are overrides too; booleans become true/false.
    env = gym.make("po4ncpa/Ncpa-v0", telescope="tiny", **{"camera.noise": False, "dm.n_modes": 6})
    assert env.unwrapped.cfg.camera.noise is False and env.action_space.shape == (6,)
    venv = gym.make_vec("po4ncpa/SvcStatic-v0", num_envs=3, overrides=TINY)
    assert venv.num_envs == 3 and venv.observation_space.shape == (3, 33, 33)


def test_normalised_action_and_observation_follow_their_definition():
    env = make_env(*TINY, "camera.noise=false", "env.spaces=normalised", "env.frames=2", "env.commands=1")
    scale = env.spaces.action_scale_m
    std = scale / 3.0  # env.action_range_std = 3
    # Per-mode NCPA RMS of the tiny system's default screens: tip/tilt far above the high orders.
    assert std[0] > 5 * std[-1] > 0
    c = np.zeros(54)
    c[4] = 0.5 * scale[4]
    obs, info = env.reset(seed=0, options={"ncpa_coeffs": c})
    assert obs["image"].shape == (2, 33, 33) and (obs["commands"] == 0).all()
    np.testing.assert_array_equal(obs["image"][0], obs["image"][1])  # the first frame repeated
    a = np.zeros(54, np.float32)
    a[4] = 0.5
    a[7] = 5.0  # outside [-1, 1]: clipped to 1
    obs2, _, _, _, info = env.step(a)
    np.testing.assert_allclose(info["dm_coeffs"][4], c[4], rtol=1e-6)
    np.testing.assert_allclose(info["dm_coeffs"][7], min(scale[7], 2e-6), rtol=1e-6)
    np.testing.assert_allclose(obs2["commands"], info["dm_coeffs"] / scale, rtol=1e-5)  # K = 1: (54,)
    np.testing.assert_array_equal(obs2["image"][0], obs["image"][1])  # oldest first
    # Mode 4 corrected exactly, mode 7 over-commanded: the image is (frame - reference) / peak * 100.
    ref = env.reference_obs.astype(float)
    expected = 100.0 * (env.sim.last_noiseless[0] + env.sim.camera.offset - ref) / env.optics.offaxis_peak_photons
    np.testing.assert_allclose(obs2["image"][1], expected, atol=1e-4 * np.abs(expected).max())


def test_unseeded_copies_draw_different_screens_and_seed_lists_work():
    sync = gym.vector.SyncVectorEnv([lambda: make_env(*TINY)] * 3)
    _, info = sync.reset()
    assert len({float(x) for x in info["ncpa_coeffs"][:, 0]}) == 3
    venv = gym.make_vec("po4ncpa/SvcStatic-v0", num_envs=3, overrides=TINY)
    _, info = venv.reset()
    assert len({float(x) for x in info["ncpa_coeffs"][:, 0]}) == 3
    # A seed list: sub-environment b plays episodes 0, 1, ... of its own seed, like NcpaEnv(seed=s_b).
    _, info = venv.reset(seed=[5, 5, 6])
    single = make_env(*TINY)
    _, one = single.reset(seed=5)
    close = dict(rtol=1e-5, atol=1e-12)  # the torch engine's float32 projections: 1e-12 m = 0.001 nm
    np.testing.assert_allclose(info["ncpa_coeffs"][0], one["ncpa_coeffs"], **close)
    np.testing.assert_allclose(info["ncpa_coeffs"][1], one["ncpa_coeffs"], **close)
    assert not np.allclose(info["ncpa_coeffs"][2], one["ncpa_coeffs"], **close)
    assert list(info["episode_index"]) == [0, 0, 0]
    with pytest.raises(ValueError, match="expected one int, or a list of 3"):
        venv.reset(seed=[1, 2])


def test_stepping_past_the_truncation_is_refused():
    env = make_env(*TINY, "sim.episode_steps=2", "ncpa=dynamic")
    env.reset(seed=0)
    assert not env.step(np.zeros(54))[3] and env.step(np.zeros(54))[3]
    with pytest.raises(gym.error.ResetNeeded, match="truncated after sim.episode_steps=2"):
        env.step(np.zeros(54))
    from po4ncpa_cli.sim.vector_env import NcpaVectorEnv

    venv = NcpaVectorEnv(env.cfg, num_envs=2, autoreset_mode="Disabled")
    venv.reset(seed=0)
    venv.step(np.zeros((2, 54)))
    venv.step(np.zeros((2, 54)))
    with pytest.raises(gym.error.ResetNeeded, match="autoreset_mode=DISABLED"):
        venv.step(np.zeros((2, 54)))
    venv.reset(options={"reset_mask": np.array([True, True])})
    venv.step(np.zeros((2, 54)))


def test_rgb_render_is_the_log_scaled_frame():
    env = make_env(*TINY, "coronagraph=none", "camera.noise=false", render_mode="rgb_array")
    assert env.render() is None  # nothing observed yet
    env.reset(seed=0, options={"ncpa_coeffs": np.zeros(54)})
    rgb = env.render()
    assert rgb.shape == (33 * 8, 33 * 8, 3) and rgb.dtype == np.uint8
    # No coronagraph, no aberration: the PSF peak (raw contrast 1) is the top of the colour map, at the centre.
    from matplotlib import colormaps

    top = (np.array(colormaps["inferno"](1.0)[:3]) * 255).round()
    np.testing.assert_allclose(rgb[16 * 8 + 4, 16 * 8 + 4], top, atol=2)
    venv = make_env(*TINY, num_envs=2, render_mode="rgb_array")
    venv.reset(seed=0)
    assert len(venv.render()) == 2


def test_sb3_ppo_trains_inside_record_episode_statistics():
    from stable_baselines3 import PPO

    env = gym.make("po4ncpa/SvcStatic-v0", max_episode_steps=16, overrides=["telescope=tiny"], **NORMALISED)
    env = gym.wrappers.RecordEpisodeStatistics(env)
    model = PPO("MlpPolicy", env, n_steps=64, batch_size=32, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=128)
    # 128 steps of 16-step episodes: 8 episodes logged by the wrapper, as SB3's {"r", "l", "t"}.
    episodes = list(model.ep_info_buffer)
    assert len(episodes) == 8 and all(e["l"] == 16 and e["r"] < 0 for e in episodes)


def _episode_length(env, action) -> int:
    """Steps from ``reset`` to the first ``truncated`` (or ``terminated``)."""
    env.reset(seed=0)
    for n in range(1, 1000):
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            return n
    raise AssertionError("no episode end in 1000 steps")


def test_max_episode_steps_is_the_episode_length_in_make_and_make_vec():
    from po4ncpa_cli import ENV_EPISODE_STEPS
    from po4ncpa_cli.config import compose

    # The registered specs state the presets' own length.
    for env_id, preset in ENV_IDS.items():
        assert gym.spec(env_id).max_episode_steps == ENV_EPISODE_STEPS == compose("system", preset).sim.episode_steps
    zero = np.zeros(54, np.float32)
    env = gym.make("po4ncpa/SvcStatic-v0", overrides=["telescope=tiny"])
    assert env.spec.max_episode_steps == ENV_EPISODE_STEPS and _episode_length(env, zero) == ENV_EPISODE_STEPS
    env = gym.make("po4ncpa/SvcStatic-v0", max_episode_steps=30, overrides=["telescope=tiny"])
    assert env.spec.max_episode_steps == 30 and _episode_length(env, zero) == 30
    # make_vec: the vector entry point's sub-environments truncate at max_episode_steps, and its spec says so.
    venv = gym.make_vec("po4ncpa/SvcStatic-v0", num_envs=2, max_episode_steps=7, overrides=["telescope=tiny"])
    assert venv.spec.max_episode_steps == 7
    venv.reset(seed=0)
    ends = [bool(venv.step(np.zeros((2, 54)))[3].all()) for _ in range(7)]
    assert ends == [False] * 6 + [True]
    venv = gym.make_vec("po4ncpa/SvcStatic-v0", num_envs=2, overrides=["telescope=tiny"])
    assert venv.spec.max_episode_steps == venv.unwrapped.episode_steps == ENV_EPISODE_STEPS


def test_the_episode_length_has_one_name_at_the_registry():
    from po4ncpa_cli.errors import ConfigError

    for make in (lambda **kw: gym.make("po4ncpa/SvcStatic-v0", **kw),
                 lambda **kw: gym.make_vec("po4ncpa/SvcStatic-v0", num_envs=2, **kw)):
        with pytest.raises(ConfigError, match=r"sim.episode_steps=16 is refused by gymnasium.make(_vec)?, .*pass "
                                              r"max_episode_steps=16 instead"):
            make(overrides=["telescope=tiny", "sim.episode_steps=16"])
        with pytest.raises(ConfigError, match="sim.episode_steps=5 is refused"):
            make(telescope="tiny", **{"sim.episode_steps": 5})
    with pytest.raises(ConfigError, match=r"max_episode_steps=-1 is not allowed: must be an integer in \[1, 100000\]"):
        gym.make_vec("po4ncpa/SvcStatic-v0", num_envs=2, max_episode_steps=-1, overrides=["telescope=tiny"])
    # The torch engine draws a frozen-flow screen for the registered length: a longer episode is
    # refused at the step it would leave that screen, never continued on another.
    env = gym.make("po4ncpa/SvcDynamic-v0", max_episode_steps=25, overrides=TINY)
    env.reset(seed=0)
    for _ in range(20):
        env.step(np.zeros(54, np.float32))
    with pytest.raises(gym.error.Error, match="step 21: with sim.engine=torch the frozen-flow NCPA screen is drawn "
                                              "for 20 steps; .*max_episode_steps=N"):
        env.step(np.zeros(54, np.float32))


def test_sb3_check_env_has_no_warning_about_the_commands():
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make("po4ncpa/SvcStatic-v0", overrides=TINY, **NORMALISED, **{"env.frames": 2, "env.commands": 3})
    assert env.observation_space["commands"].shape == (3 * 54,)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sb3_check_env(env.unwrapped)
    about_commands = [str(w.message) for w in caught
                      if "commands" in str(w.message) or "unconventional" in str(w.message)]
    assert not about_commands, about_commands
    # Flat, oldest first: the last n_modes entries are the command on the DM during the newest frame.
    obs, _ = env.reset(seed=0)
    assert not obs["commands"].any()
    scale = env.unwrapped.spaces.action_scale_m
    history = []
    for k in range(4):
        a = np.full(54, 0.1 * (k + 1), np.float32)
        obs, *_, info = env.step(a)
        history.append(info["dm_coeffs"] / scale)
    np.testing.assert_allclose(obs["commands"].reshape(3, 54), np.array(history[-3:]), rtol=1e-5)

"""PO4NCPA on the calibrated optical model (``agent.dynamics=optical``, :mod:`po4ncpa_cli.agents.po4ncpa_optical`)."""

from __future__ import annotations

import numpy as np
import pytest
from omegaconf import OmegaConf

from po4ncpa_cli import api
from po4ncpa_cli.agents import AgentSpec, make_agent
from po4ncpa_cli.agents.phase_diversity import PhaseDiversity
from po4ncpa_cli.agents.calibration import frames_to_block_end
from po4ncpa_cli.agents.po4ncpa_optical import OBSERVER_FIXED, block_maps
from po4ncpa_cli.config import ConfigError, compose
from po4ncpa_cli.config.compose import agent_config
from po4ncpa_cli.ncpa.statistics import estimate_mode_std
from po4ncpa_cli.runner import run_episodes
from po4ncpa_cli.sim.simulator import Simulator

#: A tiny VVC system and a small observer (4 nuisance modes, 16 prior screens): seconds per episode.
TINY = ["telescope=tiny", "dm.n_modes=5", "coronagraph=vvc", "agent=po4ncpa_optical",
        "+agent.optical.observer.extra_modes=4", "+agent.optical.observer.prior_screens=16"]
#: The DM of the "system that is not the one on paper" (10 % low, 5 % RMS per mode) behind a nominal model.
GAIN_ERROR = ["dm.gain=0.9", "dm.gain_rms=0.05", "+agent.model_system.dm.gain=1.0", "+agent.model_system.dm.gain_rms=0.0"]


def build(overrides, num_envs=4, seed=0):
    cfg = compose("train", [*TINY, *overrides])
    sim = Simulator(cfg, num_envs=num_envs)
    agent = make_agent(cfg.agent, AgentSpec.from_simulator(sim), seed=seed)
    agent.set_action_scale(estimate_mode_std(sim.optics, sim.ncpa_spec, 16, seed))
    return cfg, sim, agent


def test_the_untrained_policy_commands_what_the_phase_diversity_controller_commands():
    """``W = 0``: the command is the observer's estimate over the (nominal) gain, i.e. the
    phase-diversity controller's with the same model and no prediction, frame after frame on the
    same images (float32 arithmetic in the policy: 1e-5 relative), with no clip but the DM's
    stroke (``agent.max_command=null``), like the phase-diversity controller."""
    cfg, sim, agent = build(["agent.warmup_episodes=0", "agent.explore_std=0", "agent.max_command=null"], num_envs=2)
    pd_cfg = OmegaConf.merge(agent_config("phase_diversity"), cfg.agent.optical.observer, OBSERVER_FIXED)
    pd = PhaseDiversity(AgentSpec.from_simulator(sim), pd_cfg, seed=0)
    for b in range(2):
        sim.reset_one(b, 0, b)
    obs, _, info = sim.observe()
    agent.begin_episode(obs, info)
    pd.begin_episode(obs, info)
    for _ in range(5):
        a, p = agent.act(obs, info), pd.act(obs, info)
        np.testing.assert_allclose(a, p, rtol=1e-5, atol=1e-5 * np.abs(p).max())
        sim.step_dm(a)
        obs, _, info = sim.observe()
    assert np.abs(p).max() > 10e-9  # it did command something


@pytest.mark.parametrize("ncpa", ["static", "dynamic"])
def test_a_finite_max_command_clips_each_mode_at_that_many_action_scale_units(ncpa):
    """``agent.max_command=2``: each mode's command stays within 2 of its action scale (here 3 nm,
    below the estimates), where with ``null`` the same frames give commands beyond it, and so does
    dynamic NCPA with ``optical.stroke_clip_dynamic`` (the preset's), whatever ``max_command``; the
    CNN agent, whose policy can run the DM away, is refused ``null`` in one line."""
    commands = {}
    for clip in ("2", "null"):
        cfg, sim, agent = build(["agent.warmup_episodes=0", "agent.explore_std=0", f"agent.max_command={clip}",
                                 f"ncpa={ncpa}"], num_envs=2)
        assert cfg.agent.optical.stroke_clip_dynamic is True
        agent.set_action_scale(np.full(agent.n_modes, 3e-9))
        for b in range(2):
            sim.reset_one(b, 0, b)
        obs, _, info = sim.observe()
        agent.begin_episode(obs, info)
        commands[clip] = agent.act(obs, info)
    if ncpa == "static":
        assert np.abs(commands["2"]).max() <= 6e-9 * (1 + 1e-6)
    else:
        np.testing.assert_array_equal(commands["2"], commands["null"])
    assert np.abs(commands["null"]).max() > 12e-9
    with pytest.raises(ConfigError, match=r"^agent.max_command=None is not allowed: must be > 0 .*null with agent.dynamics=optical"):
        api.compose("telescope=tiny", "agent=po4ncpa", "agent.max_command=null")


@pytest.mark.slow  # 29 s: a training with calibrations
def test_calibration_recovers_the_dm_gains_from_its_own_episodes_and_survives_a_checkpoint():
    """Behind a nominal model of a DM 10 % low: after 8 warm-up episodes (random commands, all 8 calibrated on) the
    calibration removes at least 80 % of the nominal model's gain error in the median mode (within
    20 % of the nominal error from the truth) and half of it in every mode (defocus, whose first-order image behind
    the VVC vanishes, is the worst: 0.4 here), the bootstrap members differ, the record
    names what was fitted; a new agent loaded from the state acts the same."""
    overrides = [*GAIN_ERROR, "agent.warmup_episodes=8", "agent.optical.calibration_episodes=8", "agent.policy_iters=1",
                 "agent.ensemble_size=2"]
    cfg, sim, agent = build(overrides, num_envs=8)
    agent.explore = True
    res = run_episodes(sim, agent, 0, range(8))
    agent.add_episodes(res["images"], res["commands"])
    losses = agent.update(8)
    truth = sim.optics.dm_gains
    nominal_error = np.abs(1.0 - truth)
    assert nominal_error.min() > 0.02
    ratio = np.abs(agent.gains.mean(0) - truth) / nominal_error
    assert np.median(ratio) <= 0.2 and ratio.max() <= 0.5
    assert np.all(agent.gains.std(0) > 0)
    (record,) = agent.calibrations
    assert record["episode"] == 8 and len(record["dm_gain"]) == 5 and len(record["reduced_chi2"]) == 2
    assert losses["dynamics_loss"] == pytest.approx(np.mean(record["reduced_chi2"]))
    np.testing.assert_allclose(agent.observer.dm_gains, agent.gains.mean(0))

    _, _, again = build(overrides, num_envs=8)
    again.load_state_dict(agent.state_dict())
    np.testing.assert_array_equal(again.gains, agent.gains)
    agent.explore = again.explore = False
    first = run_episodes(sim, agent, 0, [100000], steps=4)
    second = run_episodes(sim, again, 0, [100000], steps=4)
    np.testing.assert_array_equal(first["dm_coeffs"], second["dm_coeffs"])


@pytest.mark.slow  # 18 s: a policy trained through imagination
def test_the_policy_learns_to_predict_a_moving_aberration():
    """Estimates that move at a constant rate per mode (frozen flow, to first order): the policy
    starts as the integrator on the estimate, ``(1 + lag) = 2`` frames of motion behind the NCPA
    of the frame its command acts on; through the optical model it learns to lead by them (the
    weights of a mode sum to 2: median within 0.15, each in 1.5..3) and the imagined loss falls
    by more than half. (The observer without its motion model, whose estimates are the window's
    mean: the motion model's own estimates and prediction are tested in test_phase_diversity.)"""
    _, _, agent = build(["ncpa=dynamic", "agent.h_min=1", "agent.h_max=1", "+agent.optical.observer.prediction=none"])
    assert agent.forward is None and agent.lag == 1
    m = agent.model
    E, T = 8, 20
    rng = np.random.default_rng(0)
    rate = np.zeros((E, 1, m.n_total))
    rate[..., :5] = rng.normal(0.0, 0.01, (E, 1, 5))                       # radians per frame
    estimates = np.arange(T)[None, :, None] * rate
    commands = np.zeros((E, T + 1, 5))
    commands[:, 1:] = estimates[..., :5] / m.phase_per_m                    # the integrator's commands
    agent.replay = {"frames": np.zeros((E, T + 1, m.n_det), np.float32), "commands": commands,
                    "estimates": estimates.astype(np.float32)}
    losses = [agent.policy_step()[0] for _ in range(300)]
    assert np.mean(losses[-20:]) < 0.5 * np.mean(losses[:20])
    lead = agent.policy.weight.detach().sum(1).numpy()
    assert abs(np.median(lead) - 2.0) < 0.15 and np.all((lead > 1.5) & (lead < 3.0))


def test_episodes_it_did_not_run_are_refused_in_one_line():
    _, _, agent = build([])
    with pytest.raises(ValueError, match="add the episodes this agent has just run"):
        agent.add_episodes(np.zeros((1, 21, 33, 33)), np.zeros((1, 21, 5)))


@pytest.mark.slow  # 37 s: two trainings of the optical agent
def test_a_resumed_training_continues_as_if_uninterrupted(tmp_path):
    """12 episodes in one go, and 4 then a resume to 12: the same log (every column but the wall
    times) and the same calibration and policy."""
    from po4ncpa_cli.commands.train import run as train
    from po4ncpa_cli.io.checkpoint import load_checkpoint
    from po4ncpa_cli.io.train_log import read_log_rows

    base = [*TINY, "train.num_envs=4", "agent.warmup_episodes=4", "train.validate_every=0", "train.checkpoint_every=4",
            "train.progress=none", "sim.episode_steps=8", "train.torch_threads=1"]
    train(compose("train", [*base, "train.episodes=12", f"train.run_dir={tmp_path}/full"]))
    train(compose("train", [*base, "train.episodes=4", f"train.run_dir={tmp_path}/part"]))
    train(compose("train", [*base, "train.episodes=12", f"train.run_dir={tmp_path}/part", f"resume={tmp_path}/part"]))
    rows = [read_log_rows(tmp_path / run / "train_log.csv") for run in ("full", "part")]
    timing = {k for k in rows[0][0] if k.endswith("_s")}
    assert [{k: v for k, v in r.items() if k not in timing} for r in rows[0]] == \
           [{k: v for k, v in r.items() if k not in timing} for r in rows[1]]
    states = [load_checkpoint(tmp_path / run / "checkpoints" / "latest.pt")["agent"] for run in ("full", "part")]
    for key in ("gains", "flux"):
        np.testing.assert_array_equal(states[0]["dynamics"][key].numpy(), states[1]["dynamics"][key].numpy())
    np.testing.assert_array_equal(states[0]["policy"]["weight"].numpy(), states[1]["policy"]["weight"].numpy())


def _rotation(n: int, angle_rad: float) -> np.ndarray:
    """A known motion: mode pairs (0, 1), (2, 3), ... rotated by ``angle_rad`` per frame."""
    r = np.eye(n)
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    for i in range(0, n - 1, 2):
        r[i:i + 2, i:i + 2] = [[c, -s], [s, c]]
    return r


@pytest.mark.parametrize("window", [1, 3])
def test_the_calibrations_block_maps_move_the_last_frames_aberration_back_by_the_motion_model(window):
    """A motion ``F`` (a rotation of mode pairs): the observer's backward maps of its window are
    ``F^-j``; the calibration's maps for a block of 6 frames are ``F^-5, ..., F^-1, I`` whether the
    block is longer than the window (window 3: ``B_2 B_1^3``) or the window is one frame
    (``B_1 = F^-1``). Exact up to round-off (1e-12)."""
    forward = _rotation(6, 0.3)
    inverse = np.linalg.inv(forward)
    backward = np.stack([np.linalg.matrix_power(inverse, j) for j in range(window)][::-1])    # oldest first
    maps = block_maps(backward, forward, 6)
    expected = np.stack([np.linalg.matrix_power(inverse, j) for j in range(6)][::-1])
    assert maps.shape == (6, 6, 6)
    np.testing.assert_allclose(maps, expected, atol=1e-12)


def test_a_short_last_block_ends_at_the_episodes_last_frame():
    """Blocks of 4 over 21 frames (a training episode): five full blocks and one of a single frame,
    which is its own block's last frame (distance 0, the identity map), not the oldest of a
    block that would end after the episode."""
    d = frames_to_block_end(21, 4)
    assert d.tolist() == [3, 2, 1, 0] * 5 + [0]
    assert frames_to_block_end(6, 4).tolist() == [3, 2, 1, 0, 1, 0]
    assert frames_to_block_end(8, 8).tolist() == list(range(7, -1, -1))

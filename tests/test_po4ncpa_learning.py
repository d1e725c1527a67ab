"""PO4NCPA learns: trained for a small budget it beats open loop by a clear margin.

The fast tests train through ``po4ncpa train`` (``po4ncpa_cli.commands.train.run``) on a tiny system (48 px
pupil, 5 modes, no photon noise), reloads the final policy from its checkpoint and compares it
with open loop on 16 unseen seeded screens; an untrained agent on the same screens is no better
than open loop, so the margin is learnt. About 100 s of CPU (one thread): 64 episodes, after which
PO4NCPA's residual is 0.53 of open loop's (0.50 after 96).
"""

from __future__ import annotations

import pytest
import torch

from po4ncpa_cli.commands import train
from po4ncpa_cli.agents import AgentSpec, make_agent
from po4ncpa_cli.runner import run_episodes, summarize
from po4ncpa_cli.tools.bench_learning import evaluate_run
from po4ncpa_cli.config import compose
from po4ncpa_cli.sim.simulator import Simulator

TINY = ["agent=po4ncpa", "telescope=tiny", "dm.n_modes=5", "camera.noise=false", "sim.engine=torch", "device=cpu", "train.num_envs=8",
        "train.progress=none", "train.torch_threads=1", "train.keep_episode_files=0",
        "agent.network.channels=[4,8]", "agent.network.hidden=32", "agent.action_scale_screens=16",
        "agent.warmup_episodes=16"]


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


def _learning_run(tmp_path, overrides, episodes, eval_episodes=16):
    cfg = compose("train", TINY + [f"train.episodes={episodes}", f"train.run_dir={tmp_path / 'run'}", *overrides])
    run_dir = train.run(cfg)
    result = evaluate_run(run_dir, eval_episodes, seed=1000, num_envs=8)
    # The same agent untrained, on the same screens and noise: the margin must be learnt.
    sim = Simulator(cfg, num_envs=8)
    fresh = make_agent(cfg.agent, AgentSpec.from_simulator(sim), device="cpu", seed=int(cfg.seed))
    from po4ncpa_cli.ncpa.statistics import estimate_mode_std

    fresh.set_action_scale(estimate_mode_std(sim.optics, sim.ncpa_spec, 16, int(cfg.seed)))
    untrained = summarize(run_episodes(sim, fresh, 1000, range(eval_episodes), keep_images=False))
    return result, untrained


@pytest.mark.slow  # 49 s: a training of the CNN agent to its first win
def test_po4ncpa_learns_to_beat_open_loop_on_a_tiny_system(tmp_path):
    result, untrained = _learning_run(tmp_path, [], episodes=64)
    rms = {k: v["residual_rms_nm"] for k, v in result["controllers"].items()}
    assert rms["fitting"] < rms["open_loop"]
    assert untrained["residual_rms_nm"] > 0.95 * rms["open_loop"], "an untrained policy should hold the DM near flat"
    assert rms["po4ncpa"] < 0.7 * rms["open_loop"], f"po4ncpa {rms['po4ncpa']:.0f} nm vs open loop {rms['open_loop']:.0f} nm"
    assert result["controllers"]["po4ncpa"]["strehl"] > result["controllers"]["open_loop"]["strehl"]


@pytest.mark.slow
def test_po4ncpa_learns_with_noise_and_more_modes(tmp_path):
    result, untrained = _learning_run(tmp_path, ["dm.n_modes=14", "camera.noise=true", "agent.network.channels=[8,16]",
                                                 "agent.network.hidden=64", "agent.warmup_episodes=40"], episodes=320)
    rms = {k: v["residual_rms_nm"] for k, v in result["controllers"].items()}
    assert untrained["residual_rms_nm"] > 0.95 * rms["open_loop"]
    assert rms["po4ncpa"] < 0.6 * rms["open_loop"], f"po4ncpa {rms['po4ncpa']:.0f} nm vs open loop {rms['open_loop']:.0f} nm"


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="not learnt yet: after 96 episodes the even-mode residual is 225 nm against "
                   "open loop's 187 nm (docs/learning.md, 'What limits it')")
def test_vvc_agent_lifts_the_sign_of_even_modes_on_a_tiny_system(tmp_path):
    """Behind the vector vortex a single image does not tell the sign of an even mode (defocus,
    astigmatism: Noll 4-6 of the 5 modes here); the agent must learn it from the change between
    two frames under a known command change. Its even-mode residual must end well below open
    loop's, not only its tip/tilt."""
    result, _ = _learning_run(tmp_path, ["coronagraph=vvc"], episodes=96)
    po4, ol = result["controllers"]["po4ncpa"], result["controllers"]["open_loop"]
    assert po4["even_rms_nm"] < 0.6 * ol["even_rms_nm"], f"even modes: po4ncpa {po4['even_rms_nm']:.0f} nm, " \
        f"open loop {ol['even_rms_nm']:.0f} nm"
    assert po4["tip_tilt_rms_nm"] < ol["tip_tilt_rms_nm"]


@pytest.mark.slow
def test_dark_hole_agent_darkens_its_region_below_open_loop(tmp_path):
    """reward=dark_hole: the environment's reward and the policy's loss are the mean raw contrast
    in a half annulus (2-5 lambda/D, +x side); trained for a small budget, the agent's mean
    contrast there ends well below open loop's on unseen screens (issue 14)."""
    from po4ncpa_cli.commands.evaluate import evaluate_run as evaluate

    hole = ["reward=dark_hole", "reward.region=half_annulus", "coronagraph=svc"]
    cfg = compose("train", TINY + hole + ["train.episodes=64", f"train.run_dir={tmp_path / 'run'}"])
    run_dir = train.run(cfg)
    _, summary = evaluate(run_dir, ["eval.static.episodes=16", "evaluate.batch_episodes=8", "evaluate.report=false",
                                    "evaluate.controllers=[agent,open_loop,fitting]"], log=lambda *a: None)
    hole = {k: v["dark_hole_contrast"] for k, v in summary["controllers"].items()}
    # With 5 modes the best the DM can do (fitting) is 0.74 of open loop's contrast there; the
    # agent must win at least half of that margin (measured: 97 % of it, 4.85e-4 against open
    # loop's 6.48e-4 and fitting's 4.81e-4).
    assert hole["fitting"] < 0.9 * hole["open_loop"]
    assert hole["open_loop"] - hole["po4ncpa"] > 0.5 * (hole["open_loop"] - hole["fitting"]), hole

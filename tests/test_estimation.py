"""The learned estimator (estimation/learned.py) and its use as the start of the phase-diversity fit.

Physics and mechanism: a network trained on a tiny VVC system's optical model recovers known
coefficients (with a frame before and its known DM change: the even modes' sign); the fit started
from an estimate inside its basin converges from an aberration the fit alone, started from zero,
does not find; a received estimator file is data (refused in one line when it is not one).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from po4ncpa_cli.agents import AgentSpec
from po4ncpa_cli.agents.phase_diversity import PhaseDiversity
from po4ncpa_cli.config import compose
from po4ncpa_cli.config.compose import agent_config
from po4ncpa_cli.estimation.learned import EstimatorSettings, LearnedEstimator
from po4ncpa_cli.estimation.training import training_set
from po4ncpa_cli.runner import run_controllers
from po4ncpa_cli.sim.simulator import Simulator
from po4ncpa_cli.tools.train_estimator import build_and_train

#: A tiny VVC with 9 DM modes and no nuisance modes: the network's problem, small.
TINY = ("telescope=tiny", "coronagraph=vvc", "dm.n_modes=9", "sim.engine=torch")


@pytest.fixture(scope="module")
def tiny_estimator():
    cfg = compose("estimator", [*TINY, "estimator.extra_modes=0", "estimator.samples=3000",
                                "estimator.validation_samples=400", "estimator.epochs=15",
                                "estimator.hidden=128", "estimator.magnitude_offset=[0,0]",
                                "estimator.r0_range_m=[30,95]", "estimator.converged_share=0.0",
                                "estimator.no_previous_share=0.0"],
                  extra_checks=EstimatorSettings.checks("estimator"))
    return build_and_train(cfg, log=lambda line: None), cfg


@pytest.fixture(scope="module")
def small_estimator():
    """An estimator trained in seconds (128 samples, 2 epochs): a valid file, not a good network."""
    cfg = compose("estimator", [*TINY, "estimator.extra_modes=0", "estimator.samples=128",
                                "estimator.validation_samples=16", "estimator.epochs=2", "estimator.hidden=32",
                                "estimator.prior_screens=4"],
                  extra_checks=EstimatorSettings.checks("estimator"))
    return build_and_train(cfg, log=lambda line: None), cfg


@pytest.mark.slow  # 34 s: a training of 3000 samples x 15 epochs
def test_network_recovers_known_coefficients(tiny_estimator, tmp_path):
    """On held-out samples of its own law (aberrations up to the model's r0 / 3 = 1.5 its RMS, a
    frame before with a known DM change), the estimate's relative RMS error is below 0.35: well
    inside the fit's basin (the fit alone converges from zero at the nominal amplitude, docs), and
    far from 1, the error of the zero estimate; with the sign of the even modes (a network that
    cannot tell it has at least the even modes' share of the error, ~0.5 here)."""
    est, cfg = tiny_estimator
    err = est.meta["curves"][-1]["validation"]["with_previous"]
    assert err < 0.35, est.meta["curves"][-1]
    # the file round trip gives the same estimates
    path = tmp_path / "tiny.pt"
    est.save(path)
    again = LearnedEstimator.load(path)
    model_rng = np.random.default_rng(5)
    from po4ncpa_cli.optics.model import OpticalModel
    from po4ncpa_cli.optics.system import OpticalSystem

    model = OpticalModel(OpticalSystem.from_config(cfg), n_extra=0)
    again.check_model(model)
    sigma = np.asarray(est.meta["sigma"])
    data = training_set(model, sigma, EstimatorSettings.from_config(cfg.estimator), 8, 95.0, model_rng)
    args = (data["image"], data["previous"], data["change"], data["present"])
    assert torch.equal(est.residual(*args), again.residual(*args))


def _final_residuals(agent_class, acfg, steps: int = 10):
    """``(final residual, aberration)`` RMS [rad] over the DM's modes of 4 static episodes at four
    times the nominal NCPA amplitude (1800 nm, all modes), the controller ``agent_class(spec, acfg)``."""
    cfg = compose("train", [*TINY, "device=cpu", "ncpa.target_rms_nm=1800"])
    sim = Simulator(cfg, num_envs=4)
    agent = agent_class(AgentSpec.from_simulator(sim), acfg, seed=0)
    res = run_controllers(sim, {"pd": agent}, 11, list(range(4)), steps, keep_images=False)["pd"]
    rms = lambda c: np.sqrt(np.sum((c * agent.model.phase_per_m) ** 2, axis=-1))  # noqa: E731
    return rms(res["ncpa_coeffs"][:, -1] - res["dm_coeffs"][:, -1]), rms(res["ncpa_coeffs"][:, 0])


class _NearTruth:
    """An estimator (the interface of po4ncpa_cli.estimation) whose estimate is 0.8 times the
    frame's true NCPA ``(B, n)`` radians (a 20 % error): a start inside the fit's basin, the role
    of a trained network."""

    def __init__(self, truth_rad: np.ndarray):
        self.truth = truth_rad

    def reset(self):
        pass

    def update(self, frame, dm_shape):
        self.twin = torch.as_tensor(self.truth, dtype=torch.float64) * 0.8
        return self.twin


class _StartedNearTruth(PhaseDiversity):
    """The phase-diversity controller holding :class:`_NearTruth` as its learned estimator (the
    truth read from the privileged ``info``: a test of the fit's mechanism, not a controller)."""

    def act(self, obs, info):
        truth = np.zeros((len(obs), self.model.n_total))
        truth[:, :self.model.n_commanded] = np.asarray(info["ncpa_coeffs"]) * self.model.phase_per_m
        self.estimator.learned = _NearTruth(truth)
        return super().act(obs, info)


def test_a_start_in_the_basin_converges_where_the_fit_alone_does_not():
    """The mechanism of the hybrid: at 4 times the nominal amplitude (~1 rad RMS on the 9 DM modes)
    the fit from its own starts runs away (in most episodes it ends worse than open loop); with
    two more starts inside the basin (the learned estimate's role) the start of lowest cost wins
    and every episode ends below 0.3 of its aberration (measured 0.07-0.25: what is left is the
    aberration beyond the 19 modelled modes, which biases the fit at this amplitude)."""
    acfg = agent_config("phase_diversity")
    acfg.extra_modes, acfg.prior_screens, acfg.restart_chi2, acfg.estimator_use = 10, 16, 0.0, "start"
    acfg.guard_frames = 0
    alone, aberration = _final_residuals(PhaseDiversity, acfg)
    assert np.sum(alone > aberration) >= 2, alone / aberration
    hybrid, aberration = _final_residuals(_StartedNearTruth, acfg)
    assert np.all(hybrid < 0.3 * aberration), hybrid / aberration


def _longest_run_worse_than_open_loop(guard_frames: int, steps: int = 16) -> tuple[int, int]:
    """``(longest run of frames, guard firings)``: over the runaway episodes above, the longest run
    of consecutive frames whose residual RMS exceeds the episode's first frame's (open loop, DM flat)."""
    acfg = agent_config("phase_diversity")
    acfg.extra_modes, acfg.prior_screens, acfg.restart_chi2, acfg.guard_frames = 10, 16, 0.0, guard_frames
    cfg = compose("train", [*TINY, "device=cpu", "ncpa.target_rms_nm=1800"])
    sim = Simulator(cfg, num_envs=4)
    agent = PhaseDiversity(AgentSpec.from_simulator(sim), acfg, seed=0)
    res = run_controllers(sim, {"pd": agent}, 11, list(range(4)), steps, keep_images=False)["pd"]
    worse = res["residual_rms"] > res["residual_rms"][:, :1]
    longest = 0
    for row in worse:
        run = 0
        for w in row:
            run = run + 1 if w else 0
            longest = max(longest, run)
    return longest, agent.estimator.guards


def test_the_guard_sends_a_lost_fit_back_to_open_loop():
    """The guard (3 frames brighter than the first in a row: the DM goes flat) on the runaway fits
    above: no run of frames worse than open loop lasts beyond the 3 frames and the one the flat
    command takes to act (the brightness it reads and the residual RMS agree here); without it,
    a run lasts longer."""
    guarded, fired = _longest_run_worse_than_open_loop(3)
    assert fired > 0 and guarded <= 4, (guarded, fired)
    unguarded, _ = _longest_run_worse_than_open_loop(0)
    assert unguarded > 4, unguarded


@pytest.mark.parametrize("use", ["lead", "alone", "start"])
def test_evaluate_with_a_learned_estimator(tmp_outputs, small_estimator, use):
    """``po4ncpa evaluate run=none agent=phase_diversity agent.estimator=<file>``: the user's path,
    each use of the estimator; the summary records the file and its use."""
    from po4ncpa_cli.commands import evaluate as ev

    est, _ = small_estimator
    path = tmp_outputs / "tiny.pt"
    est.save(path)
    overrides = [*TINY, "eval.static.episodes=2", "eval.static.steps=6", "eval.static.discard=2",
                 "agent=phase_diversity", "agent.extra_modes=0", "agent.prior_screens=4", f"agent.estimator={path}",
                 f"agent.estimator_use={use}", "evaluate.report=false", "evaluate.controllers=[agent,open_loop]"]
    _, summary = ev.evaluate_run("none", overrides, log=lambda *a: None)
    assert summary["config"]["agent"]["estimator"] == str(path)
    assert summary["config"]["agent"]["estimator_use"] == use
    assert np.isfinite(summary["controllers"]["phase_diversity"]["strehl_percent"])


def test_one_seed_fixes_the_trained_estimator():
    """Two trainings with the same seed give the same weights; another seed, other weights."""
    def train(seed: int):
        cfg = compose("estimator", [*TINY, f"seed={seed}", "estimator.extra_modes=0", "estimator.samples=128",
                                    "estimator.validation_samples=16", "estimator.epochs=2", "estimator.hidden=32",
                                    "estimator.prior_screens=4"],
                      extra_checks=EstimatorSettings.checks("estimator"))
        return build_and_train(cfg, log=lambda line: None).net.state_dict()

    a, b, c = train(3), train(3), train(4)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)

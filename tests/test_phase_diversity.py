"""The optical model (optics/model.py) and the phase-diversity controller (agents/phase_diversity.py).

Physics: the model's images are the simulator's noise-free images of the same residual (same
operators, so to float rounding: 1e-6 of the off-axis peak is ~10 times complex64's rounding on
the brightest pixel), its Jacobian is the derivative of its images (central differences in
complex128), and the frozen-response Jacobian is exact at zero residual. Mechanism: behind a
symmetric VVC one frame cannot tell an even mode's sign, two frames with known DM changes can.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from po4ncpa_cli.agents import AgentSpec, make_agent
from po4ncpa_cli.config import compose
from po4ncpa_cli.config.compose import agent_config
from po4ncpa_cli.errors import ConfigError
from po4ncpa_cli.metrics import mode_classes
from po4ncpa_cli.optics.model import OpticalModel
from po4ncpa_cli.runner import run_controllers
from po4ncpa_cli.sim.simulator import Simulator

from .conftest import cached_optics

TINY = ("telescope=tiny",)
#: A symmetric system: tiny ELT pupil without the crane arm, symmetric Lyot stop (the default).
SYMMETRIC = ("telescope=tiny", "telescope.crane_arm=false")


def _residuals(model: OpticalModel, n: int, rms_rad: float, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    c = rng.standard_normal((n, model.n_total))
    return torch.as_tensor(c / np.sqrt(model.n_total) * rms_rad)


@pytest.mark.parametrize("coronagraph", ["svc", "vvc", "none"])
def test_model_images_equal_the_simulators(coronagraph):
    """Residuals of 0.3 rad RMS (Strehl ~0.9) over the DM's modes and 10 nuisance modes."""
    optics = cached_optics(*TINY, f"coronagraph={coronagraph}")
    model = OpticalModel(optics, n_extra=10)
    c = _residuals(model, 4, 0.3)
    opd_m = (c.numpy() / model.phase_per_m) @ model.modes                       # (4, npix) metres
    sim_images = model.engine.science_images(opd_m)                            # the simulator's engine, photons
    mine = model.images(c).numpy().reshape(sim_images.shape) * model.peak_photons
    assert np.max(np.abs(mine - sim_images)) < 1e-6 * model.peak_photons
    # ... and the HCIPy reference to its stated low-rank accuracy (2 rank_rtol of the PSF peak)
    ref = optics.engine.science_images(opd_m[:1])
    assert np.max(np.abs(mine[:1] - ref)) < 4e-5 * optics.reference_psf.max()


def test_model_jacobian_equals_finite_differences():
    optics = cached_optics(*TINY, "coronagraph=vvc", "dm.n_modes=9")
    model = OpticalModel(optics, n_extra=3, dtype=torch.complex128)
    c = _residuals(model, 2, 0.4, seed=1)
    J = model.jacobian(c).numpy()                                               # (2, 12, n_det)
    h = 1e-5
    fd = np.stack([(model.images(c + h * e).numpy() - model.images(c - h * e).numpy()) / (2 * h)
                   for e in torch.eye(model.n_total, dtype=torch.float64)], axis=1)
    assert np.max(np.abs(J - fd)) < 1e-6 * np.max(np.abs(fd))
    # The frozen-response (Gauss-Newton) Jacobian: exact at zero residual, first-order off it.
    zero = torch.zeros_like(c)
    np.testing.assert_allclose(model.jacobian_frozen(model.fields(zero)).numpy(), model.jacobian(zero).numpy(),
                               atol=1e-9 * np.max(np.abs(fd)))
    small = model.jacobian_frozen(model.fields(c)).numpy()
    assert 1e-3 < np.max(np.abs(small - J)) / np.max(np.abs(J)) < 0.5


def test_linear_field_model_is_first_order():
    """The linear model's field error is second order in the residual (exp(i phi) - 1 - i phi =
    -phi^2 / 2 + ...): halving the residual divides it by 4 (to the third-order term, ~10 % at
    0.2 rad RMS)."""
    optics = cached_optics(*TINY, "coronagraph=vvc")
    exact = OpticalModel(optics, dtype=torch.complex128)
    linear = OpticalModel(optics, field="linear", dtype=torch.complex128)
    c = _residuals(exact, 3, 0.2, seed=2)
    err = [float(torch.max(torch.abs(exact.fields(a * c) - linear.fields(a * c)))) for a in (1.0, 0.5)]
    assert 3.6 < err[0] / err[1] < 4.4


def _run(window: int, episodes: int = 4, steps: int = 12, extra=(), agent=()):
    cfg = compose("train", [*SYMMETRIC, "coronagraph=vvc", "sim.engine=torch", "device=cpu", *extra])
    sim = Simulator(cfg, num_envs=2 * episodes)
    acfg = agent_config("phase_diversity")
    acfg.window, acfg.extra_modes, acfg.prior_screens = window, 10, 16
    for key, value in agent:
        acfg[key] = value
    spec = AgentSpec.from_simulator(sim)
    ctrls = {"pd": make_agent(acfg, spec, seed=0), "open_loop": make_agent(agent_config("open_loop"), spec)}
    res = run_controllers(sim, ctrls, 7, list(range(episodes)), steps, keep_images=False)
    even = mode_classes(sim.optics.noll_indices) == "even"
    out = {}
    for name, r in res.items():
        e = (r["ncpa_coeffs"] - r["dm_coeffs"])[:, -4:][..., even]              # the last 4 frames
        out[name] = float(np.sqrt(np.mean(np.sum(e ** 2, axis=-1))))
    return out


def test_two_frames_tell_the_even_sign_one_does_not():
    """The mechanism: with the DM's known command changes as diversity (window 3), the even-mode
    residual ends below open loop's; from one frame at a time (window 1) it does not."""
    seq = _run(window=3)
    single = _run(window=1)
    assert seq["pd"] < 0.5 * seq["open_loop"]
    assert single["pd"] > single["open_loop"]
    # One frame at a time, but the frames that left the window kept as linearised information
    # (agent.history): the diversity of the past commands is then in the prior, and the sign is found.
    recursive = _run(window=1, agent=[("history", True)])
    assert recursive["pd"] < 0.5 * recursive["open_loop"]


def test_probe_is_on_the_even_modes_only():
    cfg = compose("train", [*TINY, "coronagraph=vvc", "sim.engine=torch", "device=cpu", "dm.n_modes=14"])
    sim = Simulator(cfg, num_envs=1)
    acfg = agent_config("phase_diversity")
    acfg.extra_modes, acfg.prior_screens, acfg.probe_nm = 0, 4, 20.0
    pd = make_agent(acfg, AgentSpec.from_simulator(sim))
    even = mode_classes(sim.optics.noll_indices) == "even"
    assert np.all(pd.probe[~even] == 0)
    assert np.sqrt(np.sum(pd.probe ** 2)) == pytest.approx(20e-9)


def test_model_system_overrides_and_their_errors():
    cfg = compose("train", [*TINY, "coronagraph=vvc", "sim.engine=torch", "device=cpu", "dm.gain=0.9"])
    sim = Simulator(cfg, num_envs=1)
    spec = AgentSpec.from_simulator(sim)
    acfg = agent_config("phase_diversity")
    acfg.extra_modes, acfg.prior_screens = 0, 4
    assert np.allclose(make_agent(acfg, spec).estimator.dm_gains, 0.9)       # the model is the simulated system ...
    acfg.model_system = {"dm": {"gain": 1.0}}
    assert np.allclose(make_agent(acfg, spec).estimator.dm_gains, 1.0)       # ... unless told otherwise
    acfg.model_system = {"seed": 3}
    with pytest.raises(ConfigError, match="agent.model_system.seed is not allowed"):
        make_agent(acfg, spec)
    acfg.model_system = {"dm": {"gian": 1.0}}
    with pytest.raises(ConfigError, match="agent.model_system.dm.gian is not a key of the system"):
        make_agent(acfg, spec)
    acfg.model_system = {"dm": {"n_modes": 10}}
    with pytest.raises(ConfigError, match="the model has 10 modes"):
        make_agent(acfg, spec)


def test_evaluate_without_a_run(tmp_outputs):
    """``po4ncpa evaluate run=none``: the untrained controllers on the composed system, with the
    report naming the model-based controller; agent=phase_diversity with a wrong model on purpose."""
    from po4ncpa_cli.commands import evaluate as ev

    quick = ["telescope=tiny", "coronagraph=vvc", "eval.static.episodes=2", "eval.static.steps=6", "eval.static.discard=2"]
    eval_dir, summary = ev.evaluate_run("none", quick, log=lambda *a: None)
    assert summary["run"] is None
    assert summary["controller_order"] == ["phase_diversity", "open_loop", "fitting", "fitting_delay"]
    assert eval_dir.resolve().parent == tmp_outputs / "outputs" / "evaluate" / "vvc_static"
    report = (eval_dir / "report.md").read_text()
    assert "the controllers that need no training" in report and "uses a model of the optics" in report
    assert json.loads((eval_dir / "summary.json").read_text())["agent"] == "po4ncpa"
    _, summary = ev.evaluate_run("none", [*quick, "agent=phase_diversity", "agent.extra_modes=4", "agent.prior_screens=4",
                                          "dm.gain=0.9", "+agent.model_system.dm.gain=1.0", "evaluate.report=false"],
                                 log=lambda *a: None)
    assert summary["controller_order"][0] == "phase_diversity"
    assert summary["config"]["agent"]["model_system"] == {"dm": {"gain": 1.0}}


def test_motion_model_predicts_the_next_frame_on_the_torch_engine():
    """The NCPA's motion model (ncpa/statistics.estimate_motion), fitted on HCIPy frozen-flow
    sequences of its own stream, predicts the torch engine's next frame (other screens, the
    simulator's NCPA with the DM flat) to a fraction of the one-frame change, and its backward
    map the previous frame: a frozen-flow screen moves by a known shift, so its modal coefficients
    follow a linear map. The full-size system measures 13 nm against a 58 nm change (0.23); the
    tiny one's pupil is coarser. A map of the wrong direction gives ~2 times the change."""
    from po4ncpa_cli.config.sections import section
    from po4ncpa_cli.ncpa.screens import STREAM_MOTION
    from po4ncpa_cli.ncpa.statistics import estimate_motion

    cfg = compose("train", [*TINY, "coronagraph=vvc", "ncpa=dynamic", "sim.engine=torch", "device=cpu",
                            "sim.episode_steps=40"])
    sim = Simulator(cfg, num_envs=2)
    forward, backward, process = estimate_motion(sim.optics, section(cfg, "ncpa"), sim.optics.modes, 0,
                                                 STREAM_MOTION, 4, 100, 1)
    spec = AgentSpec.from_simulator(sim)
    res = run_controllers(sim, {"open_loop": make_agent(agent_config("open_loop"), spec)}, 5, [0, 1], 30,
                          keep_images=False)
    phi = res["open_loop"]["ncpa_coeffs"].transpose(1, 0, 2)                     # (T, B, n) metres
    rms = lambda e: float(np.sqrt(np.mean(np.sum(e ** 2, axis=-1))))  # noqa: E731
    change = rms(phi[1:] - phi[:-1])
    assert rms(phi[1:] - phi[:-1] @ forward.T) < 0.5 * change
    assert rms(phi[:-1] - phi[1:] @ backward[1].T) < 0.5 * change
    # the process covariance is the forward map's one-frame error on its own sequences: below the change
    assert np.sqrt(np.trace(process)) < 0.5 * change


@pytest.mark.slow  # 13 s: closed loops of 30 frames, three ways
def test_the_motion_model_follows_frozen_flow():
    """Closed loop on dynamic NCPA (tiny VVC, the default noise, 30 frames, the last 15 kept): with
    the motion model (`prediction: auto` -> `motion`, `history: auto` -> true) the residual is
    within 30 % of fitting + delay's (an oracle one frame late), where the window's frames fitted
    as one NCPA with no prediction leave twice as much as the motion model does (measured 62, 178
    and 53 nm). (On the full system the motion model beats fitting + delay, 30.9 against 53.0 nm
    behind the VVC, docs/phase-diversity.md; on the tiny pupil, 48 pixels across, with 10 nuisance
    modes, less of the shift is captured.)"""
    def residual(agent=()):
        steps = 30
        cfg = compose("train", [*SYMMETRIC, "coronagraph=vvc", "ncpa=dynamic", "sim.engine=torch", "device=cpu",
                                f"sim.episode_steps={steps}"])
        sim = Simulator(cfg, num_envs=4)
        acfg = agent_config("phase_diversity")
        acfg.extra_modes, acfg.prior_screens = 10, 16
        for key, value in agent:
            acfg[key] = value
        spec = AgentSpec.from_simulator(sim)
        ctrls = {"pd": make_agent(acfg, spec, seed=0), "fitting_delay": make_agent(agent_config("fitting_delay"), spec)}
        res = run_controllers(sim, ctrls, 7, [0, 1], steps, keep_images=False)
        return {name: float(np.sqrt(np.mean(np.sum((r["ncpa_coeffs"] - r["dm_coeffs"])[:, -15:] ** 2, axis=-1))))
                for name, r in res.items()}

    motion = residual()
    static_window = residual([("prediction", "none"), ("history", False)])
    assert motion["pd"] < 1.3 * motion["fitting_delay"]
    assert static_window["pd"] > 2 * motion["pd"]


def test_motion_model_maps_are_ordered_as_the_window_and_move_the_prior():
    """The window's maps are oldest first (``backward[k]`` maps the newest frame's NCPA to frame
    ``k`` of ``K``: the newest is the identity) and one frame of history is the Kalman filter's
    prediction step, computed here by hand: mean ``F mu``, covariance ``F Lam^-1 F^T + Q``."""
    from po4ncpa_cli.config.sections import section
    from po4ncpa_cli.ncpa.screens import STREAM_MOTION
    from po4ncpa_cli.ncpa.statistics import estimate_motion

    cfg = compose("train", [*TINY, "coronagraph=vvc", "ncpa=dynamic", "sim.engine=torch", "device=cpu"])
    sim = Simulator(cfg, num_envs=1)
    acfg = agent_config("phase_diversity")
    acfg.extra_modes, acfg.prior_screens, acfg.motion_frames = 4, 8, 50
    pd = make_agent(acfg, AgentSpec.from_simulator(sim), seed=3).estimator
    assert pd.prediction == "motion" and pd.history
    forward, backward, process = estimate_motion(sim.optics, section(cfg, "ncpa"), pd.model.modes, 3, STREAM_MOTION,
                                                 int(acfg.motion_sequences), 50, pd.window - 1)
    np.testing.assert_allclose(pd.backward[-1].numpy(), np.eye(pd.model.n_total))
    np.testing.assert_allclose(pd.backward[0].numpy(), backward[pd.window - 1])
    np.testing.assert_allclose(pd.forward.numpy(), forward)
    rng = np.random.default_rng(0)
    n = pd.model.n_total
    mu = torch.as_tensor(rng.standard_normal((1, n)), dtype=torch.float64)
    a = rng.standard_normal((n, n))
    Lam = torch.as_tensor(a @ a.T + n * np.eye(n), dtype=torch.float64)[None]
    pd.old = (mu, Lam)
    pd._propagate()
    F = forward
    Q = process * pd.model.phase_per_m ** 2
    cov = F @ np.linalg.inv(Lam[0].numpy()) @ F.T + Q
    np.testing.assert_allclose(pd.old[0][0].numpy(), F @ mu[0].numpy(), rtol=1e-10)
    np.testing.assert_allclose(np.linalg.inv(pd.old[1][0].numpy()), cov, rtol=1e-6, atol=1e-12 * np.abs(cov).max())

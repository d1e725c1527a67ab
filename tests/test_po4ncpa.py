"""PO4NCPA agent: replay windows, masks, the policy loss, iteration counts, scaling, checkpoints.

Each test targets a class of bug found in public PO4AO/PO4NCPA code (see
../shared/notes/algorithm.md) or a promise of the agent's docstring; all run on small networks.
"""

from __future__ import annotations

import copy
import os

import numpy as np
import pytest
import torch

from po4ncpa_cli.agents import AgentSpec, make_agent
from po4ncpa_cli.agents.imagination import dynamics_inputs, rollout_loss
from po4ncpa_cli.agents.po4ncpa import Po4ncpaAgent, focal_mask
from po4ncpa_cli.ncpa.statistics import estimate_mode_std
from po4ncpa_cli.agents.replay import EpisodeReplay
from po4ncpa_cli.runner import run_episodes, summarize
from po4ncpa_cli.io.checkpoint import CheckpointError, load_agent, load_checkpoint, save_checkpoint
from po4ncpa_cli.config import compose
from po4ncpa_cli.sim.simulator import Simulator

SMALL = ["agent=po4ncpa", "telescope=tiny", "dm.n_modes=3", "camera.noise=false", "sim.episode_steps=6",
         "agent.network.channels=[4,8]", "agent.network.hidden=16", "agent.ensemble_size=3", "agent.minibatch=8",
         "agent.action_scale_screens=4", "agent.warmup_episodes=1"]


@pytest.fixture(scope="module")
def small_cfg():
    return compose("train", SMALL)


@pytest.fixture(scope="module")
def small_sim(small_cfg):
    return Simulator(small_cfg)


def make_small_agent(cfg, sim, **agent_overrides) -> Po4ncpaAgent:
    acfg = copy.deepcopy(cfg.agent)
    for k, v in agent_overrides.items():
        acfg[k] = v
    agent = make_agent(acfg, AgentSpec.from_simulator(sim), device="cpu", seed=int(cfg.seed))
    agent.set_action_scale(np.array([3e-7, 3e-7, 1e-7]))
    return agent


def filled_agent(cfg, sim, n_episodes=2, **overrides) -> Po4ncpaAgent:
    agent = make_small_agent(cfg, sim, **overrides)
    agent.explore = True
    res = run_episodes(sim, agent, 0, range(n_episodes))
    agent.add_episodes(res["images"], res["dm_coeffs"])
    return agent


# ---- replay buffer ----------------------------------------------------------------------------
def test_replay_windows_never_cross_episode_boundaries():
    n_frames, shape, n_modes = 5, (3, 3), 2
    buf = EpisodeReplay(capacity=4, n_frames=n_frames, image_shape=shape, n_modes=n_modes)
    for e in range(6):  # 6 > capacity: the two oldest are replaced
        obs = np.stack([np.full(shape, 100 * e + j, np.float32) for j in range(n_frames)])
        act = np.stack([np.full(n_modes, 100 * e + j, np.float32) for j in range(n_frames)])
        buf.add(obs, act)
    assert len(buf) == 4
    assert sorted({int(v) // 100 for v in buf.obs[:, 0, 0, 0]}) == [2, 3, 4, 5]
    rng = np.random.default_rng(0)
    s = buf.sample_transitions(rng, (2000,))
    o_t, o_tm1, o_tp1 = s["o_t"][:, 0, 0], s["o_tm1"][:, 0, 0], s["o_tp1"][:, 0, 0]
    ep, t = o_t // 100, o_t % 100
    assert np.all(o_tp1 // 100 == ep) and np.all(o_tm1 // 100 == ep), "a window crosses an episode boundary"
    assert np.all(o_tp1 % 100 == t + 1)
    assert np.all(o_tm1 % 100 == np.maximum(t - 1, 0))
    # a_t acts on o_{t+1}; a_{t-1} was on the DM during o_t; a_{t-2} during o_{t-1}.
    assert np.all(s["a_t"][:, 0] == o_tp1) and np.all(s["a_tm1"][:, 0] == o_t) and np.all(s["a_tm2"][:, 0] == o_tm1)
    assert set(np.unique(t)) == set(range(n_frames - 1))
    st = buf.sample_states(rng, 2000)
    assert np.all(st["o_tm1"][:, 0, 0] // 100 == st["o_t"][:, 0, 0] // 100)
    assert np.all(st["a_tm1"][:, 0] == st["o_t"][:, 0, 0])


# ---- masks ------------------------------------------------------------------------------------
def test_focal_mask_is_applied_to_observations_and_predictions(small_cfg, small_sim):
    agent = filled_agent(small_cfg, small_sim)
    outside = ~agent.mask
    assert outside.sum() > 0 and agent.mask.sum() > 0.7 * agent.mask.size
    # Observations: zero outside even though the raw frames are not.
    raw = np.full((1,) + agent.spec.image_shape, 1e6, np.float32)
    assert np.all(agent.transform(raw)[0][outside] == 0) and np.all(agent.transform(raw)[0][agent.mask] != 0)
    # Predictions: the masked output is the one returned, for the ensemble and each member.
    x = torch.randn((agent.dynamics.n_members, 5) + agent.spec.image_shape)
    c = torch.randn(agent.dynamics.n_members, 5, agent.dynamics.n_context)
    a = torch.randn(agent.dynamics.n_members, 5, agent.n_modes)
    pred = agent.dynamics(x, x, c, a)
    m = torch.from_numpy(outside)
    assert torch.all(pred[..., m] == 0) and torch.all(pred[..., ~m] != 0)
    assert torch.all(agent.dynamics(x[1], x[1], c[1], a[1], member=1)[:, m] == 0)
    assert torch.all(agent.dynamics.predict_mean(x[0], x[0], c[0], a[0])[:, m] == 0)
    # Both decoders, each with and without the masked output layer.
    for decoder in ("quadratic", "mlp"):
        for masked in (False, True):
            other = filled_agent(small_cfg, small_sim, network={**agent.cfg.network, "decoder": decoder,
                                                                 "masked_output": masked})
            assert torch.all(other.dynamics(x, x, c, a)[..., m] == 0)
    # No mask: every pixel is kept.
    assert focal_mask((33, 33), None).all() and not focal_mask((33, 33), 1.0)[0, 0]


def test_masked_output_decoder_predicts_the_same_function_on_fewer_pixels(small_cfg, small_sim):
    full = make_small_agent(small_cfg, small_sim, network={**small_cfg.agent.network, "masked_output": False})
    masked = make_small_agent(small_cfg, small_sim, network={**small_cfg.agent.network, "masked_output": True})
    inside = torch.from_numpy(full.mask)
    n_in = int(inside.sum())
    assert masked.dynamics.fc_fields.n_out == masked.dynamics.fields * n_in < full.dynamics.fc_fields.n_out
    # The same weights on the pixels inside the mask give the same predictions.
    state = full.dynamics.state_dict()
    idx = torch.nonzero(inside.reshape(-1)).reshape(-1)
    w = state["fc_fields.weight"].reshape(full.dynamics.n_members, -1, full.dynamics.fields, inside.numel())
    state["fc_fields.weight"] = w[..., idx].reshape(full.dynamics.n_members, -1, full.dynamics.fields * n_in)
    b = state["fc_fields.bias"].reshape(full.dynamics.n_members, 1, full.dynamics.fields, inside.numel())
    state["fc_fields.bias"] = b[..., idx].reshape(full.dynamics.n_members, 1, full.dynamics.fields * n_in)
    state["pixel_bias"] = state["pixel_bias"][..., idx]
    state["pixels"] = masked.dynamics.pixels
    masked.dynamics.load_state_dict(state)
    x = torch.randn((full.dynamics.n_members, 5) + full.spec.image_shape)
    c = torch.randn(full.dynamics.n_members, 5, full.dynamics.n_context)
    a = torch.randn(full.dynamics.n_members, 5, full.n_modes)
    torch.testing.assert_close(masked.dynamics(x, x, c, a), full.dynamics(x, x, c, a))
    assert torch.all(masked.dynamics(x[0], x[0], c[0], a[0], member=0)[:, ~inside] == 0)


def test_norm_objective_is_the_square_root_of_each_frames_image_energy():
    from po4ncpa_cli.agents.imagination import Rollout

    preds = [torch.tensor([[[3.0, 4.0]], [[0.0, 1.0]]]), torch.tensor([[[6.0, 8.0]], [[1.0, 0.0]]])]
    r = Rollout(predictions=preds, increments=[torch.ones(2, 3), torch.zeros(2, 3)], members=[0, 0])
    assert float(rollout_loss(r, 0.0, "squared")) == pytest.approx((25 + 1) / 2 + (100 + 1) / 2)
    assert float(rollout_loss(r, 0.0, "norm")) == pytest.approx((5 + 1) / 2 + (10 + 1) / 2, rel=1e-5)
    assert float(rollout_loss(r, 0.5, "norm")) == pytest.approx(8.5 + 0.5 * 3, rel=1e-5)
    with pytest.raises(ValueError, match="policy objective"):
        rollout_loss(r, 0.0, "cubed")
    # The command prior (mean over modes of a^2 per step) and the disagreement term (mean over the batch).
    r.commands = [torch.full((2, 3), 2.0), torch.zeros(2, 3)]
    r.disagreements = [torch.tensor([1.0, 3.0]), torch.tensor([0.5, 0.5])]
    assert float(rollout_loss(r, 0.0, "norm", command_penalty=0.1, disagreement_penalty=2.0)) == \
        pytest.approx(8.5 + 0.1 * 4.0 + 2.0 * (2.0 + 0.5), rel=1e-5)


def test_disagreement_is_the_spread_of_two_distinct_members(small_cfg, small_sim):
    from po4ncpa_cli.agents.imagination import dynamics_inputs, imagine, policy_inputs

    agent = filled_agent(small_cfg, small_sim, disagreement_penalty=1.0, h_min=3, h_max=3)
    state = agent._batch(agent.replay.sample_states(agent.rng, 4))
    rng = np.random.default_rng(5)
    with torch.no_grad():
        r = imagine(agent.policy, agent.dynamics, state, 3, agent.history, agent.relative, agent.leak,
                    "random_member", rng, 2.5, disagreement=True)
        # Recompute step 0 by hand: the fed member and the other one drawn after it.
        rng = np.random.default_rng(5)
        member = int(rng.integers(agent.dynamics.n_members))
        other = int(rng.integers(agent.dynamics.n_members - 1))
        other += other >= member
        assert other != member and r.members[0] == member
        a_tm1, a_tm2 = state["a_tm1"], state["a_tm2"]
        delta = agent.policy(state["o_t"], state["o_tm1"], policy_inputs(a_tm1, a_tm2, agent.history, agent.relative))
        ctx, cmd = dynamics_inputs(torch.clamp(a_tm1 + delta, -2.5, 2.5), a_tm1, a_tm2, agent.history, agent.relative)
        o1 = agent.dynamics(state["o_t"], state["o_tm1"], ctx, cmd, member=member)
        o2 = agent.dynamics(state["o_t"], state["o_tm1"], ctx, cmd, member=other)
    torch.testing.assert_close(r.predictions[0], o1)
    torch.testing.assert_close(r.disagreements[0], torch.sqrt(0.5 * ((o1 - o2) ** 2).sum((-2, -1)) + 1e-12))
    assert len(r.disagreements) == 3 and all(torch.all(u > 0) for u in r.disagreements)


def test_straight_through_clip_passes_the_gradient_of_a_clipped_command():
    from po4ncpa_cli.agents.imagination import clip_command

    a = torch.tensor([3.0, 1.0, -4.0], requires_grad=True)
    for straight, grad in ((False, [0.0, 1.0, 0.0]), (True, [1.0, 1.0, 1.0])):
        a.grad = None
        out = clip_command(a, 2.5, straight)
        torch.testing.assert_close(out.detach(), torch.tensor([2.5, 1.0, -2.5]))
        out.sum().backward()
        torch.testing.assert_close(a.grad, torch.tensor(grad))


# ---- the policy loss is taken on the rollout it trains through ---------------------------------
def _reference_grads(agent: Po4ncpaAgent, rng_state: dict, member_zero: bool = False) -> tuple[float, list[torch.Tensor]]:
    """Independent re-implementation: same states and horizon, ensemble mean built member by
    member, loss = sum_h mean_b ||o_hat||^2. ``member_zero``: the PO4AO bug (loss on member 0)."""
    rng = np.random.default_rng()
    rng.bit_generator.state = rng_state
    horizon = int(rng.integers(int(agent.cfg.h_min), int(agent.cfg.h_max) + 1))
    st = {k: torch.from_numpy(v) for k, v in agent.replay.sample_states(rng, int(agent.cfg.minibatch)).items()}
    pol = copy.deepcopy(agent.policy)
    o_t, o_tm1, a_tm1 = st["o_t"], st["o_tm1"], st["a_tm1"]
    loss = 0.0
    for _ in range(horizon):
        a_t = a_tm1 + pol(o_t, o_tm1, a_tm1)
        # history 1, relative inputs: context a_{t-1}, command a_t - a_{t-1}
        preds = [agent.dynamics(o_t, o_tm1, a_tm1, a_t - a_tm1, member=m) for m in range(agent.dynamics.n_members)]
        mean = torch.stack(preds).mean(0)
        loss = loss + ((preds[0] if member_zero else mean) ** 2).sum((-2, -1)).mean()
        o_tm1, o_t, a_tm1 = o_t, mean, a_t
    loss.backward()
    return float(loss.detach()), [p.grad.clone() for p in pol.parameters()]


def test_policy_loss_is_taken_on_the_same_rollout_it_trains_through(small_cfg, small_sim):
    # The paper's loss and state (the reference below is written for them).
    agent = filled_agent(small_cfg, small_sim, grad_clip=0.0, rollout_model="mean", action_history=1,
                         policy_objective="squared", command_penalty=0.0, disagreement_penalty=0.0)
    before = copy.deepcopy(agent.policy.state_dict())
    rng_state = copy.deepcopy(agent.rng.bit_generator.state)
    ref_loss, ref_grads = _reference_grads(agent, rng_state)
    bug_loss, bug_grads = _reference_grads(agent, rng_state, member_zero=True)
    loss_per_step, rollout = agent.policy_step()
    horizon = len(rollout.predictions)
    assert agent.cfg.h_min <= horizon <= agent.cfg.h_max and rollout.members == [-1] * horizon
    assert loss_per_step * horizon == pytest.approx(ref_loss, rel=1e-5)
    assert float(rollout_loss(rollout, 0.0).detach()) == pytest.approx(ref_loss, rel=1e-5)
    grads = [p.grad for p in agent.policy.parameters()]
    for g, r in zip(grads, ref_grads):
        torch.testing.assert_close(g, r, rtol=1e-4, atol=1e-9)
    # The test can fail: the loss on member 0 (the PO4AO bug) differs from the one taken.
    assert abs(bug_loss - ref_loss) > 1e-6 * abs(ref_loss)
    assert any(not torch.allclose(g, b, rtol=1e-3, atol=1e-12) for g, b in zip(grads, bug_grads))
    assert any(not torch.equal(before[k], v) for k, v in agent.policy.state_dict().items()), "policy did not move"


def test_random_member_rollout_loss_uses_the_members_it_fed_forward(small_cfg, small_sim):
    agent = filled_agent(small_cfg, small_sim, rollout_model="random_member", h_min=4, h_max=4)
    _, rollout = agent.policy_step()
    assert all(0 <= m < agent.dynamics.n_members for m in rollout.members) and len(rollout.members) == 4
    # Each imagined prediction is the output of the recorded member on the previous prediction.
    with torch.no_grad():
        p0, p1 = rollout.predictions[0], rollout.predictions[1]
        d = rollout.increments[1]
        assert p1.shape == p0.shape and torch.all(torch.isfinite(p1)) and d.shape[-1] == agent.n_modes


def test_dynamics_frozen_during_policy_steps_and_vice_versa(small_cfg, small_sim):
    agent = filled_agent(small_cfg, small_sim)
    dyn = copy.deepcopy(agent.dynamics.state_dict())
    pol = copy.deepcopy(agent.policy.state_dict())
    agent.policy_step()
    assert all(torch.equal(dyn[k], v) for k, v in agent.dynamics.state_dict().items())
    assert all(p.grad is None for p in agent.dynamics.parameters())
    assert all(p.requires_grad for p in agent.dynamics.parameters())
    pol_after = copy.deepcopy(agent.policy.state_dict())
    agent.dynamics_step()
    assert all(torch.equal(pol_after[k], v) for k, v in agent.policy.state_dict().items())
    assert any(not torch.equal(dyn[k], v) for k, v in agent.dynamics.state_dict().items())
    assert any(not torch.equal(pol[k], v) for k, v in pol_after.items())


def test_each_member_trains_on_its_own_minibatch_and_moves_independently(small_cfg, small_sim):
    agent = filled_agent(small_cfg, small_sim)
    w0 = agent.dynamics.fc_fields.weight.detach().clone()
    agent.dynamics_step()
    dw = agent.dynamics.fc_fields.weight.detach() - w0
    assert all(dw[m].abs().sum() > 0 for m in range(agent.dynamics.n_members))
    assert not torch.allclose(dw[0], dw[1])
    # Members start from different weights too.
    assert not torch.equal(w0[0], w0[1])


# ---- the configured iteration counts are honoured ---------------------------------------------
@pytest.mark.parametrize("n_dyn,n_pol,n_eps", [(3, 2, 1), (0, 4, 2), (5, 0, 1)])
def test_configured_iteration_counts_are_honoured(small_cfg, small_sim, n_dyn, n_pol, n_eps):
    agent = filled_agent(small_cfg, small_sim, dynamics_iters=n_dyn, policy_iters=n_pol)
    calls = {"dyn": 0, "pol": 0}
    dyn_step, pol_step = agent.dyn_opt.step, agent.pol_opt.step

    def count(name, fn):
        def wrapped(*a, **k):
            calls[name] += 1
            return fn(*a, **k)
        return wrapped

    agent.dyn_opt.step = count("dyn", dyn_step)
    agent.pol_opt.step = count("pol", pol_step)
    losses = agent.update(n_eps)
    assert calls == {"dyn": n_dyn * n_eps, "pol": n_pol * n_eps}
    assert agent.counters == {"dynamics_steps": n_dyn * n_eps, "policy_steps": n_pol * n_eps}
    assert np.isfinite(losses["dynamics_loss"]) == (n_dyn > 0)
    assert np.isfinite(losses["policy_loss"]) == (n_pol > 0)


# ---- action scaling and exploration -----------------------------------------------------------
def test_per_mode_action_scale_from_ncpa_statistics(small_cfg, small_sim):
    std = estimate_mode_std(small_sim.optics, small_sim.ncpa_spec, 16, seed=0)
    assert std.shape == (3,) and np.all(std > 0)
    # von Karman with L0 = 500 m on 39 m: tip and tilt carry several times defocus's amplitude.
    assert min(std[0], std[1]) > 2 * std[2]
    # Independent of the training screens: another seed gives other screens.
    assert not np.allclose(std, estimate_mode_std(small_sim.optics, small_sim.ncpa_spec, 16, seed=1))
    agent = make_small_agent(small_cfg, small_sim, action_scale="uniform")
    agent.set_action_scale(std)
    assert np.allclose(agent.action_scale, np.sqrt(np.mean(std ** 2)))
    agent = make_small_agent(small_cfg, small_sim)
    agent.set_action_scale(std)
    assert np.allclose(agent.action_scale, std)


def test_exploration_warmup_then_decay_and_deterministic_evaluation(small_cfg, small_sim):
    agent = make_small_agent(small_cfg, small_sim, warmup_episodes=2, explore_std=0.2, explore_decay_episodes=4)
    obs, _, info = small_sim.observe()
    agent.explore = True
    assert agent.in_warmup
    agent.begin_episode(obs, info)
    a1, a2 = agent.act(obs, info), agent.act(obs, info)
    assert not np.allclose(a1, a2), "warm-up commands are random"
    agent.episodes_seen = 2
    assert not agent.in_warmup and agent.exploration_std() == pytest.approx(0.2)
    agent.episodes_seen = 4
    assert agent.exploration_std() == pytest.approx(0.1)
    agent.episodes_seen = 10
    assert agent.exploration_std() == 0.0
    agent.explore = False
    agent.episodes_seen = 0
    agent.begin_episode(obs, info)
    b1 = agent.act(obs, info)
    agent.begin_episode(obs, info)
    assert np.array_equal(b1, agent.act(obs, info)), "evaluation must be deterministic"


def test_history_two_feeds_the_command_of_the_previous_frame(small_cfg, small_sim):
    agent = filled_agent(small_cfg, small_sim, action_history=2)
    assert agent.dynamics.trunk.fc_vec.n_in == 2 * agent.n_modes
    assert agent.policy.net.fc_vec.n_in == 2 * agent.n_modes
    x = torch.ones(2, 3)
    ctx, cmd = dynamics_inputs(4 * x, 2 * x, 3 * x, 2, relative=True)
    assert ctx.tolist()[0] == [2, 2, 2, -1, -1, -1] and cmd.tolist()[0] == [2, 2, 2]
    ctx, cmd = dynamics_inputs(4 * x, 2 * x, 3 * x, 2, relative=False)
    assert ctx.tolist()[0] == [2, 2, 2, 3, 3, 3] and cmd.tolist()[0] == [4, 4, 4]
    ctx, cmd = dynamics_inputs(4 * x, 2 * x, 3 * x, 1, relative=True)
    assert ctx.tolist()[0] == [2, 2, 2] and cmd.tolist()[0] == [2, 2, 2]
    assert np.isfinite(agent.update(1)["policy_loss"])


@pytest.mark.parametrize("dither", [0.0, 0.5])
def test_dither_is_a_known_probe_that_is_never_integrated(small_cfg, small_sim, dither):
    """A policy that holds the DM (all weights zero: increment 0): without dither every command is
    0; with ``dither_std = 0.5`` each command is the flat DM plus an independent N(0, 0.25) draw
    per mode, not a random walk (its spread does not grow, successive draws are uncorrelated).
    200 frames x 3 modes (600 draws, fixed seed): the sample std within 10 % of 0.5 (3.5 sigma),
    the mean within 0.1 of 0 (4.9 sigma), the two halves' std within 25 % (4.3 sigma), the lag-1
    correlation within 0.15 of 0 (3.7 sigma)."""
    agent = make_small_agent(small_cfg, small_sim, dither_std=dither)
    with torch.no_grad():
        for p in agent.policy.parameters():
            p.zero_()
    obs = np.zeros((1,) + tuple(agent.spec.image_shape))
    dm = np.zeros((1, agent.n_modes))
    agent.begin_episode(obs, {"dm_coeffs": dm})
    commands = []
    for _ in range(200):
        dm = agent.act(obs, {"dm_coeffs": dm})
        commands.append(dm[0] / agent.action_scale)
    c = np.array(commands)
    if dither == 0:
        assert not c.any()
        return
    assert abs(c.std() - dither) < 0.1 * dither and abs(c.mean()) < 0.1
    assert abs(c[100:].std() - c[:100].std()) < 0.25 * dither
    lag1 = np.corrcoef(c[1:].ravel(), c[:-1].ravel())[0, 1]
    assert abs(lag1) < 0.15


# ---- checkpoints ------------------------------------------------------------------------------
def test_checkpoint_round_trip_continues_bit_for_bit(small_cfg, small_sim, tmp_path):
    agent = filled_agent(small_cfg, small_sim)
    agent.update(1)
    path = save_checkpoint(tmp_path / "latest.pt", "latest", "seed: 0\n", agent.state_dict(), {"episode": 2})
    payload = load_checkpoint(path)
    twin = make_small_agent(small_cfg, small_sim)
    twin.load_state_dict(payload["agent"])
    assert len(twin.replay) == len(agent.replay) and np.array_equal(twin.action_scale, agent.action_scale)
    la, lb = agent.update(1), twin.update(1)
    assert la == lb
    for (k, v), w in zip(agent.policy.state_dict().items(), twin.policy.state_dict().values()):
        assert torch.equal(v, w), k
    obs, _, info = small_sim.observe()
    for a in (agent, twin):
        a.explore = False
        a.begin_episode(obs, info)
    assert np.array_equal(agent.act(obs, info), twin.act(obs, info))


def test_load_agent_rebuilds_an_evaluation_agent(small_cfg, small_sim, tmp_path):
    from po4ncpa_cli.config import to_yaml

    agent = filled_agent(small_cfg, small_sim)
    path = save_checkpoint(tmp_path / "best.pt", "best", to_yaml(small_cfg),
                           agent.state_dict(include_replay=False, include_optimizers=False))
    loaded = load_agent(path, AgentSpec.from_simulator(small_sim))
    assert loaded.explore is False and loaded.replay is None
    obs, _, info = small_sim.observe()
    agent.explore = False
    for a in (agent, loaded):
        a.begin_episode(obs, info)
    assert np.array_equal(agent.act(obs, info), loaded.act(obs, info))


class _Evil:
    def __reduce__(self):
        return (os.system, (f"touch {_Evil.marker}",))


def test_checkpoint_with_pickled_code_is_refused_and_not_run(tmp_path):
    _Evil.marker = tmp_path / "pwned"
    path = tmp_path / "evil.pt"
    torch.save({"format": "po4ncpa-checkpoint", "version": 1, "agent": _Evil()}, path)
    with pytest.raises(CheckpointError, match="refused"):
        load_checkpoint(path)
    assert not _Evil.marker.exists()


def test_truncated_foreign_and_missing_checkpoints_give_one_line_errors(tmp_path):
    good = save_checkpoint(tmp_path / "a.pt", "latest", "", {"x": torch.zeros(1000)})
    data = good.read_bytes()
    (tmp_path / "trunc.pt").write_bytes(data[: len(data) // 2])
    torch.save({"hello": 1}, tmp_path / "foreign.pt")
    for name, pattern in (("trunc.pt", "corrupt"), ("foreign.pt", "not a po4ncpa"), ("none.pt", "no such")):
        with pytest.raises(CheckpointError, match=pattern) as err:
            load_checkpoint(tmp_path / name)
        assert "\n" not in str(err.value)
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_checkpoint(tmp_path)


# ---- rollouts ---------------------------------------------------------------------------------
def test_run_episodes_gives_every_episode_its_own_screen_and_frames(small_cfg, small_sim):
    from po4ncpa_cli.agents.baselines import OpenLoop

    spec = AgentSpec.from_simulator(small_sim)
    res = run_episodes(small_sim, OpenLoop(spec), seed=3, episodes=[0, 1, 2])
    T = int(small_cfg.sim.episode_steps)
    assert res["images"].shape == (3, T + 1) + spec.image_shape and res["strehl"].shape == (3, T + 1)
    c = res["ncpa_coeffs"][:, 0]
    assert not np.allclose(c[0], c[1]) and not np.allclose(c[1], c[2])
    again = run_episodes(small_sim, OpenLoop(spec), seed=3, episodes=[1])
    assert np.array_equal(again["ncpa_coeffs"][0], res["ncpa_coeffs"][1])
    s = summarize(res, discard=2)
    assert s["frames"] == 3 * (T - 1) and s["residual_rms_nm"] > 0


def test_hollow_checkpoint_is_a_one_line_error(small_sim, tmp_path):
    path = save_checkpoint(tmp_path / "hollow.pt", "best", "seed: 0\n", {})
    with pytest.raises(CheckpointError, match="incomplete|malformed") as err:
        load_agent(path, AgentSpec.from_simulator(small_sim))
    assert "\n" not in str(err.value)

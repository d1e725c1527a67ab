"""PO4NCPA's imagination: rollouts of the policy through the dynamics ensemble, and their loss.

The policy is trained by back-propagating the loss of imagined rollouts (:func:`imagine`) of
``h`` steps through the learned dynamics: each step feeds the policy the last two (predicted)
images and its past commands, adds the increment it outputs to the leaked command (clipped),
and lets the ensemble predict the next image. :func:`rollout_loss` is the image energy of the
imagined frames plus the penalties of ``conf/agent/po4ncpa.yaml``. Tensors are batch-first;
commands in action-scale units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from .models import DynamicsEnsemble, Policy

#: Policy objectives: the image energy ``||o_hat||^2`` of each imagined frame enters the loss as
#: it is (``squared``: the paper's reward ``-||o||^2``) or as its square root (``norm``).
POLICY_OBJECTIVES = ("squared", "norm")


@dataclass
class Rollout:
    """An imagined rollout: ``predictions[h]`` ``(B, ny, nx)`` = o_hat after step h, fed forward as
    the next step's ``o_t``; ``increments[h]`` ``(B, n_modes)`` the policy's output; ``members[h]``
    the ensemble member used (``-1``: ensemble mean); ``commands[h]`` ``(B, n_modes)`` the
    command applied (clipped)."""

    predictions: list[torch.Tensor] = field(default_factory=list)
    increments: list[torch.Tensor] = field(default_factory=list)
    members: list[int] = field(default_factory=list)
    commands: list[torch.Tensor] = field(default_factory=list)
    disagreements: list[torch.Tensor] = field(default_factory=list)


def dynamics_inputs(a_t: torch.Tensor, a_tm1: torch.Tensor, a_tm2: torch.Tensor, history: int,
                    relative: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """``(context, command)`` vectors of the dynamics model from ``a_t, a_{t-1}, a_{t-2}``.

    ``relative``: command ``a_t - a_{t-1}``, context ``[a_{t-1}]`` (+ ``a_{t-1} - a_{t-2}``);
    else command ``a_t``, context ``[a_{t-1}]`` (+ ``a_{t-2}``). Both carry exactly the
    paper's inputs ``(a_t, a_{t-1})`` (+ ``a_{t-2}`` if ``history == 2``); the relative form
    states what the images depend on (the residual changes by the command change).
    """
    if relative:
        command, older = a_t - a_tm1, a_tm1 - a_tm2
    else:
        command, older = a_t, a_tm2
    return torch.cat([a_tm1] + ([older] if history == 2 else []), dim=-1), command


def policy_inputs(a_tm1: torch.Tensor, a_tm2: torch.Tensor, history: int, relative: bool) -> torch.Tensor:
    """Command vector the policy reads: ``[a_{t-1}]`` (+ ``a_{t-1} - a_{t-2}`` or ``a_{t-2}``)."""
    if history == 1:
        return a_tm1
    return torch.cat([a_tm1, a_tm1 - a_tm2 if relative else a_tm2], dim=-1)


def clip_command(a: torch.Tensor, max_command, straight_through: bool) -> torch.Tensor:
    """``a`` clipped to ``+-max_command`` (a float, or a tensor that broadcasts against ``a``: a clip
    per mode). ``straight_through``: the value is clipped, the gradient passes as if it were not (a
    command on the clip still learns which way lowers the loss; with the plain clip its gradient
    is zero, so nothing in training ever brings it back)."""
    clipped = torch.clamp(a, -max_command, max_command)
    return a + (clipped - a).detach() if straight_through else clipped


def other_member(rng: np.random.Generator, n_members: int, member: int) -> int:
    """A second ensemble member, drawn uniformly among those other than ``member`` (``member = -1``,
    the ensemble mean, is treated as member 0)."""
    other = int(rng.integers(n_members - 1))
    return other + (other >= max(member, 0))


def member_disagreement(o: torch.Tensor, o_other: torch.Tensor) -> torch.Tensor:
    """``(B,)`` ``||o - o'|| / sqrt(2)`` of two members' predictions ``(B, ny, nx)``: half their
    squared difference is an unbiased estimate of the members' variance, at the cost of one
    member, not all."""
    return torch.sqrt(0.5 * ((o - o_other) ** 2).sum(dim=(-2, -1)) + 1e-12)


def imagine(policy: Policy, dynamics: DynamicsEnsemble, state: dict[str, torch.Tensor], horizon: int,
            history: int, relative: bool, leak: float, model: str, rng: np.random.Generator,
            max_command: float = math.inf, straight_through: bool = False, disagreement: bool = False) -> Rollout:
    """Roll the policy forward ``horizon`` steps on the learned dynamics from real ``state``
    (``o_t``, ``o_tm1`` ``(B, ny, nx)``; ``a_tm1``, ``a_tm2`` ``(B, n_modes)``, normalised).

    ``model``: ``mean`` feeds forward the ensemble mean (PO4AO); ``random_member`` one member
    drawn per step (PETS-style, resists exploiting one model's errors, and costs one member).
    Commands are clipped to ``+-max_command`` (action-scale units), as when acting
    (:func:`clip_command`; ``straight_through`` lets the gradient through the clip).
    ``disagreement``: a second member predicts each step too (the fed-forward prediction is
    unchanged) and ``disagreements[h]`` ``(B,)`` is ``||o_hat - o_hat'|| / sqrt(2)``, an estimate
    of ``||std over members of o_hat||``: how far the step has gone where the models part ways.
    """
    o_t, o_tm1, a_tm1, a_tm2 = state["o_t"], state["o_tm1"], state["a_tm1"], state["a_tm2"]
    out = Rollout()
    for _ in range(int(horizon)):
        delta = policy(o_t, o_tm1, policy_inputs(a_tm1, a_tm2, history, relative))
        a_t = clip_command(leak * a_tm1 + delta, max_command, straight_through)
        context, command = dynamics_inputs(a_t, a_tm1, a_tm2, history, relative)
        if model == "mean":
            member = -1
            o_next = dynamics.predict_mean(o_t, o_tm1, context, command)
        else:
            member = int(rng.integers(dynamics.n_members))
            o_next = dynamics(o_t, o_tm1, context, command, member=member)
        if disagreement:
            other = other_member(rng, dynamics.n_members, member)
            o_other = dynamics(o_t, o_tm1, context, command, member=other)
            out.disagreements.append(member_disagreement(o_next, o_other))
        out.predictions.append(o_next)
        out.increments.append(delta)
        out.commands.append(a_t)
        out.members.append(member)
        o_tm1, o_t = o_t, o_next
        a_tm2, a_tm1 = a_tm1, a_t
    return out


def rollout_loss(rollout: Rollout, action_penalty: float, objective: str = "squared",
                 command_penalty: float = 0.0, disagreement_penalty: float = 0.0,
                 region: torch.Tensor | None = None) -> torch.Tensor:
    """``mean_b [sum_h f(||o_hat_h||^2) + action_penalty sum_h ||delta_h||^2
    + command_penalty sum_h mean_i a_{h,i}^2]`` of this very rollout, ``f`` the identity
    (``squared``) or ``sqrt`` (``norm``). With ``region`` ``(ny, nx)`` (the dark-hole reward:
    the region's pixels weighted ``1 / sqrt(n_region)``), the image term is instead
    ``sum_h sum_px region o_hat_h``, linear in the predicted intensity (minus the reward up to a
    constant, of the size of ``||o_hat||`` for a halo spread evenly over the region). The command penalty is a prior on the command: in
    action-scale units an NCPA mode is ~N(0, 1), so ``mean_i a_i^2`` is ~1 at a typical correction
    and 6.25 on the +-2.5 clip.

    Why ``norm``: a coronagraphic image is quadratic in a small residual phase ``phi``, so
    ``||o||^2 ~ |phi|^4``: its gradient vanishes as ``|phi|^3`` near convergence and a minibatch's
    loss is carried by its most aberrated samples. ``||o|| ~ |phi|^2`` is a quadratic bowl in
    ``phi``, whose gradient stays proportional to the residual: the policy keeps learning the
    last nanometres. Both have the same minimum (a dark image)."""
    if objective not in POLICY_OBJECTIVES:
        raise ValueError(f"policy objective {objective!r}: must be one of {', '.join(POLICY_OBJECTIVES)}")
    if region is not None:
        energy = [(p * region).sum(dim=(-2, -1)) for p in rollout.predictions]
    else:
        energy = [(p ** 2).sum(dim=(-2, -1)) for p in rollout.predictions]
        if objective == "norm":
            energy = [torch.sqrt(e + 1e-6) for e in energy]
    loss = sum(e.mean() for e in energy)
    if action_penalty:
        loss = loss + action_penalty * sum((d ** 2).sum(-1).mean() for d in rollout.increments)
    if command_penalty:
        loss = loss + command_penalty * sum((a ** 2).mean() for a in rollout.commands)
    if disagreement_penalty:
        loss = loss + disagreement_penalty * sum(u.mean() for u in rollout.disagreements)
    return loss

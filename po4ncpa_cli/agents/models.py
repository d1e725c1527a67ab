"""Neural networks of PO4NCPA: the CNN dynamics ensemble and the CNN policy.

Both networks read two focal-plane observations as image channels and the DM commands as
vectors. The commands are modal coefficients, related to the image by a Fourier transform, not
pixels of it, so they enter at the fully connected bottleneck (after the convolutional encoder),
never painted onto an image channel.

Units and shapes
----------------
* observations ``o``: ``(..., ny, nx)`` float32, the agent's normalised observation (see
  :mod:`po4ncpa_cli.agents.po4ncpa`); pixels outside ``mask`` are exactly zero.
* commands ``a``: ``(..., n_modes)`` float32, DM modal commands divided by the per-mode action
  scale (dimensionless: 1 = one per-mode NCPA standard deviation).

The ensemble is one module whose parameters carry a leading member axis (``E``): every member
has its own weights, initialisation and minibatch, and a forward pass of all members is one
grouped convolution / batched matrix product (much faster on a CPU than ``E`` separate models).
"""

from __future__ import annotations

import math
from typing import Optional, Sequence

import torch
import torch.nn.functional as F
from torch import nn


def _uniform_(t: torch.Tensor, fan_in: int) -> None:
    """PyTorch's default Linear/Conv initialisation: U(-1/sqrt(fan_in), 1/sqrt(fan_in))."""
    bound = 1.0 / math.sqrt(fan_in)
    with torch.no_grad():
        t.uniform_(-bound, bound)


class EnsembleLinear(nn.Module):
    """``E`` independent affine maps: ``(E, B, n_in) -> (E, B, n_out)``; or one member's ``(B, n_in)``."""

    def __init__(self, n_members: int, n_in: int, n_out: int, init_scale: float = 1.0):
        super().__init__()
        self.n_members, self.n_in, self.n_out = n_members, n_in, n_out
        self.weight = nn.Parameter(torch.empty(n_members, n_in, n_out))
        self.bias = nn.Parameter(torch.empty(n_members, 1, n_out))
        _uniform_(self.weight, n_in)
        _uniform_(self.bias, n_in)
        if init_scale != 1.0:
            with torch.no_grad():
                self.weight.mul_(init_scale)
                self.bias.mul_(init_scale)

    def forward(self, x: torch.Tensor, member: Optional[int] = None) -> torch.Tensor:
        if member is None:
            return torch.baddbmm(self.bias, x, self.weight)
        return torch.addmm(self.bias[member], x, self.weight[member])


class EnsembleConv2d(nn.Module):
    """``E`` independent 2-D convolutions (weights of all members in one tensor).

    ``(E, B, C_in, H, W) -> (E, B, C_out, H', W')``; with ``member`` given, ``(B, C_in, H, W)``.
    """

    def __init__(self, n_members: int, c_in: int, c_out: int, kernel: int = 3, stride: int = 1):
        super().__init__()
        self.n_members, self.c_in, self.c_out = n_members, c_in, c_out
        self.stride, self.padding = stride, kernel // 2
        self.weight = nn.Parameter(torch.empty(n_members * c_out, c_in, kernel, kernel))
        self.bias = nn.Parameter(torch.empty(n_members * c_out))
        fan_in = c_in * kernel * kernel
        _uniform_(self.weight, fan_in)
        _uniform_(self.bias, fan_in)

    def forward(self, x: torch.Tensor, member: Optional[int] = None) -> torch.Tensor:
        if member is not None:
            sl = slice(member * self.c_out, (member + 1) * self.c_out)
            return F.conv2d(x, self.weight[sl], self.bias[sl], self.stride, self.padding)
        # One ordinary convolution per member: on a CPU this is faster than one grouped
        # convolution (whose backward pass is slow) and needs no transposed copies.
        return torch.stack([self(x[m], member=m) for m in range(self.n_members)])


#: How the command vectors join the image features at the bottleneck (:class:`EnsembleCnn`).
CONDITIONINGS = ("additive", "film")


def conv_output_size(size: int, strides: Sequence[int], kernel: int = 3) -> int:
    for s in strides:
        size = (size + 2 * (kernel // 2) - kernel) // s + 1
    return size


class EnsembleCnn(nn.Module):
    """Shared trunk: conv encoder of the image channels, then an FC bottleneck where the command
    vectors enter, then FC layers.

    ``forward(images (E, B, C, ny, nx), vectors (E, B, n_vec)) -> (E, B, n_out)`` (or without the
    ``E`` axis when ``member`` is given). LeakyReLU activations (as PO4AO).
    """

    def __init__(self, n_members: int, image_shape: tuple[int, int], n_channels: int, n_vec: int, n_out: int,
                 channels: Sequence[int], strides: Sequence[int], hidden: int, n_hidden_layers: int,
                 out_init_scale: float = 1.0, negative_slope: float = 0.01, conditioning: str = "additive"):
        super().__init__()
        if conditioning not in CONDITIONINGS:
            raise ValueError(f"conditioning must be one of {', '.join(CONDITIONINGS)}")
        self.conditioning = conditioning
        if len(channels) != len(strides) or not channels:
            raise ValueError("channels and strides must be non-empty lists of the same length")
        self.slope = negative_slope
        convs, c_prev = [], n_channels
        for c, s in zip(channels, strides):
            convs.append(EnsembleConv2d(n_members, c_prev, int(c), 3, int(s)))
            c_prev = int(c)
        self.convs = nn.ModuleList(convs)
        ny = conv_output_size(image_shape[0], strides)
        nx = conv_output_size(image_shape[1], strides)
        self.n_features = c_prev * ny * nx
        self.fc_image = EnsembleLinear(n_members, self.n_features, hidden)
        self.fc_vec = EnsembleLinear(n_members, n_vec, hidden)
        if conditioning == "film":  # starts as the additive form: the gate's weights start at 0
            self.fc_gate = EnsembleLinear(n_members, n_vec, hidden, init_scale=0.0)
        self.fc_hidden = nn.ModuleList(EnsembleLinear(n_members, hidden, hidden) for _ in range(n_hidden_layers))
        self.fc_out = EnsembleLinear(n_members, hidden, n_out, init_scale=out_init_scale)

    def forward(self, images: torch.Tensor, vectors: torch.Tensor, member: Optional[int] = None) -> torch.Tensor:
        x = images
        for conv in self.convs:
            x = F.leaky_relu(conv(x, member), self.slope)
        x = x.flatten(-3)
        # FC bottleneck: the command vectors join the image features here, added (``additive``)
        # or also multiplying them (``film``: feature-wise gains 1 + W_g v, so that a feature
        # can be a product of an image change and a command change: the sign information).
        h_img = self.fc_image(x, member)
        if self.conditioning == "film":
            h_img = h_img * (1.0 + self.fc_gate(vectors, member))
        h = F.leaky_relu(h_img + self.fc_vec(vectors, member), self.slope)
        for layer in self.fc_hidden:
            h = F.leaky_relu(layer(h, member), self.slope)
        return self.fc_out(h, member)


class DynamicsEnsemble(nn.Module):
    """Ensemble of ``E`` CNN models of the next observation.

    Member ``m`` predicts ``o_{t+1}`` from the images ``(o_t, o_{t-1})`` and two command vectors:
    a *context* (what was on the DM during the two images) that joins the image features at the FC
    bottleneck, and the *command* (the new DM command, or its change) that enters the latent
    linearly::

        h   = LReLU(W_img conv(o_t, o_{t-1}) + W_ctx context)      (+ hidden FC layers)
        z   = W_z h + W_cmd command                                  latent, ``hidden`` values

    Decoders (``decoder``):

    * ``quadratic``: ``o_hat = sum_k (F_k z + f_k)^2 + b``, ``k < fields``: the image is the
      squared modulus of focal-plane fields that are linear in the latent, as a coronagraphic
      image is (to first order) in the pupil phase; ``fields = 2`` is one complex field (SVC),
      4 two (the two polarisations of the VVC). For a given state the prediction is an exact
      quadratic function of the command.
    * ``mlp``: ``o_hat = [o_t +] W_out LReLU(z)`` (``residual``: predict the change).

    The returned prediction is always masked: ``mask * o_hat``.
    """

    def __init__(self, n_members: int, image_shape: tuple[int, int], n_context: int, n_command: int,
                 mask: torch.Tensor, channels: Sequence[int], strides: Sequence[int], hidden: int,
                 n_hidden_layers: int, decoder: str = "quadratic", fields: int = 4, residual: bool = True,
                 negative_slope: float = 0.01, masked_output: bool = False, conditioning: str = "additive"):
        super().__init__()
        if decoder not in ("quadratic", "mlp"):
            raise ValueError("decoder must be quadratic or mlp")
        self.n_members, self.image_shape = n_members, tuple(image_shape)
        self.n_context, self.n_command = n_context, n_command
        self.decoder, self.fields, self.residual, self.slope = decoder, int(fields), residual, negative_slope
        n_pix = self.image_shape[0] * self.image_shape[1]
        self.register_buffer("mask", mask.to(torch.float32).reshape(self.image_shape))
        # masked_output: the decoder predicts only the pixels inside the mask (the others are 0
        # anyway); the same predictions at a fraction of the cost of the largest layer.
        self.masked_output = bool(masked_output)
        if self.masked_output:
            self.register_buffer("pixels", torch.nonzero(self.mask.reshape(-1)).reshape(-1))
            n_pix = int(self.pixels.numel())
        self.trunk = EnsembleCnn(n_members, self.image_shape, 2, n_context, hidden, channels, strides, hidden,
                                 n_hidden_layers, conditioning=conditioning)
        self.fc_command = EnsembleLinear(n_members, n_command, hidden)
        if decoder == "quadratic":
            self.fc_fields = EnsembleLinear(n_members, hidden, self.fields * n_pix)
            self.pixel_bias = nn.Parameter(torch.zeros(n_members, 1, n_pix))
        else:
            self.fc_out = EnsembleLinear(n_members, hidden, n_pix, init_scale=0.1)

    def forward(self, obs_now: torch.Tensor, obs_prev: torch.Tensor, context: torch.Tensor, command: torch.Tensor,
                member: Optional[int] = None) -> torch.Tensor:
        """``obs_*``: ``(E, B, ny, nx)`` (or ``(B, ny, nx)`` with ``member``); ``context``
        ``(E, B, n_context)``, ``command`` ``(E, B, n_command)``. Returns ``o_hat_{t+1}`` with the
        shape of ``obs_now``."""
        images = torch.stack([obs_now, obs_prev], dim=-3)
        z = self.trunk(images, context, member) + self.fc_command(command, member)
        if self.decoder == "quadratic":
            f = self.fc_fields(z, member)
            f = f.reshape(f.shape[:-1] + (self.fields, -1))
            bias = self.pixel_bias[member] if member is not None else self.pixel_bias
            out = (f ** 2).sum(-2) + bias
        else:
            out = self.fc_out(F.leaky_relu(z, self.slope), member)
        if self.masked_output:
            full = out.new_zeros(out.shape[:-1] + (self.mask.numel(),))
            full[..., self.pixels] = out
            out = full
        out = out.reshape(obs_now.shape)
        if self.decoder == "mlp" and self.residual:
            out = obs_now + out
        return out * self.mask

    def predict_mean(self, obs_now: torch.Tensor, obs_prev: torch.Tensor, context: torch.Tensor,
                     command: torch.Tensor) -> torch.Tensor:
        """Ensemble mean of ``o_hat_{t+1}`` for one batch ``(B, ...)`` fed to every member."""
        e = self.n_members
        expand = lambda t: t.unsqueeze(0).expand((e,) + tuple(t.shape))  # noqa: E731
        return self(expand(obs_now), expand(obs_prev), expand(context), expand(command)).mean(0)


class Policy(nn.Module):
    """CNN policy: ``(o_t, o_{t-1})`` images and a command vector (``a_{t-1}``, ...) -> increment.

    Returns the command increment in action-scale units, ``(B, n_modes)``, bounded by
    ``max_increment`` through a tanh. The output layer starts small, so the untrained policy
    nearly holds the DM.
    """

    def __init__(self, image_shape: tuple[int, int], n_modes: int, n_vec: int, channels: Sequence[int],
                 strides: Sequence[int], hidden: int, n_hidden_layers: int, max_increment: float,
                 conditioning: str = "additive"):
        super().__init__()
        self.n_modes, self.n_vec, self.max_increment = n_modes, n_vec, float(max_increment)
        self.net = EnsembleCnn(1, tuple(image_shape), 2, n_vec, n_modes, channels, strides, hidden,
                               n_hidden_layers, out_init_scale=0.01, conditioning=conditioning)

    def forward(self, obs_now: torch.Tensor, obs_prev: torch.Tensor, past_actions: torch.Tensor) -> torch.Tensor:
        images = torch.stack([obs_now, obs_prev], dim=-3)
        raw = self.net(images, past_actions, member=0)
        return self.max_increment * torch.tanh(raw)


def per_member_clip_(ensemble: nn.Module, n_members: int, max_norm: float) -> torch.Tensor:
    """Clip the gradient norm of each ensemble member separately (every parameter has a leading
    member axis, possibly merged with the channel axis). Returns the ``(E,)`` norms before clipping."""
    grads = [p.grad.reshape(n_members, -1) for p in ensemble.parameters() if p.grad is not None]
    norms = torch.sqrt(sum((g ** 2).sum(1) for g in grads))
    factor = torch.clamp(max_norm / (norms + 1e-12), max=1.0)
    for g in grads:
        g.mul_(factor[:, None])
    return norms

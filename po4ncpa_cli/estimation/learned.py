"""A learned NCPA estimator: a CNN trained in simulation on an optical model.

What it estimates: the residual ``r_t`` ``(n_total,)`` radians per modelled mode (the DM's modes,
then ``extra_modes`` nuisance modes) of frame ``t``, from that frame, the frame before and the known
change of the DM's shape between them, ``d_t = D_t - D_{t-1}`` (radians per commanded mode: the
diversity that tells the sign of an even radial-order mode behind a vortex). An episode's first
frame has no frame before: its second channel and ``d`` are zeros and a flag says so. The even
modes are estimated up to their common sign (:func:`even_flip`: a frame behind a vortex barely
tells an aberration from that twin); the NCPA of the frame is ``r_t + D_t`` or its twin's
(:meth:`LearnedEstimator.update`, :attr:`LearnedEstimator.twin`).

Inputs: both frames in raw contrast ``y`` (over the star's off-axis peak ``P``), compressed as
``asinh(y / y_0) / asinh(1 / y_0)`` with ``y_0 = sqrt(b) / P`` the background's photon noise
(``b`` photons per pixel); ``d`` over 3 times the per-mode NCPA RMS ``sigma``. Output: ``r / sigma``.
Network (:class:`EstimatorNet`): 3 x 3 convolutions (LeakyReLU) over the two frames, a bottleneck
modulated by the command change and the flag (FiLM: ``h * (1 + a(v)) + b(v)``), two linear layers.

Training: :mod:`.training` (:func:`~.training.train_estimator`), on samples of the model itself.

The trained estimator is one ``torch.save`` file (:meth:`LearnedEstimator.save`): the weights and
a JSON record of the model system it was trained on, the settings and the training's curves,
read back with ``weights_only=True`` (no code in a received file ever runs).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch
from torch import nn

from ..config.limits import int_in, is_int, is_number, number_in
from ..config.records import SettingsRecord
from ..errors import ConfigError, UserError
from ..metrics import mode_classes

#: The file's format tag and version.
FILE_KIND, FILE_VERSION = "po4ncpa-estimator", 1
#: ``estimator.loss``: the modes in units of their own RMS, or the phase in radians
#: (:func:`~.training.loss_per_sample`).
LOSSES = ("whitened", "radians")


@dataclass(frozen=True)
class EstimatorSettings(SettingsRecord):
    """``conf/estimator.yaml``'s ``estimator`` section (each key documented there): the nuisance
    modes, the aberrations' law (``r0_range_m`` metres, shares and scales relative to the model's
    NCPA RMS), the frame before, the star's ``magnitude_offset`` (magnitudes), the network and its
    training (samples, epochs, minibatch, learning rate)."""

    extra_modes: int
    prior_screens: int
    r0_range_m: tuple[float, ...]
    converged_share: float
    converged_scale: tuple[float, ...]
    change_scale: tuple[float, ...]
    no_previous_share: float
    magnitude_offset: tuple[float, ...]
    channels: tuple[int, ...]
    strides: tuple[int, ...]
    hidden: int
    samples: int
    validation_samples: int
    epochs: int
    minibatch: int
    lr: float
    loss: str

    RANGES = {
        "extra_modes": int_in(0, 1000),
        "prior_screens": int_in(1, 100_000),
        "r0_range_m": ((lambda v, c: _pair(v, 0.1, 1e5)), "[low, high] metres, 0.1 <= low <= high <= 1e5"),
        "converged_share": number_in(0, 1),
        "converged_scale": ((lambda v, c: _pair(v, 1e-4, 100)), "[low, high], 1e-4 <= low <= high <= 100"),
        "change_scale": ((lambda v, c: _pair(v, 1e-4, 100)), "[low, high], 1e-4 <= low <= high <= 100"),
        "no_previous_share": number_in(0, 1),
        "magnitude_offset": ((lambda v, c: _pair(v, -10, 20)), "[low, high] magnitudes, -10 <= low <= high <= 20"),
        "channels": ((lambda v, c: _ints(v, 1, 512)), "a non-empty list of integers in [1, 512]"),
        "strides": ((lambda v, c: _ints(v, 1, 4) and len(v) == len(c.estimator.channels)),
                    "a list of integers in [1, 4], one per channel"),
        "hidden": int_in(8, 8192),
        "samples": int_in(16, 2_000_000),
        "validation_samples": int_in(1, 200_000),
        "epochs": int_in(1, 10_000),
        "minibatch": int_in(1, 65_536),
        "lr": number_in(0, 1, open_low=True),
        "loss": ((lambda v, c: v in LOSSES), f"one of {', '.join(LOSSES)}"),
    }


def _pair(v, lo: float, hi: float) -> bool:
    return hasattr(v, "__len__") and len(v) == 2 and all(is_number(x) and lo <= x <= hi for x in v) and v[0] <= v[1]


def _ints(v, lo: int, hi: int) -> bool:
    return hasattr(v, "__len__") and len(v) >= 1 and all(is_int(x) and lo <= x <= hi for x in v)


class EstimatorNet(nn.Module):
    """Two frames ``(B, 2, ny, nx)`` and a vector ``(B, n_commanded + 1)`` (the scaled command change
    and the flag) -> ``(B, n_total)`` (the residual over ``sigma``); module docstring."""

    def __init__(self, image_shape: tuple[int, int], n_commanded: int, n_total: int,
                 channels=(16, 32, 64), strides=(1, 2, 2), hidden: int = 512):
        super().__init__()
        layers, c_in = [], 2
        for c, s in zip(channels, strides):
            layers += [nn.Conv2d(c_in, int(c), 3, stride=int(s), padding=1), nn.LeakyReLU(0.1)]
            c_in = int(c)
        self.conv = nn.Sequential(*layers)
        with torch.no_grad():
            flat = self.conv(torch.zeros((1, 2) + tuple(image_shape))).numel()
        self.bottleneck = nn.Linear(flat, hidden)
        self.film = nn.Linear(n_commanded + 1, 2 * hidden)
        self.head = nn.Sequential(nn.LeakyReLU(0.1), nn.Linear(hidden, hidden), nn.LeakyReLU(0.1),
                                  nn.Linear(hidden, n_total))

    def forward(self, frames: torch.Tensor, vector: torch.Tensor) -> torch.Tensor:
        h = self.bottleneck(self.conv(frames).flatten(1))
        a, b = self.film(vector).chunk(2, dim=1)
        return self.head(h * (1 + a) + b)


class LearnedEstimator:
    """A trained :class:`EstimatorNet` with its units; the interface of :mod:`po4ncpa_cli.estimation`
    (``reset``, ``update``) and :meth:`residual` for whoever holds the frames.

    ``meta``: the record of the model system and of the training (``sigma`` per-mode NCPA RMS
    ``(n_total,)`` radians, ``noise_floor`` ``y_0`` raw contrast, ``n_commanded``, ``n_total``,
    ``image_shape``, ``n_charges``, ``settings``, ``system``, ``curves``)."""

    def __init__(self, net: EstimatorNet, meta: dict[str, Any], device="cpu"):
        self.device = torch.device(device)
        self.net = net.to(self.device).eval()
        self.meta = meta
        self.sigma = torch.as_tensor(meta["sigma"], dtype=torch.float32, device=self.device)
        self.n_commanded, self.n_total = int(meta["n_commanded"]), int(meta["n_total"])
        self.image_shape = tuple(int(v) for v in meta["image_shape"])
        self.floor = float(meta["noise_floor"])
        self._norm = math.asinh(1.0 / self.floor)
        self.flip = even_flip(meta["noll_indices"]).to(self.device)
        #: The last :meth:`update`'s other estimate ``(B, n_total)``: its residual's even modes flipped.
        self.twin: Optional[torch.Tensor] = None
        self.reset()

    # ---- units -------------------------------------------------------------------------------
    def _frames(self, y: torch.Tensor, y_prev: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
        x = torch.stack([y, y_prev * present[:, None]], dim=1).float()
        return (torch.asinh(x / self.floor) / self._norm).reshape((len(y), 2) + self.image_shape)

    def _vector(self, change: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
        d = change[:, :self.n_commanded].float() * present[:, None] / (3 * self.sigma[:self.n_commanded])
        return torch.cat([d, present[:, None].float()], dim=1)

    def whitened(self, y, y_prev, change, present) -> torch.Tensor:
        """The network's output ``(B, n_total)``, the residual over ``sigma`` (float32,
        differentiable), of frames ``y``, ``y_prev`` ``(B, n_det)`` raw contrast, the shape change
        ``change`` ``(B, >= n_commanded)`` radians and ``present`` ``(B,)`` (1 where there is a frame
        before, else 0)."""
        present = present.float()
        return self.net(self._frames(y, y_prev, present), self._vector(change, present))

    def forward(self, y, y_prev, change, present) -> torch.Tensor:
        """:meth:`whitened` in radians ``(B, n_total)``."""
        return self.whitened(y, y_prev, change, present) * self.sigma

    @torch.no_grad()
    def residual(self, y, y_prev, change, present) -> torch.Tensor:
        """:meth:`forward`, with no gradient, as float64."""
        dev = self.device
        args = [torch.as_tensor(a, device=dev) for a in (y, y_prev, change, present)]
        return self.forward(*args).double()

    # ---- the estimator interface ---------------------------------------------------------------
    def reset(self) -> None:
        """New episodes: no frame before."""
        self._previous: Optional[tuple[torch.Tensor, torch.Tensor]] = None

    def update(self, frame: torch.Tensor, dm_shape: torch.Tensor) -> torch.Tensor:
        """The NCPA ``(B, n_total)`` radians of this frame: the residual estimated from it and the one
        before, plus the DM's shape ``dm_shape`` ``(B, n_total)`` radians (``frame``: ``(B, n_det)``
        raw contrast). Leaves :attr:`twin`: the same with the residual's even modes flipped (the
        network estimates them up to their common sign, module docstring)."""
        frame = torch.as_tensor(frame, device=self.device)
        shape = torch.as_tensor(dm_shape, dtype=torch.float64, device=self.device)
        if self._previous is None or len(self._previous[0]) != len(frame):
            prev, change, present = torch.zeros_like(frame), torch.zeros_like(shape), torch.zeros(len(frame))
        else:
            prev, prev_shape = self._previous
            change, present = shape - prev_shape, torch.ones(len(frame))
        self._previous = (frame, shape)
        r = self.residual(frame, prev, change, present.to(self.device))
        self.twin = r * self.flip.double() + shape[:, :self.n_total]
        return r + shape[:, :self.n_total]

    # ---- files ---------------------------------------------------------------------------------
    def save(self, path: Path | str) -> None:
        """Write the estimator to ``path`` (a ``torch.save`` file of tensors and one JSON string)."""
        torch.save({"kind": FILE_KIND, "version": FILE_VERSION, "state": self.net.state_dict(),
                    "meta_json": json.dumps(self.meta)}, path)

    @classmethod
    def load(cls, path: Path | str, device="cpu") -> "LearnedEstimator":
        """The estimator of a file :meth:`save` wrote; anything else is refused in one line
        (:class:`~po4ncpa_cli.errors.UserError`)."""
        path = Path(path)
        if not path.is_file():
            raise UserError(f"agent.estimator={path}: no such file (train one with python -m "
                            "po4ncpa_cli.tools.train_estimator)")
        try:
            blob = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # noqa: BLE001 - any unreadable file is the same one line
            raise UserError(f"agent.estimator={path}: not a po4ncpa estimator file ({type(exc).__name__})") from None
        if not isinstance(blob, dict) or blob.get("kind") != FILE_KIND or blob.get("version") != FILE_VERSION:
            raise UserError(f"agent.estimator={path}: not a po4ncpa estimator file of version {FILE_VERSION}")
        try:
            meta = json.loads(blob["meta_json"])
            st = meta["settings"]
            _check_architecture(st)
            net = EstimatorNet(tuple(meta["image_shape"]), int(meta["n_commanded"]), int(meta["n_total"]),
                               tuple(st["channels"]), tuple(st["strides"]), int(st["hidden"]))
            net.load_state_dict(blob["state"])
            if len(meta["sigma"]) != int(meta["n_total"]) or not float(meta["noise_floor"]) > 0:
                raise ValueError("sigma or noise_floor")
        except (KeyError, TypeError, ValueError, RuntimeError, RecursionError) as exc:
            raise UserError(f"agent.estimator={path}: a damaged estimator file ({type(exc).__name__}: "
                            f"{str(exc).splitlines()[0][:120] if str(exc) else ''})") from None
        if not all(torch.isfinite(v).all() for v in net.state_dict().values()):
            raise UserError(f"agent.estimator={path}: its weights hold NaN or infinite values")
        return cls(net, meta, device)

    def check_model(self, model, where: str = "agent.estimator") -> None:
        """Refuse (one line) a model whose modes, images or vortex charges are not the ones this
        estimator was trained on (:class:`~po4ncpa_cli.optics.model.OpticalModel`)."""
        mine = (self.n_commanded, self.n_total, self.image_shape, int(self.meta["n_charges"]))
        theirs = (model.n_commanded, model.n_total, tuple(model.image_shape), int(model.n_charges))
        if mine != theirs:
            raise ConfigError(f"{where}: the estimator was trained on {mine[0]} DM modes + {mine[1] - mine[0]} "
                              f"nuisance modes, images {mine[2]}, {mine[3]} vortex charge(s); this controller's "
                              f"model has {theirs[0]} + {theirs[1] - theirs[0]}, {theirs[2]}, {theirs[3]} "
                              "(agent.extra_modes and the system must be those of its training)")


def even_flip(noll_indices) -> torch.Tensor:
    """``(n,)`` float32: -1 on the even radial-order modes of ``noll_indices``, 1 elsewhere. Behind a
    vortex a frame barely tells ``phi`` from its twin ``-phi(-x)``, whose coefficients are these
    signs times ``phi``'s (odd radial orders keep their sign under the point reflection)."""
    return torch.as_tensor(np.where(mode_classes(np.asarray(noll_indices)) == "even", -1.0, 1.0), dtype=torch.float32)


def _check_architecture(st: dict) -> None:
    """A received file's architecture within the ranges a trained one can have (no memory bomb)."""
    for key in ("channels", "strides", "hidden"):
        test, allowed = EstimatorSettings.RANGES[key]
        ok = test(st[key], None) if key != "strides" else _ints(st[key], 1, 4) and len(st[key]) == len(st["channels"])
        if not ok:
            raise ValueError(f"estimator {key}={st[key]!r} is not {allowed}")

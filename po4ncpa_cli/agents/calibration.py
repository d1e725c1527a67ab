"""Calibrating the optical model from frames and the commands that produced them: the DM's gain
per mode, the flux and the Lyot stop's registration.

The phase-diversity controller sees the instrument through an
:class:`~po4ncpa_cli.optics.model.OpticalModel` of the nominal system. When the DM's shape is not
its command (a gain error per mode, ``dm.gain``, ``dm.gain_rms``) every diversity the commands
provide is mis-scaled; when the Lyot stop is rotated or shifted the model's images are wrong.
:func:`fit_calibration` estimates, by maximum likelihood under photon + background noise (the
frames' likelihood of the phase-diversity fit, :class:`~po4ncpa_cli.estimation.likelihood.FrameLikelihood`),
jointly:

* ``g`` ``(n_modes,)``: the DM's gain per mode (shape = ``g`` x command);
* ``s``: the flux over the model's (the star's photons and the throughput, 1 when nominal);
* ``a_e`` ``(n_total,)`` metres per episode ``e``: each episode's static residual aberration
  (NCPA plus anything the DM does not command, in the model's modes), a nuisance parameter.

Model of frame ``t`` of episode ``e``: ``y = s P I(a_e - g * c_t) + offset`` with ``I`` the model's
raw-contrast image, ``P`` its off-axis peak in photons, ``c_t`` the DM command during the frame and
``offset`` the background the camera leaves in (0 when it subtracts it). For a moving NCPA ``a_e``
is one unknown per block of frames, and with a motion model's maps ``M_p`` frame ``p`` of a block
sees ``M_p a_b`` (``a_b`` the block's last frame's aberration) instead of ``a_b`` itself. Weights
``1 / (b + max(y - offset, 0))`` photons^-2 from the data (held fixed): the star's and the
background's photon noise, the background counted once whether the camera subtracts it or not.
The commands are the diversity: a gain is
identifiable only from frames whose commands differ. Minimised with L-BFGS on the exact
(autograd) derivative, every unknown at once, from ``g = 1``, ``s = 1``, ``a = 0`` and an
estimate of the ``a_e`` with ``g`` held at 1 first.

The Lyot stop's registration (rotation, shift) changes the operators themselves, not a term of
the model: :func:`fit_registration` profiles the likelihood over it, one coordinate at a time on
a grid (a model built per candidate: rotation, x and y shift, rotation again on a finer grid),
refines each by a parabola through the grid's best point and its neighbours, and returns the
calibration at the refined registration.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Optional, Sequence

import numpy as np
import torch

from ..estimation.likelihood import FrameLikelihood
from ..optics.model import OpticalModel
from ..optics.system import OpticalSystem


@dataclass
class Calibration:
    """What :func:`fit_calibration` found (NumPy, SI units)."""

    #: DM gain per commanded mode ``(n_modes,)`` (shape over command).
    dm_gain: np.ndarray
    #: Flux over the model's nominal flux.
    flux_scale: float
    #: Each episode's residual aberration ``(episodes, n_blocks, n_total)`` metres in the model's modes
    #: (``n_blocks = 1``: static over the episode).
    aberration_m: np.ndarray
    #: Weighted residual sum of squares per pixel and frame at the optimum (about 1 for a fit to the noise).
    reduced_chi2: float


def _lbfgs(params, loss_fn, iterations: int) -> None:
    opt = torch.optim.LBFGS(params, lr=1.0, max_iter=iterations, history_size=20, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-12, tolerance_change=1e-15)

    def closure():
        opt.zero_grad()
        loss = loss_fn()
        loss.backward()
        return loss

    opt.step(closure)



def frames_to_block_end(n_frames: int, block: int) -> np.ndarray:
    """``(n_frames,)`` int: how many frames each frame of an episode comes before the last frame of
    its block of ``block`` consecutive frames (a last block of fewer frames ends at the episode's
    last frame): ``frames_to_block_end(6, 4) = [3, 2, 1, 0, 1, 0]``."""
    t = np.arange(n_frames)
    return np.minimum((t // block + 1) * block, n_frames) - 1 - t

def fit_calibration(model: OpticalModel, frames: np.ndarray, commands_m: np.ndarray, background_photons: float,
                    offset_photons: float = 0.0, iterations: int = 200, dm_gain0: Optional[np.ndarray] = None,
                    flux_scale0: float = 1.0, aberration0_m: Optional[np.ndarray] = None,
                    frames_per_aberration: Optional[int] = None,
                    frame_maps: Optional[np.ndarray] = None) -> Calibration:
    """Maximum-likelihood DM gains, flux and per-episode aberrations (module docstring).

    ``frames`` ``(E, T, ny, nx)`` or ``(E, T, n_det)`` photons per pixel (what the camera gave);
    ``commands_m`` ``(E, T, n_modes)`` metres: the DM's command during each frame;
    ``background_photons``: the background per pixel (its photon noise weighs the fit);
    ``offset_photons``: the background left in the frames (0 if the camera subtracts it).
    ``dm_gain0`` ``(n_modes,)``, ``flux_scale0``, ``aberration0_m`` ``(E, n_blocks, n_total)``
    metres: where the fit starts (default 1, 1, 0; a start from an observer's estimates of the
    aberrations skips the first, gains-held pass). ``frames_per_aberration``: the aberration is
    one per block of this many consecutive frames of an episode (dynamic NCPA; ``None``: one per
    episode, ``n_blocks = 1``). ``frame_maps`` ``(frames_per_aberration, n_total, n_total)``,
    oldest first, the last the identity (a motion model's backward maps): a frame ``j`` frames
    before its block's last frame sees ``frame_maps[-1 - j] a``, ``a`` the aberration of that
    last frame (a last block of fewer frames ends at the episode's last frame; ``None``: every
    frame of a block sees the same ``a``).
    """
    E, T = frames.shape[:2]
    y = torch.as_tensor(np.asarray(frames, dtype=float).reshape(E * T, -1), dtype=torch.float64, device=model.device)
    c = model.radians(np.asarray(commands_m, dtype=float).reshape(E * T, -1))                      # (E T, n_modes)
    if c.shape[1] != model.n_commanded or y.shape[1] != model.n_det:
        raise ValueError(f"frames {tuple(frames.shape)} and commands {tuple(np.shape(commands_m))} do not fit a model of "
                         f"{model.n_commanded} modes and {model.n_det} pixels")
    likelihood = FrameLikelihood(model.peak_photons, background_photons, offset_photons)
    y, w = likelihood.observe(y, dtype=torch.float64)                                   # raw contrast, its weights
    block = T if frames_per_aberration is None else max(1, min(int(frames_per_aberration), T))
    n_blocks = -(-T // block)
    episode = (torch.arange(E, device=model.device)[:, None] * n_blocks
               + torch.arange(T, device=model.device)[None] // block).reshape(-1)               # (E T,) block index
    dev = dict(dtype=torch.float64, device=model.device)
    maps = None
    if frame_maps is not None:
        maps = torch.as_tensor(np.asarray(frame_maps, dtype=float), **dev)
        if frames_per_aberration is None or maps.shape != (block, model.n_total, model.n_total):
            raise ValueError(f"frame_maps {tuple(maps.shape)} do not fit blocks of {frames_per_aberration} frames of "
                             f"{model.n_total} modes")
        distance = torch.as_tensor(frames_to_block_end(T, block), device=model.device)
        maps = maps[block - 1 - distance].repeat(E, 1, 1)                                         # (E T, n, n)
    a0 = (torch.zeros((E * n_blocks, model.n_total), **dev) if aberration0_m is None else
          model.radians(np.asarray(aberration0_m, dtype=float).reshape(E * n_blocks, model.n_total)))
    a = a0.clone().requires_grad_(True)
    g0 = np.ones(model.n_commanded) if dm_gain0 is None else np.asarray(dm_gain0, dtype=float)
    log_g = torch.as_tensor(np.log(g0), **dev).requires_grad_(True)
    log_s = torch.tensor(float(np.log(flux_scale0)), **dev).requires_grad_(True)

    def loss():
        shape = torch.cat([torch.exp(log_g) * c, torch.zeros((E * T, model.n_extra), dtype=c.dtype, device=c.device)], 1)
        seen = a[episode] if maps is None else torch.einsum("fij,fj->fi", maps, a[episode])
        return 0.5 * likelihood.cost(y, w, torch.exp(log_s) * model.images(seen - shape).double()).sum()

    if aberration0_m is None:
        _lbfgs([a], loss, iterations)                  # the aberrations of the nominal model first
    _lbfgs([a, log_g, log_s], loss, iterations)         # then everything at once
    with torch.no_grad():
        chi2 = 2.0 * float(loss()) / y.numel()
        return Calibration(dm_gain=torch.exp(log_g).cpu().numpy(), flux_scale=float(torch.exp(log_s)),
                           aberration_m=a.cpu().numpy().reshape(E, n_blocks, -1) / model.phase_per_m,
                           reduced_chi2=chi2)


@dataclass
class Registration:
    """What :func:`fit_registration` found: the Lyot stop's registration and the calibration there."""

    rotation_deg: float
    shift: tuple[float, float]
    calibration: Calibration
    #: Every candidate tried: ``(rotation_deg, shift_x, shift_y, reduced chi-square)``.
    tried: list[tuple[float, float, float, float]]


def registered(optics: OpticalSystem, rotation_deg: float, shift: Sequence[float]) -> OpticalSystem:
    """``optics`` with its Lyot stop rotated by ``rotation_deg`` and shifted by ``shift`` (units of D)."""
    lyot = replace(optics.coronagraph.lyot, rotation_deg=float(rotation_deg), shift=[float(v) for v in shift])
    return replace(optics, coronagraph=replace(optics.coronagraph, lyot=lyot))


def _parabola_minimum(x: Sequence[float], y: Sequence[float]) -> float:
    """The minimum of the parabola through the lowest point of ``(x, y)`` (a grid) and its two
    neighbours; the grid's best point at an edge or where the three are not convex."""
    i = int(np.argmin(y))
    if i == 0 or i == len(x) - 1:
        return float(x[i])
    (x0, x1, x2), (y0, y1, y2) = x[i - 1:i + 2], y[i - 1:i + 2]
    den = (x0 - x1) * (x0 - x2) * (x1 - x2)
    a = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1)) / den
    b = (x2 ** 2 * (y0 - y1) + x1 ** 2 * (y2 - y0) + x0 ** 2 * (y1 - y2)) / den
    return float(x1) if a <= 0 else float(np.clip(-b / (2 * a), x0, x2))


def fit_registration(optics: OpticalSystem, frames: np.ndarray, commands_m: np.ndarray, background_photons: float,
                     offset_photons: float = 0.0, rotations_deg: Sequence[float] = (-4, -2, 0, 2, 4),
                     shifts: Sequence[float] = (-0.02, -0.01, 0.0, 0.01, 0.02), refine_deg: Sequence[float] = (-1, 0, 1),
                     n_extra: int = 0, iterations: int = 200, device="cpu", dtype=torch.complex64) -> Registration:
    """The Lyot stop's rotation (degrees) and shift (units of D) of largest likelihood, with the DM
    gains and flux fitted at each candidate (:func:`fit_calibration`): rotation on its grid (stop
    not shifted), then the x shift, then the y shift, then the rotation again on the finer
    ``refine_deg`` about its value (empty: no second pass), each refined by a parabola; the
    calibration is fitted again at the refined registration. ``optics``: the nominal system (its
    own registration is where the grids are centred)."""
    tried = []
    lyot = optics.coronagraph.lyot
    best = {"rotation": float(lyot.rotation_deg), "x": float(lyot.shift[0]), "y": float(lyot.shift[1])}

    def fit(rotation, x, y) -> Calibration:
        model = OpticalModel(registered(optics, rotation, (x, y)), n_extra=n_extra, device=device, dtype=dtype)
        cal = fit_calibration(model, frames, commands_m, background_photons, offset_photons, iterations)
        tried.append((float(rotation), float(x), float(y), cal.reduced_chi2))
        return cal

    passes = [("rotation", rotations_deg), ("x", shifts), ("y", shifts)] + ([("rotation", refine_deg)] if refine_deg else [])
    for key, grid in passes:
        values = [best[key] + float(v) for v in grid]
        chi2 = [fit(**{**best, key: v}).reduced_chi2 for v in values]
        best[key] = _parabola_minimum(values, chi2)
    cal = fit(best["rotation"], best["x"], best["y"])
    return Registration(rotation_deg=best["rotation"], shift=(best["x"], best["y"]), calibration=cal, tried=tried)

"""Statistics of NCPA screens: per screen (RMS, open-loop and fitting Strehl) and per mode.

Both draw their screens from seed streams of their own (:mod:`.screens`), so neither touches the
training or evaluation screens.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Optional

import numpy as np

from ..config.sections import NcpaSpec
from ..optics.camera import frame_time_s
from ..optics.system import OpticalSystem
from .screens import STREAM_ACTION_SCALE, STREAM_NCPA, NcpaScreen, episode_seed


def screen_statistics(optics: OpticalSystem, ncpa: NcpaSpec, n_screens: int, seed: int) -> dict[str, np.ndarray]:
    """Per-screen statistics of ``n_screens`` static screens of ``ncpa`` (episodes 0..n-1 of ``seed``).

    Returns arrays of shape ``(n_screens,)``: ``rms_m`` (piston removed), ``tt_removed_rms_m``,
    ``open_loop_strehl``, ``fitting_strehl`` (after the weighted least-squares fit of the modes),
    and ``fitting_rms_m``.
    """
    screen = NcpaScreen(optics, replace(ncpa, mode="static"), frame_time_s(optics.camera))
    out: dict[str, list] = {k: [] for k in ("rms_m", "tt_removed_rms_m", "open_loop_strehl", "fitting_strehl", "fitting_rms_m")}
    for k in range(n_screens):
        screen.reset(episode_seed(seed, k, STREAM_NCPA))
        opd = screen.opd
        coeffs = optics.project(opd)
        fit_res = opd - optics.opd_from_coeffs(coeffs)
        tt = np.zeros_like(coeffs)
        tt[: min(2, len(tt))] = coeffs[: min(2, len(tt))] if optics.dm.first_noll == 2 else 0.0
        out["rms_m"].append(optics.rms(opd))
        out["tt_removed_rms_m"].append(optics.rms(opd - optics.opd_from_coeffs(tt)))
        out["open_loop_strehl"].append(optics.strehl(opd))
        out["fitting_strehl"].append(optics.strehl(fit_res))
        out["fitting_rms_m"].append(optics.rms(fit_res))
    return {k: np.asarray(v, dtype=float) for k, v in out.items()}



def estimate_mode_std(optics: OpticalSystem, ncpa: NcpaSpec, n_screens: int, seed: int,
                      modes: Optional[np.ndarray] = None, stream: int = STREAM_ACTION_SCALE,
                      one_frame_change: bool = False) -> np.ndarray:
    """Per-mode RMS (metres, ``(n_modes,)``) of the NCPA modal coefficients over ``n_screens``
    screens of ``ncpa`` (at frame 0) drawn from their own seed stream ``stream`` (independent of
    training and evaluation screens). Zero-mean by symmetry, so the RMS about zero is the standard
    deviation. ``modes`` ``(k, npix)``: another basis, orthonormal under the aperture weights (e.g.
    the DM's modes and nuisance modes after them), instead of the DM's; the result is then ``(k,)``.
    ``one_frame_change``: the RMS of the change from frame 0 to frame 1 instead (zero for static NCPA)."""
    screen = NcpaScreen(optics, ncpa, frame_time_s(optics.camera))
    basis = optics.modes if modes is None else np.asarray(modes)
    coeffs = []
    for k in range(int(n_screens)):
        screen.reset(np.random.SeedSequence([int(seed), int(stream), k]))
        opd = screen.next_opd - screen.opd if one_frame_change else screen.opd
        coeffs.append((opd * optics.pupil_weights) @ basis.T)
    return np.sqrt(np.mean(np.square(coeffs), axis=0))


def estimate_motion(optics: OpticalSystem, ncpa: NcpaSpec, modes: np.ndarray, seed: int, stream: int,
                    sequences: int, frames: int, max_lag: int,
                    ridge: float = 1e-2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The NCPA's motion as linear maps of its modal coefficients in the basis ``modes`` ``(n, npix)``
    (orthonormal under the aperture weights), fitted by least squares on ``sequences`` dynamic
    sequences of ``frames`` frames of ``ncpa`` drawn from the seed stream ``stream`` (never a
    training or evaluation screen). Returns ``forward`` ``(n, n)``, the best linear prediction of
    the next frame's coefficients from this frame's (``phi_{t+1} ~ forward phi_t``), ``backward``
    ``(max_lag + 1, n, n)``, of frame ``t - j``'s from frame ``t``'s (``phi_{t-j} ~ backward[j]
    phi_t``, ``backward[0] = I``), and ``process`` ``(n, n)``, the covariance of ``forward``'s
    one-frame error (metres squared). Frozen flow moves a screen across the pupil, so the maps mix
    modes (a shifted defocus has tilt). ``ridge``: Tikhonov term on the change (``L - I``) with
    the inputs whitened by their RMS per mode: the maps are applied to estimates, not to exact
    coefficients, and shrink towards persistence (no motion) where the data do not ask for more."""
    if ncpa.mode != "dynamic":
        raise ValueError("estimate_motion needs dynamic NCPA")
    screen = NcpaScreen(optics, ncpa, frame_time_s(optics.camera))
    basis = np.asarray(modes)
    seq = []
    for k in range(int(sequences)):
        screen.reset(np.random.SeedSequence([int(seed), int(stream), k]))
        one = []
        for _ in range(int(frames)):
            one.append((screen.opd * optics.pupil_weights) @ basis.T)
            screen.advance()
        seq.append(one)
    phi = np.asarray(seq)                                                    # (S, T, n) metres
    n = phi.shape[2]
    std = phi.reshape(-1, n).std(0).clip(min=1e-30)

    def regress(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """``L = I + W`` ``(n, n)``, ``W`` minimising ``mean |y - x - W x|^2 + ridge |W diag(std)|^2``
        (rows of ``x``, ``y`` are samples)."""
        xs = x / std
        gram = xs.T @ xs / len(xs) + float(ridge) * np.eye(n)
        return np.eye(n) + (np.linalg.solve(gram, xs.T @ (y - x) / len(xs)) / std[:, None]).T

    flat = lambda a: a.reshape(-1, n)  # noqa: E731
    x, y = flat(phi[:, :-1]), flat(phi[:, 1:])
    forward = regress(x, y)
    err = y - x @ forward.T
    backward = [np.eye(n)] + [regress(flat(phi[:, j:]), flat(phi[:, :-j])) for j in range(1, int(max_lag) + 1)]
    return forward, np.asarray(backward), err.T @ err / len(err)

"""What a trained policy does (``po4ncpa analyze``), from an evaluation's episode files and the run.

* **Temporal PSD and rejection** (dynamic evaluations): per mode, the Welch PSD of the modal
  residual ``err = NCPA - DM`` over the retained frames of each episode (``scipy.signal.welch``,
  segments of ``nperseg`` frames), averaged over episodes; the open loop's residual is the NCPA
  itself. The closed-loop rejection of a controller is its residual PSD over open loop's, summed
  over the modes (and per mode class); :func:`crossing_frequency` is the lowest frequency at
  which it reaches 1 (below it the controller rejects the NCPA, above it amplifies it). For an
  oracle that puts on the DM the NCPA of the frame before (fitting + delay: an integrator of gain
  1 with a one-frame delay) the residual is ``NCPA_t - NCPA_(t-1)`` and the rejection
  ``|1 - exp(-2 pi i f T)|^2 = 4 sin^2(pi f T)``, crossing 1 at ``f = 1 / (6 T)`` (tested).
* **Step response** (any trained controller): episodes whose NCPA is a single mode ``+-a`` on an
  otherwise flat wavefront (``Simulator.reset_one(..., ncpa_coeffs=...)``); per mode and sign,
  the gain (mean DM coefficient of that mode over the last frames, over ``a``), whether its
  sign is right, and the frames to settle (the first frame from which the mode's residual stays
  within ``settle_fraction`` of ``a``).
* **Mean command** per mode over the retained frames of the static or dynamic evaluation, with
  the mean modal error and its standard error: a mean error many standard errors from zero is a
  fixed offset the policy keeps (the paper's question whether it "introduces a fixed diversity").

Units: coefficients in metres (nm in the outputs), frequencies in Hz, frames of
``1 / camera.frame_rate_hz`` seconds.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import numpy as np

from .io.storage import read_episodes
from .io.files import StorageError
from .metrics import NM, mode_classes, modal_errors, retained

#: Step amplitude (metres RMS) of the step-response episodes and the settling band (fraction of it).
STEP_M = 100e-9
SETTLE_FRACTION = 0.2


def residual_psd(err: np.ndarray, frame_rate_hz: float, nperseg: int) -> tuple[np.ndarray, np.ndarray]:
    """``(f (F,) Hz, psd (F, n_modes) m^2 / Hz)``: Welch PSD of each mode of ``err`` ``(E, T, n)``,
    mean over the episodes (a straight line removed from each segment: ``detrend="linear"``, which keeps the steep low-frequency power from leaking into the higher bins)."""
    from scipy.signal import welch

    f, p = welch(err, fs=float(frame_rate_hz), nperseg=int(min(nperseg, err.shape[1])), axis=1, detrend="linear")
    return f, p.mean(axis=0)


def crossing_frequency(f: np.ndarray, rejection: np.ndarray) -> Optional[float]:
    """Lowest frequency (Hz) where ``rejection`` ``(F,)`` reaches 1, linearly interpolated (the DC bin
    left out); None if it stays below 1."""
    for i in range(1, len(f)):
        if rejection[i] >= 1.0:
            if i == 1 or rejection[i - 1] >= 1.0:
                return float(f[i])
            a, b = np.log(max(rejection[i - 1], 1e-300)), np.log(rejection[i])
            return float(f[i - 1] + (f[i] - f[i - 1]) * (0.0 - a) / (b - a))
    return None


def read_coefficients(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """``(ncpa_coeffs, dm_coeffs)`` of a controller's episode file, each ``(episodes, frames, n)``
    metres; :class:`StorageError` (one line naming the file, episode and dataset) if a value is NaN
    or infinite (a damaged or edited file: no spectrum or mean means anything then)."""
    eps, _ = read_episodes(path, ["ncpa_coeffs", "dm_coeffs"])
    for i, e in enumerate(eps):
        for key in ("ncpa_coeffs", "dm_coeffs"):
            if not np.all(np.isfinite(e[key])):
                raise StorageError(f"{path}: episode {e.get('episode', i)} holds NaN or inf in {key} (expected finite metres)")
    return np.stack([e["ncpa_coeffs"] for e in eps]), np.stack([e["dm_coeffs"] for e in eps])


def rejection_curves(files: Mapping[str, Path], discard: int, frame_rate_hz: float,
                     noll: Sequence[int], nperseg: int = 128) -> dict[str, Any]:
    """Residual PSDs of the controllers of ``files`` (controller -> its episode file) and their
    rejection against open loop (module docstring): ``{"f": (F,), "open_loop": psd (F, n), name:
    {"psd", "rejection" (F,), "rejection_<class>", "crossing_hz"}}``."""
    classes = mode_classes(noll)
    out: dict[str, Any] = {}
    for name, path in files.items():  # each file read once; every controller saw the same screens
        ncpa, dm = read_coefficients(path)
        err = retained(modal_errors(ncpa, dm), discard)
        if not out:
            f, ol = residual_psd(retained(ncpa, discard), frame_rate_hz, nperseg)
            out.update(f=f, open_loop=ol)
        _, psd = residual_psd(err, frame_rate_hz, nperseg)
        entry = {"psd": psd, "rejection": psd.sum(1) / ol.sum(1)}
        for c in ("tip_tilt", "odd", "even"):
            if np.any(classes == c):
                entry[f"rejection_{c}"] = psd[:, classes == c].sum(1) / ol[:, classes == c].sum(1)
        entry["crossing_hz"] = crossing_frequency(f, entry["rejection"])
        out[name] = entry
    return out


def step_response(sim, agent, amplitude_m: float = STEP_M, settle_fraction: float = SETTLE_FRACTION,
                  seed: int = 0, first_episode: int = 200000) -> dict[str, np.ndarray]:
    """The controller's answer to a static single-mode NCPA of ``+-amplitude_m``, every mode.

    ``sim`` must have ``2 n_modes`` sub-environments (its own ``sim.episode_steps`` frames); episode
    ``first_episode + k`` of ``seed`` gives the photon noise. Returns ``gain`` ``(2, n)`` (rows: +a,
    -a; the DM's shape in that mode over the last quarter of the frames, over the step), ``sign_right``
    ``(2, n)`` bool, ``settle_frames`` ``(2, n)`` (frames until the mode's residual stays within
    ``settle_fraction * amplitude_m``; -1 if it never does) and ``dm`` ``(2, n, T)`` metres."""
    n = sim.optics.n_modes
    if sim.num_envs != 2 * n:
        raise ValueError(f"the step-response simulator needs {2 * n} sub-environments, has {sim.num_envs}")
    steps = int(sim.episode_steps)
    target = np.zeros((2 * n, n))
    for k in range(n):
        target[k, k], target[n + k, k] = amplitude_m, -amplitude_m
    for b in range(2 * n):
        sim.reset_one(b, seed, first_episode + b, ncpa_coeffs=target[b])
    obs, _, info = sim.observe()
    agent.begin_episode(obs, info)
    dm = [np.zeros(2 * n)]
    for _ in range(steps):
        sim.step_dm(agent.act(obs, info))
        obs, _, info = sim.observe()
        shape = info.get("dm_shape_coeffs", info["dm_coeffs"])     # what the DM did (gain x command)
        dm.append(shape[np.arange(2 * n), np.arange(2 * n) % n])
    dm = np.stack(dm, axis=1).reshape(2, n, steps + 1)                    # (sign, mode, frame)
    step = np.array([amplitude_m, -amplitude_m])[:, None]
    tail = max(1, (steps + 1) // 4)
    gain = dm[..., -tail:].mean(-1) / step
    inside = np.abs(step[..., None] - dm) <= settle_fraction * amplitude_m
    settle = np.full((2, n), -1)
    for s in range(2):
        for k in range(n):
            bad = np.flatnonzero(~inside[s, k])
            settle[s, k] = 0 if bad.size == 0 else (bad[-1] + 1 if bad[-1] + 1 <= steps else -1)
    return {"gain": gain, "sign_right": gain > 0, "settle_frames": settle, "dm": dm}


def mean_commands(path: Path, discard: int) -> dict[str, np.ndarray]:
    """Per mode over the retained frames of a controller's episode file: mean command and mean modal
    error (metres) and the error's standard error (frames of one episode counted as one sample
    each episode: ``std over episodes of the episode means / sqrt(episodes)``)."""
    ncpa, commands = read_coefficients(path)
    dm = retained(commands, discard)
    err = retained(modal_errors(ncpa, commands), discard)
    per_episode = err.mean(axis=1)
    n_eps = len(ncpa)
    sem = per_episode.std(axis=0, ddof=1) / np.sqrt(n_eps) if n_eps > 1 else np.full(err.shape[-1], np.nan)
    return {"mean_command": dm.mean(axis=(0, 1)), "mean_error": err.mean(axis=(0, 1)), "error_sem": sem}


def nm(x) -> np.ndarray:
    return np.asarray(x) * NM


def summarize(curves: Optional[dict], responses: dict[str, dict], mean: Optional[dict], mean_of: str,
              noll: Sequence[int], steps: int, nperseg: int, amplitude_m: float = STEP_M,
              settle_fraction: float = SETTLE_FRACTION, offset_floor_m: float = 5e-9) -> dict[str, Any]:
    """``analysis.json``: per controller the rejection's crossing frequency (dynamic runs) and the
    step response's gain, sign and settling in numbers; the modes the ``mean_of`` controller keeps
    a fixed offset on (``|mean error| > 3`` standard errors and ``> offset_floor_m``)."""
    out: dict[str, Any] = {"step_nm": amplitude_m * NM, "step_frames": int(steps), "settle_fraction": settle_fraction,
                           "nperseg": int(nperseg), "mean_of": mean_of, "noll_indices": [int(j) for j in noll],
                           "controllers": {}}
    for name, r in responses.items():
        settle = r["settle_frames"]
        ok = settle[settle >= 0]
        entry = {"step_gain_median": float(np.median(r["gain"])), "step_gain_min": float(r["gain"].min()),
                 "step_gain_max": float(r["gain"].max()), "step_sign_right": int(r["sign_right"].sum()),
                 "step_cases": int(r["sign_right"].size), "step_never_settled": int((settle < 0).sum()),
                 "step_settle_median": float(np.median(ok)) if ok.size else None,
                 "step_gain": r["gain"].tolist(), "step_settle_frames": settle.tolist()}
        if curves is not None and name in curves:
            entry["crossing_hz"] = curves[name]["crossing_hz"]
            entry["rejection"] = curves[name]["rejection"].tolist()
        out["controllers"][name] = entry
    if curves is not None:
        out["frequency_hz"] = curves["f"].tolist()
    if mean is not None:
        err, sem = mean["mean_error"], mean["error_sem"]
        fixed = (np.abs(err) > 3 * sem) & (np.abs(err) > offset_floor_m)
        out["controllers"].setdefault(mean_of, {})["fixed_offset_noll"] = [int(j) for j in np.asarray(noll)[fixed]]
        out["mean_command_nm"] = nm(mean["mean_command"]).tolist()
        out["mean_error_nm"] = nm(err).tolist()
        out["mean_error_sem_nm"] = nm(sem).tolist()
    return out

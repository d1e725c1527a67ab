"""The report's figures (PNG, written atomically), from an evaluation's ``summary.json`` and episode files.

* ``modal_rms.png``: RMS modal error per Noll mode of the trained agent (Eq. 6); even radial
  orders orange, odd blue (paper Fig. 3);
* ``modal_mean.png``: mean modal error with the standard deviation as error bars (Eq. 4, 5;
  paper Fig. 5);
* ``psf_contrast.png``: noise-free coronagraphic images of the agent, open loop, fitting and
  fitting + delay (static: the last frame of the last episode; dynamic: the time average over
  the retained frames, as in the paper's Fig. 4 and 6) above their raw contrast curves;
* ``training_curve.png``: the training log (``po4ncpa train`` draws the same figure as it runs).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from ..io.storage import StorageError, atomic_path, read_episodes

LABELS = {"po4ncpa": "PO4NCPA", "open_loop": "open loop", "fitting": "fitting", "fitting_delay": "fitting + delay"}
COLORS = {"po4ncpa": "tab:red", "open_loop": "tab:gray", "fitting": "tab:green", "fitting_delay": "tab:purple"}
EVEN_COLOR, ODD_COLOR = "tab:orange", "tab:blue"
#: The figures of a report, in order.
FIGURES = ("modal_rms.png", "modal_mean.png", "psf_contrast.png", "training_curve.png")


def label(name: str) -> str:
    return LABELS.get(name, name)


def controller_order(summary: dict) -> list[str]:
    """Controllers in evaluation order (the agent first), as recorded in ``summary.json``."""
    order = [n for n in summary.get("controller_order", []) if n in summary["controllers"]]
    return order + sorted(n for n in summary["controllers"] if n not in order)



def read_episode_images(path: Path, names: tuple[str, ...] = ("mean_image_noiseless", "final_image_noiseless")):
    """``{name: (X, ny, nx)}`` per-episode images of an episode file, without loading the frames.

    :class:`StorageError` (one line) unless the file follows the layout
    (:func:`~po4ncpa_cli.io.storage.read_episodes`) and every episode holds every ``names`` as one
    finite ``(ny, nx)`` image of the same shape, in at least one episode."""
    episodes, _ = read_episodes(path, datasets=names)
    if not episodes:
        raise StorageError(f"{path}: no episodes in the file")
    images = {n: [np.asarray(ep[n], dtype=float) for ep in episodes] for n in names}
    for n, arrays in images.items():
        shape = arrays[0].shape
        if len(shape) != 2 or 0 in shape or any(a.shape != shape for a in arrays):
            raise StorageError(f"{path}: dataset {n} is not one image of the same shape per episode (shape {shape})")
        if not all(np.isfinite(a).all() for a in arrays):
            raise StorageError(f"{path}: dataset {n} holds NaN or inf")
    return {n: np.stack(arrays) for n, arrays in images.items()}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    _plt().close(fig)
    return path


def _parity_colors(orders) -> list[str]:
    return [EVEN_COLOR if n % 2 == 0 else ODD_COLOR for n in orders]


def _parity_legend(ax) -> None:
    from matplotlib.patches import Patch

    ax.legend(handles=[Patch(color=EVEN_COLOR, label="even radial order"), Patch(color=ODD_COLOR, label="odd radial order")],
              loc="upper right")


def _modal_bars(summary: dict, controller: str, path: Path, values: str, errors: Optional[str], ylabel: str,
                what: str) -> Path:
    """Bars of ``summary[controllers][controller][values]`` (nm) against Noll index, coloured by radial order parity."""
    plt = _plt()
    s = summary["controllers"][controller]
    noll = summary["noll_indices"]
    fig, ax = plt.subplots(figsize=(10, 3.8))
    ax.bar(noll, s[values], yerr=None if errors is None else s[errors], color=_parity_colors(summary["radial_orders"]),
           width=0.8, error_kw={"elinewidth": 0.8, "capsize": 1.5, "ecolor": "k"})
    ax.axhline(0, color="k", lw=0.6)
    ax.set_xlabel("Noll index")
    ax.set_ylabel(ylabel)
    ax.set_title(f"{label(controller)}, {summary['coronagraph'].upper()} {summary['ncpa_mode']}: {what}")
    ax.set_xlim(min(noll) - 1, max(noll) + 1)
    ax.grid(axis="y", alpha=0.3)
    _parity_legend(ax)
    fig.tight_layout()
    return _save(fig, path)


def figure_modal_rms(summary: dict, controller: str, path: Path) -> Path:
    median = summary["controllers"][controller]["median_rmse_nm"]
    return _modal_bars(summary, controller, path, "modal_rms_nm", None, "RMS modal error [nm]",
                       f"RMS modal error (median RMSE {median:.1f} nm)")


def figure_modal_mean(summary: dict, controller: str, path: Path) -> Path:
    return _modal_bars(summary, controller, path, "modal_mean_nm", "modal_std_nm", "mean modal error [nm]",
                       "mean modal error +- standard deviation")


def figure_psf_contrast(summary: dict, primary: str, eval_dir: Path, path: Path) -> Path:
    """Coronagraphic images (top) and raw contrast curves (bottom) of every controller; the
    contrast of ``primary``'s observed frames dashed."""
    plt = _plt()
    cfg = summary["config"]
    names = controller_order(summary)
    static = summary["ncpa_mode"] == "static"
    peak = summary["reference"]["offaxis_peak_photons"]
    ext = float(cfg["camera"]["field_lambda_d"])
    images = {}
    for name in names:
        data = read_episode_images(Path(eval_dir) / summary["files"][name])
        images[name] = data["final_image_noiseless"][-1] if static else data["mean_image_noiseless"].mean(axis=0)
    fig = plt.figure(figsize=(3.0 * max(len(names), 2), 7.0), layout="constrained")
    grid = fig.add_gridspec(2, len(names), height_ratios=[1, 1.25])
    logs = {n: np.log10(np.maximum(images[n] / peak, 1e-7)) for n in names}
    vmax = max(float(v.max()) for v in logs.values())
    vmin = vmax - 4.5
    for i, name in enumerate(names):
        ax = fig.add_subplot(grid[0, i])
        im = ax.imshow(logs[name], origin="lower", extent=[-ext, ext, -ext, ext], cmap="inferno", vmin=vmin, vmax=vmax)
        ax.set_title(label(name), fontsize=10)
        ax.set_xlabel("x [lambda/D]", fontsize=8)
        ax.tick_params(labelsize=7)
    fig.colorbar(im, ax=fig.axes[:len(names)], shrink=0.85, label="log10(I / off-axis peak)")
    ax = fig.add_subplot(grid[1, :])
    for name in names:
        c = summary["controllers"][name]["contrast"]
        ax.semilogy(c["separation_lambda_d"], c["raw_contrast"], color=COLORS.get(name), label=label(name), lw=1.6)
    ref = summary["reference"]["contrast_no_aberration"]
    ax.semilogy(ref["separation_lambda_d"], ref["raw_contrast"], "k:", lw=1, label="no aberration")
    noisy = summary["controllers"][primary]["contrast_noisy"]
    ax.semilogy(noisy["separation_lambda_d"], np.abs(noisy["raw_contrast"]), color=COLORS.get(primary, "k"), ls="--",
                lw=0.8, alpha=0.7, label=f"{label(primary)}, |mean of observed frames|")
    ax.set_xlabel("separation [lambda/D]")
    ax.set_ylabel("raw contrast")
    ax.set_xlim(0, ext)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    what = "last frame of the last episode" if static else "time average over the retained frames"
    ax.set_title(f"{summary['coronagraph'].upper()} {summary['ncpa_mode']}: images ({what}, noise-free); contrast of "
                 f"the time-averaged noise-free image", fontsize=9)
    return _save(fig, path)


def figure_training_curve(rows: Sequence[dict[str, Any]], path: Path, title: str) -> Optional[Path]:
    """Mean Strehl of each training episode (and of the validation runs), mean residual RMS, and
    the two losses against the episode; warm-up episodes shaded. ``rows``: the training log's
    rows (``po4ncpa_cli.io.train_log``); a column the log lacks leaves its curve out. None
    when the log has no ``episode`` column."""
    rows = [r for r in rows if isinstance(r.get("episode"), (int, float)) and math.isfinite(r["episode"])]
    if not rows:
        return None

    def column(key):
        vals = [r.get(key) for r in rows]
        return np.array([v if isinstance(v, (int, float)) else np.nan for v in vals], dtype=float)

    plt = _plt()
    ep = column("episode")
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    strehl, val = column("mean_strehl"), column("val_strehl")
    if np.isfinite(strehl).any():
        axes[0].plot(ep, strehl, lw=0.8, label="training episode")
    if np.isfinite(val).any():
        ok = np.isfinite(val)
        axes[0].plot(ep[ok], val[ok], "o-", ms=3, lw=1, label="validation (no exploration)")
        axes[0].legend(fontsize=8)
    axes[0].set_ylabel("mean Strehl")
    rms = column("mean_residual_rms_nm")
    if np.isfinite(rms).any():
        axes[1].plot(ep, rms, lw=0.8)
        axes[1].set_yscale("log")
    axes[1].set_ylabel("mean residual RMS (nm)")
    for key, name in (("dynamics_loss", "dynamics"), ("policy_loss", "policy")):
        vals = column(key)
        ok = np.isfinite(vals) & (vals > 0)
        if ok.any():
            axes[2].plot(ep[ok], vals[ok], lw=0.8, label=name)
            axes[2].set_yscale("log")
            axes[2].legend()
    axes[2].set_ylabel("loss per sample")
    warm = [r["episode"] for r in rows if r.get("phase") == "warmup"]
    for ax in axes:
        ax.set_xlabel("episode")
        if warm:
            ax.axvspan(min(warm) - 0.5, max(warm) + 0.5, color="0.9", zorder=0)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
    return path

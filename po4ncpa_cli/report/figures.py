"""The report's figures (PNG, and PDF on request; written atomically), from an evaluation's
``summary.json`` and episode files.

* ``modal_rms.png``: RMS modal error per Noll mode of the trained agent (Eq. 6); even radial
  orders orange, odd blue (paper Fig. 3); open loop (grey outline) and fitting + delay (black
  ticks) beside it; pure-radial modes (m = 0) hatched;
* ``modal_mean.png``: mean modal error with the standard deviation as error bars (Eq. 4, 5;
  paper Fig. 5);
* ``psf_contrast.png``: noise-free coronagraphic images of the agent, open loop, fitting and
  fitting + delay (static: the last frame of the last episode; dynamic: the time average over
  the retained frames, as in the paper's Fig. 4 and 6) above their raw contrast curves (the
  spread across episodes shaded) and their 5-sigma curves; separations in lambda/D and mas;
* ``time_series.png`` (dynamic runs): modal RMSE and instantaneous Strehl against time, mean over
  the episodes, per controller;
* ``training_curve.png``: the training log against episodes and wall time (``po4ncpa train``
  draws the same figure as it runs);
* ``modal_rms_svc_vvc_<mode>.png`` (``po4ncpa report`` on a directory holding an SVC and a VVC
  run of one NCPA mode): the two agents' modal errors side by side, as the paper's Fig. 3;
* ``magnitude_sweep.png`` (``po4ncpa report`` on a run evaluated at several star fluxes): Strehl
  and median modal RMSE of each controller against the star's N-band magnitude.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from ..io.storage import MAS_PER_RAD, read_episodes
from ..io.files import StorageError, atomic_path
from ..metrics import azimuthal_orders, contrast_curves, modal_errors, rmse_per_frame

LABELS = {"po4ncpa": "PO4NCPA", "phase_diversity": "phase diversity", "open_loop": "open loop", "fitting": "fitting",
          "fitting_delay": "fitting + delay"}
COLORS = {"po4ncpa": "tab:red", "phase_diversity": "tab:blue", "open_loop": "tab:gray", "fitting": "tab:green",
          "fitting_delay": "tab:purple"}
#: Line style, marker, width and drawing order of each controller's curves: fitting and fitting +
#: delay coincide on a static NCPA, so fitting is dashed with markers and drawn over the thicker
#: fitting + delay line.
STYLES = {"po4ncpa": ("-", "o", 1.8, 5), "phase_diversity": ("-.", "D", 1.6, 4), "open_loop": ("-", None, 1.4, 2), "fitting": ("--", "s", 1.6, 4),
          "fitting_delay": ("-", "^", 3.0, 3)}

EVEN_COLOR, ODD_COLOR = "tab:orange", "tab:blue"
#: The figures of a report, in order (time_series.png for dynamic runs only).
FIGURES = ("modal_rms.png", "modal_mean.png", "psf_contrast.png", "time_series.png", "training_curve.png")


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
    """pyplot, on the Agg backend (files only, no display needed) unless the process chose its
    own before (pyplot already imported, or ``$MPLBACKEND``, as a Jupyter kernel sets it): a
    report or training curve drawn from Python (:mod:`po4ncpa_cli.api`, a notebook) leaves the
    caller's plotting as it was. Every figure here is closed once saved."""
    import os
    import sys

    import matplotlib

    if "matplotlib.pyplot" not in sys.modules and not os.environ.get("MPLBACKEND"):
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path, formats: Sequence[str] = ("png",)) -> Path:
    """``path`` (PNG) and, for each other format asked for (``pdf``), the same name with its suffix."""
    for fmt in formats:
        with atomic_path(path.with_suffix(f".{fmt}")) as tmp:
            fig.savefig(tmp, format=fmt, dpi=120)
    _plt().close(fig)
    return path


def _style(name: str) -> dict[str, Any]:
    ls, marker, lw, z = STYLES.get(name, ("-", None, 1.4, 2))
    return {"color": COLORS.get(name), "ls": ls, "marker": marker, "lw": lw, "ms": 4, "markevery": 2, "zorder": z,
            "label": label(name)}


def lambda_over_d_mas(summary: dict) -> float:
    """lambda / D of the evaluated system in milliarcseconds."""
    tel = summary["config"]["telescope"]
    return float(tel["wavelength_m"]) / float(tel["diameter_m"]) * MAS_PER_RAD


def _parity_colors(orders) -> list[str]:
    return [EVEN_COLOR if n % 2 == 0 else ODD_COLOR for n in orders]


def _modal_bars(summary: dict, controller: str, ax, values: str, errors: Optional[str], ylabel: str, what: str,
                beside: bool) -> None:
    """Bars of ``summary[controllers][controller][values]`` (nm) against Noll index, coloured by
    radial order parity, pure-radial modes hatched; with ``beside``, open loop's values as grey
    outlines behind them and fitting + delay's as black ticks."""
    s = summary["controllers"][controller]
    noll = summary["noll_indices"]
    radial = azimuthal_orders(noll) == 0
    if beside and "open_loop" in summary["controllers"] and controller != "open_loop":
        ax.bar(noll, summary["controllers"]["open_loop"][values], width=0.9, fill=False, edgecolor="0.55", lw=0.8,
               label="open loop", zorder=1)
    bars = ax.bar(noll, s[values], yerr=None if errors is None else s[errors], color=_parity_colors(summary["radial_orders"]),
                  width=0.6, error_kw={"elinewidth": 0.8, "capsize": 1.5, "ecolor": "k"}, zorder=2)
    for bar, is_radial in zip(bars, radial):
        if is_radial:
            bar.set_hatch("////")
            bar.set_edgecolor("k")
    other = "fitting_delay" if "fitting_delay" in summary["controllers"] else "fitting"
    if beside and other in summary["controllers"] and other != controller:
        ax.plot(noll, summary["controllers"][other][values], "_", color="k", ms=9, mew=1.5, label=label(other), zorder=3)
    ax.axhline(0, color="k", lw=0.6)
    ax.set_xlabel("Noll index")
    ax.set_ylabel(ylabel)
    ax.set_title(f"{label(controller)}, {summary['coronagraph'].upper()} {summary['ncpa_mode']}: {what}", fontsize=10)
    ax.set_xlim(min(noll) - 1, max(noll) + 1)
    ax.grid(axis="y", alpha=0.3)
    _parity_legend(ax)


def _parity_legend(ax) -> None:
    from matplotlib.patches import Patch

    handles, _ = ax.get_legend_handles_labels()
    ax.legend(handles=[Patch(color=EVEN_COLOR, label="even radial order"), Patch(color=ODD_COLOR, label="odd radial order"),
                       Patch(facecolor="w", edgecolor="k", hatch="////", label="pure radial (m = 0)")] + handles,
              loc="upper right", fontsize=8, ncol=2)


def figure_modal_rms(summary: dict, controller: str, path: Path, formats: Sequence[str] = ("png",)) -> Path:
    median = summary["controllers"][controller]["median_rmse_nm"]
    fig, ax = _plt().subplots(figsize=(10, 3.8))
    _modal_bars(summary, controller, ax, "modal_rms_nm", None, "RMS modal error [nm]",
                f"RMS modal error (median RMSE {median:.1f} nm)", beside=True)
    fig.tight_layout()
    return _save(fig, path, formats)


def figure_modal_mean(summary: dict, controller: str, path: Path, formats: Sequence[str] = ("png",)) -> Path:
    fig, ax = _plt().subplots(figsize=(10, 3.8))
    _modal_bars(summary, controller, ax, "modal_mean_nm", "modal_std_nm", "mean modal error [nm]",
                "mean modal error +- standard deviation", beside=False)
    fig.tight_layout()
    return _save(fig, path, formats)


def figure_modal_rms_pair(summaries: Sequence[dict], path: Path, formats: Sequence[str] = ("png",)) -> Path:
    """The agents' RMS modal errors of several evaluations (an SVC and a VVC run) side by side, one
    y scale (the paper's Fig. 3)."""
    fig, axes = _plt().subplots(1, len(summaries), figsize=(7.5 * len(summaries), 3.8), sharey=True)
    for ax, s in zip(np.atleast_1d(axes), summaries):
        agent = s["agent"] if s["agent"] in s["controllers"] else next(iter(s["controllers"]))
        median = s["controllers"][agent]["median_rmse_nm"]
        _modal_bars(s, agent, ax, "modal_rms_nm", None, "RMS modal error [nm]", f"median RMSE {median:.1f} nm",
                    beside=True)
    fig.tight_layout()
    return _save(fig, path, formats)


def figure_psf_contrast(summary: dict, primary: str, eval_dir: Path, path: Path,
                        formats: Sequence[str] = ("png",)) -> Path:
    """Coronagraphic images (top) and raw contrast curves (bottom left: mean with the spread
    across episodes shaded; bottom right: 5-sigma curves) of every controller; the contrast of
    ``primary``'s observed frames dashed."""
    import hcipy

    plt = _plt()
    cfg = summary["config"]
    names = controller_order(summary)
    static = summary["ncpa_mode"] == "static"
    peak = summary["reference"]["offaxis_peak_photons"]
    ext = float(cfg["camera"]["field_lambda_d"])
    ppl = float(cfg["camera"]["pixels_per_lambda_d"])
    grid = hcipy.make_focal_grid(ppl, ext)  # lambda/D units
    images, curves = {}, {}
    for name in names:
        data = read_episode_images(Path(eval_dir) / summary["files"][name])
        images[name] = data["final_image_noiseless"][-1] if static else data["mean_image_noiseless"].mean(axis=0)
        curves[name] = contrast_curves(data["mean_image_noiseless"], grid, peak, 1.0, ppl)
    fig = plt.figure(figsize=(3.0 * max(len(names), 3), 7.5), layout="constrained")
    gs = fig.add_gridspec(2, max(len(names), 2) * 2, height_ratios=[1, 1.25])
    per = max(len(names), 2) * 2 // len(names)
    logs = {n: np.log10(np.maximum(images[n] / peak, 1e-7)) for n in names}
    vmax = max(float(v.max()) for v in logs.values())
    vmin = vmax - 4.5
    for i, name in enumerate(names):
        ax = fig.add_subplot(gs[0, i * per:(i + 1) * per])
        im = ax.imshow(logs[name], origin="lower", extent=[-ext, ext, -ext, ext], cmap="inferno", vmin=vmin, vmax=vmax)
        ax.set_title(label(name), fontsize=10)
        ax.set_xlabel("x [lambda/D]", fontsize=8)
        ax.set_ylabel("y [lambda/D]", fontsize=8)
        ax.tick_params(labelsize=7)
    fig.colorbar(im, ax=fig.axes[:len(names)], shrink=0.85, label="log10(I / off-axis peak)")
    half = gs.ncols // 2
    mas = lambda_over_d_mas(summary)
    ax_mean, ax_5s = fig.add_subplot(gs[1, :half]), fig.add_subplot(gs[1, half:])
    for name in names:
        c = curves[name]
        style = _style(name)
        ax_mean.semilogy(c["separation_lambda_d"], c["mean"], **style)
        lo = np.maximum(c["mean"] - c["episode_std"], c["mean"] * 1e-2)
        ax_mean.fill_between(c["separation_lambda_d"], lo, c["mean"] + c["episode_std"], color=style["color"], alpha=0.15,
                             lw=0)
        # The central ring is one pixel: no azimuthal spread to speak of.
        five = np.where(c["five_sigma"] > 0, c["five_sigma"], np.nan)
        ax_5s.semilogy(c["separation_lambda_d"], five, **style)
    ref = summary["reference"]["contrast_no_aberration"]
    ax_mean.semilogy(ref["separation_lambda_d"], ref["raw_contrast"], "k:", lw=1, label="no aberration")
    noisy = summary["controllers"][primary]["contrast_noisy"]
    ax_mean.semilogy(noisy["separation_lambda_d"], np.abs(noisy["raw_contrast"]), color="k", ls=(0, (6, 3)), lw=0.8,
                     alpha=0.8, label=f"{label(primary)}, |mean of observed frames|")
    n_eps = summary["protocol"]["episodes"]
    ax_mean.set_title(f"raw contrast of the time-averaged noise-free image; shaded: +-1 std over the {n_eps} episodes",
                      fontsize=8)
    ax_5s.set_title("5-sigma contrast: 5 x azimuthal std of the time-averaged image in each ring", fontsize=8)
    for ax, what in ((ax_mean, "raw contrast"), (ax_5s, "5-sigma contrast")):
        ax.set_xlabel("separation [lambda/D]")
        ax.set_ylabel(what)
        ax.set_xlim(0, ext)
        ax.grid(alpha=0.3, which="both")
        top = ax.secondary_xaxis("top", functions=(lambda x: x * mas, lambda m: m / mas))
        top.set_xlabel("separation [mas]", fontsize=8)
        top.tick_params(labelsize=7)
    ax_mean.legend(fontsize=7)
    what = "last frame of the last episode" if static else "time average over the retained frames"
    fig.suptitle(f"{summary['coronagraph'].upper()} {summary['ncpa_mode']}: images ({what}, noise-free) and contrast",
                 fontsize=10)
    return _save(fig, path, formats)


def figure_time_series(summary: dict, eval_dir: Path, path: Path, formats: Sequence[str] = ("png",)) -> Path:
    """Modal RMSE (nm) and instantaneous Strehl against time, mean over the episodes, per controller;
    the frames left out of the metrics shaded."""
    plt = _plt()
    fig, (ax_rmse, ax_strehl) = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for name in controller_order(summary):
        episodes, _ = read_episodes(Path(eval_dir) / summary["files"][name],
                                    datasets=("ncpa_coeffs", "dm_coeffs", "strehl", "time"))
        err = modal_errors(np.stack([ep["ncpa_coeffs"] for ep in episodes]), np.stack([ep["dm_coeffs"] for ep in episodes]))
        rmse_nm = 1e9 * rmse_per_frame(err).mean(axis=0)  # the summary's RMSE, frame by frame
        strehl = np.stack([ep["strehl"] for ep in episodes]).mean(axis=0)
        t = np.asarray(episodes[0]["time"], dtype=float)
        style = _style(name) | {"marker": None}
        ax_rmse.plot(t, rmse_nm, **style)
        ax_strehl.plot(t, 100 * strehl, **style)
    discard = summary["protocol"]["discard"]
    frame_s = 1.0 / float(summary["config"]["camera"]["frame_rate_hz"])
    for ax in (ax_rmse, ax_strehl):
        ax.axvspan(0, discard * frame_s, color="0.9", zorder=0, label="left out of the metrics")
        ax.grid(alpha=0.3)
    ax_rmse.set_yscale("log")
    ax_rmse.set_ylabel("modal RMSE [nm]")
    ax_strehl.set_ylabel("instantaneous Strehl [%]")
    ax_strehl.set_xlabel("time [s]")
    ax_rmse.legend(fontsize=8, ncol=3)
    ax_rmse.set_title(f"{summary['coronagraph'].upper()} {summary['ncpa_mode']}: mean over the "
                      f"{summary['protocol']['episodes']} episodes", fontsize=10)
    fig.tight_layout()
    return _save(fig, path, formats)


def figure_training_curve(rows: Sequence[dict[str, Any]], path: Path, title: str,
                          formats: Sequence[str] = ("png",)) -> Optional[Path]:
    """Mean Strehl of each training episode (and of the validation runs), mean residual RMS, and
    the two losses against the episode (top) and against the wall time (bottom, when the log has
    ``wall_time_s``); warm-up episodes shaded. ``rows``: the training log's rows
    (``po4ncpa_cli.io.train_log``); a column the log lacks leaves its curve out. None when the log
    has no ``episode`` column. The one renderer of ``training_curve.png``: ``po4ncpa train``
    redraws it as it runs and ``po4ncpa report`` draws it from ``train_log.csv``."""
    rows = [r for r in rows if isinstance(r.get("episode"), (int, float)) and math.isfinite(r["episode"])]
    if not rows:
        return None

    def column(key):
        vals = [r.get(key) for r in rows]
        return np.array([v if isinstance(v, (int, float)) else np.nan for v in vals], dtype=float)

    plt = _plt()
    wall = column("wall_time_s") / 60
    axes_x = [(column("episode"), "episode")] + ([(wall, "wall time [min]")] if np.isfinite(wall).any() else [])
    fig, axes = plt.subplots(len(axes_x), 3, figsize=(13, 3.4 * len(axes_x)), squeeze=False)
    strehl, val = column("mean_strehl"), column("val_strehl")
    rms = column("mean_residual_rms_nm")
    warm = np.array([r.get("phase") == "warmup" for r in rows])
    for row, (x, xlabel) in zip(axes, axes_x):
        if np.isfinite(strehl).any():
            row[0].plot(x, strehl, lw=0.8, label="training episode")
        if np.isfinite(val).any():
            ok = np.isfinite(val)
            row[0].plot(x[ok], val[ok], "o-", ms=3, lw=1, label="validation (no exploration)")
            row[0].legend(fontsize=8)
        row[0].set_ylabel("mean Strehl")
        if np.isfinite(rms).any():
            row[1].plot(x, rms, lw=0.8)
            row[1].set_yscale("log")
        row[1].set_ylabel("mean residual RMS (nm)")
        for key, name in (("dynamics_loss", "dynamics"), ("policy_loss", "policy")):
            vals = column(key)
            ok = np.isfinite(vals) & (vals > 0)
            if ok.any():
                row[2].plot(x[ok], vals[ok], lw=0.8, label=name)
                row[2].set_yscale("log")
                row[2].legend()
        row[2].set_ylabel("loss per sample")
        for ax in row:
            ax.set_xlabel(xlabel)
            if warm.any() and np.isfinite(x[warm]).any():
                step = 0.5 if xlabel == "episode" else 0.0
                ax.axvspan(np.nanmin(x[warm]) - step, np.nanmax(x[warm]) + step, color="0.9", zorder=0)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path, formats)


def figure_magnitude_sweep(points: Sequence[tuple[float, dict]], path: Path, formats: Sequence[str] = ("png",)) -> Path:
    """Strehl and median RMSE of each controller against the star's magnitude; ``points``:
    ``(magnitude, summary)`` pairs, one evaluation each (the same run and protocol)."""
    points = sorted(points, key=lambda p: p[0])
    mags = np.array([m for m, _ in points])
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for name in controller_order(points[0][1]):
        rows = [s["controllers"].get(name) for _, s in points]
        if any(r is None for r in rows):
            continue
        style = {**_style(name), "markevery": 1}
        axes[0].plot(mags, [r["strehl_percent"] for r in rows], **style)
        axes[1].plot(mags, [r["median_rmse_nm"] for r in rows], **style)
    axes[0].set_ylabel("Strehl of the time-averaged PSF [%]")
    axes[1].set_ylabel("median modal RMSE [nm]")
    axes[1].set_yscale("log")
    for ax in axes:
        ax.set_xlabel("star N-band magnitude (1: 3.67e9 photons per frame)")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    s0 = points[0][1]
    fig.suptitle(f"{s0['coronagraph'].upper()}, {s0['ncpa_mode']} NCPA: against the star's flux "
                 f"({s0['protocol']['episodes']} episodes each)", fontsize=10)
    fig.tight_layout()
    return _save(fig, path, formats)


def figure_rejection(curves: dict, frame_rate_hz: float, path: Path, formats: Sequence[str] = ("png",)) -> Path:
    """Closed-loop rejection (residual PSD over open loop's, all modes) of each controller of
    ``curves`` (:func:`po4ncpa_cli.analysis.rejection_curves`) against temporal frequency, with
    the pure one-frame delay's ``4 sin^2(pi f / f_s)`` and the crossing of 1 marked."""
    plt = _plt()
    f = curves["f"][1:]
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for name, entry in curves.items():
        if name in ("f", "open_loop") or not np.any(entry["rejection"][1:] > 0):
            continue  # (fitting without delay: no residual at all, nothing to draw on a log scale)
        style = {**_style(name), "markevery": max(1, len(f) // 12)}
        ax.loglog(f, entry["rejection"][1:], **style)
        if entry["crossing_hz"] is not None:
            ax.axvline(entry["crossing_hz"], color=style["color"], lw=0.8, ls=":")
    ax.loglog(f, 4 * np.sin(np.pi * f / frame_rate_hz) ** 2, "k--", lw=1, label="one-frame delay, 4 sin^2(pi f / f_s)")
    ax.axhline(1.0, color="0.5", lw=0.8)
    ax.set_xlabel("temporal frequency [Hz]")
    ax.set_ylabel("residual PSD / open-loop PSD")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path, formats)


def figure_step_response(responses: dict[str, dict], noll: Sequence[int], step_nm: float, path: Path,
                         formats: Sequence[str] = ("png",)) -> Path:
    """Per mode, the gain of each controller's answer to a static +-step (top) and the frames it
    takes to settle (bottom); ``responses``: :func:`po4ncpa_cli.analysis.step_response` per name."""
    plt = _plt()
    x = np.arange(len(noll))
    fig, axes = plt.subplots(2, 1, figsize=(12, 6), sharex=True)
    width = 0.8 / max(1, 2 * len(responses))
    for i, (name, r) in enumerate(responses.items()):
        for s, sign in enumerate("+-"):
            off = (2 * i + s - len(responses) + 0.5) * width
            color = COLORS.get(name)
            axes[0].bar(x + off, r["gain"][s], width, color=color, alpha=1.0 if s == 0 else 0.5,
                        label=f"{label(name)}, {sign}{step_nm:g} nm")
            settle = np.where(r["settle_frames"][s] < 0, np.nan, r["settle_frames"][s])
            axes[1].bar(x + off, settle, width, color=color, alpha=1.0 if s == 0 else 0.5)
    axes[0].axhline(1.0, color="k", lw=0.8)
    axes[0].axhline(0.0, color="0.5", lw=0.8)
    axes[0].set_ylabel("gain (DM / step)")
    axes[0].legend(fontsize=7, ncol=2)
    axes[1].set_ylabel("frames to settle")
    axes[1].set_xticks(x[::2])
    axes[1].set_xticklabels([str(j) for j in noll][::2], fontsize=7)
    axes[1].set_xlabel("Noll index (missing bar: never settles)")
    fig.tight_layout()
    return _save(fig, path, formats)


def figure_mean_command(mean: dict, noll: Sequence[int], name: str, path: Path, formats: Sequence[str] = ("png",)) -> Path:
    """Mean command and mean modal error per mode (nm) of controller ``name``, the error with
    three standard errors (:func:`po4ncpa_cli.analysis.mean_commands`)."""
    plt = _plt()
    x = np.arange(len(noll))
    fig, ax = plt.subplots(figsize=(12, 3.8))
    ax.bar(x - 0.2, np.asarray(mean["mean_command"]) * 1e9, 0.4, color="0.6", label="mean command")
    ax.errorbar(x + 0.2, np.asarray(mean["mean_error"]) * 1e9, yerr=3 * np.asarray(mean["error_sem"]) * 1e9, fmt="o",
                ms=3, color=COLORS.get(name), label="mean error NCPA - DM (+-3 standard errors)")
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xticks(x[::2])
    ax.set_xticklabels([str(j) for j in noll][::2], fontsize=7)
    ax.set_xlabel("Noll index")
    ax.set_ylabel("nm")
    ax.set_title(f"{label(name)}: does it keep a fixed offset?", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path, formats)

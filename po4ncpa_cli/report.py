"""``po4ncpa report run=<run or eval directory>``: the paper's figures and ``report.md``.

* ``run=<eval dir>`` (holds ``summary.json``): report of that evaluation.
* ``run=<train run dir>``: report of its latest evaluation (``<run>/eval/<time>/``).
* ``run=<directory of runs>`` (e.g. ``outputs/paper``): a report for each run's latest
  evaluation and an ``index.md`` comparing them all with the paper.

Figures, written beside ``report.md`` in the eval directory (PNG, linked relatively):

* ``modal_rms.png``: RMS modal error per Noll mode of the trained agent (Eq. 6); even radial
  orders orange, odd blue (paper Fig. 3);
* ``modal_mean.png``: mean modal error with the standard deviation as error bars (Eq. 4, 5;
  paper Fig. 5);
* ``psf_contrast.png``: noise-free coronagraphic images of the agent, open loop, fitting and
  fitting + delay (static: the last frame of the last episode; dynamic: the time average over
  the retained frames, as in the paper's Fig. 4 and 6) above their raw contrast curves;
* ``training_curve.png``: from the train run's CSV log, if it has one.

The paper's figures (:data:`PAPER`) are typed in from its text (Sec. 2.4 and 3); where the
paper gives no number the table shows a dash.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any, Optional

import numpy as np
from omegaconf import DictConfig, OmegaConf

from .cli import UserError
from .storage import atomic_path, write_text_atomic

#: The paper's numbers (Taskin et al. 2026, Sec. 3), per (coronagraph, NCPA mode) and controller.
#: Strehl in percent, RMSE in nm (median +- std over frames, and min / max where given).
PAPER: dict[tuple[str, str], dict[str, dict[str, float]]] = {
    ("svc", "static"): {
        "po4ncpa": {"strehl_percent": 99.57, "median_rmse_nm": 74.9, "rmse_std_nm": 33.0},
        "open_loop": {"strehl_percent": 98.85},
        "fitting": {"strehl_percent": 99.74},
        "fitting_delay": {},
    },
    ("vvc", "static"): {
        "po4ncpa": {"strehl_percent": 99.27, "median_rmse_nm": 131.2, "rmse_std_nm": 49.0},
        "open_loop": {"strehl_percent": 98.85},
        "fitting": {"strehl_percent": 99.81},
        "fitting_delay": {},
    },
    ("svc", "dynamic"): {
        "po4ncpa": {"median_rmse_nm": 67.6, "rmse_std_nm": 22.0, "rmse_min_nm": 42.8, "rmse_max_nm": 121.7},
        "open_loop": {"strehl_percent": 98.85},
        "fitting": {"strehl_percent": 99.74},
        "fitting_delay": {"strehl_percent": 99.63},
    },
    ("vvc", "dynamic"): {
        "po4ncpa": {"strehl_percent": 99.24, "median_rmse_nm": 105.8, "rmse_std_nm": 17.0, "rmse_min_nm": 71.2,
                    "rmse_max_nm": 219.7},
        "open_loop": {"strehl_percent": 98.85},
        "fitting": {"strehl_percent": 99.81},
        "fitting_delay": {"strehl_percent": 99.62},
    },
}
#: Paper Table 1: median NCPA wavefront RMSE (nm), +- its spread.
PAPER_NCPA_RMS_NM = (266.0, 9.0)
#: The paper's protocol (Sec. 3): (episodes, steps, frames left out).
PAPER_PROTOCOL = {"static": (500, 20, 3), "dynamic": (10, 5000, 500)}

LABELS = {"po4ncpa": "PO4NCPA", "open_loop": "open loop", "fitting": "fitting", "fitting_delay": "fitting + delay"}
COLORS = {"po4ncpa": "tab:red", "open_loop": "tab:gray", "fitting": "tab:green", "fitting_delay": "tab:purple"}
EVEN_COLOR, ODD_COLOR = "tab:orange", "tab:blue"
FIGURES = ("modal_rms.png", "modal_mean.png", "psf_contrast.png", "training_curve.png")


def label(name: str) -> str:
    return LABELS.get(name, name)


def controller_order(summary: dict) -> list[str]:
    """Controllers in evaluation order (the agent first), as recorded in ``summary.json``."""
    order = [n for n in summary.get("controller_order", []) if n in summary["controllers"]]
    return order + sorted(n for n in summary["controllers"] if n not in order)


# --------------------------------------------------------------------------------------------
# Finding evaluations
# --------------------------------------------------------------------------------------------
def is_eval_dir(path: Path) -> bool:
    return (Path(path) / "summary.json").is_file()


def is_run_dir(path: Path) -> bool:
    """A train run directory: Hydra's ``.hydra/config.yaml``, checkpoints or evaluations."""
    path = Path(path)
    return (path / ".hydra" / "config.yaml").is_file() or (path / "checkpoints").is_dir() or (path / "eval").is_dir()


def latest_eval_dir(run_dir: Path) -> Optional[Path]:
    """The most recent ``<run>/eval/<time>/`` holding a ``summary.json`` (None if none)."""
    evals = sorted(p for p in (Path(run_dir) / "eval").glob("*") if is_eval_dir(p))
    return evals[-1] if evals else None


def load_summary(eval_dir: Path) -> dict[str, Any]:
    path = Path(eval_dir) / "summary.json"
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise UserError(f"{path}: unreadable summary ({str(exc).splitlines()[0]})") from None


def train_run_of(eval_dir: Path, summary: dict) -> Optional[Path]:
    """The train run an evaluation belongs to: ``<run>/eval/<time>`` -> ``<run>``, else the recorded path."""
    parent = Path(eval_dir).resolve().parent.parent
    if is_run_dir(parent):
        return parent
    recorded = Path(summary.get("run", ""))
    return recorded if summary.get("run") and is_run_dir(recorded) else None


# --------------------------------------------------------------------------------------------
# Reading what the figures need
# --------------------------------------------------------------------------------------------
def read_episode_images(path: Path, names: tuple[str, ...] = ("mean_image_noiseless", "final_image_noiseless")):
    """``{name: (X, ny, nx)}`` per-episode images of an episode file, without loading the frames."""
    import h5py

    from .storage import SCHEMA, StorageError

    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("schema") != SCHEMA:
                raise StorageError(f"{path}: not a po4ncpa episode file")
            groups = [f["episodes"][k] for k in sorted(f["episodes"].keys())]
            return {n: np.stack([g[n][()] for g in groups]) for n in names if groups and n in groups[0]}
    except (OSError, KeyError, ValueError, TypeError, AttributeError) as exc:
        raise StorageError(f"{path}: unreadable episode file ({str(exc).splitlines()[0]})") from None


def find_training_log(run_dir: Optional[Path]) -> Optional[Path]:
    """The train run's CSV log (the first ``*.csv`` in the run directory or its ``logs/``)."""
    if run_dir is None:
        return None
    for pattern in ("*.csv", "logs/*.csv", "log/*.csv"):
        found = sorted(Path(run_dir).glob(pattern))
        if found:
            return found[0]
    return None


def read_csv_columns(path: Path) -> dict[str, np.ndarray]:
    """Numeric columns of a CSV file with a header row (non-numeric cells become NaN)."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return {}
    out = {}
    for key in rows[0]:
        vals = []
        for r in rows:
            try:
                vals.append(float(r[key]))
            except (TypeError, ValueError):
                vals.append(np.nan)
        arr = np.asarray(vals)
        if np.isfinite(arr).any():
            out[key] = arr
    return out


def training_budget(log_path: Optional[Path]) -> Optional[str]:
    """``"<episodes> episodes (<frames> frames) in <minutes> min"`` from a train log, or None."""
    cols = read_csv_columns(log_path) if log_path is not None else {}
    if not all(k in cols for k in ("episode", "frames", "wall_time_s")):
        return None
    return (f"{int(cols['episode'][-1]) + 1} episodes ({int(cols['frames'][-1])} frames) in "
            f"{cols['wall_time_s'][-1] / 60:.1f} min")


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------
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


def figure_psf_contrast(summary: dict, eval_dir: Path, path: Path) -> Path:
    """Coronagraphic images (top) and raw contrast curves (bottom) of every controller."""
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
    primary = summary["agent"]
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


def figure_training_curve(log_path: Path, path: Path) -> Optional[Path]:
    """One panel per logged quantity against the episode (or the first column)."""
    cols = read_csv_columns(log_path)
    if not cols:
        return None
    xkey = next((k for k in cols if "episode" in k.lower()), next(iter(cols)))
    words = ("reward", "strehl", "rmse", "rms", "loss", "return")
    keys = [k for k in cols if k != xkey and any(w in k.lower() for w in words)]
    keys = keys or [k for k in cols if k != xkey][:4]
    if not keys:
        return None
    plt = _plt()
    fig, axes = plt.subplots(len(keys), 1, figsize=(7, 2.2 * len(keys)), sharex=True, squeeze=False)
    for ax, key in zip(axes[:, 0], keys):
        y = cols[key]
        ok = np.isfinite(y)  # a sparse column (validation every few episodes) is drawn as a line
        ax.plot(cols[xkey][ok], y[ok], lw=1, marker="." if ok.sum() < 0.5 * len(y) else None)
        if "loss" in key.lower() and np.nanmin(y) > 0:
            ax.set_yscale("log")
        ax.set_ylabel(key, fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel(xkey)
    axes[0, 0].set_title(f"training ({log_path.name})")
    fig.tight_layout()
    return _save(fig, path)


# --------------------------------------------------------------------------------------------
# report.md
# --------------------------------------------------------------------------------------------
def _fmt(value: Optional[float], digits: int) -> str:
    return "—" if value is None else f"{value:.{digits}f}"


def _rmse(s: dict) -> str:
    if s.get("median_rmse_nm") is None:
        return "—"
    return f"{s['median_rmse_nm']:.1f} ± {s['rmse_std_nm']:.0f}" if "rmse_std_nm" in s else f"{s['median_rmse_nm']:.1f}"


def _minmax(s: dict) -> str:
    return f"{s['rmse_min_nm']:.1f} / {s['rmse_max_nm']:.1f}" if s.get("rmse_min_nm") is not None else "—"


def paper_values(summary: dict) -> dict[str, dict[str, float]]:
    return PAPER.get((summary["coronagraph"], summary["ncpa_mode"]), {})


def comparison_rows(summary: dict) -> list[list[str]]:
    """Rows ``controller | Strehl | paper | median inst. Strehl | RMSE | paper | min/max | paper``."""
    paper = paper_values(summary)
    rows = []
    for name in controller_order(summary):
        s = summary["controllers"][name]
        p = paper.get(name, {})
        rows.append([label(name), _fmt(s["strehl_percent"], 2), _fmt(p.get("strehl_percent"), 2),
                     _fmt(s["strehl_median_percent"], 2), _rmse(s), _rmse(p), _minmax(s), _minmax(p)])
    return rows


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def render_report(summary: dict, figures: list[str], training_log: Optional[Path]) -> str:
    prot = summary["protocol"]
    mode = summary["ncpa_mode"]
    pe, ps, pd = PAPER_PROTOCOL[mode]
    cfg = summary["config"]
    ol = summary["controllers"].get("open_loop", {})
    header = ["controller", "Strehl [%]", "paper", "median inst. Strehl [%]", "median RMSE ± std [nm]", "paper",
              "RMSE min / max [nm]", "paper"]
    lines = [
        f"# {summary['coronagraph'].upper()}, {mode} NCPA: {label(summary['agent'])} and the baselines",
        "",
        f"* run: `{summary['run']}`",
        f"* evaluation: {prot['episodes']} episodes x {prot['steps']} frames, the first {prot['discard']} of each left out "
        f"(paper: {pe} x {ps}, first {pd} left out); seed {prot['seed']}, episodes {prot['first_episode']}.."
        f"{prot['first_episode'] + prot['episodes'] - 1}; engine `{cfg['sim']['engine']}`; "
        f"{summary['wall_time_s']:.0f} s",
        f"* system: {cfg['telescope']['name']} pupil, {cfg['telescope']['pupil_pixels']} px; {cfg['dm']['n_modes']} modes; "
        f"noise {'on' if cfg['camera']['noise'] else 'off'}; r0 = {cfg['ncpa']['r0_m']} m, L0 = {cfg['ncpa']['L0_m']} m"
        + (f", screens rescaled to {cfg['ncpa']['target_rms_nm']} nm RMS" if cfg["ncpa"].get("target_rms_nm") else ""),
        f"* checkpoint: `{summary['checkpoint']}`" if summary.get("checkpoint") else "* checkpoint: none (baseline agent)",
        f"* training: {training_budget(training_log) or 'not recorded (no train_log.csv with episode, frames, wall_time_s)'}",
        "",
        "## This run next to the paper",
        "",
        _table(header, comparison_rows(summary)),
        "",
        "Strehl: of the time-averaged noise-free non-coronagraphic PSF over the retained frames of all episodes, read "
        "on axis (HCIPy's get_strehl_from_focal). RMSE: RMS over the controlled modes of NCPA - DM per frame (the fitting error outside them "
        "is not included), median ± standard deviation over the retained frames. Paper values from its Sec. 3 text; "
        "— where it gives none.",
    ]
    if ol.get("median_residual_rms_nm") is not None:
        rms, (prms, pstd) = ol["median_residual_rms_nm"], PAPER_NCPA_RMS_NM
        lines += ["", f"Open-loop NCPA: median piston-removed RMS {rms:.0f} nm over the retained frames, "
                      f"{rms / prms:.2f} times the paper's {prms:.0f} ± {pstd:.0f} nm (Table 1). The paper's 266 nm and "
                      "98.85 % open-loop Strehl do not follow from its own r0 and L0 (see the README); this run "
                      "simulates the stated r0 and L0"
                  + (f" rescaled to {cfg['ncpa']['target_rms_nm']} nm." if cfg["ncpa"].get("target_rms_nm") else ".")]
    titles = {"modal_rms.png": "RMS modal error per mode (Eq. 6)",
              "modal_mean.png": "Mean modal error with standard deviation (Eq. 4, 5)",
              "psf_contrast.png": "Images and raw contrast",
              "training_curve.png": "Training curve"}
    for fig in figures:
        lines += ["", f"## {titles.get(fig, fig)}", "", f"![{titles.get(fig, fig)}]({fig})"]
        if fig == "psf_contrast.png":
            lines += ["", "Raw contrast: azimuthal mean of the time-averaged noise-free coronagraphic image over the "
                          "off-axis PSF peak (through the Lyot stop, no focal mask). Dashed: the same from the "
                          "background-subtracted observed frames, whose mean keeps the averaged background shot noise."]
        if fig == "training_curve.png" and training_log is not None:
            lines += ["", f"From `{training_log}`."]
    return "\n".join(lines) + "\n"


def write_report(eval_dir: Path) -> Path:
    """Figures and ``report.md`` of one evaluation directory; returns the report's path."""
    eval_dir = Path(eval_dir)
    summary = load_summary(eval_dir)
    primary = summary["agent"] if summary["agent"] in summary["controllers"] else next(iter(summary["controllers"]))
    figures = [figure_modal_rms(summary, primary, eval_dir / "modal_rms.png").name,
               figure_modal_mean(summary, primary, eval_dir / "modal_mean.png").name,
               figure_psf_contrast(summary, eval_dir, eval_dir / "psf_contrast.png").name]
    log_path = find_training_log(train_run_of(eval_dir, summary))
    if log_path is not None:
        made = figure_training_curve(log_path, eval_dir / "training_curve.png")
        if made is not None:
            figures.append(made.name)
    return write_text_atomic(eval_dir / "report.md", render_report(summary, figures, log_path))


# --------------------------------------------------------------------------------------------
# index.md over several runs
# --------------------------------------------------------------------------------------------
EXPERIMENT_ORDER = [("svc", "static"), ("vvc", "static"), ("svc", "dynamic"), ("vvc", "dynamic")]


def write_index(root: Path, eval_dirs: list[Path]) -> Path:
    """``index.md`` in ``root``: every evaluation's figures next to the paper's, with links."""
    root = Path(root)
    entries = []
    for d in eval_dirs:
        s = load_summary(d)
        key = (s["coronagraph"], s["ncpa_mode"])
        order = EXPERIMENT_ORDER.index(key) if key in EXPERIMENT_ORDER else len(EXPERIMENT_ORDER)
        entries.append((order, str(d), d, s))
    entries.sort()
    header = ["experiment", "controller", "Strehl [%]", "paper", "median inst. Strehl [%]", "median RMSE ± std [nm]",
              "paper", "RMSE min / max [nm]", "paper"]
    rows, links = [], []
    for _, _, d, s in entries:
        name = f"{s['coronagraph'].upper()} {s['ncpa_mode']}"
        rel = Path(d).resolve().relative_to(root.resolve()) if Path(d).resolve().is_relative_to(root.resolve()) else Path(d)
        for row in comparison_rows(s):
            rows.append([f"[{name}]({rel.as_posix()}/report.md)"] + row)
        p = s["protocol"]
        links.append(f"* [{name}]({rel.as_posix()}/report.md): {p['episodes']} x {p['steps']} frames, first {p['discard']} "
                     f"left out, {s['wall_time_s']:.0f} s; agent trained in `{Path(s['run']).name}`"
                     + (f": {budget}" if (budget := training_budget(find_training_log(train_run_of(d, s)))) else ""))
    text = "\n".join([
        "# The paper's four experiments: this reproduction next to Taskin et al. 2026",
        "",
        _table(header, rows),
        "",
        "Strehl: of the time-averaged noise-free PSF; RMSE: over the controlled modes, median ± std over the retained "
        "frames; paper values from its Sec. 3 text (— where it gives none). Every experiment's report has the modal "
        "error bars, images, raw contrast curves and training curve:",
        "",
        *links,
        "",
    ])
    return write_text_atomic(root / "index.md", text)


def report_path(target: Path) -> list[Path]:
    """Write the report(s) for ``target`` (eval dir, run dir or directory of runs); their paths."""
    target = Path(target)
    if not target.is_dir():
        raise UserError(f"run={target}: no such directory")
    if is_eval_dir(target):
        return [write_report(target)]
    if is_run_dir(target):
        latest = latest_eval_dir(target)
        if latest is None:
            raise UserError(f"run={target}: no evaluation yet (no eval/<time>/summary.json); "
                            f"run `po4ncpa evaluate run={target}` first")
        return [write_report(latest)]
    runs = sorted({p.parent.parent.parent for p in target.rglob("eval/*/summary.json")})
    evals = [e for e in (latest_eval_dir(r) for r in runs) if e is not None]
    if not evals:
        raise UserError(f"run={target}: neither an evaluation, a train run, nor a directory of evaluated runs")
    reports = [write_report(e) for e in evals]
    return reports + [write_index(target, evals)]


def run(cfg: DictConfig) -> list[Path]:
    """Entry point of ``po4ncpa report``: user mistakes exit 2 with one line."""
    from .cli import fail
    from .storage import StorageError

    try:
        return _run(cfg)
    except (UserError, StorageError) as exc:  # see evaluate.run: also under python -m
        fail(str(exc))


def _run(cfg: DictConfig) -> list[Path]:
    target = OmegaConf.select(cfg, "run", throw_on_missing=False)
    if target is None or str(target) in ("", "???"):
        raise UserError("run= is required: an eval directory, a train run directory or a directory of runs, "
                        "e.g. po4ncpa report run=outputs/train/svc_static/<time>")
    paths = report_path(Path(str(target)))
    for p in paths:
        print(f"po4ncpa report: {p}")
    return paths

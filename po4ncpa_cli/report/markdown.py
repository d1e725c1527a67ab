"""``report.md`` of an evaluation and ``index.md`` over several, beside the paper's numbers.

* ``run=<eval dir>`` (holds ``summary.json``): report of that evaluation.
* ``run=<train run dir>``: report of its latest evaluation (``<run>/eval/<time>/``).
* ``run=<directory of runs>`` (e.g. ``outputs/paper``): a report for each run's latest
  evaluation and an ``index.md`` comparing them all with the paper.

Figures: :mod:`.figures`; the paper's numbers: :mod:`.paper` (a dash where the paper gives none).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import numpy as np

from ..errors import UserError
from ..io.storage import write_text_atomic
from ..io.summary import read_summary
from ..io.train_log import read_csv_columns, read_log_rows
from .figures import (controller_order, figure_modal_mean, figure_modal_rms, figure_psf_contrast,
                      figure_training_curve, label)
from .paper import PAPER, PAPER_NCPA_RMS_NM, PAPER_PROTOCOL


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
    """The evaluation's ``summary.json``, checked (:func:`po4ncpa_cli.io.summary.read_summary`)."""
    return read_summary(Path(eval_dir) / "summary.json")


def train_run_of(eval_dir: Path, summary: dict) -> Optional[Path]:
    """The train run an evaluation belongs to: ``<run>/eval/<time>`` -> ``<run>``, else the recorded path."""
    parent = Path(eval_dir).resolve().parent.parent
    if is_run_dir(parent):
        return parent
    recorded = Path(summary.get("run", ""))
    return recorded if summary.get("run") and is_run_dir(recorded) else None


def find_training_log(run_dir: Optional[Path]) -> Optional[Path]:
    """The train run's CSV log (the first ``*.csv`` in the run directory or its ``logs/``)."""
    if run_dir is None:
        return None
    for pattern in ("*.csv", "logs/*.csv", "log/*.csv"):
        found = sorted(Path(run_dir).glob(pattern))
        if found:
            return found[0]
    return None


def training_budget(log_path: Optional[Path]) -> Optional[str]:
    """``"<episodes> episodes (<frames> frames) in <minutes> min"`` from a train log, or None."""
    cols = read_csv_columns(log_path) if log_path is not None else {}
    if not all(k in cols for k in ("episode", "frames", "wall_time_s")):
        return None
    rows = np.flatnonzero(np.isfinite(cols["episode"]) & np.isfinite(cols["frames"]) & np.isfinite(cols["wall_time_s"]))
    if not rows.size:
        return None
    last = rows[-1]
    return (f"{int(cols['episode'][last]) + 1} episodes ({int(cols['frames'][last])} frames) in "
            f"{cols['wall_time_s'][last] / 60:.1f} min")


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
               figure_psf_contrast(summary, primary, eval_dir, eval_dir / "psf_contrast.png").name]
    log_path = find_training_log(train_run_of(eval_dir, summary))
    if log_path is not None:
        made = figure_training_curve(read_log_rows(log_path), eval_dir / "training_curve.png",
                                     f"training ({log_path.name})")
        if made is not None:
            figures.append(made.name)
    return write_text_atomic(eval_dir / "report.md", render_report(summary, figures, log_path))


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



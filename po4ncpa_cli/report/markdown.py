"""``report.md`` of an evaluation and ``index.md`` over several, beside the paper's numbers.

* ``run=<eval dir>`` (holds ``summary.json``): report of that evaluation.
* ``run=<train run dir>``: report of its latest evaluation (``<run>/eval/<time>/``), and, when
  the run was evaluated at several star fluxes with everything else the same (e.g.
  ``po4ncpa evaluate -m run=<run> camera.star_magnitude=-1,1,3,5``),
  ``<run>/eval/magnitude_sweep.md`` with its figure.
* ``run=<directory of runs>`` (e.g. ``outputs/paper``): a report for each run's latest
  evaluation and an ``index.md`` comparing them all with the paper.

``report.md`` and ``index.md`` are built once as blocks (:mod:`.document`) and written twice:
Markdown here and an HTML page beside it with its figures embedded (:mod:`.html`: ``report.html``,
``index.html``), so both show the same table rows (``magnitude_sweep.md`` and ``analysis.md``, the
latter linked from the report, are Markdown only). ``index.csv`` beside ``index.md``: the same
comparison with the paper as numbers.

Figures: :mod:`.figures`; the paper's numbers: :mod:`.paper` (a dash where the paper gives none).
"""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from ..config.compose import recorded_config
from ..io.run_dir import RecordedConfigError, config_path, read_config
from ..config.sections import magnitude_of_photons, section
from ..errors import ConfigError, UserError
from ..io.checkpoint import system_difference
from ..io.resume import config_differences
from ..io.files import write_json_atomic, write_text_atomic
from ..io.summary import primary_controller, read_analysis, read_summary
from ..io.train_log import read_csv_columns, read_log_rows
from .figures import (controller_order, figure_magnitude_sweep, figure_mean_command, figure_modal_mean,
                      figure_modal_rms, figure_modal_rms_pair, figure_psf_contrast, figure_rejection,
                      figure_step_response, figure_time_series, figure_training_curve, label)
from .fits import write_fits
from .paper import PAPER, PAPER_NCPA_RMS_NM, PAPER_PROTOCOL
from .document import Block, Bullets, Code, Figure, Heading, Link, Paragraph, Strong, Table, csv_cell, to_markdown
from .html import write_html
from .walk import evaluations_below


def is_eval_dir(path: Path) -> bool:
    """An evaluation directory: it holds a ``summary.json`` (a regular file, or something else
    there, a FIFO, that its reader then refuses in one line rather than calling it no evaluation)."""
    return os.path.lexists(Path(path) / "summary.json")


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


def train_run_of(eval_dir: Path, summary: dict, follow_record: bool = False) -> Optional[Path]:
    """The train run an evaluation belongs to: ``<run>/eval/<time>`` -> ``<run>``. The path the
    summary records (an evaluation written elsewhere, ``evaluate.out_dir``) only with
    ``follow_record`` (``po4ncpa analyze``, which loads that run's policy): a report reads the
    files of the evaluation it reports and of the run it sits in, never a folder a received
    summary names."""
    if not summary.get("run"):  # run=none: no train run
        return None
    parent = Path(eval_dir).resolve().parent.parent
    if is_run_dir(parent):
        return parent
    recorded = Path(summary["run"])
    return recorded if follow_record and is_run_dir(recorded) else None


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


def trained_episodes(log_path: Optional[Path]) -> Optional[int]:
    """Episodes the train log records (None without a log)."""
    cols = read_csv_columns(log_path) if log_path is not None else {}
    ep = cols.get("episode")
    return None if ep is None or not np.isfinite(ep).any() else int(np.nanmax(ep)) + 1


def changed_system(summary: dict, log_path: Optional[Path]) -> Optional[str]:
    """The first system key on which the evaluation differs from the run it evaluates, as
    ``"key=<trained> (here <evaluated>)"`` (the run's ``.hydra/config.yaml`` beside its training log);
    None if the same, or if the run's config is not there."""
    recorded = None if log_path is None else config_path(Path(log_path).parent)
    if recorded is None or not recorded.is_file():
        return None
    try:
        return system_difference(read_config(recorded, recorded), recorded_config(summary["config"]))
    except (RecordedConfigError, ConfigError):  # an unreadable or malformed record: no reason given from it
        return None


def worse_than_open_loop(summary: dict, log_path: Optional[Path]) -> Optional[str]:
    """A plain sentence when the agent's Strehl is below open loop's, with the likely reason; else None."""
    agent = summary["agent"]
    ctrl = summary["controllers"]
    if agent not in ctrl or agent == "open_loop" or "open_loop" not in ctrl:
        return None
    a, o = ctrl[agent]["strehl_percent"], ctrl["open_loop"]["strehl_percent"]
    if a >= o:
        return None
    warmup = summary["config"].get("agent", {}).get("warmup_episodes")
    episodes = trained_episodes(log_path)
    changed = changed_system(summary, log_path)
    if changed:
        why = (f"it is evaluated on another system than it was trained on ({changed}); train or fine-tune on this one "
               "(po4ncpa train init=<run> ...)")
    elif episodes is None:
        why = "the training log was not found, so the budget is unknown"
    elif isinstance(warmup, int) and episodes <= warmup:
        why = (f"the agent was trained for {episodes} episodes, all inside its {warmup}-episode warm-up of random "
               "commands: it has not learnt yet; train longer (train.episodes) or use an experiment preset")
    else:
        why = (f"the agent was trained for {episodes} episodes; too few for this system, or a training that did not "
               "converge: see the training curve")
    return f"{label(agent)} is worse than open loop ({a:.2f} % against {o:.2f} % Strehl): {why}."


def _fmt(value: Optional[float], digits: int) -> str:
    return "—" if value is None else f"{value:.{digits}f}"


def _rmse(r: dict, prefix: str = "") -> str:
    """``"median ± std"`` of a :func:`comparison_records` record (``prefix="paper_"``: the paper's)."""
    median, std = r[prefix + "median_rmse_nm"], r[prefix + "rmse_std_nm"]
    if median is None:
        return "—"
    return f"{median:.1f}" if std is None else f"{median:.1f} ± {std:.0f}"


def _minmax(r: dict, prefix: str = "") -> str:
    low, high = r[prefix + "rmse_min_nm"], r[prefix + "rmse_max_nm"]
    return "—" if low is None else f"{low:.1f} / {high:.1f}"


def paper_values(summary: dict) -> dict[str, dict[str, float]]:
    return PAPER.get((summary["coronagraph"], summary["ncpa_mode"]), {})


#: What the report says of the phase-diversity controller, wherever it is evaluated.
MODEL_BASED_NOTE = ("Phase diversity uses a model of the optics, as fitting and fitting + delay use the truth: at each "
                    "frame it fits the NCPA's modes to the last frames through an optical model of the system, the "
                    "DM's known command changes being the diversity (no training; ",
                    Code("conf/agent/phase_diversity.yaml"), "). Its model is the simulated system unless ",
                    Code("agent.model_system"), " says otherwise.")

#: The numbers of :func:`comparison_records` after ``controller`` and ``label``: this evaluation's,
#: then the paper's (``paper_*``, None where the paper gives none). Strehl in percent, RMSE in nm.
COMPARISON_KEYS = ("strehl_percent", "paper_strehl_percent", "strehl_median_percent", "median_rmse_nm", "rmse_std_nm",
                   "paper_median_rmse_nm", "paper_rmse_std_nm", "rmse_min_nm", "rmse_max_nm", "paper_rmse_min_nm",
                   "paper_rmse_max_nm")


def comparison_records(summary: dict) -> list[dict[str, Any]]:
    """One record per controller (report order): ``controller`` (its key), ``label`` and the
    numbers of :data:`COMPARISON_KEYS` (None where missing). The one source of the report's table,
    the index's and ``index.csv``."""
    paper = paper_values(summary)
    records = []
    for name in controller_order(summary):
        s, p = summary["controllers"][name], paper.get(name, {})
        records.append({"controller": name, "label": label(name),
                        **{k: (p.get(k.removeprefix("paper_")) if k.startswith("paper_") else s.get(k))
                           for k in COMPARISON_KEYS}})
    return records


#: Columns of :func:`comparison_rows`.
COMPARISON_HEADER = ["controller", "Strehl [%]", "paper", "median inst. Strehl [%]", "median RMSE ± std [nm]", "paper",
                     "RMSE min / max [nm]", "paper"]


def comparison_rows(summary: dict) -> list[list[str]]:
    """Rows ``controller | Strehl | paper | median inst. Strehl | RMSE | paper | min/max | paper``."""
    return [[r["label"], _fmt(r["strehl_percent"], 2), _fmt(r["paper_strehl_percent"], 2),
             _fmt(r["strehl_median_percent"], 2), _rmse(r), _rmse(r, "paper_"), _minmax(r), _minmax(r, "paper_")]
            for r in comparison_records(summary)]


def system_extras(cfg: dict) -> str:
    """What the system adds to the paper's, for the report's system line: the star's flux, an
    asymmetric Lyot stop, the aberrations that are on ("" for the paper's system)."""
    c = recorded_config(cfg)
    camera, lyot, ab = section(c, "camera"), section(c, "coronagraph").lyot, section(c, "aberrations")
    parts = [f"star {camera.photons:.3g} photons per frame (magnitude {magnitude_of_photons(camera.photons):.3g})"]
    if lyot.bars:
        parts.append(f"asymmetric Lyot stop ({len(lyot.bars)} bars)")
    if ab.lwe.rms_nm > 0:
        parts.append(f"low-wind effect {ab.lwe.rms_nm:g} nm RMS ({', '.join(ab.lwe.modes)})")
    if ab.amplitude.rms_percent > 0:
        parts.append(f"amplitude errors {ab.amplitude.rms_percent:g} % RMS")
    if ab.ao.rms_nm > 0:
        parts.append(f"AO residuals {ab.ao.rms_nm:g} nm RMS x {ab.ao.subframes} sub-frames")
    return "; " + "; ".join(parts)


#: The section title of each report figure.
FIGURE_TITLES = {"modal_rms.png": "RMS modal error per mode (Eq. 6)",
                 "modal_mean.png": "Mean modal error with standard deviation (Eq. 4, 5)",
                 "psf_contrast.png": "Images and raw contrast",
                 "time_series.png": "Modal RMSE and Strehl against time",
                 "training_curve.png": "Training curve"}


def report_blocks(summary: dict, figures: list[str], training_log: Optional[Path],
                  analysis: Optional[dict] = None) -> list[Block]:
    """The blocks of one evaluation's report (``report.md`` and ``report.html``); ``figures``:
    file names in the evaluation directory."""
    prot = summary["protocol"]
    mode = summary["ncpa_mode"]
    pe, ps, pd = PAPER_PROTOCOL[mode]
    cfg = summary["config"]
    ol = summary["controllers"].get("open_loop", {})
    facts = [
        ["run: ", Code(summary["run"])] if summary.get("run") else
        ["run: none (", Code("run=none"), ": the system of the command line, no trained agent)"],
        [f"evaluation: {prot['episodes']} episodes x {prot['steps']} frames, the first {prot['discard']} of each "
         f"left out (paper: {pe} x {ps}, first {pd} left out); seed {prot['seed']}, episodes {prot['first_episode']}.."
         f"{prot['first_episode'] + prot['episodes'] - 1}; engine ", Code(str(cfg["sim"]["engine"])),
         f"; {summary['wall_time_s']:.0f} s"],
        f"system: {cfg['telescope']['name']} pupil, {cfg['telescope']['pupil_pixels']} px; "
        f"{cfg['dm']['n_modes']} modes; noise {'on' if cfg['camera']['noise'] else 'off'}; "
        f"r0 = {cfg['ncpa']['r0_m']} m, L0 = {cfg['ncpa']['L0_m']} m"
        + (f", screens rescaled to {cfg['ncpa']['target_rms_nm']} nm RMS" if cfg["ncpa"].get("target_rms_nm") else "")
        + system_extras(cfg),
    ]
    if summary.get("run"):
        facts += [["checkpoint: ", Code(summary["checkpoint"])] if summary.get("checkpoint")
                  else "checkpoint: none (baseline agent)",
                  "training: " + (training_budget(training_log)
                                  or "not recorded (no train_log.csv with episode, frames, wall_time_s)")]
    warning = worse_than_open_loop(summary, training_log)
    blocks: list[Block] = [
        Heading(1, f"{summary['coronagraph'].upper()}, {mode} NCPA: "
                + (f"{label(summary['agent'])} and the baselines" if summary.get("run")
                   else "the controllers that need no training")),
        Bullets(facts),
        *([Paragraph([Strong(warning)])] if warning else []),
        Heading(2, "This run next to the paper"),
        Table(COMPARISON_HEADER, comparison_rows(summary)),
        Paragraph("Strehl: of the time-averaged noise-free non-coronagraphic PSF over the retained frames of all "
                  "episodes, read on axis (HCIPy's get_strehl_from_focal). RMSE: RMS over the controlled modes of "
                  "NCPA - DM per frame (the fitting error outside them is not included), median ± standard deviation "
                  "over the retained frames. Paper values from its Sec. 3 text; — where it gives none."),
        *([Paragraph(MODEL_BASED_NOTE)] if "phase_diversity" in summary["controllers"] else []),
    ]
    hole = {n: c["dark_hole_contrast"] for n, c in summary["controllers"].items() if "dark_hole_contrast" in c}
    if hole:
        r = cfg["reward"]
        where = (f"{r['region'].replace('_', ' ')} {r['inner_lambda_d']:g}-{r['outer_lambda_d']:g} lambda/D"
                 + ("" if r["region"] == "annulus" else f", side {r['side']}")
                 + (f", |v| < {r['half_height_lambda_d']:g} lambda/D" if r["region"] == "box" else ""))
        blocks.append(Paragraph(f"Dark hole ({where}; the reward of this run): mean raw contrast of the time-averaged "
                                "noise-free coronagraphic image there: "
                                + ", ".join(f"{label(n)} {hole[n]:.2e}" for n in controller_order(summary) if n in hole)
                                + "."))
    if ol.get("median_residual_rms_nm") is not None:
        rms, (prms, pstd) = ol["median_residual_rms_nm"], PAPER_NCPA_RMS_NM
        blocks.append(Paragraph(
            f"Open-loop NCPA: median piston-removed RMS {rms:.0f} nm over the retained frames, "
            f"{rms / prms:.2f} times the paper's {prms:.0f} ± {pstd:.0f} nm (Table 1). The paper's 266 nm and "
            "98.85 % open-loop Strehl do not follow from its own r0 and L0 (see the README); this run "
            "simulates the stated r0 and L0"
            + (f" rescaled to {cfg['ncpa']['target_rms_nm']} nm." if cfg["ncpa"].get("target_rms_nm") else ".")))
    for fig in figures:
        title = FIGURE_TITLES.get(fig, fig)
        blocks += [Heading(2, title), Figure(title, fig)]
        if fig == "psf_contrast.png":
            blocks.append(Paragraph(
                "Raw contrast: azimuthal mean of the time-averaged noise-free coronagraphic image over the "
                "off-axis PSF peak (through the Lyot stop, no focal mask), in one-pixel rings; shaded: the "
                "standard deviation of the per-episode curves. Dashed black: the same from the "
                "background-subtracted observed frames, whose mean keeps the averaged background shot noise. "
                "5-sigma contrast: five times the azimuthal standard deviation of the time-averaged image in "
                "each ring, over the same peak."))
        if fig == "training_curve.png" and training_log is not None:
            blocks.append(Paragraph(["From ", Code(str(training_log)), "."]))
    if analysis is not None:
        blocks += [Heading(2, "What the policy does (po4ncpa analyze)"),
                   Table(ANALYSIS_HEADER, analysis_rows(analysis)),
                   Paragraph(["Details and figures: ", Link("analysis.md", "analysis.md"), "."])]
    return blocks


def render_report(summary: dict, figures: list[str], training_log: Optional[Path],
                  analysis: Optional[dict] = None) -> str:
    """``report.md`` of one evaluation (:func:`report_blocks` as Markdown)."""
    return to_markdown(report_blocks(summary, figures, training_log, analysis))


def write_report(eval_dir: Path, formats: Sequence[str] = ("png",)) -> Path:
    """Figures (``formats``: png, and pdf on request), the time-averaged images as FITS
    (:mod:`.fits`, in ``fits/``) and ``report.md`` of one evaluation directory; returns the
    report's path."""
    eval_dir = Path(eval_dir)
    summary = load_summary(eval_dir)
    primary = primary_controller(summary)
    figures = [figure_modal_rms(summary, primary, eval_dir / "modal_rms.png", formats).name,
               figure_modal_mean(summary, primary, eval_dir / "modal_mean.png", formats).name,
               figure_psf_contrast(summary, primary, eval_dir, eval_dir / "psf_contrast.png", formats).name]
    if summary["ncpa_mode"] == "dynamic":
        figures.append(figure_time_series(summary, eval_dir, eval_dir / "time_series.png", formats).name)
    write_fits(eval_dir, summary)
    log_path = find_training_log(train_run_of(eval_dir, summary))
    if log_path is not None:
        made = figure_training_curve(read_log_rows(log_path), eval_dir / "training_curve.png",
                                     f"training ({log_path.name})", formats)
        if made is not None:
            figures.append(made.name)
    analysis = read_analysis(eval_dir / ANALYSIS) if os.path.lexists(eval_dir / ANALYSIS) else None
    blocks = report_blocks(summary, figures, log_path, analysis)
    path = write_text_atomic(eval_dir / "report.md", to_markdown(blocks))
    write_html(eval_dir / "report.html", blocks, markdown_twin="report.md")  # the same page, self-contained
    return path


EXPERIMENT_ORDER = [("svc", "static"), ("vvc", "static"), ("svc", "dynamic"), ("vvc", "dynamic")]


#: Columns of ``index.csv``: the experiment, its evaluation directory (relative to the index where
#: it lies below it), then :func:`comparison_records` (empty where the paper gives no number).
INDEX_CSV_COLUMNS = ("experiment", "coronagraph", "ncpa_mode", "eval_dir", "controller", "label", *COMPARISON_KEYS)


def index_csv(entries: Sequence[tuple[str, dict]]) -> str:
    """``index.csv`` of ``(eval_dir as written in the index, summary)`` pairs: one row per
    experiment and controller, Strehl in percent and RMSE in nm at full precision; every cell
    through :func:`~.document.csv_cell` (a text starting like a formula gets a leading ``'``)."""
    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=INDEX_CSV_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for rel, s in entries:
        for r in comparison_records(s):
            row = {"experiment": f"{s['coronagraph'].upper()} {s['ncpa_mode']}", "coronagraph": s["coronagraph"],
                   "ncpa_mode": s["ncpa_mode"], "eval_dir": rel, **r}  # r: controller, label, COMPARISON_KEYS
            writer.writerow({k: csv_cell(v) for k, v in row.items()})
    return out.getvalue()


def write_index(root: Path, eval_dirs: list[Path], formats: Sequence[str] = ("png",)) -> Path:
    """``index.md`` in ``root``: every evaluation's figures next to the paper's, with links; for
    each NCPA mode with an SVC and a VVC evaluation, their modal errors side by side
    (``modal_rms_svc_vvc_<mode>.png``, the paper's Fig. 3). Beside it ``index.html`` (the same
    page, self-contained) and ``index.csv`` (:func:`index_csv`). Returns the Markdown's path."""
    root = Path(root)
    entries = []
    for d in eval_dirs:
        s = load_summary(d)
        key = (s["coronagraph"], s["ncpa_mode"])
        order = EXPERIMENT_ORDER.index(key) if key in EXPERIMENT_ORDER else len(EXPERIMENT_ORDER)
        entries.append((order, str(d), d, s))
    entries.sort()
    rows, links, written = [], [], []
    for _, _, d, s in entries:
        name = f"{s['coronagraph'].upper()} {s['ncpa_mode']}"
        here = Path(d).resolve()
        inside = here.is_relative_to(root.resolve())  # a link only below the index; else the name as text
        rel = here.relative_to(root.resolve()) if inside else Path(d)
        page = Link(name, f"{rel.as_posix()}/report.md", f"{rel.as_posix()}/report.html") if inside else name
        written.append((rel.as_posix(), s))
        for row in comparison_rows(s):
            rows.append([[page]] + row)
        p = s["protocol"]
        links.append([page, f": {p['episodes']} x {p['steps']} frames, first {p['discard']} left out, "
                            f"{s['wall_time_s']:.0f} s; ",
                      *(["agent trained in ", Code(Path(s["run"]).name)] if s.get("run") else ["no trained run"]),
                      *([f": {budget}"] if (budget := training_budget(find_training_log(train_run_of(d, s)))) else [])])
    pairs: list[Block] = []
    for mode in ("static", "dynamic"):
        found = {s["coronagraph"]: s for _, _, _, s in entries if s["ncpa_mode"] == mode}
        if "svc" in found and "vvc" in found:
            fig = figure_modal_rms_pair([found["svc"], found["vvc"]], root / f"modal_rms_svc_vvc_{mode}.png", formats)
            pairs += [Heading(2, f"SVC and VVC, {mode} NCPA: RMS modal error per mode"),
                      Figure(f"SVC | VVC {mode}", fig.name)]
    blocks: list[Block] = [
        Heading(1, _index_title([s for *_, s in entries], root)),
        Table(["experiment", *COMPARISON_HEADER], rows),
        Paragraph("Strehl: of the time-averaged noise-free PSF; RMSE: over the controlled modes, median ± std over the "
                  "retained frames; paper values from its Sec. 3 text (— where it gives none). Every experiment's "
                  "report has the modal error bars, images, raw contrast curves and training curve:"),
        Bullets(links),
        *([Paragraph(MODEL_BASED_NOTE)] if any("phase_diversity" in s["controllers"] for *_, s in entries) else []),
        *pairs,
    ]
    path = write_text_atomic(root / "index.md", to_markdown(blocks))
    write_html(root / "index.html", blocks, markdown_twin="index.md")
    write_text_atomic(root / "index.csv", index_csv(written))
    return path


ANALYSIS = "analysis.json"


def analysis_rows(analysis: dict) -> list[list[str]]:
    """The report's short table of ``po4ncpa analyze``: one row per controller."""
    rows = []
    for name, a in analysis["controllers"].items():
        cross = a.get("crossing_hz")
        crossing = "—" if "crossing_hz" not in a else ("stays below 1" if cross is None else f"{cross:.2f}")
        rows.append([label(name), crossing,
                     f"{a['step_gain_median']:.2f} ({a['step_gain_min']:.2f} .. {a['step_gain_max']:.2f})",
                     f"{a['step_sign_right']} / {a['step_cases']}",
                     f"{a['step_settle_median']:g}" if a["step_settle_median"] is not None else "never",
                     str(a["step_never_settled"]), _offsets(analysis, a.get("fixed_offset_noll", []))])
    return rows


def _offsets(analysis: dict, flagged: list[int], shown: int = 5) -> str:
    """The largest fixed offsets, ``"Noll 4 (-295 nm), ..."``, and how many more were flagged."""
    if not flagged:
        return "none"
    err = dict(zip(analysis.get("noll_indices", []), analysis.get("mean_error_nm", [])))
    top = sorted(flagged, key=lambda j: -abs(err.get(j, 0.0)))[:shown]
    more = len(flagged) - len(top)
    return ", ".join(f"Noll {j} ({err[j]:+.0f} nm)" if j in err else f"Noll {j}" for j in top) + (
        f" and {more} more" if more else "")


ANALYSIS_HEADER = ["controller", "rejection crosses 1 at [Hz]", "step gain, median (min .. max)", "sign right",
                   "frames to settle, median", "never settle", "fixed offset (mean NCPA - DM), largest"]


def write_analysis(eval_dir: Path, analysis: dict, curves: Optional[dict], responses: dict, mean: Optional[dict],
                   summary: dict, formats: Sequence[str] = ("png",)) -> Path:
    """``analysis.md``, ``analysis.json`` and the figures of ``po4ncpa analyze`` in the eval dir."""
    eval_dir = Path(eval_dir)
    noll = summary["noll_indices"]
    frame_rate = float(summary["config"]["camera"]["frame_rate_hz"])
    figures = []
    if curves is not None:
        figures.append(("Closed-loop rejection",
                        figure_rejection(curves, frame_rate, eval_dir / "rejection.png", formats)))
    figures.append(("Step response per mode", figure_step_response(responses, noll, analysis["step_nm"],
                                                                     eval_dir / "step_response.png", formats)))
    if mean is not None:
        figures.append(("Mean command and mean error per mode",
                        figure_mean_command(mean, noll, analysis["mean_of"], eval_dir / "mean_command.png", formats)))
    analysis = analysis | {"figures": [p.name for _, p in figures]}
    write_json_atomic(eval_dir / ANALYSIS, analysis)
    blocks: list[Block] = [
        Heading(1, f"What the policy does: {summary['coronagraph'].upper()}, {summary['ncpa_mode']} NCPA"),
        Paragraph(["From ", Code(str(eval_dir)), " (", Code("po4ncpa analyze"), ")."]),
        Table(ANALYSIS_HEADER, analysis_rows(analysis)),
        Paragraph(f"Rejection: residual PSD over open loop's, all modes (Welch, {analysis.get('nperseg', '—')}-frame "
                  "segments); the first frequency where it reaches 1. Step: a static single-mode NCPA of "
                  f"+-{analysis['step_nm']:g} nm on a flat wavefront, every mode, {analysis['step_frames']} frames; "
                  "gain = DM coefficient of that mode over the last quarter of the frames / step; settled: the mode's "
                  f"residual stays within {analysis['settle_fraction']:g} of the step. Fixed offset: modes whose mean "
                  "error over the evaluation is more than 3 standard errors (episode means) and 5 nm from zero."),
    ]
    for title, fig in figures:
        blocks += [Heading(2, title), Figure(title, fig.name)]
    return write_text_atomic(eval_dir / "analysis.md", to_markdown(blocks))


#: Keys an evaluation of a flux sweep may differ in besides the star's flux (where it is written).
SWEEP_FREE_KEYS = ("evaluate.out_dir", "evaluate.report", "evaluate.progress_every_s")


def magnitude_sweep(eval_dirs: Sequence[Path]) -> list[tuple[float, dict]]:
    """``(magnitude, summary)`` of the evaluations, among ``eval_dirs`` (one run's, oldest first),
    that differ from the latest one in the star's flux only (the latest evaluation per flux);
    empty unless there are at least two fluxes."""
    summaries = [load_summary(d) for d in eval_dirs]
    if not summaries:
        return []
    latest = recorded_config(summaries[-1]["config"])
    by_flux: dict[float, dict] = {}
    for s in summaries:
        cfg = recorded_config(s["config"])
        diff = [k for k, _, _ in config_differences(latest, cfg) if k not in SWEEP_FREE_KEYS]
        if set(diff) <= {"camera.star_photons"}:
            by_flux[section(cfg, "camera").photons] = s
    if len(by_flux) < 2:
        return []
    return [(magnitude_of_photons(f), s) for f, s in sorted(by_flux.items(), reverse=True)]


def write_magnitude_sweep(run_dir: Path, points: list[tuple[float, dict]], formats: Sequence[str] = ("png",)) -> Path:
    """``<run>/eval/magnitude_sweep.md`` and its figure: each controller's Strehl and RMSE per magnitude."""
    out = Path(run_dir) / "eval"
    fig = figure_magnitude_sweep(points, out / "magnitude_sweep.png", formats)
    names = [n for n in controller_order(points[0][1]) if all(n in s["controllers"] for _, s in points)]
    header = ["magnitude", "photons per frame"] + [f"{label(n)} Strehl [%] / RMSE [nm]" for n in names]
    rows = []
    for mag, s in points:
        flux = section(recorded_config(s["config"]), "camera").photons
        rows.append([f"{mag:g}", f"{flux:.3g}"] + [f"{s['controllers'][n]['strehl_percent']:.2f} / "
                                                   f"{s['controllers'][n]['median_rmse_nm']:.1f}" for n in names])
    s0 = points[0][1]
    blocks = [
        Heading(1, f"{s0['coronagraph'].upper()}, {s0['ncpa_mode']} NCPA: against the star's magnitude"),
        Paragraph(["Run ", Code(str(s0["run"])), f", evaluated with the same protocol ({s0['protocol']['episodes']} "
                   f"episodes x {s0['protocol']['steps']} frames) at each flux; zero point: magnitude 1 = 3.67e9 "
                   "photons per frame. Strehl of the time-averaged PSF; median modal RMSE over the retained frames."]),
        Table(header, rows),
        Paragraph(["Evaluations: ", *_joined([Code(Path(s["eval_dir"]).name) for _, s in points], ", ")]),
        Figure("against magnitude", fig.name),
    ]
    return write_text_atomic(out / "magnitude_sweep.md", to_markdown(blocks))


def _joined(items: Sequence[Any], sep: str) -> list[Any]:
    """``items`` with ``sep`` between each two (inline pieces of a paragraph)."""
    out: list[Any] = []
    for k, item in enumerate(items):
        out += [sep, item] if k else [item]
    return out


#: The index of a folder holding exactly the paper's four experiments, and those experiments.
PAPER_INDEX_TITLE = "The paper's four experiments: this reproduction next to Taskin et al. 2026"
PAPER_EXPERIMENTS = {(c, m) for c in ("svc", "vvc") for m in ("static", "dynamic")}


def _index_title(summaries: list[dict], root: Path) -> str:
    """The index's title by what it holds: the paper's four experiments, or how many evaluations."""
    held = [(s["coronagraph"], s["ncpa_mode"]) for s in summaries]
    if len(held) == len(PAPER_EXPERIMENTS) and set(held) == PAPER_EXPERIMENTS:
        return PAPER_INDEX_TITLE
    return f"{len(held)} evaluation{'s' if len(held) != 1 else ''} under {root.name}: next to Taskin et al. 2026"


def report_sources(target: Path) -> list[Path]:
    """The evaluation directories ``po4ncpa report run=<target>`` reports on: ``target`` itself (an
    eval dir), a train run's latest evaluation, or each run's latest under a directory of runs.
    with the evaluations outside any run's ``eval/`` there (``po4ncpa evaluate run=none``'s,
    ``outputs/evaluate/...``). One-line :class:`UserError` when there is none, or for a folder
    tree deeper than :data:`~po4ncpa_cli.io.walk.MAX_DEPTH` (:func:`~.walk.evaluations_below`)."""
    target = Path(target)
    if not target.is_dir():
        raise UserError(f"run={target}: no such directory")
    if is_eval_dir(target):
        return [target]
    if is_run_dir(target):
        latest = latest_eval_dir(target)
        if latest is None:
            raise UserError(f"run={target}: no evaluation yet (no eval/<time>/summary.json); "
                            f"run `po4ncpa evaluate run={target}` first")
        return [latest]
    runs, loose = evaluations_below(target)
    evals = [e for e in (latest_eval_dir(r) for r in runs) if e is not None] + loose
    if not evals:
        raise UserError(f"run={target}: neither an evaluation, a train run, nor a directory of evaluated runs")
    return evals


def report_path(target: Path, formats: Sequence[str] = ("png",)) -> list[Path]:
    """Write the report(s) for ``target`` (eval dir, run dir or directory of runs, see
    :func:`report_sources`); their paths. ``formats``: of the figures, png and optionally pdf."""
    target = Path(target)
    evals = report_sources(target)
    reports = [write_report(e, formats) for e in evals]
    if is_eval_dir(target):
        return reports
    if is_run_dir(target):
        points = magnitude_sweep(sorted(p for p in (target / "eval").glob("*") if is_eval_dir(p)))
        return reports + ([write_magnitude_sweep(target, points, formats)] if points else [])
    return reports + [write_index(target, evals, formats)]



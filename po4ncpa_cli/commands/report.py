"""``po4ncpa report run=<run or eval directory>``: the paper's figures, ``report.md`` and ``report.html``.

* ``run=<eval dir>`` (holds ``summary.json``): report of that evaluation.
* ``run=<train run dir>``: report of its latest evaluation (``<run>/eval/<time>/``).
* ``run=<directory of runs>`` (e.g. ``outputs/paper``): a report for each run's latest
  evaluation and an ``index.md`` comparing them all with the paper (``index.html``, ``index.csv``).

Figures, text and the FITS images (``<eval dir>/fits/``): :mod:`po4ncpa_cli.report`.
"""

from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from ..config.compose import recorded_config
from ..errors import UserError, exit_on_error
from ..io.resume import evaluation_target
from ..report.fits import FITS_DIR
from ..report.markdown import load_summary, report_path, report_sources

REQUIRED = ("an eval directory, a train run directory or a directory of runs, "
            "e.g. po4ncpa report run=outputs/train/svc_static/<time>")


def write_reports(cfg: DictConfig) -> list[Path]:
    """The reports of ``po4ncpa report`` for a composed ``report`` config (``run``,
    ``report.formats``): their paths. One-line :class:`~po4ncpa_cli.errors.UserError` for a
    missing or wrong ``run=`` or an unknown format."""
    target = evaluation_target(cfg, REQUIRED)
    formats = OmegaConf.select(cfg, "report.formats", default=["png"])
    formats = [formats] if isinstance(formats, str) else list(formats or [])
    if "png" not in formats or not set(formats) <= {"png", "pdf"} or len(set(formats)) != len(formats):
        raise UserError(f"report.formats={formats} is not allowed: must be [png] or [png,pdf]")
    return report_path(target, formats)


def reported_configs(cfg: DictConfig) -> list[tuple[Path, DictConfig]]:
    """``po4ncpa report run=<target> --cfg job``: for each evaluation it writes a report of, its
    directory and the config it ran with (its ``summary.json``'s, recorded as data) with this
    command's ``run`` and ``report`` keys. One-line :class:`~po4ncpa_cli.errors.UserError` as
    :func:`write_reports`."""
    target = evaluation_target(cfg, REQUIRED)
    mine = OmegaConf.create({"run": str(target), "report": OmegaConf.to_container(cfg.report)})
    return [(e, OmegaConf.merge(recorded_config(load_summary(e)["config"]), mine)) for e in report_sources(target)]


@exit_on_error
def run(cfg: DictConfig) -> list[Path]:
    """Entry point of ``po4ncpa report``: user mistakes exit 2 with one line."""
    paths = write_reports(cfg)
    for p in paths:
        print(f"po4ncpa report: {p}")
        for beside in (p.with_suffix(".html"), p.with_suffix(".csv")):  # report.html, index.html, index.csv
            if beside.is_file():
                print(f"po4ncpa report: {beside}")
        if p.name == "report.md" and (p.parent / FITS_DIR).is_dir():
            print(f"po4ncpa report: {p.parent / FITS_DIR}/ (time-averaged images as FITS)")
    return paths

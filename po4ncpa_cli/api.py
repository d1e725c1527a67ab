"""The Python API: compose a config, train, evaluate, report and load the results, without the CLI.

Each function is the console script's subcommand, through the same code: the config is composed
from Hydra overrides exactly as ``po4ncpa <subcommand> <overrides>`` composes it (site configs
and range checks included), and the job is the subcommand's own function
(:func:`po4ncpa_cli.commands.train.run`, :func:`po4ncpa_cli.evaluation.evaluate_run`,
:func:`po4ncpa_cli.commands.report.write_reports`). Mistakes raise the package's one-line errors
(:class:`~po4ncpa_cli.errors.ConfigError`, :class:`~po4ncpa_cli.errors.UserError`) instead of
exiting::

    from po4ncpa_cli import api

    run = api.train("experiment=smoke")                       # a run directory (Path)
    eval_dir = api.evaluate(run, "experiment=smoke")          # <run>/eval/<time>/ (Path)
    summary = api.load_summary(eval_dir)                      # summary.json as a dict
    episodes = api.load_episodes(eval_dir, "open_loop")       # numpy arrays, units in .units

What differs from the console script: no Hydra job runs (Hydra has no public call that runs one
job outside ``hydra.main``; its compose API makes no run directory), so :func:`train` takes the
run directory Hydra would (``hydra.run.dir``: ``outputs/train/<coronagraph>_<ncpa>/<time>``)
and writes there the two of Hydra's records that po4ncpa reads back, ``.hydra/config.yaml`` and
``.hydra/overrides.yaml`` (not Hydra's own ``hydra.yaml``); a run trained here is resumed,
evaluated and reported like any other. Messages go to stdout (or to the caller's logging
configuration); there is no ``train.log``. Multiruns (``-m``) are the console script's.
"""

from __future__ import annotations

import copy
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np
from omegaconf import DictConfig, OmegaConf, open_dict

from .commands import subcommand_checks
from .config import compose as compose_config
from .errors import UserError
from .io.resume import check_existing_run, claim_run_dir, expand_resume, hydra_quote, release_claim, resolve_latest
from .io.storage import read_episodes, read_system
from .io.files import write_text_atomic
from .io.summary import primary_controller, read_summary

#: The subcommands whose config :func:`compose` composes (``conf/<name>.yaml``).
SUBCOMMANDS = ("train", "evaluate", "report", "analyze", "inspect")


def _strings(values: Sequence[Any], where: str) -> list[str]:
    """``values`` (overrides such as ``'coronagraph=vvc'``, dataset names, formats) as a list of
    strings; a :class:`TypeError` naming ``where`` for one string alone or an item that is not one."""
    if isinstance(values, str):
        raise TypeError(f"{where} is a list of strings, not one string {values!r:.40}")
    bad = next((v for v in values if not isinstance(v, str)), None)
    if bad is not None:
        raise TypeError(f"{where}: each is a string (an override such as 'coronagraph=vvc', a name), not "
                        f"{type(bad).__name__} {bad!r:.40}")
    return list(values)


def _path(value: Any, what: str) -> Path:
    """``value`` as a :class:`~pathlib.Path`; a :class:`TypeError` naming ``what`` for anything
    but a string or a path."""
    if not isinstance(value, (str, os.PathLike)):
        raise TypeError(f"{what} is a path (a str or a pathlib.Path), not {type(value).__name__} {value!r:.40}")
    return Path(value)


def compose(*overrides: str, subcommand: str = "train") -> DictConfig:
    """The config ``po4ncpa <subcommand> <overrides>`` runs with, e.g.
    ``compose("experiment=smoke", "coronagraph=vvc")``: Hydra's composition of
    ``conf/<subcommand>.yaml`` with the overrides, site configs included, checked with the
    common and the subcommand's own range checks. One-line :class:`ConfigError` otherwise.

    For ``evaluate`` this is the evaluate config composed from the command line; the config an
    evaluation of a run actually uses (the run's own system) is :func:`evaluation_config`.
    """
    if subcommand not in SUBCOMMANDS:
        raise UserError(f"subcommand={subcommand!r} is not one of: {', '.join(SUBCOMMANDS)}")
    return compose_config(subcommand, _strings(overrides, "compose"), extra_checks=subcommand_checks(subcommand))


def _job_config(full: DictConfig) -> DictConfig:
    """A composed config without its ``hydra`` node: what a Hydra job hands its task function."""
    cfg = copy.deepcopy(full)
    with open_dict(cfg):
        del cfg["hydra"]
    return cfg


def train(*overrides: str, run_dir: Optional[str | Path] = None) -> Path:
    """``po4ncpa train <overrides>``: train PO4NCPA; returns the run directory.

    ``run_dir``: where the run goes (``hydra.run.dir=<dir>`` on the command line); by default
    Hydra's ``outputs/train/<coronagraph>_<ncpa>/<time>`` under the working directory.
    ``resume=<dir>`` continues that run (its own overrides first, as the console script does).
    The directory then holds ``.hydra/config.yaml``, ``.hydra/overrides.yaml``, the checkpoints,
    ``train_log.csv``, ``training_curve.png`` and ``episodes/`` (:mod:`po4ncpa_cli.commands.train`).
    Raises :class:`ConfigError` / :class:`UserError` (one line) for a wrong override or a
    directory that holds another run, :class:`~po4ncpa_cli.errors.RunFailure` if training diverges.
    """
    from .commands.train import run
    from .io.run_start import output_dir

    given = _strings(overrides, "train")
    if run_dir is not None:
        _path(run_dir, "train(run_dir=...)")
        given.append(f"hydra.run.dir={hydra_quote(str(run_dir))}")
    given = expand_resume(given, given, multirun=False)
    full = compose_config("train", given, return_hydra_config=True, extra_checks=subcommand_checks("train"))
    check_existing_run(full, multirun=False)
    cfg = _job_config(full)
    target = output_dir(cfg, Path(str(full.hydra.run.dir)))
    claim_run_dir(target)  # the lock the console script takes before Hydra writes .hydra/
    try:
        subdir = full.hydra.output_subdir
        if subdir is not None:
            records = target / str(subdir)
            records.mkdir(parents=True, exist_ok=True)
            write_text_atomic(records / "config.yaml", OmegaConf.to_yaml(cfg))
            write_text_atomic(records / "overrides.yaml", OmegaConf.to_yaml(OmegaConf.create(
                list(full.hydra.overrides.task))))
        return run(cfg, target)
    finally:
        release_claim()


def evaluation_config(run: str | Path, *overrides: str) -> DictConfig:
    """The config ``po4ncpa evaluate run=<run> <overrides>`` will use (what its ``--cfg job``
    prints): the run's own system and agent with the evaluation's keys and the overrides.
    ``run``: a train run directory, ``"latest"`` or ``"none"`` (no trained run)."""
    from .evaluation import evaluation_job, run_target

    given = [f"run={hydra_quote(str(_path(run, 'evaluation_config(run)')))}", *_strings(overrides, "evaluation_config")]
    composed = compose(*given, subcommand="evaluate")
    return evaluation_job(run_target(composed), given, composed)[0]


def evaluate(run: str | Path, *overrides: str) -> Path:
    """``po4ncpa evaluate run=<run> <overrides>``: the trained agent and the controllers that
    need no training on the same screens; returns the evaluation directory
    (``<run>/eval/<time>/``, or ``evaluate.out_dir``), which holds ``summary.json``
    (:func:`load_summary`), ``episodes_<controller>.h5`` (:func:`load_episodes`), the config and,
    unless ``evaluate.report=false``, ``report.md`` and its figures.

    ``run``: a train run directory, ``"latest"`` (the newest under ``./outputs``) or ``"none"``
    (the composed system, no trained run). ``experiment=smoke`` as an override gives the smoke
    experiment's short protocol. An interrupt (Ctrl-C) raises
    :class:`po4ncpa_cli.evaluation.Interrupted` (its ``eval_dir`` holds the finished
    batches: the same call with ``evaluate.out_dir=<that dir>`` resumes it).
    """
    from .evaluation import evaluate_run, run_target

    given = [f"run={hydra_quote(str(_path(run, 'evaluate(run)')))}", *_strings(overrides, "evaluate")]
    composed = compose(*given, subcommand="evaluate")
    eval_dir, _ = evaluate_run(run_target(composed), given, composed=composed)
    return Path(eval_dir)


def report(target: str | Path, formats: Sequence[str] = ("png",)) -> list[Path]:
    """``po4ncpa report run=<target> report.formats=[...]``: ``report.md`` and the figures of an
    evaluation directory, of a train run's latest evaluation, or of every run under a directory
    (with ``index.md`` comparing them with the paper); returns the Markdown files written.
    ``formats``: ``("png",)`` or ``("png", "pdf")``."""
    from .commands.report import write_reports

    target = _path(target, "report(target)")
    shown = ",".join(_strings(formats, "report(formats)"))
    cfg = compose(f"run={hydra_quote(str(target))}", f"report.formats=[{shown}]", subcommand="report")
    return write_reports(cfg)


def _summary_path(path: Path) -> Path:
    """``summary.json`` of ``path``: the file itself, an evaluation directory's, or the latest
    evaluation's of a train run directory; ``"latest"``: the newest evaluation under ./outputs
    (as ``run=latest``)."""
    from .report.markdown import is_eval_dir, latest_eval_dir

    path = Path(resolve_latest(str(path), "summary.json", "evaluation"))
    if path.is_file():
        return path
    if is_eval_dir(path):
        return path / "summary.json"
    if path.is_dir():
        latest = latest_eval_dir(path)
        if latest is not None:
            return latest / "summary.json"
        raise UserError(f"{path}: no summary.json, and no evaluation under {path / 'eval'}")
    raise UserError(f"{path}: no such file or directory")


def load_summary(path: str | Path) -> dict[str, Any]:
    """``summary.json`` of an evaluation as a dict, checked against its layout
    (:mod:`po4ncpa_cli.io.summary`; every key in docs/files.md).

    ``path``: the file, an evaluation directory, or a train run directory (its latest
    evaluation). Main keys, per controller under ``summary["controllers"][name]``:
    ``strehl_percent`` (Strehl of the time-averaged PSF, %), ``median_rmse_nm`` (nm RMS OPD),
    ``modal_rms_nm`` / ``modal_mean_nm`` / ``modal_std_nm`` (per mode, nm, in the order of
    ``summary["noll_indices"]``), ``contrast`` (``separation_lambda_d`` in lambda/D and
    ``raw_contrast``, dimensionless: the azimuthal mean of the noise-free mean image divided by
    the off-axis PSF peak) and ``contrast_noisy`` (the same from the observed frames).
    """
    return read_summary(_summary_path(_path(path, "load_summary(path)")))


@dataclass(frozen=True)
class Episodes:
    """The episodes of one episode file (:mod:`po4ncpa_cli.io.storage` layout) as numpy arrays.

    ``data[name]``: the dataset ``name`` of every episode stacked on a leading episode axis N,
    in episode order (``episodes[name]`` is the same); evaluation files, T frames each:

    * ``images`` (N, T, ny, nx) float32, photons per pixel (observed; background subtracted by default);
    * ``dm_coeffs``, ``ncpa_coeffs`` (N, T, n_modes) float64, metres of RMS OPD per orthonormal
      mode (columns: ``system["noll_indices"]``); ``actions`` (N, T - 1, n_modes), metres;
    * ``strehl``, ``reward`` (N, T) dimensionless; ``residual_rms`` (N, T) metres;
      ``time`` (N, T) seconds;
    * ``mean_psf``, ``mean_image_noiseless``, ``final_psf``, ``final_image_noiseless``
      (N, ny, nx) float64 photons (noise free; means over the retained frames, or the last frame).

    ``units[name]``: the ``units`` attribute the file gives each dataset (of ``data`` and of
    ``system``). ``episode`` (N,): the episode indices. ``system``: the ``/system`` datasets
    (``noll_indices`` (n_modes,), ``separation_lambda_d`` (ny, nx) in lambda/D, ...). ``attrs``:
    the file's root attributes (``offaxis_peak_photons``: raw contrast = image / it,
    ``pixel_scale_mas``, ``config_yaml``, ...). ``protocol``: the evaluation protocol
    (``episodes``, ``steps``, ``discard``: frames ``t < discard`` are left out of every metric,
    ...; None for a training file). ``controller``: whose episodes they are.
    """

    path: Path
    controller: str
    episode: np.ndarray
    data: dict[str, np.ndarray]
    units: dict[str, str]
    system: dict[str, np.ndarray]
    attrs: dict[str, Any]
    protocol: Optional[dict[str, Any]]

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[name]

    def __len__(self) -> int:
        return len(self.episode)


def _episode_file(path: Path, controller: Optional[str]) -> Path:
    """The episode file of ``controller`` in an evaluation directory (default:
    :func:`~po4ncpa_cli.io.summary.primary_controller`), or ``path`` itself when it is a file."""
    if path.is_file() or (path.exists() and not path.is_dir()):  # a FIFO or device: read_episodes says so
        return path
    summary = load_summary(path)
    name = primary_controller(summary) if controller is None else controller
    if name not in summary["files"]:
        raise UserError(f"controller={name} was not evaluated in {_summary_path(path).parent}; choose one of: "
                        f"{', '.join(summary['files'])}")
    return _summary_path(path).parent / summary["files"][name]


def load_episodes(path: str | Path, controller: Optional[str] = None,
                  datasets: Optional[Sequence[str]] = None) -> Episodes:
    """The episodes of an episode file as numpy arrays with their units (:class:`Episodes`).

    ``path``: an episode file (``episodes_<controller>.h5``, a training's
    ``episodes/train_*.h5``), or an evaluation directory (or a train run directory: its latest
    evaluation) with ``controller`` naming one of its controllers (default: the evaluated
    agent; for ``run=none`` the first controller). ``datasets``: read only these (e.g.
    ``["ncpa_coeffs", "dm_coeffs"]``, leaving the frames on disk); None: all. The file's layout is
    checked (:func:`po4ncpa_cli.io.storage.read_episodes`); one-line :class:`UserError` otherwise,
    or if its episodes differ in length or in their datasets.
    """
    if controller is not None and not isinstance(controller, str):
        raise TypeError(f"load_episodes(controller=...) is a controller's name, not {type(controller).__name__} "
                        f"{controller!r:.40}")
    if datasets is not None:
        datasets = _strings(datasets, "load_episodes(datasets=...)")
    file = _episode_file(_path(path, "load_episodes(path)"), controller)
    episodes, attrs = read_episodes(file, datasets)
    if not episodes:
        raise UserError(f"{file}: holds no episode")
    system, units = read_system(file)
    scalars = ("episode", "controller", "seed")
    names = [k for k in episodes[0] if k not in scalars]
    data = {}
    for name in names:
        lacking = [int(ep["episode"]) for ep in episodes if name not in ep]
        if lacking:
            raise UserError(f"{file}: episodes {', '.join(map(str, lacking[:5]))} have no {name} dataset: "
                            f"read them one by one with po4ncpa_cli.io.storage.read_episodes, or pass datasets=")
        shapes = {np.shape(ep[name]) for ep in episodes}
        if len(shapes) != 1:
            raise UserError(f"{file}: the episodes' {name} differ in shape ({', '.join(map(str, sorted(shapes)))}): "
                            "read them one by one with po4ncpa_cli.io.storage.read_episodes")
        data[name] = np.stack([ep[name] for ep in episodes])
    protocol = attrs.get("protocol")
    return Episodes(path=file, controller=str(attrs.get("controller", episodes[0]["controller"])),
                    episode=np.array([int(ep["episode"]) for ep in episodes], dtype=np.int64), data=data,
                    units={k: v for k, v in units.items() if k in data or k in system}, system=system, attrs=attrs,
                    protocol=json.loads(protocol) if isinstance(protocol, str) else None)


__all__ = ["Episodes", "compose", "evaluate", "evaluation_config", "load_episodes", "load_summary", "report", "train"]

"""``po4ncpa evaluate run=<train run directory>``: the paper's evaluation protocol (Sec. 3).

Rebuilds the system from ``<run>/.hydra/config.yaml`` (overrides replace its values key by key),
loads the trained agent from the run's checkpoint, and runs it with the three baselines (open
loop, fitting, fitting + delay) on the same NCPA screens and photon-noise seeds
(:mod:`po4ncpa_cli.evaluation`): episode ``k`` of every controller is episode
``eval.first_episode + k`` of seed ``eval.seed`` (the run's seed by default).

Protocol (``eval=quick`` default, ``eval=paper``): ``eval.<mode>.episodes`` episodes of
``eval.<mode>.steps`` frames for ``ncpa.mode`` = static or dynamic; frames
``t < eval.<mode>.discard`` are left out of every metric.

Writes into ``<run>/eval/<time>/``, or into ``evaluate.out_dir`` (for a run on a read-only or
shared disk):

* ``config.yaml``, ``overrides.yaml`` at the start; ``partial/`` batch files while it runs;
* ``episodes_<controller>.h5``: the episodes (layout of :mod:`po4ncpa_cli.io.storage`, documented
  in docs/files.md), with per-episode noise-free mean images over the retained frames;
* ``summary.json``: the metrics of :mod:`po4ncpa_cli.metrics` per controller and the run's
  metadata (keys documented in the README);
* ``report.md``, figures and ``fits/`` (:mod:`po4ncpa_cli.report`) unless ``evaluate.report=false``.

An interrupted evaluation (Ctrl-C, SIGTERM, SIGKILL) keeps its finished batches and no
half-written file; the same command with ``evaluate.out_dir=<that eval dir>`` resumes it
(:func:`po4ncpa_cli.evaluation.evaluate`).
"""

from __future__ import annotations

import shlex
import signal
import sys
from contextlib import contextmanager
from datetime import datetime
from pathlib import Path
from typing import Any, Iterator, Optional, Sequence

from omegaconf import DictConfig, OmegaConf

from ..agents.settings import PhaseDiversitySettings
from ..config import compose, recorded_config, validate
from ..config.budget import check_memory
from ..config.sections import section
from ..errors import ConfigError, UserError, exit_on_error, first_line
from ..evaluation import Protocol, batch_episodes, controller_labels, evaluate
from ..evaluation_settings import EVALUATION_CHECKS
from ..io.checkpoint import SYSTEM_SECTIONS, load_checkpoint
from ..io.resume import flock_dir, hydra_quote, resolve_latest
from ..report.markdown import find_training_log, worse_than_open_loop, write_report

#: Top-level keys of the evaluate config that are the evaluation's own, never the run's.
EVAL_KEYS = ("run", "eval", "evaluate")


#: ``run=none``: no trained run; the untrained controllers on the composed system, written under
#: ``outputs/evaluate/<coronagraph>_<mode>/<time>/``.
NO_RUN = "none"


def is_no_run(value) -> bool:
    """``run=none``: an evaluation of the composed system without a trained run."""
    return value is not None and str(value).strip().lower() == NO_RUN


def new_eval_dir(parent: Path) -> Path:
    """A fresh ``<parent>/<time>`` (``_1``, ``_2``, ... appended if that second is taken), e.g.
    ``<run>/eval/<time>``."""
    base = Path(parent) / datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
    path, k = base, 0
    while True:
        try:
            path.mkdir(parents=True)
            return path
        except FileExistsError:
            k += 1
            path = base.with_name(f"{base.name}_{k}")


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------
#: The protocol's and the command's range rows, and the phase-diversity controller's settings
#: when it is the agent (``agent=phase_diversity``).
EXTRA_CHECKS = EVALUATION_CHECKS + PhaseDiversitySettings.checks("agent", lambda c: c.agent.name == "phase_diversity")


def load_run_config(run_dir) -> DictConfig:
    """The resolved config a train run saved; one-line :class:`UserError` otherwise.

    ``<run>/.hydra/config.yaml`` (Hydra's record of the job), or, for a run written elsewhere
    (``train.run_dir``), the config recorded in its checkpoint (``best.pt``, else ``latest.pt``).
    Each section of the system (:data:`~po4ncpa_cli.io.checkpoint.SYSTEM_SECTIONS`) must be there,
    complete, resolvable and of the right types.
    """
    if run_dir is None or str(run_dir) in ("", "???", "None"):
        raise UserError("run= is required: the train run directory to evaluate, "
                        "e.g. po4ncpa evaluate run=outputs/train/svc_static/<time>")
    path = Path(str(run_dir))
    if not path.is_dir():
        raise UserError(f"run={run_dir}: no such directory")
    cfg_path = path / ".hydra" / "config.yaml"
    if cfg_path.is_file():
        try:
            cfg = recorded_config(cfg_path)
        except Exception as exc:  # YAML errors come in several types
            raise UserError(f"{cfg_path}: unreadable config ({first_line(exc)})") from None
    else:
        found = [path / "checkpoints" / name for name in ("best.pt", "latest.pt") if (path / "checkpoints" / name).is_file()]
        if not found:
            raise UserError(f"run={run_dir}: not a train run directory (no .hydra/config.yaml)")
        cfg_path = found[0]
        try:
            cfg = recorded_config(load_checkpoint(cfg_path)["config_yaml"])
        except Exception as exc:  # a checkpoint whose config does not parse
            raise UserError(f"{cfg_path}: unreadable config in checkpoint ({first_line(exc)})") from None
    if not isinstance(cfg, DictConfig) or "coronagraph" not in cfg or "ncpa" not in cfg:
        raise UserError(f"{cfg_path}: not a po4ncpa train config (no coronagraph / ncpa sections)")
    for name in SYSTEM_SECTIONS:
        try:
            section(cfg, name)
        except ConfigError as exc:
            raise UserError(f"{cfg_path}: section '{name}' is missing or malformed ({str(exc)[:200]})") from None
    return cfg


def evaluation_config(run_cfg: DictConfig, composed: DictConfig, overrides: Sequence[str] = ()) -> DictConfig:
    """The config an evaluation runs with: the run's config, the command-line ``overrides``.

    ``composed`` is the composed ``evaluate`` config (it holds the overridden values, typed, and
    the ``eval`` / ``evaluate`` / ``run`` sections). A group override (``coronagraph=vvc``)
    replaces the run's whole section; a key override (``sim.engine=torch``) that one key
    (``~key`` deletions are refused). ``experiment=`` and ``hydra...`` overrides never touch the
    run's system.
    """
    from hydra.core.override_parser.overrides_parser import OverridesParser

    cfg = OmegaConf.create(OmegaConf.to_container(run_cfg, resolve=True))
    try:
        parsed = OverridesParser.create().parse_overrides(list(overrides))
    except Exception as exc:
        raise ConfigError(first_line(exc)) from None
    for ov in parsed:
        key = ov.key_or_group
        top = key.split(".")[0].split("/")[0]
        if top in EVAL_KEYS or top in ("hydra", "experiment") or key.startswith("hydra/"):
            continue
        if ov.is_delete():
            raise ConfigError(f"~{key}: deleting keys of the run's config is not supported; override the value instead")
        value = OmegaConf.select(composed, key.replace("/", "."), throw_on_missing=False)
        if isinstance(value, DictConfig):
            value = OmegaConf.to_container(value, resolve=True)
        OmegaConf.update(cfg, key.replace("/", "."), value, merge=False, force_add=True)
    for key in ("eval", "evaluate"):
        cfg[key] = OmegaConf.to_container(composed[key], resolve=True)
    run = OmegaConf.select(composed, "run", throw_on_missing=False)
    cfg.run = None if run is None else str(run)
    user_keys = {ov.key_or_group for ov in parsed}
    if cfg.evaluate.get("engine") is not None and not ({"sim.engine", "sim"} & user_keys):
        cfg.sim.engine = cfg.evaluate.engine  # an explicit sim.engine= wins
    validate(cfg, EXTRA_CHECKS)
    return cfg


@contextmanager
def terminate_as_interrupt() -> Iterator[None]:
    """Turn SIGTERM into ``KeyboardInterrupt`` so temporary files are cleaned up on the way out."""
    def handler(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread (e.g. some launchers): leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def run_target(cfg: DictConfig) -> str:
    """The ``run=`` of a composed ``evaluate`` config, ``latest`` resolved to the newest train run."""
    return resolve_latest(OmegaConf.select(cfg, "run", throw_on_missing=False), "checkpoints/latest.pt", "train run")


def evaluation_job(run_dir, overrides: Sequence[str] = (), composed: Optional[DictConfig] = None
                   ) -> tuple[DictConfig, DictConfig, Path, bool]:
    """What ``po4ncpa evaluate run=<run_dir> <overrides>`` will use: ``(config, run config, run
    directory, no run)``, the config being the run's own system and agent (the run config) with
    the evaluation's keys and the overrides (``run=none``: the composed system; the run directory
    is then where its evaluations go). ``composed``: the composed ``evaluate`` config, if the
    caller has it."""
    no_run = is_no_run(run_dir)
    if composed is None:
        composed = compose("evaluate", [o for o in overrides if not o.startswith("run=")]
                           + [f"run={NO_RUN if no_run else run_dir}"])
    if no_run:
        # No trained run: the system is the composed one, and the agent is evaluated only if it
        # needs no training (agent=phase_diversity, a baseline).
        run_cfg = OmegaConf.create({k: v for k, v in OmegaConf.to_container(composed, resolve=True).items()
                                    if k not in EVAL_KEYS})
        cfg = evaluation_config(run_cfg, composed, overrides)
        cfg.run = None
        return cfg, run_cfg, Path("outputs") / "evaluate" / f"{cfg.coronagraph.type}_{cfg.ncpa.mode}", True
    run_cfg = load_run_config(run_dir)
    cfg = evaluation_config(run_cfg, composed, overrides)
    cfg.run = str(Path(str(run_dir)).resolve())  # the run itself, not `latest` (which may later name another run)
    return cfg, run_cfg, Path(str(run_dir)), False


def evaluate_run(run_dir, overrides: Sequence[str] = (), composed: Optional[DictConfig] = None,
                 log=print) -> tuple[Path, dict[str, Any]]:
    """``po4ncpa evaluate run=<run_dir> <overrides>`` from Python: ``(eval_dir, summary)``.

    ``composed``: the composed ``evaluate`` config when the caller has it (the CLI); otherwise it
    is composed here from ``overrides`` exactly as the CLI does. Writes the report unless
    ``evaluate.report=false``. An interrupt (Ctrl-C, SIGTERM) keeps the finished batches for a
    resume; an eval directory still empty is removed.
    """
    cfg, run_cfg, run_dir, no_run = evaluation_job(run_dir, overrides, composed)
    check_memory(cfg, len(controller_labels(cfg)) * batch_episodes(cfg, Protocol.from_config(cfg)),
                 "evaluate.batch_episodes (times the controllers)")
    out_dir = cfg.evaluate.get("out_dir")
    if out_dir is not None:
        eval_dir = Path(str(out_dir)).expanduser()
    else:
        eval_dir = new_eval_dir(run_dir if no_run else run_dir / "eval")
    try:
        eval_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"evaluate.out_dir={eval_dir}: cannot create it ({exc.strerror})") from None
    lock = flock_dir(eval_dir, "eval.lock", "po4ncpa evaluate")
    try:
        try:
            with terminate_as_interrupt():
                summary = evaluate(cfg, run_cfg, run_dir, eval_dir, overrides=overrides, log=log)
        finally:
            (eval_dir / "eval.lock").unlink(missing_ok=True)
            lock.close()
    except BaseException as exc:
        # <run>/eval/<time>, then <run>/eval, if left empty (never a folder of the user's own)
        for d in (eval_dir,) if out_dir is not None or no_run else (eval_dir, eval_dir.parent):
            if d.is_dir() and not any(d.iterdir()):
                d.rmdir()
        if isinstance(exc, KeyboardInterrupt) and eval_dir.is_dir():
            raise Interrupted(eval_dir) from None
        raise
    if cfg.evaluate.report:
        try:
            write_report(eval_dir)
        except KeyboardInterrupt:
            raise Interrupted(eval_dir, finished=True) from None
    return eval_dir, summary


class Interrupted(KeyboardInterrupt):
    """An evaluation stopped by Ctrl-C or SIGTERM; ``eval_dir`` holds its finished batches, or
    (``finished``) the whole evaluation, stopped while its report was drawn."""

    def __init__(self, eval_dir: Path, finished: bool = False):
        super().__init__(str(eval_dir))
        self.eval_dir, self.finished = eval_dir, finished


def path_argument(key: str, path) -> str:
    """``key=<path>`` as one shell word that Hydra reads back as ``path`` (quoted for both)."""
    return shlex.quote(f"{key}={hydra_quote(str(path))}")


def resume_command(run_value, overrides: Sequence[str], eval_dir: Path) -> str:
    """The shell command that resumes an interrupted evaluation into ``eval_dir``: the same
    overrides, the run's absolute path (or ``none``), paths quoted for the shell and for Hydra."""
    again = [shlex.quote(o) for o in overrides if not o.startswith(("evaluate.out_dir=", "run="))]
    run = f"run={NO_RUN}" if is_no_run(run_value) else path_argument("run", Path(str(run_value)).resolve())
    return " ".join(["po4ncpa evaluate", run, *again, path_argument("evaluate.out_dir", eval_dir)])


@exit_on_error
def run(cfg: DictConfig) -> dict[str, Any]:
    """Entry point of ``po4ncpa evaluate`` (a Hydra task): user mistakes exit 2 with one line."""
    from hydra.core.hydra_config import HydraConfig

    run_value = run_target(cfg)
    if not is_no_run(run_value):
        load_run_config(run_value)  # one-line errors before anything else
    overrides = list(HydraConfig.get().overrides.task) if HydraConfig.initialized() else []
    try:
        eval_dir, summary = evaluate_run(run_value, overrides, composed=cfg)
    except Interrupted as exc:
        if exc.finished:
            print(f"po4ncpa evaluate: interrupted while drawing the report; the evaluation in {exc.eval_dir} is "
                  f"complete: po4ncpa report {path_argument('run', exc.eval_dir)}", file=sys.stderr)
            sys.exit(130)
        print(f"po4ncpa evaluate: interrupted; finished batches are kept in {exc.eval_dir} (no half-written file). "
              f"Resume: {resume_command(run_value, overrides, exc.eval_dir)}", file=sys.stderr)
        sys.exit(130)
    except KeyboardInterrupt:
        print("po4ncpa evaluate: interrupted before anything was written", file=sys.stderr)
        sys.exit(130)
    print_summary(summary)
    warning = None if is_no_run(run_value) else worse_than_open_loop(summary, find_training_log(Path(str(run_value))))
    if warning:
        print(f"po4ncpa evaluate: {warning}")
    print(f"po4ncpa evaluate: summary {eval_dir / 'summary.json'}")
    if (eval_dir / "report.md").is_file():
        print(f"po4ncpa evaluate: report {eval_dir / 'report.md'}")
    return summary


def print_summary(summary: dict) -> None:
    for name, s in summary["controllers"].items():
        print(f"  {name:<14} Strehl {s['strehl_percent']:.2f} % (median instantaneous {s['strehl_median_percent']:.2f} %), "
              f"median RMSE {s['median_rmse_nm']:.1f} +- {s['rmse_std_nm']:.1f} nm", file=sys.stdout)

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
  metadata (keys documented in docs/files.md);
* ``report.md``, figures and ``fits/`` (:mod:`po4ncpa_cli.report`) unless ``evaluate.report=false``.

An interrupted evaluation (Ctrl-C, SIGTERM, SIGKILL) keeps its finished batches and no
half-written file; the same command with ``evaluate.out_dir=<that eval dir>`` resumes it
(:func:`po4ncpa_cli.evaluation.evaluate`).

What this command runs is :func:`po4ncpa_cli.evaluation.evaluate_run` (also the Python API's and
``make bench-learning``'s): the run's recorded config (:func:`~po4ncpa_cli.evaluation.load_run_config`),
the evaluation's config and directory; this module prints and turns an interrupt into a resume command.
"""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Any, Sequence

from omegaconf import DictConfig

from ..errors import exit_on_error
from ..evaluation import NO_RUN, Interrupted, evaluate_run, is_no_run, load_run_config, run_target
from ..io.resume import hydra_quote
from ..report.markdown import find_training_log, worse_than_open_loop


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

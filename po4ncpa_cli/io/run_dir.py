"""Where everything of a train run directory lives, and how a recorded config is read.

A train run directory holds (``po4ncpa train``; :mod:`po4ncpa_cli.commands.train` lists it all)::

    .hydra/config.yaml        the resolved config (Hydra's record of the job)
    .hydra/overrides.yaml     the command line's overrides
    .po4ncpa-run              the claim: this folder is a po4ncpa train run directory (written first)
    checkpoints/latest.pt     everything to resume (po4ncpa_cli.io.checkpoint)
    checkpoints/best.pt       networks of the best validation score so far
    episodes/train_<first>-<last>.h5   training episodes

Every module that needs one of these paths asks here. A training writes only into a folder it
claims (:func:`claim`): a new or empty one, one whose ``.po4ncpa-run`` says it is a run directory,
or a run recorded before that record existed (a checkpoint and its config); anything else is
someone else's folder and one line before any file is touched. A config recorded by a run (its
``.hydra/config.yaml``, a checkpoint's, an episode file's) is data from disk: it is read by
:func:`read_config`, which fails in one of three ways, each with one line
(:class:`RecordedConfigError`): the record is missing, it is unreadable (not YAML, a YAML alias, not
a mapping), or it is not a po4ncpa config (the sections asked for are not there). The config in a
``summary.json``, checked with its summary (:mod:`po4ncpa_cli.io.summary`), is read by the same
:func:`po4ncpa_cli.config.compose.recorded_config` that :func:`read_config` calls.
"""

from __future__ import annotations

import json
import os
import re
import time
from pathlib import Path
from typing import Any, Sequence

from omegaconf import DictConfig

from ..config.compose import recorded_config
from ..errors import UserError, first_line

LATEST = "latest.pt"
BEST = "best.pt"
#: ``train.init_checkpoint`` / ``evaluate.checkpoint`` -> the file of ``checkpoints/``.
CHECKPOINT_FILES = {"latest": LATEST, "best": BEST}
#: The folder of a training's episode files.
EPISODES = "episodes"
#: The name of an episode file of a training (``episodes/train_<first>-<last>.h5``).
EPISODE_FILE = re.compile(r"train_\d{6,}-\d{6,}\.h5")
#: The sections a recorded config of a run must have to be a po4ncpa config.
RUN_SECTIONS = ("coronagraph", "ncpa")


#: The record that a folder is a po4ncpa train run directory (its claim, written first).
MARKER = ".po4ncpa-run"
#: What a folder may hold before its training's first start and still be claimed: the training's
#: lock, the claim itself and, once Hydra has started the job, its record of the job and its log.
FRESH = frozenset({"train.lock", MARKER})
FRESH_HYDRA_STARTED = FRESH | {".hydra", "train.log"}
#: A scheduler's job log, which it creates before the job starts when told to write it into the
#: run directory (``#SBATCH --output=<run>/slurm-%j.out``): it does not make the folder someone else's.
SCHEDULER_LOG = re.compile(r"slurm-[0-9_A-Za-z.%-]*\.(out|err)")
#: Sub-folders a training writes into: a symbolic link there would take its writes (and its
#: clean-up) elsewhere.
WRITTEN_FOLDERS = (".hydra", "checkpoints", EPISODES)


class RecordedConfigError(UserError):
    """A recorded config that is missing, unreadable or not a po4ncpa config (one-line message)."""


def checkpoint_dir(run_dir: Path | str) -> Path:
    """``<run>/checkpoints``."""
    return Path(run_dir) / "checkpoints"


def checkpoint_path(run_dir: Path | str, which: str) -> Path:
    """``best`` | ``latest`` -> ``<run>/checkpoints/<which>.pt``; anything else is a path."""
    if which in CHECKPOINT_FILES:
        return checkpoint_dir(run_dir) / CHECKPOINT_FILES[which]
    return Path(which)


def hydra_dir(run_dir: Path | str) -> Path:
    """``<run>/.hydra``: Hydra's record of the job (``config.yaml``, ``overrides.yaml``)."""
    return Path(run_dir) / ".hydra"


def config_path(run_dir: Path | str) -> Path:
    """``<run>/.hydra/config.yaml``: the run's resolved config."""
    return hydra_dir(run_dir) / "config.yaml"


def overrides_path(run_dir: Path | str) -> Path:
    """``<run>/.hydra/overrides.yaml``: the run's command-line overrides."""
    return hydra_dir(run_dir) / "overrides.yaml"


def episodes_dir(run_dir: Path | str) -> Path:
    """``<run>/episodes``: a training's episode files."""
    return Path(run_dir) / EPISODES


def check_claimable(run_dir: Path | str, hydra_started: bool = True, command: str = "po4ncpa train") -> None:
    """One-line :class:`UserError` unless a training may write into ``run_dir`` (module docstring):
    it is absent, holds only :data:`FRESH` entries (:data:`FRESH_HYDRA_STARTED` once Hydra has
    started the job, ``hydra_started``) and scheduler logs (:data:`SCHEDULER_LOG`), holds the
    claim :data:`MARKER`, or is a run recorded before the claim existed (``checkpoints/latest.pt``
    and ``.hydra/config.yaml``); and none of :data:`WRITTEN_FOLDERS` is a symbolic link. Reads
    only. ``command`` names the writer (``po4ncpa train``, ``po4ncpa inspect``: its figures go
    into its Hydra run directory)."""
    run_dir = Path(run_dir).expanduser()
    if not os.path.lexists(run_dir):
        return
    if not run_dir.is_dir():
        raise UserError(f"{run_dir} is not a directory; {command} writes into a new directory or its own")
    marker = run_dir / MARKER
    if marker.is_symlink() or (os.path.lexists(marker) and not marker.is_file()):
        raise UserError(f"{marker} is not a file po4ncpa wrote (a link or a folder); choose another run directory")
    for name in WRITTEN_FOLDERS:
        if (run_dir / name).is_symlink():
            raise UserError(f"{run_dir / name} is a symbolic link; po4ncpa writes and cleans a run's {name}/ only "
                            "inside the run directory (replace the link by the folder itself)")
    recorded = checkpoint_path(run_dir, "latest").is_file() and config_path(run_dir).is_file()
    if marker.is_file() or recorded:
        return
    try:
        foreign = sorted(name for name in set(os.listdir(run_dir)) - (FRESH_HYDRA_STARTED if hydra_started else FRESH)
                         if not SCHEDULER_LOG.fullmatch(name))
    except OSError as exc:
        raise UserError(f"{run_dir}: cannot list the directory ({exc.strerror})") from None
    if foreign:
        shown = ", ".join(foreign[:3]) + (f" and {len(foreign) - 3} more" if len(foreign) > 3 else "")
        raise UserError(f"{run_dir} holds files {command} did not write ({shown}); {command} writes only into a new "
                        "or empty directory or its own: choose another directory")


def claim(run_dir: Path | str, hydra_started: bool = True, command: str = "po4ncpa train") -> None:
    """Make ``run_dir`` this training's (:func:`check_claimable`, then its :data:`MARKER`, never
    through a link); a folder already claimed keeps its record."""
    run_dir = Path(run_dir).expanduser()
    check_claimable(run_dir, hydra_started, command)
    run_dir.mkdir(parents=True, exist_ok=True)
    marker = run_dir / MARKER
    if marker.is_file():
        return
    record = {"po4ncpa": f"{command} directory", "claimed": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    try:
        fd = os.open(marker, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644)
    except FileExistsError:  # claimed meanwhile (a link put there is refused by the next check)
        check_claimable(run_dir, hydra_started, command)
        return
    with os.fdopen(fd, "w") as fh:
        fh.write(json.dumps(record) + "\n")


def read_config(source: Any, where: str | Path, sections: Sequence[str] = RUN_SECTIONS) -> DictConfig:
    """A recorded config (a YAML file's path, YAML text, or a summary's dict) as data
    (:func:`~po4ncpa_cli.config.compose.recorded_config`: resolver calls made inert), that holds
    ``sections``. ``where`` names it in the messages (a path, ``<checkpoint> (its config)``).

    :class:`RecordedConfigError`, one line each: ``<where>: no recorded config`` (a path that is
    not a file), ``<where>: unreadable config (<reason>)`` (not YAML, a YAML alias, not a
    mapping), ``<where>: not a po4ncpa config (no <sections> sections)``."""
    if isinstance(source, Path) and not source.is_file():
        raise RecordedConfigError(f"{where}: no recorded config")
    try:
        cfg = recorded_config(source)
    except Exception as exc:  # YAML, OmegaConf and decoding errors come in many types
        raise RecordedConfigError(f"{where}: unreadable config ({first_line(exc)})") from None
    if not isinstance(cfg, DictConfig):
        raise RecordedConfigError(f"{where}: unreadable config (not a mapping)")
    if any(name not in cfg for name in sections):
        raise RecordedConfigError(f"{where}: not a po4ncpa config (no {' / '.join(sections)} sections)")
    return cfg

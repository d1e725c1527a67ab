"""Where everything of a train run directory lives, and how a recorded config is read.

A train run directory holds (``po4ncpa train``; :mod:`po4ncpa_cli.commands.train` lists it all)::

    .hydra/config.yaml        the resolved config (Hydra's record of the job)
    .hydra/overrides.yaml     the command line's overrides
    checkpoints/latest.pt     everything to resume (po4ncpa_cli.io.checkpoint)
    checkpoints/best.pt       networks of the best validation score so far
    episodes/train_<first>-<last>.h5   training episodes

Every module that needs one of these paths asks here. A config recorded by a run (its
``.hydra/config.yaml``, a checkpoint's, an episode file's) is data from disk: it is read by
:func:`read_config`, which fails in one of three ways, each with one line
(:class:`RecordedConfigError`): the record is missing, it is unreadable (not YAML, a YAML alias, not
a mapping), or it is not a po4ncpa config (the sections asked for are not there). The config in a
``summary.json``, checked with its summary (:mod:`po4ncpa_cli.io.summary`), is read by the same
:func:`po4ncpa_cli.config.compose.recorded_config` that :func:`read_config` calls.
"""

from __future__ import annotations

import re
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

"""All of resuming a training: which directory, whether it holds a run, whether it is this run.

``po4ncpa train resume=<run dir>`` (``train.resume`` is the same key, kept for scripts) continues
that run from ``<run>/checkpoints/latest.pt``; a training started in a directory that already holds
a checkpoint (a relaunch with the same ``hydra.run.dir``, as a SLURM requeue does) resumes too.
The CLI expands ``resume=`` into the run's own overrides (:func:`expand_resume`) and refuses a
config that is not the run's before Hydra writes into the directory (:func:`check_existing_run`);
the training checks the config against the checkpoint itself (:func:`check_same_run`), holds the
directory's lock (:func:`lock_run_dir`) and removes what a killed process left
(:func:`remove_stale_files`).
"""

from __future__ import annotations

import fcntl
import os
import re
import shlex
import time
from pathlib import Path
from typing import Any, Optional

from omegaconf import DictConfig, OmegaConf

from ..config.sections import canonical, flatten
from ..errors import ConfigError, UserError, first_line
from .files import TEMPORARY, matching_files, open_regular
from .walk import folders
from .run_dir import (EPISODE_FILE, RecordedConfigError, check_claimable, checkpoint_dir, checkpoint_path, claim, config_path,
                      episodes_dir, hydra_dir, overrides_path, read_config)

#: The two keys naming the run to resume (the same setting).
RESUME_KEYS = ("resume", "train.resume")
#: Top-level sections a resumed *training* may change: its budget and progress (train), where it
#: runs (device), the resume key itself, Hydra's settings, and the Gymnasium environments'
#: spaces (env: training never reads them). (What a resumed evaluation may change is
#: :data:`po4ncpa_cli.evaluation.EVALUATION_MAY_CHANGE_ON_RESUME`.)
TRAINING_MAY_CHANGE_ON_RESUME = ("train", "device", "resume", "hydra", "env")
#: Keys whose default changed after runs were recorded with the old one (sim.engine: hcipy ->
#: torch for po4ncpa train, 2026-12-17): ``resume=`` pins the run's own value unless it is given.
MOVED_DEFAULTS = ("sim.engine",)
#: Config groups whose default changed likewise (agent: po4ncpa -> po4ncpa_optical, 2026-12-21):
#: ``resume=`` pins the run's own choice (Hydra's record, ``.hydra/hydra.yaml``; without it, the
#: recorded agent's ``dynamics``) unless the run's overrides or the command line name one.
MOVED_GROUP_DEFAULTS = {"agent": lambda cfg: "po4ncpa_optical" if OmegaConf.select(cfg, "agent.dynamics") == "optical"
                        else "po4ncpa"}


def resume_target(cfg: DictConfig) -> Optional[str]:
    """The directory ``resume=`` (or ``train.resume=``) names, or None."""
    value = OmegaConf.select(cfg, "resume") or OmegaConf.select(cfg, "train.resume")
    return None if value in (None, "") else str(value)


def check_resume_dir(run: Path, shown: str) -> Path:
    """``<run>/checkpoints/latest.pt``; one-line :class:`UserError` (``resume=<shown>: ...``) for a
    directory that is absent or holds no checkpoint."""
    if not run.is_dir():
        raise UserError(f"resume={shown}: no such directory")
    latest = checkpoint_path(run, "latest")
    if not latest.is_file():
        raise UserError(f"resume={shown}: no checkpoint to resume from ({latest} is missing)")
    return latest


# ------------------------------------------------------------------------------------------------
# Is it the same run?
# ------------------------------------------------------------------------------------------------
def config_differences(saved: DictConfig, cfg: DictConfig) -> list[tuple[str, Any, Any]]:
    """``(key, saved value, new value)`` for every key outside :data:`TRAINING_MAY_CHANGE_ON_RESUME`
    that differs (the top-level sections a resumed training may change).

    The physical sections are compared as records (:func:`~po4ncpa_cli.config.sections.canonical`):
    a key added since ``saved`` was written counts as its default, the star's flux as photons; a
    key absent on one side and null on the other is no difference."""
    absent = "<absent>"

    def flat(c: DictConfig) -> dict[str, Any]:
        c = canonical(c)
        c = OmegaConf.masked_copy(c, [k for k in c.keys() if k not in TRAINING_MAY_CHANGE_ON_RESUME])
        return flatten(OmegaConf.to_container(c, resolve=True))

    a, b = flat(saved), flat(cfg)

    def same(x: Any, y: Any) -> bool:
        # A key added later with a null default (e.g. init) is absent from older records: the same.
        # (Values may be lists: compared, never hashed.)
        return x == y or (x is None and isinstance(y, str) and y == absent) or (y is None and isinstance(x, str) and x == absent)

    return [(k, a.get(k, absent), b.get(k, absent)) for k in sorted(set(a) | set(b))
            if not same(a.get(k, absent), b.get(k, absent))]


def _refuse_other_run(run_dir: Path | str, saved: DictConfig, cfg: DictConfig) -> None:
    diff = config_differences(saved, cfg)
    if diff:
        key, was, now = diff[0]
        more = f" (and {len(diff) - 1} more)" if len(diff) > 1 else ""
        site = _recorded_site_config(Path(run_dir))
        own = f"resume={shlex.quote(str(run_dir))}" + (f" local={site}" if site else "")
        raise ConfigError(f"{run_dir} holds a run trained with {key}={was!r}, not {now!r}{more}: resume it with its "
                          f"own config (po4ncpa train {own}) or train in another directory")


def recorded_overrides(path: Path) -> Optional[list[str]]:
    """A run's recorded command-line overrides (``.hydra/overrides.yaml`` at ``path``), or None
    when there is no such file. One-line :class:`UserError` for anything else there: not a
    regular file (a FIFO would block the read), unreadable, not a list of strings."""
    import yaml

    if not os.path.lexists(path):
        return None
    try:
        with open_regular(path, "r", encoding="utf-8") as fh:
            saved = yaml.safe_load(fh.read()) or []
    except (yaml.YAMLError, OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: unreadable ({first_line(exc)})") from None
    if not isinstance(saved, list) or not all(isinstance(o, str) for o in saved):
        raise UserError(f"{path}: not a list of overrides")
    return saved


def _recorded_site_config(run_dir: Path) -> Optional[str]:
    """The site config a run was launched with (``local=<name>`` in its ``.hydra/overrides.yaml``),
    which a resume applies only when named again; None if none."""
    saved = recorded_overrides(overrides_path(run_dir))
    names = [o.split("=", 1)[1] for o in saved if isinstance(o, str) and override_key(o) == "local" and "=" in o] \
        if isinstance(saved, list) else []
    return hydra_quote(names[0]) if names and names[0] not in ("null", "") else None


def check_same_run(payload: dict[str, Any], cfg: DictConfig, run_dir: Path) -> None:
    """:class:`ConfigError` (one line) unless ``cfg`` is the config the checkpoint was trained with;
    :class:`~po4ncpa_cli.io.run_dir.RecordedConfigError` if the checkpoint's config does not read."""
    saved = read_config(payload["config_yaml"], f"{checkpoint_path(run_dir, 'latest')} (its config)", sections=())
    _refuse_other_run(run_dir, saved, cfg)


def check_existing_run(cfg: DictConfig, multirun: bool) -> None:
    """A training aimed at a directory that holds a run (a resume, a relaunch, a rerun sweep) must
    have that run's config; checked by the CLI before Hydra overwrites the run's ``.hydra/``. The
    run's config is read from its ``.hydra/config.yaml`` (plain YAML); the training checks it
    again against the checkpoint (:func:`check_same_run`).
    :class:`~po4ncpa_cli.io.run_dir.RecordedConfigError` for a record that does not read."""
    try:
        target = resume_target(cfg)
        if target:
            run_dir = Path(target)
        elif multirun:
            run_dir = Path(str(cfg.hydra.sweep.dir)) / str(cfg.hydra.sweep.subdir)
        else:
            run_dir = Path(str(cfg.hydra.run.dir))
    except Exception:  # a directory that needs run-time values: the training checks it
        return
    saved_path = config_path(run_dir)
    if not checkpoint_path(run_dir, "latest").is_file() or not saved_path.is_file():
        return
    _refuse_other_run(run_dir, read_config(saved_path, saved_path, sections=()), cfg)


# ------------------------------------------------------------------------------------------------
# The command line of a resume
# ------------------------------------------------------------------------------------------------
def override_key(override: str) -> str:
    """``coronagraph`` for ``coronagraph=vvc``, ``train.episodes`` for ``+train.episodes=3``."""
    return override.lstrip("+~").split("=", 1)[0].strip()


def hydra_quote(path: str) -> str:
    """``path`` as a Hydra override value: as it is when plain, else single-quoted with ``\\`` and
    ``'`` escaped (spaces, ``=``, ``,``, non-ASCII letters)."""
    return path if re.fullmatch(r"[\w./-]+", path, re.ASCII) else "'" + path.replace("\\", "\\\\").replace("'", "\\'") + "'"


def _resume_target(override: str) -> str:
    """The directory of a ``resume=<dir>`` override: Hydra-quoted (``resume='<dir>'``) or as typed,
    whatever it holds (a multirun job's ``=`` and ``,``, spaces, non-ASCII letters)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    raw = override.split("=", 1)[1]
    try:
        value = OverridesParser.create().parse_override(override).value()
    except Exception:  # not Hydra syntax (a '=' or a non-ASCII letter unquoted): the path as typed
        return raw
    return value if isinstance(value, str) else raw


def _recorded_choices(run: Path) -> dict:
    """The config-group choices Hydra recorded for the run (``.hydra/hydra.yaml``,
    ``hydra.runtime.choices``); empty when there is no readable record (runs of the Python API)."""
    path = hydra_dir(run) / "hydra.yaml"
    try:
        node = read_config(path, path, sections=()) if path.is_file() else None
    except RecordedConfigError:
        return {}
    choices = None if node is None else OmegaConf.select(node, "hydra.runtime.choices", default=None)
    return {} if choices is None else {str(k): v for k, v in OmegaConf.to_container(choices).items()
                                       if isinstance(v, str)}


def expand_resume(rest: list[str], overrides: list[str], multirun: bool) -> list[str]:
    """``po4ncpa train resume=<dir> [overrides]``: the run's own overrides (``<dir>/.hydra/
    overrides.yaml``; Hydra's and the site config, ``local=``, left out: those belong to the machine
    that launched it) first, then the given ones (which win), then ``hydra.run.dir=<dir>``, so the
    resumed job composes the run's config and writes into the run. ``<dir>`` is taken as typed
    (or Hydra-quoted) and handed on quoted. Unchanged without ``resume=``. Raises
    :class:`UserError` (one line) for a directory that is absent or holds no checkpoint."""
    given_resume = [o for o in overrides if override_key(o) in RESUME_KEYS and "=" in o
                    and o.split("=", 1)[1].strip() not in ("", "null", "None")]
    if not given_resume:
        return rest
    target = _resume_target(given_resume[0])
    rest = [f"{override_key(a)}={hydra_quote(_resume_target(a))}" if a in given_resume else a for a in rest]
    if multirun:
        raise UserError(f"resume={target}: resume one run at a time (without -m)")
    run = Path(target).expanduser()
    check_resume_dir(run, target)
    saved = recorded_overrides(overrides_path(run)) or []
    given = {override_key(o) for o in overrides}
    # Hydra's own settings and the site config (local=) are the launching machine's: a resume
    # applies only the site config named on its own command line.
    keep = [o for o in saved if override_key(o) not in given | set(RESUME_KEYS) | {"local"}
            and not override_key(o).startswith("hydra")]
    pinned = []
    recorded = config_path(run)
    if recorded.is_file():
        try:
            recorded_cfg = read_config(recorded, recorded, sections=())
        except RecordedConfigError:  # an unreadable record: check_existing_run reports it with one line
            recorded_cfg = None
        named = given | {override_key(o) for o in keep}
        for key in MOVED_DEFAULTS:
            value = None if recorded_cfg is None else OmegaConf.select(recorded_cfg, key, default=None)
            if value is not None and key not in named:
                pinned.append(f"{key}={hydra_quote(str(value))}")
        choices = _recorded_choices(run)
        for group, from_config in MOVED_GROUP_DEFAULTS.items():
            choice = choices.get(group) or (None if recorded_cfg is None else from_config(recorded_cfg))
            if choice and group not in named:
                pinned.append(f"{group}={hydra_quote(str(choice))}")
    run_dir = [] if "hydra.run.dir" in given else [f"hydra.run.dir={hydra_quote(str(run))}"]
    return keep + pinned + list(rest) + run_dir


# ------------------------------------------------------------------------------------------------
# The directory while a training runs in it
# ------------------------------------------------------------------------------------------------
class _Claimed:
    """The lock the console script already holds for this run directory (closed by the CLI)."""

    def close(self) -> None:
        pass


#: ``(run directory, lock file)`` the console script holds while its training job runs.
_claim: Optional[tuple[Path, Any]] = None


def claim_run_dir(run_dir: Path) -> None:
    """The console script takes ``run_dir``'s lock before Hydra writes ``.hydra/`` into it, so a
    second ``po4ncpa train`` aimed at a directory in use is refused before it changes anything
    there, and claims it (:func:`~po4ncpa_cli.io.run_dir.claim`). One-line :class:`UserError` if
    another process holds it or it is someone else's folder."""
    global _claim
    run_dir = Path(run_dir).expanduser()
    check_claimable(run_dir, hydra_started=False)  # someone else's folder: one line before anything is written
    run_dir.mkdir(parents=True, exist_ok=True)
    _claim = (run_dir.resolve(), flock_dir(run_dir))
    claim(run_dir, hydra_started=False)


def release_claim() -> None:
    global _claim
    if _claim is not None:
        _claim[1].close()
        _claim = None


def lock_run_dir(run_dir: Path):
    """Hold ``<run>/train.lock`` for the life of the process (released by the OS, even on SIGKILL);
    the lock the console script claimed for this directory (:func:`claim_run_dir`) if it did."""
    if _claim is not None and _claim[0] == Path(run_dir).expanduser().resolve():
        return _Claimed()
    return flock_dir(Path(run_dir))


def flock_dir(folder: Path, name: str = "train.lock", command: str = "po4ncpa train"):
    """Hold ``<folder>/<name>`` (an advisory lock the OS releases when the process ends, even on
    SIGKILL); one-line :class:`UserError` when another process holds it, or when the lock file is
    a symbolic link (it is never followed: the ``pid`` line would overwrite its target)."""
    path = folder / name
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
    except OSError as exc:
        if path.is_symlink():
            raise UserError(f"{path} is a symbolic link; po4ncpa does not follow it (remove it if it is not "
                            "yours)") from None
        raise UserError(f"{path}: cannot open the lock file ({exc.strerror})") from None
    fh = os.fdopen(fd, "r+")
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.seek(0)
        owner = fh.read().strip() or "another process"
        fh.close()
        raise UserError(f"{folder} is in use by another {command} ({owner}); wait for it or use another directory") from None
    fh.seek(0)
    fh.truncate()
    fh.write(f"pid {os.getpid()}\n")
    fh.flush()
    return fh


def remove_stale_files(run_dir: Path, keep_episode_files: list[str]) -> list[Path]:
    """In a claimed run directory (:func:`~po4ncpa_cli.io.run_dir.claim`): temporary files of a
    killed writer (:data:`~po4ncpa_cli.io.files.TEMPORARY`), and training episode files the
    checkpoint does not list (written after it, so written again by the resumed run); returns
    what was removed. Never through a link (:func:`~po4ncpa_cli.io.files.matching_files`)."""
    removed = [p for folder in (run_dir, checkpoint_dir(run_dir), episodes_dir(run_dir))
               for p in matching_files(folder, TEMPORARY)]
    removed += [p for p in matching_files(episodes_dir(run_dir), EPISODE_FILE) if p.name not in keep_episode_files]
    for p in removed:
        p.unlink(missing_ok=True)
    return removed


# ------------------------------------------------------------------------------------------------
# run=latest
# ------------------------------------------------------------------------------------------------
#: Where ``run=latest`` looks (relative to the working directory).
OUTPUTS = Path("outputs")


#: Seconds a file's time may lie ahead of the clock (another machine's clock, a copy) and count.
CLOCK_SLACK_S = 300.0


def latest_under(root: Path, marker: str) -> Optional[Path]:
    """The directory under ``root`` whose file ``marker`` (a relative path such as
    ``checkpoints/latest.pt``) was modified last; None if there is none. A file dated in the
    future (beyond :data:`CLOCK_SLACK_S`: unpacked from an archive made elsewhere) is never the
    latest: it would stay so until the clock reaches it. A walk bounded as
    :func:`~po4ncpa_cli.io.walk.folders` (one line for a tree too deep)."""
    parts = Path(marker).parts
    found = []
    if Path(root).is_dir():
        for folder, _ in folders(Path(root), f"run=latest (under {root})"):
            path = folder.joinpath(*parts)
            if path.is_file() and not path.is_symlink():
                found.append((path.stat().st_mtime, path))
    now = time.time() + CLOCK_SLACK_S
    found = [(t, p) for t, p in found if t <= now]
    if not found:
        return None
    return max(found)[1].parents[len(parts) - 1]


def evaluation_target(cfg: DictConfig, required: str) -> Path:
    """The directory ``run=`` names for ``po4ncpa report`` / ``analyze`` (``run=latest``: the newest
    evaluation, :func:`resolve_latest`); one-line :class:`UserError` ``run= is required: <required>``
    when it is not given."""
    target = OmegaConf.select(cfg, "run", throw_on_missing=False)
    if target is None or str(target) in ("", "???"):
        raise UserError(f"run= is required: {required}")
    # the folder the user names may be a link (its own choice); inside it, nothing is followed
    named = Path(resolve_latest(str(target), "summary.json", "evaluation")).expanduser()
    return named.resolve() if named.exists() else named  # a missing one keeps the user's spelling


def resolve_latest(value: str, marker: str, what: str) -> str:
    """``run=latest`` -> the newest ``what`` under ``./outputs`` (by ``marker``'s time); any other
    value unchanged. One-line :class:`UserError` when there is none."""
    if str(value) != "latest":
        return value
    found = latest_under(OUTPUTS, marker)
    if found is None:
        raise UserError(f"run=latest: no {what} under {OUTPUTS.resolve()} (no {marker} found)")
    return str(found)

"""The ``po4ncpa`` console script: ``po4ncpa <subcommand> [hydra overrides and flags]``.

Each subcommand is its own Hydra application (config ``conf/<subcommand>.yaml``), so ``--help``,
``--cfg job``, ``-m`` (multirun) and shell completion work per subcommand. The overrides are
checked before Hydra starts, so a mistake gives one line naming the key and what is allowed,
exit status 2, and no traceback.
"""

from __future__ import annotations

import errno
import importlib
import os
import re
import sys
from pathlib import Path
from typing import Callable, Optional, Sequence

from .config import CONF_MODULE, HYDRA_VERSION_BASE, ConfigError, compose, first_line, with_local_searchpath

# subcommand -> (module providing ``run(cfg)``, one-line description)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "train": ("po4ncpa_cli.train", "train an agent (default PO4NCPA) by interacting with the simulation"),
    "evaluate": ("po4ncpa_cli.evaluate", "evaluate a trained run and the baselines: po4ncpa evaluate run=<dir>"),
    "report": ("po4ncpa_cli.report", "figures and report.md from a run or eval directory: po4ncpa report run=<dir>"),
    "inspect": ("po4ncpa_cli.inspection", "pupil, Lyot stop, PSFs, contrast and NCPA statistics before any training"),
}

EXIT_USAGE = 2
#: Exit status of a run that failed on its own (full disk, diverged training): one line, no traceback.
EXIT_FAILURE = 1


class UserError(RuntimeError):
    """A mistake of the user's (bad path, missing checkpoint, ...): one line, no traceback, exit 2."""


class RunFailure(RuntimeError):
    """A run that cannot go on (training diverged, ...): one line, no traceback, exit 1.

    The message says what happened and what was kept (e.g. the last good checkpoint).
    """


def os_error_line(exc: OSError) -> str:
    """One line for an OS error met while a job runs (full disk, read-only or missing path)."""
    text = str(exc).strip().splitlines()
    what = exc.strerror or (text[0] if text else type(exc).__name__)
    where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
    hint = ""
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        hint = "; files written before are intact (every write is atomic); free some space and rerun"
    return f"{where}{what}{hint}"


def usage() -> str:
    lines = ["usage: po4ncpa <subcommand> [overrides ...] [--help] [--cfg job] [-m]", "", "subcommands:"]
    lines += [f"  {name:<9} {desc}" for name, (_, desc) in SUBCOMMANDS.items()]
    lines += ["", "Examples:", "  po4ncpa train coronagraph=svc ncpa=dynamic", "  po4ncpa evaluate run=outputs/train/svc_static/<time>",
              "  po4ncpa train --help"]
    return "\n".join(lines)


def fail(message: str, code: int = EXIT_USAGE) -> None:
    print(f"po4ncpa: error: {message}", file=sys.stderr)
    sys.exit(code)


# Hydra flags after which the next argument is a value, not an override.
_FLAGS_WITH_VALUE = {"--config-path", "-cp", "--config-name", "-cn", "--config-dir", "-cd",
                     "--cfg", "-c", "--package", "-p", "--info", "-i", "--shell-completion", "-sc",
                     "--experimental-rerun"}
# Flags for which no job runs, so nothing needs validating.
_NO_JOB_FLAGS = {"--help", "-h", "--hydra-help", "--version", "--shell-completion", "-sc", "--info", "-i"}


def split_overrides(args: Sequence[str]) -> tuple[list[str], bool, bool]:
    """``(overrides, multirun, runs_a_job)`` from the arguments after the subcommand."""
    overrides, multirun, runs_job, skip = [], False, True, False
    for arg in args:
        if skip:
            skip = False
            continue
        if arg in _FLAGS_WITH_VALUE:
            skip = True
        if arg in _NO_JOB_FLAGS or arg.split("=")[0] in _NO_JOB_FLAGS:
            runs_job = False
        if arg in ("-m", "--multirun"):
            multirun = True
        elif not arg.startswith("-"):
            overrides.append(arg)
    return overrides, multirun, runs_job


def _expand_sweeps(overrides: list[str]) -> list[list[str]]:
    """One override list per value of each sweep (the others at their first value)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
    except Exception as exc:
        raise ConfigError(str(exc).strip().splitlines()[0]) from None
    base, variants = [], []
    for i, ov in enumerate(parsed):
        if ov.is_sweep_override():
            values = list(ov.sweep_string_iterator())
            key = ov.get_key_element()
            base.append(f"{key}={values[0]}")
            variants += [(i, f"{key}={v}") for v in values[1:]]
        else:
            base.append(ov.input_line)
    out = [base]
    for i, line in variants:
        alt = list(base)
        alt[i] = line
        out.append(alt)
    return out


def override_key(override: str) -> str:
    """``coronagraph`` for ``coronagraph=vvc``, ``train.episodes`` for ``+train.episodes=3``."""
    return override.lstrip("+~").split("=", 1)[0].strip()


def _hydra_value(path: str) -> str:
    return path if re.fullmatch(r"[\w./-]+", path) else "'" + path.replace("\\", "\\\\").replace("'", "\\'") + "'"


def check_resume_dir(run: Path, shown: str) -> Path:
    """``<run>/checkpoints/latest.pt``; one-line :class:`UserError` (``resume=<shown>: ...``) for a
    directory that is absent or holds no checkpoint."""
    if not run.is_dir():
        raise UserError(f"resume={shown}: no such directory")
    latest = run / "checkpoints" / "latest.pt"
    if not latest.is_file():
        raise UserError(f"resume={shown}: no checkpoint to resume from ({latest} is missing)")
    return latest


def expand_resume(rest: list[str], overrides: list[str], multirun: bool) -> list[str]:
    """``po4ncpa train resume=<dir> [overrides]``: the run's own overrides (``<dir>/.hydra/
    overrides.yaml``) first, then the given ones (which win), then ``hydra.run.dir=<dir>``, so the
    resumed job composes the run's config and writes into the run. Unchanged without ``resume=``.
    Raises :class:`UserError` (one line) for a directory that is absent or holds no checkpoint."""
    target = next((o.split("=", 1)[1] for o in overrides
                   if override_key(o) in ("resume", "train.resume") and "=" in o
                   and o.split("=", 1)[1].strip() not in ("", "null", "None")), None)
    if target is None:
        return rest
    if multirun:
        raise UserError(f"resume={target}: resume one run at a time (without -m)")
    run = Path(target).expanduser()
    check_resume_dir(run, target)
    saved: list = []
    saved_path = run / ".hydra" / "overrides.yaml"
    if saved_path.is_file():
        import yaml

        try:
            saved = yaml.safe_load(saved_path.read_text()) or []
        except (yaml.YAMLError, OSError, UnicodeDecodeError) as exc:
            raise UserError(f"{saved_path}: unreadable ({first_line(exc)})") from None
        if not isinstance(saved, list) or not all(isinstance(o, str) for o in saved):
            raise UserError(f"{saved_path}: not a list of overrides")
    given = {override_key(o) for o in overrides}
    keep = [o for o in saved if override_key(o) not in given | {"resume", "train.resume"}
            and not override_key(o).startswith("hydra")]
    run_dir = [] if "hydra.run.dir" in given else [f"hydra.run.dir={_hydra_value(str(run))}"]
    return keep + list(rest) + run_dir


def check_overrides(config_name: str, overrides: list[str], multirun: bool) -> None:
    """Compose and validate as the job will; raises :class:`ConfigError` with one line."""
    for variant in (_expand_sweeps(overrides) if multirun else [overrides]):
        cfg = compose(config_name, variant, return_hydra_config=True)
        if multirun:
            _check_job_dir_name(cfg)
        if config_name == "train":
            _check_existing_run(cfg, multirun)


def _check_existing_run(cfg, multirun: bool) -> None:
    """A training aimed at a directory that holds a run (a resume, a relaunch, a rerun sweep) must
    have that run's config; checked before Hydra overwrites the run's ``.hydra/``. The run's
    config is read from its ``.hydra/config.yaml`` (plain YAML); ``train.run`` checks it again
    against the checkpoint itself."""
    from omegaconf import OmegaConf

    from .config import config_differences, other_run_message

    try:
        target = OmegaConf.select(cfg, "resume") or OmegaConf.select(cfg, "train.resume")
        if target:
            run_dir = Path(str(target))
        elif multirun:
            run_dir = Path(str(cfg.hydra.sweep.dir)) / str(cfg.hydra.sweep.subdir)
        else:
            run_dir = Path(str(cfg.hydra.run.dir))
    except Exception:  # a directory that needs run-time values: train.run checks it
        return
    saved_path = run_dir / ".hydra" / "config.yaml"
    if not (run_dir / "checkpoints" / "latest.pt").is_file() or not saved_path.is_file():
        return
    try:
        saved = OmegaConf.load(saved_path)
    except Exception as exc:  # YAML errors come in several types
        raise ConfigError(f"{saved_path}: unreadable config ({first_line(exc)})") from None
    diff = config_differences(saved, cfg)
    if diff:
        raise ConfigError(other_run_message(run_dir, diff))


#: Longest file name most file systems allow, in bytes.
NAME_MAX = 255


def _check_job_dir_name(cfg) -> None:
    """A multirun's job directory is named after its overrides: refuse names the OS would not take."""
    from omegaconf import OmegaConf

    try:
        subdir = str(OmegaConf.select(cfg, "hydra.sweep.subdir", throw_on_resolution_failure=True))
    except Exception:  # names that need run-time values (job number, time): nothing to check
        return
    longest = max(subdir.split("/"), key=lambda part: len(part.encode()))
    if len(longest.encode()) > NAME_MAX:
        raise ConfigError(f"the job directories of this multirun would be named after {len(longest.encode())} bytes of "
                          f"overrides (the file system allows {NAME_MAX}): move fixed settings into a config file "
                          "(experiment=..., local=...) or name the jobs by number: 'hydra.sweep.subdir=${hydra.job.num}'")


def hydra_task(run: Callable) -> Callable:
    """Wrap ``run(cfg)`` so user mistakes inside a job exit with one line and status 2."""

    def task(cfg):
        try:
            return run(cfg)
        except (ConfigError, UserError) as exc:  # includes storage.StorageError
            fail(str(exc))
        except RunFailure as exc:
            fail(str(exc), EXIT_FAILURE)
        except OSError as exc:
            fail(os_error_line(exc), EXIT_FAILURE)

    return task


def _submitit_job_line(text: str) -> str:
    """The one line of a failed submitit job: its own ``po4ncpa: error:`` line if it printed one."""
    prefix = "po4ncpa: error: "
    lines = [line.strip() for line in text.splitlines()]
    own = [line[len(prefix):] for line in lines if line.startswith(prefix)]
    job = next((line.split(" with path ")[0] for line in lines if line.startswith("Job ")), "a submitit job")
    if own:
        return f"{own[0]} ({job} of the sweep)"
    return f"{job} of the sweep failed without a message; see its log under the sweep's .submitit/ folder"


def _guard_hydra_os_errors() -> None:
    """Make OS errors in Hydra's own steps (creating the run directory, writing ``.hydra/`` and
    the log) one line too: Hydra would print a traceback. Wraps Hydra 1.3's ``run_and_report``."""
    try:
        from hydra._internal import utils as hydra_utils
    except ImportError:  # pragma: no cover - another Hydra layout: its own reporting stays
        return
    original = getattr(hydra_utils, "run_and_report", None)
    if original is None or getattr(original, "_po4ncpa_guard", False):
        return

    def run_and_report(func):
        def guarded():
            try:
                return func()
            except OSError as exc:
                fail(os_error_line(exc), EXIT_FAILURE)
            except Exception as exc:
                if type(exc).__name__ == "UncompletedJobError":  # a submitit job that exited
                    fail(_submitit_job_line(str(exc)), EXIT_FAILURE)
                raise

        return original(guarded)

    run_and_report._po4ncpa_guard = True
    hydra_utils.run_and_report = run_and_report


def load_subcommand(sub: str):
    """The module behind a subcommand (imported only when a job runs)."""
    module_name = SUBCOMMANDS[sub][0]
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name == module_name:
            raise UserError(f"'po4ncpa {sub}' is not implemented yet in this version") from None
        raise


def main(argv: Optional[Sequence[str]] = None) -> None:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] not in SUBCOMMANDS:
        if args and args[0] in ("-h", "--help"):
            print(usage())
            sys.exit(0)
        if args:
            print(f"po4ncpa: error: unknown subcommand {args[0]!r}; choose one of: {', '.join(SUBCOMMANDS)}", file=sys.stderr)
        print(usage(), file=sys.stderr)
        sys.exit(EXIT_USAGE)
    sub, rest = args[0], args[1:]
    overrides, multirun, runs_job = split_overrides(rest)
    if sub == "train":
        try:
            rest = expand_resume(rest, overrides, multirun)
        except UserError as exc:
            fail(str(exc))
        overrides, multirun, runs_job = split_overrides(rest)
    if runs_job:
        try:
            check_overrides(sub, overrides, multirun)
        except ConfigError as exc:
            fail(str(exc))

    import hydra

    _guard_hydra_os_errors()
    # Site configs in <cwd>/conf/local or $PO4NCPA_CONF_DIR/local (compose() adds the same).
    rest = rest + with_local_searchpath(overrides)[len(overrides):]
    sys.argv = [f"po4ncpa {sub}"] + rest
    app = hydra.main(config_path=f"pkg://{CONF_MODULE}", config_name=sub, version_base=HYDRA_VERSION_BASE)(
        hydra_task(lambda cfg: load_subcommand(sub).run(cfg)))
    try:
        app()
    except ValueError as exc:  # Hydra's own argument checks (e.g. -m with --cfg), raised before any job
        fail(str(exc).strip().splitlines()[0] if str(exc).strip() else "invalid arguments")
    except BrokenPipeError:  # output piped into `head` and the like: stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(EXIT_FAILURE)


if __name__ == "__main__":  # pragma: no cover
    # `python -m po4ncpa_cli.cli`: run the imported module's main, whose UserError (and the other
    # classes) are the ones the subcommands raise; this file run as __main__ has copies of its own.
    from po4ncpa_cli.cli import main as _main

    _main()

"""Every user-facing error of po4ncpa, and how it becomes one line.

This module is the ground floor: every other module may import it, and it imports nothing of the
package. The console script (:mod:`po4ncpa_cli.cli`) prints any of these as one line
``po4ncpa: error: <message>``, without traceback, and exits with :data:`EXIT_USAGE` (a mistake of
the user's) or :data:`EXIT_FAILURE` (a run that failed on its own).
"""

from __future__ import annotations

import errno
import functools
import logging
import signal
import sys
from contextlib import contextmanager
from typing import Callable, Iterator, NoReturn

#: Exit status of a user mistake (bad override, path, file).
EXIT_USAGE = 2
#: Exit status of a run that failed on its own (full disk, diverged training).
EXIT_FAILURE = 1
#: Exit status of an interrupted command (Ctrl-C), as a shell gives for SIGINT.
EXIT_INTERRUPT = 130
#: What an interrupted command says (every file it wrote before is complete: writes are atomic).
INTERRUPTED = ("interrupted; every file written before is complete (writes are atomic); a training "
               "continues from its last checkpoint when relaunched the same way or with resume=<run dir>")


class ConfigError(ValueError):
    """A user mistake in the configuration; its message is one line naming the key and what is allowed."""


class UserError(RuntimeError):
    """A mistake of the user's (bad path, missing checkpoint, ...): one line, no traceback, exit 2."""


class RunFailure(RuntimeError):
    """A run that cannot go on (training diverged, ...): one line, no traceback, exit 1.

    The message says what happened and what was kept (e.g. the last good checkpoint).
    """


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message (its type name when the message is empty); for a
    YAML error (PyYAML's marked errors, whose first line is only their context: ``while
    constructing a mapping``) its problem and where, ``found duplicate key seed (line 2, column 1)``."""
    problem, mark = getattr(exc, "problem", None), getattr(exc, "problem_mark", None)
    if isinstance(problem, str) and problem.strip():
        where = f" (line {mark.line + 1}, column {mark.column + 1})" if hasattr(mark, "line") else ""
        name = str(getattr(mark, "name", "") or "")
        if where and name and not name.startswith("<"):  # a file's name (a stream has <unicode string>)
            where = f" ({name}, line {mark.line + 1}, column {mark.column + 1})"
        return problem.strip().splitlines()[0] + where
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def os_error_line(exc: OSError) -> str:
    """One line for an OS error met while a job runs (full disk, read-only or missing path)."""
    what = exc.strerror or first_line(exc)
    where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
    hint = ""
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        hint = "; files written before are intact (every write is atomic); free some space and rerun"
    return f"{where}{what}{hint}"


def fail(message: str, code: int = EXIT_USAGE) -> NoReturn:
    """Print ``po4ncpa: error: <message>`` on stderr and exit with ``code``."""
    print(f"po4ncpa: error: {message}", file=sys.stderr)
    sys.exit(code)


def exit_on_error(run: Callable) -> Callable:
    """``run(cfg)`` whose user mistakes exit with one line and status 2, and whose failures (a
    :class:`RunFailure`, an OS error such as a full disk) with one line and status 1.

    The console script wraps every subcommand's job in it; ``po4ncpa evaluate`` and ``report``
    have it on their ``run`` too, so a script calling them directly gets the same one line.
    """
    @functools.wraps(run)
    def task(cfg):
        try:
            return run(cfg)
        except (ConfigError, UserError) as exc:  # StorageError and CheckpointError are UserErrors
            fail(str(exc))
        except RunFailure as exc:
            fail(str(exc), EXIT_FAILURE)
        except OSError as exc:
            fail(os_error_line(exc), EXIT_FAILURE)

    return task


def console_logging(logger: logging.Logger) -> None:
    """Print ``logger``'s messages on stdout when nothing handles them (no Hydra job logging, no
    ``logging.basicConfig``): a script calling a subcommand's ``run`` from Python sees what the
    console script shows. Under the console script Hydra's job logging (``conf/hydra/job_logging/
    po4ncpa.yaml``) sends them to the console and to ``<run dir>/<subcommand>.log``."""
    if not logging.getLogger().handlers and not logger.handlers:
        handler = logging.StreamHandler(sys.stdout)
        handler.setFormatter(logging.Formatter("%(message)s"))
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)


@contextmanager
def terminate_as_interrupt() -> Iterator[None]:
    """Turn SIGTERM (a scheduler's preemption, ``kill``) into ``KeyboardInterrupt``, so that a
    command stopped that way cleans its temporary files and says so in one line, as Ctrl-C does."""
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

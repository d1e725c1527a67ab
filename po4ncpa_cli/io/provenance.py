"""Where a file came from: the package's version, its git commit when known, the paper it reproduces.

Recorded in every episode file (root attributes ``po4ncpa_version``, ``git_commit``,
``reference``) and in the FITS headers of a report (:mod:`po4ncpa_cli.report.fits`).
"""

from __future__ import annotations

import functools
import os
import subprocess
from pathlib import Path

#: The paper whose experiments po4ncpa reproduces (CITATION.cff's preferred citation), in ASCII
#: so that it also fits a FITS header.
PAPER_REFERENCE = ("Taskin, Nousiainen, Orban de Xivry, Absil, Kasper 2026, 'Exploring reinforcement learning to "
                   "enhance focal-plane wavefront control for vortex coronagraphs', SPIE Astronomical Telescopes + "
                   "Instrumentation 2026")


def software_version() -> str:
    """po4ncpa's version: ``po4ncpa_cli.__version__``, the one place it is written (the
    distribution's metadata reads it too), so a source tree that is not installed has it as well."""
    from .. import __version__

    return __version__


@functools.lru_cache(maxsize=1)
def git_commit() -> str:
    """The git commit of the package's source, ``<40 hex digits>``, with ``-dirty`` appended when
    tracked files differ from it; ``""`` when not known (installed from a wheel, no ``git``).

    Only a checkout that tracks this package's own files counts: an installation inside some
    other repository (a virtual environment in a project's tree) gives ``""``. It only reads:
    ``GIT_OPTIONAL_LOCKS=0`` keeps ``git status`` from refreshing the index (which takes
    ``.git/index.lock`` and can fail a ``git commit`` running there at the same time)."""
    here = Path(__file__).resolve().parent.parent
    env = {**os.environ, "GIT_OPTIONAL_LOCKS": "0"}

    def git(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(["git", "-C", str(here), *args], capture_output=True, text=True, timeout=10, env=env)

    try:
        if git("ls-files", "--error-unmatch", "__init__.py").returncode != 0:
            return ""
        head = git("rev-parse", "--verify", "HEAD")
        if head.returncode != 0:
            return ""
        dirty = git("status", "--porcelain", "--untracked-files=no").stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""
    return head.stdout.strip() + ("-dirty" if dirty else "")

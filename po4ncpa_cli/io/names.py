"""The one rule for a name that becomes part of a path: a controller's name (``episodes_<name>.h5``,
``fits/<name>_psf.fits``), read from a config or from a file someone else wrote.

A :data:`SAFE_NAME` is 1-64 ASCII letters, digits, ``_`` or ``-``, starting with a letter or a
digit: no separator, no ``..``, no leading dot or dash, nothing a shell or a file system reads
specially. Every name from a received file is checked with :func:`name_problem` before a path is
made from it.
"""

from __future__ import annotations

import re
from typing import Any, Optional

SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")


def name_problem(name: Any) -> Optional[str]:
    """Why ``name`` cannot name a file (one phrase naming it), or None for a :data:`SAFE_NAME`."""
    if isinstance(name, str) and SAFE_NAME.fullmatch(name):
        return None
    return (f"name {name!r:.60} is not allowed: 1-64 ASCII letters, digits, _ or -, starting with a letter or a "
            "digit")

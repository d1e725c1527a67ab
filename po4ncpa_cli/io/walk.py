"""Walking a folder tree someone else may have made: with a depth bound and its own stack.

:func:`folders` keeps its own stack (no recursion, so no ``RecursionError`` however deep a tree
is, as ``Path.rglob`` gave at about 1000 levels) and, as ``rglob``, does not enter symlinked
folders (a link cannot make it loop). A folder more than :data:`MAX_DEPTH` levels below the one
walked is refused in one line naming the first such folder, so a caller never silently leaves
out what it did not reach. Real trees are far shallower:
``outputs/multirun/<date>/<time>/<job>/eval/<time>/`` is 6 levels.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterator

from ..errors import UserError

#: The deepest folder, in levels below the walked one, that a walk enters.
MAX_DEPTH = 32


def folders(target: Path, what: str, max_depth: int = MAX_DEPTH) -> Iterator[tuple[Path, list[os.DirEntry]]]:
    """``(folder, its entries sorted by name)`` for ``target`` and every folder below it, depth
    first in name order. Folders that cannot be listed are passed over, as ``rglob`` does.
    One-line :class:`UserError` (``<what>: folders nest more than ...``) for a folder deeper than
    ``max_depth`` levels below ``target``."""
    target = Path(target)
    stack = [(target, 0)]
    while stack:
        folder, depth = stack.pop()
        try:
            with os.scandir(folder) as it:
                entries = sorted(it, key=lambda e: e.name)
        except OSError:
            continue
        subfolders = [Path(e.path) for e in entries if e.is_dir(follow_symlinks=False)]
        if subfolders and depth >= max_depth:
            raise UserError(f"{what}: folders nest more than {max_depth} levels below it (first: {subfolders[0]}); "
                            "name a folder nearer the runs")
        stack += [(sub, depth + 1) for sub in reversed(subfolders)]
        yield folder, entries

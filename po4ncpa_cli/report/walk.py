"""The evaluated runs below a folder (``po4ncpa report run=<directory of runs>``), found by a walk
with a depth bound.

The walk keeps its own stack (no recursion, so no ``RecursionError`` however deep a tree is, as
``Path.rglob`` gave at about 1000 levels) and, as ``rglob``, does not enter symlinked folders (a
link cannot make it loop). A folder more than :data:`MAX_DEPTH` levels below the one walked is
refused, in one line naming the first such folder: a report never silently leaves out runs it
did not reach. Real trees are far shallower: ``outputs/multirun/<date>/<time>/<job>/eval/<time>/``
is 6 levels.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import UserError

#: The deepest folder, in levels below the walked one, that the walk enters.
MAX_DEPTH = 32


def evaluated_runs(target: Path, max_depth: int = MAX_DEPTH) -> list[Path]:
    """The folders at or below ``target`` holding an ``eval/<name>/summary.json``, sorted (what
    ``{p.parent.parent.parent for p in target.rglob("eval/*/summary.json")}`` gave). Folders that
    cannot be listed are passed over, as ``rglob`` did. One-line :class:`UserError` for a folder
    deeper than ``max_depth`` levels below ``target``."""
    target = Path(target)
    found = set()
    stack = [(target, 0)]
    while stack:
        folder, depth = stack.pop()
        try:
            with os.scandir(folder) as it:
                entries = sorted(it, key=lambda e: e.name, reverse=True)
        except OSError:
            continue
        subfolders = [Path(e.path) for e in entries if e.is_dir(follow_symlinks=False)]
        if subfolders and depth >= max_depth:
            raise UserError(f"run={target}: folders nest more than {max_depth} levels below it (first: "
                            f"{subfolders[-1]}); report on a folder nearer the runs")
        stack += [(sub, depth + 1) for sub in subfolders]
        if any(e.name == "eval" for e in entries) and any(folder.glob("eval/*/summary.json")):
            found.add(folder)
    return sorted(found)

"""The evaluated runs below a folder (``po4ncpa report run=<directory of runs>``), found by a
bounded walk (:func:`po4ncpa_cli.io.walk.folders`: its own stack, no symlinked folder entered, a
folder deeper than :data:`~po4ncpa_cli.io.walk.MAX_DEPTH` levels one line)."""

from __future__ import annotations

from pathlib import Path

from ..io.walk import MAX_DEPTH, folders


def evaluated_runs(target: Path, max_depth: int = MAX_DEPTH) -> list[Path]:
    """The folders at or below ``target`` holding an ``eval/<name>/summary.json``, sorted (what
    ``{p.parent.parent.parent for p in target.rglob("eval/*/summary.json")}`` gave). One-line
    :class:`~po4ncpa_cli.errors.UserError` for a folder deeper than ``max_depth`` levels below
    ``target``."""
    found = set()
    for folder, entries in folders(Path(target), f"run={target}", max_depth):
        if any(e.name == "eval" for e in entries) and any(folder.glob("eval/*/summary.json")):
            found.add(folder)
    return sorted(found)

"""The evaluated runs below a folder (``po4ncpa report run=<directory of runs>``), found by a
bounded walk (:func:`po4ncpa_cli.io.walk.folders`: its own stack, no symlinked folder entered, a
folder deeper than :data:`~po4ncpa_cli.io.walk.MAX_DEPTH` levels one line)."""

from __future__ import annotations

from pathlib import Path

from ..io.walk import MAX_DEPTH, folders


def evaluations_below(target: Path, max_depth: int = MAX_DEPTH) -> tuple[list[Path], list[Path]]:
    """``(runs, loose)``, sorted, below ``target`` (itself included): the folders holding an
    ``eval/<name>/summary.json`` (train runs and their evaluations), and the evaluations outside
    any run's ``eval/`` (``po4ncpa evaluate run=none``: ``outputs/evaluate/<system>/<time>/``).
    One-line :class:`~po4ncpa_cli.errors.UserError` for a folder deeper than ``max_depth`` levels
    below ``target``."""
    runs, loose = set(), set()
    for folder, entries in folders(Path(target), f"run={target}", max_depth):
        names = {e.name for e in entries}
        if "eval" in names and any(folder.glob("eval/*/summary.json")):
            runs.add(folder)
        if "summary.json" in names and folder.parent.name != "eval":
            loose.add(folder)
    return sorted(runs), sorted(loose)

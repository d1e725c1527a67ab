"""``<run>/tensorboard/``: a training's log as TensorBoard scalars (``train.tensorboard=true``).

The same columns as ``train_log.csv`` (:data:`~po4ncpa_cli.io.train_log.LOG_COLUMNS`, their units
there): one scalar per numeric column and row, its tag the column's name (``mean_strehl``,
``dynamics_loss``, ``val_strehl``, ...), its step the row's ``episode``; ``phase`` (text) as a
text entry at the episodes where it changes. Cells a row does not have (``val_*`` between
validations) or that are not finite (a loss before the first update) are left out, as the CSV
leaves them empty. Written through ``torch.utils.tensorboard.SummaryWriter`` (needs the
``tensorboard`` package: ``pip install -e ".[tensorboard]"``), flushed after every batch of
episodes. A resumed run writes into the same folder with ``purge_step`` at its first episode, so
TensorBoard hides what the killed session wrote after its checkpoint (those episodes run again).

Read back with TensorBoard (``tensorboard --logdir <run>/tensorboard``) or in Python with
``tensorboard.backend.event_processing.event_accumulator.EventAccumulator``.
"""

from __future__ import annotations

import math
import numbers
from pathlib import Path
from typing import Any, Sequence

from ..errors import UserError
from .train_log import LOG_COLUMNS

#: The folder of the event files inside a run directory.
TENSORBOARD_DIR = "tensorboard"
#: Columns that are not scalars: the step itself, and text.
STEP_COLUMN, TEXT_COLUMNS = "episode", ("phase",)


def summary_writer_class():
    """``torch.utils.tensorboard.SummaryWriter``, or a one-line :class:`UserError` saying how to install it."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # torch raises it when the tensorboard package is missing
        raise UserError('train.tensorboard=true needs the tensorboard package, which is not installed: '
                        'pip install -e ".[tensorboard]" (or pip install tensorboard)') from None
    return SummaryWriter


class ScalarLog:
    """The event files of ``<run_dir>/tensorboard/``; ``first_episode`` > 0 (a resumed run) purges
    the events at and after it that an earlier session left."""

    def __init__(self, run_dir: Path, first_episode: int = 0):
        writer_class = summary_writer_class()
        self.log_dir = Path(run_dir) / TENSORBOARD_DIR
        self.writer = writer_class(log_dir=str(self.log_dir), purge_step=int(first_episode) or None)
        self._texts: dict[str, str] = {}  # the last text written per text column

    def add(self, rows: Sequence[dict[str, Any]]) -> None:
        """Rows of ``train_log.csv`` (dicts keyed by its columns) as scalars, then flush."""
        for row in rows:
            step = int(row[STEP_COLUMN])
            for key in LOG_COLUMNS:
                value = row.get(key)
                if key == STEP_COLUMN or key in TEXT_COLUMNS or isinstance(value, bool):
                    continue
                if isinstance(value, numbers.Real) and math.isfinite(float(value)):
                    self.writer.add_scalar(key, float(value), global_step=step)
            for key in TEXT_COLUMNS:
                text = row.get(key)
                if text is not None and str(text) != self._texts.get(key):
                    self._texts[key] = str(text)
                    self.writer.add_text(key, str(text), global_step=step)
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()

"""``<run>/train_log.csv``: one row per training episode, written atomically after every batch.

Columns (:data:`LOG_COLUMNS`): ``episode``, ``frames`` (frames so far), ``phase`` (warmup |
explore | policy), ``mean_strehl``, ``mean_reward``, ``mean_residual_rms_nm`` (means over the
episode's closed-loop frames), ``dynamics_loss``, ``policy_loss`` (per sample), ``wall_time_s``
(since the run started, resumed sessions added up), the wall time of the episode's share of its
batch in seconds: ``episode_sim_s``, ``episode_agent_s`` (acting), ``episode_train_s`` (learning,
of which ``episode_dynamics_s`` and ``episode_policy_s``), ``episode_io_s`` (files); and, on the
episodes after which a validation ran, ``val_strehl`` and ``val_modal_rmse_nm``.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .storage import write_text_atomic

LOG_COLUMNS = ("episode", "frames", "phase", "mean_strehl", "mean_reward", "mean_residual_rms_nm", "dynamics_loss",
               "policy_loss", "wall_time_s", "episode_sim_s", "episode_agent_s", "episode_train_s", "episode_io_s",
               "episode_dynamics_s", "episode_policy_s", "val_strehl", "val_modal_rmse_nm")


def write_log(path: Path, rows: Sequence[dict[str, Any]]) -> Path:
    """The whole log, atomically (floats with 6 significant digits)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=LOG_COLUMNS, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
    return write_text_atomic(path, buf.getvalue())


def _value(text: str) -> Any:
    try:
        return float(text)
    except (TypeError, ValueError):
        return text


def read_log_rows(path: Path) -> list[dict[str, Any]]:
    """Rows of a CSV log with a header row: numbers as floats, other cells as text ('' if empty)."""
    with open(path, newline="") as fh:
        return [{k: _value(v) for k, v in row.items()} for row in csv.DictReader(fh)]


def read_csv_columns(path: Path) -> dict[str, np.ndarray]:
    """Numeric columns of a CSV log (non-numeric cells become NaN; all-text columns are left out)."""
    rows = read_log_rows(path)
    out = {}
    for key in (rows[0] if rows else {}):
        arr = np.array([r[key] if isinstance(r[key], float) else np.nan for r in rows])
        if np.isfinite(arr).any():
            out[key] = arr
    return out

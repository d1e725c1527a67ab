"""``<run>/train_log.csv``: one row per training episode, written atomically after every batch.

Columns (:data:`LOG_COLUMNS`): ``episode``, ``frames`` (frames so far), ``phase`` (warmup |
explore | policy), ``mean_strehl``, ``mean_reward``, ``mean_residual_rms_nm`` (means over the
episode's closed-loop frames), ``dynamics_loss``, ``policy_loss`` (per sample), ``wall_time_s``
(since the run started, resumed sessions added up), the wall time of the episode's share of its
batch in seconds: ``episode_sim_s``, ``episode_agent_s`` (acting), ``episode_train_s`` (learning,
of which ``episode_dynamics_s`` and ``episode_policy_s``), ``episode_io_s`` (files); and, on the
episodes after which a validation ran, ``val_strehl``, ``val_modal_rmse_nm`` and ``val_reward``
(the mean reward: what chooses ``best.pt`` under the dark-hole reward).
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..errors import UserError, first_line
from .files import open_regular, write_text_atomic

LOG_COLUMNS = ("episode", "frames", "phase", "mean_strehl", "mean_reward", "mean_residual_rms_nm", "dynamics_loss",
               "policy_loss", "wall_time_s", "episode_sim_s", "episode_agent_s", "episode_train_s", "episode_io_s",
               "episode_dynamics_s", "episode_policy_s", "val_strehl", "val_modal_rmse_nm", "val_reward")


def batch_rows(res: dict[str, Any], episodes: Sequence[int], phase: str, losses: dict[str, float],
               update_s: dict[str, float], train_s: float, frames: int) -> list[dict[str, Any]]:
    """The rows of a batch of training ``episodes`` (``res``: their results, :func:`~po4ncpa_cli.runner.run_episodes`;
    ``update_s``: the learning's ``dynamics_s`` and ``policy_s``; ``frames``: frames before the
    batch). Times are the episode's share of the batch; ``wall_time_s`` and ``episode_io_s`` are
    filled in once the batch is saved."""
    n = len(episodes)
    rows = []
    for i, k in enumerate(episodes):
        frames += int(res["strehl"].shape[1] - 1)
        rows.append({"episode": k, "frames": frames, "phase": phase,
                     "mean_strehl": float(res["strehl"][i, 1:].mean()),
                     "mean_reward": float(res["reward"][i, 1:].mean()),
                     "mean_residual_rms_nm": float(res["residual_rms"][i, 1:].mean() * 1e9), **losses,
                     "wall_time_s": 0.0, "episode_sim_s": res["timing"]["simulation_s"] / n,
                     "episode_agent_s": res["timing"]["agent_s"] / n, "episode_train_s": train_s / n,
                     "episode_io_s": 0.0, "episode_dynamics_s": update_s["dynamics_s"] / n,
                     "episode_policy_s": update_s["policy_s"] / n})
    return rows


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
    """Rows of a CSV log with a header row: numbers as floats, other cells as text ('' if empty).

    A file that is not UTF-8 CSV, or a row with more cells than the header, or not a regular file
    (a FIFO: :func:`~po4ncpa_cli.io.files.open_regular`), is a one-line
    :class:`~po4ncpa_cli.errors.UserError` naming it."""
    try:
        with open_regular(path, "r", newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise UserError(f"{path}: unreadable training log ({first_line(exc)})") from None
    for i, row in enumerate(rows):
        if None in row:
            raise UserError(f"{path}: row {i + 1} has more cells than the header")
    return [{k: _value(v) for k, v in row.items()} for row in rows]


def read_csv_columns(path: Path) -> dict[str, np.ndarray]:
    """Numeric columns of a CSV log (non-numeric cells become NaN; all-text columns are left out)."""
    rows = read_log_rows(path)
    out = {}
    for key in (rows[0] if rows else {}):
        arr = np.array([r[key] if isinstance(r[key], float) else np.nan for r in rows])
        if np.isfinite(arr).any():
            out[key] = arr
    return out

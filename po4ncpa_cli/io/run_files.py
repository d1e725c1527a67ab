"""What a training keeps between batches (:class:`TrainState`) and writes into its run directory
(:class:`RunFiles`): episode chunks, the two checkpoints, ``train_log.csv`` (and TensorBoard
scalars), ``calibration.json``; each file atomically. The paths are :mod:`.run_dir`'s."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig

from ..config import to_yaml
from ..config.sections import TrainSpec
from . import storage
from .files import write_json_atomic
from .checkpoint import save_checkpoint
from .run_dir import checkpoint_path, episodes_dir
from .tensorboard import ScalarLog
from .train_log import write_log


@dataclass
class TrainState:
    """The trainer's part of a checkpoint: next episode, frames so far, best validation score,
    wall time of the earlier sessions, the log rows, the episodes not yet in an HDF5 file, and
    the names of the episode files kept."""

    episode: int = 0
    frames: int = 0
    best_score: float = -math.inf
    elapsed_s: float = 0.0
    log: list[dict[str, Any]] = field(default_factory=list)
    pending: list[dict[str, Any]] = field(default_factory=list)
    files: list[str] = field(default_factory=list)

    @classmethod
    def from_checkpoint(cls, t: dict[str, Any]) -> "TrainState":
        pending = [{k: (v.numpy() if isinstance(v, torch.Tensor) else v) for k, v in ep.items()} for ep in t["pending"]]
        return cls(int(t["episode"]), int(t["frames"]), float(t["best_score"]), float(t["elapsed_s"]),
                   [dict(r) for r in t["log"]], pending, [str(f) for f in t["files"]])

    def to_checkpoint(self, elapsed_s: float, full: bool) -> dict[str, Any]:
        pending = [{k: (torch.from_numpy(np.ascontiguousarray(v)) if isinstance(v, np.ndarray) else v)
                    for k, v in ep.items()} for ep in self.pending] if full else []
        return {"episode": self.episode, "frames": self.frames, "best_score": self.best_score, "elapsed_s": elapsed_s,
                "log": self.log, "files": self.files, "pending": pending}


class RunFiles:
    """Everything a training writes into its run directory (each file atomically): episode
    chunks, the two checkpoints, the log, the calibrations; ``curve_path`` is where the training
    curve goes (drawn by the command: figures sit above this floor)."""

    def __init__(self, run_dir: Path, cfg: DictConfig, train: TrainSpec, optics, first_episode: int = 0):
        self.run_dir, self.episodes_dir = run_dir, episodes_dir(run_dir)
        self.latest_path, self.best_path = checkpoint_path(run_dir, "latest"), checkpoint_path(run_dir, "best")
        self.curve_path = run_dir / "training_curve.png"
        #: ``train.tensorboard=true``: the log's rows as TensorBoard scalars too.
        self.scalars = ScalarLog(run_dir, first_episode) if train.tensorboard else None
        self.config_yaml = to_yaml(cfg)
        self.attrs = storage.run_metadata(cfg, optics) | {"kind": "training"}
        self.keep_files, self.per_file = train.keep_episode_files, train.episodes_per_file

    def last_good(self) -> str:
        """What a failed batch leaves: the last good checkpoint, if any (for the failure's message)."""
        if not self.latest_path.is_file():
            return "nothing was saved (no checkpoint yet)"
        return f"nothing of it was saved; the last good checkpoint is {self.latest_path}"

    def write_episodes(self, state: TrainState, force: bool) -> None:
        """Write the pending episodes as one HDF5 chunk once there are ``episodes_per_file`` (or
        ``force``); keep the ``keep_episode_files`` most recent chunks."""
        if not state.pending or (len(state.pending) < self.per_file and not force):
            return
        if self.keep_files == 0:
            state.pending = []
            return
        name = f"train_{state.pending[0]['episode']:06d}-{state.pending[-1]['episode']:06d}.h5"
        storage.write_episodes(self.episodes_dir / name, state.pending, self.attrs)
        state.files = [f for f in state.files if f != name] + [name]
        while len(state.files) > self.keep_files:
            (self.episodes_dir / state.files.pop(0)).unlink(missing_ok=True)
        state.pending = []

    def save_best(self, agent, state: TrainState, elapsed_s: float) -> None:
        """``checkpoints/best.pt``: the networks and scales, no replay or optimiser state."""
        save_checkpoint(self.best_path, "best", self.config_yaml,
                        agent.state_dict(include_replay=False, include_optimizers=False),
                        state.to_checkpoint(elapsed_s, full=False))

    def save_latest(self, agent, state: TrainState, elapsed_s: float) -> None:
        """``checkpoints/latest.pt``: everything to resume."""
        save_checkpoint(self.latest_path, "latest", self.config_yaml, agent.state_dict(),
                        state.to_checkpoint(elapsed_s, full=True))

    def write_log(self, state: TrainState, rows: list[dict[str, Any]]) -> None:
        """``train_log.csv`` (all of ``state.log``) and, with TensorBoard on, the new ``rows``."""
        write_log(self.run_dir / "train_log.csv", state.log)
        if self.scalars is not None:
            self.scalars.add(rows)

    def write_calibration(self, agent) -> None:
        """``calibration.json``: every calibration of an optical-model agent (none for the CNN one)."""
        records = getattr(agent, "calibrations", None)
        if records:
            write_json_atomic(self.run_dir / "calibration.json", records)

    def close(self) -> None:
        if self.scalars is not None:
            self.scalars.close()

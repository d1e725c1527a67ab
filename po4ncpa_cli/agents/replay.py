"""Replay buffer of whole episodes for PO4NCPA.

Episodes are stored whole, so every training window is cut inside one episode and never spans
two. Frame ``j`` of an episode (``j = 0 .. T``; frame 0 is taken after the reset, DM flat) holds

* ``obs[j]``  ``(ny, nx)`` float32: the agent's normalised observation of frame ``j``;
* ``act[j]``  ``(n_modes,)`` float32: the normalised DM command *during* frame ``j``
  (``act[0] = 0``; ``act[j + 1]`` is the command the agent chose after seeing frame ``j``).

In the paper's notation, with ``t`` the current frame, ``a_t = act[t + 1]`` (acts on ``o_{t+1}``),
``a_{t-1} = act[t]`` (on the DM during ``o_t``) and ``a_{t-2} = act[t - 1]``. Before the first
frame the DM was flat and the image the same, so ``o_{-1} := o_0`` and ``a_{-2} := a_{-1} = 0``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch


class EpisodeReplay:
    """Ring buffer of at most ``capacity`` episodes of ``n_frames = T + 1`` frames each."""

    def __init__(self, capacity: int, n_frames: int, image_shape: tuple[int, int], n_modes: int):
        if capacity < 1 or n_frames < 2:
            raise ValueError("capacity must be >= 1 and n_frames >= 2")
        self.capacity, self.n_frames = int(capacity), int(n_frames)
        self.image_shape, self.n_modes = tuple(image_shape), int(n_modes)
        self._obs = np.zeros((0, self.n_frames) + self.image_shape, dtype=np.float32)
        self._act = np.zeros((0, self.n_frames, self.n_modes), dtype=np.float32)
        self.size = 0  # episodes held
        self.next_slot = 0  # ring position of the next episode once full
        self.added = 0  # episodes added in total

    def __len__(self) -> int:
        return self.size

    @property
    def obs(self) -> np.ndarray:
        """Held observations ``(size, T + 1, ny, nx)`` (a view)."""
        return self._obs[: self.size]

    @property
    def act(self) -> np.ndarray:
        """Held commands ``(size, T + 1, n_modes)`` (a view)."""
        return self._act[: self.size]

    def _grow(self) -> None:
        # Geometric growth up to capacity: a full buffer can be ~100 MB, so it is not preallocated.
        new = min(self.capacity, max(8, 2 * len(self._obs)))
        obs = np.zeros((new,) + self._obs.shape[1:], dtype=np.float32)
        act = np.zeros((new,) + self._act.shape[1:], dtype=np.float32)
        obs[: self.size], act[: self.size] = self._obs[: self.size], self._act[: self.size]
        self._obs, self._act = obs, act

    def add(self, obs: np.ndarray, act: np.ndarray) -> None:
        """Store one episode: ``obs`` ``(T + 1, ny, nx)``, ``act`` ``(T + 1, n_modes)`` (see module doc)."""
        obs = np.asarray(obs, dtype=np.float32)
        act = np.asarray(act, dtype=np.float32)
        if obs.shape != (self.n_frames,) + self.image_shape or act.shape != (self.n_frames, self.n_modes):
            raise ValueError(f"episode has shapes {obs.shape}, {act.shape}; expected "
                             f"{(self.n_frames,) + self.image_shape}, {(self.n_frames, self.n_modes)}")
        if self.size < self.capacity:
            if self.size == len(self._obs):
                self._grow()
            slot = self.size
            self.size += 1
        else:
            slot = self.next_slot
            self.next_slot = (self.next_slot + 1) % self.capacity
        self._obs[slot], self._act[slot] = obs, act
        self.added += 1

    # ---- sampling --------------------------------------------------------------------------
    def _frames(self, rng: np.random.Generator, shape: tuple[int, ...], last: int) -> tuple[np.ndarray, np.ndarray]:
        if len(self) == 0:
            raise RuntimeError("the replay buffer is empty")
        ep = rng.integers(0, self.size, size=shape)
        t = rng.integers(0, last + 1, size=shape)
        return ep, t

    def sample_transitions(self, rng: np.random.Generator, shape: tuple[int, ...]) -> dict[str, np.ndarray]:
        """Random one-step transitions, each inside one episode.

        Returns arrays with leading axes ``shape``: ``o_t``, ``o_tm1`` ``(..., ny, nx)``;
        ``a_t``, ``a_tm1``, ``a_tm2`` ``(..., n_modes)``; target ``o_tp1`` ``(..., ny, nx)``.
        """
        ep, t = self._frames(rng, tuple(shape), self.n_frames - 2)
        tm1 = np.maximum(t - 1, 0)
        obs, act = self._obs, self._act
        return {"o_t": obs[ep, t], "o_tm1": obs[ep, tm1], "o_tp1": obs[ep, t + 1],
                "a_t": act[ep, t + 1], "a_tm1": act[ep, t], "a_tm2": act[ep, tm1]}

    def sample_states(self, rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
        """``n`` random real states to start imagined rollouts from: ``o_t``, ``o_tm1``, ``a_tm1``, ``a_tm2``."""
        ep, t = self._frames(rng, (int(n),), self.n_frames - 1)
        tm1 = np.maximum(t - 1, 0)
        obs, act = self._obs, self._act
        return {"o_t": obs[ep, t], "o_tm1": obs[ep, tm1], "a_tm1": act[ep, t], "a_tm2": act[ep, tm1]}

    # ---- checkpointing ---------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Tensors and integers only (loadable with ``torch.load(weights_only=True)``)."""
        return {"obs": torch.from_numpy(self.obs.copy()), "act": torch.from_numpy(self.act.copy()),
                "next_slot": int(self.next_slot), "added": int(self.added), "capacity": int(self.capacity),
                "n_frames": int(self.n_frames)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        obs = state["obs"].numpy().astype(np.float32)
        act = state["act"].numpy().astype(np.float32)
        if obs.shape[1:] != (self.n_frames,) + self.image_shape or act.shape[1:] != (self.n_frames, self.n_modes):
            raise ValueError(f"replay buffer in checkpoint has shapes {obs.shape}, {act.shape}, not this configuration's")
        if len(obs) > self.capacity:
            raise ValueError(f"replay buffer in checkpoint holds {len(obs)} episodes, more than capacity {self.capacity}")
        self._obs, self._act, self.size = obs, act, len(obs)
        self.next_slot, self.added = int(state["next_slot"]), int(state["added"])

"""The one small interface every controller implements, so evaluation treats them alike.

Controllers are batch-first: they act on ``B`` sub-environments at once (``B = 1`` for a plain
``NcpaEnv``; add the batch axis with ``obs[None]``).

* ``begin_episode(obs, info)``: a new episode starts in every sub-environment (DM flat);
  ``obs`` ``(B, ny, nx)`` photons, ``info`` the simulator's dict of ``(B, ...)`` arrays.
* ``act(obs, info) -> (B, n_modes)``: the DM command (metres per orthonormal mode) to apply
  next; it acts on the next frame (one-frame delay).

Oracle baselines may read the privileged ``info["next_ncpa_coeffs"]`` / ``info["ncpa_coeffs"]``;
learning agents must use only ``obs`` and their own past commands (``info["dm_coeffs"]``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional

import numpy as np


@dataclass
class AgentSpec:
    """What a controller may know of the system when it is built.

    ``reference_obs``: unaberrated noise-free frame ``(ny, nx)`` photons (as observed, i.e.
    background subtracted if the camera does). ``offaxis_peak_photons``: peak of the off-axis PSF
    (normalisation of images). ``max_command_m``: DM stroke per mode (metres).
    ``frame_time_s``: seconds per step. ``reward_mask``: the dark-hole reward's region ``(ny, nx)``
    bool, or None for the paper's sharpening reward (:meth:`po4ncpa_cli.sim.simulator.Simulator.reward`).
    ``system``: the simulated system's composed config (for a controller that builds a model of
    it, :mod:`po4ncpa_cli.agents.phase_diversity`), or None.
    """

    n_modes: int
    image_shape: tuple[int, int]
    reference_obs: np.ndarray
    offaxis_peak_photons: float
    max_command_m: float
    frame_time_s: float
    reward_mask: Optional[np.ndarray] = None
    system: Optional[Any] = None

    @classmethod
    def from_simulator(cls, sim) -> "AgentSpec":
        return cls(n_modes=sim.optics.n_modes, image_shape=sim.optics.image_shape, reference_obs=sim.reference_obs,
                   offaxis_peak_photons=sim.optics.offaxis_peak_photons, max_command_m=sim.max_command_m,
                   frame_time_s=sim.frame_time_s, reward_mask=sim.reward_mask, system=sim.cfg)


class Agent:
    """Base controller: override :meth:`act` (and :meth:`begin_episode` if it keeps state)."""

    name = "agent"
    #: True for controllers that read privileged oracle fields of ``info``.
    oracle = False

    def __init__(self, spec: AgentSpec, cfg=None):
        self.spec = spec
        self.cfg = cfg

    def begin_episode(self, obs: np.ndarray, info: dict) -> None:
        """Called after every reset; the DM is flat."""

    def act(self, obs: np.ndarray, info: dict) -> np.ndarray:
        raise NotImplementedError

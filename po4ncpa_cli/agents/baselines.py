"""Baselines of the paper (Sec. 3): open loop, fitting, fitting + 1-frame delay."""

from __future__ import annotations

import numpy as np

from .base import Agent
from .settings import FittingDelaySettings


class OpenLoop(Agent):
    """The DM stays flat."""

    name = "open_loop"

    def act(self, obs, info):
        return np.zeros((len(obs), self.spec.n_modes))


class Fitting(Agent):
    """Oracle, no delay: commands the projection of the NCPA of the frame the command acts on.

    The residual is then the fitting error (the part of the NCPA outside the controlled modes).
    """

    name = "fitting"
    oracle = True

    def act(self, obs, info):
        return np.array(info["next_ncpa_coeffs"], dtype=float)


class FittingDelay(Agent):
    """Oracle integrator one frame late: ``a_t = a_{t-1} + gain (c_t - a_{t-1})``.

    ``c_t`` is the projection of the NCPA of the last observed frame and ``a_{t-1}`` the command
    now on the DM; gain 1 (``conf/agent/fitting_delay.yaml``) commands ``c_t`` (the paper's "fitting + delay").
    """

    name = "fitting_delay"
    oracle = True

    def __init__(self, spec, cfg):
        super().__init__(spec, cfg)
        self.settings = FittingDelaySettings.from_config(cfg, "agent")

    def act(self, obs, info):
        dm = np.asarray(info["dm_coeffs"], dtype=float)
        return dm + self.settings.gain * (np.asarray(info["ncpa_coeffs"], dtype=float) - dm)

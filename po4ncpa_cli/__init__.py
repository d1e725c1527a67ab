"""po4ncpa: PO4NCPA (model-based RL) for NCPA correction behind vortex coronagraphs on the ELT."""

import logging

__version__ = "0.1.0"

# HCIPy imports numexpr, which logs its thread count at INFO through Hydra's log on every run.
logging.getLogger("numexpr.utils").setLevel(logging.WARNING)


def make_env(*overrides: str, num_envs: int = 1, cfg=None):
    """Environment composed from Hydra ``overrides``; see :func:`po4ncpa_cli.sim.env.make_env`."""
    from .sim.env import make_env as _make_env

    return _make_env(*overrides, num_envs=num_envs, cfg=cfg)

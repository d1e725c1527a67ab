"""Controllers: the PO4NCPA agent and the baselines, behind one interface (:mod:`.base`)."""

from __future__ import annotations

from ..errors import ConfigError
from .base import Agent, AgentSpec
from .baselines import Fitting, FittingDelay, OpenLoop

#: The baselines, by ``agent.name`` (each configured by ``conf/agent/<name>.yaml``).
BASELINES = {"open_loop": OpenLoop, "fitting": Fitting, "fitting_delay": FittingDelay}


def make_agent(agent_cfg, spec: AgentSpec, device=None, seed: int = 0) -> Agent:
    """Build the controller named by ``agent_cfg.name`` (``agent=`` config group)."""
    name = agent_cfg.name
    if name in BASELINES:
        return BASELINES[name](spec, agent_cfg)
    if name == "po4ncpa":
        from .po4ncpa import Po4ncpaAgent

        return Po4ncpaAgent(spec, agent_cfg, device=device, seed=seed)
    raise ConfigError(f"agent.name={name!r} is not allowed: must be one of po4ncpa, {', '.join(BASELINES)}")


def make_baseline(name: str, spec: AgentSpec) -> Agent:
    """The baseline ``name`` with its own config, ``conf/agent/<name>.yaml``."""
    from ..config.compose import agent_config

    if name not in BASELINES:
        raise ConfigError(f"baseline {name!r} is not allowed: must be one of {', '.join(BASELINES)}")
    return BASELINES[name](spec, agent_config(name))


__all__ = ["Agent", "AgentSpec", "BASELINES", "make_agent", "make_baseline"]

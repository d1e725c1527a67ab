"""Controllers: the PO4NCPA agent, the baselines and the phase-diversity controller, behind one
interface (:mod:`.base`)."""

from __future__ import annotations

from ..errors import ConfigError
from .base import Agent, AgentSpec
from .baselines import Fitting, FittingDelay, OpenLoop
from .settings import Po4ncpaSettings

#: The baselines, by ``agent.name`` (each configured by ``conf/agent/<name>.yaml``).
BASELINES = {"open_loop": OpenLoop, "fitting": Fitting, "fitting_delay": FittingDelay}
#: Controllers that need no training (an evaluation builds each from ``conf/agent/<name>.yaml``):
#: the baselines and the model-based phase-diversity controller (:mod:`.phase_diversity`).
UNTRAINED = (*BASELINES, "phase_diversity")


def make_agent(agent_cfg, spec: AgentSpec, device=None, seed: int = 0) -> Agent:
    """Build the controller named by ``agent_cfg.name`` (``agent=`` config group)."""
    name = agent_cfg.name
    if name in BASELINES:
        return BASELINES[name](spec, agent_cfg)
    if name == "phase_diversity":
        from .phase_diversity import PhaseDiversity

        return PhaseDiversity(spec, agent_cfg, device=device, seed=seed)
    if name == "po4ncpa":
        if agent_cfg.get("dynamics", Po4ncpaSettings.RECORDED_BEFORE["dynamics"]) == "optical":
            from .po4ncpa_optical import OpticalPo4ncpa

            return OpticalPo4ncpa(spec, agent_cfg, device=device, seed=seed)
        from .po4ncpa import Po4ncpaAgent

        return Po4ncpaAgent(spec, agent_cfg, device=device, seed=seed)
    raise ConfigError(f"agent.name={name!r} is not allowed: must be one of po4ncpa, {', '.join(UNTRAINED)}")


def make_baseline(name: str, spec: AgentSpec, device=None, seed: int = 0) -> Agent:
    """The untrained controller ``name`` (:data:`UNTRAINED`) with its own config, ``conf/agent/<name>.yaml``."""
    from ..config.compose import agent_config

    if name not in UNTRAINED:
        raise ConfigError(f"baseline {name!r} is not allowed: must be one of {', '.join(UNTRAINED)}")
    return make_agent(agent_config(name), spec, device=device, seed=seed)


__all__ = ["Agent", "AgentSpec", "BASELINES", "UNTRAINED", "make_agent", "make_baseline"]

"""po4ncpa: PO4NCPA (model-based RL) for NCPA correction behind vortex coronagraphs on the ELT."""

import logging

__version__ = "0.1.0"

# HCIPy imports numexpr, which logs its thread count at INFO through Hydra's log on every run.
logging.getLogger("numexpr.utils").setLevel(logging.WARNING)


#: ``gymnasium.make`` / ``gymnasium.make_vec`` ids, registered below, and the config overrides each
#: stands for. Keyword arguments of ``make`` add overrides: ``overrides=["telescope=tiny"]``, or one
#: keyword per key (``telescope="tiny"``, ``**{"camera.noise": False}``); see
#: :func:`po4ncpa_cli.sim.env.kwargs_overrides`. ``make_vec`` builds one batched
#: :class:`~po4ncpa_cli.sim.vector_env.NcpaVectorEnv` (add ``**{"sim.engine": "torch"}`` to batch the optics).
ENV_IDS: dict[str, tuple[str, ...]] = {
    "po4ncpa/Ncpa-v0": (),
    "po4ncpa/SvcStatic-v0": ("coronagraph=svc", "ncpa=static"),
    "po4ncpa/SvcDynamic-v0": ("coronagraph=svc", "ncpa=dynamic"),
    "po4ncpa/VvcStatic-v0": ("coronagraph=vvc", "ncpa=static"),
    "po4ncpa/VvcDynamic-v0": ("coronagraph=vvc", "ncpa=dynamic"),
}


#: Steps per episode of every id of :data:`ENV_IDS` unless ``max_episode_steps`` says otherwise:
#: ``sim.episode_steps`` of ``conf/system.yaml`` (:data:`po4ncpa_cli.sim.common.ENV_EPISODE_STEPS`).
from .sim.common import ENV_EPISODE_STEPS  # noqa: E402


def _register_envs() -> None:
    """Register :data:`ENV_IDS` with Gymnasium (entry points by name: nothing heavy is imported).

    ``max_episode_steps`` means the episode length in both ``gymnasium.make`` (its ``TimeLimit``
    wrapper ends the episode; the environment does not end it itself) and ``gymnasium.make_vec``
    (the vector entry point sets ``sim.episode_steps`` from it); the registered value is
    :data:`ENV_EPISODE_STEPS`. See :func:`po4ncpa_cli.sim.env.make_from_kwargs`.
    """
    import gymnasium

    for env_id, preset in ENV_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point="po4ncpa_cli.sim.env:make_from_kwargs",
                               vector_entry_point="po4ncpa_cli.sim.env:make_vector_from_kwargs",
                               max_episode_steps=ENV_EPISODE_STEPS, kwargs={"preset": preset})


_register_envs()


def make_env(*overrides: str, num_envs: int = 1, cfg=None, render_mode=None):
    """Environment composed from Hydra ``overrides``; see :func:`po4ncpa_cli.sim.env.make_env`."""
    from .sim.env import make_env as _make_env

    return _make_env(*overrides, num_envs=num_envs, cfg=cfg, render_mode=render_mode)

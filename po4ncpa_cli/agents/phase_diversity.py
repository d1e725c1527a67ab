"""Sequential phase diversity: a model-based focal-plane controller with no training (``agent=phase_diversity``).

The yardstick every agent is measured against: what a model of the optics extracts from the
images and the DM's own command changes. The controller holds an estimator,
:class:`~po4ncpa_cli.estimation.map_fit.MapEstimator` (the maximum a-posteriori fit of the last
``window`` frames through an optical model of its model system, optionally started or led by a
learned estimator, ``agent.estimator``; the fit, its starts, history, motion model and guard are
documented there), and commands its estimate:

* the estimate of the commanded modes, divided by the model's DM gain: the DM cancels the NCPA
  as estimated;
* with the motion model (``prediction: motion``, dynamic NCPA) the estimate moved one frame on,
  ``F phi_t``: the next frame's NCPA, predicted, as the command meets the next frame;
* with ``prediction: linear`` plus the least-squares slope of the last ``prediction_frames``
  estimates times the lead (one frame plus the window's mean age);
* plus ``probe_nm`` of a known alternating probe on the even modes, if set; then ``gain`` times
  that plus ``1 - gain`` times the command on the DM, within the DM's stroke.
"""

from __future__ import annotations

import numpy as np
from omegaconf import DictConfig, OmegaConf

from ..config.compose import leaf_paths
from ..config.sections import section
from ..errors import ConfigError
from ..metrics import mode_classes
from .base import Agent, AgentSpec
from .settings import PhaseDiversitySettings


#: The sections of the system a controller's model may change (``agent.model_system``).
MODEL_SECTIONS = ("telescope", "coronagraph", "dm", "camera", "ncpa")


def model_system_config(system: DictConfig, overrides) -> DictConfig:
    """The controller's model system: the simulated system's config ``system`` with the keys of
    ``overrides`` (a mapping, ``agent.model_system``) replaced, e.g. ``{dm: {gain: 1.0}}``."""
    cfg = OmegaConf.create(OmegaConf.to_container(system, resolve=True))
    if overrides:
        extra = OmegaConf.create(OmegaConf.to_container(overrides, resolve=True) if isinstance(overrides, DictConfig)
                                 else dict(overrides))
        for key in extra:
            if key not in MODEL_SECTIONS:
                raise ConfigError(f"agent.model_system.{key} is not allowed: the model system's sections are "
                                  f"{', '.join(MODEL_SECTIONS)}")
        for path in leaf_paths(OmegaConf.to_container(extra)):
            if OmegaConf.select(cfg, path, default="__absent__") == "__absent__":
                raise ConfigError(f"agent.model_system.{path} is not a key of the system (check its spelling)")
        cfg = OmegaConf.merge(cfg, extra)
    return cfg


def build_estimator(spec: AgentSpec, settings: PhaseDiversitySettings, device=None, seed: int = 0):
    """The :class:`~po4ncpa_cli.estimation.map_fit.MapEstimator` of ``settings`` for the system of
    ``spec``: its optical model on the model system (``settings.model_system`` replaced), its
    learned estimator (``settings.estimator``'s file, checked against the model) if any."""
    from ..estimation.map_fit import MapEstimator
    from ..optics.model import OpticalModel
    from ..optics.system import OpticalSystem

    if spec.system is None:
        raise ConfigError("agent=phase_diversity needs the system's config (AgentSpec.system)")
    model_cfg = model_system_config(spec.system, settings.model_system)
    optics = OpticalSystem.from_config(model_cfg)
    if optics.n_modes != spec.n_modes or optics.image_shape != tuple(spec.image_shape):
        raise ConfigError(f"agent.model_system: the model has {optics.n_modes} modes and images "
                          f"{optics.image_shape}; the system {spec.n_modes} and {tuple(spec.image_shape)}")
    model = OpticalModel(optics, n_extra=settings.extra_modes, field=settings.field_model,
                         device="cpu" if device is None else device)
    learned = None
    if settings.estimator is not None:
        from ..estimation.learned import LearnedEstimator

        learned = LearnedEstimator.load(settings.estimator, device=model.device)
        learned.check_model(model)
    return MapEstimator(model, section(model_cfg, "ncpa"), settings, seed=seed, learned=learned)


class PhaseDiversity(Agent):
    """Sequential phase-diversity controller; see the module docstring. ``cfg``: ``conf/agent/phase_diversity.yaml``,
    read once into :attr:`settings` (:class:`~.settings.PhaseDiversitySettings`); :attr:`estimator`
    does the estimation."""

    name = "phase_diversity"

    def __init__(self, spec: AgentSpec, cfg, device=None, seed: int = 0):
        super().__init__(spec, cfg)
        from ..ncpa.screens import STREAM_PRIOR

        self.settings = st = PhaseDiversitySettings.from_config(cfg, "agent")
        #: The NCPA estimator whose estimate is commanded.
        self.estimator = est = build_estimator(spec, st, device=device, seed=seed)
        self.model = m = est.model
        self.gain = st.gain
        #: A known probe ``(n_modes,)`` metres on the commanded even modes (random signs, RMS
        #: ``probe_nm`` over them), added with alternating sign: diversity when the DM barely moves.
        self.probe = None
        if st.probe_nm > 0:
            even_cmd = (mode_classes(m.noll_indices) == "even")[:m.n_commanded]
            signs = np.random.default_rng(np.random.SeedSequence([int(seed), STREAM_PRIOR, 2])).choice([-1.0, 1.0],
                                                                                                          m.n_commanded)
            self.probe = np.where(even_cmd, signs, 0.0) * st.probe_nm * 1e-9 / np.sqrt(even_cmd.sum())
        self.begin_episode(None, None)

    def begin_episode(self, obs, info):
        #: Frames seen in this episode.
        self.frame = 0
        self.estimator.reset(None if info is None else info.get("episode_index"))

    def act(self, obs, info):
        est, m = self.estimator, self.model
        c_hat = est.update(obs, info["dm_coeffs"])
        self.frame += 1
        target = c_hat[:, :m.n_commanded]
        if est.forward is not None:  # the estimate is of this frame's NCPA; the command meets the next
            target = (c_hat @ est.forward.T)[:, :m.n_commanded]
        slope = est.rate()
        if slope is not None:
            # The estimate is of the NCPA about `age` frames ago (the window's weighted mean age);
            # the command acts one frame from now.
            lead = 1.0 + est.mean_age()
            target = target + lead * slope[:, :m.n_commanded]
        command = (target / m.phase_per_m).cpu().numpy() / est.dm_gains
        if self.probe is not None:  # the known probe on the even modes, its sign alternating every frame
            command = command + (1.0 if self.frame % 2 else -1.0) * self.probe[None]
        if self.gain != 1.0:
            command = self.gain * command + (1 - self.gain) * np.asarray(info["dm_coeffs"], dtype=float)
        return np.clip(command, -self.spec.max_command_m, self.spec.max_command_m)

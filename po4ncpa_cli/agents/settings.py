"""The agents' settings (``conf/agent/*.yaml``) as typed records, each with its range table.

One frozen record per agent section (:mod:`po4ncpa_cli.config.records`): :class:`Po4ncpaSettings`
(``agent=po4ncpa``, its :class:`NetworkSettings` and, under ``dynamics: optical``, its
:class:`OpticalSettings`), :class:`PhaseDiversitySettings` (``agent=phase_diversity``, and the
optical agent's observer) and :class:`FittingDelaySettings`. An agent builds its record once from
its config and reads typed fields; the values and their documentation are the YAML's, the ranges
the records' :attr:`~po4ncpa_cli.config.records.SettingsRecord.RANGES`, checked before a job runs
(:data:`AGENT_CHECKS` for ``po4ncpa train``; ``po4ncpa evaluate`` checks the phase-diversity
controller's). Counts are in frames, episodes or steps; ``action-scale units`` are the per-mode
NCPA RMS (:mod:`.po4ncpa`); ``_nm`` nanometres.

These records live beside the agents, not in :mod:`po4ncpa_cli.config`: their tables name what
the agents and the optical model accept (:data:`~.imagination.POLICY_OBJECTIVES`,
:data:`~.models.CONDITIONINGS`, :data:`~po4ncpa_cli.optics.model.FIELD_MODELS`), which sit above
``config/``; importing them from there would run an import upwards.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional

from omegaconf import DictConfig, OmegaConf

from ..config.limits import MAX_EPISODES, MAX_STEPS, int_in, is_int, number_in
from ..config.compose import close_key
from ..config.records import Row, SettingsRecord
from ..errors import ConfigError
from ..optics.model import FIELD_MODELS
from .imagination import POLICY_OBJECTIVES
from .models import CONDITIONINGS

#: Dynamics models (``agent.dynamics``): the CNN ensemble of :mod:`.po4ncpa`, or the calibrated optical
#: model of :mod:`.po4ncpa_optical`.
DYNAMICS = ("cnn", "optical")
#: ``agent.prediction`` of the phase-diversity controller (:mod:`.phase_diversity`).
PREDICTIONS = ("auto", "none", "linear", "motion")
#: ``agent.estimator_use``: the learned estimator as the fit's start, on its own (no fit), or on its own
#: only far from the fit's basin.
ESTIMATOR_USES = ("start", "alone", "lead")


def _pos_int(v, c) -> bool:
    return is_int(v) and v >= 1


def _estimator_file(path: str) -> bool:
    """True for a readable estimator file; anything else is its own one line (before a job makes
    any directory: :meth:`~po4ncpa_cli.estimation.learned.LearnedEstimator.load`)."""
    from ..estimation.learned import LearnedEstimator

    LearnedEstimator.load(path)
    return True


def _is_mapping(v, c) -> bool:
    return isinstance(v, (dict, DictConfig))


# ------------------------------------------------------------------------------------------------
# agent=phase_diversity (and the optical agent's observer)
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PhaseDiversitySettings(SettingsRecord):
    """``conf/agent/phase_diversity.yaml`` (each key documented there): the fit's window (frames)
    and frame weights, what leaves the window (``history``: true, false or ``auto``), the
    ``extra_modes`` nuisance modes, the model's ``field_model``, the solver's iterations and
    starts, the restart threshold ``restart_chi2`` (reduced chi-square), the prior (``prior_screens``
    screens times ``prior_scale``), the probe (``probe_nm`` RMS over the even modes), the command
    ``gain``, the ``prediction`` (and its ``prediction_frames``, ``motion_sequences`` of
    ``motion_frames`` frames), ``model_system`` (system keys replaced in the controller's model),
    the learned ``estimator`` (a file's path, or None), its use (``estimator_use``; ``lead_rad`` radians
    RMS), and the
    guard's ``guard_frames`` (frames brighter than the first in a row; 0: no guard)."""

    window: int
    frame_decay: float
    history: Any
    process_noise_scale: float
    extra_modes: int
    field_model: str
    outer_iterations: int
    iterations: int
    first_outer_iterations: int
    first_iterations: int
    first_starts: int
    flip_restart: bool
    restart_chi2: float
    prior_screens: int
    prior_scale: float
    probe_nm: float
    gain: float
    prediction: str
    prediction_frames: int
    motion_sequences: int
    motion_frames: int
    model_system: dict
    estimator: Optional[str]
    estimator_use: str
    lead_rad: float
    guard_frames: int

    #: Runs recorded before the learned estimator and the guard: no estimator (the fit's own starts
    #: only), no guard.
    RECORDED_BEFORE = {"model_system": {}, "estimator": None, "estimator_use": "start", "lead_rad": 0.15,
                       "guard_frames": 0}
    RANGES = {
        "window": int_in(0, 64),
        "frame_decay": number_in(0.0, 1.0, open_low=True),
        "history": ((lambda v, c: isinstance(v, bool) or v == "auto"), "true, false or auto"),
        "process_noise_scale": number_in(0.0, 1e6),
        "extra_modes": int_in(0, 1000),
        "field_model": ((lambda v, c: v in FIELD_MODELS), f"one of {', '.join(FIELD_MODELS)}"),
        "outer_iterations": int_in(1, 1000),
        "iterations": int_in(0, 1000),
        "first_outer_iterations": int_in(1, 1000),
        "first_iterations": int_in(0, 1000),
        "first_starts": int_in(1, 256),
        "flip_restart": ((lambda v, c: isinstance(v, bool)), "true or false"),
        "restart_chi2": number_in(0.0, 1e12),
        "prior_screens": int_in(1, 100_000),
        "prior_scale": number_in(0.0, 1e6, open_low=True),
        "probe_nm": number_in(0.0, 1e4),
        "gain": number_in(0.0, 2.0, open_low=True),
        "prediction": ((lambda v, c: v in PREDICTIONS), f"one of {', '.join(PREDICTIONS)}"),
        "prediction_frames": int_in(2, MAX_STEPS),
        "motion_sequences": int_in(1, 1000),
        "motion_frames": int_in(2, MAX_STEPS),
        "model_system": (_is_mapping, "a mapping of system keys, e.g. {dm: {gain: 1.0}}"),
        "estimator": ((lambda v, c: v is None or (isinstance(v, str) and v.strip() != "" and _estimator_file(v))),
                      "null or the path of an estimator file (python -m po4ncpa_cli.tools.train_estimator)"),
        "estimator_use": ((lambda v, c: v in ESTIMATOR_USES), f"one of {', '.join(ESTIMATOR_USES)}"),
        "lead_rad": number_in(0.0, 100.0),
        "guard_frames": int_in(0, MAX_STEPS),
    }

    @classmethod
    def checks(cls, prefix: str, applies=None) -> list[Row]:
        """The range rows under ``prefix`` (``agent`` or ``agent.optical.observer``) when
        ``applies(cfg)``, after one for the mapping itself: its keys those of :attr:`RANGES`, each
        misspelling named."""
        def known(mapping) -> bool:
            unknown = [k for k in mapping if k not in cls.RANGES and k != "name"]
            if unknown:
                guess = close_key(unknown[0], OmegaConf.create(dict.fromkeys(cls.RANGES, 0)))
                raise ConfigError(f"{prefix}.{unknown[0]} is not a setting of agent=phase_diversity ("
                                  + (f"did you mean {guess}? " if guess else "")
                                  + f"the settings: {', '.join(cls.RANGES)})")
            return True

        mapping = (prefix, lambda v, c: (applies is not None and not applies(c)) or (_is_mapping(v, c) and known(v)),
                   "a mapping of agent=phase_diversity settings")
        return [mapping] + super().checks(prefix, applies)


# ------------------------------------------------------------------------------------------------
# agent=po4ncpa
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class NetworkSettings(SettingsRecord):
    """``agent.network``: the CNNs' conv ``channels`` and ``strides``, the bottleneck's width
    ``hidden`` and ``hidden_layers``, how the commands join it (``conditioning``), and the
    dynamics ``decoder`` (``quadratic`` with ``fields`` real fields, or ``mlp``; ``masked_output``)."""

    channels: tuple[int, ...]
    strides: tuple[int, ...]
    hidden: int
    conditioning: str
    hidden_layers: int
    decoder: str
    fields: int
    masked_output: bool

    #: Runs recorded before FiLM conditioning and the masked decoder.
    RECORDED_BEFORE = {"conditioning": "additive", "masked_output": False}


@dataclass(frozen=True)
class OpticalSettings(SettingsRecord):
    """``agent.optical`` (``dynamics: optical``, :mod:`.po4ncpa_optical`): estimates the policy
    reads, the calibration's episodes, period (episodes; 0: once) and L-BFGS iterations, frames per
    aberration block (None: the episode for static NCPA, 4 for dynamic), the warm-up's floor
    (``warmup_floor_nm`` RMS per mode), the Lyot stop's ``registration``, whether dynamic NCPA
    clips the command by the DM's stroke alone (``stroke_clip_dynamic``), and the ``observer``'s
    settings (keys of :class:`PhaseDiversitySettings` replacing ``conf/agent/phase_diversity.yaml``'s)."""

    policy_estimates: int
    calibration_episodes: int
    calibrate_every: int
    calibration_iterations: int
    frames_per_aberration: Optional[int]
    warmup_floor_nm: float
    registration: bool
    stroke_clip_dynamic: bool
    observer: dict

    #: Runs recorded before the key: ``agent.max_command`` clipped dynamic NCPA too.
    RECORDED_BEFORE = {"stroke_clip_dynamic": False}

    RANGES = {
        "policy_estimates": int_in(1, 16),
        "calibration_episodes": int_in(1, 256),
        "calibrate_every": int_in(0, MAX_EPISODES),
        "calibration_iterations": int_in(1, 10_000),
        "frames_per_aberration": (lambda v, c: v is None or (is_int(v) and 2 <= v <= MAX_STEPS),
                                  f"null (the episode for static NCPA, 4 frames for dynamic) or an integer in [2, "
                                  f"{MAX_STEPS}] (one aberration per frame absorbs any DM gain: the gains would not be "
                                  "fitted)"),
        "warmup_floor_nm": (lambda v, c: 0 <= v <= 1e4, "in [0, 1e4] nm"),
        "registration": (lambda v, c: isinstance(v, bool), "true or false"),
        "stroke_clip_dynamic": (lambda v, c: isinstance(v, bool), "true or false"),
    }


@dataclass(frozen=True)
class Po4ncpaSettings(SettingsRecord):
    """``conf/agent/po4ncpa.yaml`` (each key documented there; paper Table 1 and
    docs/learning.md): ensemble and iteration counts, horizons (steps), the observation
    (``obs_transform``, ``obs_scale``, ``obs_mask_radius`` in image half widths, None: no mask),
    the actions (action-scale units: ``max_increment``, ``max_command``, ``warmup_std``,
    ``explore_std``, ``dither_std``), the losses and their weights, learning rates, the replay's
    capacity (episodes), the :class:`NetworkSettings`, the ``dynamics`` model, the ``model_system``
    it starts from and, for ``dynamics: optical``, the :class:`OpticalSettings`."""

    ensemble_size: int
    h_min: int
    h_max: int
    dynamics_iters: int
    policy_iters: int
    minibatch: int
    obs_transform: str
    obs_scale: float
    obs_mask_radius: Optional[float]
    action_scale: str
    action_scale_screens: int
    max_increment: float
    leak: float
    max_command: Optional[float]
    action_history: int
    command_inputs: str
    warmup_episodes: int
    warmup_std: float
    explore_std: float
    explore_decay_episodes: int
    dither_std: float
    dynamics_loss: str
    relative_loss_eps: float
    residual_dynamics: bool
    dynamics_lr: float
    dynamics_weight_decay: float
    policy_lr: float
    grad_clip: Optional[float]
    rollout_model: str
    action_penalty: float
    command_penalty: float
    disagreement_penalty: float
    clip_gradient: str
    policy_objective: str
    replay_capacity: int
    network: NetworkSettings
    dynamics: str
    model_system: dict
    optical: Optional[OpticalSettings]

    def clips_by_stroke_alone(self, static_ncpa: bool) -> bool:
        """Whether the command is clipped by the DM's stroke alone, not ``max_command``: with
        ``max_command: null``, or in dynamic NCPA with ``optical.stroke_clip_dynamic``."""
        return self.max_command is None or (not static_ncpa and self.optical is not None
                                            and self.optical.stroke_clip_dynamic)

    #: Runs recorded before these keys: the paper's loss, no dither, the CNN dynamics (and no
    #: ``optical`` section, which only ``dynamics: optical`` reads).
    RECORDED_BEFORE = {"policy_objective": "squared", "command_penalty": 0.0, "disagreement_penalty": 0.0,
                       "clip_gradient": "zero", "dither_std": 0.0, "dynamics": "cnn", "model_system": {},
                       "optical": None}
    RANGES = {
        "ensemble_size": int_in(1, 64),
        "h_min": int_in(1, MAX_STEPS),
        "h_max": (lambda v, c: _pos_int(v, c) and c.agent.h_min <= v <= MAX_STEPS,
                  f"an integer in [agent.h_min, {MAX_STEPS}]"),
        "dynamics_iters": int_in(0, MAX_EPISODES),
        "policy_iters": int_in(0, MAX_EPISODES),
        "minibatch": int_in(1, 65536),
        "obs_transform": (lambda v, c: v in ("linear", "cbrt")
                          and (v == "linear" or OmegaConf.select(c, "reward.type") != "dark_hole"),
                          "one of linear, cbrt, and linear under reward=dark_hole (its loss is linear in the "
                          "intensity)"),
        "obs_scale": (lambda v, c: v > 0, "> 0"),
        "obs_mask_radius": (lambda v, c: v is None or v > 0, "null or > 0 (units of the image half width)"),
        "action_scale": (lambda v, c: v in ("per_mode", "uniform"), "one of per_mode, uniform"),
        "action_scale_screens": int_in(2, 100_000),
        "max_increment": (lambda v, c: v > 0, "> 0 (action-scale units)"),
        "max_command": (lambda v, c: (v is None and OmegaConf.select(c, "agent.dynamics", default="cnn") != "cnn")
                        or (v is not None and v > 0),
                        "> 0 (action-scale units), or null with agent.dynamics=optical (no clip but the DM's "
                        "stroke, dm.max_command_m)"),
        "leak": (lambda v, c: 0 < v <= 1, "in (0, 1]"),
        "action_history": (lambda v, c: is_int(v) and v in (1, 2), "1 or 2"),
        "command_inputs": (lambda v, c: v in ("relative", "absolute"), "one of relative, absolute"),
        "network.decoder": (lambda v, c: v in ("quadratic", "mlp"), "one of quadratic, mlp"),
        "network.fields": int_in(1, 1024),
        "network.conditioning": (lambda v, c: v in CONDITIONINGS, "one of " + ", ".join(CONDITIONINGS)),
        "warmup_episodes": int_in(0, MAX_EPISODES),
        "warmup_std": (lambda v, c: v >= 0, ">= 0"),
        "explore_std": (lambda v, c: v >= 0, ">= 0"),
        "explore_decay_episodes": int_in(0, MAX_EPISODES),
        "dynamics_loss": (lambda v, c: v in ("mse", "relative"), "one of mse, relative"),
        "relative_loss_eps": (lambda v, c: v > 0, "> 0"),
        "dynamics_lr": (lambda v, c: v > 0, "> 0"),
        "dynamics_weight_decay": (lambda v, c: v >= 0, ">= 0"),
        "policy_lr": (lambda v, c: v > 0, "> 0"),
        "grad_clip": (lambda v, c: v is None or v >= 0, "null or >= 0"),
        "rollout_model": (lambda v, c: v in ("mean", "random_member"), "one of mean, random_member"),
        "action_penalty": (lambda v, c: v >= 0, ">= 0"),
        "policy_objective": (lambda v, c: v in POLICY_OBJECTIVES, "one of " + ", ".join(POLICY_OBJECTIVES)),
        "command_penalty": (lambda v, c: v >= 0, ">= 0"),
        "disagreement_penalty": (lambda v, c: v >= 0, ">= 0"),
        "clip_gradient": (lambda v, c: v in ("zero", "straight_through"), "one of zero, straight_through"),
        "dither_std": (lambda v, c: v >= 0, ">= 0 (action-scale units)"),
        "replay_capacity": int_in(1, MAX_EPISODES),
        "network.channels": (lambda v, c: 1 <= len(v) <= 64 and all(_pos_int(x, c) and x <= 4096 for x in v),
                             "a list of 1 to 64 integers in [1, 4096]"),
        "network.strides": (lambda v, c: len(v) == len(c.agent.network.channels) and all(x in (1, 2, 3) for x in v),
                            "a list of strides in {1, 2, 3}, as long as agent.network.channels"),
        "network.hidden": int_in(1, 65536),
        "network.hidden_layers": int_in(0, 64),
        "network.masked_output": (lambda v, c: isinstance(v, bool), "true or false"),
        "residual_dynamics": (lambda v, c: isinstance(v, bool), "true or false"),
        "dynamics": (lambda v, c: v in DYNAMICS, "one of " + ", ".join(DYNAMICS)),
        "model_system": (_is_mapping, "a mapping of system keys (as agent=phase_diversity's)"),
    }

    @classmethod
    def checks(cls, prefix: str = "agent", applies=None) -> list[Row]:
        """The agent section's rows, applied when ``agent.name`` is po4ncpa (``applies`` is not
        taken: these are the conditions), then, under ``dynamics: optical``, those of
        ``agent.optical`` and of its observer."""
        def po4ncpa(c) -> bool:
            return c.agent.name == "po4ncpa"

        def optical(c) -> bool:
            return c.agent.name == "po4ncpa" and c.agent.get("dynamics") == "optical"

        return (super().checks(prefix, po4ncpa) + OpticalSettings.checks(f"{prefix}.optical", optical)
                + PhaseDiversitySettings.checks(f"{prefix}.optical.observer", optical))


@dataclass(frozen=True)
class FittingDelaySettings(SettingsRecord):
    """``conf/agent/fitting_delay.yaml``: the integrator's ``gain`` (1: the last frame's projection)."""

    gain: float


#: The range rows ``po4ncpa train`` adds to the common ones: the agent's section.
AGENT_CHECKS: list[Row] = Po4ncpaSettings.checks("agent")

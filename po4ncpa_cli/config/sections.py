"""The physical sections of the configuration as typed records of plain numbers.

Each dataclass lists the keys of one config section (``telescope``, ``coronagraph``, ``ncpa``,
``dm``, ``camera``, ``sim``, and ``env`` for the Gymnasium environments) with their types. They serve twice:

* as the OmegaConf structured schemas that :func:`po4ncpa_cli.config.checks.validate` checks the
  composed config against (types only; defaults and documentation live in the YAML files);
* as the parameters the physics takes: :class:`~po4ncpa_cli.optics.system.OpticalSystem`, the
  NCPA screens and the camera read these records, never the config tree. :func:`section` turns a
  composed config's section into its record; in Python they can be built directly.

Units are in the field names (``_m`` metres, ``_nm`` nanometres, ``_hz``, ``_deg``, ``_m_s``);
``lyot`` sizes and ``spider_oversize`` are in units of the telescope diameter D.

The ``train`` section has a record too (:class:`TrainSpec`, frozen, built once by the training
from the checked config); it is no physical section (not in :data:`SPECS`: a resumed run may change
it) and carries its range table (:data:`TRAIN_CHECKS`, part of the common checks). Its defaults are
in ``conf/train.yaml`` only.

Keys added after runs were first recorded carry a default in their record (the value that
reproduces what those runs did: the parts they switch are off), so a recorded config that lacks
them reads as it always did; the ``aberrations`` section may be absent altogether.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, ClassVar, Optional

from omegaconf import DictConfig, OmegaConf, open_dict
from omegaconf.errors import OmegaConfBaseException

from ..errors import ConfigError, first_line
from .limits import MAX_BATCH, MAX_EPISODES, is_int, is_number
from .records import SettingsRecord


@dataclass
class TelescopeSpec:
    """Pupil geometry and sampling: ``segmented`` ELT (six spiders, one ``crane_width_m`` wide at
    ``crane_arm_index`` if ``crane_arm``) or a clear disc of ``diameter_m``."""
    name: str
    diameter_m: float
    pupil_pixels: int
    segmented: bool
    spider_width_m: float
    crane_arm: bool
    crane_width_m: float
    crane_arm_index: int
    supersampling: int
    wavelength_m: float


@dataclass
class LyotBarSpec:
    """An opaque bar in the Lyot stop, in units of D: along the direction ``angle_deg`` (from +x,
    counter-clockwise, the spiders' convention), from ``inner_radius`` to ``outer_radius`` from
    the centre, ``width`` wide."""
    angle_deg: float
    width: float
    inner_radius: float
    outer_radius: float


@dataclass
class LyotSpec:
    """Lyot stop in units of D: outer edge, central obscuration, spider widening, and the opaque
    ``bars`` that make it asymmetric (none by default); the whole stop is then rotated by
    ``rotation_deg`` (counter-clockwise) and shifted by ``shift`` ``[x, y]`` (a misregistered stop)."""
    outer_diameter: float
    inner_diameter: float
    spider_oversize: float
    bars: list[LyotBarSpec] = field(default_factory=list)
    rotation_deg: float = 0.0
    shift: list[float] = field(default_factory=lambda: [0.0, 0.0])


@dataclass
class CoronagraphSpec:
    """``type`` svc, vvc or none; vortex ``charge`` and HCIPy's multi-scale ``vortex_q``."""
    type: str
    charge: int
    vortex_q: int
    lyot: LyotSpec


@dataclass
class NcpaSpec:
    """Von Karman water-vapour NCPA: ``r0_m`` at ``r0_wavelength_m``, outer scale ``L0_m``;
    ``static`` or ``dynamic`` frozen flow at ``wind_speed_m_s`` towards ``wind_direction_deg``;
    rescaled to ``target_rms_nm`` if set."""
    mode: str
    r0_m: float
    r0_wavelength_m: float
    L0_m: float
    wind_speed_m_s: float
    wind_direction_deg: float
    oversampling: int
    target_rms_nm: Optional[float]


@dataclass
class DmSpec:
    """Modal DM: ``n_modes`` Zernike modes from Noll ``first_noll``, commands within +-``max_command_m``;
    the shape it takes is the command times a gain per mode: ``gain * (1 + gain_rms * N(0, 1))``,
    the normal draws fixed by ``gain_seed`` (a changed system for fine-tuning; 1 by default)."""
    n_modes: int
    first_noll: int
    max_command_m: float
    gain: float = 1.0
    gain_rms: float = 0.0
    gain_seed: int = 0


#: N-band magnitude of the star whose flux is :data:`PHOTONS_AT_MAG_1` photons per frame (the
#: paper's Table 1: mag_N = 1 gives 3.67e9 photons per 100 ms frame through the system).
REFERENCE_MAGNITUDE = 1.0
PHOTONS_AT_MAG_1 = 3.67e9


def photons_of_magnitude(magnitude: float) -> float:
    """Star photons per frame of an N-band magnitude: ``3.67e9 x 10^(-0.4 (mag - 1))``.

    The zero point is the paper's: magnitude 1 gives 3.67e9 photons per frame (so magnitude 0
    gives 9.22e9); each magnitude divides the flux by 10^0.4 = 2.512.
    """
    return PHOTONS_AT_MAG_1 * 10.0 ** (-0.4 * (float(magnitude) - REFERENCE_MAGNITUDE))


def magnitude_of_photons(photons: float) -> float:
    """The N-band magnitude whose flux is ``photons`` per frame (inverse of :func:`photons_of_magnitude`)."""
    return REFERENCE_MAGNITUDE - 2.5 * math.log10(float(photons) / PHOTONS_AT_MAG_1)


@dataclass
class CameraSpec:
    """Focal plane sampling and extent (lambda/D), star and background photons per frame, noise.

    The star's flux is ``star_photons`` per frame, or that of ``star_magnitude`` (N band, see
    :func:`photons_of_magnitude`); neither set: magnitude 1 (the paper's); both: an error
    (:mod:`.checks`). :attr:`photons` is the resolved flux."""
    pixels_per_lambda_d: float
    field_lambda_d: float
    star_photons: Optional[float]
    background_photons: float
    noise: bool
    subtract_background: bool
    frame_rate_hz: float
    star_magnitude: Optional[float] = None

    @property
    def photons(self) -> float:
        """Star photons per frame entering the pupil."""
        if self.star_photons is not None:
            return float(self.star_photons)
        return photons_of_magnitude(REFERENCE_MAGNITUDE if self.star_magnitude is None else self.star_magnitude)


@dataclass
class LweSpec:
    """Low-wind effect: piston / tip / tilt of each pupil petal, ``rms_nm`` over the pupil (0: off);
    static per episode, or an AR(1) process of ``correlation_time_s``."""
    rms_nm: float = 0.0
    modes: list[str] = field(default_factory=lambda: ["piston", "tip", "tilt"])
    correlation_time_s: Optional[float] = None


@dataclass
class AmplitudeSpec:
    """Pupil amplitude errors: a power-law map (PSD ~ f^-``power_law``) of ``rms_percent`` RMS of
    the field amplitude (0: off), static per episode."""
    rms_percent: float = 0.0
    power_law: float = 2.0


@dataclass
class AoResidualSpec:
    """First-stage AO residual integrated within each frame: ``subframes`` independent screens of
    ``rms_nm`` RMS (0: off) with a von Karman spectrum (outer scale ``L0_m``) whose power inside
    the control radius (``control_radius_lambda_d``) is multiplied by ``inside_power``."""
    rms_nm: float = 0.0
    subframes: int = 8
    control_radius_lambda_d: float = 20.0
    inside_power: float = 0.05
    L0_m: float = 25.0


@dataclass
class AberrationsSpec:
    """What the ELT adds to the NCPA (:mod:`po4ncpa_cli.ncpa.aberrations`); every part off by default."""
    lwe: LweSpec = field(default_factory=LweSpec)
    amplitude: AmplitudeSpec = field(default_factory=AmplitudeSpec)
    ao: AoResidualSpec = field(default_factory=AoResidualSpec)

    @property
    def any(self) -> bool:
        return self.lwe.rms_nm > 0 or self.amplitude.rms_percent > 0 or self.ao.rms_nm > 0


@dataclass
class RewardSpec:
    """What the loop minimises: ``sharpening`` (the paper's ``-||o||^2``: the whole image's
    energy) or ``dark_hole`` (minus the mean raw contrast over a focal-plane ``region``:
    ``annulus``, ``half_annulus`` or ``box`` between ``inner_lambda_d`` and ``outer_lambda_d`` from
    the axis, on the ``side`` +x | -x | +y | -y for the half annulus and the box, the box
    ``half_height_lambda_d`` wide either side of that axis)."""
    type: str = "sharpening"
    region: str = "annulus"
    inner_lambda_d: float = 2.0
    outer_lambda_d: float = 5.0
    side: str = "+x"
    half_height_lambda_d: float = 2.0


#: The values of ``sim.engine``: the HCIPy reference and the batched torch engine
#: (:func:`po4ncpa_cli.optics.engines.make_engine` builds them; config/checks.py checks against this).
ENGINES = ("hcipy", "torch")


@dataclass
class SimSpec:
    """The simulation: which engine (one of :data:`ENGINES`), the episode length in steps, and the
    torch engine's method and rank cut-off (:class:`~po4ncpa_cli.optics.torch_engine.TorchEngine`).
    A run recorded before ``sim.torch_*`` existed used the defaults below (those of conf/system.yaml)."""
    engine: str
    episode_steps: int
    torch_method: str = "lowrank"
    torch_rank_rtol: float = 1e-5


@dataclass
class EnvSpec:
    """The Gymnasium environments' spaces (:mod:`po4ncpa_cli.sim.spaces`): ``physical`` or
    ``normalised``; the normalised action range in NCPA standard deviations per mode, the screens
    that estimate them, the image scale, and the history of frames and commands observed."""
    spaces: str
    action_range_std: float
    action_scale_screens: int
    obs_scale: float
    frames: int
    commands: int


# ------------------------------------------------------------------------------------------------
# The training's settings (``train``): a record of its own, with its range table
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TrainSpec(SettingsRecord):
    """``po4ncpa train``'s budget, files, validation and progress (``conf/train.yaml`` documents
    each key and holds every default), a settings record (:mod:`.records`) of ``cfg.train``:
    ``TrainSpec.from_config(cfg.train, "train")``. Counts are in episodes; ``max_minutes`` is
    wall time (None: no limit)."""
    episodes: int
    max_minutes: Optional[float]
    keep_episode_files: int
    episodes_per_file: int
    checkpoint_every: int
    num_envs: int
    plot_every: int
    validate_every: int
    validate_episodes: int
    best_window: int
    torch_threads: Optional[int]
    progress: str
    progress_every: int
    tensorboard: bool
    run_dir: Optional[str]
    resume: Optional[str]
    init_checkpoint: str
    init_replay: bool

    RANGES: ClassVar[dict] = {
        "episodes": (lambda v, c: is_int(v) and 1 <= v <= MAX_EPISODES, f"an integer in [1, {MAX_EPISODES}]"),
        "max_minutes": (lambda v, c: v is None or (is_number(v) and v > 0), "null or > 0 minutes"),
        "keep_episode_files": (lambda v, c: is_int(v) and 0 <= v <= MAX_EPISODES, f"an integer in [0, {MAX_EPISODES}]"),
        "episodes_per_file": (lambda v, c: is_int(v) and 1 <= v <= MAX_BATCH, f"an integer in [1, {MAX_BATCH}]"),
        "checkpoint_every": (lambda v, c: is_int(v) and 1 <= v <= MAX_EPISODES, f"an integer in [1, {MAX_EPISODES}]"),
        "num_envs": (lambda v, c: is_int(v) and 1 <= v <= MAX_BATCH, f"an integer in [1, {MAX_BATCH}]"),
        "plot_every": (lambda v, c: is_int(v) and 1 <= v <= MAX_EPISODES, f"an integer in [1, {MAX_EPISODES}]"),
        "best_window": (lambda v, c: is_int(v) and 1 <= v <= MAX_EPISODES, f"an integer in [1, {MAX_EPISODES}]"),
        "validate_every": (lambda v, c: is_int(v) and 0 <= v <= MAX_EPISODES,
                           f"an integer in [0, {MAX_EPISODES}] (0: no validation)"),
        "validate_episodes": (lambda v, c: is_int(v) and 1 <= v <= 1000, "an integer in [1, 1000]"),
        "torch_threads": (lambda v, c: v is None or (is_int(v) and 1 <= v <= 1024), "null or an integer in [1, 1024]"),
        "progress": (lambda v, c: v in ("auto", "bar", "lines", "none"), "one of auto, bar, lines, none"),
        "tensorboard": (lambda v, c: isinstance(v, bool), "true or false"),
        "progress_every": (lambda v, c: is_int(v) and 1 <= v <= MAX_EPISODES, f"an integer in [1, {MAX_EPISODES}]"),
        "init_checkpoint": (lambda v, c: v in ("latest", "best"), "one of latest, best"),
        "init_replay": (lambda v, c: isinstance(v, bool), "true or false"),
    }

    @property
    def budget_s(self) -> Optional[float]:
        """``max_minutes`` in seconds (None: no time limit)."""
        return None if self.max_minutes is None else 60.0 * self.max_minutes


#: The rows of :data:`TrainSpec.RANGES` under ``train.`` (part of
#: :data:`po4ncpa_cli.config.checks.RANGE_CHECKS`).
TRAIN_CHECKS = TrainSpec.checks("train")


#: The typed record of each physical config section.
SPECS: dict[str, type] = {
    "telescope": TelescopeSpec,
    "coronagraph": CoronagraphSpec,
    "ncpa": NcpaSpec,
    "dm": DmSpec,
    "camera": CameraSpec,
    "aberrations": AberrationsSpec,
    "reward": RewardSpec,
    "sim": SimSpec,
    "env": EnvSpec,
}
#: Sections a recorded config may lack (added later, off when absent).
OPTIONAL_SECTIONS = ("aberrations", "reward")


def flatten(node: Any, prefix: str = "") -> dict[str, Any]:
    """``{"coronagraph.lyot.outer_diameter": 0.91, ...}``: the leaves of nested dicts by dotted key."""
    if isinstance(node, dict):
        out: dict[str, Any] = {}
        for k, v in node.items():
            out.update(flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: node}


def section(cfg: DictConfig, name: str):
    """The record of config section ``name`` (a key of :data:`SPECS`): plain Python values,
    converted to the field types (an int given for a float becomes a float), interpolations
    resolved against the whole config. A section that is missing, not a mapping, incomplete,
    unresolvable or of the wrong types raises :class:`ConfigError` with one line."""
    try:
        if name in OPTIONAL_SECTIONS and name not in cfg:
            return SPECS[name]()
        node = cfg[name]
        if not isinstance(node, DictConfig):
            raise ConfigError(f"{name} is {node!r}, not a section")
        values = OmegaConf.to_container(node, resolve=True)
        return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(SPECS[name]), values))
    except (OmegaConfBaseException, KeyError, TypeError, ValueError) as exc:
        raise ConfigError(first_line(exc)) from None


def canonical(cfg: DictConfig) -> DictConfig:
    """A copy of ``cfg`` in which every physical section present (and the optional ones) is its
    record: keys added since a run was recorded take their defaults, and the camera's flux is the
    resolved ``star_photons`` (``star_magnitude`` null). Two configs that describe the same system
    are equal here whatever po4ncpa version wrote them. A section that does not read as its record
    stays as it is (the checks report it)."""
    out = cfg.copy()
    for name in SPECS:
        if name not in cfg and name not in OPTIONAL_SECTIONS:
            continue
        try:
            values = canonical_section(cfg, name)
        except ConfigError:
            continue
        with open_dict(out):
            out[name] = OmegaConf.create(values)
    return out


def canonical_section(cfg: DictConfig, name: str) -> dict[str, Any]:
    """Section ``name``'s record as a plain dict, the camera's flux resolved to ``star_photons``
    (what :func:`canonical` puts in); :class:`ConfigError` as :func:`section`."""
    record = section(cfg, name)
    if isinstance(record, CameraSpec):
        record.star_photons, record.star_magnitude = record.photons, None
    return asdict(record)

"""Config checks: types against the section records of :mod:`.sections`, values against allowed ranges.

One style for every check: a :data:`RANGE_CHECKS` row ``(key, test(value, cfg), what is allowed)``;
a subcommand or an agent adds rows of its own (``validate(cfg, extra_checks)``), built with the same
predicates (:func:`is_int`, :func:`is_number`). A failed check raises :class:`ConfigError` with one
line naming the key, the value and what is allowed.
"""

from __future__ import annotations

import math
from typing import Any, Optional, Sequence

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from ..errors import ConfigError, first_line
from .limits import MAX_EPISODES, MAX_SEED, MAX_STEPS, is_int
from .sections import ENGINES, SPECS, TRAIN_CHECKS


# Largest Noll index HCIPy's Zernike generator is used for here (radial order 20).
MAX_NOLL = 231
#: Floor of the Fried parameter (metres): far above where Cn^2 ~ r0^(-5/3) overflows a float.
MIN_R0_M = 1e-6
#: Largest Fried parameter (metres): the ELT's NCPA is then 0.2 nm RMS; 1e308 overflowed the screen.
MAX_R0_M = 1e6
#: Photons per pixel NumPy's Poisson sampler takes (it refuses lam > ~9.2e18).
MAX_PHOTONS = 1e18
#: N-band magnitudes taken (-17.5 would pass the Poisson sampler's 1e18 photons; 30 is no photon at all).
MIN_MAGNITUDE, MAX_MAGNITUDE = -15.0, 30.0

#: The coronagraphs (``coronagraph.type``), each with the signs of its focal mask's vortex charges
#: (times ``coronagraph.charge``): SVC one charge; VVC two, ``+l`` and ``-l`` (its two circular
#: polarisations, averaged for unpolarised light); ``none`` no mask. The checks below and the engines
#: (:attr:`po4ncpa_cli.optics.system.OpticalSystem.vortex_charges`) read this table.
CORONAGRAPHS: dict[str, tuple[int, ...]] = {"svc": (1,), "vvc": (1, -1), "none": ()}
#: Largest telescope diameter (metres): 25 times the ELT's; 1e308 overflowed the pupil's sampling.
MAX_DIAMETER_M = 1000.0
#: ``ncpa.mode``: a screen fixed over an episode, or one that moves by frozen flow.
NCPA_MODES = ("static", "dynamic")

# (key, test, what is allowed). Tests take the value and the whole config.
RANGE_CHECKS: list[tuple[str, Any, str]] = [
    ("seed", lambda v, c: is_int(v) and 0 <= v < MAX_SEED, "a non-negative integer below 2**63"),
    ("device", lambda v, c: v in ("auto", "cpu", "cuda"), "one of auto, cpu, cuda"),
    ("telescope.diameter_m", lambda v, c: 0 < v <= MAX_DIAMETER_M, f"in (0, {MAX_DIAMETER_M:g}] metres"),
    ("telescope.pupil_pixels", lambda v, c: 16 <= v <= 2048, "an integer in [16, 2048]"),
    ("telescope.spider_width_m", lambda v, c: 0 <= v < c.telescope.diameter_m / 4, ">= 0 and < D/4"),
    ("telescope.crane_width_m", lambda v, c: 0 <= v < c.telescope.diameter_m / 4, ">= 0 and < D/4"),
    ("telescope.crane_arm_index", lambda v, c: 0 <= v <= 5, "an integer in [0, 5]"),
    ("telescope.supersampling", lambda v, c: 1 <= v <= 16, "an integer in [1, 16]"),
    ("telescope.wavelength_m", lambda v, c: 0 < v < 1e-3, "in (0, 1e-3) metres"),
    ("coronagraph.type", lambda v, c: v in CORONAGRAPHS, f"one of {', '.join(CORONAGRAPHS)}"),
    ("coronagraph.charge", lambda v, c: v != 0 and abs(v) <= 16, "a non-zero integer, |charge| <= 16"),
    ("coronagraph.vortex_q", lambda v, c: 2 <= v <= 4096, "an integer in [2, 4096]"),
    ("coronagraph.lyot.outer_diameter", lambda v, c: 0 < v <= 1.2, "in (0, 1.2] (units of D)"),
    ("coronagraph.lyot.inner_diameter", lambda v, c: 0 <= v < c.coronagraph.lyot.outer_diameter,
     ">= 0 and < coronagraph.lyot.outer_diameter"),
    ("coronagraph.lyot.spider_oversize", lambda v, c: 0 <= v < 0.25, "in [0, 0.25) (units of D)"),
    ("coronagraph.lyot.bars", lambda v, c: all(0 <= b.inner_radius < b.outer_radius <= 1 and 0 < b.width <= 1 for b in v),
     "a list of bars with 0 <= inner_radius < outer_radius <= 1 and 0 < width <= 1 (units of D)"),
    ("aberrations.lwe.rms_nm", lambda v, c: 0 <= v <= 1e5 and (v == 0 or c.telescope.segmented),
     "in [0, 1e5] nm (0: off), and 0 on a circular pupil (telescope.segmented=false has no petals)"),
    ("aberrations.lwe.modes", lambda v, c: len(v) >= 1 and len(set(v)) == len(v) and set(v) <= {"piston", "tip", "tilt"},
     "a non-empty list of distinct petal modes among piston, tip, tilt"),
    ("aberrations.lwe.correlation_time_s", lambda v, c: v is None or v > 0, "null (static per episode) or > 0 seconds"),
    ("aberrations.amplitude.rms_percent", lambda v, c: 0 <= v <= 50, "in [0, 50] percent of the field amplitude (0: off)"),
    ("aberrations.amplitude.power_law", lambda v, c: 0 <= v <= 6, "in [0, 6] (PSD ~ f^-power_law)"),
    ("aberrations.ao.rms_nm", lambda v, c: 0 <= v <= 1e5, "in [0, 1e5] nm (0: off)"),
    ("aberrations.ao.subframes", lambda v, c: 1 <= v <= 1000, "an integer in [1, 1000]"),
    ("aberrations.ao.control_radius_lambda_d", lambda v, c: v > 0, "> 0 lambda/D"),
    ("aberrations.ao.inside_power", lambda v, c: 0 <= v <= 1, "in [0, 1] (PSD inside the control radius over von Karman's)"),
    ("aberrations.ao.L0_m", lambda v, c: v >= MIN_R0_M,
     f"> 0 metres (at least {MIN_R0_M:g} m: a smaller L0 overflows the von Karman spectrum)"),
    ("reward.type", lambda v, c: v in ("sharpening", "dark_hole"), "one of sharpening, dark_hole"),
    ("reward.region", lambda v, c: v in ("annulus", "half_annulus", "box"), "one of annulus, half_annulus, box"),
    ("reward.inner_lambda_d", lambda v, c: v >= 0, ">= 0 lambda/D"),
    ("reward.outer_lambda_d", lambda v, c: v > c.reward.inner_lambda_d, "> reward.inner_lambda_d (lambda/D)"),
    ("reward.side", lambda v, c: v in ("+x", "-x", "+y", "-y"), "one of +x, -x, +y, -y"),
    ("reward.half_height_lambda_d", lambda v, c: v > 0, "> 0 lambda/D"),
    ("ncpa.mode", lambda v, c: v in NCPA_MODES, f"one of {', '.join(NCPA_MODES)}"),
    ("ncpa.r0_m", lambda v, c: MIN_R0_M <= v <= MAX_R0_M,
     f"in [{MIN_R0_M:g}, {MAX_R0_M:g}] metres (a smaller r0 overflows Cn^2; at {MAX_R0_M:g} m the NCPA is 0.2 nm)"),
    ("ncpa.r0_wavelength_m", lambda v, c: 0 < v < 1e-3, "in (0, 1e-3) metres"),
    ("ncpa.L0_m", lambda v, c: v >= MIN_R0_M,
     f"> 0 metres (at least {MIN_R0_M:g} m: a smaller L0 overflows the von Karman spectrum)"),
    ("ncpa.wind_speed_m_s", lambda v, c: 0 <= v <= c.telescope.diameter_m * c.camera.frame_rate_hz,
     "in [0, telescope.diameter_m x camera.frame_rate_hz] m/s (the screen moves at most one pupil diameter a frame)"),
    ("ncpa.oversampling", lambda v, c: 1 <= v <= 64, "an integer in [1, 64]"),
    ("ncpa.target_rms_nm", lambda v, c: v is None or v > 0, "null or > 0 nm"),
    ("dm.first_noll", lambda v, c: v >= 2, "an integer >= 2 (piston, Noll 1, is never controlled)"),
    ("dm.n_modes", lambda v, c: 1 <= v <= MAX_NOLL - c.dm.first_noll + 1,
     f"an integer in [1, {MAX_NOLL} - dm.first_noll + 1] (the basis has Noll indices up to {MAX_NOLL})"),
    ("dm.max_command_m", lambda v, c: v > 0, "> 0 metres"),
    ("dm.gain", lambda v, c: 0 < v <= 10, "in (0, 10] (the DM's shape over the command; 1: a perfect DM)"),
    ("dm.gain_rms", lambda v, c: 0 <= v <= 1, "in [0, 1] (relative RMS of the per-mode gain errors)"),
    ("dm.gain_seed", lambda v, c: is_int(v) and 0 <= v < MAX_SEED, "a non-negative integer below 2**63"),
    ("coronagraph.lyot.rotation_deg", lambda v, c: -360 <= v <= 360, "in [-360, 360] degrees"),
    ("coronagraph.lyot.shift", lambda v, c: len(v) == 2 and all(abs(x) <= 0.5 for x in v),
     "a list [x, y] within +-0.5 (units of D)"),
    ("camera.pixels_per_lambda_d", lambda v, c: 0.5 <= v <= 64, "in [0.5, 64]"),
    ("camera.field_lambda_d", lambda v, c: 0 < v <= 64 and v * c.camera.pixels_per_lambda_d >= 1,
     "in (0, 64] and >= 1 / camera.pixels_per_lambda_d (at least one pixel each side of the axis)"),
    ("camera.star_photons", lambda v, c: v is None or 0 < v < MAX_PHOTONS,
     f"null or > 0 and < {MAX_PHOTONS:g} photons per frame (what the Poisson sampler takes)"),
    ("camera.star_magnitude", lambda v, c: v is None or (OmegaConf.select(c, "camera.star_photons") is None
                                                          and MIN_MAGNITUDE <= v <= MAX_MAGNITUDE),
     f"null or in [{MIN_MAGNITUDE:g}, {MAX_MAGNITUDE:g}], and null when camera.star_photons is set "
     "(give one of the two: camera.star_photons=null camera.star_magnitude=<mag>)"),
    ("camera.background_photons", lambda v, c: 0 <= v < MAX_PHOTONS, f">= 0 and < {MAX_PHOTONS:g} photons per pixel per frame"),
    ("camera.frame_rate_hz", lambda v, c: v > 0, "> 0 Hz"),
    ("sim.engine", lambda v, c: v in ENGINES, f"one of {', '.join(ENGINES)}"),
    ("sim.episode_steps", lambda v, c: 1 <= v <= MAX_STEPS, f"an integer in [1, {MAX_STEPS}]"),
    ("sim.torch_method", lambda v, c: v in ("lowrank", "dense", "transforms"), "one of lowrank, dense, transforms"),
    ("sim.torch_rank_rtol", lambda v, c: 0 < v < 1, "in (0, 1)"),
    ("env.spaces", lambda v, c: v in ("physical", "normalised"), "one of physical, normalised"),
    ("env.action_range_std", lambda v, c: v > 0, "> 0 (NCPA standard deviations per mode)"),
    ("env.action_scale_screens", lambda v, c: 2 <= v <= 10_000, "an integer in [2, 10000]"),
    ("env.obs_scale", lambda v, c: v > 0, "> 0"),
    ("env.frames", lambda v, c: 1 <= v <= 64 and (v == 1 or c.env.spaces == "normalised"),
     "an integer in [1, 64], and 1 unless env.spaces=normalised"),
    ("env.commands", lambda v, c: 0 <= v <= 64 and (v == 0 or c.env.spaces == "normalised"),
     "an integer in [0, 64], and 0 unless env.spaces=normalised"),
    # Subcommand sections (absent keys are skipped, so each applies where its section exists).
    ("inspect.screens", lambda v, c: is_int(v) and 1 <= v <= MAX_EPISODES, f"an integer in [1, {MAX_EPISODES}]"),
    *TRAIN_CHECKS,  # the train record's own table (config/sections.py)
    ("init", lambda v, c: v is None or (isinstance(v, str) and v != ""), "null or a train run directory"),
    ("analyze.nperseg", lambda v, c: is_int(v) and 8 <= v <= 100_000, "an integer in [8, 100000] frames"),
]


def _non_finite_key(node: Any, prefix: str = "") -> Optional[tuple[str, float]]:
    """The first ``(key, value)`` in a config holding NaN or +-inf (``None`` if all finite)."""
    if isinstance(node, DictConfig):
        for key in node.keys():
            if str(key) == "hydra" and not prefix:
                continue
            if OmegaConf.is_missing(node, key):
                continue
            try:
                child = node[key]
            except OmegaConfBaseException:
                continue
            found = _non_finite_key(child, f"{prefix}{key}.")
            if found:
                return found
    elif OmegaConf.is_list(node):
        for i, child in enumerate(node):
            found = _non_finite_key(child, f"{prefix[:-1]}[{i}].")
            if found:
                return found
    elif isinstance(node, float) and not math.isfinite(node):
        return prefix[:-1], node
    return None


def validate(cfg: DictConfig, extra_checks: Sequence[tuple[str, Any, str]] = ()) -> None:
    """Check types and ranges of every known key; raise :class:`ConfigError` on the first problem.

    ``extra_checks`` lets a subcommand add ``(key, test(value, cfg), allowed)`` checks of its own
    (keys absent from ``cfg`` are skipped).
    """
    for section, schema in SPECS.items():
        if section not in cfg:
            continue
        try:
            OmegaConf.merge(OmegaConf.structured(schema), cfg[section])
        except OmegaConfBaseException as exc:
            key = getattr(exc, "full_key", None) or section
            key = key if key.startswith(section) else f"{section}.{key}"
            raise ConfigError(f"{key}: {first_line(exc)}") from None
    bad = _non_finite_key(cfg)
    if bad:
        raise ConfigError(f"{bad[0]}={bad[1]!r} is not allowed: must be a finite number")
    check_rows(cfg, list(RANGE_CHECKS) + list(extra_checks))


def check_rows(cfg: DictConfig, rows: Sequence[tuple[str, Any, str]]) -> None:
    """The range rows ``(key, test(value, cfg), allowed)`` on ``cfg`` (keys absent from it skipped):
    :class:`ConfigError` ``<key>=<value> is not allowed: must be <allowed>`` at the first that fails."""
    for key, test, allowed in rows:
        value = OmegaConf.select(cfg, key, default="__absent__")
        if isinstance(value, str) and value == "__absent__":
            continue
        try:
            ok = bool(test(value, cfg))
        except (TypeError, AttributeError, KeyError, OmegaConfBaseException):  # e.g. a list entry missing a key
            ok = False
        if not ok:
            raise ConfigError(f"{key}={value!r} is not allowed: must be {allowed}")

"""Configuration: composing the Hydra config tree and validating it.

The YAML files under the top-level ``conf/`` directory are the single source of defaults and
documentation. They are shipped inside the wheel as the package ``po4ncpa_cli.conf`` so that an
installed console script finds them. This module

* composes a config with Hydra's compose API (``compose``), exactly as the CLI does;
* checks types against small OmegaConf structured schemas and values against allowed ranges
  (``validate``), raising :class:`ConfigError` with a one-line message that names the key and
  what is allowed.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Sequence

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

CONF_MODULE = "po4ncpa_cli.conf"
HYDRA_VERSION_BASE = "1.3"


class ConfigError(ValueError):
    """A user mistake in the configuration; its message is one line, shown without traceback."""


# --------------------------------------------------------------------------------------------
# Typed schemas (types only; defaults and documentation live in the YAML files).
# --------------------------------------------------------------------------------------------
@dataclass
class TelescopeSchema:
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
class LyotSchema:
    outer_diameter: float
    inner_diameter: float
    spider_oversize: float


@dataclass
class CoronagraphSchema:
    type: str
    charge: int
    vortex_q: int
    lyot: LyotSchema


@dataclass
class NcpaSchema:
    mode: str
    r0_m: float
    r0_wavelength_m: float
    L0_m: float
    wind_speed_m_s: float
    wind_direction_deg: float
    oversampling: int
    target_rms_nm: Optional[float]


@dataclass
class DmSchema:
    n_modes: int
    first_noll: int
    max_command_m: float


@dataclass
class CameraSchema:
    pixels_per_lambda_d: float
    field_lambda_d: float
    star_photons: float
    background_photons: float
    noise: bool
    subtract_background: bool
    frame_rate_hz: float


@dataclass
class SimSchema:
    engine: str
    episode_steps: int
    torch_method: str
    torch_rank_rtol: float


SCHEMAS: dict[str, type] = {
    "telescope": TelescopeSchema,
    "coronagraph": CoronagraphSchema,
    "ncpa": NcpaSchema,
    "dm": DmSchema,
    "camera": CameraSchema,
    "sim": SimSchema,
}

# Largest Noll index HCIPy's Zernike generator is used for here (radial order 20).
MAX_NOLL = 231

# (key, test, what is allowed). Tests take the value and the whole config.
RANGE_CHECKS: list[tuple[str, Any, str]] = [
    ("seed", lambda v, c: isinstance(v, int) and v >= 0, "a non-negative integer"),
    ("device", lambda v, c: v in ("auto", "cpu", "cuda"), "one of auto, cpu, cuda"),
    ("telescope.diameter_m", lambda v, c: v > 0, "> 0 metres"),
    ("telescope.pupil_pixels", lambda v, c: 16 <= v <= 2048, "an integer in [16, 2048]"),
    ("telescope.spider_width_m", lambda v, c: 0 <= v < c.telescope.diameter_m / 4, ">= 0 and < D/4"),
    ("telescope.crane_width_m", lambda v, c: 0 <= v < c.telescope.diameter_m / 4, ">= 0 and < D/4"),
    ("telescope.crane_arm_index", lambda v, c: 0 <= v <= 5, "an integer in [0, 5]"),
    ("telescope.supersampling", lambda v, c: 1 <= v <= 16, "an integer in [1, 16]"),
    ("telescope.wavelength_m", lambda v, c: 0 < v < 1e-3, "in (0, 1e-3) metres"),
    ("coronagraph.type", lambda v, c: v in ("svc", "vvc", "none"), "one of svc, vvc, none"),
    ("coronagraph.charge", lambda v, c: v != 0 and abs(v) <= 16, "a non-zero integer, |charge| <= 16"),
    ("coronagraph.vortex_q", lambda v, c: 2 <= v <= 4096, "an integer in [2, 4096]"),
    ("coronagraph.lyot.outer_diameter", lambda v, c: 0 < v <= 1.2, "in (0, 1.2] (units of D)"),
    ("coronagraph.lyot.inner_diameter", lambda v, c: 0 <= v < c.coronagraph.lyot.outer_diameter,
     ">= 0 and < coronagraph.lyot.outer_diameter"),
    ("coronagraph.lyot.spider_oversize", lambda v, c: 0 <= v < 0.25, "in [0, 0.25) (units of D)"),
    ("ncpa.mode", lambda v, c: v in ("static", "dynamic"), "one of static, dynamic"),
    ("ncpa.r0_m", lambda v, c: v > 0, "> 0 metres"),
    ("ncpa.r0_wavelength_m", lambda v, c: v > 0, "> 0 metres"),
    ("ncpa.L0_m", lambda v, c: v > 0, "> 0 metres"),
    ("ncpa.wind_speed_m_s", lambda v, c: v >= 0, ">= 0 m/s"),
    ("ncpa.oversampling", lambda v, c: 1 <= v <= 64, "an integer in [1, 64]"),
    ("ncpa.target_rms_nm", lambda v, c: v is None or v > 0, "null or > 0 nm"),
    ("dm.first_noll", lambda v, c: v >= 2, "an integer >= 2 (piston, Noll 1, is never controlled)"),
    ("dm.n_modes", lambda v, c: 1 <= v <= MAX_NOLL - c.dm.first_noll + 1,
     f"an integer in [1, {MAX_NOLL} - dm.first_noll + 1] (the basis has Noll indices up to {MAX_NOLL})"),
    ("dm.max_command_m", lambda v, c: v > 0, "> 0 metres"),
    ("camera.pixels_per_lambda_d", lambda v, c: 0.5 <= v <= 64, "in [0.5, 64]"),
    ("camera.field_lambda_d", lambda v, c: 0 < v <= 64, "in (0, 64]"),
    ("camera.star_photons", lambda v, c: v > 0, "> 0 photons per frame"),
    ("camera.background_photons", lambda v, c: v >= 0, ">= 0 photons per pixel per frame"),
    ("camera.frame_rate_hz", lambda v, c: v > 0, "> 0 Hz"),
    ("sim.engine", lambda v, c: v in ("hcipy", "torch"), "one of hcipy, torch"),
    ("sim.episode_steps", lambda v, c: v >= 1, "an integer >= 1"),
    ("sim.torch_method", lambda v, c: v in ("lowrank", "dense", "transforms"), "one of lowrank, dense, transforms"),
    ("sim.torch_rank_rtol", lambda v, c: 0 < v < 1, "in (0, 1)"),
    # Subcommand sections (absent keys are skipped, so each applies where its section exists).
    ("inspect.screens", lambda v, c: _is_int(v) and v >= 1, "an integer >= 1"),
    ("train.episodes", lambda v, c: _is_int(v) and v >= 1, "an integer >= 1"),
    ("train.max_minutes", lambda v, c: v is None or (_is_number(v) and v > 0), "null or > 0 minutes"),
    ("train.keep_episode_files", lambda v, c: _is_int(v) and v >= 0, "an integer >= 0"),
    ("train.episodes_per_file", lambda v, c: _is_int(v) and v >= 1, "an integer >= 1"),
    ("train.checkpoint_every", lambda v, c: _is_int(v) and v >= 1, "an integer >= 1"),
    ("train.num_envs", lambda v, c: _is_int(v) and v >= 1, "an integer >= 1"),
    ("train.plot_every", lambda v, c: _is_int(v) and v >= 1, "an integer >= 1"),
    ("train.best_window", lambda v, c: _is_int(v) and v >= 1, "an integer >= 1"),
    ("train.validate_every", lambda v, c: _is_int(v) and v >= 0, "an integer >= 0 (0: no validation)"),
    ("train.validate_episodes", lambda v, c: _is_int(v) and 1 <= v <= 1000, "an integer in [1, 1000]"),
    ("train.torch_threads", lambda v, c: v is None or (_is_int(v) and v >= 1), "null or an integer >= 1"),
    ("train.progress", lambda v, c: v in ("auto", "bar", "lines", "none"), "one of auto, bar, lines, none"),
    ("train.progress_every", lambda v, c: _is_int(v) and v >= 1, "an integer >= 1"),
]


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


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


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message (its type name when the message is empty)."""
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def validate(cfg: DictConfig, extra_checks: Sequence[tuple[str, Any, str]] = ()) -> None:
    """Check types and ranges of every known key; raise :class:`ConfigError` on the first problem.

    ``extra_checks`` lets a subcommand add ``(key, test(value, cfg), allowed)`` checks of its own
    (keys absent from ``cfg`` are skipped).
    """
    for section, schema in SCHEMAS.items():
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
    for key, test, allowed in list(RANGE_CHECKS) + list(extra_checks):
        value = OmegaConf.select(cfg, key, default="__absent__")
        if isinstance(value, str) and value == "__absent__":
            continue
        try:
            ok = bool(test(value, cfg))
        except TypeError:
            ok = False
        if not ok:
            raise ConfigError(f"{key}={value!r} is not allowed: must be {allowed}")


def _translate_hydra_error(exc: BaseException) -> ConfigError:
    """Turn Hydra's multi-line composition errors into one line naming the key and the options."""
    from hydra.errors import MissingConfigException

    msg = str(exc)
    if isinstance(exc, MissingConfigException):
        m = re.search(r"Could not find '([^']+)'", msg)
        options = getattr(exc, "options", None)
        if m and "/" in m.group(1):
            group, name = m.group(1).rsplit("/", 1)
            allowed = ", ".join(sorted(o for o in (options or []) if not o.startswith("_")))
            if group == "local":
                where = f"choose one of: {allowed}" if allowed else "there is no conf/local/ directory"
                return ConfigError(f"local={name} is not an option ({where}); site configs live in conf/local/, "
                                   "see examples/local/README.md")
            return ConfigError(f"{group}={name} is not an option; choose one of: {allowed}")
    m = re.search(r"Could not override '([^']+)'", msg)
    if m and m.group(1) == "local":
        return ConfigError("local=... needs a conf/local/ directory of site configs (none found); "
                           "see examples/local/README.md")
    if m and "To append to your config" in msg:
        return ConfigError(f"{m.group(1)} is not a config key (check its spelling; `po4ncpa <subcommand> --cfg job` lists them)")
    if m:
        detail = ""
        for line in msg.splitlines()[1:]:
            line = line.strip()
            if line and not line.startswith(("To append", "Key", "full_key", "object_type")):
                detail = line
                break
        return ConfigError(f"{m.group(1)}: {detail or first_line(exc)}")
    m = re.search(r"Could not append to config. An item is already at '([^']+)'", msg)
    if m:
        return ConfigError(f"{m.group(1)} already exists: override it without '+'")
    return ConfigError(first_line(exc).replace("\n", " "))


#: Environment variable naming an extra config directory whose ``local/`` group is searched.
LOCAL_CONF_ENV = "PO4NCPA_CONF_DIR"


def _package_conf_dir() -> Optional[Path]:
    try:
        from importlib.resources import files

        return Path(str(files(CONF_MODULE))).resolve()
    except Exception:  # pragma: no cover - a zipped or odd install
        return None


def local_config_dirs(cwd: Optional[Path] = None) -> list[Path]:
    """Config directories beyond the package's own that hold a site-local ``local/`` group.

    Searched: ``$PO4NCPA_CONF_DIR`` and ``<cwd>/conf``, each only if it has a ``local/``
    subdirectory and is not the package's ``conf/`` (in an editable install the repository's
    ``conf/local/`` is found without this). Absolute paths, in that order.
    """
    cwd = Path.cwd() if cwd is None else Path(cwd)
    package = _package_conf_dir()
    out: list[Path] = []
    candidates = [os.environ.get(LOCAL_CONF_ENV) or None, cwd / "conf"]
    for cand in candidates:
        if not cand:
            continue
        path = Path(cand).expanduser().resolve()
        if (path / "local").is_dir() and path != package and path not in out:
            out.append(path)
    return out


def with_local_searchpath(overrides: Sequence[str]) -> list[str]:
    """``overrides`` plus ``hydra.searchpath=[file://...]`` for :func:`local_config_dirs`.

    Left unchanged when there is no such directory or the user sets ``hydra.searchpath``.
    """
    overrides = list(overrides)
    dirs = local_config_dirs()
    if not dirs or any(o.lstrip("+~").startswith("hydra.searchpath") for o in overrides):
        return overrides
    paths = ",".join(f"'file://{d}'" for d in dirs)
    return overrides + [f"hydra.searchpath=[{paths}]"]


def local_options() -> list[str]:
    """Names of the site configs in every ``local/`` group searched (package and extra dirs)."""
    dirs = [d for d in [_package_conf_dir()] if d is not None] + local_config_dirs()
    return sorted({p.stem for d in dirs for p in (d / "local").glob("*.yaml")})


def _check_local_choice(overrides: Sequence[str]) -> None:
    """``local=<name>`` must name an existing site config (Hydra skips a missing optional one)."""
    for ov in overrides:
        key, sep, name = ov.partition("=")
        if sep and key.lstrip("+") == "local" and name not in ("null", "") and "," not in name:
            options = local_options()
            if name not in options:
                where = f"choose one of: {', '.join(options)}" if options else "there is no conf/local/ directory"
                raise ConfigError(f"local={name} is not an option ({where}); site configs live in conf/local/, "
                                  "see examples/local/README.md")


def compose(config_name: str = "system", overrides: Sequence[str] = (), return_hydra_config: bool = False) -> DictConfig:
    """Compose ``conf/<config_name>.yaml`` with Hydra overrides, validated.

    Same composition as the CLI (``po4ncpa <subcommand> overrides...``), site-local configs
    (``conf/local/``, :func:`local_config_dirs`) included. Raises :class:`ConfigError` with a
    one-line message on unknown options, wrong types, non-finite or out-of-range values.
    """
    _check_local_choice(overrides)
    overrides = with_local_searchpath(overrides)
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    try:
        with initialize_config_module(config_module=CONF_MODULE, version_base=HYDRA_VERSION_BASE):
            cfg = hydra_compose(config_name=config_name, overrides=list(overrides),
                                return_hydra_config=return_hydra_config)
    except Exception as exc:  # Hydra raises several types; all are user mistakes here.
        raise _translate_hydra_error(exc) from None
    finally:
        GlobalHydra.instance().clear()
    validate(cfg)
    return cfg


#: Top-level sections a resumed training may change: its budget and progress (train), where it
#: runs (device), the resume key itself and Hydra's settings.
RESUME_MAY_CHANGE = ("train", "device", "resume", "hydra")


def _flatten(node: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(node, dict):
        out: dict[str, Any] = {}
        for k, v in node.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: node}


def config_differences(saved: DictConfig, cfg: DictConfig) -> list[tuple[str, Any, Any]]:
    """``(key, saved value, new value)`` for every key outside :data:`RESUME_MAY_CHANGE` that differs."""
    absent = "<absent>"

    def flat(c: DictConfig) -> dict[str, Any]:
        c = OmegaConf.masked_copy(c, [k for k in c.keys() if k not in RESUME_MAY_CHANGE])
        return _flatten(OmegaConf.to_container(c, resolve=True))

    a, b = flat(saved), flat(cfg)
    return [(k, a.get(k, absent), b.get(k, absent)) for k in sorted(set(a) | set(b)) if a.get(k, absent) != b.get(k, absent)]


def other_run_message(run_dir: Path | str, diff: list[tuple[str, Any, Any]]) -> str:
    key, was, now = diff[0]
    more = f" (and {len(diff) - 1} more)" if len(diff) > 1 else ""
    return (f"{run_dir} holds a run trained with {key}={was!r}, not {now!r}{more}: resume it with its own config "
            f"(po4ncpa train resume={run_dir}) or train in another directory")


def to_yaml(cfg: DictConfig) -> str:
    """Resolved YAML text of a config (what runs record)."""
    return OmegaConf.to_yaml(cfg, resolve=True)

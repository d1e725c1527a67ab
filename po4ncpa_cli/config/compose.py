"""Composing the Hydra config tree exactly as the CLI does.

The YAML files under the top-level ``conf/`` directory are the single source of defaults and
documentation. They are shipped inside the wheel as the package ``po4ncpa_cli.conf`` so that an
installed console script finds them. :func:`compose` composes a config with Hydra's compose API,
site-local configs included, and validates it (:mod:`.checks`); Hydra's multi-line errors become
one-line :class:`ConfigError`.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Optional, Sequence

from omegaconf import DictConfig, OmegaConf

from ..errors import ConfigError, first_line
from .checks import validate

CONF_MODULE = "po4ncpa_cli.conf"
HYDRA_VERSION_BASE = "1.3"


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


def compose(config_name: str = "system", overrides: Sequence[str] = (), return_hydra_config: bool = False,
            extra_checks: Sequence = ()) -> DictConfig:
    """Compose ``conf/<config_name>.yaml`` with Hydra overrides, validated (with ``extra_checks``,
    a subcommand's own rows, beside the common ones: :func:`~.checks.validate`).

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
    validate(cfg, extra_checks)
    return cfg


#: A resolver call in an interpolation (``${oc.env:HOME}``, ``${now:%Y}``), not a plain ``${key}`` reference.
RESOLVER_CALL = re.compile(r"\$\{\s*[A-Za-z_][\w.]*\s*:")


def recorded_config(source) -> DictConfig:
    """A config recorded by a run, a checkpoint or an episode file (a YAML file's path, or YAML
    text), as data: in a value that calls a resolver (``${oc.env:...}``, ``${now:...}``, ...) every
    ``${`` becomes ``$ {``, inert text however often the config is copied and resolved, so reading
    a received config never reads the environment or the file system (the value then fails its
    type check, or stays text); plain ``${key}`` references still resolve. YAML errors propagate
    (the callers give one line)."""
    cfg = OmegaConf.load(source) if isinstance(source, Path) else OmegaConf.create(source)

    def inert(node):
        if isinstance(node, dict):
            return {k: inert(v) for k, v in node.items()}
        if isinstance(node, list):
            return [inert(v) for v in node]
        if isinstance(node, str) and RESOLVER_CALL.search(node):
            return node.replace("${", "$ {")
        return node

    return OmegaConf.create(inert(OmegaConf.to_container(cfg, resolve=False)))


def to_yaml(cfg: DictConfig) -> str:
    """Resolved YAML text of a config (what runs record)."""
    return OmegaConf.to_yaml(cfg, resolve=True)


def agent_config(name: str) -> DictConfig:
    """``conf/agent/<name>.yaml`` read as it is (for the baselines, plain files without a defaults
    list), without composing: usable inside a running Hydra job."""
    package = _package_conf_dir()
    path = None if package is None else package / "agent" / f"{name}.yaml"
    if path is None or not path.is_file():
        raise ConfigError(f"agent={name} is not an option: no conf/agent/{name}.yaml")
    return OmegaConf.load(path)

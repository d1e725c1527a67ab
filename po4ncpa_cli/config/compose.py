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
                return unknown_site_config(name, sorted(o for o in (options or []) if not o.startswith("_")))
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


#: Environment variable naming an extra config directory (every group searched, ``local/`` included).
LOCAL_CONF_ENV = "PO4NCPA_CONF_DIR"
#: The configs whose defaults list holds the ``local`` group (through ``system.yaml``); report and
#: analyze read files, not a system, and take no site config (tests/test_launchers.py checks this).
SITE_CONFIG_USERS = ("system", "train", "evaluate", "inspect", "estimator")
#: The header line Hydra reads as "these keys are global" (leading blank and comment lines allowed).
GLOBAL_PACKAGE = re.compile(r"\A(?:[ \t]*(?:#.*)?\n)*?[ \t]*#[ \t]*@package[ \t]+_global_[ \t]*(?:\n|\Z)")


def _package_conf_dir() -> Optional[Path]:
    try:
        from importlib.resources import files

        return Path(str(files(CONF_MODULE))).resolve()
    except Exception:  # pragma: no cover - a zipped or odd install
        return None


def _local_key(override: str) -> bool:
    return override.partition("=")[0].lstrip("+~") == "local"


def local_choice(overrides: Sequence[str]) -> Optional[str]:
    """The site config named on the command line (``local=<name>``), or None."""
    for ov in overrides:
        _, sep, name = ov.partition("=")
        if sep and _local_key(ov) and name.strip() not in ("null", "None", ""):
            return name.strip()
    return None


def _env_conf_dir() -> Optional[Path]:
    value = os.environ.get(LOCAL_CONF_ENV)
    return Path(value).expanduser().resolve() if value else None


def local_config_dirs(overrides: Sequence[str] = (), cwd: Optional[Path] = None) -> list[Path]:
    """Config directories beyond the package's own searched for the user's ``overrides`` (every
    group, ``local/`` included), absolute, in this order:

    * ``$PO4NCPA_CONF_DIR``, whenever it is set (the user asked for it);
    * ``<cwd>/conf``, only when ``overrides`` name a site config (``local=<name>``) and it has a
      ``local/`` folder: a folder the user did not make never changes a command by being the
      working directory.
    """
    cwd = Path.cwd() if cwd is None else Path(cwd)
    package = _package_conf_dir()
    env = _env_conf_dir()
    cwd_conf = (cwd / "conf").resolve()
    candidates = ([env] if env is not None and env.is_dir() else []) + \
        ([cwd_conf] if local_choice(overrides) and (cwd_conf / "local").is_dir() else [])
    out: list[Path] = []
    for path in candidates:
        if path != package and path not in out:
            out.append(path)
    return out


def site_search(config_name: str, overrides: Sequence[str]) -> tuple[list[Path], list[str]]:
    """``(directories, overrides to add)`` for the user's ``overrides`` of ``config_name``: the
    directories of :func:`local_config_dirs` as ``hydra.searchpath`` (unless the user sets it), and
    ``local=default`` when ``$PO4NCPA_CONF_DIR/local/default.yaml`` exists, the config takes site
    configs and none is named (``local=null`` names none): the one site config applied unnamed,
    because the user set the variable."""
    dirs = local_config_dirs(overrides)
    add = []
    env = _env_conf_dir()
    if (config_name in SITE_CONFIG_USERS and not any(_local_key(o) for o in overrides)
            and env is not None and (env / "local" / "default.yaml").is_file()):
        add.append("local=default")
    if dirs and not any(o.lstrip("+~").startswith("hydra.searchpath") for o in overrides):
        add.append("hydra.searchpath=[" + ",".join(f"'file://{d}'" for d in dirs) + "]")
    return dirs, add


def with_local_searchpath(config_name: str, overrides: Sequence[str]) -> list[str]:
    """``overrides`` plus what :func:`site_search` adds (what the CLI hands to Hydra)."""
    return list(overrides) + site_search(config_name, overrides)[1]


def _site_files(name: str, dirs: Sequence[Path]) -> list[Path]:
    """``local/<name>.yaml`` in the package's ``conf/`` and in ``dirs``, where it exists."""
    package = _package_conf_dir()
    roots = ([package] if package is not None else []) + list(dirs)
    return [d / "local" / f"{name}.yaml" for d in roots if (d / "local" / f"{name}.yaml").is_file()]


def local_options(dirs: Sequence[Path]) -> list[str]:
    """Names of the site configs in the package's ``conf/local/`` and in ``dirs``."""
    package = _package_conf_dir()
    roots = ([package] if package is not None else []) + list(dirs)
    return sorted({p.stem for d in roots for p in (d / "local").glob("*.yaml")})


def unknown_site_config(name: str, options: Sequence[str]) -> ConfigError:
    where = f"choose one of: {', '.join(options)}" if options else "there is no conf/local/ directory"
    return ConfigError(f"local={name} is not an option ({where}); site configs live in conf/local/, "
                       "see examples/local/README.md")


def unapplied_site_default(config_name: str, overrides: Sequence[str]) -> Optional[Path]:
    """A ``local/default.yaml`` (the package's, or the working directory's) that the command does
    not apply, because no site config is named and ``$PO4NCPA_CONF_DIR`` does not hold it; the CLI
    says so in one line. None otherwise."""
    if config_name not in SITE_CONFIG_USERS or local_choice(with_local_searchpath(config_name, overrides)):
        return None
    found = _site_files("default", local_config_dirs(["local=default"]))
    return found[0] if found else None


def refuse_yaml_aliases(text: str) -> None:
    """Raise ValueError if the YAML ``text`` uses an alias (``*name``): a received config is plain
    data, and aliases are how a few lines expand to gigabytes (a "billion laughs"). Read event by
    event, so the check itself costs the text's length; YAML syntax errors propagate."""
    import yaml

    for event in yaml.parse(text, Loader=yaml.SafeLoader):
        if isinstance(event, yaml.AliasEvent):
            raise ValueError(f"YAML alias *{event.anchor} refused: a received config is plain data, write the values out")


def _known_top_level() -> set[str]:
    """Top-level names of any subcommand's config: the package's config groups and the keys of
    its ``conf/*.yaml`` (a site default may set ``train.*``, which inspect does not have)."""
    import yaml

    package = _package_conf_dir()
    if package is None:  # pragma: no cover
        return set()
    names = {d.name for d in package.iterdir() if d.is_dir() and not d.name.startswith("_")}
    for path in package.glob("*.yaml"):
        names |= set(yaml.safe_load(path.read_text()) or {})
    return names


def _check_site_config(config_name: str, overrides: Sequence[str], dirs: Sequence[Path]) -> None:
    """The named site config (``local=<name>``) exists and is data this package reads: a mapping
    marked ``# @package _global_`` (else Hydra files it under ``local.`` where nothing reads it),
    without YAML aliases, whose keys (beside ``defaults`` and ``hydra``) are keys of the config
    (or of another subcommand's section). One-line :class:`ConfigError` naming the file otherwise."""
    import yaml

    name = local_choice(overrides)
    if name is None or "," in name:
        return
    if config_name not in SITE_CONFIG_USERS:
        raise ConfigError(f"local={name}: po4ncpa {config_name} takes no site config (it reads files, not a system)")
    files = _site_files(name, dirs)
    if not files:
        raise unknown_site_config(name, local_options(dirs))
    base = None
    for path in files:
        try:
            text = path.read_text()
            refuse_yaml_aliases(text)
            data = yaml.safe_load(text)
        except (OSError, UnicodeDecodeError, ValueError, yaml.YAMLError) as exc:
            raise ConfigError(f"{path}: unreadable site config ({first_line(exc)})") from None
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: a site config is a mapping of keys, not a {type(data).__name__}")
        if data and not GLOBAL_PACKAGE.match(text):
            raise ConfigError(f"{path}: a site config starts with the line '# @package _global_' (see "
                              "examples/local/README.md)")
        keys = leaf_paths({k: v for k, v in data.items() if k not in ("defaults", "hydra")})
        if keys and base is None:
            base = OmegaConf.to_container(_hydra_compose(config_name, [o for o in overrides if not _local_key(o)]),
                                          resolve=False)
            others = _known_top_level() - set(base)
        for key in keys:
            if key.split(".")[0] not in others and not _is_config_key(base, key):
                raise ConfigError(f"{path}: {key} is not a config key (check its spelling; `po4ncpa "
                                  "<subcommand> --cfg job` lists them)")


def leaf_paths(tree: dict, prefix: str = "") -> list[str]:
    """Dotted paths of the leaves of a nested mapping (lists and empty mappings are leaves)."""
    out = []
    for key, value in tree.items():
        path = f"{prefix}{key}"
        out += leaf_paths(value, path + ".") if isinstance(value, dict) and value else [path]
    return out


def _is_config_key(tree: dict, key: str) -> bool:
    """``key`` (dotted) names a node of the plain config ``tree``, or lies under an open (empty) section."""
    node = tree
    for part in key.split("."):
        if not isinstance(node, dict):
            return False
        if not node:
            return True
        if part not in node:
            return False
        node = node[part]
    return True


def close_key(key: str, cfg: DictConfig) -> Optional[str]:
    """The key of ``cfg`` a misspelt ``key`` most likely meant: one ending in ``.key`` (a section
    left out), else the closest dotted path (:func:`difflib.get_close_matches`, ratio >= 0.8); None."""
    import difflib

    paths = leaf_paths(OmegaConf.to_container(cfg, resolve=False))
    paths += sorted({p.rsplit(".", 1)[0] for p in paths if "." in p})
    suffix = [p for p in paths if p.endswith("." + key)]
    if len(suffix) == 1:
        return suffix[0]
    close = difflib.get_close_matches(key, paths, n=1, cutoff=0.8)
    return close[0] if close else None


def _with_suggestion(error: ConfigError, config_name: str, overrides: Sequence[str]) -> ConfigError:
    """``error`` with "did you mean <key>?" when it names a key that is not in the config and the
    config without that override has a close one."""
    m = re.match(r"(\S+) is not a config key \(", str(error))
    if not m:
        return error
    rest = [o for o in overrides if o.split("=", 1)[0].lstrip("+~") != m.group(1)]
    try:
        guess = close_key(m.group(1), _hydra_compose(config_name, rest))
    except ConfigError:
        return error
    return ConfigError(str(error).replace(" (check", f" (did you mean {guess}? check", 1)) if guess else error


def _hydra_compose(config_name: str, overrides: Sequence[str], return_hydra_config: bool = False) -> DictConfig:
    """Hydra's compose of ``conf/<config_name>.yaml`` with ``overrides`` as given (no site-config
    search, no checks); :class:`ConfigError` with one line for Hydra's errors."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    try:
        with initialize_config_module(config_module=CONF_MODULE, version_base=HYDRA_VERSION_BASE):
            return hydra_compose(config_name=config_name, overrides=list(overrides),
                                 return_hydra_config=return_hydra_config)
    except Exception as exc:  # Hydra raises several types; all are user mistakes here.
        error = _translate_hydra_error(exc)
    finally:
        GlobalHydra.instance().clear()
    raise _with_suggestion(error, config_name, overrides) from None


def compose(config_name: str = "system", overrides: Sequence[str] = (), return_hydra_config: bool = False,
            extra_checks: Sequence = ()) -> DictConfig:
    """Compose ``conf/<config_name>.yaml`` with Hydra overrides, validated (with ``extra_checks``,
    a subcommand's own rows, beside the common ones: :func:`~.checks.validate`).

    Same composition as the CLI (``po4ncpa <subcommand> overrides...``), site-local configs
    (``conf/local/``, :func:`local_config_dirs`) included. Raises :class:`ConfigError` with a
    one-line message on unknown options, wrong types, non-finite or out-of-range values.
    """
    dirs, add = site_search(config_name, overrides)
    overrides = list(overrides) + add
    _check_site_config(config_name, overrides, dirs)
    cfg = _hydra_compose(config_name, overrides, return_hydra_config)
    validate(cfg, extra_checks)
    return cfg


#: A resolver call in an interpolation (``${oc.env:HOME}``, ``${now:%Y}``), not a plain ``${key}`` reference.
RESOLVER_CALL = re.compile(r"\$\{\s*[A-Za-z_][\w.]*\s*:")


def recorded_config(source) -> DictConfig:
    """A config recorded by a run, a checkpoint or an episode file (a YAML file's path, or YAML
    text; or a summary's, a dict), as data: in a value that calls a resolver (``${oc.env:...}``, ``${now:...}``, ...) every
    ``${`` becomes ``$ {``, inert text however often the config is copied and resolved, so reading
    a received config never reads the environment or the file system (the value then fails its
    type check, or stays text); plain ``${key}`` references still resolve. YAML aliases are refused
    (:func:`refuse_yaml_aliases`). YAML errors propagate (the callers give one line)."""
    if isinstance(source, dict):  # JSON data (a summary's config): no aliases there
        cfg = OmegaConf.create(source)
    else:
        text = source.read_text() if isinstance(source, Path) else source
        refuse_yaml_aliases(text)
        cfg = OmegaConf.create(text)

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

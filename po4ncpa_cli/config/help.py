"""``po4ncpa <subcommand> --help``: the groups the subcommand reads and every key with its YAML comment.

The documentation of a key is the block of ``#`` comment lines right above it in the YAML file
that sets it (``conf/<subcommand>.yaml``, ``conf/system.yaml`` or the chosen file of a group),
read from the packaged configs; values are those of the composed default config.
"""

from __future__ import annotations

import re
import textwrap
from importlib import resources
from typing import Any

from omegaconf import OmegaConf

from .compose import CONF_MODULE, compose
from .sections import flatten

_KEY = re.compile(r"^(\s*)([A-Za-z_][\w]*):(.*)$")
#: Groups that only hold presets or site settings: listed, their keys not documented from them.
_PRESET_GROUPS = ("experiment", "local")


def yaml_key_docs(text: str, prefix: str = "") -> dict[str, str]:
    """``{dotted key: comment}`` for every key of a YAML text preceded by ``#`` lines (separator
    lines of dashes and Hydra's ``# @package`` directives left out)."""
    docs: dict[str, str] = {}
    stack: list[tuple[int, str]] = []
    comment: list[str] = []
    for line in text.splitlines():
        stripped = line.strip()
        if stripped.startswith("#"):
            body = stripped.lstrip("#").strip()
            if body.startswith("@") or not body.strip(" -") or re.fullmatch(r"-+.*-+", body):
                continue
            comment.append(body)
            continue
        match = _KEY.match(line)
        if not match:  # a blank line, or what the comment was about (a defaults-list item): not the next key's
            comment = []
            continue
        indent, key = len(match.group(1)), match.group(2)
        while stack and stack[-1][0] >= indent:
            stack.pop()
        path = ".".join([p for _, p in stack] + [key])
        stack.append((indent, key))
        if comment:
            docs[prefix + path] = " ".join(comment)
        comment = []
    return docs


def _conf_text(relative: str) -> str:
    try:
        return (resources.files(CONF_MODULE) / relative).read_text()
    except (FileNotFoundError, OSError):
        return ""


def _group_options(group: str) -> list[str]:
    folder = resources.files(CONF_MODULE) / group
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".yaml")) if folder.is_dir() else []


def help_text(subcommand: str, description: str) -> str:
    """The help of one subcommand (see the module docstring)."""
    cfg = compose(subcommand, return_hydra_config=True)
    choices = {k: v for k, v in OmegaConf.to_container(cfg.hydra.runtime.choices).items() if not k.startswith("hydra")}
    docs: dict[str, str] = {}
    files = [f"{subcommand}.yaml"] + (["system.yaml"] if subcommand not in ("report", "analyze") else [])
    for name in files:
        docs.update(yaml_key_docs(_conf_text(name)))
    for group, option in choices.items():
        if option is not None and group not in _PRESET_GROUPS:
            docs.update(yaml_key_docs(_conf_text(f"{group}/{option}.yaml"), prefix=f"{group.replace('/', '.')}."))
    values: dict[str, Any] = flatten(OmegaConf.to_container(OmegaConf.masked_copy(cfg, [k for k in cfg if k != "hydra"]),
                                                            resolve=False))
    lines = [f"usage: po4ncpa {subcommand} [group=option ...] [key=value ...] [-m] [--cfg job] [--hydra-help]", "",
             description, ""]
    if choices:
        lines += ["Config groups (group=option; * the default):"]
        for group, option in sorted(choices.items()):
            opts = [o + ("*" if o == option else "") for o in _group_options(group)]
            if not opts:  # site settings (local=<name>): files of the site, none in the package
                lines.append(f"  {group:<13} (site configs: conf/local/<name>.yaml, see examples/local/README.md)")
                continue
            lines.append(f"  {group:<13} {', '.join(opts)}" + ("   (none by default)" if option is None else ""))
        lines.append("")
    lines += ["Keys (key=value; the default, then what the YAML file says of it):"]
    width = 96
    for key, value in values.items():
        lines.append(f"  {key} = {_show(value)}")
        doc = docs.get(key)
        if doc:
            lines += textwrap.wrap(doc, width, initial_indent="      ", subsequent_indent="      ")
    lines += ["", "Hydra's own flags: po4ncpa " + subcommand + " --hydra-help"]
    return "\n".join(lines)


def _show(value: Any) -> str:
    """A value as it is written on the command line."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, list):
        return "[" + ",".join(_show(v) for v in value) + "]"
    return str(value)

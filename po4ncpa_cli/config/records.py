"""Typed records of the settings sections (an agent's, the evaluation's), and the range table each carries.

A settings record is a frozen dataclass of plain values (ints, floats, strings, tuples, nested
records; units in the field names or the docstring), built once from its config section by
:meth:`SettingsRecord.from_config`, so that the code that runs reads typed fields instead of
casting config values. Its defaults live in the YAML only: a record has none, and a section that
lacks a field is an error, except for the keys of :attr:`SettingsRecord.RECORDED_BEFORE` (keys
added after runs were first recorded, with the value that reproduces what those runs did: not a
default of a new run, whose composed config always holds the key).

Each record carries its section's range table, :attr:`SettingsRecord.RANGES`:
``{key: (test(value, cfg), what is allowed)}``, keys relative to the section (``network.hidden``),
tests given the value and the whole config; :meth:`SettingsRecord.checks` turns it into rows of
:func:`po4ncpa_cli.config.checks.validate` under the section's prefix.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, Callable, ClassVar, Optional, Union

from omegaconf import DictConfig, ListConfig, OmegaConf

from ..errors import ConfigError

#: A row of :func:`po4ncpa_cli.config.checks.validate`: ``(key, test(value, cfg), what is allowed)``.
Row = tuple[str, Callable[[Any, DictConfig], bool], str]


def _plain(value: Any) -> Any:
    """A config node as plain Python (dicts, lists), interpolations resolved."""
    if isinstance(value, (DictConfig, ListConfig)):
        return OmegaConf.to_container(value, resolve=True)
    return value


def _convert(tp: Any, value: Any, key: str) -> Any:
    """``value`` as the field type ``tp`` (an int given for a float becomes a float, a list a tuple)."""
    origin = typing.get_origin(tp)
    if origin is Union:
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return None if value is None else _convert(args[0], value, key)
    if dataclasses.is_dataclass(tp):
        return tp.from_config(value, key)
    if origin is tuple:
        (item,) = {a for a in typing.get_args(tp) if a is not Ellipsis}
        return tuple(_convert(item, v, key) for v in _plain(value))
    if tp in (float, int, str, bool):
        return tp(value)
    return _plain(value)  # Any, dict: plain data


class SettingsRecord:
    """Base of the settings records (frozen dataclasses); see the module docstring."""

    #: ``{key: (test(value, cfg), allowed)}``, the section's range checks, in the order they run.
    RANGES: ClassVar[dict[str, tuple[Callable[[Any, DictConfig], bool], str]]] = {}
    #: ``{key: value}``: what a config recorded before ``key`` existed did (module docstring).
    RECORDED_BEFORE: ClassVar[dict[str, Any]] = {}

    @classmethod
    def checks(cls, prefix: str, applies: Optional[Callable[[DictConfig], bool]] = None) -> list[Row]:
        """:attr:`RANGES` as rows of :func:`~po4ncpa_cli.config.checks.validate` under ``prefix``
        (``agent``), each skipped (passed) unless ``applies(cfg)``."""
        def when(test):
            return test if applies is None else (lambda v, c: not applies(c) or test(v, c))

        return [(f"{prefix}.{key}", when(test), allowed) for key, (test, allowed) in cls.RANGES.items()]

    @classmethod
    def from_config(cls, node: Any, where: str = "") -> Any:
        """The record of a config section ``node`` (a mapping; ``where``: its key, for the messages),
        every field converted to its type; keys beyond the fields are ignored (``name``)."""
        hints = typing.get_type_hints(cls)
        values = {}
        for f in dataclasses.fields(cls):
            key = f"{where}.{f.name}" if where else f.name
            if f.name in node:
                value = node[f.name]
            elif f.name in cls.RECORDED_BEFORE:
                value = cls.RECORDED_BEFORE[f.name]
            else:
                raise ConfigError(f"{key} is missing")
            values[f.name] = _convert(hints[f.name], value, key)
        return cls(**values)

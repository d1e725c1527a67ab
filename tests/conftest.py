"""Shared test helpers: configs are composed exactly as the CLI does, then shrunk by overrides."""

from __future__ import annotations

import functools

import pytest

from po4ncpa_cli.config import compose
from po4ncpa_cli.optics import OpticalSystem


@functools.lru_cache(maxsize=None)
def cached_optics(*overrides: str) -> OpticalSystem:
    """An OpticalSystem for ``overrides`` of the system config (built once per test session)."""
    return OpticalSystem.from_config(compose("system", overrides))


@pytest.fixture
def tmp_outputs(tmp_path, monkeypatch):
    """Run from a temporary directory so relative ``outputs/`` paths land there."""
    monkeypatch.chdir(tmp_path)
    return tmp_path

"""Project hygiene a user expects: one version, a licence file, a citation file, type information."""

from __future__ import annotations

from importlib.metadata import version
from pathlib import Path

import yaml

import po4ncpa_cli

REPO = Path(__file__).resolve().parents[1]


def test_the_version_is_written_once_and_the_citation_file_repeats_it():
    """pyproject.toml reads the version from the package (dynamic); the installed metadata and
    CITATION.cff carry the same one."""
    assert 'dynamic = ["version"]' in (REPO / "pyproject.toml").read_text()
    assert version("po4ncpa") == po4ncpa_cli.__version__
    citation = yaml.safe_load((REPO / "CITATION.cff").read_text())
    assert citation["version"] == po4ncpa_cli.__version__ and citation["license"] == "MIT"
    assert citation["preferred-citation"]["title"].startswith("Exploring reinforcement learning")


def test_licence_and_type_marker_are_there():
    assert (REPO / "LICENSE").read_text().startswith("MIT License")
    assert (Path(po4ncpa_cli.__file__).parent / "py.typed").is_file()


def test_the_changelog_has_a_section_for_the_current_version():
    headings = [line for line in (REPO / "CHANGELOG.md").read_text().splitlines() if line.startswith("## ")]
    assert headings and headings[0].startswith(f"## {po4ncpa_cli.__version__} ")

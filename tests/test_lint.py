"""The linter: ``ruff check`` (its configuration in pyproject.toml: pyflakes and pycodestyle at 120
columns) passes on the package, the tests and the examples."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINTED = ("po4ncpa_cli", "tests", "examples")


def _ruff(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ruff", *args], capture_output=True, text=True, cwd=cwd, timeout=120)


pytestmark = pytest.mark.skipif(importlib.util.find_spec("ruff") is None,
                                reason="ruff is not installed (pip install -e '.[dev]')")


def test_ruff_passes_on_the_package_tests_and_examples():
    res = _ruff("check", "--no-cache", "--output-format", "concise", *LINTED)
    assert res.returncode == 0, res.stdout + res.stderr


def test_ruff_uses_the_projects_rules(tmp_path):
    """The configuration is the one in pyproject.toml, and it catches what it should: a file with an
    unused import, a line of 121 columns and trailing whitespace fails; the same at 120 passes."""
    (tmp_path / "pyproject.toml").write_text((ROOT / "pyproject.toml").read_text())
    bad = tmp_path / "bad.py"
    bad.write_text("import os\n\nx = 1 \ny = '" + "a" * 115 + "'\n")
    res = _ruff("check", "--no-cache", "--output-format", "concise", "bad.py", cwd=tmp_path)
    assert res.returncode == 1
    assert {code for code in ("F401", "W291", "E501") if f" {code} " in res.stdout} == {"F401", "W291", "E501"}, \
        res.stdout
    bad.write_text("x = 1\ny = '" + "a" * 114 + "'\n")
    assert _ruff("check", "--no-cache", "bad.py", cwd=tmp_path).returncode == 0

"""The package's floors (docs/architecture.md): nothing imports what sits above it, and no module
but the console script and the Python API (``api``, beside it) imports the subcommands, at module
level or inside a function."""

from __future__ import annotations

import ast
from pathlib import Path

import po4ncpa_cli

PACKAGE = Path(po4ncpa_cli.__file__).parent
#: Floor of each top-level part of the package, lowest first (docs/architecture.md).
FLOORS = {
    "errors": 0,
    "config": 1, "devices": 1, "metrics": 1,
    "optics": 2,
    "ncpa": 3,
    "sim": 4,
    "agents": 5,
    "runner": 6, "io": 6,
    "evaluation": 7, "evaluation_settings": 7, "report": 7, "analysis": 7,
    "commands": 8,
    "tools": 9,
    "cli": 10, "api": 10,
}


def _part(module: str) -> str:
    """``po4ncpa_cli.optics.system`` -> ``optics``; the package itself -> ``""``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _imports(path: Path) -> list[tuple[str, int]]:
    """Absolute names of the package modules ``path`` imports (anywhere in it), with line numbers."""
    module = ".".join(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]
    package = package.removesuffix(".__init__")
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            names = [name] if node.module else [f"{name}.{a.name}" for a in node.names]
            out += [(n, node.lineno) for n in names if n.startswith("po4ncpa_cli")]
        elif isinstance(node, ast.Import):
            out += [(a.name, node.lineno) for a in node.names if a.name.startswith("po4ncpa_cli")]
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) == "import_module":
            out.append(("importlib", node.lineno))
    return out


def _modules():
    return sorted(p for p in PACKAGE.rglob("*.py") if "conf" not in p.relative_to(PACKAGE).parts)


def test_every_part_has_a_floor():
    parts = {_part(".".join(p.relative_to(PACKAGE.parent).with_suffix("").parts)) for p in _modules()}
    assert parts - {"", "__init__"} <= set(FLOORS), parts - set(FLOORS)


def test_nothing_imports_what_sits_above_it():
    wrong = []
    for path in _modules():
        here = _part(".".join(path.relative_to(PACKAGE.parent).with_suffix("").parts))
        if here in ("", "__init__"):  # po4ncpa_cli/__init__.py: make_env, the public entry of the API
            continue
        for name, line in _imports(path):
            if name == "importlib":
                wrong.append(f"{path.relative_to(PACKAGE)}:{line} imports through importlib")
                continue
            there = _part(name)
            if there and there != here and FLOORS[there] > FLOORS[here]:
                wrong.append(f"{path.relative_to(PACKAGE)}:{line} ({here}, floor {FLOORS[here]}) imports {name} "
                             f"(floor {FLOORS[there]})")
    assert not wrong, "\n".join(wrong)


def test_the_console_script_and_the_subcommands_are_imported_by_nobody_below():
    """Nobody imports the console script; the subcommands are imported by it, the API, the tools
    and each other only."""
    def wrong_import(here: str, name: str) -> bool:
        there = _part(name)
        return (there == "cli" and here != "cli") or \
            (there == "commands" and here not in ("cli", "api", "commands", "tools"))

    wrong = [f"{p.relative_to(PACKAGE)}:{line} imports {name}" for p in _modules() for name, line in _imports(p)
             if wrong_import(_part(".".join(p.relative_to(PACKAGE.parent).parts)), name)]
    assert not wrong, "\n".join(wrong)

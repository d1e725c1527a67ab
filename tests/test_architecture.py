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
    "sim": 4, "estimation": 4,
    "agents": 5,
    "runner": 6, "io": 6,
    "evaluation": 7, "evaluation_settings": 7, "report": 7, "analysis": 7,
    "commands": 8,
    "tools": 9,
    "cli": 10, "api": 10,
}


def _part(module: str) -> str:
    """``po4ncpa_cli.optics.system`` -> ``optics``; the package itself, or a name it defines
    (``from .. import __version__``), -> ``""``."""
    parts = module.split(".")
    if len(parts) < 2 or not ((PACKAGE / parts[1]).is_dir() or (PACKAGE / f"{parts[1]}.py").is_file()):
        return ""
    return parts[1]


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
    """Nobody imports the console script; the subcommands are imported by it, the API and the
    tools only (and by no other subcommand: :func:`test_no_subcommand_imports_another`)."""
    def wrong_import(here: str, name: str) -> bool:
        there = _part(name)
        return (there == "cli" and here != "cli") or \
            (there == "commands" and here not in ("cli", "api", "commands", "tools"))

    wrong = [f"{p.relative_to(PACKAGE)}:{line} imports {name}" for p in _modules() for name, line in _imports(p)
             if wrong_import(_part(".".join(p.relative_to(PACKAGE.parent).parts)), name)]
    assert not wrong, "\n".join(wrong)


def _module_name(path: Path) -> str:
    """``po4ncpa_cli/sim/env.py`` -> ``po4ncpa_cli.sim.env``; a package's ``__init__.py`` -> the package."""
    return ".".join(path.relative_to(PACKAGE.parent).with_suffix("").parts).removesuffix(".__init__")


def test_no_import_cycle():
    """No module imports, directly or through others, a module that imports it back (module-level
    and in-function imports alike, as parsed by :func:`_imports`; ``from package import name``
    counts as importing the package)."""
    modules = {_module_name(p): p for p in _modules()}

    def module_of(name: str) -> str:
        while name not in modules and "." in name:
            name = name.rsplit(".", 1)[0]
        return name if name in modules else ""

    graph = {m: sorted({module_of(n) for n, _ in _imports(p) if n != "importlib"} - {m, ""})
             for m, p in modules.items()}
    cycles, done = [], set()
    for start in sorted(graph):  # depth-first from every module; a path back to a module on it is a cycle
        stack, on_path = [(start, iter(graph[start]))], [start]
        while stack:
            node, children = stack[-1]
            child = next(children, None)
            if child is None:
                stack.pop()
                on_path.pop()
                done.add(node)
            elif child in on_path:
                cycles.append(" -> ".join(on_path[on_path.index(child):] + [child]))
            elif child not in done:
                stack.append((child, iter(graph[child])))
                on_path.append(child)
    assert not cycles, "\n".join(cycles)


#: Longest function (lines from ``def`` to its last line, docstring included).
MAX_FUNCTION_LINES = 80
#: Functions allowed over :data:`MAX_FUNCTION_LINES` for now (``"path/in/package.py:name"``), to be
#: shortened and removed from here; empty when none is.
LONG_FUNCTIONS_ALLOWED: set[str] = set()


def test_no_function_over_80_lines():
    long = {}
    for path in _modules():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    long[f"{path.relative_to(PACKAGE).as_posix()}:{node.name}"] = lines
    wrong = [f"{name} has {n} lines (at most {MAX_FUNCTION_LINES})" for name, n in sorted(long.items())
             if name not in LONG_FUNCTIONS_ALLOWED]
    assert not wrong, "\n".join(wrong)
    stale = sorted(LONG_FUNCTIONS_ALLOWED - set(long))
    assert not stale, f"no longer over {MAX_FUNCTION_LINES} lines, take off LONG_FUNCTIONS_ALLOWED: {stale}"


def test_no_subcommand_imports_another():
    """A subcommand (``commands/<name>.py``) imports no other subcommand: what two of them share
    lives on a floor below (``evaluation.py``, ``io/``, ...). The package itself (``commands/__init__.py``:
    ``subcommand_checks``, which the console script and the API call) imports no subcommand either,
    and may be imported by them."""
    wrong = []
    for path in sorted((PACKAGE / "commands").glob("*.py")):
        here = ".".join(path.relative_to(PACKAGE.parent).with_suffix("").parts).removesuffix(".__init__")
        for name, line in _imports(path):
            parts = name.split(".")
            if len(parts) > 2 and parts[1] == "commands" and ".".join(parts[:3]) != here:
                wrong.append(f"{path.relative_to(PACKAGE)}:{line} imports {name}")
    assert not wrong, "\n".join(wrong)

"""The layering of README.md's Architecture section, checked on the source: no private name
crosses a module, and the model, closed-loop and method layers never import the applications."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "scarajax"
SOURCES = sorted(p for p in PACKAGE.rglob("*.py"))
APPLICATIONS = {"pipeline", "cli", "references"}


def _module(path: Path) -> str:
    return ".".join(path.relative_to(PACKAGE.parent).with_suffix("").parts)


def _imports(path: Path):
    """(line, imported module, names) of every `from ... import ...` in the file, resolved."""
    tree = ast.parse(path.read_text())
    here = _module(path).split(".")
    if path.name != "__init__.py":
        here = here[:-1]
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[: len(here) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            yield node.lineno, mod, [a.name for a in node.names]


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_no_private_name_crosses_a_module(path):
    bad = []
    for line, mod, names in _imports(path):
        if not mod.startswith("scarajax"):
            continue
        for name in names:
            if name.startswith("_") and not name.startswith("__"):
                bad.append(f"line {line}: from {mod} import {name}")
    assert not bad, f"{path.name} imports private names of other modules: {bad}"


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(PACKAGE)))
def test_library_layers_do_not_import_the_applications(path):
    name = path.stem
    if name in APPLICATIONS or path.name == "__init__.py":
        pytest.skip("an application module or the package facade")
    bad = [
        f"line {line}: {mod}"
        for line, mod, _ in _imports(path)
        if mod.startswith("scarajax.") and mod.split(".")[1] in APPLICATIONS
    ]
    assert not bad, f"{path.name} (a library module) imports an application module: {bad}"


def test_the_checks_see_the_package():
    assert len(SOURCES) > 30 and any(p.name == "simulation.py" for p in SOURCES)

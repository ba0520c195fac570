"""The house rules the code keeps: imports point one way, and functions stay short."""

from __future__ import annotations

import ast

import pytest

from tests.helpers import ROOT

LAYERS = ("lfbl_data", "collectors", "learners", "analysis")
"""Each package may import the ones before it, never the ones after."""


def _modules(package: str):
    return sorted((ROOT / package).rglob("*.py"))


def _imported_packages(tree: ast.AST) -> set[str]:
    names = set()
    for node in ast.walk(tree):  # function-level imports count too
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names & set(LAYERS)


@pytest.mark.parametrize("package", LAYERS)
def test_imports_point_one_way(package):
    allowed = set(LAYERS[: LAYERS.index(package) + 1])
    wrong = {
        str(path.relative_to(ROOT)): sorted(found - allowed)
        for path in _modules(package)
        if (found := _imported_packages(ast.parse(path.read_text())) - allowed)
    }
    assert not wrong, f"{package} may import only {sorted(allowed)}: {wrong}"


def test_no_function_in_the_packages_is_over_sixty_lines():
    long = [
        f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({node.end_lineno - node.lineno + 1} lines)"
        for package in LAYERS
        for path in _modules(package)
        for node in ast.walk(ast.parse(path.read_text()))
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.end_lineno - node.lineno >= 60
    ]
    assert not long, long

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


COLLECTORS = ("plants", "control", "racing", "collection", "recorded")
"""collectors/ by concept, in its own order: each subpackage may import the ones before it."""


def _collectors_subpackages(tree: ast.AST) -> set[str]:
    names = set()
    for node in ast.walk(tree):
        found = [a.name for a in node.names] if isinstance(node, ast.Import) else []
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found = [node.module]
        names |= {n.split(".")[1] for n in found if n.startswith("collectors.") and n.count(".") >= 1}
    return names


def test_collectors_subpackages_point_one_way():
    top = {p.stem for p in (ROOT / "collectors").glob("*.py")} - {"__init__", "cli"}
    assert not top, f"collectors/ keeps only cli.py at its top; move {sorted(top)} into a subpackage"
    wrong = {}
    for sub in COLLECTORS:
        allowed = set(COLLECTORS[: COLLECTORS.index(sub) + 1])
        for path in sorted((ROOT / "collectors" / sub).rglob("*.py")):
            if found := _collectors_subpackages(ast.parse(path.read_text())) - allowed:
                wrong[str(path.relative_to(ROOT))] = sorted(found)
    assert not wrong, f"a collectors subpackage imports one after it in {COLLECTORS}: {wrong}"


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


MAX_MODULE_LINES = 500


def test_no_module_in_the_packages_is_over_five_hundred_lines():
    """A file that long holds two ideas: split it where they part."""
    long = {
        str(path.relative_to(ROOT)): n
        for package in LAYERS
        for path in _modules(package)
        if (n := len(path.read_text().splitlines())) > MAX_MODULE_LINES
    }
    assert not long, f"modules over {MAX_MODULE_LINES} lines: {long}"


def _imported_modules(tree: ast.AST, known: set[str]) -> set[str]:
    """The project modules a module imports (function-level imports too), by dotted name."""
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for alias in node.names:  # a submodule by name, else the module the name is in
                sub = f"{node.module}.{alias.name}"
                names.add(sub if sub in known else node.module)
    return names & known


def test_no_two_modules_import_each_other():
    """No import circle between modules (a lazy import hides one from Python, not from a reader)."""
    paths = {
        ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"): path
        for package in LAYERS
        for path in _modules(package)
    }
    graph = {
        name: _imported_modules(ast.parse(path.read_text()), set(paths)) - {name}
        for name, path in paths.items()
    }
    circles = sorted(
        {tuple(sorted((a, b))) for a, deps in graph.items() for b in deps if a in graph.get(b, set())}
    )
    assert not circles, circles

"""The package's module graph: no import cycle, no private name imported from another module, `__all__` everywhere,
and `vitas-hf --help` without the heavy optional imports."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "vitas_hf"


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


NOT_YET_LISTED = ("vitas_hf.backends", "vitas_hf.backbone")
"""Modules that another branch gives their `__all__` (to leave out once merged)."""
MODULES = {module_name(path): path for path in sorted(PACKAGE.rglob("*.py"))}


def imports_of(name: str, module_level_only: bool = False) -> list[tuple[str, list[str]]]:
    """
    `(module, names)` for each import statement of a package module, relative imports resolved; `names` are the
    names `from module import ...` takes. With `module_level_only`, only those run at import (not in functions).
    """
    path = MODULES[name]
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text())) if not module_level_only else module_level(path):
        if isinstance(node, ast.Import):
            found.extend((alias.name, []) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([node.module] if node.module else []))
            found.append((base, [alias.name for alias in node.names]))
    return found


def module_level(path: Path) -> list[ast.stmt]:
    """The statements run when the module is imported: its body, into `if` and `try` blocks, not into functions."""
    statements, pending = [], list(ast.parse(path.read_text()).body)
    while pending:
        node = pending.pop()
        statements.append(node)
        if isinstance(node, (ast.If, ast.Try)):
            pending.extend(node.body + node.orelse + getattr(node, "finalbody", []))
            pending.extend(statement for handler in getattr(node, "handlers", []) for statement in handler.body)
    return statements


def package_edges(name: str, module_level_only: bool = False) -> set[str]:
    """
    The package modules `name` imports at module level: `from package import submodule` counts the submodule only
    (the package's `__init__` is run first, but it is the parent, not a dependency), any other name the module.
    """
    edges = set()
    for module, names in imports_of(name, module_level_only):
        submodules = {f"{module}.{item}" for item in names if f"{module}.{item}" in MODULES}
        edges.update(submodules)
        if module in MODULES and (not names or len(submodules) < len(names)):
            edges.add(module)
    edges.discard(name)
    return edges


def find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle per strongly connected component of more than one module (Tarjan's algorithm)."""
    index, low, stack, on_stack, cycles = {}, {}, [], set(), []

    def connect(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for successor in sorted(graph[node]):
            if successor not in index:
                connect(successor)
                low[node] = min(low[node], low[successor])
            elif successor in on_stack:
                low[node] = min(low[node], index[successor])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            connect(node)
    return cycles


def test_the_cycle_finder_finds_a_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert find_cycles(graph) == [["a", "b", "c"]]
    assert find_cycles({"a": {"b"}, "b": set()}) == []


@pytest.mark.parametrize("module_level_only", [True, False], ids=["at-import", "with-imports-in-functions"])
def test_no_import_cycle_among_the_package_modules(module_level_only):
    """None when the modules are imported, and none hidden by an import inside a function either."""
    graph = {name: package_edges(name, module_level_only) for name in MODULES}
    assert "vitas_hf.commands.predict" in graph["vitas_hf.commands"]  # the walk sees relative imports
    assert find_cycles(graph) == []


def test_no_module_imports_a_private_name_from_another():
    private = [
        f"{name}: {module}.{item}"
        for name in MODULES
        for module, names in imports_of(name)
        for item in names
        if item.startswith("_") and module.startswith("vitas_hf")
    ]
    assert private == []


def test_every_module_says_its_public_names():
    missing = [
        name
        for name, path in MODULES.items()
        if "__all__" not in path.read_text() and path.name != "__main__.py" and not name.startswith(NOT_YET_LISTED)
    ]
    assert missing == []


@pytest.mark.slow  # starts a Python process per command
def test_help_imports_neither_datasets_nor_onnx_nor_gradio():
    """`vitas-hf --help` (and every command's parser) pays for no dataset, ONNX or Gradio import."""
    script = (
        "import sys\n"
        "from vitas_hf.cli import main\n"
        "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
        "for command in ('convert', 'predict', 'rectify', 'export', 'app'):\n"
        "    try:\n        main([command, '--help'])\n    except SystemExit:\n        pass\n"
        "print(sorted(name for name in ('datasets', 'onnx', 'onnxscript', 'onnxruntime', 'gradio') if name in sys.modules))\n"
    )
    run = subprocess.run(
        [sys.executable, "-c", script],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(PACKAGE.parent)},
        check=True,
    )
    assert run.stdout.splitlines()[-1] == "[]", run.stdout[-2000:]


def test_the_readme_layout_lists_every_module():
    """README.md's layout names each module of the package and of its subpackages (deeper folders by name)."""
    readme = (PACKAGE.parents[1] / "README.md").read_text()
    layout = readme[readme.index("## Layout") :].split("```")[1]
    unlisted = [
        str(path.relative_to(PACKAGE))
        for path in PACKAGE.rglob("*.py")
        if len(path.relative_to(PACKAGE).parts) <= 2 and path.name not in layout.split()
    ]
    folders = [path.name for path in PACKAGE.glob("*/*/") if path.is_dir() and path.name != "__pycache__"]
    unlisted += [f"{folder}/" for folder in folders if f"{folder}/" not in layout.split()]
    assert unlisted == []

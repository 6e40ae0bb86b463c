"""The package's layering, read from the source with ast: every import counts, at module level or
inside a function (a late import is still a dependency)."""

import ast
from pathlib import Path
from typing import Dict, List, Set

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "hift"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> Dict[str, Path]:
    return {_module_name(path): path for path in sorted(PACKAGE.rglob("*.py"))}


MODULES = _modules()


def _imported(module: str, path: Path) -> Set[str]:
    """The hift modules ``module`` imports anywhere in its file; ``from pkg import name`` counts as
    ``pkg.name`` where that is a module, else as ``pkg``."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")
                anchor = anchor[:len(anchor) - (node.level - 1)]
                base = ".".join(anchor + ([base] if base else []))
            for alias in node.names:
                found.add(f"{base}.{alias.name}" if f"{base}.{alias.name}" in MODULES else base)
    return {name for name in found if name in MODULES and name != module}


GRAPH: Dict[str, Set[str]] = {name: _imported(name, path) for name, path in MODULES.items()}


def _in_layer(module: str, layers) -> bool:
    return any(module == layer or module.startswith(layer + ".") for layer in layers)


def _offenders(importers, imported) -> List[str]:
    return sorted(f"{module} imports {target}" for module, targets in GRAPH.items() if _in_layer(module, importers)
                  for target in targets if _in_layer(target, imported))


def test_the_walk_sees_the_package():
    # a walk that found nothing would pass every rule below
    assert len(MODULES) > 50 and "hift.tracking.tracker" in MODULES
    assert "hift.tracking.backend" in GRAPH["hift.tracking.tracker"]
    assert "hift.deploy.backends" in GRAPH["hift.factory"]


@pytest.mark.parametrize("layer", ["hift.evaluation", "hift.tracking", "hift.training", "hift.models",
                                   "hift.data", "hift.io"])
def test_library_layers_do_not_import_the_cli(layer):
    assert _offenders([layer], ["hift.cli"]) == []


def test_tracking_and_models_import_neither_deploy_nor_the_factory():
    assert _offenders(["hift.tracking", "hift.models"], ["hift.deploy", "hift.factory"]) == []


def _cycles() -> List[List[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm)."""
    state = {"index": {}, "low": {}, "stack": [], "on_stack": set(), "components": []}
    for name in sorted(GRAPH):
        if name not in state["index"]:
            _visit(name, state)
    return sorted(state["components"])


def _visit(node: str, state: dict) -> None:
    index, low, stack, on_stack = state["index"], state["low"], state["stack"], state["on_stack"]
    index[node] = low[node] = len(index)
    stack.append(node)
    on_stack.add(node)
    for target in sorted(GRAPH[node]):
        if target not in index:
            _visit(target, state)
            low[node] = min(low[node], low[target])
        elif target in on_stack:
            low[node] = min(low[node], index[target])
    if low[node] != index[node]:
        return
    component = []
    while not component or component[-1] != node:
        component.append(stack.pop())
        on_stack.discard(component[-1])
    if len(component) > 1:
        state["components"].append(sorted(component))


def test_no_import_cycles_between_modules():
    assert _cycles() == []


def _code_strings(tree: ast.AST) -> List[str]:
    """The string constants of a module that are not docstrings (those describe; code uses the rest)."""
    docstrings = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant):
                docstrings.add(id(first.value))
    return [node.value for node in ast.walk(tree)
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docstrings]


def test_library_code_never_names_the_development_data_folder():
    # ../shared exists beside the development checkout, not on a user's machine: only tests and the
    # options a user passes may name it, so no default, constant or message of the package holds it
    offenders = [f"{name}: {text!r}" for name, path in MODULES.items()
                 for text in _code_strings(ast.parse(path.read_text(), str(path)))
                 if "../shared" in text or "shared/data" in text or "shared/peers" in text or "shared/reference" in text]
    assert not offenders, offenders
    # the check sees string constants at all
    assert any("HIFT_NANOTRACK_V3_DIR" in text for text in
               _code_strings(ast.parse(MODULES["hift.tracking.peer_files"].read_text())))

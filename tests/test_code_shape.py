"""The package stays in small rooms: no function over 60 lines, none nested more than 4 blocks
deep, no file over 600 lines (``src/``). ``ruff check`` (``pyproject.toml``, ``.ci/run``) adds
complexity, statement and branch counts; this test measures what ruff does not.

The Trainer, which grew to many methods once, is held tighter: each method under 40 lines and at
most 3 blocks deep.

A block is an ``if``/``for``/``while``/``with``/``try``/``match``; an ``elif`` is not a level. A
nested function is measured on its own (its blocks do not count for the function around it).
"""

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src"
MAX_FUNCTION_LINES = 60
MAX_DEPTH = 4
MAX_FILE_LINES = 600
BLOCKS = tuple(getattr(ast, name) for name in ("If", "For", "While", "With", "Try", "TryStar", "AsyncFor",
                                               "AsyncWith", "Match") if hasattr(ast, name))
FUNCTIONS = (ast.FunctionDef, ast.AsyncFunctionDef)


def block_depth(statements, level=0):
    """Deepest block nesting in ``statements`` (``elif`` at its ``if``'s level; nested functions
    and classes not entered)."""
    deepest = level
    for node in statements:
        if not isinstance(node, BLOCKS):
            continue
        children = [node.body, getattr(node, "finalbody", [])]
        children += [handler.body for handler in getattr(node, "handlers", [])]
        children += [case.body for case in getattr(node, "cases", [])]
        orelse = getattr(node, "orelse", [])
        if isinstance(node, ast.If) and len(orelse) == 1 and isinstance(orelse[0], ast.If):
            deepest = max(deepest, block_depth(orelse, level))  # elif: same level
        else:
            children.append(orelse)
        for body in children:
            deepest = max(deepest, block_depth(body, level + 1))
    return deepest


def source_files():
    files = sorted(SRC.rglob("*.py"))
    assert len(files) > 50
    return files


def functions_of(path):
    """(qualified name, line count, block depth) of every function and method in ``path``."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []

    def visit(node, prefix):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, FUNCTIONS):
                name = f"{prefix}{child.name}"
                found.append((name, child.end_lineno - child.lineno + 1, block_depth(child.body)))
                visit(child, f"{name}.")
            elif isinstance(child, ast.ClassDef):
                visit(child, f"{prefix}{child.name}.")
            else:
                visit(child, prefix)

    visit(tree, "")
    return found


def where(path, name):
    return f"{path.relative_to(SRC)}:{name}"


def test_depth_counts_nesting_and_not_elif():
    code = "def f():\n for a in b:\n  if a:\n   pass\n  elif c:\n   with d:\n    pass\n"
    assert block_depth(ast.parse(code).body[0].body) == 3
    nested = "def f():\n if a:\n  def g():\n   if b:\n    if c:\n     pass\n"
    assert [depth for _n, _l, depth in functions_of_text(nested)] == [1, 2]


def functions_of_text(code):
    """Like :func:`functions_of` on a code string (all functions, nested ones too)."""
    tree = ast.parse(code)
    return [(n.name, n.end_lineno - n.lineno + 1, block_depth(n.body)) for n in ast.walk(tree) if isinstance(n, FUNCTIONS)]


@pytest.mark.parametrize("limit, index, what", [(MAX_FUNCTION_LINES, 1, "lines"), (MAX_DEPTH, 2, "blocks deep")])
def test_no_function_is_long_or_deeply_nested(limit, index, what):
    offenders = [f"{where(path, found[0])} ({found[index]} {what})"
                 for path in source_files() for found in functions_of(path) if found[index] > limit]
    assert not offenders, f"functions over {limit} {what}: " + ", ".join(offenders)


def test_no_source_file_is_over_600_lines():
    long = [f"{path.relative_to(SRC)} ({n})" for path in source_files()
            if (n := len(path.read_text().splitlines())) > MAX_FILE_LINES]
    assert not long, "files over 600 lines: " + ", ".join(long)


def test_trainer_methods_are_short_and_shallow():
    from hift.training import loop

    path = Path(loop.__file__)
    methods = {name.split(".", 1)[1]: (lines, depth) for name, lines, depth in functions_of(path)
               if name.startswith("Trainer.") and name.count(".") == 1}
    assert {"__init__", "train", "resume", "train_step"} <= set(methods)
    long = {name: lines for name, (lines, _depth) in methods.items() if lines > 40}
    deep = {name: depth for name, (_lines, depth) in methods.items() if depth > 3}
    assert not long, f"Trainer methods over 40 lines: {long}"
    assert not deep, f"Trainer methods nested more than 3 deep: {deep}"

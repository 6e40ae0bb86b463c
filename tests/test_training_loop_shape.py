"""The Trainer is split by what it does: no method is long or deeply nested.

Each method of :class:`hift.training.loop.Trainer` stays under 40 lines with at most three
levels of nested blocks (``if``/``for``/``while``/``with``/``try``; an ``elif`` is not a level).
"""

import ast
import inspect
import textwrap

from hift.training import loop

BLOCKS = (ast.If, ast.For, ast.While, ast.With, ast.Try, ast.AsyncFor, ast.AsyncWith)


def _depth(statements, level=0):
    deepest = level
    for node in statements:
        if not isinstance(node, BLOCKS):
            continue
        children = [node.body, getattr(node, "finalbody", [])]
        children += [handler.body for handler in getattr(node, "handlers", [])]
        orelse = getattr(node, "orelse", [])
        if isinstance(node, ast.If) and len(orelse) == 1 and isinstance(orelse[0], ast.If):
            deepest = max(deepest, _depth(orelse, level))  # elif: same level
        else:
            children.append(orelse)
        for body in children:
            deepest = max(deepest, _depth(body, level + 1))
    return deepest


def _methods():
    tree = ast.parse(textwrap.dedent(inspect.getsource(loop.Trainer)))
    return [node for node in tree.body[0].body if isinstance(node, ast.FunctionDef)]


def test_depth_counts_nesting_and_not_elif():
    code = "def f():\n for a in b:\n  if a:\n   pass\n  elif c:\n   with d:\n    pass\n"
    assert _depth(ast.parse(code).body[0].body) == 3


def test_trainer_methods_are_short_and_shallow():
    methods = _methods()
    assert {"__init__", "train", "resume", "train_step"} <= {m.name for m in methods}
    long = {m.name: m.end_lineno - m.lineno + 1 for m in methods if m.end_lineno - m.lineno + 1 > 40}
    deep = {m.name: _depth(m.body) for m in methods if _depth(m.body) > 3}
    assert not long, f"Trainer methods over 40 lines: {long}"
    assert not deep, f"Trainer methods nested more than 3 deep: {deep}"

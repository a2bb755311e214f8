"""The shape the code keeps: no function longer than 80 lines anywhere in the tree.

ruff checks complexity (C90) and unused arguments; length is this test's, because a long
straight-line function is as hard to review as a branchy one.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FLOORS = ("contract", "dbc", "physics", "design", "firmware_sim", "simulation", "runtime", "cli")
MAX_FUNCTION_LINES = 80


def _functions(path: Path):
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            yield node.name, node.lineno, node.end_lineno - node.lineno + 1


def _sources():
    for folder in (*FLOORS, "benchmarks", "tools", "tests"):
        yield from sorted((ROOT / folder).rglob("*.py"))
    yield from sorted((ROOT / "dcmg").glob("*.py"))


def test_the_walk_sees_every_floor():
    seen = {p.relative_to(ROOT).parts[0] for p in _sources()}
    assert set(FLOORS) <= seen


def test_no_function_is_longer_than_80_lines():
    long = [
        f"{path.relative_to(ROOT)}:{line} {name} ({length} lines)"
        for path in _sources()
        for name, line, length in _functions(path)
        if length > MAX_FUNCTION_LINES
    ]
    assert not long, "functions over 80 lines:\n" + "\n".join(long)


def test_the_length_rule_catches_a_long_function(tmp_path):
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    path = tmp_path / "long.py"
    path.write_text(f"def long():\n{body}\n", encoding="utf-8")
    assert [length for _, _, length in _functions(path)] == [MAX_FUNCTION_LINES + 1]

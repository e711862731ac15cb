"""The code's shape stays readable: no function over ~80 lines, no class over ~250.

The limits are the restructure's (docs/design.md §1): a newcomer reads one function on one
screen and one class in one sitting. Jitted kernels count like any other function; a long
parser is split into its states. Only the package code is held to this; tests are not.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("dad_hil", "firmware_model")
MAX_FUNCTION_LINES = 80
MAX_CLASS_LINES = 250


def _sizes() -> list[tuple[str, str, int]]:
    """(kind, where, lines) of every function and class in the packages."""
    out: list[tuple[str, str, int]] = []
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
            for node in ast.walk(tree):
                if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                    kind = "class" if isinstance(node, ast.ClassDef) else "function"
                    lines = (node.end_lineno or node.lineno) - node.lineno + 1
                    where = f"{path.relative_to(ROOT)}:{node.lineno} {node.name}"
                    out.append((kind, where, lines))
    return out


def test_the_packages_have_code_to_measure() -> None:
    sizes = _sizes()
    assert sum(kind == "function" for kind, _, _ in sizes) > 100
    assert sum(kind == "class" for kind, _, _ in sizes) > 20


@pytest.mark.parametrize(("kind", "limit"), [("function", MAX_FUNCTION_LINES), ("class", MAX_CLASS_LINES)])
def test_no_function_or_class_is_over_its_limit(kind: str, limit: int) -> None:
    over = [f"{where} ({lines} lines)" for k, where, lines in _sizes() if k == kind and lines > limit]
    assert not over, f"{kind}s over {limit} lines:\n" + "\n".join(over)

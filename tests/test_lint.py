"""Guards that keep the code clean, run inside the test suite so that the CI's pytest
run enforces them: ruff's lint rules and formatting, and mypy's type check, with the
settings in pyproject.toml ([tool.ruff], [tool.mypy])."""

from __future__ import annotations

import ast
import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: Every directory of Python code in the repository.
CODE = ("src", "tests", "benchmarks", "examples")


def _run_tool(module: str, *args: str) -> subprocess.CompletedProcess[str]:
    """``python -m module args...`` in the repository root (where pyproject.toml is read),
    output captured; fails the test at once when the tool is not installed."""
    if importlib.util.find_spec(module) is None:
        pytest.fail(f"{module} is not installed; install the test extra: pip install -e '.[test]'")
    return subprocess.run([sys.executable, "-m", module, *args], cwd=ROOT, capture_output=True, text=True, timeout=300)


def _assert_clean(result: subprocess.CompletedProcess[str], what: str, fix: str) -> None:
    """Fail with the tool's own report unless it exited 0."""
    if result.returncode != 0:
        pytest.fail(f"{what} failed (exit {result.returncode}); {fix}\n{result.stdout}{result.stderr}", pytrace=False)


def test_ruff_finds_no_lint_errors():
    result = _run_tool("ruff", "check", "--no-cache", *CODE)
    _assert_clean(result, "ruff check", "`ruff check --fix` repairs some, the rest need a hand")


def test_code_is_formatted_by_ruff():
    result = _run_tool("ruff", "format", "--check", "--no-cache", *CODE)
    _assert_clean(result, "ruff format --check", "run `ruff format src tests benchmarks examples`")


def test_mypy_finds_no_type_errors():
    # the files to check and the strictness come from [tool.mypy] in pyproject.toml
    result = _run_tool("mypy")
    _assert_clean(result, "mypy", "fix the annotations or the code it points at")


def test_conftest_holds_only_fixtures():
    """Helpers that test modules import live in helpers.py: conftest.py is loaded by
    pytest, not imported, so every function defined in it must be a fixture."""
    tree = ast.parse((ROOT / "tests" / "conftest.py").read_text())

    def is_fixture(decorator: ast.expr) -> bool:
        target = decorator.func if isinstance(decorator, ast.Call) else decorator
        return isinstance(target, ast.Attribute) and target.attr == "fixture"

    functions = [node for node in tree.body if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)]
    not_fixtures = [f.name for f in functions if not any(is_fixture(d) for d in f.decorator_list)]
    assert functions and not not_fixtures, f"tests/conftest.py: not fixtures (move them to helpers.py): {not_fixtures}"

"""Every Python snippet of the README and of docs/*.md runs as written.

The snippets are collected and executed by mktestdocs (``check_md_file``): each
``python`` fenced block of a file in order, in one namespace per file (``memory=True``),
so that a snippet can use what an earlier one of the same page defined, as a reader
would. Each file runs in its own empty working directory (snippets write
``runs/...``). Blocks fenced as ``py`` are shown, not run (the examples page includes
a whole program that way; tests/test_examples.py runs it).
"""

from __future__ import annotations

from pathlib import Path

import pytest

mktestdocs = pytest.importorskip("mktestdocs", reason="pip install -e '.[test]' (mktestdocs runs the snippets)")

ROOT = Path(__file__).resolve().parents[1]
FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
WITH_SNIPPETS = [p for p in FILES if mktestdocs.grab_code_blocks(p.read_text(encoding="utf-8"), lang="python")]


def test_the_readme_has_snippets():
    assert ROOT / "README.md" in WITH_SNIPPETS


@pytest.mark.parametrize("path", WITH_SNIPPETS, ids=[str(p.relative_to(ROOT)) for p in WITH_SNIPPETS])
def test_snippets_run(path, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    mktestdocs.check_md_file(path, memory=True)

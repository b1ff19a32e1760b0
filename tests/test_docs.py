"""The documentation's references resolve.

* every ``docs/<file>.md`` (optionally ``#anchor``) cited in the docs, the sources,
  the configs, the benchmarks, the tests or the README names an existing page and,
  with an anchor, an existing heading of it;
* every ``pvrnn.<module>[.<name>...]`` cited in docs/*.md imports;
* every configuration key cited in docs/*.md (``model.…``, ``data.…``, ``train.…``,
  ``test.…``) is a field of :class:`pvrnn.config.ExperimentConfig`, and every
  ``KEY = VALUE`` written there is a value the config accepts;
* the docs never point at a file outside the repository ("SPEC");
* ``mkdocs build --strict`` succeeds (skipped when the ``docs`` extra is not installed).
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
import re
import subprocess
import sys
import typing
import unicodedata
from pathlib import Path

import pytest

from pvrnn.config import ConfigError, ExperimentConfig, with_overrides

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
PAGES = sorted(DOCS.glob("*.md"))

#: Where ``docs/…md`` references are looked for (this file's own examples excluded).
CITING = (
    [ROOT / "README.md", ROOT / "mkdocs.yml"]
    + sorted((ROOT / "src").rglob("*.py"))
    + sorted((ROOT / "configs").glob("*.toml"))
    + sorted((ROOT / "benchmarks").glob("*.py"))
    + [p for p in sorted((ROOT / "tests").glob("*.py")) if p.name != Path(__file__).name]
    + PAGES
)

DOC_REF = re.compile(r"docs/([\w./-]+?\.md)(?:#([\w-]+))?")
PAGE_LINK = re.compile(r"\]\(([\w./-]+?\.md)(?:#([\w-]+))?\)")
PY_NAME = re.compile(r"(?<![\w.])pvrnn(?:\.[A-Za-z_]\w*)+")
CONFIG_KEY = re.compile(r"`((?:model|data|train|test)(?:\.[A-Za-z_]\w*(?:\[\w+\])?)+)(?:\s*=\s*([^`]+))?`")
HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")
FENCE = re.compile(r"^\s*(```|~~~)")

#: Keys the docs describe ahead of their implementation: {key: why}. Each is skipped
#: with its reason until pvrnn.config defines it; remove the entry when it does.
PENDING_KEYS: dict[str, str] = {}


def _text(path: Path) -> str:
    return path.read_text(encoding="utf-8")


def _prose_lines(text: str):
    """Lines outside fenced code blocks."""
    fenced = False
    for line in text.splitlines():
        if FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            yield line


def slugify(text: str) -> str:
    """The anchor Python-Markdown's toc extension gives a heading (its default slugify)."""
    text = re.sub(r"[`*_]", "", text)
    text = unicodedata.normalize("NFKD", text).encode("ascii", "ignore").decode("ascii")
    text = re.sub(r"[^\w\s-]", "", text).strip().lower()
    return re.sub(r"[-\s]+", "-", text)


def anchors(page: Path) -> set[str]:
    out: set[str] = set()
    for line in _prose_lines(_text(page)):
        m = HEADING.match(line)
        if m:
            slug = base = slugify(m.group(2))
            n = 0
            while slug in out:
                n += 1
                slug = f"{base}_{n}"
            out.add(slug)
    return out


def test_docs_exist():
    assert {p.name for p in PAGES} >= {"index.md", "model.md", "semantics.md", "api.md"}


def test_doc_references_resolve():
    problems = []
    for path in CITING:
        if not path.is_file():
            continue
        text = _text(path)
        refs = [(m.group(1), m.group(2)) for m in DOC_REF.finditer(text)]
        if path.parent == DOCS:
            refs += [(m.group(1), m.group(2)) for m in PAGE_LINK.finditer(text)]
        for page, anchor in refs:
            target = DOCS / page
            where = path.relative_to(ROOT)
            if not target.is_file():
                problems.append(f"{where}: docs/{page} does not exist")
            elif anchor and anchor not in anchors(target):
                problems.append(f"{where}: docs/{page}#{anchor}: no such heading (have {sorted(anchors(target))})")
    assert not problems, "\n".join(problems)


def _resolve(name: str) -> object:
    parts = name.split(".")
    obj, i = None, len(parts)
    while i > 0:  # the longest importable module prefix
        try:
            obj = importlib.import_module(".".join(parts[:i]))
            break
        except ModuleNotFoundError:
            i -= 1
    assert obj is not None, f"{name}: no module"
    for j, attr in enumerate(parts[i:], start=i):
        if hasattr(obj, attr):
            obj = getattr(obj, attr)
        elif dataclasses.is_dataclass(obj) and attr in {f.name for f in dataclasses.fields(obj)}:
            obj = typing.get_type_hints(obj).get(attr, object)  # a field without a default
        else:
            raise AttributeError(f"{name}: {'.'.join(parts[:j])} has no attribute {attr!r}")
    return obj


def _cited_names() -> list[tuple[str, str]]:
    return sorted({(p.name, m.group(0)) for p in PAGES for m in PY_NAME.finditer(_text(p))})


def test_python_names_resolve():
    cited = _cited_names()
    assert len(cited) > 50, "the docs cite pvrnn's functions"
    problems = []
    for page, name in cited:
        try:
            _resolve(name)
        except (AttributeError, AssertionError) as err:
            problems.append(f"docs/{page}: {err}")
    assert not problems, "\n".join(problems)


def _field_type(cls: type, key: str) -> type:
    tp: typing.Any = cls
    for part in key.split("."):
        m = re.fullmatch(r"(\w+)(?:\[\w+\])?", part)
        assert m is not None, f"{key}: bad key part {part!r}"
        name, indexed = m.group(1), part.endswith("]")
        if not dataclasses.is_dataclass(tp) or name not in {f.name for f in dataclasses.fields(tp)}:
            raise KeyError(part)
        tp = typing.get_type_hints(tp)[name]
        if indexed:
            tp = typing.get_args(tp)[0]
    return tp


def _cited_keys() -> list[tuple[str, str, str | None]]:
    out = set()
    for p in PAGES:
        for line in _prose_lines(_text(p)):
            for m in CONFIG_KEY.finditer(line):
                out.add((p.name, m.group(1), m.group(2).strip() if m.group(2) else None))
    return sorted(out, key=lambda x: (x[0], x[1], x[2] or ""))


def _key_params():
    params = []
    for page, key, value in _cited_keys():
        marks = []
        if key in PENDING_KEYS:
            try:
                _field_type(ExperimentConfig, key)
            except KeyError:
                marks = [pytest.mark.skip(reason=f"{key}: {PENDING_KEYS[key]}")]
        params.append(pytest.param(page, key, value, marks=marks, id=f"{page}:{key}" + (f"={value}" if value else "")))
    return params


@pytest.mark.parametrize("page, key, value", _key_params())
def test_config_keys_resolve(page, key, value):
    try:
        _field_type(ExperimentConfig, key)
    except KeyError as err:
        pytest.fail(f"docs/{page}: {key}: pvrnn.config has no field {err}")
    if value is not None and "[" not in key:
        try:
            with_overrides(ExperimentConfig(), [f"{key}={value}"])
        except ConfigError as err:
            pytest.fail(f"docs/{page}: {key} = {value} is not accepted: {err}")


def test_docs_are_self_contained():
    """Code, help, configs, tests and pages cite the paper and docs/, never a file
    outside the repository."""
    for p in CITING:
        assert "SPEC" not in _text(p), f"{p.relative_to(ROOT)} points at SPEC, a file outside the repository"


def test_mkdocs_build_strict(tmp_path):
    missing = [
        m
        for m in ("mkdocs", "mkdocstrings", "mkdocstrings_handlers.python", "pymdownx")
        if importlib.util.find_spec(m.split(".")[0]) is None
        or (m == "mkdocstrings_handlers.python" and importlib.util.find_spec(m) is None)
    ]
    if missing:
        pytest.skip(f"documentation build not checked: {', '.join(missing)} not installed (pip install -e '.[docs]')")
    run = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(tmp_path / "site")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert run.returncode == 0, f"mkdocs build --strict failed:\n{run.stdout}\n{run.stderr}"
    assert (tmp_path / "site" / "model" / "index.html").is_file()

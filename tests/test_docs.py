"""The documentation's references resolve.

* every ``docs/<file>.md`` (optionally ``#anchor``) cited in the docs, the sources,
  the configs, the benchmarks, the tests or the README names an existing page and,
  with an anchor, an existing heading of it;
* every ``pvrnn.<module>[.<name>...]`` cited in docs/*.md imports;
* every configuration key cited in docs/*.md (``model.…``, ``data.…``, ``train.…``,
  ``test.…``) is a field of :class:`pvrnn.config.ExperimentConfig`, and every
  ``KEY = VALUE`` written there is a value the config accepts;
* the docs never point at a file outside the repository ("SPEC");
* ``mkdocs build --strict`` succeeds (skipped when the ``docs`` extra is not installed),
  with the getting-started notebook executed and its outputs on its page, one API page
  per module with typed, linked signatures, and no page loading anything from the
  network.

The built site is also opened in headless Chromium (driven as tests/test_report_html.py
does), served over HTTP from 127.0.0.1 with nothing else reachable that it asks for:
the model page's formulas are typeset (MathJax's output in place of the LaTeX) and a
wide one scrolls inside its box rather than widening the page, and the search box
finds a page.
"""

from __future__ import annotations

import dataclasses
import http.server
import importlib
import importlib.util
import json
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


SPHINX_ROLE = re.compile(r":(?:func|class|mod|meth|data|attr|exc|obj):`")


def _docstrings(path: Path):
    import ast

    for node in ast.walk(ast.parse(_text(path))):
        body = getattr(node, "body", None)
        for stmt in body if isinstance(body, list) else ():
            if (
                isinstance(stmt, ast.Expr)
                and isinstance(stmt.value, ast.Constant)
                and isinstance(stmt.value.value, str)
            ):
                yield stmt.lineno, stmt.value.value


def test_docstrings_use_links_not_sphinx_roles():
    """The API reference renders Markdown: a Sphinx role (``:func:`x```) shows as literal
    text. Cross-references are written ``[`x`][pvrnn.module.x]`` (mkdocstrings/autorefs)."""
    found = [
        f"{path.relative_to(ROOT)}:{line}: {SPHINX_ROLE.search(text).group(0)}"  # type: ignore[union-attr]
        for path in sorted((ROOT / "src").rglob("*.py"))
        for line, text in _docstrings(path)
        if SPHINX_ROLE.search(text)
    ]
    assert not found, "\n".join(found)


def test_docs_are_self_contained():
    """Code, help, configs, tests and pages cite the paper and docs/, never a file
    outside the repository."""
    for p in CITING:
        assert "SPEC" not in _text(p), f"{p.relative_to(ROOT)} points at SPEC, a file outside the repository"


#: The site's pages that the build must have written: one per docs page and per module.
API_MODULES = sorted(p.stem for p in (DOCS / "api").glob("*.md"))


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """The site, built once by ``mkdocs build --strict`` (the notebook executed)."""
    missing = [
        m
        for m in ("mkdocs", "mkdocstrings", "mkdocstrings_handlers.python", "pymdownx", "material", "mkdocs_jupyter")
        if importlib.util.find_spec(m.split(".")[0]) is None
        or (m == "mkdocstrings_handlers.python" and importlib.util.find_spec(m) is None)
    ]
    if missing:
        pytest.skip(f"documentation build not checked: {', '.join(missing)} not installed (pip install -e '.[docs]')")
    out = tmp_path_factory.mktemp("docs") / "site"
    run = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-d", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=900,  # the notebook learns and tests: about a minute on 2 cores, more on a busy machine
    )
    assert run.returncode == 0, f"mkdocs build --strict failed:\n{run.stdout}\n{run.stderr}"
    return out


def test_mkdocs_build_strict(site):
    assert (site / "model" / "index.html").is_file()
    for module in API_MODULES:
        page = (site / "api" / module / "index.html").read_text(encoding="utf-8")
        assert f"pvrnn.{module}" in page, f"api/{module}: no reference of pvrnn.{module}"
    assert len(API_MODULES) >= 25, "one API page per module"


def test_api_pages_link_and_show_types(site):
    page = (site / "api" / "config" / "index.html").read_text(encoding="utf-8")
    # the signature of load_config shows its types, and a type name links to its own entry
    assert "ExperimentConfig" in page and 'href="#pvrnn.config.ExperimentConfig"' in page
    assert "autorefs-internal" in page or 'class="autorefs' in page
    closed_loop = (site / "api" / "closed_loop" / "index.html").read_text(encoding="utf-8")
    assert 'id="pvrnn.closed_loop.step"' in closed_loop and 'id="pvrnn.closed_loop.network_start"' in closed_loop
    assert re.search(r"runs\s+eagerly", closed_loop), "the compiled step's entry warns of an eager loop"


def test_notebook_executed_with_its_outputs(site):
    page = (site / "getting-started" / "index.html").read_text(encoding="utf-8")
    assert "networks at epoch 300" in page, "the notebook's learning output is on the page"
    assert "data:image/png;base64," in page, "the notebook's figure is on the page"
    assert "Traceback" not in page


def test_site_needs_no_network(site):
    """No page loads a script, a style sheet or a font from elsewhere; MathJax is in the site."""
    external = re.compile(r"""<(?:script|link|img)\b[^>]*\b(?:src|href)=["'](?:https?:)?//[^"']+""")
    for page in site.rglob("*.html"):
        found = external.findall(page.read_text(encoding="utf-8"))
        assert not found, f"{page.relative_to(site)} loads {found[:3]}"
    assert (site / "assets" / "mathjax" / "MathJax.js").is_file()
    assert (site / "assets" / "mathjax" / "config" / "TeX-AMS-MML_HTMLorMML-full.js").is_file()


@pytest.fixture(scope="module")
def served(site):
    """The site over HTTP on 127.0.0.1 (the search index is fetched, which file:// forbids)."""
    import functools
    import threading

    handler = functools.partial(_QuietHandler, directory=str(site))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format, *args):  # noqa: A002 - the base class's name
        pass


#: Waits (up to 30 s) until MathJax has typeset the page; then its facts.
MATH_FACTS = r"""new Promise(resolve => {
  const started = Date.now();
  const facts = () => ({
    formulas: document.querySelectorAll('.arithmatex').length,
    typeset: document.querySelectorAll('.arithmatex .MathJax, .arithmatex .MathJax_Display').length,
    rawLeft: [...document.querySelectorAll('.arithmatex')].filter(e => /\\\(|\\\[/.test(e.textContent)).length,
    pageWidth: document.documentElement.scrollWidth,
    viewportWidth: window.innerWidth,
    wideScrolls: [...document.querySelectorAll('div.arithmatex')].some(e => e.scrollWidth > e.clientWidth
      && getComputedStyle(e).overflowX === 'auto'),
  });
  const poll = () => {
    const f = facts();
    const done = window.MathJax && MathJax.Hub && MathJax.Hub.queue && MathJax.Hub.queue.pending === 0
      && f.typeset > 0 && f.rawLeft === 0;
    if (done || Date.now() - started > 30000) resolve(f); else setTimeout(poll, 200);
  };
  poll();
})"""

#: Types a query into the search box and waits (up to 30 s) for results; their titles.
SEARCH = """(query => new Promise(resolve => {
  const input = document.querySelector('input[data-md-component=search-query]');
  const started = Date.now();
  const poll = () => {
    const items = [...document.querySelectorAll('.md-search-result__item')];
    if (items.length || Date.now() - started > 30000) {
      resolve(items.map(i => i.textContent.replace(/\\s+/g, ' ').trim().slice(0, 80)));
      return;
    }
    input.value = query;
    input.dispatchEvent(new Event('input', {bubbles: true}));
    input.dispatchEvent(new KeyboardEvent('keyup', {bubbles: true}));
    setTimeout(poll, 300);
  };
  input.focus();
  poll();
}))(%s)"""


def _evaluate(browser, session: str, expression: str):
    result = browser.call(
        "Runtime.evaluate", {"expression": expression, "awaitPromise": True, "returnByValue": True}, session, timeout=60
    )
    assert "exceptionDetails" not in result, result
    return result["result"]["value"]


def _open(browser, url: str, width: int) -> tuple[str, str, int]:
    from test_report_html import open_tab

    return open_tab(browser, url, width)


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    from test_report_html import INSTALL, DevToolsPipe, chromium_binary

    binary = chromium_binary()
    if binary is None:
        pytest.skip(f"chromium not found on PATH; to check the site in a real browser install it ({INSTALL})")
    root = tmp_path_factory.mktemp("chromium-docs")
    pipe = DevToolsPipe(binary, root / "profile", root / "chromium.log")
    try:
        yield pipe
    finally:
        pipe.close()


def test_docs_page_in_chromium_math_and_search(browser, served):
    from test_report_html import page_errors, requested_urls

    target, session, since = _open(browser, f"{served}/model/", width=1280)
    math = _evaluate(browser, session, MATH_FACTS)
    assert math["formulas"] > 20, math
    assert math["typeset"] >= math["formulas"] and math["rawLeft"] == 0, f"formulas left as LaTeX: {math}"
    assert math["pageWidth"] <= math["viewportWidth"], f"something widens the page: {math}"
    found = _evaluate(browser, session, SEARCH % json.dumps("free energy"))
    assert found, "the search box found nothing for 'free energy'"
    events = [e for e in browser.events[since:] if e.get("sessionId") == session]
    browser.call("Target.closeTarget", {"targetId": target})
    errors = page_errors(events)
    assert not errors, errors
    elsewhere = [u for u in requested_urls(events) if not u.startswith((served, "data:", "blob:"))]
    assert not elsewhere, f"the page asked the network for {elsewhere}"
    assert any("/assets/mathjax/" in u for u in requested_urls(events)), "MathJax came from the site"

    # on a phone, wide formulas scroll in their own box and nothing widens the page
    target, session, since = _open(browser, f"{served}/model/", width=390)
    phone = _evaluate(browser, session, MATH_FACTS)
    browser.call("Target.closeTarget", {"targetId": target})
    assert phone["typeset"] >= phone["formulas"] and phone["rawLeft"] == 0, phone
    assert phone["wideScrolls"] and phone["pageWidth"] <= phone["viewportWidth"], phone

"""``report.html`` as a page: its tables, figures and escaping, checked in a real browser.

The browser check opens the report of a small real run (2 networks, 20 epochs, the
test phase under the three executive-KL weightings, the animation included) in headless
Chromium and reads back what the page shows. Chromium is driven over the Chrome
DevTools protocol on a pipe (``--remote-debugging-pipe``): the browser reads
commands from its file descriptor 3 and writes replies and events to 4, each a JSON
message ended by a NUL byte. That needs no Python package and no network port, and
the events say everything a page does wrong: ``Runtime.exceptionThrown`` and
``Runtime.consoleAPICalled`` (type error) for scripts, ``Log.entryAdded`` (level
error) for what the browser itself reports (a resource that failed, a blocked
load), ``Network.requestWillBeSent`` for every resource the page asks for. After
the load event, ``Runtime.evaluate`` reads every image's ``naturalWidth`` (0 when it
did not decode) and every table's cells. The page is checked at a desktop width and
at a phone's width, where nothing may widen the page beyond the screen. A page made
to fail (a broken image, a script error) checks that the checks would see it.

Without Chromium the browser test skips, saying how to install it (Debian:
``apt-get update && apt-get install -y --no-install-recommends chromium``).
"""

from __future__ import annotations

import fcntl
import html.parser
import json
import os
import select
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from helpers import tiny_config
from pvrnn import pipeline
from pvrnn.report import WEIGHTING_NAMES, report_html
from pvrnn.summary import RunSummary

REPOSITORY = Path(__file__).resolve().parents[1]
INSTALL = "apt-get update && apt-get install -y --no-install-recommends chromium"


def chromium_binary() -> str | None:
    """The Chromium (or Chrome) on PATH, or None."""
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        if found := shutil.which(name):
            return found
    return None


#: Run as ``python -c ON_FDS_3_AND_4 R W BROWSER ARGS...``: moves fds R and W to 3 and 4
#: (dup2 leaves the copies inheritable) and executes the browser.
ON_FDS_3_AND_4 = (
    "import os, sys; r, w = int(sys.argv[1]), int(sys.argv[2]); os.dup2(r, 3); os.dup2(w, 4); "
    "os.close(r); os.close(w); os.execv(sys.argv[3], sys.argv[3:])"
)


class DevToolsPipe:
    """Headless Chromium, driven over the DevTools protocol on fds 3 (commands) and 4 (replies).

    :meth:`call` sends one command and returns its result; every event that
    arrives meanwhile is kept in :attr:`events` (oldest first) for the checks.
    """

    def __init__(self, binary: str, profile: Path, log: Path):
        to_browser_r, self._to_browser = os.pipe()
        self._from_browser, from_browser_w = os.pipe()
        # the browser's ends, lifted to fd 10 or above so that moving them to 3 and 4
        # can never overwrite one with the other (a pipe end may itself be 3 or 4)
        child_r = fcntl.fcntl(to_browser_r, fcntl.F_DUPFD_CLOEXEC, 10)
        child_w = fcntl.fcntl(from_browser_w, fcntl.F_DUPFD_CLOEXEC, 10)
        os.close(to_browser_r)
        os.close(from_browser_w)
        self._log = log.open("wb")
        args = [
            binary,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-dev-shm-usage",
            "--remote-debugging-pipe",
            f"--user-data-dir={profile}",
            "--no-first-run",
            "--no-default-browser-check",
            "--disable-extensions",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "about:blank",
        ]
        # A small Python trampoline puts the pipe ends on 3 and 4 and becomes the browser
        # (exec), instead of a preexec_fn, which would run Python between fork and exec
        # in this multithreaded (JAX) process. Its own process group lets a hung browser
        # and its helpers be ended together.
        self.process = subprocess.Popen(
            [sys.executable, "-I", "-S", "-c", ON_FDS_3_AND_4, str(child_r), str(child_w), *args],
            pass_fds=(child_r, child_w),
            start_new_session=True,
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=self._log,
        )
        os.close(child_r)
        os.close(child_w)
        self._buffer = b""
        self._next_id = 0
        self.events: list[dict] = []

    def _receive(self, deadline: float) -> dict:
        while b"\0" not in self._buffer:
            ready, _, _ = select.select([self._from_browser], [], [], max(0.0, deadline - time.monotonic()))
            if not ready:
                raise TimeoutError("no reply from Chromium in time")
            chunk = os.read(self._from_browser, 1 << 16)
            if not chunk:
                raise EOFError("Chromium closed its DevTools pipe")
            self._buffer += chunk
        message, self._buffer = self._buffer.split(b"\0", 1)
        return json.loads(message)

    def call(self, method: str, params: dict | None = None, session: str | None = None, timeout: float = 30) -> dict:
        self._next_id += 1
        command = {"id": self._next_id, "method": method, "params": params or {}}
        if session:
            command["sessionId"] = session
        os.write(self._to_browser, json.dumps(command).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while True:
            message = self._receive(deadline)
            if message.get("id") != self._next_id:
                self.events.append(message)
                continue
            if "error" in message:
                raise RuntimeError(f"{method}: {message['error']}")
            return message["result"]

    def wait_for(self, method: str, session: str, since: int, timeout: float = 60) -> dict:
        """The first event ``method`` of ``session`` at or after ``events[since]``."""
        deadline = time.monotonic() + timeout
        seen = since
        while True:
            for event in self.events[seen:]:
                if event.get("method") == method and event.get("sessionId") == session:
                    return event
            seen = len(self.events)
            self.events.append(self._receive(deadline))

    def close(self) -> None:
        try:
            self.call("Browser.close", timeout=10)
            self.process.wait(timeout=10)
        except (OSError, EOFError, TimeoutError, RuntimeError, subprocess.TimeoutExpired):
            if self.process.poll() is None:
                os.killpg(self.process.pid, signal.SIGKILL)
                self.process.wait(timeout=10)
        finally:
            os.close(self._to_browser)
            os.close(self._from_browser)
            self._log.close()


#: Read back in the page after it loaded: the images, the tables, the width.
PAGE_FACTS = """(() => {
  const text = el => el ? el.textContent.replace(/\\s+/g, ' ').trim() : '';
  const place = el => ({section: el.closest('section')?.id ?? '', figure: el.closest('figure')?.id ?? ''});
  return {
    title: document.title,
    scripts: document.scripts.length,
    pageWidth: document.documentElement.scrollWidth,
    viewportWidth: window.innerWidth,
    images: [...document.images].map(img => ({...place(img), alt: img.alt, complete: img.complete,
      naturalWidth: img.naturalWidth, shownWidth: img.getBoundingClientRect().width})),
    tables: [...document.querySelectorAll('table')].map(t => ({...place(t),
      caption: text(t.closest('figure')?.querySelector('figcaption')),
      headers: [...t.tHead.rows[0].cells].map(text),
      rows: [...t.tBodies[0].rows].map(r => [...r.cells].map(text))})),
    sections: [...document.querySelectorAll('section > h2')].map(h => h.parentElement.id),
  };
})()"""


def open_tab(browser: DevToolsPipe, url: str, width: int, mobile: bool = False) -> tuple[str, str, int]:
    """Load ``url`` in a new tab ``width`` CSS pixels wide and wait for its load event;
    returns the tab's target and session ids and the index of its first event."""
    since = len(browser.events)
    target = browser.call("Target.createTarget", {"url": "about:blank"})["targetId"]
    session = browser.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
    for domain in ("Page", "Runtime", "Log", "Network"):
        browser.call(f"{domain}.enable", session=session)
    browser.call(
        "Emulation.setDeviceMetricsOverride",
        {"width": width, "height": 900, "deviceScaleFactor": 1, "mobile": mobile},
        session=session,
    )
    navigated = browser.call("Page.navigate", {"url": url}, session=session)
    assert "errorText" not in navigated, navigated
    browser.wait_for("Page.loadEventFired", session, since)
    return target, session, since


def open_page(browser: DevToolsPipe, url: str, width: int, mobile: bool = False) -> tuple[dict, list[dict]]:
    """Load ``url`` in a new tab ``width`` CSS pixels wide; returns the page's facts
    (:data:`PAGE_FACTS`) and every event of the tab, from its first command to its load."""
    target, session, since = open_tab(browser, url, width, mobile)
    result = browser.call("Runtime.evaluate", {"expression": PAGE_FACTS, "returnByValue": True}, session=session)
    assert "exceptionDetails" not in result, result
    events = [e for e in browser.events[since:] if e.get("sessionId") == session]
    browser.call("Target.closeTarget", {"targetId": target})
    return result["result"]["value"], events


def page_errors(events: list[dict]) -> list[str]:
    """What the page or the browser reported as an error while loading."""
    out = []
    for e in events:
        method, params = e.get("method"), e.get("params", {})
        if method == "Runtime.exceptionThrown":
            out.append("exception: " + params["exceptionDetails"].get("exception", {}).get("description", str(params)))
        elif method == "Runtime.consoleAPICalled" and params.get("type") in ("error", "assert"):
            out.append("console: " + " ".join(str(a.get("value", a.get("description", ""))) for a in params["args"]))
        elif method == "Log.entryAdded" and params["entry"]["level"] == "error":
            out.append(f"log ({params['entry']['source']}): {params['entry']['text']}")
        elif method == "Network.loadingFailed":
            out.append(f"load failed: {params.get('errorText')}")
    return out


def requested_urls(events: list[dict]) -> list[str]:
    return [e["params"]["request"]["url"] for e in events if e.get("method") == "Network.requestWillBeSent"]


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    """A small real run directory with its report (learning, the three weightings, the animation)."""
    run_dir = tmp_path_factory.mktemp("report") / "run <&'\">"  # a name the page must escape
    pipeline.reproduce(tiny_config(networks=2, epochs=20), run_dir, progress=False, animation=True)
    return run_dir


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    binary = chromium_binary()
    if binary is None:
        pytest.skip(f"chromium not found on PATH; to check report.html in a real browser install it ({INSTALL})")
    root = tmp_path_factory.mktemp("chromium")
    pipe = DevToolsPipe(binary, root / "profile", root / "chromium.log")
    try:
        yield pipe
    finally:
        pipe.close()


def expected_rows(summary: dict) -> dict[str, list[str]]:
    """The report's table rows as the test formats them from ``summary.json`` (row header → cells)."""
    rows = {}
    for name, s in summary["test"]["tests"].items():
        rows[name] = [
            name,
            f"{s['mean_a']:.4f} ± {s['sd_a']:.4f}",
            f"{s['mean_b']:.4f} ± {s['sd_b']:.4f}",
            f"{s['t']:.2f}",
            str(s["df"]),
            f"{s['p']:.3g}",
            f"{s['cohen_dz']:.2f}",
        ]
    for label, w in (
        ("once per window", summary["weightings"]["once"]),
        ("at every window step", summary["weightings"]["every_step"]),
        (WEIGHTING_NAMES["published"], summary["weightings"]["published"]),
    ):
        r, g = w["response"], w["sigma"]
        rows[label] = [
            label,
            f"{r['self']:.4f} / {r['external']:.4f}",
            f"t({r['df']}) = {r['t']:.2f}, p = {r['p']:.3g}",
            f"{g['self']:.4f} / {g['external']:.4f}",
            f"t({g['df']}) = {g['t']:.2f}, p = {g['p']:.3g}",
            f"{w['executive_flips']} of {w['networks'] * w['trials']} trials",
        ]
    for area, v in summary["learning"]["areas"].items():
        rows[f"learning {area}"] = [
            area,
            f"{v['response']['self']:.4f}",
            f"{v['response']['external']:.4f}",
            f"{v['sigma']['self']:.4f}",
            f"{v['sigma']['external']:.4f}",
        ]
    return rows


def table_in(facts: dict, section: str, header: str) -> dict:
    """The one table of ``section`` whose first column is headed ``header``."""
    found = [t for t in facts["tables"] if t["section"] == section and t["headers"][0] == header]
    assert len(found) == 1, (section, header, [(t["section"], t["headers"]) for t in facts["tables"]])
    return found[0]


def test_report_page_in_chromium(browser, run, tmp_path):
    summary = json.loads((run / "summary.json").read_text())
    report = run / "report.html"
    facts, events = open_page(browser, report.as_uri(), width=1280)

    assert page_errors(events) == []
    assert facts["scripts"] == 0
    # self-contained: the page itself is the only file, everything else is a data: URI
    urls = requested_urls(events)
    assert urls and urls[0].startswith("file://") and urls[0].endswith("/report.html")
    assert all(u.startswith("data:") for u in urls[1:]), [u[:80] for u in urls]

    # every figure loaded, has alt text, and stands in the section of the table it illustrates
    images = {img["figure"]: img for img in facts["images"]}
    assert len(images) == len(facts["images"]) == 8
    for img in facts["images"]:
        assert img["complete"] and img["naturalWidth"] > 0 and 0 < img["shownWidth"] <= 1280, img
        assert len(img["alt"]) > 20, img
    sections = {name: img["section"] for name, img in images.items()}
    assert sections == {
        "fig2_trial": "test-phase",
        "fig3_free_energy": "test-phase",
        "fig4ab_boxplots": "test-phase",
        "video_s1": "test-phase",
        "fig4cd_development": "learning",
        "figS3ab_association": "learning",
        "figS3c_executive": "learning",
        "figS8_learning": "learning",
    }
    assert facts["sections"] == [
        "test-phase",
        "executive-kl",
        "learning",
        "per-network",
        "stages",
        "configuration",
        "versions",
    ]

    # the tables show summary.json's numbers, in the same form as report.md
    expected = expected_rows(summary)
    tests = table_in(facts, "test-phase", "measure")
    assert tests["headers"] == [
        "measure",
        "self (mean ± sd)",
        "external (mean ± sd)",
        "t",
        "df",
        "p",
        "Cohen d_z",
        "paper",
    ]
    assert [row[:7] for row in tests["rows"]] == [expected["posterior response"], expected["prior sigma"]]
    assert tests["rows"][0][7] == "t(9) = -3.38, p = 0.0082"  # the paper's, beside ours
    assert "Paired two-tailed t-tests" in tests["caption"]
    weightings = table_in(facts, "executive-kl", "executive KL counted")
    assert weightings["rows"] == [
        expected["once per window"],
        expected["at every window step"],
        expected[WEIGHTING_NAMES["published"]],
    ]
    learning = table_in(facts, "learning", "area")
    assert [row[:5] for row in learning["rows"]] == [expected[f"learning {a}"] for a in summary["learning"]["areas"]]
    areas = table_in(facts, "test-phase", "area")
    assert [row[0] for row in areas["rows"]] == ["association", "proprioception", "exteroception"]
    stages = table_in(facts, "stages", "stage")
    assert {row[0] for row in stages["rows"]} >= {"data", "learn", "test", "test_every_step"}
    md = (run / "report.md").read_text()
    for row in [*tests["rows"], *weightings["rows"], *learning["rows"], *areas["rows"]]:
        assert "| " + " | ".join(row) + " |" in md, row
    assert facts["title"] == f"pvrnn report: {run.name}"

    # a phone's width: the page does not widen beyond the screen (wide tables scroll in their box)
    narrow, events = open_page(browser, report.as_uri(), width=360, mobile=True)
    assert page_errors(events) == []
    # (a phone's viewport widens to content that does not fit: innerWidth would grow too)
    assert narrow["viewportWidth"] == 360 and narrow["pageWidth"] <= 360
    assert all(0 < img["shownWidth"] <= 360 for img in narrow["images"])

    # the checks see a broken page: an image that does not decode, a script error, a missing file
    bad = tmp_path / "broken.html"
    bad.write_text(
        '<!doctype html><title>broken</title><img alt="x" src="data:image/png;base64,AAAA">'
        '<img alt="y" src="missing.png"><script>console.error("boom"); notDefined();</script>'
    )
    facts, events = open_page(browser, bad.as_uri(), width=800)
    assert [img["naturalWidth"] for img in facts["images"]] == [0, 0]
    errors = page_errors(events)
    assert any("boom" in e for e in errors) and any("notDefined" in e for e in errors), errors
    assert any("load failed" in e or "missing.png" in e for e in errors), errors
    assert not all(u.startswith("data:") for u in requested_urls(events)[1:])


class _Markup(html.parser.HTMLParser):
    """Collects start tags with their attributes and all text of a document."""

    def __init__(self):
        super().__init__()
        self.tags: list[tuple[str, dict]] = []
        self.text: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))

    def handle_data(self, data):
        self.text.append(data)


def parse(page: str) -> _Markup:
    markup = _Markup()
    markup.feed(page)
    return markup


def test_report_page_escapes_and_needs_nothing_else(run):
    page = (run / "report.html").read_text()
    markup = parse(page)
    tags = [t for t, _ in markup.tags]
    assert "script" not in tags and "link" not in tags and "pre" not in tags
    assert tags.count("table") == 6 and tags.count("img") == 8  # the sixth: per network
    # every image is embedded, every link stays in the page
    assert all(
        a["src"].startswith(("data:image/png;base64,", "data:image/gif;base64,")) for t, a in markup.tags if t == "img"
    )
    assert all(a["href"].startswith("#") for t, a in markup.tags if t == "a")
    # the run directory's name <&'"> is shown as text, never as markup
    assert str(run) in "".join(markup.text) and "run <&'\">" not in page

    # text from the run's config is escaped wherever it lands
    summary = RunSummary.from_dict(json.loads((run / "summary.json").read_text()))
    summary.config["model"]["association"]["name"] = "<script>alert(1)</script>"
    summary.stages["<b>stage</b>"] = {"seconds": 1.0}
    hostile = report_html(summary, {}, run)
    assert "<script" not in hostile and "<b>" not in hostile
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in hostile and "&lt;b&gt;stage&lt;/b&gt;" in hostile
    texts = "".join(parse(hostile).text)
    assert "<script>alert(1)</script>" in texts and "<b>stage</b>" in texts


def test_report_page_without_test_phase_or_figures(run):
    """A run with learning only: no test sections, no empty figure boxes, the contents list only what is there."""
    summary = RunSummary.from_dict(json.loads((run / "summary.json").read_text()))
    summary.test, summary.weightings, summary.stages = None, {}, {}
    page = report_html(summary, {}, run)
    ids = [a.get("id") for t, a in parse(page).tags if t == "section"]
    assert ids == ["learning", "per-network", "configuration", "versions"]
    assert [a["href"] for t, a in parse(page).tags if t == "a"] == [
        "#learning",
        "#per-network",
        "#configuration",
        "#versions",
    ]
    assert "<img" not in page and 'class="figures"' not in page


@pytest.mark.parametrize("result", ["fast-published", "paper-published"])
def test_report_markdown_unchanged_for_the_published_run(result):
    """report.md's text is the same as the committed result's (docs/results/<result>)."""
    published = REPOSITORY / "docs" / "results" / result
    summary = RunSummary.from_dict(json.loads((published / "summary.json").read_text()))
    committed = (published / "report.md").read_text()
    assert committed.startswith(summary.to_markdown() + "\n## Figures\n")


def test_a_real_run_ranks_its_switches_against_its_executive(run):
    """``pvrnn reproduce`` writes each weighting's switch correlation into summary.json and,
    with two networks, says in report.md and report.html that there is none."""
    summary = json.loads((run / "summary.json").read_text())
    correlations = summary["switch_correlations"]
    assert set(correlations) == {"once", "every_step", "published"}
    for c in correlations.values():
        assert c["distance"]["n"] == 2 and c["sigma"]["n"] == 2  # the history records the executive's σ
    sentence = "Switches (once) vs the executive at the end of learning: no rank correlation with 2 networks"
    assert sentence in (run / "report.md").read_text() and sentence in (run / "report.html").read_text()

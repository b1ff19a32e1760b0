"""The sweep report: figures, tables and verdicts of a sweep directory (Idei et al. 2022, Fig. S4–S9).

Everything is read from ``OUT/sweep.json`` ([`pvrnn.sweep.state`][pvrnn.sweep.state]) and the run
directories, so ``pvrnn sweep-report OUT`` redraws it at any time, also while
settings still run. [`write_sweep_report`][pvrnn.sweep.report.write_sweep_report] writes

* ``OUT/figures/<name>.png`` (and ``.svg``): every figure of the sweep file, drawn by
  its kind in ``pvrnn.sweep.figures.KINDS``;
* ``OUT/sweep_report.md`` and ``OUT/sweep_report.html`` (self-contained, rendered
  through [`pvrnn.report_page`][pvrnn.report_page]): the verdict table ([`pvrnn.sweep.verdict`][pvrnn.sweep.verdict]),
  every setting's test-phase statistics (the paired t-tests of its ``summary.json``, read as a typed
  [`RunSummary`][pvrnn.summary.RunSummary] by [`read_summary`][pvrnn.summary.read_summary])
  with a link to its own report, and the figures;
* ``OUT/sweep_summary.json``: the verdicts and the settings' rows as data.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from .. import figures as run_figures
from .. import report_page as page
from ..errors import CheckpointError, ConfigError
from ..files import write_text
from ..summary import LearningSummary, RunSummary, SummaryError, TestSummary, read_summary
from .figures import KINDS
from .measures import SettingData, setting_data
from .state import read_state
from .verdict import Comparison, Finding, Verdict, applicable_findings, judge

__all__ = ["SettingStatus", "setting_statuses", "draw_sweep_figures", "verdicts", "write_sweep_report"]


class SettingStatus:
    """What the report knows of one setting: its state entry, learning data, typed run summary
    (``summary.json``; None with ``summary_problem`` saying why when it is broken) and why data may be missing."""

    def __init__(self, out: Path, name: str, entry: dict | None, listed: bool = False):
        self.name, self.entry, self.present = name, entry or {}, entry is not None
        self.listed = listed  # named by the sweep file, whether or not a run (--only) chose it yet
        self.run = out / name
        self.status = str(self.entry.get("status", "pending")) if self.present else self._absent_text
        self.missing_dir = self.present and self.status == "done" and not self.run.is_dir()
        readable = self.present and not self.missing_dir
        self.data: SettingData | None = setting_data(self.run) if readable else None
        self.summary, self.summary_problem = _read_summary(self.run) if readable else (None, "")

    @property
    def why_missing(self) -> str:
        """What to draw or say where this setting has no data."""
        if self.missing_dir:
            return "directory missing"
        if not self.present:
            return self._absent_text
        # any state but pending or done says more than "no data yet": failed, running, interrupted
        return "no data yet" if self.status in ("pending", "done") else self.status

    @property
    def finished_data(self) -> SettingData | None:
        """The learning data of a finished setting, for verdicts: a running one's history
        stops at its last checkpoint, an epoch the other settings have passed."""
        return self.data if self.status == "done" else None

    @property
    def _absent_text(self) -> str:
        return "not run yet" if self.listed else "not in this sweep"

    @property
    def status_text(self) -> str:
        if self.missing_dir:
            return f"done, but its directory {self.run} is missing"
        error = self.entry.get("error", "")
        return self.status + (f": {error}" if error else "")


def setting_statuses(out: Path, state: dict, names) -> dict[str, SettingStatus]:
    """A [`SettingStatus`][pvrnn.sweep.report.SettingStatus] per name (learning histories and summaries read once).

    Args:
      out: the sweep's output directory.
      state: ``sweep.json``'s content.
      names: the settings' names.
    """
    settings, listed = state.get("settings", {}), set(state.get("order", ()))
    return {n: SettingStatus(out, n, settings.get(n), n in listed) for n in dict.fromkeys(names)}


def draw_sweep_figures(out: Path, state: dict, statuses: dict[str, SettingStatus]) -> dict[str, Path]:
    """Every figure of ``sweep.json`` into ``out/figures`` (PNG and SVG); returns {name: png}.

    Args:
      out: the sweep's output directory.
      state: ``sweep.json``'s content.
      statuses: per setting its [`SettingStatus`][pvrnn.sweep.report.SettingStatus].
    """
    made = {}
    for f in state.get("figures", []):
        kind = KINDS.get(f.get("kind"))
        if kind is None:
            raise ConfigError(f"{out / 'sweep.json'}: figure {f.get('name')!r}: unknown kind {f.get('kind')!r}")
        chosen = [statuses[n] for n in f["settings"]]
        fig = kind.draw([s.data for s in chosen], list(f["labels"]), f["title"], [s.why_missing for s in chosen])
        made[f["name"]] = run_figures.save_figure(fig, out / "figures" / f["name"])[0]
    return made


def _findings(state: dict) -> tuple[Finding, ...]:
    """The findings ``sweep.json`` records (an older one records none: the paper's that apply)."""
    if "findings" not in state:
        return applicable_findings(state.get("order", list(state.get("settings", {}))))
    out = []
    for f in state["findings"]:
        comparisons = tuple(
            Comparison(c["measure"], tuple(c["settings"]), c["expect"], c.get("peak", "")) for c in f["comparisons"]
        )
        out.append(Finding(f["name"], f["claim"], comparisons))
    return tuple(out)


def verdicts(state: dict, statuses: dict[str, SettingStatus]) -> list[Verdict]:
    """The verdict of every finding of the sweep, from the settings' learning histories.

    Args:
      state: ``sweep.json``'s content.
      statuses: per setting its [`SettingStatus`][pvrnn.sweep.report.SettingStatus].
    """
    out = []
    for finding in _findings(state):
        data = {n: statuses[n].finished_data if n in statuses else None for n in finding.settings}
        why = {n: statuses[n].why_missing if n in statuses else "not in this sweep" for n in finding.settings}
        out.append(judge(finding, data, why))
    return out


# ------------------------------------------------------------------ tables


def _read_summary(run: Path) -> tuple[RunSummary | None, str]:
    """A run's ``summary.json`` as a typed summary (None when there is none, or it is broken), and the
    problem reading it ("" if none): ``summary.json unreadable``, or the file and field that is wrong."""
    path = run / "summary.json"
    if not path.is_file():
        return None, ""
    try:
        return read_summary(path), ""
    except SummaryError as err:
        return None, str(err)
    except CheckpointError:  # not readable, not UTF-8, not JSON, not an object
        return None, "summary.json unreadable"


def _num(x, fmt: str = ".4f") -> str:
    return format(x, fmt) if isinstance(x, (int, float)) and math.isfinite(x) else "–"


def _test_cells(test: TestSummary | None, measure: str) -> tuple[str, str]:
    """One measure's test-phase means (self / external) and paired t-test, as text."""
    st = test.tests.get(measure) if test is not None else None
    if st is None:
        per = test.per_network.get(measure) if test is not None else None
        if per:  # fewer than 2 networks: means only
            return f"{np.mean(per['self']):.4f} / {np.mean(per['external']):.4f}", "(one network)"
        return "–", "–"
    t = st.test
    return f"{t.mean_a:.4f} / {t.mean_b:.4f}", f"t({t.df}) = {t.t:.2f}, p = {t.p:.3g}"


_SETTING_HEADERS = (
    "setting",
    "change",
    "status",
    "networks × epochs",
    "test response self / external",
    "response t-test",
    "test prior σ self / external",
    "prior σ t-test",
    "attenuation level (learning)",
    "PE / FE per sequence",
)


def _configured_networks(summary: RunSummary) -> object:
    """``train.networks`` of the config the summary records ("–" where it records none)."""
    train = summary.config.get("train")
    return train.get("networks", "–") if isinstance(train, dict) else "–"


def _learning_cells(learning: LearningSummary | None) -> tuple[str, str]:
    """The attenuation level (mean ± sd over networks) and PE / FE per sequence, as text."""
    if learning is None:
        return "–", "–"
    att = learning.attenuation_level
    att_text = f"{np.mean(att):.3f} ± {np.std(att, ddof=1) if len(att) > 1 else 0:.3f}" if att else "–"
    pe, fe = (np.mean(list(v.values())) for v in (learning.prediction_error, learning.free_energy))
    return att_text, f"{_num(pe, '.3f')} / {_num(fe, '.3f')}"


def _setting_cells(status: SettingStatus) -> list[str]:
    """One setting's text cells, in `_SETTING_HEADERS` order, from its typed summary."""
    s = status.summary
    test, learning = (s.test, s.learning) if s is not None else (None, None)
    epoch = learning.epoch if learning is not None else "–"
    size = f"{_configured_networks(s)} × {epoch}" if s is not None else "–"
    resp, resp_t = _test_cells(test, "posterior response")
    sig, sig_t = _test_cells(test, "prior sigma")
    att_text, pefe = _learning_cells(learning)
    return [
        status.name,
        status.entry.get("overrides", ""),
        status.status_text,
        size,
        resp,
        resp_t,
        sig,
        sig_t,
        att_text,
        pefe,
    ]


def settings_table(state: dict, statuses: dict[str, SettingStatus], link, report: str = "report.html") -> page.Table:
    """One row per setting of the sweep: status, change and statistics; ``link(name)`` is the report
    cell of a setting whose run directory holds ``report``, "–" for the others."""
    rows = []
    for name in state.get("order", list(state.get("settings", {}))):
        status = statuses.get(name)
        if status is None or not status.present:
            continue
        cells = _setting_cells(status)
        if status.summary_problem and not status.entry.get("error"):
            cells[2] += f": {status.summary_problem}"
        has_report = (status.run / report).is_file()
        rows.append(tuple(cells + [link(name) if has_report else "–"]))
    return page.Table(_SETTING_HEADERS + ("report",), tuple(rows), "no settings yet")


_VERDICT_HEADERS = ("finding", "the paper's claim", "measured (mean ± sd over networks)", "statistic", "verdict")


def verdict_table(rows: list[Verdict]) -> page.Table:
    """The verdict table: one row per finding."""
    cells = [
        (
            v.finding.name,
            v.finding.claim,
            v.measured,
            v.statistic,
            v.verdict + ("" if v.detail == "–" else f": {v.detail}"),
        )
        for v in rows
    ]
    return page.Table(_VERDICT_HEADERS, tuple(cells), "no finding of the paper concerns these settings")


def _markdown_table(table: page.Table) -> list[str]:
    """``table`` as Markdown, a ``|`` inside a cell escaped."""
    rows = tuple(tuple(c.replace("|", "\\|") for c in row) for row in table.rows)
    return page.Table(table.headers, rows, table.empty).markdown()


def _intro(out: Path, state: dict, statuses: dict[str, SettingStatus]) -> list[str]:
    """The paragraphs above the tables: the sweep file, counts, and what the numbers are."""
    from ..paper import PAPER_TESTS

    counts: dict[str, int] = {}
    for s in statuses.values():
        if s.present or s.listed:
            counts[s.status] = counts.get(s.status, 0) + 1
    paper = "; ".join(f"{m} t({df}) = {t:.2f}, p = {p}".replace("-", "−") for m, (t, df, p) in PAPER_TESTS.items())
    return [
        f"Sweep file: {state.get('sweep_file', '')}; settings: "
        + ", ".join(f"{v} {k}" for k, v in sorted(counts.items()))
        + ".",
        "Test phase: per network the mean over the sensory areas and trials; paired two-tailed t-test over "
        f"networks, self-produced vs externally produced context (the paper's baseline: {paper}). Attenuation "
        "level: sensory posterior response external − self on the training data at the last recorded epoch, "
        "mean ± sd over networks (Idei et al. 2022, Fig. S4, S9).",
    ]


_VERDICT_TEXT = (
    "Verdicts: each finding's comparisons on the training data at the last recorded epoch. The statistic is a "
    "contrast between the settings: paired over networks of the same seed where every setting has the same "
    "seeds, else Welch; two settings: the second minus the first; a trend: the linear contrast over the ordered "
    "settings; a peak: the named setting against the others. A comparison holds when the contrast has the "
    "expected sign and p < 0.05 (two-tailed); 'little effect' holds when p ≥ 0.05 and the change is at most "
    "25 % of the reference's mean. Reproduced: every comparison holds; partly: some; not reproduced: none "
    "(docs/sweeps.md#verdicts)."
)


def _markdown(state: dict, intro: list[str], verdict: page.Table, settings: page.Table, made: dict) -> str:
    parts = [f"# Sweep: {state.get('title', '')}", ""]
    if state.get("description"):
        parts += [state["description"], ""]
    for text in intro:
        parts += [text, ""]
    parts += ["## Verdicts", "", _VERDICT_TEXT, "", *_markdown_table(verdict), ""]
    parts += ["## Settings", "", *_markdown_table(settings), "", "## Figures", ""]
    parts += [f"![{n}](figures/{p.name})" for n, p in made.items()]
    return "\n".join(parts) + "\n"


def _html(state: dict, intro: list[str], verdict: page.Table, settings: page.Table, made: dict, reports) -> str:
    titles = {f["name"]: f["title"] for f in state.get("figures", [])}
    links = "".join(f'<li><a href="{page.escape(n)}/report.html">{page.escape(n)}</a></li>' for n in reports)
    figs = [
        f'<figure id="{page.escape(n)}"><img src="{page.data_uri(p)}" alt="{page.escape(titles.get(n, n))}">'
        f"<figcaption><strong>{page.escape(titles.get(n, n))}.</strong></figcaption></figure>"
        for n, p in made.items()
    ]
    header = (page.paragraph(state["description"]) if state.get("description") else "") + "".join(
        page.paragraph(t, "explain") for t in intro
    )
    sections = [
        (
            "verdicts",
            "Verdicts",
            [page.paragraph(_VERDICT_TEXT, "explain"), page.table_html(verdict, "One row per finding.")],
        ),
        (
            "settings",
            "Settings",
            [page.table_html(settings, "Every setting of the sweep."), f"<ul>{links}</ul>" if links else ""],
        ),
        ("figures", "Figures", figs),
    ]
    return page.page(f"Sweep: {state.get('title', '')}", header, sections)


def write_sweep_report(out: str | Path) -> Path:
    """Sweep figures, ``sweep_report.md``, ``sweep_report.html`` (figures embedded, links to
    each setting's ``report.html``) and ``sweep_summary.json``; returns the HTML's path.

    Args:
      out: the sweep's output directory (holding ``sweep.json``).
    """
    out = Path(out)
    state = read_state(out)
    findings = _findings(state)
    names = [*state.get("order", []), *state.get("settings", {}), *(n for f in findings for n in f.settings)]
    names += [n for f in state.get("figures", []) for n in f.get("settings", [])]
    try:
        statuses = setting_statuses(out, state, names)
        made = draw_sweep_figures(out, state, statuses)
    except (CheckpointError, ConfigError, KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"{out}: cannot draw the sweep figures: {err}") from None
    rows = verdicts(state, statuses)
    intro = _intro(out, state, statuses)
    # Markdown links Markdown: a copy kept without the (large) report.html still links each report
    md_settings = settings_table(state, statuses, lambda n: f"[report]({n}/report.md)", "report.md")
    html_settings = settings_table(state, statuses, lambda n: f"{n}/report.html")
    write_text(out / "sweep_report.md", _markdown(state, intro, verdict_table(rows), md_settings, made))
    reports = [r[0] for r in html_settings.rows if r[-1] != "–"]
    summary = {"title": state.get("title", ""), "verdicts": [v.to_dict() for v in rows]}
    summary["settings"] = [dict(zip(html_settings.headers, r)) for r in html_settings.rows]
    write_text(out / "sweep_summary.json", json.dumps(summary, indent=2, default=float))
    return write_text(out / "sweep_report.html", _html(state, intro, verdict_table(rows), html_settings, made, reports))

"""The building blocks of a run's report: tables, figures and the self-contained HTML page.

``report.md`` and ``report.html`` state the same numbers: [`pvrnn.report`][pvrnn.report] builds
each table once as a [`Table`][pvrnn.report_page.Table] of text cells, and this module writes it as
Markdown ([`Table.markdown`][pvrnn.report_page.Table.markdown]) or as an HTML ``<table>``
([`table_html`][pvrnn.report_page.table_html]).

The page needs nothing beside itself, so that it can be mailed or archived as one
file: the figures are embedded as ``data:`` URIs ([`figure_html`][pvrnn.report_page.figure_html]), the style
sheet is inline (`STYLE`) and there is no script and no external resource.
Every text that comes from a run (names, paths, config values) is escaped. The
layout follows the width of the window: a table and the figure that illustrates it
stand side by side on a wide screen and one under the other on a narrow one, and a
table wider than the screen scrolls inside its own box instead of widening the page.
"""

from __future__ import annotations

import base64
import html
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from .errors import PvrnnError

__all__ = [
    "Table",
    "escape",
    "table_html",
    "FIGURE_TEXTS",
    "MIME_TYPES",
    "data_uri",
    "figure_html",
    "subheading",
    "collapsible",
    "paragraph",
    "banner",
    "side_by_side",
    "definition_list",
    "section",
    "STYLE",
    "page",
]


@dataclass(frozen=True)
class Table:
    """One table of the report: ``headers`` (C texts) and ``rows`` (each C texts).

    The first cell of a row names it (a measure, an area, a stage); the others are
    values, already formatted. ``empty`` is said in place of the rows when there
    are none (e.g. why a test could not be computed).
    """

    headers: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    empty: str = ""

    def markdown(self) -> list[str]:
        """The table as GitHub Markdown lines (header, rule, rows)."""
        out = ["| " + " | ".join(self.headers) + " |", "|" + "---|" * len(self.headers)]
        if not self.rows and self.empty:
            out.append(f"| {self.empty} |" + " |" * (len(self.headers) - 1))
        out += ["| " + " | ".join(row) + " |" for row in self.rows]
        return out


def escape(value: object) -> str:
    """``value`` as HTML text or attribute content, every special character escaped.

    Args:
      value: any value; ``str(value)`` is escaped.
    """
    return html.escape(str(value), quote=True)


def table_html(table: Table, caption: str) -> str:
    """``table`` as an HTML ``<table>`` in a box that scrolls sideways, in a ``<figure>``
    with ``caption`` as its ``<figcaption>``.

    Column headers get ``scope="col"`` and each row's first cell is its row header
    (``scope="row"``), so that a screen reader names a value by its row and column.

    Args:
      table: the table (header and rows of cells).
      caption: its caption, escaped.
    """
    head = "".join(f'<th scope="col">{escape(h)}</th>' for h in table.headers)
    body = [
        "<tr>" + f'<th scope="row">{escape(row[0])}</th>' + "".join(f"<td>{escape(c)}</td>" for c in row[1:]) + "</tr>"
        for row in table.rows
    ]
    if not table.rows and table.empty:
        body.append(f'<tr><td class="empty" colspan="{len(table.headers)}">{escape(table.empty)}</td></tr>')
    # the caption stays outside the scrolling box, so that on a narrow screen it wraps
    # to the screen's width instead of scrolling away with the table
    return (
        f'<figure class="table"><figcaption>{escape(caption)}</figcaption><div class="table-scroll">'
        f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table></div></figure>"
    )


#: What each figure of [`pvrnn.report.draw_figures`][pvrnn.report.draw_figures] shows: title and description
#: (docs/model.md#figures). The page uses them as caption and as the image's alt text.
FIGURE_TEXTS: dict[str, tuple[str, str]] = {
    "fig2_trial": (
        "Fig. 2 — one test trial",
        "Network 0, trial 0 of the test phase: the executive posterior mean; per area the posterior "
        "(solid) and prior (dotted) means μ and sigmas σ; the sensory prediction errors; then the "
        "environment's own panels (the arm: the hand and object positions). The dashed line marks the "
        "context switch.",
    ),
    "fig3_free_energy": (
        "Fig. 3 — free energy in the test phase",
        "The per-step free energy's 20-step moving average, mean and standard deviation over all "
        "trials, with each context's mean.",
    ),
    "fig4ab_boxplots": (
        "Fig. 4a–b — posterior response and prior sigma per context",
        "Box plots of each network's sensory posterior response and sensory prior sigma in the "
        "self-produced and the externally produced context; grey lines join a network's two "
        "values; the titles give the paired t-test.",
    ),
    "fig4cd_development": (
        "Fig. 4c–d — the sensory areas over learning",
        "Posterior response and prior sigma of each sensory area on the training sequences, per "
        "context, over the epochs: mean over networks, their range shaded; a point marks each recorded epoch.",
    ),
    "figS3ab_association": (
        "Fig. S3a–b — the association area over learning",
        "Posterior response and prior sigma of the association area on the training sequences, "
        "per context, over the epochs: mean over networks, their range shaded.",
    ),
    "figS3c_executive": (
        "Fig. S3c — the executive area over learning",
        "Left: the distance between the contexts' median executive posterior means (mean over "
        "networks, their range shaded). Right: every training sequence's executive posterior mean "
        "per epoch, by context.",
    ),
    "figS8_learning": (
        "Fig. S8 — learning curves",
        "Prediction error and free energy per training sequence, per context, over the epochs (log "
        "scale): mean over networks, their range shaded.",
    ),
    "video_s1": (
        "Video S1 — the arm in one test trial",
        "Animation of network 0, trial 0: the arm, the object, and the hand and object positions the "
        "network predicts, before and after the context switch.",
    ),
}

#: The image types the page embeds, by file suffix.
MIME_TYPES = {".png": "image/png", ".gif": "image/gif", ".svg": "image/svg+xml", ".jpg": "image/jpeg"}


def data_uri(path: Path) -> str:
    """The file at ``path`` as a ``data:`` URI (base64), its type from the suffix.

    Args:
      path: the file (PNG, GIF or SVG).
    """
    mime = MIME_TYPES.get(path.suffix.lower())
    if mime is None:
        raise PvrnnError(
            f"{path}: cannot embed a figure of type {path.suffix!r} in the report; "
            f"expected one of {', '.join(MIME_TYPES)}"
        )
    return f"data:{mime};base64,{base64.b64encode(path.read_bytes()).decode('ascii')}"


def figure_html(name: str, path: Path) -> str:
    """The figure ``name`` (file ``path``) embedded in a ``<figure id=name>`` with caption and alt text.

    Args:
      name: the figure's name: its ``id`` and the key of its caption.
      path: its image file, embedded as a ``data:`` URI.
    """
    title, description = FIGURE_TEXTS.get(name, (name, ""))
    alt = f"{title}. {description}" if description else title
    caption = f"<strong>{escape(title)}.</strong>" + (f" {escape(description)}" if description else "")
    return (
        f'<figure id="{escape(name)}"><img src="{data_uri(path)}" alt="{escape(alt)}">'
        f"<figcaption>{caption}</figcaption></figure>"
    )


def subheading(text: str) -> str:
    """``text`` as an escaped ``<h3>``.

    Args:
      text: the heading's text.
    """
    return f"<h3>{escape(text)}</h3>"


def collapsible(summary: str, body: str) -> str:
    """``body`` (HTML) folded under the escaped one-line ``summary``, closed at first.

    Args:
      summary: the line shown while folded.
      body: the HTML folded under it.
    """
    return f"<details><summary>{escape(summary)}</summary>{body}</details>"


def paragraph(text: str, css_class: str = "") -> str:
    """``text`` as an escaped ``<p>``, with an optional class.

    Args:
      text: the paragraph's text.
      css_class: its ``class`` attribute; none when "".
    """
    cls = f' class="{escape(css_class)}"' if css_class else ""
    return f"<p{cls}>{escape(text)}</p>"


def banner(text: str) -> str:
    """``text`` as a warning that stands out at the top of the page (e.g. an underpowered run).

    Args:
      text: the warning's text.
    """
    return f'<p class="banner" role="note"><strong>Note.</strong> {escape(text)}</p>'


def side_by_side(text: str, *figures: str) -> str:
    """``text`` (HTML: a table, paragraphs; may be "") and the ``figures`` that illustrate
    it in one row where they fit, one under the other where they do not.

    The text keeps its natural width (a wide table pushes its figure under it) and
    the figures share what is left; empty parts are left out, and with none there is
    nothing ("").

    Args:
      text: HTML (may be "").
      *figures: HTML of the figures ([`figure_html`][pvrnn.report_page.figure_html]); empty ones are left out.
    """
    boxes = ([f'<div class="text">{text}</div>'] if text else []) + [
        f'<div class="figures">{f}</div>' for f in figures if f
    ]
    return '<div class="side-by-side">' + "".join(boxes) + "</div>" if boxes else ""


def _value_html(value: object) -> str:
    """A config value: a mapping as a nested list, a list of mappings as one list each, else text."""
    if isinstance(value, Mapping):
        return definition_list(value)
    if isinstance(value, (list, tuple)):
        if value and all(isinstance(v, Mapping) for v in value):
            return "".join(definition_list(v) for v in value)
        return escape(", ".join(map(str, value))) if value else '<span class="none">(none)</span>'
    return escape(value)


def definition_list(mapping: Mapping) -> str:
    """``mapping`` (e.g. a config as plain data) as a ``<dl>``; nested mappings nest.

    Args:
      mapping: the mapping; its keys and values are escaped.
    """
    items = "".join(f"<dt>{escape(k)}</dt><dd>{_value_html(v)}</dd>" for k, v in mapping.items())
    return f'<dl class="fields">{items}</dl>'


def section(anchor: str, heading: str, parts: Iterable[str]) -> str:
    """A ``<section id=anchor>`` with an ``<h2>`` heading and the HTML ``parts``.

    Args:
      anchor: the section's ``id``.
      heading: its heading's text.
      parts: its HTML parts, in order.
    """
    return f'<section id="{escape(anchor)}"><h2>{escape(heading)}</h2>{"".join(parts)}</section>'


# Why these rules: tables and definition lists keep numbers in aligned columns
# (tabular figures, right-aligned values); `.table-scroll` and `max-width` on
# images keep a narrow window from scrolling the whole page sideways; the grid of
# `.side-by-side` puts a table beside its figure only where both fit; on a phone the
# cells may wrap and pad less, so that a whole table (the t and p columns too) fits
# the screen more often than not, and scrolls in its box when it still does not; `max-height`
# keeps a tall figure (Fig. 2) within one screen; `contain:inline-size` lets a
# table's caption and the sentences beside it wrap to the table's width instead of
# widening the text box (which would push the figure under it).
STYLE = """
:root{--fg:#1d232a;--muted:#56606b;--line:#d5dae0;--band:#f3f5f7;--accent:#1f5f99}
*{box-sizing:border-box}
body{margin:0;color:var(--fg);background:#fff;
 font:16px/1.5 system-ui,-apple-system,"Segoe UI",Roboto,"Helvetica Neue",Arial,sans-serif}
main{max-width:76rem;margin:0 auto;padding:1rem clamp(.75rem,3vw,2rem) 3rem}
h1{font-size:1.8rem;margin:.6rem 0 .3rem}
h2{font-size:1.35rem;margin:2.2rem 0 .6rem;padding-bottom:.2rem;border-bottom:1px solid var(--line)}
h3{font-size:1.05rem;margin:1.4rem 0 .4rem}
a{color:var(--accent)}
code{font-family:ui-monospace,SFMono-Regular,Menlo,Consolas,monospace;font-size:.9em;overflow-wrap:anywhere}
nav ul{display:flex;flex-wrap:wrap;gap:.2rem 1.2rem;margin:.4rem 0;padding:0;list-style:none}
.explain,figcaption{color:var(--muted);font-size:.92rem}
.table-scroll{max-width:100%;overflow-x:auto}
figure.table figcaption{margin:0 0 .35rem}
table{border-collapse:collapse;font-size:.92rem}
th,td{padding:.3rem .65rem;border-bottom:1px solid var(--line);vertical-align:top}
thead th{background:var(--band);text-align:left;border-bottom:2px solid var(--line)}
tbody th{text-align:left;font-weight:600;white-space:nowrap}
td{text-align:right;font-variant-numeric:tabular-nums;white-space:nowrap}
td.empty{text-align:left;color:var(--muted);white-space:normal}
.side-by-side{display:flex;flex-wrap:wrap;gap:.5rem 2rem;align-items:flex-start}
.side-by-side>.text{flex:0 1 auto;min-width:0;max-width:100%}
.side-by-side>.figures{flex:1 1 24rem;min-width:0}
.side-by-side>.text figcaption,.side-by-side>.text>p{contain:inline-size}
figure{margin:.5rem 0 1.4rem}
figure img{display:block;max-width:100%;max-height:95vh;width:auto;height:auto;
 border:1px solid var(--line);background:#fff}
figcaption{margin-top:.35rem}
dl.fields{display:grid;grid-template-columns:max-content minmax(0,1fr);gap:.1rem 1rem;margin:.2rem 0}
dl.fields dt{font-weight:600}
dl.fields dd{margin:0;overflow-wrap:anywhere;font-variant-numeric:tabular-nums}
dl.fields dl.fields{padding-left:.6rem;border-left:2px solid var(--line);margin-bottom:.4rem}
.none{color:var(--muted)}
.banner{margin:.6rem 0;padding:.6rem .8rem;border-left:4px solid #b26a00;background:#fff4e0;color:#4a2c00}
details{margin:.4rem 0}
summary{cursor:pointer;font-weight:600}
@media (max-width:40rem){body{font-size:15px}dl.fields{grid-template-columns:minmax(0,1fr)}
 dl.fields dd{margin-left:.6rem}table{font-size:.82rem}th,td{padding:.25rem .4rem}
 td,tbody th{white-space:normal;overflow-wrap:anywhere}}
"""


def page(title: str, header: str, sections: Sequence[tuple[str, str, Sequence[str]]]) -> str:
    """The whole HTML document.

    ``title`` is the page's title and ``<h1>``; ``header`` is HTML under it;
    ``sections`` are ``(anchor, heading, parts)`` in order, each written by
    [`section`][pvrnn.report_page.section], and the table of contents links the same list, so that it
    names only the sections that are there.

    Args:
      title: the page's title.
      header: HTML under the title.
      sections: ``(anchor, heading, parts)`` of each section, in order.
    """
    nav = "".join(f'<li><a href="#{escape(anchor)}">{escape(heading)}</a></li>' for anchor, heading, _ in sections)
    body = "\n".join(section(anchor, heading, parts) for anchor, heading, parts in sections)
    return (
        "<!doctype html>\n"
        '<html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{escape(title)}</title><style>{STYLE}</style></head>\n"
        f"<body><main><header><h1>{escape(title)}</h1>{header}"
        f'<nav aria-label="Contents"><ul>{nav}</ul></nav></header>\n'
        f"{body}\n</main></body></html>\n"
    )

"""The sweep report's settings table, from each setting's ``summary.json`` read as a typed
[`RunSummary`][pvrnn.summary.RunSummary]: the numbers it shows, a summary read once and
rendered from its attributes, and a broken ``summary.json`` named in its row (fake run
directories, nothing learned)."""

from __future__ import annotations

import dataclasses
import json
import re

import numpy as np
import pytest
from scipy import stats

from pvrnn import summary as summary_module
from pvrnn import sweep as sw
from pvrnn.summary import SummaryError
from pvrnn.sweep import report as sweep_report
from sweep_fakes import fake_run, fake_state, fake_summary

RNG = np.random.default_rng(3)


def _rows(out) -> dict[str, list[str]]:
    """The settings table of ``sweep_report.md``: setting → its cells."""
    md = (out / "sweep_report.md").read_text()
    table = md.split("## Settings\n\n")[1].split("\n\n")[0].splitlines()[2:]
    return {cells[0]: cells for cells in (line.strip("| ").split(" | ") for line in table)}


def _sweep(out):
    """Settings ``a`` (6 networks), ``one`` (1 network) with summaries, ``none`` without one."""
    r_self, s_self = RNG.normal(0.2, 0.02, 6), RNG.normal(0.5, 0.02, 6)
    a = {
        "response": {"self": r_self, "external": r_self + RNG.normal(0.1, 0.02, 6)},
        "sigma": {"self": s_self, "external": s_self + RNG.normal(0.05, 0.02, 6)},
        "attenuation": RNG.normal(0.1, 0.01, 6),
    }
    fake_run(out / "a", a["attenuation"])
    fake_summary(out / "a", a["response"], a["sigma"], a["attenuation"], epoch=20, pe=1.25, fe=3.5)
    fake_run(out / "one", [0.1])
    fake_summary(out / "one", {"self": [0.2], "external": [0.3]}, {"self": [0.5], "external": [0.55]}, [0.1])
    fake_run(out / "none", [0.1, 0.2])
    fake_state(out, ["a", "one", "none"])
    return a


def test_the_settings_table_shows_each_summarys_numbers(tmp_path):
    out = tmp_path / "sweep"
    a = _sweep(out)
    sw.write_sweep_report(out)
    rows = _rows(out)
    resp, sig, att = a["response"], a["sigma"], a["attenuation"]
    r_test, s_test = stats.ttest_rel(resp["self"], resp["external"]), stats.ttest_rel(sig["self"], sig["external"])
    assert rows["a"][3:10] == [
        "6 × 20",
        f"{resp['self'].mean():.4f} / {resp['external'].mean():.4f}",
        f"t(5) = {r_test.statistic:.2f}, p = {r_test.pvalue:.3g}",
        f"{sig['self'].mean():.4f} / {sig['external'].mean():.4f}",
        f"t(5) = {s_test.statistic:.2f}, p = {s_test.pvalue:.3g}",
        f"{att.mean():.3f} ± {att.std(ddof=1):.3f}",
        "1.250 / 3.500",
    ]
    assert rows["a"][2] == "done" and rows["one"][2] == "done"
    assert rows["one"][3:10] == ["1 × 20", "0.2000 / 0.3000", "(one network)", "0.5000 / 0.5500", "(one network)"] + [
        "0.100 ± 0.000",
        "1.000 / 3.000",
    ]
    assert rows["none"][2:] == ["done"] + ["–"] * 8
    saved = {r["setting"]: r for r in json.loads((out / "sweep_summary.json").read_text())["settings"]}
    assert saved["a"]["networks × epochs"] == "6 × 20"
    # every column as a field of its own (two named "t-test" once kept only the prior σ's)
    assert saved["a"]["response t-test"] == rows["a"][5] and saved["a"]["prior σ t-test"] == rows["a"][7]
    assert all(len(r) == len(rows["a"]) for r in saved.values())


def test_the_markdown_links_each_settings_markdown_report_the_html_its_html(tmp_path):
    """A setting's row links its report where the run directory holds one: report.md from
    sweep_report.md (so a copy kept without the large report.html still links it), report.html
    from sweep_report.html."""
    out = tmp_path / "sweep"
    _sweep(out)
    (out / "a" / "report.md").write_text("# a\n")
    (out / "one" / "report.html").write_text("<html></html>")
    sw.write_sweep_report(out)
    rows = _rows(out)
    assert rows["a"][-1] == "[report](a/report.md)" and rows["one"][-1] == "–" and rows["none"][-1] == "–"
    html = (out / "sweep_report.html").read_text()
    assert "one/report.html" in html and "a/report.html" not in html


def test_the_table_renders_from_the_typed_summary_read_once_per_setting(tmp_path, monkeypatch):
    out = tmp_path / "sweep"
    _sweep(out)
    read, real = [], summary_module.read_summary

    def altered(path):  # what the table shows must come from the RunSummary, not from the file's dict
        read.append(path.parent.name)
        s = real(path)
        assert s.learning is not None
        return dataclasses.replace(s, learning=dataclasses.replace(s.learning, epoch=77, attenuation_level=[0.5, 0.7]))

    monkeypatch.setattr(sweep_report, "read_summary", altered)
    sw.write_sweep_report(out)
    assert sorted(read) == ["a", "one"]  # once each, though the table is drawn for Markdown and for HTML
    rows = _rows(out)
    assert rows["a"][3] == "6 × 77" and rows["a"][8] == f"0.600 ± {np.std([0.5, 0.7], ddof=1):.3f}"


def _break(path, change):
    doc = json.loads(path.read_text())
    change(doc)
    path.write_text(json.dumps(doc))


@pytest.mark.parametrize(
    "change, field, detail",
    [
        (
            lambda d: d["test"]["tests"]["posterior response"].update(t="large"),
            "test.tests['posterior response'].t",
            "expected a number, got 'large'",
        ),
        (lambda d: d["learning"].pop("epoch"), "learning.epoch", "required key missing"),
        (lambda d: d["learning"]["attenuation_level"].__setitem__(2, None), "learning.attenuation_level[2]", None),
        (lambda d: d.update(test=[1, 2]), "test", "expected an object, got [1, 2]"),
        (lambda d: d["test"]["spans"].update(self=[0]), "test.spans['self']", "expected a list of 2 items, got [0]"),
        (lambda d: d["test"].update(networks=6.0), "test.networks", "expected an integer, got 6.0"),
    ],
    ids=["wrong type", "missing", "null in a list", "not an object", "short pair", "float for int"],
)
def test_a_malformed_summary_is_named_by_file_and_field_in_its_row(tmp_path, change, field, detail):
    out = tmp_path / "sweep"
    _sweep(out)
    path = out / "a" / "summary.json"
    _break(path, change)
    sw.write_sweep_report(out)  # the report is still written: the row says what is wrong
    rows = _rows(out)
    detail = detail or "expected a number, got None"
    assert rows["a"][2:10] == [f"done: {path}: {field}: {detail}"] + ["–"] * 7
    assert rows["one"][3] == "1 × 20"  # the other settings as before
    with pytest.raises(SummaryError, match="^" + re.escape(f"{path}: {field}: {detail}") + "$"):
        summary_module.read_summary(path)


@pytest.mark.parametrize("content", [b"\xff{}", b"{", b"[1]"], ids=["not UTF-8", "not JSON", "not an object"])
def test_an_unreadable_summary_says_so_in_its_row(tmp_path, content):
    out = tmp_path / "sweep"
    _sweep(out)
    (out / "a" / "summary.json").write_bytes(content)
    sw.write_sweep_report(out)
    assert _rows(out)["a"][2:10] == ["done: summary.json unreadable"] + ["–"] * 7

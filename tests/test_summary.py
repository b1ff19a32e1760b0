"""Typed run summaries (pvrnn.summary) and what the report states from them: a committed
summary reads back (also through the checked reader), the per-network table, the
underpowered banner, the provenance, whether the executive's switches follow its separation."""

import dataclasses
import json
import math
import pickle
import re
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from pvrnn import report
from pvrnn.errors import CheckpointError
from pvrnn.summary import RunSummary, SummaryError, provenance, read_summary, switch_correlations

REPOSITORY = Path(__file__).resolve().parents[1]
PUBLISHED = REPOSITORY / "docs" / "results" / "fast-published" / "summary.json"


@pytest.fixture(scope="module")
def committed() -> dict:
    return json.loads(PUBLISHED.read_text())


def test_a_committed_summary_reads_back_with_every_key_and_number(committed):
    back = RunSummary.from_dict(committed).to_dict()

    def same(a, b, path=""):
        if isinstance(a, dict):
            for k in a:
                assert k in b, path + "." + k
                same(a[k], b[k], path + "." + k)
        elif isinstance(a, float) and math.isnan(a):
            # pvrnn reproduce writes the report stage's own seconds as NaN (not known yet)
            assert isinstance(b, float) and math.isnan(b), path
        else:
            assert a == b, path

    same(committed, back)  # today's JSON keys and numbers, unchanged
    # the committed run recorded its command and commit (pvrnn reproduce did, since the provenance file)
    assert back["command"].startswith("pvrnn reproduce --full") and len(back["git_commit"]) == 40
    test = back["test"]["tests"]["posterior response"]
    diff = np.subtract(test["values_a"], test["values_b"])
    assert test["ci_low"] < diff.mean() < test["ci_high"]


def test_the_checked_reader_reads_a_committed_summary_and_names_what_is_wrong(committed, tmp_path):
    assert read_summary(PUBLISHED) == RunSummary.from_dict(committed)
    path = tmp_path / "summary.json"
    older = json.loads(json.dumps(committed))
    del older["learning"]["history_points"], older["weightings"], older["command"]  # an older pvrnn's summary
    older["test"]["tests"]["prior sigma"].pop("ci_low")
    older["newer"] = {"key": "a newer pvrnn added"}
    path.write_text(json.dumps(older))
    assert read_summary(path) == RunSummary.from_dict(older)
    older["learning"]["areas"]["proprioception"]["sigma"]["self"] = "0.3"
    path.write_text(json.dumps(older))
    with pytest.raises(SummaryError) as err:
        read_summary(path)
    assert str(err.value) == f"{path}: learning.areas['proprioception'].sigma['self']: expected a number, got '0.3'"
    assert err.value.field_name == "learning.areas['proprioception'].sigma['self']"
    assert str(pickle.loads(pickle.dumps(err.value))) == str(err.value)  # as from a Ray worker
    for content, message in (
        (b"\xff", "not a UTF-8 text file (byte 0xff"),
        (b"{", "not valid JSON"),
        (b"7", "got int"),
    ):
        path.write_bytes(content)
        with pytest.raises(CheckpointError, match="^" + re.escape(f"{path}: ")) as broken:
            read_summary(path)
        assert message in str(broken.value) and not isinstance(broken.value, SummaryError)
    with pytest.raises(CheckpointError, match="cannot read .*No such file"):
        read_summary(tmp_path / "missing.json")


def test_the_per_network_table_and_the_banner(committed):
    summary = RunSummary.from_dict(committed)
    assert summary.underpowered() == []  # 10 networks; the history length was not recorded then
    # the committed run has the per-network records, the executive's σ at the end of learning among them
    table = report.per_network_table(summary.learning, summary.weightings)
    assert table is not None and len(table.rows) == 10
    sigma = committed["learning"]["executive_sigma_per_network"]
    assert [row[2] for row in table.rows] == [f"{s:.3f}" for s in sigma]
    d = json.loads(json.dumps(committed))
    d["learning"].update(
        history_points=3,
        executive_distance_per_network=[1.9, 0.2] + [1.0] * 8,
        executive_sigma_per_network=[0.02, 0.5] + [0.1] * 8,
    )
    d["weightings"]["once"]["executive_flips_per_network"] = [8, 0] + [4] * 8
    for name in d["weightings"]:  # one weighting with per-network switches: one switch column
        if name != "once":
            d["weightings"][name].pop("executive_flips_per_network", None)
    small = RunSummary.from_dict(d)
    table = report.per_network_table(small.learning, small.weightings)
    assert table is not None
    assert table.headers == (
        "network",
        "executive distance",
        "executive σ^q",
        "attenuation level",
        "switches (once)",
    )
    att = committed["learning"]["attenuation_level"]
    assert table.rows[0] == ("network 0", "1.900", "0.020", f"{att[0]:.3f}", "8 of 8")
    assert table.rows[1][-1] == "0 of 8" and len(table.rows) == 10
    reasons = small.underpowered()
    assert len(reasons) == 1 and "3 recorded epochs" in reasons[0]
    md = small.to_markdown()
    assert md.splitlines()[2].startswith("> **An underpowered run") and "## Per network" in md
    d["test"]["networks"] = d["learning"]["networks"] = 2
    d["command"] = d["git_commit"] = None  # a run that recorded neither
    assert "2 networks: the paired t-tests have 1 degree of freedom" in RunSummary.from_dict(d).underpowered()[0]
    page = report.report_html(RunSummary.from_dict(d), {}, Path("run"))
    assert 'class="banner"' in page and "Command: (not recorded)" in page


def test_provenance_names_the_command_and_a_commit_or_none():
    found = provenance("pvrnn reproduce --out x")
    assert found["command"] == "pvrnn reproduce --out x"
    commit = found["git_commit"]
    assert commit is None or (len(commit) == 40 and all(c in "0123456789abcdef" for c in commit))


def test_the_switch_correlations_read_back_and_older_summaries_have_none(committed, tmp_path):
    """Per weighting, Spearman's ρ of the per-network switch count with the executive distance and
    σ^q at the end of learning, as SciPy gives it; kept through summary.json and its checked reader."""
    current = RunSummary.from_dict(committed)
    learning, weightings = current.learning, current.weightings
    assert learning is not None and learning.executive_sigma_per_network is not None
    found = switch_correlations(learning, weightings)
    assert list(found) == list(weightings)  # every weighting with per-network switches
    assert found == current.switch_correlations  # what the committed run's summary.json holds
    for label, correlation in found.items():
        flips = weightings[label].executive_flips_per_network
        for got, measure in (
            (correlation.distance, learning.executive_distance_per_network),
            (correlation.sigma, learning.executive_sigma_per_network),
        ):
            want = stats.spearmanr(flips, measure)
            assert got is not None
            assert (got.rho, got.p, got.n) == (pytest.approx(want.statistic), pytest.approx(want.pvalue), 10)
    # a summary.json written before the correlations and the executive's σ were recorded
    d = json.loads(json.dumps(committed))
    d.pop("switch_correlations")
    d["learning"].pop("executive_sigma_per_network")
    older = RunSummary.from_dict(d)
    assert older.switch_correlations == {}
    assert older.learning is not None
    assert all(c.sigma is None for c in switch_correlations(older.learning, older.weightings).values())
    sigma = [0.02, 0.5, 0.1, 0.3, 0.04, 0.2, 0.6, 0.9, 0.7, 0.05]
    d["learning"]["executive_sigma_per_network"] = sigma
    summary = RunSummary.from_dict(d)
    summary.switch_correlations = switch_correlations(summary.learning, summary.weightings)
    once = summary.switch_correlations["once"]
    assert once.sigma is not None and once.networks == 10
    assert once.sigma.rho == pytest.approx(stats.spearmanr(weightings["once"].executive_flips_per_network, sigma)[0])
    path = tmp_path / "summary.json"
    path.write_text(json.dumps(summary.to_dict(), default=float))
    assert read_summary(path) == summary  # through JSON and the checked reader
    broken = summary.to_dict()
    broken["switch_correlations"]["once"]["distance"]["rho"] = "0.6"
    path.write_text(json.dumps(broken))
    with pytest.raises(SummaryError, match=re.escape("switch_correlations['once'].distance.rho: expected a number")):
        read_summary(path)
    assert summary.learning is not None
    summary.learning = dataclasses.replace(summary.learning, executive_distance_per_network=None)
    assert switch_correlations(summary.learning, summary.weightings) == {}  # no executive: nothing to rank
    assert switch_correlations(None, summary.weightings) == {}


def test_the_report_says_whether_the_switches_follow_the_executive(committed):
    """One sentence per weighting under the per-network table, in report.md and report.html:
    ρ and p, or why there is none (σ^q not recorded, a constant switch count, fewer than 3 networks)."""
    d = json.loads(json.dumps(committed))
    d["learning"]["executive_distance_per_network"] = [1.9, 1.5, 1.8, 1.1, 1.7, 1.2, 1.3, 0.3, 0.8, 1.6]
    d["learning"]["executive_sigma_per_network"] = [0.02, 0.5, 0.1, 0.3, 0.04, 0.2, 0.6, 0.9, 0.7, 0.05]
    d["weightings"]["every_step"]["executive_flips_per_network"] = [8] * 10
    summary = RunSummary.from_dict(d)
    summary.switch_correlations = switch_correlations(summary.learning, summary.weightings)
    flips = committed["weightings"]["once"]["executive_flips_per_network"]
    by_distance = stats.spearmanr(flips, d["learning"]["executive_distance_per_network"])
    by_sigma = stats.spearmanr(flips, d["learning"]["executive_sigma_per_network"])
    sentences = report.switch_correlation_sentences(summary)
    assert sentences[0] == (
        f"Switches (once) vs executive distance: Spearman ρ = {by_distance[0]:.2f}, p = {by_distance[1]:.2g}; "
        f"vs executive σ^q: ρ = {by_sigma[0]:.2f}, p = {by_sigma[1]:.2g}; 10 networks."
    )
    assert sentences[1] == (
        "Switches (every step) vs executive distance: Spearman ρ undefined (every network switched in 8 trials); "
        "vs executive σ^q: ρ undefined (every network switched in 8 trials); 10 networks."
    )
    assert len(sentences) == 3 and "nan" not in " ".join(sentences)
    md = summary.to_markdown()
    per_network = md.split("## Per network")[1]
    assert per_network.index("| network 9 |") < per_network.index(sentences[0]) < per_network.index("## Stages")
    page = report.report_html(summary, {}, Path("run"))
    assert f"<p>{sentences[0]}</p>" in page and page.index('id="per-network"') < page.index(sentences[0])
    # an older history without σ^q, and a run of two networks
    older = dataclasses.replace(summary.switch_correlations["once"], sigma=None)
    assert report.switch_correlation_sentence("once", older).endswith(
        "vs executive σ^q: not recorded in this run's learning history (an older pvrnn); 10 networks."
    )
    d["learning"]["networks"] = 2
    for key in ("executive_distance_per_network", "executive_sigma_per_network", "attenuation_level"):
        d["learning"][key] = d["learning"][key][:2]
    for w in d["weightings"].values():
        w["executive_flips_per_network"] = w["executive_flips_per_network"][:2]
    two = RunSummary.from_dict(d)
    two.switch_correlations = switch_correlations(two.learning, two.weightings)
    assert report.switch_correlation_sentences(two)[2] == (
        "Switches (published code) vs the executive at the end of learning: no rank correlation with 2 networks "
        "(it needs 3)."
    )

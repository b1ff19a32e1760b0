"""Typed run summaries (pvrnn.summary) and what the report states from them: a committed
summary reads back (also through the checked reader), the per-network table, the
underpowered banner, the provenance."""

import json
import pickle
import re
from pathlib import Path

import numpy as np
import pytest

from pvrnn import report
from pvrnn.errors import CheckpointError
from pvrnn.summary import RunSummary, SummaryError, provenance, read_summary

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
    # the committed run has the per-network records (its history predates the executive's σ: "–")
    table = report.per_network_table(summary.learning, summary.weightings)
    assert table is not None and len(table.rows) == 10
    assert all(row[2] == "–" for row in table.rows)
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

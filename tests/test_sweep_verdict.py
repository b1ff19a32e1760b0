"""The sweep report's verdict table and per-area figures, on fake run directories (nothing learned).

The contrast test must agree with the textbook tests it generalises (SciPy's paired
and Welch t-tests, the per-network regression slopes); the verdicts must follow the
documented rule; a finding whose settings are missing says which; a sweep file's own
``[[finding]]`` is judged too.
"""

from __future__ import annotations

import dataclasses
import json
import re

import numpy as np
import pytest
from click.testing import CliRunner
from scipy import stats

from pvrnn import sweep as sw
from pvrnn.cli import main
from pvrnn.config import ConfigError
from pvrnn.sweep.figures import development_sweep_figure
from pvrnn.sweep.measures import setting_data
from pvrnn.sweep.verdict import Comparison, contrast_test
from sweep_fakes import fake_run, fake_state

RNG = np.random.default_rng(7)
N = 6


def test_contrast_test_is_the_paired_the_welch_and_the_slope_test():
    a, b, c = (RNG.normal(m, 0.1, N) for m in (0.2, 0.3, 0.35))
    seeds = tuple(range(N))
    paired = contrast_test([a, b], [seeds, seeds], Comparison("attenuation", ("a", "b"), "higher").weights())
    ref = stats.ttest_rel(b, a)
    assert paired.kind == "paired" and paired.df == N - 1
    assert paired.t == pytest.approx(ref.statistic) and paired.p == pytest.approx(ref.pvalue)
    other = tuple(range(10, 10 + N))  # other seeds: the networks do not pair up
    welch = contrast_test([a, b], [seeds, other], np.array([-1.0, 1.0]))
    ref = stats.ttest_ind(b, a, equal_var=False)
    assert welch.kind == "Welch" and welch.t == pytest.approx(ref.statistic) and welch.p == pytest.approx(ref.pvalue)
    trend = contrast_test([a, b, c], [seeds] * 3, Comparison("attenuation", ("a", "b", "c"), "rising").weights())
    slopes = [np.polyfit([0, 1, 2], [x, y, z], 1)[0] for x, y, z in zip(a, b, c)]
    ref = stats.ttest_1samp(slopes, 0.0)
    assert trend.t == pytest.approx(ref.statistic) and trend.p == pytest.approx(ref.pvalue)


def _paper_sweep(out, tweak=None):
    """Every setting of configs/sweeps/all.toml as a fake run, same seeds; ``tweak`` {name: kwargs}."""
    spec = sw.load_sweep("configs/sweeps/all.toml")
    names = [s.name for s in spec.settings]
    noise = lambda: RNG.normal(0, 0.01, N)  # noqa: E731
    att = {n: 0.10 + noise() for n in names}
    shift = {"association_z1": -0.06, "association_z2": -0.03, "executive_z0": -0.08}  # S4a, S4b: reproduced
    shift.update({"single_timescale": 0.05})  # S9b: the opposite of the paper
    shift.update({"units10": -0.04, "units20": -0.03})  # S9a: reproduced
    shift.update({"sensory_w0.001": -0.05, "association_w0.025": -0.05})  # S5 (a), S6 (b): hold
    for n, d in shift.items():
        att[n] = att["baseline"] + d + noise()
    kwargs: dict = {n: {} for n in names}
    # S5 (b) does not hold (sigma unchanged); S8: PE lower (holds), FE unchanged (does not)
    kwargs["sensory_w0.001"] = {"sigma": att["baseline"] + noise(), "pe": 0.5 + noise()}
    kwargs["sensory_w0.025"] = {"base": 0.1 + noise()}  # lower responses in both contexts
    for n, extra in (tweak or {}).items():
        kwargs[n].update(extra)
    for n in names:
        fake_run(out / n, att[n], **kwargs[n])
    figures = [
        {"name": f.name, "kind": f.kind, "title": f.title, "settings": list(f.settings), "labels": list(f.labels)}
        for f in spec.figures
    ]
    fake_state(out, names, figures=figures)
    return names


def _verdicts(out):
    return {v["finding"]: v for v in json.loads((out / "sweep_summary.json").read_text())["verdicts"]}


def test_verdict_table_of_the_papers_findings(tmp_path):
    out = tmp_path / "sweep"
    _paper_sweep(out)
    res = CliRunner().invoke(main, ["sweep-report", str(out)], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    v = _verdicts(out)
    assert list(v) == ["S4a", "S4b", "S5", "S6", "S7", "S8", "S9a", "S9b"]
    expected = {
        "S4a": "reproduced",
        "S4b": "reproduced",
        "S5": "partly",
        "S6": "reproduced",
        "S7": "reproduced",
        "S8": "partly",
        "S9a": "reproduced",
        "S9b": "not reproduced",
    }
    assert {k: x["verdict"] for k, x in v.items()} == expected
    assert "opposite direction" in v["S9b"]["detail"]
    assert "linear trend, paired t(5)" in v["S4a"]["statistic"] and "baseline vs the others" in v["S9a"]["statistic"]
    assert re.fullmatch(
        r"attenuation: baseline 0\.\d{3} ± 0\.\d{3}, executive_z0 −?0\.\d{3} ± 0\.\d{3}", v["S4b"]["measured"]
    )
    md = (out / "sweep_report.md").read_text()
    assert "## Verdicts" in md and "| S9b | multiple timescales beat a single one |" in md
    html = (out / "sweep_report.html").read_text()
    assert "Verdicts" in html and "not reproduced" in html and "<table>" in html


def test_missing_or_failed_settings_are_named(tmp_path):
    out = tmp_path / "sweep"
    for n in ("baseline", "executive_z0", "association_z1"):
        fake_run(out / n, 0.1 + RNG.normal(0, 0.01, N))
    fake_state(out, ["baseline", "executive_z0", "association_z1"], status={"association_z1": "failed"})
    (out / "association_z1" / "history.npz").unlink()
    sw.write_sweep_report(out)
    v = _verdicts(out)
    assert set(v) == {"S4a", "S4b"}  # the others name none of these settings but the baseline
    assert v["S4a"]["verdict"] == "not measured"
    assert v["S4a"]["measured"] == "missing settings: association_z1 (failed); association_z2 (not in this sweep)"
    assert v["S4b"]["verdict"] in ("not reproduced", "reproduced", "partly")


def test_settings_of_the_sweep_file_not_run_yet_say_so(tmp_path):
    """A sweep run setting by setting (--only) names the file's other settings "not run yet",
    not "not in this sweep", and counts them."""
    out = tmp_path / "sweep"
    for n in ("baseline", "executive_z0"):
        fake_run(out / n, 0.1 + RNG.normal(0, 0.01, N))
    state = json.loads(fake_state(out, ["baseline", "executive_z0"]).read_text())
    state["order"] += ["association_z1", "association_z2"]
    (out / "sweep.json").write_text(json.dumps(state))
    sw.write_sweep_report(out)
    v = _verdicts(out)
    assert v["S4a"]["measured"] == "missing settings: association_z1 (not run yet); association_z2 (not run yet)"
    assert v["S4b"]["verdict"] != "not measured"
    assert "settings: 2 done, 2 not run yet." in (out / "sweep_report.md").read_text()


def test_a_running_setting_is_not_judged_on_its_partial_history(tmp_path):
    """Only finished settings are judged: a running one's history ends at its last checkpoint."""
    out = tmp_path / "sweep"
    for n in ("baseline", "executive_z0"):
        fake_run(out / n, 0.1 + RNG.normal(0, 0.01, N))
    for state in ("running", "interrupted"):
        fake_state(out, ["baseline", "executive_z0"], status={"executive_z0": state})
        sw.write_sweep_report(out)
        v = _verdicts(out)
        assert v["S4b"]["verdict"] == "not measured"
        assert v["S4b"]["measured"] == f"missing settings: executive_z0 ({state})"


def test_a_sweep_files_own_finding(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text(
        '[[setting]]\nname = "small"\nset = { "train.epochs" = 1 }\n'
        '[[setting]]\nname = "large"\nset = { "train.epochs" = 2 }\n'
        '[[finding]]\nname = "mine"\nclaim = "larger, more attenuation"\n'
        '[[finding.compare]]\nmeasure = "attenuation"\nsettings = ["small", "large"]\nexpect = "higher"\n'
    )
    spec = sw.load_sweep(path)
    assert [f.name for f in spec.findings] == ["mine"]
    out = tmp_path / "sweep"
    fake_run(out / "small", 0.05 + RNG.normal(0, 0.01, N))
    fake_run(out / "large", 0.15 + RNG.normal(0, 0.01, N))
    fake_state(out, ["small", "large"], findings=[dataclasses.asdict(f) for f in spec.findings])
    sw.write_sweep_report(out)
    assert _verdicts(out)["mine"]["verdict"] == "reproduced"


@pytest.mark.parametrize(
    "table, message",
    [
        (
            'measure = "bogus"\nsettings = ["small", "large"]\nexpect = "higher"',
            r"compare\[0\]\.measure: expected one of",
        ),
        ('measure = "attenuation"\nsettings = ["small", "nope"]\nexpect = "higher"', "no setting named 'nope'"),
        ('measure = "attenuation"\nsettings = ["small", "large"]\nexpect = "rising"', "compares 3 or more"),
        ('measure = "attenuation"\nsettings = ["small", "large"]\nexpect = "up"', r"compare\[0\]\.expect"),
    ],
)
def test_a_bad_finding_is_one_line(tmp_path, table, message):
    path = tmp_path / "mine.toml"
    path.write_text(
        '[[setting]]\nname = "small"\n[[setting]]\nname = "large"\nset = { "train.epochs" = 2 }\n'
        f'[[finding]]\nname = "mine"\nclaim = "c"\n[[finding.compare]]\n{table}\n'
    )
    with pytest.raises(ConfigError, match=message):
        sw.load_sweep(path)


def test_development_figure_per_sensory_area(tmp_path):
    """S5–S7 as Fig. 4c–d draws them: a row per measure and sensory area, not their mean."""
    runs = [setting_data(fake_run(tmp_path / n, [0.1, 0.2], base=b)) for n, b in (("a", 0.2), ("b", 0.4))]
    fig = development_sweep_figure(runs + [None], ["a", "b", "c"], "t", ["", "", "no data yet"])
    axes = np.array(fig.axes).reshape(4, 3)
    labels = [ax.get_ylabel() for ax in axes[:, 0]]
    assert labels == [
        "proprioception\nposterior response",
        "exteroception\nposterior response",
        "proprioception\nprior sigma",
        "exteroception\nprior sigma",
    ]
    # the exteroceptive response panel of setting b shows that area's own curves (self 0.4 at the end)
    self_line = axes[1, 1].lines[0]
    assert self_line.get_ydata()[-1] == pytest.approx(0.4)
    assert not axes[0, 2].lines and axes[0, 2].texts[0].get_text() == "no data yet"

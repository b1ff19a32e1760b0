"""Verdicts: each finding of the supplement against what the sweep measured.

A [`Finding`][pvrnn.sweep.verdict.Finding] is a claim of the paper (Idei et al. 2022, Fig. S4–S9) with the
comparisons that test it, written as data (``PAPER_FINDINGS``; a sweep file adds
its own as ``[[finding]]`` tables, [`finding_from_table`][pvrnn.sweep.verdict.finding_from_table]). Each
[`Comparison`][pvrnn.sweep.verdict.Comparison] names a per-network measure
(``pvrnn.sweep.measures.MEASURES``),
the settings in order and what is expected of them:

* ``higher`` / ``lower`` / ``similar``: two settings, the second against the first
  (the reference, usually the baseline);
* ``rising`` / ``falling``: three or more ordered settings, a linear trend;
* ``peak``: three or more settings, the one named ``peak`` above the others.

The statistic is a contrast of the settings' values with weights ``w`` (−1, +1 for
two settings; the centred positions for a trend; k−1 for the peak and −1 for each
other setting), so one test serves every case:

* *paired* where every setting has the same networks (the same seeds pair up): a
  one-sample t-test of each network's contrast ``Σ w_i x_i`` against 0, with n − 1
  degrees of freedom (for two settings, the paired t-test; for a trend, the test of
  the per-network regression slopes);
* else *Welch*: ``Σ w_i m_i`` over ``sqrt(Σ w_i² s_i² / n_i)`` with the
  Welch–Satterthwaite degrees of freedom (for two settings, Welch's t-test).

p is two-tailed. The rule (``ALPHA`` = 0.05): a directional comparison holds when
the contrast has the expected sign and p < 0.05; ``similar`` ("little effect") holds
when p ≥ 0.05 and the change is at most ``SIMILAR_FRACTION`` (25 %) of the
reference's mean in size. A finding is *reproduced* when all its comparisons hold,
*not reproduced* when none does, and *partly* otherwise; *not measured* when a
setting it needs has no learning history (the row names it).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import stats

from ..config import ConfigError
from .measures import MEASURES, SettingData, measure

__all__ = [
    "ALPHA",
    "SIMILAR_FRACTION",
    "EXPECTATIONS",
    "Comparison",
    "Finding",
    "PAPER_FINDINGS",
    "applicable_findings",
    "finding_from_table",
    "ContrastTest",
    "contrast_test",
    "Verdict",
    "judge",
]

ALPHA = 0.05
SIMILAR_FRACTION = 0.25
EXPECTATIONS = ("higher", "lower", "similar", "rising", "falling", "peak")


@dataclass(frozen=True)
class Comparison:
    """One testable part of a finding: ``measure`` over ``settings`` (in order), as ``expect`` says."""

    measure: str
    settings: tuple[str, ...]
    expect: str
    peak: str = ""

    def weights(self) -> np.ndarray:
        """The contrast's weights, one per setting (see the module)."""
        k = len(self.settings)
        if self.expect in ("rising", "falling"):
            return np.arange(k) - (k - 1) / 2
        if self.expect == "peak":
            return np.array([k - 1.0 if s == self.peak else -1.0 for s in self.settings])
        return np.array([-1.0, 1.0])

    @property
    def sign(self) -> int:
        """The expected sign of the contrast (0: none, for ``similar``)."""
        return {"similar": 0, "lower": -1, "falling": -1}.get(self.expect, 1)


@dataclass(frozen=True)
class Finding:
    """A claim of the paper (or of a sweep file) and the comparisons that test it."""

    name: str
    claim: str
    comparisons: tuple[Comparison, ...]

    @property
    def settings(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(s for c in self.comparisons for s in c.settings))


def _pair(measure_name: str, other: str, expect: str, reference: str = "baseline") -> Comparison:
    return Comparison(measure_name, (reference, other), expect)


#: The supplement's findings, on the setting names of configs/sweeps/*.toml. S4a's trend
#: is over the paper's 1, 2 and 3 units (4 and 5 are beyond the paper: drawn, not judged).
PAPER_FINDINGS: tuple[Finding, ...] = (
    Finding(
        "S4a",
        "fewer association latent units → lower attenuation",
        (Comparison("attenuation", ("association_z1", "association_z2", "baseline"), "rising"),),
    ),
    Finding(
        "S4b",
        "no executive latent unit → attenuation greatly reduced",
        (_pair("attenuation", "executive_z0", "lower"),),
    ),
    Finding(
        "S5",
        "sensory W 0.001 weakens attenuation in both measures; 0.025 reduces responses in both contexts",
        (
            _pair("attenuation", "sensory_w0.001", "lower"),
            _pair("sigma_attenuation", "sensory_w0.001", "lower"),
            _pair("response_self", "sensory_w0.025", "lower"),
            _pair("response_external", "sensory_w0.025", "lower"),
        ),
    ),
    Finding(
        "S6",
        "association W 0.001 has little effect; 0.025 reduces attenuation",
        (_pair("attenuation", "association_w0.001", "similar"), _pair("attenuation", "association_w0.025", "lower")),
    ),
    Finding(
        "S7",
        "executive W in either direction has little effect",
        (_pair("attenuation", "executive_w0.001", "similar"), _pair("attenuation", "executive_w0.025", "similar")),
    ),
    Finding(
        "S8",
        "small sensory W lowers prediction error and free energy",
        (_pair("prediction_error", "sensory_w0.001", "lower"), _pair("free_energy", "sensory_w0.001", "lower")),
    ),
    Finding(
        "S9a",
        "15 deterministic units give the largest attenuation",
        (Comparison("attenuation", ("units10", "baseline", "units20"), "peak", "baseline"),),
    ),
    Finding(
        "S9b",
        "multiple timescales beat a single one",
        (Comparison("attenuation", ("single_timescale", "baseline"), "higher"),),
    ),
)


def applicable_findings(names: Sequence[str], own: Sequence[Finding] = ()) -> tuple[Finding, ...]:
    """The paper's findings that name at least one of the settings ``names`` besides the
    shared ``baseline`` (the rest of their settings then show as missing), followed by
    ``own``, which replace a paper finding of the same name.

    Args:
      names: the sweep's settings.
      own: the sweep file's own findings.
    """
    mine = {f.name for f in own}
    present = set(names) - {"baseline"}
    paper = [f for f in PAPER_FINDINGS if f.name not in mine and present & set(f.settings)]
    return tuple(paper) + tuple(own)


def _fail(where: str, message: str) -> Any:
    raise ConfigError(f"{where}: {message}")


def _comparison_from_table(table: Any, where: str, settings: Sequence[str]) -> Comparison:
    """One ``[[finding.compare]]`` table: ``measure``, ``settings``, ``expect`` (and ``peak``)."""
    if not isinstance(table, dict) or set(table) - {"measure", "settings", "expect", "peak"}:
        _fail(where, f"expected a table of measure, settings, expect (and peak), got {table!r}")
    if table.get("measure") not in MEASURES:
        _fail(f"{where}.measure", f"expected one of {list(MEASURES)}, got {table.get('measure')!r}")
    expect = table.get("expect")
    if expect not in EXPECTATIONS:
        _fail(f"{where}.expect", f"expected one of {list(EXPECTATIONS)}, got {expect!r}")
    names = table.get("settings")
    two = expect in ("higher", "lower", "similar")
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names) or len(set(names)) != len(names):
        _fail(f"{where}.settings", f"expected a list of distinct setting names, got {names!r}")
    if (two and len(names) != 2) or (not two and len(names) < 3):
        _fail(
            f"{where}.settings", f"expect = {expect!r} compares {'2' if two else '3 or more'} settings, got {names!r}"
        )
    for n in names:
        if n not in settings:
            _fail(f"{where}.settings", f"no setting named {n!r}; have {list(settings)}")
    peak = table.get("peak", "")
    if (expect == "peak") != (peak in names):
        _fail(f"{where}.peak", f"expect = 'peak' needs peak = one of its settings (only then), got {peak!r}")
    return Comparison(table["measure"], tuple(names), expect, peak)


def finding_from_table(table: Any, where: str, settings: Sequence[str]) -> Finding:
    """A sweep file's ``[[finding]]`` table (``name``, ``claim``, ``[[finding.compare]]``),
    checked against the sweep's ``settings``; raises [`ConfigError`][pvrnn.errors.ConfigError] naming the key.

    Args:
      table: the ``[[finding]]`` table as read from TOML.
      where: its key in the sweep file, for error messages.
      settings: the sweep's setting names.
    """
    if not isinstance(table, dict) or set(table) - {"name", "claim", "compare"}:
        _fail(where, f"expected a table of name, claim and [[finding.compare]] tables, got {table!r}")
    name, claim, parts = table.get("name"), table.get("claim", ""), table.get("compare")
    if not isinstance(name, str) or not name or not isinstance(claim, str):
        _fail(where, f"expected a name and a claim (strings), got {name!r} and {claim!r}")
    if not isinstance(parts, list) or not parts:
        _fail(f"{where}.compare", "expected one or more [[finding.compare]] tables")
    comparisons = tuple(_comparison_from_table(t, f"{where}.compare[{i}]", settings) for i, t in enumerate(parts))
    return Finding(name, claim, comparisons)


# ------------------------------------------------------------------ the test


@dataclass(frozen=True)
class ContrastTest:
    """The test of one comparison: ``kind`` (paired | Welch), the contrast ``estimate``, t, df, p, n."""

    kind: str
    estimate: float
    t: float
    df: float
    p: float
    n: int


def contrast_test(values: Sequence[np.ndarray], seeds: Sequence[tuple[int, ...]], weights: np.ndarray) -> ContrastTest:
    """Test ``Σ w_i x_i = 0`` over settings; ``values[i]``: (N_i,) per network, ``seeds[i]`` theirs.

    Paired (per-network contrasts, one-sample t-test) when every setting has the same
    seeds; else Welch. Needs 2 networks per setting; NaN statistics otherwise.

    Args:
      values: per setting (N_i,) the per-network values.
      seeds: per setting its networks' seeds.
      weights: (settings,) the contrast's weights w_i.
    """
    values = [np.asarray(v, np.float64) for v in values]
    if any(v.size < 2 for v in values):
        estimate = float(np.dot(weights, [v.mean() if v.size else np.nan for v in values]))
        return ContrastTest("–", estimate, math.nan, math.nan, math.nan, 0)
    if all(tuple(s) == tuple(seeds[0]) for s in seeds):
        c = np.sum([w * v for w, v in zip(weights, values)], axis=0)
        if np.std(c) <= 1e-12 * max(1.0, abs(float(c.mean()))):  # no spread to test against
            return ContrastTest("paired", float(c.mean()), math.nan, c.size - 1, math.nan, c.size)
        res = stats.ttest_1samp(c, 0.0)
        return ContrastTest("paired", float(c.mean()), float(res.statistic), c.size - 1, float(res.pvalue), c.size)
    parts = np.array([w * w * v.var(ddof=1) / v.size for w, v in zip(weights, values)])
    estimate = float(np.dot(weights, [v.mean() for v in values]))
    se = math.sqrt(parts.sum())
    if se == 0:
        return ContrastTest("Welch", estimate, math.nan, math.nan, math.nan, sum(v.size for v in values))
    df = parts.sum() ** 2 / sum(p * p / (v.size - 1) for p, v in zip(parts, values))
    t = estimate / se
    return ContrastTest("Welch", estimate, t, float(df), float(2 * stats.t.sf(abs(t), df)), sum(v.size for v in values))


# ------------------------------------------------------------------ the verdict


@dataclass(frozen=True)
class Verdict:
    """One row of the verdict table.

    Attributes:
      finding: what was judged.
      verdict: ``reproduced``, ``partly``, ``not reproduced`` or ``not measured``.
      measured: per comparison, mean ± sd over networks of each setting (text).
      statistic: per comparison, the test (text).
      detail: per comparison, whether it holds and why (text).
      tests: per comparison its [`ContrastTest`][pvrnn.sweep.verdict.ContrastTest], None where not measured.
    """

    finding: Finding
    verdict: str
    measured: str
    statistic: str
    detail: str
    tests: tuple[ContrastTest | None, ...]

    def to_dict(self) -> dict:
        """Plain data for ``sweep_summary.json``."""
        return {
            "finding": self.finding.name,
            "claim": self.finding.claim,
            "verdict": self.verdict,
            "measured": self.measured,
            "statistic": self.statistic,
            "detail": self.detail,
            "comparisons": [
                {
                    "measure": c.measure,
                    "settings": list(c.settings),
                    "expect": c.expect,
                    **({"peak": c.peak} if c.peak else {}),
                    "test": None if t is None else t.__dict__,
                }
                for c, t in zip(self.finding.comparisons, self.tests)
            ],
        }


def _num(x: float, fmt: str = ".3g") -> str:
    return format(x, fmt).replace("-", "−") if math.isfinite(x) else "–"


def _holds(comp: Comparison, test: ContrastTest, reference_mean: float) -> tuple[bool, str]:
    """Whether one comparison holds by the module's rule, and why in a few words."""
    if not math.isfinite(test.p):
        return False, "no test (fewer than 2 networks, or no spread)"
    if comp.sign == 0:
        small = abs(test.estimate) <= SIMILAR_FRACTION * abs(reference_mean)
        if test.p >= ALPHA and small:
            return True, "holds (no significant change, within 25 % of the reference)"
        return False, f"changed ({'p < 0.05' if test.p < ALPHA else 'by more than 25 % of the reference'})"
    if np.sign(test.estimate) != comp.sign:
        return False, "opposite direction"
    return (True, "holds") if test.p < ALPHA else (False, "direction right, p ≥ 0.05")


def _statistic_text(comp: Comparison, test: ContrastTest) -> str:
    what = {"rising": "linear trend, ", "falling": "linear trend, ", "peak": f"{comp.peak} vs the others, "}
    delta = f"Δ = {_num(test.estimate)}, " if len(comp.settings) == 2 else ""
    test_text = f"{test.kind} t({_num(test.df, '.3g')}) = {_num(test.t, '.2f')}, p = {_num(test.p)}"
    return f"{what.get(comp.expect, '')}{delta}{test_text}"


def _overall(holds: Sequence[bool]) -> str:
    if all(holds):
        return "reproduced"
    return "partly" if any(holds) else "not reproduced"


def judge(finding: Finding, data: Mapping[str, SettingData | None], why_missing: Mapping[str, str]) -> Verdict:
    """The verdict of ``finding`` from each setting's data (None: none yet; ``why_missing`` says why).

    Args:
      finding: the finding.
      data: per setting its [`SettingData`][pvrnn.sweep.measures.SettingData], None when none yet.
      why_missing: per setting without data, why.
    """
    absent = [s for s in finding.settings if data.get(s) is None]
    if absent:
        text = "; ".join(f"{s} ({why_missing.get(s, 'not in this sweep')})" for s in absent)
        return Verdict(
            finding, "not measured", f"missing settings: {text}", "–", "–", (None,) * len(finding.comparisons)
        )
    measured, statistic, detail, tests, holds = [], [], [], [], []
    for i, comp in enumerate(finding.comparisons):
        tag = f"({chr(ord('a') + i)}) " if len(finding.comparisons) > 1 else ""
        values = [measure(data[s], comp.measure) for s in comp.settings]  # type: ignore[arg-type]
        seeds = [data[s].seeds for s in comp.settings]  # type: ignore[union-attr]
        test = contrast_test(values, seeds, comp.weights())
        ok, why = _holds(comp, test, float(values[0].mean()))
        parts = ", ".join(
            f"{s} {_num(v.mean(), '.3f')} ± {_num(v.std(ddof=1) if v.size > 1 else math.nan, '.3f')}"
            for s, v in zip(comp.settings, values)
        )
        measured.append(f"{tag}{comp.measure}: {parts}")
        statistic.append(tag + _statistic_text(comp, test))
        detail.append(tag + why)
        tests.append(test)
        holds.append(ok)
    return Verdict(finding, _overall(holds), "; ".join(measured), "; ".join(statistic), "; ".join(detail), tuple(tests))

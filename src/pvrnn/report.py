"""A run directory's report (docs/model.md#analyses, docs/model.md#figures).

A run directory may hold ``config.json``, ``history.npz`` (learning), ``test_results.npz``
(test phase; ``test_results_<weighting>.npz`` under the other executive-KL weightings),
``stages.json`` (timings written by [`pvrnn.pipeline`][pvrnn.pipeline]) and ``provenance.json``.
[`write_report`][pvrnn.report.write_report] reads them once ([`pvrnn.summary.load_run`][pvrnn.summary.load_run]),
computes the
statistics once ([`pvrnn.summary.RunSummary`][pvrnn.summary.RunSummary]), draws every figure into
``figures/`` and writes ``report.md``, ``summary.json`` and ``report.html``, a
self-contained page ([`report_html`][pvrnn.report.report_html]: tables, each figure embedded beside the
table it illustrates, the config). Both texts write the same tables and sentences
(``*_table``, ``*_sentence``), built from the summary, so they state the same numbers
in the same format; [`pvrnn.report_page`][pvrnn.report_page] renders them. The paper's numbers come
from [`pvrnn.paper`][pvrnn.paper].
"""

from __future__ import annotations

import functools
import json
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np

from . import figures
from . import report_page as page
from .analysis import MIN_RANK_PAIRS, RankCorrelation
from .environment import environment_kind
from .errors import CheckpointError
from .files import atomic_write, write_text
from .paper import CITATION, PUBLISHED_TRAINING, paper_test_text
from .report_page import Table
from .summary import (
    LearningSummary,
    RunFiles,
    RunSummary,
    SwitchCorrelation,
    TestSummary,
    WeightingSummary,
    analyze,
    load_run,
)

__all__ = [
    "RunSummary",
    "TEST_CAPTION",
    "t_test_table",
    "difference_sentence",
    "test_area_table",
    "free_energy_sentence",
    "executive_flips_sentence",
    "learning_table",
    "learning_sentences",
    "per_network_table",
    "PER_NETWORK_CAPTION",
    "switch_correlation_sentence",
    "switch_correlation_sentences",
    "stages_table",
    "provenance_sentence",
    "WEIGHTING_NAMES",
    "WEIGHTINGS_HEADING",
    "WEIGHTINGS_CAPTION",
    "weightings_table",
    "run_markdown",
    "analyze_run",
    "draw_figures",
    "TEST_FIGURES",
    "LEARNING_FIGURES",
    "report_html",
    "write_report",
    "export_report",
]


def analyze_run(run_dir: str | Path, formula: str = "paper") -> RunSummary:
    """The statistics of a run directory ([`pvrnn.summary.analyze_run`][pvrnn.summary.analyze_run]).

    Args:
      run_dir: the run directory.
      formula: ``"paper"`` or ``"published"``: which formulas of the measures.
    """
    return analyze(load_run(run_dir), formula)


# The tables and sentences below are the report's content; report.md and report.html
# both write them, so the two state the same numbers in the same format.

#: What the paired t-tests of the test phase compare.
TEST_CAPTION = (
    "Paired two-tailed t-tests over networks, self-produced vs externally produced context "
    "(mean over the sensory areas and trials)"
)


def t_test_table(test: TestSummary) -> Table:
    """The test phase's paired t-tests, one row per measure, beside the paper's.

    Args:
      test: the run's [`TestSummary`][pvrnn.summary.TestSummary].
    """
    rows = []
    for name, s in test.tests.items():
        t = s.test
        rows.append(
            (
                name,
                f"{t.mean_a:.4f} ± {s.sd_a:.4f}",
                f"{t.mean_b:.4f} ± {s.sd_b:.4f}",
                f"{t.t:.2f}",
                f"{t.df}",
                f"{t.p:.3g}",
                f"{t.cohen_dz:.2f}",
                paper_test_text(name),
            )
        )
    return Table(
        ("measure", "self (mean ± sd)", "external (mean ± sd)", "t", "df", "p", "Cohen d_z", "paper"),
        tuple(rows),
        empty="(a paired t-test needs at least 2 networks)",
    )


def difference_sentence(test: TestSummary) -> str:
    """The mean paired difference self − external of each measure with its 95 % confidence interval.

    Args:
      test: the run's [`TestSummary`][pvrnn.summary.TestSummary].
    """
    if not test.tests:
        return ""
    parts = [
        f"{name} {s.test.mean_difference:.4f} [{s.test.ci_low:.4f}, {s.test.ci_high:.4f}]"
        for name, s in test.tests.items()
    ]
    return (
        "Paired difference self − external, mean over networks with its 95 % confidence interval "
        "(an interval below 0 is attenuation): " + "; ".join(parts) + "."
    )


def test_area_table(test: TestSummary) -> Table:
    """The test phase's posterior response and prior sigma per area and context.

    Args:
      test: the run's [`TestSummary`][pvrnn.summary.TestSummary].
    """
    rows = tuple(
        (
            a,
            f"{v.response['self']:.4f}",
            f"{v.response['external']:.4f}",
            f"{v.sigma['self']:.4f}",
            f"{v.sigma['external']:.4f}",
        )
        for a, v in test.areas.items()
    )
    return Table(("area", "response self", "response external", "prior σ self", "prior σ external"), rows)


def free_energy_sentence(test: TestSummary) -> str:
    """The test phase's free energy per step, mean over all trials in each context.

    Args:
      test: the run's [`TestSummary`][pvrnn.summary.TestSummary].
    """
    return "Free energy per step, context means over all trials: " + ", ".join(
        f"{c} {m:.4f}" for c, m in test.free_energy_context_means.items()
    )


def executive_flips_sentence(test: TestSummary) -> str:
    """In how many trials the executive posterior mean changes sign soon after the switch.

    Args:
      test: the run's [`TestSummary`][pvrnn.summary.TestSummary].
    """
    return (
        f"Executive posterior mean changes sign within 30 steps after the switch in "
        f"{test.executive_flips} of {test.networks * test.trials} trials."
    )


def learning_table(learning: LearningSummary) -> Table:
    """Posterior response and prior sigma per area on the training data at the last
    epoch, beside the published network's (``pvrnn.paper.PUBLISHED_TRAINING``).

    Args:
      learning: the run's [`LearningSummary`][pvrnn.summary.LearningSummary].
    """
    rows = []
    for a, v in learning.areas.items():
        ref = PUBLISHED_TRAINING["posterior response"].get(a)
        refs = PUBLISHED_TRAINING["prior sigma"].get(a)
        note = f"response {ref[0]}/{ref[1]}, σ {refs[0]}/{refs[1]}" if ref and refs else ""
        rows.append(
            (
                a,
                f"{v.response['self']:.4f}",
                f"{v.response['external']:.4f}",
                f"{v.sigma['self']:.4f}",
                f"{v.sigma['external']:.4f}",
                note,
            )
        )
    return Table(
        (
            "area",
            "response self",
            "response external",
            "prior σ self",
            "prior σ external",
            "published network (epoch 200,000)",
        ),
        tuple(rows),
    )


def learning_sentences(learning: LearningSummary) -> list[str]:
    """Executive distance, attenuation levels, prediction error and free energy at the last epoch.

    Args:
      learning: the run's [`LearningSummary`][pvrnn.summary.LearningSummary].
    """
    lv = learning
    return [
        f"Executive distance (mean over networks): {lv.executive_distance:.3f}; "
        f"attenuation level (external − self sensory response) per network: "
        + ", ".join(f"{x:.3f}" for x in lv.attenuation_level),
        f"Prediction error per sequence: self {lv.prediction_error['self']:.3f}, external "
        f"{lv.prediction_error['external']:.3f}; free energy per sequence: self "
        f"{lv.free_energy['self']:.3f}, external {lv.free_energy['external']:.3f}",
    ]


#: What the per-network table shows.
PER_NETWORK_CAPTION = (
    "Per network: how far its executive separated the contexts at the end of learning (executive distance "
    "|median μ self − median μ external| of the executive posterior over the training sequences, and its "
    "posterior σ, mean over the sequences), its attenuation level (external − self sensory posterior response "
    "on the training data), and in how many test trials the executive posterior mean changed sign within 30 "
    "steps of the switch under each executive-KL weighting"
)


def _cell(values: list | None, i: int, fmt: str) -> str:
    return format(values[i], fmt) if values is not None and i < len(values) else "–"


def per_network_table(learning: LearningSummary | None, weightings: dict[str, WeightingSummary]) -> Table | None:
    """One row per network (``PER_NETWORK_CAPTION``); None when the run records none
    of it per network.

    Args:
      learning: the run's [`LearningSummary`][pvrnn.summary.LearningSummary], None without a learning history.
      weightings: the test phase's [`WeightingSummary`][pvrnn.summary.WeightingSummary] by executive-KL weighting label.
    """
    switching = {k: w for k, w in weightings.items() if w.executive_flips_per_network is not None}
    has_executive = learning is not None and learning.executive_distance_per_network is not None
    if not switching and not has_executive:
        return None
    networks = learning.networks if learning is not None else next(iter(switching.values())).networks
    rows = []
    for i in range(networks):
        cells = [f"network {i}"]
        if learning is not None:
            cells += [
                _cell(learning.executive_distance_per_network, i, ".3f"),
                _cell(learning.executive_sigma_per_network, i, ".3f"),
                _cell(learning.attenuation_level, i, ".3f"),
            ]
        for w in switching.values():
            assert w.executive_flips_per_network is not None  # kept by the filter above
            cells.append(f"{_cell(w.executive_flips_per_network, i, 'd')} of {w.trials}")
        rows.append(tuple(cells))
    headers = ["network"]
    if learning is not None:
        headers += ["executive distance", "executive σ^q", "attenuation level"]
    headers += [f"switches ({WEIGHTING_SHORT.get(k, k)})" for k in switching]
    return Table(tuple(headers), tuple(rows))


def _rank_text(r: RankCorrelation, flips: list[int] | None, name: str) -> str:
    """ρ and p of one rank correlation, or why there is none."""
    if r.defined:
        return f"ρ = {r.rho:.2f}, p = {r.p:.2g}"
    if flips is not None and len(set(flips)) == 1:
        return f"ρ undefined (every network switched in {flips[0]} trials)"
    return f"ρ undefined (the same {name} in every network, or one not a number)"


def switch_correlation_sentence(label: str, correlation: SwitchCorrelation, flips: list[int] | None = None) -> str:
    """Whether one weighting's switches follow the executive's separation: Spearman's ρ of
    the per-network switch count with the executive distance and σ^q at the end of learning,
    or why there is none (fewer than 3 networks, σ^q not recorded, a constant measure).

    Args:
      label: the executive-KL weighting's label (``once``, ``every_step``, ``published``).
      correlation: its [`SwitchCorrelation`][pvrnn.summary.SwitchCorrelation].
      flips: (N,) the weighting's switch count per network, to say which measure is constant.
    """
    head = f"Switches ({WEIGHTING_SHORT.get(label, label)})"
    n = correlation.networks
    if n < MIN_RANK_PAIRS:
        return (
            f"{head} vs the executive at the end of learning: no rank correlation with "
            f"{n} network{'s' if n != 1 else ''} (it needs {MIN_RANK_PAIRS})."
        )
    by_distance = _rank_text(correlation.distance, flips, "executive distance")
    if correlation.sigma is None:
        by_sigma = "not recorded in this run's learning history (an older pvrnn)"
    else:
        by_sigma = _rank_text(correlation.sigma, flips, "executive σ^q")
    return f"{head} vs executive distance: Spearman {by_distance}; vs executive σ^q: {by_sigma}; {n} networks."


def switch_correlation_sentences(summary: RunSummary) -> list[str]:
    """[`switch_correlation_sentence`][pvrnn.report.switch_correlation_sentence] of every
    weighting the summary correlates, in the weightings' order.

    Args:
      summary: the run's [`RunSummary`][pvrnn.summary.RunSummary].
    """
    out = []
    for label, correlation in summary.switch_correlations.items():
        w = summary.weightings.get(label)
        out.append(switch_correlation_sentence(label, correlation, w.executive_flips_per_network if w else None))
    return out


def stages_table(stages: dict) -> Table:
    """Seconds per stage of ``pvrnn reproduce``; the stage still running has none yet.

    Args:
      stages: ``stages.json``'s content: per stage a dict with its ``seconds``.
    """
    rows = []
    for k, v in stages.items():
        sec = v.get("seconds", float("nan"))
        rows.append((k, f"{sec:.1f}" if np.isfinite(sec) else "(this stage)"))
    return Table(("stage", "seconds"), tuple(rows))


def provenance_sentence(summary: RunSummary) -> str:
    """The command and the git commit that made the run, as recorded.

    Args:
      summary: the run's [`RunSummary`][pvrnn.summary.RunSummary].
    """
    command = summary.command if summary.command else "(not recorded)"
    commit = summary.git_commit if summary.git_commit else "(not recorded)"
    return f"Command: {command}; pvrnn git commit: {commit}."


#: How each executive-KL weighting of the test phase is described in reports.
WEIGHTING_NAMES = {
    "once": "once per window",
    "every_step": "at every window step",
    "published": "published code (steps 0, 2, 4, 6, 8 of the first window, every step later; "
    "with its other test-phase quirks)",
}
#: The same, short, for column headers.
WEIGHTING_SHORT = {"once": "once", "every_step": "every step", "published": "published code"}
WEIGHTINGS_HEADING = "Does the conclusion depend on the executive-KL weighting?"
WEIGHTINGS_CAPTION = (
    "The same networks and test trajectories, with the executive's KL counted in the window's "
    "free energy in different ways (docs/semantics.md). Sensory means over networks; paired t-tests "
    "self vs external over networks."
)


def weightings_table(weightings: dict[str, WeightingSummary]) -> Table:
    """One row per executive-KL weighting.

    Args:
      weightings: the test phase's [`WeightingSummary`][pvrnn.summary.WeightingSummary] by executive-KL weighting label.
    """
    rows = []
    for label, w in weightings.items():
        cells = [WEIGHTING_NAMES.get(label, label)]
        for v in (w.response, w.sigma):
            cells.append(f"{v['self']:.4f} / {v['external']:.4f}")
            cells.append(f"t({v['df']}) = {v['t']:.2f}, p = {v['p']:.3g}" if "t" in v else "(one network)")
        rows.append((*cells, f"{w.executive_flips} of {w.networks * w.trials} trials"))
    return Table(
        (
            "executive KL counted",
            "response self / external",
            "t, p",
            "prior σ self / external",
            "t, p",
            "executive changes sign within 30 steps of the switch",
        ),
        tuple(rows),
    )


def _banner_markdown(summary: RunSummary) -> list[str]:
    reasons = summary.underpowered()
    if not reasons:
        return []
    return ["> **An underpowered run; read its statistics with care:** " + "; ".join(reasons) + ".", ""]


def _test_markdown(t: TestSummary) -> list[str]:
    difference = difference_sentence(t)
    return [
        f"## Test phase ({t.networks} networks × {t.trials} trials, switch at step {t.switch_step})",
        "",
        TEST_CAPTION + ":",
        "",
        *t_test_table(t).markdown(),
        "",
        *([difference, ""] if difference else []),
        "Per area (mean over networks and trials):",
        "",
        *test_area_table(t).markdown(),
        "",
        free_energy_sentence(t),
        executive_flips_sentence(t),
        "",
    ]


def run_markdown(summary: RunSummary) -> str:
    """The report's text as Markdown (``report.md``, before its figures).

    Args:
      summary: the run's [`RunSummary`][pvrnn.summary.RunSummary].
    """
    out = ["# pvrnn run summary", "", *_banner_markdown(summary), provenance_sentence(summary), ""]
    if summary.test:
        out += _test_markdown(summary.test)
    if len(summary.weightings) > 1:
        out += [
            "## " + WEIGHTINGS_HEADING,
            "",
            WEIGHTINGS_CAPTION,
            "",
            *weightings_table(summary.weightings).markdown(),
        ]
        out += [""]
    if summary.learning:
        lv = summary.learning
        out += [
            f"## Learning (epoch {lv.epoch}, {lv.networks} networks; formula: {summary.formula})",
            "",
            *learning_table(lv).markdown(),
            "",
            *learning_sentences(lv),
            "",
        ]
    networks = per_network_table(summary.learning, summary.weightings)
    if networks is not None:
        out += ["## Per network", "", PER_NETWORK_CAPTION + ".", "", *networks.markdown(), ""]
        correlations = switch_correlation_sentences(summary)
        out += [*correlations, ""] if correlations else []
    if summary.stages:
        out += ["## Stages", "", *stages_table(summary.stages).markdown(), ""]
    out += ["## Versions", "", ", ".join(f"{k} {v}" for k, v in summary.versions.items()), ""]
    return "\n".join(out)


# ------------------------------------------------------------------ figures


def _trial_of(records: Any, model: Any) -> dict[str, np.ndarray]:
    """Network 0, trial 0 of the test records, as the arrays
    [`pvrnn.figures.trial_figure`][pvrnn.figures.trial_figure] draws."""
    trial = {"executive_mu": np.asarray(records.executive_mu)[0, :, 0]}
    for a, q, qs, p, ps in zip(
        model.areas, records.posterior_mu, records.posterior_sigma, records.prior_mu, records.prior_sigma
    ):
        trial[f"posterior_mu.{a.name}"] = np.asarray(q)[0, :, 0]
        trial[f"posterior_sigma.{a.name}"] = np.asarray(qs)[0, :, 0]
        trial[f"prior_mu.{a.name}"] = np.asarray(p)[0, :, 0]
        trial[f"prior_sigma.{a.name}"] = np.asarray(ps)[0, :, 0]
    for s, pe in zip(model.sensory, records.prediction_error):
        trial[f"prediction_error.{s.name}"] = np.asarray(pe)[0, :, 0]
    return trial


def _environment_trial(record: Any) -> dict[str, np.ndarray]:
    """Network 0, trial 0 of the environment's record (a dataclass or a namespace of (N, T, K, ...) arrays)."""
    return {k: np.asarray(v)[0, :, 0] for k, v in vars(record).items() if np.ndim(v) >= 3}


def _test_figures(files: RunFiles, test: TestSummary, out: Path, animation: bool) -> dict[str, Path]:
    """Fig. 2 (with the environment's panels), Fig. 3, Fig. 4a–b and the environment's animation."""
    assert files.main is not None  # a test summary comes from test results
    results, tconfig = files.results[files.main]
    model, records = tconfig.model, results.records
    kind = environment_kind(tconfig.environment.kind)
    env_trial = _environment_trial(results.environment)
    panels = kind.trial_panels(env_trial, tconfig.environment, model) if kind.trial_panels else []
    names = ([a.name for a in model.areas], [s.name for s in model.sensory])
    fig = figures.trial_figure(_trial_of(records, model), *names, test.switch_step, "network 0, trial 0", panels)
    made = {"fig2_trial": figures.save_figure(fig, out / "fig2_trial")[0]}
    fe = figures.free_energy_figure(np.asarray(records.free_energy), test.spans)
    made["fig3_free_energy"] = figures.save_figure(fe, out / "fig3_free_energy")[0]
    if test.tests:
        boxes = figures.paired_boxplots(test.boxes(), {k: v.test for k, v in test.tests.items()})
        made["fig4ab_boxplots"] = figures.save_figure(boxes, out / "fig4ab_boxplots")[0]
    if animation and kind.animation is not None:
        prediction = {s.name: np.asarray(p)[0, :, 0] for s, p in zip(model.sensory, records.prediction)}
        made["video_s1"] = kind.animation(
            out / "video_s1.gif", env_trial, prediction, tconfig.environment, tconfig.test, model
        )
    return made


def _learning_figures(files: RunFiles, out: Path) -> dict[str, Path]:
    """Fig. 4c–d, S3a–b, S3c and S8 from the learning history."""
    from . import analysis

    assert files.history is not None
    model, history = files.config.model, files.history
    v, is_self, ep = history.values, history.is_self, history.epochs

    def dev(key: str) -> dict[str, np.ndarray]:
        return analysis.development_by_context(v[key], is_self)

    made: dict[str, Path] = {}
    sens = [s.name for s in model.sensory]
    series = {m: {s: dev(f"{m}.{s}") for s in sens} for m in ("posterior_response", "prior_sigma")}
    made["fig4cd_development"] = figures.save_figure(
        figures.development_figure(ep, series), out / "fig4cd_development"
    )[0]
    an = model.association.name
    assoc = {m: {an: dev(f"{m}.{an}")} for m in ("posterior_response", "prior_sigma")}
    made["figS3ab_association"] = figures.save_figure(
        figures.development_figure(ep, assoc), out / "figS3ab_association"
    )[0]
    if model.executive_z_units:
        made["figS3c_executive"] = figures.save_figure(
            figures.executive_figure(ep, v["executive_mu"], is_self), out / "figS3c_executive"
        )[0]
    made["figS8_learning"] = figures.save_figure(
        figures.learning_curves_figure(ep, dev("prediction_error"), dev("free_energy")), out / "figS8_learning"
    )[0]
    return made


def draw_figures(files: RunFiles, summary: RunSummary, animation: bool = True) -> dict[str, Path]:
    """Every figure the run's files allow, into ``run_dir/figures``; returns {name: png (or gif)}.

    The one-trial figure gets the environment's panels and the animation is the
    environment's ([`pvrnn.environment.EnvironmentKind`][pvrnn.environment.EnvironmentKind]), where it has them.

    Args:
      files: the run's files, read once ([`RunFiles`][pvrnn.summary.RunFiles]).
      summary: their [`RunSummary`][pvrnn.summary.RunSummary].
      animation: also draw the trial's animation (a GIF; the slowest figure).
    """
    out = files.run_dir / "figures"
    made: dict[str, Path] = {}
    if summary.test is not None and files.main is not None:
        made.update(_test_figures(files, summary.test, out, animation))
    if files.history is not None:
        made.update(_learning_figures(files, out))
    return made


# ------------------------------------------------------------------ the page

#: Where the page shows each figure: beside the table it illustrates, in its section.
#: A figure named in neither list (a new one) goes under "Other figures".
TEST_FIGURES = ("fig4ab_boxplots", "fig3_free_energy", "fig2_trial", "video_s1")
LEARNING_FIGURES = ("fig4cd_development", "figS3ab_association", "figS3c_executive", "figS8_learning")


def _span_text(span) -> str:
    """Steps ``[a, b)`` as text, e.g. "steps 0–99"."""
    return f"steps {span[0]}–{span[1] - 1}"


def _test_parts(test: TestSummary, figure: Callable[[str], str]) -> list[str]:
    """The test-phase section of the page; ``figure(name)`` gives a figure's HTML or ""."""
    spans = "; ".join(f"{c}: {_span_text(s)}" for c, s in test.spans.items())
    explain = (
        "Each network acts on the test trajectories in its environment by active inference while it "
        f"infers its posteriors online over a sliding window ({spans}). Sensory attenuation shows as a lower "
        "sensory posterior response (the mean step-to-step change |Δμ^q| of the sensory posteriors) and a "
        "lower sensory prior sigma (the mean σ^p of the sensory priors) in the self-produced context "
        "(docs/model.md#analyses)."
    )
    paper = f"The paper's column is {CITATION}, over 10 networks."
    difference = difference_sentence(test)
    return [
        page.paragraph(explain, "explain"),
        page.side_by_side(
            page.table_html(t_test_table(test), f"{TEST_CAPTION}. {paper}")
            + (page.paragraph(difference) if difference else ""),
            figure("fig4ab_boxplots"),
        ),
        page.subheading("Per area, and the free energy"),
        page.side_by_side(
            page.table_html(
                test_area_table(test),
                "Posterior response and prior sigma of every area, mean over networks and trials.",
            )
            + page.paragraph(free_energy_sentence(test))
            + page.paragraph(executive_flips_sentence(test)),
            figure("fig3_free_energy"),
        ),
        page.subheading("One trial"),
        page.side_by_side("", figure("fig2_trial"), figure("video_s1")),
    ]


def _learning_parts(learning: LearningSummary, formula: str, figure: Callable[[str], str]) -> list[str]:
    """The learning section of the page; ``figure(name)`` gives a figure's HTML or ""."""
    explain = (
        "Posterior response and prior sigma on the training sequences at the last recorded epoch, per context "
        f"(analysis formula: {formula}, docs/semantics.md#the-analysis-formulas). A network's attenuation "
        "level is its sensory posterior response in the externally produced context minus that in the "
        "self-produced one; positive values mean attenuation."
    )
    return [
        page.paragraph(explain, "explain"),
        page.side_by_side(
            page.table_html(
                learning_table(learning),
                "Per area at the last epoch: mean over networks; the published network's values are self/external.",
            )
            + "".join(page.paragraph(s) for s in learning_sentences(learning)),
            figure("fig4cd_development"),
        ),
        page.side_by_side("", figure("figS3ab_association"), figure("figS3c_executive")),
        page.side_by_side("", figure("figS8_learning")),
    ]


def _weighting_section(summary: RunSummary) -> tuple[str, str, list[str]]:
    """The section comparing the executive-KL weightings."""
    parts = [
        page.paragraph(f"{WEIGHTINGS_HEADING} {WEIGHTINGS_CAPTION}", "explain"),
        page.table_html(
            weightings_table(summary.weightings),
            "Sensory posterior response and prior sigma under "
            "each weighting: means over networks, paired t-tests self vs external.",
        ),
    ]
    return ("executive-kl", "The executive-KL weighting", parts)


def _sections(summary: RunSummary, figure: Callable[[str], str], figure_names: list[str]) -> list:
    """The page's sections, in order, each ``(anchor, heading, parts)``."""
    sections: list = []
    if summary.test:
        t = summary.test
        heading = f"Test phase: {t.networks} networks × {t.trials} trials, switch at step {t.switch_step}"
        sections.append(("test-phase", heading, _test_parts(t, figure)))
    if len(summary.weightings) > 1:
        sections.append(_weighting_section(summary))
    if summary.learning:
        lv = summary.learning
        heading = f"Learning: epoch {lv.epoch}, {lv.networks} networks"
        sections.append(("learning", heading, _learning_parts(lv, summary.formula, figure)))
    networks = per_network_table(summary.learning, summary.weightings)
    if networks is not None:
        parts = [page.table_html(networks, PER_NETWORK_CAPTION + ".")]
        parts += [page.paragraph(text) for text in switch_correlation_sentences(summary)]
        sections.append(("per-network", "Per network", parts))
    others = [name for name in figure_names if name not in TEST_FIGURES + LEARNING_FIGURES]
    if others:
        sections.append(("other-figures", "Other figures", [page.side_by_side("", *map(figure, others))]))
    if summary.stages:
        caption = "Wall-clock seconds of each stage of pvrnn reproduce."
        sections.append(("stages", "Stages", [page.table_html(stages_table(summary.stages), caption)]))
    settings = page.collapsible("Every setting of the run (config.json)", page.definition_list(summary.config))
    sections.append(("configuration", "Configuration", [settings]))
    sections.append(("versions", "Versions", [page.definition_list(summary.versions)]))
    return sections


def _provenance_html(summary: RunSummary) -> str:
    """[`provenance_sentence`][pvrnn.report.provenance_sentence] with the command and commit as code, which may wrap
    anywhere on a phone."""
    command = f"<code>{page.escape(summary.command)}</code>" if summary.command else "(not recorded)"
    commit = f"<code>{page.escape(summary.git_commit)}</code>" if summary.git_commit else "(not recorded)"
    return f"<p>Command: {command}; pvrnn git commit: {commit}.</p>"


def report_html(summary: RunSummary, figure_files: dict[str, Path], run_dir: Path) -> str:
    """The self-contained ``report.html`` of ``summary``, with ``figure_files``
    ({name: PNG or GIF}, as [`draw_figures`][pvrnn.report.draw_figures] returns) embedded beside their tables.

    Args:
      summary: the run's [`RunSummary`][pvrnn.summary.RunSummary].
      figure_files: {name: PNG or GIF file}.
      run_dir: the run directory.
    """

    def figure(name: str) -> str:
        return page.figure_html(name, figure_files[name]) if name in figure_files else ""

    reasons = summary.underpowered()
    banner = page.banner("An underpowered run; read its statistics with care: " + "; ".join(reasons) + ".")
    header = (
        (banner if reasons else "")
        + f"<p>Run directory <code>{page.escape(run_dir)}</code>. Idei et al., Emergence of sensory "
        "attenuation based upon the free-energy principle, Sci. Rep. 12:14542 (2022); the model and the "
        "analyses: docs/model.md.</p>" + _provenance_html(summary)
    )
    return page.page(f"pvrnn report: {run_dir.name}", header, _sections(summary, figure, list(figure_files)))


def write_report(run_dir: str | Path, formula: str = "paper", animation: bool = True) -> Path:
    """Figures, ``report.md``, ``summary.json`` and a self-contained ``report.html``, from
    the run's files read once.

    Args:
      run_dir: the run directory; the report is written into it.
      formula: ``"paper"`` or ``"published"``: which formulas of the measures.
      animation: also draw the trial's animation (a GIF).
    """
    files = load_run(run_dir)
    summary = analyze(files, formula)
    made = draw_figures(files, summary, animation)
    md = run_markdown(summary)
    md_figs = "\n".join(f"![{k}](figures/{p.name})" for k, p in made.items())
    run_dir = files.run_dir
    write_text(run_dir / "report.md", md + "\n## Figures\n\n" + md_figs + "\n")
    write_text(run_dir / "summary.json", json.dumps(summary.to_dict(), indent=2, default=float))
    return write_text(run_dir / "report.html", report_html(summary, made, run_dir))


def _copy_file_into(source: Path, f: IO[bytes]) -> None:
    """Write the bytes of file ``source`` to the open binary file ``f``."""
    f.write(source.read_bytes())


def export_report(run_dir: str | Path, dest: str | Path, command: str = "") -> Path:
    """Copy a run's report into ``dest`` for publishing beside the code (e.g. under
    ``docs/results/``): ``report.md``, ``summary.json``, the figures as PNG and
    ``README.md`` with the command that made the run. Checkpoints, results files and
    the training data stay where they are. Returns the exported ``report.md``.

    Args:
      run_dir: the run directory, its report already written ([`write_report`][pvrnn.report.write_report]).
      dest: the directory to export into.
      command: the command line that made the run, for ``README.md``.
    """
    run_dir, dest = Path(run_dir), Path(dest)
    if not (run_dir / "report.md").is_file():
        raise CheckpointError(f"{run_dir}: no report.md; run `pvrnn report {run_dir}` first")
    (dest / "figures").mkdir(parents=True, exist_ok=True)
    md = (run_dir / "report.md").read_text()
    for png in sorted((run_dir / "figures").glob("*.png")):
        atomic_write(dest / "figures" / png.name, functools.partial(_copy_file_into, png))
    # the animation stays out of the repository; its link would dangle
    md = "\n".join(line for line in md.splitlines() if not line.endswith(".gif)"))
    write_text(dest / "summary.json", (run_dir / "summary.json").read_text())
    stages = json.loads((run_dir / "stages.json").read_text()) if (run_dir / "stages.json").is_file() else {}
    if not command:  # the command pvrnn reproduce recorded, if any
        command = json.loads((run_dir / "summary.json").read_text()).get("command") or ""
    lines = [f"# {dest.name}", "", "Made with:", "", "```bash", command or "(command not recorded)", "```", ""]
    if stages:
        lines += [
            "Stage times (seconds): "
            + ", ".join(f"{k} {v.get('seconds', float('nan')):.0f}" for k, v in stages.items()),
            "",
        ]
    lines += [
        "See [report.md](report.md) for the statistics and figures, [summary.json](summary.json) for every "
        "number. Checkpoints and test results are not kept in the repository; the command above remakes them.",
        "",
    ]
    write_text(dest / "README.md", "\n".join(lines))
    return write_text(dest / "report.md", md + "\n")

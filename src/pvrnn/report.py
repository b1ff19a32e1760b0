"""Analysis of a run directory and its report
([docs/model.md#analyses](../model.md#analyses), [docs/model.md#figures](../model.md#figures)).

A run directory may hold ``config.json``, ``history.npz`` (learning), ``test_results.npz``
(test phase) and ``stages.json`` (timings written by [`pvrnn.pipeline`][pvrnn.pipeline]).
[`analyze_run`][pvrnn.report.analyze_run] computes the statistics; [`write_report`][pvrnn.report.write_report] draws
every figure
into ``figures/`` and writes ``report.md`` and ``report.html``, a self-contained page
([`report_html`][pvrnn.report.report_html]: tables, each figure embedded beside the table it illustrates,
the config). Both write the same tables and sentences (``*_table``, ``*_sentence``),
built once from the summary, so they state the same numbers in the same format;
[`pvrnn.report_page`][pvrnn.report_page] renders them.
"""

from __future__ import annotations

import functools
import json
import platform
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO

import numpy as np

from . import analysis, figures
from . import report_page as page
from .config import ExperimentConfig, config_from_json, to_dict
from .errors import CheckpointError
from .files import atomic_write, write_text
from .report_page import Table

__all__ = [
    "PAPER_TESTS",
    "PUBLISHED_TRAINING",
    "RunSummary",
    "TEST_CAPTION",
    "t_test_table",
    "test_area_table",
    "free_energy_sentence",
    "executive_flips_sentence",
    "learning_table",
    "learning_sentences",
    "stages_table",
    "WEIGHTING_NAMES",
    "WEIGHTINGS_HEADING",
    "WEIGHTINGS_CAPTION",
    "weightings_table",
    "versions",
    "test_summary",
    "learning_summary",
    "analyze_run",
    "draw_figures",
    "TEST_FIGURES",
    "LEARNING_FIGURES",
    "report_html",
    "write_report",
    "export_report",
]

#: The paper's statistics over 10 networks (docs/model.md#statistics).
PAPER_TESTS = {"posterior response": (-3.38, 9, 0.0082), "prior sigma": (-3.32, 9, 0.0089)}
#: The published network on its training data at epoch 200,000, published formulas
#: (docs/semantics.md#reference-numbers-of-the-published-network).
PUBLISHED_TRAINING = {
    "posterior response": {"proprioception": (0.038, 0.270), "exteroception": (0.018, 0.265)},
    "prior sigma": {"proprioception": (0.065, 0.290), "exteroception": (0.045, 0.255)},
}


@dataclass
class RunSummary:
    """Everything the report states, as plain data (``to_dict`` gives JSON)."""

    config: dict
    formula: str
    test: dict = field(default_factory=dict)
    weightings: dict = field(default_factory=dict)
    learning: dict = field(default_factory=dict)
    stages: dict = field(default_factory=dict)
    versions: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)

    def to_markdown(self) -> str:
        """The report's text as Markdown (``report.md``, before its figures)."""
        out = ["# pvrnn run summary", ""]
        if self.test:
            t = self.test
            out += [
                f"## Test phase ({t['networks']} networks × {t['trials']} trials, switch at step {t['switch_step']})",
                "",
                TEST_CAPTION + ":",
                "",
                *t_test_table(t).markdown(),
                "",
                "Per area (mean over networks and trials):",
                "",
                *test_area_table(t).markdown(),
                "",
                free_energy_sentence(t),
                executive_flips_sentence(t),
                "",
            ]
        if len(self.weightings) > 1:
            out += [
                "## " + WEIGHTINGS_HEADING,
                "",
                WEIGHTINGS_CAPTION,
                "",
                *weightings_table(self.weightings).markdown(),
                "",
            ]
        if self.learning:
            lv = self.learning
            out += [
                f"## Learning (epoch {lv['epoch']}, {lv['networks']} networks; formula: {self.formula})",
                "",
                *learning_table(lv).markdown(),
                "",
                *learning_sentences(lv),
                "",
            ]
        if self.stages:
            out += ["## Stages", "", *stages_table(self.stages).markdown(), ""]
        out += ["## Versions", "", ", ".join(f"{k} {v}" for k, v in self.versions.items()), ""]
        return "\n".join(out)


# The tables and sentences below are the report's content; report.md and report.html
# both write them, so the two state the same numbers in the same format.

#: What the paired t-tests of the test phase compare.
TEST_CAPTION = (
    "Paired two-tailed t-tests over networks, self-produced vs externally produced context "
    "(mean over the sensory areas and trials)"
)


def t_test_table(test: dict) -> Table:
    """The test phase's paired t-tests, one row per measure, beside the paper's."""
    rows = []
    for name, s in test["tests"].items():
        pt = PAPER_TESTS.get(name)
        paper = f"t({pt[1]}) = {pt[0]}, p = {pt[2]}" if pt else ""
        effect = f"{s['cohen_dz']:.2f}" if "cohen_dz" in s else ""
        rows.append(
            (
                name,
                f"{s['mean_a']:.4f} ± {s['sd_a']:.4f}",
                f"{s['mean_b']:.4f} ± {s['sd_b']:.4f}",
                f"{s['t']:.2f}",
                f"{s['df']}",
                f"{s['p']:.3g}",
                effect,
                paper,
            )
        )
    return Table(
        ("measure", "self (mean ± sd)", "external (mean ± sd)", "t", "df", "p", "Cohen d_z", "paper"),
        tuple(rows),
        empty="(a paired t-test needs at least 2 networks)",
    )


def test_area_table(test: dict) -> Table:
    """The test phase's posterior response and prior sigma per area and context."""
    rows = tuple(
        (
            a,
            f"{v['response']['self']:.4f}",
            f"{v['response']['external']:.4f}",
            f"{v['sigma']['self']:.4f}",
            f"{v['sigma']['external']:.4f}",
        )
        for a, v in test["areas"].items()
    )
    return Table(("area", "response self", "response external", "prior σ self", "prior σ external"), rows)


def free_energy_sentence(test: dict) -> str:
    """The test phase's free energy per step, mean over all trials in each context."""
    return "Free energy per step, context means over all trials: " + ", ".join(
        f"{c} {m:.4f}" for c, m in test["free_energy_context_means"].items()
    )


def executive_flips_sentence(test: dict) -> str:
    """In how many trials the executive posterior mean changes sign soon after the switch."""
    return (
        f"Executive posterior mean changes sign within 30 steps after the switch in "
        f"{test['executive_flips']} of {test['networks'] * test['trials']} trials."
    )


def learning_table(learning: dict) -> Table:
    """Posterior response and prior sigma per area on the training data at the last
    epoch, beside the published network's (`PUBLISHED_TRAINING`)."""
    rows = []
    for a, v in learning["areas"].items():
        ref = PUBLISHED_TRAINING["posterior response"].get(a)
        refs = PUBLISHED_TRAINING["prior sigma"].get(a)
        note = f"response {ref[0]}/{ref[1]}, σ {refs[0]}/{refs[1]}" if ref and refs else ""
        rows.append(
            (
                a,
                f"{v['response']['self']:.4f}",
                f"{v['response']['external']:.4f}",
                f"{v['sigma']['self']:.4f}",
                f"{v['sigma']['external']:.4f}",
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


def learning_sentences(learning: dict) -> list[str]:
    """Executive distance, attenuation levels, prediction error and free energy at the last epoch."""
    lv = learning
    return [
        f"Executive distance (mean over networks): {lv['executive_distance']:.3f}; "
        f"attenuation level (external − self sensory response) per network: "
        + ", ".join(f"{x:.3f}" for x in lv["attenuation_level"]),
        f"Prediction error per sequence: self {lv['prediction_error']['self']:.3f}, external "
        f"{lv['prediction_error']['external']:.3f}; free energy per sequence: self "
        f"{lv['free_energy']['self']:.3f}, external {lv['free_energy']['external']:.3f}",
    ]


def stages_table(stages: dict) -> Table:
    """Seconds per stage of ``pvrnn reproduce``; the stage still running has none yet."""
    rows = []
    for k, v in stages.items():
        sec = v.get("seconds", float("nan"))
        rows.append((k, f"{sec:.1f}" if np.isfinite(sec) else "(this stage)"))
    return Table(("stage", "seconds"), tuple(rows))


#: How each executive-KL weighting of the test phase is described in reports.
WEIGHTING_NAMES = {
    "once": "once per window",
    "every_step": "at every window step",
    "published": "published code (steps 0, 2, 4, 6, 8 of the first window, every step later)",
}
WEIGHTINGS_HEADING = "Does the conclusion depend on the executive-KL weighting?"
WEIGHTINGS_CAPTION = (
    "The same networks and test trajectories, with the executive's KL counted in the window's "
    "free energy in different ways (docs/semantics.md). Sensory means over networks; paired t-tests "
    "self vs external over networks."
)


def _weighting_row(test: dict) -> dict:
    """The headline numbers of one test summary, for the weighting comparison."""
    row = {"networks": test["networks"], "trials": test["trials"], "executive_flips": test["executive_flips"]}
    for name, key in (("posterior response", "response"), ("prior sigma", "sigma")):
        per = test["per_network"][name]
        row[key] = {"self": float(np.mean(per["self"])), "external": float(np.mean(per["external"]))}
        st = test["tests"].get(name)
        row[key].update({"t": st["t"], "df": st["df"], "p": st["p"]} if st else {})
    return row


def weightings_table(weightings: dict) -> Table:
    """One row per executive-KL weighting (`_weighting_row` values)."""
    rows = []
    for label, w in weightings.items():
        cells = [WEIGHTING_NAMES.get(label, label)]
        for key in ("response", "sigma"):
            v = w[key]
            cells.append(f"{v['self']:.4f} / {v['external']:.4f}")
            cells.append(f"t({v['df']}) = {v['t']:.2f}, p = {v['p']:.3g}" if "t" in v else "(one network)")
        rows.append((*cells, f"{w['executive_flips']} of {w['networks'] * w['trials']} trials"))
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


def versions() -> dict[str, str]:
    from importlib.metadata import version

    import jax
    import matplotlib
    import scipy

    return {
        "pvrnn": version("pvrnn"),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "matplotlib": matplotlib.__version__,
        "machine": f"{platform.machine()} {jax.default_backend()}",
    }


def _run_config(run_dir: Path) -> ExperimentConfig:
    """The run's config: ``config.json``, else the config stored with its test results."""
    path = run_dir / "config.json"
    if path.is_file():
        return config_from_json(path.read_text(encoding="utf-8", errors="replace"), source=path)
    if (run_dir / "test_results.npz").is_file():
        from .results import load_results

        return load_results(run_dir / "test_results.npz")[1]
    raise CheckpointError(f"{run_dir}: neither config.json nor test_results.npz; not a pvrnn run directory")


def _stats(t: analysis.PairedTest, a: np.ndarray, b: np.ndarray) -> dict:
    d = asdict(t)
    d.update(
        sd_a=float(np.std(a, ddof=1)),
        sd_b=float(np.std(b, ddof=1)),
        values_a=list(map(float, a)),
        values_b=list(map(float, b)),
    )
    return d


def test_summary(records, config: ExperimentConfig, formula: str = "paper") -> tuple[dict, dict]:
    """Statistics of test results; also returns the arrays the figures need."""
    model, test = config.model, config.test
    spans = analysis.context_spans(test.switch_step, test.length, test.direction)
    names = [a.name for a in model.areas]
    mu = {n: np.asarray(x) for n, x in zip(names, records.posterior_mu)}
    sig = {n: np.asarray(x) for n, x in zip(names, records.prior_sigma)}
    cm = analysis.test_context_measures(mu, sig, spans, formula)
    sensory = [s.name for s in model.sensory]
    resp = analysis.per_network(cm.response, sensory)
    sigma = analysis.per_network(cm.sigma, sensory)
    N, T, K = np.asarray(records.free_energy).shape
    tests, boxes = {}, {"posterior response": resp, "prior sigma": sigma}
    if N >= 2:
        for name, v in boxes.items():
            tests[name] = _stats(analysis.paired_t_test(v["self"], v["external"]), v["self"], v["external"])
    fe = np.asarray(records.free_energy)
    fe_means = {c: float(fe[:, a:b].mean()) for c, (a, b) in spans.items()}
    exe = np.asarray(records.executive_mu)[..., 0] if model.executive_z_units else None
    flips = analysis.executive_sign_changes(exe, test.switch_step) if exe is not None else 0
    summary = {
        "networks": N,
        "trials": K,
        "switch_step": test.switch_step,
        "spans": spans,
        "tests": tests,
        "areas": {
            a: {
                "response": {c: float(cm.response[a][c].mean()) for c in spans},
                "sigma": {c: float(cm.sigma[a][c].mean()) for c in spans},
            }
            for a in names
        },
        "per_network": {
            "posterior response": {c: list(map(float, v)) for c, v in resp.items()},
            "prior sigma": {c: list(map(float, v)) for c, v in sigma.items()},
        },
        "free_energy_context_means": fe_means,
        "executive_flips": flips,
    }
    return summary, {"boxes": boxes, "spans": spans}


def learning_summary(history, config: ExperimentConfig) -> dict:
    """Development measures at the last recorded epoch (history from [`pvrnn.learning`][pvrnn.learning])."""
    v, is_self = history.values, history.is_self
    last = {k: x[-1:] for k, x in v.items()}
    ctx = lambda key: {c: float(a.mean()) for c, a in analysis.development_by_context(last[key], is_self).items()}
    areas = {
        a.name: {"response": ctx(f"posterior_response.{a.name}"), "sigma": ctx(f"prior_sigma.{a.name}")}
        for a in config.model.areas
    }
    sens = [s.name for s in config.model.sensory]
    by = lambda key: analysis.development_by_context(last[key], is_self)
    r_self = np.mean([by(f"posterior_response.{s}")["self"][0] for s in sens], axis=0)
    r_ext = np.mean([by(f"posterior_response.{s}")["external"][0] for s in sens], axis=0)
    dist = (
        float(analysis.executive_distance(last["executive_mu"], is_self).mean())
        if config.model.executive_z_units
        else float("nan")
    )
    return {
        "epoch": int(history.epochs[-1]),
        "networks": int(last["free_energy"].shape[1]),
        "areas": areas,
        "attenuation_level": list(map(float, analysis.attenuation_level(r_self, r_ext))),
        "executive_distance": dist,
        "prediction_error": ctx("prediction_error"),
        "free_energy": ctx("free_energy"),
    }


def analyze_run(run_dir: str | Path, formula: str = "paper") -> RunSummary:
    """The statistics of a run directory (whatever of learning and test it holds)."""
    from .experiment import EXECUTIVE_KL_WEIGHTINGS, executive_kl_label, variant_results_path
    from .history import load_history
    from .results import load_results

    run_dir = Path(run_dir)
    config = _run_config(run_dir)
    summary = RunSummary(config=to_dict(config), formula=formula, versions=versions())
    if (run_dir / "test_results.npz").is_file():
        results, tconfig, _ = load_results(run_dir / "test_results.npz")
        if to_dict(tconfig.model) != to_dict(config.model):
            raise CheckpointError(
                f"{run_dir / 'test_results.npz'}: results of another architecture than {run_dir / 'config.json'}"
            )
        summary.test, _ = test_summary(results.records, tconfig, formula)
        summary.weightings[executive_kl_label(tconfig.test)] = _weighting_row(summary.test)
        for weighting in EXECUTIVE_KL_WEIGHTINGS:
            path = variant_results_path(run_dir, weighting)
            if weighting not in summary.weightings and path.is_file():
                v_results, v_config, _ = load_results(path)
                summary.weightings[weighting] = _weighting_row(test_summary(v_results.records, v_config, formula)[0])
    if (run_dir / "history.npz").is_file():
        history, _ = load_history(run_dir / "history.npz")
        summary.learning = learning_summary(history, config)
    if not summary.test and not summary.learning:
        raise CheckpointError(f"{run_dir}: neither history.npz nor test_results.npz; nothing to analyse")
    if (run_dir / "stages.json").is_file():
        summary.stages = json.loads((run_dir / "stages.json").read_text())
    return summary


def draw_figures(run_dir: str | Path, formula: str = "paper", animation: bool = True) -> dict[str, Path]:
    """Every figure the run's files allow, into ``run_dir/figures``; returns {name: png}."""
    from .history import load_history
    from .results import load_results

    run_dir = Path(run_dir)
    config = _run_config(run_dir)
    out = run_dir / "figures"
    made: dict[str, Path] = {}
    model = config.model
    if (run_dir / "test_results.npz").is_file():
        results, tconfig, _ = load_results(run_dir / "test_results.npz")
        records, arm = results.records, results.environment
        summary, extra = test_summary(records, tconfig, formula)
        trial = {
            "executive_mu": np.asarray(records.executive_mu)[0, :, 0],
            "hand": np.asarray(arm.hand)[0, :, 0],
            "object": np.asarray(arm.object)[0, :, 0],
        }
        for a, q, qs, p, ps in zip(
            model.areas, records.posterior_mu, records.posterior_sigma, records.prior_mu, records.prior_sigma
        ):
            trial.update(
                {
                    f"posterior_mu.{a.name}": np.asarray(q)[0, :, 0],
                    f"posterior_sigma.{a.name}": np.asarray(qs)[0, :, 0],
                    f"prior_mu.{a.name}": np.asarray(p)[0, :, 0],
                    f"prior_sigma.{a.name}": np.asarray(ps)[0, :, 0],
                }
            )
        for s, pe in zip(model.sensory, records.prediction_error):
            trial[f"prediction_error.{s.name}"] = np.asarray(pe)[0, :, 0]
        made["fig2_trial"] = figures.save_figure(
            figures.trial_figure(
                trial,
                [a.name for a in model.areas],
                [s.name for s in model.sensory],
                tconfig.test.switch_step,
                "network 0, trial 0",
            ),
            out / "fig2_trial",
        )[0]
        made["fig3_free_energy"] = figures.save_figure(
            figures.free_energy_figure(np.asarray(records.free_energy), extra["spans"]), out / "fig3_free_energy"
        )[0]
        if summary["tests"]:
            tests = {
                k: analysis.PairedTest(**{f: v[f] for f in analysis.PairedTest.__dataclass_fields__})
                for k, v in summary["tests"].items()
            }
            made["fig4ab_boxplots"] = figures.save_figure(
                figures.paired_boxplots(extra["boxes"], tests), out / "fig4ab_boxplots"
            )[0]
        if animation:
            mi, oi = model.sensory_index(tconfig.test.motor_area), model.sensory_index(tconfig.test.object_area)
            from .arm import forward_kinematics

            made["video_s1"] = figures.trial_animation(
                out / "video_s1.gif",
                np.asarray(arm.joints)[0, :, 0],
                np.asarray(arm.object)[0, :, 0],
                forward_kinematics(np.clip(np.asarray(records.prediction[mi])[0, :, 0], -0.8, 0.8).astype(np.float64)),
                np.asarray(records.prediction[oi])[0, :, 0],
                tconfig.test.switch_step,
            )
    if (run_dir / "history.npz").is_file():
        history, _ = load_history(run_dir / "history.npz")
        v, is_self, ep = history.values, history.is_self, history.epochs
        dev = lambda key: analysis.development_by_context(v[key], is_self)
        sens = [s.name for s in model.sensory]
        series = {
            "posterior_response": {s: dev(f"posterior_response.{s}") for s in sens},
            "prior_sigma": {s: dev(f"prior_sigma.{s}") for s in sens},
        }
        made["fig4cd_development"] = figures.save_figure(
            figures.development_figure(ep, series), out / "fig4cd_development"
        )[0]
        an = model.association.name
        assoc = {
            "posterior_response": {an: dev(f"posterior_response.{an}")},
            "prior_sigma": {an: dev(f"prior_sigma.{an}")},
        }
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


#: Where the page shows each figure: beside the table it illustrates, in its section.
#: A figure named in neither list (a new one) goes under "Other figures".
TEST_FIGURES = ("fig4ab_boxplots", "fig3_free_energy", "fig2_trial", "video_s1")
LEARNING_FIGURES = ("fig4cd_development", "figS3ab_association", "figS3c_executive", "figS8_learning")


def _span_text(span) -> str:
    """Steps ``[a, b)`` as text, e.g. "steps 0–99"."""
    return f"steps {span[0]}–{span[1] - 1}"


def _test_parts(test: dict, figure: Callable[[str], str]) -> list[str]:
    """The test-phase section of the page; ``figure(name)`` gives a figure's HTML or ""."""
    spans = "; ".join(f"{c}: {_span_text(s)}" for c, s in test["spans"].items())
    explain = (
        "Each network acts on the test trajectories with the simulated arm by active inference while it "
        f"infers its posteriors online over a sliding window ({spans}). Sensory attenuation shows as a lower "
        "sensory posterior response and a lower sensory prior sigma in the self-produced context "
        "(docs/model.md#analyses)."
    )
    paper = "The paper's column is Idei et al. (2022), Sci. Rep. 12:14542, over 10 networks."
    return [
        page.paragraph(explain, "explain"),
        page.side_by_side(page.table_html(t_test_table(test), f"{TEST_CAPTION}. {paper}"), figure("fig4ab_boxplots")),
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


def _learning_parts(learning: dict, formula: str, figure: Callable[[str], str]) -> list[str]:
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


def report_html(summary: RunSummary, figure_files: dict[str, Path], run_dir: Path) -> str:
    """The self-contained ``report.html`` of ``summary``, with ``figure_files``
    ({name: PNG or GIF}, as [`draw_figures`][pvrnn.report.draw_figures] returns) embedded beside their tables."""

    def figure(name: str) -> str:
        return page.figure_html(name, figure_files[name]) if name in figure_files else ""

    sections = []
    if summary.test:
        t = summary.test
        sections.append(
            (
                "test-phase",
                f"Test phase: {t['networks']} networks × {t['trials']} trials, switch at step {t['switch_step']}",
                _test_parts(t, figure),
            )
        )
    if len(summary.weightings) > 1:
        sections.append(
            (
                "executive-kl",
                "The executive-KL weighting",
                [
                    page.paragraph(f"{WEIGHTINGS_HEADING} {WEIGHTINGS_CAPTION}", "explain"),
                    page.table_html(
                        weightings_table(summary.weightings),
                        "Sensory posterior response and prior sigma under "
                        "each weighting: means over networks, paired t-tests self vs external.",
                    ),
                ],
            )
        )
    if summary.learning:
        lv = summary.learning
        sections.append(
            (
                "learning",
                f"Learning: epoch {lv['epoch']}, {lv['networks']} networks",
                _learning_parts(lv, summary.formula, figure),
            )
        )
    others = [name for name in figure_files if name not in TEST_FIGURES + LEARNING_FIGURES]
    if others:
        sections.append(("other-figures", "Other figures", [page.side_by_side("", *map(figure, others))]))
    if summary.stages:
        sections.append(
            (
                "stages",
                "Stages",
                [page.table_html(stages_table(summary.stages), "Wall-clock seconds of each stage of pvrnn reproduce.")],
            )
        )
    sections.append(
        (
            "configuration",
            "Configuration",
            [page.collapsible("Every setting of the run (config.json)", page.definition_list(summary.config))],
        )
    )
    sections.append(("versions", "Versions", [page.definition_list(summary.versions)]))
    header = (
        f"<p>Run directory <code>{page.escape(run_dir)}</code>. Idei et al., Emergence of sensory "
        "attenuation based upon the free-energy principle, Sci. Rep. 12:14542 (2022); the model and the "
        "analyses: docs/model.md.</p>"
    )
    return page.page(f"pvrnn report: {run_dir.name}", header, sections)


def write_report(run_dir: str | Path, formula: str = "paper", animation: bool = True) -> Path:
    """Figures, ``report.md``, ``summary.json`` and a self-contained ``report.html``."""
    run_dir = Path(run_dir)
    summary = analyze_run(run_dir, formula)
    made = draw_figures(run_dir, formula, animation)
    md = summary.to_markdown()
    md_figs = "\n".join(f"![{k}](figures/{p.name})" for k, p in made.items())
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

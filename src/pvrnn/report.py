"""Analysis of a run directory and its report (docs/model.md#analyses, docs/model.md#figures).

A run directory may hold ``config.json``, ``history.npz`` (learning), ``test_results.npz``
(test phase) and ``stages.json`` (timings written by :mod:`pvrnn.pipeline`).
:func:`analyze_run` computes the statistics; :func:`write_report` draws every figure
into ``figures/`` and writes ``report.html`` (figures embedded) and ``report.md``.
"""

from __future__ import annotations

import base64
import html
import json
import platform
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from . import analysis, figures
from .errors import CheckpointError
from .files import write_text
from .config import ExperimentConfig, config_from_json, to_dict

#: The paper's statistics over 10 networks (docs/model.md#statistics).
PAPER_TESTS = {"posterior response": (-3.38, 9, 0.0082), "prior sigma": (-3.32, 9, 0.0089)}
#: The published network on its training data at epoch 200,000 (docs/semantics.md#reference-numbers-of-the-published-network, published formulas).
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
        out = ["# pvrnn run summary", ""]
        if self.test:
            t = self.test
            out += [f"## Test phase ({t['networks']} networks × {t['trials']} trials, switch at step {t['switch_step']})", "",
                    "Paired two-tailed t-tests over networks, self-produced vs externally produced context "
                    "(mean over the sensory areas and trials):", "",
                    "| measure | self (mean ± sd) | external (mean ± sd) | t | df | p | Cohen d_z | paper |",
                    "|---|---|---|---|---|---|---|---|"]
            if not t["tests"]:
                out.append("| (a paired t-test needs at least 2 networks) | | | | | | | |")
            for name, s in t["tests"].items():
                pt = PAPER_TESTS.get(name)
                paper = f"t({pt[1]}) = {pt[0]}, p = {pt[2]}" if pt else ""
                out.append(f"| {name} | {s['mean_a']:.4f} ± {s['sd_a']:.4f} | {s['mean_b']:.4f} ± {s['sd_b']:.4f} | "
                           f"{s['t']:.2f} | {s['df']} | {s['p']:.3g} | {s['cohen_dz']:.2f} | {paper} |")
            out += ["", "Per area (mean over networks and trials):", "",
                    "| area | response self | response external | prior σ self | prior σ external |", "|---|---|---|---|---|"]
            for a, v in t["areas"].items():
                out.append(f"| {a} | {v['response']['self']:.4f} | {v['response']['external']:.4f} | "
                           f"{v['sigma']['self']:.4f} | {v['sigma']['external']:.4f} |")
            out += ["", "Free energy per step, context means over all trials: "
                    + ", ".join(f"{c} {m:.4f}" for c, m in t["free_energy_context_means"].items()),
                    f"Executive posterior mean changes sign within 30 steps after the switch in "
                    f"{t['executive_flips']} of {t['networks'] * t['trials']} trials.", ""]
        if len(self.weightings) > 1:
            out += _weightings_markdown(self.weightings)
        if self.learning:
            lv = self.learning
            out += [f"## Learning (epoch {lv['epoch']}, {lv['networks']} networks; formula: {self.formula})", "",
                    "| area | response self | response external | prior σ self | prior σ external | published network (epoch 200,000) |",
                    "|---|---|---|---|---|---|"]
            for a, v in lv["areas"].items():
                ref = PUBLISHED_TRAINING["posterior response"].get(a)
                refs = PUBLISHED_TRAINING["prior sigma"].get(a)
                note = f"response {ref[0]}/{ref[1]}, σ {refs[0]}/{refs[1]}" if ref else ""
                out.append(f"| {a} | {v['response']['self']:.4f} | {v['response']['external']:.4f} | "
                           f"{v['sigma']['self']:.4f} | {v['sigma']['external']:.4f} | {note} |")
            out += ["", f"Executive distance (mean over networks): {lv['executive_distance']:.3f}; "
                    f"attenuation level (external − self sensory response) per network: "
                    + ", ".join(f"{x:.3f}" for x in lv["attenuation_level"]),
                    f"Prediction error per sequence: self {lv['prediction_error']['self']:.3f}, external "
                    f"{lv['prediction_error']['external']:.3f}; free energy per sequence: self "
                    f"{lv['free_energy']['self']:.3f}, external {lv['free_energy']['external']:.3f}", ""]
        if self.stages:
            out += ["## Stages", "", "| stage | seconds |", "|---|---|"]
            for k, v in self.stages.items():
                sec = v.get("seconds", float("nan"))
                out.append(f"| {k} | {sec:.1f} |" if np.isfinite(sec) else f"| {k} | (this stage) |")
            out.append("")
        out += ["## Versions", "", ", ".join(f"{k} {v}" for k, v in self.versions.items()), ""]
        return "\n".join(out)


#: How each executive-KL weighting of the test phase is described in reports.
WEIGHTING_NAMES = {"once": "once per window", "every_step": "at every window step",
                   "published": "published code (steps 0, 2, 4, 6, 8 of the first window, every step later)"}


def _weighting_row(test: dict) -> dict:
    """The headline numbers of one test summary, for the weighting comparison."""
    row = {"networks": test["networks"], "trials": test["trials"], "executive_flips": test["executive_flips"]}
    for name, key in (("posterior response", "response"), ("prior sigma", "sigma")):
        per = test["per_network"][name]
        row[key] = {"self": float(np.mean(per["self"])), "external": float(np.mean(per["external"]))}
        st = test["tests"].get(name)
        row[key].update({"t": st["t"], "df": st["df"], "p": st["p"]} if st else {})
    return row


def _weightings_markdown(weightings: dict) -> list[str]:
    out = ["## Does the conclusion depend on the executive-KL weighting?", "",
           "The same networks and test trajectories, with the executive's KL counted in the window's "
           "free energy in different ways (docs/semantics.md). Sensory means over networks; paired t-tests "
           "self vs external over networks.", "",
           "| executive KL counted | response self / external | t, p | prior σ self / external | t, p | "
           "executive changes sign within 30 steps of the switch |", "|---|---|---|---|---|---|"]
    for label, w in weightings.items():
        cells = []
        for key in ("response", "sigma"):
            v = w[key]
            cells.append(f"{v['self']:.4f} / {v['external']:.4f}")
            cells.append(f"t({v['df']}) = {v['t']:.2f}, p = {v['p']:.3g}" if "t" in v else "(one network)")
        out.append(f"| {WEIGHTING_NAMES.get(label, label)} | " + " | ".join(cells)
                   + f" | {w['executive_flips']} of {w['networks'] * w['trials']} trials |")
    return out + [""]


def versions() -> dict[str, str]:
    import jax
    import matplotlib
    import scipy
    from importlib.metadata import version
    return {"pvrnn": version("pvrnn"), "python": platform.python_version(), "jax": jax.__version__,
            "numpy": np.__version__, "scipy": scipy.__version__, "matplotlib": matplotlib.__version__,
            "machine": f"{platform.machine()} {jax.default_backend()}"}


def _run_config(run_dir: Path) -> ExperimentConfig:
    """The run's config: ``config.json``, else the config stored with its test results."""
    path = run_dir / "config.json"
    if path.is_file():
        return config_from_json(path.read_text(encoding="utf-8", errors="replace"), source=path)
    if (run_dir / "test_results.npz").is_file():
        from .inference import load_results
        return load_results(run_dir / "test_results.npz")[1]
    raise CheckpointError(f"{run_dir}: neither config.json nor test_results.npz; not a pvrnn run directory")


def _stats(t: analysis.PairedTest, a: np.ndarray, b: np.ndarray) -> dict:
    d = asdict(t)
    d.update(sd_a=float(np.std(a, ddof=1)), sd_b=float(np.std(b, ddof=1)), values_a=list(map(float, a)),
             values_b=list(map(float, b)))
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
    summary = {"networks": N, "trials": K, "switch_step": test.switch_step, "spans": spans, "tests": tests,
               "areas": {a: {"response": {c: float(cm.response[a][c].mean()) for c in spans},
                             "sigma": {c: float(cm.sigma[a][c].mean()) for c in spans}} for a in names},
               "per_network": {"posterior response": {c: list(map(float, v)) for c, v in resp.items()},
                               "prior sigma": {c: list(map(float, v)) for c, v in sigma.items()}},
               "free_energy_context_means": fe_means, "executive_flips": flips}
    return summary, {"boxes": boxes, "spans": spans}


def learning_summary(history, config: ExperimentConfig) -> dict:
    """Development measures at the last recorded epoch (history from :mod:`pvrnn.learning`)."""
    v, is_self = history.values, history.is_self
    last = {k: x[-1:] for k, x in v.items()}
    ctx = lambda key: {c: float(a.mean()) for c, a in analysis.development_by_context(last[key], is_self).items()}
    areas = {a.name: {"response": ctx(f"posterior_response.{a.name}"), "sigma": ctx(f"prior_sigma.{a.name}")}
             for a in config.model.areas}
    sens = [s.name for s in config.model.sensory]
    by = lambda key: analysis.development_by_context(last[key], is_self)
    r_self = np.mean([by(f"posterior_response.{s}")["self"][0] for s in sens], axis=0)
    r_ext = np.mean([by(f"posterior_response.{s}")["external"][0] for s in sens], axis=0)
    dist = float(analysis.executive_distance(last["executive_mu"], is_self).mean()) if config.model.executive_z_units else float("nan")
    return {"epoch": int(history.epochs[-1]), "networks": int(last["free_energy"].shape[1]), "areas": areas,
            "attenuation_level": list(map(float, analysis.attenuation_level(r_self, r_ext))),
            "executive_distance": dist, "prediction_error": ctx("prediction_error"), "free_energy": ctx("free_energy")}


def analyze_run(run_dir: str | Path, formula: str = "paper") -> RunSummary:
    """The statistics of a run directory (whatever of learning and test it holds)."""
    from .experiment import EXECUTIVE_KL_WEIGHTINGS, executive_kl_label, variant_results_path
    from .inference import load_results
    from .history import load_history
    run_dir = Path(run_dir)
    config = _run_config(run_dir)
    summary = RunSummary(config=to_dict(config), formula=formula, versions=versions())
    if (run_dir / "test_results.npz").is_file():
        records, tconfig, _ = load_results(run_dir / "test_results.npz")
        if to_dict(tconfig.model) != to_dict(config.model):
            raise CheckpointError(f"{run_dir / 'test_results.npz'}: results of another architecture than {run_dir / 'config.json'}")
        summary.test, _ = test_summary(records, tconfig, formula)
        summary.weightings[executive_kl_label(tconfig.test)] = _weighting_row(summary.test)
        for weighting in EXECUTIVE_KL_WEIGHTINGS:
            path = variant_results_path(run_dir, weighting)
            if weighting not in summary.weightings and path.is_file():
                v_records, v_config, _ = load_results(path)
                summary.weightings[weighting] = _weighting_row(test_summary(v_records, v_config, formula)[0])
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
    from .inference import load_results
    from .history import load_history
    run_dir = Path(run_dir)
    config = _run_config(run_dir)
    out = run_dir / "figures"
    made: dict[str, Path] = {}
    model = config.model
    if (run_dir / "test_results.npz").is_file():
        records, tconfig, _ = load_results(run_dir / "test_results.npz")
        summary, extra = test_summary(records, tconfig, formula)
        trial = {"executive_mu": np.asarray(records.executive_mu)[0, :, 0], "hand": np.asarray(records.hand)[0, :, 0],
                 "object": np.asarray(records.object)[0, :, 0]}
        for a, q, qs, p, ps in zip(model.areas, records.posterior_mu, records.posterior_sigma, records.prior_mu, records.prior_sigma):
            trial.update({f"posterior_mu.{a.name}": np.asarray(q)[0, :, 0], f"posterior_sigma.{a.name}": np.asarray(qs)[0, :, 0],
                          f"prior_mu.{a.name}": np.asarray(p)[0, :, 0], f"prior_sigma.{a.name}": np.asarray(ps)[0, :, 0]})
        for s, pe in zip(model.sensory, records.prediction_error):
            trial[f"prediction_error.{s.name}"] = np.asarray(pe)[0, :, 0]
        made["fig2_trial"] = figures.save_figure(figures.trial_figure(
            trial, [a.name for a in model.areas], [s.name for s in model.sensory], tconfig.test.switch_step,
            "network 0, trial 0"), out / "fig2_trial")[0]
        made["fig3_free_energy"] = figures.save_figure(
            figures.free_energy_figure(np.asarray(records.free_energy), extra["spans"]), out / "fig3_free_energy")[0]
        if summary["tests"]:
            tests = {k: analysis.PairedTest(**{f: v[f] for f in analysis.PairedTest.__dataclass_fields__})
                     for k, v in summary["tests"].items()}
            made["fig4ab_boxplots"] = figures.save_figure(figures.paired_boxplots(extra["boxes"], tests), out / "fig4ab_boxplots")[0]
        if animation:
            mi, oi = model.sensory_index(tconfig.test.motor_area), model.sensory_index(tconfig.test.object_area)
            from .arm import forward_kinematics
            made["video_s1"] = figures.trial_animation(
                out / "video_s1.gif", np.asarray(records.joints)[0, :, 0], np.asarray(records.object)[0, :, 0],
                forward_kinematics(np.clip(np.asarray(records.prediction[mi])[0, :, 0], -0.8, 0.8).astype(np.float64)),
                np.asarray(records.prediction[oi])[0, :, 0], tconfig.test.switch_step)
    if (run_dir / "history.npz").is_file():
        history, _ = load_history(run_dir / "history.npz")
        v, is_self, ep = history.values, history.is_self, history.epochs
        dev = lambda key: analysis.development_by_context(v[key], is_self)
        sens = [s.name for s in model.sensory]
        series = {"posterior_response": {s: dev(f"posterior_response.{s}") for s in sens},
                  "prior_sigma": {s: dev(f"prior_sigma.{s}") for s in sens}}
        made["fig4cd_development"] = figures.save_figure(figures.development_figure(ep, series), out / "fig4cd_development")[0]
        a = model.association.name
        assoc = {"posterior_response": {a: dev(f"posterior_response.{a}")}, "prior_sigma": {a: dev(f"prior_sigma.{a}")}}
        made["figS3ab_association"] = figures.save_figure(figures.development_figure(ep, assoc), out / "figS3ab_association")[0]
        if model.executive_z_units:
            made["figS3c_executive"] = figures.save_figure(figures.executive_figure(ep, v["executive_mu"], is_self),
                                                           out / "figS3c_executive")[0]
        made["figS8_learning"] = figures.save_figure(figures.learning_curves_figure(
            ep, dev("prediction_error"), dev("free_energy")), out / "figS8_learning")[0]
    return made


def write_report(run_dir: str | Path, formula: str = "paper", animation: bool = True) -> Path:
    """Figures, ``report.md``, ``summary.json`` and a self-contained ``report.html``."""
    run_dir = Path(run_dir)
    summary = analyze_run(run_dir, formula)
    made = draw_figures(run_dir, formula, animation)
    md = summary.to_markdown()
    md_figs = "\n".join(f"![{k}](figures/{p.name})" for k, p in made.items())
    write_text(run_dir / "report.md", md + "\n## Figures\n\n" + md_figs + "\n")
    write_text(run_dir / "summary.json", json.dumps(summary.to_dict(), indent=2, default=float))
    parts = [f"<h1>pvrnn report</h1><p>Run directory: <code>{html.escape(str(run_dir))}</code></p>",
             "<pre style='white-space:pre-wrap'>" + html.escape(md) + "</pre>"]
    for name, path in made.items():
        mime = "image/gif" if path.suffix == ".gif" else "image/png"
        data = base64.b64encode(path.read_bytes()).decode()
        parts.append(f"<h2>{html.escape(name)}</h2><img alt='{html.escape(name)}' src='data:{mime};base64,{data}' "
                     f"style='max-width:100%'>")
    parts.append("<h2>Configuration</h2><pre>" + html.escape(json.dumps(summary.config, indent=2)) + "</pre>")
    page = ("<!doctype html><html><head><meta charset='utf-8'><title>pvrnn report</title>"
            "<style>body{font-family:sans-serif;max-width:1000px;margin:auto}</style></head><body>"
            + "\n".join(parts) + "</body></html>")
    return write_text(run_dir / "report.html", page)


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
        (dest / "figures" / png.name).write_bytes(png.read_bytes())
    # the animation stays out of the repository; its link would dangle
    md = "\n".join(line for line in md.splitlines() if not line.endswith(".gif)"))
    write_text(dest / "summary.json", (run_dir / "summary.json").read_text())
    stages = json.loads((run_dir / "stages.json").read_text()) if (run_dir / "stages.json").is_file() else {}
    lines = [f"# {dest.name}", "", "Made with:", "", "```bash", command or "(command not recorded)", "```", ""]
    if stages:
        lines += ["Stage times (seconds): " + ", ".join(f"{k} {v.get('seconds', float('nan')):.0f}"
                                                      for k, v in stages.items()), ""]
    lines += ["See [report.md](report.md) for the statistics and figures, [summary.json](summary.json) for every "
              "number. Checkpoints and test results are not kept in the repository; the command above remakes them.", ""]
    write_text(dest / "README.md", "\n".join(lines))
    return write_text(dest / "report.md", md + "\n")

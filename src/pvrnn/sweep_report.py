"""Figures and report of a sweep directory (Idei et al. 2022, Fig. S4–S9).

A sweep directory ``OUT`` holds ``sweep.json`` (see [`pvrnn.sweep`][pvrnn.sweep]) and one run
directory per setting. Everything here is read from those files, so
``pvrnn sweep-report OUT`` redraws it at any time, also while settings still run:

* ``attenuation`` figures (S4a–b, S9a–b): the attenuation level — the sensory
  posterior response external − self while reproducing the training data, at the
  last recorded epoch — per network as points, with a box per setting.
* ``development`` figures (S5–S7): posterior response and prior sigma of the
  sensory areas (their mean) over the epochs, per context, one column per setting.
* ``learning`` figures (S8): prediction error and free energy on the training data
  per setting: per-network values at the last epoch, and their course over learning.

``OUT/sweep_report.html`` and ``OUT/sweep_report.md`` list every setting's test-phase
statistics (the paired t-tests of its ``summary.json``) with links to its own report.
"""

from __future__ import annotations

import base64
import html
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import analysis, figures
from .config import ConfigError, ExperimentConfig, config_from_json
from .errors import CheckpointError
from .files import write_text

__all__ = [
    "SettingData",
    "load_state",
    "setting_data",
    "attenuation_figure",
    "development_sweep_figure",
    "learning_sweep_figure",
    "draw_sweep_figures",
    "setting_rows",
    "write_sweep_report",
]

_plt = figures.plt


@dataclass(frozen=True)
class SettingData:
    """What the sweep figures need of one setting's run directory.

    Attributes:
      epochs: (R,) recorded epochs.
      response, sigma: sensory mean posterior response / prior sigma on the training
        data, ``{"self"|"external": (R, N)}``.
      attenuation: (N,) attenuation level at the last recorded epoch.
      prediction_error, free_energy: per sequence, mean over all sequences, (R, N).
    """

    epochs: np.ndarray
    response: dict[str, np.ndarray]
    sigma: dict[str, np.ndarray]
    attenuation: np.ndarray
    prediction_error: np.ndarray
    free_energy: np.ndarray


def load_state(out: Path) -> dict:
    path = out / "sweep.json"
    if not path.is_file():
        raise CheckpointError(f"{out}: no sweep.json; not a sweep directory (run pvrnn sweep first)")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise CheckpointError(f"{path}: not a readable sweep state ({err})") from None


def setting_data(run_dir: Path) -> SettingData | None:
    """The learning measures of one run directory, or None without a learning history."""
    from .history import load_history

    if not (run_dir / "history.npz").is_file() or not (run_dir / "config.json").is_file():
        return None
    config: ExperimentConfig = config_from_json((run_dir / "config.json").read_text())
    history, _ = load_history(run_dir / "history.npz")
    v, is_self = history.values, history.is_self
    sens = [s.name for s in config.model.sensory]

    def sensory_mean(measure: str) -> dict[str, np.ndarray]:
        per = [analysis.development_by_context(v[f"{measure}.{s}"], is_self) for s in sens]
        return {c: np.mean([p[c] for p in per], axis=0) for c in ("self", "external")}

    response, sigma = sensory_mean("posterior_response"), sensory_mean("prior_sigma")
    return SettingData(
        np.asarray(history.epochs),
        response,
        sigma,
        analysis.attenuation_level(response["self"][-1], response["external"][-1]),
        np.asarray(v["prediction_error"]).mean(-1),
        np.asarray(v["free_energy"]).mean(-1),
    )


def _points_and_boxes(ax, values: list[np.ndarray], labels: list[str], ylabel: str, missing: list[str]) -> None:
    """One box per setting with its networks as jittered points (the style of Fig. 4a–b)."""
    pos = np.arange(1, len(values) + 1)
    present = [(p, v) for p, v in zip(pos, values) if v.size]
    if present:
        ax.boxplot([v for _, v in present], positions=[p for p, _ in present], widths=0.5, showfliers=False)
    rng = np.random.default_rng(0)  # fixed jitter: the same figure every time it is drawn
    for p, v in present:
        ax.scatter(p + rng.uniform(-0.12, 0.12, v.size), v, s=14, color="k", alpha=0.7, zorder=3)
    for p, v, why in zip(pos, values, missing):
        if not v.size:
            ax.text(p, 0.5, why, transform=ax.get_xaxis_transform(), ha="center", fontsize=7, color="grey")
    ax.set_xticks(pos, labels)
    ax.set_xlim(0.4, len(values) + 0.6)
    ax.set_ylabel(ylabel)


def attenuation_figure(data: list[SettingData | None], labels: list[str], title: str, missing: list[str]):
    """S4a–b, S9a–b: attenuation level per setting (networks as points, a box each)."""
    fig, ax = _plt.subplots(figsize=(max(3.0, 0.9 * len(labels) + 1.5), 3.2))
    values = [d.attenuation if d is not None else np.zeros(0) for d in data]
    _points_and_boxes(ax, values, labels, "attenuation level\n(response external − self)", missing)
    ax.axhline(0, color="grey", lw=0.7, ls=":")
    epochs = sorted({int(d.epochs[-1]) for d in data if d is not None})
    ax.set_title(f"{title}\n(training data, epoch {', '.join(map(str, epochs)) or '–'})", fontsize=9)
    fig.tight_layout()
    return fig


def development_sweep_figure(data: list[SettingData | None], labels: list[str], title: str, missing: list[str]):
    """S5–S7: sensory posterior response and prior sigma over learning, per context.

    One column per setting; curves are the mean over networks, the range shaded.
    """
    fig, axes = _plt.subplots(
        2, len(labels), figsize=(2.8 * len(labels) + 0.6, 5.0), squeeze=False, sharex="col", sharey="row"
    )
    for j, (d, label, why) in enumerate(zip(data, labels, missing)):
        for i, (measure, key) in enumerate((("posterior response", "response"), ("prior sigma", "sigma"))):
            ax = axes[i, j]
            if d is None:
                ax.text(0.5, 0.5, why, transform=ax.transAxes, ha="center", color="grey", fontsize=8)
            else:
                for c, v in getattr(d, key).items():
                    ax.plot(d.epochs, v.mean(1), color=figures.CONTEXT_COLOURS[c], label=c)
                    ax.fill_between(d.epochs, v.min(1), v.max(1), color=figures.CONTEXT_COLOURS[c], alpha=0.2, lw=0)
            if i == 0:
                ax.set_title(label, fontsize=9)
            else:
                ax.set_xlabel("epoch")
            if j == 0:
                ax.set_ylabel(f"sensory {measure}")
    first = next((j for j, d in enumerate(data) if d is not None), None)
    if first is not None:
        axes[0, first].legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def learning_sweep_figure(data: list[SettingData | None], labels: list[str], title: str, missing: list[str]):
    """S8: prediction error and free energy on the training data per setting.

    Top: per-network values at the last epoch (points and a box per setting).
    Bottom: their course over learning (mean over networks), one line per setting.
    """
    fig, axes = _plt.subplots(2, 2, figsize=(max(7.0, 1.4 * len(labels) + 3), 6.0))
    for j, (name, key) in enumerate((("prediction error", "prediction_error"), ("free energy", "free_energy"))):
        values = [getattr(d, key)[-1] if d is not None else np.zeros(0) for d in data]
        _points_and_boxes(axes[0, j], values, labels, f"{name} per sequence\n(last epoch)", missing)
        ax = axes[1, j]
        for k, (d, label) in enumerate(zip(data, labels)):
            if d is not None:
                ax.plot(d.epochs, getattr(d, key).mean(1), color=f"C{k % 10}", label=label)
        ax.set_yscale("log")
        ax.set_xlabel("epoch")
        ax.set_ylabel(f"{name} per sequence")
    if any(d is not None for d in data):
        axes[1, 0].legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


_DRAW = {"attenuation": attenuation_figure, "development": development_sweep_figure, "learning": learning_sweep_figure}


def draw_sweep_figures(out: str | Path, state: dict | None = None) -> dict[str, Path]:
    """Every figure of ``sweep.json`` into ``out/figures`` (PNG and SVG); returns {name: png}."""
    out = Path(out)
    state = load_state(out) if state is None else state
    cache: dict[str, SettingData | None] = {}
    made = {}
    for f in state.get("figures", []):
        for n in f["settings"]:
            if n not in cache:
                cache[n] = setting_data(out / n)
        data = [cache[n] for n in f["settings"]]
        status = state.get("settings", {})
        missing = [status.get(n, {}).get("status", "pending") for n in f["settings"]]
        missing = [("failed" if m == "failed" else "no data yet") for m in missing]
        fig = _DRAW[f["kind"]](data, list(f["labels"]), f["title"], missing)
        made[f["name"]] = figures.save_figure(fig, out / "figures" / f["name"])[0]
    return made


# ------------------------------------------------------------------ tables


def _num(x, fmt: str = ".4f") -> str:
    return format(x, fmt) if isinstance(x, (int, float)) and math.isfinite(x) else "–"


def setting_rows(out: Path, state: dict) -> list[dict]:
    """One row per setting: status, config change and statistics (from its ``summary.json``)."""
    rows = []
    for name in state.get("order", list(state.get("settings", {}))):
        entry = state.get("settings", {}).get(name)
        if entry is None:
            continue
        run = out / name
        row = {
            "name": name,
            "label": entry.get("label", name),
            "overrides": entry.get("overrides", ""),
            "status": entry.get("status", "pending"),
            "error": entry.get("error", ""),
            "seconds": entry.get("seconds"),
            "report": (run / "report.html").is_file(),
            "summary": {},
        }
        if (run / "summary.json").is_file():
            try:
                row["summary"] = json.loads((run / "summary.json").read_text())
            except json.JSONDecodeError:
                row["error"] = row["error"] or "summary.json unreadable"
        rows.append(row)
    return rows


def _test_cells(summary: dict, measure: str) -> tuple[str, str]:
    test = summary.get("test", {})
    t = test.get("tests", {}).get(measure)
    if t is None:
        per = test.get("per_network", {}).get(measure)
        if per:  # fewer than 2 networks: means only
            return f"{np.mean(per['self']):.4f} / {np.mean(per['external']):.4f}", "(one network)"
        return "–", "–"
    return f"{t['mean_a']:.4f} / {t['mean_b']:.4f}", f"t({t['df']}) = {t['t']:.2f}, p = {t['p']:.3g}"


_HEADER = (
    "setting",
    "change",
    "status",
    "networks × epochs",
    "test response self / external",
    "t-test",
    "test prior σ self / external",
    "t-test",
    "attenuation level (learning)",
    "PE / FE per sequence",
)


def _table_cells(rows: list[dict]) -> list[list[str]]:
    """The table's text cells per setting, in `_HEADER` order (the report link apart)."""
    out = []
    for r in rows:
        s = r["summary"]
        cfg = s.get("config", {}).get("train", {})
        size = f"{cfg.get('networks', '–')} × {s.get('learning', {}).get('epoch', '–')}" if s else "–"
        resp, resp_t = _test_cells(s, "posterior response")
        sig, sig_t = _test_cells(s, "prior sigma")
        lv = s.get("learning", {})
        att = lv.get("attenuation_level")
        att_text = f"{np.mean(att):.3f} ± {np.std(att, ddof=1) if len(att) > 1 else 0:.3f}" if att else "–"
        pefe = (
            f"{_num(np.mean(list(lv['prediction_error'].values())), '.3f')} / "
            f"{_num(np.mean(list(lv['free_energy'].values())), '.3f')}"
            if lv
            else "–"
        )
        status = r["status"] + (f": {r['error']}" if r["error"] else "")
        out.append([r["name"], r["overrides"], status, size, resp, resp_t, sig, sig_t, att_text, pefe])
    return out


def _table_markdown(rows: list[dict]) -> str:
    lines = ["| " + " | ".join(_HEADER + ("report",)) + " |", "|" + "---|" * (len(_HEADER) + 1)]
    for r, cells in zip(rows, _table_cells(rows)):
        link = f"[report]({r['name']}/report.html)" if r["report"] else "–"
        lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells + [link]) + " |")
    return "\n".join(lines)


def _table_html(rows: list[dict]) -> str:
    lines = ["<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in _HEADER + ("report",)) + "</tr>"]
    for r, cells in zip(rows, _table_cells(rows)):
        link = f"<a href='{html.escape(r['name'])}/report.html'>report</a>" if r["report"] else "–"
        lines.append("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in cells) + f"<td>{link}</td></tr>")
    return "\n".join(lines + ["</table>"])


def _markdown(out: Path, state: dict, rows: list[dict], made: dict[str, Path]) -> str:
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    parts = [f"# Sweep: {state.get('title', out.name)}", ""]
    if state.get("description"):
        parts += [state["description"], ""]
    parts += [
        f"Sweep file: `{state.get('sweep_file', '')}`; settings: "
        + ", ".join(f"{v} {k}" for k, v in sorted(counts.items()))
        + ".",
        "",
        "Test phase: per network the mean over the sensory areas and trials; paired two-tailed t-test over "
        "networks, self-produced vs externally produced context (the paper's baseline: posterior response "
        "t(9) = −3.38, p = 0.0082; prior sigma t(9) = −3.32, p = 0.0089). Attenuation level: sensory "
        "posterior response external − self on the training data at the last recorded epoch, mean ± sd over "
        "networks (Idei et al. 2022, Fig. S4, S9).",
        "",
        _table_markdown(rows),
        "",
        "## Figures",
        "",
    ]
    parts += [f"![{n}](figures/{p.name})" for n, p in made.items()]
    return "\n".join(parts) + "\n"


def write_sweep_report(out: str | Path) -> Path:
    """Sweep figures, ``sweep_report.md`` and ``sweep_report.html`` (figures embedded,
    links to each setting's ``report.html``); returns the HTML's path."""
    out = Path(out)
    state = load_state(out)
    try:
        made = draw_sweep_figures(out, state)
    except (CheckpointError, ConfigError, KeyError, ValueError) as err:
        raise CheckpointError(f"{out}: cannot draw the sweep figures: {err}") from None
    rows = setting_rows(out, state)
    md = _markdown(out, state, rows, made)
    write_text(out / "sweep_report.md", md)
    intro = md.split("| setting |", 1)[0].split("\n", 2)[-1]
    parts = [
        f"<h1>Sweep: {html.escape(state.get('title', out.name))}</h1>",
        "<p>" + html.escape(intro.strip()).replace("\n\n", "</p><p>") + "</p>",
        _table_html(rows),
    ]
    for name, path in made.items():
        data = base64.b64encode(path.read_bytes()).decode()
        parts.append(
            f"<h2>{html.escape(name)}</h2><img alt='{html.escape(name)}' src='data:image/png;base64,{data}' "
            "style='max-width:100%'>"
        )
    page = (
        "<!doctype html><html><head><meta charset='utf-8'><title>pvrnn sweep report</title><style>"
        "body{font-family:sans-serif;max-width:1200px;margin:auto}table{border-collapse:collapse;font-size:12px}"
        "td,th{border:1px solid #ccc;padding:3px 5px}</style></head><body>" + "\n".join(parts) + "</body></html>"
    )
    return write_text(out / "sweep_report.html", page)

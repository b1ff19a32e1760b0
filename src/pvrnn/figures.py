"""The paper's figures ([docs/model.md#figures](../model.md#figures)) from learning histories and test results.

Each function takes plain NumPy data and returns a matplotlib ``Figure``;
[`save_figure`][pvrnn.figures.save_figure] writes it as PNG and SVG. Colours: self-produced context blue,
externally produced orange, as in the paper.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from . import analysis  # noqa: E402
from .files import atomic_write  # noqa: E402

__all__ = [
    "CONTEXT_COLOURS",
    "MEASURE_LABELS",
    "save_figure",
    "trial_figure",
    "free_energy_figure",
    "paired_boxplots",
    "development_figure",
    "executive_figure",
    "learning_curves_figure",
    "Line",
    "Panel",
]

SELF, EXTERNAL = "#1f77b4", "#ff7f0e"
CONTEXT_COLOURS = {"self": SELF, "external": EXTERNAL}
#: What each measure is, for axis labels (docs/model.md#analyses).
MEASURE_LABELS = {
    "posterior response": "posterior response\n(mean |Δμ^q| per step)",
    "posterior_response": "posterior response\n(mean |Δμ^q| per step)",
    "prior sigma": "prior sigma\n(mean σ^p per step)",
    "prior_sigma": "prior sigma\n(mean σ^p per step)",
}
#: How the history's recorded epochs are marked on learning curves (a few points are not a curve).
_POINT = {"marker": "o", "markersize": 3}


def save_figure(fig, stem: str | Path) -> list[Path]:
    """Write ``stem.png`` (150 dpi) and ``stem.svg``; close the figure.

    Args:
      fig: the Matplotlib figure.
      stem: the path without suffix (its directory is created).
    """
    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    paths = []
    for ext, kw in (("png", {"dpi": 150}), ("svg", {})):
        path = stem.with_suffix(f".{ext}")
        atomic_write(path, functools.partial(fig.savefig, format=ext, bbox_inches="tight", **kw))
        paths.append(path)
    plt.close(fig)
    return paths


def _switch_line(ax, switch: int) -> None:
    ax.axvline(switch, color="k", lw=0.8, ls="--")


@dataclass(frozen=True)
class Line:
    """One curve of a [`Panel`][pvrnn.figures.Panel]: its legend ``label``, ``values`` (T,), matplotlib colour and
    line style."""

    label: str
    values: np.ndarray
    colour: str = "k"
    style: str = "-"


@dataclass(frozen=True)
class Panel:
    """One panel of the one-trial figure that an environment adds (e.g. the arm's positions)."""

    ylabel: str
    lines: tuple[Line, ...]


def trial_figure(
    trial: dict[str, np.ndarray],
    area_names: list[str],
    sensory_names: list[str],
    switch: int,
    title: str = "",
    panels: tuple[Panel, ...] | list[Panel] = (),
) -> plt.Figure:
    """Fig. 2: one trial's time series.

    ``trial`` holds (T, ...) arrays: ``executive_mu``, per area ``posterior_mu.<a>``,
    ``posterior_sigma.<a>``, ``prior_mu.<a>``, ``prior_sigma.<a>``, per sensory area
    ``prediction_error.<s>``. ``panels``: the environment's own, drawn last (the arm:
    the hand and object positions, [`pvrnn.arm.arm_panels`][pvrnn.arm.arm_panels]).

    Args:
      trial: the trial's (T, ...) arrays by name (above).
      area_names: the model's areas, association first.
      sensory_names: its sensory areas.
      switch: the step at which the context switches (a vertical line).
      title: the figure's title.
      panels: the environment's own panels, drawn last.
    """
    rows = 1 + 2 * len(area_names) + 1 + len(panels)
    fig, axes = plt.subplots(rows, 1, figsize=(8, 1.5 * rows), sharex=True)
    t = np.arange(trial["executive_mu"].shape[0])
    ax = axes[0]
    ax.plot(t, trial["executive_mu"], color="k")
    ax.set_ylabel("exec. μ^q")
    ax.set_ylim(-1.05, 1.05)
    r = 1
    for a in area_names:
        for kind, label in (("mu", "μ"), ("sigma", "σ")):
            ax = axes[r]
            q, p = trial[f"posterior_{kind}.{a}"], trial[f"prior_{kind}.{a}"]
            for j in range(q.shape[-1]):
                ax.plot(t, q[:, j], color=f"C{j}", lw=1.0, label="posterior" if j == 0 else None)
                ax.plot(t, p[:, j], color=f"C{j}", lw=1.0, ls=":", label="prior" if j == 0 else None)
            ax.set_ylabel(f"{a[:5]}. {label}")
            r += 1
    axes[1].legend(loc="upper right", fontsize=7, ncol=2)
    ax = axes[r]
    for j, s in enumerate(sensory_names):
        ax.plot(t, trial[f"prediction_error.{s}"], label=s, color=f"C{j + 2}")
    ax.set_ylabel("PE")
    ax.legend(loc="upper right", fontsize=7)
    for ax, panel in zip(axes[r + 1 :], panels):
        for line in panel.lines:
            ax.plot(t, line.values, color=line.colour, ls=line.style, lw=1.0, label=line.label)
        ax.set_ylabel(panel.ylabel)
        ax.legend(loc="upper right", fontsize=7, ncol=4)
    axes[-1].set_xlabel("step")
    for ax in axes:
        _switch_line(ax, switch)
    if title:
        axes[0].set_title(title)
    fig.tight_layout()
    return fig


def free_energy_figure(free_energy: np.ndarray, spans: dict[str, tuple[int, int]], window: int = 20) -> plt.Figure:
    """Fig. 3: the per-step free energy's moving average over all trials (N, T, K),
    with the context means.

    Args:
      free_energy: (N, T, K) free energy per step and trial.
      spans: steps [start, stop) of each context ([`pvrnn.analysis.context_spans`][pvrnn.analysis.context_spans]).
      window: the moving average's length in steps.
    """
    ma = analysis.free_energy_series(free_energy, window)  # (N, K, T)
    flat = ma.reshape(-1, ma.shape[-1])
    mean, sd = flat.mean(0), flat.std(0)
    raw = np.moveaxis(free_energy, 1, 2).reshape(-1, free_energy.shape[1])
    t = np.arange(mean.size)
    fig, ax = plt.subplots(figsize=(9, 4.5))
    ax.plot(t, mean, color="k", label=f"{window}-step moving average (mean of {flat.shape[0]} trials)")
    ax.fill_between(t, mean - sd, mean + sd, color="k", alpha=0.15, lw=0)
    for c, (a, b) in spans.items():
        m = raw[:, a:b].mean()
        ax.hlines(m, a, b - 1, color=CONTEXT_COLOURS[c], lw=2, label=f"{c} context mean {m:.4f}")
    ax.set_xlabel("test step")
    ax.set_ylabel("free energy per step\n(prediction error + W·KL)")
    ax.legend(fontsize=10, loc="upper left")
    fig.tight_layout()
    return fig


def paired_boxplots(values: dict[str, dict[str, np.ndarray]], tests: dict[str, analysis.PairedTest]) -> plt.Figure:
    """Fig. 4a–b: per measure, box plots of the per-network means in each context,
    with lines joining each network's pair and the paired t-test.

    Args:
      values: ``values[measure][context]`` (N,) per-network means.
      tests: the paired t-test of each measure.
    """
    fig, axes = plt.subplots(1, len(values), figsize=(3.2 * len(values), 3.2))
    axes = np.atleast_1d(axes)
    for ax, (name, ctx) in zip(axes, values.items()):
        data = [ctx["self"], ctx["external"]]
        ax.boxplot(data, tick_labels=["self", "external"], widths=0.5)
        for a, b in zip(*data):
            ax.plot([1, 2], [a, b], color="grey", lw=0.7, alpha=0.7)
        for i, (d, c) in enumerate(zip(data, (SELF, EXTERNAL)), start=1):
            ax.scatter(np.full(len(d), i), d, color=c, s=14, zorder=3)
        t = tests[name]
        ax.set_title(f"{name}\nt({t.df}) = {t.t:.2f}, p = {t.p:.3g}", fontsize=9)
        ax.set_ylabel(MEASURE_LABELS.get(name, name) + ", per network", fontsize=8)
    fig.tight_layout()
    return fig


def development_figure(
    epochs: np.ndarray, series: dict[str, dict[str, dict[str, np.ndarray]]], title: str = ""
) -> plt.Figure:
    """Fig. 4c–d (and S3a–b): measures over learning, per area and context.

    ``series[measure][area][context]`` is (R, N); curves are means over networks with
    the range of networks shaded.

    Args:
      epochs: (R,) the recorded epochs.
      series: ``series[measure][area][context]`` (R, N).
      title: the figure's title.
    """
    measures = list(series)
    areas = list(series[measures[0]])
    fig, axes = plt.subplots(
        len(measures), len(areas), figsize=(3.3 * len(areas), 2.6 * len(measures)), squeeze=False, sharex=True
    )
    for i, m in enumerate(measures):
        for j, a in enumerate(areas):
            ax = axes[i, j]
            for c, v in series[m][a].items():
                ax.plot(epochs, v.mean(1), color=CONTEXT_COLOURS[c], label=c, **_POINT)
                ax.fill_between(epochs, v.min(1), v.max(1), color=CONTEXT_COLOURS[c], alpha=0.2, lw=0)
            ax.set_title(f"{a}: {m.replace('_', ' ')}", fontsize=9)
            if j == 0:
                ax.set_ylabel(MEASURE_LABELS.get(m, m.replace("_", " ")), fontsize=8)
            if i == len(measures) - 1:
                ax.set_xlabel("epoch")
    axes[0, 0].legend(fontsize=7)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def executive_figure(epochs: np.ndarray, executive_mu: np.ndarray, is_self: np.ndarray) -> plt.Figure:
    """S3c and the executive posteriors per epoch: (R, N, S, z) executive means.

    Args:
      epochs: (R,) the recorded epochs.
      executive_mu: (R, N, S, z_C) executive posterior means.
      is_self: (S,) bool, which sequences are self-produced.
    """
    dist = analysis.executive_distance(executive_mu, is_self)[..., 0]  # (R, N)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    ax = axes[0]
    ax.plot(epochs, dist.mean(1), color="k", label="mean over networks", **_POINT)
    ax.fill_between(epochs, dist.min(1), dist.max(1), color="k", alpha=0.15, lw=0, label="range of networks")
    ax.set_xlabel("epoch")
    ax.set_ylabel("executive distance\n|median μ^q self − median μ^q external|")
    ax.legend(fontsize=10)
    ax = axes[1]
    mu = executive_mu[..., 0]
    for mask, c, label in ((is_self, SELF, "self-produced"), (~is_self, EXTERNAL, "externally produced")):
        vals = mu[:, :, mask].reshape(len(epochs), -1)
        ax.scatter(np.repeat(epochs, vals.shape[1]), vals.ravel(), s=6, color=c, alpha=0.4, label=label)
    ax.set_xlabel("epoch")
    ax.set_ylabel("executive posterior mean μ^q\n(one point per network and sequence)")
    ax.legend(fontsize=10, markerscale=2.5)
    fig.tight_layout()
    return fig


def learning_curves_figure(epochs: np.ndarray, pe: dict[str, np.ndarray], fe: dict[str, np.ndarray]) -> plt.Figure:
    """S8: prediction error and free energy (per sequence) over learning, per context.

    Args:
      epochs: (R,) the recorded epochs.
      pe: prediction error per context, {context: (R, N)}.
      fe: free energy per context, {context: (R, N)}.
    """
    fig, axes = plt.subplots(1, 2, figsize=(8, 3))
    for ax, (name, d) in zip(axes, (("prediction error", pe), ("free energy", fe))):
        for c, v in d.items():
            ax.plot(epochs, v.mean(1), color=CONTEXT_COLOURS[c], label=c, **_POINT)
            ax.fill_between(epochs, v.min(1), v.max(1), color=CONTEXT_COLOURS[c], alpha=0.2, lw=0)
        ax.set_yscale("log")
        ax.set_xlabel("epoch")
        ax.set_ylabel(f"{name} per sequence")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    return fig

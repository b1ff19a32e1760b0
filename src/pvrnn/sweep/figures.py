"""The sweep figures: the one registry of figure kinds (title, drawing, data they need).

A kind is a [`FigureKind`][pvrnn.sweep.figures.FigureKind]; ``KINDS`` maps its name
(the ``kind`` of a
sweep file's ``[[figure]]``) to it. The sweep file is checked against this registry,
the default figures take their titles from it, and the report draws with it, so
adding a kind is one entry here and its drawing function.

* ``attenuation`` (Fig. S4a–b, S9a–b): the attenuation level per setting, networks as
  points, a box per setting;
* ``development`` (Fig. S5–S7): posterior response and prior sigma over learning per
  context, one row per sensory area and measure (as Fig. 4c–d draws them), one
  column per setting;
* ``learning`` (Fig. S8): prediction error and free energy per training sequence.

Every drawing function takes ``(data, labels, title, missing)``: per setting its
[`SettingData`][pvrnn.sweep.measures.SettingData] or None, its axis label, the figure's
title, and what to say where a setting has no data; it returns the figure.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .. import figures
from .measures import SettingData

__all__ = ["FigureKind", "KINDS", "attenuation_figure", "development_sweep_figure", "learning_sweep_figure"]

_plt = figures.plt
Data = list[SettingData | None]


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


def attenuation_figure(data: Data, labels: list[str], title: str, missing: list[str]):
    """S4a–b, S9a–b: attenuation level per setting (networks as points, a box each).

    Args:
      data: per setting its [`SettingData`][pvrnn.sweep.measures.SettingData], None without data.
      labels: per setting its axis label.
      title: the figure's title.
      missing: per setting what to say where it has no data.
    """
    fig, ax = _plt.subplots(figsize=(max(3.0, 0.9 * len(labels) + 1.5), 3.2))
    values = [d.attenuation if d is not None else np.zeros(0) for d in data]
    _points_and_boxes(ax, values, labels, "attenuation level\n(response external − self)", missing)
    ax.axhline(0, color="grey", lw=0.7, ls=":")
    epochs = sorted({int(d.epochs[-1]) for d in data if d is not None})
    ax.set_title(f"{title}\n(training data, epoch {', '.join(map(str, epochs)) or '–'})", fontsize=9)
    fig.tight_layout()
    return fig


def _development_rows(data: Data) -> list[tuple[str, str, str]]:
    """The rows of the development figure: (measure key, area, y label), per measure then area."""
    areas = next((d.areas for d in data if d is not None), ())
    return [
        (key, area, f"{area}\n{text}")
        for key, text in (("response", "posterior response"), ("sigma", "prior sigma"))
        for area in areas
    ]


def development_sweep_figure(data: Data, labels: list[str], title: str, missing: list[str]):
    """S5–S7: each sensory area's posterior response and prior sigma over learning, per context.

    One row per measure and sensory area (posterior response of each area, then prior
    sigma of each: the panels of Fig. 4c–d), one column per setting; curves are the
    mean over networks, the range shaded.

    Args:
      data: per setting its [`SettingData`][pvrnn.sweep.measures.SettingData], None without data.
      labels: per setting its column's title.
      title: the figure's title.
      missing: per setting what to say where it has no data.
    """
    rows = _development_rows(data) or [("response", "", "posterior response")]
    fig, axes = _plt.subplots(
        len(rows), len(labels), figsize=(2.8 * len(labels) + 0.8, 2.1 * len(rows) + 0.6), squeeze=False, sharex="col"
    )
    for j, (d, label, why) in enumerate(zip(data, labels, missing)):
        for i, (key, area, ylabel) in enumerate(rows):
            ax = axes[i, j]
            if d is None or area not in d.areas:
                ax.text(0.5, 0.5, why, transform=ax.transAxes, ha="center", color="grey", fontsize=8)
            else:
                for c, v in getattr(d, key)[area].items():
                    ax.plot(d.epochs, v.mean(1), color=figures.CONTEXT_COLOURS[c], label=c)
                    ax.fill_between(d.epochs, v.min(1), v.max(1), color=figures.CONTEXT_COLOURS[c], alpha=0.2, lw=0)
            if i == 0:
                ax.set_title(label, fontsize=9)
            if i == len(rows) - 1:
                ax.set_xlabel("epoch")
            if j == 0:
                ax.set_ylabel(ylabel, fontsize=8)
    for i in range(len(rows)):  # one scale per row, so that the settings compare at a glance
        ys = [ax.get_ylim() for ax in axes[i] if ax.lines]
        for ax in axes[i]:
            if ys:
                ax.set_ylim(min(y[0] for y in ys), max(y[1] for y in ys))
    first = next((j for j, d in enumerate(data) if d is not None), None)
    if first is not None:
        axes[0, first].legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def learning_sweep_figure(data: Data, labels: list[str], title: str, missing: list[str]):
    """S8: prediction error and free energy on the training data per setting.

    Top: per-network values at the last epoch (points and a box per setting).
    Bottom: their course over learning (mean over networks), one line per setting.

    Args:
      data: per setting its [`SettingData`][pvrnn.sweep.measures.SettingData], None without data.
      labels: per setting its axis label.
      title: the figure's title.
      missing: per setting what to say where it has no data.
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


@dataclass(frozen=True)
class FigureKind:
    """One kind of sweep figure.

    Attributes:
      title: the default figure's title (a sweep file without ``[[figure]]`` tables
        gets one figure of each kind over all settings).
      draw: ``(data, labels, title, missing) -> matplotlib Figure``.
      needs: the run-directory files the drawing reads of each setting; a setting
        without them is drawn as missing.
    """

    title: str
    draw: Callable
    needs: tuple[str, ...] = ("config.json", "history.npz")


#: Every sweep figure kind, by the name a sweep file's ``[[figure]] kind`` gives.
KINDS: dict[str, FigureKind] = {
    "attenuation": FigureKind("Attenuation level per setting (cf. Idei et al. 2022, Fig. S4, S9)", attenuation_figure),
    "development": FigureKind(
        "Sensory posterior response and prior sigma over learning, per area (cf. Fig. S5–S7)",
        development_sweep_figure,
    ),
    "learning": FigureKind(
        "Prediction error and free energy on the training data (cf. Fig. S8)", learning_sweep_figure
    ),
}

"""Sweeps: many complete runs of the experiment, one per setting, on Ray or one after another.

The supplementary experiments of Idei et al. 2022 (Fig. S4–S9) change one thing of
the baseline — the latent units of the association area, the executive area, one
level's meta-prior, the deterministic units, the timescales — and repeat the whole
experiment (10 networks learned, the test phase, the analysis) for each value. A
*sweep file* (TOML, [docs/sweeps.md](../sweeps.md)) names a base configuration and the settings;
every setting becomes one run directory ``OUT/<name>/`` made by
[`pvrnn.pipeline.reproduce`][pvrnn.pipeline.reproduce], exactly as ``pvrnn reproduce`` makes it.

The package, one module per concept:

* [`spec`][pvrnn.sweep.spec]: the sweep file (settings, grid, includes, figures, findings);
* [`names`][pvrnn.sweep.names]: setting names, each one safe path component inside ``OUT``;
* [`configs`][pvrnn.sweep.configs]: each setting's config, all checked before a run;
* [`figures`][pvrnn.sweep.figures]: the one registry of figure kinds and their drawings;
* [`measures`][pvrnn.sweep.measures]: what is read of a run directory, per sensory area;
* [`verdict`][pvrnn.sweep.verdict]: the paper's findings as data, their tests and verdicts;
* [`state`][pvrnn.sweep.state]: ``OUT/sweep.json``; [`progress`][pvrnn.sweep.progress]: the progress lines;
* [`task`][pvrnn.sweep.task]: one setting (the Ray task); [`runner`][pvrnn.sweep.runner]: the
  driver and [`SweepOptions`][pvrnn.sweep.runner.SweepOptions]; [`on_ray`][pvrnn.sweep.on_ray]: the Ray runner;
* [`report`][pvrnn.sweep.report]: the sweep report.

Storage rule: every setting writes its run directory straight into ``OUT/<name>/``,
so ``OUT`` must be on storage that every node of a Ray cluster sees under the same
absolute path (a shared file system). Each task checks this before it starts and
fails with a clear line when it cannot see ``OUT``.
"""

from __future__ import annotations

from .configs import base_config, config_digest, plan, setting_config
from .figures import KINDS, FigureKind
from .report import write_sweep_report
from .runner import SweepOptions, SweepOutcome, run_sweep, sweep_summary
from .spec import FigureSpec, Setting, SweepSpec, load_sweep, parse_sets
from .state import STATE_FILE
from .task import TASK_FILE, TOKEN_FILE, run_setting
from .verdict import PAPER_FINDINGS, Finding

#: The figure kinds' names (the keys of :data:`KINDS`).
FIGURE_KINDS = tuple(KINDS)

__all__ = [
    "STATE_FILE",
    "TASK_FILE",
    "TOKEN_FILE",
    "FIGURE_KINDS",
    "KINDS",
    "FigureKind",
    "Setting",
    "FigureSpec",
    "SweepSpec",
    "Finding",
    "PAPER_FINDINGS",
    "parse_sets",
    "load_sweep",
    "base_config",
    "setting_config",
    "config_digest",
    "plan",
    "run_setting",
    "SweepOptions",
    "SweepOutcome",
    "run_sweep",
    "sweep_summary",
    "write_sweep_report",
]

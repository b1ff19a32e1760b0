"""Fake sweep directories for the sweep report's tests: run directories with a made-up
learning history (``config.json`` and ``history.npz``, nothing learned), optionally a
``summary.json`` written from typed summaries as ``pvrnn report`` writes it, and a
``sweep.json`` that says which settings are done. Fast: no JAX work at all."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from helpers import tiny_config
from pvrnn.config import config_to_json, to_dict
from pvrnn.history import History, save_history
from pvrnn.summary import AreaMeasures, LearningSummary, MeasureTest, RunSummary, TestSummary

AREAS = ("proprioception", "exteroception")


def fake_run(run: Path, attenuation, *, seed: int = 0, base: float = 0.2, sigma=None, pe=None, fe=None) -> Path:
    """A run directory whose networks (seeds ``seed`` ..) end learning with the given
    per-network attenuation level (the posterior response external − self, the same in
    both sensory areas: self = ``base``). ``sigma``: per-network prior sigma external −
    self (default: the attenuation); ``pe``, ``fe``: per-network prediction error and
    free energy per sequence (default 1 and 3)."""
    att = np.asarray(attenuation, float)
    n = att.size
    run.mkdir(parents=True, exist_ok=True)
    config = tiny_config(networks=n, epochs=20, seed=seed)
    (run / "config.json").write_text(config_to_json(config))
    is_self = np.array([True, True, False, False])

    def by_context(self_value, external_value) -> np.ndarray:  # (R=2, N, S=4): epoch 0 flat, epoch 20 as given
        last = np.where(is_self[None, :], np.broadcast_to(self_value, (4, n)).T, np.asarray(external_value)[:, None])
        return np.stack([np.full((n, 4), float(np.mean(self_value))), last])

    values = {}
    sig = att if sigma is None else np.asarray(sigma, float)
    for area in AREAS:
        values[f"posterior_response.{area}"] = by_context(np.full(n, base), base + att)
        values[f"prior_sigma.{area}"] = by_context(np.full(n, 0.3), 0.3 + sig)
    for key, v, default in (("prediction_error", pe, 1.0), ("free_energy", fe, 3.0)):
        per = np.full(n, default) if v is None else np.asarray(v, float)
        values[key] = np.stack([per[:, None] * np.ones((n, 4)) * 2, per[:, None] * np.ones((n, 4))])
    save_history(run / "history.npz", History(np.array([0, 20]), values, is_self), {})
    return run


def fake_summary(run: Path, response, sigma, attenuation, *, epoch: int = 20, pe=1.0, fe=3.0) -> RunSummary:
    """``run/summary.json`` of a run with the given test-phase values per network and context
    (``response`` and ``sigma``: ``{"self": (N,), "external": (N,)}``), learning's
    ``attenuation`` level per network at ``epoch`` and its prediction error ``pe`` and free
    energy ``fe`` per sequence (the same in both contexts); returns the summary written."""
    per = {"posterior response": response, "prior sigma": sigma}
    n = len(response["self"])
    spans = {"self": (0, 10), "external": (10, 20)}
    areas = {a: AreaMeasures(dict.fromkeys(spans, 0.0), dict.fromkeys(spans, 0.0)) for a in AREAS}
    test = TestSummary(
        networks=n,
        trials=2,
        switch_step=10,
        spans=spans,
        tests={m: MeasureTest.of(np.asarray(v["self"]), np.asarray(v["external"])) for m, v in per.items()}
        if n >= 2
        else {},
        areas=areas,
        per_network={m: {c: [float(x) for x in v[c]] for c in spans} for m, v in per.items()},
        free_energy_context_means=dict.fromkeys(spans, 0.0),
        executive_flips=0,
    )
    learning = LearningSummary(
        epoch=epoch,
        networks=n,
        areas=areas,
        attenuation_level=[float(x) for x in attenuation],
        executive_distance=0.0,
        prediction_error=dict.fromkeys(spans, pe),
        free_energy=dict.fromkeys(spans, fe),
    )
    summary = RunSummary(to_dict(tiny_config(networks=n)), "paper", test, {}, learning)
    run.mkdir(parents=True, exist_ok=True)
    (run / "summary.json").write_text(json.dumps(summary.to_dict(), indent=2, default=float))
    return summary


def fake_state(out: Path, names, *, status=None, figures=(), findings=None) -> Path:
    """``out/sweep.json`` listing ``names`` in order, each ``done`` unless ``status`` says otherwise."""
    status = status or {}
    doc = {
        "title": "fake",
        "sweep_file": str(out / "fake.toml"),
        "order": list(names),
        "figures": list(figures),
        "settings": {n: {"status": status.get(n, "done"), "label": n, "overrides": ""} for n in names},
    }
    if findings is not None:
        doc["findings"] = findings
    out.mkdir(parents=True, exist_ok=True)
    (out / "sweep.json").write_text(json.dumps(doc))
    return out / "sweep.json"

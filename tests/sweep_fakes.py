"""Fake sweep directories for the sweep report's tests: run directories with a made-up
learning history (``config.json`` and ``history.npz``, nothing learned) and a
``sweep.json`` that says which settings are done. Fast: no JAX work at all."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from helpers import tiny_config
from pvrnn.config import config_to_json
from pvrnn.history import History, save_history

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

"""pvrnn.history: development records of an ensemble and the run's history.npz."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from helpers import tiny_config
from pvrnn.data import synthetic_sequences
from pvrnn.ensemble import init_learning
from pvrnn.errors import CheckpointError
from pvrnn.files import save_arrays
from pvrnn.history import History, development, load_history, save_history


@pytest.fixture(scope="module")
def setup():
    cfg = tiny_config(networks=2)
    train, _ = synthetic_sequences(cfg.data)
    targets = np.swapaxes(train.targets, 0, 1)  # (T, S, D)
    return cfg, train, targets, init_learning(cfg, targets.shape[0], targets.shape[1])


def test_a_record_has_every_measure_per_network_and_sequence_and_its_own_noise_per_epoch(setup):
    cfg, train, targets, state = setup
    N, S = 2, targets.shape[1]
    record = development(state, cfg, targets)
    areas = [a.name for a in cfg.model.areas]
    expected = (
        {f"{m}.{a}" for m in ("posterior_response", "prior_sigma", "kl") for a in areas}
        | {f"prediction_error.{a.name}" for a in cfg.model.sensory}
        | {"prediction_error", "kl.executive", "free_energy", "executive_mu", "executive_sigma"}
    )
    assert set(record) == expected
    assert all(v.shape[:2] == (N, S) for v in record.values())
    assert record["executive_mu"].shape == (N, S, cfg.model.executive_z_units)
    # the executive's sigma is that of its posterior: softplus-positive, one per sequence
    assert record["executive_sigma"].shape == (N, S, cfg.model.executive_z_units)
    assert (record["executive_sigma"] > 0).all()
    again = development(state, cfg, targets)
    np.testing.assert_array_equal(record["free_energy"], again["free_energy"])  # fixed per epoch
    later = development(dataclasses.replace(state, epoch=1), cfg, targets)
    assert not np.array_equal(record["free_energy"], later["free_energy"])  # another epoch, other noise


def test_history_appends_cuts_and_round_trips(setup, tmp_path):
    cfg, train, targets, state = setup
    history = History(np.zeros(0, int), {}, train.is_self)
    for epoch in (0, 10, 20):
        history = history.append(epoch, {"free_energy": np.full((2, 3), float(epoch))})
    assert history.values["free_energy"].shape == (3, 2, 3)
    cut = history.upto(10)
    np.testing.assert_array_equal(cut.epochs, [0, 10])
    path = save_history(tmp_path / "history.npz", history, {"data": "abc"})
    back, meta = load_history(path)
    assert meta == {"data": "abc"}
    np.testing.assert_array_equal(back.epochs, [0, 10, 20])
    np.testing.assert_array_equal(back.values["free_energy"][2], np.full((2, 3), 20.0))
    assert back.is_self.dtype == bool and back.is_self.tolist() == train.is_self.tolist()
    # a history begun without a key (an older pvrnn's) keeps its keys when a record brings one more
    longer = history.append(30, {"free_energy": np.zeros((2, 3)), "executive_sigma": np.ones((2, 3, 1))})
    assert set(longer.values) == {"free_energy"} and longer.values["free_energy"].shape == (4, 2, 3)


def test_a_damaged_history_is_refused_with_one_line(setup, tmp_path):
    _, train, _, _ = setup
    bad = History(np.array([0]), {"free_energy": np.array([[[np.nan]]])}, train.is_self)
    with pytest.raises(CheckpointError, match=r"history\.npz: free_energy holds 1 non-finite value"):
        load_history(save_history(tmp_path / "history.npz", bad, {}))
    save_arrays(tmp_path / "other.npz", {"x": np.zeros(1)}, {})
    with pytest.raises(CheckpointError, match="not a learning history \\(missing 'epochs'\\)"):
        load_history(tmp_path / "other.npz")

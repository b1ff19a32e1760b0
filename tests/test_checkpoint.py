"""pvrnn.checkpoint: the stored layout (names, metadata) that checkpoints written by
earlier versions share, loading, falling back past damaged files, pruning."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from helpers import tiny_config
from pvrnn import checkpoint
from pvrnn.ensemble import init_learning
from pvrnn.errors import CheckpointError
from pvrnn.files import load_arrays, save_arrays

T, S = 20, 8


@pytest.fixture(scope="module")
def state_and_config():
    cfg = tiny_config(networks=2)
    return init_learning(cfg, T, S), cfg


def test_the_stored_layout_is_the_one_every_version_wrote(state_and_config, tmp_path):
    state, cfg = state_and_config
    record = {"free_energy": np.ones((2, S), np.float32)}
    path = checkpoint.save_checkpoint(
        checkpoint.checkpoint_path(tmp_path, 10), dataclasses.replace(state, epoch=10), cfg, {"data": "abc"}, record
    )
    assert path == tmp_path / "checkpoints" / "epoch_00000010.npz"
    arrays, meta = load_arrays(path)
    assert {k: meta[k] for k in ("format", "version", "epoch", "seeds", "data", "history_record")} == {
        "format": "pvrnn-checkpoint",
        "version": 1,
        "epoch": 10,
        "seeds": [cfg.train.seed, cfg.train.seed + 1],
        "data": "abc",
        "history_record": True,
    }
    prefixes = {k.split(".")[0].split("[")[0] for k in arrays}
    assert prefixes == {"weights", "biases", "posterior", "opt_state", "keys", "history"}
    assert arrays["posterior.areas[0]"].shape[:3] == (2, T, S) and arrays["keys"].shape == (2, 2)
    np.testing.assert_array_equal(arrays["history.free_energy"], record["free_energy"])


def test_load_gives_back_the_same_state_and_its_record(state_and_config, tmp_path):
    state, cfg = state_and_config
    path = checkpoint.save_checkpoint(tmp_path / "c.npz", state, cfg, record={"x": np.zeros((2, S))})
    loaded, loaded_cfg, meta, record = checkpoint.load_checkpoint_record(path)
    assert loaded.seeds == state.seeds and loaded.epoch == 0 and loaded_cfg == cfg
    for a, b in zip(checkpoint.checkpoint_arrays(state).values(), checkpoint.checkpoint_arrays(loaded).values()):
        np.testing.assert_array_equal(a, b)
    assert list(record) == ["x"]
    # a checkpoint of the first version carries no record: it loads with an empty one
    arrays, meta = load_arrays(path)
    save_arrays(
        tmp_path / "old.npz",
        {k: v for k, v in arrays.items() if not k.startswith("history.")},
        {k: v for k, v in meta.items() if k != "history_record"},
    )
    assert checkpoint.load_checkpoint_record(tmp_path / "old.npz")[3] == {}
    with pytest.raises(CheckpointError, match="architecture does not match the config: model.association.d_units"):
        other = dataclasses.replace(cfg.model, association=dataclasses.replace(cfg.model.association, d_units=6))
        checkpoint.load_checkpoint(path, dataclasses.replace(cfg, model=other))


def test_the_newest_usable_checkpoint_skips_damaged_ones_and_pruning_keeps_the_newest(state_and_config, tmp_path):
    state, cfg = state_and_config
    for epoch in (10, 20, 30):
        checkpoint.save_checkpoint(
            checkpoint.checkpoint_path(tmp_path, epoch), dataclasses.replace(state, epoch=epoch), cfg
        )
    newest = checkpoint.latest_checkpoint(tmp_path)
    assert newest is not None
    newest.write_bytes(newest.read_bytes()[:200])  # a damaged newest checkpoint
    files = checkpoint.list_checkpoints(tmp_path)
    loaded, _, _, _, used, skipped = checkpoint.newest_usable_checkpoint(files)
    assert used.name == "epoch_00000020.npz" and loaded.epoch == 20
    assert len(skipped) == 1 and "epoch_00000030.npz: not a readable pvrnn file" in skipped[0]
    with pytest.raises(CheckpointError, match="the checkpoint .*epoch_00000020.npz is intact: use it instead"):
        checkpoint.load_checkpoint(newest)
    removed = checkpoint.prune_checkpoints(tmp_path, keep=2)
    assert [p.name for p in removed] == ["epoch_00000010.npz"]
    assert [p.name for p in checkpoint.list_checkpoints(tmp_path)] == ["epoch_00000020.npz", "epoch_00000030.npz"]
    assert checkpoint.prune_checkpoints(tmp_path, keep=0) == []


def test_data_fingerprint_is_the_digest_of_float32_targets_then_bools():
    targets = np.linspace(-1, 1, 60).reshape(3, 4, 5)
    is_self = np.array([1, 0, 1])
    fp = checkpoint.data_fingerprint(targets, is_self)
    assert fp == checkpoint.data_fingerprint(targets.astype(np.float32), is_self.astype(bool)) and len(fp) == 16
    assert fp != checkpoint.data_fingerprint(targets, 1 - is_self)


def test_config_differences_name_every_leaf():
    a = {"model": {"x": 1, "sub": {"y": 2}}, "k": "a"}
    b = {"model": {"x": 1, "sub": {"y": 3}}, "k": "b"}
    assert checkpoint.config_differences(a, b, "config") == [
        "config.k: checkpoint 'a', config 'b'",
        "config.model.sub.y: checkpoint 2, config 3",
    ]

import numpy as np
import pytest

from pvrnn.arm import SET_POSTURE, forward_kinematics
from pvrnn.arm_data import cycle_statistics, synthetic_sequences
from pvrnn.config import ConfigError, DataConfig
from pvrnn.data import (
    DataError,
    context_shuffle,
    load_sequences,
    load_test_objects,
    read_directory,
    read_target_file,
    write_sequences,
)


def test_synthetic_statistics_resemble_the_recordings(published):
    real, _ = read_directory(published / "training_targets", 5)
    synth, test = synthetic_sequences(DataConfig())
    r = cycle_statistics(real[:24, :, :3])
    s = cycle_statistics(synth.targets[:24, :, :3])
    # movement phases: mean |Δm| per joint and step (real 0.314) within ±0.04
    assert abs(s["move_mean_abs_step"] - r["move_mean_abs_step"]) < 0.04
    # sequences differ in vigour about as much (real 0.285–0.343) within ±0.04
    assert abs(s["move_per_sequence_min"] - r["move_per_sequence_min"]) < 0.04
    assert abs(s["move_per_sequence_max"] - r["move_per_sequence_max"]) < 0.04
    # hold phases 17–19: nearly still (docs/model.md#the-published-recordings: |Δm| ≤ 0.035), spread ≤ 0.08
    assert s["hold_mean_abs_step"] <= 0.035 and r["hold_mean_abs_step"] <= 0.035
    assert s["hold_spread"] <= 0.08
    # the held posture is the set posture, within 0.02 per joint
    np.testing.assert_allclose(s["hold_posture"], r["hold_posture"], atol=0.02)
    np.testing.assert_allclose(s["hold_posture"], SET_POSTURE, atol=0.02)
    # the range of the joints and the spread of the free movement (within 0.05)
    assert -0.8 - 1e-6 <= s["min"] and s["max"] <= 0.8 + 1e-6  # float32 of ±0.8
    np.testing.assert_allclose(s["move_std"], r["move_std"], atol=0.05)
    # cycle boundaries: the hold phase repeats every 20 steps, including 100
    still = np.abs(np.diff(synth.targets[:24, :, :3], axis=1)).mean(axis=(0, 2))
    assert still[98] < 0.03 and still[99] > 0.1  # step 99 holds, step 100 moves


def test_synthetic_contexts_follow_the_published_layout():
    synth, test = synthetic_sequences(DataConfig(self_count=24, seed=3))
    x = synth.targets
    assert x.shape == (48, 200, 5) and x.dtype == np.float32
    assert synth.is_self.tolist() == [True] * 24 + [False] * 24
    np.testing.assert_allclose(x[:24, :, 3:], forward_kinematics(x[:24, :, :3].astype(np.float64)), atol=1e-6)
    np.testing.assert_array_equal(x[24:, :, :3], x[:24, :, :3])
    perm = context_shuffle(24)
    np.testing.assert_array_equal(x[24:, :, 3:], x[perm, :, 3:])
    assert np.all(perm != np.arange(24))  # a derangement
    assert test.shape == (8, 200, 2)


def test_published_data_shuffle_is_the_one_we_use(published):
    real, _ = read_directory(published / "training_targets", 5)
    np.testing.assert_array_equal(real[24:, :, 3:], real[context_shuffle(24), :, 3:])


def test_synthetic_data_is_seeded_and_sized():
    a, ta = synthetic_sequences(DataConfig(seed=1, self_count=10, length=57, test_count=3))
    b, tb = synthetic_sequences(DataConfig(seed=1, self_count=10, length=57, test_count=3))
    c, _ = synthetic_sequences(DataConfig(seed=2, self_count=10, length=57, test_count=3))
    np.testing.assert_array_equal(a.targets, b.targets)
    np.testing.assert_array_equal(ta, tb)
    assert a.targets.shape == (20, 57, 5) and ta.shape == (3, 57, 2)
    assert not np.allclose(a.targets, c.targets)


def test_round_trip_through_files(tmp_path):
    synth, _ = synthetic_sequences(DataConfig(self_count=8, length=30))
    write_sequences(tmp_path, synth.targets)
    back = load_sequences(tmp_path, 5)
    np.testing.assert_allclose(back.targets, synth.targets, atol=1e-7)
    assert back.is_self.tolist() == synth.is_self.tolist()
    explicit = load_sequences(tmp_path, 5, self_count=3)
    assert explicit.is_self.sum() == 3


def test_test_objects_from_published(published):
    obj = load_test_objects(published / "test_targets", 5, slice(3, 5))
    assert obj.shape == (8, 200, 2)


def _write(path, text):
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    "content,message",
    [
        ("0.1\t0.2\t0.3\n", "expected 5 columns, found 3"),
        ("0.1 0.2 0.3 abc 0.5\n", "'abc' is not a number"),
        ("0.1 0.2 nan 0.4 0.5\n", "column 2 is nan"),
        ("0.1 0.2 0.3 0.4 1.5\n", "column 4 is 1.5, expected a value in \\[-1, 1\\]"),
        ("\n\n", "holds no rows"),
    ],
)
def test_bad_data_files_name_file_and_line(tmp_path, content, message):
    good = "" if "no rows" in message else "0.1 0.2 0.3 0.4 0.5\n"
    path = _write(tmp_path / "target_0000.txt", good + content)
    with pytest.raises(DataError, match=message) as err:
        read_target_file(path, 5)
    assert "target_0000.txt" in str(err.value)
    if "holds no rows" not in message:
        assert ":2:" in str(err.value)


def test_unequal_lengths_and_empty_directory(tmp_path):
    with pytest.raises(DataError, match="no target_"):
        load_sequences(tmp_path, 5)
    _write(tmp_path / "target_0000.txt", "0.1 0.2 0.3 0.4 0.5\n" * 4)
    _write(tmp_path / "target_0001.txt", "0.1 0.2 0.3 0.4 0.5\n" * 3)
    with pytest.raises(DataError, match="target_0001.txt: 3 rows.*same length"):
        load_sequences(tmp_path, 5)
    with pytest.raises(DataError, match="not a directory"):
        load_sequences(tmp_path / "missing", 5)


def test_odd_file_count_needs_explicit_labels(tmp_path):
    for i in range(3):
        _write(tmp_path / f"target_{i:04d}.txt", "0.1 0.2 0.3 0.4 0.5\n" * 4)
    with pytest.raises(DataError, match="give data.self_count"):
        load_sequences(tmp_path, 5)
    assert load_sequences(tmp_path, 5, self_count=2).is_self.tolist() == [True, True, False]
    with pytest.raises(DataError, match="self_count = 5"):
        load_sequences(tmp_path, 5, self_count=5)


def test_shuffle_rejects_a_block_of_one():
    with pytest.raises(ConfigError, match="block of one"):
        context_shuffle(9)
    assert sorted(context_shuffle(10)) == list(range(10))

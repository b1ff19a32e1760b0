"""pvrnn.files: atomic writes (fsync of the file and of its directory, nothing left on
failure), arrays without pickle, and digests that keep their stored values."""

from __future__ import annotations

import hashlib
import json
import os
import stat

import numpy as np
import pytest

from pvrnn import files
from pvrnn.errors import CheckpointError, OutputError


def _fsynced_kinds(monkeypatch) -> list[str]:
    """Record what every os.fsync call flushes: "file" or "directory"."""
    kinds: list[str] = []
    real = os.fsync

    def fsync(fd):
        kinds.append("directory" if stat.S_ISDIR(os.fstat(fd).st_mode) else "file")
        return real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    return kinds


def test_atomic_write_fsyncs_the_file_then_its_directory(tmp_path, monkeypatch):
    kinds = _fsynced_kinds(monkeypatch)
    path = files.write_text(tmp_path / "sub" / "a.json", '{"x": 1}')
    assert path.read_text() == '{"x": 1}'
    assert kinds == ["file", "directory"]  # the data before the rename, the rename after
    assert sorted(p.name for p in path.parent.iterdir()) == ["a.json"]


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    target = files.write_text(tmp_path / "a.txt", "old")

    def broken(f):
        f.write(b"half")
        raise RuntimeError("killed mid-write")

    with pytest.raises(RuntimeError, match="killed mid-write"):
        files.atomic_write(target, broken)
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]


def test_an_os_error_becomes_one_line_naming_the_target(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match=r"^cannot write \S*/file/out\.txt: .* \(E[A-Z]+\)$"):
        files.write_text(tmp_path / "file" / "out.txt", "y")


def test_written_files_follow_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        path = files.write_text(tmp_path / "a.txt", "x")
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == 0o640


def test_atomic_path_keeps_the_extension_and_its_leftovers_are_recognised(tmp_path):
    target = tmp_path / "clip.gif"
    with files.atomic_path(target, suffix=".gif") as tmp:
        assert tmp.parent == tmp_path and tmp.name.endswith(".tmp.gif") and files.TEMPORARY.match(tmp.name)
        tmp.write_bytes(b"GIF89a")
        leftover = tmp_path / tmp.name.replace(".tmp.gif", "x.tmp.gif")
        leftover.write_bytes(b"a killed writer's temporary")
    assert target.read_bytes() == b"GIF89a"
    (tmp_path / "keep.tmp").write_text("not ours: not hidden")
    assert files.remove_temporaries([tmp_path, tmp_path / "missing"]) == [leftover]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.gif", "keep.tmp"]


def test_arrays_round_trip_without_pickle_and_refuse_what_pvrnn_did_not_write(tmp_path):
    arrays = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.array([True, False])}
    path = files.save_arrays(tmp_path / "x.npz", arrays, {"format": "test", "n": 2})
    back, meta = files.load_arrays(path)
    assert meta == {"format": "test", "n": 2} and set(back) == {"a", "b"}
    np.testing.assert_array_equal(back["a"], arrays["a"])
    np.savez(tmp_path / "plain.npz", a=np.zeros(2))
    with pytest.raises(CheckpointError, match="no metadata"):
        files.load_arrays(tmp_path / "plain.npz")
    (tmp_path / "cut.npz").write_bytes(path.read_bytes()[:100])
    with pytest.raises(CheckpointError, match="not a readable pvrnn file"):
        files.load_arrays(tmp_path / "cut.npz")


def test_flatten_unflatten_checks_names_and_shapes():
    tree = {"w": (np.zeros((2, 3)), np.ones(4))}
    named = files.flatten(tree, "weights")
    assert sorted(named) == ["weights['w'][0]", "weights['w'][1]"]
    back = files.unflatten(tree, named, "weights", "f.npz")
    np.testing.assert_array_equal(back["w"][1], np.ones(4))
    with pytest.raises(CheckpointError, match=r"f\.npz: weights\['w'\]\[0\] has shape \(3,\)"):
        files.unflatten(tree, {**named, "weights['w'][0]": np.zeros(3)}, "weights", "f.npz")
    with pytest.raises(CheckpointError, match="no array \"weights\\['w'\\]\\[1\\]\""):
        files.unflatten(tree, {"weights['w'][0]": np.zeros((2, 3))}, "weights", "f.npz")


def test_first_non_finite_names_the_array_and_the_networks():
    arrays = {
        "ok": np.zeros((3, 2)),
        "bad": np.array([[0.0, 1.0], [np.nan, np.inf], [0.0, 0.0]]),
        "ints": np.array([1, 2]),
    }
    assert files.first_non_finite(arrays) == ("bad", 2, [1])
    assert files.first_non_finite({"ok": np.zeros(2)}) is None


def test_digests_are_sha256_prefixes_of_fixed_byte_layouts(tmp_path):
    # these values are stored in results files and sweep state: they must never change
    assert files.bytes_digest(b"") == "e3b0c44298fc1c14"
    assert files.text_digest("abc") == hashlib.sha256(b"abc").hexdigest()[:16] == "ba7816bf8f01cfea"
    value = {"b": [1, 2.5], "a": "x"}
    assert (
        files.json_digest(value, length=6) == hashlib.sha256(json.dumps(value, sort_keys=True).encode()).hexdigest()[:6]
    )
    x = np.arange(12, dtype=np.float64).reshape(3, 4)
    expected = hashlib.sha256(np.ascontiguousarray(x.T).tobytes() + np.array([1, 0], bool).tobytes())
    assert files.array_digest(x.T, np.array([1, 0], bool)) == expected.hexdigest()[:16]
    assert files.array_digest(x) != files.array_digest(x.astype(np.float32))  # the caller's dtype counts
    path = tmp_path / "blob"
    path.write_bytes(os.urandom(3 << 20))  # several read blocks
    assert files.file_digest(path, length=64) == hashlib.sha256(path.read_bytes()).hexdigest()


def test_refuse_overwriting_protects_inputs_and_run_files(tmp_path):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.json").write_text("{}")
    with pytest.raises(OutputError, match="a file of the run directory"):
        files.refuse_overwriting(run / "history.npz")
    with pytest.raises(OutputError, match="checkpoints/ directory"):
        files.refuse_overwriting(run / "checkpoints" / "x.npz")
    (tmp_path / "data.txt").write_text("1 2 3")
    with pytest.raises(OutputError, match=r"^--out \S*data\.txt: is an input of this command"):
        files.refuse_overwriting(tmp_path / "data.txt", [tmp_path / "data.txt"], what="--out")
    assert files.refuse_overwriting(run / "forward.npz") == run / "forward.npz"


def test_ensure_writable_finds_a_bad_directory_before_work(tmp_path):
    files.ensure_writable(tmp_path / "out", 10_000)
    assert list((tmp_path / "out").iterdir()) == []  # the probe is gone
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match="nothing was computed"):
        files.ensure_writable(tmp_path / "file" / "sub")

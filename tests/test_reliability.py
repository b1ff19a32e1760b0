"""Hostile use: bad inputs, damaged files, concurrent writers, full and read-only
disks. Each stops with one line naming the file, field or process — nothing lost,
nothing silent. (Kills and signals during learning: tests/test_faults.py.)"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from click.testing import CliRunner

from helpers import tiny_config
from pvrnn import analysis, runlock, training
from pvrnn.checkpoint import load_checkpoint, save_checkpoint
from pvrnn.cli import main
from pvrnn.config import ConfigError, load_config, to_dict
from pvrnn.data import DataError, load_sequences
from pvrnn.errors import CheckpointError, OutputError, PvrnnError, RunLocked, TrainingDiverged
from pvrnn.files import load_arrays, save_arrays, write_text
from pvrnn.history import load_history


def cli(args, cwd: Path | None = None):
    old = os.getcwd()
    if cwd is not None:
        os.chdir(cwd)
    try:
        return CliRunner().invoke(main, [str(a) for a in args])
    finally:
        os.chdir(old)


def one_line(result) -> str:
    """The single ``Error:`` line of a failed command (no traceback)."""
    assert result.exit_code == 1, result.output
    # an unhandled exception also exits 1 under CliRunner: insist on the handled kind
    assert isinstance(result.exception, SystemExit), repr(result.exception)
    assert "Traceback" not in result.output
    errors = [x for x in result.output.splitlines() if x.startswith("Error:")]
    assert len(errors) == 1, result.output
    return errors[0]


@pytest.fixture(scope="module")
def made(tmp_path_factory) -> Path:
    """Data in the authors' layout and a small run learned from it (20 epochs, both
    checkpoints kept), made through the command line with a relative --data."""
    root = tmp_path_factory.mktemp("made")
    assert (
        cli(["data", "synth", "d", "--self-count", "4", "--length", "20", "--test-count", "2"], cwd=root).exit_code == 0
    )
    cfg = to_dict(tiny_config(networks=2, epochs=20))
    cfg["test"]["trials"] = 2
    (root / "tiny.json").write_text(json.dumps(cfg))
    res = cli(
        [
            "train",
            "--config",
            "tiny.json",
            "--data",
            "d",
            "--out",
            "run",
            "--quiet",
            "--set",
            "train.checkpoint_every=10",
        ],
        cwd=root,
    )
    assert res.exit_code == 0, res.output
    return root


@pytest.fixture
def run(made, tmp_path) -> Path:
    dst = tmp_path / "run"
    shutil.copytree(made / "run", dst)
    return dst


def _rewrite(path: Path, meta_bytes: bytes | None = None, replace: dict[str, np.ndarray] | None = None) -> None:
    """Rewrite an .npz with other metadata bytes or arrays (a hand edit)."""
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    if meta_bytes is not None:
        arrays["__meta__"] = np.frombuffer(meta_bytes, np.uint8)
    arrays.update(replace or {})
    with open(path, "wb") as f:
        np.savez(f, **arrays)


# ------------------------------------------------------------------- errors


def test_errors_share_one_base_and_keep_their_builtin_bases():
    from pvrnn.config import ConfigError as C1
    from pvrnn.data import DataError as C3
    from pvrnn.errors import CheckpointError as C2

    for cls in (C1, C2, C3, OutputError):
        assert issubclass(cls, PvrnnError) and issubclass(cls, ValueError)
    assert issubclass(TrainingDiverged, RuntimeError) and issubclass(RunLocked, PvrnnError)


def test_what_the_cli_catches_is_one_public_error_base():
    from pvrnn import errors

    assert issubclass(errors.MissingDependency, PvrnnError) and issubclass(errors.MissingDependency, ImportError)
    # a failed field check shows a public type in a user's traceback (it was config._FieldError)
    with pytest.raises(ConfigError) as caught:
        load_config(overrides=["test.switch_step=500"])
    assert type(caught.value) is errors.FieldError and type(caught.value).__module__ == "pvrnn.errors"
    assert str(caught.value).startswith("test.switch_step: expected within the trial")


def test_reproduce_into_a_run_of_another_config_is_an_output_error(run):
    from pvrnn.pipeline import reproduce

    (run / "stages.json").write_text(json.dumps({"learn": {"key": "another config's"}}))
    with pytest.raises(OutputError, match="holds a learning run of another config; use another run directory"):
        reproduce(tiny_config(networks=2, epochs=20), run, progress=False)


# --------------------------------------------------------------------- data


def _data_dir(tmp_path: Path, names: list[str], content: bytes = b"0.1 0.2 0.3 0.4 0.5\n" * 3) -> Path:
    d = tmp_path / "data"
    d.mkdir()
    for n in names:
        (d / n).write_bytes(content)
    return d


@pytest.mark.parametrize(
    "content, message",
    [
        ("0.1 0.2 0.3 0.4 0.5 # 10°\n".encode("latin-1"), r"target_0001.txt:1: byte 0xb0 at offset 24 is not UTF-8"),
        ("0.1 0.2 0.3 0.4 0.5\n".encode("utf-16"), "target_0001.txt: a UTF-16 text file"),
        ("0.1 0.2 0.3 0.4 0.5\n".encode("utf-16-le"), "target_0001.txt: holds a NUL byte at offset 1"),
        (bytes(range(256)), "target_0001.txt: holds a NUL byte at offset 0"),
    ],
)
def test_non_utf8_data_files_are_named(tmp_path, content, message):
    d = _data_dir(tmp_path, ["target_0000.txt"])
    (d / "target_0001.txt").write_bytes(content)
    with pytest.raises(DataError, match=message):
        load_sequences(d, 5)


def test_utf8_bom_is_accepted(tmp_path):
    d = _data_dir(tmp_path, ["target_0000.txt"])
    (d / "target_0001.txt").write_bytes(b"\xef\xbb\xbf" + b"0.1 0.2 0.3 0.4 0.5\n" * 3)
    assert load_sequences(d, 5).targets.shape == (2, 3, 5)


def test_gaps_and_duplicates_in_the_numbering_are_refused(tmp_path):
    d = _data_dir(tmp_path, ["target_0000.txt", "target_0001.txt", "target_0003.txt", "target_0004.txt"])
    with pytest.raises(DataError, match=r"numbered 0-4 but 1 number\(s\) are missing \(2\)"):
        load_sequences(d, 5)
    (d / "target_0002.txt").write_bytes(b"0 0 0 0 0\n" * 3)
    (d / "target_2.txt").write_bytes(b"0 0 0 0 0\n" * 3)
    with pytest.raises(DataError, match="target_0002.txt and target_2.txt both have number 2"):
        load_sequences(d, 5)
    # through the command line: one line, and no run directory appears
    res = cli(["train", "--data", d, "--out", tmp_path / "r"])
    assert "both have number 2" in one_line(res) and not (tmp_path / "r").exists()


# ------------------------------------------------------------------- config


@pytest.mark.parametrize(
    "name, text, message",
    [
        ("c.json", "[1, 2]", "expected a JSON table of sections .* got a list"),
        ("c.json", '"train"', "got a str"),
        ("c.toml", "model = 3", "model: expected a table, got int"),
        ("c.toml", "[test]\nswitch_step = 200\n", r"test.switch_step: expected within the trial, 2 ... 199"),
    ],
)
def test_config_files_of_the_wrong_shape(tmp_path, name, text, message):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_config(path)
    assert message.split(":")[0].split(" ")[0] in one_line(cli(["train", "--config", path, "--out", tmp_path / "r"]))


def test_switch_must_leave_both_contexts_non_empty():
    for bad in (0, 1, 20):
        with pytest.raises(ConfigError, match="switch_step"):
            load_config(overrides=["test.length=20", f"test.switch_step={bad}", "test.window=4"])
    load_config(overrides=["test.length=20", "test.switch_step=19", "test.window=4"])


def test_truncated_run_config_is_one_line(run):
    text = (run / "config.json").read_text()
    (run / "config.json").write_text(text[: len(text) // 2])
    line = one_line(cli(["analyze", run]))
    assert "config.json: not valid JSON" in line and "truncated" in line


# -------------------------------------------------------------- checkpoints


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda m: {**m, "epoch": "abc"}, "metadata epoch is 'abc', expected an integer"),
        (lambda m: {k: v for k, v in m.items() if k != "seeds"}, "the metadata lack seeds"),
        (lambda m: [m], "the metadata .* is a JSON list"),
        (lambda m: {**m, "config": {**m["config"], "model": 3}}, r"metadata config\): model: expected a table"),
        (None, "the metadata .* is not valid JSON"),
    ],
)
def test_hand_edited_checkpoint_metadata(run, tmp_path, edit, message):
    ck = run / "checkpoints" / "epoch_00000020.npz"
    _, meta = load_arrays(ck)
    _rewrite(ck, b'{"epoch": 20, "se' if edit is None else json.dumps(edit(meta)).encode())
    with pytest.raises(CheckpointError, match=message):
        load_checkpoint(ck)
    line = one_line(cli(["test", ck, "--out", tmp_path / "o.npz"]))
    assert "epoch_00000020.npz" in line and "epoch_00000010.npz is intact" in line
    assert not (tmp_path / "o.npz").exists()


def test_non_finite_checkpoint_is_refused_on_load(run, tmp_path):
    ck = run / "checkpoints" / "epoch_00000020.npz"
    arrays, _ = load_arrays(ck)
    w = arrays["weights.areas[1].recurrent"].copy()
    w[1, 0, 0] = np.nan
    _rewrite(ck, replace={"weights.areas[1].recurrent": w})
    for args in (["test", run, "--out", tmp_path / "o.npz"], ["forward", ck, "--out", tmp_path / "f.npz"]):
        line = one_line(cli(args))
        assert (
            "epoch_00000020.npz: array weights.areas[1].recurrent holds 1 non-finite value(s) (network(s) of seed 1)"
            in line
        )
    assert not (tmp_path / "o.npz").exists() and not (tmp_path / "f.npz").exists()


def test_nan_is_never_an_executive_sign_change():
    exe = np.full((3, 10, 2), -0.5)
    exe[0, 6:, :] = 0.5  # network 0: both trials change sign after the switch at 5
    exe[1, 7, 0] = np.nan  # network 1: a NaN is no change of sign
    exe[2, :, 1] = np.nan  # network 2: NaN throughout
    assert analysis.executive_sign_changes(exe, 5) == 2


def test_non_finite_history_is_refused(run):
    h = run / "history.npz"
    arrays, meta = load_arrays(h)
    arrays["value.free_energy"] = arrays["value.free_energy"].copy()
    arrays["value.free_energy"][1, 0, 0] = np.inf
    save_arrays(h, arrays, meta)
    assert "history.npz: free_energy holds 1 non-finite value(s)" in one_line(cli(["analyze", run]))


def test_a_directory_without_checkpoints_is_named(tmp_path):
    (tmp_path / "R").mkdir()
    line = one_line(cli(["test", tmp_path / "R", "--out", tmp_path / "x.npz"]))
    assert f"{tmp_path / 'R'}: no checkpoints" in line and "None" not in line


def test_outputs_that_would_overwrite_inputs_are_refused(run, tmp_path):
    ck = run / "checkpoints" / "epoch_00000020.npz"
    before = {p: p.read_bytes() for p in [ck, run / "history.npz", run / "config.json"]}
    cases = [
        (["test", run, "--out", run / "checkpoints" / "epoch_00000020.npz"], "checkpoints/ directory"),
        (["test", ck, "--out", run / "config.json"], "a file of the run directory"),
        (["forward", run, "--out", run / "history.npz"], "is a file of the run directory"),
        (["forward", ck, "--out", ck], "lies in a run's checkpoints/"),
    ]
    for args, message in cases:
        assert message in one_line(cli(args)), args
    assert {p: p.read_bytes() for p in before} == before


def test_files_follow_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        for mask, mode in ((0o022, 0o644), (0o077, 0o600), (0o002, 0o664)):
            os.umask(mask)
            p = write_text(tmp_path / f"f{mask:o}.txt", "x")
            assert p.stat().st_mode & 0o777 == mode
    finally:
        os.umask(old)


# ------------------------------------------------------------------ locking


def test_second_writer_is_refused_with_the_holders_pid(tmp_path, capsys):
    target = tmp_path / "R"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from pvrnn import runlock; "
            "runlock.acquire(sys.argv[1], 'pvrnn train'); print('locked', flush=True); time.sleep(120)",
            str(target),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout is not None
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(RunLocked, match=f"in use by process {holder.pid} \\(pvrnn train\\)"):
            runlock.acquire(target)
        line = one_line(
            cli(
                [
                    "train",
                    "--out",
                    target,
                    "--epochs",
                    "0",
                    "--set",
                    "train.networks=1",
                    "--set",
                    "data.self_count=2",
                    "--set",
                    "data.length=20",
                    "--set",
                    "test.length=20",
                    "--set",
                    "test.switch_step=10",
                ]
            )
        )
        assert f"in use by process {holder.pid}" in line
    finally:
        holder.kill()
        holder.wait()
    # the holder died by SIGKILL: its lock file stays, the lock itself went with it
    assert (target / runlock.LOCK_NAME).read_text().startswith(str(holder.pid))
    with runlock.locked(target, "test"):
        with runlock.locked(target, "nested"):  # re-entrant within a process
            assert runlock.holds(target)
    assert f"left by process {holder.pid}" in capsys.readouterr().err
    assert not (target / runlock.LOCK_NAME).exists()


# ----------------------------------------------------- full and read-only disks


@pytest.fixture
def small_disk(tmp_path):
    mnt = tmp_path / "disk"
    mnt.mkdir()
    if os.geteuid() != 0:
        pytest.skip("disk-full tests mount a 6 MiB tmpfs, which needs root")
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=6m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a 6 MiB tmpfs for disk-full tests: {res.stderr.strip()}")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def _fill(mnt: Path) -> None:
    with open(mnt / "filler", "wb", buffering=0) as f:
        try:
            while True:
                f.write(b"\0" * 65536)
        except OSError:
            pass


def test_full_disk_fails_fast_with_one_line(run, small_disk, monkeypatch):
    _fill(small_disk)
    from pvrnn import experiment

    monkeypatch.setattr(experiment, "test_phase", lambda *a, **k: pytest.fail("the test phase ran on a full disk"))
    line = one_line(cli(["test", run, "--out", small_disk / "results.npz"]))
    assert "No space left on device (ENOSPC)" in line or "KiB free on that file system" in line
    assert "nothing was computed" in line
    line = one_line(cli(["forward", run, "--out", small_disk / "f.npz"]))
    assert "results" not in line and str(small_disk) in line
    with pytest.raises(OutputError, match=r"cannot write .*big.txt: No space left on device \(ENOSPC\)"):
        write_text(small_disk / "big.txt", "x" * (1 << 20))
    assert sorted(p.name for p in small_disk.iterdir()) == ["filler"]  # no temporary left behind


def test_read_only_directory_is_one_line(run, small_disk):
    subprocess.run(["mount", "-o", "remount,ro", str(small_disk)], check=True)
    line = one_line(cli(["forward", run, "--out", small_disk / "f.npz"]))
    assert "Read-only file system (EROFS)" in line
    line = one_line(cli(["train", "--out", small_disk / "r", "--epochs", "0"]))
    assert "cannot create the run directory" in line and "EROFS" in line
    line = one_line(cli(["data", "synth", small_disk / "s", "--self-count", "2", "--length", "20"]))
    assert str(small_disk / "s") in line and "Read-only file system (EROFS)" in line  # any OS error: one line


# ---------------------------------------------------------------- resuming


def _train_args(made: Path, run: Path, *extra) -> list:
    return [
        "train",
        "--config",
        made / "tiny.json",
        "--data",
        made / "d",
        "--out",
        run,
        "--quiet",
        "--set",
        "train.checkpoint_every=10",
        *extra,
    ]


def test_resume_refusals(made, run, tmp_path):
    # an empty or mistyped directory: nothing to resume, and nothing created
    line = one_line(cli(_train_args(made, tmp_path / "typo", "--resume")))
    assert "nothing to resume" in line and not (tmp_path / "typo").exists()
    config_before = (run / "config.json").read_text()
    line = one_line(cli(_train_args(made, run, "--resume", "--epochs", "10")))
    assert "at epoch 20 already, but train.epochs = 10" in line and "--epochs 20 or more" in line
    line = one_line(cli(_train_args(made, run, "--resume", "--seed", "5")))
    assert "config.train.seed: checkpoint 0, config 5" in line and "may change" in line
    line = one_line(cli(_train_args(made, run, "--resume", "--set", "train.beta2=0.99")))
    assert "config.train.beta2" in line
    line = one_line(cli(["train", "--data", made / "d", "--out", made / "d"]))
    assert "is the data directory" in line
    assert (run / "config.json").read_text() == config_before  # refusals change nothing


def test_resume_falls_back_past_a_truncated_checkpoint_and_records_changes(made, run, tmp_path):
    newest = run / "checkpoints" / "epoch_00000020.npz"
    data = newest.read_bytes()
    newest.write_bytes(data[: len(data) // 3])
    (run / "checkpoints" / ".epoch_00000030.npz.abcd1234.tmp").write_bytes(b"half")  # as a kill leaves it
    line = one_line(cli(["test", run, "--out", tmp_path / "o.npz"]))
    assert "epoch_00000020.npz: not a readable pvrnn file" in line and "epoch_00000010.npz is intact" in line
    # resume from another working directory, the data spelled differently (absolute),
    # with a lower learning rate and more epochs: allowed, said and recorded
    stored = json.loads((run / "config.json").read_text())["data"]["source"]
    assert stored == str((made / "d").resolve())
    res = cli(_train_args(made, run, "--resume", "--epochs", "30", "--set", "train.learning_rate=0.0005"), cwd=tmp_path)
    assert res.exit_code == 0, res.output
    assert "resuming from the older" in res.output and "epoch_00000010.npz (epoch 10)" in res.output
    assert "train.learning_rate 0.001 -> 0.0005" in res.output
    assert "removed 1 temporary file(s)" in res.output
    state, config, meta = load_checkpoint(run)
    assert state.epoch == 30 and config.train.learning_rate == 0.0005
    assert meta["changes"] == [
        {"epoch": 10, "key": "train.learning_rate", "old": 0.001, "new": 0.0005},
        {"epoch": 10, "key": "train.epochs", "old": 20, "new": 30},
    ]
    history, hmeta = load_history(run / "history.npz")
    np.testing.assert_array_equal(history.epochs, [0, 10, 20, 30])
    assert hmeta["changes"] == meta["changes"]
    assert not list(run.glob("checkpoints/.*.tmp"))


def test_divergence_with_a_finite_but_exploding_free_energy(tmp_path, monkeypatch):
    cfg = tiny_config(networks=2, epochs=30)
    from pvrnn.data import synthetic_sequences

    train, _ = synthetic_sequences(cfg.data)
    real = training.train_epochs

    def exploding(state, fn, epochs):  # finite, but a million times the start after epoch 10
        new, (F, pe, kl) = real(state, fn, epochs)
        return new, ((F * 1e6 if state.epoch >= 10 else F), pe, kl)

    monkeypatch.setattr(training, "train_epochs", exploding)
    with pytest.raises(TrainingDiverged, match=r"rose above 1000 times .* epochs 10 and 15 .*epoch_00000010"):
        training.train(cfg, train, tmp_path / "run", progress=False)
    # a state with an overflowed Adam moment (F still finite) is named, and never written
    state, _, _ = load_checkpoint(tmp_path / "run")
    leaves, treedef = jax.tree_util.tree_flatten_with_path(state.opt_state)
    target = "[0].nu[1].executive"
    new = [leaf.at[1, 0, 0, 0].set(np.inf) if jax.tree_util.keystr(path) == target else leaf for path, leaf in leaves]
    inf_state = dataclasses.replace(state, opt_state=jax.tree_util.tree_unflatten(treedef, new))
    assert training._first_non_finite_leaf(inf_state) == ("opt_state" + target, [1])
    with pytest.raises(TrainingDiverged, match=r"not written: opt_state\[0\].nu\[1\].executive holds 1 non-finite"):
        save_checkpoint(tmp_path / "x.npz", inf_state, cfg)
    assert not (tmp_path / "x.npz").exists()


# ---------------------------------------------------------------- importing the authors' files


class _Hostile:
    """Unpickles into a call of os.system: what a hostile generate_*.npy would hide."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


@pytest.fixture(scope="module")
def torch_files(published, tmp_path_factory):
    """Hostile and malformed variants of the authors' model_*.pth and generate_*.npy."""
    torch = pytest.importorskip("torch")
    d, src = tmp_path_factory.mktemp("import"), published / "trained_model"
    state = torch.load(src / "model_00200000.pth", weights_only=True)
    np.save(d / "hostile.npy", np.array(_Hostile(d / "MARKER"), dtype=object), allow_pickle=True)
    np.save(d / "scalar.npy", np.float64(3.0))
    torch.save([1, 2, 3], d / "list.pth")
    torch.save({**state, "top.layers.1.A.0": torch.zeros(5)}, d / "one_d.pth")
    torch.save(torch.nn.Linear(2, 2), d / "module.pth")
    return d, src


@pytest.mark.parametrize(
    "model, generate, message",
    [
        (None, "hostile.npy", r"hostile.npy: refused to rebuild posix.system; not the authors' result dictionary"),
        (None, "scalar.npy", r"scalar.npy: holds a float64 array of shape \(\); expected the authors' result dict"),
        ("list.pth", None, r"list.pth: holds a list, expected a PyTorch state_dict"),
        ("one_d.pth", None, r"one_d.pth: top.layers.1.A.0 .* has shape \(5,\), expected \(sequences, steps, 6\)"),
        ("module.pth", None, r"module.pth: holds pickled Python objects .* nothing of it was run"),
    ],
)
def test_import_refuses_hostile_and_malformed_files_with_one_line(torch_files, tmp_path, model, generate, message):
    d, src = torch_files
    model_path = d / model if model else src / "model_00200000.pth"
    generate_path = d / generate if generate else src / "generate_00200000.npy"
    line = one_line(cli(["import", model_path, generate_path, "--out", tmp_path / "o.npz"]))
    assert re.search(message, line), line
    assert "weights_only=False" not in line
    assert not (d / "MARKER").exists()  # the hostile pickle ran nothing
    assert not (tmp_path / "o.npz").exists()


def test_the_authors_result_dictionary_loads_with_the_restricted_unpickler(published):
    torch = pytest.importorskip("torch")
    from pvrnn.importer import read_result_dict

    path = published / "trained_model" / "generate_00200000.npy"
    ours, theirs = read_result_dict(path), np.load(path, allow_pickle=True).item()
    assert list(ours) == list(theirs)
    for key, value in theirs.items():
        for a, b in zip(
            ours[key] if isinstance(value, list) else [ours[key]], value if isinstance(value, list) else [value]
        ):
            assert torch.equal(a, b) if isinstance(b, torch.Tensor) else a == b, key


def _target_files_in_a_small_process(directory: Path) -> subprocess.CompletedProcess:
    """``data.target_files(directory)`` in a child limited to 1.5 GiB of data, so that a cost
    growing with the numbers' range fails there (MemoryError), not on this machine."""
    import resource

    code = (
        "import sys\nfrom pvrnn.data import target_files\nfrom pvrnn.errors import DataError\n"
        f"try:\n    target_files({str(directory)!r})\nexcept DataError as err:\n    print(err)\n"
    )

    def limit():
        resource.setrlimit(resource.RLIMIT_DATA, (3 << 29, 3 << 29))

    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, preexec_fn=limit, env=env
    )


def test_a_huge_file_number_costs_what_the_files_present_cost(tmp_path):
    d = _data_dir(tmp_path, ["target_0000.txt", "target_999999999999.txt"])
    proc = _target_files_in_a_small_process(d)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.strip() == (
        f"{d}: the target files are numbered 0-999999999999 but 999999999998 number(s) are missing "
        "(1, 2, 3, 4, 5 ...); the context of a file follows from its position, so renumber the files without gaps"
    )


def test_only_ascii_digits_number_a_file(tmp_path):
    d = _data_dir(tmp_path, ["target_0000.txt", "target_0001.txt", "target_\u0660\u0660\u0660\u0662.txt"])
    with pytest.raises(
        DataError, match=r"'target_\\u0660\\u0660\\u0660\\u0662.txt' numbers its file with digits other"
    ):
        load_sequences(d, 5)


# ---------------------------------------------------------------- reproduce's stages


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    """A tiny ``pvrnn reproduce`` run (2 networks, 20 epochs, 2 test trials, no comparison variants)."""
    from pvrnn.pipeline import reproduce

    cfg = tiny_config(networks=2, epochs=20)
    cfg = dataclasses.replace(cfg, test=dataclasses.replace(cfg.test, trials=2, compare_executive_kl=False))
    run = tmp_path_factory.mktemp("reproduced") / "R"
    reproduce(cfg, run, progress=False, animation=False)
    return cfg, run


def _reproduce_again(cfg, run: Path, caplog) -> list[str]:
    """Run reproduce once more; its stage lines."""
    import logging

    from pvrnn.pipeline import reproduce

    caplog.clear()
    with caplog.at_level(logging.INFO, logger="pvrnn"):
        reproduce(cfg, run, progress=False, animation=False)
    return [r.getMessage() for r in caplog.records]


def test_a_finished_stage_counts_only_if_its_file_is_its_own(reproduced, tmp_path, caplog):
    cfg, original = reproduced
    run = tmp_path / "R"
    shutil.copytree(original, run)
    results = run / "test_results.npz"
    good = results.read_bytes()
    arrays, meta = load_arrays(results)

    def same_as_before() -> bool:  # the rerun is the same computation
        again, again_meta = load_arrays(results)
        same_meta = {**again_meta, "checkpoint": ""} == {**meta, "checkpoint": ""}  # the path is the copy's
        return same_meta and all(np.array_equal(again[k], v) for k, v in arrays.items())

    # truncated: before, skipped as done, then BadZipFile for ever
    results.write_bytes(good[: len(good) // 2])
    lines = _reproduce_again(cfg, run, caplog)
    assert any(
        "test_results.npz: not a readable pvrnn file" in x and "running this test phase again" in x for x in lines
    )
    assert same_as_before()
    # one network's results (as if copied from another run): redone
    save_arrays(results, {k: v[:1] for k, v in arrays.items()}, {**meta, "seeds": meta["seeds"][:1]})
    lines = _reproduce_again(cfg, run, caplog)
    assert any("holds 1 network(s), the run 2; running this test phase again" in x for x in lines), lines
    # made with other test settings (pvrnn test --set test.trials=1 into the run): redone
    save_arrays(
        results, arrays, {**meta, "config": {**meta["config"], "test": {**meta["config"]["test"], "trials": 1}}}
    )
    lines = _reproduce_again(cfg, run, caplog)
    assert any("made with other test.* or environment.* settings; running this test phase again" in x for x in lines), (
        lines
    )
    assert same_as_before()
    # the intact file of this stage: skipped
    lines = _reproduce_again(cfg, run, caplog)
    assert any("test phase: done already, skipped" in x for x in lines), lines


def test_a_damaged_stages_file_is_checked_again_not_a_traceback(reproduced, tmp_path, caplog):
    cfg, original = reproduced
    run = tmp_path / "R"
    shutil.copytree(original, run)
    text = (run / "stages.json").read_text()
    (run / "stages.json").write_text(text[: len(text) // 2])
    lines = _reproduce_again(cfg, run, caplog)
    assert any("stages.json: not valid JSON" in x for x in lines), lines
    assert json.loads((run / "stages.json").read_text())["learn"]["epoch"] == 20


# ---------------------------------------------------------------- paths, edited configs, exports


def test_a_symlink_loop_as_data_or_out_is_one_line(tmp_path):
    loop = tmp_path / "loop"
    loop.symlink_to(loop)
    for args, option in (
        (["train", "--data", loop, "--out", tmp_path / "r"], "--data"),
        (["train", "--out", loop], "--out"),
        (["reproduce", "--data", loop, "--out", tmp_path / "r"], "--data"),
        (["reproduce", "--out", loop], "--out"),
    ):
        assert (
            one_line(cli(args))
            == f"Error: {option} {loop}: a loop of symbolic links (it leads back to itself); give a real directory"
        )
    assert not (tmp_path / "r").exists()


def test_a_config_json_that_does_not_describe_the_checkpoints_is_refused(run):
    cfg = json.loads((run / "config.json").read_text())
    cfg["model"]["association"]["z_units"] += 3
    (run / "config.json").write_text(json.dumps(cfg))
    line = one_line(cli(["analyze", run]))
    newest = run / "checkpoints" / "epoch_00000020.npz"
    assert line == (
        f"Error: {run / 'config.json'}: describes another architecture than the networks of {newest}: "
        "model.association.z_units: checkpoint 2, config 5; the file was edited: put the run's own config.json back"
    )


def test_report_refuses_to_export_into_the_run_itself(run):
    before = sorted(p.name for p in run.iterdir())
    for target in (run, run / "figures"):
        line = one_line(cli(["report", run, "--export", target]))
        assert line.startswith(f"Error: --export {target}: lies in the run directory {run}, whose report it would")
    assert sorted(p.name for p in run.iterdir()) == before


def test_given_test_trajectories_set_how_long_a_trial_may_be(made, run, tmp_path):
    objects = tmp_path / "objects"
    objects.mkdir()
    for i in range(2):
        np.savetxt(objects / f"target_{i:04d}.txt", np.full((30, 5), 0.1), delimiter="\t")
    out = tmp_path / "t.npz"
    # the run's own (synthetic) test trajectories have 20 steps; the given ones 30
    base = ["test", run, "--objects", objects, "--out", out, "--quiet", "--set", "test.iterations=1"]
    res = cli([*base, "--set", "test.length=25", "--set", "test.switch_step=12"])
    assert res.exit_code == 0, res.output
    assert "ran 2×2 trials of 25 steps" in res.output
    line = one_line(cli([*base, "--set", "test.length=40", "--set", "test.switch_step=12"]))
    assert line == "Error: test trajectories have 30 steps, but test.length is 40"


def test_report_in_the_c_locale_with_a_non_ascii_run_directory(reproduced, tmp_path):
    _, original = reproduced
    run = tmp_path / "Lauf-ü"
    shutil.copytree(original, run)
    env = {**os.environ, "LANG": "C", "LC_ALL": "C", "PYTHONUTF8": "0", "PYTHONPATH": os.pathsep.join(sys.path)}
    proc = subprocess.run(
        [sys.executable, "-m", "pvrnn.cli", "report", os.fsencode(run)], capture_output=True, env=env, timeout=600
    )
    assert proc.returncode == 0, proc.stderr.decode(errors="replace")[-3000:]
    assert b"Traceback" not in proc.stderr
    assert (run / "report.html").is_file()

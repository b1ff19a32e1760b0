"""Fault injection: learning killed with SIGKILL at 20 seeded moments ends where an
uninterrupted run ends, bit for bit; SIGTERM stops learning with a checkpoint.

The processes are real (forked by tests/fault_helper.py from one warm interpreter,
compiling from a persistent cache the first one fills), so kills interrupt real
file writes and real XLA execution.
"""

from __future__ import annotations

import json
import random
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from helpers import tiny_config
from pvrnn.config import to_dict
from pvrnn.files import load_arrays

HELPER = Path(__file__).with_name("fault_helper.py")


@pytest.fixture(scope="module")
def jax_cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("jax-cache")


def _helper(plan: dict, tmp_path: Path, timeout: float) -> dict:
    plan_path, report_path = tmp_path / "plan.json", tmp_path / "report.json"
    plan_path.write_text(json.dumps(plan))
    proc = subprocess.run(
        [sys.executable, str(HELPER), str(plan_path), str(report_path)], capture_output=True, text=True, timeout=timeout
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(report_path.read_text())


def _kill_plan(seed: int) -> list[dict]:
    """20 kills in a seeded order: inside running chunks, external kills at random
    moments once training runs, and each phase of checkpoint and history writes (the
    history ones right after the checkpoint they belong to). Each kill lets a run
    advance about one checkpoint at most, so the run cannot finish before the 20th."""
    rng = random.Random(seed)
    kills = [{"kind": "chunk", "after_chunks": rng.randint(2, 3), "delay": rng.uniform(0, 0.01)} for _ in range(5)]
    kills += [{"kind": "external", "after_chunks": rng.randint(2, 3), "delay": rng.uniform(0, 0.02)} for _ in range(5)]
    for phase, n in (("mid", 2), ("before_rename", 2), ("after_rename", 2)):
        kills += [{"kind": "checkpoint", "phase": phase, "occurrence": 1}] * n
    for phase, n in (("mid", 2), ("before_rename", 1), ("after_rename", 1)):
        kills += [{"kind": "history", "phase": phase, "occurrence": 2}] * n
    rng.shuffle(kills)
    return kills


def _files(run: Path) -> dict[str, tuple[dict, dict]]:
    out = {}
    for p in sorted(run.glob("checkpoints/*.npz")) + [run / "history.npz"]:
        out[str(p.relative_to(run))] = load_arrays(p)
    return out


@pytest.mark.slow
def test_sigkill_at_20_moments_ends_bit_identical(tmp_path, jax_cache):
    config = tiny_config(networks=2, epochs=300)
    plan = {
        "mode": "faults",
        "config": to_dict(config),
        "cache": str(jax_cache),
        "reference": str(tmp_path / "reference"),
        "run": str(tmp_path / "run"),
        "kills": _kill_plan(2026),
    }
    report = _helper(plan, tmp_path, timeout=600)
    attempts = report["attempts"]
    assert len(attempts) == 20
    assert all(a["killed"] for a in attempts), [a for a in attempts if not a["killed"]]
    assert report["reference"]["exit"] == 0 and report["final"]["exit"] == 0, report
    # the kills did leave half-written temporaries behind; resuming cleared them
    assert any(a["leftovers"] for a in attempts)
    ref, run = _files(tmp_path / "reference"), _files(tmp_path / "run")
    assert list(run) == list(ref) == ["checkpoints/epoch_00000290.npz", "checkpoints/epoch_00000300.npz", "history.npz"]
    for name, (arrays, meta) in ref.items():
        got_arrays, got_meta = run[name]
        assert got_meta == meta, name
        assert sorted(got_arrays) == sorted(arrays), name
        for key, value in arrays.items():
            assert got_arrays[key].dtype == value.dtype and np.array_equal(got_arrays[key], value), (name, key)
    history = ref["history.npz"][0]
    np.testing.assert_array_equal(history["epochs"], np.arange(0, 301, 10))
    assert (tmp_path / "run" / "config.json").read_text() == (tmp_path / "reference" / "config.json").read_text()
    left = [
        p.name
        for d in (tmp_path / "run", tmp_path / "run" / "checkpoints")
        for p in d.iterdir()
        if p.name.startswith(".")
    ]
    assert left == [], left  # no temporaries, no probe, no lock file


def test_sigterm_finishes_the_chunk_writes_a_checkpoint_and_exits_143(tmp_path, jax_cache):
    config = tiny_config(networks=2, epochs=100_000)
    cfg_path = tmp_path / "config.json"
    cfg_path.write_text(json.dumps(to_dict(config)))
    run = tmp_path / "run"
    plan = {
        "mode": "sigterm",
        "config": to_dict(config),
        "cache": str(jax_cache),
        "run": str(run),
        "after_chunks": 3,
        "argv": ["train", "--config", str(cfg_path), "--out", str(run), "--quiet"],
    }
    report = _helper(plan, tmp_path, timeout=300)
    assert report["exit"] == 143, report
    lines = [x for x in report["stderr"].splitlines() if x.strip()]
    stop = [x for x in lines if x.startswith("stopped by SIGTERM at epoch")]
    assert len(stop) == 1 and "--resume" in stop[0] and "Traceback" not in report["stderr"], report["stderr"]
    epoch = int(stop[0].split("at epoch ")[1].split()[0])
    assert epoch % 5 == 0 and 0 < epoch < 100_000  # the chunk in flight was finished
    newest = sorted((run / "checkpoints").glob("epoch_*.npz"))[-1]
    assert newest.name == f"epoch_{epoch:08d}.npz"
    history, _ = load_arrays(run / "history.npz")
    assert history["epochs"][-1] == epoch  # checkpoint and history agree
    assert not (run / ".pvrnn.lock").exists()  # the lock went with the process


# ---------------------------------------------------------------- Ctrl-C and SIGHUP from outside


def _command_env(cache: Path) -> dict[str, str]:
    """The environment of a ``pvrnn`` child process: this process's, its import path, and
    the compilation cache ``cache`` (every program kept, so a later child reuses it)."""
    import os

    return {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(sys.path),
        "JAX_COMPILATION_CACHE_DIR": str(cache),
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
    }


def _signal_command(args: list, after: str, delay: float, signum: int, cache: Path) -> tuple[int, str]:
    """Run ``pvrnn ARGS`` as a real process; send ``signum`` ``delay`` s after ``after`` shows in its
    output; return (exit status, stdout and stderr together)."""
    import time

    env = _command_env(cache)
    # Ctrl-C raises KeyboardInterrupt as in a terminal, even where this test runs with SIGINT ignored
    start = (
        "import signal; signal.signal(signal.SIGINT, signal.default_int_handler); from pvrnn.cli import main; main()"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", start, *map(str, args)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=env
    )
    assert proc.stdout is not None
    seen = b""
    while after.encode() not in seen:
        byte = proc.stdout.read(1)
        assert byte, f"ended before {after!r}: {seen.decode(errors='replace')[-3000:]}"
        seen += byte
    time.sleep(delay)
    proc.send_signal(signum)
    rest = proc.stdout.read()
    return proc.wait(timeout=300), (seen + rest).decode(errors="replace")


@pytest.fixture(scope="module")
def small_run(tmp_path_factory) -> Path:
    """A tiny learned run directory (2 networks, 20 epochs, a 20-step test phase)."""
    from click.testing import CliRunner

    from pvrnn.cli import main

    root = tmp_path_factory.mktemp("small-run")
    cfg = to_dict(tiny_config(networks=2, epochs=20))
    cfg["test"]["trials"] = 2
    (root / "tiny.json").write_text(json.dumps(cfg))
    res = CliRunner().invoke(
        main, ["train", "--config", str(root / "tiny.json"), "--out", str(root / "run"), "--quiet"]
    )
    assert res.exit_code == 0, res.output
    return root


def _assert_clean_stop(rc: int, stderr: str, code: int = 130) -> None:
    assert rc == code, (rc, stderr[-3000:])
    assert "Traceback" not in stderr and "Segmentation" not in stderr, stderr[-3000:]


@pytest.mark.parametrize("delay", [0.2, 1.5])
def test_ctrl_c_during_the_test_phase_exits_130_without_a_crash(small_run, jax_cache, delay):
    # the bar appears before the first chunk is compiled and dispatched: the signal lands
    # while XLA works (before the fix: a segmentation fault, exit status 139)
    out = small_run / "t.npz"
    args = ["test", small_run / "run", "--out", out, "--set", "test.iterations=40"]
    rc, stderr = _signal_command(args, "test phase (", delay, signal.SIGINT, jax_cache)
    _assert_clean_stop(rc, stderr)
    assert "interrupted; files written so far are complete" in stderr
    assert not out.exists() and not list(small_run.glob(".t.npz*"))


# A garbage-collector callback that raises KeyboardInterrupt once: what a Ctrl-C arriving
# while JAX's own gc callback runs does. Python reports it as "Exception ignored" and
# carries on. It fires in a collection forced just before the test phase dispatches its
# first chunk, so the whole test phase is still ahead. (Left to the collector's own
# timing, the first collection inside the loop of chunks could come after the last
# chunk, and the process end before the Ctrl-C was delivered again: a flaky exit 0.)
_DROPPED_CTRL_C = """
import gc, signal, sys
signal.signal(signal.SIGINT, signal.default_int_handler)
fired = []
def callback(phase, info):
    frame = sys._getframe(0).f_back
    while frame is not None and frame.f_code.co_name != "_advance_in_chunks":
        frame = frame.f_back
    if phase == "start" and frame is not None and frame.f_locals.get("done") == 0 and not fired:
        fired.append(1)
        print("dropping a Ctrl-C", file=sys.stderr, flush=True)
        raise KeyboardInterrupt
gc.callbacks.append(callback)
from pvrnn import closed_loop
compiled_advance = closed_loop._advance
def advance(*args):
    if not fired:
        gc.collect()
    return compiled_advance(*args)
closed_loop._advance = advance
from pvrnn.cli import main
main()
"""


def test_a_ctrl_c_python_drops_in_a_gc_callback_still_stops_the_test_phase(small_run, jax_cache):
    out = small_run / "dropped.npz"
    env = _command_env(jax_cache)
    args = ["test", str(small_run / "run"), "--out", str(out), "--set", "test.iterations=40"]
    proc = subprocess.run(
        [sys.executable, "-c", _DROPPED_CTRL_C, *args], capture_output=True, text=True, env=env, timeout=300
    )
    assert "dropping a Ctrl-C" in proc.stderr, proc.stderr[-3000:]
    _assert_clean_stop(proc.returncode, proc.stderr)
    assert "interrupted; files written so far are complete" in proc.stderr
    assert not out.exists() and not list(small_run.glob(".dropped.npz*"))


def test_ctrl_c_early_in_train_and_sighup_while_learning(small_run, jax_cache):
    cfg = small_run / "tiny.json"
    # Ctrl-C while learning starts (compiling): a checkpoint of the epoch reached, 130
    run = small_run / "early"
    args = ["train", "--config", cfg, "--out", run, "--epochs", "100000", "--quiet"]
    rc, stderr = _signal_command(args, "data:", 0.5, signal.SIGINT, jax_cache)
    _assert_clean_stop(rc, stderr)
    # SIGHUP (the terminal closed) while learning: like SIGTERM, a checkpoint, the lock released, 129
    run = small_run / "hup"
    args = ["train", "--config", cfg, "--out", run, "--epochs", "100000"]
    rc, stderr = _signal_command(args, "epoch 10:", 0.0, signal.SIGHUP, jax_cache)
    _assert_clean_stop(rc, stderr, 129)
    stop = [x for x in stderr.splitlines() if x.startswith("stopped by SIGHUP at epoch")]
    assert len(stop) == 1 and "checkpoint" in stop[0], stderr[-3000:]
    epoch = int(stop[0].split("at epoch ")[1].split()[0])
    assert (run / "checkpoints" / f"epoch_{epoch:08d}.npz").is_file()
    assert not (run / ".pvrnn.lock").exists()

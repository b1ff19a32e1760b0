"""Fault injection: learning killed with SIGKILL at 20 seeded moments ends where an
uninterrupted run ends, bit for bit; SIGTERM stops learning with a checkpoint.

The processes are real (forked by tests/fault_helper.py from one warm interpreter,
compiling from a persistent cache the first one fills), so kills interrupt real
file writes and real XLA execution.
"""

from __future__ import annotations

import json
import random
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

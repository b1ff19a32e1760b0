"""Fault injection for learning runs: real processes killed at chosen and random moments.

Run by tests/test_faults.py as ``python tests/fault_helper.py PLAN.json REPORT.json``.
This process imports JAX and pvrnn once and then forks one child per training
attempt, so every attempt is a real process that dies by a real SIGKILL, without
paying the interpreter's start-up again. JAX's backend is never started in this
parent (forking a process whose XLA threads run is unsafe); the children compile
from a persistent compilation cache that the first child fills.

Plan (JSON): ``{"mode": "faults" | "sigterm", "config": {...}, "cache": DIR, ...}``.

* faults: ``reference`` (run dir, learned without interruption) and ``run`` (run
  dir, learned through ``kills``): a list of ``{"kind", "delay"}``. Kinds: ``chunk``
  (SIGKILL by a timer while a chunk runs), ``external`` (SIGKILL sent by this parent
  at a random moment after training started), and ``checkpoint``/``history`` with
  ``phase`` ``mid`` (half the bytes of the temporary written), ``before_rename``
  (temporary complete, not renamed) or ``after_rename`` (file in place, the next
  step not done), at the child's ``occurrence``-th write of that file (history: 1 is
  the write when learning starts, 2 the one right after the child's first checkpoint).
  Every attempt resumes the run; a last one finishes it.
* sigterm: learn through the command line and send SIGTERM after a few chunks.

The report (JSON) lists what happened to every attempt.
"""

from __future__ import annotations

import io
import json
import os
import select
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

plan = json.loads(Path(sys.argv[1]).read_text())
os.environ["JAX_COMPILATION_CACHE_DIR"] = plan["cache"]
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"] = "0"

sys.path.insert(0, str(Path(__file__).resolve().parent))

from pvrnn import cli, files, training  # noqa: E402
from pvrnn.config import ExperimentConfig, from_dict  # noqa: E402
from pvrnn.data import synthetic_sequences  # noqa: E402

CONFIG = from_dict(ExperimentConfig, plan["config"])
DATA, _ = synthetic_sequences(CONFIG.data)


def _die() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def _arm(kill: dict, events_fd: int) -> None:
    """Install the child's hooks: announce every chunk on ``events_fd``; kill where asked."""
    real_epochs = training.train_epochs

    calls = [0]

    def train_epochs(state, fn, epochs):
        os.write(events_fd, b"c")
        calls[0] += 1
        if kill["kind"] == "chunk" and calls[0] == kill["after_chunks"]:  # compiled by then: a running chunk
            threading.Timer(kill["delay"], _die).start()
        return real_epochs(state, fn, epochs)

    training.train_epochs = train_epochs
    if kill["kind"] not in ("checkpoint", "history"):
        return
    real_write = files.atomic_write
    seen = [0]

    def atomic_write(path, write, suffix=""):
        name = Path(path).name
        ours = name.startswith("epoch_") if kill["kind"] == "checkpoint" else name == "history.npz"
        if ours:
            seen[0] += 1
        if not ours or seen[0] != kill["occurrence"]:
            return real_write(path, write, suffix)
        if kill["phase"] == "after_rename":
            out = real_write(path, write, suffix)
            _die()
            return out

        def partial(f):
            buf = io.BytesIO()
            write(buf)
            data = buf.getvalue()
            f.write(data[: len(data) // 2] if kill["phase"] == "mid" else data)
            f.flush()
            os.fsync(f.fileno())
            _die()

        return real_write(path, partial, suffix)

    files.atomic_write = atomic_write


def attempt(run_dir: str, kill: dict | None) -> dict:
    """Fork one training attempt; kill it as ``kill`` says; return what happened."""
    read_fd, write_fd = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: learn, resuming whatever the run holds
        os.close(read_fd)
        try:
            if kill is not None:
                _arm(kill, write_fd)
            else:
                _arm({"kind": "none"}, write_fd)
            resume = (Path(run_dir) / "config.json").is_file()
            training.train(CONFIG, DATA, run_dir, resume=resume, progress=False)
            code = 0
        except BaseException as err:  # noqa: BLE001 - reported through the exit status
            print(f"child {os.getpid()}: {type(err).__name__}: {err}", file=sys.stderr, flush=True)
            code = 3
        os._exit(code)
    os.close(write_fd)
    started, chunks = time.perf_counter(), 0
    fire_at, fired = None, False
    while True:
        timeout = None if fire_at is None or fired else max(fire_at - time.perf_counter(), 0)
        ready, _, _ = select.select([read_fd], [], [], timeout)
        if ready:
            data = os.read(read_fd, 1024)
            if not data:
                break  # the child has ended
            chunks += len(data)
            if kill is not None and kill["kind"] == "external" and fire_at is None and chunks >= kill["after_chunks"]:
                fire_at = time.perf_counter() + kill["delay"]  # a random moment once training runs
        elif fire_at is not None and not fired:
            os.kill(pid, signal.SIGKILL)
            fired = True
    os.close(read_fd)
    _, status = os.waitpid(pid, 0)
    killed = os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL
    return {
        "kill": kill,
        "killed": killed,
        "exit": os.WEXITSTATUS(status) if os.WIFEXITED(status) else None,
        "chunks": chunks,
        "seconds": round(time.perf_counter() - started, 2),
        "leftovers": sorted(
            p.name
            for d in (Path(run_dir), Path(run_dir) / "checkpoints")
            if d.is_dir()
            for p in d.iterdir()
            if p.name.endswith(".tmp")
        ),
    }


def faults() -> dict:
    report: dict[str, Any] = {"reference": attempt(plan["reference"], None), "attempts": []}
    for kill in plan["kills"]:
        report["attempts"].append(attempt(plan["run"], kill))
    report["final"] = attempt(plan["run"], None)
    return report


def sigterm() -> dict:
    """``pvrnn train`` in a child; SIGTERM after a few chunks; its exit status and stderr."""
    read_fd, write_fd = os.pipe()
    err_path = Path(plan["run"]).parent / "sigterm.stderr"
    pid = os.fork()
    if pid == 0:
        os.close(read_fd)
        fd = os.open(err_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fd, 2)
        _arm({"kind": "none"}, write_fd)
        try:
            cli.main(plan["argv"], prog_name="pvrnn")
        except SystemExit as exit_:
            sys.stderr.flush()
            os._exit(exit_.code if isinstance(exit_.code, int) else 1)
        os._exit(0)
    os.close(write_fd)
    chunks = 0
    while True:
        data = os.read(read_fd, 1024)
        if not data:
            break
        before = chunks
        chunks += len(data)
        if before < plan["after_chunks"] <= chunks:
            os.kill(pid, signal.SIGTERM)
    _, status = os.waitpid(pid, 0)
    return {
        "exit": os.WEXITSTATUS(status) if os.WIFEXITED(status) else -os.WTERMSIG(status),
        "chunks": chunks,
        "stderr": err_path.read_text(),
    }


if __name__ == "__main__":
    result = faults() if plan["mode"] == "faults" else sigterm()
    Path(sys.argv[2]).write_text(json.dumps(result, indent=1, default=str))

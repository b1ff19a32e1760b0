"""Parallelism changes the speed, never the numbers; importing pvrnn changes nothing
process-wide; the native build cache repairs itself."""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import NATIVE_REQUIRED, tiny_config
from pvrnn import _native, closed_loop, ensemble, learning, parallel, recurrence
from pvrnn._native.normal import native_used
from pvrnn.arm import ArmEnvironment
from pvrnn.closed_loop import run_trials
from pvrnn.config import DataConfig, ExperimentConfig, ModelConfig, TrainConfig
from pvrnn.config import TestConfig as Protocol
from pvrnn.data import synthetic_sequences
from pvrnn.ensemble import init_learning
from pvrnn.errors import ConfigError

needs_native = pytest.mark.skipif(not _native.available() and not NATIVE_REQUIRED, reason=_native.status())
SRC = Path(__file__).resolve().parents[1] / "src"


def _config() -> ExperimentConfig:
    """The paper's model on small data: its kernel calls are large enough to run on
    several threads (learning and the test phase), and its 5 networks run as groups of
    3 and 2 side by side."""
    return ExperimentConfig(
        data=DataConfig(self_count=4, length=40, test_count=4),
        train=TrainConfig(networks=5, epochs=4, chunk=2),
        test=Protocol(length=24, switch_step=12, window=10, iterations=3, trials=4),
    )


def _digest(tree) -> str:
    h = hashlib.sha256()
    for leaf in jax.tree_util.tree_leaves(tree):
        h.update(np.ascontiguousarray(np.asarray(leaf)).tobytes())
    return h.hexdigest()


def _learn_and_test(threads: int | None) -> tuple[str, str]:
    """Digests of every array after learning, and of every test-phase record."""
    config = _config()
    train, objects = synthetic_sequences(config.data)
    targets = np.swapaxes(train.targets, 0, 1)
    state = init_learning(config, *targets.shape[:2])
    state, _ = learning.train_epochs(state, learning.make_train_chunk(config, targets, threads=threads), 4)
    env = ArmEnvironment.from_test_config(config.test, objects)
    results = run_trials(
        state.weights,
        state.biases,
        state.posterior,
        train.is_self,
        config.model,
        config.test,
        env,
        state.seeds,
        threads=threads,
    )
    return _digest((state.weights, state.posterior, state.opt_state)), _digest(results)


@needs_native
def test_any_thread_count_gives_bit_identical_learning_and_test_phase(monkeypatch):
    """The same groups (3 + 2 networks) at every thread count, and the same numbers: on an
    AVX-512 Zen 5, groups that followed the threads (5 on 1 or 4 threads, 3 + 2 on 2) gave
    another test phase for 4 networks as 2 + 2 than as one group of 4."""
    sizes = []

    def recorded(module):
        real = module.split_groups

        def split_groups(tree, groups):
            sizes.append([g.stop - g.start for g in groups])
            return real(tree, groups)

        monkeypatch.setattr(module, "split_groups", split_groups)

    recorded(learning)
    recorded(closed_loop)
    before = _native.parallel_calls()
    runs = {}
    for threads in (1, 2, 4):
        sizes.clear()
        runs[threads] = _learn_and_test(threads)
        assert sizes and all(s == [3, 2] for s in sizes), (threads, sizes)
    assert _native.parallel_calls() > before  # the 4-thread run did split its kernels' calls
    assert runs[1] == runs[2] == runs[4]


@pytest.mark.parametrize(
    ("networks", "sizes"),
    [(10, [5, 5]), (5, [3, 2]), (4, [2, 2]), (20, [10, 10]), (7, [4, 3]), (3, [3]), (2, [2]), (1, [1])],
)
def test_network_groups_follow_the_network_count_alone_and_never_hold_one_alone(networks, sizes):
    groups = parallel.network_groups(networks)
    assert [g.stop - g.start for g in groups] == sizes
    assert groups[0].start == 0 and groups[-1].stop == networks
    assert all(a.stop == b.start for a, b in zip(groups, groups[1:]))
    assert parallel.network_groups(networks, split=False) == [slice(0, networks)]


def test_side_by_side_runs_every_call_on_its_own_thread_sharing_the_kernels_threads():
    together = threading.Barrier(3, timeout=60)  # broken unless the three calls run at once

    def call(i: int):
        count = parallel.threads()  # read while all three run: none can return before the barrier
        together.wait()
        return i, threading.get_ident(), count

    parallel.set_threads(2)
    try:
        seen = parallel.side_by_side([functools.partial(call, i) for i in range(3)])
        assert [s[0] for s in seen] == [0, 1, 2]  # in the order of the calls
        assert len({s[1] for s in seen}) == 3 and seen[0][1] == threading.get_ident()
        assert {s[2] for s in seen} == {1}  # 2 − (3 − 1), at least 1
        assert parallel.threads() == (2 if _native.available() else 1)  # restored
        if _native.available():
            parallel.set_threads(4)
            seen = parallel.side_by_side([functools.partial(call, i) for i in range(3)])
            assert {s[2] for s in seen} == {2}  # 4 − (3 − 1): 4 threads in all
            assert parallel.threads() == 4
    finally:
        parallel.set_threads(None)


@needs_native
def test_side_by_side_gives_the_last_call_running_every_thread():
    def first():
        return parallel.threads()

    def last():  # waits for the other call to have returned
        deadline = time.monotonic() + 30
        while parallel.threads() == 1 and time.monotonic() < deadline:
            time.sleep(0.005)
        return parallel.threads()

    parallel.set_threads(2)
    try:
        assert parallel.side_by_side([first, last]) == [1, 2]
        assert parallel.side_by_side([last, first]) == [2, 1]  # whichever runs on this thread
        assert parallel.threads() == 2
    finally:
        parallel.set_threads(None)


def test_side_by_side_raises_a_calls_error_and_tells_the_others_to_stop():
    stop = threading.Event()
    finished = threading.Event()

    def other():
        assert stop.wait(timeout=60)  # the failing call sets it before waiting for this one
        finished.set()
        return "stopped"

    def failing():
        raise ValueError("group 0 failed")

    with pytest.raises(ValueError, match="group 0 failed"):
        parallel.side_by_side([failing, other], stop)
    assert stop.is_set() and finished.is_set()


def test_on_cpu_reads_the_arrays_devices_else_the_default_backend(monkeypatch):
    assert parallel.on_cpu({"w": jnp.ones(3), "b": (jnp.zeros(2),)})
    assert parallel.on_cpu((np.ones(3),))  # NumPy arrays go to JAX's default backend
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert not parallel.on_cpu((np.ones(3),))
    assert parallel.on_cpu((np.ones(3), jnp.ones(3)))  # a JAX array's own device decides
    assert not parallel.runs_in_groups(ModelConfig(recurrence="scan"), (jnp.ones(3),))


@needs_native
def test_an_ensemble_off_the_cpu_stays_one_program(monkeypatch):
    """Groups are for the native kernels' CPU: where the arrays live on an accelerator,
    learning and the test phase run all networks in one program, whatever the threads."""
    groups = []

    def counted(module):
        real = module.side_by_side

        def side_by_side(calls, stop=None):
            groups.append(len(calls))
            return real(calls, stop)

        monkeypatch.setattr(module, "side_by_side", side_by_side)

    counted(learning)
    counted(closed_loop)
    parallel.set_threads(2)
    try:
        on_the_cpu = _learn_and_test(None)
        assert groups == [2, 2]  # 5 networks as 3 + 2, in learning and the test phase
        groups.clear()
        monkeypatch.setattr(parallel, "on_cpu", lambda tree: False)
        assert not parallel.runs_in_groups(ModelConfig(), (jnp.ones(3),))
        off_the_cpu = _learn_and_test(None)
        assert groups == [1, 1]  # learning's chunk and the test phase, each as one group
        assert off_the_cpu == on_the_cpu  # on the CPU itself the kernels still ran: the same numbers
    finally:
        parallel.set_threads(None)


def _tiny_digests(model_changes: dict) -> tuple[str, str]:
    """Digests of every array after 2 epochs of a tiny ensemble's learning, and of its test phase."""
    config = tiny_config(networks=2, epochs=2)
    # a test phase of its own length: its compiled program is traced here, not found in a cache
    config = dataclasses.replace(
        config,
        model=dataclasses.replace(config.model, **model_changes),
        test=dataclasses.replace(config.test, length=14, switch_step=7),
    )
    train, objects = synthetic_sequences(config.data)
    targets = np.swapaxes(train.targets, 0, 1)
    state = init_learning(config, *targets.shape[:2])
    state, _ = learning.train_epochs(state, learning.make_train_chunk(config, targets), 2)
    env = ArmEnvironment.from_test_config(config.test, objects)
    results = run_trials(
        state.weights, state.biases, state.posterior, train.is_self, config.model, config.test, env, state.seeds
    )
    return _digest((state.weights, state.posterior, state.opt_state)), _digest(results)


@needs_native
def test_on_an_accelerator_auto_is_the_plain_jax_program(monkeypatch):
    """Where JAX's default backend is not the CPU, "auto" traces exactly what "scan" and
    "jax" trace (checked here on the CPU with the backend reported as a GPU): the same
    numbers bit for bit, no kernel call, no build."""
    plain = _tiny_digests({"recurrence": "scan", "noise": "jax"})
    assert _tiny_digests({}) != plain  # on the CPU, auto takes the kernels (float32 rounding apart)
    # The compiled functions of a static config keep the traces made on the CPU (the
    # initial posterior's pass draws noise; the test phase runs the kernels): drop theirs
    # before, and after (the pretended GPU's must not stay either). Only these, not
    # jax.clear_caches(): every later test would trace its programs again.
    # (JAX's jitted functions have clear_cache, which its type stubs do not declare)
    path_dependent: tuple[Any, ...] = (ensemble._init_networks, closed_loop._advance, closed_loop._start_all)
    for f in path_dependent:
        f.clear_cache()
    try:
        with monkeypatch.context() as m:
            m.setattr(jax, "default_backend", lambda: "gpu")
            m.setattr(_native, "available", lambda: pytest.fail("a kernel was asked for"))
            assert not recurrence.native_selected("custom") and not native_used(jax.random.PRNGKey(0))
            assert _tiny_digests({}) == plain
    finally:
        for f in path_dependent:
            f.clear_cache()


_CHILD = """
import json, os, sys
sys.path.insert(0, sys.argv[1])
os.sched_setaffinity(0, {0})
import test_parallel as t
print(json.dumps(t._learn_and_test(None)))
"""


@needs_native
@pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or parallel.available_cores() < 2, reason="needs 2 cores")
def test_one_core_gives_the_numbers_of_every_core():
    """XLA's own thread pool follows the cores a process may use: a process held to one
    core computes exactly what this one computes on all of them."""
    here = Path(__file__).resolve().parent
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(SRC), str(here), os.environ.get("PYTHONPATH", "")]))
    cmd = [sys.executable, "-c", _CHILD, str(here)]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert tuple(json.loads(out.stdout.strip().splitlines()[-1])) == _learn_and_test(None)


_IMPORT_CHECK = """
import json, os
import jax
before = {"flags": os.environ.get("XLA_FLAGS"), "x64": jax.config.jax_enable_x64,
          "partitionable": jax.config.jax_threefry_partitionable}
import pvrnn, pvrnn.cli, pvrnn.learning, pvrnn.closed_loop, pvrnn.recurrence, pvrnn.parallel
from pvrnn import _native
_native.available()
after = {"flags": os.environ.get("XLA_FLAGS"), "x64": jax.config.jax_enable_x64,
         "partitionable": jax.config.jax_threefry_partitionable}
print(json.dumps({"before": before, "after": after, "devices": len(jax.devices())}))
"""


def test_importing_pvrnn_changes_nothing_process_wide():
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env["PYTHONPATH"] = os.pathsep.join([str(SRC), os.environ.get("PYTHONPATH", "")])
    for flags in (None, "--xla_cpu_enable_fast_math=false"):
        if flags:
            env["XLA_FLAGS"] = flags
        cmd = [sys.executable, "-c", _IMPORT_CHECK]
        out = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        seen = json.loads(out.stdout.strip().splitlines()[-1])
        assert seen["after"] == seen["before"] and seen["after"]["flags"] == flags
        assert seen["devices"] == 1  # JAX's own default: one CPU device


def test_bad_thread_counts_are_refused():
    for bad in (0, -1, 1.5, "2", True):
        with pytest.raises(ConfigError, match="threads: expected a whole number >= 1"):
            parallel.set_threads(bad)  # type: ignore[arg-type]
    assert parallel.set_threads(None) == parallel.available_cores()


@needs_native
def test_no_threads_argument_keeps_the_set_count():
    """threads=None leaves set_threads' count (the CLI's --threads, a Ray task's CPUs) in force."""
    config = _config()
    train, _ = synthetic_sequences(config.data)
    targets = np.swapaxes(train.targets, 0, 1)
    state = init_learning(config, *targets.shape[:2])
    try:
        parallel.set_threads(1)
        learning.train_epochs(state, learning.make_train_chunk(config, targets), 2)
        assert parallel.threads() == 1
        learning.train_epochs(state, learning.make_train_chunk(config, targets, threads=2), 2)
        assert parallel.threads() == 2
    finally:
        parallel.set_threads(None)


def test_cli_threads_option(tmp_path):
    from click.testing import CliRunner

    from pvrnn.cli import main

    for command in (["train", "--out", str(tmp_path / "r")], ["reproduce", "--out", str(tmp_path / "r")]):
        res = CliRunner().invoke(main, [*command, "--threads", "0"])
        assert res.exit_code == 2 and "--threads" in res.output and "0" in res.output
    assert not (tmp_path / "r").exists()


def test_a_ray_task_runs_as_many_threads_as_cpus_it_declares():
    from pvrnn.sweep.on_ray import task_threads

    assert [task_threads(c) for c in (0.25, 1.0, 1.5, 2.0, 8.0)] == [1, 1, 1, 2, 8]


# ------------------------------------------------------------------ the build cache


@pytest.fixture
def fake_build(monkeypatch, tmp_path):
    """The cache in tmp_path and a stand-in compiler step that writes a small ELF file
    (counting its calls), so that the cache's checks run without compiling."""
    monkeypatch.setenv("PVRNN_NATIVE_CACHE", str(tmp_path))
    calls = []

    def build(cxx, include, target):
        calls.append(target)
        data = b"\x7fELF" + b"library" * 100
        _native._write_synced(target, data)
        _native._write_synced(_native._digest_file(target), _native.bytes_digest(data, length=64).encode())

    monkeypatch.setattr(_native, "_build", build)
    return calls


@pytest.mark.skipif(_native._compiler() is None, reason="no C++ compiler")
@pytest.mark.parametrize("damage", ["empty", "garbage", "truncated", "no digest"])
def test_a_damaged_cached_library_is_built_again(fake_build, damage):
    import jax.ffi

    cxx, include = _native._compiler() or "g++", jax.ffi.include_dir()
    target = _native._ensure_built(cxx, include)
    assert len(fake_build) == 1 and _native._intact(target)
    assert _native._ensure_built(cxx, include) == target and len(fake_build) == 1  # intact: reused
    if damage == "empty":
        target.write_bytes(b"")
    elif damage == "garbage":
        target.write_bytes(b"not a library at all" * 10)
    elif damage == "truncated":
        target.write_bytes(target.read_bytes()[:50])
    else:
        _native._digest_file(target).unlink()
    assert not _native._intact(target)
    assert _native._ensure_built(cxx, include) == target
    assert len(fake_build) == 2 and _native._intact(target)


@pytest.mark.skipif(_native._compiler() is None, reason="no C++ compiler")
def test_concurrent_first_uses_build_once(fake_build, monkeypatch):
    import jax.ffi

    slow = fake_build.copy()
    real = _native._build

    def slow_build(*args):
        threading.Event().wait(0.3)  # long enough for the other thread to reach the lock
        real(*args)
        slow.append(1)

    monkeypatch.setattr(_native, "_build", slow_build)
    cxx, include = _native._compiler() or "g++", jax.ffi.include_dir()
    threads = [threading.Thread(target=_native._ensure_built, args=(cxx, include)) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(slow) == 1


@pytest.mark.skipif(_native._compiler() is None, reason="no C++ compiler")
def test_the_cache_key_does_not_depend_on_where_jaxlib_lives(tmp_path):
    import shutil

    import jax.ffi

    include = Path(jax.ffi.include_dir())
    elsewhere = tmp_path / "another-venv" / "include"
    shutil.copytree(include / "xla" / "ffi" / "api", elsewhere / "xla" / "ffi" / "api")
    cxx = _native._compiler()
    assert cxx is not None
    assert _native.library_path(cxx, str(elsewhere)) == _native.library_path(cxx, str(include))
    (elsewhere / "xla" / "ffi" / "api" / "ffi.h").write_text("// another header\n")
    assert _native.library_path(cxx, str(elsewhere)) != _native.library_path(cxx, str(include))


def test_old_builds_are_pruned(tmp_path, monkeypatch):
    monkeypatch.setenv("PVRNN_NATIVE_CACHE", str(tmp_path))
    old, recent, keep = (tmp_path / f"pvrnn_recurrence_{n}.so" for n in ("old", "recent", "keep"))
    for p in (old, recent, keep):
        p.write_bytes(b"\x7fELF")
        _native._digest_file(p).write_text("x")
    stale = 1e9  # 2001
    os.utime(old, (stale, stale))
    os.utime(keep, (stale, stale))
    _native._prune(keep)
    assert not old.exists() and not _native._digest_file(old).exists()
    assert recent.exists() and keep.exists()


def test_ci_uses_the_native_kernel_where_a_compiler_exists():
    """In CI with a compiler, the kernel must have built: a build failure fails here
    instead of turning the kernel's tests into skips."""
    if not NATIVE_REQUIRED:
        pytest.skip("not CI, or no C++ compiler")
    assert _native.available(), _native.status()

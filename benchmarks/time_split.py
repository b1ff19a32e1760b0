"""Where the wall time of learning or of the test phase goes: the native kernels (the
XLA FFI calls), XLA's own compiled operations, and the rest (Python, dispatch, waits).

Usage: python benchmarks/time_split.py [--phase learning|test] [--networks 10] [--epochs 20] [--top 15]

Runs the phase once to compile it, then once more under JAX's profiler
(``jax.profiler.trace``), and reads the trace's per-operation events (XLA's CPU
runtime names each one: ``ffi_call.N`` for a custom call, ``…fusion…`` for its own
loops). Per class it prints the time during which at least one of its operations
ran (the union of their intervals: two overlapping operations count once), as a
share of the traced run, then the operations that took the most time in all.

The profiler costs a few microseconds per operation. The learning chunk runs a few
hundred long operations per epoch, so its split barely moves; the test phase runs
thousands of short ones per step, so there XLA's share is an upper bound (the
traced run takes about a third longer than a plain one).
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import tempfile
import time

import jax
import numpy as np

from pvrnn import _native
from pvrnn.arm import ArmEnvironment
from pvrnn.closed_loop import run_trials
from pvrnn.config import ExperimentConfig, TestConfig, TrainConfig
from pvrnn.data import synthetic_sequences
from pvrnn.ensemble import init_learning
from pvrnn.learning import make_train_chunk, train_epochs


def learning_run(networks: int, epochs: int):
    """A function that runs ``epochs`` epochs of ``networks`` networks at the paper's sizes."""
    config = ExperimentConfig(train=TrainConfig(networks=networks))
    train_set, _ = synthetic_sequences(config.data)
    targets = np.swapaxes(train_set.targets, 0, 1)
    box = [init_learning(config, *targets.shape[:2])]
    chunk = make_train_chunk(config, targets)

    def run():
        box[0], _ = train_epochs(box[0], chunk, epochs)

    return run


def test_run(networks: int):
    """A function that runs the paper's test phase of ``networks`` networks × 8 trials, and its steps."""
    config = ExperimentConfig(train=TrainConfig(networks=networks), test=TestConfig(trials=8))
    train, objects = synthetic_sequences(config.data)
    state = init_learning(config, train.targets.shape[1], train.targets.shape[0])
    env = ArmEnvironment.from_test_config(config.test, objects)

    def run():
        records = run_trials(
            state.weights, state.biases, state.posterior, train.is_self, config.model, config.test, env, state.seeds
        )
        jax.block_until_ready(records)

    return run, config.test.length


def operation_events(trace_dir: str) -> list[dict]:
    """The per-operation events ('X' events with an ``hlo_op``) of the trace under ``trace_dir``."""
    paths = glob.glob(os.path.join(trace_dir, "**", "*.trace.json.gz"), recursive=True)
    if not paths:
        raise SystemExit(f"time_split: the profiler wrote no trace under {trace_dir}")
    with gzip.open(max(paths, key=os.path.getmtime)) as f:
        events = json.load(f)["traceEvents"]
    return [e for e in events if e.get("ph") == "X" and "hlo_op" in e.get("args", {})]


def covered(intervals: list[tuple[float, float]]) -> float:
    """The length of the union of ``intervals`` (start, end)."""
    total, end = 0.0, -np.inf
    for a, b in sorted(intervals):
        if a > end:
            total += b - a
            end = b
        elif b > end:
            total += b - end
            end = b
    return total


def kind_of(name: str) -> str:
    return "native kernels" if name.startswith("ffi_call") else "XLA's operations"


def report(events: list[dict], wall_us: float, per: int, unit: str, top: int) -> None:
    by_kind: dict[str, list[tuple[float, float]]] = collections.defaultdict(list)
    per_op: collections.Counter[str] = collections.Counter()
    calls: collections.Counter[str] = collections.Counter()
    for e in events:
        by_kind[kind_of(e["name"])].append((e["ts"], e["ts"] + e["dur"]))
        per_op[e["name"]] += e["dur"]
        calls[e["name"]] += 1
    busy = covered([i for v in by_kind.values() for i in v])
    print(f"traced run: {wall_us / 1e3:.1f} ms ({wall_us / 1e3 / per:.3f} ms per {unit})")
    for kind in ("native kernels", "XLA's operations"):
        t = covered(by_kind.get(kind, []))
        print(f"  {kind:18s} {t / 1e3 / per:8.3f} ms per {unit}  {100 * t / wall_us:5.1f} %")
    rest = wall_us - busy
    share = 100 * rest / wall_us
    print(f"  {'the rest':18s} {rest / 1e3 / per:8.3f} ms per {unit}  {share:5.1f} %  (Python, dispatch, waits)")
    print(f"\nthe {top} longest operations (all their calls):")
    for name, t in per_op.most_common(top):
        print(f"  {t / 1e3 / per:8.3f} ms per {unit}  {calls[name] / per:6.1f} calls  {name}  ({kind_of(name)})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--phase", choices=("learning", "test"), default="learning")
    parser.add_argument("--networks", type=int, default=10)
    parser.add_argument("--epochs", type=int, default=20, help="epochs traced (learning)")
    parser.add_argument("--top", type=int, default=15)
    args = parser.parse_args()
    print(f"native kernels: {_native.status()}; {os.cpu_count()} cores; load {os.getloadavg()[0]:.2f}")
    if args.phase == "learning":
        run, per, unit = learning_run(args.networks, args.epochs), args.epochs, "epoch"
    else:
        (run, per), unit = test_run(args.networks), "step"
    run()
    t = time.perf_counter()
    run()
    print(f"untraced run: {time.perf_counter() - t:.3f} s")
    with tempfile.TemporaryDirectory() as trace_dir:
        with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
            t = time.perf_counter()
            run()
            wall_us = (time.perf_counter() - t) * 1e6
        events = operation_events(trace_dir)
    report(events, wall_us, per, unit, args.top)


if __name__ == "__main__":
    main()

"""Seconds for the paper's whole test phase: N networks × 8 trials × 200 steps
(window 10, 50 Adam iterations per step), in one compiled program.

Usage: python benchmarks/test_phase_speed.py [--networks 10] [--trials 8] [--repeats 2] [--compare]

Uses freshly initialised baseline networks (the speed does not depend on the weights)
and synthetic test trajectories. Reports wall-clock and process CPU time (all threads).
``--compare`` runs the measurement in fresh processes, alternately with the default
path and with the plain-JAX one (``--path scan``: ``model.recurrence = "scan"``,
``model.noise = "jax"``, the ``lax.scan`` loops and ``jax.random.normal``), twice each — the test phase is one
compiled program, so the two cannot share a process. The published implementations
need 0.34 s (C++, one core, open loop) and 304 s (PyTorch) per trial on a 2-core
machine (the paper's authors' code, see docs/).
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import time
from typing import Literal

import jax

from pvrnn import _native, parallel
from pvrnn.arm import ArmEnvironment
from pvrnn.closed_loop import run_trials
from pvrnn.config import ExperimentConfig, ModelConfig, TestConfig, TrainConfig
from pvrnn.data import synthetic_sequences
from pvrnn.ensemble import init_learning


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--networks", type=int, default=10)
    parser.add_argument("--trials", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--compare", action="store_true", help="default vs plain-JAX path, in fresh processes")
    parser.add_argument("--path", choices=["auto", "scan"], default="auto", help="model.recurrence (scan: noise jax)")
    parser.add_argument("--threads", type=int, default=None, help="native kernel threads (default: every core)")
    args = parser.parse_args()
    if args.compare:
        base = [
            sys.executable,
            __file__,
            "--networks",
            str(args.networks),
            "--trials",
            str(args.trials),
            "--repeats",
            str(args.repeats),
        ]
        for _ in range(2):
            for name, path in (("default", "auto"), ("plain JAX (lax.scan, jax.random)", "scan")):
                print(f"--- {name}", flush=True)
                subprocess.run([*base, "--path", path], check=True)
        return
    noise: Literal["auto", "jax"] = "jax" if args.path == "scan" else "auto"
    model = ModelConfig(recurrence=args.path, noise=noise)
    config = ExperimentConfig(
        model=model, train=TrainConfig(networks=args.networks), test=TestConfig(trials=args.trials)
    )
    train, objects = synthetic_sequences(config.data)
    state = init_learning(config, train.targets.shape[1], train.targets.shape[0])
    print(
        f"jax {jax.__version__} on {jax.default_backend()}; {_native.status()}; "
        f"{parallel.set_threads(args.threads)} kernel thread(s), load average {os.getloadavg()[0]:.2f}; "
        f"recurrence {args.path}, noise {noise}; {args.networks} networks × {args.trials} trials × "
        f"{config.test.length} steps, window {config.test.window}, {config.test.iterations} iterations"
    )

    environment = ArmEnvironment.from_test_config(config.test, objects)

    def once():
        rec = run_trials(
            state.weights,
            state.biases,
            state.posterior,
            train.is_self,
            config.model,
            config.test,
            environment,
            state.seeds,
            threads=args.threads,
        )
        jax.block_until_ready(rec)
        return rec

    t = time.perf_counter()
    once()
    first = time.perf_counter() - t
    times, cpu = [], []
    for _ in range(args.repeats):
        t, c = time.perf_counter(), time.process_time()
        once()
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    n = args.networks * args.trials
    print(
        f"first run (compile + run) {first:.1f} s; then min {min(times):.2f} s for {n} trials "
        f"({min(times) / n * 1e3:.0f} ms per trial), CPU time {min(cpu):.2f} s"
    )
    print(f"peak resident memory: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()

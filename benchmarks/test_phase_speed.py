"""Seconds for the paper's whole test phase: N networks × 8 trials × 200 steps
(window 10, 50 Adam iterations per step), in one compiled program.

Usage: python benchmarks/test_phase_speed.py [--networks 10] [--trials 8] [--repeats 2]

Uses freshly initialised baseline networks (the speed does not depend on the weights)
and synthetic test trajectories. The published implementations need 0.34 s (C++, one
core, open loop) and 304 s (PyTorch) per trial on a 2-core machine (SPEC §12).
"""

from __future__ import annotations

import argparse
import resource
import time

import jax

from pvrnn.config import ExperimentConfig, TestConfig, TrainConfig
from pvrnn.data import synthetic_sequences
from pvrnn.inference import run_trials
from pvrnn.learning import init_learning


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--networks", type=int, default=10)
    parser.add_argument("--trials", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    config = ExperimentConfig(train=TrainConfig(networks=args.networks), test=TestConfig(trials=args.trials))
    train, objects = synthetic_sequences(config.data)
    state = init_learning(config, train.targets.shape[1], train.targets.shape[0])
    print(f"jax {jax.__version__} on {jax.default_backend()}; {args.networks} networks × {args.trials} trials × "
          f"{config.test.length} steps, window {config.test.window}, {config.test.iterations} iterations")

    def once():
        rec = run_trials(state.weights, state.biases, state.posterior, train.is_self, config.model, config.test,
                         objects, state.seeds)
        jax.block_until_ready(rec)
        return rec

    t = time.perf_counter()
    once()
    first = time.perf_counter() - t
    times = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        once()
        times.append(time.perf_counter() - t)
    n = args.networks * args.trials
    print(f"first run (compile + run) {first:.1f} s; then min {min(times):.2f} s for {n} trials "
          f"({min(times) / n * 1e3:.0f} ms per trial)")
    print(f"peak resident memory: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()

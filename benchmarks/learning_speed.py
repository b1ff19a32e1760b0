"""Milliseconds per network-epoch of learning (48 sequences × 200 steps, baseline sizes).

Usage: python benchmarks/learning_speed.py [--networks 1 10 20] [--epochs 100] [--repeats 5]
       [--compare]

Reports, for each ensemble size: time to the first chunk (compilation included),
then the min and median over repeats of a chunk of ``--epochs`` epochs (default: a
chunk of ``TrainConfig``'s default size, what ``pvrnn train`` runs per call), per epoch
and per network-epoch, in wall-clock and in process CPU time (all threads: less
sensitive to other load on a shared machine); the machine's large float32
matrix-product rate measured in the same run (NumPy/BLAS and XLA), before and
after; and the process's peak resident memory.

``--compare`` also times the plain-JAX yardstick — the same model with
``model.recurrence = "scan"`` and ``model.noise = "jax"`` (``lax.scan`` loops and
``jax.random.normal``, what an accelerator runs) — in the same process, its chunks
interleaved with the default path's, so that both see the same load. ``--threads``
sets the native kernels' thread count (default: one per available core).
The published implementations need 40.5 ms (C++) and 570 ms (PyTorch) per
network-epoch on a 2-core machine (the paper's authors' code, see docs/).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import resource
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from pvrnn import _native, parallel
from pvrnn.config import ExperimentConfig, TrainConfig
from pvrnn.data import synthetic_sequences
from pvrnn.ensemble import init_learning
from pvrnn.learning import make_train_chunk, train_epochs


def matmul_rate(n: int = 2048, repeats: int = 5) -> tuple[float, float]:
    """GFLOP/s of an n×n float32 product: (NumPy/BLAS, XLA)."""
    a = np.random.default_rng(0).standard_normal((n, n), dtype=np.float32)
    best_np = min(_timed(lambda: a @ a) for _ in range(repeats))
    x = jnp.asarray(a)
    f = jax.jit(lambda m: m @ m)
    f(x).block_until_ready()
    best_xla = min(_timed(lambda: f(x).block_until_ready()) for _ in range(repeats))
    flops = 2 * n**3
    return flops / best_np / 1e9, flops / best_xla / 1e9


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def _paths(compare: bool):
    """(name, model.recurrence, model.noise) of the paths to time."""
    paths = [("default", "auto", "auto")]
    if compare:
        paths.append(("plain JAX (lax.scan, jax.random)", "scan", "jax"))
    return paths


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--networks", type=int, nargs="+", default=[1, 10, 20])
    parser.add_argument(
        "--epochs", type=int, default=TrainConfig().chunk, help="epochs per timed chunk (default: TrainConfig.chunk)"
    )
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--compare", action="store_true", help="also time the plain-JAX yardstick, interleaved")
    parser.add_argument("--threads", type=int, default=None, help="native kernel threads (default: every core)")
    args = parser.parse_args()

    print(
        f"jax {jax.__version__} on {jax.default_backend()} ({jax.devices()[0].device_kind}), "
        f"{jax.local_device_count()} device(s); {_native.status()}; "
        f"{parallel.set_threads(args.threads)} kernel thread(s) on {parallel.available_cores()} core(s); "
        f"load average {os.getloadavg()[0]:.2f}; XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}"
    )
    rate_np, rate_xla = matmul_rate()
    print(f"large float32 matmul (2048²): NumPy/BLAS {rate_np:.1f} GFLOP/s, XLA {rate_xla:.1f} GFLOP/s")
    for n in args.networks:
        base = ExperimentConfig(train=TrainConfig(networks=n))
        train_set, _ = synthetic_sequences(base.data)
        targets = np.swapaxes(train_set.targets, 0, 1)
        runs = []
        for name, loop, noise in _paths(args.compare):
            config = dataclasses.replace(base, model=dataclasses.replace(base.model, recurrence=loop, noise=noise))
            t0 = time.perf_counter()
            state = init_learning(config, *targets.shape[:2])
            chunk = make_train_chunk(config, targets, threads=args.threads)
            state, _ = train_epochs(state, chunk, args.epochs)
            runs.append(
                {"name": name, "state": state, "chunk": chunk, "first": time.perf_counter() - t0, "wall": [], "cpu": []}
            )
        for _ in range(args.repeats):
            for run in runs:
                t, c = time.perf_counter(), time.process_time()
                run["state"], (F, _, _) = train_epochs(run["state"], run["chunk"], args.epochs)
                run["wall"].append((time.perf_counter() - t) / args.epochs)
                run["cpu"].append((time.process_time() - c) / args.epochs)
                run["F"] = F[-1, 0]
        for run in runs:
            best, med = min(run["wall"]), statistics.median(run["wall"])
            cpu = min(run["cpu"])
            print(
                f"networks={n:3d} {run['name']}: first chunk of {args.epochs} epochs (init + compile + run) "
                f"{run['first']:.1f} s; per epoch min {best * 1e3:.1f} ms, median {med * 1e3:.1f} ms; "
                f"per network-epoch min {best / n * 1e3:.2f} ms, median {med / n * 1e3:.2f} ms, "
                f"CPU time {cpu / n * 1e3:.2f} ms (F of network 0 now {run['F']:.1f})"
            )
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    rate_np, rate_xla = matmul_rate()
    print(f"large float32 matmul (2048²) after: NumPy/BLAS {rate_np:.1f} GFLOP/s, XLA {rate_xla:.1f} GFLOP/s")
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak resident memory of this process: {peak:.0f} MiB")


if __name__ == "__main__":
    main()

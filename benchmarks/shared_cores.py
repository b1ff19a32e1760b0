"""Two learning runs on the same cores: does each get its share, or do they slow each
other down by more than that?

Usage: python benchmarks/shared_cores.py [--copies 2] [--networks 10] [--epochs 20]
       [--repeats 4] [--threads N]

Runs ``benchmarks/learning_speed.py`` once alone, then ``--copies`` of it at the same
time, each with the same settings, and prints every run's milliseconds per
network-epoch (min and median over its chunks, wall clock) and the total rate of the
copies together against the one run alone. On a machine with C cores and copies that
each run C kernel threads, a total rate near 1.0 means the runs share the cores
fairly; well below 1.0, that threads waiting for work hold cores that the working
threads of the other run need (as the native kernels' calling thread did when it
spun for as long as it waited).

Run it on an otherwise quiet machine: the figures are wall-clock times.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
LINE = re.compile(r"per network-epoch min ([0-9.]+) ms, median ([0-9.]+) ms")


def _launch(args: argparse.Namespace) -> subprocess.Popen:
    cmd = [sys.executable, str(HERE / "learning_speed.py"), "--networks", str(args.networks)]
    cmd += ["--epochs", str(args.epochs), "--repeats", str(args.repeats)]
    if args.threads is not None:
        cmd += ["--threads", str(args.threads)]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _figures(proc: subprocess.Popen) -> tuple[float, float]:
    """(min, median) ms per network-epoch of a finished learning_speed.py run."""
    out, _ = proc.communicate()
    found = LINE.search(out)
    if proc.returncode != 0 or found is None:
        raise SystemExit(f"learning_speed.py failed (exit {proc.returncode}):\n{out[-2000:]}")
    return float(found.group(1)), float(found.group(2))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--copies", type=int, default=2, help="runs at the same time")
    parser.add_argument("--networks", type=int, default=10)
    parser.add_argument("--epochs", type=int, default=20, help="epochs per timed chunk")
    parser.add_argument("--repeats", type=int, default=4)
    parser.add_argument("--threads", type=int, default=None, help="native kernel threads per run (default: every core)")
    args = parser.parse_args()
    print(f"{os.cpu_count()} cores; load average before: {os.getloadavg()[0]:.2f}")
    alone_min, alone_median = _figures(_launch(args))
    print(f"alone: {alone_min:.2f} ms per network-epoch (median {alone_median:.2f})")
    procs = [_launch(args) for _ in range(args.copies)]
    together = [_figures(p) for p in procs]
    for i, (lo, median) in enumerate(together):
        print(f"copy {i + 1} of {args.copies}: {lo:.2f} ms per network-epoch (median {median:.2f})")
    # rates add: each copy learns 1/median network-epochs per ms
    total = sum(1.0 / median for _, median in together) / (1.0 / alone_median)
    print(f"the copies' total rate against one run alone (medians): {total:.2f}")
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()

"""This CPU's clock and its peak rate of 16-float fused multiply-adds, per core.

Usage: python benchmarks/fma_peak.py [--repeats 5]

Compiles (g++ with the native kernels' flags, ``-O3 -march=native`` among them, into a
temporary directory) and runs two loops: a chain of dependent integer additions (one
per cycle: the clock), and 12 independent chains of multiply-adds of the kernels' own
16-float vectors (``src/pvrnn/_native/kernel.h``: one AVX-512 register, or a pair of
AVX2 ones), enough to keep every multiply-add unit busy: the peak (with AVX2 the 24
registers they need spill a little, so it is a lower bound there). docs/speed.md
compares the engine with this peak: at the baseline sizes a step of learning (48
sequences) needs about 20,000 such multiply-adds, the recurrence's forward, reverse
and weight-gradient products and the terms' with their reverse.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import tempfile
from pathlib import Path

import jax

from pvrnn import _native

SOURCE = r"""
#include <chrono>
#include <cstdio>
#include <cstdlib>

#include "kernel.h"
using pvrnn::vf;
static double seconds_since(std::chrono::steady_clock::time_point t) {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - t).count();
}
int main(int argc, char** argv) {
  const long n = std::atol(argv[1]);
  long x = 0;
  auto t = std::chrono::steady_clock::now();
  for (long i = 0; i < n; ++i) asm volatile("add $1, %0\n\tadd $1, %0\n\tadd $1, %0\n\tadd $1, %0" : "+r"(x));
  const double clock = 4.0 * n / seconds_since(t);
  const float k = static_cast<float>(argc);  // unknown to the compiler: 12 distinct chains
  vf a[12];
  for (int c = 0; c < 12; ++c)  // lanes differ, so that no half of a vector repeats another
    for (int l = 0; l < pvrnn::kLanes; ++l) a[c][l] = k * (c + 1) + 0.01f * l;
  const vf b = vf{} + 0.999f, d = vf{} + 0.001f;
  t = std::chrono::steady_clock::now();
  for (long i = 0; i < n / 4; ++i) {
#pragma GCC unroll 12
    for (int c = 0; c < 12; ++c) a[c] = a[c] * b + d;
  }
  const double fma = 12.0 * (n / 4) / seconds_since(t);
  float sum = 0;
  for (int c = 0; c < 12; ++c)  // every lane is used, so that none is left out as dead code
    for (int l = 0; l < pvrnn::kLanes; ++l) sum += a[c][l];
  std::printf("%.4g %.4g %g\n", clock, fma, sum);
}
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    compiler = _native._compiler()  # the one the native kernels are built with
    if compiler is None:
        raise SystemExit("fma_peak: no C++ compiler found ($CXX, g++, c++)")
    with tempfile.TemporaryDirectory() as tmp:
        source, binary = Path(tmp) / "peak.cc", Path(tmp) / "peak"
        source.write_text(SOURCE)
        flags = [f for f in _native._FLAGS if f not in ("-shared", "-fPIC")]
        includes = ["-I", str(Path(_native.__file__).parent), "-I", jax.ffi.include_dir()]
        subprocess.run([compiler, *flags, *includes, str(source), "-o", str(binary)], check=True)
        command = [str(binary), "400000000"]
        runs = [
            subprocess.run(command, check=True, capture_output=True, text=True).stdout.split()
            for _ in range(args.repeats)
        ]
    clock = max(float(r[0]) for r in runs)
    fma = max(float(r[1]) for r in runs)
    print(f"load average {os.getloadavg()[0]:.2f}; best of {args.repeats} runs, one core:")
    print(f"clock (dependent integer additions): {clock / 1e9:.2f} GHz")
    print(
        f"16-float multiply-adds: {fma / 1e9:.2f} G/s = {fma / clock:.2f} per cycle "
        f"({fma * 32 / 1e9:.0f} GFLOP/s per core)"
    )


if __name__ == "__main__":
    main()

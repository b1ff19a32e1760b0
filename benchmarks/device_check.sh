#!/usr/bin/env bash
# The speed benchmarks and a correctness check on a machine with an accelerator (a GPU),
# in one short run: what the README's "Speed" section reports for such a machine, with
# the card that gave each number.
#
# Usage, from the repository's root:  bash benchmarks/device_check.sh [--quick] [OUT]
#   OUT      where the reports go (default: $OUT, else ./device-check)
#   --quick  tiny sizes, to try the script itself (a minute on a CPU)
#
# It runs the machine's own python3 and JAX (a CUDA build there) on the package's
# sources (PYTHONPATH=src, nothing installed: such a machine may reach no package
# index), so the package's dependencies must be on that python3 already. Each step has
# a time limit and writes its own file, so a step that fails or runs out of time leaves
# the others' reports:
#   device.txt      the card, its driver, JAX and its devices
#   same.txt        digests of a tiny learning run and test phase with model.recurrence
#                   "auto" and with "scan" (noise "jax"), twice: on an accelerator "auto"
#                   must be the plain JAX program itself (README, "Speed")
#   learning.txt    benchmarks/learning_speed.py --compare (10, 1 and 20 networks, chunks
#                   of 20 epochs to fit the step's limit): the
#                   default path against the plain-JAX yardstick in the same process
#   test_phase.txt  benchmarks/test_phase_speed.py, the default path, then --path scan
#   tests.txt       the model's and the free energy's tests there
set -uo pipefail
cd "$(dirname "$0")/.."

quick=0
if [ "${1:-}" = "--quick" ]; then
    quick=1
    shift
fi
out="${1:-${OUT:-device-check}}"
mkdir -p "$out"
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
python="${PYTHON:-python3}"

if [ "$quick" = 1 ]; then
    learning=(--networks 2 --epochs 2 --repeats 1)
    test_phase=(--networks 2 --trials 1 --repeats 1)
else
    learning=(--networks 10 1 20 --epochs 20 --repeats 3)
    test_phase=(--repeats 1)
fi

step() {  # step NAME SECONDS COMMAND...: the command's output into OUT/NAME.txt, its status last
    local name=$1 seconds=$2
    shift 2
    echo "== $name: $*"
    timeout "$seconds" "$@" >"$out/$name.txt" 2>&1
    local status=$?
    echo "exit status $status" >>"$out/$name.txt"
    tail -n 3 "$out/$name.txt"
}

# The limits add up to under 10 minutes, one call of the device tool.
step device 30 bash -c "nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv 2>&1; \
    nproc; $python -c 'import jax; print(\"jax\", jax.__version__, jax.default_backend(), jax.devices())'"
step same 120 "$python" -u - <<'EOF'
import sys

sys.path.insert(0, "tests")
from test_parallel import _tiny_digests  # noqa: E402  (the test's own run: 2 networks, 2 epochs, 14 steps)

auto = _tiny_digests({})
plain = [_tiny_digests({"recurrence": "scan", "noise": "jax"}) for _ in range(2)]
print("auto          ", auto)
print("scan/jax      ", plain[0])
print("scan/jax again", plain[1])
print("auto gives the plain JAX program's numbers (expected on an accelerator, not on a CPU):", auto == plain[0])
print("the plain run repeats itself:", plain[0] == plain[1])
EOF
step learning 200 "$python" -u benchmarks/learning_speed.py --compare "${learning[@]}"
# the two paths one after the other (on an accelerator they are one program)
step test_phase 150 bash -c "$python -u benchmarks/test_phase_speed.py ${test_phase[*]} && \
    $python -u benchmarks/test_phase_speed.py --path scan ${test_phase[*]}"
step tests 60 "$python" -m pytest -q -p no:cacheprovider tests/test_model.py tests/test_free_energy.py
echo "reports in $out"

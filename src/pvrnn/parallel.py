"""How many threads run an ensemble's networks in parallel.

The networks of an ensemble are independent. On a CPU the native kernels
([`pvrnn.recurrence`][pvrnn.recurrence]) run them on threads of their own, each network on one
thread from start to end, so the thread count changes the speed and never the
numbers: a run gives bit-identical checkpoints and test results on 1, 2 or 16
threads, and on any number of cores. The rest of a pass is one XLA program on one
device, the same program whatever the machine.

Nothing is set at import: JAX's devices, its config and ``XLA_FLAGS`` stay as the
user had them. The default is one thread per core this process may run on.
[`set_threads`][pvrnn.parallel.set_threads] changes it for the calls that follow (the CLI's
``--threads`` calls it; so does a Ray sweep task, with the CPUs it declares);
[`pvrnn.learning.make_train_chunk`][pvrnn.learning.make_train_chunk] and
[`pvrnn.closed_loop.run_trials`][pvrnn.closed_loop.run_trials] also take ``threads=``.
"""

from __future__ import annotations

import os

from . import _native
from .errors import ConfigError

__all__ = ["available_cores", "set_threads", "threads", "use_threads"]


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def set_threads(count: int | None = None) -> int:
    """Run the native kernels on ``count`` threads from now on (None: one per available
    core). Returns the count in use. Raises [`ConfigError`][pvrnn.errors.ConfigError] for a
    count that is not a whole number >= 1.

    Args:
      count: the number of threads; None for one per available core.
    """
    if count is not None and (isinstance(count, bool) or not isinstance(count, int) or count < 1):
        raise ConfigError(f"threads: expected a whole number >= 1 (or None for one per core), got {count!r}")
    _native.set_threads(count)
    return count or available_cores()


def use_threads(count: int | None) -> None:
    """[`set_threads`][pvrnn.parallel.set_threads]``(count)`` when a count is given; None keeps
    the count in force (what ``threads=None`` and an absent ``--threads`` mean).

    Args:
      count: the number of threads, or None.
    """
    if count is not None:
        set_threads(count)


def threads() -> int:
    """The thread count the native kernels use now (1 without the kernels)."""
    return _native.threads()

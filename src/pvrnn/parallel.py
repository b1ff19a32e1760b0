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

Groups side by side. Between the kernels' calls XLA's own operations run on one
thread: about a tenth of a test-phase step and a quarter of a learning epoch, while
the other cores wait. So on the CPU learning and the test phase split an ensemble of
four networks or more into two groups ([`network_groups`][pvrnn.parallel.network_groups])
and run them side by side, each as its own program on its own thread
([`side_by_side`][pvrnn.parallel.side_by_side]): one group's XLA operations then run
while the other's kernels do. The groups follow from the number of networks alone,
never from the threads or cores: XLA compiles a program for the batch it is given, and
on some processors a network's numbers then differ at float32 rounding between groups
of different sizes (on an AVX-512 Zen 5 the test phase of 4 networks as 2 + 2 parted
from that of one group of 4; XLA's own e^x, for one, rounds differently there for
arrays of 3, 5–7 and 11–15 floats than for longer ones). A group never holds one
network alone. Groups are for the CPU only
([`runs_in_groups`][pvrnn.parallel.runs_in_groups]): on an accelerator the kernels do not
run, XLA's operations are the whole pass, and the ensemble stays one program, the
same whatever the host's cores.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from typing import TypeVar

import jax
import jax.numpy as jnp

from . import _native
from .config import ModelConfig
from .errors import ConfigError
from .model import native_selected, recurrence_impl

__all__ = [
    "available_cores",
    "join_groups",
    "network_groups",
    "on_cpu",
    "runs_in_groups",
    "set_threads",
    "side_by_side",
    "split_groups",
    "threads",
    "use_threads",
]

T = TypeVar("T")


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


def on_cpu(tree) -> bool:
    """Whether a compiled call on ``tree``'s arrays runs on the CPU, where the native
    kernels run: the devices of its JAX arrays, else (NumPy arrays only) JAX's default
    backend.

    Args:
      tree: a pytree of arrays (a call's arguments).
    """
    platforms = {d.platform for x in jax.tree_util.tree_leaves(tree) if isinstance(x, jax.Array) for d in x.devices()}
    return platforms == {"cpu"} if platforms else jax.default_backend() == "cpu"


def runs_in_groups(model: ModelConfig, tree) -> bool:
    """Whether an ensemble runs as [`network_groups`][pvrnn.parallel.network_groups] side by
    side: where the native kernels run the work (else it stays one program).

    Args:
      model: the model section: its path (``recurrence``) and the arrays' dtype select the
        kernels or not ([`pvrnn.recurrence.native_selected`][pvrnn.recurrence.native_selected]).
      tree: the call's arrays (the networks' parameters): on an accelerator
        ([`on_cpu`][pvrnn.parallel.on_cpu] false) the kernels do not run, and the ensemble stays
        one program whatever the host's cores (a GPU may compile a smaller batch differently).
    """
    native = native_selected(recurrence_impl(model), jnp.result_type(*jax.tree_util.tree_leaves(tree)))
    return bool(native and on_cpu(tree))


#: How many groups an ensemble of four networks or more runs as: two are enough for one
#: group's XLA operations to run while the other's kernels do. A constant, not the core
#: count: the groups' sizes can change the numbers (the module's docstring).
GROUPS = 2


def network_groups(networks: int, split: bool = True) -> list[slice]:
    """The groups that N networks run in side by side: ``GROUPS`` contiguous groups, as
    equal as possible, when ``split`` and each then holds two networks or more; else one
    group of all. They depend on N alone, so that the thread and core counts change no
    number.

    Args:
      networks: N.
      split: False for one group (where the ensemble stays one program:
        [`runs_in_groups`][pvrnn.parallel.runs_in_groups]).
    Returns the groups' slices of the networks' axis, in order. For example
    ``network_groups(10) == [slice(0, 5), slice(5, 10)]``; ``network_groups(3) == [slice(0, 3)]``.
    """
    count = GROUPS if split and networks >= 2 * GROUPS else 1
    sizes = [networks // count + (i < networks % count) for i in range(count)]
    starts = [sum(sizes[:i]) for i in range(count)]
    return [slice(start, start + size) for start, size in zip(starts, sizes)]


def side_by_side(calls: Sequence[Callable[[], T]], stop: threading.Event | None = None) -> list[T]:
    """Each call's result, the calls run at once: the first on this thread, the others
    on threads of their own. While k of them run, the kernels may use T − (k − 1)
    threads (T: the count in force before, restored after): the kernels' workers serve
    one call at a time, and a call that finds them busy runs on its own thread, so the
    calls use max(T, k) threads in all, and the last call left running gets all T.

    Why the last call: the groups' work is equal, but the cores' speed is not (on a
    shared host one core may run a fifth slower for seconds): the first group to finish
    left its core idle until the last one did. Its kernels now use that core too, and
    the thread count changes no number.

    Args:
      calls: functions of no arguments (a group's compiled program, say).
      stop: set here when a call fails (or Ctrl-C interrupts), before waiting for the
        others to return: calls that check it can stop early.
    Returns the results in the order of ``calls``; a call's exception is raised here.
    """
    if len(calls) == 1:
        return [calls[0]()]
    before = threads()
    running = _Running(len(calls), before)
    running.share()
    try:
        with ThreadPoolExecutor(len(calls) - 1, thread_name_prefix="pvrnn-group") as pool:
            others = [pool.submit(running.call, call) for call in calls[1:]]
            try:
                first = running.call(calls[0])
                return [first] + [f.result() for f in others]
            except BaseException:
                if stop is not None:
                    stop.set()
                raise
    finally:
        set_threads(before)


class _Running:
    """The calls of [`side_by_side`][pvrnn.parallel.side_by_side] still running, and the
    kernels' thread count they share: ``threads − (left − 1)``."""

    def __init__(self, calls: int, threads: int):
        self.left, self.threads, self.lock = calls, threads, threading.Lock()

    def share(self) -> None:
        set_threads(max(1, self.threads - (self.left - 1)))

    def call(self, fn: Callable[[], T]) -> T:
        try:
            return fn()
        finally:
            with self.lock:
                self.left -= 1
                if self.left:
                    self.share()


def split_groups(tree, groups: Sequence[slice]) -> list:
    """``tree`` cut along its leaves' leading (networks') axis into ``groups``, in one
    compiled call (slicing leaf by leaf would compile a slice per shape).

    Args:
      tree: a pytree of arrays (N, ...).
      groups: slices of the networks' axis (from [`network_groups`][pvrnn.parallel.network_groups]);
        one group is all the networks, and the tree itself comes back.
    """
    if len(groups) == 1:
        return [tree]
    return list(_split(tree, tuple((g.start, g.stop) for g in groups)))


def join_groups(parts: Sequence, axis: int = 0):
    """The groups' pytrees as one, their leaves joined along ``axis`` (the networks'), in
    one compiled call.

    Args:
      parts: pytrees of the same structure, one per group (one part comes back as it is).
      axis: the networks' axis of every leaf.
    """
    return parts[0] if len(parts) == 1 else _join(tuple(parts), axis)


@partial(jax.jit, static_argnums=1)
def _split(tree, bounds: tuple[tuple[int, int], ...]):
    return tuple(jax.tree_util.tree_map(partial(_rows, start=a, stop=b), tree) for a, b in bounds)


def _rows(x, start: int, stop: int):
    return x[start:stop]


@partial(jax.jit, static_argnums=1)
def _join(parts: tuple, axis: int):
    return jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs, axis=axis), *parts)

"""Spreading an ensemble's networks over devices.

The networks of an ensemble are independent, and on a CPU their programs consist of
many small operations that XLA runs on about one core. JAX's CPU backend is asked
for one device per core (`pvrnn._native.cpu_devices`, ``PVRNN_CPU_DEVICES``);
learning ([`pvrnn.learning`][pvrnn.learning]) and the test phase ([`pvrnn.closed_loop`][pvrnn.closed_loop]) give
each device an equal share of the networks, which the devices run in parallel. On an
accelerator everything stays on the one device.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from .errors import ConfigError

__all__ = ["AXIS", "parallel_devices", "chosen_devices", "over_networks", "place"]

#: The mesh axis the networks are split along.
AXIS = "networks"


def parallel_devices(networks: int, divides: bool = False) -> int:
    """Over how many devices to spread ``networks`` networks: every CPU device, at
    most one per network (one accelerator). With ``divides``, the largest such count
    that divides ``networks`` (learning keeps the ensemble's size)."""
    if jax.default_backend() != "cpu":
        return 1
    devices = max(1, min(jax.local_device_count(), networks))
    while divides and networks % devices:
        devices -= 1
    return devices


def chosen_devices(requested: int | None, networks: int, divides: bool = False) -> int:
    """The device count to use: ``requested``, checked (at least 1, at most the devices
    JAX has, with ``divides`` a divisor of ``networks``), or [`parallel_devices`][pvrnn.devices.parallel_devices]
    when None."""
    if requested is None:
        return parallel_devices(networks, divides)
    have = jax.local_device_count()
    if requested < 1 or requested > have or (divides and networks % requested):
        need = f"a divisor of the {networks} networks that is at most {have}" if divides else f"1 ... {have}"
        raise ConfigError(f"devices = {requested}: expected {need} (the devices JAX has)")
    return requested


def _mesh(devices: int) -> jax.sharding.Mesh:
    return jax.sharding.Mesh(np.array(jax.devices()[:devices]), (AXIS,))


def place(tree: Any, devices: int, split: bool = True) -> Any:
    """``tree`` laid out as [`over_networks`][pvrnn.devices.over_networks] takes it: its leading (network) axis
    split over ``devices`` devices, or (``split=False``) a whole copy on each.

    Placing the inputs before the first call keeps their layout the same from call to
    call, so that a program is compiled once (an output comes back split, and a
    different layout of the same shapes would compile the program again).
    ``devices == 1`` returns ``tree`` itself.
    """
    if devices == 1:
        return tree
    spec = jax.sharding.PartitionSpec(AXIS) if split else jax.sharding.PartitionSpec()
    return jax.device_put(tree, jax.sharding.NamedSharding(_mesh(devices), spec))


def over_networks(fn: Callable, devices: int, in_specs: tuple, out_specs: Any) -> Callable:
    """``fn`` run on ``devices`` devices, each on its share of the networks.

    ``in_specs`` / ``out_specs`` say per argument / output which are split along the
    networks (``jax.sharding.PartitionSpec(AXIS)`` for a leading network axis) and
    which are whole (``PartitionSpec()``); lay the arguments out with [`place`][pvrnn.devices.place].
    ``devices == 1`` returns ``fn`` itself.
    """
    if devices == 1:
        return fn
    mesh = _mesh(devices)
    # check_vma off: the native kernels' custom calls carry no replication types
    return jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_vma=False)

"""Standard-normal draws: ``jax.random.normal`` or, on the CPU, the native kernel
that builds the same numbers (``normal.cc``: the same threefry bits and uniforms,
erfinv to a few float32 ulp of XLA's) at a fraction of the cost.

``method`` (``ModelConfig.noise``): ``"auto"`` (the kernel when JAX's default backend
is the CPU, the kernel builds and the key is a plain threefry2x32 key with JAX's
partitionable counters, else ``jax.random.normal``) or ``"jax"``.

The kernel's equality with ``jax.random.normal`` rests on JAX's threefry counters and
XLA's erfinv, which a JAX release may change: the package pins the tested JAX range
(pyproject.toml), and ``tests/test_recurrence.py`` checks the equality.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from . import NORMAL, selected_by_default

__all__ = ["NOISE_CHOICES", "native_used", "standard_normal"]

NOISE_CHOICES = ("auto", "jax")


def _jax_option(name: str) -> Any:
    """The current value of a jax.config option (its options are attributes made at run
    time, which type checkers cannot see)."""
    return getattr(jax.config, name)


def _raw_threefry(key: jax.Array) -> jax.Array | None:
    """The key as uint32[2] when it is a threefry2x32 key, else None."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        if "threefry" not in str(jax.random.key_impl(key)):
            return None
        return jax.random.key_data(key)
    if key.dtype == jnp.uint32 and key.shape == (2,) and _jax_option("jax_default_prng_impl") == "threefry2x32":
        return key
    return None


def native_used(key: jax.Array, method: str = "auto") -> bool:
    """Whether `standard_normal` with ``method`` draws with the native kernel for ``key``."""
    if method not in NOISE_CHOICES:
        raise ValueError(f"noise: expected one of {NOISE_CHOICES}, got {method!r}")
    if method != "auto" or not _jax_option("jax_threefry_partitionable"):
        return False
    return _raw_threefry(key) is not None and selected_by_default()


def standard_normal(key: jax.Array, shape: tuple[int, ...], method: str = "auto") -> jax.Array:
    """float32 N(0, 1) draws of ``shape``, as ``jax.random.normal(key, shape)`` (``method``: see above)."""
    if not native_used(key, method):
        return jax.random.normal(key, shape)
    raw = _raw_threefry(key)
    call = jax.ffi.ffi_call(NORMAL, jax.ShapeDtypeStruct(tuple(shape), jnp.float32), vmap_method="broadcast_all")
    # Only the CPU has the kernel; other platforms lower jax.random.normal.
    return jax.lax.platform_dependent(
        raw,
        cpu=call,
        default=lambda k: jax.random.normal(
            jax.random.wrap_key_data(k, impl="threefry2x32") if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else k,
            shape,
            jnp.float32,  # the kernel's dtype, also when JAX defaults to float64
        ),
    )

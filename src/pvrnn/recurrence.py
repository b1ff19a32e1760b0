"""The leaky-integrator recurrence shared by all areas, with a lean reverse pass.

    h_t = keep ⊙ h_{t−1} + gain ⊙ (d_{t−1} W^T + u_t),   d_t = tanh(h_t)

with ``keep = 1 − 1/τ`` and ``gain = 1/τ`` per unit. ``u_t`` holds everything that
does not depend on the recurrence (computed outside as batched operations).

This loop is the hot path of learning and inference. Differentiating the plain
``lax.scan`` makes JAX accumulate the weight gradient inside the reverse loop — one
extra small matrix product per step. Here the reverse loop (a ``custom_vjp``) carries
only the state cotangent, and the weight gradient is a single large product over all
steps afterwards: two small products per step instead of three. ``impl="autodiff"``
keeps JAX's own derivative, as a reference for tests.

On the CPU both loops (forward and reverse) run by default in a native kernel
(`pvrnn._native`, an XLA FFI custom call built with the system's C++ compiler
on first use): the whole T-step loop in one call, batched over networks. A step is
a (S, D) × (D, D) product and an elementwise pass, microseconds of arithmetic, and
as a ``lax.scan`` every step pays XLA's per-operation overhead several times over.
The ``lax.scan`` loops stay the portable path: on other platforms (GPU), for other
dtypes than float32, when the kernel cannot be built, or when chosen. The two agree
to float32 rounding (the kernel sums the product in another order and has its own
tanh, within a few ulp of XLA's); each is deterministic.

Which loop runs: ``impl="native"`` or ``impl="scan"`` per call; the default
``impl="custom"`` runs the native kernel when JAX's default backend is the CPU, the
kernel builds and the arrays are float32, else the ``lax.scan`` loops (with one warning
naming why, except on an accelerator, where they are the path). Models choose through
``ModelConfig.recurrence`` ([`pvrnn.model.generate`][pvrnn.model.generate]). The kernel's thread count
([`pvrnn.parallel.set_threads`][pvrnn.parallel.set_threads]) changes its speed, never its numbers.

[`leaky_recurrence_lowrank`][pvrnn.recurrence.leaky_recurrence_lowrank] takes the input as ``L z_t + c`` with latents z
of
a few units: the native kernel then forms the input inside the loop, and no
(T, S, D) input array (nor its cotangent) is ever written — at these sizes
moving such arrays costs as much as the loop itself.
"""

from __future__ import annotations

import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero

from . import _native

__all__ = [
    "IMPLS",
    "leaky_recurrence",
    "leaky_recurrence_lowrank",
    "native_selected",
    "UNROLL_UP_TO",
]

Array = jax.Array
IMPLS = ("custom", "autodiff", "native", "scan")
_warned: set[str] = set()


def leaky_recurrence(
    W: Array, u: Array, h0: Array, d0: Array, keep: Array, gain: Array, impl: str = "custom"
) -> tuple[Array, Array]:
    """Run the recurrence over the leading (time) axis.

    Args:
      W: (D, D) recurrent matrix, PyTorch layout (out, in).
      u: (T, S, D) inputs.
      h0: (S, D) internal state before the first step.
      d0: (S, D) output before the first step.
      keep: (D,) per-unit leak factors 1 − 1/τ (not differentiated).
      gain: (D,) per-unit input factors 1/τ (not differentiated).
      impl: ``"custom"`` (lean reverse pass, the native loops where they apply), ``"native"``
        or ``"scan"`` (the same with the native kernel / ``lax.scan`` loops), or
        ``"autodiff"`` (a plain scan differentiated by JAX).
    Returns:
      hs, ds: (T, S, D) internal states and outputs of every step.
    """
    _check_impl(impl)
    keep, gain = jax.lax.stop_gradient(keep), jax.lax.stop_gradient(gain)
    if impl == "autodiff":
        return _forward(W, u, h0, d0, keep, gain)
    if _loop(impl, u.dtype) == "scan":
        return _lean(W, u, h0, d0, keep, gain)
    D = W.shape[0]
    no_latents = jnp.zeros((D, 0), u.dtype), jnp.zeros(u.shape[:-1] + (0,), u.dtype), jnp.zeros((D,), u.dtype)
    return _lean_native(W, *no_latents, u, h0, d0, keep, gain)


def leaky_recurrence_lowrank(
    W: Array,
    L: Array,
    z: Array,
    c: Array,
    h0: Array,
    d0: Array,
    keep: Array,
    gain: Array,
    impl: str = "custom",
    internal: bool = True,
) -> tuple[Array | None, Array]:
    """The recurrence with the input u_t = L z_t + c:

        h_t = keep ⊙ h_{t−1} + gain ⊙ (W d_{t−1} + L z_t + c),   d_t = tanh(h_t).

    Args:
      W: (D, D) recurrent matrix (out, in).
      L: (D, Z) input matrix (out, in).
      z: (T, S, Z) inputs.
      c: (D,) constant input.
      h0: (S, D) internal state before the first step.
      d0: (S, D) output before the first step.
      keep: (D,) per-unit leak factors, as for [`leaky_recurrence`][pvrnn.recurrence.leaky_recurrence].
      gain: (D,) per-unit input factors, as for [`leaky_recurrence`][pvrnn.recurrence.leaky_recurrence].
      impl: as for [`leaky_recurrence`][pvrnn.recurrence.leaky_recurrence].
      internal: whether hs is wanted. False returns None in its place: the native
        kernel then keeps each step's h_t only until the next step has read it (writing
        the (T, S, D) array that learning never reads took about a fifth of the forward
        pass on the Zen 5); ds and every derivative are the same bit for bit.
    Returns:
      hs, ds: (T, S, D); hs is None when not ``internal``.

    The ``lax.scan`` paths compute u = z Lᵀ + c first and run [`leaky_recurrence`][pvrnn.recurrence.leaky_recurrence].
    """
    _check_impl(impl)
    if impl == "autodiff" or _loop(impl, z.dtype) == "scan":
        hs, ds = leaky_recurrence(W, z @ L.T + c, h0, d0, keep, gain, "scan" if impl == "custom" else impl)
        return (hs if internal else None), ds
    keep, gain = jax.lax.stop_gradient(keep), jax.lax.stop_gradient(gain)
    if internal:
        return _lean_native(W, L, z, c, None, h0, d0, keep, gain)
    return None, _outputs_native(W, L, z, c, None, h0, d0, keep, gain)[1]


def native_selected(impl: str = "custom", dtype=jnp.float32) -> bool:
    """Whether ``impl`` runs the native kernel on the CPU for arrays of ``dtype``.

    Args:
      impl: one of ``IMPLS`` (see [`leaky_recurrence`][pvrnn.recurrence.leaky_recurrence]).
      dtype: the arrays' dtype (the native kernel runs float32).
    """
    _check_impl(impl)
    return impl != "autodiff" and _loop(impl, dtype) == "native"


def _check_impl(impl: str) -> None:
    if impl not in IMPLS:
        raise ValueError(f"recurrence implementation: expected one of {IMPLS}, got {impl!r}")


def _loop(impl: str, dtype) -> str:
    """ "native" or "scan": which loops the lean pass runs."""
    if impl == "scan":
        return "scan"
    if impl == "custom":
        if dtype != jnp.float32:
            _fall_back(f"the native kernel computes in float32, these arrays are {jnp.dtype(dtype).name}")
            return "scan"
        return "native" if _native.selected_by_default() else "scan"
    if dtype != jnp.float32:
        raise ValueError(f"the native recurrence kernel computes in float32, got {dtype}")
    if not _native.available():
        raise RuntimeError(f"impl='native': {_native.status()}")
    return "native"


def _fall_back(reason: str) -> None:
    """One warning per reason that the lax.scan loops run instead of the kernel."""
    if reason not in _warned:
        _warned.add(reason)
        warnings.warn(f"pvrnn: {reason}; using the lax.scan loops", RuntimeWarning, stacklevel=4)


def _unroll(T: int) -> int:
    """How far the portable loops of ``T`` steps are unrolled: fully up to
    [`UNROLL_UP_TO`][pvrnn.recurrence.UNROLL_UP_TO] steps, otherwise not at all."""
    return T if T <= UNROLL_UP_TO else 1


#: Portable loops of at most this many steps are fully unrolled; 0, the default,
#: unrolls none (on a CPU the native kernel runs these loops). Raise it to try
#: unrolling the test phase's 10-step window on another device.
UNROLL_UP_TO = 0


# ------------------------------------------------------------ the lax.scan loops


def _forward(W, u, h0, d0, keep, gain):
    Wg = W.T * gain  # fold 1/τ into the weights and the inputs once
    ug = u * gain

    def step(carry, ug_t):
        h, d = carry
        h = keep * h + d @ Wg + ug_t
        d = jnp.tanh(h)
        return (h, d), (h, d)

    _, (hs, ds) = jax.lax.scan(step, (h0, d0), ug, unroll=_unroll(u.shape[0]))
    return hs, ds


@jax.custom_vjp
def _lean(W, u, h0, d0, keep, gain):
    return _forward(W, u, h0, d0, keep, gain)


def _lean_fwd(W, u, h0, d0, keep, gain):
    hs, ds = _forward(W, u, h0, d0, keep, gain)
    return (hs, ds), (W, d0, keep, gain, ds)


def _reverse_lean(W, d0, keep, gain, ds, g_hs, g_ds):
    """The reverse loop as a lax.scan; the weight gradient is one product afterwards.
    Returns the cotangents of u (T, S, D), W (D, D), h0 and d0 (S, D)."""
    Wb = gain[:, None] * W  # cotangent of d_{t−1} is (gain ⊙ δh_t) W
    dtanh = 1.0 - ds * ds

    def step(carry, xs):
        total_h, from_next = carry
        g_h, g_d, dt = xs
        total_h = keep * total_h + g_h + (g_d + from_next) * dt
        return (total_h, total_h @ Wb), total_h

    zeros = jnp.zeros_like(ds[0])
    (total_h0, g_d0), totals = jax.lax.scan(
        step, (zeros, zeros), (g_hs, g_ds, dtanh), reverse=True, unroll=_unroll(ds.shape[0])
    )
    g_pre = totals * gain  # cotangent of W d + u, (T, S, D)
    d_prev = jnp.concatenate([d0[None], ds[:-1]], axis=0)
    g_W = jnp.einsum("tsi,tsj->ij", g_pre, d_prev)
    return g_pre, g_W, keep * total_h0, g_d0


def _lean_bwd(res, cotangents):
    W, d0, keep, gain, ds = res
    g_hs, g_ds = cotangents
    g_pre, g_W, g_h0, g_d0 = _reverse_lean(W, d0, keep, gain, ds, g_hs, g_ds)
    return g_W, g_pre, g_h0, g_d0, jnp.zeros_like(keep), jnp.zeros_like(gain)


_lean.defvjp(_lean_fwd, _lean_bwd)


# ------------------------------------------------------------ the native kernel
# u is None for the low-rank form (input L z + c), else L, z, c are empty/zero.
# Each call goes through lax.platform_dependent: only the CPU has the kernel, any
# other platform lowers the lax.scan equivalent.


def _placeholder(dtype):
    return jnp.zeros((1,), dtype)


def _forward_native(W, L, z, c, u, h0, d0, keep, gain, internal):
    shape = z.shape[:-1] + (W.shape[0],)
    out = jax.ShapeDtypeStruct(shape, z.dtype)
    out_h = out if internal else jax.ShapeDtypeStruct((1,), z.dtype)
    call = jax.ffi.ffi_call(_native.FORWARD, (out_h, out), vmap_method="broadcast_all")
    with_u = np.int32(u is not None)
    u = _placeholder(z.dtype) if u is None else u
    return call(W, L, z, c, u, h0, d0, keep, gain, with_u=with_u, with_hs=np.int32(internal))


def _forward_equivalent(W, L, z, c, u, h0, d0, keep, gain, internal):
    drive = z @ L.T + c if u is None else u
    hs, ds = _forward(W, drive, h0, d0, keep, gain)
    return (hs if internal else _placeholder(ds.dtype)), ds


def _reverse_native(W, L, z, keep, gain, ds, d0, g_hs, g_ds, want_u):
    like = lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype)
    g_u_shape = like(ds) if want_u else jax.ShapeDtypeStruct((1,), ds.dtype)
    call = jax.ffi.ffi_call(
        _native.BACKWARD,
        (g_u_shape, like(W), like(L), like(z), like(keep), like(d0), like(d0)),
        vmap_method="broadcast_all",
    )
    ph = _placeholder(ds.dtype)
    g_u, g_W, g_L, g_z, g_c, g_h0, g_d0 = call(
        gain[:, None] * W,
        L,
        z,
        keep,
        gain,
        ph if g_hs is None else g_hs,
        ph if g_ds is None else g_ds,
        ds,
        d0,
        with_gh=np.int32(g_hs is not None),
        with_gd=np.int32(g_ds is not None),
        with_gu=np.int32(want_u),
    )
    return (g_u if want_u else None), g_W, g_L, g_z, g_c, g_h0, g_d0


def _reverse_equivalent(W, L, z, keep, gain, ds, d0, g_hs, g_ds, want_u):
    g_hs = jnp.zeros_like(ds) if g_hs is None else g_hs
    g_ds = jnp.zeros_like(ds) if g_ds is None else g_ds
    g_u, g_W, g_h0, g_d0 = _reverse_lean(W, d0, keep, gain, ds, g_hs, g_ds)
    g_L = jnp.einsum("tsi,tsk->ik", g_u, z)
    return (g_u if want_u else None), g_W, g_L, g_u @ L, g_u.sum((0, 1)), g_h0, g_d0


def _native_loop(internal: bool):
    """The native recurrence as a function with its reverse pass; ``internal``: whether
    its first output is hs (T, S, D), or a (1,) placeholder that the kernel never writes."""

    @jax.custom_vjp
    def loop(W, L, z, c, u, h0, d0, keep, gain):
        return jax.lax.platform_dependent(
            W,
            L,
            z,
            c,
            u,
            h0,
            d0,
            keep,
            gain,
            cpu=functools.partial(_forward_native, internal=internal),
            default=functools.partial(_forward_equivalent, internal=internal),
        )

    def forward(W, L, z, c, u, h0, d0, keep, gain):
        # symbolic_zeros=True: the arguments come wrapped (value, perturbed)
        args = (None if a is None else a.value for a in (W, L, z, c, u, h0, d0, keep, gain))
        W, L, z, c, u, h0, d0, keep, gain = args
        hs, ds = loop.fun(W, L, z, c, u, h0, d0, keep, gain)
        return (hs, ds), (W, L, z, keep, gain, ds, d0, u is not None)

    def reverse(res, cotangents):
        # A symbolic zero (in learning: the cotangent of hs, which nothing uses) stays
        # None: the kernel then does not read a T × S × D array of zeros. Without hs
        # there is nothing to read.
        g_hs, g_ds = (None if isinstance(c, SymbolicZero) else c for c in cotangents)
        return _native_reverse(res, g_hs if internal else None, g_ds)

    loop.defvjp(forward, reverse, symbolic_zeros=True)
    return loop


def _native_reverse(res, g_hs, g_ds):
    """The cotangents of the native loop's operands from those of hs and ds (None: zero)."""
    W, L, z, keep, gain, ds, d0, want_u = res
    present = (g_hs is not None, g_ds is not None)

    def with_given(reverse):
        def run(W, L, z, keep, gain, ds, d0, *given):
            it = iter(given)
            gh, gd = (next(it) if p else None for p in present)
            return reverse(W, L, z, keep, gain, ds, d0, gh, gd, want_u)

        return run

    given = [g for g in (g_hs, g_ds) if g is not None]
    g_u, g_W, g_L, g_z, g_c, g_h0, g_d0 = jax.lax.platform_dependent(
        W, L, z, keep, gain, ds, d0, *given, cpu=with_given(_reverse_native), default=with_given(_reverse_equivalent)
    )
    return g_W, g_L, g_z, g_c, g_u, g_h0, g_d0, jnp.zeros_like(keep), jnp.zeros_like(gain)


_lean_native = _native_loop(internal=True)
_outputs_native = _native_loop(internal=False)

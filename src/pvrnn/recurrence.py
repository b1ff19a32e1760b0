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
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array
IMPLS = ("custom", "autodiff")


def leaky_recurrence(W: Array, u: Array, h0: Array, d0: Array, keep: Array, gain: Array,
                     impl: str = "custom") -> tuple[Array, Array]:
    """Run the recurrence over the leading (time) axis.

    Args:
      W: (D, D) recurrent matrix, PyTorch layout (out, in).
      u: (T, S, D) inputs.
      h0, d0: (S, D) state before the first step.
      keep, gain: (D,) per-unit leak factors (not differentiated).
      impl: ``"custom"`` (lean reverse pass) or ``"autodiff"``.
    Returns:
      hs, ds: (T, S, D) internal states and outputs of every step.
    """
    if impl not in IMPLS:
        raise ValueError(f"recurrence implementation: expected one of {IMPLS}, got {impl!r}")
    keep, gain = jax.lax.stop_gradient(keep), jax.lax.stop_gradient(gain)
    if impl == "autodiff":
        return _forward(W, u, h0, d0, keep, gain)
    return _lean(W, u, h0, d0, keep, gain)


def _unroll(T: int) -> int:
    """Short loops (the test phase's window) are unrolled: less loop overhead."""
    return T if T <= UNROLL_UP_TO else 1


#: Loops of at most this many steps are fully unrolled.
UNROLL_UP_TO = 0


def _forward(W, u, h0, d0, keep, gain):
    Wg = W.T * gain            # fold 1/τ into the weights and the inputs once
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


def _lean_bwd(res, cotangents):
    W, d0, keep, gain, ds = res
    g_hs, g_ds = cotangents
    Wg = gain[:, None] * W      # cotangent of d_{t−1} is (gain ⊙ δh_t) W
    dtanh = 1.0 - ds * ds

    def step(carry, xs):
        total_h, from_next = carry
        g_h, g_d, dt = xs
        total_h = keep * total_h + g_h + (g_d + from_next) * dt
        return (total_h, total_h @ Wg), total_h

    zeros = jnp.zeros_like(ds[0])
    (total_h0, g_d0), totals = jax.lax.scan(step, (zeros, zeros), (g_hs, g_ds, dtanh), reverse=True,
                                            unroll=_unroll(ds.shape[0]))
    g_pre = totals * gain                                   # cotangent of W d + u, (T, S, D)
    d_prev = jnp.concatenate([d0[None], ds[:-1]], axis=0)
    g_W = jnp.einsum("tsi,tsj->ij", g_pre, d_prev)
    return g_W, g_pre, keep * total_h0, g_d0, jnp.zeros_like(keep), jnp.zeros_like(gain)


_lean.defvjp(_lean_fwd, _lean_bwd)

"""The test phase's inference of one step — ``test.iterations`` Adam steps on the
window's free energy ([`pvrnn.inference.infer`][pvrnn.inference.infer]) — in one native call.

Why a path of its own: an iteration is a sampled pass over the window, its reverse and
an Adam step, a few microseconds of arithmetic per network. As JAX operations and
per-pass kernel calls every iteration paid for dozens of dispatches, and the test phase
runs 10,000 iterations per trial. On the CPU the kernel (``_native/inference.cc``)
runs all of a step's iterations, for every network and trial, in one call, with the
formulas of the JAX path (the samples μ + σε, the staggered loop of
[`pvrnn.model.staggered_states`][pvrnn.model.staggered_states], the terms of
[`pvrnn.step_terms`][pvrnn.step_terms], optax's Adam), to float32 rounding.

The weighting of the free energy stays in [`pvrnn.free_energy`][pvrnn.free_energy]. F is a linear
function of the per-step sums of every area's KL and every sensory area's squared
error (and of the executive's KL), so its derivatives with respect to those sums
([`sum_coefficients`][pvrnn.free_energy.sum_coefficients]) are the same at every iteration: JAX
takes them from ``free_energy`` once per step, and the kernel multiplies by them.
Whether F is linear in them is checked when the program is traced
([`weighting_is_linear`][pvrnn.free_energy.weighting_is_linear]); a weighting that is not (a research edit of
``free_energy.py``) runs the JAX path instead, with one warning.
"""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np

from . import _native
from .config import ModelConfig
from .free_energy import weighting_is_linear
from .model import State, Weights, _block_matrix, _latent_matrix, _leak, native_selected, recurrence_impl
from .step_terms import _attrs, _layout, term_matrices

__all__ = ["applies", "infer_window"]

Array = jax.Array
_warned: set[str] = set()


def applies(config: ModelConfig, dtype=jnp.float32, impl: str | None = None) -> bool:
    """Whether the test phase's inference runs natively: the recurrence runs its native
    kernel (``config.recurrence``, float32 arrays; else [`pvrnn.recurrence`][pvrnn.recurrence]'s one warning)
    and F is linear in the pass's sums (else one warning); otherwise the JAX path.

    Args:
      config: the model.
      dtype: the dtype that the arrays of the network and the window promote to.
      impl: an explicit ``impl`` of [`pvrnn.recurrence`][pvrnn.recurrence], or None for ``config.recurrence``.
    """
    if not native_selected(recurrence_impl(config, impl), dtype):
        return False
    if weighting_is_linear(config):
        return True
    reason = "the free energy is not linear in the per-step KL and prediction-error sums"
    if reason not in _warned:
        _warned.add(reason)
        warnings.warn(
            f"pvrnn: {reason}; the test phase's inference runs as JAX operations", RuntimeWarning, stacklevel=3
        )
    return False


def infer_window(
    weights: Weights,
    biases: tuple[Array, ...],
    config: ModelConfig,
    window: tuple[Array, ...],
    executive: Array,
    carried: State,
    targets: Array,
    noise: Array,
    coefficients: tuple[Array, Array, Array],
    mask: Array,
    iterations: Array,
    adam: dict[str, float],
) -> tuple[tuple[Array, ...], Array]:
    """``iterations`` Adam steps on the window's free energy, natively (CPU only).

    Args:
      weights: the network's weights.
      biases: per area (d,) fixed biases.
      config: the model.
      window: per area (H, K, 2, z) adaptive variables.
      executive: (K, 2, z_C) executive adaptive variables.
      carried: the state before the window, per area (K, d).
      targets: (H, K, Σdim) the window's sensations.
      noise: (N, H, K, z_C + Σz) ε of every iteration, executive first (N ≥ iterations).
      coefficients: (gkl, gpe, gexe) of [`sum_coefficients`][pvrnn.free_energy.sum_coefficients].
      mask: (z_C + Σz,) 1 for the latents being inferred, 0 for those left at their values.
      iterations: int32 scalar, how many Adam steps.
      adam: optax.adam's ``learning_rate``, ``b1``, ``b2`` and ``eps``.
    Returns:
      the window per area and the executive after the iterations.
    """
    zc = executive.shape[-1]
    keep, gain = _leak(config)
    mu, sigma, readout = term_matrices(weights, config)
    post = jnp.concatenate(window, axis=-1)
    like = lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype)
    call = jax.ffi.ffi_call(_native.WINDOW_INFERENCE, (like(post), like(executive)), vmap_method="broadcast_all")
    post, executive = call(
        _block_matrix(weights, config),
        _latent_matrix(weights, config, zc),
        jnp.concatenate(biases, axis=-1),
        keep,
        gain,
        mu,
        sigma,
        readout,
        jnp.concatenate(carried.h, axis=-1),
        jnp.concatenate(carried.d, axis=-1),
        post,
        executive,
        noise,
        targets,
        *coefficients,
        mask,
        jnp.asarray(iterations, jnp.int32),
        **_attrs(_layout(config)),
        **{k: float(v) for k, v in adam.items()},
    )
    splits = np.cumsum([a.z_units for a in config.areas])[:-1]
    return tuple(jnp.split(post, splits, axis=-1)), executive

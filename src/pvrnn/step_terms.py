"""The free energy's terms of one pass, step by step: every sensory area's squared
prediction error and every area's KL of posterior to prior
([docs/model.md#free-energy](../model.md#free-energy)), straight from the latents, without a
[`Trajectory`][pvrnn.model.Trajectory] in between.

[`pass_terms`][pvrnn.step_terms.pass_terms] is what the test phase's inference minimises. It returns
the same [`FreeEnergyTerms`][pvrnn.free_energy.FreeEnergyTerms] as
[`pvrnn.free_energy.free_energy_terms`][pvrnn.free_energy.free_energy_terms] of
[`pvrnn.model.generate`][pvrnn.model.generate]'s trajectory, the reference (to float32
rounding), and the weighting stays in [`pvrnn.free_energy`][pvrnn.free_energy].
[`pass_free_energy`][pvrnn.step_terms.pass_free_energy], F of those terms, is what learning differentiates; on the
native path it runs the terms' reverse pass only, which gives their values too, and runs
it inside the recurrence's reverse pass, in one kernel: step t of the terms completes
the cotangent of the states d_t, which the recurrence's step t takes at once, so that no
(T, S, D) cotangent is written and read back (the same numbers, bit for bit, as the two
passes run apart).

Why a path of its own: priors, predictions, errors and KL are a few multiply-adds per
unit, but over (T, S, D) arrays, and as separate XLA operations each reads and writes
such an array — on a CPU these passes over memory cost more than the recurrence. On the
CPU a native kernel (``_native/terms.cc``) computes them in one pass per network from
the recurrence's own (staggered) states, forward and reverse; elsewhere, or with
``model.recurrence = "scan"``, the same formulas run as JAX operations.

The kernel sees every area's prior and readout weights as three block matrices,
[in, out]: Mμ and Mσ (D, Σz) give the prior's mean pre-activation and log σ of every
latent from the previous step's states, Mx (D, Σdim) every prediction's
pre-activation from the sensory areas' states.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import _native, recurrence
from .config import ModelConfig
from .free_energy import (
    FreeEnergyTerms,
    executive_weight_once,
    free_energy,
    free_energy_terms,
    sum_coefficients,
    terms_from_sums,
    weighting_is_linear,
)
from .model import (
    LoopOperands,
    Noise,
    Posterior,
    State,
    Weights,
    generate,
    initial_state,
    loop_operands,
    loop_structure,
    native_selected,
    posterior_samples,
    recurrence_impl,
)

__all__ = ["pass_terms", "pass_free_energy", "term_matrices", "step_sums"]

Array = jax.Array


def pass_terms(
    weights: Weights,
    biases: tuple[Array, ...],
    config: ModelConfig,
    posterior: Posterior,
    noise: Noise,
    targets: Array,
    start: State | None = None,
    impl: str | None = None,
) -> FreeEnergyTerms:
    """The free energy's unweighted terms of a pass with latents drawn from the posterior.

    Runs the native kernel when the recurrence does (``impl``, default from
    ``config.recurrence``; see [`pvrnn.recurrence`][pvrnn.recurrence]), otherwise
    [`pvrnn.free_energy.free_energy_terms`][pvrnn.free_energy.free_energy_terms] of
    [`pvrnn.model.generate`][pvrnn.model.generate].

    Args:
      weights: the network's weights.
      biases: per area (d,) fixed biases.
      config: the model.
      posterior: the adaptive variables (executive (S, 2, z_C), per area (T, S, 2, z)).
      noise: ε of the latents ([`pvrnn.model.draw_noise`][pvrnn.model.draw_noise]).
      targets: (T, S, Σdim) the sensations to predict.
      start: the state before the first step; default h = d = 0.
      impl: an explicit ``impl`` of [`pvrnn.recurrence`][pvrnn.recurrence], or None.
    """
    impl = recurrence_impl(config, impl)
    S = posterior.areas[0].shape[1]
    start = initial_state(config, S) if start is None else start
    if not native_selected(impl, posterior.areas[0].dtype):
        traj = generate(weights, biases, config, posterior, noise, start=start, impl=impl)
        return free_energy_terms(traj, targets, config)
    operands, exe_q = _sum_operands(weights, biases, config, posterior, noise, targets, start, impl)
    kl, pe = step_sums(config, *operands)
    return _terms(kl, pe, exe_q, config)


def pass_free_energy(
    weights: Weights,
    biases: tuple[Array, ...],
    config: ModelConfig,
    posterior: Posterior,
    noise: Noise,
    targets: Array,
    mask: Array | None = None,
    executive_weight: Array | None = None,
    start: State | None = None,
    impl: str | None = None,
) -> tuple[Array, FreeEnergyTerms]:
    """F of a pass with latents drawn from the posterior
    ([`pvrnn.free_energy.free_energy`][pvrnn.free_energy.free_energy] of
    [`pass_terms`][pvrnn.step_terms.pass_terms]), and its terms; what learning differentiates.

    The value is ``free_energy(pass_terms(...))``'s, and so is the gradient, to float32
    rounding. On the native path F's derivatives by the pass's per-step sums are known
    before the pass ([`pvrnn.free_energy.sum_coefficients`][pvrnn.free_energy.sum_coefficients],
    when [`pvrnn.free_energy.weighting_is_linear`][pvrnn.free_energy.weighting_is_linear]),
    so the terms' reverse pass, which computes every term anyway, gives their values too,
    and the terms' forward pass is never run. With float32 arrays on the CPU that
    reverse pass runs inside the recurrence's (one kernel, ``_native/terms.cc``'s
    LearningPass), the whole gradient before the cotangent of F is known. The terms returned are values only: F's
    gradient reaches the network through F, not through them.

    Args:
      weights: the network's weights.
      biases: per area (d,) fixed biases.
      config: the model.
      posterior: the adaptive variables (executive (S, 2, z_C), per area (T, S, 2, z)).
      noise: ε of the latents ([`pvrnn.model.draw_noise`][pvrnn.model.draw_noise]).
      targets: (T, S, Σdim) the sensations to predict.
      mask: (T, S) or (T, 1) which steps count; default all.
      executive_weight: (T,) e_t; default
        [`pvrnn.free_energy.executive_weight_once`][pvrnn.free_energy.executive_weight_once].
      start: the state before the first step; default h = d = 0.
      impl: an explicit ``impl`` of [`pvrnn.recurrence`][pvrnn.recurrence], or None.
    Returns:
      F (a scalar) and the pass's [`FreeEnergyTerms`][pvrnn.free_energy.FreeEnergyTerms].
    """
    impl = recurrence_impl(config, impl)
    T, S = posterior.areas[0].shape[:2]
    native = native_selected(impl, posterior.areas[0].dtype) and _native.available()
    start = initial_state(config, S) if start is None else start
    if not (native and weighting_is_linear(config)):
        terms = pass_terms(weights, biases, config, posterior, noise, targets, start, impl)
        return free_energy(terms, config, mask, executive_weight), terms
    weighting = (
        jnp.ones((T, 1)) if mask is None else mask,
        executive_weight_once(T) if executive_weight is None else executive_weight,
    )
    g_kl, g_pe, _ = sum_coefficients(config, T, S, *weighting)
    layout = _layout(config) + (True,)
    if posterior.areas[0].dtype == jnp.float32 and _native.selected_by_default():
        loop, terms_operands, exe_q = _pass_operands(weights, biases, config, posterior, noise, targets, start)
        structure = loop_structure(weights, config)
        zero, kl, pe = _pass_with_slope(layout, g_kl, g_pe, structure, loop, *terms_operands)
    else:
        operands, exe_q = _sum_operands(weights, biases, config, posterior, noise, targets, start, impl)
        zero, kl, pe = _sums_with_slope(layout, g_kl, g_pe, *operands)
    terms = _terms(jax.lax.stop_gradient(kl), jax.lax.stop_gradient(pe), exe_q, config)
    # zero's gradient is Σ g·∂sums, the sums' share of F's (F is linear in them); F's
    # value and the executive's share come from free_energy as everywhere
    return free_energy(terms, config, mask, executive_weight) + zero, terms


def _sum_operands(weights, biases, config, posterior, noise, targets, start, impl):
    """The operands of [`step_sums`][pvrnn.step_terms.step_sums] for a pass, and the executive's posterior."""
    loop, operands, exe_q = _pass_operands(weights, biases, config, posterior, noise, targets, start)
    W, L, z, c, h0, d0, keep, gain = loop
    _, ds = recurrence.leaky_recurrence_lowrank(W, L, z, c, h0, d0, keep, gain, impl, False)  # staggered_states'
    return (ds, d0, *operands), exe_q


def _pass_operands(weights, biases, config, posterior, noise, targets, start):
    """The recurrence's operands ([`pvrnn.model.loop_operands`][pvrnn.model.loop_operands]), those of
    [`step_sums`][pvrnn.step_terms.step_sums] but the states, and the executive's posterior."""
    z_exe, zs, exe_q, _ = posterior_samples(posterior, noise)
    loop, _ = loop_operands(weights, biases, config, z_exe, zs, start)
    T, S = zs[0].shape[:2]
    targets = jnp.broadcast_to(targets, (T, S) + targets.shape[-1:])
    posterior_cat = jnp.concatenate(posterior.areas, axis=-1)
    return loop, (jnp.concatenate(start.d, axis=-1), posterior_cat, targets, *term_matrices(weights, config)), exe_q


def _terms(kl, pe, exe_q, config):
    return terms_from_sums(tuple(jnp.moveaxis(pe, -1, 0)), tuple(jnp.moveaxis(kl, -1, 0)), exe_q, config)


def term_matrices(weights: Weights, config: ModelConfig) -> tuple[Array, Array, Array]:
    """Mμ, Mσ (D, Σz) and Mx (D, Σdim): every area's prior weights and every sensory
    area's readout as block matrices [in, out], areas in the order of ``config.areas``.

    Args:
      weights: the network's weights.
      config: the architecture.
    """
    d_off = np.concatenate([[0], np.cumsum([a.d_units for a in config.areas])])
    z_off = np.concatenate([[0], np.cumsum([a.z_units for a in config.areas])])
    x_off = np.concatenate([[0], np.cumsum([a.dim for a in config.sensory])])
    D, Z, X = int(d_off[-1]), int(z_off[-1]), int(x_off[-1])
    dtype = weights.areas[0].prior.dtype
    mu, sigma, readout = jnp.zeros((D, Z), dtype), jnp.zeros((D, Z), dtype), jnp.zeros((D, X), dtype)
    for i, (aw, area) in enumerate(zip(weights.areas, config.areas)):
        rows, cols = slice(d_off[i], d_off[i + 1]), slice(z_off[i], z_off[i + 1])
        mu = mu.at[rows, cols].set(aw.prior[: area.z_units].T)
        sigma = sigma.at[rows, cols].set(aw.prior[area.z_units :].T)
    for k, w in enumerate(weights.readouts):
        rows, cols = slice(d_off[k + 1], d_off[k + 2]), slice(x_off[k], x_off[k + 1])
        readout = readout.at[rows, cols].set(w.T)
    return mu, sigma, readout


def _layout(config: ModelConfig) -> tuple[tuple[int, ...], tuple[int, ...], tuple[int, ...], int, int]:
    """(where each area's state columns start (and the last ends), the area of every
    latent, the sensory area of every sensed column, areas, sensory areas): what the
    kernel knows of the areas."""
    unit_offsets = tuple(int(o) for o in np.concatenate([[0], np.cumsum([a.d_units for a in config.areas])]))
    latent_area = tuple(i for i, a in enumerate(config.areas) for _ in range(a.z_units))
    sense_area = tuple(k for k, a in enumerate(config.sensory) for _ in range(a.dim))
    return unit_offsets, latent_area, sense_area, len(config.areas), len(config.sensory)


def step_sums(
    config: ModelConfig,
    ds: Array,
    d0: Array,
    start: Array,
    posterior: Array,
    targets: Array,
    mu: Array,
    sigma: Array,
    readout: Array,
) -> tuple[Array, Array]:
    """KL(q ‖ p) of every area and ‖x − x̂‖² of every sensory area, per step and
    sequence, from the staggered loop's states (native kernel on the CPU).

    Args:
      config: the architecture.
      ds: (T, S, D) the loop's outputs ([`pvrnn.model.staggered_states`][pvrnn.model.staggered_states]).
      d0: (S, D) the loop's start.
      start: (S, D) every area's state before step 0, areas side by side.
      posterior: (T, S, 2, Σz) every area's adaptive variables, side by side on the last axis.
      targets: (T, S, Σdim) the sensations.
      mu: (D, Σz) Mμ of [`term_matrices`][pvrnn.step_terms.term_matrices].
      sigma: (D, Σz) Mσ.
      readout: (D, Σdim) Mx. Of the three matrices only each area's own block is read
        (and gets a cotangent); the rest is zero as [`term_matrices`][pvrnn.step_terms.term_matrices] builds them.
    Returns:
      kl: (T, S, areas); pe: (T, S, sensory areas).

    Without the kernel (no compiler, or float64 arrays) the same formulas run as JAX operations.
    """
    targets = jnp.broadcast_to(targets, ds.shape[:-1] + targets.shape[-1:])
    native = ds.dtype == jnp.float32 and _native.selected_by_default()
    return _step_sums((*_layout(config), native), ds, d0, start, posterior, targets, mu, sigma, readout)


def _sums_equivalent(layout, ds, d0, start, posterior, targets, mu, sigma, readout):
    """The kernel's formulas as JAX operations (see ``_native/terms.cc``)."""
    unit_offsets, latent_area, sense_area, areas, senses, _ = layout
    lead, T = unit_offsets[1], ds.shape[0]
    # the kernel reads only each area's own block of the matrices (the rest is zero in use)
    unit_area = np.repeat(np.arange(areas), np.diff(unit_offsets))
    own_latents = jnp.asarray(unit_area[:, None] == np.asarray(latent_area)[None, :], ds.dtype)
    own_columns = jnp.asarray(unit_area[:, None] == np.asarray(sense_area)[None, :] + 1, ds.dtype)
    hist = jnp.concatenate([start[None], d0[None], ds], axis=0)  # hist_{t−2} at t
    prev = jnp.concatenate([hist[:T, :, :lead], hist[1 : T + 1, :, lead:]], axis=-1)
    m, log_sigma = prev @ (mu * own_latents), prev @ (sigma * own_latents)
    y = hist[2:] @ (readout * own_columns)
    a0, a1 = posterior[..., 0, :], posterior[..., 1, :]
    diff = jnp.tanh(a0) - jnp.tanh(m)
    kl_lanes = log_sigma - a1 + (diff * diff + jnp.exp(2.0 * a1)) * jnp.exp(-2.0 * log_sigma) * 0.5 - 0.5
    pe_lanes = (targets - jnp.tanh(y)) ** 2
    to_area = jax.nn.one_hot(jnp.asarray(latent_area), areas, dtype=ds.dtype)
    to_sense = jax.nn.one_hot(jnp.asarray(sense_area), senses, dtype=ds.dtype)
    return kl_lanes @ to_area, pe_lanes @ to_sense


def _attrs(layout):
    unit_offsets, latent_area, sense_area = layout[:3]
    return {
        "unit_offsets": np.asarray(unit_offsets, np.int64),
        "latent_area": np.asarray(latent_area, np.int64),
        "sense_area": np.asarray(sense_area, np.int64),
    }


def _sums_native(layout, ds, d0, start, posterior, targets, mu, sigma, readout):
    areas, senses = layout[3], layout[4]
    kl = jax.ShapeDtypeStruct(ds.shape[:-1] + (areas,), ds.dtype)
    pe = jax.ShapeDtypeStruct(ds.shape[:-1] + (senses,), ds.dtype)
    call = jax.ffi.ffi_call(_native.TERMS_FORWARD, (kl, pe), vmap_method="broadcast_all")
    return call(ds, d0, start, posterior, targets, mu, sigma, readout, **_attrs(layout))


def _reverse_native(layout, operands, g_kl, g_pe):
    like = [jax.ShapeDtypeStruct(x.shape, x.dtype) for i, x in enumerate(operands) if i != 4]  # targets get none
    call = jax.ffi.ffi_call(_native.TERMS_BACKWARD, tuple(like), vmap_method="broadcast_all")
    return call(*operands, g_kl, g_pe, **_attrs(layout))


def _reverse_equivalent(layout, operands, g_kl, g_pe):
    targets = operands[4]
    rest = operands[:4] + operands[5:]

    def sums(ds, d0, start, posterior, mu, sigma, readout):
        return _sums_equivalent(layout, ds, d0, start, posterior, targets, mu, sigma, readout)

    _, vjp = jax.vjp(sums, *rest)
    return vjp((g_kl, g_pe))


def _step_sums_primal(layout, *operands):
    if not layout[-1]:
        return _sums_equivalent(layout, *operands)
    return jax.lax.platform_dependent(
        *operands,
        cpu=lambda *ops: _sums_native(layout, *ops),
        default=lambda *ops: _sums_equivalent(layout, *ops),
    )


_step_sums = jax.custom_vjp(_step_sums_primal, nondiff_argnums=(0,))


def _step_sums_fwd(layout, *operands):
    return _step_sums_primal(layout, *operands), operands


def _step_sums_bwd(layout, operands, cotangents):
    g_kl, g_pe = cotangents
    if layout[-1]:
        grads = jax.lax.platform_dependent(
            operands,
            g_kl,
            g_pe,
            cpu=lambda ops, a, b: _reverse_native(layout, ops, a, b),
            default=lambda ops, a, b: _reverse_equivalent(layout, ops, a, b),
        )
    else:
        grads = _reverse_equivalent(layout, operands, g_kl, g_pe)
    g_ds, g_d0, g_start, g_post, g_mu, g_sigma, g_readout = grads
    return g_ds, g_d0, g_start, g_post, jnp.zeros_like(operands[4]), g_mu, g_sigma, g_readout


_step_sums.defvjp(_step_sums_fwd, _step_sums_bwd)


# The sums with their reverse pass for known cotangents (g_kl, g_pe), in one call:
# (zero, kl, pe), where only zero carries a gradient, g_zero · Σ g·∂sums. kl and pe are
# values; their one caller (pass_free_energy) stops their gradient.
def _slope_primal(layout, g_kl, g_pe, *operands):
    kl, pe = _step_sums_primal(layout, *operands)
    return jnp.zeros((), kl.dtype), kl, pe


_sums_with_slope = jax.custom_vjp(_slope_primal, nondiff_argnums=(0,))


def _reverse_with_sums_native(layout, operands, g_kl, g_pe):
    like = [jax.ShapeDtypeStruct(x.shape, x.dtype) for i, x in enumerate(operands) if i != 4]
    like += [jax.ShapeDtypeStruct(g_kl.shape, g_kl.dtype), jax.ShapeDtypeStruct(g_pe.shape, g_pe.dtype)]
    call = jax.ffi.ffi_call(_native.TERMS_BACKWARD_SUMS, tuple(like), vmap_method="broadcast_all")
    *grads, kl, pe = call(*operands, g_kl, g_pe, **_attrs(layout))
    return tuple(grads), kl, pe


def _reverse_with_sums_equivalent(layout, operands, g_kl, g_pe):
    kl, pe = _sums_equivalent(layout, *operands)
    return _reverse_equivalent(layout, operands, g_kl, g_pe), kl, pe


def _slope_fwd(layout, g_kl, g_pe, *operands):
    grads, kl, pe = jax.lax.platform_dependent(
        operands,
        g_kl,
        g_pe,
        cpu=lambda ops, a, b: _reverse_with_sums_native(layout, ops, a, b),
        default=lambda ops, a, b: _reverse_with_sums_equivalent(layout, ops, a, b),
    )
    return (jnp.zeros((), kl.dtype), kl, pe), grads


def _slope_bwd(layout, residuals, cotangents):
    # residuals: the cotangents of ds, d0, start, posterior, Mμ, Mσ, Mx for g_zero = 1
    g = tuple(cotangents[0] * r for r in residuals)
    return (None, None, *g[:4], None, *g[4:])  # none for g_kl, g_pe and the targets


_sums_with_slope.defvjp(_slope_fwd, _slope_bwd)


# Learning's pass on the CPU in one kernel (_native/terms.cc, LearningPass): the
# recurrence's forward pass in the terms' layout (_native/columns.cc), then the terms'
# reverse pass inside the recurrence's, for the cotangents (g_kl, g_pe) known before the
# pass. (zero, kl, pe) as _sums_with_slope's, with the gradient of zero by the
# recurrence's operands (LoopOperands) and the terms' (start, posterior, targets, Mμ, Mσ,
# Mx); structure (model.loop_structure) says which entries of W and L are weights. The
# same numbers as the kernels run apart, to float32 rounding (the sums run in another order).
def _pass_primal(layout, g_kl, g_pe, structure, loop, *operands):
    W, L, z, c, h0, d0, keep, gain = loop
    _, ds = recurrence.leaky_recurrence_lowrank(W, L, z, c, h0, d0, keep, gain, "native", False)
    kl, pe = _step_sums_primal(layout, ds, d0, *operands)
    return jnp.zeros((), kl.dtype), kl, pe


_pass_with_slope = jax.custom_vjp(_pass_primal, nondiff_argnums=(0,))


def _columns(x):
    """(…, S, C) → (…, C, S): each step's matrix as the kernel's columns."""
    return jnp.swapaxes(x, -1, -2)


def _pass_reverse_native(layout, structure, loop, operands, g_kl, g_pe):
    W, L, z, c, h0, d0, keep, gain = loop
    start, posterior, targets, mu, sigma, readout = operands
    T, S, _, Z = posterior.shape
    # the per-step operands and results in columns, as the kernel computes them: XLA fuses
    # these transposes into the concatenations and slices it runs around the kernel anyway
    # (all but the posterior's gradient, which Adam reads beside the posterior: in rows)
    post = _columns(posterior.reshape(T, S, 2 * Z))
    z_cols, x_cols, gkl_cols, gpe_cols = _columns(z), _columns(targets), _columns(g_kl), _columns(g_pe)
    like = lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype)
    cotangents = (W, L, z_cols, c, h0, d0, d0, start, posterior, mu, sigma, readout, gkl_cols, gpe_cols)
    results = tuple(like(x) for x in cotangents)  # the last two: the sums kl and pe
    call = jax.ffi.ffi_call(_native.LEARNING_PASS, results, vmap_method="broadcast_all")
    loop_args = (W, L, z_cols, c, h0, d0, keep, gain, *structure)
    out = call(*loop_args, start, post, x_cols, mu, sigma, readout, gkl_cols, gpe_cols, **_attrs(layout))
    g_W, g_L, g_z, g_c, g_h0, g_d0_loop, g_d0, g_start, g_post, g_mu, g_sigma, g_readout, kl, pe = out
    grads = (g_W, g_L, _columns(g_z), g_c, g_h0, g_d0_loop + g_d0, g_start, g_post, g_mu, g_sigma, g_readout)
    return grads, _columns(kl), _columns(pe)


def _pass_reverse_equivalent(layout, structure, loop, operands, g_kl, g_pe):
    W, L, z, c, h0, d0, keep, gain = loop
    _, ds = recurrence._forward_equivalent(W, L, z, c, None, h0, d0, keep, gain, internal=False)
    start, posterior, targets, mu, sigma, readout = operands
    terms_operands = (ds, d0, start, posterior, targets, mu, sigma, readout)
    (g_ds, g_d0, *rest), kl, pe = _reverse_with_sums_equivalent(layout, terms_operands, g_kl, g_pe)
    loop_reverse = recurrence._reverse_equivalent(W, L, z, keep, gain, ds, d0, None, g_ds, False)
    _, g_W, g_L, g_z, g_c, g_h0, g_d0_loop = loop_reverse
    g_W, g_L = g_W * structure[0], g_L * structure[1]  # as the kernel: nothing outside the blocks
    return (g_W, g_L, g_z, g_c, g_h0, g_d0_loop + g_d0, *rest), kl, pe


def _pass_fwd(layout, g_kl, g_pe, structure, loop, *operands):
    grads, kl, pe = jax.lax.platform_dependent(
        loop,
        operands,
        g_kl,
        g_pe,
        cpu=lambda lp, ops, a, b: _pass_reverse_native(layout, structure, lp, ops, a, b),
        default=lambda lp, ops, a, b: _pass_reverse_equivalent(layout, structure, lp, ops, a, b),
    )
    return (jnp.zeros((), kl.dtype), kl, pe), (grads, loop.keep)


def _pass_bwd(layout, residuals, cotangents):
    (g_W, g_L, g_z, g_c, g_h0, g_d0, g_start, g_post, g_mu, g_sigma, g_readout), keep = residuals
    g = cotangents[0]
    zero = jnp.zeros_like(keep)  # keep and gain are constants of the model
    loop = LoopOperands(g * g_W, g * g_L, g * g_z, g * g_c, g * g_h0, g * g_d0, zero, zero)
    return (None, None, (None, None), loop, g * g_start, g * g_post, None, g * g_mu, g * g_sigma, g * g_readout)


_pass_with_slope.defvjp(_pass_fwd, _pass_bwd)

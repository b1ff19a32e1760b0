"""Variational free energy ([docs/model.md#free-energy](../model.md#free-energy)): prediction error (accuracy) and the
KL
(complexity) of every area, weighted by the meta-priors.

F = Σ_s Σ_t [ pe_factor · Σ_k ‖x_k − x̂_k‖²/dim_k + Σ_areas W · KL_t/z + W_C · KL_C/z_C · e_t ]

The one home of F for both phases: learning sums it over whole sequences, the test
phase over its sliding window ([docs/model.md#test-phase](../model.md#test-phase)). The phases differ only in
e_t, where the executive KL counts: [`executive_weight_once`][pvrnn.free_energy.executive_weight_once] in learning (at
t = 0, once per sequence), [`window_executive_weight`][pvrnn.free_energy.window_executive_weight] in the test phase (per
``test.executive_kl`` and the published code's variant, [docs/semantics.md](../semantics.md)).

F is linear in the per-step sums a pass computes (every area's KL, every sensory area's
squared error, the executive's KL):
[`sum_coefficients`][pvrnn.free_energy.sum_coefficients] gives its derivatives by them,
which the native paths of both phases multiply by, and
[`weighting_is_linear`][pvrnn.free_energy.weighting_is_linear] checks that an edited
weighting still is (else those paths differentiate F as JAX operations).
"""

from __future__ import annotations

import functools
import operator

import jax
import jax.numpy as jnp
import numpy as np

from .config import ModelConfig, TestConfig
from .model import Gaussian, Trajectory, pytree_dataclass

__all__ = [
    "kl_divergence",
    "standard_normal_like",
    "FreeEnergyTerms",
    "split_sensations",
    "free_energy_terms",
    "terms_from_sums",
    "scale_sums",
    "weighted_kl",
    "executive_weight_once",
    "window_executive_weight",
    "free_energy_per_step",
    "free_energy",
    "sum_coefficients",
    "weighting_is_linear",
]

Array = jax.Array


def kl_divergence(q: Gaussian, p: Gaussian) -> Array:
    """KL(q ‖ p) of diagonal Gaussians, summed over the last (unit) axis.

    KL = Σ_j [ log σ_p − log σ_q + ((μ_q − μ_p)² + σ_q²) / (2σ_p²) − ½ ].

    Args:
      q: the first Gaussian, μ and σ (..., z).
      p: the second, of the same shape.
    """
    return jnp.sum(
        jnp.log(p.sigma) - jnp.log(q.sigma) + ((q.mu - p.mu) ** 2 + q.sigma**2) / (2.0 * p.sigma**2) - 0.5, axis=-1
    )


def standard_normal_like(g: Gaussian) -> Gaussian:
    """N(0, 1) of ``g``'s shape: μ = 0, σ = 1.

    Args:
      g: any [`Gaussian`][pvrnn.model.Gaussian]; only its shapes are used.
    """
    return Gaussian(jnp.zeros_like(g.mu), jnp.ones_like(g.sigma))


@pytree_dataclass
class FreeEnergyTerms:
    """Unweighted terms per sequence and step.

    Attributes:
      prediction_error: per sensory area (T, S): pe_factor · ‖x − x̂‖² / dim.
      kl: per area (T, S): KL_t / z (association first).
      kl_executive: (S,): KL of the executive posterior to N(0, 1), / z_C
        (zeros when the model has no executive area).
    """

    prediction_error: tuple[Array, ...]
    kl: tuple[Array, ...]
    kl_executive: Array


def split_sensations(x: Array, config: ModelConfig) -> tuple[Array, ...]:
    """(..., D) rows → per sensory area (..., dim).

    Args:
      x: (..., D) rows of all sensory areas' columns.
      config: the model, whose sensory areas give the columns.
    """
    return tuple(x[..., sl] for sl in config.sensory_slices())


def free_energy_terms(traj: Trajectory, targets: Array, config: ModelConfig) -> FreeEnergyTerms:
    """Prediction errors and KL terms of a trajectory against ``targets`` (T, S, D).

    Args:
      traj: the [`Trajectory`][pvrnn.model.Trajectory] of a pass.
      targets: (T, S, D) the sensations it should predict.
      config: the model.
    """
    squared_errors = tuple(
        jnp.sum((x - xh) ** 2, axis=-1) for x, xh in zip(split_sensations(targets, config), traj.predictions)
    )
    kls = tuple(kl_divergence(q, p) for q, p in zip(traj.posterior, traj.prior))
    return terms_from_sums(squared_errors, kls, traj.executive_posterior, config)


def terms_from_sums(
    squared_errors: tuple[Array, ...], kls: tuple[Array, ...], executive_posterior: Gaussian, config: ModelConfig
) -> FreeEnergyTerms:
    """The unweighted terms from per-step sums over units: ‖x − x̂‖² of every sensory area
    and KL of every area (each (T, S)), as a pass computes them
    ([`free_energy_terms`][pvrnn.free_energy.free_energy_terms], or the native kernel of
    [`pvrnn.step_terms`][pvrnn.step_terms]). Each is scaled here, and only here: the prediction
    error by pe_factor / dim, the KL by 1 / z; the executive KL is that of
    ``executive_posterior`` (S, z_C) to N(0, 1), / z_C.

    Args:
      squared_errors: per sensory area (T, S) Σ over its columns of (x − x̂)².
      kls: per area (T, S) KL(q ‖ p) summed over its latents (association first).
      executive_posterior: the executive latent's posterior, μ and σ (S, z_C).
      config: the model (pe_factor, the areas' dim and z).
    """
    q = executive_posterior
    if config.executive_z_units:
        kl_exe = kl_divergence(q, standard_normal_like(q))
    else:
        kl_exe = jnp.zeros(q.mu.shape[:-1])
    return scale_sums(squared_errors, kls, kl_exe, config)


def scale_sums(
    squared_errors: tuple[Array, ...], kls: tuple[Array, ...], kl_executive: Array, config: ModelConfig
) -> FreeEnergyTerms:
    """The unweighted terms from the sums of [`terms_from_sums`][pvrnn.free_energy.terms_from_sums], the executive's
    given as its KL summed over its latents (S,): the one place where the terms are
    scaled (pe_factor / dim, 1 / z, 1 / z_C).

    Args:
      squared_errors: per sensory area (T, S) Σ over its columns of (x − x̂)².
      kls: per area (T, S) KL(q ‖ p) summed over its latents.
      kl_executive: (S,) KL of the executive posterior to N(0, 1), summed over its latents
        (zeros without an executive area).
      config: the model.
    """
    pe = tuple(config.pe_factor * e / area.dim for e, area in zip(squared_errors, config.sensory))
    kl = tuple(k / area.z_units for k, area in zip(kls, config.areas))
    return FreeEnergyTerms(pe, kl, kl_executive / max(config.executive_z_units, 1))


def weighted_kl(terms: FreeEnergyTerms, config: ModelConfig) -> Array:
    """Σ_areas W · KL_t / z per step and sequence (T, S), executive excluded.

    Args:
      terms: the [`FreeEnergyTerms`][pvrnn.free_energy.FreeEnergyTerms] of a pass.
      config: the model, whose areas give the meta-prior weights W.
    """
    return functools.reduce(operator.add, (area.meta_prior * k for area, k in zip(config.areas, terms.kl)))


def executive_weight_once(steps: int) -> Array:
    """e_t of learning (steps,): the executive KL counts once per sequence, at t = 0.

    Args:
      steps: T.
    """
    return jnp.zeros(steps).at[0].set(1.0)


def window_executive_weight(test: TestConfig, window_start: Array, window: int) -> Array:
    """e_t of the test phase over the window's positions (H,).

    ``test.executive_kl = "once"``: position 0 only, as once per sequence in
    learning; ``"every_step"``: every position. Under ``test.published_quirks`` the
    published code's weighting: positions 0, 2, 4, … of the first window
    (``window_start == 0``), every position later ([docs/semantics.md](../semantics.md)).

    Args:
      test: the test section (``executive_kl``, ``published_quirks``).
      window_start: the first step the window holds (int32 scalar).
      window: H, the window's length.
    """
    if not test.published_quirks:
        if test.executive_kl == "every_step":
            return jnp.ones(window)
        return executive_weight_once(window)
    first = (jnp.arange(window) % 2 == 0).astype(jnp.float32)
    return jnp.where(window_start == 0, first, jnp.ones(window))


def free_energy_per_step(terms: FreeEnergyTerms, config: ModelConfig, executive_weight: Array | None = None) -> Array:
    """Free energy of each step and sequence (T, S).

    ``executive_weight`` (T,) is e_t, where the executive KL counts (default
    [`executive_weight_once`][pvrnn.free_energy.executive_weight_once]); zeros leave the executive out.

    Args:
      terms: the [`FreeEnergyTerms`][pvrnn.free_energy.FreeEnergyTerms] of a pass.
      config: the model (the meta-prior weights W).
      executive_weight: (T,) e_t; default [`executive_weight_once`][pvrnn.free_energy.executive_weight_once].
    """
    pe = functools.reduce(operator.add, terms.prediction_error)
    T = pe.shape[0]
    if executive_weight is None:
        executive_weight = executive_weight_once(T)
    exe = config.executive_meta_prior * executive_weight[:, None] * terms.kl_executive[None, :]
    return pe + weighted_kl(terms, config) + exe


def free_energy(
    terms: FreeEnergyTerms, config: ModelConfig, mask: Array | None = None, executive_weight: Array | None = None
) -> Array:
    """Total free energy, summed over sequences and (masked) steps: a scalar.

    ``mask`` (T, S) or (T, 1): which steps count (the test phase: the window's steps
    up to the current one).

    Args:
      terms: the [`FreeEnergyTerms`][pvrnn.free_energy.FreeEnergyTerms] of a pass.
      config: the model (the meta-prior weights W).
      mask: (T, S) or (T, 1) which steps count; default all.
      executive_weight: (T,) e_t; default [`executive_weight_once`][pvrnn.free_energy.executive_weight_once].
    """
    per_step = free_energy_per_step(terms, config, executive_weight)
    if mask is not None:
        per_step = per_step * mask
    return jnp.sum(per_step)


def sum_coefficients(
    config: ModelConfig, steps: int, sequences: int, mask: Array, executive_weight: Array
) -> tuple[Array, Array, Array]:
    """∂F/∂ of the per-step sums that a pass computes, for F of
    [`pvrnn.free_energy.free_energy`][pvrnn.free_energy.free_energy] with ``mask`` and ``executive_weight``.

    Args:
      config: the model.
      steps: T.
      sequences: S.
      mask: (T, S) or (T, 1) which steps count.
      executive_weight: (T,) e_t.
    Returns:
      gkl: (T, S, areas) by every area's KL summed over its latents;
      gpe: (T, S, sensory areas) by every sensory area's ‖x − x̂‖²;
      gexe: (S,) by the executive's KL summed over its latents.
    Exact when F is linear in these sums ([`weighting_is_linear`][pvrnn.free_energy.weighting_is_linear]).
    """
    per_step = jnp.zeros((steps, sequences))
    se = tuple(per_step for _ in config.sensory)
    kls = tuple(per_step for _ in config.areas)
    g_se, g_kl, g_exe = _gradient_by_sums(config, mask, executive_weight, se, kls, jnp.zeros(sequences))
    return jnp.stack(g_kl, axis=-1), jnp.stack(g_se, axis=-1), g_exe


def _gradient_by_sums(config: ModelConfig, mask: Array, executive_weight: Array, se, kls, kl_exe):
    """∂F/∂(se, kls, kl_exe) at the sums given, F through ``scale_sums`` and ``free_energy``."""

    def total(se, kls, kl_exe):
        return free_energy(scale_sums(se, kls, kl_exe, config), config, mask=mask, executive_weight=executive_weight)

    return jax.grad(total, argnums=(0, 1, 2))(se, kls, kl_exe)


def weighting_is_linear(config: ModelConfig) -> bool:
    """Whether F's derivatives by the sums are the same at two random points (so F is
    linear in them, as the native paths assume), computed from concrete values even
    while a program is traced.

    Args:
      config: the model (the areas, meta-priors and scalings F uses).
    """
    steps, sequences = 3, 2

    def grads_at(k):
        se = tuple(jax.random.uniform(jax.random.fold_in(k, i), (steps, sequences)) for i in range(len(config.sensory)))
        kls = tuple(
            jax.random.uniform(jax.random.fold_in(k, 50 + i), (steps, sequences)) for i in range(len(config.areas))
        )
        kl_exe = jax.random.uniform(jax.random.fold_in(k, 99), (sequences,))
        grads = _gradient_by_sums(config, jnp.ones((steps, 1)), jnp.ones(steps), se, kls, kl_exe)
        return jax.tree_util.tree_leaves(grads)

    # one compiled program (about 0.2 s) rather than its operations one by one (about 1.5 s,
    # each compiled on first use), evaluated even while a program is traced
    both = jax.jit(lambda key: (grads_at(jax.random.fold_in(key, 1)), grads_at(jax.random.fold_in(key, 2))))
    with jax.ensure_compile_time_eval():
        a, b = both(jax.random.key(0))
        return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(a, b))

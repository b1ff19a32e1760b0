"""The PV-RNN generative model ([docs/model.md#one-time-step](../model.md#one-time-step)): parameters, latents, the
multiple-timescale
recurrence, priors and predictions.

Arrays are time-major, as ``lax.scan`` runs: (T, S, ...) with T time steps and S
sequences (or trials); d/z are an area's deterministic/latent units. Areas are data:
the association area and every sensory area share [`AreaWeights`][pvrnn.model.AreaWeights] and one update
rule; they differ only in sizes and in what comes from above (the executive's latent
for the association area, the association's deterministic state for a sensory area).

The hot path is the recurrence. Everything that does not depend on it — latent
samples of the posterior, their projections into the areas, priors, KL, outputs —
is computed outside the ``lax.scan`` as large batched operations. Inside the scan
all areas advance together through one block matrix: sensory areas run one step
behind the association area, so that the state a sensory area needs from the
association area (of the same step) is already in the carry.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, TypeVar, dataclass_transform

import jax
import jax.numpy as jnp
import numpy as np

from ._native.normal import standard_normal
from .config import ModelConfig
from .errors import ConfigError
from .recurrence import leaky_recurrence, leaky_recurrence_lowrank, native_selected

__all__ = [
    "AreaWeights",
    "Weights",
    "Posterior",
    "State",
    "Noise",
    "Gaussian",
    "Trajectory",
    "init_weights",
    "init_biases",
    "network_key",
    "draw_noise",
    "zero_noise",
    "initial_state",
    "gaussian_from_adaptive",
    "prior_preactivation",
    "prior_gaussian",
    "sample",
    "sample_over_steps",
    "posterior_samples",
    "latent_drive",
    "loop_structure",
    "recurrence",
    "staggered_states",
    "recurrence_impl",
    "predictions",
    "generate",
    "generate_from_prior",
    "initial_posterior",
    "trajectory_arrays",
    "pytree_dataclass",
]

Array = jax.Array

#: Second word of the NumPy seed of a network's fixed biases, ``[seed, _BIAS_STREAM]``:
#: it keeps the bias draws a stream apart from any other NumPy stream seeded with the
#: network's seed alone (the weights and latents use JAX keys, not NumPy).
_BIAS_STREAM = 0xB1A5


_Class = TypeVar("_Class")


# dataclass_transform tells type checkers that the decorated class gets a frozen
# dataclass's __init__ and fields, which they cannot see through register_dataclass.
@dataclass_transform(frozen_default=True)
def pytree_dataclass(cls: type[_Class]) -> type[_Class]:
    """A frozen dataclass registered as a JAX pytree: every field is a child (array
    leaves or pytrees); fields marked ``metadata={"static": True}`` are static.

    Args:
      cls: the class to make a frozen dataclass and register.
    """
    return jax.tree_util.register_dataclass(dataclass(frozen=True)(cls))


@pytree_dataclass
class AreaWeights:
    """Trainable weights of one area (PyTorch Linear layout: ``(out, in)``).

    Attributes:
      recurrent: (d, d) W_dd, from the area's previous deterministic state.
      latent: (d, z) W_dz, from the area's latent.
      top_down: (d, n) from the area above: the executive latent (n = z_C) for the
        association area, the association's deterministic state for a sensory area.
      prior: (2z, d) rows [:z] give the prior mean's pre-activation, rows [z:] log σ.
    """

    recurrent: Array
    latent: Array
    top_down: Array
    prior: Array


@pytree_dataclass
class Weights:
    """All trainable weights. ``areas`` is ordered association first, then sensory;
    ``readouts[k]`` (dim_k, d_k) maps sensory area k's state to its prediction."""

    areas: tuple[AreaWeights, ...]
    readouts: tuple[Array, ...]


@pytree_dataclass
class Posterior:
    """Adaptive variables a of the approximate posterior
    ([docs/model.md#posterior-and-prior](../model.md#posterior-and-prior)).

    Attributes:
      executive: (S, 2, z_C) — [0] pre-activation of μ (μ = tanh a), [1] log σ.
      areas: per area (T, S, 2, z), same convention; association first.
    """

    executive: Array
    areas: tuple[Array, ...]


@pytree_dataclass
class State:
    """Internal (h) and output (d = tanh h) states of every area, each (S, d)."""

    h: tuple[Array, ...]
    d: tuple[Array, ...]


@pytree_dataclass
class Noise:
    """Standard-normal draws ε for the latents: executive (T, S, z_C), areas (T, S, z)."""

    executive: Array
    areas: tuple[Array, ...]


@pytree_dataclass
class Gaussian:
    """A diagonal Gaussian over latents, μ and σ of equal shape."""

    mu: Array
    sigma: Array


@pytree_dataclass
class Trajectory:
    """What one pass through a sequence produces (all time-major).

    Attributes:
      d: per area (T, S, d) deterministic states.
      h: per area (T, S, d) internal states.
      posterior: per area Gaussian (T, S, z); ``executive_posterior`` (S, z_C).
      prior: per area Gaussian (T, S, z).
      predictions: per sensory area (T, S, dim).
    """

    d: tuple[Array, ...]
    h: tuple[Array, ...]
    posterior: tuple[Gaussian, ...]
    prior: tuple[Gaussian, ...]
    executive_posterior: Gaussian
    predictions: tuple[Array, ...]


def trajectory_arrays(traj: Trajectory, config: ModelConfig) -> dict[str, np.ndarray]:
    """Named NumPy arrays of a trajectory, keyed by area name as the test results are.

    Keys: ``d.<area>``, ``h.<area>``, ``posterior_mu.<area>``, ``posterior_sigma.<area>``,
    ``prior_mu.<area>``, ``prior_sigma.<area>`` for every area (association first),
    ``prediction.<sensory area>`` for every sensory area, and ``executive_mu``,
    ``executive_sigma``. Shapes are the trajectory's own, leading axes included: e.g.
    (N, T, S, z) for ``posterior_mu.<area>`` of an ensemble pass, (N, S, z_C) for
    ``executive_mu``. Raises [`ConfigError`][pvrnn.errors.ConfigError] when the trajectory
    has another number of areas than ``config``.

    Args:
      traj: a [`Trajectory`][pvrnn.model.Trajectory], of one network or of an ensemble (leading axis N).
      config: the model it was generated by (its areas name the keys).
    """
    areas = [a.name for a in config.areas]
    sensory = [a.name for a in config.sensory]
    if len(traj.d) != len(areas) or len(traj.predictions) != len(sensory):
        raise ConfigError(
            f"model: the trajectory has {len(traj.d)} areas and {len(traj.predictions)} sensory "
            f"predictions, the config {len(areas)} areas ({', '.join(areas)}) and {len(sensory)} sensory"
        )
    per_area = {
        "d": traj.d,
        "h": traj.h,
        "posterior_mu": [g.mu for g in traj.posterior],
        "posterior_sigma": [g.sigma for g in traj.posterior],
        "prior_mu": [g.mu for g in traj.prior],
        "prior_sigma": [g.sigma for g in traj.prior],
    }
    out = {f"{field}.{name}": np.asarray(x) for field, xs in per_area.items() for name, x in zip(areas, xs)}
    out.update({f"prediction.{name}": np.asarray(x) for name, x in zip(sensory, traj.predictions)})
    out["executive_mu"] = np.asarray(traj.executive_posterior.mu)
    out["executive_sigma"] = np.asarray(traj.executive_posterior.sigma)
    return out


# ---------------------------------------------------------------- initialisation


def _uniform(key: Array, shape: tuple[int, int]) -> Array:
    """PyTorch's default Linear init: U(±1/√fan_in) with fan_in = shape[1]."""
    bound = 1.0 / np.sqrt(shape[1]) if shape[1] else 0.0
    return jax.random.uniform(key, shape, jnp.float32, -bound, bound)


def init_weights(key: Array, config: ModelConfig) -> Weights:
    """Random weights of a network: U(±1/√fan_in), no bias terms
    ([docs/model.md#parameters-and-initialisation](../model.md#parameters-and-initialisation)).

    Args:
      key: the network's PRNG key (e.g. [`network_key`][pvrnn.model.network_key]).
      config: the architecture: the areas' sizes.
    """
    areas, readouts = [], []
    above = config.executive_z_units
    for area in config.areas:
        key, *ks = jax.random.split(key, 5)
        d, z = area.d_units, area.z_units
        areas.append(
            AreaWeights(
                recurrent=_uniform(ks[0], (d, d)),
                latent=_uniform(ks[1], (d, z)),
                top_down=_uniform(ks[2], (d, above)),
                prior=_uniform(ks[3], (2 * z, d)),
            )
        )
        if area is config.association:
            above = area.d_units
    for area in config.sensory:
        key, k = jax.random.split(key)
        readouts.append(_uniform(k, (area.dim, area.d_units)))
    return Weights(tuple(areas), tuple(readouts))


def init_biases(seed: int, config: ModelConfig, variance: float = 10.0, tolerance: float = 1.0) -> tuple[Array, ...]:
    """Fixed biases of the deterministic units, per area (d,).

    Drawn from N(0, variance); each area's vector is redrawn until its sample
    variance lies within ``variance ± tolerance`` (as in the published code). The
    biases are never trained.

    Args:
      seed: the network's seed (the biases have their own stream of it).
      config: the architecture: one bias vector per area, of its d.
      variance: the variance of the normal the biases are drawn from.
      tolerance: how far the sample variance may lie from ``variance``.
    """
    rng = np.random.default_rng([seed, _BIAS_STREAM])
    out = []
    for area in config.areas:
        while True:
            b = rng.normal(0.0, np.sqrt(variance), size=area.d_units)
            if area.d_units < 2 or abs(b.var(ddof=1) - variance) <= tolerance:
                break
        out.append(jnp.asarray(b, jnp.float32))
    return tuple(out)


def network_key(seed: int) -> Array:
    """The root PRNG key of the network with this seed.

    Args:
      seed: the network's seed.
    """
    return jax.random.PRNGKey(seed)


def draw_noise(key: Array, config: ModelConfig, steps: int, sequences: int) -> Noise:
    """Fresh ε for every step, sequence and latent unit (one draw for all areas):
    ``jax.random.normal(key, (steps, sequences, Σz))``, on the CPU built natively to
    the same numbers (`pvrnn._native.normal`), split per area.

    Args:
      key: the PRNG key of the draw.
      config: the architecture: the latent sizes z and z_C.
      steps: T.
      sequences: S.
    """
    sizes = [config.executive_z_units] + [a.z_units for a in config.areas]
    eps = standard_normal(key, (steps, sequences, sum(sizes)), config.noise)
    parts = jnp.split(eps, np.cumsum(sizes)[:-1], axis=-1)
    return Noise(parts[0], tuple(parts[1:]))


def zero_noise(config: ModelConfig, steps: int, sequences: int) -> Noise:
    """ε = 0: the latent equals the posterior mean (a noise-free pass).

    Args:
      config: the architecture: the latent sizes z and z_C.
      steps: T.
      sequences: S.
    """
    return Noise(
        jnp.zeros((steps, sequences, config.executive_z_units)),
        tuple(jnp.zeros((steps, sequences, a.z_units)) for a in config.areas),
    )


def initial_state(config: ModelConfig, sequences: int) -> State:
    """h_{-1} = d_{-1} = 0 in every area.

    Args:
      config: the architecture: each area's d.
      sequences: S, the batch of the (S, d) states.
    """
    zeros = tuple(jnp.zeros((sequences, a.d_units)) for a in config.areas)
    return State(zeros, zeros)


# ----------------------------------------------------------------- the latents


def gaussian_from_adaptive(a: Array) -> Gaussian:
    """Posterior of adaptive variables ``a`` (..., 2, z): μ = tanh a[0], σ = exp a[1].

    Args:
      a: adaptive variables (..., 2, z): [0] the mean's pre-activation, [1] log σ.
    """
    return Gaussian(jnp.tanh(a[..., 0, :]), jnp.exp(a[..., 1, :]))


def prior_preactivation(weights: AreaWeights, d_prev: Array) -> Array:
    """Prior pre-activations (..., 2, z) from the previous deterministic state (..., d).

    Args:
      weights: the area's weights (their ``prior`` (2z, d) is used).
      d_prev: (..., d) the area's deterministic state of the previous step.
    """
    out = d_prev @ weights.prior.T
    z = weights.latent.shape[1]
    return jnp.stack([out[..., :z], out[..., z:]], axis=-2)


def prior_gaussian(weights: AreaWeights, d_prev: Array) -> Gaussian:
    """p(z_t | d_{t-1}): μ = tanh(W_μ d), σ = exp(W_σ d). At t = 0 (d = 0) this is N(0, 1).

    Args:
      weights: the area's weights (their ``prior`` (2z, d) is used).
      d_prev: (..., d) the area's deterministic state of the previous step.
    """
    return gaussian_from_adaptive(prior_preactivation(weights, d_prev))


def sample(g: Gaussian, eps: Array) -> Array:
    """Reparameterised sample μ + σ ε.

    Args:
      g: the Gaussian, μ and σ (..., z).
      eps: standard-normal draws of the same shape.
    """
    return g.mu + g.sigma * eps


def sample_over_steps(g: Gaussian, eps: Array) -> Array:
    """μ + σ ε_t for every step t, from one Gaussian per sequence (the executive's).

    Args:
      g: the Gaussian, μ and σ (S, z).
      eps: (T, S, z) standard-normal draws.
    Returns (T, S, z), as [`sample`][pvrnn.model.sample] with μ and σ broadcast over the steps.
    """
    # broadcast as (S·z,) over (T, S·z): the gradient's sums over the steps are then one
    # reduction of a (T, S·z) array, which XLA's CPU runs about 20 times as fast as over (T, S, z)
    steps = eps.shape[0]
    flat = g.mu.reshape(-1) + g.sigma.reshape(-1) * eps.reshape(steps, -1)
    return flat.reshape(eps.shape)


def posterior_samples(
    posterior: Posterior, noise: Noise
) -> tuple[Array, tuple[Array, ...], Gaussian, tuple[Gaussian, ...]]:
    """Latent samples of the posterior: executive (T, S, z_C) and per area (T, S, z).

    Args:
      posterior: the adaptive variables (executive (S, 2, z_C), per area (T, S, 2, z)).
      noise: the draws ε of the same sizes ([`draw_noise`][pvrnn.model.draw_noise]).
    """
    exe_q = gaussian_from_adaptive(posterior.executive)  # (S, z_C)
    z_exe = sample_over_steps(exe_q, noise.executive)
    qs = tuple(gaussian_from_adaptive(a) for a in posterior.areas)
    zs = tuple(sample(q, e) for q, e in zip(qs, noise.areas))
    return z_exe, zs, exe_q, qs


# -------------------------------------------------------------- the recurrence


def _leak(config: ModelConfig) -> tuple[Array, Array]:
    """Per-unit (1 − 1/τ) and 1/τ of all areas, concatenated: (D,), (D,)."""
    tau = np.concatenate([a.tau_vector() for a in config.areas])
    return jnp.asarray(1.0 - 1.0 / tau), jnp.asarray(1.0 / tau)


def _block_matrix(weights: Weights, config: ModelConfig) -> Array:
    """(D, D) matrix of all areas' recurrent weights, plus the association → sensory
    top-down weights in the sensory rows' association columns."""
    sizes = [a.d_units for a in config.areas]
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    D = int(offsets[-1])
    W = jnp.zeros((D, D), weights.areas[0].recurrent.dtype)
    for i, aw in enumerate(weights.areas):
        r = slice(offsets[i], offsets[i + 1])
        W = W.at[r, r].set(aw.recurrent)
        if i > 0:
            W = W.at[r, offsets[0] : offsets[1]].set(aw.top_down)
    return W


def latent_drive(weights: Weights, biases: tuple[Array, ...], z_exe: Array, zs: tuple[Array, ...]) -> tuple[Array, ...]:
    """Input of each area that does not depend on the recurrence, per area (T, S, d):
    W_dz z_t + b, plus W_dC z^C_t for the association area.

    Args:
      weights: the network's weights.
      biases: per area (d,) fixed biases.
      z_exe: (T, S, z_C) executive latent samples.
      zs: per area (T, S, z) latent samples.
    """
    drives = []
    for i, (aw, b, z) in enumerate(zip(weights.areas, biases, zs)):
        u = z @ aw.latent.T + b
        if i == 0 and z_exe.shape[-1] > 0:
            u = u + z_exe @ aw.top_down.T
        drives.append(u)
    return tuple(drives)


def _stagger_start(config: ModelConfig, start: State, recurrent: Array, drive0: Array) -> tuple[Array, Array, Array]:
    """The association area's step 0, taken before the loop so that the loop's first
    iteration has the association state that sensory step 0 needs.

    Returns hA0 (S, d_A) and the loop's start state h0, d0 (S, D): the association
    at step 0, every sensory area before its step 0.
    """
    keep, gain = _leak(config)
    nA = config.association.d_units
    hA0 = keep[:nA] * start.h[0] + gain[:nA] * (start.d[0] @ recurrent.T + drive0)
    h0 = jnp.concatenate([hA0, *start.h[1:]], axis=-1)
    d0 = jnp.concatenate([jnp.tanh(hA0), *start.d[1:]], axis=-1)
    return hA0, h0, d0


def _one_ahead(x: Array) -> Array:
    """x_{t+1} at t (T, S, ·): the association's inputs in the staggered loop, where
    iteration k advances the association area to step k+1 and the sensory areas to k
    (the last iteration's association input is never used)."""
    return jnp.concatenate([x[1:], jnp.zeros_like(x[:1])], axis=0)


def _unstagger(
    config: ModelConfig, hs: Array, ds: Array, hA0: Array, d0: Array
) -> tuple[tuple[Array, ...], tuple[Array, ...]]:
    """Per-area d and h (T, S, d) of every step from the staggered loop's (T, S, D)."""
    nA = config.association.d_units
    d_out = [jnp.concatenate([d0[None, :, :nA], ds[:-1, :, :nA]], axis=0)]
    h_out = [jnp.concatenate([hA0[None], hs[:-1, :, :nA]], axis=0)]
    offset = nA
    for area in config.sensory:
        sl = slice(offset, offset + area.d_units)
        d_out.append(ds[:, :, sl])
        h_out.append(hs[:, :, sl])
        offset += area.d_units
    return tuple(d_out), tuple(h_out)


def recurrence(
    weights: Weights, config: ModelConfig, drives: tuple[Array, ...], start: State, impl: str = "custom"
) -> tuple[tuple[Array, ...], tuple[Array, ...]]:
    """Run the multiple-timescale recurrence over T steps from ``start``.

    h_t = (1 − 1/τ) h_{t−1} + (1/τ)(W_dd d_{t−1} + drive_t + W_top · above_t),
    d_t = tanh(h_t), where a sensory area's ``above_t`` is the association's d_t of
    the same step. Sensory areas run one iteration behind the association area, so
    that all areas advance through one block matrix (see [`pvrnn.recurrence`][pvrnn.recurrence]).

    Args:
      drives: per area (T, S, d), from [`latent_drive`][pvrnn.model.latent_drive].
      start: the state before the first step.
      impl: ``"custom"`` or ``"autodiff"`` (see [`pvrnn.recurrence`][pvrnn.recurrence]).
      weights: the network's weights (recurrent and top-down).
      config: the architecture: the areas' sizes and time constants τ.
    Returns:
      per-area d and h, each (T, S, d).
    """
    keep, gain = _leak(config)
    W = _block_matrix(weights, config)
    hA0, h0, d0 = _stagger_start(config, start, weights.areas[0].recurrent, drives[0][0])
    inputs = jnp.concatenate([_one_ahead(drives[0]), *drives[1:]], axis=-1)  # (T, S, D)
    hs, ds = leaky_recurrence(W, inputs, h0, d0, keep, gain, impl)
    return _unstagger(config, hs, ds, hA0, d0)


def _latent_matrix(weights: Weights, config: ModelConfig, zc: int) -> Array:
    """(D, z_C + Σz) block matrix of the latents' weights: the association rows hold
    W_dC and W_dz^A, every sensory area's rows its W_dz."""
    sizes_d = [a.d_units for a in config.areas]
    sizes_z = [zc] + [a.z_units for a in config.areas]
    d_off = np.concatenate([[0], np.cumsum(sizes_d)])
    z_off = np.concatenate([[0], np.cumsum(sizes_z)])
    assoc = weights.areas[0]
    L = jnp.zeros((int(d_off[-1]), int(z_off[-1])), assoc.latent.dtype)
    L = L.at[: config.association.d_units, :zc].set(assoc.top_down)
    for i, aw in enumerate(weights.areas):
        L = L.at[d_off[i] : d_off[i + 1], z_off[i + 1] : z_off[i + 2]].set(aw.latent)
    return L


def staggered_states(
    weights: Weights,
    biases: tuple[Array, ...],
    config: ModelConfig,
    z_exe: Array,
    zs: tuple[Array, ...],
    start: State,
    impl: str = "custom",
    internal: bool = True,
) -> tuple[Array | None, Array, Array, Array]:
    """The recurrence of [`latent_drive`][pvrnn.model.latent_drive]'s drives in the loop's own (staggered) layout,
    with the drives formed inside the loop
    ([`pvrnn.recurrence.leaky_recurrence_lowrank`][pvrnn.recurrence.leaky_recurrence_lowrank]).

    All areas' latents enter as one (T, S, z_C + Σz) array through one (D, z_C + Σz)
    block matrix (`_latent_matrix`), the biases as a constant input. Iteration t of the
    loop advances the association area to step t + 1 and every sensory area to step t
    (see [`recurrence`][pvrnn.model.recurrence]).

    Args:
      weights: the network's weights.
      biases: per area (d,) fixed biases.
      config: the architecture.
      z_exe: (T, S, z_C) executive latent samples.
      zs: per area (T, S, z) latent samples.
      start: the state before the first step.
      impl: as for [`recurrence`][pvrnn.model.recurrence].
      internal: whether hs is wanted (None in its place otherwise; see
        [`leaky_recurrence_lowrank`][pvrnn.recurrence.leaky_recurrence_lowrank]).
    Returns:
      hs, ds: (T, S, D) the loop's internal states and outputs, areas side by side
        (association first); hA0: (S, d_A) the association's step 0, taken before the loop;
        d0: (S, D) the loop's start (the association at step 0, every sensory area before its step 0).
    """
    operands, hA0 = loop_operands(weights, biases, config, z_exe, zs, start)
    hs, ds = leaky_recurrence_lowrank(*operands, impl, internal)
    return hs, ds, hA0, operands.d0


class LoopOperands(NamedTuple):
    """The operands of [`pvrnn.recurrence.leaky_recurrence_lowrank`][pvrnn.recurrence.leaky_recurrence_lowrank]
    that [`staggered_states`][pvrnn.model.staggered_states] runs, in its argument order."""

    W: Array  # (D, D) every area's recurrent weights as one block matrix [out, in]
    L: Array  # (D, z_C + Σz) every area's latent weights [out, in]
    z: Array  # (T, S, z_C + Σz) the latents in the loop's (staggered) order
    c: Array  # (D,) the biases
    h0: Array  # (S, D) the loop's start
    d0: Array  # (S, D)
    keep: Array  # (D,) 1 − 1/τ
    gain: Array  # (D,) 1/τ


def loop_operands(
    weights: Weights, biases: tuple[Array, ...], config: ModelConfig, z_exe: Array, zs: tuple[Array, ...], start: State
) -> tuple[LoopOperands, Array]:
    """What [`staggered_states`][pvrnn.model.staggered_states] hands the recurrence, and hA0 (S, d_A), the
    association's step 0 (its arguments as there)."""
    keep, gain = _leak(config)
    W = _block_matrix(weights, config)
    assoc = weights.areas[0]
    zc = z_exe.shape[-1]
    drive0 = zs[0][0] @ assoc.latent.T + biases[0]
    if zc > 0:
        drive0 = drive0 + z_exe[0] @ assoc.top_down.T
    hA0, h0, d0 = _stagger_start(config, start, assoc.recurrent, drive0)
    z_in = jnp.concatenate([_one_ahead(z_exe), _one_ahead(zs[0]), *zs[1:]], axis=-1)  # (T, S, Zall)
    c = jnp.concatenate(biases, axis=-1)
    L = _latent_matrix(weights, config, zc)
    return LoopOperands(W, L, z_in, c, h0, d0, keep, gain), hA0


def loop_structure(weights: Weights, config: ModelConfig) -> tuple[Array, Array]:
    """Where the recurrence's block matrices hold weights: W (D, D) and L (D, z_C + Σz)
    of ``loop_operands`` (the recurrence's operands) with 1 in every entry that an area's
    weights fill and 0 where the areas' connections leave zeros.

    A native kernel skips the zeros in its products and sums the weight gradients over
    the ones only: a weight of a block may be zero and still needs its gradient, so the
    structure, not the weights' values, says which entries are there.

    Args:
      weights: the network's weights (only their shapes are read).
      config: the architecture.
    """
    ones = jax.tree.map(jnp.ones_like, weights)
    return _block_matrix(ones, config), _latent_matrix(ones, config, weights.areas[0].top_down.shape[-1])


#: ``ModelConfig.recurrence`` → the ``impl`` of :mod:`pvrnn.recurrence`.
_IMPL_OF = {"auto": "custom", "native": "native", "scan": "scan"}


def recurrence_impl(config: ModelConfig, impl: str | None = None) -> str:
    """The ``impl`` of [`pvrnn.recurrence`][pvrnn.recurrence] a pass runs: ``impl`` when given, else what
    ``config.recurrence`` chooses.

    Args:
      config: the model (its ``recurrence`` field).
      impl: an explicit choice, or None.
    """
    return _IMPL_OF[config.recurrence] if impl is None else impl


def _shift_previous(d: Array, d_before: Array) -> Array:
    """d_{t−1} for every t: (T, S, d) with ``d_before`` (S, d) at t = 0."""
    return jnp.concatenate([d_before[None], d[:-1]], axis=0)


def predictions(weights: Weights, d_sensory: tuple[Array, ...]) -> tuple[Array, ...]:
    """x̂_t = tanh(W_out d_t) per sensory area: (T, S, dim).

    Args:
      weights: the network's weights (their ``readouts``).
      d_sensory: per sensory area (T, S, d) deterministic states.
    """
    return tuple(jnp.tanh(d @ w.T) for d, w in zip(d_sensory, weights.readouts))


def generate(
    weights: Weights,
    biases: tuple[Array, ...],
    config: ModelConfig,
    posterior: Posterior,
    noise: Noise,
    start: State | None = None,
    impl: str | None = None,
) -> Trajectory:
    """One pass with latents drawn from the posterior (learning and inference).

    ``noise`` of zeros gives the noise-free (posterior-mean) pass. ``impl`` (see
    [`pvrnn.recurrence`][pvrnn.recurrence]) defaults to what ``config.recurrence`` chooses.

    Args:
      weights: the network's weights.
      biases: per area (d,) fixed biases.
      config: the architecture.
      posterior: the adaptive variables the latents are drawn from.
      noise: ε, executive (T, S, z_C) and per area (T, S, z).
      start: the state before the first step; default h = d = 0 ([`initial_state`][pvrnn.model.initial_state]).
      impl: ``"custom"`` or ``"autodiff"``; default from ``config.recurrence``.
    """
    impl = recurrence_impl(config, impl)
    S = posterior.areas[0].shape[1]
    start = initial_state(config, S) if start is None else start
    z_exe, zs, exe_q, qs = posterior_samples(posterior, noise)
    if native_selected(impl, zs[0].dtype):
        # the native kernel forms the drives in its loop: no (T, S, d) drive arrays
        h_loop, d_loop, hA0, d0 = staggered_states(weights, biases, config, z_exe, zs, start, impl)
        assert h_loop is not None  # internal=True, the default, keeps the internal states
        ds, hs = _unstagger(config, h_loop, d_loop, hA0, d0)
    else:
        drives = latent_drive(weights, biases, z_exe, zs)
        ds, hs = recurrence(weights, config, drives, start, impl=impl)
    priors = tuple(prior_gaussian(aw, _shift_previous(d, d0)) for aw, d, d0 in zip(weights.areas, ds, start.d))
    preds = predictions(weights, ds[1:])
    return Trajectory(ds, hs, qs, priors, exe_q, preds)


# ------------------------------------------------------------- prior generation


def generate_from_prior(
    weights: Weights,
    biases: tuple[Array, ...],
    config: ModelConfig,
    executive: Gaussian,
    noise: Noise,
    start: State | None = None,
) -> tuple[Trajectory, tuple[Array, ...]]:
    """A pass with every area's latent drawn from its prior p(z_t | d_{t−1}).

    Not the hot path (the prior depends on the recurrence): a plain step-by-step scan.
    The executive has no time-varying prior; its latent is drawn from ``executive``
    (μ, σ of shape (S, z_C)) with ``noise.executive``. Zero noise gives the prior mean.

    Args:
      weights: the network's weights.
      biases: per area (d,) fixed biases.
      config: the architecture.
      executive: the executive latent's Gaussian, μ and σ (S, z_C).
      noise: ε, executive (T, S, z_C) and per area (T, S, z).
      start: the state before the first step; default h = d = 0.
    Returns the trajectory (its ``posterior`` equals its ``prior``) and the prior
    pre-activations per area (T, S, 2, z), usable as adaptive variables.
    """
    S = noise.areas[0].shape[1]
    start = initial_state(config, S) if start is None else start
    keep, gain = _leak(config)
    offsets = np.concatenate([[0], np.cumsum([a.d_units for a in config.areas])])

    def step(carry, eps):
        h_prev, d_prev = carry
        eps_exe, eps_areas = eps
        z_exe = sample(executive, eps_exe)
        hs: list[Array] = []
        ds: list[Array] = []
        pres: list[Array] = []
        for i, aw in enumerate(weights.areas):
            pre = prior_preactivation(aw, d_prev[i])
            z = sample(gaussian_from_adaptive(pre), eps_areas[i])
            above = z_exe if i == 0 else ds[0]
            u = d_prev[i] @ aw.recurrent.T + z @ aw.latent.T + above @ aw.top_down.T + biases[i]
            sl = slice(offsets[i], offsets[i + 1])
            h = keep[sl] * h_prev[i] + gain[sl] * u
            hs.append(h)
            ds.append(jnp.tanh(h))
            pres.append(pre)
        return (tuple(hs), tuple(ds)), (tuple(hs), tuple(ds), tuple(pres))

    _, (hs, ds, pres) = jax.lax.scan(step, (start.h, start.d), (noise.executive, noise.areas))
    priors = tuple(gaussian_from_adaptive(p) for p in pres)
    return Trajectory(ds, hs, priors, priors, executive, predictions(weights, ds[1:])), pres


def initial_posterior(
    weights: Weights, biases: tuple[Array, ...], config: ModelConfig, key: Array, sequences: int, steps: int
) -> Posterior:
    """Adaptive variables at the start of learning: the prior's pre-activations along a
    pass sampled from the prior, so that posterior = prior; executive a = 0
    ([docs/model.md#parameters-and-initialisation](../model.md#parameters-and-initialisation)).

    Args:
      weights: the network's initial weights.
      biases: per area (d,) fixed biases.
      config: the architecture.
      key: the PRNG key of the pass's noise.
      sequences: S, the training sequences.
      steps: T, their length.
    """
    zc = config.executive_z_units
    exe = jnp.zeros((sequences, 2, zc))
    noise = draw_noise(key, config, steps, sequences)
    _, pres = generate_from_prior(weights, biases, config, gaussian_from_adaptive(exe), noise)
    return Posterior(exe, pres)

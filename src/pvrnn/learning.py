"""The learning phase ([docs/model.md#learning](../model.md#learning)): free-energy minimisation over weights
and adaptive variables for an ensemble of networks at once, as pure compiled steps; the run driver
(checkpoints, resuming, signals) is [`pvrnn.training`][pvrnn.training].

One epoch is one Adam step of every network of a [`LearningState`][pvrnn.ensemble.LearningState]
on all sequences (full BPTT). Networks are independent: ``vmap`` runs them in one
program, and network ``seed`` inside an ensemble computes what it computes alone, to
float32 rounding (XLA may order a sum differently for another number of networks, so
the two agree closely but not always bit for bit; the thread count never matters).

Randomness is a pure function of (seed, epoch): the noise of epoch e for the network
of seed s is drawn from ``fold_in(fold_in(PRNGKey(s), NOISE_TAG), e)``
([`pvrnn.ensemble`][pvrnn.ensemble]), so resuming needs no RNG state beyond the epoch (the root
keys are stored anyway). The state is stored by [`pvrnn.checkpoint`][pvrnn.checkpoint], measured
by [`pvrnn.history`][pvrnn.history].
"""

from __future__ import annotations

import functools
import operator
from collections.abc import Callable
from dataclasses import replace
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .config import ExperimentConfig, ModelConfig
from .ensemble import NOISE_TAG, LearningState, optimizer
from .model import (
    Noise,
    Posterior,
    Trajectory,
    Weights,
    draw_noise,
    gaussian_from_adaptive,
    generate,
    generate_from_prior,
    zero_noise,
)
from .parallel import join_groups, network_groups, runs_in_groups, side_by_side, split_groups, use_threads
from .step_terms import pass_free_energy

__all__ = [
    "network_free_energy",
    "epoch_noise",
    "make_train_chunk",
    "train_epochs",
    "PASS_MODES",
    "ensemble_pass",
]

Array = jax.Array


# ------------------------------------------------------------------ one epoch


def network_free_energy(
    trainable: tuple[Weights, Posterior], biases: tuple[Array, ...], targets: Array, noise: Noise, model: ModelConfig
) -> tuple[Array, tuple[Array, Array]]:
    """F of one network on all sequences (targets (T, S, D)), with (prediction error,
    weighted KL) as aux.

    Args:
      trainable: the network's weights and adaptive variables, the arguments differentiated.
      biases: per area (d,) fixed biases.
      targets: (T, S, D) the training sequences.
      noise: the epoch's ε ([`epoch_noise`][pvrnn.learning.epoch_noise]).
      model: the model section.
    """
    weights, posterior = trainable
    F, terms = pass_free_energy(weights, biases, model, posterior, noise, targets)
    pe = functools.reduce(operator.add, (jnp.sum(p) for p in terms.prediction_error))
    return F, (pe, F - pe)


def epoch_noise(key: Array, epoch: Array, model: ModelConfig, steps: int, sequences: int) -> Noise:
    """The latent noise network ``key`` uses in ``epoch``.

    Args:
      key: the network's PRNG key.
      epoch: the epoch (int32).
      model: the model section (the latent sizes).
      steps: T.
      sequences: S.
    """
    return draw_noise(jax.random.fold_in(jax.random.fold_in(key, NOISE_TAG), epoch), model, steps, sequences)


def make_train_chunk(config: ExperimentConfig, targets: np.ndarray | Array, threads: int | None = None) -> Callable:
    """A compiled ``(trainable, opt_state, keys, biases, epochs) → (trainable, opt_state, F, PE, KL)``
    that runs the epochs listed in ``epochs`` (n,) for every network.

    F, PE, KL come back as (n, N).

    Args:
      config: the experiment's config (model and train sections).
      targets: (T, S, D), shared by all networks.
      threads: how many threads the native kernels run the networks on; None keeps the
        setting of [`pvrnn.parallel.set_threads`][pvrnn.parallel.set_threads] (one per
        available core unless changed). The numbers do not depend on it.
    """
    model = config.model
    opt = optimizer(config.train)
    targets = jnp.asarray(targets)
    T, S = targets.shape[:2]
    grad_fn = jax.value_and_grad(network_free_energy, has_aux=True)

    # The chunk carries every array raveled (per network), and Adam runs on them so: XLA's
    # CPU loops vectorise along an array's last axis, and the posterior's (T, S, 2, z) end
    # in z = 1-3 latents, so that Adam's passes over them in their own shapes took about
    # four times as long (benchmarks/time_split.py). The forward pass sees the shapes.
    def one_network(flat_trainable, flat_opt_state, key, biases, epoch, shapes):
        noise = epoch_noise(key, epoch, model, T, S)
        trainable = _shaped(flat_trainable, shapes)
        (F, (pe, kl)), grads = grad_fn(trainable, biases, targets, noise, model)
        updates, flat_opt_state = opt.update(_raveled(grads), flat_opt_state, flat_trainable)
        return optax.apply_updates(flat_trainable, updates), flat_opt_state, F, pe, kl

    @jax.jit
    def chunk(trainable, opt_state, keys, biases, epochs):
        shapes = jax.tree.map(lambda x: x.shape[1:], (trainable, opt_state))  # one network's
        batched = jax.vmap(partial(one_network, shapes=shapes[0]), in_axes=(0, 0, 0, 0, None))

        def body(carry, epoch):
            trainable, opt_state = carry
            trainable, opt_state, F, pe, kl = batched(trainable, opt_state, keys, biases, epoch)
            return (trainable, opt_state), (F, pe, kl)

        carry = jax.vmap(_raveled)((trainable, opt_state))
        carry, (F, pe, kl) = jax.lax.scan(body, carry, epochs)
        trainable, opt_state = jax.vmap(partial(_shaped, shapes=shapes))(carry)
        return trainable, opt_state, F, pe, kl

    def run(trainable, opt_state, keys, biases, epochs):
        use_threads(threads)
        groups = network_groups(len(keys), runs_in_groups(model, trainable))
        inputs = split_groups((trainable, opt_state, keys, biases), groups)
        parts = side_by_side([partial(_blocked, chunk, *part, epochs) for part in inputs])
        # the networks' axis: 0 of the parameters and the optimiser's state, 1 of F, PE and KL (epochs, N)
        return (*join_groups([p[:2] for p in parts]), *join_groups([p[2:] for p in parts], axis=1))

    return run


def _raveled(tree):
    """Every array of ``tree`` as a vector."""
    return jax.tree.map(jnp.ravel, tree)


def _shaped(tree, shapes):
    """The vectors of ``tree`` reshaped to ``shapes`` (a tree of the same structure, shape tuples at its leaves)."""
    return jax.tree.map(lambda x, shape: x.reshape(shape), tree, shapes)


def _blocked(fn: Callable, *args):
    """``fn(*args)`` once computed (a group's thread then ends with its work done)."""
    return jax.block_until_ready(fn(*args))


def train_epochs(
    state: LearningState, chunk_fn: Callable, epochs: int
) -> tuple[LearningState, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Advance every network by ``epochs`` epochs with a function of
    [`make_train_chunk`][pvrnn.learning.make_train_chunk].

    Args:
      state: the [`LearningState`][pvrnn.ensemble.LearningState] (leading axis N).
      chunk_fn: what [`make_train_chunk`][pvrnn.learning.make_train_chunk] returned for this config and data.
      epochs: how many epochs to run.
    Returns the new state and (F, PE, KL) per epoch and network, each (epochs, N).
    """
    ep = jnp.arange(state.epoch, state.epoch + epochs)
    (weights, posterior), opt_state, F, pe, kl = chunk_fn(
        (state.weights, state.posterior), state.opt_state, state.keys, state.biases, ep
    )
    new = replace(state, weights=weights, posterior=posterior, opt_state=opt_state, epoch=state.epoch + epochs)
    return new, (np.asarray(F), np.asarray(pe), np.asarray(kl))


# ------------------------------------------------------------ forward passes


@partial(jax.jit, static_argnums=(4, 5))
def _ensemble_pass(weights, biases, posterior, keys, model: ModelConfig, mode: str):
    T, S = posterior.areas[0].shape[1:3]

    def one(w, b, p, key):
        if mode == "mean":
            return generate(w, b, model, p, zero_noise(model, T, S))
        noise = draw_noise(key, model, T, S)
        if mode == "posterior":
            return generate(w, b, model, p, noise)
        exe = gaussian_from_adaptive(p.executive)
        if mode == "prior_mean":
            noise = zero_noise(model, T, S)
        return generate_from_prior(w, b, model, exe, noise)[0]

    return jax.vmap(one)(weights, biases, posterior, keys)


PASS_MODES = ("mean", "posterior", "prior", "prior_mean")


def ensemble_pass(state: LearningState, model: ModelConfig, mode: str = "mean", seed: int = 0) -> Trajectory:
    """A pass of every network over its training sequences.

    Modes: ``"mean"`` — noise-free, z = posterior mean; ``"posterior"`` — latents
    sampled from the posterior; ``"prior"`` — every area's latent sampled from its
    prior p(z_t | d_{t−1}) (the executive from its learned posterior per sequence),
    i.e. free generation; ``"prior_mean"`` — the same with z = prior mean.

    Args:
      state: the [`LearningState`][pvrnn.ensemble.LearningState] (leading axis N).
      model: the model section.
      mode: ``"mean"``, ``"posterior"``, ``"prior"`` or ``"prior_mean"`` (above).
      seed: seeds the noise of the sampled modes.
    Returns a [`Trajectory`][pvrnn.model.Trajectory] with a leading network axis.
    """
    if mode not in PASS_MODES:
        raise ValueError(f"mode: expected one of {PASS_MODES}, got {mode!r}")
    keys = jax.vmap(lambda k: jax.random.fold_in(k, seed))(state.keys)
    return _ensemble_pass(state.weights, state.biases, state.posterior, keys, model, mode)


# ------------------------------------------------------------ the run driver

#: Names of the run driver, which lives in [`pvrnn.training`][pvrnn.training]; still found here.
_DRIVER_NAMES = ("train", "RESUMABLE_KEYS", "DIVERGENCE_FACTOR")


def __getattr__(name: str):
    # imported on first use: pvrnn.training imports this module
    if name in _DRIVER_NAMES:
        from . import training

        return getattr(training, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

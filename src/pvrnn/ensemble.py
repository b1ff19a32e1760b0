"""An ensemble of networks in learning ([docs/model.md#learning](../model.md#learning)): its state, its optimiser, its
birth.

Every array of a [`LearningState`][pvrnn.ensemble.LearningState] has a leading network axis N; networks are
independent, so the network of seed ``s`` inside an ensemble holds what it holds
alone. Randomness is a pure function of (seed, use, epoch): every use draws from
``fold_in(PRNGKey(s), TAG)`` with a tag of its own (the ``*_TAG`` constants here,
the one list of them, so that no two uses share a stream).

[`pvrnn.learning`][pvrnn.learning] advances the state, [`pvrnn.checkpoint`][pvrnn.checkpoint] stores it,
[`pvrnn.history`][pvrnn.history] measures it.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import optax

from .config import ExperimentConfig, ModelConfig, TrainConfig
from .model import Posterior, Weights, init_biases, init_weights, initial_posterior, network_key

__all__ = [
    "NOISE_TAG",
    "INIT_TAG",
    "WEIGHT_TAG",
    "HISTORY_TAG",
    "LearningState",
    "optimizer",
    "init_learning",
    "state_shapes",
]

Array = jax.Array

# fold_in tags of a network's root key: one stream per use (the values are part of
# what a seed computes: changing one changes every result learned before)
NOISE_TAG = 1  #: the latent noise of each learning epoch
INIT_TAG = 2  #: the pass from the prior that initialises the adaptive variables
WEIGHT_TAG = 3  #: the initial weights
HISTORY_TAG = 4  #: the noise of the development records (pvrnn.history)


@dataclass(frozen=True)
class LearningState:
    """An ensemble of networks during learning (every leaf has a leading axis N).

    Attributes:
      weights: trainable weights.
      biases: fixed biases per area (N, d).
      posterior: adaptive variables (N, T, S, ...) (executive (N, S, 2, z_C)).
      opt_state: Adam's state for (weights, posterior).
      keys: (N, 2) root PRNG keys of the networks.
      seeds: the networks' seeds.
      epoch: epochs completed.
    """

    weights: Weights
    biases: tuple[Array, ...]
    posterior: Posterior
    opt_state: optax.OptState
    keys: Array
    seeds: tuple[int, ...]
    epoch: int

    @property
    def networks(self) -> int:
        return len(self.seeds)


def optimizer(config: TrainConfig) -> optax.GradientTransformation:
    """Adam with the config's learning rate, betas and eps (one per network, under vmap).

    Args:
      config: the train section (learning rate, betas, eps).
    """
    return optax.adam(config.learning_rate, b1=config.beta1, b2=config.beta2, eps=config.eps)


def _stack(trees):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


@partial(jax.jit, static_argnums=(2, 3, 4))
def _init_networks(keys: Array, biases: tuple[Array, ...], model: ModelConfig, steps: int, sequences: int):
    def one(key, b):
        weights = init_weights(jax.random.fold_in(key, WEIGHT_TAG), model)
        posterior = initial_posterior(weights, b, model, jax.random.fold_in(key, INIT_TAG), sequences, steps)
        return weights, posterior

    return jax.vmap(one)(keys, biases)


def init_learning(
    config: ExperimentConfig, steps: int, sequences: int, seeds: tuple[int, ...] | None = None
) -> LearningState:
    """The ensemble at epoch 0. Seeds default to ``train.seed + range(train.networks)``.

    Network ``s``: weights from ``fold_in(PRNGKey(s), ·)``, biases from a NumPy
    generator seeded with ``s`` ([`pvrnn.model.init_biases`][pvrnn.model.init_biases]), adaptive
    variables = the prior's pre-activations along a pass sampled from the prior,
    for ``sequences`` sequences of ``steps`` steps.

    Args:
      config: the experiment's config (model and train sections).
      steps: T, the training sequences' length.
      sequences: S, how many training sequences.
      seeds: the networks' seeds; default ``train.seed + range(train.networks)``.
    """
    if seeds is None:
        seeds = tuple(config.train.seed + i for i in range(config.train.networks))
    keys = jnp.stack([network_key(s) for s in seeds])
    biases = _stack([init_biases(s, config.model) for s in seeds])
    weights, posterior = _init_networks(keys, biases, config.model, steps, sequences)
    opt_state = jax.vmap(optimizer(config.train).init)((weights, posterior))
    return LearningState(weights, biases, posterior, opt_state, keys, tuple(seeds), 0)


def state_shapes(config: ExperimentConfig, steps: int, sequences: int, networks: int):
    """(weights, biases, posterior, opt_state) of an ensemble with the right structure and
    shapes but placeholder values: wrap in ``jax.eval_shape`` to get the shapes only.

    Args:
      config: the experiment's config.
      steps: T, the training sequences' length.
      sequences: S, how many training sequences.
      networks: N.
    """
    model = config.model
    w = jax.vmap(lambda k: init_weights(k, model))(jax.random.split(jax.random.PRNGKey(0), networks))
    b = tuple(jnp.zeros((networks, a.d_units)) for a in model.areas)
    p = Posterior(
        jnp.zeros((networks, sequences, 2, model.executive_z_units)),
        tuple(jnp.zeros((networks, steps, sequences, 2, a.z_units)) for a in model.areas),
    )
    o = jax.vmap(optimizer(config.train).init)((w, p))
    return w, b, p, o

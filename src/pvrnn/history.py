"""The history of learning: development records of an ensemble, and ``history.npz``.

A record ([`development`][pvrnn.history.development]) holds the development measures of
[docs/model.md#analyses](../model.md#analyses) for every network and training sequence at one epoch;
learning takes one at epoch 0 and one at every checkpoint, stores each inside its
checkpoint (`pvrnn.checkpoint.HISTORY_PREFIX`) and all of them in the run's
``history.npz``: arrays ``epochs`` (R,), ``is_self`` (S,) and ``value.<name>``
(R, N, S[, z]), plus the learning metadata.
"""

from __future__ import annotations

import operator
from dataclasses import dataclass
from functools import partial, reduce
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from . import analysis
from .config import ExperimentConfig
from .ensemble import HISTORY_TAG, LearningState
from .errors import CheckpointError
from .files import first_non_finite, load_arrays, save_arrays
from .free_energy import free_energy_per_step, free_energy_terms
from .model import draw_noise, generate

__all__ = ["development", "History", "save_history", "load_history"]

#: Prefix of the record arrays in ``history.npz``.
_VALUE_PREFIX = "value."


def development(
    state: LearningState, config: ExperimentConfig, targets: np.ndarray, formula: str = "paper"
) -> dict[str, np.ndarray]:
    """The development measures of [docs/model.md#analyses](../model.md#analyses) on the training sequences, per network
    and
    sequence (N, S), from a pass sampled with a noise stream of its own (fixed per epoch).

    Keys: ``posterior_response.<area>``, ``prior_sigma.<area>``,
    ``kl.<area>`` (unweighted, / z, summed over steps), ``prediction_error.<area>``,
    ``prediction_error``, ``kl.executive``, ``free_energy``, and the executive posterior's
    ``executive_mu`` and ``executive_sigma`` (N, S, z_C) (a history begun before σ was
    recorded keeps its keys when resumed: [`History.append`][pvrnn.history.History.append]).

    Args:
      state: the [`LearningState`][pvrnn.ensemble.LearningState] (leading axis N).
      config: the experiment's config.
      targets: (T, S, D) the training sequences, time-major.
      formula: ``"paper"`` or ``"published"``: which formulas of the measures.
    """
    traj, terms, F = _evaluate(
        state.weights,
        state.biases,
        state.posterior,
        state.keys,
        jnp.asarray(state.epoch),
        jnp.asarray(targets),
        config.model,
    )
    model = config.model
    out: dict[str, np.ndarray] = {}
    for area, q, p, kl in zip(model.areas, traj.posterior, traj.prior, terms.kl):
        # (N, T, S, z) → (N, S, T, z): time on the second-to-last axis for analysis.
        out[f"posterior_response.{area.name}"] = analysis.posterior_response(
            np.swapaxes(np.asarray(q.mu), 1, 2), formula=formula
        )
        out[f"prior_sigma.{area.name}"] = analysis.prior_sigma(np.swapaxes(np.asarray(p.sigma), 1, 2), formula=formula)
        out[f"kl.{area.name}"] = np.asarray(kl.sum(1))
    for area, pe in zip(model.sensory, terms.prediction_error):
        out[f"prediction_error.{area.name}"] = np.asarray(pe.sum(1))
    out["prediction_error"] = reduce(operator.add, (out[f"prediction_error.{a.name}"] for a in model.sensory))
    out["kl.executive"] = np.asarray(terms.kl_executive)
    out["free_energy"] = np.asarray(F)
    out["executive_mu"] = np.asarray(traj.executive_posterior.mu)
    out["executive_sigma"] = np.asarray(traj.executive_posterior.sigma)
    return out


@partial(jax.jit, static_argnums=(6,))
def _evaluate(weights, biases, posterior, keys, epoch, targets, model):
    """Every network's pass, free-energy terms and F per sequence, with the record's noise of ``epoch``."""
    T, S = targets.shape[:2]

    def one(w, b, p, key):
        noise = draw_noise(jax.random.fold_in(jax.random.fold_in(key, HISTORY_TAG), epoch), model, T, S)
        traj = generate(w, b, model, p, noise)
        terms = free_energy_terms(traj, targets, model)
        return traj, terms, free_energy_per_step(terms, model).sum(0)

    return jax.vmap(one)(weights, biases, posterior, keys)


@dataclass(frozen=True)
class History:
    """Development records: ``epochs`` (R,), and ``values[name]`` of shape (R, N, S[, z])."""

    epochs: np.ndarray
    values: dict[str, np.ndarray]
    is_self: np.ndarray

    def append(self, epoch: int, record: dict[str, np.ndarray]) -> History:
        """The history with ``record`` (arrays (N, S[, z]) of [`development`][pvrnn.history.development]) as its
        newest entry.

        The history's keys stay those of its first record: a key the record adds (e.g.
        ``executive_sigma`` in a history begun by an older pvrnn) is left out, so that
        every array holds every epoch.

        Args:
          epoch: the epoch of the record.
          record: the measures of that epoch by key, arrays (N, S[, z]).
        """
        if not self.values:
            values = {k: v[None] for k, v in record.items()}
        else:
            values = {k: np.concatenate([self.values[k], record[k][None]]) for k in self.values}
        return History(np.append(self.epochs, epoch), values, self.is_self)

    def upto(self, epoch: int) -> History:
        """The records of epochs up to ``epoch``, that one included.

        Args:
          epoch: the last epoch kept.
        """
        keep = self.epochs <= epoch
        return History(self.epochs[keep], {k: v[keep] for k, v in self.values.items()}, self.is_self)


def save_history(path: str | Path, history: History, meta: dict) -> Path:
    """Atomically write ``history`` as ``history.npz`` with the metadata ``meta``.

    Args:
      path: the file to write.
      history: the [`History`][pvrnn.history.History].
      meta: JSON-serialisable metadata stored with it.
    """
    arrays = {"epochs": history.epochs, "is_self": history.is_self}
    arrays.update({_VALUE_PREFIX + k: v for k, v in history.values.items()})
    return save_arrays(path, arrays, meta)


def load_history(path: str | Path) -> tuple[History, dict]:
    """Read ``history.npz`` of a run directory: (history, meta); refuses non-finite values.

    Args:
      path: the ``history.npz`` file.
    """
    arrays, meta = load_arrays(path)
    try:
        values = {k[len(_VALUE_PREFIX) :]: v for k, v in arrays.items() if k.startswith(_VALUE_PREFIX)}
        history = History(arrays["epochs"], values, arrays["is_self"].astype(bool))
    except KeyError as err:
        raise CheckpointError(f"{path}: not a learning history (missing {err})") from None
    bad = first_non_finite(values)
    if bad is not None:
        raise CheckpointError(f"{path}: {bad[0]} holds {bad[1]} non-finite value(s); the history is not usable")
    return history, meta

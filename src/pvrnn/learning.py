"""The learning phase (SPEC §5): free-energy minimisation over weights and adaptive
variables for an ensemble of networks at once.

Every array of a :class:`LearningState` has a leading network axis N. One epoch is one
Adam step of every network on all sequences (full BPTT). Networks are independent:
``vmap`` runs them in one program, and network ``seed`` inside an ensemble computes
what it computes alone.

Randomness is a pure function of (seed, epoch): the noise of epoch e for the network
of seed s is drawn from ``fold_in(PRNGKey(s), e)``, so resuming needs no RNG state
beyond the epoch (the root keys are stored anyway).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import analysis
from .checkpoint import CheckpointError, flatten, load_arrays, save_arrays, unflatten, write_text
from .config import ConfigError, ExperimentConfig, ModelConfig, TrainConfig, config_from_json, to_dict
from .data import SequenceSet
from .free_energy import free_energy, free_energy_per_step, free_energy_terms
from .model import (Noise, Posterior, Trajectory, Weights, draw_noise, gaussian_from_adaptive,
                    generate, generate_from_prior, init_biases, init_weights, initial_posterior,
                    network_key, zero_noise)

Array = jax.Array

_NOISE_TAG = 1       # fold_in tags that keep the key streams of different uses apart
_INIT_TAG = 2
_WEIGHT_TAG = 3
_HISTORY_TAG = 4


class TrainingDiverged(RuntimeError):
    """The free energy became NaN or infinite."""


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
    return optax.adam(config.learning_rate, b1=config.beta1, b2=config.beta2, eps=config.eps)


def _stack(trees):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


@partial(jax.jit, static_argnums=(2, 3, 4))
def _init_networks(keys: Array, biases: tuple[Array, ...], model: ModelConfig, steps: int, sequences: int):
    def one(key, b):
        weights = init_weights(jax.random.fold_in(key, _WEIGHT_TAG), model)
        posterior = initial_posterior(weights, b, model, jax.random.fold_in(key, _INIT_TAG), sequences, steps)
        return weights, posterior

    return jax.vmap(one)(keys, biases)


def init_learning(config: ExperimentConfig, steps: int, sequences: int,
                  seeds: tuple[int, ...] | None = None) -> LearningState:
    """The ensemble at epoch 0. Seeds default to ``train.seed + range(train.networks)``.

    Network ``s``: weights from ``fold_in(PRNGKey(s), ·)``, biases from a NumPy
    generator seeded with ``s`` (:func:`pvrnn.model.init_biases`), adaptive
    variables = the prior's pre-activations along a pass sampled from the prior.
    """
    if seeds is None:
        seeds = tuple(config.train.seed + i for i in range(config.train.networks))
    keys = jnp.stack([network_key(s) for s in seeds])
    biases = _stack([init_biases(s, config.model) for s in seeds])
    weights, posterior = _init_networks(keys, biases, config.model, steps, sequences)
    opt_state = jax.vmap(optimizer(config.train).init)((weights, posterior))
    return LearningState(weights, biases, posterior, opt_state, keys, tuple(seeds), 0)


# ------------------------------------------------------------------ one epoch


def network_free_energy(trainable: tuple[Weights, Posterior], biases: tuple[Array, ...],
                        targets: Array, noise: Noise, model: ModelConfig) -> tuple[Array, tuple[Array, Array]]:
    """F of one network on all sequences (targets (T, S, D)), with (prediction error,
    weighted KL) as aux."""
    weights, posterior = trainable
    traj = generate(weights, biases, model, posterior, noise)
    terms = free_energy_terms(traj, targets, model)
    F = free_energy(terms, model)
    pe = sum(jnp.sum(p) for p in terms.prediction_error)
    return F, (pe, F - pe)


def epoch_noise(key: Array, epoch: Array, model: ModelConfig, steps: int, sequences: int) -> Noise:
    """The latent noise network ``key`` uses in ``epoch``."""
    return draw_noise(jax.random.fold_in(jax.random.fold_in(key, _NOISE_TAG), epoch), model, steps, sequences)


def make_train_chunk(config: ExperimentConfig, targets: np.ndarray) -> Callable:
    """A jitted ``(trainable, opt_state, keys, biases, epochs) → (trainable, opt_state, F, PE, KL)``
    that runs the epochs listed in ``epochs`` (n,) for every network.

    ``targets``: (T, S, D), shared by all networks. F, PE, KL come back as (n, N).
    """
    model = config.model
    opt = optimizer(config.train)
    targets = jnp.asarray(targets)
    T, S = targets.shape[:2]
    grad_fn = jax.value_and_grad(network_free_energy, has_aux=True)

    def one_network(trainable, opt_state, key, biases, epoch):
        noise = epoch_noise(key, epoch, model, T, S)
        (F, (pe, kl)), grads = grad_fn(trainable, biases, targets, noise, model)
        updates, opt_state = opt.update(grads, opt_state, trainable)
        return optax.apply_updates(trainable, updates), opt_state, F, pe, kl

    batched = jax.vmap(one_network, in_axes=(0, 0, 0, 0, None))

    def chunk(trainable, opt_state, keys, biases, epochs):
        def body(carry, epoch):
            trainable, opt_state = carry
            trainable, opt_state, F, pe, kl = batched(trainable, opt_state, keys, biases, epoch)
            return (trainable, opt_state), (F, pe, kl)

        (trainable, opt_state), (F, pe, kl) = jax.lax.scan(body, (trainable, opt_state), epochs)
        return trainable, opt_state, F, pe, kl

    return jax.jit(chunk)


def train_epochs(state: LearningState, chunk_fn: Callable, epochs: int
                 ) -> tuple[LearningState, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Advance every network by ``epochs`` epochs with a function of :func:`make_train_chunk`.

    Returns the new state and (F, PE, KL) per epoch and network, each (epochs, N).
    """
    ep = jnp.arange(state.epoch, state.epoch + epochs)
    (weights, posterior), opt_state, F, pe, kl = chunk_fn((state.weights, state.posterior), state.opt_state,
                                                          state.keys, state.biases, ep)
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
    Returns a :class:`Trajectory` with a leading network axis.
    """
    if mode not in PASS_MODES:
        raise ValueError(f"mode: expected one of {PASS_MODES}, got {mode!r}")
    keys = jax.vmap(lambda k: jax.random.fold_in(k, seed))(state.keys)
    return _ensemble_pass(state.weights, state.biases, state.posterior, keys, model, mode)


# ------------------------------------------------------------ learning history


def development(state: LearningState, config: ExperimentConfig, targets: np.ndarray,
                formula: str = "paper") -> dict[str, np.ndarray]:
    """The development measures of SPEC §7 on the training sequences, per network and
    sequence (N, S), from a pass sampled with a noise stream of its own (fixed per epoch).

    ``targets``: (T, S, D). Keys: ``posterior_response.<area>``, ``prior_sigma.<area>``,
    ``kl.<area>`` (unweighted, / z, summed over steps), ``prediction_error.<area>``,
    ``prediction_error``, ``kl.executive``, ``free_energy``, and ``executive_mu`` (N, S, z_C).
    """
    traj, terms, F = _evaluate(state.weights, state.biases, state.posterior, state.keys,
                               jnp.asarray(state.epoch), jnp.asarray(targets), config.model)
    model = config.model
    out: dict[str, np.ndarray] = {}
    for area, q, p, kl in zip(model.areas, traj.posterior, traj.prior, terms.kl):
        # (N, T, S, z) → (N, S, T, z): time on the second-to-last axis for analysis.
        out[f"posterior_response.{area.name}"] = analysis.posterior_response(
            np.swapaxes(np.asarray(q.mu), 1, 2), formula=formula)
        out[f"prior_sigma.{area.name}"] = analysis.prior_sigma(
            np.swapaxes(np.asarray(p.sigma), 1, 2), formula=formula)
        out[f"kl.{area.name}"] = np.asarray(kl.sum(1))
    for area, pe in zip(model.sensory, terms.prediction_error):
        out[f"prediction_error.{area.name}"] = np.asarray(pe.sum(1))
    out["prediction_error"] = sum(out[f"prediction_error.{a.name}"] for a in model.sensory)
    out["kl.executive"] = np.asarray(terms.kl_executive)
    out["free_energy"] = np.asarray(F)
    out["executive_mu"] = np.asarray(traj.executive_posterior.mu)
    return out


@partial(jax.jit, static_argnums=(6,))
def _evaluate(weights, biases, posterior, keys, epoch, targets, model):
    T, S = targets.shape[:2]

    def one(w, b, p, key):
        noise = draw_noise(jax.random.fold_in(jax.random.fold_in(key, _HISTORY_TAG), epoch), model, T, S)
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

    def append(self, epoch: int, record: dict[str, np.ndarray]) -> "History":
        if not self.values:
            values = {k: v[None] for k, v in record.items()}
        else:
            values = {k: np.concatenate([self.values[k], record[k][None]]) for k in self.values}
        return History(np.append(self.epochs, epoch), values, self.is_self)

    def upto(self, epoch: int) -> "History":
        keep = self.epochs <= epoch
        return History(self.epochs[keep], {k: v[keep] for k, v in self.values.items()}, self.is_self)


def save_history(path: Path, history: History, meta: dict) -> None:
    arrays = {"epochs": history.epochs, "is_self": history.is_self}
    arrays.update({f"value.{k}": v for k, v in history.values.items()})
    save_arrays(path, arrays, meta)


def load_history(path: str | Path) -> tuple[History, dict]:
    """Read ``history.npz`` of a run directory."""
    arrays, meta = load_arrays(path)
    try:
        values = {k[len("value."):]: v for k, v in arrays.items() if k.startswith("value.")}
        return History(arrays["epochs"], values, arrays["is_self"].astype(bool)), meta
    except KeyError as err:
        raise CheckpointError(f"{path}: not a learning history (missing {err})") from None


# ------------------------------------------------------------------ checkpoints


def data_fingerprint(targets: np.ndarray, is_self: np.ndarray) -> str:
    h = hashlib.sha256(np.ascontiguousarray(targets, np.float32).tobytes())
    h.update(np.asarray(is_self, bool).tobytes())
    return h.hexdigest()[:16]


def checkpoint_arrays(state: LearningState) -> dict[str, np.ndarray]:
    out = {}
    out.update(flatten(state.weights, "weights"))
    out.update(flatten(state.biases, "biases"))
    out.update(flatten(state.posterior, "posterior"))
    out.update(flatten(state.opt_state, "opt_state"))
    out["keys"] = np.asarray(jax.random.key_data(state.keys)) if jnp.issubdtype(state.keys.dtype, jax.dtypes.prng_key) else np.asarray(state.keys)
    return out


def save_checkpoint(path: str | Path, state: LearningState, config: ExperimentConfig, extra: dict | None = None) -> Path:
    """Write a learning state atomically (``.npz``, no pickle) with its config."""
    meta = {"format": "pvrnn-checkpoint", "version": 1, "epoch": state.epoch, "seeds": list(state.seeds),
            "config": to_dict(config)}
    meta.update(extra or {})
    return save_arrays(path, checkpoint_arrays(state), meta)


def load_checkpoint(path: str | Path, config: ExperimentConfig | None = None) -> tuple[LearningState, ExperimentConfig, dict]:
    """Read a checkpoint file (or the latest checkpoint of a run directory).

    With ``config`` given, its model must match the checkpoint's architecture (sizes,
    areas); otherwise the checkpoint's own config is used. Returns (state, config, meta).
    """
    path = Path(path)
    if path.is_dir():
        path = latest_checkpoint(path)
        if path is None:
            raise CheckpointError(f"{path}: no checkpoints")
    arrays, meta = load_arrays(path)
    if meta.get("format") != "pvrnn-checkpoint":
        raise CheckpointError(f"{path}: not a pvrnn checkpoint")
    saved = config_from_json(json.dumps(meta["config"]))
    if config is not None and to_dict(config.model) != to_dict(saved.model):
        diffs = _diff(to_dict(saved.model), to_dict(config.model), "model")
        raise CheckpointError(f"{path}: the checkpoint's architecture does not match the config: {'; '.join(diffs)}")
    config = config or saved
    seeds = tuple(meta["seeds"])
    N = len(seeds)
    T, S = arrays["posterior.areas[0]"].shape[1:3] if "posterior.areas[0]" in arrays else (None, None)
    if T is None:
        raise CheckpointError(f"{path}: no adaptive variables in the file")
    template = jax.eval_shape(lambda: init_learning_shapes(config, T, S, N))
    weights = unflatten(template[0], arrays, "weights", str(path))
    biases = unflatten(template[1], arrays, "biases", str(path))
    posterior = unflatten(template[2], arrays, "posterior", str(path))
    opt_state = unflatten(template[3], arrays, "opt_state", str(path))
    to_jnp = lambda t: jax.tree_util.tree_map(jnp.asarray, t)
    state = LearningState(to_jnp(weights), to_jnp(biases), to_jnp(posterior), to_jnp(opt_state),
                          jnp.asarray(arrays["keys"]), seeds, int(meta["epoch"]))
    return state, config, meta


def init_learning_shapes(config: ExperimentConfig, steps: int, sequences: int, networks: int):
    """Shapes of (weights, biases, posterior, opt_state) of an ensemble (for eval_shape)."""
    model = config.model
    w = jax.vmap(lambda k: init_weights(k, model))(jax.random.split(jax.random.PRNGKey(0), networks))
    b = tuple(jnp.zeros((networks, a.d_units)) for a in model.areas)
    p = Posterior(jnp.zeros((networks, sequences, 2, model.executive_z_units)),
                  tuple(jnp.zeros((networks, steps, sequences, 2, a.z_units)) for a in model.areas))
    o = jax.vmap(optimizer(config.train).init)((w, p))
    return w, b, p, o


def _diff(a: dict, b: dict, where: str) -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        if a.get(k) != b.get(k):
            if isinstance(a.get(k), dict) and isinstance(b.get(k), dict):
                out += _diff(a[k], b[k], f"{where}.{k}")
            else:
                out.append(f"{where}.{k}: checkpoint {a.get(k)!r}, config {b.get(k)!r}")
    return out


def checkpoint_dir(run_dir: Path) -> Path:
    return Path(run_dir) / "checkpoints"


def checkpoint_path(run_dir: Path, epoch: int) -> Path:
    return checkpoint_dir(run_dir) / f"epoch_{epoch:08d}.npz"


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    files = sorted(checkpoint_dir(Path(run_dir)).glob("epoch_*.npz"))
    return files[-1] if files else None


# ------------------------------------------------------------------ the run


def _resumable(saved: ExperimentConfig, config: ExperimentConfig) -> list[str]:
    """Differences that forbid resuming (train.epochs may grow)."""
    a, b = to_dict(saved), to_dict(config)
    a["train"].pop("epochs"), b["train"].pop("epochs")
    a.pop("test"), b.pop("test")
    return _diff(a, b, "config")


def train(config: ExperimentConfig, data: SequenceSet, run_dir: str | Path, resume: bool = False,
          progress: bool = True, keep_checkpoints: int = 2) -> LearningState:
    """Learn ``config.train.networks`` networks on ``data``, checkpointing into ``run_dir``.

    ``run_dir`` receives ``config.json``, ``checkpoints/epoch_XXXXXXXX.npz`` every
    ``train.checkpoint_every`` epochs and at the end (the newest ``keep_checkpoints``
    are kept; 0 keeps all), and ``history.npz`` (development records at epoch 0 and
    at every checkpoint). With ``resume``, learning continues from the newest
    checkpoint and reaches the same numbers as an uninterrupted run.

    Raises :class:`TrainingDiverged` when the free energy stops being finite; the
    last good checkpoint stays in place.
    """
    from tqdm.auto import tqdm

    run_dir = Path(run_dir)
    targets = np.swapaxes(data.targets, 0, 1)                       # (T, S, D)
    T, S, D = targets.shape
    if D != config.model.sensory_dim:
        raise ConfigError(f"model.sensory: the areas predict {config.model.sensory_dim} values per step, "
                          f"but the data ({data.source}) has {D} columns")
    fingerprint = data_fingerprint(data.targets, data.is_self)
    latest = latest_checkpoint(run_dir)
    history_path = run_dir / "history.npz"
    if latest is not None and not resume:
        raise CheckpointError(f"{run_dir}: holds checkpoints already; resume with --resume or choose another directory")
    if latest is not None:
        state, saved, meta = load_checkpoint(latest)
        diffs = _resumable(saved, config)
        if diffs:
            raise CheckpointError(f"{latest}: cannot resume with a different config: {'; '.join(diffs)}")
        if meta.get("data") != fingerprint:
            raise CheckpointError(f"{latest}: was learned on other data (fingerprint {meta.get('data')}, now {fingerprint})")
        history, _ = load_history(history_path)
        history = history.upto(state.epoch)
    else:
        state = init_learning(config, T, S)
        history = History(np.zeros(0, int), {}, data.is_self)
        history = history.append(0, development(state, config, targets))
    write_text(run_dir / "config.json", json.dumps(to_dict(config), indent=2, sort_keys=True))
    meta = {"data": fingerprint, "data_source": data.source, "sequence_names": list(data.names),
            "is_self": data.is_self.astype(int).tolist()}

    tc = config.train
    chunk_fn = make_train_chunk(config, targets)
    bar = tqdm(total=tc.epochs, initial=state.epoch, unit="epoch", disable=not progress, dynamic_ncols=True)
    try:
        while state.epoch < tc.epochs:
            next_ckpt = (state.epoch // tc.checkpoint_every + 1) * tc.checkpoint_every
            n = min(tc.chunk, next_ckpt - state.epoch, tc.epochs - state.epoch)
            new, (F, pe, kl) = train_epochs(state, chunk_fn, n)
            if not np.all(np.isfinite(F)):
                bad = [state.seeds[i] for i in np.nonzero(~np.isfinite(F).all(0))[0]]
                good = latest_checkpoint(run_dir)
                raise TrainingDiverged(
                    f"free energy is not finite between epochs {state.epoch} and {new.epoch} for network seed(s) {bad}; "
                    f"last good checkpoint: {good if good else 'none written yet'}. Lower train.learning_rate or check the data.")
            state = new
            bar.update(n)
            bar.set_postfix_str(f"F {F[-1].mean():.2f} (PE {pe[-1].mean():.2f} KL {kl[-1].mean():.2f}) | F per net "
                                + " ".join(f"{x:.1f}" for x in F[-1]), refresh=False)
            if state.epoch % tc.checkpoint_every == 0 or state.epoch == tc.epochs:
                history = history.append(state.epoch, development(state, config, targets))
                save_checkpoint(checkpoint_path(run_dir, state.epoch), state, config, meta)
                save_history(history_path, history, meta)
                _prune(run_dir, keep_checkpoints)
                if progress:
                    bar.write(f"epoch {state.epoch}: F per network " + " ".join(f"{x:.2f}" for x in F[-1])
                              + " | PE " + " ".join(f"{x:.2f}" for x in pe[-1]))
    finally:
        bar.close()
    if latest_checkpoint(run_dir) is None:  # epochs = 0: still leave a usable run
        save_checkpoint(checkpoint_path(run_dir, state.epoch), state, config, meta)
        save_history(history_path, history, meta)
    return state


def _prune(run_dir: Path, keep: int) -> None:
    if keep <= 0:
        return
    files = sorted(checkpoint_dir(run_dir).glob("epoch_*.npz"))
    for f in files[:-keep]:
        f.unlink(missing_ok=True)

"""The learning phase ([docs/model.md#learning](../model.md#learning)): free-energy minimisation over weights and
adaptive
variables for an ensemble of networks at once, and the training loop of a run directory.

One epoch is one Adam step of every network of a [`LearningState`][pvrnn.ensemble.LearningState]
on all sequences (full BPTT). Networks are independent: ``vmap`` runs them in one
program, and network ``seed`` inside an ensemble computes what it computes alone.

Randomness is a pure function of (seed, epoch): the noise of epoch e for the network
of seed s is drawn from ``fold_in(fold_in(PRNGKey(s), NOISE_TAG), e)``
([`pvrnn.ensemble`][pvrnn.ensemble]), so resuming needs no RNG state beyond the epoch (the root
keys are stored anyway). The state is stored by [`pvrnn.checkpoint`][pvrnn.checkpoint], measured
by [`pvrnn.history`][pvrnn.history].
"""

from __future__ import annotations

import functools
import json
import operator
import signal
import sys
import threading
from collections.abc import Callable
from dataclasses import replace
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from . import runlock
from .checkpoint import (
    checkpoint_dir,
    checkpoint_path,
    config_differences,
    data_fingerprint,
    latest_checkpoint,
    list_checkpoints,
    newest_usable_checkpoint,
    prune_checkpoints,
    save_checkpoint,
)
from .config import ExperimentConfig, ModelConfig, config_from_json, to_dict
from .data import SequenceSet
from .ensemble import NOISE_TAG, LearningState, init_learning, optimizer
from .errors import CheckpointError, ConfigError, Interrupted, OutputError, TrainingDiverged
from .files import ensure_writable, remove_temporaries, write_text
from .free_energy import free_energy, free_energy_terms
from .history import History, development, load_history, save_history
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
from .parallel import set_threads

__all__ = [
    "network_free_energy",
    "epoch_noise",
    "make_train_chunk",
    "train_epochs",
    "PASS_MODES",
    "ensemble_pass",
    "RESUMABLE_KEYS",
    "DIVERGENCE_FACTOR",
    "train",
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
    traj = generate(weights, biases, model, posterior, noise)
    terms = free_energy_terms(traj, targets, model)
    F = free_energy(terms, model)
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
      threads: how many threads the native kernels run the networks on (default: one per available core,
        [`pvrnn.parallel`][pvrnn.parallel]); the numbers do not depend on it.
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

    @jax.jit
    def chunk(trainable, opt_state, keys, biases, epochs):
        def body(carry, epoch):
            trainable, opt_state = carry
            trainable, opt_state, F, pe, kl = batched(trainable, opt_state, keys, biases, epoch)
            return (trainable, opt_state), (F, pe, kl)

        (trainable, opt_state), (F, pe, kl) = jax.lax.scan(body, (trainable, opt_state), epochs)
        return trainable, opt_state, F, pe, kl

    def run(trainable, opt_state, keys, biases, epochs):
        set_threads(threads)
        return chunk(trainable, opt_state, keys, biases, epochs)

    return run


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


# ------------------------------------------------------------------ the run

#: What a resumed run may change: these alter how learning goes on from the
#: checkpoint, not what its numbers mean. Everything else (model, data, seeds,
#: networks, Adam's betas and eps) must match the checkpoint; test.* is not used here.
RESUMABLE_KEYS = ("train.learning_rate", "train.epochs", "train.checkpoint_every", "train.chunk")
#: Learning has diverged when a network's free energy exceeds this multiple of its
#: value at epoch 0 (F >= 0, and learning lowers it): F and every array may still be
#: finite (F ~ 1e17 at a learning rate of 1), but the state is useless and its
#: Adam moments overflow within epochs.
DIVERGENCE_FACTOR = 1000.0


def _resume_changes(saved: ExperimentConfig, config: ExperimentConfig, epoch: int) -> tuple[list[str], list[dict]]:
    """(differences that forbid resuming, allowed changes as ``{epoch, key, old, new}``).

    The data section is left to the data fingerprint (the numbers learned on), so a
    data directory spelled or placed differently resumes; its change is recorded.
    """
    a, b = to_dict(saved), to_dict(config)
    changes = []
    for key in RESUMABLE_KEYS:
        section, name = key.split(".")
        old, new = a[section].pop(name), b[section].pop(name)
        if old != new:
            changes.append({"epoch": epoch, "key": key, "old": old, "new": new})
    da, db = a.pop("data"), b.pop("data")
    for name in sorted(set(da) | set(db)):
        if da.get(name) != db.get(name):
            changes.append({"epoch": epoch, "key": f"data.{name}", "old": da.get(name), "new": db.get(name)})
    a.pop("test"), b.pop("test")
    return config_differences(a, b, "config"), changes


def _note(message: str) -> None:
    """Something the user must know although nothing failed (always shown, on stderr)."""
    print(f"note: {message}", file=sys.stderr, flush=True)


def _absolute_sources(config: ExperimentConfig) -> ExperimentConfig:
    """The config with its data directories as absolute paths, so that the run's files
    still find the data from another working directory."""
    d = config.data
    source = d.source if d.source == "synthetic" else str(Path(d.source).resolve())
    test = str(Path(d.test_source).resolve()) if d.test_source else ""
    if (source, test) == (d.source, d.test_source):
        return config
    return replace(config, data=replace(d, source=source, test_source=test))


@jax.jit
def _finite_flags(leaves):
    return [jnp.isfinite(x).reshape(x.shape[0], -1).all(axis=1) for x in leaves]


def _first_non_finite_leaf(state: LearningState) -> tuple[str, list[int]] | None:
    """The first array of the learning state holding NaN/inf, and the seeds of the
    networks concerned (checked on the device; only the flags travel)."""
    named = {}
    for prefix, tree in (
        ("weights", state.weights),
        ("biases", state.biases),
        ("posterior", state.posterior),
        ("opt_state", state.opt_state),
    ):
        for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
            if jnp.issubdtype(leaf.dtype, jnp.floating) and leaf.ndim >= 1:
                named[prefix + jax.tree_util.keystr(path)] = leaf
    flags = jax.device_get(_finite_flags(list(named.values())))
    for name, ok in zip(named, flags):
        if not np.all(ok):
            return name, [state.seeds[i] for i in np.nonzero(~np.asarray(ok))[0]]
    return None


def _describe(name: str) -> str:
    """An array's name in a learning state, with what it is for Adam's moments."""
    if name.startswith("opt_state") and ".nu" in name:
        return f"{name} (Adam's second moment)"
    if name.startswith("opt_state") and ".mu" in name:
        return f"{name} (Adam's first moment)"
    return name


class _StopRequest:
    """SIGINT/SIGTERM while learning: finish the chunk, write a checkpoint, then stop.

    A second signal stops at once (every file is written atomically, so the newest
    checkpoint stays intact). Only the main thread can install signal handlers; in
    another thread the defaults stay.
    """

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict = {}

    def __enter__(self) -> _StopRequest:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.signum is not None:
            raise KeyboardInterrupt
        self.signum = signum
        print(
            f"\n{signal.Signals(signum).name}: finishing the current chunk and writing a checkpoint "
            "(send it again to stop at once)",
            file=sys.stderr,
            flush=True,
        )

    def __exit__(self, *exc) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)


def _reconcile_history(
    history_path: Path, state: LearningState, record: dict, config: ExperimentConfig, targets: np.ndarray
) -> History:
    """The history up to the checkpoint being resumed, its own record included.

    A kill between writing a checkpoint and writing ``history.npz`` leaves the
    history one record short; the checkpoint carries that record (checkpoints of
    earlier versions do not: then it is recomputed, deterministically, from the state).
    """
    if not history_path.is_file():
        raise CheckpointError(
            f"{history_path}: missing, so the learning history before epoch {state.epoch} is "
            "lost; put the run's history.npz back, or start a new run"
        )
    history, _ = load_history(history_path)
    history = history.upto(state.epoch)
    if history.epochs.size == 0 or history.epochs[-1] != state.epoch:
        if not record or (history.values and set(history.values) - set(record)):
            record = development(state, config, targets)
        history = history.append(state.epoch, record)
        _note(
            f"{history_path}: the record of epoch {state.epoch} was missing (the run stopped between its "
            "checkpoint and its history); restored from the checkpoint"
        )
    return history


def train(
    config: ExperimentConfig,
    data: SequenceSet,
    run_dir: str | Path,
    resume: bool = False,
    progress: bool = True,
    keep_checkpoints: int = 2,
) -> LearningState:
    """Learn ``config.train.networks`` networks on ``data``, checkpointing into ``run_dir``.

    ``run_dir`` receives ``config.json``, ``checkpoints/epoch_XXXXXXXX.npz`` every
    ``train.checkpoint_every`` epochs and at the end (the newest ``keep_checkpoints``
    are kept; 0 keeps all), and ``history.npz`` (development records at epoch 0 and
    at every checkpoint; each checkpoint carries its own record too, so a kill
    between the two files loses nothing). With ``resume``, learning continues from
    the newest usable checkpoint and reaches the same numbers as an uninterrupted
    run; `RESUMABLE_KEYS` may change on resume (recorded as ``changes`` in the
    checkpoints' and the history's metadata), nothing else.

    The run directory is locked ([`pvrnn.runlock`][pvrnn.runlock]) while learning runs. On
    SIGINT/SIGTERM the current chunk is finished, a checkpoint written and
    [`Interrupted`][pvrnn.errors.Interrupted] raised. Raises [`TrainingDiverged`][pvrnn.errors.TrainingDiverged]
    when the free energy or any array of the state stops being finite; every
    checkpoint written is finite.
    """
    run_dir = Path(run_dir)
    targets = np.swapaxes(data.targets, 0, 1)  # (T, S, D)
    D = targets.shape[2]
    if D != config.model.sensory_dim:
        raise ConfigError(
            f"model.sensory: the areas predict {config.model.sensory_dim} values per step, "
            f"but the data ({data.source}) has {D} columns"
        )
    config = _absolute_sources(config)
    if resume and not (run_dir / "config.json").is_file() and latest_checkpoint(run_dir) is None:
        # before the lock, which would create the directory
        raise CheckpointError(
            f"{run_dir}: nothing to resume (no config.json, no checkpoints/); a mistyped "
            "directory? Leave out resume=True (pvrnn train: --resume) to start a new run there"
        )
    with runlock.locked(run_dir, "pvrnn train"):
        return _train(config, data, targets, run_dir, resume, progress, keep_checkpoints)


def _train(
    config: ExperimentConfig,
    data: SequenceSet,
    targets: np.ndarray,
    run_dir: Path,
    resume: bool,
    progress: bool,
    keep_checkpoints: int,
) -> LearningState:
    from tqdm.auto import tqdm

    T, S, _ = targets.shape
    ck_dir = checkpoint_dir(run_dir)
    history_path = run_dir / "history.npz"
    config_path = run_dir / "config.json"
    removed = remove_temporaries([run_dir, ck_dir])  # we hold the lock: nobody else writes them
    if removed:
        _note(f"removed {len(removed)} temporary file(s) an interrupted write left in {run_dir}")
    fingerprint = data_fingerprint(data.targets, data.is_self)
    files = list_checkpoints(run_dir)
    if files and not resume:
        raise CheckpointError(
            f"{run_dir}: holds checkpoints already; resume with resume=True "
            "(pvrnn train: --resume) or choose another directory"
        )
    if resume and not files and not config_path.is_file():
        raise CheckpointError(
            f"{run_dir}: nothing to resume (no config.json, no checkpoints/); a mistyped "
            "directory? Leave out resume=True (pvrnn train: --resume) to start a new run there"
        )
    changes: list[dict] = []
    last_good: Path | None = None  # the newest checkpoint known to load: for the divergence message
    if files:
        state, saved, ck_meta, record, used, skipped = newest_usable_checkpoint(files)
        for problem in skipped:
            _note(f"{problem}; resuming from the older {used} (epoch {state.epoch}) instead")
        last_good = used
        diffs, new_changes = _resume_changes(saved, config, state.epoch)
        if diffs:
            raise CheckpointError(
                f"{used}: cannot resume with a different config: {'; '.join(diffs)} (on resume "
                f"only {', '.join(RESUMABLE_KEYS)} and test.* may change)"
            )
        if ck_meta.get("data") != fingerprint:
            what = [f"{c['key']} {c['old']!r} -> {c['new']!r}" for c in new_changes if c["key"].startswith("data.")]
            raise CheckpointError(
                f"{used}: was learned on other data (fingerprint {ck_meta.get('data')}, now "
                f"{fingerprint}{'; ' + ', '.join(what) if what else ''})"
            )
        if config.train.epochs < state.epoch:
            raise CheckpointError(
                f"{used}: the run is at epoch {state.epoch} already, but train.epochs = "
                f"{config.train.epochs} (the run's own: {saved.train.epochs}); give --epochs "
                f"{state.epoch} or more to continue it; nothing was changed"
            )
        earlier = ck_meta.get("changes", [])
        changes = (earlier if isinstance(earlier, list) else []) + new_changes
        for c in new_changes:
            _note(
                f"resuming at epoch {c['epoch']} with {c['key']} {c['old']!r} -> {c['new']!r} "
                "(recorded in the run's metadata)"
            )
        history = _reconcile_history(history_path, state, record, config, targets)
    else:
        if resume:  # config.json, but the run stopped before its first checkpoint
            try:
                saved = config_from_json(config_path.read_text(encoding="utf-8", errors="replace"), source=config_path)
            except ConfigError as err:
                raise CheckpointError(f"{err}; nothing to resume from") from None
            diffs, _ = _resume_changes(saved, config, 0)
            if diffs:
                raise CheckpointError(f"{config_path}: cannot resume with a different config: {'; '.join(diffs)}")
            _note(f"{run_dir}: no checkpoint yet (the run stopped before its first); starting from epoch 0")
        state = init_learning(config, T, S)
        history = History(np.zeros(0, int), {}, data.is_self)
        history = history.append(0, development(state, config, targets))
    source = Path(data.source).resolve() if Path(data.source).exists() else data.source
    meta = {
        "data": fingerprint,
        "data_source": str(source),
        "sequence_names": list(data.names),
        "is_self": data.is_self.astype(int).tolist(),
    }
    if changes:
        meta["changes"] = changes
    leaves = jax.tree_util.tree_leaves((state.weights, state.biases, state.posterior, state.opt_state))
    ensure_writable(ck_dir, int(1.1 * sum(x.size * x.dtype.itemsize for x in leaves)) + (1 << 16), "checkpoints")
    write_text(config_path, json.dumps(to_dict(config), indent=2, sort_keys=True))
    save_history(history_path, history, meta)  # epoch 0 (or the reconciled history) before any new checkpoint
    prune_checkpoints(run_dir, keep_checkpoints)  # a kill may have come between a checkpoint and its pruning

    def checkpoint(state: LearningState) -> Path:
        nonlocal history, last_good
        record = development(state, config, targets)
        path = checkpoint_path(run_dir, state.epoch)
        try:
            save_checkpoint(path, state, config, meta, record)  # carries its history record: one unit
            last_good = path
            history = history.append(state.epoch, record)
            save_history(history_path, history, meta)
        except OutputError as err:
            newest = latest_checkpoint(run_dir)
            raise OutputError(
                f"{err}; learning stopped at epoch {state.epoch}, newest checkpoint "
                f"{newest or 'none'}; make room and continue with resume=True (pvrnn train: --resume)"
            ) from None
        prune_checkpoints(run_dir, keep_checkpoints)
        return path

    tc = config.train
    chunk_fn = make_train_chunk(config, targets)
    F0 = np.asarray(history.values["free_energy"][0], np.float64).sum(-1)  # (N,) at epoch 0
    with _StopRequest() as stop:
        bar = tqdm(total=tc.epochs, initial=state.epoch, unit="epoch", disable=not progress, dynamic_ncols=True)
        try:
            while state.epoch < tc.epochs and stop.signum is None:
                next_ckpt = (state.epoch // tc.checkpoint_every + 1) * tc.checkpoint_every
                n = min(tc.chunk, next_ckpt - state.epoch, tc.epochs - state.epoch)
                new, (F, pe, kl) = train_epochs(state, chunk_fn, n)
                advice = (
                    f"last good checkpoint: {last_good}; resume from it (resume=True; pvrnn train: --resume) "
                    "with a lower train.learning_rate, or check the data"
                    if last_good
                    else "no checkpoint written yet; start again with a lower train.learning_rate or check the data"
                )
                if not np.all(np.isfinite(F)):
                    bad = [state.seeds[i] for i in np.nonzero(~np.isfinite(F).all(0))[0]]
                    raise TrainingDiverged(
                        f"free energy is not finite between epochs {state.epoch} and {new.epoch} "
                        f"for network seed(s) {bad}; {advice}"
                    )
                blown = np.nonzero((F > DIVERGENCE_FACTOR * F0).any(0))[0]
                if blown.size:
                    i = int(blown[0])
                    raise TrainingDiverged(
                        f"free energy rose above {DIVERGENCE_FACTOR:g} times its value at epoch 0 between epochs "
                        f"{state.epoch} and {new.epoch} for network seed(s) {[state.seeds[j] for j in blown]} "
                        f"({F0[i]:.4g} -> {F[:, i].max():.4g}): learning diverged; {advice}"
                    )
                leaf = _first_non_finite_leaf(new)
                if leaf is not None:
                    raise TrainingDiverged(
                        f"{_describe(leaf[0])} is not finite between epochs {state.epoch} and {new.epoch} "
                        f"for network seed(s) {leaf[1]} (the free energy still is); {advice}"
                    )
                state = new
                bar.update(n)
                bar.set_postfix_str(
                    f"F {F[-1].mean():.2f} (PE {pe[-1].mean():.2f} KL {kl[-1].mean():.2f}) | F per net "
                    + " ".join(f"{x:.1f}" for x in F[-1]),
                    refresh=False,
                )
                if state.epoch % tc.checkpoint_every == 0 or state.epoch == tc.epochs or stop.signum is not None:
                    checkpoint(state)
                    if progress:
                        bar.write(
                            f"epoch {state.epoch}: F per network "
                            + " ".join(f"{x:.2f}" for x in F[-1])
                            + " | PE "
                            + " ".join(f"{x:.2f}" for x in pe[-1])
                        )
        finally:
            bar.close()
        if latest_checkpoint(run_dir) is None or (
            stop.signum is not None and not checkpoint_path(run_dir, state.epoch).is_file()
        ):
            checkpoint(state)  # epochs = 0 still leaves a usable run; a stop before any chunk keeps its epoch
    if stop.signum is not None:
        raise Interrupted(
            f"stopped by {signal.Signals(stop.signum).name} at epoch {state.epoch} of {tc.epochs}: "
            f"checkpoint {checkpoint_path(run_dir, state.epoch)} written; continue with the same "
            "pvrnn train command plus --resume (pvrnn reproduce: the same command again)",
            stop.signum,
        )
    return state

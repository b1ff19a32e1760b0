"""The learning run of a run directory: the driver around the compiled step of [`pvrnn.learning`][pvrnn.learning].

[`train`][pvrnn.training.train] learns an ensemble into a run directory
([docs/reliability.md#run-directories](../reliability.md#run-directories)): it starts or
resumes the run, advances it chunk by chunk with
[`pvrnn.learning.train_epochs`][pvrnn.learning.train_epochs], stops on divergence, writes
checkpoints and the learning history ([`pvrnn.checkpoint`][pvrnn.checkpoint],
[`pvrnn.history`][pvrnn.history]) and, on SIGINT, SIGTERM or SIGHUP, finishes the chunk in
flight and writes a checkpoint before raising [`Interrupted`][pvrnn.errors.Interrupted].
The numbers are those of the compiled step alone: a resumed run ends bit for bit where
an uninterrupted run ends.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
from dataclasses import dataclass, field, replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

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
from .config import ExperimentConfig, config_from_json, to_dict
from .data import SequenceSet
from .ensemble import LearningState, init_learning
from .errors import CheckpointError, ConfigError, Interrupted, OutputError, TrainingDiverged
from .files import ensure_writable, remove_temporaries, write_text
from .history import History, development, load_history, save_history
from .learning import make_train_chunk, train_epochs

__all__ = ["RESUMABLE_KEYS", "DIVERGENCE_FACTOR", "STOP_SIGNALS", "train"]

RESUMABLE_KEYS = ("train.learning_rate", "train.epochs", "train.checkpoint_every", "train.chunk")
"""What a resumed run may change: these alter how learning goes on from the
checkpoint, not what its numbers mean. Everything else (model, data, seeds,
networks, Adam's betas and eps) must match the checkpoint; test.* is not used here."""

DIVERGENCE_FACTOR = 1000.0
"""Learning has diverged when a network's free energy exceeds this multiple of its
value at epoch 0 (F >= 0, and learning lowers it): F and every array may still be
finite (F ~ 1e17 at a learning rate of 1), but the state is useless and its
Adam moments overflow within epochs."""

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
"""The signals that stop learning after the chunk in flight, with a checkpoint:
Ctrl-C, ``kill``, and a closed terminal or SSH session."""


def _note(message: str) -> None:
    """Something the user must know although nothing failed (always shown, on stderr)."""
    print(f"note: {message}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------- signals


class _StopRequest:
    """A stop signal ([`STOP_SIGNALS`][pvrnn.training.STOP_SIGNALS]) while learning: finish the chunk, write a
    checkpoint, then stop.

    A second signal stops at once (every file is written atomically, so the newest
    checkpoint stays intact). Only the main thread can install signal handlers; in
    another thread the defaults stay.
    """

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict = {}

    def __enter__(self) -> _StopRequest:
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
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


# ---------------------------------------------------------------- starting


def _absolute_sources(config: ExperimentConfig) -> ExperimentConfig:
    """The config with its data directories as absolute paths, so that the run's files
    still find the data from another working directory."""
    d = config.data
    source = d.source if d.source == "synthetic" else str(Path(d.source).resolve())
    test = str(Path(d.test_source).resolve()) if d.test_source else ""
    if (source, test) == (d.source, d.test_source):
        return config
    return replace(config, data=replace(d, source=source, test_source=test))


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


@dataclass
class _Start:
    """Where a run starts: its state, history so far, recorded changes, and the newest checkpoint known to load."""

    state: LearningState
    history: History
    changes: list[dict] = field(default_factory=list)
    last_good: Path | None = None


def _check_resumable(
    used: Path, saved: ExperimentConfig, ck_meta: dict, config: ExperimentConfig, epoch: int, fingerprint: str
) -> list[dict]:
    """The changes a resume from checkpoint ``used`` (at ``epoch``) makes; raises when it may not resume."""
    diffs, changes = _resume_changes(saved, config, epoch)
    if diffs:
        raise CheckpointError(
            f"{used}: cannot resume with a different config: {'; '.join(diffs)} (on resume "
            f"only {', '.join(RESUMABLE_KEYS)} and test.* may change)"
        )
    if ck_meta.get("data") != fingerprint:
        what = [f"{c['key']} {c['old']!r} -> {c['new']!r}" for c in changes if c["key"].startswith("data.")]
        raise CheckpointError(
            f"{used}: was learned on other data (fingerprint {ck_meta.get('data')}, now "
            f"{fingerprint}{'; ' + ', '.join(what) if what else ''})"
        )
    if config.train.epochs < epoch:
        raise CheckpointError(
            f"{used}: the run is at epoch {epoch} already, but train.epochs = "
            f"{config.train.epochs} (the run's own: {saved.train.epochs}); give --epochs "
            f"{epoch} or more to continue it; nothing was changed"
        )
    return changes


def _resume_from(
    files: list[Path], config: ExperimentConfig, targets: np.ndarray, fingerprint: str, history_path: Path
) -> _Start:
    """Resume from the newest usable of the checkpoints ``files``."""
    state, saved, ck_meta, record, used, skipped = newest_usable_checkpoint(files)
    for problem in skipped:
        _note(f"{problem}; resuming from the older {used} (epoch {state.epoch}) instead")
    new_changes = _check_resumable(used, saved, ck_meta, config, state.epoch, fingerprint)
    earlier = ck_meta.get("changes", [])
    for c in new_changes:
        _note(
            f"resuming at epoch {c['epoch']} with {c['key']} {c['old']!r} -> {c['new']!r} "
            "(recorded in the run's metadata)"
        )
    history = _reconcile_history(history_path, state, record, config, targets)
    return _Start(state, history, (earlier if isinstance(earlier, list) else []) + new_changes, used)


def _start_fresh(
    config: ExperimentConfig, data: SequenceSet, targets: np.ndarray, run_dir: Path, resume: bool
) -> _Start:
    """Epoch 0; on ``resume``, of a run whose config.json was written but no checkpoint yet."""
    config_path = run_dir / "config.json"
    if resume:
        try:
            saved = config_from_json(config_path.read_text(encoding="utf-8", errors="replace"), source=config_path)
        except ConfigError as err:
            raise CheckpointError(f"{err}; nothing to resume from") from None
        diffs, _ = _resume_changes(saved, config, 0)
        if diffs:
            raise CheckpointError(f"{config_path}: cannot resume with a different config: {'; '.join(diffs)}")
        _note(f"{run_dir}: no checkpoint yet (the run stopped before its first); starting from epoch 0")
    T, S, _ = targets.shape
    state = init_learning(config, T, S)
    history = History(np.zeros(0, int), {}, data.is_self)
    return _Start(state, history.append(0, development(state, config, targets)))


def _start(
    config: ExperimentConfig, data: SequenceSet, targets: np.ndarray, run_dir: Path, resume: bool, fingerprint: str
) -> _Start:
    """The run's starting point, after clearing what an interrupted write left (we hold the lock)."""
    removed = remove_temporaries([run_dir, checkpoint_dir(run_dir)])  # nobody else writes them
    if removed:
        _note(f"removed {len(removed)} temporary file(s) an interrupted write left in {run_dir}")
    files = list_checkpoints(run_dir)
    if files and not resume:
        raise CheckpointError(
            f"{run_dir}: holds checkpoints already; resume with resume=True "
            "(pvrnn train: --resume) or choose another directory"
        )
    if files:
        return _resume_from(files, config, targets, fingerprint, run_dir / "history.npz")
    return _start_fresh(config, data, targets, run_dir, resume)


# ---------------------------------------------------------------- the run's files


@dataclass
class _Run:
    """A run being learned: where its files go and what each checkpoint carries."""

    config: ExperimentConfig
    targets: np.ndarray  # (T, S, D)
    run_dir: Path
    meta: dict  # the metadata of every checkpoint and of history.npz
    history: History
    last_good: Path | None  # the newest checkpoint known to load: for the divergence message
    keep_checkpoints: int

    @property
    def history_path(self) -> Path:
        return self.run_dir / "history.npz"

    def open(self, state: LearningState) -> None:
        """Check the room, then write config.json and the history before any new checkpoint."""
        leaves = jax.tree_util.tree_leaves((state.weights, state.biases, state.posterior, state.opt_state))
        room = int(1.1 * sum(x.size * x.dtype.itemsize for x in leaves)) + (1 << 16)
        ensure_writable(checkpoint_dir(self.run_dir), room, "checkpoints")
        write_text(self.run_dir / "config.json", json.dumps(to_dict(self.config), indent=2, sort_keys=True))
        save_history(self.history_path, self.history, self.meta)  # epoch 0, or the reconciled history
        prune_checkpoints(self.run_dir, self.keep_checkpoints)  # a kill may have come before a pruning

    def checkpoint(self, state: LearningState) -> Path:
        """Write the checkpoint of ``state`` (with its history record), then the history."""
        record = development(state, self.config, self.targets)
        path = checkpoint_path(self.run_dir, state.epoch)
        try:
            save_checkpoint(path, state, self.config, self.meta, record)  # carries its history record: one unit
            self.last_good = path
            self.history = self.history.append(state.epoch, record)
            save_history(self.history_path, self.history, self.meta)
        except OutputError as err:
            newest = latest_checkpoint(self.run_dir)
            raise OutputError(
                f"{err}; learning stopped at epoch {state.epoch}, newest checkpoint "
                f"{newest or 'none'}; make room and continue with resume=True (pvrnn train: --resume)"
            ) from None
        prune_checkpoints(self.run_dir, self.keep_checkpoints)
        return path


def _run_meta(data: SequenceSet, fingerprint: str, changes: list[dict]) -> dict:
    """What every checkpoint and the history record about the data (and the changes made on resume)."""
    source = Path(data.source).resolve() if Path(data.source).exists() else data.source
    meta = {
        "data": fingerprint,
        "data_source": str(source),
        "sequence_names": list(data.names),
        "is_self": data.is_self.astype(int).tolist(),
    }
    if changes:
        meta["changes"] = changes
    return meta


# ---------------------------------------------------------------- divergence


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


def _check_divergence(
    state: LearningState, new: LearningState, F: np.ndarray, F0: np.ndarray, last_good: Path | None
) -> None:
    """Raise [`TrainingDiverged`][pvrnn.errors.TrainingDiverged] when the chunk from ``state`` to ``new`` diverged.

    ``F``: (epochs, N) free energies of the chunk; ``F0``: (N,) at epoch 0.
    """
    advice = (
        f"last good checkpoint: {last_good}; resume from it (resume=True; pvrnn train: --resume) "
        "with a lower train.learning_rate, or check the data"
        if last_good
        else "no checkpoint written yet; start again with a lower train.learning_rate or check the data"
    )
    between = f"between epochs {state.epoch} and {new.epoch}"
    if not np.all(np.isfinite(F)):
        bad = [state.seeds[i] for i in np.nonzero(~np.isfinite(F).all(0))[0]]
        raise TrainingDiverged(f"free energy is not finite {between} for network seed(s) {bad}; {advice}")
    blown = np.nonzero((F > DIVERGENCE_FACTOR * F0).any(0))[0]
    if blown.size:
        i = int(blown[0])
        raise TrainingDiverged(
            f"free energy rose above {DIVERGENCE_FACTOR:g} times its value at epoch 0 {between} for network "
            f"seed(s) {[state.seeds[j] for j in blown]} ({F0[i]:.4g} -> {F[:, i].max():.4g}): learning "
            f"diverged; {advice}"
        )
    leaf = _first_non_finite_leaf(new)
    if leaf is not None:
        raise TrainingDiverged(
            f"{_describe(leaf[0])} is not finite {between} for network seed(s) {leaf[1]} "
            f"(the free energy still is); {advice}"
        )


# ---------------------------------------------------------------- learning


def _chunk_size(epoch: int, config: ExperimentConfig) -> int:
    """Epochs of the next chunk: at most ``train.chunk``, ending at the next checkpoint or the end."""
    tc = config.train
    next_ckpt = (epoch // tc.checkpoint_every + 1) * tc.checkpoint_every
    return min(tc.chunk, next_ckpt - epoch, tc.epochs - epoch)


def _per_network(label: str, values: np.ndarray) -> str:
    return f"{label} " + " ".join(f"{x:.2f}" for x in values)


def _learn(run: _Run, state: LearningState, stop: _StopRequest, progress: bool) -> LearningState:
    """Advance chunk by chunk to ``train.epochs`` or a stop request; checkpoint as configured."""
    from tqdm.auto import tqdm

    tc = run.config.train
    chunk_fn = make_train_chunk(run.config, run.targets)
    F0 = np.asarray(run.history.values["free_energy"][0], np.float64).sum(-1)  # (N,) at epoch 0
    bar = tqdm(total=tc.epochs, initial=state.epoch, unit="epoch", disable=not progress, dynamic_ncols=True)
    try:
        while state.epoch < tc.epochs and stop.signum is None:
            n = _chunk_size(state.epoch, run.config)
            new, (F, pe, kl) = train_epochs(state, chunk_fn, n)
            _check_divergence(state, new, F, F0, run.last_good)
            state = new
            bar.update(n)
            bar.set_postfix_str(
                f"F {F[-1].mean():.2f} (PE {pe[-1].mean():.2f} KL {kl[-1].mean():.2f}) | F per net "
                + " ".join(f"{x:.1f}" for x in F[-1]),
                refresh=False,
            )
            if state.epoch % tc.checkpoint_every == 0 or state.epoch == tc.epochs or stop.signum is not None:
                run.checkpoint(state)
                if progress:
                    fs, pes = _per_network("F per network", F[-1]), _per_network("PE", pe[-1])
                    bar.write(f"epoch {state.epoch}: {fs} | {pes}")
    finally:
        bar.close()
    if latest_checkpoint(run.run_dir) is None or (
        stop.signum is not None and not checkpoint_path(run.run_dir, state.epoch).is_file()
    ):
        run.checkpoint(state)  # epochs = 0 still leaves a usable run; a stop before any chunk keeps its epoch
    return state


def _stopped(signum: int, state: LearningState, run: _Run) -> Interrupted:
    """The error that ends a run stopped by signal ``signum`` (its checkpoint written)."""
    return Interrupted(
        f"stopped by {signal.Signals(signum).name} at epoch {state.epoch} of {run.config.train.epochs}: "
        f"checkpoint {checkpoint_path(run.run_dir, state.epoch)} written; continue with the same "
        "pvrnn train command plus --resume (pvrnn reproduce: the same command again)",
        signum,
    )


def _targets(config: ExperimentConfig, data: SequenceSet) -> np.ndarray:
    """The sequences as (T, S, D), checked against the model's sensory dimensions."""
    targets = np.swapaxes(data.targets, 0, 1)
    if targets.shape[2] != config.model.sensory_dim:
        raise ConfigError(
            f"model.sensory: the areas predict {config.model.sensory_dim} values per step, "
            f"but the data ({data.source}) has {targets.shape[2]} columns"
        )
    return targets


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
    run; [`RESUMABLE_KEYS`][pvrnn.training.RESUMABLE_KEYS] may change on resume (recorded as ``changes`` in the
    checkpoints' and the history's metadata), nothing else.

    The run directory is locked ([`pvrnn.runlock`][pvrnn.runlock]) while learning runs. On a
    signal of [`STOP_SIGNALS`][pvrnn.training.STOP_SIGNALS] the current chunk is finished, a checkpoint
    written and [`Interrupted`][pvrnn.errors.Interrupted] raised. Raises
    [`TrainingDiverged`][pvrnn.errors.TrainingDiverged] when the free energy or any array of the state stops
    being finite; every checkpoint written is finite.

    Args:
      config: the experiment; its ``train`` and ``model`` sections decide the learning
        (``data`` and ``environment`` are recorded in ``config.json``).
      data: the training set: (S, T, D) targets and their (S,) contexts.
      run_dir: the run directory (created if missing).
      resume: continue the run in ``run_dir`` from its newest usable checkpoint (an error
        when it holds nothing to resume); False starts a new run, refused where ``run_dir``
        holds checkpoints already.
      progress: show a progress bar of the epochs.
      keep_checkpoints: how many of the newest checkpoints to keep; 0 keeps all.
    """
    run_dir = Path(run_dir)
    targets = _targets(config, data)
    config = _absolute_sources(config)
    if resume and not (run_dir / "config.json").is_file() and latest_checkpoint(run_dir) is None:
        # before the lock, which would create the directory
        raise CheckpointError(
            f"{run_dir}: nothing to resume (no config.json, no checkpoints/); a mistyped "
            "directory? Leave out resume=True (pvrnn train: --resume) to start a new run there"
        )
    with runlock.locked(run_dir, "pvrnn train"), _StopRequest() as stop:
        fingerprint = data_fingerprint(data.targets, data.is_self)
        start = _start(config, data, targets, run_dir, resume, fingerprint)
        meta = _run_meta(data, fingerprint, start.changes)
        run = _Run(config, targets, run_dir, meta, start.history, start.last_good, keep_checkpoints)
        run.open(start.state)
        state = _learn(run, start.state, stop, progress)
    if stop.signum is not None:
        raise _stopped(stop.signum, state, run)
    return state

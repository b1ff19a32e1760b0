"""The checkpoint format: a learning state on disk, and the checkpoints of a run directory.

A checkpoint is an ``.npz`` file of [`pvrnn.files.save_arrays`][pvrnn.files.save_arrays] (written
atomically, read without pickle). Its arrays are the state's pytrees flattened
under the prefixes ``weights``, ``biases``, ``posterior`` and ``opt_state``, the
root PRNG ``keys``, and, since learning writes the two as one unit, the
learning-history record of its epoch under ``history.`` (`HISTORY_PREFIX`).
Its metadata (JSON) holds ``format`` = `FORMAT`, ``version`` =
`VERSION`, ``epoch``, ``seeds``, ``config`` (the whole experiment config),
``history_record`` when the record is present, and what learning adds (``data``:
the data fingerprint, ``data_source``, ``sequence_names``, ``is_self``,
``changes`` on resume).

A run directory keeps its checkpoints as ``checkpoints/epoch_XXXXXXXX.npz``
([`checkpoint_path`][pvrnn.checkpoint.checkpoint_path]); the newest is the one to resume from or test.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .config import ExperimentConfig, config_from_json, to_dict
from .ensemble import LearningState, state_shapes
from .errors import CheckpointError, ConfigError, TrainingDiverged
from .files import array_digest, first_non_finite, flatten, load_arrays, save_arrays, unflatten

__all__ = [
    "FORMAT",
    "VERSION",
    "HISTORY_PREFIX",
    "data_fingerprint",
    "checkpoint_arrays",
    "save_checkpoint",
    "load_checkpoint",
    "load_checkpoint_record",
    "newest_usable_checkpoint",
    "checkpoint_dir",
    "checkpoint_path",
    "list_checkpoints",
    "latest_checkpoint",
    "prune_checkpoints",
    "config_differences",
    "check_run_config",
]

#: ``meta["format"]`` of every checkpoint.
FORMAT = "pvrnn-checkpoint"
#: ``meta["version"]`` of the checkpoints written now (every version so far: 1).
VERSION = 1
#: Prefix of the learning-history record a checkpoint carries (the record at its epoch),
#: so that a checkpoint and its history record are written as one file.
HISTORY_PREFIX = "history."


def data_fingerprint(targets: np.ndarray, is_self: np.ndarray) -> str:
    """The digest of the training data a checkpoint was learned on (``meta["data"]``).

    ``targets`` (S, T, D) as float32, then ``is_self`` (S,) as bool, so the data read
    from text files with other spellings of the same numbers gives the same digest.

    Args:
      targets: (S, T, D) the training sequences.
      is_self: (S,) bool, which sequences are self-produced.
    """
    return array_digest(np.asarray(targets, np.float32), np.asarray(is_self, bool))


def checkpoint_arrays(state: LearningState) -> dict[str, np.ndarray]:
    """The named arrays of a learning state, as a checkpoint stores them.

    Args:
      state: a [`LearningState`][pvrnn.ensemble.LearningState] (leading axis N).
    """
    out = {}
    out.update(flatten(state.weights, "weights"))
    out.update(flatten(state.biases, "biases"))
    out.update(flatten(state.posterior, "posterior"))
    out.update(flatten(state.opt_state, "opt_state"))
    typed_keys = jnp.issubdtype(state.keys.dtype, jax.dtypes.prng_key)
    out["keys"] = np.asarray(jax.random.key_data(state.keys)) if typed_keys else np.asarray(state.keys)
    return out


def save_checkpoint(
    path: str | Path,
    state: LearningState,
    config: ExperimentConfig,
    extra: dict | None = None,
    record: dict[str, np.ndarray] | None = None,
) -> Path:
    """Write a learning state atomically (``.npz``, no pickle) with its config.

    Refuses ([`TrainingDiverged`][pvrnn.errors.TrainingDiverged]) to write a state with any non-finite array.

    Args:
      path: the checkpoint file to write.
      state: the [`LearningState`][pvrnn.ensemble.LearningState] (leading axis N).
      config: the run's config, stored in the metadata.
      extra: more metadata (learning's data fingerprint, sequence names, ...).
      record: the learning-history record at this epoch, stored in the same file.
    """
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "epoch": state.epoch,
        "seeds": list(state.seeds),
        "config": to_dict(config),
    }
    meta.update(extra or {})
    arrays = checkpoint_arrays(state)
    bad = first_non_finite(arrays)
    if bad is not None:
        raise TrainingDiverged(
            f"{path}: not written: {bad[0]} holds {bad[1]} non-finite value(s) (network(s) "
            f"of seed {[state.seeds[i] for i in bad[2]]}) at epoch {state.epoch}"
        )
    if record is not None:
        arrays.update({HISTORY_PREFIX + k: np.asarray(v) for k, v in record.items()})
        meta["history_record"] = True
    return save_arrays(path, arrays, meta)


def _checked_meta(path: Path, meta: dict) -> tuple[int, tuple[int, ...], dict]:
    """Epoch, seeds and config of a checkpoint's metadata, with one line for what is wrong."""
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a pvrnn checkpoint (metadata format {meta.get('format')!r})")
    missing = [k for k in ("epoch", "seeds", "config") if k not in meta]
    if missing:
        raise CheckpointError(f"{path}: the metadata lack {', '.join(missing)}; the file was edited or damaged")
    epoch, seeds = meta["epoch"], meta["seeds"]
    if not isinstance(epoch, int) or isinstance(epoch, bool) or epoch < 0:
        raise CheckpointError(f"{path}: metadata epoch is {epoch!r}, expected an integer >= 0")
    if (
        not isinstance(seeds, list)
        or not seeds
        or not all(isinstance(x, int) and not isinstance(x, bool) for x in seeds)
    ):
        raise CheckpointError(f"{path}: metadata seeds is {seeds!r}, expected a non-empty list of integers")
    if not isinstance(meta["config"], dict):
        raise CheckpointError(f"{path}: metadata config is a {type(meta['config']).__name__}, expected an object")
    return epoch, tuple(seeds), meta["config"]


def _read_checkpoint(path: Path) -> tuple[dict[str, np.ndarray], dict, int, tuple[int, ...], ExperimentConfig]:
    """(arrays, meta, epoch, seeds, the checkpoint's own config), every part checked."""
    arrays, meta = load_arrays(path)
    epoch, seeds, cfg = _checked_meta(path, meta)
    try:
        saved = config_from_json(json.dumps(cfg), source=f"{path} (metadata config)")
    except ConfigError as err:
        raise CheckpointError(str(err)) from None
    bad = first_non_finite(arrays)
    if bad is not None:
        nets = ", ".join(str(seeds[i]) if i < len(seeds) else str(i) for i in bad[2])
        raise CheckpointError(
            f"{path}: array {bad[0]} holds {bad[1]} non-finite value(s) (network(s) of seed "
            f"{nets}); the checkpoint is not usable"
        )
    return arrays, meta, epoch, seeds, saved


def _with_alternative(path: Path, err: CheckpointError) -> CheckpointError:
    """``err``, plus the newest other checkpoint of the same run that loads, if any."""
    if path.parent.name != "checkpoints":
        return err
    for other in reversed(sorted(path.parent.glob("epoch_*.npz"))):
        if other == path:
            continue
        try:
            _read_checkpoint(other)
        except CheckpointError:
            continue
        return CheckpointError(
            f"{err}; the checkpoint {other} is intact: use it instead (pvrnn train --resume falls back to it by itself)"
        )
    return err


def load_checkpoint(
    path: str | Path, config: ExperimentConfig | None = None
) -> tuple[LearningState, ExperimentConfig, dict]:
    """Read a checkpoint file (or the latest checkpoint of a run directory).

    With ``config`` given, its model must match the checkpoint's architecture (sizes,
    areas); otherwise the checkpoint's own config is used. Returns (state, config, meta).
    A damaged checkpoint, one with hand-edited metadata or with any NaN/inf array is
    refused with one line (naming an intact older checkpoint of the run, if any).

    Args:
      path: a checkpoint file or a run directory.
      config: a config to check the checkpoint against and use; default the checkpoint's own.
    """
    state, config, meta, _ = load_checkpoint_record(path, config)
    return state, config, meta


def load_checkpoint_record(
    path: str | Path, config: ExperimentConfig | None = None, suggest: bool = True
) -> tuple[LearningState, ExperimentConfig, dict, dict[str, np.ndarray]]:
    """[`load_checkpoint`][pvrnn.checkpoint.load_checkpoint] plus the history record the checkpoint carries (``{}`` in
    checkpoints without one). ``suggest``: name an intact older checkpoint in the error.

    Args:
      path: a checkpoint file or a run directory.
      config: a config to check the checkpoint against; default the checkpoint's own.
      suggest: name an intact older checkpoint in the error.
    """
    path = Path(path)
    if path.is_dir():
        found = latest_checkpoint(path)
        if found is None:
            raise CheckpointError(
                f"{path}: no checkpoints (checkpoints/epoch_*.npz) in this directory; "
                f"learn first (experiment.learn(config, {str(path)!r}); pvrnn train --out {path})"
            )
        path = found
    try:
        arrays, meta, epoch, seeds, saved = _read_checkpoint(path)
    except CheckpointError as err:
        raise (_with_alternative(path, err) if suggest else err) from None
    if config is not None and _architecture(config) != _architecture(saved):
        diffs = config_differences(_architecture(saved), _architecture(config), "model")
        raise CheckpointError(f"{path}: the checkpoint's architecture does not match the config: {'; '.join(diffs)}")
    config = config or saved
    N = len(seeds)
    if "posterior.areas[0]" not in arrays:
        raise CheckpointError(f"{path}: no adaptive variables in the file")
    T, S = arrays["posterior.areas[0]"].shape[1:3]
    if "keys" not in arrays or arrays["keys"].shape[0] != N:
        raise CheckpointError(f"{path}: no PRNG keys for the {N} network(s) the metadata name")
    template = jax.eval_shape(lambda: state_shapes(config, T, S, N))
    weights, biases, posterior, opt_state = (
        unflatten(t, arrays, prefix, str(path))
        for t, prefix in zip(template, ("weights", "biases", "posterior", "opt_state"))
    )
    to_jnp = lambda t: jax.tree_util.tree_map(jnp.asarray, t)
    state = LearningState(
        to_jnp(weights), to_jnp(biases), to_jnp(posterior), to_jnp(opt_state), jnp.asarray(arrays["keys"]), seeds, epoch
    )
    record = {k[len(HISTORY_PREFIX) :]: v for k, v in arrays.items() if k.startswith(HISTORY_PREFIX)}
    return state, config, meta, record


def check_run_config(run_dir: str | Path, config: ExperimentConfig, source: str | Path) -> None:
    """Refuse a run's config (read from ``source``, e.g. its config.json) whose model is not the one
    its newest checkpoint was learned with, so that nothing reports sizes the networks do not have.

    Reads only the checkpoint's metadata; a run without checkpoints passes. Raises
    [`CheckpointError`][pvrnn.errors.CheckpointError] naming ``source`` and the fields that differ.

    Args:
      run_dir: the run directory whose newest checkpoint is compared.
      config: the config read from ``source``.
      source: where ``config`` came from, for the message.
    """
    newest = latest_checkpoint(run_dir)
    if newest is None:
        return
    _, meta = load_arrays(newest)
    saved = meta.get("config", {}).get("model") if isinstance(meta.get("config"), dict) else None
    if saved is None:
        return  # a damaged checkpoint is named by whatever loads it
    diffs = config_differences(saved, to_dict(config.model), "model")
    if diffs:
        raise CheckpointError(
            f"{source}: describes another architecture than the networks of {newest}: {'; '.join(diffs)}; "
            "the file was edited: put the run's own config.json back"
        )


def newest_usable_checkpoint(
    files: list[Path],
) -> tuple[LearningState, ExperimentConfig, dict, dict[str, np.ndarray], Path, list[str]]:
    """The newest of ``files`` (sorted oldest first) that loads.

    Args:
      files: checkpoint files, oldest first (as [`list_checkpoints`][pvrnn.checkpoint.list_checkpoints] gives them).
    Returns (state, its config, meta, history record, path, the errors of the damaged
    newer files skipped). Raises [`CheckpointError`][pvrnn.errors.CheckpointError] listing every error when none loads.
    """
    problems = []
    for path in reversed(files):
        try:
            state, saved, meta, record = load_checkpoint_record(path, suggest=False)
        except CheckpointError as err:
            problems.append(str(err))
            continue
        return state, saved, meta, record, path, problems
    raise CheckpointError(f"{files[-1].parent}: no usable checkpoint to resume from: " + " | ".join(problems))


#: ModelConfig fields that say how the model is computed, not what it is.
_COMPUTATION_KEYS = ("recurrence", "noise")


def _architecture(config: ExperimentConfig) -> dict:
    return {k: v for k, v in to_dict(config.model).items() if k not in _COMPUTATION_KEYS}


def config_differences(a: dict, b: dict, where: str) -> list[str]:
    """Every leaf where the config dicts ``a`` (the checkpoint's) and ``b`` (the config) differ,
    as ``"<where>.<key>: checkpoint <a>, config <b>"``.

    Args:
      a: the checkpoint's config, as a dict.
      b: the config it is compared with, as a dict.
      where: the key path of these dicts, put before every difference (e.g. ``"model"``).
    """
    out = []
    for k in sorted(set(a) | set(b)):
        if a.get(k) != b.get(k):
            if isinstance(a.get(k), dict) and isinstance(b.get(k), dict):
                out += config_differences(a[k], b[k], f"{where}.{k}")
            else:
                out.append(f"{where}.{k}: checkpoint {a.get(k)!r}, config {b.get(k)!r}")
    return out


# ------------------------------------------------------------------ a run's checkpoints


def checkpoint_dir(run_dir: str | Path) -> Path:
    """Where a run directory keeps its checkpoints.

    Args:
      run_dir: the run directory.
    """
    return Path(run_dir) / "checkpoints"


def checkpoint_path(run_dir: str | Path, epoch: int) -> Path:
    """The checkpoint of ``epoch`` in a run directory (``checkpoints/epoch_XXXXXXXX.npz``).

    Args:
      run_dir: the run directory.
      epoch: the epoch the checkpoint is of.
    """
    return checkpoint_dir(run_dir) / f"epoch_{epoch:08d}.npz"


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """A run directory's checkpoint files, oldest first (the zero-padded names sort by epoch).

    Args:
      run_dir: the run directory.
    """
    return sorted(checkpoint_dir(run_dir).glob("epoch_*.npz"))


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    """A run directory's newest checkpoint file, or None.

    Args:
      run_dir: the run directory.
    """
    files = list_checkpoints(run_dir)
    return files[-1] if files else None


def prune_checkpoints(run_dir: str | Path, keep: int) -> list[Path]:
    """Delete all but the newest ``keep`` checkpoints (``keep`` <= 0 keeps all); returns the deleted.

    Args:
      run_dir: the run directory.
      keep: how many of the newest to keep; <= 0 keeps all.
    """
    if keep <= 0:
        return []
    old = list_checkpoints(run_dir)[:-keep]
    for f in old:
        f.unlink(missing_ok=True)
    return old

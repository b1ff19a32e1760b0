"""The experiment's stages as plain functions: data, learning, test phase.

These are what the ``pvrnn`` command runs, usable as they are from a notebook::

    from pvrnn import experiment, load_config
    config = load_config(overrides=["train.epochs=1000", "train.networks=3"])
    state = experiment.learn(config, "runs/demo")
    results, config, meta = experiment.test_phase("runs/demo", out="runs/demo/test_results.npz")
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from .checkpoint import latest_checkpoint, load_checkpoint
from .closed_loop import TestResults, run_trials
from .config import ExperimentConfig, TestConfig, choices, to_dict
from .data import SequenceSet, load_data
from .ensemble import LearningState
from .environment import Environment, environment_kind
from .errors import CheckpointError, ConfigError
from .files import array_digest, file_digest
from .results import save_results
from .training import train

__all__ = [
    "experiment_data",
    "test_columns",
    "build_environment",
    "learn",
    "EXECUTIVE_KL_WEIGHTINGS",
    "executive_kl_label",
    "executive_kl_variants",
    "variant_results_path",
    "test_phase",
]


def test_columns(config: ExperimentConfig) -> slice:
    """The columns of a data row that are the environment's test trajectories (the arm: the object's).

    Args:
      config: the experiment's config (its model and environment).
    """
    kind = environment_kind(config.environment.kind)
    return slice(None) if kind.test_columns is None else kind.test_columns(config.environment, config.model)


def experiment_data(config: ExperimentConfig) -> tuple[SequenceSet, np.ndarray | None]:
    """Training sequences and test trajectories of a config (synthetic ones are its environment's).

    Args:
      config: the experiment's config (its ``data`` section).
    """
    return load_data(config.data, config.model.sensory_dim, test_columns(config), config.environment)


def build_environment(config: ExperimentConfig, trajectories: np.ndarray) -> Environment:
    """The test phase's environment that ``config.environment`` names, for ``config.test``,
    on the test trajectories (K, T, C) ([`pvrnn.environment`][pvrnn.environment]'s registry).

    Args:
      config: the experiment's config (``environment``, ``test`` and ``model``).
      trajectories: (K, T, C) the test trajectories.
    """
    kind = environment_kind(config.environment.kind)
    if not isinstance(config.environment, kind.config):
        raise ConfigError(
            f"environment: kind {config.environment.kind!r} takes a {kind.config.__name__}, "
            f"got a {type(config.environment).__name__}"
        )
    return kind.build(config.environment, config.test, config.model, trajectories)


def learn(
    config: ExperimentConfig,
    run_dir: str | Path,
    resume: bool = False,
    progress: bool = True,
    keep_checkpoints: int = 2,
    data: SequenceSet | None = None,
) -> LearningState:
    """Learn the networks of ``config`` on its data into ``run_dir``
    (see [`pvrnn.training.train`][pvrnn.training.train]).

    Args:
      config: the experiment's config.
      run_dir: the run directory (created; holds the checkpoints and the history).
      resume: continue from the run directory's newest checkpoint instead of refusing a used directory.
      progress: show a progress bar.
      keep_checkpoints: how many of the newest checkpoints to keep (<= 0: all).
      data: the training sequences of ``config`` when already read
        (``experiment_data(config)[0]``); read here when None.
    """
    if data is None:
        data, _ = experiment_data(config)
    return train(config, data, run_dir, resume=resume, progress=progress, keep_checkpoints=keep_checkpoints)


#: The executive-KL weightings of the test phase, as labels of results files.
EXECUTIVE_KL_WEIGHTINGS = (*choices(TestConfig, "executive_kl"), "published")


def executive_kl_label(test: TestConfig) -> str:
    """The weighting a test config uses: ``"published"`` under the published quirks
    (steps 0, 2, 4, 6, 8 of the first window, every step later), else ``test.executive_kl``.

    Args:
      test: the test section.
    """
    return "published" if test.published_quirks else test.executive_kl


def executive_kl_variants(test: TestConfig) -> dict[str, TestConfig]:
    """The test configs that compare executive-KL weightings with ``test``, less ``test``'s
    own: ``once`` and ``every_step`` (without the published quirks, all else equal) and
    ``published`` (the published code's test phase: ``published_quirks``, which also
    restarts the PID from angle 0 and takes the lower median of the start posterior).

    Args:
      test: the test section compared with.
    """
    own = executive_kl_label(test)
    # w is one of the field's Literal values (read from the annotation at run time, so typed str)
    variants = {
        w: dataclasses.replace(test, executive_kl=w, published_quirks=False)  # type: ignore[arg-type]
        for w in choices(TestConfig, "executive_kl")
    }
    variants["published"] = dataclasses.replace(test, published_quirks=True)
    return {w: v for w, v in variants.items() if w != own}


def variant_results_path(run_dir: str | Path, weighting: str) -> Path:
    """Where a run directory keeps the test results of another executive-KL weighting.

    Args:
      run_dir: the run directory.
      weighting: the weighting's label (``"once"``, ``"every_step"`` or ``"published"``).
    """
    return Path(run_dir) / f"test_results_{weighting}.npz"


def _config_trajectories(path: Path, config: ExperimentConfig, ck_meta: dict) -> np.ndarray:
    """The test trajectories of ``config``'s data, for the checkpoint ``path`` (metadata ``ck_meta``)."""
    if "imported_from" in ck_meta and config.data.source == "synthetic":
        raise CheckpointError(
            f"{path}: an imported network needs its test trajectories; give --objects DIR "
            "(e.g. the published test_targets)"
        )
    _, objects = experiment_data(config)
    if objects is None:
        raise CheckpointError("no test trajectories: the data directory has no test_targets/; give data.test_source")
    return objects


def test_phase(
    checkpoint: str | Path,
    config: ExperimentConfig | None = None,
    objects: np.ndarray | None = None,
    out: str | Path | None = None,
    progress: bool = True,
    loaded: tuple[LearningState, ExperimentConfig, dict] | None = None,
) -> tuple[TestResults, ExperimentConfig, dict]:
    """Run the closed-loop test phase of every network of a checkpoint in the config's
    environment (``[environment]``, built by [`build_environment`][pvrnn.experiment.build_environment]; the paper's arm
    by default).

    Args:
      checkpoint: a checkpoint file or a run directory (its newest checkpoint).
      config: the config whose ``test`` section to use; its ``model`` must match the
        checkpoint (default: the checkpoint's own config).
      objects: (K, T, C) test trajectories (the arm: the object's, C = 2); default:
        those of the config's data.
      out: where to write the results file (atomically); None writes nothing.
      loaded: what [`pvrnn.checkpoint.load_checkpoint`][pvrnn.checkpoint.load_checkpoint] returned for this
        checkpoint file, when the caller has read it already (it is not read again).
      progress: show a progress bar.
    Returns (results with arrays (N, T, K, ...), the config used, the provenance metadata).
    """
    path = _checkpoint_file(checkpoint)
    state, config, ck_meta = _checkpoint_and_config(path, config, loaded)
    if objects is None:
        objects = _config_trajectories(path, config, ck_meta)
    is_self = np.asarray(ck_meta.get("is_self", []), bool)
    if is_self.size != state.posterior.executive.shape[1]:
        raise CheckpointError(f"{path}: the checkpoint does not say which training sequences were self-produced")
    environment = build_environment(config, objects)
    results = run_trials(
        state.weights,
        state.biases,
        state.posterior,
        is_self,
        config.model,
        config.test,
        environment,
        state.seeds,
        progress=progress,
    )
    meta = _test_provenance(path, state, is_self, objects)
    if out is not None:
        save_results(out, results, config, meta)
    return results, config, meta


def _checkpoint_file(checkpoint: str | Path) -> Path:
    """A checkpoint file, or a run directory's newest checkpoint."""
    path = Path(checkpoint)
    if path.is_dir():
        found = latest_checkpoint(path)
        if found is None:
            raise CheckpointError(f"{path}: no checkpoints in this run directory")
        path = found
    return path


def _checkpoint_and_config(
    path: Path, config: ExperimentConfig | None, loaded: tuple[LearningState, ExperimentConfig, dict] | None
) -> tuple[LearningState, ExperimentConfig, dict]:
    """The checkpoint's state, the config to test with (``config``, else the checkpoint's) and the
    checkpoint's metadata; ``loaded`` is used instead of reading ``path`` when its model is ``config``'s."""
    if loaded is not None and (config is None or to_dict(config.model) == to_dict(loaded[1].model)):
        state, saved, ck_meta = loaded
        return state, saved if config is None else config, ck_meta
    # with a config given, its model must match the checkpoint's (else a clear error)
    return load_checkpoint(path, config)


def _test_provenance(path: Path, state: LearningState, is_self: np.ndarray, objects: np.ndarray) -> dict:
    """The metadata a results file records: the checkpoint (and its digest), the networks and the trajectories."""
    return {
        "checkpoint": str(path),
        "checkpoint_sha256": file_digest(path),
        "checkpoint_epoch": state.epoch,
        "seeds": list(state.seeds),
        "is_self": is_self.astype(int).tolist(),
        "objects_sha256": array_digest(np.asarray(objects, np.float32)),
    }

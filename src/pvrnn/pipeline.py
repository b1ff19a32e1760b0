"""``pvrnn reproduce``: data → learning → test phase → analysis and report.

Each stage records what it did in ``stages.json`` (the config it ran with, its
outputs' identities, its duration). A stage whose result exists and whose inputs
match is skipped; learning resumes from its newest checkpoint. The embedded default
([`default_config`][pvrnn.pipeline.default_config], the ``quick`` profile of
[`pvrnn.config.PROFILES`][pvrnn.config.PROFILES]) is a
small synthetic setting that runs in minutes; ``--full`` (``--profile paper``) is the
paper's scale.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .config import DEFAULT_ENVIRONMENT, ExperimentConfig, TestConfig, profile_config, to_dict
from .errors import CheckpointError, ConfigError, OutputError
from .files import array_digest, file_digest, json_digest, load_arrays, write_text

if TYPE_CHECKING:
    from .data import SequenceSet

__all__ = ["default_config", "reproduce"]

#: Where the stages report what they do, at INFO (the ``pvrnn`` command prints it to
#: stderr unless --quiet; a notebook sees it only if it configures logging).
_log = logging.getLogger(__name__)

#: Rough costs on a 2-core CPU, for the estimates shown, by what learning runs there
#: (`_native.vector_kind`; "plain JAX" without the kernels): seconds per network,
#: sequence and step of an epoch of learning (the networks in groups side by side), and
#: per trial-step-iteration of the test phase. From benchmarks/learning_speed.py and
#: test_phase_speed.py (--compare for plain JAX) on this project's 2-core machines,
#: quiet, 2026-12-24/25: AVX-512 on Zen 5 cores (about 1.5 ms per network-epoch at 10
#: networks with learning's recurrence in columns, about 1.0–1.2 s per test phase of 80
#: trials), AVX2 pairs on Zen 3 cores (3.1–3.7 ms, 1.5–2.5 s, with the engine before
#: learning's one kernel; not measured since), plain JAX the slower of the two
#: (8.3–12.1 ms, 5.9–12.3 s).
#: ``--full`` then learns in about 51 min (AVX-512), 1.8 h (AVX2) or 5.9 h (plain JAX).
#: A busy host takes about twice as long; other kinds ("generic") were never measured.
_COSTS = {
    "AVX-512": (1.6e-7, 1.3e-6),
    "AVX2-pair": (3.4e-7, 2.3e-6),
    "plain JAX": (1.1e-6, 1.4e-5),
}


def _stage_costs(config: ExperimentConfig) -> tuple[str, float, float] | None:
    """What the estimates of ``pvrnn reproduce`` assume this machine runs, and its costs.

    Returns ``(kind, learning, test)``: ``kind`` is `_native.vector_kind`'s name of the
    kernels' vectors (``"AVX-512"``, ``"AVX2-pair"``), or ``"plain JAX"`` where the
    kernels are not used (``model.recurrence = "scan"``, or no kernel); ``learning`` in
    seconds per network, sequence and step of an epoch, ``test`` per trial-step-iteration
    of the test phase (both measured on 2 cores). None where nothing was measured: off
    the CPU, or with vectors of another kind.

    Args:
      config: the run's config (its ``model.recurrence``).
    """
    import jax

    from . import _native

    if jax.default_backend() != "cpu":
        return None
    native = config.model.recurrence != "scan" and _native.available()
    kind = _native.vector_kind() if native else "plain JAX"
    return (kind, *_COSTS[kind]) if kind in _COSTS else None


def _roughly(seconds: float, kind: str, what: str = "") -> str:
    from .sweep.progress import duration

    return f"roughly {duration(seconds)}{what} on 2 cores ({kind})"


def default_config(full: bool = False, data_dir: str | None = None, profile: str | None = None) -> ExperimentConfig:
    """The config ``pvrnn reproduce`` starts from: a profile of [`pvrnn.config.PROFILES`][pvrnn.config.PROFILES].

    ``profile`` names it; without one, ``"paper"`` if ``full`` (the paper's scale),
    else ``"quick"``, the embedded default (minutes on 2 cores; see
    [`pvrnn.config.profile_config`][pvrnn.config.profile_config]).

    Args:
      full: the paper's scale (the ``"paper"`` profile); with another ``profile`` it is a
        [`ConfigError`][pvrnn.errors.ConfigError].
      data_dir: recordings in the authors' layout to learn from instead of the synthetic
        data (the first half of the training files self-produced); None keeps the profile's.
      profile: the profile's name; None for ``"paper"`` if ``full``, else ``"quick"``.
    """
    if full and profile not in (None, "paper"):
        raise ConfigError(f"full=True is the 'paper' profile; leave it out to use profile={profile!r}")
    config = profile_config(profile or ("paper" if full else "quick"))
    if data_dir is not None:
        config = dataclasses.replace(config, data=dataclasses.replace(config.data, source=str(data_dir), self_count=-1))
    return config


def _learning_inputs(config: ExperimentConfig) -> dict:
    """What learning depends on: every section but the test phase's. The environment
    counts by its kind (its synthetic data), and the default (the arm) not at all, so
    that a run directory of an older pvrnn, whose config had no environment, resumes."""
    sections = {k: v for k, v in to_dict(config).items() if k not in ("test", "environment")}
    if config.environment.kind != DEFAULT_ENVIRONMENT:
        sections["environment_kind"] = config.environment.kind
    return sections


def _test_inputs(config: ExperimentConfig, test: TestConfig, checkpoint_digest: str) -> dict:
    """What a test phase depends on: its protocol, its environment and the learned networks."""
    return {"test": to_dict(test), "environment": to_dict(config.environment), "checkpoint": checkpoint_digest}


def _read_stages(path: Path) -> dict:
    """What ``stages.json`` records; a damaged one counts as nothing done (each stage is checked again)."""
    if not path.is_file():
        return {}
    try:
        stages = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        _log.warning(f"{path}: not valid JSON ({err}); checking every stage again")
        return {}
    if not isinstance(stages, dict) or not all(isinstance(v, dict) for v in stages.values()):
        _log.warning(f"{path}: not a table of stages; checking every stage again")
        return {}
    return stages


def _results_problem(path: Path, config: ExperimentConfig, test: TestConfig, inputs: dict) -> str | None:
    """Why the test-results file ``path`` is not the result of this test stage (None: it is).

    It must load, and its own metadata must name this test protocol and environment,
    this checkpoint and these test trajectories (``inputs``: their digests,
    ``checkpoint_sha256`` and ``objects_sha256``) and the run's number of networks: a
    file copied from another run, rewritten by a ``pvrnn test`` with other settings,
    or truncated is no finished stage.
    """
    if not path.is_file():
        return "missing"
    try:
        arrays, meta = load_arrays(path)
    except CheckpointError as err:
        return str(err)
    saved: dict = meta["config"] if isinstance(meta.get("config"), dict) else {}
    networks = config.train.networks
    if meta.get("checkpoint_sha256") != inputs["checkpoint_sha256"]:
        return f"{path}: from another checkpoint than the run's newest"
    if meta.get("objects_sha256") != inputs["objects_sha256"]:
        return f"{path}: made with other test trajectories"
    if saved.get("test") != to_dict(test) or saved.get("environment") != to_dict(config.environment):
        return f"{path}: made with other test.* or environment.* settings"
    sizes = {a.shape[0] if a.ndim else -1 for a in arrays.values()}
    if len(meta.get("seeds", [])) != networks or sizes != {networks}:
        return f"{path}: holds {len(meta.get('seeds', []))} network(s), the run {networks}"
    return None


def _test_stage_done(path: Path, config: ExperimentConfig, test: TestConfig, inputs: dict) -> bool:
    """Whether a test stage is finished: its file is its own (see `_results_problem`); else say why not.

    The file's own metadata decides, not ``stages.json``: it is written with the
    results, in one atomic write.
    """
    problem = _results_problem(path, config, test, inputs)
    if problem is not None and path.is_file():
        _log.info(f"{problem}; running this test phase again")
    return problem is None


def _stage_inputs(ckpt: Path, objects) -> dict:
    """The digests a test stage's results must name: the checkpoint's and the test trajectories'."""
    return {
        "checkpoint_sha256": file_digest(ckpt),
        "objects_sha256": array_digest(np.asarray(objects, np.float32)) if objects is not None else None,
    }


def _learning_done(run_dir: Path, config: ExperimentConfig, learn_key: str, recorded: dict) -> bool:
    """Whether learning is finished: recorded for this config and epoch, at the newest checkpoint, unchanged since."""
    from .checkpoint import latest_checkpoint

    ckpt = latest_checkpoint(run_dir)
    if ckpt is None or recorded.get("key") != learn_key or recorded.get("epoch") != config.train.epochs:
        return False
    return recorded.get("checkpoint") == ckpt.name and recorded.get("checkpoint_sha256") == file_digest(ckpt)


class _StageRecord:
    """``stages.json`` of a run directory: what each stage recorded, written again after every change."""

    def __init__(self, path: Path):
        self.path = path
        self.stages = _read_stages(path)

    def get(self, name: str) -> dict:
        """What stage ``name`` recorded; empty when it did not."""
        return self.stages.get(name, {})

    def save(self, name: str, **info) -> None:
        """Record ``info`` for stage ``name`` (replacing what it recorded before) and write the file."""
        self.stages[name] = info
        write_text(self.path, json.dumps(self.stages, indent=2, sort_keys=True))


def _data_stage(config: ExperimentConfig, record: _StageRecord) -> tuple[SequenceSet, np.ndarray | None]:
    """Stage 1: the training set and test trajectories of ``config`` (``experiment_data``)."""
    from .experiment import experiment_data

    t0 = time.perf_counter()
    data, objects = experiment_data(config)
    S, T, _ = data.targets.shape
    _log.info(f"[1/4] data: {S} sequences × {T} steps ({int(data.is_self.sum())} self-produced) from {data.source}")
    record.save("data", seconds=time.perf_counter() - t0, source=data.source, sequences=S, steps=T)
    return data, objects


def _learning_stage(
    config: ExperimentConfig,
    run_dir: Path,
    data: SequenceSet,
    record: _StageRecord,
    progress: bool,
    command: str | None,
) -> Path:
    """Stage 2: learning, skipped when done for this config, else started or resumed; returns the newest checkpoint.

    Raises [`OutputError`][pvrnn.errors.OutputError] when ``run_dir`` holds a learning
    run of another config.
    """
    from .checkpoint import latest_checkpoint

    learn_key = json_digest(_learning_inputs(config))
    ckpt = latest_checkpoint(run_dir)
    done = record.get("learn")
    if ckpt is not None and _learning_done(run_dir, config, learn_key, done):
        _log.info(f"[2/4] learning: done already ({ckpt.name}), skipped")
        return ckpt
    if ckpt is not None and done.get("key") not in (None, learn_key):
        raise OutputError(
            f"{run_dir}: holds a learning run of another config; use another run directory (pvrnn reproduce: --out)"
        )
    t0 = time.perf_counter()
    epoch = _learn(config, run_dir, data, ckpt, progress, command)
    ckpt = latest_checkpoint(run_dir)
    assert ckpt is not None  # train writes a checkpoint at its last epoch
    earlier = done.get("seconds", 0.0) if done.get("key") == learn_key else 0.0  # a resumed run adds up
    record.save(
        "learn",
        seconds=earlier + time.perf_counter() - t0,
        key=learn_key,
        epoch=epoch,
        checkpoint=ckpt.name,
        checkpoint_sha256=file_digest(ckpt),
    )
    return ckpt


def _learn(
    config: ExperimentConfig, run_dir: Path, data: SequenceSet, ckpt: Path | None, progress: bool, command: str | None
) -> int:
    """Announce learning with its estimated duration, record the provenance and learn
    (resuming from ``ckpt`` when there is one); returns the epoch reached."""
    from .summary import PROVENANCE_FILE, provenance
    from .training import train

    S, T, _ = data.targets.shape
    n, E = config.train.networks, config.train.epochs
    # the epoch from the name: a damaged newest checkpoint is left to train's fallback to an older one
    already = int(ckpt.stem.split("_")[-1]) if ckpt is not None else 0
    costs = _stage_costs(config)
    estimate = "" if costs is None else ", " + _roughly((E - already) * n * S * T * costs[1], costs[0])
    _log.info(f"[2/4] learning: {n} networks × {E} epochs (from epoch {already}){estimate}")
    write_text(run_dir / PROVENANCE_FILE, json.dumps(provenance(command), indent=2))
    return train(config, data, run_dir, resume=ckpt is not None, progress=progress).epoch


def _test_stage(
    config: ExperimentConfig,
    run_dir: Path,
    ckpt: Path,
    objects: np.ndarray | None,
    record: _StageRecord,
    progress: bool,
) -> None:
    """Stage 3: the test phase into ``test_results.npz``, skipped without test trajectories or when done."""
    from .experiment import test_phase

    results = run_dir / "test_results.npz"
    checkpoint_digest = file_digest(ckpt)
    test_key = json_digest(_test_inputs(config, config.test, checkpoint_digest))
    if objects is None:
        _log.info("[3/4] test phase: no test trajectories in the data; skipped")
        return
    if _test_stage_done(results, config, config.test, _stage_inputs(ckpt, objects)):
        _log.info("[3/4] test phase: done already, skipped")
        return
    k = objects.shape[0] if config.test.trials == -1 else config.test.trials
    n = config.train.networks
    costs = _stage_costs(config)
    iterations = max(n * k / 80, 0.25) * config.test.length * config.test.iterations * 80
    estimate = "" if costs is None else ", " + _roughly(iterations * costs[2], costs[0], " plus compilation")
    _log.info(f"[3/4] test phase: {n} networks × {k} trials × {config.test.length} steps{estimate}")
    t0 = time.perf_counter()
    test_phase(ckpt, config, objects, results, progress=progress)
    record.save("test", seconds=time.perf_counter() - t0, key=test_key)


def _compared_weightings(config, run_dir: Path, ckpt: Path, objects, save_stage, progress: bool) -> None:
    """The test phase again under the other executive-KL weightings (once, every_step and the
    published code's), for the report's comparison; each skipped when done with these inputs."""
    from .experiment import executive_kl_variants, test_phase, variant_results_path

    checkpoint_digest = file_digest(ckpt)
    inputs = _stage_inputs(ckpt, objects)
    for weighting, variant in executive_kl_variants(config.test).items():
        path = variant_results_path(run_dir, weighting)
        key = json_digest(_test_inputs(config, variant, checkpoint_digest))
        if _test_stage_done(path, config, variant, inputs):
            continue
        _log.info(f"[3/4] test phase with the executive KL weighted '{weighting}' (for comparison)")
        t0 = time.perf_counter()
        test_phase(ckpt, dataclasses.replace(config, test=variant), objects, path, progress=progress)
        save_stage(f"test_{weighting}", seconds=time.perf_counter() - t0, key=key)


def reproduce(
    config: ExperimentConfig,
    run_dir: str | Path,
    progress: bool = True,
    animation: bool = True,
    command: str | None = None,
) -> Path:
    """Run (or finish) every stage into ``run_dir``; returns the report's path.

    Each stage reports what it does (and what it skips) through this module's logger
    at INFO. When learning runs, ``provenance.json`` records ``command`` and the git
    commit of the pvrnn source (None when not known), for the report. The test phase
    runs in the config's environment, and, with ``test.compare_executive_kl``, again
    under each other executive-KL weighting: ``once``, ``every_step`` and the
    published code's (``published_quirks``).

    Args:
      config: the experiment ([`default_config`][pvrnn.pipeline.default_config] gives the profiles').
      run_dir: the run directory (created if missing); a run of the same config in it is finished,
        one of another config is refused ([`OutputError`][pvrnn.errors.OutputError]).
      progress: show the progress bars of learning and the test phase.
      animation: draw the environment's animation of a trial for the report (when its kind has one).
      command: the command line that made the run, recorded in ``provenance.json``; None from Python.
    """
    # The report's module (and with it matplotlib) is imported before the first stage
    # runs (the other stages' modules come with pvrnn itself): a missing package stops
    # the run before learning, not after it.
    from .report import write_report

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    record = _StageRecord(run_dir / "stages.json")
    data, objects = _data_stage(config, record)
    ckpt = _learning_stage(config, run_dir, data, record, progress, command)
    _test_stage(config, run_dir, ckpt, objects, record, progress)
    if objects is not None and config.test.compare_executive_kl:
        _compared_weightings(config, run_dir, ckpt, objects, record.save, progress)

    _log.info("[4/4] analysis and report")
    t0 = time.perf_counter()
    record.save("report", seconds=float("nan"))
    html = write_report(run_dir, animation=animation)
    record.save("report", seconds=time.perf_counter() - t0)
    return html

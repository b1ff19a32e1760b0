"""Test-results files: the network's and the environment's records of every
network, step and trial, with the config and provenance beside them.

One ``.npz`` written atomically ([`pvrnn.files`][pvrnn.files]). Arrays are (N, T, K, ...).
The network's per-area fields are named by area, ``posterior_mu.<area>``; plain
fields by their name (``executive_mu``, ``free_energy``); the environment's record
fields ``environment.<field>`` (the arm: ``environment.joints``,
``environment.hand``, ``environment.object``).

The environment's record type is written as ``module:QualifiedName`` and rebuilt on
loading when that module is importable and the type is a dataclass of the same
fields; otherwise (an older file, a type no longer there) the record loads as a
namespace of the same arrays, read the same way (``record.hand``).
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import types
from pathlib import Path
from typing import Any

import numpy as np

from .closed_loop import TestResults
from .config import ModelConfig, config_from_json, to_dict
from .errors import CheckpointError
from .files import load_arrays, save_arrays
from .inference import Records

__all__ = [
    "RESULTS_FORMAT",
    "RESULTS_VERSION",
    "records_to_arrays",
    "arrays_to_records",
    "save_results",
    "load_results",
    "estimated_bytes",
]

RESULTS_FORMAT = "pvrnn-test-results"
#: 2: the environment's records apart from the network's (``environment.*``), and
#: ``proposal.<area>`` in place of the arm's ``goal``.
RESULTS_VERSION = 2
_ENVIRONMENT = "environment."


def _field_areas(name: str, model: ModelConfig) -> list[str] | None:
    """Area names of a per-area [`Records`][pvrnn.inference.Records] field (None for a plain array)."""
    if name in ("prediction", "proposal", "prediction_error"):
        return [a.name for a in model.sensory]
    if name in ("posterior_mu", "posterior_sigma", "prior_mu", "prior_sigma", "kl"):
        return [a.name for a in model.areas]
    return None


def records_to_arrays(records: Records, model: ModelConfig) -> dict[str, np.ndarray]:
    """Named arrays of [`Records`][pvrnn.inference.Records]: per-area fields as ``field.<area>``.

    Args:
      records: the test phase's [`Records`][pvrnn.inference.Records], arrays (N, T, K, ...).
      model: the model section (its areas name the arrays).
    """
    out = {}
    for f in dataclasses.fields(Records):
        value, names = getattr(records, f.name), _field_areas(f.name, model)
        if names is None:
            out[f.name] = np.asarray(value)
        else:
            out.update({f"{f.name}.{n}": np.asarray(v) for n, v in zip(names, value)})
    return out


def arrays_to_records(arrays: dict[str, np.ndarray], model: ModelConfig, source: str) -> Records:
    """The inverse of [`records_to_arrays`][pvrnn.results.records_to_arrays]; a missing array is a clear error.

    Args:
      arrays: the named arrays.
      model: the model section.
      source: the file they came from, for the error message.
    """
    kw: dict[str, Any] = {}  # numpy arrays where the loop recorded jax arrays
    for f in dataclasses.fields(Records):
        names = _field_areas(f.name, model)
        try:
            kw[f.name] = arrays[f.name] if names is None else tuple(arrays[f"{f.name}.{n}"] for n in names)
        except KeyError as err:
            raise CheckpointError(
                f"{source}: missing array {err}; truncated or not a pvrnn test-results file"
            ) from None
    return Records(**kw)


def _environment_fields(record: Any) -> dict[str, Any]:
    if dataclasses.is_dataclass(record):
        return {f.name: getattr(record, f.name) for f in dataclasses.fields(record)}
    if isinstance(record, dict):
        return dict(record)
    raise CheckpointError(f"environment record {type(record).__name__}: expected a dataclass or a dict of arrays")


def save_results(path: str | Path, results: TestResults, config, meta: dict) -> None:
    """Write test results atomically: arrays (N, T, K, ...) plus config and provenance.

    Args:
      path: the results file (``.npz``).
      results: the [`TestResults`][pvrnn.closed_loop.TestResults].
      config: the config the test phase ran with ([`ExperimentConfig`][pvrnn.config.ExperimentConfig]).
      meta: provenance metadata (checkpoint, epoch, ...).
    """
    env = _environment_fields(results.environment)
    arrays = records_to_arrays(results.records, config.model)
    arrays.update({_ENVIRONMENT + k: np.asarray(v) for k, v in env.items()})
    full = {
        "format": RESULTS_FORMAT,
        "version": RESULTS_VERSION,
        "config": to_dict(config),
        "environment_record": {"type": _type_name(type(results.environment)), "fields": list(env)},
    }
    full.update(meta)
    save_arrays(path, arrays, full)


def load_results(path: str | Path) -> tuple[TestResults, Any, dict]:
    """Read a test-results file: (results as NumPy arrays, config, meta).

    Args:
      path: the results file.
    """
    arrays, meta = load_arrays(path)
    if meta.get("format") != RESULTS_FORMAT:
        raise CheckpointError(f"{path}: not a pvrnn test-results file")
    if meta.get("version") != RESULTS_VERSION:
        raise CheckpointError(
            f"{path}: test-results version {meta.get('version')}, this pvrnn reads version "
            f"{RESULTS_VERSION}; run `pvrnn test` again to rewrite it"
        )
    config = config_from_json(json.dumps(meta["config"]), source=path)
    records = arrays_to_records(arrays, config.model, str(path))
    described = meta.get("environment_record", {})
    try:
        env: dict[str, Any] = {k: arrays[_ENVIRONMENT + k] for k in described.get("fields", [])}
    except KeyError as err:
        raise CheckpointError(f"{path}: missing array {err}; truncated test-results file") from None
    kind = _record_type(described.get("type"))
    environment = (
        kind(**env)
        if kind is not None and set(env) == {f.name for f in dataclasses.fields(kind)}
        else types.SimpleNamespace(**env)
    )
    return TestResults(records, environment), config, meta


def _type_name(cls: type) -> str:
    """``module:QualifiedName`` of a record type (a dict record is written as ``builtins:dict``)."""
    return f"{cls.__module__}:{cls.__qualname__}"


def _record_type(name: Any) -> type | None:
    """The dataclass ``module:QualifiedName`` names, if its module imports; else None."""
    if not isinstance(name, str) or ":" not in name:
        return None  # written before version 2.1 (a bare class name): a namespace
    module_name, _, qualname = name.partition(":")
    try:
        found: Any = importlib.import_module(module_name)
        for part in qualname.split("."):
            found = getattr(found, part)
    except (ImportError, AttributeError):
        return None
    return found if isinstance(found, type) and dataclasses.is_dataclass(found) else None


def estimated_bytes(config, networks: int, trials: int) -> int:
    """About how large a test-results file of ``networks`` × ``trials`` trials will be: the
    network's records of [`pvrnn.inference.Records`][pvrnn.inference.Records] (float32 per network, step and
    trial) and, as an upper estimate of an environment's own record, twice the sensory
    columns per step.

    Args:
      config: the [`ExperimentConfig`][pvrnn.config.ExperimentConfig]: the model's sizes and the trial's length.
      networks: N.
      trials: K per network.
    """
    m = config.model
    per_step = (
        4 * sum(a.z_units for a in m.areas)  # posterior and prior mu, sigma
        + 2 * m.executive_z_units
        + 3 * m.sensory_dim  # sensation, prediction, proposal
        + len(m.sensory)  # prediction errors
        + len(m.areas)  # KL
        + 2  # free energy, its executive KL
        + 2 * m.sensory_dim  # the environment's record (the arm: 7 of 10)
    )
    return 4 * networks * config.test.length * trials * per_step

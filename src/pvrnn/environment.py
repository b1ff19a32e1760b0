"""Environments of the closed-loop test phase ([docs/model.md#test-phase](../model.md#test-phase)).

In the test phase the network acts on an environment and senses it. At every step t
the network *proposes* its prediction of every sensory area for step t; the
environment takes the prediction of its ``action_area`` as the action (for the arm:
the joint angles the PID drives towards), moves, and returns what each sensory area
senses. The network then *observes* that sensation ([`pvrnn.inference`][pvrnn.inference]).

The interface follows pymdp's ``Env.reset`` / ``Env.step``, written functionally so
that one compiled program runs every network and trial: an environment is an
immutable pytree (its parameters static fields, its data array leaves) and its state
is passed explicitly.

.. code-block:: python

    class Environment(Protocol):
        action_area: str                       # whose prediction is the action
        def reset(self, trials) -> EnvState    # before step 0, leaves (K, ...)
        def step(self, state, action, t) -> (EnvState, Sensation, Record)

``Sensation`` maps each sensory area's name to its (K, dim) values; ``Record`` is a
pytree of (K, ...) arrays the environment wants kept per step (the arm: joint
angles, hand and object positions). The network's own quantities are recorded by
[`pvrnn.inference`][pvrnn.inference]; the environment records only its own.

The built-in environment is the PID-driven 3-joint arm of the paper,
[`pvrnn.arm.ArmEnvironment`][pvrnn.arm.ArmEnvironment]; ``examples/interoception.py`` adds a third,
interoceptive sense with an environment of its own.

**The registry.** A config names its environment in ``[environment]`` (``kind = "arm"``,
then the environment's own parameters), and ``pvrnn reproduce``, ``pvrnn test`` and
[`pvrnn.experiment.test_phase`][pvrnn.experiment.test_phase] build it through
[`environment_kind`][pvrnn.environment.environment_kind]. An
[`EnvironmentKind`][pvrnn.environment.EnvironmentKind] says everything pvrnn needs of one: the class of its
``[environment]`` table, how to build it for a test phase, and optionally its
synthetic training data, which data columns its test trajectories are, and the
panels and animation of one trial that the report draws. A kind is found, in order:

1. among the kinds [`register`][pvrnn.environment.register] was given in this process (``"arm"`` is built in);
2. among the entry points of group ``pvrnn.environments`` of the installed
   packages (each names an [`EnvironmentKind`][pvrnn.environment.EnvironmentKind]), so that a package adds one
   without any code running before the config is read::

       [project.entry-points."pvrnn.environments"]
       my_robot = "my_package.robot:MY_ROBOT"

3. as ``"module.name:ATTRIBUTE"`` (an importable module) or ``"path/file.py:ATTRIBUTE"``
   (a Python file; a config file's relative path is read relative to that file).
   Reading such a config imports the module or runs the file, as importing it would.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np

from .config import DEFAULT_ENVIRONMENT, ConfigError, DataConfig, EnvironmentConfig, ModelConfig, TestConfig

__all__ = [
    "Environment",
    "Sensation",
    "EnvironmentKind",
    "ENTRY_POINT_GROUP",
    "register",
    "environment_kind",
    "registered_kinds",
    "check_environment",
    "sensation_vector",
]

Array = jax.Array
#: What an environment returns as sensed: sensory area name → (K, dim).
Sensation = Mapping[str, Array]


@runtime_checkable
class Environment(Protocol):
    """What the test phase needs of an environment (see the module docstring)."""

    action_area: str

    def reset(self, trials: int) -> Any:
        """The environment's state before step 0, for ``trials`` trials (leaves (K, ...)).

        Args:
          trials: K.
        """
        ...

    def step(self, state: Any, action: Array, t: Array) -> tuple[Any, Sensation, Any]:
        """Act on ``action`` (K, dim of ``action_area``) at step ``t``.

        Args:
          state: the environment's state before the step.
          action: (K, dim) the prediction of the action area.
          t: the step (int32).
        Returns (the new state, the sensation of every sensory area at step t, this
        step's record: a pytree of (K, ...) arrays).
        """
        ...


#: The entry-point group in which installed packages name their environments.
ENTRY_POINT_GROUP = "pvrnn.environments"


@dataclass(frozen=True)
class EnvironmentKind:
    """One kind of environment, as the registry holds it.

    Attributes:
      name: its name in messages (and in the registry for [`register`][pvrnn.environment.register]).
      config: the class of its ``[environment]`` table, a frozen dataclass subclassing
        [`EnvironmentConfig`][pvrnn.config.EnvironmentConfig].
      build: ``build(environment, test, model, trajectories)`` → the
        [`Environment`][pvrnn.environment.Environment] of one test phase: its config, the test
        protocol ([`TestConfig`][pvrnn.config.TestConfig]), the model, and the test
        trajectories (K, T, C) as read from the data (C = the columns ``test_columns`` names). It checks them and raises
        [`ConfigError`][pvrnn.config.ConfigError] with one clear line.
      synthetic: ``synthetic(data, environment)`` → (training sequences as a
        [`pvrnn.data.SequenceSet`][pvrnn.data.SequenceSet], test trajectories (K, T, C)) for
        ``data.source = "synthetic"``; None: the environment has no synthetic data.
      test_columns: ``test_columns(environment, model)`` → the slice of a data row that
        the test trajectories are; None: every column.
      trial_panels: ``trial_panels(record, environment, model)`` → the environment's
        panels of the report's one-trial figure (Fig. 2), a list of
        [`pvrnn.figures.Panel`][pvrnn.figures.Panel] of one trial: ``record`` holds the results file's
        environment arrays of that trial, (T, ...) each; None: no panels.
      animation: ``animation(path, record, prediction, environment, test, model)``
        writes a GIF of one trial to ``path`` (``prediction``: the network's
        per-area predictions (T, dim) by sensory area name) and returns it; None: none.
    """

    name: str
    config: type[EnvironmentConfig]
    build: Callable[[Any, TestConfig, ModelConfig, np.ndarray], Any]
    synthetic: Callable[[DataConfig, Any], tuple[Any, np.ndarray]] | None = None
    test_columns: Callable[[Any, ModelConfig], slice] | None = None
    trial_panels: Callable[[Mapping[str, np.ndarray], Any, ModelConfig], list] | None = None
    animation: Callable[..., Path] | None = None


#: The kinds registered in this process, by name; the built-in ones are imported when first asked for.
_REGISTERED: dict[str, EnvironmentKind] = {}
_BUILT_IN = {DEFAULT_ENVIRONMENT: "pvrnn.arm:ARM"}


def register(kind: EnvironmentKind, name: str | None = None) -> EnvironmentKind:
    """Make ``kind`` known under ``name`` (default ``kind.name``) to the configs read
    after this call; returns it. Naming a built-in kind (``"arm"``) is refused.

    Args:
      kind: the environment kind.
      name: its name in ``environment.kind``; default ``kind.name``.
    """
    name = kind.name if name is None else name
    if not isinstance(kind, EnvironmentKind):
        raise ConfigError(f"register: expected an EnvironmentKind, got {type(kind).__name__}")
    if name in _BUILT_IN:
        raise ConfigError(f"environment kind {name!r} is built in; register yours under another name")
    _REGISTERED[name] = kind
    return kind


def registered_kinds() -> tuple[str, ...]:
    """The names a config may give as ``environment.kind`` without a module path."""
    points = importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)
    return tuple(sorted({*_BUILT_IN, *_REGISTERED, *(p.name for p in points)}))


def environment_kind(name: str) -> EnvironmentKind:
    """The [`EnvironmentKind`][pvrnn.environment.EnvironmentKind] that ``environment.kind = name`` names (see the
    module docstring for where it is looked for); a clear [`ConfigError`][pvrnn.config.ConfigError]
    when none is found.

    Args:
      name: the value of ``environment.kind``.
    """
    if name in _REGISTERED:
        return _REGISTERED[name]
    if name in _BUILT_IN:
        return _REGISTERED.setdefault(name, _imported(_BUILT_IN[name], name))
    points = [p for p in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP) if p.name == name]
    if points:
        return _checked_kind(points[0].load(), f"entry point {points[0].value} ({ENTRY_POINT_GROUP})")
    if ":" in name:
        return _imported(name, name)
    raise ConfigError(
        f"environment.kind: unknown environment {name!r}; known: {', '.join(registered_kinds())}. A package adds "
        f"one with pvrnn.environment.register or the entry-point group {ENTRY_POINT_GROUP!r}, or name it as "
        "'module:ATTRIBUTE' or 'file.py:ATTRIBUTE' (docs: pvrnn.environment)"
    )


def _imported(target: str, name: str) -> EnvironmentKind:
    """The [`EnvironmentKind`][pvrnn.environment.EnvironmentKind] ``ATTRIBUTE`` of ``module:ATTRIBUTE`` or
    ``file.py:ATTRIBUTE``."""
    where, _, attribute = target.rpartition(":")
    try:
        module = _module_of_file(Path(where)) if where.endswith(".py") else importlib.import_module(where)
    except (ImportError, SyntaxError) as err:
        raise ConfigError(f"environment.kind = {name!r}: cannot import {where!r} ({err})") from None
    if not hasattr(module, attribute):
        raise ConfigError(f"environment.kind = {name!r}: {where} has no {attribute!r}")
    return _checked_kind(getattr(module, attribute), f"environment.kind = {name!r}")


def _module_of_file(path: Path) -> Any:
    """The module of Python file ``path``, run once per process and kept in ``sys.modules``
    under its stem (so that its dataclasses, e.g. a record type, are found by name)."""
    if not path.is_file():
        raise ImportError(f"no file {path}")
    name = path.stem
    loaded = sys.modules.get(name)
    if loaded is not None and Path(getattr(loaded, "__file__", "") or "").resolve() == path.resolve():
        return loaded
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"{path} is not a Python file")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    return module


def _checked_kind(value: Any, where: str) -> EnvironmentKind:
    if not isinstance(value, EnvironmentKind):
        raise ConfigError(f"{where}: expected a pvrnn.environment.EnvironmentKind, got {type(value).__name__}")
    if not (isinstance(value.config, type) and issubclass(value.config, EnvironmentConfig)):
        raise ConfigError(f"{where}: its config must subclass pvrnn.config.EnvironmentConfig")
    return value


def check_environment(env: Any, model: ModelConfig) -> None:
    """Raise [`ConfigError`][pvrnn.errors.ConfigError] unless ``env`` can drive ``model``'s test phase.

    Checked before anything is compiled: the interface, and that the action area is
    one of the model's sensory areas.

    Args:
      env: the environment.
      model: the model section.
    """
    missing = [m for m in ("action_area", "reset", "step") if not hasattr(env, m)]
    if missing:
        raise ConfigError(
            f"environment {type(env).__name__}: lacks {', '.join(missing)}; an environment "
            "needs action_area, reset(trials) and step(state, action, t) (pvrnn.environment)"
        )
    names = [a.name for a in model.sensory]
    if env.action_area not in names:
        raise ConfigError(
            f"environment {type(env).__name__}: action_area {env.action_area!r} is not a sensory "
            f"area of the model (sensory areas: {', '.join(names)})"
        )


def sensation_vector(model: ModelConfig, sensation: Sensation, env_name: str = "environment") -> Array:
    """The network's input (K, D): the sensed areas concatenated in the model's order.

    Every sensory area must be sensed, with its own dimension; this runs while the
    program is traced, so a mismatch is a clear error before anything is computed.

    Args:
      model: the model section (its sensory areas, in order).
      sensation: the sensed areas, {area name: (K, dim)}.
      env_name: the environment's name, for the error message.
    """
    names = [a.name for a in model.sensory]
    extra = sorted(set(sensation) - set(names))
    missing = [n for n in names if n not in sensation]
    if missing or extra:
        raise ConfigError(
            f"{env_name}: senses {sorted(sensation)}, but the model's sensory areas are {names}"
            + (f"; missing {missing}" if missing else "")
            + (f"; unknown {extra}" if extra else "")
        )
    parts = []
    for area in model.sensory:
        x = jnp.asarray(sensation[area.name])
        if x.ndim != 2 or x.shape[-1] != area.dim:
            raise ConfigError(
                f"{env_name}: area {area.name!r} sensed shape {tuple(x.shape)}, expected (trials, {area.dim})"
            )
        parts.append(x)
    return jnp.concatenate(parts, axis=-1)

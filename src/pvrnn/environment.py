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
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

import jax
import jax.numpy as jnp

from .config import ConfigError, ModelConfig

__all__ = ["Environment", "Sensation", "check_environment", "sensation_vector"]

Array = jax.Array
#: What an environment returns as sensed: sensory area name → (K, dim).
Sensation = Mapping[str, Array]


@runtime_checkable
class Environment(Protocol):
    """What the test phase needs of an environment (see the module docstring)."""

    action_area: str

    def reset(self, trials: int) -> Any:
        """The environment's state before step 0, for ``trials`` trials (leaves (K, ...))."""
        ...

    def step(self, state: Any, action: Array, t: Array) -> tuple[Any, Sensation, Any]:
        """Act on ``action`` (K, dim of ``action_area``) at step ``t``.

        Returns (the new state, the sensation of every sensory area at step t, this
        step's record: a pytree of (K, ...) arrays).
        """
        ...


def check_environment(env: Any, model: ModelConfig) -> None:
    """Raise [`ConfigError`][pvrnn.errors.ConfigError] unless ``env`` can drive ``model``'s test phase.

    Checked before anything is compiled: the interface, and that the action area is
    one of the model's sensory areas.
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

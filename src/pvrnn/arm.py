"""The simulated 3-joint arm and its PID controller (docs/model.md#the-arm).

Pure functions usable from NumPy and JAX alike (``xp`` is inferred from the input).
Joint angles are in the network's normalised units m ∈ [-0.8, 0.8].
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

#: Link lengths (shoulder, upper arm, forearm).
LINKS = (0.1, 0.3, 0.5)
#: Normalised joint range of the robot arm.
JOINT_LIMIT = 0.8
#: The set posture held at the end of every 20-step cycle (docs/model.md#the-published-recordings).
SET_POSTURE = (-0.757, -0.698, -0.551)


def _xp(x):
    return jnp if isinstance(x, jax.Array) else np


def joint_radians(m):
    """Normalised angle m → radians: θ = (m + 0.8)·π/1.6 (m=-0.8 → 0, m=0.8 → π)."""
    return (m + JOINT_LIMIT) * np.pi / (2 * JOINT_LIMIT)


def forward_kinematics(m):
    """Hand position of joint angles ``m`` (..., 3) → (..., 2).

    x = -(l1 cos φ1 + l2 cos φ2 + l3 cos φ3), y = l1 sin φ1 + l2 sin φ2 + l3 sin φ3,
    with φ the cumulative joint angles. ``forward_kinematics([0,0,0]) == (0.3, -0.4)``.
    """
    xp = _xp(m)
    m = xp.asarray(m)
    phi = xp.cumsum(joint_radians(m), axis=-1)
    links = xp.asarray(LINKS, dtype=phi.dtype)
    x = -xp.sum(links * xp.cos(phi), axis=-1)
    y = xp.sum(links * xp.sin(phi), axis=-1)
    return xp.stack([x, y], axis=-1)


@dataclass(frozen=True)
class PID:
    """Velocity-form PID gains and the number of updates per network step."""

    kp: float = 0.3
    ki: float = 0.3
    kd: float = 0.02
    updates: int = 49


def pid_track(start, goal, pid: PID = PID(), limit: float = JOINT_LIMIT):
    """Move the joints from ``start`` towards ``goal`` with ``pid.updates`` PID updates.

    e_i = g − y_{i−1}; y_i = y_{i−1} + Kp(e_i − e_{i−1}) + Ki e_i + Kd((e_i − e_{i−1}) − (e_{i−1} − e_{i−2})),
    e_0 = e_{−1} = 0. Each update is clipped to the joint range, since the physical
    joints cannot leave it. Shapes: ``start``, ``goal`` (..., 3) → reached angles (..., 3).
    Runs under ``jit`` (a ``fori_loop``).
    """
    start = jnp.asarray(start)
    goal = jnp.clip(jnp.asarray(goal, start.dtype), -limit, limit)

    def update(_, carry):
        y, e1, e2 = carry
        e = goal - y
        y = y + pid.kp * (e - e1) + pid.ki * e + pid.kd * ((e - e1) - (e1 - e2))
        return jnp.clip(y, -limit, limit), e, e1

    zero = jnp.zeros_like(start)
    y, _, _ = jax.lax.fori_loop(0, pid.updates, update, (start, zero, zero))
    return y

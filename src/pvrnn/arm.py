"""The simulated 3-joint arm, its PID controller, and the arm as the test phase's
environment ([docs/model.md#the-arm](../model.md#the-arm)).

The kinematics are pure functions usable from NumPy and JAX alike (``xp`` is
inferred from the input). Joint angles are in the network's normalised units
m ∈ [-0.8, 0.8]. [`ArmEnvironment`][pvrnn.arm.ArmEnvironment] is the paper's environment in the sense of
[`pvrnn.environment`][pvrnn.environment].
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from .errors import ConfigError

__all__ = [
    "LINKS",
    "JOINT_LIMIT",
    "SET_POSTURE",
    "joint_radians",
    "forward_kinematics",
    "PID",
    "pid_track",
    "ArmState",
    "ArmRecord",
    "ArmEnvironment",
]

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


# ------------------------------------------------------------- the environment


def _static(default=dataclasses.MISSING):
    return dataclasses.field(default=default, metadata={"static": True})


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class ArmState:
    """The arm between steps: its joint angles (K, 3)."""

    joints: jax.Array


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class ArmRecord:
    """What the arm records at each step (K, ...): reached angles (K, 3), hand (K, 2)
    and object (K, 2) positions."""

    joints: jax.Array
    hand: jax.Array
    object: jax.Array


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class ArmEnvironment:
    """The paper's environment: the PID moves the arm towards the network's
    proprioceptive prediction; the object is the hand in the self-produced context
    and a recorded trajectory in the externally produced one ([docs/model.md#the-arm](../model.md#the-arm)).

    Attributes:
      objects: (T, K, 2) the externally produced object trajectories.
      joints0: (K, 3) the arm's angles before step 0.
      pid: the controller's gains and updates per step.
      switch_step: first step of the second context.
      self_first: whether the self-produced context comes first (the paper).
      rest_start: each step's PID starts from angle 0 instead of the reached angles
        (the published code; [docs/semantics.md](../semantics.md)).
      motor_area, object_area: the sensory areas sensing the joints and the object.
    """

    objects: jax.Array
    joints0: jax.Array
    pid: PID = _static(PID())
    switch_step: int = _static(100)
    self_first: bool = _static(True)
    rest_start: bool = _static(False)
    motor_area: str = _static("proprioception")
    object_area: str = _static("exteroception")

    @classmethod
    def from_test_config(cls, test, objects, joints0=SET_POSTURE) -> ArmEnvironment:
        """The arm of a [`TestConfig`][pvrnn.config.TestConfig].

        Args:
          objects: (K', T', 2) recorded object trajectories, T' ≥ ``test.length``;
            the first ``test.trials`` of them are used (all for -1).
          joints0: (3,) or (K, 3) the angles before step 0 (default the set posture).
        """
        objects = np.asarray(objects, np.float32)
        if objects.ndim != 3 or objects.shape[2] != 2:
            raise ConfigError(f"test trajectories: expected shape (trials, steps, 2), got {objects.shape}")
        if objects.shape[1] < test.length:
            raise ConfigError(f"test trajectories have {objects.shape[1]} steps, but test.length is {test.length}")
        if test.trials != -1:
            if test.trials > objects.shape[0]:
                raise ConfigError(f"test.trials = {test.trials}, but only {objects.shape[0]} test trajectories exist")
            objects = objects[: test.trials]
        K = objects.shape[0]
        joints0 = jnp.broadcast_to(jnp.asarray(joints0, jnp.float32), (K, 3))
        return cls(
            jnp.swapaxes(objects[:, : test.length], 0, 1),
            joints0,
            PID(test.kp, test.ki, test.kd, test.pid_updates),
            test.switch_step,
            test.direction == "self_to_external",
            test.published_quirks,
            test.motor_area,
            test.object_area,
        )

    @property
    def action_area(self) -> str:
        """The arm acts on the proprioceptive prediction: the PID's goal."""
        return self.motor_area

    @property
    def trials(self) -> int:
        return self.joints0.shape[0]

    def is_self_produced(self, t):
        """Whether step ``t`` is in the self-produced context."""
        before = t < self.switch_step
        return before if self.self_first else ~before

    def reset(self, trials: int) -> ArmState:
        if trials != self.joints0.shape[0]:
            raise ValueError(f"the arm holds {self.joints0.shape[0]} trials, asked for {trials}")
        return ArmState(self.joints0)

    def step(self, state: ArmState, action, t):
        y0 = jnp.zeros_like(state.joints) if self.rest_start else state.joints
        joints = pid_track(y0, action, self.pid)
        hand = forward_kinematics(joints)
        obj = jnp.where(self.is_self_produced(t), hand, self.objects[t])
        sensation = {self.motor_area: joints, self.object_area: obj}
        return ArmState(joints), sensation, ArmRecord(joints, hand, obj)

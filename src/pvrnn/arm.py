"""The simulated 3-joint arm, its PID controller, and the arm as the test phase's
environment ([docs/model.md#the-arm](../model.md#the-arm)).

The kinematics are pure functions usable from NumPy and JAX alike (``xp`` is
inferred from the input). Joint angles are in the network's normalised units
m ∈ [-0.8, 0.8]. [`ArmEnvironment`][pvrnn.arm.ArmEnvironment] is the paper's environment in the sense of
[`pvrnn.environment`][pvrnn.environment]; [`ArmConfig`][pvrnn.arm.ArmConfig] is its ``[environment]`` table and
``ARM`` its registry entry (``kind = "arm"``), with its synthetic data
([`pvrnn.arm_data`][pvrnn.arm_data]), its panel of the one-trial figure and its animation (Video S1).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .config import DEFAULT_ENVIRONMENT, EnvironmentConfig, ModelConfig, TestConfig, check_field
from .environment import EnvironmentKind
from .errors import ConfigError

__all__ = [
    "ArmConfig",
    "ARM",
    "arm_panels",
    "arm_animation",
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
    """Normalised angle m → radians: θ = (m + 0.8)·π/1.6 (m=-0.8 → 0, m=0.8 → π).

    Args:
      m: normalised joint angles, any shape.
    """
    return (m + JOINT_LIMIT) * np.pi / (2 * JOINT_LIMIT)


def forward_kinematics(m):
    """Hand position of joint angles ``m`` (..., 3) → (..., 2).

    x = -(l1 cos φ1 + l2 cos φ2 + l3 cos φ3), y = l1 sin φ1 + l2 sin φ2 + l3 sin φ3,
    with φ the cumulative joint angles. ``forward_kinematics([0,0,0]) == (0.3, -0.4)``.

    Args:
      m: (..., 3) normalised joint angles.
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

    Args:
      start: (..., 3) the angles before the updates.
      goal: (..., 3) the target angles.
      pid: the gains and the number of updates.
      limit: the joints' range, ±``limit``.
    """
    start = jnp.asarray(start)
    goal = jnp.clip(jnp.asarray(goal, start.dtype), -limit, limit)

    def update(_, carry):
        y, e1, e2 = carry
        e = goal - y
        y = y + pid.kp * (e - e1) + pid.ki * e + pid.kd * ((e - e1) - (e1 - e2))
        return jnp.clip(y, -limit, limit), e, e1

    zero = jnp.zeros_like(start)
    y, _, _ = jax.lax.fori_loop(0, pid.updates, update, (start, zero, zero), unroll=True)
    return y


# ------------------------------------------------------------- the environment


@dataclass(frozen=True)
class ArmConfig(EnvironmentConfig):
    """The arm's ``[environment]`` table (``kind = "arm"``, the default).

    Attributes:
      motor_area: the sensory area whose prediction drives the arm (the PID's goal)
        and which senses the reached joint angles.
      object_area: the sensory area that sees the object; its data columns are the
        test trajectories.
      kp, ki, kd, pid_updates: the PID controller's gains and updates per step.
    """

    kind: str = DEFAULT_ENVIRONMENT
    motor_area: str = "proprioception"
    object_area: str = "exteroception"
    kp: float = 0.3
    ki: float = 0.3
    kd: float = 0.02
    pid_updates: int = 49

    def __post_init__(self) -> None:
        super().__post_init__()
        for gain in ("kp", "ki", "kd"):
            check_field(getattr(self, gain) >= 0, gain, f"expected >= 0, got {getattr(self, gain)}")
        check_field(self.pid_updates >= 1, "pid_updates", f"expected >= 1, got {self.pid_updates}")

    def check_model(self, model: ModelConfig) -> None:
        """The motor and object areas are sensory areas of ``model``, of 3 and 2 columns.

        Args:
          model: the model section the arm will drive.
        """
        sensory = [s.name for s in model.sensory]
        for key in ("motor_area", "object_area"):
            n = getattr(self, key)
            check_field(n in sensory, key, f"{n!r} is not a sensory area; have {sensory}")

    def pid(self) -> PID:
        """The controller of these gains."""
        return PID(self.kp, self.ki, self.kd, self.pid_updates)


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
      self_produced: (T,) whether each step is in the self-produced context (from
        the test protocol's switch step and direction).
      pid: the controller's gains and updates per step.
      rest_start: each step's PID starts from angle 0 instead of the reached angles
        (the published code; [docs/semantics.md](../semantics.md)).
      motor_area, object_area: the sensory areas sensing the joints and the object.
    """

    objects: jax.Array
    joints0: jax.Array
    self_produced: jax.Array
    pid: PID = _static(PID())
    rest_start: bool = _static(False)
    motor_area: str = _static("proprioception")
    object_area: str = _static("exteroception")

    @classmethod
    def from_test_config(
        cls, test: TestConfig, objects, joints0=SET_POSTURE, arm: ArmConfig | None = None
    ) -> ArmEnvironment:
        """The arm ``arm`` (default: the paper's, [`ArmConfig`][pvrnn.arm.ArmConfig]) for the test protocol ``test``.

        Args:
          test: the test section (trials, length, switch, direction).
          objects: (K', T', 2) recorded object trajectories, T' ≥ ``test.length``;
            the first ``test.trials`` of them are used (all for -1).
          joints0: (3,) or (K, 3) the angles before step 0 (default the set posture).
          arm: the arm's config; default the paper's.
        """
        arm = ArmConfig() if arm is None else arm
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
        before = np.arange(test.length) < test.switch_step
        return cls(
            jnp.swapaxes(objects[:, : test.length], 0, 1),
            joints0,
            jnp.asarray(before if test.direction == "self_to_external" else ~before),
            arm.pid(),
            test.published_quirks,
            arm.motor_area,
            arm.object_area,
        )

    @property
    def action_area(self) -> str:
        """The arm acts on the proprioceptive prediction: the PID's goal."""
        return self.motor_area

    @property
    def trials(self) -> int:
        return self.joints0.shape[0]

    def is_self_produced(self, t):
        """Whether step ``t`` is in the self-produced context.

        Args:
          t: the step (an int or a traced int32).
        """
        return self.self_produced[t]

    def reset(self, trials: int) -> ArmState:
        """The arm before step 0: the joints at ``joints0``.

        Args:
          trials: K; must be the number of trials the environment holds.
        """
        if trials != self.joints0.shape[0]:
            raise ValueError(f"the arm holds {self.joints0.shape[0]} trials, asked for {trials}")
        return ArmState(self.joints0)

    def step(self, state: ArmState, action, t):
        """The PID moves the joints towards ``action``; the arm senses the joints and the
        object (the hand in the self-produced context, the recorded object otherwise).

        Args:
          state: the arm's state before the step (joints (K, 3)).
          action: (K, 3) the predicted motor sensation: the joints' goal.
          t: the step.
        Returns (the new state, the sensation by area, the step's
        [`ArmRecord`][pvrnn.arm.ArmRecord]).
        """
        y0 = jnp.zeros_like(state.joints) if self.rest_start else state.joints
        joints = pid_track(y0, action, self.pid)
        hand = forward_kinematics(joints)
        obj = jnp.where(self.is_self_produced(t), hand, self.objects[t])
        sensation = {self.motor_area: joints, self.object_area: obj}
        return ArmState(joints), sensation, ArmRecord(joints, hand, obj)


# ------------------------------------------------------------ the registry entry


def _build(arm: ArmConfig, test: TestConfig, model: ModelConfig, objects: np.ndarray) -> ArmEnvironment:
    return ArmEnvironment.from_test_config(test, objects, arm=arm)


def _object_columns(arm: ArmConfig, model: ModelConfig) -> slice:
    """The object area's columns of a data row: the test trajectories."""
    return model.sensory_slices()[model.sensory_index(arm.object_area)]


def arm_panels(record: Mapping[str, np.ndarray], arm: ArmConfig, model: ModelConfig) -> list:
    """The arm's panel of the one-trial figure: hand and object positions (x solid, y dashed).

    Args:
      record: the arm's arrays of one trial (``hand`` and ``object``, (T, 2)).
      arm: the arm's config (unused: the panel needs none of it; the signature is that of
        [`EnvironmentKind.trial_panels`][pvrnn.environment.EnvironmentKind]).
      model: the model section (unused, as ``arm``).
    """
    from .figures import Line, Panel

    lines = [
        Line(f"{name} {'xy'[c]}", np.asarray(record[name])[:, c], colour, "-" if c == 0 else "--")
        for name, colour in (("hand", "k"), ("object", "r"))
        for c in range(2)
    ]
    return [Panel("position", tuple(lines))] if {"hand", "object"} <= set(record) else []


def arm_animation(
    path: str | Path,
    record: Mapping[str, np.ndarray],
    prediction: Mapping[str, np.ndarray],
    arm: ArmConfig,
    test: TestConfig,
    model: ModelConfig,
) -> Path:
    """Video S1 of one trial as a GIF: the arm, the object and the hand and object the
    network predicts. ``record``: the arm's arrays of the trial (``joints`` (T, 3),
    ``object`` (T, 2)); ``prediction``: the network's predictions (T, dim) by area.

    Args:
      path: the GIF file to write.
      record: the arm's arrays of the trial (``joints`` (T, 3), ``object`` (T, 2)).
      prediction: the network's predictions (T, dim) by sensory area name.
      arm: the arm's config (its areas).
      test: the test section (the switch step).
      model: the model section.
    """
    motor = np.clip(np.asarray(prediction[arm.motor_area]), -JOINT_LIMIT, JOINT_LIMIT).astype(np.float64)
    self_produced = np.arange(len(record["joints"])) < test.switch_step
    if test.direction != "self_to_external":
        self_produced = ~self_produced
    return _draw_video(
        Path(path),
        np.asarray(record["joints"]),
        np.asarray(record["object"]),
        forward_kinematics(motor),
        np.asarray(prediction[arm.object_area]),
        self_produced,
    )


def _draw_video(path: Path, joints, obj, predicted_hand, predicted_object, self_produced, fps=20, every=2) -> Path:
    """The GIF of [`arm_animation`][pvrnn.arm.arm_animation]: ``joints`` (T, 3), the positions (T, 2),
    ``self_produced`` (T,)."""
    from matplotlib.animation import FuncAnimation, PillowWriter

    from .figures import plt  # the non-interactive backend the figures use
    from .files import atomic_path

    fig, ax = plt.subplots(figsize=(4, 4))
    ax.set_xlim(-1, 1)
    ax.set_ylim(-1, 1)
    ax.set_aspect("equal")
    (arm_line,) = ax.plot([], [], "-o", color="k", lw=3, ms=4)
    (obj_pt,) = ax.plot([], [], "o", color="r", ms=10, label="object")
    (ph,) = ax.plot([], [], "x", color="k", ms=8, label="predicted hand")
    (po,) = ax.plot([], [], "x", color="r", ms=8, label="predicted object")
    text = ax.text(-0.95, 0.9, "", fontsize=8)
    ax.legend(loc="lower right", fontsize=7)

    def frame(i):
        phi = np.cumsum(joint_radians(joints[i]))
        xs = np.concatenate([[0], -np.cumsum(np.asarray(LINKS) * np.cos(phi))])
        ys = np.concatenate([[0], np.cumsum(np.asarray(LINKS) * np.sin(phi))])
        arm_line.set_data(xs, ys)
        obj_pt.set_data([obj[i, 0]], [obj[i, 1]])
        ph.set_data([predicted_hand[i, 0]], [predicted_hand[i, 1]])
        po.set_data([predicted_object[i, 0]], [predicted_object[i, 1]])
        text.set_text(f"step {i}  ({'self-produced' if self_produced[i] else 'externally produced'})")
        return arm_line, obj_pt, ph, po, text

    anim = FuncAnimation(fig, frame, frames=range(0, joints.shape[0], every), blit=True)
    with atomic_path(path, suffix=".gif") as tmp:  # Pillow names the format by the suffix
        anim.save(tmp, writer=PillowWriter(fps=fps))
    plt.close(fig)
    return path


def _synthetic(data, arm: ArmConfig):
    from .arm_data import synthetic_sequences

    return synthetic_sequences(data)


#: The paper's arm in the environment registry (``[environment] kind = "arm"``).
ARM = EnvironmentKind(
    name=DEFAULT_ENVIRONMENT,
    config=ArmConfig,
    build=_build,
    synthetic=_synthetic,
    test_columns=_object_columns,
    trial_panels=arm_panels,
    animation=arm_animation,
)
